//! Heat sources in 3D (S1 §2.4.2): heat-spot centroids triangulated across IR views are
//! merged into sources by distance; over-temperature alerts carry position and temperature
//! and are raised once per source (de-duplicated by source id). A source is only reported
//! once it persisted (`MIN_FIXES` fixes over `MIN_SPAN_S`): a wrong pairing of two warm
//! spots in a crowd triangulates a ghost that never repeats, and dies as a candidate.

use crate::snapshot::HeatSourceView;
use nalgebra::Vector3;

/// Fixes a source needs before it is reported (and may alert).
const MIN_FIXES: u32 = 3;
/// Time those fixes must span, seconds.
const MIN_SPAN_S: f64 = 1.0;
/// Time they must span when each was triangulated from ≥ 3 IR views, seconds. Three rays
/// that meet are a geometric check two cannot be (a wrong pairing of two warm spots always
/// triangulates somewhere), so the wait for persistence can be shorter: three consecutive
/// frames at 5 fps. This is most of an over-temperature alert's delay.
const MIN_SPAN_MULTI_VIEW_S: f64 = 0.4;
/// Views a fix needs to count towards [`MIN_SPAN_MULTI_VIEW_S`].
const MULTI_VIEW: u32 = 3;
/// A candidate (not yet established) source is forgotten this long after its last fix, s.
const CANDIDATE_FORGET_S: f64 = 3.0;
/// Fixes a source keeps for its position (the newest), so a source follows a slow drift.
const KEPT_FIXES: usize = 128;
/// Fixes farther than this many robust σ (per axis, about the weighted median) from the
/// source's median do not enter its position: a wrong pairing of a hot spot with another
/// warm spot in a different view triangulates decimetres off, and a mean of every fix
/// carried each such fix into the source (seen in calm: 6 cm off with 0.5 cm of noise).
const OUTLIER_SIGMAS: f64 = 3.0;
/// A source whose older and newer fixes (weighted medians of each half) are farther apart
/// than this, horizontally, is moving: a machine's engine carried across the site while its
/// track was away (seen on faults after a host restart: an excavator's engine became a
/// chain of "sources" 1.8 m apart, each alerting), not hot equipment, metres.
const MAX_DRIFT_M: f64 = 0.25;

/// One heat source.
#[derive(Debug, Clone)]
struct Source {
    id: u64,
    /// The newest fixes: (point, inverse-variance weight).
    kept: std::collections::VecDeque<(Vector3<f64>, f64)>,
    /// Robust position from `kept`.
    position_m: Vector3<f64>,
    peak_c: f64,
    mean_c: f64,
    views: u32,
    fixes: u32,
    /// Fixes from ≥ [`MULTI_VIEW`] views, and the first and last instants of them.
    multi_view: (u32, u64, u64),
    first_seen_us: u64,
    last_seen_us: u64,
    alerted: bool,
    /// Once established, a source stays so (its later fixes may scatter more).
    settled: bool,
}

/// The heat map of the site.
#[derive(Debug, Clone, Default)]
pub struct HeatMap {
    sources: Vec<Source>,
    next_id: u64,
    pub merge_radius_m: f64,
    pub over_temperature_c: f64,
    /// Sources not seen for this long are forgotten, seconds.
    pub forget_after_s: f64,
}

/// An over-temperature alert to raise: (source id, position, peak temperature °C).
pub type HeatAlert = (u64, [f64; 3], f64);

impl Source {
    /// Persisted long enough, in one place, to be a real source.
    fn established(&self) -> bool {
        let span_s = |from_us: u64, to_us: u64| to_us.saturating_sub(from_us) as f64 / 1e6;
        let (multi, multi_from_us, multi_to_us) = self.multi_view;
        self.settled
            || ((self.fixes >= MIN_FIXES
                && span_s(self.first_seen_us, self.last_seen_us) >= MIN_SPAN_S
                || multi >= MIN_FIXES
                    && span_s(multi_from_us, multi_to_us) >= MIN_SPAN_MULTI_VIEW_S)
                && self.stationary())
    }

