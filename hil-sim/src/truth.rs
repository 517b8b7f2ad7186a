//! Ground truth as the cameras see it: which actors each view sees (with occlusion), their
//! true boxes in distorted or undistorted pixels, and a ground-truth object detector that
//! turns those boxes into detections with realistic errors (box noise, misses, false
//! positives), standing in for the neural detector in fast scenarios.

use crate::render::{bounding_points, cast, projected_bounds, View};
use crate::scenario::DetectorSpec;
use crate::world::ActorState;
use geometry::nalgebra::{Point2, Point3, Vector3};
use geometry::Intrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Share of an actor's sample points that `view` sees unoccluded (by other actors or by the
/// view's terrain) and inside the image.
pub fn visible_fraction(view: &View, actor_index: usize, actors: &[ActorState]) -> f64 {
    let a = &actors[actor_index];
    // Sample points pulled slightly inside the shape so the actor's own surface does not hide them.
    let centre = a.position_in_site + Vector3::new(0.0, 0.0, a.shape.height_m() / 2.0);
    let pts: Vec<Vector3<f64>> = bounding_points(a)
        .iter()
        .map(|p| centre + (p - centre) * 0.9)
        .collect();
    let o = view.origin();
    let (w, h) = (view.camera.width as f64, view.camera.height as f64);
    let mut seen = 0;
    for p in &pts {
        let Some(px) = view.project(p) else { continue };
        if px.x < 0.0 || px.y < 0.0 || px.x > w - 1.0 || px.y > h - 1.0 {
            continue;
        }
        let to = p - o;
        let dist = to.norm();
        let dir = to / dist;
        let blocked = cast(&o, &dir, actors).is_some_and(|hit| {
            let idx = match hit.part {
                crate::render::Part::Body { index } | crate::render::Part::HotSpot { index } => {
                    index
                }
            };
            idx != actor_index && hit.t_m < dist
        }) || view
            .terrain()
            .intersect_ray_distance_m(&o, &dir, dist)
            .is_some_and(|t| t < dist - 1e-3);
        if !blocked {
            seen += 1;
        }
    }
    seen as f64 / pts.len().max(1) as f64
}

/// Box `[x0, y0, x1, y1]` of an actor in the *undistorted* image of `view` with camera
/// matrix `k_new` (pinhole, no distortion), unclipped; `None` if any part is behind.
pub fn undistorted_box(view: &View, actor: &ActorState, k_new: &Intrinsics) -> Option<[f64; 4]> {
    let bounds = projected_bounds(actor, |p| {
        let pc = view
            .site_from_camera
            .inverse_transform_point(&Point3::from(*p));
        (pc.z >= 0.05).then(|| {
            Point2::new(
                k_new.fx * pc.x / pc.z + k_new.cx,
                k_new.fy * pc.y / pc.z + k_new.cy,
            )
        })
    });
    if bounds.behind > 0 {
        return None;
    }
    bounds.extent
}

/// Box of an actor in the *distorted* (raw) image of `view`, unclipped; `None` if any part
/// is behind.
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

/// One emulated detection, in pixels of the image the detector was given.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthDetection {
    /// Site class name.
    pub class: String,
    /// Confidence 0..1.
    pub score: f32,
    /// `[x0, y0, x1, y1]` pixels, clipped to the image.
    pub bbox: [f32; 4],
    /// Truth id of the actor, `None` for a false positive.
    pub truth_id: Option<u32>,
}

