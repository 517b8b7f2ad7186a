//! The objective. Ground is cut into square units (S0's "units"); each unit carries the
//! importance of its area (`IV_i`). A camera *views* a unit when a standing worker there is
//! wholly inside its RGB image, no keep-out prism blocks the line to the worker's chest, and
//! the detector's expected recall at the worker's height in model-input pixels is at least
//! `detector.min_recall`. From that:
//!
//! - **coverage** (S0 Eq. 1, read as the importance-weighted share of covered units):
//!   `Σ_i IV_i · n'_i / Σ_i IV_i · n_i`, a unit covered when ≥ 1 camera views it;
//! - **stereo**: the weighted share of units with ≥ 2 views whose rays meet at an angle in
//!   `[min_angle, 180° − min_angle]` (what the host needs for a triangulated fix);
//! - **recall**: the weighted mean of `1 − Π_k (1 − r_k)` over all cameras (expected
//!   probability that at least one camera detects a worker there);
//! - **two_views**: the weighted mean of `P(≥ 2 cameras detect)` from the same per-camera
//!   recalls (independent per frame): where it is low, a worker is often left with one view
//!   or none, and a track that turns then coasts on its old velocity;
//! - **precision**: the weighted mean of `min(1, e_ref / e)`, `e` the ground error of the
//!   unit's best view for a 1 px error of the foot point (`range² / (fx · mast height
//!   above the unit)`: the ray meets the ground at a grazing angle from far away);
//! - **ir**: per hot spot, the best IR camera's pixels per metre (`fx / depth`, spot inside
//!   the IR image and unblocked) over its `min_px_per_m`, capped at 1; weighted mean.
//!
//! The total is the weighted mean of the terms; an infeasible layout (a mast outside the
//! region or in a keep-out area after repair) scores −1, so hard limits are never traded.
//!
//! Workers are projected through the camera the detector really sees: the edge undistorts
//! RGB frames with OpenCV's `alpha = 0` new camera matrix (`edge::stages::UndistortStage`,
//! `geometry::undistort::new_camera_matrix`) and detects in that image — for the barrel
//! lenses here a wider field on the same pixels, so workers ≈ 7 % shorter than through the
//! raw intrinsics; [`detector_camera`] is that camera. IR stays
//! raw (heat spots are found on the raw IR field, then mapped).

use geometry::nalgebra::{Point3, Translation3, Vector3};
use geometry::{Camera, Distortion, Intrinsics, Iso3};

use crate::config::{CameraModel, PlanConfig};
use crate::curve::RecallCurve;
use crate::poly;

/// One ground unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    pub x: f64,
    pub y: f64,
    /// Importance (`IV_i` of its area).
    pub weight: f64,
}

/// A mast as decision variables: position (RGB camera centre), pan and tilt (Eq. 2–3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mast {
    pub position_m: [f64; 3],
    /// Compass of the optical axis, degrees counter-clockwise from +x.
    pub pan_deg: f64,
    /// Below the horizon, degrees.
    pub tilt_deg: f64,
}

impl Mast {
    /// Where the optical axis meets the ground at `ground_z` (a point 100 m ahead when it
    /// never does).
    pub fn look_at_m(&self, ground_z: f64) -> [f64; 3] {
        let [x, y, z] = self.position_m;
        let (p, t) = (self.pan_deg.to_radians(), self.tilt_deg.to_radians());
        let dir = Vector3::new(t.cos() * p.cos(), t.cos() * p.sin(), -t.sin());
        let d = if dir.z < -1e-6 {
            ((z - ground_z) / -dir.z).min(1000.0)
        } else {
            100.0
        };
        [x + d * dir.x, y + d * dir.y, z + d * dir.z]
    }

    /// RGB camera pose in the site frame (image x horizontal, no roll).
    pub fn site_from_rgb(&self) -> Iso3 {
        let (p, t) = (self.pan_deg.to_radians(), self.tilt_deg.to_radians());
        let eye = Vector3::from(self.position_m);
        let dir = Vector3::new(t.cos() * p.cos(), t.cos() * p.sin(), -t.sin());
        geometry::transform::look_at(eye, eye + dir)
            .unwrap_or_else(|_| Iso3::translation(eye.x, eye.y, eye.z))
    }
}

