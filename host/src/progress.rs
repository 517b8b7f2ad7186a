//! Construction progress from the cameras (issue 14, S0 Sec. 2 and Eq. 32): which design
//! elements each camera sees and where (visibility from the design model itself), the boxes'
//! evidence fused per element into X_m/X_d with an uncertainty, and states with the time of
//! each change.
//!
//! ```text
//! Hello ─► view (announced intrinsics, pose) ─► cells of CELL_PX px: 2×2 rays each against
//!          every element mesh and the terrain; a cell whose four rays hit the same element
//!          first belongs to it, weighted by the surface it covers (t² / |cos|) and less
//!          near the region's border (BORDER_FACTORS)
//!       ─► ElementRegions (kind 22) to the box
//! ElementEvidence (kind 23) ─► per view: median of its last RECENT_PASSES passes, timed
//!          as that pass
//!       ─► per element: weighted median over fresh views (weight = confidence × √pixels;
//!          two views: their weighted mean), σ from the per-view noise and the spread
//!       ─► a start only with the support of most views; monotone (a drop counts only when
//!          every view reads it for REMOVAL_PASSES fusions per view)
//!       ─► state: not started < STARTED, complete ≥ COMPLETE; never seen: unobserved
//! ```

use std::collections::{BTreeMap, VecDeque};
use std::sync::Mutex;

use geometry::nalgebra::{Isometry3, Point2, Vector3};
use protocol::{
    CameraCalibration, CameraKind, CellRun, DeviceId, ElementEvidence, ElementRegion,
    ElementRegions, Hello,
};
use serde::Serialize;

/// Cell size of the region grid, pixels of the announced image.
pub const CELL_PX: u16 = 8;
/// Progress below this is "not started".
pub const STARTED: f64 = 0.05;
/// Progress at or above this is "complete".
pub const COMPLETE: f64 = 0.95;
/// A fused value this far below the current progress, this many fusions in a row, is a
/// removal (progress goes down); anything less is noise and progress stays.
pub const REMOVAL_DROP: f64 = 0.25;
/// See [`REMOVAL_DROP`].
pub const REMOVAL_PASSES: u32 = 3;
/// Passes of one view kept; the view's value is their median (a noise peak or a passer-by
/// the detector missed in up to two of five passes does not move it), timed as that pass.
pub const RECENT_PASSES: usize = 5;
/// A view whose last pass is older than this, or than [`STALE_PASS_INTERVALS`] of its own
/// pass interval if that is longer, is left out of the fusion, µs.
pub const VIEW_STALE_US: u64 = 60_000_000;
/// See [`VIEW_STALE_US`]: a box passes every 2 min on a site (every 1.5 s in the CI
/// scenario), so a fixed 60 s left every fusion with the one view that had just passed, and
/// the majority and "every view denies" rules never ran outside the simulator (review).
pub const STALE_PASS_INTERVALS: f64 = 2.5;
/// Least confidence (0–1) and pixels for a pass to count.
pub const MIN_CONFIDENCE: f64 = 0.2;
/// See [`MIN_CONFIDENCE`].
pub const MIN_PIXELS: u32 = 4 * (CELL_PX as u32) * (CELL_PX as u32);
/// Weight factors of region cells one and two cells from the region's border (see
/// `border_factors`).
pub const BORDER_FACTORS: [f64; 2] = [0.2, 0.6];

/// The state of one element.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    /// No camera has measured it (not 0 %: unknown).
    Unobserved,
    /// Measured, nothing built.
    NotStarted,
    /// Partly built.
    InProgress,
    /// Built.
    Complete,
}

/// One design element as the cameras see it (GET /api/progress).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ElementProgress {
    /// IFC GlobalId (or plain element id).
    pub id: String,
    pub name: String,
    pub ifc_type: String,
    pub state: State,
    /// X_m / X_d, `None` while unobserved.
    pub fraction: Option<f64>,
    /// One standard deviation of `fraction`.
    pub sigma: Option<f64>,
    /// Views (device, camera) that see it in the design model.
    pub visible_in: usize,
    /// Views whose evidence went into `fraction`.
    pub views_used: usize,
    /// Host time of the last evidence used, UTC µs.
    pub as_of_us: Option<u64>,
    /// Every state change with its host time (UTC µs), oldest first.
    pub changes: Vec<(State, u64)>,
}

/// Whether a view's evidence passes are measurements (health of the evidence, per view).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PassState {
    /// Regions sent, no pass received yet (commissioning).
    Waiting,
    /// Its last pass measured the elements.
    Measuring,
    /// Its last pass was refused by the box (light, exposure, a non-global change, its
    /// reference scene covered): its elements go stale although the box is connected.
    Refusing,
    /// No pass within 2.5 of its own pass intervals (at least [`VIEW_STALE_US`]).
    Silent,
}

/// The evidence passes of one view (device, camera): how many came, how many the box refused
/// and since when, so a camera whose every pass is refused shows up as such and not only
/// as stale progress.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ViewPasses {
    pub device: DeviceId,
    /// `rgb` (evidence comes from the RGB camera only).
    pub camera: String,
    pub state: PassState,
    /// Passes received (measured and refused).
    pub passes: u64,
    /// Of them refused by the box.
    pub refused: u64,
    /// Refused passes since its last measured one.
    pub refused_in_a_row: u64,
    /// Host time of its last pass and of its last measured pass, UTC µs.
    pub last_pass_us: Option<u64>,
    pub last_measured_us: Option<u64>,
}

