//! Stage 3 of fusion: objects. Detections of a frame set are associated across views
//! (seeded by the live tracks, each compared at the view's own capture time), the rays of a
//! track's cluster are brought to the set's instant with the track's velocity, and each
//! cluster becomes one fix: a tracker measurement, and for equipment an inventory fix.

use super::rays::SetRays;
use super::{Engine, MAX_MOVING_RAYS};
use crate::fusion::associate::{
    associate, fix_cluster, single_view_cov, Fix, Observation, Seed, ViewFrame,
};
use crate::fusion::geom::angle_deg;
use crate::inventory::{feet_disagreement_z, BoxView, EquipmentFix, FootView, TopView};
use crate::snapshot::ObjectKind;
use crate::tracker::{horizontal_sigma_m, Measurement};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// Moves an observation's rays by `shift_m` (the object's displacement between the view's
/// capture and the set's instant), so the rays point at where the object is at that instant.
fn shifted(o: &Observation, shift_m: Vector3<f64>) -> Observation {
    let mut s = o.clone();
    s.centre.origin_m += shift_m;
    s.foot.origin_m += shift_m;
    s.top.origin_m += shift_m;
    s
}

/// Along a single view's vertical plane a view without a foot says nothing: 1σ there,
/// metres (uninformative next to any track's own spread).
const ALONG_VIEW_SIGMA_M: f64 = 10.0;

/// A view of a tracked object without a usable foot (cut at the bottom) as a measurement:
/// the track's prediction `predicted` moved onto the vertical plane of the view's box-centre
/// ray, with the ray's angular noise across the plane and nothing along it.
fn on_view_plane(o: &Observation, predicted: &Vector3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let f = ViewFrame::at(o, predicted);
    let point = predicted - f.across * f.across.dot(&f.rel);
    (point, f.cov(ALONG_VIEW_SIGMA_M))
}

impl Engine {
    /// The confirmed tracks offered to association, predicted to `t_us`.
    fn seeds(&self, t_us: u64) -> (Vec<Seed>, Vec<u64>) {
        let seeded: Vec<&crate::tracker::Track> =
            self.tracker.tracks.iter().filter(|t| t.confirmed).collect();
        let seeds = seeded
            .iter()
            .map(|t| Seed {
                group: t.group.clone(),
                point_m: self.tracker.predicted_position(t, t_us),
                velocity_m_s: t.velocity(),
                time_us: t_us,
            })
            .collect();
        (seeds, seeded.iter().map(|t| t.id).collect())
    }