/// Scores of one layout (each term a share in `[0, 1]`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Score {
    pub coverage: f64,
    pub stereo: f64,
    pub recall: f64,
    /// Expected probability that ≥ 2 cameras detect a worker in one frame, weighted mean.
    pub two_views: f64,
    pub precision: f64,
    /// `None` without hot spots.
    pub ir: Option<f64>,
    pub total: f64,
    pub feasible: bool,
}

/// What the map draws per unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellView {
    pub cell: Cell,
    /// Cameras viewing the unit.
    pub views: usize,
    /// Best intersection angle of any two views folded to `[0, 90]`, degrees (0 with < 2).
    pub best_angle_deg: f64,
    /// Expected probability that ≥ 1 camera detects a worker there.
    pub recall: f64,
    /// Expected probability that ≥ 2 cameras detect a worker there in one frame.
    pub two_views: f64,
}

/// `P(≥ 2 detections)` of independent detections with these recalls.
fn at_least_two<I: IntoIterator<Item = f64>>(recalls: I) -> f64 {
    let (p0, p1) = none_and_one(recalls);
    (1.0 - p0 - p1).max(0.0)
}

/// `(P(no detection), P(exactly one))` of independent detections with these recalls.
pub fn none_and_one<I: IntoIterator<Item = f64>>(recalls: I) -> (f64, f64) {
    recalls.into_iter().fold((1.0, 0.0), |(p0, p1), r| {
        (p0 * (1.0 - r), p1 * (1.0 - r) + p0 * r)
    })
}

/// A camera model as `geometry::Camera` (fx from the field of view when not given).
pub fn camera_of(m: &CameraModel) -> Camera {
    let (w, h) = (m.width as f64, m.height as f64);
    let fx = m.fx.unwrap_or_else(|| {
        let hfov = m.hfov_deg.unwrap_or(60.0).to_radians();
        (w / 2.0) / (hfov / 2.0).tan()
    });
    Camera::new(
        m.width,
        m.height,
        Intrinsics {
            fx,
            fy: m.fy.unwrap_or(fx),
            cx: m.cx.unwrap_or((w - 1.0) / 2.0),
            cy: m.cy.unwrap_or((h - 1.0) / 2.0),
        },
        Distortion::from_array(m.distortion),
    )
}

/// OpenCV `alpha` of the undistorted RGB image the edge's detector runs on (the value
/// `edge run` builds its `UndistortStage` with).
pub const DETECTOR_ALPHA: f64 = 0.0;

/// The camera of the image the detector sees: `raw` undistorted with
/// [`DETECTOR_ALPHA`] to the same size (`geometry::undistort::new_camera_matrix`), no
/// distortion left. Equal to `raw` for a camera without distortion.
pub fn detector_camera(raw: &Camera) -> Camera {
    if raw.dist.is_zero() {
        return *raw;
    }
    let (k, _roi) =
        geometry::undistort::new_camera_matrix(raw, DETECTOR_ALPHA, (raw.width, raw.height));
    Camera::new(raw.width, raw.height, k, Distortion::from_array([0.0; 5]))
}

/// One blocking prism with its bounds.
#[derive(Debug, Clone)]
struct Prism {
    polygon: Vec<[f64; 2]>,
    bounds: [f64; 4],
    top_z: f64,
}

/// A camera placed for evaluation.
struct Placed {
    rgb_from_site: Iso3,
    ir_from_site: Iso3,
    centre: Vector3<f64>,
    ir_centre: Vector3<f64>,
}

/// The planning problem ready to evaluate.
#[derive(Debug, Clone)]
pub struct Problem {
    pub config: PlanConfig,
    pub cells: Vec<Cell>,
    /// The RGB camera as calibrated (raw frames; what the site file holds).
    pub rgb: Camera,
    /// The RGB camera the detector sees ([`detector_camera`] of `rgb`): what views,
    /// worker heights and ground precision are computed through.
    pub rgb_seen: Camera,
    pub ir: Camera,
    pub curve: RecallCurve,
    prisms: Vec<Prism>,
    region_bounds: [f64; 4],
    total_weight: f64,
}

/// Decision variables per mast: x, y, height, pan, tilt (each coded in `[0, 1]`).
pub const GENES_PER_MAST: usize = 5;

