//! Re-identification (issue 18): who is who when geometry cannot tell. Two workers who walk
//! side by side, are hidden together for seconds and re-emerge 0.5 m apart look the same to
//! the association and the Kalman filter; their vests, helmets and trousers do not.
//!
//! What it keeps and does, all outside the tracker's own logic (three small hooks in the
//! engine, marked `reid hook`):
//! - per detection, the box's 20-bit [`Appearance`] (protocol 4) as six chromaticities,
//!   corrected for its camera's colour cast ([`Reid::correction`]: the mean difference
//!   between what that camera sees of tracked objects seen by several cameras and what the
//!   tracks look like, learnt as the site runs — cameras differ in white balance);
//! - per track, the running mean and spread of its descriptor over the fixes made while no
//!   other track is within 1.5 m (next to another its boxes mix the two), and its
//!   triangulated height (a second cue: 1.55–1.95 m between people);
//! - **view swaps** ([`Reid::reassign`], off unless `HOST_REID_SWAP` is set: measured worse,
//!   see `HOST.md` "Re-identification"): after association, two seeded clusters of workers
//!   whose tracks are within [`SWAP_DISTANCE_M`] swap one camera's detections when the
//!   tracks' looks say so by a clear margin and geometry allows it;
//! - **re-acquisition** ([`Reid::after_update`]): a worker track that has just been confirmed
//!   takes the id of a recently lost (died) worker track that was within reach and looks the
//!   same (appearance and height are the cost), so an occlusion longer than the tracker's
//!   timeout costs no new id; not when two lost tracks match about as well.
//!
//! Off by default (`HOST_REID=1` turns it on; `HOST.md` says why).

// Six-coordinate arithmetic over parallel arrays (mean, spread, σ) reads clearest indexed.
#![allow(clippy::needless_range_loop)]

use crate::fusion::associate::{Cluster, Observation, Seed};
use crate::tracker::{Measurement, Track, Tracker, UpdateOutcome};
use nalgebra::Vector3;
use protocol::{Appearance, CameraKind};
use std::collections::{HashMap, HashSet};

/// A camera: (device, which camera of the box).
pub type CameraKey = (u16, CameraKind);

/// One detection's appearance as the engine's rays carry it (parallel to the objects).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObsAppearance {
    pub camera: CameraKey,
    pub code: Option<Appearance>,
}

/// Six chromaticities: upper (vest) r' g', head (helmet) r' g', lower (trousers) r' g'.
pub type Descriptor = [f64; 6];

/// Per-coordinate noise of one detection's descriptor (quantisation, box jitter, partial
/// occlusion): the vest is the most reliable band, the helmet (a few pixels) the least.
const SIGMA: Descriptor = [0.04, 0.04, 0.10, 0.10, 0.07, 0.07];
/// Height noise of one triangulated fix, metres.
const HEIGHT_SIGMA_M: f64 = 0.08;
/// Largest per-coordinate spread a track's own descriptor contributes, squared.
const MAX_TRACK_VAR: f64 = 0.02;
/// A track learns its look only when no other track of its group is this close, metres.
const ISOLATION_M: f64 = 1.5;
/// Seeded clusters whose tracks are closer than this may swap views, metres.
pub const SWAP_DISTANCE_M: f64 = 2.0;
/// A view swap may put a box centre at most this much farther (across the view) from its
/// new track than from its old one, metres.
const SWAP_SLACK_M: f64 = 0.25;
/// A swap needs the swapped appearance cost lower than the kept one by this much (χ² units).
const SWAP_MARGIN: f64 = 6.0;
/// Descriptor fixes a track needs before its appearance is trusted for swaps and revival.
const MIN_TRACK_FIXES: u32 = 5;
/// Lost tracks are remembered this long for re-acquisition, µs (a 10 s huddle and more).
const REACQUIRE_US: u64 = 20_000_000;
/// The best revival must be cheaper than the second best by this much, or none is made.
const AMBIGUITY_MARGIN: f64 = 2.0;
/// Reach of a lost track: this much plus [`REACH_SPEED_M_S`] per second since last seen, m.
const REACH_FLOOR_M: f64 = 1.0;
const REACH_SPEED_M_S: f64 = 1.0;
/// Largest appearance cost (χ², 6 coordinates + height) a revival accepts.
const REVIVE_MAX_COST: f64 = 14.0;
/// Descriptor fixes a newly confirmed track needs before it may take a lost id.
const MIN_NEW_FIXES: u32 = 2;
/// The association groups re-identification is for: people. (Machines rarely lose their
/// identity, and a ghost taking a machine's id books engine hours: calm's CO2 error rose.)
const REID_GROUPS: &[&str] = &["worker"];
/// A revival this close (cost) also gives back the old track's standing (its hits).
const STRONG_MATCH: f64 = REVIVE_MAX_COST;
/// Lost tracks kept at most.
const MAX_LOST: usize = 256;

