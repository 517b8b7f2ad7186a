//! Online refinement of each box's mast rotation from what several cameras see at once: a
//! small bundle adjustment over recent multi-view fixes of tracked workers.
//!
//! The site file's poses come from a survey (a careful PnP against targets is good to about
//! 0.05° per axis); at 28 m that moves a ray 2.4 cm, which is most of a heat source's error
//! and a share of a worker's. The mast (the RGB camera and the IR camera bolted to it) is one
//! rigid body, so one small rotation per box, about its RGB camera's centre, corrects both
//! cameras. It is estimated from the RGB box-centre rays of workers that two or more boxes
//! see at a good angle: every such fix gives, per view, the angle between the view's ray and
//! where that ray should pass. A box's centre is the midpoint of its top and bottom in the
//! image, which is not the projection of the body's mid-height: seen from a 6 m mast at
//! 25 m the two differ by about a centimetre, the same sign in every fix of a camera, which
//! an adjustment would take for a pitch error. So each view's ray is compared with the
//! point of the worker's vertical axis that the view's box midpoint sees (from the fix's
//! height and ground), not with one point shared by all views. Unknowns: one rotation per box and one point per fix;
//! the points are eliminated (Schur complement), one Gauss–Newton step is taken every
//! [`SOLVE_EVERY_US`] over the buffered fixes, relinearised at the current rotations (the
//! buffer keeps each ray under its surveyed pose), with a Huber weight per ray and a prior
//! that keeps each rotation near the survey ([`PRIOR_SIGMA_RAD`]). The camera centres are
//! not moved (a 1 cm position error is 1 cm at any range: rotation is what range amplifies).
//!
//! What it cannot correct: the IR camera's own small rotation relative to RGB (the S1
//! registration residual), and a rotation no worker's rays constrain (a box that sees no
//! worker another box sees keeps its survey).
//!
//! Mode: `[host] refine_extrinsics` (`full` by default, `bearing`, `off`); the environment's
//! `HOST_REFINE_EXTRINSICS` overrides it (for the with/without figures).

use super::rays::SetRays;
use super::Engine;
use crate::fusion::associate::{Cluster, Fix, Observation};
use crate::fusion::geom::{angle_deg, triangulate, Ray, ViewGeom};
use crate::snapshot::ObjectKind;
use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use std::collections::{BTreeMap, VecDeque};

/// What the refinement estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Mode {
    Off,
    /// Yaw and roll from the boxes' horizontal centres only; pitch stays the survey's. A
    /// detector's horizontal box centre has no systematic offset to speak of (trained with
    /// mirrored images); its vertical edges do (`hil-sim/data/DETECTOR.md`: edge medians
    /// within ±1.1 model px, the bottom high on small people), and fitted as a pitch that
    /// offset would be handed to the IR camera, which does not share it.
    Bearing,
    /// All three axes, the vertical box centre included (opt-in: trusts the detector's
    /// vertical box centre to a fraction of a pixel).
    Full,
}

/// Fixes kept for the adjustment (the newest): a few minutes of a small site's workers.
const MAX_FIXES: usize = 4000;
/// Fixes older than this leave the buffer, µs: a mast that settles or is knocked is
/// followed within a few minutes.
const MAX_AGE_US: u64 = 300_000_000;
/// One Gauss–Newton step this often (set time), µs.
pub(super) const SOLVE_EVERY_US: u64 = 2_000_000;
/// No rotation is estimated from fewer fixes than this.
const MIN_FIXES: usize = 100;
/// A box is moved only by a step with this many of its fixes.
const MIN_FIXES_PER_BOX: usize = 30;
/// Prior σ of each mast rotation axis about the survey, radians (0.1°: twice a careful
/// survey's, so the rays, not the prior, decide wherever they say something).
const PRIOR_SIGMA_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;
/// Prior σ about the camera's own x axis (its pitch) in [`Mode::Bearing`]: held, radians.
const PITCH_HELD_SIGMA_RAD: f64 = 0.002 * std::f64::consts::PI / 180.0;
/// A box is corrected only when the adjustment knows its rotation about some axis to this,
/// radians (posterior σ): as well as a careful survey (0.05°) at least.
const MAX_POSTERIOR_SIGMA_RAD: f64 = 0.05 * std::f64::consts::PI / 180.0;
/// A box whose fixes all left the buffer drifts back to its survey with this time
/// constant, µs (a correction learnt yesterday afternoon is not trusted all night).
const DECAY_US: f64 = 1.8e9;
/// One fix per track this often at most, µs: a crew standing at one bay for minutes would
/// otherwise fill the buffer with one image spot.
const TRACK_EVERY_US: u64 = 250_000;
/// Workers whose triangulated height is outside this are crouching, kneeling or on
/// something: the box-midpoint model does not hold, metres.
const WORKER_HEIGHT_M: std::ops::RangeInclusive<f64> = 1.4..=2.1;
/// No correction beyond this, radians (0.15°: three survey σ; beyond it the survey, not its
/// noise, is wrong, and a box knocked that far is an alert, not a refinement).
const MAX_CORRECTION_RAD: f64 = 0.15 * std::f64::consts::PI / 180.0;
/// Two rays of a fix must meet at this angle at least, degrees.
const MIN_ANGLE_DEG: f64 = 15.0;
/// A ray this many σ from its fix's point means a wrong pairing: the whole fix is left out.
/// Two views share their misclosure, so for them the limit is halved.
const REJECT_SIGMAS: f64 = 6.0;
/// Huber threshold, σ.
const HUBER_SIGMAS: f64 = 2.5;
/// How far a box centre's ray may pass the body's axis, metres (the silhouette's centre
/// moves with the pose and the side seen).
const BODY_SIGMA_M: f64 = 0.05;
/// Share of a view's motion shift (speed × time to the set's instant) that may be wrong.
const MOTION_DOUBT: f64 = 0.25;
/// Workers faster than this are left out (their rays were moved furthest), m/s.
const MAX_SPEED_M_S: f64 = 2.0;

