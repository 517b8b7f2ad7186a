//! TLS for the dashboard (rustls, `ring` provider): the server configuration from PEM files,
//! a listener that completes each handshake in its own task (a slow or silent client never
//! holds up others; a client speaking plain HTTP fails the handshake and is closed, nothing
//! is served), and self-signed certificates for a first install (rcgen).

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio_rustls::server::TlsStream;
use tokio_rustls::TlsAcceptor;

/// A handshake not done within this is abandoned.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// Handshakes in progress at most; further connections wait in the kernel's backlog.
const MAX_HANDSHAKES: usize = 64;

/// Errors of the TLS set-up.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file could not be read or holds nothing usable.
    #[error("{field} {path}: {what}")]
    Pem {
        /// The setting that names the file (`[host.dashboard] tls_cert` …).
        field: &'static str,
        /// The file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// rustls refused the certificate/key pair.
    #[error("TLS certificate {cert} with key {key}: {source}")]
    Config {
        /// The certificate file.
        cert: PathBuf,
        /// The key file.
        key: PathBuf,
        /// What rustls said.
        #[source]
        source: rustls::Error,
    },
    /// A certificate could not be generated.
    #[error("generating a self-signed certificate: {0}")]
    Generate(String),
    /// A generated file could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        #[source]
        source: std::io::Error,
    },
}

/// The rustls crypto provider of the dashboard: `ring`, chosen over aws-lc-rs for build cost
/// on 2 cores (no cmake/C build of a large library). rustls deprecates it for lacking
/// post-quantum key exchange; classical X25519/P-256 is what the office screens speak today.
#[allow(deprecated)] // see above: deliberate choice of ring
pub fn crypto_provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The rustls server configuration of a certificate chain and key (PEM files).
pub fn server_config(cert: &Path, key: &Path) -> Result<Arc<rustls::ServerConfig>, TlsError> {
    let pem_err = |field, path: &Path, what: String| TlsError::Pem {
        field,
        path: path.to_path_buf(),
        what,
    };
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert)
        .map_err(|e| pem_err("[host.dashboard] tls_cert", cert, e.to_string()))?
        .collect::<Result<_, _>>()
        .map_err(|e| pem_err("[host.dashboard] tls_cert", cert, e.to_string()))?;
    if certs.is_empty() {
        return Err(pem_err(
            "[host.dashboard] tls_cert",
            cert,
            "no CERTIFICATE block".into(),
        ));
    }
    // The key must be the owner's alone (as `host tls self-signed` writes it).
    let f = std::fs::File::open(key)
        .map_err(|e| pem_err("[host.dashboard] tls_key", key, e.to_string()))?;
    match super::auth::check_private(key, &f) {
        Ok(()) => {}
        Err(super::auth::PrivateError::Io(e)) => {
            return Err(pem_err("[host.dashboard] tls_key", key, e.to_string()))
        }
        Err(super::auth::PrivateError::Mode(mode)) => {
            return Err(pem_err(
                "[host.dashboard] tls_key",
                key,
                format!(
                    "mode {mode:o}: the private key must be readable by its owner only \
                     (`chmod 600 {}`)",
                    key.display()
                ),
            ))
        }
    }
    drop(f);
    let private = PrivateKeyDer::from_pem_file(key)
        .map_err(|e| pem_err("[host.dashboard] tls_key", key, e.to_string()))?;
    let config = rustls::ServerConfig::builder_with_provider(crypto_provider())
        .with_safe_default_protocol_versions()
        .and_then(|b| b.with_no_client_auth().with_single_cert(certs, private))
        .map_err(|source| TlsError::Config {
            cert: cert.to_path_buf(),
            key: key.to_path_buf(),
            source,
        })?;
    let mut config = config;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(config))
}

/// A self-signed certificate for `names` (DNS names or IP addresses): (cert PEM, key PEM).
pub fn self_signed(names: &[String]) -> Result<(String, String), TlsError> {
    let ck = rcgen::generate_simple_self_signed(names.to_vec())
        .map_err(|e| TlsError::Generate(e.to_string()))?;
    Ok((ck.cert.pem(), ck.key_pair.serialize_pem()))
}

