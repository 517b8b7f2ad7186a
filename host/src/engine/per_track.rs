//! Stage 6 of fusion: what each track means after the tracker update — a machine's operating
//! state, activity for the CO2 ledger (worker-seconds, machine operating seconds), zones and
//! the track history.
//!
//! Activity is booked per track up to the instant it was last credited: nothing accrues
//! while a track is `lost`; when a lost track is re-acquired, the gap is booked then (an
//! occlusion costs nothing), and a track that dies lost books nothing for its gap (a ghost
//! adds nothing).

use super::{Engine, ENGINE_HEAT_HOLD_US};
use crate::snapshot::{ObjectKind, OperatingState, ZoneEventKind};
use nalgebra::Vector3;

/// Longest span one credit may book, µs: a re-acquisition after the full coasting timeout is
/// still booked, a clock step is not.
const MAX_CREDIT_US: u64 = 10_000_000;
/// Longest tentative span credited when a track is confirmed, µs.
const MAX_TENTATIVE_CREDIT_US: u64 = 5_000_000;

/// A machine's displacement speed compares the mean position of its last
/// `MOTION_RECENT_US` with the mean of the same span `MOTION_WINDOW_US` back, µs.
const MOTION_WINDOW_US: u64 = 3_000_000;
const MOTION_RECENT_US: u64 = 1_000_000;

/// Seconds of operation to book for one step of `credit_s`. A step that is operating without
/// evidence (only by the engine-heat hold, or moving for a single set) is kept in
/// `pending`: booked with the next step that has evidence, dropped when the machine is found
/// stopped. So an engine switched off is booked up to its last sighting, not for the hold
/// after it (about a second per stop: 3–9 % of a machine's time in a scenario with a few).
fn book_operating_s(pending: &mut f64, operating: bool, evidence: bool, credit_s: f64) -> f64 {
    if !operating {
        *pending = 0.0;
        return 0.0;
    }
    if evidence {
        std::mem::take(pending) + credit_s
    } else {
        *pending += credit_s;
        0.0
    }
}

/// What the per-track stage reads of a track.
struct Row {
    id: u64,
    class: String,
    position_m: Vector3<f64>,
    velocity_m_s: Vector3<f64>,
    confirmed: bool,
    first_seen_us: u64,
    lost: bool,
}

impl Engine {
    /// Seconds of activity to book for track `id` at `t_us` (0 while lost or for a late set).
    fn credit_s(&mut self, row: &Row, t_us: u64) -> f64 {
        if !row.confirmed || row.lost {
            return 0.0;
        }
        // The object was there while its track was tentative: once confirmed, that span
        // counts too (else every track start loses `confirm_hits` frames of activity).
        let from_us = *self.credited_until_us.entry(row.id).or_insert_with(|| {
            row.first_seen_us
                .max(t_us.saturating_sub(MAX_TENTATIVE_CREDIT_US))
        });
        // Activity counts from the host's start (`Activity::since_us`): after a restart the
        // boxes resend what they captured while it was down, and that time is not in the
        // span this host reports on.
        let from_us = from_us.max(self.started_us);
        if t_us <= from_us {
            return 0.0;
        }
        self.credited_until_us.insert(row.id, t_us);
        (t_us - from_us).min(MAX_CREDIT_US) as f64 / 1e6
    }