/// One ray of a buffered fix.
#[derive(Debug, Clone, Copy)]
struct BufferedRay {
    device: u16,
    origin_m: Vector3<f64>,
    /// Direction under the surveyed pose (the current correction undone).
    surveyed_dir: Vector3<f64>,
    /// The camera's rotation (camera → site) under the surveyed pose.
    surveyed_rotation: UnitQuaternion<f64>,
    sigma_rad: f64,
}

#[derive(Debug, Clone)]
struct BufferedFix {
    time_us: u64,
    /// Ground height under the worker, metres.
    ground_z_m: f64,
    /// The worker's height (its boxes' top above the ground), metres.
    height_m: f64,
    rays: Vec<BufferedRay>,
}

/// One view of a fix as the engine hands it over: the box-centre ray under the current
/// correction, the camera's current rotation (camera → site), the ray's σ in radians.
#[derive(Debug, Clone, Copy)]
pub(super) struct FixRay {
    pub device: u16,
    pub ray: Ray,
    pub rotation: UnitQuaternion<f64>,
    pub sigma_rad: f64,
}

/// The refiner's state: buffered fixes and the current rotation per box.
#[derive(Debug)]
pub(super) struct ExtrinsicRefiner {
    mode: Mode,
    fixes: VecDeque<BufferedFix>,
    /// Per track, the set time of its last buffered fix.
    last_fix_of_track: BTreeMap<u64, u64>,
    /// Per device, the set time of the step that last updated it.
    updated_us: BTreeMap<u16, u64>,
    /// Per device, the posterior σ per axis of the last step, radians.
    sigma_rad: BTreeMap<u16, Vector3<f64>>,
    /// Per device, how its rays agreed with the others' at the last step.
    pose: BTreeMap<u16, PoseCheck>,
    /// Per device, the correction as a rotation vector in the site frame about the RGB
    /// camera's centre, radians.
    rotation: BTreeMap<u16, Vector3<f64>>,
    next_solve_us: Option<u64>,
}

/// What one adjustment step did, for the log, the pose alert and tests.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Step {
    pub fixes_used: usize,
    pub fixes_rejected: usize,
    /// Per device with enough three-view fixes: whether its pose disagrees with the others
    /// (see [`PoseCheck`]).
    pub pose: BTreeMap<u16, PoseCheck>,
}

/// How one box's rays agree with the other boxes', over the buffer: each fix seen by three
/// or more boxes is triangulated without each of its rays in turn, and the ray that then
/// misses by the most sigmas is blamed. A box knocked beyond what the refinement may correct
/// is blamed in most of its fixes; a sound one in about one in its number of views.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct PoseCheck {
    /// Three-view fixes the box was in.
    pub fixes: usize,
    /// Share of them in which its ray was the worst, and missed by more than
    /// [`BLAME_SIGMAS`].
    pub blamed: f64,
    /// Median of its rays' leave-one-out miss, in sigmas.
    pub median_sigmas: f64,
    /// The correction sits at [`MAX_CORRECTION_RAD`]: the refinement wants more.
    pub saturated: bool,
}

impl PoseCheck {
    /// The box's pose is off: alert (re-survey the mast). On blame, not on a correction at
    /// its cap alone: a box surveyed 0.3° off sits at the cap with rays that agree, and must
    /// not raise a standing "re-survey" alert (review).
    pub fn suspect(&self) -> bool {
        self.blamed > SUSPECT_BLAMED && self.median_sigmas > SUSPECT_SIGMAS
    }

    /// The box agrees again: its alert may clear (below [`CLEAR_BLAMED`], so a box near the
    /// threshold does not raise and clear it every step).
    pub fn cleared(&self) -> bool {
        self.blamed < CLEAR_BLAMED
    }
}

/// See [`PoseCheck::cleared`].
const CLEAR_BLAMED: f64 = 0.3;

/// A ray missing the others' point by more than this many sigmas may be blamed.
const BLAME_SIGMAS: f64 = 4.0;
/// A box blamed in more than this share of its fixes, with a median miss above
/// `SUSPECT_SIGMAS`, is suspect (a sound box in a four-view fix is the worst one in a quarter,
/// and seldom beyond `BLAME_SIGMAS`).
const SUSPECT_BLAMED: f64 = 0.5;
const SUSPECT_SIGMAS: f64 = 3.0;

impl ExtrinsicRefiner {
    /// A refiner in the site's mode (`[host] refine_extrinsics`), which the environment's
    /// `HOST_REFINE_EXTRINSICS` (`off` or `0`, `bearing`, `full`) overrides.
    pub fn from_settings(setting: site::zones::RefineExtrinsics) -> Self {
        let mode = match std::env::var("HOST_REFINE_EXTRINSICS").as_deref() {
            Ok("0") | Ok("off") => Mode::Off,
            Ok("bearing") => Mode::Bearing,
            Ok("full") => Mode::Full,
            _ => match setting {
                site::zones::RefineExtrinsics::Off => Mode::Off,
                site::zones::RefineExtrinsics::Bearing => Mode::Bearing,
                site::zones::RefineExtrinsics::Full => Mode::Full,
            },
        };
        Self::new(mode)
    }

    pub fn new(mode: Mode) -> Self {
        Self {
            mode,
            fixes: VecDeque::new(),
            last_fix_of_track: BTreeMap::new(),
            updated_us: BTreeMap::new(),
            sigma_rad: BTreeMap::new(),
            pose: BTreeMap::new(),
            rotation: BTreeMap::new(),
            next_solve_us: None,
        }
    }

