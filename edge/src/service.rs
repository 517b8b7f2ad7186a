//! systemd service notifications (`Type=notify` with `WatchdogSec=`), without a dependency:
//! `READY=1` once start-up is done, `WATCHDOG=1` every half `WATCHDOG_USEC`, `STOPPING=1` on
//! the way out. Each is one datagram to `$NOTIFY_SOCKET` (a path, or `@name` in the abstract
//! namespace); with the variable unset (not under systemd, tests, the simulator) nothing is
//! sent. The same small module is in `host/src/service.rs` (the edge and host share no crate
//! for process plumbing); keep them alike.

use std::os::unix::net::UnixDatagram;
use std::time::Duration;

/// Where to send notifications, if systemd asked for them.
#[derive(Debug, Clone)]
pub struct Notifier {
    socket: Option<String>,
}

impl Notifier {
    /// Reads `NOTIFY_SOCKET`; `None` inside means notifications are off.
    pub fn from_env() -> Self {
        let socket = std::env::var("NOTIFY_SOCKET")
            .ok()
            .filter(|s| !s.is_empty());
        Self { socket }
    }

    /// Whether systemd is listening.
    pub fn enabled(&self) -> bool {
        self.socket.is_some()
    }

    /// Sends one state line (e.g. `READY=1`); a no-op when notifications are off.
    pub fn notify(&self, state: &str) -> std::io::Result<()> {
        let Some(path) = &self.socket else {
            return Ok(());
        };
        let sock = UnixDatagram::unbound()?;
        if let Some(name) = path.strip_prefix('@') {
            use std::os::linux::net::SocketAddrExt;
            let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())?;
            sock.send_to_addr(state.as_bytes(), &addr)?;
        } else {
            sock.send_to(state.as_bytes(), path)?;
        }
        Ok(())
    }

    /// Like [`Notifier::notify`], logging a failure instead of returning it (a lost
    /// notification must not stop the service; systemd's own timeouts then speak).
    pub fn notify_or_log(&self, state: &str) {
        if let Err(e) = self.notify(state) {
            tracing::warn!(error = %e, state, "cannot notify systemd");
        }
    }
}

/// Pings the watchdog every `every` while `heartbeat` moves between two pings (the
/// processing thread counts it up on every pass of its loop), and logs instead while it does
/// not: a box whose processing died or hangs in the detector is then restarted by systemd,
/// not left sending Health without reports. Runs until its task is dropped.
pub async fn watchdog_while_beating(
    notifier: Notifier,
    every: Duration,
    heartbeat: std::sync::Arc<std::sync::atomic::AtomicU64>,
) {
    use std::sync::atomic::Ordering;
    let mut tick = tokio::time::interval(every);
    // The first tick is immediate: compare from one period on.
    tick.tick().await;
    let mut seen = heartbeat.load(Ordering::Relaxed);
    loop {
        tick.tick().await;
        let now = heartbeat.load(Ordering::Relaxed);
        if now != seen {
            notifier.notify_or_log("WATCHDOG=1");
        } else {
            tracing::error!("processing has not moved for a watchdog period: no watchdog ping");
        }
        seen = now;
    }
}

/// The watchdog ping interval systemd asked for: half of `WATCHDOG_USEC`, when that is set
/// (and `WATCHDOG_PID`, if set, is this process). `None`: no watchdog.
pub fn watchdog_interval() -> Option<Duration> {
    watchdog_interval_from(
        std::env::var("WATCHDOG_USEC").ok().as_deref(),
        std::env::var("WATCHDOG_PID").ok().as_deref(),
        std::process::id(),
    )
}

fn watchdog_interval_from(usec: Option<&str>, pid: Option<&str>, me: u32) -> Option<Duration> {
    if let Some(pid) = pid {
        if pid.trim().parse::<u32>().ok() != Some(me) {
            return None;
        }
    }
    let usec: u64 = usec?.trim().parse().ok()?;
    (usec > 0).then(|| Duration::from_micros(usec / 2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn watchdog_is_half_the_period_and_only_for_this_process() {
        assert_eq!(
            watchdog_interval_from(Some("30000000"), None, 7),
            Some(Duration::from_secs(15))
        );
        assert_eq!(
            watchdog_interval_from(Some("30000000"), Some("7"), 7),
            Some(Duration::from_secs(15))
        );
        assert_eq!(watchdog_interval_from(Some("30000000"), Some("8"), 7), None);
        assert_eq!(watchdog_interval_from(Some("0"), None, 7), None);
        assert_eq!(watchdog_interval_from(Some("soon"), None, 7), None);
        assert_eq!(watchdog_interval_from(None, None, 7), None);
    }

    #[test]
    fn notifications_arrive_as_datagrams_on_the_socket() {
        let dir = std::env::temp_dir().join(format!("notify-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let server = UnixDatagram::bind(&path).unwrap();
        let n = Notifier {
            socket: Some(path.to_string_lossy().into_owned()),
        };
        assert!(n.enabled());
        n.notify("READY=1").unwrap();
        n.notify("WATCHDOG=1").unwrap();
        let mut buf = [0u8; 64];
        let len = server.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"READY=1");
        let len = server.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"WATCHDOG=1");
        std::fs::remove_dir_all(&dir).unwrap();

        let off = Notifier { socket: None };
        assert!(!off.enabled());
        off.notify("READY=1").unwrap();
    }

    #[test]
    fn the_watchdog_is_pinged_only_while_processing_beats() {
        use std::sync::atomic::{AtomicU64, Ordering};
        use std::sync::Arc;
        let dir = std::env::temp_dir().join(format!("watchdog-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let server = UnixDatagram::bind(&path).unwrap();
        server.set_nonblocking(true).unwrap();
        let notifier = Notifier {
            socket: Some(path.to_string_lossy().into_owned()),
        };
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap();
        let pings = |beating: bool| {
            let beat = Arc::new(AtomicU64::new(0));
            rt.block_on(async {
                let task = tokio::spawn(watchdog_while_beating(
                    notifier.clone(),
                    Duration::from_millis(50),
                    beat.clone(),
                ));
                for _ in 0..20 {
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    if beating {
                        beat.fetch_add(1, Ordering::Relaxed);
                    }
                }
                task.abort();
            });
            let mut n = 0;
            let mut buf = [0u8; 64];
            while let Ok(len) = server.recv(&mut buf) {
                assert_eq!(&buf[..len], b"WATCHDOG=1");
                n += 1;
            }
            n
        };
        assert!(
            pings(true) >= 2,
            "a beating loop must keep the watchdog fed"
        );
        assert_eq!(pings(false), 0, "a frozen loop must starve the watchdog");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn abstract_socket_names_start_with_an_at() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("site-vision-notify-test-{}", std::process::id());
        let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let server = UnixDatagram::bind_addr(&addr).unwrap();
        let n = Notifier {
            socket: Some(format!("@{name}")),
        };
        n.notify("READY=1").unwrap();
        let mut buf = [0u8; 16];
        let len = server.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"READY=1");
    }
}