/// Emulates a detector from ground truth: projects every sufficiently visible worker and
/// machine into the image, adds Gaussian noise to each box edge, drops some (misses) and adds
/// some false positives, all deterministic in (seed, frame).
#[derive(Debug, Clone)]
pub struct TruthDetector {
    pub spec: DetectorSpec,
    /// Classes a false positive may take.
    pub classes: Vec<String>,
    seed: u64,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller.
    let u1: f64 = rng.random_range(1e-12..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl TruthDetector {
    /// A detector with the scenario's error model.
    pub fn new(spec: DetectorSpec, classes: Vec<String>, seed: u64) -> Self {
        Self {
            spec,
            classes,
            seed,
        }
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
            |a| undistorted_box(view, a, k_new),
            width,
            height,
            actors,
            frame,
        )
    }

    /// Like [`TruthDetector::detect`] with the true box of each actor given by `true_box`
    /// (e.g. [`distorted_box`] for a detector that runs on raw frames).
    pub fn detect_with(
        &self,
        view: &View,
        true_box: impl Fn(&ActorState) -> Option<[f64; 4]>,
        width: u32,
        height: u32,
        actors: &[ActorState],
        frame: u64,
    ) -> Vec<TruthDetection> {
        let mut rng =
            ChaCha8Rng::seed_from_u64(self.seed ^ frame.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let (w, h) = (width as f64, height as f64);
        let mut out = Vec::new();
        for (i, a) in actors.iter().enumerate() {
            let Some(b) = true_box(a) else { continue };
            if b[2] < 0.0 || b[3] < 0.0 || b[0] > w - 1.0 || b[1] > h - 1.0 {
                continue;
            }
            if visible_fraction(view, i, actors) < self.spec.min_visible {
                continue;
            }
            if rng.random_bool(self.spec.miss_rate.clamp(0.0, 1.0)) {
                continue;
            }
            let s = self.spec.box_noise_px;
            let noisy = [
                b[0] + s * normal(&mut rng),
                b[1] + s * normal(&mut rng),
                b[2] + s * normal(&mut rng),
                b[3] + s * normal(&mut rng),
            ];
            let clipped = [
                noisy[0].clamp(0.0, w - 1.0) as f32,
                noisy[1].clamp(0.0, h - 1.0) as f32,
                noisy[2].clamp(0.0, w - 1.0) as f32,
                noisy[3].clamp(0.0, h - 1.0) as f32,
            ];
            if clipped[2] - clipped[0] < 2.0 || clipped[3] - clipped[1] < 2.0 {
                continue;
            }
            out.push(TruthDetection {
                class: a.class.clone(),
                score: rng.random_range(0.72..0.98),
                bbox: clipped,
                truth_id: Some(a.id),
            });
        }
        // False positives: Poisson by inversion (bounded).
        let lambda = self.spec.false_positives_per_frame.max(0.0);
        if lambda > 0.0 && !self.classes.is_empty() {
            let mut k = 0;
            let mut p = (-lambda).exp();
            let mut cdf = p;
            let u: f64 = rng.random_range(0.0..1.0);
            while u > cdf && k < 20 {
                k += 1;
                p *= lambda / k as f64;
                cdf += p;
            }
            for _ in 0..k {
                let bw = rng.random_range(12.0..(w / 6.0).max(13.0));
                let bh = rng.random_range(12.0..(h / 4.0).max(13.0));
                let x0 = rng.random_range(0.0..(w - bw).max(1.0));
                let y0 = rng.random_range(0.0..(h - bh).max(1.0));
                let class = self.classes[rng.random_range(0..self.classes.len())].clone();
                out.push(TruthDetection {
                    class,
                    score: rng.random_range(0.3..0.6),
                    bbox: [x0 as f32, y0 as f32, (x0 + bw) as f32, (y0 + bh) as f32],
                    truth_id: None,
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::look_at;
    use crate::world::{ActorKind, Shape};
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
            hot_spot: None,
        }
    }

    fn view() -> View {
        let cam = Camera {
            width: 320,
            height: 240,
            k: Intrinsics {
                fx: 250.0,
                fy: 250.0,
                cx: 159.5,
                cy: 119.5,
            },
            dist: Distortion::default(),
        };
        View::new(
            cam,
            look_at(Vector3::new(0.0, 0.0, 1.0), Vector3::new(10.0, 0.0, 1.0)),
        )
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
        let spec = DetectorSpec {
            box_noise_px: 0.0,
            ..DetectorSpec::default()
        };
        let det = TruthDetector::new(spec, vec!["worker".into()], 1);
        let k = v.camera.k;
        let d = det.detect(&v, &k, 320, 240, &actors, 0);
        assert_eq!(d.len(), 1);
        // Width of a 0.5 m wide worker at ~8 m: about 250 * 0.5 / 8 ≈ 15.6 px.
        let width = d[0].bbox[2] - d[0].bbox[0];
        assert!((width - 15.6).abs() < 1.5, "{width}");
        assert_eq!(d[0].truth_id, Some(0));
    }

    #[test]
    fn box_noise_has_the_configured_spread_and_misses_the_configured_rate() {
        let v = view();
        let actors = vec![worker(0, 8.0, 1.0)];
        let spec = DetectorSpec {
            box_noise_px: 2.0,
            miss_rate: 0.2,
            ..DetectorSpec::default()
        };
        let det = TruthDetector::new(spec, vec!["worker".into()], 9);
        let exact = undistorted_box(&v, &actors[0], &v.camera.k).unwrap();
        let (mut n, mut sum2) = (0usize, 0.0);
        for f in 0..2000 {
            for d in det.detect(&v, &v.camera.k, 320, 240, &actors, f) {
                sum2 += (d.bbox[0] as f64 - exact[0]).powi(2);
                n += 1;
            }
        }
        let sigma = (sum2 / n as f64).sqrt();
        assert!((sigma - 2.0).abs() < 0.15, "sigma {sigma}");
        let hit_rate = n as f64 / 2000.0;
        assert!((hit_rate - 0.8).abs() < 0.03, "hit rate {hit_rate}");
    }
}