    /// Whether the older and the newer half of the kept fixes agree on where the source is
    /// (within [`MAX_DRIFT_M`] horizontally).
    fn stationary(&self) -> bool {
        let n = self.kept.len();
        if n < 2 {
            return true;
        }
        let median_xy = |part: &mut dyn Iterator<Item = &(Vector3<f64>, f64)>| {
            let part: Vec<&(Vector3<f64>, f64)> = part.collect();
            let mut m = [0.0; 2];
            for (axis, m) in m.iter_mut().enumerate() {
                let mut v: Vec<(f64, f64)> = part.iter().map(|(p, w)| (p[axis], *w)).collect();
                *m = weighted_median(&mut v);
            }
            m
        };
        let old = median_xy(&mut self.kept.iter().take(n / 2));
        let new = median_xy(&mut self.kept.iter().skip(n / 2));
        (old[0] - new[0]).hypot(old[1] - new[1]) <= MAX_DRIFT_M
    }
}

impl HeatMap {
    /// An empty heat map.
    pub fn new(merge_radius_m: f64, over_temperature_c: f64) -> Self {
        Self {
            sources: Vec::new(),
            next_id: 1,
            merge_radius_m,
            over_temperature_c,
            forget_after_s: 600.0,
        }
    }

    /// Adds a triangulated fix with its temperatures and inverse-variance weight; returns
    /// the source id and an alert when the source first crosses the threshold. With
    /// `may_alert` false (a machine stands near: the heat may be its engine) the alert waits
    /// for a fix without one.
    // Each argument is one value of the fix as the heat stage has it; a struct would only
    // be built to be taken apart here.
    #[allow(clippy::too_many_arguments)]
    pub fn add_fix(
        &mut self,
        time_us: u64,
        point_m: Vector3<f64>,
        weight: f64,
        peak_c: f64,
        mean_c: f64,
        views: u32,
        may_alert: bool,
    ) -> (u64, Option<HeatAlert>) {
        let w = weight.max(1e-12);
        let best = self
            .sources
            .iter()
            .enumerate()
            .map(|(i, s)| (i, (s.position_m - point_m).norm()))
            .filter(|(_, d)| *d <= self.merge_radius_m)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, _)| i);
        let i = match best {
            Some(i) => i,
            None => {
                let id = self.next_id.max(1);
                self.next_id = id + 1;
                self.sources.push(Source {
                    id,
                    kept: std::collections::VecDeque::new(),
                    position_m: point_m,
                    peak_c,
                    mean_c,
                    views,
                    fixes: 0,
                    multi_view: (0, time_us, time_us),
                    first_seen_us: time_us,
                    last_seen_us: time_us,
                    alerted: false,
                    settled: false,
                });
                self.sources.len() - 1
            }
        };
        let s = &mut self.sources[i];
        s.kept.push_back((point_m, w));
        while s.kept.len() > KEPT_FIXES {
            s.kept.pop_front();
        }
        s.position_m = robust_position(&s.kept);
        s.fixes += 1;
        s.views = views;
        if views >= MULTI_VIEW {
            let (n, from_us, to_us) = s.multi_view;
            s.multi_view = if n == 0 {
                (1, time_us, time_us)
            } else {
                (n + 1, from_us.min(time_us), to_us.max(time_us))
            };
        }
        // A late fix (an old report after an outage) must not rewind the source's age.
        s.last_seen_us = s.last_seen_us.max(time_us);
        s.first_seen_us = s.first_seen_us.min(time_us);
        // Temperatures follow the latest readings (smoothed), peak keeps its maximum decay-free.
        s.peak_c = if s.fixes == 1 {
            peak_c
        } else {
            0.8 * s.peak_c + 0.2 * peak_c
        };
        s.mean_c = if s.fixes == 1 {
            mean_c
        } else {
            0.8 * s.mean_c + 0.2 * mean_c
        };
        s.settled = s.established();
        let mut alert = None;
        if may_alert && !s.alerted && s.peak_c >= self.over_temperature_c && s.established() {
            s.alerted = true;
            let p = s.position_m;
            alert = Some((s.id, [p.x, p.y, p.z], s.peak_c));
        } else if s.alerted && s.peak_c < self.over_temperature_c - 5.0 {
            // Hysteresis: the alert may be raised again after it cooled down clearly.
            s.alerted = false;
        }
        (s.id, alert)
    }

    /// Forgets every source within `radius_m` (horizontally) of one of `points` and below
    /// `height_m` above it: warmth that turned out to belong to a machine or a body (a
    /// parked machine's engine became a "source" while the machine was not tracked).
    pub fn forget_near(&mut self, points: &[Vector3<f64>], radius_m: f64, height_m: f64) {
        self.sources.retain(|s| {
            !points.iter().any(|p| {
                (s.position_m.xy() - p.xy()).norm() <= radius_m && s.position_m.z <= p.z + height_m
            })
        });
    }

    /// Forgets sources not seen for `forget_after_s`.
    pub fn expire(&mut self, now_us: u64) {
        let limit = (self.forget_after_s * 1e6) as u64;
        let candidate = (CANDIDATE_FORGET_S * 1e6) as u64;
        self.sources.retain(|s| {
            let age = now_us.saturating_sub(s.last_seen_us);
            age <= if s.established() { limit } else { candidate }
        });
    }

    /// The established sources.
    pub fn views(&self) -> Vec<HeatSourceView> {
        self.sources
            .iter()
            .filter(|s| s.established())
            .map(|s| {
                let p = s.position_m;
                HeatSourceView {
                    id: s.id,
                    position_m: [p.x, p.y, p.z],
                    peak_temperature_c: s.peak_c,
                    mean_temperature_c: s.mean_c,
                    views: s.views,
                    fixes: s.fixes,
                    first_seen_us: s.first_seen_us,
                    last_seen_us: s.last_seen_us,
                    over_temperature: s.peak_c >= self.over_temperature_c,
                }
            })
            .collect()
    }
}

