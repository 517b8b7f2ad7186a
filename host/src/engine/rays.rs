//! Stage 2 of fusion: a frame set's detections and heat spots as site-frame rays, each with
//! its own capture time (host clock), through the one camera model (`geometry::Camera` in
//! [`ViewGeom`]).

use super::frame_set::FrameSet;
use super::{view_from_calibration, Engine, CENTROID_NOISE_PX, PIXEL_NOISE_PX};
use crate::fusion::associate::Observation;
use crate::fusion::geom::{iso_from_wire, Ray, ViewGeom};
use crate::snapshot::ObjectKind;
use geometry::undistort::BorderContact;
use nalgebra::Vector3;
use protocol::CameraKind;

/// The rays of one frame set.
#[derive(Debug, Default)]
pub(super) struct SetRays {
    /// Object detections.
    pub objects: Vec<Observation>,
    /// Heat-spot centroids.
    pub heat: Vec<Observation>,
    /// (peak °C, mean °C) per heat observation.
    pub heat_temps: Vec<Option<(f64, f64)>>,
    /// Indices into `objects` seen by a moving camera (a report with `site_from_rig`), with
    /// the device.
    pub moving: Vec<(u16, usize)>,
    /// The IR views of the set (view index, geometry): what they did *not* see is evidence
    /// too (a two-view heat fix that a third IR camera should have seen is a ghost pairing).
    pub ir_views: Vec<(usize, ViewGeom)>,
    /// The views that boxed machines, with those boxes: whether two machine tracks are one
    /// machine is read off them (`super::duplicates`).
    pub machine_views: Vec<MachineView>,
    /// reid hook: each object's appearance descriptor and camera (parallel to `objects`).
    pub appearance: Vec<crate::reid::ObsAppearance>,
    /// Per view (report index), the device and camera rotation (camera → site) of a fixed
    /// RGB camera (`None` for IR, moving or unusable views): the views the extrinsic
    /// refinement learns from.
    pub fixed_rgb: Vec<Option<(u16, nalgebra::UnitQuaternion<f64>)>>,
    /// Per object (parallel to `objects`): no other box of its view touches its box, so no
    /// detected object can have hidden a side of it (a modal box cut at the side has its
    /// centre off the object's axis).
    pub isolated: Vec<bool>,
}

/// One view's machine boxes, pixel-centre coordinates `[x0, y0, x1, y1]`.
#[derive(Debug)]
pub(super) struct MachineView {
    pub geom: ViewGeom,
    pub boxes: Vec<[f64; 4]>,
}

/// A box this close to the raw frame's edge (raw pixels) was cut by it.
const BORDER_MARGIN_PX: f64 = 1.0;
/// Side of a typical detector input (YOLOX-nano's 416): sets the box-edge scatter in image
/// pixels for the detections' margin.
const DETECTOR_INPUT_PX: f64 = 416.0;

/// For each box of one view (`[x0, y0, x1, y1]`, image pixels, y down), whether its bottom
/// edge lies on a nearer box: one whose bottom is lower in the image by more than `margin_px`
/// (on the ground, lower is nearer), whose top is above this bottom by more than that, which
/// covers at least half of this bottom edge, and which is not the same object boxed twice
/// (IoU ≥ 0.7, two classes for one object). A detector's modal box of a half-hidden object
/// ends at the occluder, so that bottom is the occluder's edge, not the object's foot.
/// O(n²) in the view's detections (a report carries at most a few hundred).
pub(super) fn feet_hidden(boxes: &[[f64; 4]], margin_px: f64) -> Vec<bool> {
    let area = |b: &[f64; 4]| (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0);
    boxes
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let width = (a[2] - a[0]).max(1e-9);
            boxes.iter().enumerate().any(|(j, b)| {
                let overlap = a[2].min(b[2]) - a[0].max(b[0]);
                let inter = overlap.max(0.0) * (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
                let iou = inter / (area(a) + area(b) - inter).max(1e-9);
                j != i
                    && b[3] > a[3] + margin_px
                    && b[1] < a[3] - margin_px
                    && overlap >= 0.5 * width
                    && iou < 0.7
            })
        })
        .collect()
}