impl Problem {
    /// Cuts the site into units and prepares cameras, curve and prisms.
    pub fn new(config: PlanConfig, curve: RecallCurve) -> Self {
        let s = &config.site;
        let [x0, y0, x1, y1] = poly::bounds([&s.outline_m]);
        let nx = ((x1 - x0) / s.cell_m).ceil() as usize;
        let ny = ((y1 - y0) / s.cell_m).ceil() as usize;
        let mut cells = Vec::new();
        for iy in 0..ny {
            for ix in 0..nx {
                let p = [
                    x0 + (ix as f64 + 0.5) * s.cell_m,
                    y0 + (iy as f64 + 0.5) * s.cell_m,
                ];
                if !poly::contains(&s.outline_m, p)
                    || config
                        .keepout
                        .iter()
                        .any(|k| poly::contains(&k.polygon_m, p))
                {
                    continue;
                }
                let weight = config
                    .areas
                    .iter()
                    .filter(|a| poly::contains(&a.polygon_m, p))
                    .map(|a| a.weight)
                    .reduce(f64::max)
                    .unwrap_or(s.base_weight);
                cells.push(Cell {
                    x: p[0],
                    y: p[1],
                    weight,
                });
            }
        }
        let prisms = config
            .keepout
            .iter()
            .filter(|k| k.height_m > 0.0)
            .map(|k| Prism {
                bounds: poly::bounds([&k.polygon_m]),
                polygon: k.polygon_m.clone(),
                top_z: s.ground_z_m + k.height_m,
            })
            .collect();
        let region_bounds = poly::bounds(&config.masts.region_m);
        let total_weight = cells.iter().map(|c| c.weight).sum();
        let rgb = camera_of(&config.cameras.rgb);
        Self {
            rgb_seen: detector_camera(&rgb),
            rgb,
            ir: camera_of(&config.cameras.ir),
            config,
            cells,
            curve,
            prisms,
            region_bounds,
            total_weight,
        }
    }

    /// Number of genes of a layout.
    pub fn genes(&self) -> usize {
        self.config.masts.count * GENES_PER_MAST
    }

    /// Decodes genes in `[0, 1]` to masts; a position outside the feasible region is moved
    /// to the nearest point of the region's boundary. `None` if a mast still lies in a
    /// keep-out area.
    pub fn decode(&self, genes: &[f64]) -> Option<Vec<Mast>> {
        let m = &self.config.masts;
        let [bx0, by0, bx1, by1] = self.region_bounds;
        let lerp = |r: [f64; 2], g: f64| r[0] + (r[1] - r[0]) * g.clamp(0.0, 1.0);
        let mut out = Vec::with_capacity(m.count);
        for g in genes.chunks_exact(GENES_PER_MAST) {
            let mut p = [lerp([bx0, bx1], g[0]), lerp([by0, by1], g[1])];
            if !m.region_m.iter().any(|r| poly::contains(r, p)) {
                p = m
                    .region_m
                    .iter()
                    .map(|r| poly::nearest_on_boundary(r, p))
                    .min_by(|a, b| {
                        let da = (a[0] - p[0]).hypot(a[1] - p[1]);
                        let db = (b[0] - p[0]).hypot(b[1] - p[1]);
                        da.total_cmp(&db)
                    })?;
            }
            if self.in_keepout(p) {
                return None;
            }
            out.push(Mast {
                position_m: [
                    p[0],
                    p[1],
                    self.config.site.ground_z_m + lerp(m.height_m, g[2]),
                ],
                pan_deg: lerp(m.pan_deg, g[3]),
                tilt_deg: lerp(m.tilt_deg, g[4]),
            });
        }
        Some(out)
    }

    fn in_keepout(&self, p: [f64; 2]) -> bool {
        self.config
            .keepout
            .iter()
            .any(|k| poly::contains(&k.polygon_m, p))
    }

    /// True when every mast respects Eq. 2–3 and the keep-out areas (boundary points of the
    /// region count as inside, within 1 mm).
    pub fn feasible(&self, masts: &[Mast]) -> bool {
        let m = &self.config.masts;
        let eps = 1e-3;
        masts.len() == m.count
            && masts.iter().all(|mast| {
                let p = [mast.position_m[0], mast.position_m[1]];
                let in_region = m.region_m.iter().any(|r| {
                    poly::contains(r, p) || {
                        let q = poly::nearest_on_boundary(r, p);
                        (q[0] - p[0]).hypot(q[1] - p[1]) < eps
                    }
                });
                let h = mast.position_m[2] - self.config.site.ground_z_m;
                in_region
                    && !self.in_keepout(p)
                    && h >= m.height_m[0] - eps
                    && h <= m.height_m[1] + eps
                    && mast.pan_deg >= m.pan_deg[0] - eps
                    && mast.pan_deg <= m.pan_deg[1] + eps
                    && mast.tilt_deg >= m.tilt_deg[0] - eps
                    && mast.tilt_deg <= m.tilt_deg[1] + eps
            })
    }