    /// A machine's operating state at `t_us`: moving, or engine heat seen on it recently.
    fn operating_state(&mut self, row: &Row, t_us: u64) -> OperatingState {
        let prev = self.operating.get(&row.id).copied().unwrap_or_default();
        let pos = row.position_m;
        let r = self.settings.engine_heat_radius_m;
        let engine_heat = self.recent_heat.iter().any(|(ray, fix)| match fix {
            Some(p) => (p.xy() - pos.xy()).norm() <= r,
            None => ray.distance_to(&(pos + Vector3::new(0.0, 0.0, 1.0))) <= r,
        });
        if engine_heat && !row.lost {
            self.engine_heat_us.insert(row.id, t_us);
        }
        // A running engine is not seen in every frame set (IR runs slower than RGB, a view
        // may miss it): it counts as hot for ENGINE_HEAT_HOLD_US after it was seen.
        let engine_hot = self
            .engine_heat_us
            .get(&row.id)
            .is_some_and(|&seen| t_us.saturating_sub(seen) <= ENGINE_HEAT_HOLD_US);
        // A lost machine is not observed: its velocity is an extrapolation and the heat near
        // its last fix is not its engine, so it keeps the state it was last seen in.
        let state = if row.lost {
            prev
        } else {
            // Both must say so: the displacement lags a stop by a second or two, the
            // tracker's velocity scatters while parked.
            let velocity = row.velocity_m_s.xy().norm();
            // Without seconds of history (a new track, one back after a gap) the velocity
            // alone scatters too much: the machine keeps the state it had.
            let moving = match self.displacement_speed(row.id, t_us, pos) {
                Some(d) => d.min(velocity) > self.settings.machine_moving_m_per_s,
                None => prev.moving,
            };
            OperatingState { moving, engine_hot }
        };
        if self.debug_fixes && state != prev {
            eprintln!(
                "OPER t={t_us} track {} {} moving={} engine_hot={} lost={} speed={:.2} at [{:.2},{:.2}]",
                row.id,
                row.class,
                state.moving,
                state.engine_hot,
                row.lost,
                row.velocity_m_s.xy().norm(),
                pos.x,
                pos.y
            );
        }
        self.operating.insert(row.id, state);
        state
    }

    /// Operating seconds to book for a machine at `t_us`, given its state, whether it was
    /// moving at the previous set, and the span `credit_s` its activity advanced by (see
    /// [`book_operating_s`]). Evidence is engine heat seen in this set, or motion in this set
    /// and the one before: a machine that stops reads "moving" for a set or two more while
    /// its displacement window still holds the drive (calm's excavator, realistic's truck),
    /// and a single such set must not book the seconds held since its engine was last seen.
    fn operating_credit_s(
        &mut self,
        row: &Row,
        state: OperatingState,
        was_moving: bool,
        credit_s: f64,
        t_us: u64,
    ) -> f64 {
        let heat_now = self.engine_heat_us.get(&row.id) == Some(&t_us);
        let evidence = heat_now || (state.moving && was_moving);
        let pending = self.pending_operating_s.entry(row.id).or_insert(0.0);
        book_operating_s(pending, state.operating(), evidence, credit_s)
    }

    /// A machine's ground speed from its displacement: the mean position of its last second
    /// against the mean of two to three seconds before, m/s; `None` until the track has that
    /// much history. The tracker's velocity of a parked 7 m truck, whose fixes scatter by
    /// decimetres between view subsets, read 0.3–1 m/s and booked an engine-off truck as
    /// operating; averaged positions over seconds do not scatter like that.
    fn displacement_speed(&mut self, id: u64, t_us: u64, pos: Vector3<f64>) -> Option<f64> {
        let h = self.recent_positions.entry(id).or_default();
        if h.back().is_none_or(|&(t, _)| t < t_us) {
            h.push_back((t_us, pos.xy()));
        }
        while h.front().is_some_and(|&(t, _)| t + MOTION_WINDOW_US < t_us) {
            h.pop_front();
        }
        let mean = |from_us: u64, to_us: u64| {
            let (mut n, mut t, mut p) = (0.0, 0.0, nalgebra::Vector2::zeros());
            for &(ti, pi) in h.iter().filter(|(ti, _)| (from_us..=to_us).contains(ti)) {
                n += 1.0;
                t += ti as f64;
                p += pi;
            }
            (n > 0.0).then(|| (t / n, p / n))
        };
        let (t1, p1) = mean(t_us.saturating_sub(MOTION_RECENT_US), t_us)?;
        let (t0, p0) = mean(
            t_us.saturating_sub(MOTION_WINDOW_US),
            t_us.saturating_sub(MOTION_WINDOW_US - MOTION_RECENT_US),
        )?;
        let dt_s = (t1 - t0) / 1e6;
        (dt_s >= 1.0).then(|| (p1 - p0).norm() / dt_s)
    }

