//! Ground truth as the cameras see it: which actors each view sees (with occlusion), their
//! true boxes in distorted or undistorted pixels, and a ground-truth object detector modelled
//! on the real one (YOLOX-nano at 416 px, measured by `edge/examples/detector_curve.rs`, see
//! `hil-sim/data/DETECTOR.md`): visible (modal) boxes, recall, box-edge spread and score by
//! object size in model-input pixels, class confusion between machines and false positives,
//! all deterministic in (seed, actor, frame).

use std::sync::OnceLock;

use crate::render::{cast_among, projected_bounds, View};
use crate::scenario::{DetectorSpec, ModelCurve};
use crate::world::{ActorKind, ActorState, Shape};
use geometry::nalgebra::{Point2, Point3, Vector3};
use geometry::Intrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// ---------------------------------------------------------------------------------------------
// Visibility
// ---------------------------------------------------------------------------------------------

/// What one view sees of one actor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Visibility {
    /// Share of the actor's surface samples that are unoccluded and inside the image.
    pub share: f64,
    /// Bounds `[x0, y0, x1, y1]` of the visible samples (the modal box a real detector
    /// draws), `None` when no sample is visible.
    pub modal_box: Option<[f64; 4]>,
    /// Bounds of every sample that projects (the amodal box), unclipped.
    pub amodal_box: Option<[f64; 4]>,
}

/// Width ÷ height of a standing person's box, the shape the detector curve was measured on
/// (`data/DETECTOR.md`): an object narrower than that is detected like a person as wide.
pub const PERSON_BOX_ASPECT: f64 = 0.4;

/// Points over an actor's surface for visibility and the modal box: a grid on a cylinder's
/// side and top, or on a cuboid's four sides and top, plus its hot sphere. `spacing_px`
/// (the actor's projected size in pixels divided by the grid steps) sets the density so that
/// neighbouring samples are about 1.5 px apart in the image, within bounds on the count.
pub fn surface_samples(actor: &ActorState, size_px: [f64; 2]) -> Vec<Vector3<f64>> {
    const STEP_PX: f64 = 1.5;
    let steps = |px: f64, lo: usize, hi: usize| ((px / STEP_PX).ceil() as usize).clamp(lo, hi);
    let p = actor.position_in_site;
    let mut out = Vec::new();
    match actor.shape {
        Shape::Cylinder { radius_m, height_m } => {
            // Half the circumference faces the camera: its projected width is the box width.
            let n_a = 2 * steps(size_px[0] * std::f64::consts::FRAC_PI_2, 8, 32);
            let n_z = steps(size_px[1], 8, 64);
            for k in 0..n_a {
                let (s, c) = (k as f64 * std::f64::consts::TAU / n_a as f64).sin_cos();
                for j in 0..=n_z {
                    let z = height_m * j as f64 / n_z as f64;
                    out.push(p + Vector3::new(radius_m * c, radius_m * s, z));
                }
            }
            for f in [0.0, 0.5] {
                for k in 0..8 {
                    let (s, c) = (k as f64 * std::f64::consts::TAU / 8.0).sin_cos();
                    out.push(p + Vector3::new(f * radius_m * c, f * radius_m * s, height_m));
                }
            }
        }
        Shape::Cuboid { size_m } => {
            let n = steps(size_px[0].max(size_px[1]), 5, 24);
            let (s, c) = actor.yaw_rad.sin_cos();
            let at = |x: f64, y: f64, z: f64| {
                let (x, y) = (x * size_m[0], y * size_m[1]);
                p + Vector3::new(c * x - s * y, s * x + c * y, z * size_m[2])
            };
            for i in 0..=n {
                let u = i as f64 / n as f64 - 0.5;
                for j in 0..=n {
                    let v = j as f64 / n as f64;
                    out.push(at(u, -0.5, v));
                    out.push(at(u, 0.5, v));
                    out.push(at(-0.5, u, v));
                    out.push(at(0.5, u, v));
                    out.push(at(u, v - 0.5, 1.0));
                }
            }
        }
    }
    out.extend(crate::render::hot_spot_points(actor));
    out
}

/// Visibility of actor `actor_index` from `view` in an image of `width × height` pixels whose
/// projection is `project` (distorted or undistorted). Occlusion is by the other actors only
/// (the actor's own far side does not hide its samples: they bound its silhouette).
pub fn visibility(
    view: &View,
    project: impl Fn(&Vector3<f64>) -> Option<Point2<f64>>,
    width: u32,
    height: u32,
    actor_index: usize,
    actors: &[ActorState],
) -> Visibility {
    let a = &actors[actor_index];
    let bounds = projected_bounds(a, &project);
    let none = Visibility {
        share: 0.0,
        modal_box: None,
        amodal_box: bounds.extent,
    };
    let Some(amodal) = bounds.extent else {
        return none;
    };
    // Only actors whose screen extent overlaps this one's (or that straddle the camera) can
    // hide it.
    let occluders: Vec<usize> = actors
        .iter()
        .enumerate()
        .filter(|(i, other)| {
            if *i == actor_index {
                return false;
            }
            let b = projected_bounds(other, &project);
            b.behind > 0
                || b.extent.is_some_and(|e| {
                    e[0] <= amodal[2] && e[2] >= amodal[0] && e[1] <= amodal[3] && e[3] >= amodal[1]
                })
        })
        .map(|(i, _)| i)
        .collect();
    let samples = surface_samples(a, [amodal[2] - amodal[0], amodal[3] - amodal[1]]);
    let o = view.origin();
    let (w, h) = (width as f64, height as f64);
    let mut seen = 0usize;
    let mut modal = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    for p in &samples {
        let Some(px) = project(p) else { continue };
        if px.x < 0.0 || px.y < 0.0 || px.x > w - 1.0 || px.y > h - 1.0 {
            continue;
        }
        let to = p - o;
        let dist = to.norm();
        let dir = to / dist;
        if !occluders.is_empty()
            && cast_among(&o, &dir, actors, &occluders).is_some_and(|hit| hit.t_m < dist)
        {
            continue;
        }
        // Relief hides what is behind a pad's edge or a slope's crest.
        if !view.terrain().is_flat()
            && view
                .terrain()
                .intersect_ray_distance_m(&o, &dir, dist)
                .is_some_and(|t| t < dist - 1e-3)
        {
            continue;
        }
        seen += 1;
        modal = [
            modal[0].min(px.x),
            modal[1].min(px.y),
            modal[2].max(px.x),
            modal[3].max(px.y),
        ];
    }
    Visibility {
        share: seen as f64 / samples.len().max(1) as f64,
        modal_box: (seen > 0).then_some(modal),
        amodal_box: Some(amodal),
    }
}

