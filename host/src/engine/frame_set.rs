//! Stage 1 of fusion: frame sets. Reports wait in `pending`, sorted by capture time on the
//! host clock; a frame set is the reports of (at most) one frame per camera within one
//! frame period, closed as soon as every camera due in it has reported, or after a bounded
//! wait. Cameras are free-running: the views of a set are *not* one instant, and later stages
//! place each measurement at its own capture time (see `objects.rs`).

use super::{Engine, FRAME_SET_WAIT_US, STARTUP_WAIT_US};
use crate::snapshot::LinkState;
use protocol::FrameReport;
use std::collections::HashSet;

/// Longest frame-set span, µs: a camera slower than 2 fps is fused in sets of its own pace
/// (its frames still join tracks, through the tracker's out-of-sequence update if late).
const MAX_SET_SPAN_US: u64 = 500_000;

/// One report waiting for its frame set.
#[derive(Debug, Clone)]
pub(super) struct Pending {
    pub device: u16,
    pub report: FrameReport,
    /// Capture time on the host clock, µs.
    pub aligned_us: u64,
    /// Host time the report arrived, µs.
    pub recv_us: u64,
}

/// A closed frame set: at most one report per camera.
#[derive(Debug, Clone)]
pub(super) struct FrameSet {
    pub reports: Vec<Pending>,
    /// The set's reference instant (its newest capture), host clock µs: fixes are brought to
    /// it and the tracker is updated at it.
    pub instant_us: u64,
    /// Reports of the set in total (a camera's second frame in one span is kept for the
    /// next set and not counted here).
    pub size: usize,
}

/// When a camera captures: its newest capture (host-aligned) and its frame period. An IR
/// camera at 2 fps beside an RGB camera at 4 fps is not in every frame set; without this the
/// sets it skips waited the full FRAME_SET_WAIT_US for it.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Cadence {
    last_capture_us: Option<u64>,
    period_us: Option<f64>,
}

impl Cadence {
    /// Notes a capture at `aligned_us`; out-of-order and repeated captures are ignored.
    pub fn observe(&mut self, aligned_us: u64) {
        if let Some(last) = self.last_capture_us {
            if aligned_us <= last {
                return;
            }
            let dt = (aligned_us - last) as f64;
            if dt < 2e6 {
                // Follows a faster rate quickly, a dropped frame (a double gap) slowly.
                self.period_us = Some(match self.period_us {
                    None => dt,
                    Some(p) if dt < p => 0.5 * p + 0.5 * dt,
                    Some(p) => 0.95 * p + 0.05 * dt,
                });
            }
        }
        self.last_capture_us = Some(aligned_us);
    }

    /// The learnt frame period, µs.
    pub fn period_us(&self) -> Option<f64> {
        self.period_us
    }

    /// Whether a frame of this camera is due in the set starting at `t0_us` and spanning
    /// `span_us`. Unknown cadence: due (the set waits, as before).
    pub fn due_in(&self, t0_us: u64, span_us: u64) -> bool {
        match (self.last_capture_us, self.period_us) {
            (Some(last), Some(p)) => {
                let next = last as f64 + p;
                next <= (t0_us + span_us) as f64 + 0.25 * p
            }
            _ => true,
        }
    }
}

impl Engine {
    /// Cameras active now: connected boxes' cameras that reported in the last second, and the
    /// cameras of a box that said Hello and has not reported yet (for `STARTUP_WAIT_US`).
    fn active_cameras(&self, now_us: u64) -> HashSet<(u16, u8)> {
        let mut active = HashSet::new();
        for (d, rt) in &self.devices {
            if rt.link != LinkState::Connected {
                continue;
            }
            // Without the start-up rule the first sets closed with the first box alone, and
            // its single-view fixes of a long machine started duplicate tracks. Once a box
            // reports, only the cameras that report count (a dead camera must not hold sets).
            let starting = rt.hello_us.is_some_and(|h| {
                now_us.saturating_sub(h) < STARTUP_WAIT_US
                    && rt.last_report_us.iter().all(|t| t.is_none_or(|t| t < h))
            });
            for (k, t) in rt.last_report_us.iter().enumerate() {
                if starting || t.is_some_and(|t| now_us.saturating_sub(t) < 1_000_000) {
                    active.insert((*d, k as u8));
                }
            }
        }
        active
    }

