//! Camera boxes of a scenario: where each stands, where it looks, its two calibrated
//! cameras (RGB and IR) as `geometry::Camera` with their true poses in the site frame (what
//! the renderer and the truth use), their surveyed poses (what the site file says: the true
//! ones with the scenario's `[survey]` error), and the box's timing (free-running cameras,
//! drifting clock; see [`crate::schedule`]).

use crate::scenario::{BoxSpec, CameraModelSpec, Layout, Scenario, SurveySpec};
use crate::schedule::{normal, rng_for, BoxTiming};
use geometry::nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use geometry::{Camera, Distortion, Intrinsics, Iso3};
use rand_chacha::ChaCha8Rng;

/// One virtual camera box.
#[derive(Debug, Clone)]
pub struct BoxRig {
    /// Device id on the wire.
    pub id: u16,
    pub name: String,
    pub rgb: Camera,
    pub ir: Camera,
    /// Pose of the RGB camera (OpenCV frame: x right, y down, z forward) in the site frame.
    pub site_from_rgb: Iso3,
    /// Pose of the IR camera in the site frame.
    pub site_from_ir: Iso3,
    /// The RGB camera's pose as surveyed (written into the site file; not the truth).
    pub surveyed_site_from_rgb: Iso3,
    /// The IR camera's pose as surveyed (written into the site file; not the truth).
    pub surveyed_site_from_ir: Iso3,
    /// When each camera captures and how the box clock drifts.
    pub timing: BoxTiming,
    /// The scenario's settings for this box.
    pub spec: BoxSpec,
}

/// Purpose word of the survey's generator (`schedule::rng_for`).
const SURVEY: u64 = 0x7375_7276_6579_0004;

/// A small rigid error: rotation vector and translation with per-axis σ (radians, metres).
fn small_error(rng: &mut ChaCha8Rng, rot_sigma_rad: f64, trans_sigma_m: f64) -> Iso3 {
    let mut draw = |s: f64| Vector3::new(normal(rng) * s, normal(rng) * s, normal(rng) * s);
    let rot = draw(rot_sigma_rad);
    let trans = draw(trans_sigma_m);
    Iso3::from_parts(
        Translation3::from(trans),
        UnitQuaternion::from_scaled_axis(rot),
    )
}

/// The surveyed `(site_from_rgb, site_from_ir)` of box `id` from its true poses: the mast
/// (the RGB camera frame) gets one rotation error about its own axes and one position error
/// along the site axes, the IR camera keeps its true pose relative to RGB up to a smaller
/// independent error in its own frame (the S1 registration residual). Deterministic in
/// (seed, id).
pub fn surveyed_poses(
    survey: &SurveySpec,
    seed: u64,
    id: u16,
    site_from_rgb: &Iso3,
    site_from_ir: &Iso3,
) -> (Iso3, Iso3) {
    let mut rng = rng_for(seed, SURVEY, id as u64);
    let mast = small_error(
        &mut rng,
        survey.rotation_sigma_deg.to_radians(),
        survey.translation_sigma_m,
    );
    let ir = small_error(
        &mut rng,
        survey.ir_rotation_sigma_deg.to_radians(),
        survey.ir_translation_sigma_m,
    );
    let surveyed_rgb = Iso3::from_parts(
        Translation3::from(site_from_rgb.translation.vector + mast.translation.vector),
        site_from_rgb.rotation * mast.rotation,
    );
    let rgb_from_ir = site_from_rgb.inverse() * site_from_ir;
    let surveyed_ir = surveyed_rgb * rgb_from_ir * ir;
    (surveyed_rgb, surveyed_ir)
}