/// Share of an actor's surface samples that `view` sees unoccluded and inside its (distorted)
/// image — the same sampling the detector's miss decision uses.
pub fn visible_fraction(view: &View, actor_index: usize, actors: &[ActorState]) -> f64 {
    let (w, h) = (view.camera.width, view.camera.height);
    visibility(view, |p| view.project(p), w, h, actor_index, actors).share
}

/// Pinhole projection into the undistorted image of camera matrix `k_new`.
fn undistorted_projector<'a>(
    view: &'a View,
    k_new: &'a Intrinsics,
) -> impl Fn(&Vector3<f64>) -> Option<Point2<f64>> + 'a {
    move |p| {
        let pc = view
            .site_from_camera
            .inverse_transform_point(&Point3::from(*p));
        (pc.z >= 0.05).then(|| {
            Point2::new(
                k_new.fx * pc.x / pc.z + k_new.cx,
                k_new.fy * pc.y / pc.z + k_new.cy,
            )
        })
    }
}

/// Box `[x0, y0, x1, y1]` of an actor in the *undistorted* image of `view` with camera
/// matrix `k_new` (pinhole, no distortion), unclipped, amodal; `None` if any part is behind.
pub fn undistorted_box(view: &View, actor: &ActorState, k_new: &Intrinsics) -> Option<[f64; 4]> {
    let bounds = projected_bounds(actor, undistorted_projector(view, k_new));
    if bounds.behind > 0 {
        return None;
    }
    bounds.extent
}

/// Box of an actor in the *distorted* (raw) image of `view`, unclipped, amodal; `None` if any
/// part is behind.
pub fn distorted_box(view: &View, actor: &ActorState) -> Option<[f64; 4]> {
    let bounds = projected_bounds(actor, |p| view.project(p));
    if bounds.behind > 0 {
        return None;
    }
    bounds.extent
}

/// How many of `views` see actor `index` with at least `min_visible` of it unoccluded.
pub fn views_seeing(
    views: &[&View],
    index: usize,
    actors: &[ActorState],
    min_visible: f64,
) -> usize {
    views
        .iter()
        .filter(|v| visible_fraction(v, index, actors) >= min_visible)
        .count()
}

// ---------------------------------------------------------------------------------------------
// The measured detector curve
// ---------------------------------------------------------------------------------------------

/// One height bin of a measured detector curve (heights and σ in model-input pixels).
#[derive(Debug, Clone, PartialEq)]
pub struct CurveBin {
    pub height_lo_px: f64,
    pub height_hi_px: f64,
    /// Reference persons measured in the bin.
    pub samples: usize,
    /// Share of them detected (IoU ≥ 0.5, score ≥ the edge's 0.3).
    pub recall: f64,
    /// Robust σ of the left/right box edges (`None`: too few detections to measure).
    pub sigma_x_px: Option<f64>,
    /// Robust σ of the top and bottom edges.
    pub sigma_top_px: Option<f64>,
    pub sigma_bottom_px: Option<f64>,
    /// Score quantiles of the detections.
    pub score_p10: Option<f64>,
    pub score_p50: Option<f64>,
    pub score_p90: Option<f64>,
}

impl CurveBin {
    fn centre_px(&self) -> f64 {
        (self.height_lo_px + self.height_hi_px) / 2.0
    }
}

/// Recall, box-edge σ and score of a real detector against object height in model-input
/// pixels, linearly interpolated between bin centres (flat beyond the first and last).
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorCurve {
    pub bins: Vec<CurveBin>,
}

/// A detector curve that does not parse.
#[derive(Debug, thiserror::Error)]
#[error("detector curve {origin}, line {line}: {message}")]
pub struct CurveError {
    pub origin: String,
    pub line: usize,
    pub message: String,
}

/// The YOLOX-nano 416 px curve, measured by `edge/examples/detector_curve.rs`.
const YOLOX_NANO_416_CSV: &str = include_str!("../data/detector_yolox_nano_416.csv");