/// The descriptor of a wire code, `None` for a code without one.
pub fn descriptor(code: Appearance) -> Option<Descriptor> {
    let b = code.bands()?;
    let [u, h, l] = [b.upper, b.head, b.lower].map(|v| v.map(f64::from));
    Some([u[0], u[1], h[0], h[1], l[0], l[1]])
}

/// A running mean and spread (Welford, its weight capped so it follows slow changes).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Running {
    pub n: u32,
    pub mean: Descriptor,
    pub var: Descriptor,
}

/// Fixes after which a running mean stops growing its memory (an EMA of this length).
const MEMORY: u32 = 40;

impl Running {
    fn add(&mut self, d: &Descriptor) {
        self.n = self.n.saturating_add(1);
        let w = 1.0 / f64::from(self.n.min(MEMORY));
        for i in 0..6 {
            let delta = d[i] - self.mean[i];
            self.mean[i] += w * delta;
            self.var[i] = (1.0 - w) * (self.var[i] + w * delta * delta);
        }
    }
}

/// What re-identification knows about one track.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrackLook {
    pub look: Running,
    /// Running mean of the triangulated height and its count.
    pub height_m: f64,
    pub height_n: u32,
}

impl TrackLook {
    fn add_height(&mut self, h: f64) {
        self.height_n = self.height_n.saturating_add(1);
        let w = 1.0 / f64::from(self.height_n.min(MEMORY));
        self.height_m += w * (h - self.height_m);
    }

    /// χ² of a descriptor (and height) against this track; `None` when either side has no
    /// appearance.
    pub fn cost(&self, d: Option<&Descriptor>, height_m: Option<f64>) -> Option<f64> {
        let d = d?;
        if self.look.n == 0 {
            return None;
        }
        let mut c = 0.0;
        for i in 0..6 {
            let v = SIGMA[i] * SIGMA[i] + self.look.var[i].min(MAX_TRACK_VAR);
            c += (d[i] - self.look.mean[i]).powi(2) / v;
        }
        if let (Some(h), true) = (height_m, self.height_n > 0) {
            c += ((h - self.height_m) / HEIGHT_SIGMA_M).powi(2).min(9.0);
        }
        Some(c)
    }

    /// χ² between two tracks' looks (each side's spread counted).
    fn cost_to(&self, other: &TrackLook) -> Option<f64> {
        if self.look.n == 0 || other.look.n == 0 {
            return None;
        }
        let mut c = 0.0;
        for i in 0..6 {
            let v = SIGMA[i] * SIGMA[i]
                + self.look.var[i].min(MAX_TRACK_VAR)
                + other.look.var[i].min(MAX_TRACK_VAR);
            c += (self.look.mean[i] - other.look.mean[i]).powi(2) / v;
        }
        if self.height_n > 0 && other.height_n > 0 {
            c += ((self.height_m - other.height_m) / HEIGHT_SIGMA_M)
                .powi(2)
                .min(9.0);
        }
        Some(c)
    }
}

/// A track that died, remembered for re-acquisition.
#[derive(Debug, Clone, PartialEq)]
struct Lost {
    id: u64,
    group: String,
    position_m: Vector3<f64>,
    last_seen_us: u64,
    look: TrackLook,
    hits: u32,
}

/// What one measurement brought: its fused descriptor and height.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Noted {
    descriptor: Option<Descriptor>,
    height_m: Option<f64>,
    /// Per member camera, for learning the colour correction: filled with the cameras'
    /// descriptors when the cluster has several views.
    views: u32,
}

/// Counters for the report and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReidStats {
    /// Seed pairs swapped by appearance.
    pub swaps: u64,
    /// Confirmed tracks that took a lost track's id.
    pub revived: u64,
    /// Revivals not made because two lost tracks matched about as well.
    pub ambiguous: u64,
}