    /// Operating states, activity, zones and history of every track at `t_us`.
    pub(super) fn update_per_track(&mut self, t_us: u64) {
        let rows: Vec<Row> = self
            .tracker
            .tracks
            .iter()
            .map(|t| Row {
                id: t.id,
                class: t.class.clone(),
                position_m: t.position(),
                velocity_m_s: t.velocity(),
                confirmed: t.confirmed,
                first_seen_us: t.first_seen_us,
                lost: self.is_lost(t.last_seen_us, t_us),
            })
            .collect();
        for row in rows {
            let kind = self.kind_of(&row.class);
            let credit_s = self.credit_s(&row, t_us);
            if kind == ObjectKind::Machine {
                let was_moving = self.operating.get(&row.id).is_some_and(|s| s.moving);
                let state = self.operating_state(&row, t_us);
                let booked = self.operating_credit_s(&row, state, was_moving, credit_s, t_us);
                if booked > 0.0 {
                    *self
                        .activity
                        .machine_operating_seconds
                        .entry(row.class.clone())
                        .or_insert(0.0) += booked;
                }
            }
            if kind == ObjectKind::Worker {
                self.activity.worker_seconds += credit_s;
            }
            if !row.confirmed {
                continue;
            }
            let pos = row.position_m;
            let (events, alerts) =
                self.zones
                    .observe(t_us, row.id, &row.class, kind, [pos.x, pos.y, pos.z]);
            self.push_events(events);
            for (k, key, msg, track, p) in alerts {
                self.raise(t_us, k, key, msg, None, Some(track), Some(p), None);
            }
            let due = self.history_due_us.get(&row.id).copied().unwrap_or(0);
            if t_us >= due {
                self.history_due_us
                    .insert(row.id, t_us + (self.settings.history_period_s * 1e6) as u64);
                if let Some(v) = self.track_view(row.id, None) {
                    self.unsaved_history.push(v);
                }
            }
        }
        self.rearm_zone_alerts();
    }

    /// Zone alerts are re-armed once the track has left the zone.
    fn rearm_zone_alerts(&mut self) {
        let inside_keys: Vec<String> = self
            .active_alert_keys
            .iter()
            .filter(|k| k.starts_with("zone:"))
            .cloned()
            .collect();
        for k in inside_keys {
            let still = self
                .zone_events
                .iter()
                .rev()
                .find(|e| k == format!("zone:{}:{}", e.zone, e.track_id))
                .is_none_or(|e| e.kind != ZoneEventKind::Exit);
            if !still {
                self.active_alert_keys.remove(&k);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::book_operating_s;

    #[test]
    fn the_heat_hold_is_booked_only_when_evidence_comes_back() {
        // Heat seen, then two frame sets without it (a missed IR view), then seen again:
        // everything is booked, the gap with the next sighting.
        let mut pending = 0.0;
        let steps = [(true, true), (true, false), (true, false), (true, true)];
        let booked: Vec<f64> = steps
            .iter()
            .map(|&(op, ev)| book_operating_s(&mut pending, op, ev, 0.25))
            .collect();
        assert_eq!(booked, vec![0.25, 0.0, 0.0, 0.75]);
        assert_eq!(pending, 0.0);
        // Engine off: heat last seen, the hold runs out, the machine is found stopped; the
        // hold's seconds are not booked.
        let steps = [(true, true), (true, false), (true, false), (false, false)];
        let total: f64 = steps
            .iter()
            .map(|&(op, ev)| book_operating_s(&mut pending, op, ev, 0.25))
            .sum();
        assert_eq!(total, 0.25);
        assert_eq!(pending, 0.0);
    }
}