    /// The current correction of a device, degrees about the site axes (x, y, z).
    pub fn correction_deg(&self, device: u16) -> Option<[f64; 3]> {
        self.rotation
            .get(&device)
            .map(|w| [w.x.to_degrees(), w.y.to_degrees(), w.z.to_degrees()])
    }

    /// The last step's posterior 1σ of a device's correction, degrees about the site axes.
    pub fn correction_sigma_deg(&self, device: u16) -> Option<[f64; 3]> {
        self.sigma_rad
            .get(&device)
            .map(|s| [s.x.to_degrees(), s.y.to_degrees(), s.z.to_degrees()])
    }

    /// How a device's rays agreed with the other boxes' at the last step.
    pub fn pose_check(&self, device: u16) -> Option<PoseCheck> {
        self.pose.get(&device).copied()
    }

    fn rotation_of(&self, device: u16) -> UnitQuaternion<f64> {
        self.rotation
            .get(&device)
            .map_or_else(UnitQuaternion::identity, |w| {
                UnitQuaternion::from_scaled_axis(*w)
            })
    }

    /// A camera of `device` with the mast correction applied: rotated about `mast_centre_m`
    /// (the box's RGB camera centre, the rotation's pivot for both cameras).
    pub fn corrected(&self, device: u16, view: ViewGeom, mast_centre_m: Vector3<f64>) -> ViewGeom {
        if self.mode == Mode::Off || !self.rotation.contains_key(&device) {
            return view;
        }
        let r = self.rotation_of(device);
        let pivot = Translation3::from(mast_centre_m);
        let about_pivot: Isometry3<f64> = Isometry3::from_parts(pivot, r)
            * Isometry3::from_parts(pivot.inverse(), UnitQuaternion::identity());
        ViewGeom {
            camera: view.camera,
            site_from_camera: about_pivot * view.site_from_camera,
        }
    }

    /// Drops what was learnt about `device` (its pose in the site file or Hello changed: a
    /// re-surveyed or moved box starts again from its new survey).
    pub fn forget(&mut self, device: u16) {
        self.rotation.remove(&device);
        self.pose.remove(&device);
        for f in &mut self.fixes {
            f.rays.retain(|r| r.device != device);
        }
        self.fixes.retain(|f| f.rays.len() >= 2);
    }

    /// Buffers one fix: its views, the ground height under it and its height.
    fn push(&mut self, time_us: u64, ground_z_m: f64, height_m: f64, rays: &[FixRay]) {
        let rays = rays
            .iter()
            .map(|r| {
                let undo = self.rotation_of(r.device).inverse();
                BufferedRay {
                    device: r.device,
                    origin_m: r.ray.origin_m,
                    surveyed_dir: undo * r.ray.dir,
                    surveyed_rotation: undo * r.rotation,
                    sigma_rad: r.sigma_rad,
                }
            })
            .collect();
        self.fixes.push_back(BufferedFix {
            time_us,
            ground_z_m,
            height_m,
            rays,
        });
        while self.fixes.len() > MAX_FIXES {
            self.fixes.pop_front();
        }
    }

    /// Runs a step when one is due at set time `t_us`; returns what it did.
    pub fn maybe_solve(&mut self, t_us: u64) -> Option<Step> {
        if self.mode == Mode::Off {
            return None;
        }
        let due = *self.next_solve_us.get_or_insert(t_us + SOLVE_EVERY_US);
        // Set time that steps back (a host clock step, a replay) does not stall the steps.
        if t_us < due && t_us + 2 * SOLVE_EVERY_US >= due {
            return None;
        }
        self.next_solve_us = Some(t_us + SOLVE_EVERY_US);
        self.fixes
            .retain(|f| f.time_us.abs_diff(t_us) <= MAX_AGE_US);
        self.last_fix_of_track
            .retain(|_, &mut last| last.abs_diff(t_us) <= MAX_AGE_US);
        // Boxes no step has updated lately drift back to their survey.
        let decay = (-(SOLVE_EVERY_US as f64) / DECAY_US).exp();
        for (d, w) in self.rotation.iter_mut() {
            let stale = self
                .updated_us
                .get(d)
                .is_none_or(|&u| u.abs_diff(t_us) > 2 * SOLVE_EVERY_US);
            if stale {
                *w *= decay;
            }
        }
        if self.fixes.len() < MIN_FIXES {
            return None;
        }
        let step = self.solve(t_us);
        Some(step)
    }