/// Re-identification state of the engine.
#[derive(Debug, Clone, Default)]
pub struct Reid {
    looks: HashMap<u64, TrackLook>,
    lost: Vec<Lost>,
    /// Per camera, the running offset of what it sees from the tracks' descriptors.
    offsets: HashMap<CameraKey, Running>,
    /// Measurements of the current frame set, in the order of the engine's measurements.
    noted: Vec<Noted>,
    /// Per-view descriptors of the current set's multi-view clusters: (camera, descriptor,
    /// index into `noted`), for the colour correction once the tracks are known.
    views_seen: Vec<(CameraKey, Descriptor, usize)>,
    confirmed: HashSet<u64>,
    /// Off: no swaps and no re-acquisition (looks are still learnt), for before/after runs.
    pub disabled: bool,
    /// `HOST_DEBUG_REID`: print re-acquisitions and view swaps.
    debug: bool,
    /// View swaps in association (`HOST_REID_SWAP`): off by default, measured worse (calm
    /// worker RMSE 0.165 → 0.185 m, crowd switches within noise).
    pub swaps_on: bool,
    /// `HOST_REID_NO_REVIVE`: re-acquisition off, to measure the rest.
    no_revive: bool,
    pub stats: ReidStats,
}

impl Reid {
    /// Re-identification off unless the environment sets `HOST_REID` (before/after
    /// comparisons on one build); `HOST_DEBUG_REID` prints what it does. Looks are learnt
    /// either way.
    pub fn from_env() -> Self {
        Self {
            // Off unless asked for: it has not shown a gain over the same seeds yet, and a
            // wrong revival hands one worker's identity (zone dwell, evacuation list) to
            // another (hostile review, 2026-12-18). `HOST_REID=1` turns it on to measure.
            disabled: std::env::var_os("HOST_REID").is_none(),
            debug: std::env::var_os("HOST_DEBUG_REID").is_some(),
            swaps_on: std::env::var_os("HOST_REID_SWAP").is_some(),
            no_revive: std::env::var_os("HOST_REID_NO_REVIVE").is_some(),
            ..Self::default()
        }
    }

    /// The colour correction of `camera`: subtract it from what the camera sees. Offsets are
    /// relative to the mean over cameras (the site's colour is the cameras' consensus).
    pub fn correction(&self, camera: &CameraKey) -> Descriptor {
        let Some(own) = self.offsets.get(camera).filter(|o| o.n >= 20) else {
            return [0.0; 6];
        };
        let learnt: Vec<&Running> = self.offsets.values().filter(|o| o.n >= 20).collect();
        let mut out = [0.0; 6];
        for i in 0..6 {
            let mean = learnt.iter().map(|o| o.mean[i]).sum::<f64>() / learnt.len() as f64;
            out[i] = own.mean[i] - mean;
        }
        out
    }

    fn corrected(&self, a: &ObsAppearance) -> Option<Descriptor> {
        let mut d = descriptor(a.code?)?;
        let c = self.correction(&a.camera);
        for i in 0..6 {
            d[i] -= c[i];
        }
        Some(d)
    }

    /// The fused (corrected, averaged over views) descriptor of a cluster's members.
    fn fused(&self, members: &[usize], obs: &[ObsAppearance]) -> Option<Descriptor> {
        let ds: Vec<Descriptor> = members
            .iter()
            .filter_map(|&i| obs.get(i).and_then(|a| self.corrected(a)))
            .collect();
        if ds.is_empty() {
            return None;
        }
        let mut m = [0.0; 6];
        for d in &ds {
            for i in 0..6 {
                m[i] += d[i] / ds.len() as f64;
            }
        }
        Some(m)
    }

    /// Starts a frame set (reid hook, before association).
    pub fn begin_set(&mut self) {
        self.noted.clear();
        self.views_seen.clear();
    }

