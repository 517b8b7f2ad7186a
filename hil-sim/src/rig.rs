//! Camera boxes of a scenario: where each stands, where it looks, and its two calibrated
//! cameras (RGB and IR) as `geometry::Camera` with their poses in the site frame.

use crate::scenario::{BoxSpec, CameraModelSpec, Layout, Scenario};
use geometry::nalgebra::{Point3, Translation3, Vector3};
use geometry::{Camera, Distortion, Intrinsics, Iso3};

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
    /// The scenario's settings for this box.
    pub spec: BoxSpec,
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

/// Generated mast positions for a layout.
fn layout_positions(scenario: &Scenario) -> Vec<Vector3<f64>> {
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
                .into_iter()
                .map(|[x, y]| Vector3::new(x, y, c.height_m))
                .collect()
        }
        Layout::Ring => (0..n)
            .map(|k| {
                let a = std::f64::consts::FRAC_PI_4 + k as f64 * std::f64::consts::TAU / n as f64;
                Vector3::new(
                    sx / 2.0 + (sx / 2.0 - i) * std::f64::consts::SQRT_2 * a.cos(),
                    sy / 2.0 + (sy / 2.0 - i) * std::f64::consts::SQRT_2 * a.sin(),
                    c.height_m,
                )
            })
            .collect(),
    }
}

/// All boxes of a scenario, ids 1..=count.
pub fn build_rigs(scenario: &Scenario) -> Vec<BoxRig> {
    let c = &scenario.cameras;
    let [sx, sy] = scenario.site.size_m;
    let default_target = c.look_at_m.unwrap_or([sx / 2.0, sy / 2.0, 0.0]);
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
            BoxRig {
                id,
                name: spec.name.clone().unwrap_or_else(|| format!("box-{id}")),
                rgb,
                ir,
                site_from_rgb,
                site_from_ir,
                spec,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use geometry::nalgebra::Point2;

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
}