/// All elements (GET /api/progress).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProgressReport {
    /// Host time of the report, UTC µs.
    pub time_us: u64,
    /// Grid cell size of the regions, pixels.
    pub cell_px: u16,
    pub elements: Vec<ElementProgress>,
    /// Every view the regions were sent to, with the health of its evidence passes.
    pub views: Vec<ViewPasses>,
}

/// Pass counts of one view (see [`ViewPasses`]).
#[derive(Debug, Clone, Default)]
struct PassLog {
    passes: u64,
    refused: u64,
    refused_in_a_row: u64,
    last_pass_us: Option<u64>,
    last_measured_us: Option<u64>,
    /// Gaps between passes, the last few (its pass interval: their median).
    gaps: VecDeque<u64>,
}

impl PassLog {
    fn record(&mut self, refused: bool, now_us: u64) {
        if let Some(last) = self.last_pass_us {
            self.gaps.push_back(now_us.saturating_sub(last));
            while self.gaps.len() > RECENT_PASSES {
                self.gaps.pop_front();
            }
        }
        self.passes += 1;
        self.last_pass_us = Some(now_us);
        if refused {
            self.refused += 1;
            self.refused_in_a_row += 1;
        } else {
            self.refused_in_a_row = 0;
            self.last_measured_us = Some(now_us);
        }
    }

    fn state(&self, now_us: u64) -> PassState {
        let Some(last) = self.last_pass_us else {
            return PassState::Waiting;
        };
        let mut gaps: Vec<u64> = self.gaps.iter().copied().collect();
        gaps.sort_unstable();
        let interval = gaps.get(gaps.len() / 2).copied().unwrap_or(0);
        let stale = VIEW_STALE_US.max((interval as f64 * STALE_PASS_INTERVALS) as u64);
        if now_us.saturating_sub(last) > stale {
            PassState::Silent
        } else if self.refused_in_a_row > 0 {
            PassState::Refusing
        } else {
            PassState::Measuring
        }
    }
}

#[derive(Debug, Clone)]
struct SceneElement {
    id: String,
    name: String,
    ifc_type: String,
    mesh: design::Mesh,
    lo: Vector3<f64>,
    hi: Vector3<f64>,
}

/// The last passes of one view of one element.
#[derive(Debug, Clone, Default)]
struct ViewTrack {
    /// (fraction, confidence, pixels, host receive time µs), oldest first.
    recent: VecDeque<(f64, f64, u32, u64)>,
    last_us: u64,
}

impl ViewTrack {
    /// How long after its last pass this view still counts, µs (see [`VIEW_STALE_US`]).
    fn stale_after_us(&self) -> u64 {
        // The (upper) median gap between its recent passes: one gap of refused passes (a
        // night) is not the box's pass interval, a changed cadence is.
        let mut gaps: Vec<u64> = self
            .recent
            .iter()
            .zip(self.recent.iter().skip(1))
            .map(|(a, b)| b.3.saturating_sub(a.3))
            .collect();
        gaps.sort_unstable();
        let interval = gaps.get(gaps.len() / 2).copied().unwrap_or(0);
        VIEW_STALE_US.max((interval as f64 * STALE_PASS_INTERVALS) as u64)
    }
}

#[derive(Debug, Clone)]
struct Track {
    views: BTreeMap<(DeviceId, u8), ViewTrack>,
    visible_in: usize,
    progress: Option<f64>,
    sigma: Option<f64>,
    views_used: usize,
    as_of_us: Option<u64>,
    /// Fusions in a row in which every view read well below the progress (a removal).
    below: u32,
    state: State,
    changes: Vec<(State, u64)>,
}

#[derive(Debug, Default)]
struct Inner {
    /// Per (device, camera): element number → visible.
    visible: BTreeMap<(DeviceId, u8), Vec<u16>>,
    /// Per (device, camera): the pixels each element's regions sent to it cover (an evidence
    /// pass cannot have used more).
    region_pixels: BTreeMap<(DeviceId, u8), BTreeMap<u16, u32>>,
    /// Per (device, camera): its passes, measured and refused.
    passes: BTreeMap<(DeviceId, u8), PassLog>,
    tracks: Vec<Option<Track>>,
}

/// The host's progress state: the design scene and the fused evidence.
#[derive(Debug)]
pub struct Progress {
    elements: Vec<SceneElement>,
    terrain: geometry::terrain::Terrain,
    /// Survey poses from the site file (used when a Hello carries none).
    site_poses: BTreeMap<DeviceId, [Option<protocol::Pose>; 2]>,
    version: u32,
    inner: Mutex<Inner>,
}

/// A ray's hit on an element: (element index, distance, unit normal).
type Hit = (usize, f64, Vector3<f64>);

fn camera_byte(c: CameraKind) -> u8 {
    c as u8
}

impl Progress {
    /// The progress state of `site`'s design model; `None` without one (or one that does
    /// not load: the caller logs why).
    pub fn of_site(site: &site::SiteConfig) -> Result<Option<Progress>, String> {
        let model = crate::design_cmd::load_model(site).map_err(|e| format!("{e:#}"))?;
        let Some(model) = model else {
            return Ok(None);
        };
        let site_poses = site
            .devices
            .iter()
            .map(|d| {
                (
                    d.id,
                    [
                        d.rgb.to_calibration().site_from_camera,
                        d.ir.to_calibration().site_from_camera,
                    ],
                )
            })
            .collect();
        Ok(Some(Progress::new(
            &model,
            site.terrain.clone(),
            site_poses,
        )))
    }

