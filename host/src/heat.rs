//! Heat sources in 3D (S1 §2.4.2): heat-spot centroids triangulated across IR views are
//! merged into sources by distance; over-temperature alerts carry position and temperature
//! and are raised once per source (de-duplicated by source id). A source is only reported
//! once it persisted (`MIN_FIXES` fixes over `MIN_SPAN_S`): a wrong pairing of two warm
//! spots in a crowd triangulates a ghost that never repeats, and dies as a candidate. An
//! alert may come earlier, from a run of fixes that each several uncontradicted views agree
//! on, standing still and hot in every one of them ([`FastRun`]); the source is reported,
//! and settles, only by the persistence rule.

use crate::snapshot::HeatSourceView;
use nalgebra::Vector3;

/// Fixes a source needs before it is reported (and may alert).
const MIN_FIXES: u32 = 3;
/// Time those fixes must span, seconds.
const MIN_SPAN_S: f64 = 1.0;
/// Time an early alert's run of fixes must span, seconds (three consecutive frames at
/// 5 fps). See [`FastRun`].
const FAST_SPAN_S: f64 = 0.4;
/// Views each fix of an early alert's run needs, none of the others contradicting it.
const FAST_VIEWS: u32 = 3;
/// Largest horizontal distance between any two fixes of an early alert's run, metres: a
/// still source's fixes scatter 1–2 cm; a machine creeping at 0.2 m/s spans this in 0.4 s.
const FAST_MAX_SPREAD_M: f64 = 0.08;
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
    /// The newest run of fixes that may raise an early alert.
    fast: FastRun,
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
    /// Ids whose alert is over (cooled below the hysteresis, or the source forgotten) since
    /// the last [`HeatMap::take_ended_alerts`]: the engine's alert key for each may be raised
    /// again, and does not outlive its source.
    ended_alerts: Vec<u64>,
}

/// An over-temperature alert to raise: (source id, position, peak temperature °C).
pub type HeatAlert = (u64, [f64; 3], f64);

/// The newest unbroken run of a source's fixes that each came from ≥ [`FAST_VIEWS`] IR
/// views with no other IR view contradicting them (a camera that should see the point and
/// shows no spot there), oldest first: (point, peak °C, time µs). Any other fix breaks it.
/// A run of [`MIN_FIXES`] over [`FAST_SPAN_S`], within [`FAST_MAX_SPREAD_M`] of each other
/// and each at or above the threshold, may alert before the 1 s persistence: three
/// uncontradicted rays that agree are a check a two-view pairing (which always triangulates
/// somewhere) cannot give, and the spread bound keeps a moving engine out whatever the
/// source's age. It does not make the source reported or settled (a transient that passes
/// it is forgotten as a candidate).
#[derive(Debug, Clone, Default)]
struct FastRun(Vec<(Vector3<f64>, f64, u64)>);

impl FastRun {
    /// Adds a fix, or breaks the run when the fix does not qualify.
    fn push(&mut self, qualifies: bool, point_m: Vector3<f64>, peak_c: f64, time_us: u64) {
        if !qualifies {
            self.0.clear();
            return;
        }
        // A late fix (older than the run's newest) breaks nothing and joins nothing.
        if self.0.last().is_some_and(|&(_, _, t)| time_us < t) {
            return;
        }
        self.0.push((point_m, peak_c, time_us));
        if self.0.len() > MIN_FIXES as usize {
            self.0.remove(0);
        }
    }

    /// The run's coolest peak, °C, when the run may raise an alert at `threshold_c`.
    fn alert_c(&self, threshold_c: f64) -> Option<f64> {
        let run = &self.0;
        let (first, last) = (run.first()?, run.last()?);
        let qualifies = run.len() >= MIN_FIXES as usize
            && last.2.saturating_sub(first.2) as f64 / 1e6 >= FAST_SPAN_S
            && run.iter().all(|&(_, peak_c, _)| peak_c >= threshold_c)
            && run.iter().all(|(a, _, _)| {
                run.iter()
                    .all(|(b, _, _)| (a.xy() - b.xy()).norm() <= FAST_MAX_SPREAD_M)
            });
        qualifies.then(|| run.iter().map(|r| r.1).fold(f64::INFINITY, f64::min))
    }
}

impl Source {
    /// Persisted long enough, in one place, to be a real source.
    fn established(&self) -> bool {
        self.settled
            || (self.fixes >= MIN_FIXES
                && self.last_seen_us.saturating_sub(self.first_seen_us) as f64 / 1e6 >= MIN_SPAN_S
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
            ended_alerts: Vec::new(),
        }
    }