    /// One Gauss–Newton step over the buffer (points eliminated), applied to the rotations.
    fn solve(&mut self, t_us: u64) -> Step {
        let devices: Vec<u16> = {
            let mut d: Vec<u16> = self
                .fixes
                .iter()
                .flat_map(|f| f.rays.iter().map(|r| r.device))
                .collect();
            d.sort_unstable();
            d.dedup();
            d
        };
        let index: BTreeMap<u16, usize> =
            devices.iter().enumerate().map(|(i, &d)| (d, i)).collect();
        let n = devices.len();
        let mut s = DMatrix::<f64>::zeros(3 * n, 3 * n);
        let mut g = DVector::<f64>::zeros(3 * n);
        let rotations: Vec<UnitQuaternion<f64>> =
            devices.iter().map(|&d| self.rotation_of(d)).collect();
        let (mut used, mut rejected) = (0, 0);
        let mut used_by = vec![0usize; n];
        // Per camera, its rays' leave-one-out misses (sigmas) and the fixes it was blamed in.
        let mut pose_misses: Vec<Vec<f64>> = vec![Vec::new(); n];
        let mut pose_blamed = vec![0usize; n];
        // Each camera's current rotation (camera → site), for its pitch axis.
        let mut camera_rotation: Vec<Option<UnitQuaternion<f64>>> = vec![None; n];
        for fix in &self.fixes {
            if self.mode == Mode::Bearing && fix.rays.len() < 3 {
                // Two vertical planes always meet: no bearing is checked by two views.
                continue;
            }
            let current = |r: &BufferedRay| rotations[index[&r.device]];
            let rays: Vec<(Ray, f64)> = fix
                .rays
                .iter()
                .map(|r| {
                    (
                        Ray {
                            origin_m: r.origin_m,
                            dir: (current(r) * r.surveyed_dir).normalize(),
                        },
                        r.sigma_rad,
                    )
                })
                .collect();
            let Some(first) = triangulate(&rays, MIN_ANGLE_DEG) else {
                continue;
            };
            // Where on the worker's axis each view's box midpoint looks, relative to the
            // body's mid-height; the point is then triangulated from rays moved by it.
            let lift: Vec<f64> = fix
                .rays
                .iter()
                .zip(&rays)
                .map(|(r, (ray, _))| {
                    midpoint_lift_m(
                        &ray.origin_m,
                        &(current(r) * r.surveyed_rotation),
                        &first.point_m.xy(),
                        fix.ground_z_m,
                        fix.height_m,
                    )
                })
                .collect();
            let moved: Vec<(Ray, f64)> = rays
                .iter()
                .zip(&lift)
                .map(|((ray, s), dz)| {
                    (
                        Ray {
                            origin_m: ray.origin_m - Vector3::z() * *dz,
                            dir: ray.dir,
                        },
                        *s,
                    )
                })
                .collect();
            let Some(t) = triangulate(&moved, MIN_ANGLE_DEG) else {
                continue;
            };
            if moved.len() >= 3 {
                let misses: Vec<Option<f64>> = (0..moved.len())
                    .map(|k| leave_one_out_sigmas(&moved, k))
                    .collect();
                let worst = misses
                    .iter()
                    .enumerate()
                    .filter_map(|(k, m)| m.map(|m| (k, m)))
                    .max_by(|a, b| a.1.total_cmp(&b.1));
                for (k, m) in misses.iter().enumerate() {
                    let Some(m) = m else { continue };
                    let ci = index[&fix.rays[k].device];
                    pose_misses[ci].push(*m);
                    if worst.is_some_and(|(wk, wm)| wk == k && wm > BLAME_SIGMAS) {
                        pose_blamed[ci] += 1;
                    }
                }
            }
            let p0 = t.point_m;
            // Residual rows (e, ∂e/∂point, ∂e/∂rotation, weight) and the camera of each.
            let mut rows: Vec<Row> = Vec::new();
            let mut worst = 0.0f64;
            for (k, (ray, sigma)) in moved.iter().enumerate() {
                let ci = index[&fix.rays[k].device];
                camera_rotation[ci] = Some(current(&fix.rays[k]) * fix.rays[k].surveyed_rotation);
                let rel = p0 - ray.origin_m;
                // (residual, ∂/∂point, ∂/∂rotation) per row.
                let mut ray_rows: Vec<(f64, Vector3<f64>, Vector3<f64>)> = Vec::with_capacity(2);
                match self.mode {
                    Mode::Full | Mode::Off => {
                        let rho = rel.norm().max(0.1);
                        let (b1, b2) = basis_across(&ray.dir);
                        for b in [b1, b2] {
                            ray_rows.push((b.dot(&rel) / rho, b / rho, b.cross(&ray.dir)));
                        }
                    }
                    Mode::Bearing => {
                        // The angle across the ray's vertical plane only.
                        let dh = ray.dir.xy().norm();
                        if dh < 0.05 {
                            continue;
                        }
                        let rho = rel.xy().norm().max(0.1);
                        let a = Vector3::new(-ray.dir.y, ray.dir.x, 0.0) / dh;
                        ray_rows.push((a.dot(&rel) / rho, a / rho, -ray.dir.cross(&a) / dh));
                    }
                }
                let z = ray_rows.iter().map(|r| r.0 * r.0).sum::<f64>().sqrt() / sigma;
                worst = worst.max(z);
                let huber = if z <= HUBER_SIGMAS {
                    1.0
                } else {
                    HUBER_SIGMAS / z
                };
                let w = huber / (sigma * sigma);
                for (e, j_p, j_w) in ray_rows {
                    rows.push(Row {
                        cam: ci,
                        e,
                        j_p,
                        j_w,
                        w,
                    });
                }
            }
            let limit = if fix.rays.len() == 2 {
                REJECT_SIGMAS / 2.0
            } else {
                REJECT_SIGMAS
            };
            if worst > limit {
                rejected += 1;
                continue;
            }
            let mut a = Matrix3::zeros();
            let mut gp = Vector3::zeros();
            for r in &rows {
                a += r.j_p * r.j_p.transpose() * r.w;
                gp += r.j_p * r.e * r.w;
            }
            if self.mode == Mode::Bearing {
                // The point's height is not measured by bearings: any value does.
                a[(2, 2)] += 1.0;
            }
            let Some(a_inv) = a.try_inverse() else {
                continue;
            };
            used += 1;
            for r in &fix.rays {
                used_by[index[&r.device]] += 1;
            }
            // Per camera of the fix: Σ J_wᵀ w J_w, Σ J_pᵀ w J_w (point × rotation), Σ J_wᵀ w e.
            let mut per_cam: Vec<CamBlock> = Vec::new();
            for r in &rows {
                let k = match per_cam.iter().position(|c| c.cam == r.cam) {
                    Some(k) => k,
                    None => {
                        per_cam.push(CamBlock {
                            cam: r.cam,
                            ww: Matrix3::zeros(),
                            pw: Matrix3::zeros(),
                            we: Vector3::zeros(),
                        });
                        per_cam.len() - 1
                    }
                };
                per_cam[k].ww += r.j_w * r.j_w.transpose() * r.w;
                per_cam[k].pw += r.j_p * r.j_w.transpose() * r.w;
                per_cam[k].we += r.j_w * r.e * r.w;
            }
            for bi in &per_cam {
                let mut block = s.fixed_view_mut::<3, 3>(3 * bi.cam, 3 * bi.cam);
                block += bi.ww;
                let gw = bi.we - bi.pw.transpose() * a_inv * gp;
                let mut gv = g.fixed_rows_mut::<3>(3 * bi.cam);
                gv += gw;
                for bj in &per_cam {
                    let cross = bi.pw.transpose() * a_inv * bj.pw;
                    let mut block = s.fixed_view_mut::<3, 3>(3 * bi.cam, 3 * bj.cam);
                    block -= cross;
                }
            }
        }
        for (i, &d) in devices.iter().enumerate() {
            let w = self
                .rotation
                .get(&d)
                .copied()
                .unwrap_or_else(Vector3::zeros);
            let mut prior = Matrix3::identity() / (PRIOR_SIGMA_RAD * PRIOR_SIGMA_RAD);
            if self.mode == Mode::Bearing {
                if let Some(r) = camera_rotation[i] {
                    let pitch = r * Vector3::x();
                    prior += pitch
                        * pitch.transpose()
                        * (1.0 / PITCH_HELD_SIGMA_RAD.powi(2) - 1.0 / PRIOR_SIGMA_RAD.powi(2));
                }
            }
            let mut block = s.fixed_view_mut::<3, 3>(3 * i, 3 * i);
            block += prior;
            let mut gv = g.fixed_rows_mut::<3>(3 * i);
            gv += prior * w;
        }
        if used > 0 {
            if let Some(chol) = s.cholesky() {
                let delta = chol.solve(&(-g));
                let cov = chol.inverse();
                for (i, &d) in devices.iter().enumerate() {
                    let sigma =
                        Vector3::from_fn(|k, _| cov[(3 * i + k, 3 * i + k)].max(0.0).sqrt());
                    self.sigma_rad.insert(d, sigma);
                    // Only a box the fixes pin down is moved; the others keep (and slowly
                    // lose) what they had.
                    // (A direction the rays do not see stays at the prior's mean, the
                    // survey: the test is that some direction is known.)
                    // (In bearing mode the held pitch axis is "known" by construction: the
                    // yaw, about the site's vertical, is what must be.)
                    let known = match self.mode {
                        Mode::Bearing => sigma.z,
                        _ => sigma.min(),
                    };
                    if used_by[i] < MIN_FIXES_PER_BOX || known > MAX_POSTERIOR_SIGMA_RAD {
                        continue;
                    }
                    let old = self
                        .rotation
                        .get(&d)
                        .copied()
                        .unwrap_or_else(Vector3::zeros);
                    let mut w =
                        old + Vector3::new(delta[3 * i], delta[3 * i + 1], delta[3 * i + 2]);
                    if w.norm() > MAX_CORRECTION_RAD {
                        w *= MAX_CORRECTION_RAD / w.norm();
                    }
                    self.rotation.insert(d, w);
                    self.updated_us.insert(d, t_us);
                }
            }
        }
        let mut pose = BTreeMap::new();
        for (i, &d) in devices.iter().enumerate() {
            let misses = &mut pose_misses[i];
            if misses.len() < MIN_FIXES_PER_BOX {
                continue;
            }
            misses.sort_unstable_by(f64::total_cmp);
            let saturated = self
                .rotation
                .get(&d)
                .is_some_and(|w| w.norm() >= 0.999 * MAX_CORRECTION_RAD);
            pose.insert(
                d,
                PoseCheck {
                    fixes: misses.len(),
                    blamed: pose_blamed[i] as f64 / misses.len() as f64,
                    median_sigmas: misses[misses.len() / 2],
                    saturated,
                },
            );
        }
        self.pose = pose.clone();
        Step {
            fixes_used: used,
            fixes_rejected: rejected,
            pose,
        }
    }
}