    /// Gives nearby seeded clusters each other's views when appearance says so (reid hook,
    /// after association): for two clusters whose tracks are within [`SWAP_DISTANCE_M`], a
    /// camera's detection in each is swapped when the tracks' looks fit the other way round
    /// better by [`SWAP_MARGIN`]. In a huddle the geometry mixes people view by view, so
    /// whole clusters are not the unit. (Moving a camera's only detection to the other
    /// cluster was tried: it made fixes of rays that do not meet, recall 0.86 → 0.73 in
    /// `huddle`.) `seed_ids[k]` is the track of `seeds[k]`.
    pub fn reassign(
        &mut self,
        clusters: &mut [Cluster],
        rays: &[Observation],
        obs: &[ObsAppearance],
        seeds: &[Seed],
        seed_ids: &[u64],
        t_us: u64,
    ) {
        if self.disabled || !self.swaps_on {
            return;
        }
        let look = |k: usize| {
            self.looks
                .get(&seed_ids[k])
                .filter(|l| l.look.n >= MIN_TRACK_FIXES)
                .copied()
        };
        let cost = |l: &TrackLook, i: usize| {
            obs.get(i)
                .and_then(|a| self.corrected(a))
                .and_then(|d| l.cost(Some(&d), None))
        };
        let mut swaps = 0;
        let n = clusters.len();
        for a in 0..n {
            for b in a + 1..n {
                let (Some(ka), Some(kb)) = (clusters[a].seed, clusters[b].seed) else {
                    continue;
                };
                if seeds[ka].group != seeds[kb].group
                    || !REID_GROUPS.contains(&seeds[ka].group.as_str())
                    || (seeds[ka].point_at(t_us) - seeds[kb].point_at(t_us))
                        .xy()
                        .norm()
                        > SWAP_DISTANCE_M
                {
                    continue;
                }
                let (Some(la), Some(lb)) = (look(ka), look(kb)) else {
                    continue;
                };
                let camera_of = |i: usize| obs.get(i).map(|o| o.camera);
                let mut cameras: Vec<CameraKey> = clusters[a]
                    .members
                    .iter()
                    .chain(&clusters[b].members)
                    .filter_map(|&i| camera_of(i))
                    .collect();
                cameras.sort_unstable_by_key(|c| (c.0, c.1 as u8));
                cameras.dedup();
                for camera in cameras {
                    let pos =
                        |c: &Cluster| c.members.iter().position(|&i| camera_of(i) == Some(camera));
                    if let (Some(pa), Some(pb)) = (pos(&clusters[a]), pos(&clusters[b])) {
                        let (i, j) = (clusters[a].members[pa], clusters[b].members[pb]);
                        let (Some(aa), Some(bb), Some(ab), Some(ba)) =
                            (cost(&la, i), cost(&lb, j), cost(&lb, i), cost(&la, j))
                        else {
                            continue;
                        };
                        // Geometry must allow it: each detection's box centre stays
                        // about as close to its new track's position as to its old one.
                        let (pa_m, pb_m) = (seeds[ka].point_at(t_us), seeds[kb].point_at(t_us));
                        let geometry_allows = match (rays.get(i), rays.get(j)) {
                            (Some(oi), Some(oj)) => {
                                lateral_m(oi, &pb_m) <= lateral_m(oi, &pa_m) + SWAP_SLACK_M
                                    && lateral_m(oj, &pa_m) <= lateral_m(oj, &pb_m) + SWAP_SLACK_M
                            }
                            _ => false,
                        };
                        if geometry_allows && ab + ba + SWAP_MARGIN < aa + bb {
                            clusters[a].members[pa] = j;
                            clusters[b].members[pb] = i;
                            swaps += 1;
                        }
                    }
                }
            }
        }
        self.stats.swaps += swaps;
        if self.debug && swaps > 0 {
            eprintln!("REID t={t_us} {swaps} views swapped or moved");
        }
    }

    /// Notes the appearance and height of the measurement about to be made from a cluster
    /// (reid hook, once per measurement, in order).
    pub fn note(&mut self, members: &[usize], obs: &[ObsAppearance], height_m: Option<f64>) {
        let index = self.noted.len();
        let views = members.len() as u32;
        if views >= 2 {
            for &i in members {
                if let Some(d) = obs.get(i).and_then(|a| a.code.and_then(descriptor)) {
                    self.views_seen.push((obs[i].camera, d, index));
                }
            }
        }
        self.noted.push(Noted {
            descriptor: self.fused(members, obs),
            height_m,
            views,
        });
    }