    /// Adds a triangulated fix with its temperatures and inverse-variance weight; returns
    /// the source id and an alert when the source first crosses the threshold. With
    /// `may_alert` false (a machine stands near: the heat may be its engine) the alert waits
    /// for a fix without one. `uncontradicted`: no IR view outside the fix's own sees its
    /// point inside its image without a spot there (see [`FastRun`]).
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
        uncontradicted: bool,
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
                    fast: FastRun::default(),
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
        s.fast.push(
            views >= FAST_VIEWS && uncontradicted,
            point_m,
            peak_c,
            time_us,
        );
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
        let early_c = s.fast.alert_c(self.over_temperature_c);
        if may_alert
            && !s.alerted
            && (early_c.is_some() || s.peak_c >= self.over_temperature_c && s.established())
        {
            s.alerted = true;
            let p = s.position_m;
            let temp_c = early_c.unwrap_or(s.peak_c);
            alert = Some((s.id, [p.x, p.y, p.z], temp_c));
        } else if s.alerted && s.peak_c < self.over_temperature_c - 5.0 {
            // Hysteresis: the alert may be raised again after it cooled down clearly.
            s.alerted = false;
            self.ended_alerts.push(s.id);
        }
        (s.id, alert)
    }

    /// Forgets every source within `radius_m` (horizontally) of one of `points` and below
    /// `height_m` above it: warmth that turned out to belong to a machine or a body (a
    /// parked machine's engine became a "source" while the machine was not tracked).
    pub fn forget_near(&mut self, points: &[Vector3<f64>], radius_m: f64, height_m: f64) {
        let ended = &mut self.ended_alerts;
        self.sources.retain(|s| {
            let keep = !points.iter().any(|p| {
                (s.position_m.xy() - p.xy()).norm() <= radius_m && s.position_m.z <= p.z + height_m
            });
            if !keep && s.alerted {
                ended.push(s.id);
            }
            keep
        });
    }

    /// Forgets sources not seen for `forget_after_s`.
    pub fn expire(&mut self, now_us: u64) {
        let limit = (self.forget_after_s * 1e6) as u64;
        let candidate = (CANDIDATE_FORGET_S * 1e6) as u64;
        let ended = &mut self.ended_alerts;
        self.sources.retain(|s| {
            let age = now_us.saturating_sub(s.last_seen_us);
            let keep = age <= if s.established() { limit } else { candidate };
            if !keep && s.alerted {
                ended.push(s.id);
            }
            keep
        });
    }

    /// The ids whose alert ended since the last call (see `ended_alerts`).
    pub fn take_ended_alerts(&mut self) -> Vec<u64> {
        std::mem::take(&mut self.ended_alerts)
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
            let (_, a) = h.add_fix(k * 500_000, p, 1.0, 95.0, 70.0, 2, true, false);
            alerts += a.is_some() as u32;
        }
        assert_eq!(alerts, 0, "alerted with a machine near");
        let (_, a) = h.add_fix(10 * 500_000, p, 1.0, 95.0, 70.0, 2, true, true);
        assert!(a.is_some(), "no alert once clear");
    }

    #[test]
    fn a_moving_engine_is_no_source_and_never_alerts() {
        let mut h = HeatMap::new(1.0, 80.0);
        // An engine carried at 1 m/s, fixed 5 times a second for 6 s, with no track near.
        for k in 0..30u64 {
            let p = Vector3::new(5.0 + 0.2 * k as f64, 26.0, 1.8);
            let (_, a) = h.add_fix(k * 200_000, p, 1.0, 85.0, 70.0, 2, true, true);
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
            h.add_fix(k * 200_000, truth + off, 1.0, 95.0, 70.0, 2, true, true);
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
                true,
            );
            assert_eq!(id, 2);
            assert!(a.is_none());
            assert_eq!(h.views().len(), if k < 12 { 1 } else { 2 }, "after fix {k}");
        }
    }

    /// The index of the first fix that alerts, of fixes 0.2 s apart (5 fps) at `point(k)`
    /// with `views(k)` views, peak `peak(k)` °C, uncontradicted; and the heat map after.
    fn first_alert(
        point: impl Fn(u64) -> Vector3<f64>,
        views: impl Fn(u64) -> u32,
        peak: impl Fn(u64) -> f64,
        uncontradicted: bool,
    ) -> (Option<u64>, HeatMap) {
        let mut h = HeatMap::new(1.0, 80.0);
        let k = (0..10u64).find(|&k| {
            let (p, v, c) = (point(k), views(k), peak(k));
            h.add_fix(k * 200_000, p, 1.0, c, 70.0, v, uncontradicted, true)
                .1
                .is_some()
        });
        (k, h)
    }

    #[test]
    fn three_uncontradicted_views_alert_early_but_report_only_by_persistence() {
        let still = |_| Vector3::new(3.0, 2.0, 1.5);
        // Two views: once the fixes span 1 s (the sixth). Three: once three span 0.4 s.
        assert_eq!(first_alert(still, |_| 2, |_| 95.0, true).0, Some(5));
        let (k, h) = first_alert(still, |_| 3, |_| 95.0, true);
        assert_eq!(k, Some(2));
        // The early alert does not make the source reported: that still takes 1 s.
        assert!(h.views().is_empty(), "reported {:?}", h.views());
        // A camera that should see the point and shows nothing there: the 1 s rule.
        assert_eq!(first_alert(still, |_| 3, |_| 95.0, false).0, Some(5));
        // Two 3-view fixes among 2-view ones are no run of three: the 1 s rule.
        let views = |k| if k % 2 == 0 { 3 } else { 2 };
        assert_eq!(first_alert(still, views, |_| 95.0, true).0, Some(5));
    }

    #[test]
    fn a_moving_or_creeping_engine_seen_by_three_views_does_not_alert_early() {
        // 1 m/s and 0.3 m/s along +x and -x (the halves' medians once let +x pass faster):
        // no early alert; at 1 m/s no alert at all (the drift rule).
        for v_m_s in [1.0, -1.0, 0.3, -0.3] {
            let moving = |k| Vector3::new(5.0 + v_m_s * 0.2 * k as f64, 26.0, 1.8);
            let (k, _) = first_alert(moving, |_| 3, |_| 85.0, true);
            if v_m_s.abs() >= 1.0 {
                assert_eq!(k, None, "{v_m_s} m/s alerted");
            } else {
                assert!(k.is_none_or(|k| k >= 5), "{v_m_s} m/s alerted at fix {k:?}");
            }
        }
    }

    #[test]
    fn one_hot_reading_does_not_alert_early() {
        // A 70 °C object whose first reading spiked to 86 °C: every fix of the run must be
        // over the threshold, and the smoothed peak (0.8 / 0.2) is not.
        let still = |_| Vector3::new(3.0, 2.0, 1.5);
        let spike = |k| if k == 0 { 86.0 } else { 70.0 };
        assert_eq!(first_alert(still, |_| 3, spike, true).0, None);
    }

    #[test]
    fn an_alert_ends_when_its_source_cools_or_is_forgotten() {
        let mut h = HeatMap::new(1.0, 80.0);
        let p = Vector3::new(3.0, 2.0, 1.5);
        let fix = |h: &mut HeatMap, k: u64, c: f64| {
            h.add_fix(k * 200_000, p, 1.0, c, 70.0, 2, true, true).1
        };
        let alerted: Vec<u64> = (0..6).filter(|&k| fix(&mut h, k, 95.0).is_some()).collect();
        assert_eq!(alerted, [5]);
        assert!(h.take_ended_alerts().is_empty());
        // Cooling: the smoothed peak falls below 75 °C (threshold − 5) within a few fixes.
        let cooled = (6..30).find(|&k| {
            fix(&mut h, k, 40.0);
            !h.ended_alerts.is_empty()
        });
        assert!(cooled.is_some(), "never cooled");
        assert_eq!(h.take_ended_alerts(), [1]);
        // Hot again: a second alert for the same source.
        assert!((30..40).any(|k| fix(&mut h, k, 120.0).is_some()));
        // Forgotten: its alert ends with it.
        h.expire(40 * 200_000 + 601_000_000);
        assert_eq!(h.take_ended_alerts(), [1]);
    }

    #[test]
    fn a_ghost_that_never_repeats_is_not_reported_and_is_forgotten() {
        let mut h = HeatMap::new(1.0, 80.0);
        let (_, a) = h.add_fix(
            0,
            Vector3::new(5.0, 5.0, 1.0),
            1.0,
            120.0,
            90.0,
            2,
            true,
            true,
        );
        assert!(a.is_none(), "a single fix must not alert");
        assert!(h.views().is_empty());
        h.expire(3_100_000);
        assert!(h.sources.is_empty());
    }
}