    /// Span of a frame set: one frame period of the slowest active RGB (object) camera, so
    /// each of them gives one frame per set whatever its phase, at least the configured match
    /// window. IR cameras do not widen it: heat is static, and a 2 fps thermal camera would
    /// otherwise make every object set 450 ms wide; an IR frame joins the set it falls in.
    pub(super) fn set_span_us(&self) -> u64 {
        let window_us = self.settings.match_window_ms * 1000;
        let slowest = self
            .devices
            .values()
            .filter(|rt| rt.link == LinkState::Connected)
            .filter_map(|rt| rt.cadence[protocol::CameraKind::Rgb as usize].period_us())
            .fold(0.0f64, f64::max);
        // 0.9 of the period: jitter must not put two frames of one camera into one set.
        ((0.9 * slowest) as u64).clamp(window_us, MAX_SET_SPAN_US.max(window_us))
    }

    /// Takes the oldest frame set off `pending` if it is complete or has waited long enough.
    pub(super) fn take_frame_set(&mut self, now_us: u64) -> Option<FrameSet> {
        let first = self.pending.front()?;
        let t0 = first.aligned_us;
        let span_us = self.set_span_us();
        let active = self.active_cameras(now_us);
        let mut in_set: HashSet<(u16, u8)> = HashSet::new();
        let mut end = 0;
        for p in self.pending.iter() {
            if p.aligned_us > t0 + span_us {
                break;
            }
            in_set.insert((p.device, p.report.camera as u8));
            end += 1;
        }
        // A camera missing from the set has moved on when it already has a later report
        // pending (it dropped or skipped this frame): the set need not wait for it.
        let moved_on = |k: &(u16, u8)| {
            self.pending
                .iter()
                .skip(end)
                .any(|p| (p.device, p.report.camera as u8) == *k)
        };
        // A camera whose next frame falls after the set is not expected in it.
        let due = |k: &(u16, u8)| {
            self.devices
                .get(&k.0)
                .and_then(|rt| rt.cadence.get(k.1 as usize))
                .is_none_or(|c| c.due_in(t0, span_us))
        };
        let complete = active
            .iter()
            .all(|k| in_set.contains(k) || moved_on(k) || !due(k));
        // Reports reach the host after capture by the box's processing and link latency,
        // which varies per box: the wait counts from the first report's arrival, never from
        // its capture time (that closed every set with one report).
        let first_recv_us = self
            .pending
            .iter()
            .take(end)
            .map(|p| p.recv_us)
            .min()
            .unwrap_or(now_us);
        let waited_out = now_us >= first_recv_us + (2 * span_us).max(FRAME_SET_WAIT_US);
        if !(complete || waited_out) {
            return None;
        }
        // One frame per camera: a camera's second frame in the span waits for the next set.
        let mut taken: HashSet<(u16, u8)> = HashSet::new();
        let mut reports = Vec::with_capacity(end);
        let mut kept = Vec::new();
        for p in self.pending.drain(..end) {
            if taken.insert((p.device, p.report.camera as u8)) {
                reports.push(p);
            } else {
                kept.push(p);
            }
        }
        for p in kept.into_iter().rev() {
            self.pending.push_front(p);
        }
        let instant_us = reports.iter().map(|p| p.aligned_us).max().unwrap_or(t0);
        let size = reports.len();
        Some(FrameSet {
            reports,
            instant_us,
            size,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::Cadence;

    #[test]
    fn a_camera_at_half_the_rate_is_due_only_in_its_own_sets() {
        let mut ir = Cadence::default();
        assert!(ir.due_in(0, 40_000), "unknown cadence must wait");
        for k in 0..4u64 {
            ir.observe(k * 500_000);
        }
        // Last capture at 1.5 s: the RGB set at 1.75 s has no IR frame, the one at 2.0 s has.
        assert!(!ir.due_in(1_750_000, 40_000));
        assert!(ir.due_in(2_000_000, 40_000));
        // A dropped frame does not make the camera look slower at once.
        ir.observe(2_500_000);
        assert!(ir.due_in(3_000_000, 40_000));
    }
}