    /// Associates and fixes the set's detections; returns the tracker measurements (all at
    /// `t_us`) and feeds equipment fixes to the inventory.
    pub(super) fn fix_objects(&mut self, rays: &SetRays, t_us: u64) -> Vec<Measurement> {
        let (seeds, seed_ids) = self.seeds(t_us);
        let mut clusters = associate(&rays.objects, &self.params, &seeds);
        // reid hook: nearby seeded clusters may swap tracks by appearance.
        self.reid.begin_set();
        self.reid.reassign(
            &mut clusters,
            &rays.objects,
            &rays.appearance,
            &seeds,
            &seed_ids,
            t_us,
        );
        // A tracked object moved between its views' captures: bring every member to `t_us`.
        // New objects have no velocity yet; their views are fused as they are.
        let mut at_instant = rays.objects.clone();
        for c in &clusters {
            let Some(k) = c.seed else { continue };
            let v = seeds[k].velocity_m_s;
            let v = Vector3::new(v.x, v.y, 0.0);
            for &i in &c.members {
                let dt_s = (t_us as f64 - rays.objects[i].time_us as f64) / 1e6;
                at_instant[i] = shifted(&rays.objects[i], v * dt_s);
            }
        }
        let obs = &at_instant;
        let is_moving = |i: usize| rays.moving.iter().any(|&(_, m)| m == i);
        let mut measurements = Vec::new();
        let mut equipment_fixes = Vec::new();
        // Every box in its fixed camera's normalised image, once per set (the edges of the
        // wide items' hull centre and of the footprint fit, and the nearer boxes that may
        // hide them), only when equipment was seen and either is on.
        let any_equipment = obs
            .iter()
            .any(|o| self.kind_of(&o.class) == ObjectKind::Equipment);
        let edges_wanted = self.inventory.footprint_fit || self.inventory.wide_centre;
        let camera_boxes: Vec<Option<CameraBox>> = if any_equipment && edges_wanted {
            obs.iter()
                .map(|o| {
                    let (device, rot) = rays.fixed_rgb.get(o.view).copied().flatten()?;
                    let r = camera_from_site(&rot);
                    normalised_box(o, &r).map(|b| (device, r, b))
                })
                .collect()
        } else {
            Vec::new()
        };
        for c in &clusters {
            let Some(fix) = fix_cluster(obs, c, &self.params) else {
                continue;
            };
            let track = c.seed.map(|k| (seed_ids[k], seeds[k].velocity_m_s));
            self.note_for_extrinsics(obs, c, &fix, track, rays, t_us);
            if self.debug_fixes && self.kind_of(&fix.class) == ObjectKind::Machine {
                let views: Vec<String> = c
                    .members
                    .iter()
                    .map(|&i| {
                        let o = &obs[i];
                        format!(
                            "{}@[{:.0},{:.0}]{}{}{}",
                            o.class,
                            o.centre.origin_m.x,
                            o.centre.origin_m.y,
                            if o.cut.sideways() { " cut" } else { "" },
                            if o.foot_hidden { " hidden" } else { "" },
                            o.ground_point(&self.params)
                                .map(|g| format!(" g=[{:.1},{:.1}]", g.x, g.y))
                                .unwrap_or_default()
                        )
                    })
                    .collect();
                eprintln!(
                    "MCLUSTER t={t_us} [{:.2},{:.2}] seed={:?} tri={} views={views:?}",
                    fix.point_m.x, fix.point_m.y, c.seed, fix.triangulated
                );
            }
            if self.kind_of(&fix.class) == ObjectKind::Equipment {
                // Equipment from fixed cameras: triangulated (or ground) fixes go to the
                // inventory; moving-camera single views are triangulated across frames below.
                let moving_only = c.members.iter().all(|&i| is_moving(i));
                if !moving_only || fix.triangulated {
                    let mut f = self.equipment_fix(obs, &c.members, &fix, t_us);
                    if fix.triangulated && edges_wanted {
                        f.boxes = box_views(obs, &c.members, &camera_boxes);
                    }
                    equipment_fixes.push(f);
                }
            }
            // One view of a tracked worker: its box's horizontal centre puts the worker on a
            // vertical plane through the camera (to a few centimetres), while its range from
            // the box bottom is the weakest thing a view measures (a pixel of the bottom edge
            // is 15 cm at 30 m from a 6 m mast, and a half-hidden worker's modal box ends at
            // the occluder): the fix's covariance says so, and the track keeps its range
            // from the views that triangulate. One view of a machine likewise, with the doubt
            // in where its centre is behind the near edge its box bottom sees (a 7 m truck
            // seen end-on is 3.5 m deep).
            // A box the frame edge or a nearer object cut at the bottom has no foot at all:
            // the view then gives the plane only, the range stays the track's; without a
            // track it places nothing (its ground point is the occluder's edge).
            let kind = self.kind_of(&fix.class);
            let placed_by_feet = matches!(kind, ObjectKind::Worker | ObjectKind::Machine);
            // The view that placed an untriangulated fix: the only one, or the only whole one
            // beside views the frame edge cut (see `fix_cluster`).
            let whole: Vec<usize> = c
                .members
                .iter()
                .copied()
                .filter(|&i| !obs[i].cut.sideways())
                .collect();
            let single = match whole.as_slice() {
                &[i] if placed_by_feet && !fix.triangulated => Some(i),
                _ => None,
            };
            let (point_m, cov_m2) = match (c.seed, single) {
                (Some(k), Some(i)) if !obs[i].foot_seen() => {
                    on_view_plane(&obs[i], &seeds[k].point_at(t_us))
                }
                (None, Some(i)) if !obs[i].foot_seen() => continue,
                (Some(_), Some(i)) => {
                    let depth_sigma_m = match kind {
                        ObjectKind::Machine => obs[i].depth_sigma_m(&fix.point_m),
                        _ => 0.0,
                    };
                    (
                        fix.point_m,
                        single_view_cov(&obs[i], &fix.point_m, depth_sigma_m),
                    )
                }
                _ => (fix.point_m, fix.cov_m2),
            };
            // reid hook: the measurement's appearance and height, in measurement order.
            self.reid.note(&c.members, &rays.appearance, fix.height_m);
            measurements.push(Measurement {
                group: self.group_of(&fix.class),
                class: fix.class.clone(),
                point_m,
                cov_m2,
                views: fix.views,
                extent_m: c
                    .members
                    .first()
                    .map_or(0.0, |&i| obs[i].footprint_radius_m),
                time_us: t_us,
                track_hint: c.seed.map(|k| seed_ids[k]),
            });
        }
        equipment_fixes.extend(self.triangulate_moving(rays, t_us));
        for f in &equipment_fixes {
            let id = self.inventory.add_fix(f);
            if self.debug_fixes {
                eprintln!("EQJSON {}", fix_debug_json(f, id));
                eprintln!(
                    "EQFIX t={} class={} x={:.3} y={:.3} sigma={:.3} h={:?} r={:?} z={:?} item={id:?} from={:?}",
                    f.time_us,
                    f.class,
                    f.point_m.x,
                    f.point_m.y,
                    f.sigma_m,
                    f.height_m,
                    f.radius_m,
                    f.foot_z,
                    f.bearings
                        .iter()
                        .map(|(o, _)| [o.x.round() as i64, o.y.round() as i64])
                        .collect::<Vec<_>>()
                );
            }
        }
        measurements
    }

