//! Scoring the host's output against ground truth, the way multi-object tracking is scored
//! elsewhere (CLEAR-MOT, Bernardin & Stiefelhagen 2008; ID measures, Ristani et al. 2016, as
//! implemented by `motmetrics`), so an independent tool can check our figures: per class,
//! optimal matching within a gate with kept correspondences, ID switches, MOTA, IDF1, MOTP,
//! position RMSE over every matched pair, gross misses, heat-source precision and ghosts,
//! over-temperature alert correctness and delay, and (apart from all of these) the recall over
//! every true worker on site, seen or not (`worker_site_recall`: the figure that does not
//! excuse a layout's blind spots). Definitions are in `hil-sim/SCENARIOS.md` ("Report",
//! "Matching").

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::Path;

/// A reported heat source or alert is right when a true hot sphere is this close (3D), m.
pub const HEAT_MATCH_M: f64 = 0.5;

/// One host track at a snapshot, scored at the snapshot's instant.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackObs {
    pub id: u64,
    pub class: String,
    /// Track position in the site frame, metres (only x and y are scored).
    pub position_in_site: [f64; 3],
}

/// One heat source the host reports at a snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct HeatObs {
    pub id: u64,
    /// Site frame, metres.
    pub position_in_site: [f64; 3],
}

/// The host's view at one instant.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HostObs {
    /// Simulated time of the snapshot, seconds since the scenario start.
    pub time_s: f64,
    pub tracks: Vec<TrackObs>,
    /// Heat sources the host has localised.
    pub heat_sources: Vec<HeatObs>,
    /// No host process was serving inside a `host_restart` fault's scheduled down time (its
    /// start-up after it and a failed restart are not this): the sample counts
    /// in every figure, and is left out of `gross_miss_rate_host_up` and
    /// `track_recall_host_up` only.
    pub host_down: bool,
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
    /// Cameras whose detector boxed it in the last half second
    /// ([`crate::detection_log::DETECTED_WINDOW_S`]): the evidence the edges produced. `None`
    /// when the detector is not the ground-truth one (its detections carry no truth id).
    pub detected_views: Option<usize>,
}

/// One over-temperature alert of the host.
#[derive(Debug, Clone, PartialEq)]
pub struct AlertObs {
    /// The host's alert id (alerts are de-duplicated by it).
    pub id: u64,
    /// When the host raised it, simulated seconds.
    pub time_s: f64,
    /// Where, site frame, metres (an alert without a position cannot be right).
    pub position_in_site: Option<[f64; 3]>,
}

/// A true hot sphere above the host's over-temperature threshold.
#[derive(Debug, Clone, PartialEq)]
pub struct OverTempTruth {
    /// Centre, site frame, metres.
    pub position_in_site: [f64; 3],
    /// First instant it was in view of ≥ 2 IR cameras, simulated seconds (`None`: never).
    pub first_in_two_ir_views_s: Option<f64>,
}

/// CLEAR-MOT and ID counts of one class (or of all classes summed).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotCounts {
    /// Eligible (object, sample) pairs.
    pub num_gt: u64,
    /// Scored (track, sample) pairs (tracks excused on not-yet-eligible objects excluded).
    pub num_hyp: u64,
    pub matches: u64,
    pub fp: u64,
    pub misses: u64,
    pub idsw: u64,
    /// Tracks matched to objects not in view long enough: neither right nor wrong.
    pub excused: u64,
    /// (object, sample) pairs matched under the best global one-to-one id mapping.
    pub idtp: u64,
}

impl MotCounts {
    fn add(&mut self, o: &MotCounts) {
        self.num_gt += o.num_gt;
        self.num_hyp += o.num_hyp;
        self.matches += o.matches;
        self.fp += o.fp;
        self.misses += o.misses;
        self.idsw += o.idsw;
        self.excused += o.excused;
        self.idtp += o.idtp;
    }

    /// `1 − (fn + fp + idsw) ÷ num_gt`; `None` without truth.
    pub fn mota(&self) -> Option<f64> {
        (self.num_gt > 0)
            .then(|| 1.0 - (self.misses + self.fp + self.idsw) as f64 / self.num_gt as f64)
    }

    /// `2 · idtp ÷ (num_gt + num_hyp)`; `None` when both are empty.
    pub fn idf1(&self) -> Option<f64> {
        let d = self.num_gt + self.num_hyp;
        (d > 0).then(|| 2.0 * self.idtp as f64 / d as f64)
    }
}

/// One line of a MOTChallenge file: frame (sample index from 1), id, ground-plane x, y.
#[derive(Debug, Clone, PartialEq)]
struct MotRow {
    frame: usize,
    id: u64,
    x: f64,
    y: f64,
}

/// Per-class accumulation.
#[derive(Debug, Clone, Default)]
struct ClassAcc {
    counts: MotCounts,
    /// Samples each object was eligible in, each track was scored in, each pair was within
    /// the gate in (the inputs of the global ID assignment).
    gt_samples: HashMap<u32, u64>,
    hyp_samples: HashMap<u64, u64>,
    pair_samples: HashMap<(u32, u64), u64>,
    gt_rows: Vec<MotRow>,
    hyp_rows: Vec<MotRow>,
}

/// Sum of squares and count behind an RMSE.
#[derive(Debug, Clone, Copy, Default)]
struct Sq(f64, usize);

impl Sq {
    fn add(&mut self, d: f64) {
        self.0 += d * d;
        self.1 += 1;
    }
    fn rmse(&self) -> Option<f64> {
        (self.1 > 0).then(|| (self.0 / self.1 as f64).sqrt())
    }
}