/// How far the host's RGB rays miss the points they look at, metres: RMS over boxes and
/// over a 2 m grid of the site at a worker's mid-height (0.9 m above the ground) that each
/// camera sees, of the distance from the point to the ray the host draws through the
/// point's true pixel. As surveyed (the site file's poses), and after the host's refinement
/// (each device's `mast_correction_deg`, a site-frame rotation about the surveyed RGB
/// centre; `None` when the host reports no correction for any box). A pose error's cost in
/// the site's own units: a rotation that offsets a position error where the workers are
/// counts as the correction it is.
pub fn ray_miss_rms_m(
    rigs: &[BoxRig],
    devices: &[host::snapshot::DeviceStatus],
    size_m: [f64; 2],
    terrain: &geometry::terrain::Terrain,
) -> (Option<f64>, Option<f64>) {
    let rms = |v: &[f64]| {
        (!v.is_empty()).then(|| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt())
    };
    let (mut survey, mut refined) = (Vec::new(), Vec::new());
    let mut any = false;
    for r in rigs {
        let correction = devices
            .iter()
            .find(|d| d.device == r.id)
            .and_then(|d| d.mast_correction_deg);
        any |= correction.is_some();
        let q = correction.map_or_else(UnitQuaternion::identity, |c| {
            UnitQuaternion::from_scaled_axis(Vector3::new(c[0], c[1], c[2]).map(f64::to_radians))
        });
        let truth = &r.site_from_rgb;
        let surveyed = &r.surveyed_site_from_rgb;
        let centre = surveyed.translation.vector;
        let mut x = 1.0;
        while x < size_m[0] {
            let mut y = 1.0;
            while y < size_m[1] {
                let p = Vector3::new(x, y, terrain.height_at(x, y) + 0.9);
                let in_camera = truth.inverse_transform_point(&Point3::from(p)).coords;
                let seen = r
                    .rgb
                    .project(&in_camera)
                    .is_some_and(|px| r.rgb.contains(&px));
                if seen {
                    // The true pixel's direction in the camera, drawn from the host's pose.
                    let d_cam = in_camera.normalize();
                    for (rotation, out) in [
                        (surveyed.rotation, &mut survey),
                        (q * surveyed.rotation, &mut refined),
                    ] {
                        let d = rotation * d_cam;
                        out.push((p - centre).cross(&d).norm());
                    }
                }
                y += 2.0;
            }
            x += 2.0;
        }
    }
    (rms(&survey), if any { rms(&refined) } else { None })
}

/// A camera model from its scenario spec (fx from the field of view when not given).
pub fn camera_from_spec(spec: &CameraModelSpec) -> Camera {
    let w = spec.width as f64;
    let h = spec.height as f64;
    let fx = spec.fx.unwrap_or_else(|| {
        let hfov = spec.hfov_deg.unwrap_or(60.0).to_radians();
        (w / 2.0) / (hfov / 2.0).tan()
    });
    Camera {
        width: spec.width,
        height: spec.height,
        k: Intrinsics {
            fx,
            fy: spec.fy.unwrap_or(fx),
            cx: spec.cx.unwrap_or((w - 1.0) / 2.0),
            cy: spec.cy.unwrap_or((h - 1.0) / 2.0),
        },
        dist: Distortion::from_array(spec.distortion),
    }
}

/// Pose `site_from_camera` of a camera at `eye` looking at `target` (OpenCV camera frame,
/// image x horizontal), through the shared `geometry::transform::look_at`; a target at the
/// eye looks north.
pub fn look_at(eye: Vector3<f64>, target: Vector3<f64>) -> Iso3 {
    geometry::transform::look_at(eye, target)
        .or_else(|_| geometry::transform::look_at(eye, eye + Vector3::y()))
        .unwrap_or_else(|_| Iso3::translation(eye.x, eye.y, eye.z))
}

/// Generated mast positions for a layout: `height_m` above the ground under each mast.
fn layout_positions(scenario: &Scenario) -> Vec<Vector3<f64>> {
    let ground = crate::world::terrain_of(&scenario.terrain).unwrap_or_default();
    layout_xy(scenario)
        .into_iter()
        .map(|[x, y]| Vector3::new(x, y, ground.height_at(x, y) + scenario.cameras.height_m))
        .collect()
}

/// Generated mast positions (x, y) for a layout.
fn layout_xy(scenario: &Scenario) -> Vec<[f64; 2]> {
    let c = &scenario.cameras;
    let [sx, sy] = scenario.site.size_m;
    let i = c.inset_m;
    let n = c.count;
    match c.layout {
        Layout::Corners => {
            let mut spots = vec![
                [i, i],
                [sx - i, sy - i],
                [sx - i, i],
                [i, sy - i],
                [sx / 2.0, i],
                [sx / 2.0, sy - i],
                [i, sy / 2.0],
                [sx - i, sy / 2.0],
            ];
            // Beyond eight, continue on a ring.
            for k in spots.len()..n {
                let a = k as f64 * 2.399_963;
                spots.push([
                    sx / 2.0 + (sx / 2.0 - i) * a.cos(),
                    sy / 2.0 + (sy / 2.0 - i) * a.sin(),
                ]);
            }
            spots.truncate(n);
            spots
        }
        Layout::Ring => (0..n)
            .map(|k| {
                let a = std::f64::consts::FRAC_PI_4 + k as f64 * std::f64::consts::TAU / n as f64;
                [
                    sx / 2.0 + (sx / 2.0 - i) * std::f64::consts::SQRT_2 * a.cos(),
                    sy / 2.0 + (sy / 2.0 - i) * std::f64::consts::SQRT_2 * a.sin(),
                ]
            })
            .collect(),
        Layout::Perimeter => {
            let (w, h) = (sx - 2.0 * i, sy - 2.0 * i);
            let step = 2.0 * (w + h) / n.max(1) as f64;
            (0..n)
                .map(|k| {
                    // Distance along the fence, counter-clockwise from the south-west corner.
                    let d = (k as f64 + 0.5) * step;
                    if d < w {
                        [i + d, i]
                    } else if d < w + h {
                        [sx - i, i + (d - w)]
                    } else if d < 2.0 * w + h {
                        [sx - i - (d - w - h), sy - i]
                    } else {
                        [i, sy - i - (d - 2.0 * w - h)]
                    }
                })
                .collect()
        }
        // Every box has an explicit position from the layout file (`Scenario::load`).
        Layout::File => (1..=n as u16)
            .map(|id| {
                let p = scenario.box_spec(id).position_m.unwrap_or([0.0; 3]);
                [p[0], p[1]]
            })
            .collect(),
    }
}

