//! Stage 4 of fusion: heat. Heat-spot rays of a frame set are associated across IR views
//! and triangulated; a fix on a worker or a machine is that object's own warmth (a body, a
//! running engine) and only feeds the machine's operating state; any other fix goes to the
//! heat map of static sources, which alerts on over-temperature once a source persists.

use super::rays::SetRays;
use super::{Engine, ENGINE_MIN_C};
use crate::fusion::associate::{associate, fix_cluster, Cluster};
use crate::snapshot::{AlertKind, ObjectKind};
use crate::tracker::Measurement;
use nalgebra::Vector3;

/// Reach of a machine's warmth from its track, horizontally: half the length of a 7 m truck
/// plus margin (the engine may sit at either end), metres.
const MACHINE_BODY_RADIUS_M: f64 = 4.0;
/// A source this close to a machine (horizontally) is its engine: the engine bay of a 6–7 m
/// machine is its rear third, 2–3.5 m from its centre (seen in calm: 3.5 m). Smaller than the
/// body radius so that a truck passing equipment does not erase its source, metres.
const MACHINE_ENGINE_RADIUS_M: f64 = 3.5;
/// The warmest a body (a worker) is: skin and clothes in the sun, °C.
const BODY_MAX_C: f64 = 42.0;
/// Height of a machine's warmth above its track's ground point, metres.
const MACHINE_BODY_HEIGHT_M: f64 = 5.0;

impl Engine {
    /// Whether an IR view of the set that is not among `members` sees `point` inside its
    /// image (15 px from the border) and reports no heat spot within 3 px of it.
    fn contradicted(rays: &SetRays, members: &[usize], point: &Vector3<f64>) -> bool {
        let member_views: Vec<usize> = members.iter().map(|&i| rays.heat[i].view).collect();
        rays.ir_views.iter().any(|(vi, view)| {
            if member_views.contains(vi) {
                return false;
            }
            let Some((u, v)) = view.project(point) else {
                return false;
            };
            let (w, h) = (view.camera.width as f64, view.camera.height as f64);
            if u < 15.0 || v < 15.0 || u > w - 15.0 || v > h - 15.0 {
                return false;
            }
            let tolerance_rad = 3.0 * view.rad_per_px();
            let to = (point - view.site_from_camera.translation.vector).normalize();
            !rays
                .heat
                .iter()
                .filter(|o| o.view == *vi)
                .any(|o| o.centre.dir.dot(&to).clamp(-1.0, 1.0).acos() <= tolerance_rad)
        })
    }

    /// Where warm bodies are at `t_us`: (ground point, horizontal radius, height, hottest
    /// warmth it explains °C) of every worker and machine, tracked (tentative tracks too: a
    /// machine's engine is hot from its first frame, before its track is confirmed) or fixed
    /// in this very set. A body explains at most `BODY_MAX_C`: a worker standing at an
    /// overheating transformer must not hide it.
    fn warm_bodies(&self, t_us: u64, fixes: &[Measurement]) -> Vec<(Vector3<f64>, f64, f64, f64)> {
        let body = |kind: ObjectKind| match kind {
            ObjectKind::Worker => Some((0.6, 2.5, BODY_MAX_C)),
            ObjectKind::Machine => {
                Some((MACHINE_BODY_RADIUS_M, MACHINE_BODY_HEIGHT_M, f64::INFINITY))
            }
            _ => None,
        };
        let tracked = self.tracker.tracks.iter().filter_map(|t| {
            let (r, h, c) = body(self.kind_of(&t.class))?;
            Some((self.tracker.predicted_position(t, t_us), r, h, c))
        });
        let fixed = fixes.iter().filter_map(|m| {
            let (r, h, c) = body(self.kind_of(&m.class))?;
            Some((m.point_m, r, h, c))
        });
        tracked.chain(fixed).collect()
    }

