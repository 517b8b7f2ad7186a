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
use crate::inventory::{feet_disagreement_z, EquipmentFix, FootView, TopView};
use crate::snapshot::ObjectKind;
use crate::tracker::{horizontal_sigma_m, Measurement};
use nalgebra::{Matrix3, Vector3};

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
                    let f = self.equipment_fix(obs, &c.members, &fix, t_us);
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
        "tops": f.tops.iter().map(|t| serde_json::json!({
            "o": v3(&t.origin_m), "a": v3(&t.along), "h": t.at_axis_m, "k": t.slope,
            "r": t.radius_m,
        })).collect::<Vec<_>>(),
    })
}