impl DetectorCurve {
    /// Parses a curve CSV (`#` comment lines, a header naming the columns, one row per bin;
    /// an empty cell is "not measured").
    pub fn parse(text: &str, origin: &str) -> Result<Self, CurveError> {
        let err = |line: usize, message: String| CurveError {
            origin: origin.to_string(),
            line,
            message,
        };
        let mut header: Option<Vec<String>> = None;
        let mut bins = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line_no = n + 1;
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            let Some(cols) = &header else {
                header = Some(cells.iter().map(|c| c.to_string()).collect());
                continue;
            };
            let cell = |name: &str| -> Result<Option<f64>, CurveError> {
                let i = cols
                    .iter()
                    .position(|c| c == name)
                    .ok_or_else(|| err(line_no, format!("no column `{name}`")))?;
                match cells.get(i).copied().unwrap_or("") {
                    "" => Ok(None),
                    v => v
                        .parse::<f64>()
                        .map(Some)
                        .map_err(|e| err(line_no, format!("`{name}` = {v:?}: {e}"))),
                }
            };
            let need =
                |name: &str| cell(name)?.ok_or_else(|| err(line_no, format!("`{name}` is empty")));
            let bin = CurveBin {
                height_lo_px: need("height_lo")?,
                height_hi_px: need("height_hi")?,
                samples: need("samples")? as usize,
                recall: need("recall")?,
                sigma_x_px: cell("sigma_x_px")?,
                sigma_top_px: cell("sigma_top_px")?,
                sigma_bottom_px: cell("sigma_bottom_px")?,
                score_p10: cell("score_p10")?,
                score_p50: cell("score_median")?,
                score_p90: cell("score_p90")?,
            };
            if !(0.0..=1.0).contains(&bin.recall) || bin.height_hi_px <= bin.height_lo_px {
                return Err(err(line_no, "recall outside 0..=1 or an empty bin".into()));
            }
            if let Some(prev) = bins.last() {
                let prev: &CurveBin = prev;
                if bin.height_lo_px < prev.height_hi_px {
                    return Err(err(line_no, "bins must be in increasing height".into()));
                }
            }
            bins.push(bin);
        }
        if bins.is_empty() {
            return Err(err(0, "no bins".into()));
        }
        for name in [
            "sigma_x_px",
            "sigma_top_px",
            "sigma_bottom_px",
            "score_median",
        ] {
            let any = bins.iter().any(|b| match name {
                "sigma_x_px" => b.sigma_x_px.is_some(),
                "sigma_top_px" => b.sigma_top_px.is_some(),
                "sigma_bottom_px" => b.sigma_bottom_px.is_some(),
                _ => b.score_p50.is_some(),
            });
            if !any {
                return Err(err(0, format!("no bin has `{name}`")));
            }
        }
        Ok(Self { bins })
    }

    /// A built-in curve (parsed once per process).
    pub fn builtin(which: ModelCurve) -> &'static DetectorCurve {
        static YOLOX: OnceLock<DetectorCurve> = OnceLock::new();
        match which {
            ModelCurve::YoloxNano416 => YOLOX.get_or_init(|| {
                // Compiled-in data, checked by a unit test.
                DetectorCurve::parse(YOLOX_NANO_416_CSV, "detector_yolox_nano_416.csv")
                    .expect("the built-in YOLOX-nano curve parses")
            }),
        }
    }

    /// Linear interpolation of `field` over the bins that have it, at `height_px`.
    fn interp(&self, height_px: f64, field: impl Fn(&CurveBin) -> Option<f64>) -> Option<f64> {
        let pts: Vec<(f64, f64)> = self
            .bins
            .iter()
            .filter(|b| b.samples > 0)
            .filter_map(|b| field(b).map(|v| (b.centre_px(), v)))
            .collect();
        let (first, last) = (pts.first()?, pts.last()?);
        if height_px <= first.0 {
            return Some(first.1);
        }
        if height_px >= last.0 {
            return Some(last.1);
        }
        pts.windows(2).find_map(|w| {
            let ((x0, y0), (x1, y1)) = (w[0], w[1]);
            (height_px >= x0 && height_px <= x1)
                .then(|| y0 + (y1 - y0) * (height_px - x0) / (x1 - x0).max(1e-9))
        })
    }

    /// Probability of detecting an object `height_px` tall in the model input.
    pub fn recall(&self, height_px: f64) -> f64 {
        self.interp(height_px, |b| Some(b.recall))
            .unwrap_or(0.0)
            .clamp(0.0, 1.0)
    }

    /// σ of the box edges `[x, top, bottom]` in model-input pixels at `height_px`.
    pub fn sigma_px(&self, height_px: f64) -> [f64; 3] {
        [
            self.interp(height_px, |b| b.sigma_x_px).unwrap_or(0.0),
            self.interp(height_px, |b| b.sigma_top_px).unwrap_or(0.0),
            self.interp(height_px, |b| b.sigma_bottom_px).unwrap_or(0.0),
        ]
    }

    /// Score quantiles `[p10, p50, p90]` of detections at `height_px`.
    pub fn score_quantiles(&self, height_px: f64) -> [f64; 3] {
        let p50 = self.interp(height_px, |b| b.score_p50).unwrap_or(0.5);
        [
            self.interp(height_px, |b| b.score_p10).unwrap_or(p50),
            p50,
            self.interp(height_px, |b| b.score_p90).unwrap_or(p50),
        ]
    }
}

/// A score drawn from quantiles `[p10, p50, p90]` (piecewise-linear inverse CDF, tails
/// extended by a quarter of the neighbouring spread), kept within the edge's `[0.3, 0.99]`.
fn score_from_quantiles(q: [f64; 3], u: f64) -> f64 {
    let knots = [
        (0.0, q[0] - (q[1] - q[0]) / 4.0),
        (0.1, q[0]),
        (0.5, q[1]),
        (0.9, q[2]),
        (1.0, q[2] + (q[2] - q[1]) / 4.0),
    ];
    let s = knots
        .windows(2)
        .find(|w| u <= w[1].0)
        .map_or(knots[4].1, |w| {
            let ((u0, s0), (u1, s1)) = (w[0], w[1]);
            s0 + (s1 - s0) * (u - u0) / (u1 - u0)
        });
    s.clamp(0.3, 0.99)
}