    /// After the tracker's update (reid hook): track looks, colour corrections, lost tracks,
    /// and re-acquisition of newly confirmed tracks.
    pub fn after_update(
        &mut self,
        tracker: &mut Tracker,
        measurements: &[Measurement],
        outcome: &UpdateOutcome,
        t_us: u64,
    ) {
        // Noted entries match measurements one to one unless a hook was skipped: then
        // nothing of this set is used (never a descriptor given to the wrong track).
        let noted = std::mem::take(&mut self.noted);
        let views_seen = std::mem::take(&mut self.views_seen);
        if noted.len() == measurements.len() {
            for (m, n) in outcome.track_of_measurement.iter().zip(&noted) {
                if *m == 0 {
                    continue;
                }
                // A look is learnt only while the object stands apart: next to another its
                // boxes mix the two.
                let crowded = tracker
                    .tracks
                    .iter()
                    .find(|t| t.id == *m)
                    .is_some_and(|me| {
                        tracker.tracks.iter().any(|o| {
                            o.id != me.id
                                && o.group == me.group
                                && (o.position() - me.position()).xy().norm() < ISOLATION_M
                        })
                    });
                if crowded {
                    self.looks.entry(*m).or_default();
                    continue;
                }
                let look = self.looks.entry(*m).or_default();
                if let Some(d) = &n.descriptor {
                    look.look.add(d);
                }
                if let (Some(h), true) = (n.height_m, n.views >= 2) {
                    look.add_height(h);
                }
            }
            // Colour cast per camera: each view of a multi-view fix against its track.
            for (camera, d, index) in views_seen {
                let track = outcome.track_of_measurement[index];
                let Some(look) = self.looks.get(&track).filter(|l| l.look.n >= 10) else {
                    continue;
                };
                let mut delta = [0.0; 6];
                for i in 0..6 {
                    delta[i] = d[i] - look.look.mean[i];
                }
                self.offsets.entry(camera).or_default().add(&delta);
            }
        }
        for t in &outcome.died {
            let look = self.looks.remove(&t.id).unwrap_or_default();
            self.confirmed.remove(&t.id);
            if t.confirmed && look.look.n >= MIN_TRACK_FIXES {
                self.lost.push(Lost {
                    id: t.id,
                    group: t.group.clone(),
                    position_m: t.position(),
                    last_seen_us: t.last_seen_us,
                    look,
                    hits: t.hits,
                });
            }
        }
        self.lost
            .retain(|l| t_us.saturating_sub(l.last_seen_us) <= REACQUIRE_US);
        if self.lost.len() > MAX_LOST {
            let extra = self.lost.len() - MAX_LOST;
            self.lost.drain(..extra);
        }
        if !self.disabled && !self.no_revive {
            self.reacquire(tracker, t_us);
        }
    }

    /// Newly confirmed tracks take the id of the best-matching lost track, when one is
    /// clearly the best.
    fn reacquire(&mut self, tracker: &mut Tracker, t_us: u64) {
        // By id, not by position: a revival below may change the list.
        let fresh: Vec<u64> = tracker
            .tracks
            .iter()
            .filter(|t| t.confirmed && !self.confirmed.contains(&t.id))
            .map(|t| t.id)
            .collect();
        for id in fresh {
            let Some(new) = tracker.tracks.iter().find(|t| t.id == id).cloned() else {
                continue;
            };
            let Some(look) =
                self.looks.get(&new.id).copied().filter(|l| {
                    l.look.n >= MIN_NEW_FIXES && REID_GROUPS.contains(&new.group.as_str())
                })
            else {
                self.confirmed.insert(new.id);
                continue;
            };
            // Candidates: the dead of the group. (Taking over a live track that coasts was
            // removed: it deleted that track without its zone and activity bookkeeping, and
            // could merge two people seen at once.) Two candidates about as good is no
            // evidence for either: a new id is safer than another person's.
            let mut costs: Vec<(f64, usize)> = self
                .lost
                .iter()
                .enumerate()
                .filter(|(_, l)| l.group == new.group)
                .filter_map(|(li, l)| {
                    revive_cost(&look, &new, &l.look, l.position_m, l.last_seen_us).map(|c| (c, li))
                })
                .collect();
            costs.sort_by(|a, b| a.0.total_cmp(&b.0));
            let best = match costs.as_slice() {
                [(c, li)] => Some((*c, Candidate::Lost(*li))),
                [(c, li), (c2, _), ..] if c2 - c >= AMBIGUITY_MARGIN => {
                    Some((*c, Candidate::Lost(*li)))
                }
                [_, _, ..] => {
                    self.stats.ambiguous += 1;
                    None
                }
                [] => None,
            };
            let Some((best_cost, candidate)) = best else {
                self.confirmed.insert(new.id);
                continue;
            };
            let Candidate::Lost(li) = candidate;
            let l = self.lost.remove(li);
            let (old_id, old_look, old_hits) = (l.id, l.look, l.hits);
            let Some(track) = tracker.tracks.iter_mut().find(|t| t.id == new.id) else {
                continue;
            };
            // The identity comes back; its standing (coasting as long as an established
            // track) only on a close look: always inheriting the old hits let ghosts coast
            // (calm precision 0.99 → 0.97), never inheriting them lost the gain in crowd.
            track.id = old_id;
            if best_cost <= STRONG_MATCH {
                track.hits = track.hits.max(old_hits);
            }
            let mut merged = old_look;
            merge_look(&mut merged, &look);
            self.looks.remove(&new.id);
            self.looks.insert(old_id, merged);
            self.confirmed.insert(old_id);
            self.stats.revived += 1;
            if self.debug {
                eprintln!(
                    "REID t={t_us} {} track {} takes id {old_id} at [{:.2},{:.2}]",
                    new.class, new.id, new.x[0], new.x[1]
                );
            }
        }
    }