/// How far ray `k` misses the point the other rays triangulate, in sigmas of its own noise
/// and the point's uncertainty across it; `None` when the others do not triangulate.
fn leave_one_out_sigmas(rays: &[(Ray, f64)], k: usize) -> Option<f64> {
    let others: Vec<(Ray, f64)> = rays
        .iter()
        .enumerate()
        .filter(|&(i, _)| i != k)
        .map(|(_, r)| *r)
        .collect();
    let t = triangulate(&others, MIN_ANGLE_DEG)?;
    let (ray, sigma) = rays[k];
    let rel = t.point_m - ray.origin_m;
    let range = rel.norm().max(0.1);
    let across = rel - ray.dir * rel.dot(&ray.dir);
    // The point's spread across this ray (its largest axis there), as an angle at this camera.
    let off = Matrix3::identity() - ray.dir * ray.dir.transpose();
    let across_cov = off * t.cov_m2 * off;
    let point_sigma_rad = across_cov.symmetric_eigenvalues().max().max(0.0).sqrt() / range;
    Some(across.norm() / range / sigma.hypot(point_sigma_rad))
}

/// How far above the body's mid-height a camera's box midpoint looks, metres: the box of a
/// vertical body on `axis_xy` from `ground_z_m` to `ground_z_m + height_m` spans the
/// projections of its bottom and top; the ray through their image midpoint crosses the
/// axis here (pinhole: the boxes are in the undistorted image).
fn midpoint_lift_m(
    centre_m: &Vector3<f64>,
    site_from_camera: &UnitQuaternion<f64>,
    axis_xy: &nalgebra::Vector2<f64>,
    ground_z_m: f64,
    height_m: f64,
) -> f64 {
    let normalised = |z: f64| {
        let p = site_from_camera.inverse() * (Vector3::new(axis_xy.x, axis_xy.y, z) - centre_m);
        (p.z > 1e-3).then(|| nalgebra::Vector2::new(p.x / p.z, p.y / p.z))
    };
    let (Some(bottom), Some(top)) = (normalised(ground_z_m), normalised(ground_z_m + height_m))
    else {
        return 0.0;
    };
    let m = (bottom + top) / 2.0;
    let dir = site_from_camera * Vector3::new(m.x, m.y, 1.0);
    let h = dir.xy().norm();
    let d = (axis_xy - centre_m.xy()).norm();
    if h < 1e-9 {
        return 0.0;
    }
    let z = centre_m.z + dir.z * d / h;
    z - (ground_z_m + height_m / 2.0)
}

