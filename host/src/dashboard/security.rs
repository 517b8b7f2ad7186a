//! How the dashboard is served, from `[host.dashboard]`: TLS (certificate + key) and access
//! tokens when configured, and the bind rule — an address beyond loopback is refused unless
//! both are configured, with a message naming each missing field.

use super::auth::{self, Access, AuthError};
use super::tls::{self, TlsError};
use site::zones::DashboardSettings;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Errors of the dashboard's security settings.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    /// `tls_cert` and `tls_key` must be set together.
    #[error("{file}: [host.dashboard] {set} is set but {missing} is not (both or neither)")]
    Half {
        /// The site file.
        file: PathBuf,
        /// The field that is set.
        set: &'static str,
        /// The field that is missing.
        missing: &'static str,
    },
    /// A numeric setting is out of range.
    #[error("{file}: [host.dashboard] {field} = {value}: must be a positive number")]
    Range {
        /// The site file.
        file: PathBuf,
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// The TLS files could not be loaded.
    #[error("{file}: {source}")]
    Tls {
        /// The site file.
        file: PathBuf,
        /// What failed (boxed: rustls errors are large).
        #[source]
        source: Box<TlsError>,
    },
    /// The tokens file could not be loaded.
    #[error("{file}: [host.dashboard] tokens_file: {source}")]
    Tokens {
        /// The site file.
        file: PathBuf,
        /// What failed.
        #[source]
        source: AuthError,
    },
    /// A non-loopback bind without TLS and tokens.
    #[error(
        "refusing to serve the dashboard on {addr} (beyond loopback) without {missing}: set them \
         in [host.dashboard] of {file} (`host tls self-signed` and `host tokens add` make them), \
         or bind 127.0.0.1"
    )]
    Exposed {
        /// The address asked for.
        addr: SocketAddr,
        /// What is missing, e.g. "tls_cert + tls_key (TLS) and tokens_file (credentials)".
        missing: String,
        /// The site file.
        file: PathBuf,
    },
}

/// The dashboard's TLS and access control (each optional on loopback).
#[derive(Clone, Default)]
pub struct Security {
    /// TLS server configuration, when `tls_cert`/`tls_key` are set.
    pub tls: Option<Arc<rustls::ServerConfig>>,
    /// Token checks, when `tokens_file` is set.
    pub access: Option<Access>,
    /// Number of tokens in the file (for the start message).
    pub tokens: usize,
    /// The tokens file, resolved (the host re-reads it: [`Access::watch_file`]).
    pub tokens_file: Option<PathBuf>,
    /// The site file (for messages).
    pub file: PathBuf,
}

impl std::fmt::Debug for Security {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Security")
            .field("tls", &self.tls.is_some())
            .field("access", &self.access.is_some())
            .field("tokens", &self.tokens)
            .finish()
    }
}