    /// The look of a track, if any fix of it carried a descriptor.
    pub fn look_of(&self, id: u64) -> Option<&TrackLook> {
        self.looks.get(&id)
    }
}

/// Horizontal distance of `p` from the vertical plane of `o`'s box-centre ray, metres (what
/// one view measures well).
fn lateral_m(o: &Observation, p: &Vector3<f64>) -> f64 {
    let d = Vector3::new(o.centre.dir.x, o.centre.dir.y, 0.0);
    let Some(d) = d.try_normalize(1e-9) else {
        return 0.0;
    };
    let rel = p - o.centre.origin_m;
    (rel.x * d.y - rel.y * d.x).abs()
}

enum Candidate {
    Lost(usize),
}

/// Cost of `new` (look `look`) being the object last seen at `position_m` at `last_seen_us`
/// with look `old`: `None` when out of reach or not alike.
fn revive_cost(
    look: &TrackLook,
    new: &Track,
    old: &TrackLook,
    position_m: Vector3<f64>,
    last_seen_us: u64,
) -> Option<f64> {
    let gap_s = new.first_seen_us.saturating_sub(last_seen_us) as f64 / 1e6;
    let reach = REACH_FLOOR_M + REACH_SPEED_M_S * gap_s;
    let d = (new.position() - position_m).xy().norm();
    if d > reach || old.look.n < MIN_TRACK_FIXES {
        return None;
    }
    let appearance = look.cost_to(old)?;
    (appearance <= REVIVE_MAX_COST).then(|| appearance + 4.0 * (d / reach).powi(2))
}