/// Writes `text` to `path`, readable by its owner only when `private`.
pub fn write_pem(path: &Path, text: &str, private: bool) -> Result<(), TlsError> {
    use std::io::Write;
    let io = |source| TlsError::Write {
        path: path.to_path_buf(),
        source,
    };
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    if private {
        std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
    }
    #[cfg(not(unix))]
    let _ = private;
    let mut f = opts.open(path).map_err(io)?;
    // An existing file keeps its mode on open: tighten it before writing a key into it.
    #[cfg(unix)]
    if private {
        use std::os::unix::fs::PermissionsExt;
        f.set_permissions(std::fs::Permissions::from_mode(0o600))
            .map_err(io)?;
    }
    f.write_all(text.as_bytes()).map_err(io)
}

/// A TCP listener whose connections come out as finished TLS streams (an axum
/// [`Listener`](axum::serve::Listener)).
pub struct TlsListener {
    local: SocketAddr,
    ready: mpsc::Receiver<(TlsStream<tokio::net::TcpStream>, SocketAddr)>,
    accept_task: tokio::task::JoinHandle<()>,
}

impl Drop for TlsListener {
    fn drop(&mut self) {
        self.accept_task.abort();
    }
}

impl TlsListener {
    /// Accepts on `listener`, handshaking with `config`.
    pub fn new(listener: TcpListener, config: Arc<rustls::ServerConfig>) -> std::io::Result<Self> {
        let local = listener.local_addr()?;
        let acceptor = TlsAcceptor::from(config);
        let (tx, ready) = mpsc::channel(16);
        let slots = Arc::new(tokio::sync::Semaphore::new(MAX_HANDSHAKES));
        let accept_task = tokio::spawn(async move {
            loop {
                let Ok(permit) = slots.clone().acquire_owned().await else {
                    return;
                };
                let (tcp, peer) = match listener.accept().await {
                    Ok(c) => c,
                    Err(e) => {
                        // Out of descriptors and the like: wait, as axum does.
                        tracing::warn!(error = %e, "dashboard accept failed");
                        tokio::time::sleep(Duration::from_millis(100)).await;
                        continue;
                    }
                };
                let _ = tcp.set_nodelay(true);
                let (acceptor, tx) = (acceptor.clone(), tx.clone());
                tokio::spawn(async move {
                    let _permit = permit;
                    match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(tcp)).await {
                        Ok(Ok(tls)) => {
                            let _ = tx.send((tls, peer)).await;
                        }
                        Ok(Err(e)) => tracing::debug!(%peer, error = %e, "TLS handshake failed"),
                        Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
                    }
                });
            }
        });
        Ok(Self {
            local,
            ready,
            accept_task,
        })
    }
}

impl axum::serve::Listener for TlsListener {
    type Io = TlsStream<tokio::net::TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.ready.recv().await {
            Some(c) => c,
            // The accept task ended (runtime shutting down): never yield a connection.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_self_signed_pair_loads_and_bad_files_name_the_field() {
        let dir = std::env::temp_dir().join(format!("host-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (cert, key) = self_signed(&["localhost".into(), "127.0.0.1".into()]).unwrap();
        let (c, k) = (dir.join("cert.pem"), dir.join("key.pem"));
        write_pem(&c, &cert, false).unwrap();
        write_pem(&k, &key, true).unwrap();
        server_config(&c, &k).unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&k).unwrap().permissions().mode();
            assert_eq!(mode & 0o077, 0, "key readable by others: {mode:o}");
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&k, std::fs::Permissions::from_mode(0o640)).unwrap();
            let e = server_config(&c, &k).unwrap_err().to_string();
            assert!(e.contains("chmod 600") && e.contains("key.pem"), "{e}");
            std::fs::set_permissions(&k, std::fs::Permissions::from_mode(0o600)).unwrap();
        }
        let e = server_config(&k, &k).unwrap_err().to_string();
        assert!(e.contains("tls_cert") && e.contains("key.pem"), "{e}");
        let e = server_config(&c, &c).unwrap_err().to_string();
        assert!(e.contains("tls_key"), "{e}");
        let e = server_config(&dir.join("missing.pem"), &k)
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.pem"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