fn resolve(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

impl Security {
    /// Loads what `[host.dashboard]` of `site_file` names (relative paths from the site
    /// file's folder).
    pub fn load(settings: &DashboardSettings, site_file: &Path) -> Result<Self, SecurityError> {
        let file = site_file.to_path_buf();
        let base = site_file.parent().unwrap_or(Path::new("."));
        let ttl_h = settings.session_ttl_h;
        if !(ttl_h.is_finite() && ttl_h > 0.0 && ttl_h < 1e6) {
            return Err(SecurityError::Range {
                file,
                field: "session_ttl_h",
                value: ttl_h,
            });
        }
        if settings.max_failed_auth_per_min == 0 {
            return Err(SecurityError::Range {
                file,
                field: "max_failed_auth_per_min",
                value: 0.0,
            });
        }
        let tls = match (&settings.tls_cert, &settings.tls_key) {
            (Some(c), Some(k)) => Some(
                tls::server_config(&resolve(base, c), &resolve(base, k)).map_err(|source| {
                    SecurityError::Tls {
                        file: file.clone(),
                        source: Box::new(source),
                    }
                })?,
            ),
            (Some(_), None) => {
                return Err(SecurityError::Half {
                    file,
                    set: "tls_cert",
                    missing: "tls_key",
                })
            }
            (None, Some(_)) => {
                return Err(SecurityError::Half {
                    file,
                    set: "tls_key",
                    missing: "tls_cert",
                })
            }
            (None, None) => None,
        };
        let tokens_file = settings.tokens_file.as_ref().map(|t| resolve(base, t));
        let (access, tokens) = match &tokens_file {
            Some(t) => {
                let entries = auth::read_tokens(t).map_err(|source| SecurityError::Tokens {
                    file: file.clone(),
                    source,
                })?;
                let n = entries.len();
                let access = Access::new(
                    entries,
                    Duration::from_secs_f64(ttl_h * 3600.0),
                    settings.max_failed_auth_per_min,
                );
                (Some(access), n)
            }
            None => (None, 0),
        };
        Ok(Self {
            tls,
            access,
            tokens,
            tokens_file,
            file,
        })
    }

    /// Whether serving on `addr` is allowed: loopback always; beyond it only with TLS and
    /// tokens.
    pub fn check_bind(&self, addr: SocketAddr) -> Result<(), SecurityError> {
        let missing = missing_for_bind(addr, self.tls.is_some(), self.access.is_some());
        match missing {
            None => Ok(()),
            Some(missing) => Err(SecurityError::Exposed {
                addr,
                missing,
                file: self.file.clone(),
            }),
        }
    }
}

/// What serving on `addr` still needs (`None`: nothing). Loopback (127.0.0.0/8, ::1) needs
/// nothing; any other address, the unspecified ones (0.0.0.0, ::) included, needs TLS and
/// tokens.
pub fn missing_for_bind(addr: SocketAddr, tls: bool, tokens: bool) -> Option<String> {
    if addr.ip().is_loopback() {
        return None;
    }
    match (tls, tokens) {
        (true, true) => None,
        (false, true) => Some("tls_cert + tls_key (TLS)".into()),
        (true, false) => Some("tokens_file (credentials)".into()),
        (false, false) => Some("tls_cert + tls_key (TLS) and tokens_file (credentials)".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_binds_without_tls_and_tokens() {
        let a = |s: &str| s.parse::<SocketAddr>().unwrap();
        for ok in ["127.0.0.1:8080", "127.1.2.3:1", "[::1]:8080"] {
            assert_eq!(missing_for_bind(a(ok), false, false), None, "{ok}");
        }
        for exposed in [
            "0.0.0.0:8080",
            "[::]:8080",
            "192.168.1.20:8080",
            "[fe80::1]:80",
        ] {
            let m = missing_for_bind(a(exposed), false, false).unwrap();
            assert!(m.contains("tls_cert") && m.contains("tokens_file"), "{m}");
            assert!(missing_for_bind(a(exposed), true, false)
                .unwrap()
                .contains("tokens_file"));
            assert!(missing_for_bind(a(exposed), false, true)
                .unwrap()
                .contains("tls_key"));
            assert_eq!(missing_for_bind(a(exposed), true, true), None);
        }
        let sec = Security {
            file: "site.toml".into(),
            ..Default::default()
        };
        let e = sec.check_bind(a("0.0.0.0:80")).unwrap_err().to_string();
        assert!(
            e.contains("0.0.0.0:80") && e.contains("site.toml") && e.contains("tokens_file"),
            "{e}"
        );
    }

    #[test]
    fn half_a_tls_pair_and_bad_files_name_file_and_field() {
        let s = DashboardSettings {
            tls_cert: Some("c.pem".into()),
            ..Default::default()
        };
        let e = Security::load(&s, Path::new("/x/site.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/x/site.toml") && e.contains("tls_key"), "{e}");
        let s = DashboardSettings {
            tokens_file: Some("tokens".into()),
            ..Default::default()
        };
        let e = Security::load(&s, Path::new("/nonexistent/site.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tokens_file") && e.contains("/nonexistent/tokens"),
            "{e}"
        );
        let s = DashboardSettings {
            session_ttl_h: 0.0,
            ..Default::default()
        };
        let e = Security::load(&s, Path::new("site.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("session_ttl_h"), "{e}");
    }
}