/// For each box of one view, whether no other box comes within `margin_px` of it.
pub(super) fn isolated_boxes(boxes: &[[f64; 4]], margin_px: f64) -> Vec<bool> {
    boxes
        .iter()
        .enumerate()
        .map(|(i, a)| {
            !boxes.iter().enumerate().any(|(j, b)| {
                j != i
                    && a[0] - margin_px < b[2]
                    && b[0] < a[2] + margin_px
                    && a[1] - margin_px < b[3]
                    && b[1] < a[3] + margin_px
            })
        })
        .collect()
}

/// A worker's box this tall (metres, at the range its bottom gives) is a whole person.
const WHOLE_WORKER_MIN_HEIGHT_M: f64 = 1.3;

/// The association group all machine classes share.
const MACHINE_GROUP: &str = "machine";

impl Engine {
    /// Association group of a site class: machines are one group (a detector mislabels one
    /// machine class as another now and then; the track keeps the majority class), every
    /// other class its own.
    pub(super) fn group_of(&self, class: &str) -> String {
        match self.kind_of(class) {
            ObjectKind::Machine => MACHINE_GROUP.to_string(),
            _ => class.to_string(),
        }
    }

    /// Footprint radius of an object kind: the box bottom sees its near edge, metres.
    pub(super) fn footprint_radius_m(kind: ObjectKind) -> f64 {
        match kind {
            ObjectKind::Worker => 0.2,
            ObjectKind::Machine => 1.0,
            ObjectKind::Equipment => 0.5,
            ObjectKind::Other => 0.3,
        }
    }

    /// Height of a box's top above the ground where its bottom ray meets the ground, metres
    /// (0 when the bottom ray misses the ground).
    fn height_at_foot_m(&self, foot: &Ray, top: &Ray) -> f64 {
        let Some(g) =
            self.params
                .terrain
                .intersect_ray(&foot.origin_m, &foot.dir, self.params.max_range_m)
        else {
            return 0.0;
        };
        let d = Vector3::new(g.x - top.origin_m.x, g.y - top.origin_m.y, 0.0).norm();
        let h = Vector3::new(top.dir.x, top.dir.y, 0.0).norm();
        if h <= 1e-9 {
            return 0.0;
        }
        top.origin_m.z + top.dir.z * d / h - g.z
    }