/// Score quantiles `[p10, p50, p90]` of the real detector's false positives (unmatched
/// detections on the measurement canvases, `hil-sim/data/DETECTOR.md`).
pub const FALSE_POSITIVE_SCORES: [f64; 3] = [0.32, 0.39, 0.57];

// ---------------------------------------------------------------------------------------------
// The truth detector
// ---------------------------------------------------------------------------------------------

/// Pixel-centre coordinates (projections) to edge coordinates (boxes), pixels.
pub const EDGE_FROM_CENTRE_PX: f32 = 0.5;

/// One emulated detection, in pixels of the image the detector was given.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthDetection {
    /// Site class name.
    pub class: String,
    /// Confidence 0..1.
    pub score: f32,
    /// `[x0, y0, x1, y1]` pixels, edge coordinates (the image spans 0..width, as a real
    /// detector's boxes), clipped to the image.
    pub bbox: [f32; 4],
    /// Truth id of the actor, `None` for a false positive.
    pub truth_id: Option<u32>,
}

/// Emulates the real detector from ground truth: the visible (modal) box of every
/// sufficiently visible worker, machine and piece of equipment, detected with the measured
/// recall for its size in model-input pixels, with the measured box-edge spread and score;
/// machines sometimes take another machine class; false positives on the ground region.
#[derive(Debug, Clone)]
pub struct TruthDetector {
    pub spec: DetectorSpec,
    /// Classes a false positive may take.
    pub classes: Vec<String>,
    seed: u64,
    curve: &'static DetectorCurve,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller.
    let u1: f64 = rng.random_range(1e-12..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// splitmix64 finaliser: decorrelates the seeds of neighbouring (frame, actor) streams.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Stream id of the false positives (not an actor id).
const FALSE_POSITIVE_STREAM: u64 = u64::MAX;

/// Person and machine sizes a false positive takes (height, width/height), metres.
const FP_PERSON_HEIGHT_M: (f64, f64) = (1.5, 1.9);
const FP_PERSON_ASPECT: (f64, f64) = (0.3, 0.55);
const FP_MACHINE_HEIGHT_M: (f64, f64) = (2.0, 3.5);
const FP_MACHINE_ASPECT: (f64, f64) = (1.0, 2.2);
/// Share of false positives labelled `worker` (when the site has that class).
const FP_WORKER_SHARE: f64 = 0.8;

impl TruthDetector {
    /// A detector with the scenario's error model.
    pub fn new(spec: DetectorSpec, classes: Vec<String>, seed: u64) -> Self {
        let curve = DetectorCurve::builtin(spec.model_curve);
        Self {
            spec,
            classes,
            seed,
            curve,
        }
    }

    /// The measured curve in use.
    pub fn curve(&self) -> &DetectorCurve {
        self.curve
    }

    fn rng(&self, frame: u64, stream: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(mix(self.seed
            ^ mix(frame.wrapping_mul(0x9E37_79B9_7F4A_7C15))
            ^ mix(stream.wrapping_add(1).wrapping_mul(0xD1B5_4A32_D192_ED03))))
    }

    /// Detections of `actors` in the undistorted image (camera matrix `k_new`, size
    /// `width × height`) of `view`, for frame number `frame`.
    pub fn detect(
        &self,
        view: &View,
        k_new: &Intrinsics,
        width: u32,
        height: u32,
        actors: &[ActorState],
        frame: u64,
    ) -> Vec<TruthDetection> {
        self.detect_with(
            view,
            undistorted_projector(view, k_new),
            width,
            height,
            actors,
            frame,
        )
    }

    /// Like [`TruthDetector::detect`] with the image's projection given by `project` (e.g.
    /// `view.project` for a detector that runs on raw, distorted frames).
    pub fn detect_with(
        &self,
        view: &View,
        project: impl Fn(&Vector3<f64>) -> Option<Point2<f64>>,
        width: u32,
        height: u32,
        actors: &[ActorState],
        frame: u64,
    ) -> Vec<TruthDetection> {
        let (w, h) = (width as f64, height as f64);
        // Image px → model-input px: the letterbox of the image the detector is given, or
        // of its finest tile with tiled inference (every object is taken as seen whole in
        // one tile of the finest pass).
        let to_input = edge::tiling::effective_input_scale(
            width,
            height,
            &self.spec.tiling.unwrap_or_default(),
            self.spec.input_size_px,
        );
        let mut machine_classes: Vec<&str> = actors
            .iter()
            .filter(|a| a.kind == ActorKind::Machine)
            .map(|a| a.class.as_str())
            .collect();
        machine_classes.sort_unstable();
        machine_classes.dedup();
        let mut out = Vec::new();
        for (i, a) in actors.iter().enumerate() {
            let bounds = projected_bounds(a, &project);
            if bounds.behind > 0 {
                continue;
            }
            let vis = visibility(view, &project, width, height, i, actors);
            let Some(b) = vis.modal_box else { continue };
            if vis.share < self.spec.min_visible {
                continue;
            }
            let mut rng = self.rng(frame, a.id as u64);
            // Size the curve is read at: a person's box height; for a machine or equipment
            // the height of the person-shaped box it fits in: its height, or its width over a
            // person box's aspect when it is narrower than a person (a 0.6 m breaker 2.2 m
            // tall is as detectable as a person 1.5 m tall, not as one 0.6 m tall).
            let (bw, bh) = (b[2] - b[0], b[3] - b[1]);
            let size_px = match a.kind {
                ActorKind::Worker => bh,
                ActorKind::Machine | ActorKind::Equipment => bh.min(bw / PERSON_BOX_ASPECT),
            } * to_input;
            let p_detect = self.curve.recall(size_px) * (1.0 - self.spec.miss_rate.clamp(0.0, 1.0));
            if !rng.random_bool(p_detect.clamp(0.0, 1.0)) {
                continue;
            }
            let [sx, s_top, s_bottom] = match self.spec.box_noise_px {
                Some(s) => [s; 3],
                None => self.curve.sigma_px(size_px).map(|s| s / to_input),
            };
            let noisy = [
                b[0] + sx * normal(&mut rng),
                b[1] + s_top * normal(&mut rng),
                b[2] + sx * normal(&mut rng),
                b[3] + s_bottom * normal(&mut rng),
            ];
            // The image in pixel-centre coordinates spans -0.5..w-0.5 (edge coordinates 0..w,
            // where the boxes end up below).
            let clipped = [
                noisy[0].clamp(-0.5, w - 0.5) as f32,
                noisy[1].clamp(-0.5, h - 0.5) as f32,
                noisy[2].clamp(-0.5, w - 0.5) as f32,
                noisy[3].clamp(-0.5, h - 0.5) as f32,
            ];
            if clipped[2] - clipped[0] < 2.0 || clipped[3] - clipped[1] < 2.0 {
                continue;
            }
            let score = score_from_quantiles(
                self.curve.score_quantiles(size_px),
                rng.random_range(0.0..1.0),
            );
            let mut class = a.class.clone();
            if a.kind == ActorKind::Machine
                && rng.random_bool(self.spec.class_confusion.clamp(0.0, 1.0))
            {
                let others: Vec<&str> = machine_classes
                    .iter()
                    .copied()
                    .filter(|c| *c != a.class)
                    .collect();
                if !others.is_empty() {
                    class = others[rng.random_range(0..others.len())].to_string();
                }
            }
            out.push(TruthDetection {
                class,
                score: score as f32,
                bbox: clipped,
                truth_id: Some(a.id),
            });
        }
        out.extend(self.false_positives(view, &project, width, height, frame));
        // Projections are pixel-centre coordinates (OpenCV: pixel 0's centre is 0); a real
        // detector's boxes, and the wire's, are edge coordinates (pixel 0 spans 0..1, YOLOX
        // and PIL alike): the same extent is half a pixel further right and down. Without
        // this every simulated box sat half a pixel up-left of the real detector's, a bias
        // shared by every camera that the host's extrinsic refinement read as a mast
        // rotation (seen on realistic: a common 0.03–0.07° yaw).
        for d in &mut out {
            let [x0, y0, x1, y1] = d.bbox;
            let edge = |v: f32, extent: f64| (v + EDGE_FROM_CENTRE_PX).clamp(0.0, extent as f32);
            d.bbox = [edge(x0, w), edge(y0, h), edge(x1, w), edge(y1, h)];
        }
        out
    }

    /// False positives of one frame: a Poisson number of person- or machine-sized boxes
    /// standing on the ground 4–60 m in front of the camera, with the real detector's
    /// false-positive scores.
    fn false_positives(
        &self,
        view: &View,
        project: &impl Fn(&Vector3<f64>) -> Option<Point2<f64>>,
        width: u32,
        height: u32,
        frame: u64,
    ) -> Vec<TruthDetection> {
        let lambda = self.spec.false_positives_per_frame.max(0.0);
        if lambda <= 0.0 || self.classes.is_empty() {
            return Vec::new();
        }
        let mut rng = self.rng(frame, FALSE_POSITIVE_STREAM);
        // Poisson by inversion (bounded).
        let mut k = 0;
        let mut p = (-lambda).exp();
        let mut cdf = p;
        let u: f64 = rng.random_range(0.0..1.0);
        while u > cdf && k < 20 {
            k += 1;
            p *= lambda / k as f64;
            cdf += p;
        }
        let (w, h) = (width as f64, height as f64);
        let o = view.origin();
        let forward = view.site_from_camera.rotation * Vector3::z();
        let heading = forward.y.atan2(forward.x);
        let worker = self.classes.iter().any(|c| c == "worker");
        let others: Vec<&String> = self.classes.iter().filter(|c| *c != "worker").collect();
        let mut out = Vec::new();
        for _ in 0..k {
            let as_worker = others.is_empty() || (worker && rng.random_bool(FP_WORKER_SHARE));
            let class = if as_worker {
                "worker".to_string()
            } else {
                others[rng.random_range(0..others.len())].clone()
            };
            let ((h_lo, h_hi), (a_lo, a_hi)) = if as_worker {
                (FP_PERSON_HEIGHT_M, FP_PERSON_ASPECT)
            } else {
                (FP_MACHINE_HEIGHT_M, FP_MACHINE_ASPECT)
            };
            let size_m = rng.random_range(h_lo..h_hi);
            let aspect = rng.random_range(a_lo..a_hi);
            let score_u = rng.random_range(0.0..1.0);
            // A ground point in front of the camera (log-uniform distance); a few tries to
            // land in the image.
            for _ in 0..16 {
                let d = (4f64.ln() + rng.random_range(0.0..1.0) * (60f64 / 4.0).ln()).exp();
                let bearing = heading + rng.random_range(-1.2..1.2);
                let foot = Vector3::new(o.x + d * bearing.cos(), o.y + d * bearing.sin(), 0.0);
                let head = foot + Vector3::new(0.0, 0.0, size_m);
                let (Some(f), Some(t)) = (project(&foot), project(&head)) else {
                    continue;
                };
                let box_h = f.y - t.y;
                let half_w = box_h * aspect / 2.0;
                if box_h < 4.0 || f.x < 0.0 || f.x > w - 1.0 || f.y > h - 1.0 || t.y < 0.0 {
                    continue;
                }
                let bbox = [
                    (f.x - half_w).clamp(-0.5, w - 0.5) as f32,
                    t.y as f32,
                    (f.x + half_w).clamp(-0.5, w - 0.5) as f32,
                    f.y as f32,
                ];
                out.push(TruthDetection {
                    class,
                    score: score_from_quantiles(FALSE_POSITIVE_SCORES, score_u) as f32,
                    bbox,
                    truth_id: None,
                });
                break;
            }
        }
        out
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::look_at;
    use geometry::{Camera, Distortion};

    fn worker(id: u32, x: f64, y: f64) -> ActorState {
        ActorState {
            id,
            kind: ActorKind::Worker,
            class: "worker".into(),
            position_in_site: Vector3::new(x, y, 0.0),
            yaw_rad: 0.0,
            velocity_m_s: Default::default(),
            shape: Shape::Cylinder {
                radius_m: 0.25,
                height_m: 1.75,
            },
            body_c: 31.0,
            engine_on: false,
            engine_c: 0.0,
            color: [250, 120, 20],
            dress: Default::default(),
            hot_spot: None,
        }
    }

    fn cuboid(
        id: u32,
        kind: ActorKind,
        class: &str,
        x: f64,
        y: f64,
        size_m: [f64; 3],
    ) -> ActorState {
        ActorState {
            kind,
            class: class.into(),
            shape: Shape::Cuboid { size_m },
            ..worker(id, x, y)
        }
    }

    /// A 320×240 camera 1 m above the ground looking along +x.
    fn view() -> View {
        view_sized(320, 240, 250.0)
    }

    fn view_sized(width: u32, height: u32, f: f64) -> View {
        let cam = Camera {
            width,
            height,
            k: Intrinsics {
                fx: f,
                fy: f,
                cx: (width as f64 - 1.0) / 2.0,
                cy: (height as f64 - 1.0) / 2.0,
            },
            dist: Distortion::default(),
        };
        View::new(
            cam,
            look_at(Vector3::new(0.0, 0.0, 1.0), Vector3::new(10.0, 0.0, 1.0)),
        )
    }

    fn quiet(spec: DetectorSpec) -> DetectorSpec {
        DetectorSpec {
            false_positives_per_frame: 0.0,
            ..spec
        }
    }

    #[test]
    fn the_built_in_curve_parses_and_rises_with_size() {
        let c = DetectorCurve::builtin(ModelCurve::YoloxNano416);
        assert!(c.bins.len() >= 5);
        assert!(c.recall(2.0) < 0.2, "{}", c.recall(2.0));
        assert!(c.recall(100.0) > 0.8, "{}", c.recall(100.0));
        // Interpolation is exact at a bin centre and between neighbours in between.
        let b = &c.bins[3];
        assert!((c.recall(b.centre_px()) - b.recall).abs() < 1e-9);
    }

    #[test]
    fn a_curve_with_a_bad_cell_names_the_line() {
        let text = "height_lo,height_hi,samples,recall,sigma_x_px,sigma_top_px,sigma_bottom_px,score_median\n0,4,10,x,,,,\n";
        let e = DetectorCurve::parse(text, "bad.csv").unwrap_err();
        assert_eq!(e.line, 2);
        assert!(e.to_string().contains("bad.csv"), "{e}");
    }

    #[test]
    fn a_worker_behind_another_is_occluded() {
        let v = view();
        let actors = vec![
            worker(0, 6.0, 0.0),
            worker(1, 12.0, 0.0),
            worker(2, 12.0, 3.0),
        ];
        assert!(visible_fraction(&v, 0, &actors) > 0.9);
        assert!(
            visible_fraction(&v, 1, &actors) < 0.3,
            "{}",
            visible_fraction(&v, 1, &actors)
        );
        assert!(visible_fraction(&v, 2, &actors) > 0.9);
    }

    #[test]
    fn noiseless_detector_returns_the_projected_box() {
        let v = view();
        let actors = vec![worker(0, 8.0, 1.0)];
        let spec = quiet(DetectorSpec {
            box_noise_px: Some(0.0),
            ..DetectorSpec::default()
        });
        let det = TruthDetector::new(spec, vec!["worker".into()], 1);
        let k = v.camera.k;
        let d = (0..50)
            .map(|f| det.detect(&v, &k, 320, 240, &actors, f))
            .find(|d| !d.is_empty())
            .expect("detected in one of 50 frames");
        assert_eq!(d.len(), 1);
        // Width of a 0.5 m wide worker at ~8 m: about 250 * 0.5 / 8 ≈ 15.6 px.
        let width = d[0].bbox[2] - d[0].bbox[0];
        assert!((width - 15.6).abs() < 1.5, "{width}");
        assert_eq!(d[0].truth_id, Some(0));
        // Unoccluded, the visible box is the amodal one (up to the sampling).
        let exact = undistorted_box(&v, &actors[0], &k).unwrap();
        for (got, want) in d[0].bbox.iter().zip(exact) {
            assert!(
                ((got - EDGE_FROM_CENTRE_PX) as f64 - want).abs() < 0.5,
                "{:?} vs {exact:?}",
                d[0].bbox
            );
        }
    }

    #[test]
    fn box_noise_override_has_its_spread_and_misses_add_to_the_curve() {
        let v = view();
        let actors = vec![worker(0, 8.0, 1.0)];
        let spec = quiet(DetectorSpec {
            box_noise_px: Some(2.0),
            miss_rate: 0.2,
            ..DetectorSpec::default()
        });
        let det = TruthDetector::new(spec, vec!["worker".into()], 9);
        let exact = undistorted_box(&v, &actors[0], &v.camera.k).unwrap();
        let (mut n, mut sum2) = (0usize, 0.0);
        let frames = 3000;
        for f in 0..frames {
            for d in det.detect(&v, &v.camera.k, 320, 240, &actors, f) {
                sum2 += ((d.bbox[0] - EDGE_FROM_CENTRE_PX) as f64 - exact[0]).powi(2);
                n += 1;
            }
        }
        let sigma = (sum2 / n as f64).sqrt();
        assert!((sigma - 2.0).abs() < 0.15, "sigma {sigma}");
        let h_input = (exact[3] - exact[1]) * 416.0 / 320.0;
        let want = 0.8 * det.curve().recall(h_input);
        let hit_rate = n as f64 / frames as f64;
        assert!(
            (hit_rate - want).abs() < 0.03,
            "hit rate {hit_rate}, want {want}"
        );
    }

    /// Hits of a lone worker at `x_m` over `frames` frames, and its box height in model px.
    fn hit_rate(det: &TruthDetector, v: &View, x_m: f64, frames: u64) -> (f64, f64, Vec<[f32; 4]>) {
        let actors = vec![worker(0, x_m, 0.0)];
        let (w, h) = (v.camera.width, v.camera.height);
        let exact = undistorted_box(v, &actors[0], &v.camera.k).unwrap();
        let h_input = (exact[3] - exact[1]) * 416.0 / w.max(h) as f64;
        let mut boxes = Vec::new();
        for f in 0..frames {
            boxes.extend(
                det.detect(v, &v.camera.k, w, h, &actors, f)
                    .into_iter()
                    .map(|d| d.bbox),
            );
        }
        (boxes.len() as f64 / frames as f64, h_input, boxes)
    }

    #[test]
    fn recall_at_a_bins_height_matches_the_curve() {
        // 1280×720, 80° horizontal field of view: f = 640 / tan 40°.
        let v = view_sized(1280, 720, 640.0 / 40f64.to_radians().tan());
        let det = TruthDetector::new(quiet(DetectorSpec::default()), vec!["worker".into()], 3);
        let curve = det.curve();
        // The bin whose recall is nearest one half, and the distance that puts a worker there.
        let bin = curve
            .bins
            .iter()
            .filter(|b| b.samples > 0)
            .min_by(|a, b| (a.recall - 0.5).abs().total_cmp(&(b.recall - 0.5).abs()))
            .unwrap();
        assert!(
            (0.15..0.85).contains(&bin.recall),
            "the curve has no transition bin: {:?}",
            curve.bins
        );
        let f = v.camera.k.fy;
        let x_m = 1.75 * f * 416.0 / 1280.0 / bin.centre_px();
        let frames = 4000;
        let (rate, h_input, _) = hit_rate(&det, &v, x_m, frames);
        // (The box is a little taller than 1.75 m's projection: the near top rim.)
        assert!(
            (h_input - bin.centre_px()).abs() < 2.0,
            "{h_input} vs {}",
            bin.centre_px()
        );
        let want = curve.recall(h_input);
        let tol = 4.0 * (want * (1.0 - want) / frames as f64).sqrt() + 0.005;
        assert!(
            (rate - want).abs() < tol,
            "recall {rate} at {h_input:.1} px, curve {want}"
        );
        // A worker 40 m away is about 11 model px tall: mostly missed.
        let (far, h_far, _) = hit_rate(&det, &v, 40.0, 1000);
        assert!((h_far - 11.0).abs() < 1.5, "{h_far}");
        assert!(
            (far - curve.recall(h_far)).abs() < 0.06,
            "{far} vs {}",
            curve.recall(h_far)
        );
    }

    #[test]
    fn tiling_reads_the_curve_at_the_tile_scale() {
        // 1280×720, 80°: a worker 25 m away is ~53 image px, 17 model px in the full-frame
        // letterbox (never detected) and 45 in a 3 × 2 tile (493×400 px).
        let v = view_sized(1280, 720, 640.0 / 40f64.to_radians().tan());
        let tiling = site::edge::TilingSettings {
            cols: 3,
            rows: 2,
            overlap: 0.2,
            full_frame: true,
        };
        let spec = quiet(DetectorSpec {
            tiling: Some(tiling),
            ..DetectorSpec::default()
        });
        let det = TruthDetector::new(spec, vec!["worker".into()], 9);
        let untiled = TruthDetector::new(quiet(DetectorSpec::default()), vec!["worker".into()], 9);
        let frames = 3000;
        let (rate, h_full, _) = hit_rate(&det, &v, 25.0, frames);
        let (rate_full, _, _) = hit_rate(&untiled, &v, 25.0, frames);
        let h_tile = h_full * 1280.0 / 493.0;
        assert!((h_tile - 45.0).abs() < 2.0, "{h_tile}");
        let want = det.curve().recall(h_tile);
        assert!(want > 0.3, "{want}");
        let tol = 4.0 * (want * (1.0 - want) / frames as f64).sqrt() + 0.005;
        assert!(
            (rate - want).abs() < tol,
            "tiled recall {rate}, curve {want} at {h_tile:.1} px"
        );
        assert!(
            rate_full < 0.01,
            "full frame recall {rate_full} at {h_full:.1} px"
        );
        // Without the full-frame pass the finest scale is the same.
        let spec = quiet(DetectorSpec {
            tiling: Some(site::edge::TilingSettings {
                full_frame: false,
                ..tiling
            }),
            ..DetectorSpec::default()
        });
        let det2 = TruthDetector::new(spec, vec!["worker".into()], 9);
        assert_eq!(
            hit_rate(&det2, &v, 25.0, 200).2,
            hit_rate(&det, &v, 25.0, 200).2
        );
    }

    #[test]
    fn box_edges_spread_as_the_curve_says() {
        let v = view_sized(1280, 720, 640.0 / 40f64.to_radians().tan());
        let det = TruthDetector::new(quiet(DetectorSpec::default()), vec!["worker".into()], 4);
        let x_m = 20.0;
        let (_, h_input, boxes) = hit_rate(&det, &v, x_m, 4000);
        let actors = [worker(0, x_m, 0.0)];
        let exact = undistorted_box(&v, &actors[0], &v.camera.k).unwrap();
        let n = boxes.len() as f64;
        let sd = |i: usize| {
            (boxes
                .iter()
                .map(|b| (b[i] as f64 - exact[i]).powi(2))
                .sum::<f64>()
                / n)
                .sqrt()
        };
        let [sx, s_top, s_bottom] = det.curve().sigma_px(h_input).map(|s| s * 1280.0 / 416.0);
        for (got, want) in [(sd(0), sx), (sd(1), s_top), (sd(3), s_bottom)] {
            assert!(
                (got - want).abs() < 0.1 * want + 0.1,
                "σ {got} vs curve {want}"
            );
        }
    }

    #[test]
    fn a_half_hidden_worker_has_its_box_bottom_at_the_occluders_top() {
        let v = view();
        let k = v.camera.k;
        // A 0.9 m high cuboid at 6 m hides the lower half of a worker at 10 m.
        let actors = vec![
            worker(0, 10.0, 0.0),
            cuboid(
                1,
                ActorKind::Equipment,
                "transformer",
                6.0,
                0.0,
                [1.0, 2.0, 0.9],
            ),
        ];
        let spec = quiet(DetectorSpec {
            box_noise_px: Some(0.0),
            ..DetectorSpec::default()
        });
        let det = TruthDetector::new(spec, vec!["worker".into(), "transformer".into()], 2);
        let d = (0..50)
            .flat_map(|f| det.detect(&v, &k, 320, 240, &actors, f))
            .find(|d| d.truth_id == Some(0))
            .expect("the worker is detected in one of 50 frames");
        let occluder_top = undistorted_box(&v, &actors[1], &k).unwrap()[1];
        let feet = undistorted_box(&v, &actors[0], &k).unwrap()[3];
        assert!(feet > occluder_top + 10.0, "{feet} {occluder_top}");
        assert!(
            ((d.bbox[3] - EDGE_FROM_CENTRE_PX) as f64 - occluder_top).abs() < 1.5,
            "box bottom {} vs occluder top {occluder_top} (feet at {feet})",
            d.bbox[3]
        );
        let head = undistorted_box(&v, &actors[0], &k).unwrap()[1];
        assert!(((d.bbox[1] - EDGE_FROM_CENTRE_PX) as f64 - head).abs() < 0.5);
    }

    #[test]
    fn machines_take_another_machine_class_at_the_configured_rate() {
        let v = view();
        let k = v.camera.k;
        let actors = vec![
            cuboid(
                0,
                ActorKind::Machine,
                "excavator",
                12.0,
                -3.0,
                [4.0, 2.5, 2.5],
            ),
            cuboid(1, ActorKind::Machine, "truck", 12.0, 3.0, [4.0, 2.5, 2.5]),
        ];
        let det = TruthDetector::new(
            quiet(DetectorSpec::default()),
            vec!["worker".into(), "excavator".into(), "truck".into()],
            5,
        );
        let (mut n, mut confused) = (0usize, 0usize);
        for f in 0..8000 {
            for d in det.detect(&v, &k, 320, 240, &actors, f) {
                n += 1;
                let truth = &actors[d.truth_id.unwrap() as usize].class;
                if d.class != *truth {
                    confused += 1;
                    assert!(d.class == "excavator" || d.class == "truck");
                }
            }
        }
        let rate = confused as f64 / n as f64;
        let tol = 4.0 * (0.03 * 0.97 / n as f64).sqrt();
        assert!(n > 10_000, "{n}");
        assert!((rate - 0.03).abs() < tol, "confusion {rate} over {n}");
    }

    #[test]
    fn false_positives_come_at_the_configured_rate_on_the_ground() {
        let v = view();
        let k = v.camera.k;
        let det = TruthDetector::new(
            DetectorSpec::default(),
            vec!["worker".into(), "excavator".into()],
            6,
        );
        assert_eq!(det.spec.false_positives_per_frame, 0.1);
        let frames = 20_000;
        let mut fps = Vec::new();
        for f in 0..frames {
            fps.extend(det.detect(&v, &k, 320, 240, &[], f));
        }
        let rate = fps.len() as f64 / frames as f64;
        assert!((rate - 0.1).abs() < 0.01, "rate {rate}");
        let workers = fps.iter().filter(|d| d.class == "worker").count() as f64;
        assert!((workers / fps.len() as f64 - FP_WORKER_SHARE).abs() < 0.05);
        for d in &fps {
            assert_eq!(d.truth_id, None);
            // Bottom below the horizon (the camera looks level: the horizon is the centre row).
            assert!(d.bbox[3] > 119.5, "{:?}", d.bbox);
            assert!((0.3..0.99).contains(&d.score), "{}", d.score);
            assert!(d.bbox[3] - d.bbox[1] >= 4.0);
        }
        // Deterministic in (seed, frame).
        assert_eq!(
            det.detect(&v, &k, 320, 240, &[], 77),
            det.detect(&v, &k, 320, 240, &[], 77)
        );
    }
}
