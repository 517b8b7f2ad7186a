//! Scoring the host's output against ground truth: position RMSE for workers seen by ≥ 2
//! cameras and for machines, identity switches, track recall and precision, heat-source
//! error. Definitions are in `hil-sim/SCENARIOS.md` ("Report").

use std::collections::HashMap;

/// One host track at a snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackObs {
    pub id: u64,
    pub class: String,
    /// Track position in the site frame, metres (only x and y are scored).
    pub position_in_site: [f64; 3],
    /// Time of the track's last measurement, seconds since the scenario start.
    pub time_s: f64,
}

/// The host's view at one instant.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HostObs {
    /// Simulated time of the snapshot, seconds since the scenario start.
    pub time_s: f64,
    pub tracks: Vec<TrackObs>,
    /// Heat sources the host has localised, site frame, metres.
    pub heat_sources: Vec<[f64; 3]>,
}

/// One true movable object at the snapshot's instant.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthObs {
    pub id: u32,
    pub class: String,
    /// Worker (true) or machine (false).
    pub is_worker: bool,
    pub position_in_site: [f64; 3],
    /// Cameras that see it now.
    pub views: usize,
    /// How long it has been continuously in view of ≥ 1 camera, seconds.
    pub in_view_for_s: f64,
}

/// Accumulates matches over snapshots.
#[derive(Debug, Clone)]
pub struct Scorer {
    gate_m: f64,
    min_in_view_s: f64,
    last_track_of: HashMap<u32, u64>,
    worker_sq: (f64, usize),
    machine_sq: (f64, usize),
    id_switches: u64,
    recall: (usize, usize),
    precision: (usize, usize),
    last_heat_error_m: Option<f64>,
    snapshots: usize,
}

/// The scores of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Scores {
    pub worker_position_rmse_m: Option<f64>,
    pub worker_samples: usize,
    pub machine_position_rmse_m: Option<f64>,
    pub machine_samples: usize,
    pub id_switches: u64,
    pub track_recall: Option<f64>,
    pub track_precision: Option<f64>,
    pub heat_source_error_m: Option<f64>,
    pub snapshots: usize,
}