/// One residual row of a view: the angle `e` across its ray, its derivatives by the fix's
/// point and by the camera's rotation, its weight.
struct Row {
    cam: usize,
    e: f64,
    j_p: Vector3<f64>,
    j_w: Vector3<f64>,
    w: f64,
}

/// One camera's sums over its rows in one fix: Σ w J_w J_wᵀ, Σ w J_p J_wᵀ, Σ w J_w e.
struct CamBlock {
    cam: usize,
    ww: Matrix3<f64>,
    pw: Matrix3<f64>,
    we: Vector3<f64>,
}

/// Two unit vectors across `d` (and across each other).
fn basis_across(d: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if d.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    let b1 = d.cross(&helper).normalize();
    let b2 = d.cross(&b1).normalize();
    (b1, b2)
}

impl Engine {
    /// Buffers a worker's fix for the extrinsic refinement when it is a good one: a
    /// confirmed, slow track, triangulated from whole boxes (no frame edge, no other box
    /// touching it in its view) of two or more fixed RGB cameras of different boxes.
    pub(super) fn note_for_extrinsics(
        &mut self,
        obs: &[Observation],
        cluster: &Cluster,
        fix: &Fix,
        track: Option<(u64, Vector3<f64>)>,
        set: &SetRays,
        t_us: u64,
    ) {
        if self.extrinsics.mode == Mode::Off || !fix.triangulated {
            return;
        }
        if self.kind_of(&fix.class) != ObjectKind::Worker {
            return;
        }
        let Some((track_id, v)) = track else { return };
        let speed = v.xy().norm();
        if speed > MAX_SPEED_M_S {
            return;
        }
        let (Some(centre), Some(height_m)) = (fix.centre_m, fix.height_m) else {
            return;
        };
        if !WORKER_HEIGHT_M.contains(&height_m) {
            return;
        }
        let recent = self
            .extrinsics
            .last_fix_of_track
            .get(&track_id)
            .is_some_and(|&last| last.abs_diff(t_us) < TRACK_EVERY_US);
        if recent {
            return;
        }
        let mut rays: Vec<FixRay> = Vec::new();
        for &i in &cluster.members {
            let o = &obs[i];
            let Some((device, rotation)) = set.fixed_rgb.get(o.view).copied().flatten() else {
                continue;
            };
            let c = o.cut;
            let alone = set.isolated.get(i).copied().unwrap_or(false);
            if c.left || c.right || c.top || c.bottom || o.foot_hidden || !alone {
                continue;
            }
            if rays.iter().any(|r| r.device == device) {
                continue;
            }
            let rho = (centre - o.centre.origin_m).norm().max(1.0);
            let dt_s = (t_us as f64 - o.time_us as f64).abs() / 1e6;
            let motion_m = MOTION_DOUBT * speed * dt_s;
            let sigma =
                (o.sigma_rad.powi(2) + (BODY_SIGMA_M / rho).powi(2) + (motion_m / rho).powi(2))
                    .sqrt();
            rays.push(FixRay {
                device,
                ray: o.centre,
                rotation,
                sigma_rad: sigma,
            });
        }
        let wide = rays.iter().enumerate().any(|(a, ra)| {
            rays[a + 1..]
                .iter()
                .any(|rb| angle_deg(&ra.ray.dir, &rb.ray.dir) >= MIN_ANGLE_DEG)
        });
        let finite = rays
            .iter()
            .all(|r| r.sigma_rad.is_finite() && r.sigma_rad > 0.0);
        if wide && finite {
            self.extrinsics.push(t_us, fix.point_m.z, height_m, &rays);
            self.extrinsics.last_fix_of_track.insert(track_id, t_us);
        }
    }