    /// The inventory fix of an equipment cluster's fix: its point, covariance, every view's
    /// bearing, seen foot and top edge, and how far its feet disagree with it.
    fn equipment_fix(
        &self,
        obs: &[Observation],
        members: &[usize],
        fix: &Fix,
        t_us: u64,
    ) -> EquipmentFix {
        let bearings: Vec<(Vector3<f64>, Vector3<f64>)> = members
            .iter()
            .map(|&i| (obs[i].centre.origin_m, obs[i].centre.dir))
            .collect();
        let mut feet = Vec::new();
        let mut tops = Vec::new();
        for (b, &i) in members.iter().enumerate() {
            let o = &obs[i];
            if fix.triangulated && o.on_ground && o.foot_seen() {
                if let Some(g) = o.ground_point(&self.params) {
                    let f = ViewFrame::at(o, &g);
                    feet.push(FootView {
                        bearing: b,
                        ground_m: g,
                        along: f.along,
                        sigma_m: f.range_sigma_m(o).hypot(o.push_sigma_m(&g)),
                        range_per_height: f.range_m / (-f.rel.z).max(0.5),
                    });
                }
            }
            if let (Some(axis), false) = (fix.centre_m, o.cut.top) {
                let h = Vector3::new(o.top.dir.x, o.top.dir.y, 0.0);
                let hn = h.norm();
                if hn > 1e-9 {
                    let along = h / hn;
                    let ground = self.params.ground_z_at(axis.x, axis.y);
                    let s = (axis - o.top.origin_m).dot(&along);
                    tops.push(TopView {
                        origin_m: o.top.origin_m,
                        along,
                        at_axis_m: o.top.origin_m.z + o.top.dir.z * (s / hn) - ground,
                        slope: -o.top.dir.z / hn,
                        radius_m: fix.radius_m.unwrap_or(0.0),
                    });
                }
            }
        }
        let footless = fix.triangulated && feet.is_empty();
        let foot_z = fix
            .triangulated
            .then(|| feet_disagreement_z(&fix.point_m, &feet, fix.radius_m))
            .flatten();
        let xy = fix.cov_m2.fixed_view::<2, 2>(0, 0).into_owned();
        EquipmentFix {
            time_us: t_us,
            class: fix.class.clone(),
            point_m: fix.point_m,
            height_m: fix.height_m,
            sigma_m: horizontal_sigma_m(&fix.cov_m2),
            radius_m: fix.radius_m,
            ground_seen: fix.triangulated || members.iter().any(|&i| obs[i].foot_seen()),
            foot_z,
            cov_xy: xy.iter().all(|v| v.is_finite()).then_some(xy),
            feet,
            tops: if fix.triangulated { tops } else { Vec::new() },
            footless,
            bearings,
            boxes: Vec::new(),
        }
    }