    /// The score of genes (−1 total when infeasible).
    pub fn score_genes(&self, genes: &[f64]) -> Score {
        match self.decode(genes) {
            Some(masts) => self.score(&masts),
            None => Score {
                total: -1.0,
                ..Score::default()
            },
        }
    }

    /// The score of masts; infeasible masts score −1.
    pub fn score(&self, masts: &[Mast]) -> Score {
        if !self.feasible(masts) {
            return Score {
                total: -1.0,
                ..Score::default()
            };
        }
        let poses: Vec<Iso3> = masts.iter().map(Mast::site_from_rgb).collect();
        let mut s = self.score_poses(&poses);
        s.feasible = true;
        s
    }

    fn place(&self, poses: &[Iso3]) -> Vec<Placed> {
        let off = Vector3::from(self.config.cameras.ir_offset_m);
        poses
            .iter()
            .map(|site_from_rgb| {
                let ir_c = site_from_rgb.transform_point(&Point3::from(off)).coords;
                let site_from_ir =
                    Iso3::from_parts(Translation3::from(ir_c), site_from_rgb.rotation);
                Placed {
                    rgb_from_site: site_from_rgb.inverse(),
                    ir_from_site: site_from_ir.inverse(),
                    centre: site_from_rgb.translation.vector,
                    ir_centre: ir_c,
                }
            })
            .collect()
    }

    /// True when a keep-out prism blocks the segment `a`–`b` (its last 1 % excluded).
    fn blocked(&self, a: &Vector3<f64>, b: &Vector3<f64>) -> bool {
        self.prisms.iter().any(|p| {
            let [x0, y0, x1, y1] = p.bounds;
            if a.x.max(b.x) < x0 || a.x.min(b.x) > x1 || a.y.max(b.y) < y0 || a.y.min(b.y) > y1 {
                return false;
            }
            poly::segment_inside(&p.polygon, [a.x, a.y], [b.x, b.y])
                .iter()
                .any(|&[t0, t1]| {
                    let t1 = t1.min(0.99);
                    t1 > t0 && (a.z + (b.z - a.z) * t0).min(a.z + (b.z - a.z) * t1) < p.top_z
                })
        })
    }

    /// Per camera, the expected recall of a worker at `cell` (0 when out of view or
    /// blocked), the unit direction from the worker's chest to the camera and the ground
    /// error of a 1 px foot-point error, metres.
    fn views_of(&self, placed: &[Placed], cell: &Cell, out: &mut Vec<(f64, Vector3<f64>, f64)>) {
        out.clear();
        let z = self.config.site.ground_z_m;
        let h = self.config.site.worker_height_m;
        let foot = Vector3::new(cell.x, cell.y, z);
        let head = Vector3::new(cell.x, cell.y, z + h);
        let chest = Vector3::new(cell.x, cell.y, z + 0.6 * h);
        let scale = self.config.detector.model_px_per_image_px;
        for c in placed {
            let cam = &self.rgb_seen;
            let r = match (
                cam.project_world(&c.rgb_from_site, &foot),
                cam.project_world(&c.rgb_from_site, &head),
            ) {
                (Some(f), Some(hd)) if cam.contains(&f) && cam.contains(&hd) => {
                    if self.blocked(&c.centre, &chest) {
                        0.0
                    } else {
                        self.curve.recall((f - hd).norm() * scale)
                    }
                }
                _ => 0.0,
            };
            let d = (c.centre - chest).normalize();
            let up = (c.centre.z - z).max(0.1);
            let err = (c.centre - foot).norm_squared() / (self.rgb_seen.k.fx * up);
            out.push((r, d, err));
        }
    }