/// Accumulates matches over snapshots.
#[derive(Debug, Clone)]
pub struct Scorer {
    gate_m: f64,
    min_in_view_s: f64,
    /// Object id → the track id it was last matched to (any earlier sample).
    last_track_of: HashMap<u32, u64>,
    classes: BTreeMap<String, ClassAcc>,
    worker_sq: Sq,
    worker_2views_sq: Sq,
    /// Eligible workers by cameras that detected them in the last half second (0, 1, ≥ 2):
    /// (squared errors of the matched, eligible samples, matched samples).
    worker_by_detected: [(Sq, u64, u64); 3],
    machine_sq: Sq,
    match_dist: (f64, u64),
    /// (gross misses, eligible pairs) of workers and of machines.
    gross_worker: (u64, u64),
    gross_machine: (u64, u64),
    /// (gross misses, eligible pairs) of every class, in samples a host process served.
    gross_host_up: (u64, u64),
    /// (matched, eligible pairs) of every class, in samples a host process served.
    recall_host_up: (u64, u64),
    heat_near: (u64, u64),
    /// Heat source id → time it became a ghost (no true sphere within `HEAT_MATCH_M`).
    ghost_since_s: HashMap<u64, f64>,
    ghost_max_s: f64,
    last_time_s: Option<f64>,
    alerts: BTreeMap<u64, AlertObs>,
    snapshots: usize,
    /// Site rectangle `[x0, y0, x1, y1]` of the site recall (`None`: every worker counts).
    site_bounds: Option<[f64; 4]>,
    /// (true workers on site with a track of their class assigned within the gate, all true
    /// workers on site), over every sample: the site recall, blind spots included.
    site_workers: (u64, u64),
}

/// The scores of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Scores {
    /// Over all matched pairs of eligible workers (any number of views).
    pub worker_position_rmse_m: Option<f64>,
    pub worker_samples: usize,
    /// Over matched pairs of eligible workers seen by ≥ 2 cameras.
    pub worker_position_rmse_2views_m: Option<f64>,
    pub worker_samples_2views: usize,
    /// Eligible worker samples by cameras whose detector boxed the worker in the half
    /// second before the sample: none, one, two or more.
    pub worker_samples_by_detected_views: [u64; 3],
    /// Worker recall (matched ÷ eligible) in each of those groups.
    pub worker_recall_by_detected_views: [Option<f64>; 3],
    /// Worker RMSE over the matched samples of each of those groups, metres.
    pub worker_position_rmse_by_detected_views_m: [Option<f64>; 3],
    pub machine_position_rmse_m: Option<f64>,
    pub machine_samples: usize,
    pub gross_miss_rate: Option<f64>,
    pub worker_gross_miss_rate: Option<f64>,
    pub machine_gross_miss_rate: Option<f64>,
    /// `gross_miss_rate` over the samples a host process served (see [`HostObs::host_down`]).
    pub gross_miss_rate_host_up: Option<f64>,
    pub id_switches: u64,
    pub mota: Option<f64>,
    pub idf1: Option<f64>,
    /// Mean horizontal distance of matched pairs, metres.
    pub motp_m: Option<f64>,
    /// All classes summed.
    pub mot: MotCounts,
    pub mot_by_class: BTreeMap<String, MotCounts>,
    pub track_recall: Option<f64>,
    /// `track_recall` over the samples at which a host process was serving.
    pub track_recall_host_up: Option<f64>,
    pub track_precision: Option<f64>,
    pub heat_source_precision: Option<f64>,
    pub heat_ghost_max_s: f64,
    pub snapshots: usize,
    /// True workers on site (seen by a camera or not) that a one-to-one gated assignment
    /// gave a worker track ÷ all true workers on site, over every sample; `None` without any.
    pub worker_site_recall: Option<f64>,
    /// The (worker, sample) pairs behind it.
    pub worker_site_samples: u64,
}

/// Over-temperature alert scores.
#[derive(Debug, Clone, PartialEq)]
pub struct OverTempScores {
    /// Distinct over-temperature alerts seen.
    pub alerts: usize,
    /// Alerts farther than [`HEAT_MATCH_M`] from every over-threshold true sphere.
    pub alerts_false: usize,
    /// Worst over spheres seen by ≥ 2 IR cameras of (first alert − first instant in view);
    /// `None` if one of them was never alerted or none was seen.
    pub delay_s: Option<f64>,
    /// Worst over the same spheres of (first alert − the scenario's start): the delay plus
    /// the system's start-up (boxes connecting before any IR frame is taken).
    pub after_start_s: Option<f64>,
    /// Spheres seen by ≥ 2 IR cameras that no alert matched.
    pub spheres_unalerted: usize,
}