/// All boxes of a scenario, ids 1..=count.
pub fn build_rigs(scenario: &Scenario) -> Vec<BoxRig> {
    let c = &scenario.cameras;
    let [sx, sy] = scenario.site.size_m;
    // The default target is the ground at the site centre.
    let centre_z = crate::world::terrain_of(&scenario.terrain)
        .map(|t| t.height_at(sx / 2.0, sy / 2.0))
        .unwrap_or(0.0);
    let default_target = c.look_at_m.unwrap_or([sx / 2.0, sy / 2.0, centre_z]);
    let positions = layout_positions(scenario);
    let rgb = camera_from_spec(&c.rgb);
    let ir = camera_from_spec(&c.ir);
    let ir_offset = Vector3::from(c.ir_offset_m);
    (0..c.count)
        .map(|k| {
            let id = (k + 1) as u16;
            let spec = scenario.box_spec(id);
            let eye = spec.position_m.map(Vector3::from).unwrap_or(positions[k]);
            let target = Vector3::from(spec.look_at_m.unwrap_or(default_target));
            let site_from_rgb = look_at(eye, target);
            let ir_center = site_from_rgb.transform_point(&Point3::from(ir_offset));
            let site_from_ir =
                Iso3::from_parts(Translation3::from(ir_center.coords), site_from_rgb.rotation);
            let (surveyed_site_from_rgb, surveyed_site_from_ir) = surveyed_poses(
                &scenario.survey,
                scenario.seed,
                id,
                &site_from_rgb,
                &site_from_ir,
            );
            BoxRig {
                id,
                name: spec.name.clone().unwrap_or_else(|| format!("box-{id}")),
                rgb,
                ir,
                site_from_rgb,
                site_from_ir,
                surveyed_site_from_rgb,
                surveyed_site_from_ir,
                timing: BoxTiming::for_box(scenario, id),
                spec,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use geometry::nalgebra::Point2;

    fn scenario(seed: u64, survey: &str) -> Scenario {
        Scenario::from_toml(
            &format!(
                r#"
name = "survey"
seed = {seed}
duration_s = 1.0
[site]
size_m = [40.0, 30.0]
[cameras]
count = 16
layout = "ring"
rgb = {{ width = 64, height = 48, hfov_deg = 75.0 }}
ir = {{ width = 32, height = 24, hfov_deg = 50.0 }}
{survey}
"#
            ),
            std::path::Path::new("survey.toml"),
        )
        .unwrap()
    }

    /// Per-axis errors of `surveyed` against `truth`: rotation (degrees, in the camera frame)
    /// and translation (metres, site frame).
    fn errors(truth: &Iso3, surveyed: &Iso3) -> ([f64; 3], [f64; 3]) {
        let r = (truth.rotation.inverse() * surveyed.rotation).scaled_axis();
        let t = surveyed.translation.vector - truth.translation.vector;
        (
            [r.x.to_degrees(), r.y.to_degrees(), r.z.to_degrees()],
            [t.x, t.y, t.z],
        )
    }

    fn rms(v: &[f64]) -> f64 {
        (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
    }

    #[test]
    fn surveyed_poses_differ_from_truth_with_the_configured_spread() {
        let (mut rot, mut trans, mut ir_rot, mut ir_trans) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for seed in 0..40 {
            let s = scenario(seed, "");
            let rigs = build_rigs(&s);
            assert_eq!(
                rigs.iter()
                    .map(|r| (r.surveyed_site_from_rgb, r.surveyed_site_from_ir))
                    .collect::<Vec<_>>(),
                build_rigs(&s)
                    .iter()
                    .map(|r| (r.surveyed_site_from_rgb, r.surveyed_site_from_ir))
                    .collect::<Vec<_>>(),
                "same seed, same survey"
            );
            for r in &rigs {
                let (dr, dt) = errors(&r.site_from_rgb, &r.surveyed_site_from_rgb);
                rot.extend(dr);
                trans.extend(dt);
                // IR relative to RGB, surveyed vs true, in the IR frame.
                let true_rel = r.site_from_rgb.inverse() * r.site_from_ir;
                let surv_rel = r.surveyed_site_from_rgb.inverse() * r.surveyed_site_from_ir;
                let (dr, _) = errors(&true_rel, &surv_rel);
                let dt = (true_rel.inverse() * surv_rel).translation.vector;
                ir_rot.extend(dr);
                ir_trans.extend([dt.x, dt.y, dt.z]);
            }
        }
        // 40 seeds × 16 boxes × 3 axes = 1920 samples: σ within ±6 %.
        let d = SurveySpec::default();
        for (name, got, want) in [
            ("rotation", rms(&rot), d.rotation_sigma_deg),
            ("translation", rms(&trans), d.translation_sigma_m),
            ("IR rotation", rms(&ir_rot), d.ir_rotation_sigma_deg),
            ("IR translation", rms(&ir_trans), d.ir_translation_sigma_m),
        ] {
            assert!(
                (got / want - 1.0).abs() < 0.06,
                "{name}: σ {got} vs configured {want}"
            );
        }
        // The IR camera moves with the mast: its absolute error is the mast's and more.
        let s = scenario(3, "");
        let r = &build_rigs(&s)[0];
        assert_ne!(r.surveyed_site_from_rgb, r.site_from_rgb);
        assert_ne!(r.surveyed_site_from_ir, r.site_from_ir);
        // Another seed, another survey.
        let other = &build_rigs(&scenario(4, ""))[0];
        assert_ne!(other.surveyed_site_from_rgb, r.surveyed_site_from_rgb);
    }

    #[test]
    fn zero_survey_error_is_the_truth() {
        let s = scenario(
            1,
            "[survey]
rotation_sigma_deg = 0.0
translation_sigma_m = 0.0
             ir_rotation_sigma_deg = 0.0
ir_translation_sigma_m = 0.0",
        );
        for r in build_rigs(&s) {
            let (dr, dt) = errors(&r.site_from_rgb, &r.surveyed_site_from_rgb);
            let (ir_dr, ir_dt) = errors(&r.site_from_ir, &r.surveyed_site_from_ir);
            for v in dr.iter().chain(&dt).chain(&ir_dr).chain(&ir_dt) {
                assert!(v.abs() < 1e-9, "{v}");
            }
        }
    }

    #[test]
    fn look_at_puts_target_on_the_optical_axis_with_image_up_towards_sky() {
        let eye = Vector3::new(-2.0, -2.0, 6.0);
        let target = Vector3::new(20.0, 15.0, 0.0);
        let pose = look_at(eye, target);
        let cam = pose.inverse_transform_point(&Point3::from(target));
        assert!(cam.x.abs() < 1e-9 && cam.y.abs() < 1e-9 && cam.z > 0.0);
        // A point above the target appears higher in the image (smaller y).
        let above = pose.inverse_transform_point(&Point3::new(20.0, 15.0, 2.0));
        assert!(above.y < 0.0);
        let model = Camera {
            width: 640,
            height: 480,
            k: Intrinsics {
                fx: 500.0,
                fy: 500.0,
                cx: 319.5,
                cy: 239.5,
            },
            dist: Distortion::default(),
        };
        let px = model.project(&cam.coords).unwrap();
        assert!((px - Point2::new(319.5, 239.5)).norm() < 1e-9);
    }

    #[test]
    fn perimeter_masts_stand_evenly_on_the_fence_line() {
        let s = Scenario::from_toml(
            r#"
name = "perimeter"
seed = 1
duration_s = 1.0
[site]
size_m = [60.0, 40.0]
[cameras]
count = 6
layout = "perimeter"
inset_m = -2.0
rgb = { width = 64, height = 48, hfov_deg = 75.0 }
ir = { width = 32, height = 24, hfov_deg = 50.0 }
"#,
            std::path::Path::new("perimeter.toml"),
        )
        .unwrap();
        // A 64 x 44 m fence, 216 m round: one mast every 36 m, the first 18 m along.
        let want = [
            [16.0, -2.0],
            [52.0, -2.0],
            [62.0, 24.0],
            [44.0, 42.0],
            [8.0, 42.0],
            [-2.0, 16.0],
        ];
        let got = layout_xy(&s);
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g[0] - w[0]).abs() < 1e-9 && (g[1] - w[1]).abs() < 1e-9,
                "{got:?}"
            );
        }
    }
}
