//! The uplink task: connect, handshake, resend what the host has not acked, stream new
//! reports and health, apply acks and configs; after any link error, reconnect with
//! exponential back-off. Nothing here is fatal to the box.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use protocol::link::Link;
use protocol::session::{edge_handshake_with_timeout, SessionError, SessionRx};
use protocol::{CameraCalibration, DeviceKey, Health, Hello, Message, PROTOCOL_VERSION};
use tokio::sync::watch;

use super::{lock, LinkTarget, Shared};

/// How long a shutting-down session may take to send its Bye.
const BYE_GRACE: Duration = Duration::from_millis(500);

/// The constant parts of this box's `Hello`.
pub(super) struct HelloParts {
    pub rgb: CameraCalibration,
    pub ir: CameraCalibration,
    pub classes: Vec<String>,
}

/// How a session ended without an error.
enum End {
    /// The box is shutting down.
    Stopped,
    /// The host said Bye or closed the link.
    Closed,
}

/// Why a session ended with an error.
#[derive(Debug, thiserror::Error)]
enum UplinkError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error("connecting to {target:?} timed out after {timeout:?}")]
    ConnectTimeout {
        target: LinkTarget,
        timeout: Duration,
    },
}

pub(super) async fn run(
    shared: Arc<Shared>,
    key: DeviceKey,
    target: LinkTarget,
    hello: HelloParts,
    health_rx: watch::Receiver<Option<Health>>,
    mut stop_rx: watch::Receiver<bool>,
) {
    let min = shared.options.min_backoff;
    let mut backoff = min;
    loop {
        if *stop_rx.borrow() {
            return;
        }
        let mut session = Box::pin(session(
            &shared,
            &key,
            &target,
            &hello,
            health_rx.clone(),
            stop_rx.clone(),
        ));
        let finished = tokio::select! {
            r = &mut session => Some(r),
            _ = wait_stop(&mut stop_rx) => None,
        };
        let outcome = match finished {
            Some(r) => r,
            None => tokio::time::timeout(BYE_GRACE, &mut session)
                .await
                .unwrap_or(Ok((End::Stopped, true))),
        };
        match outcome {
            Ok((End::Stopped, _)) => return,
            Ok((End::Closed, _)) => {
                tracing::info!(device = shared.device, target = ?target, "host closed the session");
                backoff = min;
            }
            Err((e, established)) => {
                shared.link_errors.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(device = shared.device, target = ?target, error = %e, retry_in = ?backoff, "uplink down");
                if established {
                    backoff = min;
                }
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(backoff) => {}
            _ = wait_stop(&mut stop_rx) => return,
        }
        backoff = (backoff * 2).min(shared.options.max_backoff.max(min));
    }
}

/// Resolves once the stop flag is set (or its sender is gone).
async fn wait_stop(stop_rx: &mut watch::Receiver<bool>) {
    let _ = stop_rx.wait_for(|s| *s).await;
}

async fn open_link(target: &LinkTarget) -> Result<Link, SessionError> {
    Ok(match target {
        LinkTarget::Tcp(addr) => Link::connect_tcp(addr.as_str()).await?,
        LinkTarget::Serial { path, baud } => Link::open_serial(path, *baud)?,
        LinkTarget::Custom(open) => open().await?,
    })
}

/// One session; the bool says whether the handshake had succeeded (for the back-off).
async fn session(
    shared: &Arc<Shared>,
    key: &DeviceKey,
    target: &LinkTarget,
    parts: &HelloParts,
    mut health_rx: watch::Receiver<Option<Health>>,
    mut stop_rx: watch::Receiver<bool>,
) -> Result<(End, bool), (UplinkError, bool)> {
    let timeout = shared.options.connect_timeout;
    let link = tokio::time::timeout(timeout, open_link(target))
        .await
        .map_err(|_| {
            (
                UplinkError::ConnectTimeout {
                    target: target.clone(),
                    timeout,
                },
                false,
            )
        })?
        .map_err(|e| (e.into(), false))?;
    let hello = Hello {
        device: shared.device,
        protocol_version: PROTOCOL_VERSION,
        software_version: env!("CARGO_PKG_VERSION").to_string(),
        rgb: parts.rgb.clone(),
        ir: parts.ir.clone(),
        classes: parts.classes.clone(),
        time_us: shared.clock.now_us(),
    };
    let session = edge_handshake_with_timeout(link, key, &hello, &shared.clock, timeout)
        .await
        .map_err(|e| (e.into(), false))?;
    shared.connects.fetch_add(1, Ordering::Relaxed);
    let resume_after = session.last_acked_seq.unwrap_or(0);
    *lock(&shared.last_ack_times_us) = Some((session.host_time_us, session.welcome_received_us));
    if let Err(e) = lock(&shared.buffer).ack(resume_after) {
        tracing::warn!(device = shared.device, error = %e, "report buffer trim failed");
    }
    tracing::info!(device = shared.device, target = ?target, resume_after, "uplink connected");

    let mut tx = session.tx;
    let mut rx_task = tokio::spawn(receive_loop(shared.clone(), session.rx));
    let mut cursor = resume_after;
    let established = |e: SessionError| (UplinkError::from(e), true);
    let result = loop {
        // Send everything buffered after the cursor (resends first, then new reports).
        let sent: Result<(), (UplinkError, bool)> = loop {
            let next = lock(&shared.buffer).next_after(cursor).cloned();
            let Some(report) = next else { break Ok(()) };
            let seq = report.seq;
            if let Err(e) = tx.send(&Message::FrameReport(report)).await {
                break Err(established(e));
            }
            cursor = seq;
            shared.reports_sent.fetch_add(1, Ordering::Relaxed);
            if health_rx.has_changed().unwrap_or(false) {
                if let Err(e) = send_health(&mut tx, &mut health_rx).await {
                    break Err(established(e));
                }
            }
            if *stop_rx.borrow() {
                break Ok(());
            }
        };
        if let Err(e) = sent {
            break Err(e);
        }
        tokio::select! {
            _ = shared.report_ready.notified() => {}
            changed = health_rx.changed() => {
                if changed.is_ok() {
                    if let Err(e) = send_health(&mut tx, &mut health_rx).await {
                        break Err(established(e));
                    }
                }
            }
            ended = &mut rx_task => {
                break match ended {
                    Ok(Ok(())) => Ok(End::Closed),
                    Ok(Err(e)) => Err(established(e)),
                    Err(_) => Ok(End::Closed),
                };
            }
            _ = wait_stop(&mut stop_rx) => {
                let _ = tx.close("box shutting down").await;
                break Ok(End::Stopped);
            }
        }
    };
    rx_task.abort();
    result.map(|end| (end, true))
}

async fn send_health(
    tx: &mut protocol::session::SessionTx,
    health_rx: &mut watch::Receiver<Option<Health>>,
) -> Result<(), SessionError> {
    let health = health_rx.borrow_and_update().clone();
    match health {
        Some(h) => tx.send(&Message::Health(h)).await,
        None => Ok(()),
    }
}

/// Applies what the host sends: acks trim the buffer, configs go to the processor.
/// `Ok(())` when the host said Bye.
async fn receive_loop(shared: Arc<Shared>, mut rx: SessionRx) -> Result<(), SessionError> {
    loop {
        match rx.recv().await {
            Ok(Message::Ack(ack)) => {
                *lock(&shared.last_ack_times_us) = Some((ack.host_time_us, shared.clock.now_us()));
                if let Err(e) = lock(&shared.buffer).ack(ack.seq) {
                    tracing::warn!(device = shared.device, error = %e, "report buffer trim failed");
                }
            }
            Ok(Message::Config(config)) => {
                tracing::info!(device = shared.device, ?config, "config from host");
                let mut pending = lock(&shared.configs);
                if pending.len() < 16 {
                    pending.push(config);
                }
            }
            Ok(Message::Bye(bye)) => {
                tracing::info!(device = shared.device, reason = %bye.reason, "host said bye");
                return Ok(());
            }
            Ok(other) => {
                tracing::debug!(device = shared.device, kind = ?other.kind(), "ignored message from host")
            }
            Err(e) if e.is_frame_rejection() => {
                tracing::warn!(device = shared.device, error = %e, "rejected frame from host")
            }
            Err(e) => return Err(e),
        }
    }
}
