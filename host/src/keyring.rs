//! The host's keys at run time: its static secret, the device registry (re-read when its
//! file changes, so `host keys revoke` and `rotate` take effect on a running host within
//! [`RELOAD_PERIOD`]), and the per-source limit on failed handshakes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use protocol::session::{HostKeys, Registry as _};
use protocol::time::SharedClock;
use protocol::{DeviceId, PublicKey, SecretKey};
use site::keys::Registry;

/// How often the registry file is checked for changes.
pub const RELOAD_PERIOD: Duration = Duration::from_millis(250);

/// Failed handshakes a source may make within [`FAILURE_WINDOW`] before it is made to wait.
pub const MAX_FAILURES: u32 = 5;

/// Window of the failure count.
pub const FAILURE_WINDOW: Duration = Duration::from_secs(60);

/// The registry as the handshake and the sessions ask it (answers by the host clock).
pub struct LiveRegistry {
    registry: RwLock<Registry>,
    file: Option<PathBuf>,
    stamp: Mutex<Option<(std::time::SystemTime, u64, u64)>>,
    clock: SharedClock,
    version: AtomicU64,
}

impl std::fmt::Debug for LiveRegistry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "LiveRegistry({:?})", self.file)
    }
}

/// What tells a changed registry file: modification time, size and inode (a rename-into-
/// place always changes the inode, even within one coarse timestamp tick).
fn stamp_of(path: &Path) -> Option<(std::time::SystemTime, u64, u64)> {
    let meta = std::fs::metadata(path).ok()?;
    #[cfg(unix)]
    let ino = std::os::unix::fs::MetadataExt::ino(&meta);
    #[cfg(not(unix))]
    let ino = 0;
    Some((meta.modified().ok()?, meta.len(), ino))
}

impl LiveRegistry {
    /// A registry fixed in memory (tests, simulator).
    pub fn fixed(registry: Registry, clock: SharedClock) -> Self {
        Self {
            registry: RwLock::new(registry),
            file: None,
            stamp: Mutex::new(None),
            clock,
            version: AtomicU64::new(0),
        }
    }

    /// The registry of `path`, re-read by [`LiveRegistry::reload_if_changed`].
    pub fn from_file(path: &Path, clock: SharedClock) -> Result<Self, site::SiteError> {
        let stamp = stamp_of(path);
        let registry = Registry::load(path)?;
        Ok(Self {
            registry: RwLock::new(registry),
            file: Some(path.to_path_buf()),
            stamp: Mutex::new(stamp),
            clock,
            version: AtomicU64::new(0),
        })
    }

    /// Re-reads the file if its time or size changed. A file that no longer loads is logged
    /// and the last good registry kept (a half-edited file must not open the site).
    pub fn reload_if_changed(&self) -> bool {
        let Some(path) = &self.file else {
            return false;
        };
        let now = stamp_of(path);
        {
            let mut stamp = self.stamp.lock().unwrap_or_else(|e| e.into_inner());
            if *stamp == now {
                return false;
            }
            *stamp = now;
        }
        match Registry::load(path) {
            Ok(r) if r.boxes.is_empty() && !self.is_empty() => {
                // A truncated or half-written file would cut off every box at once.
                tracing::error!(
                    file = %path.display(),
                    "the device registry now lists no box; keeping the last one (revoke boxes with `host keys revoke`)"
                );
                false
            }
            Ok(r) => {
                *self.registry.write().unwrap_or_else(|e| e.into_inner()) = r;
                self.version.fetch_add(1, Ordering::Relaxed);
                tracing::info!(file = %path.display(), "device registry reloaded");
                true
            }
            Err(e) => {
                tracing::error!(error = %e, "device registry does not load; keeping the last good one");
                false
            }
        }
    }

    /// Polls the file every [`RELOAD_PERIOD`] until the task is dropped.
    pub async fn watch(self: Arc<Self>) {
        if self.file.is_none() {
            return;
        }
        let mut tick = tokio::time::interval(RELOAD_PERIOD);
        loop {
            tick.tick().await;
            self.reload_if_changed();
        }
    }

    fn is_empty(&self) -> bool {
        self.registry
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .boxes
            .is_empty()
    }

    /// Bumped at every reload.
    pub fn version(&self) -> u64 {
        self.version.load(Ordering::Relaxed)
    }