    /// Equipment seen by a moving camera: triangulated across its frames (S2 Fig. 3.12).
    fn triangulate_moving(&mut self, rays: &SetRays, t_us: u64) -> Vec<EquipmentFix> {
        let mut fixes = Vec::new();
        for &(device, i) in &rays.moving {
            let o = &rays.objects[i];
            if self.kind_of(&o.class) != ObjectKind::Equipment {
                continue;
            }
            let key = (device, o.class.clone());
            let kept = self.moving_rays.entry(key).or_default();
            let mut best: Option<(f64, Vector3<f64>, f64, crate::fusion::geom::Ray)> = None;
            for (r, sigma, _) in kept.iter() {
                if angle_deg(&r.dir, &o.centre.dir) < self.params.min_angle_deg {
                    continue;
                }
                if let Some(t) = crate::fusion::triangulate(
                    &[(*r, *sigma), (o.centre, o.sigma_rad)],
                    self.params.min_angle_deg,
                ) {
                    if t.rms_residual_m <= self.params.max_ray_distance_m / 2.0
                        && best.is_none_or(|b| t.rms_residual_m < b.0)
                    {
                        // The triangulation's own covariance (range × σθ ÷ sin parallax), not
                        // the rays' miss distance, is what the fix is worth.
                        let sigma = horizontal_sigma_m(&t.cov_m2).max(t.rms_residual_m);
                        best = Some((t.rms_residual_m, t.point_m, sigma, *r));
                    }
                }
            }
            kept.push_back((o.centre, o.sigma_rad, o.time_us));
            while kept.len() > MAX_MOVING_RAYS {
                kept.pop_front();
            }
            if let Some((_, p, sigma, earlier)) = best {
                fixes.push(EquipmentFix {
                    time_us: t_us,
                    class: o.class.clone(),
                    point_m: self.params.on_ground(p),
                    height_m: None,
                    sigma_m: sigma.max(0.05),
                    radius_m: None,
                    ground_seen: true,
                    foot_z: None,
                    cov_xy: None,
                    feet: Vec::new(),
                    tops: Vec::new(),
                    footless: false,
                    boxes: Vec::new(),
                    bearings: vec![
                        (earlier.origin_m, earlier.dir),
                        (o.centre.origin_m, o.centre.dir),
                    ],
                });
            }
        }
        fixes
    }
}

/// A box in its fixed camera's normalised image: the device, the site → camera rotation and
/// `[left, right, top, bottom]` ([`normalised_box`]).
type CameraBox = (u16, Matrix3<f64>, [f64; 4]);

/// Site → camera rotation of a camera whose camera → site rotation is `rot`.
fn camera_from_site(rot: &UnitQuaternion<f64>) -> Matrix3<f64> {
    rot.inverse().to_rotation_matrix().into_inner()
}

/// The box of `o` in its camera's normalised image coordinates (`x/z`, `y/z`),
/// `[left, right, top, bottom]`, from its rays: the top and foot rays pass through the box's
/// middle column at its top and bottom rows (exact in the undistorted pinhole image the boxes
/// come in), and the side columns are where two rays on the middle row, equally far either
/// side of that column, are `2·half_width_rad` apart. (The box-centre ray is not used: for
/// equipment it halves the side rays' angle, which is not the middle column.) `None` for a
/// ray behind the camera.
fn normalised_box(o: &Observation, camera_from_site: &Matrix3<f64>) -> Option<[f64; 4]> {
    let n = |d: &Vector3<f64>| {
        let q = camera_from_site * d;
        (q.z > 1e-6).then(|| (q.x / q.z, q.y / q.z))
    };
    let (_, top) = n(&o.top.dir)?;
    let (a, bottom) = n(&o.foot.dir)?;
    let b = (top + bottom) / 2.0;
    let target = 2.0 * o.half_width_rad.max(0.0);
    let angle = |w: f64| Vector3::new(a - w, b, 1.0).angle(&Vector3::new(a + w, b, 1.0));
    let (mut lo, mut hi) = (0.0f64, 4.0f64);
    if angle(hi) < target {
        return None;
    }
    // The angle grows with the half-width: bisection to 4·2⁻⁴⁰.
    for _ in 0..40 {
        let m = 0.5 * (lo + hi);
        if angle(m) < target {
            lo = m;
        } else {
            hi = m;
        }
    }
    let w = 0.5 * (lo + hi);
    Some([a - w, a + w, top, bottom])
}