    /// Runs the refinement's step when due (after a set's fixes are buffered).
    pub(super) fn refine_extrinsics(&mut self, t_us: u64) {
        let Some(step) = self.extrinsics.maybe_solve(t_us) else {
            return;
        };
        for (&device, check) in &step.pose {
            let key = format!("pose-disagrees-{device}");
            if check.cleared() {
                self.clear_alert(&key);
            }
            if !check.suspect() {
                continue;
            }
            let name = self
                .devices
                .get(&device)
                .map_or_else(|| format!("box {device}"), |d| d.name.clone());
            let message = format!(
                "{name}: its rays miss the other boxes' fixes by {:.1}σ (median; worst ray in \
                 {:.0} % of {} fixes{}): the mast has moved beyond what the host corrects — \
                 re-survey it",
                check.median_sigmas,
                100.0 * check.blamed,
                check.fixes,
                if check.saturated {
                    ", correction at its limit"
                } else {
                    ""
                }
            );
            self.raise(
                t_us,
                crate::snapshot::AlertKind::DeviceFault,
                key,
                message,
                Some(device),
                None,
                None,
                None,
            );
        }
        if self.debug_fixes {
            let deg = |v: &Vector3<f64>| {
                format!(
                    "[{:.3},{:.3},{:.3}]",
                    v.x.to_degrees(),
                    v.y.to_degrees(),
                    v.z.to_degrees()
                )
            };
            let c: Vec<String> = self
                .extrinsics
                .sigma_rad
                .iter()
                .map(|(d, sigma)| {
                    let w = self.extrinsics.rotation.get(d).map(deg).unwrap_or_default();
                    format!("{d}:{w}° σ{}°", deg(sigma))
                })
                .collect();
            eprintln!(
                "EXTRINSICS t={t_us} fixes={} rejected={} {}",
                step.fixes_used,
                step.fixes_rejected,
                c.join(" ")
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Four masts at the corners of a 40 × 30 m site, 6 m up.
    fn masts() -> Vec<Vector3<f64>> {
        vec![
            Vector3::new(0.0, 0.0, 6.0),
            Vector3::new(40.0, 0.0, 6.0),
            Vector3::new(40.0, 30.0, 6.0),
            Vector3::new(0.0, 30.0, 6.0),
        ]
    }

    /// Feeds `steps` rounds of `per_step` fixes of random points seen by every mast through
    /// its surveyed pose (true pose rotated by `errors`), with `noise_rad` of ray noise.
    /// `down_bias_rad`: every box centre of every camera this far down the image (a
    /// detector's vertical offset).
    fn run_with(
        mode: Mode,
        errors: &[Vector3<f64>],
        steps: usize,
        per_step: usize,
        noise_rad: f64,
        down_bias_rad: f64,
    ) -> ExtrinsicRefiner {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut refiner = ExtrinsicRefiner::new(mode);
        let masts = masts();
        let truth: Vec<UnitQuaternion<f64>> = masts
            .iter()
            .map(|c| {
                geometry::transform::look_at(*c, Vector3::new(20.0, 15.0, 0.0))
                    .expect("a mast looks at the site")
                    .rotation
            })
            .collect();
        let height = 1.8;
        let mut t = 0u64;
        for _ in 0..steps {
            for _ in 0..per_step {
                let (x, y) = (rng.random_range(2.0..38.0), rng.random_range(2.0..28.0));
                let rays: Vec<FixRay> = masts
                    .iter()
                    .enumerate()
                    .map(|(i, c)| {
                        // The box midpoint of a vertical body in the true camera.
                        let n = |z: f64| {
                            let p = truth[i].inverse() * (Vector3::new(x, y, z) - c);
                            nalgebra::Vector2::new(p.x / p.z, p.y / p.z)
                        };
                        let m = (n(0.0) + n(height)) / 2.0;
                        let d_true =
                            (truth[i] * Vector3::new(m.x, m.y + down_bias_rad, 1.0)).normalize();
                        let noisy = (d_true
                            + Vector3::new(
                                rng.random_range(-1.0..1.0),
                                rng.random_range(-1.0..1.0),
                                rng.random_range(-1.0..1.0),
                            ) * noise_rad)
                            .normalize();
                        let error = UnitQuaternion::from_scaled_axis(errors[i]);
                        let now = refiner.rotation_of(i as u16);
                        FixRay {
                            device: i as u16,
                            ray: Ray {
                                origin_m: *c,
                                dir: now * error * noisy,
                            },
                            rotation: now * error * truth[i],
                            sigma_rad: noise_rad,
                        }
                    })
                    .collect();
                refiner.push(t, 0.0, height, &rays);
                t += 10_000;
            }
            t += SOLVE_EVERY_US;
            refiner.maybe_solve(t);
        }
        refiner
    }

    /// A rotation vector from degrees about the site axes.
    fn deg(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z) * std::f64::consts::PI / 180.0
    }

    /// Four masts' survey errors of the size a careful survey leaves (≈ 0.05° per axis).
    fn survey_errors() -> [Vector3<f64>; 4] {
        [
            deg(0.05, -0.04, 0.06),
            deg(-0.06, 0.03, -0.02),
            deg(0.02, 0.07, 0.04),
            deg(-0.03, -0.05, -0.07),
        ]
    }

    fn run(
        errors: &[Vector3<f64>],
        steps: usize,
        per_step: usize,
        noise_rad: f64,
    ) -> ExtrinsicRefiner {
        run_with(Mode::Full, errors, steps, per_step, noise_rad, 0.0)
    }

    #[test]
    fn bearings_recover_yaw_and_leave_a_detectors_vertical_offset_alone() {
        let deg = std::f64::consts::PI / 180.0;
        let yaw = [0.05, -0.06, 0.04, -0.03].map(|z| Vector3::new(0.0, 0.0, z * deg));
        let refiner = run_with(Mode::Bearing, &yaw, 8, 300, 0.001, 0.0);
        for (i, e) in yaw.iter().enumerate() {
            let sigma = refiner
                .sigma_rad
                .get(&(i as u16))
                .map(|s| s.map(f64::to_degrees));
            let w = *refiner
                .rotation
                .get(&(i as u16))
                .unwrap_or_else(|| panic!("mast {i} not corrected, σ {sigma:?}°"));
            let left = (w + e).norm().to_degrees();
            assert!(left < 0.02, "mast {i}: corrected to {left:.4}° ({w:?})");
        }
        // Every box 1 mrad low (about a pixel): bearings hardly see it; the full model reads
        // it as the masts' pitch (why that model is opt-in).
        let worst = |mode| {
            run_with(mode, &[Vector3::zeros(); 4], 4, 300, 0.001, 0.001)
                .rotation
                .values()
                .map(|w| w.norm().to_degrees())
                .fold(0.0, f64::max)
        };
        let (bearing, full) = (worst(Mode::Bearing), worst(Mode::Full));
        assert!(bearing < 0.015, "bearing {bearing}°");
        assert!(full > 2.0 * bearing, "full {full}° vs bearing {bearing}°");
    }

    #[test]
    fn the_box_midpoint_looks_where_its_projection_says() {
        let c = Vector3::new(0.0, 0.0, 6.0);
        let r = geometry::transform::look_at(c, Vector3::new(20.0, 15.0, 0.0))
            .expect("looks at the site")
            .rotation;
        let axis = nalgebra::Vector2::new(18.0, 12.0);
        let lift = midpoint_lift_m(&c, &r, &axis, 0.0, 1.8);
        // Independently: the height on the axis whose image row is the box's middle row.
        let v = |z: f64| {
            let p = r.inverse() * (Vector3::new(axis.x, axis.y, z) - c);
            p.y / p.z
        };
        let target = (v(0.0) + v(1.8)) / 2.0;
        let (mut lo, mut hi) = (0.0, 1.8);
        for _ in 0..60 {
            let mid = (lo + hi) / 2.0;
            // Image y grows downwards: higher points have smaller v.
            if v(mid) > target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let want = (lo + hi) / 2.0 - 0.9;
        assert!((lift - want).abs() < 2e-3, "lift {lift} vs {want}");
        assert!(
            lift.abs() > 1e-3,
            "a mast above the worker sees a shifted midpoint: {lift}"
        );
    }

    #[test]
    fn survey_rotations_are_recovered_from_shared_points() {
        let errors = survey_errors();
        let refiner = run(&errors, 8, 300, 0.001);
        for (i, e) in errors.iter().enumerate() {
            let w = refiner.rotation[&(i as u16)];
            let left = (w + e).norm().to_degrees();
            assert!(
                left < 0.012,
                "mast {i}: error {:.3}°, corrected to {:.4}° ({w:?})",
                e.norm().to_degrees(),
                left
            );
        }
    }

    #[test]
    fn a_resurveyed_box_starts_again() {
        let deg = std::f64::consts::PI / 180.0;
        let errors = [Vector3::new(0.05, 0.0, 0.0) * deg; 4];
        let mut refiner = run(&errors, 3, 300, 0.001);
        assert!(refiner.rotation.contains_key(&2));
        refiner.forget(2);
        assert!(!refiner.rotation.contains_key(&2));
        assert!(refiner
            .fixes
            .iter()
            .all(|f| f.rays.iter().all(|r| r.device != 2)));
        assert!(refiner.fixes.iter().all(|f| f.rays.len() == 3));
    }

    #[test]
    fn a_knocked_mast_is_told_from_survey_error() {
        // Survey error within what the refinement corrects: nobody is suspect.
        let errors = survey_errors();
        let refiner = run(&errors, 4, 300, 0.001);
        for d in 0..4u16 {
            let check = refiner
                .pose_check(d)
                .expect("every mast is in three-view fixes");
            assert!(!check.suspect(), "mast {d}: {check:?}");
        }
        // Mast 2 knocked by 1° (a truck hit it): it is suspect, the others are not.
        let mut knocked = errors;
        knocked[2] = deg(0.0, 0.3, 1.0);
        let refiner = run(&knocked, 4, 300, 0.001);
        for d in 0..4u16 {
            let check = refiner
                .pose_check(d)
                .expect("every mast is in three-view fixes");
            assert_eq!(check.suspect(), d == 2, "mast {d}: {check:?}");
            // The blame tells them apart, not the correction's cap.
            if d == 2 {
                assert!(check.blamed > 0.9, "{check:?}");
            } else {
                assert!(
                    check.blamed < 0.05 && check.cleared(),
                    "mast {d}: {check:?}"
                );
            }
        }
    }

    #[test]
    fn a_surveyed_site_without_error_stays_put() {
        let refiner = run(&[Vector3::zeros(); 4], 4, 300, 0.001);
        for w in refiner.rotation.values() {
            assert!(w.norm().to_degrees() < 0.01, "{w:?}");
        }
    }

    #[test]
    fn correction_turns_both_cameras_of_a_mast_about_the_rgb_centre() {
        let mut refiner = ExtrinsicRefiner::new(Mode::Full);
        let w = Vector3::new(0.0, 0.0, 0.01);
        refiner.rotation.insert(3, w);
        let cam = geometry::Camera::new(
            640,
            480,
            geometry::Intrinsics {
                fx: 500.0,
                fy: 500.0,
                cx: 319.5,
                cy: 239.5,
            },
            geometry::Distortion::default(),
        );
        let rgb = ViewGeom {
            camera: cam,
            site_from_camera: Isometry3::translation(1.0, 2.0, 6.0),
        };
        let ir = ViewGeom {
            camera: cam,
            site_from_camera: Isometry3::translation(1.1, 2.0, 6.0),
        };
        let c = rgb.site_from_camera.translation.vector;
        let rgb2 = refiner.corrected(3, rgb, c);
        let ir2 = refiner.corrected(3, ir, c);
        assert!((rgb2.site_from_camera.translation.vector - c).norm() < 1e-12);
        // The IR camera 10 cm beside the pivot swings with the mast.
        let moved =
            ir2.site_from_camera.translation.vector - ir.site_from_camera.translation.vector;
        assert!(
            (moved - Vector3::new(0.0, 0.001, 0.0)).norm() < 1e-5,
            "{moved:?}"
        );
        // A device without a correction is untouched.
        assert_eq!(refiner.corrected(4, rgb, c), rgb);
    }
}