fn merge_look(into: &mut TrackLook, from: &TrackLook) {
    // The old identity's long memory dominates; the new fixes are folded in.
    let mut r = into.look;
    for _ in 0..from.look.n.min(5) {
        r.add(&from.look.mean);
    }
    into.look = r;
    if from.height_n > 0 {
        into.add_height(from.height_m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracker::TrackerParams;
    use nalgebra::Matrix3;
    use protocol::AppearanceBands;

    const ORANGE: AppearanceBands = AppearanceBands {
        upper: [0.64, 0.31],
        head: [0.33, 0.33],
        lower: [0.22, 0.28],
    };
    const LIME: AppearanceBands = AppearanceBands {
        upper: [0.38, 0.53],
        head: [0.45, 0.40],
        lower: [0.32, 0.32],
    };

    /// A detection whose box-centre ray runs along +y through x = `x` (a camera south of it).
    fn ray_at(x: f64) -> Observation {
        let ray = crate::fusion::geom::Ray {
            origin_m: Vector3::new(x, -10.0, 6.0),
            dir: Vector3::new(0.0, 10.0, -6.0).normalize(),
        };
        Observation {
            view: 0,
            time_us: 0,
            class: "worker".into(),
            group: "worker".into(),
            on_ground: true,
            centre: ray,
            foot: ray,
            top: ray,
            sigma_rad: 0.001,
            footprint_radius_m: 0.2,
            half_width_rad: 0.01,
            score: 0.9,
            cut: Default::default(),
            foot_hidden: false,
            footprint_from_width: false,
        }
    }

    fn obs(camera: u16, bands: &AppearanceBands) -> ObsAppearance {
        ObsAppearance {
            camera: (camera, CameraKind::Rgb),
            code: Some(Appearance::encode(bands)),
        }
    }

    fn meas(x: f64, y: f64, t: u64, hint: Option<u64>) -> Measurement {
        Measurement {
            class: "worker".into(),
            group: "worker".into(),
            point_m: Vector3::new(x, y, 0.0),
            cov_m2: Matrix3::identity() * 0.01,
            views: 2,
            extent_m: 0.2,
            time_us: t,
            track_hint: hint,
        }
    }

    fn step(
        reid: &mut Reid,
        tracker: &mut Tracker,
        t: u64,
        fixes: &[(f64, f64, &AppearanceBands)],
    ) -> UpdateOutcome {
        reid.begin_set();
        let ms: Vec<Measurement> = fixes.iter().map(|f| meas(f.0, f.1, t, None)).collect();
        let looks: Vec<ObsAppearance> = fixes.iter().map(|f| obs(1, f.2)).collect();
        for i in 0..fixes.len() {
            reid.note(&[i], &looks, Some(1.75));
        }
        let out = tracker.update(t, &ms);
        reid.after_update(tracker, &ms, &out, t);
        out
    }

    #[test]
    fn descriptors_of_different_clothes_cost_more_than_the_same() {
        let mut look = TrackLook::default();
        let d = descriptor(Appearance::encode(&ORANGE)).unwrap();
        for _ in 0..10 {
            look.look.add(&d);
        }
        let same = look.cost(Some(&d), None).unwrap();
        let other = look
            .cost(descriptor(Appearance::encode(&LIME)).as_ref(), None)
            .unwrap();
        assert!(same < 1.0, "{same}");
        assert!(other > 50.0, "{other}");
        assert_eq!(look.cost(None, None), None);
        assert_eq!(descriptor(Appearance::NONE), None);
    }

    #[test]
    fn a_track_lost_longer_than_the_timeout_is_reacquired_with_its_id() {
        let mut tracker = Tracker::new(TrackerParams::default());
        let mut reid = Reid::default();
        let mut t = 0;
        let mut id = 0;
        for k in 0..15 {
            t = k * 250_000;
            let out = step(
                &mut reid,
                &mut tracker,
                t,
                &[(10.0 + 0.1 * k as f64, 5.0, &ORANGE)],
            );
            id = out.track_of_measurement[0];
        }
        assert!(tracker.tracks[0].confirmed);
        // Hidden for 6 s (the tracker's timeout is 2 s), then seen again 1.5 m on.
        for k in 0..24 {
            step(&mut reid, &mut tracker, t + (k + 1) * 250_000, &[]);
        }
        assert!(tracker.tracks.is_empty());
        let back = t + 25 * 250_000;
        for k in 0..4 {
            step(
                &mut reid,
                &mut tracker,
                back + k * 250_000,
                &[(13.0, 5.0, &ORANGE)],
            );
        }
        assert_eq!(tracker.tracks.len(), 1);
        assert!(tracker.tracks[0].confirmed);
        assert_eq!(tracker.tracks[0].id, id, "the lost worker keeps its id");
        assert_eq!(reid.stats.revived, 1);
    }

    #[test]
    fn someone_else_appearing_there_gets_a_new_id() {
        let mut tracker = Tracker::new(TrackerParams::default());
        let mut reid = Reid::default();
        let mut t = 0;
        let mut id = 0;
        for k in 0..15 {
            t = k * 250_000;
            id = step(&mut reid, &mut tracker, t, &[(10.0, 5.0, &ORANGE)]).track_of_measurement[0];
        }
        for k in 0..24 {
            step(&mut reid, &mut tracker, t + (k + 1) * 250_000, &[]);
        }
        let back = t + 25 * 250_000;
        for k in 0..4 {
            step(
                &mut reid,
                &mut tracker,
                back + k * 250_000,
                &[(10.5, 5.0, &LIME)],
            );
        }
        assert_eq!(tracker.tracks.len(), 1);
        assert_ne!(tracker.tracks[0].id, id);
        assert_eq!(reid.stats.revived, 0);
    }

    #[test]
    fn swapped_views_are_given_back_by_appearance() {
        let mut reid = Reid {
            swaps_on: true,
            ..Reid::default()
        };
        let (o, l) = (
            descriptor(Appearance::encode(&ORANGE)).unwrap(),
            descriptor(Appearance::encode(&LIME)).unwrap(),
        );
        for _ in 0..10 {
            reid.looks.entry(1).or_default().look.add(&o);
            reid.looks.entry(2).or_default().look.add(&l);
        }
        let seed = |x: f64| Seed {
            group: "worker".into(),
            point_m: Vector3::new(x, 0.0, 0.0),
            velocity_m_s: Vector3::zeros(),
            time_us: 0,
        };
        let seeds = [seed(0.0), seed(0.5)];
        // Camera 1's lime detection went to track 1 (orange), its orange one to track 2.
        let mut clusters = vec![
            Cluster {
                members: vec![0],
                seed: Some(0),
            },
            Cluster {
                members: vec![1],
                seed: Some(1),
            },
        ];
        // The two are 0.5 m apart across camera 1's view: its rays fit either.
        let rays = [ray_at(0.4), ray_at(0.1), ray_at(0.4)];
        let looks = [obs(1, &LIME), obs(1, &ORANGE)];
        reid.reassign(&mut clusters, &rays, &looks, &seeds, &[1, 2], 0);
        assert_eq!(clusters[0].members, vec![1]);
        assert_eq!(clusters[1].members, vec![0]);
        assert_eq!(reid.stats.swaps, 1);
        // Right now: left alone.
        reid.reassign(&mut clusters, &rays, &looks, &seeds, &[1, 2], 0);
        assert_eq!(clusters[0].members, vec![1]);
        assert_eq!(reid.stats.swaps, 1);
        // A second camera's detection in one cluster only stays where it is.
        let looks = [obs(1, &LIME), obs(1, &ORANGE), obs(2, &LIME)];
        clusters[0].members.push(2);
        reid.reassign(&mut clusters, &rays, &looks, &seeds, &[1, 2], 0);
        assert_eq!(clusters[0].members, vec![1, 2]);
        assert_eq!(clusters[1].members, vec![0]);
        // Geometry against it (each ray right on its own track): never swapped.
        let mut fit = vec![
            Cluster {
                members: vec![0],
                seed: Some(0),
            },
            Cluster {
                members: vec![1],
                seed: Some(1),
            },
        ];
        let looks = [obs(1, &LIME), obs(1, &ORANGE)];
        reid.reassign(
            &mut fit,
            &[ray_at(0.0), ray_at(0.5)],
            &looks,
            &seeds,
            &[1, 2],
            0,
        );
        assert_eq!(fit[0].members, vec![0]);
        // Far apart: never touched.
        let far = [seed(0.0), seed(5.0)];
        reid.reassign(
            &mut fit,
            &[ray_at(5.0), ray_at(0.0)],
            &looks,
            &far,
            &[1, 2],
            0,
        );
        assert_eq!(fit[0].members, vec![0]);
        assert_eq!(reid.stats.swaps, 1);
    }

    #[test]
    fn a_camera_colour_cast_is_learnt_from_co_visible_tracks() {
        let mut reid = Reid::default();
        let o = descriptor(Appearance::encode(&ORANGE)).unwrap();
        for _ in 0..20 {
            reid.looks.entry(7).or_default().look.add(&o);
        }
        // Camera 2 sees everything redder by 0.07 in the vest's r'.
        let mut cast = ORANGE;
        cast.upper[0] += 0.07;
        let mut tracker = Tracker::new(TrackerParams::default());
        for k in 0..30u64 {
            reid.begin_set();
            let views = [obs(1, &ORANGE), obs(2, &cast), obs(3, &ORANGE)];
            reid.note(&[0, 1, 2], &views, None);
            let outcome = UpdateOutcome {
                track_of_measurement: vec![7],
                died: Vec::new(),
            };
            reid.after_update(&mut tracker, &[meas(0.0, 0.0, k, Some(7))], &outcome, k);
        }
        let c2 = reid.correction(&(2, CameraKind::Rgb));
        let c1 = reid.correction(&(1, CameraKind::Rgb));
        assert!(c2[0] > 0.03, "{c2:?}");
        assert!(c1[0] < 0.0, "{c1:?}");
    }
}