/// The fixed cameras' boxes of a cluster's members for the footprint fit, with what may
/// hide each edge: the frame edge (the edge is not the object's), or a nearer box of the same
/// view (its bottom lower in the image: on the ground, nearer) over the edge — recorded as
/// the span it covers along the edge (rows for a side, columns for the top or bottom), since
/// a modal box ends at an occluder only where the occluder covers the silhouette's extreme
/// point, which the fit knows and this stage does not. `boxes` is parallel to `obs`
/// ([`normalised_box`] per fixed RGB view).
fn box_views(obs: &[Observation], members: &[usize], boxes: &[Option<CameraBox>]) -> Vec<BoxView> {
    let mut out = Vec::new();
    for &i in members {
        let o = &obs[i];
        let Some(Some((camera, rot, b))) = boxes.get(i) else {
            continue;
        };
        let m = 2.0 * o.sigma_rad;
        let all = Some([f64::NEG_INFINITY, f64::INFINITY]);
        let cut = [
            o.cut.left,
            o.cut.right,
            o.cut.top,
            o.cut.bottom || o.foot_hidden,
        ];
        let mut cover: [Option<[f64; 2]>; 4] = cut.map(|c| if c { all } else { None });
        let mut widen = |k: usize, span: [f64; 2]| {
            cover[k] = Some(match cover[k] {
                Some(c) => [c[0].min(span[0]), c[1].max(span[1])],
                None => span,
            });
        };
        for (j, other) in obs.iter().enumerate() {
            let Some(Some((_, _, ob))) = boxes.get(j) else {
                continue;
            };
            if j == i || other.view != o.view || ob[3] <= b[3] + m {
                continue;
            }
            let overlaps = ob[0] < b[1] + m && ob[1] > b[0] - m && ob[2] < b[3] + m;
            if !overlaps {
                continue;
            }
            let rows = [ob[2] - m, ob[3] + m];
            let cols = [ob[0] - m, ob[1] + m];
            if ob[0] <= b[0] + m {
                widen(0, rows);
            }
            if ob[1] >= b[1] - m {
                widen(1, rows);
            }
            if ob[2] <= b[2] + m {
                widen(2, cols);
            }
            widen(3, cols);
        }
        out.push(BoxView {
            camera: *camera,
            origin_m: o.centre.origin_m,
            camera_from_site: *rot,
            edges: *b,
            cover,
            sigma: o.sigma_rad,
        });
    }
    out
}