fn dist_xy(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Greedy global nearest-pair assignment within `gate_m` (pairs of the same class only);
/// `dist(i, j)` is the distance between truth `i` and track `j`.
/// Returns (truth index, track index, distance).
fn assign(
    truth: &[TruthObs],
    tracks: &[&TrackObs],
    gate_m: f64,
    dist: &dyn Fn(usize, usize) -> f64,
) -> Vec<(usize, usize, f64)> {
    let mut pairs = Vec::new();
    for (i, t) in truth.iter().enumerate() {
        for (j, k) in tracks.iter().enumerate() {
            if t.class != k.class {
                continue;
            }
            let d = dist(i, j);
            if d <= gate_m {
                pairs.push((i, j, d));
            }
        }
    }
    pairs.sort_by(|a, b| a.2.total_cmp(&b.2));
    let mut used_t = vec![false; truth.len()];
    let mut used_k = vec![false; tracks.len()];
    let mut out = Vec::new();
    for (i, j, d) in pairs {
        if !used_t[i] && !used_k[j] {
            used_t[i] = true;
            used_k[j] = true;
            out.push((i, j, d));
        }
    }
    out
}

impl Scorer {
    /// A scorer matching within `gate_m`, counting objects in view ≥ `min_in_view_s`.
    pub fn new(gate_m: f64, min_in_view_s: f64) -> Self {
        Self {
            gate_m,
            min_in_view_s,
            last_track_of: HashMap::new(),
            worker_sq: (0.0, 0),
            machine_sq: (0.0, 0),
            id_switches: 0,
            recall: (0, 0),
            precision: (0, 0),
            last_heat_error_m: None,
            snapshots: 0,
        }
    }

    /// Scores one snapshot. `scored_classes` are the classes of movable objects: host tracks
    /// of other classes (e.g. static equipment) are not counted for precision.
    pub fn add(
        &mut self,
        truth: &[TruthObs],
        host: &HostObs,
        hot_spots_in_site: &[[f64; 3]],
        scored_classes: &[String],
    ) {
        let dist = |t: &TruthObs, k: &TrackObs| dist_xy(&t.position_in_site, &k.position_in_site);
        self.add_with(truth, host, hot_spots_in_site, scored_classes, &dist);
    }

    /// Like [`Scorer::add`] with the truth–track distance given by `dist` (the simulator
    /// compares each track with the truth at the track's own measurement time).
    pub fn add_with(
        &mut self,
        truth: &[TruthObs],
        host: &HostObs,
        hot_spots_in_site: &[[f64; 3]],
        scored_classes: &[String],
        dist: &dyn Fn(&TruthObs, &TrackObs) -> f64,
    ) {
        self.snapshots += 1;
        let tracks: Vec<&TrackObs> = host
            .tracks
            .iter()
            .filter(|t| scored_classes.contains(&t.class))
            .collect();
        let matches = assign(truth, &tracks, self.gate_m, &|i, j| {
            dist(&truth[i], tracks[j])
        });
        let mut truth_matched = vec![None; truth.len()];
        let mut track_matched = vec![None; tracks.len()];
        for &(i, j, d) in &matches {
            truth_matched[i] = Some((j, d));
            track_matched[j] = Some(i);
        }
        for (i, t) in truth.iter().enumerate() {
            let eligible = t.views >= 1 && t.in_view_for_s >= self.min_in_view_s;
            if eligible {
                self.recall.1 += 1;
                if truth_matched[i].is_some() {
                    self.recall.0 += 1;
                }
            }
            if let Some((j, d)) = truth_matched[i] {
                let track_id = tracks[j].id;
                if let Some(prev) = self.last_track_of.insert(t.id, track_id) {
                    if prev != track_id {
                        self.id_switches += 1;
                        if std::env::var_os("HILSIM_DEBUG").is_some() {
                            let nearest = truth
                                .iter()
                                .filter(|o| o.id != t.id)
                                .map(|o| (dist_xy(&o.position_in_site, &t.position_in_site), o.id))
                                .min_by(|a, b| a.0.total_cmp(&b.0));
                            eprintln!(
                                "DBG switch at snapshot {}: truth {} ({}, {} views) track {prev} -> {track_id}, {d:.2} m off; nearest other truth {nearest:?}",
                                self.snapshots, t.id, t.class, t.views
                            );
                        }
                    }
                }
                if t.is_worker && t.views >= 2 && eligible {
                    self.worker_sq.0 += d * d;
                    self.worker_sq.1 += 1;
                } else if !t.is_worker && eligible {
                    self.machine_sq.0 += d * d;
                    self.machine_sq.1 += 1;
                }
            }
        }
        for m in &track_matched {
            match m {
                Some(i) => {
                    // A track on an object not yet in view long enough is neither right nor wrong.
                    let t = &truth[*i];
                    if t.in_view_for_s >= self.min_in_view_s {
                        self.precision.0 += 1;
                        self.precision.1 += 1;
                    }
                }
                None => self.precision.1 += 1,
            }
        }
        if !hot_spots_in_site.is_empty() {
            self.last_heat_error_m = heat_error(hot_spots_in_site, &host.heat_sources);
        }
    }

    /// Final scores.
    pub fn finish(&self) -> Scores {
        let rmse = |(s, n): (f64, usize)| (n > 0).then(|| (s / n as f64).sqrt());
        let ratio = |(a, b): (usize, usize)| (b > 0).then(|| a as f64 / b as f64);
        Scores {
            worker_position_rmse_m: rmse(self.worker_sq),
            worker_samples: self.worker_sq.1,
            machine_position_rmse_m: rmse(self.machine_sq),
            machine_samples: self.machine_sq.1,
            id_switches: self.id_switches,
            track_recall: ratio(self.recall),
            track_precision: ratio(self.precision),
            heat_source_error_m: self.last_heat_error_m,
            snapshots: self.snapshots,
        }
    }
}

/// Worst over true hot spots of the 3D distance to the nearest reported heat source;
/// `None` when the host reported none.
pub fn heat_error(truth: &[[f64; 3]], reported: &[[f64; 3]]) -> Option<f64> {
    if reported.is_empty() {
        return None;
    }
    let mut worst: f64 = 0.0;
    for t in truth {
        let best = reported
            .iter()
            .map(|r| ((r[0] - t[0]).powi(2) + (r[1] - t[1]).powi(2) + (r[2] - t[2]).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min);
        worst = worst.max(best);
    }
    Some(worst)
}

/// p-th percentile (0..=100) of `values` by nearest rank; `None` when empty.
pub fn percentile(values: &[f64], p: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil().max(1.0) as usize;
    Some(v[rank.min(v.len()) - 1])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth(id: u32, x: f64, views: usize) -> TruthObs {
        TruthObs {
            id,
            class: "worker".into(),
            is_worker: true,
            position_in_site: [x, 0.0, 0.0],
            views,
            in_view_for_s: 5.0,
        }
    }

    fn track(id: u64, x: f64) -> TrackObs {
        TrackObs {
            id,
            class: "worker".into(),
            position_in_site: [x, 0.0, 0.9],
            time_s: 0.0,
        }
    }

    fn classes() -> Vec<String> {
        vec!["worker".into()]
    }

    #[test]
    fn perfect_tracks_score_perfectly_and_rmse_is_horizontal() {
        let mut s = Scorer::new(1.0, 1.0);
        let host = HostObs {
            time_s: 1.0,
            tracks: vec![track(10, 0.1), track(11, 5.0)],
            heat_sources: vec![],
        };
        s.add(
            &[truth(0, 0.0, 2), truth(1, 5.0, 3)],
            &host,
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!(r.track_recall, Some(1.0));
        assert_eq!(r.track_precision, Some(1.0));
        let expect = ((0.01 + 0.0) / 2.0f64).sqrt();
        assert!((r.worker_position_rmse_m.unwrap() - expect).abs() < 1e-12);
    }

    #[test]
    fn swapped_ids_count_as_two_switches_and_misses_lower_recall() {
        let mut s = Scorer::new(1.0, 1.0);
        let t = [truth(0, 0.0, 2), truth(1, 5.0, 2)];
        s.add(
            &t,
            &HostObs {
                time_s: 0.0,
                tracks: vec![track(1, 0.0), track(2, 5.0)],
                heat_sources: vec![],
            },
            &[],
            &classes(),
        );
        s.add(
            &t,
            &HostObs {
                time_s: 1.0,
                tracks: vec![track(2, 0.0), track(1, 5.0)],
                heat_sources: vec![],
            },
            &[],
            &classes(),
        );
        s.add(
            &t,
            &HostObs {
                time_s: 2.0,
                tracks: vec![track(2, 0.0), track(7, 20.0)],
                heat_sources: vec![],
            },
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!(r.id_switches, 2);
        assert_eq!(r.track_recall, Some(5.0 / 6.0));
        assert_eq!(r.track_precision, Some(5.0 / 6.0));
    }

    #[test]
    fn single_view_workers_do_not_enter_the_two_view_rmse() {
        let mut s = Scorer::new(1.0, 1.0);
        s.add(
            &[truth(0, 0.0, 1)],
            &HostObs {
                time_s: 0.0,
                tracks: vec![track(1, 0.5)],
                heat_sources: vec![],
            },
            &[],
            &classes(),
        );
        assert_eq!(s.finish().worker_position_rmse_m, None);
    }

    #[test]
    fn heat_error_is_the_worst_nearest_distance() {
        let e = heat_error(
            &[[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]],
            &[[0.01, 0.0, 2.0], [10.0, 0.03, 2.0]],
        )
        .unwrap();
        assert!((e - 0.03).abs() < 1e-12);
        assert_eq!(heat_error(&[[0.0; 3]], &[]), None);
    }

    #[test]
    fn percentile_by_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 99.0), Some(99.0));
        assert_eq!(percentile(&v, 50.0), Some(50.0));
        assert_eq!(percentile(&[], 99.0), None);
    }
}
