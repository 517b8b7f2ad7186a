//! Ingest: one task per connection (TCP or serial), the protocol handshake with the site's
//! keys, dedup by (device, seq), cumulative acks, and bounded hand-off into fusion. A slow or
//! silent device only ever blocks its own task; when fusion lags, reports are dropped and
//! counted (and still acked, so the box does not resend them forever).

use crate::engine::{IngestCounters, Input};
use protocol::link::Link;
use protocol::session::{host_handshake, SessionError};
use protocol::{Ack, DeviceId, DeviceKey, Message};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use tokio::sync::mpsc;

/// Per-device ingest bookkeeping, shared by all connection tasks.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct DeviceLedger {
    /// Highest seq stored and acked.
    pub last_acked: Option<u32>,
    pub received: u64,
    pub duplicates: u64,
    pub dropped: u64,
}

/// What to do with a report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// New: fuse it.
    New,
    /// Already acked: ack again, do not fuse.
    Duplicate,
}

/// Ledger of every device.
#[derive(Debug, Default)]
pub struct Ledger {
    devices: BTreeMap<DeviceId, DeviceLedger>,
}

impl Ledger {
    /// A ledger resuming from persisted acks.
    pub fn new(last_acked: BTreeMap<DeviceId, u32>) -> Self {
        Self {
            devices: last_acked
                .into_iter()
                .map(|(d, s)| {
                    (
                        d,
                        DeviceLedger {
                            last_acked: Some(s),
                            ..Default::default()
                        },
                    )
                })
                .collect(),
        }
    }

    /// Resume point of a device.
    pub fn last_acked(&self, device: DeviceId) -> Option<u32> {
        self.devices.get(&device).and_then(|d| d.last_acked)
    }

    /// Registers a report seq (seqs are strictly increasing per device).
    pub fn accept(&mut self, device: DeviceId, seq: u32) -> Verdict {
        let d = self.devices.entry(device).or_default();
        d.received += 1;
        if d.last_acked.is_some_and(|last| seq <= last) {
            d.duplicates += 1;
            return Verdict::Duplicate;
        }
        d.last_acked = Some(seq);
        Verdict::New
    }

    /// Counts a report dropped because fusion lagged.
    pub fn dropped(&mut self, device: DeviceId) {
        self.devices.entry(device).or_default().dropped += 1;
    }

    /// All acks (for persistence).
    pub fn acks(&self) -> BTreeMap<DeviceId, u32> {
        self.devices
            .iter()
            .filter_map(|(d, l)| l.last_acked.map(|s| (*d, s)))
            .collect()
    }

    /// Counters for snapshots.
    pub fn counters(&self) -> IngestCounters {
        IngestCounters {
            duplicates: self
                .devices
                .iter()
                .map(|(d, l)| (*d, l.duplicates))
                .collect(),
            dropped: self.devices.iter().map(|(d, l)| (*d, l.dropped)).collect(),
            last_acked: self.acks(),
        }
    }

    /// One device's ledger.
    pub fn device(&self, device: DeviceId) -> Option<&DeviceLedger> {
        self.devices.get(&device)
    }
}

/// What a connection task needs.
#[derive(Clone)]
pub(crate) struct IngestCtx {
    pub keys: Arc<BTreeMap<DeviceId, DeviceKey>>,
    pub ledger: Arc<Mutex<Ledger>>,
    pub clock: protocol::time::SharedClock,
    /// Reports (bounded, try_send; overflow dropped and counted).
    pub reports: mpsc::Sender<Input>,
    /// Control events (bounded, awaited: only the sending connection waits).
    pub control: mpsc::Sender<Input>,
}

fn lock(ledger: &Mutex<Ledger>) -> std::sync::MutexGuard<'_, Ledger> {
    // A panic while holding the ledger cannot leave it inconsistent (plain counters).
    ledger.lock().unwrap_or_else(|e| e.into_inner())
}

/// Serves one link until it closes: handshake, then reports/health in, acks out.
pub(crate) async fn serve_connection(ctx: IngestCtx, link: Link) {
    let peer = link.peer().to_string();
    let ledger = ctx.ledger.clone();
    let resume = move |d: DeviceId| lock(&ledger).last_acked(d);
    let (hello, session) = match host_handshake(link, &*ctx.keys, resume, &ctx.clock).await {
        Ok(ok) => ok,
        Err(e) => {
            let device = match &e {
                SessionError::UnknownDevice { device } | SessionError::BadProof { device } => {
                    Some(*device)
                }
                _ => None,
            };
            let _ = ctx
                .control
                .send(Input::Refused {
                    device,
                    peer: peer.clone(),
                    reason: e.to_string(),
                    host_time_us: ctx.clock.now_us(),
                })
                .await;
            return;
        }
    };
    let device = session.device;
    tracing::info!(device, peer = %peer, "device connected");
    let _ = ctx
        .control
        .send(Input::Connected {
            device,
            transport: peer.clone(),
            hello: Box::new(hello),
            host_time_us: ctx.clock.now_us(),
        })
        .await;
    let (mut tx, mut rx) = (session.tx, session.rx);
    loop {
        let msg = match rx.recv().await {
            Ok(m) => m,
            Err(e) if e.is_frame_rejection() => {
                tracing::debug!(device, error = %e, "frame rejected");
                continue;
            }
            Err(e) => {
                tracing::info!(device, error = %e, "session ended");
                break;
            }
        };
        let now = ctx.clock.now_us();
        match msg {
            Message::FrameReport(report) => {
                let seq = report.seq;
                let verdict = lock(&ctx.ledger).accept(device, seq);
                if verdict == Verdict::New {
                    let input = Input::Report {
                        device,
                        report: Box::new(report),
                        recv_time_us: now,
                    };
                    if ctx.reports.try_send(input).is_err() {
                        lock(&ctx.ledger).dropped(device);
                    }
                }
                let ack_seq = lock(&ctx.ledger).last_acked(device).unwrap_or(seq);
                let host_time_us = ctx.clock.now_us();
                if let Err(e) = tx
                    .send(&Message::Ack(Ack {
                        seq: ack_seq,
                        host_time_us,
                    }))
                    .await
                {
                    tracing::info!(device, error = %e, "ack failed, closing");
                    break;
                }
            }
            Message::Health(health) => {
                let _ = ctx
                    .control
                    .send(Input::Health {
                        device,
                        health: Box::new(health),
                        recv_time_us: now,
                    })
                    .await;
            }
            Message::Bye(bye) => {
                tracing::info!(device, reason = %bye.reason, "device said bye");
                break;
            }
            other => tracing::debug!(device, ?other, "ignoring unexpected message"),
        }
    }
    let _ = ctx
        .control
        .send(Input::Disconnected {
            device,
            host_time_us: ctx.clock.now_us(),
        })
        .await;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dedup_and_resume() {
        let mut l = Ledger::new(BTreeMap::from([(2, 10)]));
        assert_eq!(l.accept(2, 9), Verdict::Duplicate);
        assert_eq!(l.accept(2, 10), Verdict::Duplicate);
        assert_eq!(l.accept(2, 11), Verdict::New);
        assert_eq!(l.accept(5, 0), Verdict::New);
        assert_eq!(l.accept(5, 0), Verdict::Duplicate);
        assert_eq!(l.last_acked(2), Some(11));
        assert_eq!(l.counters().duplicates[&2], 2);
    }
}