/// Weighted median of `values` (value, weight).
fn weighted_median(values: &mut [(f64, f64)]) -> f64 {
    values.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = values.iter().map(|v| v.1).sum();
    let mut acc = 0.0;
    for (v, w) in values.iter() {
        acc += w;
        if acc >= total / 2.0 {
            return *v;
        }
    }
    values.last().map_or(0.0, |v| v.0)
}

/// Inverse-variance weighted mean of the fixes within `OUTLIER_SIGMAS` robust σ (1.4826 ×
/// the median absolute deviation, per axis, at least 5 mm) of their weighted median.
fn robust_position(fixes: &std::collections::VecDeque<(Vector3<f64>, f64)>) -> Vector3<f64> {
    let mut median = Vector3::zeros();
    let mut sigma = Vector3::zeros();
    for axis in 0..3 {
        let mut v: Vec<(f64, f64)> = fixes.iter().map(|(p, w)| (p[axis], *w)).collect();
        let m = weighted_median(&mut v);
        let mut dev: Vec<(f64, f64)> = fixes
            .iter()
            .map(|(p, w)| ((p[axis] - m).abs(), *w))
            .collect();
        median[axis] = m;
        sigma[axis] = (1.4826 * weighted_median(&mut dev)).max(0.005);
    }
    let (mut sum, mut weight) = (Vector3::zeros(), 0.0);
    for (p, w) in fixes {
        let inlier = (0..3).all(|a| (p[a] - median[a]).abs() <= OUTLIER_SIGMAS * sigma[a]);
        if inlier {
            sum += p * *w;
            weight += w;
        }
    }
    if weight > 0.0 {
        sum / weight
    } else {
        median
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_alert_while_a_machine_stands_near_and_one_when_clear() {
        let mut h = HeatMap::new(1.0, 80.0);
        let p = Vector3::new(3.0, 2.0, 1.5);
        let mut alerts = 0;
        for k in 0..10u64 {
            let (_, a) = h.add_fix(k * 500_000, p, 1.0, 95.0, 70.0, 2, false);
            alerts += a.is_some() as u32;
        }
        assert_eq!(alerts, 0, "alerted with a machine near");
        let (_, a) = h.add_fix(10 * 500_000, p, 1.0, 95.0, 70.0, 2, true);
        assert!(a.is_some(), "no alert once clear");
    }

    #[test]
    fn a_moving_engine_is_no_source_and_never_alerts() {
        let mut h = HeatMap::new(1.0, 80.0);
        // An engine carried at 1 m/s, fixed 5 times a second for 6 s, with no track near.
        for k in 0..30u64 {
            let p = Vector3::new(5.0 + 0.2 * k as f64, 26.0, 1.8);
            let (_, a) = h.add_fix(k * 200_000, p, 1.0, 85.0, 70.0, 2, true);
            assert!(a.is_none(), "alert at fix {k}");
        }
        assert!(h.views().is_empty(), "reported {:?}", h.views());
        // The same engine parked: a source (the machine rule, not this one, holds it back).
        for k in 30..40u64 {
            h.add_fix(
                k * 200_000,
                Vector3::new(11.0, 26.0, 1.8),
                1.0,
                85.0,
                70.0,
                2,
                true,
            );
        }
        assert_eq!(h.views().len(), 1);
    }

    #[test]
    fn wrong_pairings_do_not_move_a_source() {
        let mut h = HeatMap::new(1.0, 80.0);
        let truth = Vector3::new(3.0, 2.0, 1.5);
        for k in 0..40u64 {
            // Every fifth fix is a ghost pairing 0.4 m off, as heavy as a good fix.
            let off = if k % 5 == 4 {
                Vector3::new(0.4, -0.3, 0.2)
            } else {
                Vector3::new(0.004 * ((k % 3) as f64 - 1.0), 0.0, 0.0)
            };
            h.add_fix(k * 200_000, truth + off, 1.0, 95.0, 70.0, 2, true);
        }
        let p = Vector3::from(h.views()[0].position_m);
        assert!((p - truth).norm() < 0.01, "source at {p:?}");
    }

    #[test]
    fn fixes_merge_and_alert_once() {
        let mut h = HeatMap::new(1.0, 80.0);
        let mut alerts = 0;
        for k in 0..10 {
            let (id, a) = h.add_fix(
                k * 500_000,
                Vector3::new(3.0 + 0.01 * k as f64, 2.0, 1.5),
                1.0,
                95.0,
                70.0,
                2,
                true,
            );
            assert_eq!(id, 1);
            alerts += a.is_some() as u32;
        }
        assert_eq!(alerts, 1);
        // A second source is reported once it persisted, never alerts below the threshold.
        for k in 10..14 {
            let (id, a) = h.add_fix(
                k * 500_000,
                Vector3::new(10.0, 2.0, 1.5),
                1.0,
                40.0,
                30.0,
                2,
                true,
            );
            assert_eq!(id, 2);
            assert!(a.is_none());
            assert_eq!(h.views().len(), if k < 12 { 1 } else { 2 }, "after fix {k}");
        }
    }

    #[test]
    fn three_view_fixes_establish_a_source_sooner_than_two_view_ones() {
        // Fixes 0.2 s apart (5 fps): a source from 2-view fixes alerts once they span 1 s
        // (the sixth), one from 3-view fixes once three span 0.4 s (the third).
        let first_alert = |views: u32| {
            let mut h = HeatMap::new(1.0, 80.0);
            (0..10u64).find(|&k| {
                let p = Vector3::new(3.0, 2.0, 1.5);
                h.add_fix(k * 200_000, p, 1.0, 95.0, 70.0, views, true)
                    .1
                    .is_some()
            })
        };
        assert_eq!(first_alert(2), Some(5));
        assert_eq!(first_alert(3), Some(2));
        // Two 3-view fixes among 2-view ones are not three: the 1 s rule decides.
        let mut h = HeatMap::new(1.0, 80.0);
        let views = [3, 2, 3, 2, 2, 2];
        let alerts: Vec<bool> = views
            .iter()
            .enumerate()
            .map(|(k, &v)| {
                let p = Vector3::new(3.0, 2.0, 1.5);
                h.add_fix(k as u64 * 200_000, p, 1.0, 95.0, 70.0, v, true)
                    .1
                    .is_some()
            })
            .collect();
        assert_eq!(alerts, [false, false, false, false, false, true]);
    }

    #[test]
    fn a_ghost_that_never_repeats_is_not_reported_and_is_forgotten() {
        let mut h = HeatMap::new(1.0, 80.0);
        let (_, a) = h.add_fix(0, Vector3::new(5.0, 5.0, 1.0), 1.0, 120.0, 90.0, 2, true);
        assert!(a.is_none(), "a single fix must not alert");
        assert!(h.views().is_empty());
        h.expire(3_100_000);
        assert!(h.sources.is_empty());
    }
}