    /// Replaces the registry (tests, simulator).
    pub fn replace(&self, registry: Registry) {
        *self.registry.write().unwrap_or_else(|e| e.into_inner()) = registry;
        self.version.fetch_add(1, Ordering::Relaxed);
    }
}

impl protocol::session::Registry for LiveRegistry {
    fn device_for(&self, key: &PublicKey) -> Option<DeviceId> {
        let now_s = self.clock.now_us() / 1_000_000;
        self.registry
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .accepted(key, now_s)
    }
}

/// The host's keys: secret plus live registry.
#[derive(Debug, Clone)]
pub struct KeyRing {
    /// What the handshake uses.
    pub keys: HostKeys,
    /// The same registry, for re-checks during sessions and reloads.
    pub registry: Arc<LiveRegistry>,
}

impl KeyRing {
    /// A key ring of `secret` and `registry`.
    pub fn new(secret: SecretKey, registry: Arc<LiveRegistry>) -> Self {
        Self {
            keys: HostKeys {
                secret,
                registry: registry.clone(),
            },
            registry,
        }
    }

    /// Whether `key` is still accepted for `device` (revocation, end of a grace period).
    pub fn still_accepted(&self, key: &PublicKey, device: DeviceId) -> bool {
        self.registry.device_for(key) == Some(device)
    }
}

/// Counts failed handshakes per source (an IP address, a serial port) and makes a source
/// that keeps failing wait: each handshake costs the host two X25519 operations.
#[derive(Debug, Default)]
pub struct HandshakeLimiter {
    sources: Mutex<HashMap<String, (Instant, u32)>>,
}

impl HandshakeLimiter {
    /// How long `source` must wait before its next handshake is served (zero: at once).
    pub fn delay(&self, source: &str) -> Duration {
        let map = self.sources.lock().unwrap_or_else(|e| e.into_inner());
        match map.get(source) {
            Some((since, n)) if *n >= MAX_FAILURES && since.elapsed() < FAILURE_WINDOW => {
                // 1 s after the limit, doubling per further failure, at most 30 s.
                let extra = (*n - MAX_FAILURES).min(5);
                Duration::from_secs(1 << extra).min(Duration::from_secs(30))
            }
            _ => Duration::ZERO,
        }
    }

    /// Records a failed handshake of `source`; returns the failures in the window.
    pub fn failed(&self, source: &str) -> u32 {
        let mut map = self.sources.lock().unwrap_or_else(|e| e.into_inner());
        if map.len() > 10_000 {
            map.retain(|_, (since, _)| since.elapsed() < FAILURE_WINDOW);
        }
        let entry = map.entry(source.to_string()).or_insert((Instant::now(), 0));
        if entry.0.elapsed() >= FAILURE_WINDOW {
            *entry = (Instant::now(), 0);
        }
        entry.1 += 1;
        entry.1
    }

    /// A successful handshake clears the source's count.
    pub fn succeeded(&self, source: &str) {
        self.sources
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(source);
    }
}

/// The rate-limit key of a peer description: the IP of `tcp:ip:port` (or `ip:port`), else
/// the whole string (a serial port path).
pub fn source_of(peer: &str) -> String {
    let addr = peer.strip_prefix("tcp:").unwrap_or(peer);
    match addr.parse::<std::net::SocketAddr>() {
        Ok(addr) => addr.ip().to_string(),
        Err(_) => peer.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failing_source_waits_and_others_do_not() {
        let l = HandshakeLimiter::default();
        for _ in 0..MAX_FAILURES - 1 {
            l.failed("10.0.0.9");
        }
        assert_eq!(l.delay("10.0.0.9"), Duration::ZERO);
        l.failed("10.0.0.9");
        assert_eq!(l.delay("10.0.0.9"), Duration::from_secs(1));
        l.failed("10.0.0.9");
        assert_eq!(l.delay("10.0.0.9"), Duration::from_secs(2));
        assert_eq!(l.delay("10.0.0.8"), Duration::ZERO);
        l.succeeded("10.0.0.9");
        assert_eq!(l.delay("10.0.0.9"), Duration::ZERO);
        assert_eq!(source_of("10.1.2.3:5555"), "10.1.2.3");
        assert_eq!(source_of("tcp:10.1.2.3:5555"), "10.1.2.3");
        assert_eq!(source_of("tcp:[::1]:7"), "::1");
        assert_eq!(source_of("/dev/ttyUSB0"), "/dev/ttyUSB0");
    }
}