fn dist_xy(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn dist_3d(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Optimal assignment of `rows` to `cols` minimising the sum of squared distances among the
/// assignments with the most pairs within `gate_m` (what `motmetrics` solves on a
/// `norm2squared_matrix` with `max_d2 = gate²`). `d(i, j)` is the distance of row i and
/// column j; rows/columns flagged in `skip_*` take no part. Returns (row, column) pairs.
fn gated_assignment(
    rows: usize,
    cols: usize,
    skip_rows: &[bool],
    skip_cols: &[bool],
    gate_m: f64,
    d: &dyn Fn(usize, usize) -> f64,
) -> Vec<(usize, usize)> {
    let r_idx: Vec<usize> = (0..rows).filter(|&i| !skip_rows[i]).collect();
    let c_idx: Vec<usize> = (0..cols).filter(|&j| !skip_cols[j]).collect();
    if r_idx.is_empty() || c_idx.is_empty() {
        return Vec::new();
    }
    let gate2 = gate_m * gate_m;
    let mut costs = Vec::with_capacity(r_idx.len() * c_idx.len());
    for &i in &r_idx {
        for &j in &c_idx {
            let d2 = d(i, j).powi(2);
            costs.push(if d2 <= gate2 { d2 } else { f64::INFINITY });
        }
    }
    host::hungarian::assign(&costs, r_idx.len(), c_idx.len(), gate2)
        .into_iter()
        .enumerate()
        .filter_map(|(a, b)| b.map(|b| (r_idx[a], c_idx[b])))
        .collect()
}

/// IDTP: the most (object, sample) pairs within the gate that one global one-to-one
/// mapping of object ids to track ids explains (Ristani et al. 2016; `motmetrics`'
/// `id_global_assignment`). `pairs` counts, per (object, track), the samples they were
/// within the gate.
fn global_id_true_positives(pairs: &HashMap<(u32, u64), u64>) -> u64 {
    let mut oids: Vec<u32> = pairs.keys().map(|k| k.0).collect();
    let mut hids: Vec<u64> = pairs.keys().map(|k| k.1).collect();
    oids.sort_unstable();
    oids.dedup();
    hids.sort_unstable();
    hids.dedup();
    if oids.is_empty() {
        return 0;
    }
    let w_max = pairs.values().copied().max().unwrap_or(0) as f64;
    let mut costs = Vec::with_capacity(oids.len() * hids.len());
    for o in &oids {
        for h in &hids {
            costs.push(w_max - pairs.get(&(*o, *h)).copied().unwrap_or(0) as f64);
        }
    }
    // All costs are finite: the assignment pairs min(rows, cols) ids, which maximises the
    // summed weight because weights are ≥ 0.
    host::hungarian::assign(&costs, oids.len(), hids.len(), f64::INFINITY)
        .into_iter()
        .enumerate()
        .filter_map(|(i, j)| j.and_then(|j| pairs.get(&(oids[i], hids[j])).copied()))
        .sum()
}

impl Scorer {
    /// A scorer matching within `gate_m`, counting objects in view ≥ `min_in_view_s`.
    pub fn new(gate_m: f64, min_in_view_s: f64) -> Self {
        Self {
            gate_m,
            min_in_view_s,
            last_track_of: HashMap::new(),
            classes: BTreeMap::new(),
            worker_sq: Sq::default(),
            worker_by_detected: Default::default(),
            worker_2views_sq: Sq::default(),
            machine_sq: Sq::default(),
            match_dist: (0.0, 0),
            gross_worker: (0, 0),
            gross_machine: (0, 0),
            gross_host_up: (0, 0),
            recall_host_up: (0, 0),
            heat_near: (0, 0),
            ghost_since_s: HashMap::new(),
            ghost_max_s: 0.0,
            last_time_s: None,
            alerts: BTreeMap::new(),
            snapshots: 0,
            site_bounds: None,
            site_workers: (0, 0),
        }
    }

    /// Counts the site recall only over true workers inside the site rectangle
    /// `[0, size_x] × [0, size_y]` (the scenario's `[site] size_m`).
    pub fn with_site(mut self, size_m: [f64; 2]) -> Self {
        self.site_bounds = Some([0.0, 0.0, size_m[0], size_m[1]]);
        self
    }

    /// The site recall's share of one sample: every true worker on site, whatever the
    /// cameras see, against the confirmed tracks of its class, one to one within the gate
    /// (its own assignment: the CLEAR-MOT counts and every other figure stay as they are).
    fn add_site_workers(&mut self, truth: &[TruthObs], host: &HostObs, scored_classes: &[String]) {
        let on_site = |t: &&TruthObs| {
            self.site_bounds.is_none_or(|[x0, y0, x1, y1]| {
                let [x, y, _] = t.position_in_site;
                x >= x0 && x <= x1 && y >= y0 && y <= y1
            })
        };
        let workers: Vec<&TruthObs> = truth
            .iter()
            .filter(|t| t.is_worker)
            .filter(on_site)
            .collect();
        let mut classes: Vec<&str> = workers.iter().map(|t| t.class.as_str()).collect();
        classes.sort_unstable();
        classes.dedup();
        for class in classes {
            let rows: Vec<&TruthObs> = workers
                .iter()
                .copied()
                .filter(|t| t.class == class)
                .collect();
            let cols: Vec<&TrackObs> = if scored_classes.iter().any(|c| c == class) {
                host.tracks.iter().filter(|k| k.class == class).collect()
            } else {
                Vec::new()
            };
            let d =
                |i: usize, j: usize| dist_xy(&rows[i].position_in_site, &cols[j].position_in_site);
            let found = gated_assignment(
                rows.len(),
                cols.len(),
                &vec![false; rows.len()],
                &vec![false; cols.len()],
                self.gate_m,
                &d,
            )
            .len() as u64;
            self.site_workers.0 += found;
            self.site_workers.1 += rows.len() as u64;
        }
    }

    fn eligible(&self, t: &TruthObs) -> bool {
        t.views >= 1 && t.in_view_for_s >= self.min_in_view_s
    }

    /// Scores one snapshot: every track against the truth at the snapshot's instant.
    /// `scored_classes` are the classes of movable objects: host tracks of other classes
    /// (e.g. static equipment) are not scored. `hot_spheres_in_site` are the centres of the
    /// true hot spheres now (any temperature).
    pub fn add(
        &mut self,
        truth: &[TruthObs],
        host: &HostObs,
        hot_spheres_in_site: &[[f64; 3]],
        scored_classes: &[String],
    ) {
        self.snapshots += 1;
        let frame = self.snapshots;
        let mut classes: Vec<&String> = scored_classes.iter().collect();
        for t in truth {
            if !classes.contains(&&t.class) {
                classes.push(&t.class);
            }
        }
        for class in classes {
            self.add_class(class, truth, host, scored_classes.contains(class), frame);
        }
        self.add_site_workers(truth, host, scored_classes);
        self.add_heat(host, hot_spheres_in_site);
        self.last_time_s = Some(host.time_s);
    }

    fn add_class(
        &mut self,
        class: &str,
        truth: &[TruthObs],
        host: &HostObs,
        tracks_scored: bool,
        frame: usize,
    ) {
        let gate = self.gate_m;
        // Objects in ascending id order: the order `motmetrics` keeps correspondences in.
        let mut eligible: Vec<&TruthObs> = truth
            .iter()
            .filter(|t| t.class == class && self.eligible(t))
            .collect();
        eligible.sort_by_key(|t| t.id);
        let waiting: Vec<&TruthObs> = truth
            .iter()
            .filter(|t| t.class == class && !self.eligible(t))
            .collect();
        let mut tracks: Vec<&TrackObs> = if tracks_scored {
            host.tracks.iter().filter(|k| k.class == class).collect()
        } else {
            Vec::new()
        };
        tracks.sort_by_key(|k| k.id);
        let d = |i: usize, j: usize| {
            dist_xy(&eligible[i].position_in_site, &tracks[j].position_in_site)
        };

        // 1. Keep each object's last correspondence if that track is still within the gate.
        let mut row_of_track: Vec<Option<usize>> = vec![None; tracks.len()];
        let mut track_of_row: Vec<Option<usize>> = vec![None; eligible.len()];
        let mut switches = 0u64;
        for (i, t) in eligible.iter().enumerate() {
            let Some(prev) = self.last_track_of.get(&t.id) else {
                continue;
            };
            if let Some(j) =
                (0..tracks.len()).find(|&j| tracks[j].id == *prev && row_of_track[j].is_none())
            {
                if d(i, j) <= gate {
                    row_of_track[j] = Some(i);
                    track_of_row[i] = Some(j);
                }
            }
        }
        // 2. The optimal assignment of the rest within the gate.
        let skip_r: Vec<bool> = track_of_row.iter().map(Option::is_some).collect();
        let skip_c: Vec<bool> = row_of_track.iter().map(Option::is_some).collect();
        for (i, j) in gated_assignment(eligible.len(), tracks.len(), &skip_r, &skip_c, gate, &d) {
            let (o, h) = (eligible[i].id, tracks[j].id);
            if self.last_track_of.get(&o).is_some_and(|prev| *prev != h) {
                switches += 1;
                if std::env::var_os("HILSIM_DEBUG").is_some() {
                    eprintln!(
                        "DBG switch at sample {frame}: truth {o} ({class}, {} views) track {:?} -> {h}, {:.2} m off",
                        eligible[i].views,
                        self.last_track_of.get(&o),
                        d(i, j)
                    );
                }
            }
            row_of_track[j] = Some(i);
            track_of_row[i] = Some(j);
        }
        for (i, t) in eligible.iter().enumerate() {
            if let Some(j) = track_of_row[i] {
                self.last_track_of.insert(t.id, tracks[j].id);
            }
        }
        // 3. A track left over on an object not yet in view long enough is neither right
        //    nor wrong: it is excused, i.e. left out of the hypotheses altogether.
        let matched_track: Vec<bool> = row_of_track.iter().map(Option::is_some).collect();
        let no_skip = vec![false; waiting.len()];
        let d_wait =
            |i: usize, j: usize| dist_xy(&waiting[i].position_in_site, &tracks[j].position_in_site);
        let mut excused = vec![false; tracks.len()];
        for (_, j) in gated_assignment(
            waiting.len(),
            tracks.len(),
            &no_skip,
            &matched_track,
            gate,
            &d_wait,
        ) {
            excused[j] = true;
        }

        // Position errors and gross misses.
        for (i, t) in eligible.iter().enumerate() {
            let bucket = t
                .detected_views
                .filter(|_| t.is_worker)
                .map(|n| &mut self.worker_by_detected[n.min(2)]);
            if let Some(b) = bucket {
                b.1 += 1;
                if let Some(j) = track_of_row[i] {
                    b.0.add(d(i, j));
                    b.2 += 1;
                }
            }
            if let Some(j) = track_of_row[i] {
                let dij = d(i, j);
                self.match_dist.0 += dij;
                self.match_dist.1 += 1;
                if t.is_worker {
                    self.worker_sq.add(dij);
                    if t.views >= 2 {
                        self.worker_2views_sq.add(dij);
                    }
                } else {
                    self.machine_sq.add(dij);
                }
            }
            let near = (0..tracks.len()).any(|j| d(i, j) <= gate);
            let g = if t.is_worker {
                &mut self.gross_worker
            } else {
                &mut self.gross_machine
            };
            g.1 += 1;
            if !near {
                g.0 += 1;
            }
            if !host.host_down {
                self.gross_host_up.1 += 1;
                if !near {
                    self.gross_host_up.0 += 1;
                }
            }
        }

        let matched = track_of_row.iter().filter(|m| m.is_some()).count() as u64;
        if !host.host_down {
            self.recall_host_up.0 += matched;
            self.recall_host_up.1 += eligible.len() as u64;
        }
        let acc = self.classes.entry(class.to_string()).or_default();
        let n_excused = excused.iter().filter(|e| **e).count() as u64;
        let c = &mut acc.counts;
        c.num_gt += eligible.len() as u64;
        c.num_hyp += tracks.len() as u64 - n_excused;
        c.matches += matched;
        c.misses += eligible.len() as u64 - matched;
        c.fp += tracks.len() as u64 - matched - n_excused;
        c.idsw += switches;
        c.excused += n_excused;
        for (i, t) in eligible.iter().enumerate() {
            *acc.gt_samples.entry(t.id).or_default() += 1;
            acc.gt_rows.push(MotRow {
                frame,
                id: t.id as u64,
                x: t.position_in_site[0],
                y: t.position_in_site[1],
            });
            for (j, k) in tracks.iter().enumerate() {
                if !excused[j] && d(i, j) <= gate {
                    *acc.pair_samples.entry((t.id, k.id)).or_default() += 1;
                }
            }
        }
        for (j, k) in tracks.iter().enumerate() {
            if !excused[j] {
                *acc.hyp_samples.entry(k.id).or_default() += 1;
                acc.hyp_rows.push(MotRow {
                    frame,
                    id: k.id,
                    x: k.position_in_site[0],
                    y: k.position_in_site[1],
                });
            }
        }
    }

    fn add_heat(&mut self, host: &HostObs, hot_spheres_in_site: &[[f64; 3]]) {
        let t = host.time_s;
        let mut present = Vec::new();
        for h in &host.heat_sources {
            present.push(h.id);
            let near = hot_spheres_in_site
                .iter()
                .any(|s| dist_3d(s, &h.position_in_site) <= HEAT_MATCH_M);
            self.heat_near.1 += 1;
            if near {
                self.heat_near.0 += 1;
                if let Some(since) = self.ghost_since_s.remove(&h.id) {
                    self.ghost_max_s = self.ghost_max_s.max(t - since);
                }
            } else {
                self.ghost_since_s.entry(h.id).or_insert(t);
            }
        }
        // A ghost that is gone ends now.
        let gone: Vec<u64> = self
            .ghost_since_s
            .keys()
            .filter(|id| !present.contains(id))
            .copied()
            .collect();
        for id in gone {
            if let Some(since) = self.ghost_since_s.remove(&id) {
                self.ghost_max_s = self.ghost_max_s.max(t - since);
            }
        }
    }

    /// Records over-temperature alerts seen in a snapshot (de-duplicated by id).
    pub fn add_alerts(&mut self, alerts: &[AlertObs]) {
        for a in alerts {
            self.alerts.entry(a.id).or_insert_with(|| a.clone());
        }
    }

    /// Over-temperature alert scores against the over-threshold true spheres.
    pub fn overtemp(&self, spheres: &[OverTempTruth]) -> OverTempScores {
        let near = |a: &AlertObs, s: &OverTempTruth| {
            a.position_in_site
                .is_some_and(|p| dist_3d(&p, &s.position_in_site) <= HEAT_MATCH_M)
        };
        let alerts_false = self
            .alerts
            .values()
            .filter(|a| !spheres.iter().any(|s| near(a, s)))
            .count();
        let mut delay: Option<f64> = None;
        let mut after_start: Option<f64> = None;
        let mut unalerted = 0;
        let mut seen = 0;
        for s in spheres {
            let Some(t0) = s.first_in_two_ir_views_s else {
                continue;
            };
            seen += 1;
            let first = self
                .alerts
                .values()
                .filter(|a| near(a, s))
                .map(|a| a.time_s)
                .min_by(f64::total_cmp);
            match first {
                Some(t) => {
                    delay = Some(delay.map_or(t - t0, |d: f64| d.max(t - t0)));
                    after_start = Some(after_start.map_or(t, |d: f64| d.max(t)));
                }
                None => unalerted += 1,
            }
        }
        OverTempScores {
            alerts: self.alerts.len(),
            alerts_false,
            delay_s: if unalerted > 0 || seen == 0 {
                None
            } else {
                delay
            },
            after_start_s: if unalerted > 0 || seen == 0 {
                None
            } else {
                after_start
            },
            spheres_unalerted: unalerted,
        }
    }

    /// Final scores.
    pub fn finish(&self) -> Scores {
        let ratio = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
        let mut total = MotCounts::default();
        let mut by_class = BTreeMap::new();
        for (class, acc) in &self.classes {
            let mut c = acc.counts;
            c.idtp = global_id_true_positives(&acc.pair_samples);
            total.add(&c);
            by_class.insert(class.clone(), c);
        }
        // A ghost still there at the end lasted until the last sample.
        let mut ghost_max_s = self.ghost_max_s;
        if let Some(t) = self.last_time_s {
            for since in self.ghost_since_s.values() {
                ghost_max_s = ghost_max_s.max(t - since);
            }
        }
        let gross = (
            self.gross_worker.0 + self.gross_machine.0,
            self.gross_worker.1 + self.gross_machine.1,
        );
        Scores {
            worker_position_rmse_m: self.worker_sq.rmse(),
            worker_samples: self.worker_sq.1,
            worker_position_rmse_2views_m: self.worker_2views_sq.rmse(),
            worker_samples_2views: self.worker_2views_sq.1,
            worker_samples_by_detected_views: self.worker_by_detected.each_ref().map(|b| b.1),
            worker_recall_by_detected_views: self
                .worker_by_detected
                .each_ref()
                .map(|b| ratio(b.2, b.1)),
            worker_position_rmse_by_detected_views_m: self
                .worker_by_detected
                .each_ref()
                .map(|b| b.0.rmse()),
            machine_position_rmse_m: self.machine_sq.rmse(),
            machine_samples: self.machine_sq.1,
            gross_miss_rate: ratio(gross.0, gross.1),
            worker_gross_miss_rate: ratio(self.gross_worker.0, self.gross_worker.1),
            machine_gross_miss_rate: ratio(self.gross_machine.0, self.gross_machine.1),
            gross_miss_rate_host_up: ratio(self.gross_host_up.0, self.gross_host_up.1),
            id_switches: total.idsw,
            mota: total.mota(),
            idf1: total.idf1(),
            motp_m: (self.match_dist.1 > 0).then(|| self.match_dist.0 / self.match_dist.1 as f64),
            mot: total,
            mot_by_class: by_class,
            track_recall: ratio(total.matches, total.num_gt),
            track_recall_host_up: ratio(self.recall_host_up.0, self.recall_host_up.1),
            track_precision: ratio(total.matches, total.num_hyp),
            heat_source_precision: ratio(self.heat_near.0, self.heat_near.1),
            heat_ghost_max_s: ghost_max_s,
            snapshots: self.snapshots,
            worker_site_recall: ratio(self.site_workers.0, self.site_workers.1),
            worker_site_samples: self.site_workers.1,
        }
    }

    /// Writes, per class, the truth and the hypotheses exactly as scored, in the
    /// MOTChallenge text format (`frame,id,x,y,w,h,conf,-1,-1,-1` with ground-plane x, y in
    /// metres, w = h = 1, conf = 1, frame = sample index from 1) as `gt_<class>.txt` and
    /// `hyp_<class>.txt` in `dir`, plus `gate.txt` with the gate in metres.
    pub fn write_mot(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let lines = |rows: &[MotRow]| {
            let mut s = String::new();
            for r in rows {
                let _ = writeln!(
                    s,
                    "{},{},{:.6},{:.6},1,1,1,-1,-1,-1",
                    r.frame, r.id, r.x, r.y
                );
            }
            s
        };
        for (class, acc) in &self.classes {
            std::fs::write(dir.join(format!("gt_{class}.txt")), lines(&acc.gt_rows))?;
            std::fs::write(dir.join(format!("hyp_{class}.txt")), lines(&acc.hyp_rows))?;
        }
        std::fs::write(dir.join("gate.txt"), format!("{}\n", self.gate_m))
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
            .map(|r| dist_3d(r, t))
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
            detected_views: Some(views),
        }
    }

    fn track(id: u64, x: f64) -> TrackObs {
        TrackObs {
            id,
            class: "worker".into(),
            position_in_site: [x, 0.0, 0.9],
        }
    }

    fn host(time_s: f64, tracks: Vec<TrackObs>) -> HostObs {
        HostObs {
            time_s,
            tracks,
            heat_sources: vec![],
            host_down: false,
        }
    }

    fn classes() -> Vec<String> {
        vec!["worker".into()]
    }

    #[test]
    fn perfect_tracks_score_perfectly_and_rmse_is_horizontal() {
        let mut s = Scorer::new(1.0, 1.0);
        s.add(
            &[truth(0, 0.0, 2), truth(1, 5.0, 3)],
            &host(1.0, vec![track(10, 0.1), track(11, 5.0)]),
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!(r.track_recall, Some(1.0));
        assert_eq!(r.track_precision, Some(1.0));
        assert_eq!(r.mota, Some(1.0));
        assert_eq!(r.idf1, Some(1.0));
        let expect = ((0.01 + 0.0) / 2.0f64).sqrt();
        assert!((r.worker_position_rmse_m.unwrap() - expect).abs() < 1e-12);
        assert!((r.motp_m.unwrap() - 0.05).abs() < 1e-12);
    }

    #[test]
    fn worker_figures_split_by_the_cameras_that_detected_them() {
        let mut s = Scorer::new(1.0, 1.0);
        let seen_by = |id, x, n: Option<usize>| TruthObs {
            detected_views: n,
            ..truth(id, x, 3)
        };
        // Detected by none (missed), by one (0.3 m off), by three (0.1 m off), by two
        // (missed); a worker of a run without truth ids enters no group.
        s.add(
            &[
                seen_by(0, 0.0, Some(0)),
                seen_by(1, 10.0, Some(1)),
                seen_by(2, 20.0, Some(3)),
                seen_by(3, 30.0, Some(2)),
                seen_by(4, 40.0, None),
            ],
            &host(1.0, vec![track(11, 10.3), track(12, 20.1), track(14, 40.0)]),
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!(r.worker_samples_by_detected_views, [1, 1, 2]);
        assert_eq!(
            r.worker_recall_by_detected_views,
            [Some(0.0), Some(1.0), Some(0.5)]
        );
        let rmse = r.worker_position_rmse_by_detected_views_m;
        assert_eq!(rmse[0], None);
        assert!((rmse[1].unwrap() - 0.3).abs() < 1e-9);
        assert!((rmse[2].unwrap() - 0.1).abs() < 1e-9);
    }

    /// Swap then a miss and a false track; every count worked out by hand:
    /// sample 1 matches 0–10 and 1–11; sample 2 swaps the tracks (both 5 m off their last
    /// match, so the optimal assignment pairs 0–11 and 1–10: 2 switches); sample 3 keeps
    /// 0–11, object 1 has no track (FN) and track 12 is nowhere (FP).
    /// MOTA = 1 − (1 FN + 1 FP + 2 IDSW) ÷ 6 = 1/3. Pairs within the gate: (0,10) 1,
    /// (1,11) 1, (0,11) 2, (1,10) 1 → best global id mapping 0→11, 1→10 explains 3:
    /// IDF1 = 2·3 ÷ (6 truth + 6 tracks) = 0.5.
    #[test]
    fn swap_miss_and_false_track_give_hand_computed_mota_and_idf1() {
        let mut s = Scorer::new(1.0, 1.0);
        let t = [truth(0, 0.0, 2), truth(1, 5.0, 2)];
        s.add(
            &t,
            &host(0.0, vec![track(10, 0.1), track(11, 5.0)]),
            &[],
            &classes(),
        );
        s.add(
            &t,
            &host(0.5, vec![track(10, 5.0), track(11, 0.0)]),
            &[],
            &classes(),
        );
        s.add(
            &t,
            &host(1.0, vec![track(11, 0.0), track(12, 20.0)]),
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!(r.id_switches, 2);
        let c = r.mot;
        assert_eq!((c.num_gt, c.num_hyp, c.matches), (6, 6, 5));
        assert_eq!((c.fp, c.misses, c.idsw, c.idtp), (1, 1, 2, 3));
        assert!((r.mota.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert!((r.idf1.unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(r.track_recall, Some(5.0 / 6.0));
        assert_eq!(r.track_precision, Some(5.0 / 6.0));
        assert_eq!(r.mot_by_class["worker"], c);
    }

    /// CLEAR-MOT keeps a correspondence still within the gate even when another track is
    /// nearer (greedy nearest-pair matching would switch here).
    #[test]
    fn a_kept_correspondence_beats_a_nearer_newcomer() {
        let mut s = Scorer::new(1.0, 1.0);
        let t = [truth(0, 0.0, 2)];
        s.add(&t, &host(0.0, vec![track(10, 0.0)]), &[], &classes());
        s.add(
            &t,
            &host(0.5, vec![track(10, 0.8), track(11, 0.05)]),
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!(r.id_switches, 0);
        assert_eq!((r.mot.fp, r.mot.misses), (1, 0));
        assert_eq!(r.mota, Some(0.5));
        // The kept pair is 0.8 m off: it enters the RMSE.
        assert!((r.worker_position_rmse_m.unwrap() - (0.64f64 / 2.0).sqrt()).abs() < 1e-12);
    }

    /// The optimal assignment pairs both objects where greedy nearest-pair would take the
    /// nearest pair (1, A) and leave object 0 without a track inside the gate.
    #[test]
    fn the_assignment_is_optimal_not_greedy() {
        let mut s = Scorer::new(1.0, 1.0);
        s.add(
            &[truth(0, 0.0, 2), truth(1, 1.0, 2)],
            &host(0.0, vec![track(20, 0.6), track(21, 1.7)]),
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!((r.mot.matches, r.mot.fp, r.mot.misses), (2, 0, 0));
        let expect = ((0.36 + 0.49) / 2.0f64).sqrt();
        assert!((r.worker_position_rmse_m.unwrap() - expect).abs() < 1e-12);
    }

    #[test]
    fn gross_misses_count_objects_without_any_track_within_the_gate() {
        let mut s = Scorer::new(1.0, 1.0);
        // One track between objects 0 and 1: one of them is a miss but not a gross miss;
        // object 2 has nothing within 1 m: a gross miss.
        s.add(
            &[truth(0, 0.0, 1), truth(1, 0.5, 1), truth(2, 10.0, 1)],
            &host(0.0, vec![track(5, 0.25), track(6, 11.5)]),
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!(r.mot.misses, 2);
        assert!((r.gross_miss_rate.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.worker_gross_miss_rate, r.gross_miss_rate);
        assert_eq!(r.machine_gross_miss_rate, None);
        // Single-view workers enter the RMSE but not the ≥ 2-views one.
        assert_eq!(r.worker_samples, 1);
        assert_eq!(r.worker_position_rmse_2views_m, None);
        assert_eq!(r.gross_miss_rate_host_up, r.gross_miss_rate);
        assert_eq!(r.track_recall_host_up, r.track_recall);
    }

    #[test]
    fn a_sample_with_the_host_down_counts_everywhere_but_the_host_up_rates() {
        let mut s = Scorer::new(1.0, 1.0);
        let objects = [truth(0, 0.0, 2), truth(1, 5.0, 2)];
        s.add(&objects, &host(0.0, vec![track(5, 0.1)]), &[], &classes());
        let mut down = host(0.5, vec![]);
        down.host_down = true;
        s.add(&objects, &down, &[], &classes());
        let r = s.finish();
        assert!((r.gross_miss_rate.unwrap() - 3.0 / 4.0).abs() < 1e-12);
        assert!((r.gross_miss_rate_host_up.unwrap() - 1.0 / 2.0).abs() < 1e-12);
        assert!((r.track_recall.unwrap() - 1.0 / 4.0).abs() < 1e-12);
        assert!((r.track_recall_host_up.unwrap() - 1.0 / 2.0).abs() < 1e-12);
    }

    #[test]
    fn site_recall_counts_unseen_workers_on_site_and_leaves_the_recall_alone() {
        let mut s = Scorer::new(1.0, 1.0).with_site([20.0, 10.0]);
        // 0: seen and tracked; 1: seen, no track; 2: in no camera's view but tracked (a
        // coasting track); 3: in no view, no track (a blind spot); 4: off site, not counted.
        // One track sits between 0 and 1: one to one, it finds only one of them.
        let mut hidden = truth(2, 8.0, 0);
        hidden.in_view_for_s = 0.0;
        let mut blind = truth(3, 15.0, 0);
        blind.in_view_for_s = 0.0;
        let mut off = truth(4, 25.0, 0);
        off.in_view_for_s = 0.0;
        s.add(
            &[truth(0, 1.0, 1), truth(1, 1.5, 2), hidden, blind, off],
            &host(0.0, vec![track(5, 1.2), track(6, 8.3)]),
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!(r.worker_site_samples, 4);
        assert_eq!(r.worker_site_recall, Some(2.0 / 4.0));
        // The existing recall is over the eligible (seen) workers only, as before: 1 of 2,
        // with the track on the unseen worker excused.
        assert_eq!(r.track_recall, Some(0.5));
        assert_eq!(r.mot.excused, 1);
        // Without a site rectangle every worker counts; no workers: no figure.
        let mut all = Scorer::new(1.0, 1.0);
        all.add(&[truth(4, 25.0, 0)], &host(0.0, vec![]), &[], &classes());
        assert_eq!(all.finish().worker_site_recall, Some(0.0));
        assert_eq!(Scorer::new(1.0, 1.0).finish().worker_site_recall, None);
    }

    #[test]
    fn a_track_on_an_object_not_yet_in_view_long_enough_is_excused() {
        let mut s = Scorer::new(1.0, 1.0);
        let mut young = truth(0, 0.0, 1);
        young.in_view_for_s = 0.5;
        let mut hidden = truth(1, 8.0, 0);
        hidden.in_view_for_s = 0.0;
        s.add(
            &[young, hidden],
            &host(0.0, vec![track(1, 0.1), track(2, 8.2), track(3, 30.0)]),
            &[],
            &classes(),
        );
        let r = s.finish();
        assert_eq!((r.mot.num_gt, r.mot.num_hyp), (0, 1));
        assert_eq!((r.mot.excused, r.mot.fp), (2, 1));
        assert_eq!(r.mota, None);
        assert_eq!(r.track_precision, Some(0.0));
    }

    #[test]
    fn ghost_heat_sources_are_timed_and_lower_precision() {
        let mut s = Scorer::new(1.0, 1.0);
        let sphere = [[0.0, 0.0, 2.0]];
        let heat = |t: f64, srcs: &[(u64, f64)]| HostObs {
            time_s: t,
            tracks: vec![],
            heat_sources: srcs
                .iter()
                .map(|(id, x)| HeatObs {
                    id: *id,
                    position_in_site: [*x, 0.0, 2.0],
                })
                .collect(),
            host_down: false,
        };
        s.add(&[], &heat(0.0, &[(1, 0.1), (2, 5.0)]), &sphere, &classes());
        s.add(&[], &heat(0.5, &[(1, 0.1), (2, 5.0)]), &sphere, &classes());
        s.add(&[], &heat(1.0, &[(1, 0.1)]), &sphere, &classes()); // ghost 2 lasted 1.0 s
        s.add(&[], &heat(1.5, &[(1, 0.1), (3, 9.0)]), &sphere, &classes());
        s.add(&[], &heat(2.0, &[(1, 0.1), (3, 9.0)]), &sphere, &classes()); // 3: 0.5 s so far
        let r = s.finish();
        assert!((r.heat_ghost_max_s - 1.0).abs() < 1e-12);
        assert!((r.heat_source_precision.unwrap() - 5.0 / 9.0).abs() < 1e-12);
    }

    #[test]
    fn overtemperature_alerts_false_and_delay() {
        let mut s = Scorer::new(1.0, 1.0);
        let alert = |id, t, x| AlertObs {
            id,
            time_s: t,
            position_in_site: Some([x, 0.0, 2.0]),
        };
        s.add_alerts(&[alert(1, 4.2, 0.1), alert(2, 5.0, 5.0)]);
        s.add_alerts(&[alert(1, 4.2, 0.1)]); // the same alert in a later snapshot
        let spheres = [
            OverTempTruth {
                position_in_site: [0.0, 0.0, 2.0],
                first_in_two_ir_views_s: Some(3.0),
            },
            OverTempTruth {
                position_in_site: [20.0, 0.0, 2.0],
                first_in_two_ir_views_s: None,
            },
        ];
        let o = s.overtemp(&spheres);
        assert_eq!((o.alerts, o.alerts_false, o.spheres_unalerted), (2, 1, 0));
        assert!((o.delay_s.unwrap() - 1.2).abs() < 1e-12);
        assert!((o.after_start_s.unwrap() - 4.2).abs() < 1e-12);
        // A sphere in view but never alerted: no delay.
        let seen = [OverTempTruth {
            position_in_site: [20.0, 0.0, 2.0],
            first_in_two_ir_views_s: Some(1.0),
        }];
        let o = s.overtemp(&seen);
        assert_eq!(
            (o.alerts_false, o.delay_s, o.spheres_unalerted),
            (2, None, 1)
        );
    }

    #[test]
    fn mot_files_hold_exactly_the_scored_rows() {
        let mut s = Scorer::new(1.0, 1.0);
        let mut young = truth(1, 8.0, 1);
        young.in_view_for_s = 0.2;
        s.add(
            &[truth(0, 0.0, 2), young],
            &host(0.0, vec![track(10, 0.1), track(11, 8.1)]),
            &[],
            &classes(),
        );
        let dir = std::env::temp_dir().join(format!("hil-sim-mot-{}", std::process::id()));
        s.write_mot(&dir).unwrap();
        let gt = std::fs::read_to_string(dir.join("gt_worker.txt")).unwrap();
        let hyp = std::fs::read_to_string(dir.join("hyp_worker.txt")).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(gt, "1,0,0.000000,0.000000,1,1,1,-1,-1,-1\n");
        assert_eq!(hyp, "1,10,0.100000,0.000000,1,1,1,-1,-1,-1\n");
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