    /// The score of RGB camera poses (IR poses follow by `ir_offset_m`); no feasibility
    /// check (used for layouts that did not come from this problem, e.g. `corners`).
    pub fn score_poses(&self, poses: &[Iso3]) -> Score {
        let placed = self.place(poses);
        let min_r = self.config.detector.min_recall;
        let cos_max = self.config.objective.min_angle_deg.to_radians().cos();
        let e_ref = self.config.objective.precision_ref_m;
        let (mut cov, mut st, mut rec, mut two, mut prec) = (0.0, 0.0, 0.0, 0.0, 0.0);
        let mut v = Vec::with_capacity(placed.len());
        for cell in &self.cells {
            self.views_of(&placed, cell, &mut v);
            let mut miss = 1.0;
            let mut any = false;
            let mut pair = false;
            let mut best_err = f64::INFINITY;
            for (i, (ri, di, ei)) in v.iter().enumerate() {
                miss *= 1.0 - ri;
                if *ri >= min_r {
                    any = true;
                    best_err = best_err.min(*ei);
                    if !pair {
                        pair = v[i + 1..]
                            .iter()
                            .any(|(rj, dj, _)| *rj >= min_r && di.dot(dj).abs() <= cos_max);
                    }
                }
            }
            if any {
                prec += cell.weight * (e_ref / best_err).min(1.0);
            }
            let w = cell.weight;
            if any {
                cov += w;
            }
            if pair {
                st += w;
            }
            rec += w * (1.0 - miss);
            two += w * at_least_two(v.iter().map(|t| t.0));
        }
        let tw = self.total_weight.max(f64::MIN_POSITIVE);
        let ir = self.ir_score(&placed);
        let o = &self.config.objective;
        let mut terms = vec![
            (o.coverage, cov / tw),
            (o.stereo, st / tw),
            (o.recall, rec / tw),
            (o.two_views, two / tw),
            (o.precision, prec / tw),
        ];
        if let Some(ir) = ir {
            terms.push((o.ir, ir));
        }
        let wsum: f64 = terms.iter().map(|t| t.0).sum();
        let total = if wsum > 0.0 {
            terms.iter().map(|(w, t)| w * t).sum::<f64>() / wsum
        } else {
            0.0
        };
        Score {
            coverage: cov / tw,
            stereo: st / tw,
            recall: rec / tw,
            two_views: two / tw,
            precision: prec / tw,
            ir,
            total,
            feasible: true,
        }
    }

    fn ir_score(&self, placed: &[Placed]) -> Option<f64> {
        let hot = &self.config.hot;
        let tw: f64 = hot.iter().map(|h| h.weight).sum();
        if hot.is_empty() || tw <= 0.0 {
            return None;
        }
        let s: f64 = hot
            .iter()
            .map(|h| {
                let p = Vector3::from(h.position_m);
                let best = placed
                    .iter()
                    .filter_map(|c| {
                        let px = self.ir.project_world(&c.ir_from_site, &p)?;
                        if !self.ir.contains(&px) || self.blocked(&c.ir_centre, &p) {
                            return None;
                        }
                        let depth = (c.ir_from_site * Point3::from(p)).z;
                        Some(self.ir.k.fx / depth)
                    })
                    .fold(0.0, f64::max);
                h.weight * (best / h.min_px_per_m).min(1.0)
            })
            .sum();
        Some(s / tw)
    }

    /// Views, best angle and detection probability per unit (for the map).
    pub fn cell_views(&self, poses: &[Iso3]) -> Vec<CellView> {
        let placed = self.place(poses);
        let min_r = self.config.detector.min_recall;
        let mut v = Vec::new();
        self.cells
            .iter()
            .map(|cell| {
                self.views_of(&placed, cell, &mut v);
                let seen: Vec<&Vector3<f64>> = v
                    .iter()
                    .filter(|(r, _, _)| *r >= min_r)
                    .map(|(_, d, _)| d)
                    .collect();
                let mut best: f64 = 0.0;
                for i in 0..seen.len() {
                    for j in i + 1..seen.len() {
                        let a = seen[i].dot(seen[j]).abs().min(1.0).acos().to_degrees();
                        best = best.max(a);
                    }
                }
                CellView {
                    cell: *cell,
                    views: seen.len(),
                    best_angle_deg: best,
                    recall: 1.0 - v.iter().map(|(r, _, _)| 1.0 - r).product::<f64>(),
                    two_views: at_least_two(v.iter().map(|t| t.0)),
                }
            })
            .collect()
    }
}