/// One inventory fix as a JSON line for `HOST_DEBUG_FIXES` (offline analysis of the feet and
/// tops of fixes near and far from true objects).
fn fix_debug_json(f: &EquipmentFix, item: Option<u64>) -> serde_json::Value {
    let v3 = |v: &Vector3<f64>| [v.x, v.y, v.z];
    serde_json::json!({
        "t": f.time_us,
        "class": f.class,
        "p": v3(&f.point_m),
        "sigma": f.sigma_m,
        "cov": f.cov_xy.map(|c| [c[(0, 0)], c[(0, 1)], c[(1, 1)]]),
        "h": f.height_m,
        "r": f.radius_m,
        "z": f.foot_z,
        "ground_seen": f.ground_seen,
        "footless": f.footless,
        "item": item,
        "views": f.bearings.iter().map(|(o, d)| [o.x, o.y, o.z, d.x, d.y, d.z]).collect::<Vec<_>>(),
        "feet": f.feet.iter().map(|g| serde_json::json!({
            "b": g.bearing, "g": v3(&g.ground_m), "a": v3(&g.along), "s": g.sigma_m,
            "rh": g.range_per_height,
        })).collect::<Vec<_>>(),
        "boxes": f.boxes.iter().map(|b| serde_json::json!({
            "c": b.camera, "o": v3(&b.origin_m), "r": b.camera_from_site.iter().copied().collect::<Vec<f64>>(),
            "e": b.edges, "s": b.cover.map(|c| c.is_none()), "sig": b.sigma,
        })).collect::<Vec<_>>(),
        "tops": f.tops.iter().map(|t| serde_json::json!({
            "o": v3(&t.origin_m), "a": v3(&t.along), "h": t.at_axis_m, "k": t.slope,
            "r": t.radius_m,
        })).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::geom::Ray;
    use geometry::undistort::BorderContact;

    /// A corner mast's camera (6 m at (-2, -2), looking at the ground at (20, 15)): its
    /// centre and site → camera rotation.
    fn camera() -> (Vector3<f64>, Matrix3<f64>) {
        let eye = Vector3::new(-2.0, -2.0, 6.0);
        let f = (Vector3::new(20.0, 15.0, 0.0) - eye).normalize();
        let r = f.cross(&Vector3::z()).normalize();
        let d = f.cross(&r);
        (
            eye,
            Matrix3::from_rows(&[r.transpose(), d.transpose(), f.transpose()]),
        )
    }

    /// An observation of the box `[left, right, top, bottom]` (normalised) as the rays stage
    /// makes it: the bisector of the side columns' rays on the middle row, rays through the
    /// centre column at the top and bottom rows, and the half angle between the side rays.
    fn observation(view: usize, b: [f64; 4]) -> Observation {
        let (eye, r) = camera();
        let ray = |u: f64, v: f64| Ray {
            origin_m: eye,
            dir: (r.transpose() * Vector3::new(u, v, 1.0)).normalize(),
        };
        let (cu, cv) = ((b[0] + b[1]) / 2.0, (b[2] + b[3]) / 2.0);
        let (l, r) = (ray(b[0], cv), ray(b[1], cv));
        Observation {
            view,
            time_us: 0,
            class: "transformer".into(),
            group: "transformer".into(),
            on_ground: true,
            centre: Ray {
                origin_m: eye,
                dir: (l.dir + r.dir).normalize(),
            },
            foot: ray(cu, b[3]),
            top: ray(cu, b[2]),
            sigma_rad: 0.0016,
            footprint_radius_m: 0.5,
            half_width_rad: ray(b[0], cv).dir.angle(&ray(b[1], cv).dir) / 2.0,
            score: 0.9,
            cut: BorderContact::default(),
            foot_hidden: false,
            footprint_from_width: true,
        }
    }

    #[test]
    fn a_box_is_recovered_from_its_rays_and_a_nearer_box_hides_its_edges() {
        let (_, r) = camera();
        let b = [0.31, 0.42, 0.05, 0.21];
        let got = normalised_box(&observation(0, b), &r).expect("a box");
        for (g, w) in got.iter().zip(b) {
            assert!((g - w).abs() < 1e-9, "{got:?} vs {b:?}");
        }
        // A nearer box (its bottom lower) over the right part: the right edge and the
        // bottom are not the object's; the left and top are. A farther box hides nothing;
        // another view's box is not in this image.
        let obs = [
            observation(0, b),
            observation(0, [0.38, 0.5, 0.12, 0.3]),
            observation(0, [0.2, 0.35, 0.0, 0.15]),
            observation(1, [0.2, 0.5, 0.0, 0.4]),
        ];
        let boxes: Vec<_> = obs
            .iter()
            .map(|o| normalised_box(o, &r).map(|b| (1u16, r, b)))
            .collect();
        let v = box_views(&obs, &[0], &boxes);
        assert_eq!(v.len(), 1);
        let m = 2.0 * 0.0016;
        let close = |c: Option<[f64; 2]>, w: [f64; 2]| {
            c.is_some_and(|c| (c[0] - w[0]).abs() < 1e-9 && (c[1] - w[1]).abs() < 1e-9)
        };
        assert!(v[0].cover[0].is_none() && v[0].cover[2].is_none(), "{v:?}");
        assert!(close(v[0].cover[1], [0.12 - m, 0.3 + m]), "{v:?}");
        assert!(close(v[0].cover[3], [0.38 - m, 0.5 + m]), "{v:?}");
        let far = box_views(&obs, &[2], &boxes)[0].cover;
        assert!(far[0].is_none() && far[1].is_some() && far[2].is_none() && far[3].is_some());
    }
}