    /// The progress state of `model`'s elements with geometry over `terrain`.
    pub fn new(
        model: &design::Model,
        terrain: geometry::terrain::Terrain,
        site_poses: BTreeMap<DeviceId, [Option<protocol::Pose>; 2]>,
    ) -> Progress {
        let elements: Vec<SceneElement> = model
            .elements()
            .iter()
            .filter_map(|e| {
                let b = e.mesh.bounds()?;
                Some(SceneElement {
                    id: e.global_id.clone(),
                    name: e.name.clone(),
                    ifc_type: e.ifc_type.clone(),
                    mesh: e.mesh.clone(),
                    lo: Vector3::from(b.min),
                    hi: Vector3::from(b.max),
                })
            })
            .take(u16::MAX as usize)
            .collect();
        let n = elements.len();
        Progress {
            elements,
            terrain,
            site_poses,
            version: 1,
            inner: Mutex::new(Inner {
                visible: BTreeMap::new(),
                region_pixels: BTreeMap::new(),
                passes: BTreeMap::new(),
                tracks: vec![None; n],
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The two nearest elements along a ray before the terrain: (element, distance,
    /// normal) of the first, and the element behind it (`None`: the ground or the sky).
    fn hits(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(Hit, Option<usize>)> {
        let ground = self
            .terrain
            .intersect_ray_distance_m(o, d, 2000.0)
            .unwrap_or(f64::INFINITY);
        let mut found: Vec<(usize, f64, Vector3<f64>)> = Vec::new();
        for (i, e) in self.elements.iter().enumerate() {
            if !ray_meets_box(o, d, &e.lo, &e.hi) {
                continue;
            }
            if let Some((t, n)) = e.mesh.ray_hit([o.x, o.y, o.z], [d.x, d.y, d.z], 1e-6) {
                if t < ground {
                    found.push((i, t, Vector3::from(n)));
                }
            }
        }
        found.sort_by(|a, b| a.1.total_cmp(&b.1));
        let first = *found.first()?;
        Some((first, found.get(1).map(|h| h.0)))
    }

    /// Where each element is in the image of `cal` (announced intrinsics) at `pose`.
    pub fn regions_of_view(
        &self,
        cal: &CameraCalibration,
        site_from_camera: &Isometry3<f64>,
    ) -> Vec<ElementRegion> {
        let camera = crate::engine::camera_of(cal);
        let cell = f64::from(CELL_PX);
        let cols = cal.width.div_ceil(u32::from(CELL_PX)) as usize;
        let rows = cal.height.div_ceil(u32::from(CELL_PX)) as usize;
        let o = site_from_camera.translation.vector;
        // Owner, surface weight and the element behind (+1; 0: none) of every cell.
        let mut owner: Vec<Option<(usize, f64, u16)>> = vec![None; cols * rows];
        for r in 0..rows {
            for c in 0..cols {
                let mut first: Option<usize> = None;
                let mut behind: Option<Option<usize>> = None;
                let mut weight = 0.0;
                let mut same = true;
                for (du, dv) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                    let px = Point2::new((c as f64 + du) * cell, (r as f64 + dv) * cell);
                    if px.x >= f64::from(cal.width) || px.y >= f64::from(cal.height) {
                        same = false;
                        break;
                    }
                    let d = (site_from_camera.rotation * camera.unproject(&px)).normalize();
                    match self.hits(&o, &d) {
                        Some(((i, t, n), b))
                            if first.is_none_or(|f| f == i) && behind.is_none_or(|x| x == b) =>
                        {
                            first = Some(i);
                            behind = Some(b);
                            weight += t * t / n.dot(&d).abs().max(0.15);
                        }
                        _ => {
                            same = false;
                            break;
                        }
                    }
                }
                if same {
                    let b = behind.flatten().map_or(0, |b| b as u16 + 1);
                    owner[r * cols + c] = first.map(|i| (i, weight / 4.0, b));
                }
            }
        }
        // Cells at the border of an element's region count less: a pose or lens error of a
        // pixel or two shows the ground or a neighbour there, which would read as "not built".
        for (k, f) in border_factors(&owner, cols, rows).into_iter().enumerate() {
            if let Some((_, w, _)) = owner[k].as_mut() {
                *w *= f;
            }
        }
        let mut max_w = vec![0.0_f64; self.elements.len()];
        for (i, w, _) in owner.iter().flatten() {
            max_w[*i] = max_w[*i].max(*w);
        }
        let mut runs: Vec<Vec<CellRun>> = vec![Vec::new(); self.elements.len()];
        for r in 0..rows {
            let mut c = 0;
            while c < cols {
                let Some((i, w, b)) = owner[r * cols + c] else {
                    c += 1;
                    continue;
                };
                let q = |w: f64| ((w / max_w[i] * 255.0).round() as u16).clamp(1, 255) as u8;
                let weight = q(w);
                let start = c;
                c += 1;
                while c < cols {
                    match owner[r * cols + c] {
                        Some((j, w2, b2))
                            if j == i && b2 == b && q(w2).abs_diff(weight) <= weight / 12 + 1 =>
                        {
                            c += 1
                        }
                        _ => break,
                    }
                }
                runs[i].push(CellRun {
                    row: r as u16,
                    col: start as u16,
                    len: (c - start) as u16,
                    weight,
                    behind: b,
                });
            }
        }
        runs.into_iter()
            .enumerate()
            .filter(|(_, r)| !r.is_empty())
            .map(|(i, runs)| ElementRegion {
                element: i as u16,
                global_id: self.elements[i].id.clone(),
                runs,
            })
            .collect()
    }

    /// The regions to send a box that said `hello` (one message per camera with a usable
    /// model and pose), remembering what each of its views sees.
    pub fn regions_for(&self, hello: &Hello, now_us: u64) -> Vec<ElementRegions> {
        let device = hello.device;
        let mut out = Vec::new();
        for (k, (camera, announced)) in [(CameraKind::Rgb, &hello.rgb), (CameraKind::Ir, &hello.ir)]
            .into_iter()
            .enumerate()
        {
            // Evidence comes from the RGB camera; IR has no material texture to measure.
            if camera != CameraKind::Rgb {
                continue;
            }
            let mut cal = announced.clone();
            if cal.site_from_camera.is_none() {
                cal.site_from_camera = self.site_poses.get(&device).and_then(|p| p[k]);
            }
            let Some(view) = crate::engine::view_from_calibration(&cal, None) else {
                continue;
            };
            let elements = self.regions_of_view(&cal, &view.site_from_camera);
            let seen: Vec<u16> = elements.iter().map(|e| e.element).collect();
            let cell_area = u32::from(CELL_PX).pow(2);
            let pixels: BTreeMap<u16, u32> = elements
                .iter()
                .map(|e| {
                    let cells: u32 = e.runs.iter().map(|r| u32::from(r.len)).sum();
                    (e.element, cells.saturating_mul(cell_area))
                })
                .collect();
            {
                let mut inner = self.lock();
                inner.visible.insert((device, camera_byte(camera)), seen);
                inner
                    .region_pixels
                    .insert((device, camera_byte(camera)), pixels);
                let counts = visible_counts(&inner.visible, self.elements.len());
                for (i, n) in counts.into_iter().enumerate() {
                    let t = inner.tracks[i].get_or_insert_with(|| Track::new(n));
                    t.visible_in = n;
                }
            }
            out.push(ElementRegions {
                time_us: now_us,
                version: self.version,
                camera,
                cell_px: CELL_PX,
                cols: cal.width.div_ceil(u32::from(CELL_PX)) as u16,
                rows: cal.height.div_ceil(u32::from(CELL_PX)) as u16,
                elements,
            });
        }
        out
    }

    /// Takes one evidence pass of `device` received at host time `now_us`; returns the
    /// elements whose progress changed (for the ledger).
    ///
    /// A box is believed only about what it was asked: elements in the regions sent to that
    /// view (RGB only), one observation per element per pass, and no more pixels than its
    /// regions cover — a corrupt or hostile box cannot outweigh the other views or fake a
    /// removal by repeating an element.
    pub fn observe(&self, device: DeviceId, ev: &ElementEvidence, now_us: u64) -> Vec<usize> {
        if ev.version != self.version || ev.camera != CameraKind::Rgb {
            return Vec::new();
        }
        let key = (device, camera_byte(ev.camera));
        let mut inner = self.lock();
        let Some(allowed) = inner.region_pixels.get(&key).cloned() else {
            return Vec::new();
        };
        // A pass the box refused carries no confidence and no pixels for any element.
        let refused = !ev.observations.is_empty()
            && ev
                .observations
                .iter()
                .all(|o| o.confidence == 0 && o.pixels == 0);
        inner.passes.entry(key).or_default().record(refused, now_us);
        if refused {
            let log = &inner.passes[&key];
            if log.refused_in_a_row == 1 || log.refused_in_a_row.is_power_of_two() {
                tracing::warn!(
                    device,
                    refused_in_a_row = log.refused_in_a_row,
                    "evidence pass refused by the box (light or scene change): its elements are not measured"
                );
            }
        }
        let mut changed = Vec::new();
        let mut taken = std::collections::BTreeSet::new();
        for o in &ev.observations {
            let Some(&max_pixels) = allowed.get(&o.element) else {
                continue;
            };
            if !taken.insert(o.element) {
                continue;
            }
            // A pass the box refused (the light changed site-wide, or too little of its
            // reference scene was visible) comes with no confidence and no pixels: it is no
            // measurement, so it neither enters the recent passes (where it crowded out the
            // usable ones) nor keeps the view fresh (a night of refusals kept the last
            // evening's pass "fresh" for hours).
            if o.confidence == 0 && o.pixels == 0 {
                continue;
            }
            let i = usize::from(o.element);
            let Some(slot) = inner.tracks.get_mut(i) else {
                continue;
            };
            let track = slot.get_or_insert_with(|| Track::new(0));
            let view = track.views.entry(key).or_default();
            view.recent.push_back((
                f64::from(o.fraction_e4.min(10_000)) / 1e4,
                f64::from(o.confidence) / 255.0,
                o.pixels.min(max_pixels),
                now_us,
            ));
            tracing::debug!(
                device,
                element = %self.elements[i].name,
                fraction = o.fraction_e4,
                confidence = o.confidence,
                pixels = o.pixels,
                "progress evidence"
            );
            while view.recent.len() > RECENT_PASSES {
                view.recent.pop_front();
            }
            view.last_us = now_us;
            let before = (track.progress, track.state);
            track.fuse(now_us);
            if (track.progress, track.state) != before {
                changed.push(i);
            }
        }
        changed
    }

    /// Every element's progress now.
    pub fn report(&self, now_us: u64) -> ProgressReport {
        let inner = self.lock();
        let elements = self
            .elements
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let t = inner.tracks[i].clone().unwrap_or_else(|| Track::new(0));
                ElementProgress {
                    id: e.id.clone(),
                    name: e.name.clone(),
                    ifc_type: e.ifc_type.clone(),
                    state: t.state,
                    fraction: t.progress,
                    sigma: t.sigma,
                    visible_in: t.visible_in,
                    views_used: t.views_used,
                    as_of_us: t.as_of_us,
                    changes: t.changes,
                }
            })
            .collect();
        let views = inner
            .region_pixels
            .keys()
            .map(|key| {
                let log = inner.passes.get(key).cloned().unwrap_or_default();
                ViewPasses {
                    device: key.0,
                    camera: "rgb".into(),
                    state: log.state(now_us),
                    passes: log.passes,
                    refused: log.refused,
                    refused_in_a_row: log.refused_in_a_row,
                    last_pass_us: log.last_pass_us,
                    last_measured_us: log.last_measured_us,
                }
            })
            .collect();
        ProgressReport {
            time_us: now_us,
            cell_px: CELL_PX,
            elements,
            views,
        }
    }
}

/// Weight factor of every cell by its distance (in cells, 8-neighbourhood) to the border of
/// its element's region: [`BORDER_FACTORS`] for distance 1, 2, and 1 from 3 on. A region with
/// no interior (a thin column) keeps its cells' relative weights, all being scaled alike.
fn border_factors(owner: &[Option<(usize, f64, u16)>], cols: usize, rows: usize) -> Vec<f64> {
    let of = |r: i64, c: i64| -> Option<usize> {
        if r < 0 || c < 0 || r >= rows as i64 || c >= cols as i64 {
            return None;
        }
        owner[r as usize * cols + c as usize].map(|o| o.0)
    };
    let mut out = vec![1.0; cols * rows];
    for r in 0..rows as i64 {
        for c in 0..cols as i64 {
            let Some(me) = of(r, c) else { continue };
            let ring = |d: i64| {
                (-d..=d).any(|dr| {
                    (-d..=d).any(|dc| {
                        (dr.abs() == d || dc.abs() == d) && of(r + dr, c + dc) != Some(me)
                    })
                })
            };
            if ring(1) {
                out[r as usize * cols + c as usize] = BORDER_FACTORS[0];
            } else if ring(2) {
                out[r as usize * cols + c as usize] = BORDER_FACTORS[1];
            }
        }
    }
    out
}

fn visible_counts(visible: &BTreeMap<(DeviceId, u8), Vec<u16>>, n: usize) -> Vec<usize> {
    let mut counts = vec![0; n];
    for seen in visible.values() {
        for &e in seen {
            if let Some(c) = counts.get_mut(usize::from(e)) {
                *c += 1;
            }
        }
    }
    counts
}

impl Track {
    fn new(visible_in: usize) -> Track {
        Track {
            views: BTreeMap::new(),
            visible_in,
            progress: None,
            sigma: None,
            views_used: 0,
            as_of_us: None,
            below: 0,
            state: State::Unobserved,
            changes: Vec::new(),
        }
    }

    /// Fuses the fresh views into progress, σ and state (see the module docs).
    fn fuse(&mut self, now_us: u64) {
        // (value, weight, sigma, time of the pass the value is) per fresh view.
        let mut parts: Vec<(f64, f64, f64, u64)> = Vec::new();
        let mut lone_start = false;
        for v in self.views.values() {
            if now_us.saturating_sub(v.last_us) > v.stale_after_us() {
                continue;
            }
            let mut usable: Vec<&(f64, f64, u32, u64)> = v
                .recent
                .iter()
                .filter(|(_, c, p, _)| *c >= MIN_CONFIDENCE && *p >= MIN_PIXELS)
                .collect();
            let Some(&&(_, conf, pixels, _)) = usable.last() else {
                continue;
            };
            // The median pass (a noise peak in one pass does not count), timed as that pass:
            // during growth the value is what was built when that pass was received.
            usable.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.3.cmp(&b.3)));
            let &&(median, _, _, at_us) = &usable[usable.len() / 2];
            // Whether every usable pass of the view reads it started (a lone view's start).
            let all_started = usable.len() >= 3 && usable[0].0 >= STARTED;
            lone_start = lone_start || all_started;
            let cells = f64::from(pixels) / f64::from(CELL_PX).powi(2);
            let sigma = 0.03 + 0.5 / cells.max(1.0).sqrt();
            parts.push((median, conf * f64::from(pixels).sqrt(), sigma, at_us));
        }
        let total_w: f64 = parts.iter().map(|p| p.1).sum();
        if parts.is_empty() || total_w <= 0.0 {
            return;
        }
        let mean = parts.iter().map(|p| p.0 * p.1).sum::<f64>() / total_w;
        // The weighted median of the views: one view fooled (a machine the detector missed
        // passing behind a column) does not move the element; with two views, their mean.
        let mut sorted = parts.clone();
        sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
        // The time the fused value stands for: that view's pass (two views: their pass
        // times, weighted).
        let mean_at = (parts.iter().map(|p| p.3 as f64 * p.1).sum::<f64>() / total_w) as u64;
        let (median, at_us) = if sorted.len() <= 2 {
            (mean, mean_at)
        } else {
            let mut acc = 0.0;
            sorted
                .iter()
                .find(|p| {
                    acc += p.1;
                    acc >= total_w / 2.0
                })
                .map_or((mean, mean_at), |p| (p.0, p.3))
        };
        let noise = (parts.iter().map(|p| (p.1 * p.2).powi(2)).sum::<f64>()).sqrt() / total_w;
        let spread = (parts
            .iter()
            .map(|p| p.1 * (p.0 - mean).powi(2))
            .sum::<f64>()
            / total_w)
            .sqrt();
        let fused = median.clamp(0.0, 1.0);
        let highest = parts.iter().map(|p| p.0).fold(0.0_f64, f64::max);
        // A start needs support, not a noise peak: more than half the fresh views read it
        // (each view's figure already the median of its last passes), so two views of two,
        // three of four; a lone view of an element others see too only when each of at
        // least three of its passes reads it.
        let views_started = parts.iter().filter(|p| p.0 >= STARTED).count();
        let start_supported = views_started * 2 > parts.len()
            && (views_started >= 2 || self.visible_in <= 1 || lone_start);
        let was_started = self.progress.is_some_and(|p| p >= STARTED);
        let held = fused >= STARTED && !was_started && !start_supported;
        let fused = if held {
            self.progress.unwrap_or(0.0).min(fused)
        } else {
            fused
        };
        // A start held back stands for the views that deny it: "not started" is as of their
        // passes, not of the view that reads it started (which claimed "not started" as of a
        // pass that had seen the element set in place).
        let at_us = if held {
            parts
                .iter()
                .filter(|p| p.0 < STARTED)
                .map(|p| p.3)
                .max()
                .unwrap_or_else(|| self.as_of_us.unwrap_or(at_us))
        } else {
            at_us
        };
        let next = match self.progress {
            None => fused,
            Some(p) if highest < p - REMOVAL_DROP || (p >= STARTED && highest < STARTED) => {
                // A removal (or a start that every view now denies) needs every view to
                // agree, persistently: REMOVAL_PASSES fusions for each view that sees it
                // (each view's value already the median of its last passes).
                self.below += 1;
                if self.below >= REMOVAL_PASSES * parts.len() as u32 {
                    self.below = 0;
                    fused
                } else {
                    p
                }
            }
            Some(p) => {
                self.below = 0;
                fused.max(p)
            }
        };
        self.progress = Some(next);
        self.sigma = Some((noise * noise + spread * spread).sqrt());
        self.views_used = parts.len();
        // A start is as of the latest pass that reads it started: the weighted time of two
        // views (or the median view's pass) can precede the pass that saw the element set
        // in place, which then claimed it started before it had.
        let at_us = if next >= STARTED && !was_started {
            parts
                .iter()
                .filter(|p| p.0 >= STARTED)
                .map(|p| p.3)
                .max()
                .map_or(at_us, |t| t.max(at_us))
        } else {
            at_us
        };
        self.as_of_us = Some(self.as_of_us.map_or(at_us, |a| a.max(at_us)));
        let state = if next >= COMPLETE {
            State::Complete
        } else if next >= STARTED {
            State::InProgress
        } else {
            State::NotStarted
        };
        if state != self.state {
            self.state = state;
            self.changes.push((state, now_us));
        }
    }
}

/// Whether the ray `o + t d` (t > 0) meets the box `[lo, hi]` (slab test).
fn ray_meets_box(o: &Vector3<f64>, d: &Vector3<f64>, lo: &Vector3<f64>, hi: &Vector3<f64>) -> bool {
    let (mut t0, mut t1) = (0.0_f64, f64::INFINITY);
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            if o[k] < lo[k] - 1e-9 || o[k] > hi[k] + 1e-9 {
                return false;
            }
            continue;
        }
        let (a, b) = ((lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]);
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
        if t0 > t1 + 1e-9 {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{ElementObservation, Pose};
    use std::path::Path;

    /// A slab on the ground and, 10 m north of it, a wall.
    fn progress() -> Progress {
        let cfg: design::DesignConfig = toml::from_str(
            r#"
[[elements]]
id = "slab"
type = "IfcSlab"
item = "Concrete C30"
quantity = 12.0
unit = "m3"
min_in_site_m = [-5.0, -3.0, 0.0]
max_in_site_m = [5.0, 3.0, 0.3]

[[elements]]
id = "wall"
type = "IfcWall"
item = "Concrete C30"
quantity = 3.0
unit = "m3"
min_in_site_m = [-5.0, 10.0, 0.0]
max_in_site_m = [5.0, 10.3, 3.0]
"#,
        )
        .unwrap();
        let model = design::Model::load(Path::new("t.toml"), &cfg, Path::new(".")).unwrap();
        Progress::new(
            &model,
            geometry::terrain::Terrain::default(),
            BTreeMap::new(),
        )
    }

    fn calibration(pose: Option<Pose>) -> CameraCalibration {
        CameraCalibration {
            width: 320,
            height: 240,
            fx: 250.0,
            fy: 250.0,
            cx: 160.0,
            cy: 120.0,
            distortion: [0.0; 5],
            site_from_camera: pose,
        }
    }

    /// A camera 20 m up above the slab, looking straight down (camera z = site −z).
    fn looking_down() -> Pose {
        Pose {
            translation_m: [0.0, 0.0, 20.0],
            rotation_wxyz: [0.0, 1.0, 0.0, 0.0],
        }
    }

    fn hello(pose: Option<Pose>) -> Hello {
        Hello {
            device: 3,
            protocol_version: protocol::PROTOCOL_VERSION,
            software_version: "t".into(),
            rgb: calibration(pose),
            ir: calibration(pose),
            classes: vec![],
            time_us: 0,
        }
    }

    fn evidence(element: u16, fraction: f64) -> ElementEvidence {
        ElementEvidence {
            time_us: 0,
            version: 1,
            camera: CameraKind::Rgb,
            observations: vec![ElementObservation {
                element,
                fraction_e4: (fraction * 1e4) as u16,
                confidence: 255,
                pixels: 4000,
            }],
        }
    }

    #[test]
    fn a_view_counts_for_its_own_pass_interval() {
        let mut v = ViewTrack::default();
        let pass = |v: &mut ViewTrack, t: u64| {
            v.recent.push_back((0.5, 1.0, 4000, t));
            v.last_us = t;
        };
        pass(&mut v, 0);
        assert_eq!(v.stale_after_us(), VIEW_STALE_US, "one pass: the floor");
        // CI's 1.5 s passes: the 60 s floor.
        pass(&mut v, 1_500_000);
        assert_eq!(v.stale_after_us(), VIEW_STALE_US);
        // A site's 2 min passes: still counted when the other cameras pass in between.
        pass(&mut v, 121_500_000);
        assert_eq!(v.stale_after_us(), 300_000_000);
        // Two more, then a night of refused passes (not stored): the first pass of the
        // morning counts for 2.5 of the site's intervals, not of the night's gap.
        pass(&mut v, 241_500_000);
        pass(&mut v, 361_500_000);
        pass(&mut v, 36_361_500_000);
        assert_eq!(v.stale_after_us(), 300_000_000);
    }

    #[test]
    fn a_camera_above_sees_the_slab_where_it_projects_and_not_the_wall_beyond_its_view() {
        let p = progress();
        let regions = p.regions_for(&hello(Some(looking_down())), 7);
        assert_eq!(regions.len(), 1, "one message, the RGB camera");
        let r = &regions[0];
        assert_eq!((r.cols, r.rows, r.cell_px, r.version), (40, 30, CELL_PX, 1));
        let slab = r.elements.iter().find(|e| e.global_id == "slab").unwrap();
        // 10 × 6 m at 19.7 m with f = 250 px: 127 × 76 px, i.e. ~15 × 9 whole cells.
        let cells: u32 = slab.runs.iter().map(|r| u32::from(r.len)).sum();
        assert!((110..=160).contains(&cells), "{cells} cells");
        assert!(slab.runs.iter().all(|r| r.behind == 0 && r.weight >= 1));
        // The wall (y 10 m) projects 127 px off the centre: outside the 240 px image.
        assert!(r.elements.iter().all(|e| e.global_id != "wall"));
        let rep = p.report(8);
        assert_eq!(rep.elements[0].visible_in, 1);
        assert_eq!(rep.elements[1].visible_in, 0);
        assert_eq!(rep.elements[1].state, State::Unobserved);
    }

    #[test]
    fn an_element_in_front_names_the_one_behind_it() {
        use geometry::nalgebra::{UnitQuaternion, Vector3 as V};
        let p = progress();
        // From the north, 4 m up, looking south and down: the 3 m wall is in front of the slab
        // and hides all of it.
        let q = UnitQuaternion::from_axis_angle(&V::z_axis(), std::f64::consts::PI)
            * UnitQuaternion::from_axis_angle(&V::x_axis(), -std::f64::consts::FRAC_PI_2 - 0.2);
        let q = q.quaternion();
        let pose = Pose {
            translation_m: [0.0, 22.0, 4.0],
            rotation_wxyz: [q.w, q.i, q.j, q.k],
        };
        let regions = p.regions_for(&hello(Some(pose)), 0);
        let r = &regions[0];
        let id = |name: &str| r.elements.iter().find(|e| e.global_id == name);
        let wall = id("wall").expect("wall in view");
        assert!(
            id("slab").is_none(),
            "the slab is hidden: this camera does not see it"
        );
        assert!(
            wall.runs.iter().any(|run| run.behind == 1),
            "some wall cells have the slab (element 0) behind them"
        );
        assert!(
            wall.runs.iter().any(|run| run.behind == 0),
            "others the ground"
        );
        let rep = p.report(0);
        assert_eq!(
            (rep.elements[0].visible_in, rep.elements[1].visible_in),
            (0, 1)
        );
    }

    #[test]
    fn progress_is_monotone_unless_a_drop_persists_and_states_keep_their_times() {
        let p = progress();
        let _ = p.regions_for(&hello(Some(looking_down())), 0);
        assert_eq!(
            p.report(0).elements[0].fraction,
            None,
            "unobserved, not 0 %"
        );
        let steps = [
            (0.0, 1),
            (0.3, 2),
            (0.5, 3),
            (0.45, 4),
            (0.5, 5),
            (1.0, 6),
            (1.0, 7),
            (1.0, 8),
        ];
        for (f, t) in steps {
            p.observe(3, &evidence(0, f), t);
        }
        let e = &p.report(9).elements[0];
        assert_eq!(e.state, State::Complete);
        assert_eq!(e.fraction, Some(1.0));
        let states: Vec<State> = e.changes.iter().map(|c| c.0).collect();
        assert_eq!(
            states,
            [State::NotStarted, State::InProgress, State::Complete]
        );
        // The median of the view's last passes: (0.0, 0.3) → 0.3, in progress from t = 2;
        // complete once three of its last five passes say so.
        assert_eq!(e.changes[1].1, 2);
        assert_eq!(e.changes[2].1, 8);
        // As of the median pass: the first of the three complete ones.
        assert_eq!(e.as_of_us, Some(6));
        // Two low passes are noise (the median of five does not move); a drop that persists
        // in the view's median for REMOVAL_PASSES fusions is a removal.
        for t in 10..12 {
            p.observe(3, &evidence(0, 0.0), t);
        }
        assert_eq!(p.report(20).elements[0].fraction, Some(1.0));
        for t in 12..15 {
            p.observe(3, &evidence(0, 0.0), t);
        }
        let e = &p.report(20).elements[0];
        assert_eq!(e.fraction, Some(0.0));
        assert_eq!(e.state, State::NotStarted);
        // Evidence against other regions (another version) is ignored.
        let mut old = evidence(0, 1.0);
        old.version = 9;
        assert!(p.observe(3, &old, 30).is_empty());
    }

    #[test]
    fn views_are_fused_by_confidence_and_pixels_with_their_spread_in_sigma() {
        let p = progress();
        for device in [1, 2] {
            let mut h = hello(Some(looking_down()));
            h.device = device;
            let _ = p.regions_for(&h, 0);
        }
        let mut a = evidence(0, 0.4);
        let mut b = evidence(0, 0.6);
        b.camera = CameraKind::Rgb;
        a.observations[0].pixels = 6400;
        b.observations[0].pixels = 6400;
        p.observe(1, &a, 1);
        p.observe(2, &b, 1);
        let e = &p.report(2).elements[0];
        assert!((e.fraction.unwrap() - 0.5).abs() < 1e-9);
        assert_eq!(e.views_used, 2);
        assert!(
            e.sigma.unwrap() >= 0.1,
            "spread of the views in σ: {:?}",
            e.sigma
        );
        // A pass with too little confidence does not count.
        let mut weak = evidence(0, 1.0);
        weak.observations[0].confidence = 10;
        p.observe(1, &weak, 3);
        assert!((p.report(4).elements[0].fraction.unwrap() - 0.5).abs() < 1e-9);
    }

    #[test]
    fn a_box_is_believed_only_about_what_it_was_asked() {
        let p = progress();
        // Nothing sent to device 3 yet: its evidence is ignored.
        assert!(p.observe(3, &evidence(0, 1.0), 1).is_empty());
        let _ = p.regions_for(&hello(Some(looking_down())), 0);
        let sent = p.lock().region_pixels[&(3, camera_byte(CameraKind::Rgb))].clone();
        // An element not in its regions, an IR "view", a repeated element: all ignored.
        let unsent = (0..p.elements.len() as u16).find(|e| !sent.contains_key(e));
        if let Some(e) = unsent {
            assert!(p.observe(3, &evidence(e, 1.0), 2).is_empty());
        }
        let mut ir = evidence(0, 1.0);
        ir.camera = CameraKind::Ir;
        assert!(p.observe(3, &ir, 2).is_empty());
        let mut repeated = evidence(0, 0.0);
        repeated.observations = vec![repeated.observations[0]; 5];
        p.observe(3, &repeated, 3);
        let track = p.lock().tracks[0].clone().expect("a track");
        let view = &track.views[&(3, camera_byte(CameraKind::Rgb))];
        assert_eq!(view.recent.len(), 1, "one observation per element per pass");
        // Pixels beyond what its regions cover are capped.
        let mut huge = evidence(0, 1.0);
        huge.observations[0].pixels = u32::MAX;
        p.observe(3, &huge, 4);
        let track = p.lock().tracks[0].clone().expect("a track");
        let view = &track.views[&(3, camera_byte(CameraKind::Rgb))];
        assert_eq!(view.recent.back().map(|r| r.2), Some(sent[&0]));
    }

    #[test]
    fn a_view_whose_passes_are_refused_shows_so_in_the_report() {
        let p = progress();
        let _ = p.regions_for(&hello(Some(looking_down())), 0);
        let view = |t: u64| p.report(t).views[0].clone();
        assert_eq!((view(0).device, view(0).state), (3, PassState::Waiting));
        p.observe(3, &evidence(0, 0.5), 1_000_000);
        assert_eq!(view(1_000_000).state, PassState::Measuring);
        let mut refused = evidence(0, 0.0);
        refused.observations[0].confidence = 0;
        refused.observations[0].pixels = 0;
        for k in 2..6 {
            p.observe(3, &refused, k * 1_000_000);
        }
        let v = view(6_000_000);
        assert_eq!(v.state, PassState::Refusing);
        assert_eq!((v.passes, v.refused, v.refused_in_a_row), (5, 4, 4));
        assert_eq!(
            (v.last_pass_us, v.last_measured_us),
            (Some(5_000_000), Some(1_000_000))
        );
        // The element keeps its last measured figure and goes stale, the view says why.
        assert_eq!(p.report(6_000_000).elements[0].fraction, Some(0.5));
        // Long after its last pass the view is silent, whatever its last pass said.
        assert_eq!(view(5_000_000 + VIEW_STALE_US + 1).state, PassState::Silent);
        p.observe(3, &evidence(0, 0.5), 7_000_000);
        let v = view(7_000_000);
        assert_eq!((v.state, v.refused_in_a_row), (PassState::Measuring, 0));
    }

    #[test]
    fn a_start_held_back_is_as_of_the_views_that_deny_it() {
        let p = progress();
        for device in [1, 2] {
            let mut h = hello(Some(looking_down()));
            h.device = device;
            let _ = p.regions_for(&h, 0);
        }
        for t in 1..=5 {
            p.observe(1, &evidence(0, 0.0), t * 10);
            p.observe(2, &evidence(0, 0.0), t * 10 + 2);
        }
        for t in 6..=8 {
            p.observe(2, &evidence(0, 0.0), t * 10 + 2);
        }
        // View 1 sees it set in place (its median reads 1 from its pass at 200); view 2 did
        // not by its last pass, at 82: the start waits for view 2, and "not started" is as
        // of view 2's passes, not of view 1's (nor of a mean of the two).
        for t in [200, 210, 220] {
            p.observe(1, &evidence(0, 1.0), t);
        }
        let e = &p.report(230).elements[0];
        assert_eq!(e.fraction, Some(0.0));
        assert_eq!(e.state, State::NotStarted);
        assert!(e.as_of_us.is_some_and(|t| t <= 82), "{:?}", e.as_of_us);
        // Once view 2 reads it too, the start is as of the passes that saw it.
        for t in [240, 250, 260] {
            p.observe(2, &evidence(0, 1.0), t);
        }
        let e = &p.report(270).elements[0];
        assert_eq!(e.state, State::Complete);
        assert!(e.as_of_us.is_some_and(|t| t >= 200), "{:?}", e.as_of_us);
    }
}
