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
/// A candidate (not yet established) source is forgotten this long after its last fix, s.
const CANDIDATE_FORGET_S: f64 = 3.0;

/// One heat source.
#[derive(Debug, Clone)]
struct Source {
    id: u64,
    sum: Vector3<f64>,
    weight: f64,
    peak_c: f64,
    mean_c: f64,
    views: u32,
    fixes: u32,
    first_seen_us: u64,
    last_seen_us: u64,
    alerted: bool,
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
    /// Persisted long enough to be a real source.
    fn established(&self) -> bool {
        self.fixes >= MIN_FIXES
            && self.last_seen_us.saturating_sub(self.first_seen_us) as f64 / 1e6 >= MIN_SPAN_S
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
    /// the source id and an alert when the source first crosses the threshold.
    pub fn add_fix(
        &mut self,
        time_us: u64,
        point_m: Vector3<f64>,
        weight: f64,
        peak_c: f64,
        mean_c: f64,
        views: u32,
    ) -> (u64, Option<HeatAlert>) {
        let w = weight.max(1e-12);
        let best = self
            .sources
            .iter()
            .enumerate()
            .map(|(i, s)| (i, (s.sum / s.weight - point_m).norm()))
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
                    sum: Vector3::zeros(),
                    weight: 0.0,
                    peak_c,
                    mean_c,
                    views,
                    fixes: 0,
                    first_seen_us: time_us,
                    last_seen_us: time_us,
                    alerted: false,
                });
                self.sources.len() - 1
            }
        };
        let s = &mut self.sources[i];
        s.sum += point_m * w;
        s.weight += w;
        s.fixes += 1;
        s.views = views;
        s.last_seen_us = time_us;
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
        let mut alert = None;
        if !s.alerted && s.peak_c >= self.over_temperature_c && s.established() {
            s.alerted = true;
            let p = s.sum / s.weight;
            alert = Some((s.id, [p.x, p.y, p.z], s.peak_c));
        } else if s.alerted && s.peak_c < self.over_temperature_c - 5.0 {
            // Hysteresis: the alert may be raised again after it cooled down clearly.
            s.alerted = false;
        }
        (s.id, alert)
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
                let p = s.sum / s.weight.max(1e-12);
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

#[cfg(test)]
mod tests {
    use super::*;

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
            );
            assert_eq!(id, 2);
            assert!(a.is_none());
            assert_eq!(h.views().len(), if k < 12 { 1 } else { 2 }, "after fix {k}");
        }
    }

    #[test]
    fn a_ghost_that_never_repeats_is_not_reported_and_is_forgotten() {
        let mut h = HeatMap::new(1.0, 80.0);
        let (_, a) = h.add_fix(0, Vector3::new(5.0, 5.0, 1.0), 1.0, 120.0, 90.0, 2);
        assert!(a.is_none(), "a single fix must not alert");
        assert!(h.views().is_empty());
        h.expire(3_100_000);
        assert!(h.sources.is_empty());
    }
}