    /// Turns every report of the set into rays (one report per camera: the set holds one).
    pub(super) fn rays_of(&self, set: &FrameSet) -> SetRays {
        let mut out = SetRays::default();
        for (vi, p) in set.reports.iter().enumerate() {
            out.fixed_rgb.push(None);
            let Some(rt) = self.devices.get(&p.device) else {
                continue;
            };
            let Some(hello) = &rt.hello else { continue };
            let rig = p.report.site_from_rig.and_then(|r| {
                let q = r.rotation_wxyz;
                iso_from_wire(
                    r.translation_m,
                    [q[0] as f64, q[1] as f64, q[2] as f64, q[3] as f64],
                )
            });
            let view: Option<ViewGeom> = if rig.is_some() {
                let cal = match p.report.camera {
                    CameraKind::Rgb => &hello.rgb,
                    CameraKind::Ir => &hello.ir,
                };
                view_from_calibration(cal, rig)
            } else {
                // A fixed camera: its surveyed pose with the mast's refined rotation.
                let view = match p.report.camera {
                    CameraKind::Rgb => rt.rgb,
                    CameraKind::Ir => rt.ir,
                };
                let pivot = rt
                    .rgb
                    .or(view)
                    .map(|v| v.site_from_camera.translation.vector);
                view.zip(pivot)
                    .map(|(v, c)| self.extrinsics.corrected(p.device, v, c))
            };
            let Some(view) = view else { continue };
            if rig.is_none() && p.report.camera == CameraKind::Rgb {
                out.fixed_rgb[vi] = Some((p.device, view.site_from_camera.rotation));
            }
            if p.report.camera == CameraKind::Ir {
                out.ir_views.push((vi, view));
            }
            let lens = &rt.lenses[match p.report.camera {
                CameraKind::Rgb => 0,
                CameraKind::Ir => 1,
            }];
            let (w, h) = (view.camera.width as f64, view.camera.height as f64);
            // A box near the edge of the raw frame, or of the image the box was found in (an
            // RGB image undistorted with alpha 0 is cropped inside the raw frame), was cut.
            // A detector's box edges scatter by 1-2 pixels of its input: the margin is two
            // of them for detections, one pixel for heat spots (whole 2-px cells).
            let cut = |b: [f64; 4], heat: bool| {
                let b = [
                    b[0] / 65535.0 * w,
                    b[1] / 65535.0 * h,
                    b[2] / 65535.0 * w,
                    b[3] / 65535.0 * h,
                ];
                let raw = lens.raw_border_contact(b, BORDER_MARGIN_PX);
                let m = if heat {
                    BORDER_MARGIN_PX
                } else {
                    2.0 * w / DETECTOR_INPUT_PX
                };
                BorderContact {
                    left: raw.left || b[0] <= m,
                    top: raw.top || b[1] <= m,
                    right: raw.right || b[2] >= w - m,
                    bottom: raw.bottom || b[3] >= h - m,
                }
            };
            let time_us = p.aligned_us;
            let boxes: Vec<[f64; 4]> = p
                .report
                .detections
                .iter()
                .map(|d| {
                    let [x0, y0, x1, y1] = d.bbox.0.map(f64::from);
                    [
                        x0 / 65535.0 * w,
                        y0 / 65535.0 * h,
                        x1 / 65535.0 * w,
                        y1 / 65535.0 * h,
                    ]
                })
                .collect();
            let hidden = feet_hidden(&boxes, 2.0 * w / DETECTOR_INPUT_PX);
            let isolated = isolated_boxes(&boxes, 2.0 * w / DETECTOR_INPUT_PX);
            let machine_boxes: Vec<[f64; 4]> = p
                .report
                .detections
                .iter()
                .filter(|d| {
                    hello
                        .classes
                        .get(d.class as usize)
                        .is_some_and(|c| self.kind_of(c) == ObjectKind::Machine)
                })
                .map(|d| {
                    let [x0, y0, x1, y1] = d.bbox.0.map(f64::from);
                    let (u0, v0) = view.pixel_from_quantised(x0, y0);
                    let (u1, v1) = view.pixel_from_quantised(x1, y1);
                    [u0, v0, u1, v1]
                })
                .collect();
            if !machine_boxes.is_empty() && rig.is_none() {
                out.machine_views.push(MachineView {
                    geom: view,
                    boxes: machine_boxes,
                });
            }
            for (di, d) in p.report.detections.iter().enumerate() {
                let Some(class) = hello.classes.get(d.class as usize) else {
                    continue;
                };
                let kind = self.kind_of(class);
                let [x0, y0, x1, y1] = d.bbox.0.map(f64::from);
                let cxq = (x0 + x1) / 2.0;
                if rig.is_some() {
                    out.moving.push((p.device, out.objects.len()));
                }
                let foot = view.ray_through_quantised(cxq, y1);
                let top = view.ray_through_quantised(cxq, y0);
                // A worker whose bottom lies on a nearer box but who is as tall as a person at
                // the range that bottom gives is standing there in full (beside an excavator,
                // under its boom: a machine's box is mostly empty).
                let foot_hidden = hidden[di]
                    && !(kind == ObjectKind::Worker
                        && self.height_at_foot_m(&foot, &top) >= WHOLE_WORKER_MIN_HEIGHT_M);
                // reid hook: the descriptor travels beside the observation.
                out.appearance.push(crate::reid::ObsAppearance {
                    camera: (p.device, p.report.camera),
                    code: p.report.appearance_of(di),
                });
                out.isolated.push(isolated[di]);
                out.objects.push(Observation {
                    view: vi,
                    time_us,
                    group: self.group_of(class),
                    class: class.clone(),
                    // Everything the detector boxes stands on the ground.
                    on_ground: true,
                    // Equipment's bearing halves the angle of its box's sides (a wide
                    // transformer's middle-column rays met centimetres towards the near
                    // cameras); workers and machines keep the middle column, which their
                    // tracking was measured with (with the mid-angle ray, calm's machines
                    // read 0.33 m against 0.17-0.20: HOST.md, Inventory).
                    centre: if kind == ObjectKind::Equipment {
                        view.box_centre_ray(x0, y0, x1, y1)
                    } else {
                        view.ray_through_quantised(cxq, (y0 + y1) / 2.0)
                    },
                    foot,
                    top,
                    sigma_rad: PIXEL_NOISE_PX * view.rad_per_px(),
                    footprint_radius_m: Self::footprint_radius_m(kind),
                    half_width_rad: view
                        .ray_through_quantised(x0, (y0 + y1) / 2.0)
                        .dir
                        .angle(&view.ray_through_quantised(x1, (y0 + y1) / 2.0).dir)
                        / 2.0,
                    score: d.score as f64 / 255.0,
                    cut: cut(d.bbox.0.map(f64::from), false),
                    foot_hidden,
                    footprint_from_width: kind == ObjectKind::Equipment,
                });
            }
            for h in &p.report.heat_spots {
                let [qx, qy] = h.centroid.0.map(f64::from);
                let ray = view.ray_through_quantised(qx, qy);
                out.heat.push(Observation {
                    view: vi,
                    time_us,
                    class: "heat".into(),
                    group: "heat".into(),
                    on_ground: false,
                    centre: ray,
                    foot: ray,
                    top: ray,
                    sigma_rad: CENTROID_NOISE_PX * view.rad_per_px(),
                    footprint_radius_m: 0.0,
                    half_width_rad: 0.0,
                    score: 1.0,
                    cut: cut(h.bbox.0.map(f64::from), true),
                    foot_hidden: false,
                    footprint_from_width: false,
                });
                out.heat_temps.push(h.temperatures_c());
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::feet_hidden;

    #[test]
    fn a_box_ending_on_a_nearer_box_has_its_foot_hidden() {
        let boxes = [
            // Far object whose lower part is behind the near one: its box ends on it.
            [100.0, 50.0, 140.0, 120.0],
            // Near object, lower in the image, covering the far one's bottom edge.
            [90.0, 110.0, 150.0, 200.0],
            // Beside them, nothing in front.
            [300.0, 60.0, 340.0, 150.0],
            // Overlapping the near one's side only (less than half its bottom covered).
            [140.0, 100.0, 200.0, 160.0],
            // The object beside them boxed twice (a second class), bottoms 4 px apart.
            [300.0, 58.0, 341.0, 154.0],
        ];
        assert_eq!(
            feet_hidden(&boxes, 2.0),
            vec![true, false, false, false, false]
        );
    }

    #[test]
    fn a_box_near_another_is_not_isolated() {
        let boxes = [
            [0.0, 0.0, 10.0, 20.0],
            // 1 px right of the first: within the margin.
            [11.0, 0.0, 20.0, 20.0],
            // Far from both.
            [100.0, 0.0, 110.0, 20.0],
        ];
        assert_eq!(super::isolated_boxes(&boxes, 2.0), vec![false, false, true]);
        assert_eq!(super::isolated_boxes(&boxes, 0.5), vec![true, true, true]);
    }
}