    /// Fuses the set's heat spots: engine heat for operating states, static sources to the
    /// heat map (and over-temperature alerts).
    pub(super) fn fuse_heat(&mut self, rays: &SetRays, fixes: &[Measurement], t_us: u64) {
        let bodies = self.warm_bodies(t_us, fixes);
        // A "source" that a confirmed machine, seen now, stands on was its engine all along
        // (tentative tracks and single fixes may be false positives: they must not erase a
        // transformer's source).
        let machines: Vec<Vector3<f64>> = self
            .tracker
            .tracks
            .iter()
            .filter(|t| {
                t.confirmed
                    && !self.is_lost(t.last_seen_us, t_us)
                    && self.kind_of(&t.class) == ObjectKind::Machine
            })
            .map(|t| self.tracker.predicted_position(t, t_us))
            .collect();
        self.heat
            .forget_near(&machines, MACHINE_ENGINE_RADIUS_M, MACHINE_BODY_HEIGHT_M);
        self.end_heat_alerts();
        // Machines seen recently (lost ones too, at their last fix), for the alert rule.
        let machines_near: Vec<Vector3<f64>> = self
            .tracker
            .tracks
            .iter()
            .filter(|t| t.confirmed && self.kind_of(&t.class) == ObjectKind::Machine)
            .map(|t| t.position())
            .collect();
        let on_body = |q: &Vector3<f64>, peak_c: f64| {
            bodies.iter().any(|(p, r, h, max_c)| {
                (q.xy() - p.xy()).norm() <= *r && q.z <= p.z + h && peak_c <= *max_c
            })
        };
        let temps = &rays.heat_temps;
        let clusters = associate(&rays.heat, &self.params, &[]);
        self.recent_heat.clear();
        for c in &clusters {
            // Only cameras that give temperatures count (a palette camera's spot says "hot
            // here", not how hot); a cluster seen by none of them has no temperature.
            let known: Vec<(f64, f64)> = c.members.iter().filter_map(|&i| temps[i]).collect();
            if known.is_empty() {
                continue;
            }
            let peak = known.iter().map(|t| t.0).fold(f64::MIN, f64::max);
            let mean = known.iter().map(|t| t.1).sum::<f64>() / known.len() as f64;
            // A spot the frame edge cut has its centroid inside the image, not on the source:
            // it tells "hot" but places nothing (seen through a real thermal lens: the wide
            // corners of a barrel lens show sources a pinhole would not).
            let whole: Vec<usize> = c
                .members
                .iter()
                .copied()
                .filter(|&i| !rays.heat[i].cut.any())
                .collect();
            let placed = (whole.len() >= 2 || whole.len() == c.members.len()).then_some(Cluster {
                members: whole,
                seed: c.seed,
            });
            let Some(fix) = placed.and_then(|c| fix_cluster(&rays.heat, &c, &self.params)) else {
                // No 3D point (one view): the rays still tell a machine's engine is hot.
                for &i in &c.members {
                    if temps[i].is_some_and(|t| t.0 >= ENGINE_MIN_C) {
                        self.recent_heat.push((rays.heat[i].centre, None));
                    }
                }
                continue;
            };
            // Two views always triangulate something: a pairing that another IR camera of the
            // set should have seen, and did not, is a ghost (two unrelated warm spots). A fix
            // of more views that another camera contradicts is kept (that camera may be
            // hidden behind the equipment itself) but cannot raise an early alert.
            let contradicted = Self::contradicted(rays, &c.members, &fix.point_m);
            if c.members.len() == 2 && contradicted {
                continue;
            }
            // Below the ground: a ghost of two unrelated rays.
            let ground_z = self.params.ground_z_at(fix.point_m.x, fix.point_m.y);
            if fix.point_m.z < ground_z - 0.5 {
                continue;
            }
            if self.debug_fixes {
                eprintln!(
                    "HEAT t={t_us} [{:.3},{:.3},{:.3}] views={} peak={peak:.1} on_body={}",
                    fix.point_m.x,
                    fix.point_m.y,
                    fix.point_m.z,
                    fix.views,
                    on_body(&fix.point_m, peak)
                );
            }
            if !on_body(&fix.point_m, peak) {
                // An engine's heat fixed while its machine's track was briefly off (a cut
                // box at the image border) must not alert: no alert with a confirmed
                // machine within its body radius; a real source alerts once it is clear.
                let may_alert = !machines_near.iter().any(|p| {
                    (fix.point_m.xy() - p.xy()).norm() <= MACHINE_BODY_RADIUS_M
                        && fix.point_m.z <= p.z + MACHINE_BODY_HEIGHT_M
                });
                let weight = 1.0 / fix.cov_m2.trace().max(1e-12);
                let (id, alert) = self.heat.add_fix(
                    t_us,
                    fix.point_m,
                    weight,
                    peak,
                    mean,
                    fix.views,
                    !contradicted,
                    may_alert,
                );
                if let Some((_, pos, temp)) = alert {
                    self.raise(
                        t_us,
                        AlertKind::OverTemperature,
                        format!("heat:{id}"),
                        format!("heat source #{id} at {:.1} °C", temp),
                        None,
                        None,
                        Some(pos),
                        Some(temp),
                    );
                }
            }
            if peak >= ENGINE_MIN_C {
                self.recent_heat
                    .push((rays.heat[c.members[0]].centre, Some(fix.point_m)));
            }
        }
    }
}
