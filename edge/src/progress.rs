//! The evidence pass (issue 14): how much of each design element the host said this camera
//! sees ([`protocol::ElementRegions`]) shows built material, on a slow cadence.
//!
//! The regions are cells of the announced (undistorted) image. Each region cell is sampled
//! straight from the raw frame at 4×4 points mapped through the lens (announced pinhole →
//! ray → raw camera with distortion), so no full undistortion is needed. The first
//! [`EvidenceConfig::commissioning_passes`] passes learn the background: per cell, the
//! temporal median of its colour over the passes where no detected worker or machine covers
//! it. After that, a cell counts as built when its colour differs from the background by more
//! than [`EvidenceConfig::change_threshold`] (change cue) and lies within
//! [`EvidenceConfig::material_tolerance`] of the median colour of the element's changed cells
//! (appearance cue: one material per element; a passer-by the detector missed is a different
//! colour). Cells under a detection (grown by one cell) are not measured. The observed
//! fraction is the weight of built cells over the weight of measured cells (weights from the
//! host: surface area per cell), the confidence the measured share of the region's weight.

use geometry::nalgebra::Point2;
use geometry::{Camera, Distortion, Intrinsics};
use protocol::{CameraCalibration, Detection, ElementEvidence, ElementObservation, ElementRegions};

/// Settings of the evidence pass.
#[derive(Debug, Clone, PartialEq)]
pub struct EvidenceConfig {
    /// Time between passes of one camera, µs of capture time (minutes on a site; seconds in
    /// the simulator's compressed schedules).
    pub period_us: u64,
    /// Passes that learn the background before any evidence is sent.
    pub commissioning_passes: usize,
    /// Colour distance (RGB, grey levels) from the background that counts as a change.
    pub change_threshold: f32,
    /// Colour distance from the element's material colour that still counts as material.
    pub material_tolerance: f32,
    /// Passes after commissioning in which a cell that was under a detection in every
    /// commissioning pass (a machine parked near the camera) still learns its background
    /// from the passes where it is clear, so it is not left unmeasured for good.
    pub late_learning_passes: usize,
    /// Most reference cells (grid cells outside every element's region, with a cell of
    /// margin: the static scene) whose change measures the global photometric change.
    pub reference_cells: usize,
    /// Low-light / exposure gate: a pass whose reference cells' median level (mean of the
    /// three channels, grey levels) is below this is not measurable (night, a black frame).
    pub min_level: f32,
    /// A per-channel gain of the reference cells outside `[1/max_gain, max_gain]` is not
    /// normalised but refused (a change that large is not a lighting change to undo).
    pub max_gain: f32,
    /// A pass whose reference cells, once the gain is divided out, still changed in more
    /// than this share is refused: the change is not global (a long shadow, part of the
    /// site under a cloud), so it cannot be undone and would read as built.
    pub max_reference_changed: f32,
    /// Passes in a row refused for a gain beyond [`EvidenceConfig::max_gain`] (not for low
    /// light, covered references or a change that is not global) after which, if the
    /// reference cells have settled on a new steady scene, the camera re-references: a
    /// lasting change of light is measured again instead of refused for good. A change the
    /// gain does not explain (a knocked camera, snow) never re-references (review of
    /// prog31: the regions would no longer fit and progress could be erased or faked).
    pub rereference_passes: usize,
}

impl Default for EvidenceConfig {
    fn default() -> Self {
        Self {
            period_us: 120_000_000,
            commissioning_passes: 5,
            change_threshold: 24.0,
            material_tolerance: 32.0,
            late_learning_passes: 3,
            reference_cells: 400,
            min_level: 24.0,
            max_gain: 2.5,
            max_reference_changed: 0.3,
            rereference_passes: 10,
        }
    }
}

/// Samples per cell side (4 × 4 points per cell).
const SUB: usize = 4;

/// Least share of an element's region weight with nothing behind for the changed colour
/// there to be taken as its material even when an element behind it is of that colour.
const FREE_SHARE: f32 = 0.25;

/// Fewest reference cells with a background for the photometric normalisation; a camera with
/// fewer (an image full of elements) is measured without it.
const MIN_REFERENCE: usize = 8;

/// Share of an element's material cells this pass that must show that colour in the same
/// cell in the pass before for the material to be taken: a built part stays where it is, a
/// passer-by the detector missed has moved on (its colour may match a colour seen elsewhere
/// in the element the pass before, but not in the same cells).
const CONFIRM_SHARE: f32 = 0.25;

/// Fewest such cells (a few cells of a missed worker standing still are not a start).
const CONFIRM_CELLS: u32 = 2;

/// One reference cell (the static scene outside every element): its samples and background.
#[derive(Debug, Clone)]
struct Reference {
    row: u16,
    col: u16,
    samples: Vec<u32>,
    background: Option<[f32; 3]>,
    learning: Vec<[f32; 3]>,
}

/// The global photometric change of a pass, measured on the reference cells.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Photometry {
    /// Commissioning, or too few reference cells: colours used as they are.
    Unreferenced,
    /// The per-channel gain of the scene against its background (divided out of every
    /// colour before the change and material cues), and the share of reference cells still
    /// changed after that.
    Normalised { gain: [f32; 3], changed: f32 },
    /// Not measurable: the pass is sent with confidence 0 and no pixels for every element
    /// (the host does not count it), never as a 0 or a 1.
    Refused(Refusal),
}

/// Why a pass was not measurable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// Reference cells below [`EvidenceConfig::min_level`] (night, low light, black frame).
    LowLight { level: f32 },
    /// A gain beyond [`EvidenceConfig::max_gain`] (exposure jump).
    Gain { gain: [f32; 3] },
    /// The change is not global: still changed after normalising in this share of the
    /// reference cells (long shadows, a partial cloud).
    NotGlobal { changed: f32 },
    /// Most reference cells under detections: nothing to measure the light on.
    Covered,
}

/// One region cell: its element, weight and raw-frame sample offsets.
#[derive(Debug, Clone)]
struct Cell {
    element: usize,
    row: u16,
    col: u16,
    weight: f32,
    /// Index (into the regions' elements) of the element seen here while this one is not
    /// built.
    behind: Option<usize>,
    samples: Vec<u32>,
    /// The lowest row of this element's region in this cell's column (its base there).
    base_row: u16,
    background: Option<[f32; 3]>,
    learning: Vec<[f32; 3]>,
    /// Whether the last pass that measured it read it built (kept through a re-reference).
    last_built: bool,
    /// Its colour in the last pass that measured it changed (`None`: unchanged there; kept
    /// through passes in which it is masked).
    last_changed: Option<[f32; 3]>,
}

/// Evidence state of one camera.
#[derive(Debug, Clone)]
pub struct CameraEvidence {
    config: EvidenceConfig,
    regions: ElementRegions,
    cells: Vec<Cell>,
    raw_width: u32,
    raw_height: u32,
    passes: usize,
    next_pass_us: u64,
    references: Vec<Reference>,
    photometry: Photometry,
    /// Passes refused in a row for a gain or a non-global change (see
    /// [`EvidenceConfig::rereference_passes`]).
    refused_in_a_row: usize,
    /// Cells without a background learn one from clear passes up to this pass (the late
    /// passes after commissioning, and again after a re-reference).
    learn_until: usize,
    /// Re-references so far.
    rereferences: u32,
}

/// Why regions cannot be measured on this camera.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvidenceError {
    /// The host's grid does not fit the announced image.
    #[error("regions grid {cols}×{rows} of {cell_px} px does not fit the {width}×{height} image")]
    Grid {
        cols: u16,
        rows: u16,
        cell_px: u16,
        width: u32,
        height: u32,
    },
}

fn camera_of(c: &CameraCalibration) -> Camera {
    Camera::new(
        c.width,
        c.height,
        Intrinsics {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
        },
        Distortion::from_array(c.distortion),
    )
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn median3(values: &mut [[f32; 3]]) -> Option<[f32; 3]> {
    if values.is_empty() {
        return None;
    }
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mut ch: Vec<f32> = values.iter().map(|v| v[k]).collect();
        ch.sort_by(f32::total_cmp);
        *o = ch[ch.len() / 2];
    }
    Some(out)
}

/// The background of a cell from its clear passes (oldest first): the median of the latest
/// `need` when they agree (each within `threshold` of it), else `None` (still learning).
fn settled(samples: &[[f32; 3]], need: usize, threshold: f32) -> Option<[f32; 3]> {
    let tail = samples.get(samples.len().checked_sub(need.max(1))?..)?;
    let median = median3(&mut tail.to_vec())?;
    tail.iter()
        .all(|c| distance(*c, median) <= threshold)
        .then_some(median)
}

/// The photometric change of a pass from its usable reference cells ((background, colour)
/// of each; `learnt`: reference cells with a background at all).
fn photometry(
    references: &[([f32; 3], [f32; 3])],
    learnt: usize,
    config: &EvidenceConfig,
) -> Photometry {
    if learnt < MIN_REFERENCE {
        return Photometry::Unreferenced;
    }
    if references.len() < MIN_REFERENCE.max(learnt / 4) {
        return Photometry::Refused(Refusal::Covered);
    }
    let mut levels: Vec<f32> = references
        .iter()
        .map(|(_, c)| (c[0] + c[1] + c[2]) / 3.0)
        .collect();
    levels.sort_by(f32::total_cmp);
    let level = levels[levels.len() / 2];
    if level < config.min_level {
        return Photometry::Refused(Refusal::LowLight { level });
    }
    // Per channel, the median ratio of colour to background (a gain: illumination scales
    // what the surfaces reflect), over cells whose background is not near black.
    let mut gain = [1.0f32; 3];
    for (k, g) in gain.iter_mut().enumerate() {
        let mut ratios: Vec<f32> = references
            .iter()
            .filter(|(bg, _)| bg[k] >= 8.0)
            .map(|(bg, c)| c[k] / bg[k])
            .collect();
        if ratios.len() < MIN_REFERENCE {
            return Photometry::Refused(Refusal::Covered);
        }
        ratios.sort_by(f32::total_cmp);
        *g = ratios[ratios.len() / 2];
    }
    let max = config.max_gain.max(1.0);
    if gain.iter().any(|g| *g > max || *g < 1.0 / max) {
        return Photometry::Refused(Refusal::Gain { gain });
    }
    let changed = references
        .iter()
        .filter(|(bg, c)| {
            let n = [c[0] / gain[0], c[1] / gain[1], c[2] / gain[2]];
            distance(n, *bg) > config.change_threshold
        })
        .count() as f32
        / references.len() as f32;
    if changed > config.max_reference_changed {
        return Photometry::Refused(Refusal::NotGlobal { changed });
    }
    Photometry::Normalised { gain, changed }
}

impl CameraEvidence {
    /// Evidence state for `regions` on a camera whose reports are in the `announced` image
    /// and whose frames come through the `raw` lens.
    pub fn new(
        regions: ElementRegions,
        announced: &CameraCalibration,
        raw: &CameraCalibration,
        config: EvidenceConfig,
    ) -> Result<Self, EvidenceError> {
        let cell = f64::from(regions.cell_px.max(1));
        if f64::from(regions.cols) * cell < f64::from(announced.width) - cell
            || f64::from(regions.rows) * cell < f64::from(announced.height) - cell
            || regions.cell_px == 0
        {
            return Err(EvidenceError::Grid {
                cols: regions.cols,
                rows: regions.rows,
                cell_px: regions.cell_px,
                width: announced.width,
                height: announced.height,
            });
        }
        let (a, r) = (camera_of(announced), camera_of(raw));
        let index: std::collections::HashMap<u16, usize> = regions
            .elements
            .iter()
            .enumerate()
            .map(|(i, e)| (e.element, i))
            .collect();
        // Raw-frame offsets of a cell's 4 × 4 sample points (through the lens).
        let sample_cell = |row: u16, col: u16| {
            let mut samples = Vec::with_capacity(SUB * SUB);
            for sy in 0..SUB {
                for sx in 0..SUB {
                    let px = Point2::new(
                        (f64::from(col) + (sx as f64 + 0.5) / SUB as f64) * cell,
                        (f64::from(row) + (sy as f64 + 0.5) / SUB as f64) * cell,
                    );
                    let ray = a.unproject(&px);
                    let Some(q) = r.project(&ray) else { continue };
                    let (x, y) = (q.x.round(), q.y.round());
                    if x >= 0.0 && y >= 0.0 && x < f64::from(raw.width) && y < f64::from(raw.height)
                    {
                        samples.push(y as u32 * raw.width + x as u32);
                    }
                }
            }
            samples
        };
        let mut cells = Vec::new();
        for (element, region) in regions.elements.iter().enumerate() {
            for run in &region.runs {
                for c in run.col..run.col.saturating_add(run.len) {
                    let samples = sample_cell(run.row, c);
                    if samples.len() >= SUB * SUB / 2 {
                        cells.push(Cell {
                            element,
                            row: run.row,
                            col: c,
                            weight: f32::from(run.weight.max(1)),
                            behind: run
                                .behind
                                .checked_sub(1)
                                .and_then(|b| index.get(&b).copied()),
                            samples,
                            base_row: run.row,
                            background: None,
                            learning: Vec::new(),
                            last_built: false,
                            last_changed: None,
                        });
                    }
                }
            }
        }
        let mut base: std::collections::HashMap<(usize, u16), u16> =
            std::collections::HashMap::new();
        for cell in &cells {
            let b = base.entry((cell.element, cell.col)).or_insert(cell.row);
            *b = (*b).max(cell.row);
        }
        for cell in &mut cells {
            cell.base_row = base
                .get(&(cell.element, cell.col))
                .copied()
                .unwrap_or(cell.row);
        }
        // Reference cells: the grid cells inside the announced image with no element's region
        // in their 3 × 3 neighbourhood (a pose error of a pixel or two does not put an element
        // in them), spread evenly over the image, at most `reference_cells`.
        let (cols, rows) = (usize::from(regions.cols), usize::from(regions.rows));
        let mut occupied = vec![false; cols * rows];
        for region in &regions.elements {
            for run in &region.runs {
                for c in run.col..run.col.saturating_add(run.len) {
                    if usize::from(run.row) < rows && usize::from(c) < cols {
                        occupied[usize::from(run.row) * cols + usize::from(c)] = true;
                    }
                }
            }
        }
        let (max_c, max_r) = (
            (f64::from(announced.width) / cell).floor() as usize,
            (f64::from(announced.height) / cell).floor() as usize,
        );
        let free: Vec<(u16, u16)> = (0..rows.min(max_r))
            .flat_map(|r| (0..cols.min(max_c)).map(move |c| (r, c)))
            .filter(|&(r, c)| {
                (r.saturating_sub(1)..=(r + 1).min(rows - 1)).all(|rr| {
                    (c.saturating_sub(1)..=(c + 1).min(cols - 1))
                        .all(|cc| !occupied[rr * cols + cc])
                })
            })
            .map(|(r, c)| (r as u16, c as u16))
            .collect();
        let step = free.len().div_ceil(config.reference_cells.max(1)).max(1);
        let references = free
            .into_iter()
            .step_by(step)
            .filter_map(|(row, col)| {
                let samples = sample_cell(row, col);
                (samples.len() >= SUB * SUB / 2).then_some(Reference {
                    row,
                    col,
                    samples,
                    background: None,
                    learning: Vec::new(),
                })
            })
            .collect();
        Ok(Self {
            regions,
            cells,
            raw_width: raw.width,
            raw_height: raw.height,
            passes: 0,
            next_pass_us: 0,
            references,
            photometry: Photometry::Unreferenced,
            refused_in_a_row: 0,
            learn_until: config.commissioning_passes + config.late_learning_passes,
            rereferences: 0,
            config,
        })
    }

    /// The regions this state measures.
    pub fn regions(&self) -> &ElementRegions {
        &self.regions
    }

    /// Whether a pass is due for a frame captured at `time_us`.
    pub fn due(&self, time_us: u64) -> bool {
        time_us >= self.next_pass_us
    }

    /// Region cells (all elements).
    pub fn cell_count(&self) -> usize {
        self.cells.len()
    }

    /// Reference cells (the static scene the global photometric change is measured on).
    pub fn reference_count(&self) -> usize {
        self.references.len()
    }

    /// The photometric change measured in the last pass (and whether it was refused).
    pub fn photometry(&self) -> Photometry {
        self.photometry
    }

    /// How often the camera re-referenced (see [`EvidenceConfig::rereference_passes`]).
    pub fn rereferences(&self) -> u32 {
        self.rereferences
    }

    /// Reference cells with a learnt background.
    fn learnt_references(&self) -> usize {
        self.references
            .iter()
            .filter(|rf| rf.background.is_some())
            .count()
    }

    /// Re-references after a run of refused passes if the reference cells settled on a new
    /// steady scene (most of them agree over their last passes): they take it as their
    /// background; element cells last read built keep theirs, scaled by the references'
    /// change of level (their change cue survives a change of light), the others learn the
    /// new scene again in the next clear passes. Returns whether it did.
    fn rereference(&mut self) -> bool {
        let need = self.config.commissioning_passes.clamp(1, 3);
        // Steady over the whole run of refusals, not a few passes of it.
        let steady = self.config.rereference_passes.max(3);
        let thr = self.config.change_threshold;
        let settled_refs: Vec<(usize, [f32; 3])> = self
            .references
            .iter()
            .enumerate()
            .filter_map(|(k, rf)| Some((k, settled(&rf.learning, steady, thr)?)))
            .collect();
        if settled_refs.len() < MIN_REFERENCE.max(self.learnt_references() / 2) {
            return false;
        }
        let mut gain = [1.0f32; 3];
        for (ch, g) in gain.iter_mut().enumerate() {
            let mut ratios: Vec<f32> = settled_refs
                .iter()
                .filter_map(|(k, new)| {
                    let old = self.references[*k].background?;
                    (old[ch] >= 8.0).then(|| new[ch] / old[ch])
                })
                .collect();
            ratios.sort_by(f32::total_cmp);
            *g = ratios.get(ratios.len() / 2).copied().unwrap_or(1.0);
        }
        for rf in &mut self.references {
            rf.background = settled(&rf.learning, steady, thr);
            rf.learning = Vec::new();
        }
        for cell in &mut self.cells {
            cell.learning = Vec::new();
            cell.last_changed = None;
            if cell.last_built {
                cell.background = cell
                    .background
                    .map(|b| [b[0] * gain[0], b[1] * gain[1], b[2] * gain[2]]);
            } else {
                cell.background = None;
            }
        }
        self.learn_until = self.passes + self.config.late_learning_passes.max(need);
        self.refused_in_a_row = 0;
        self.rereferences += 1;
        true
    }

    /// One pass over a raw RGB frame with that frame's detections (announced-image
    /// coordinates). `None` while commissioning (or when the frame has the wrong size).
    pub fn pass(
        &mut self,
        frame: &image::RgbImage,
        detections: &[Detection],
        time_us: u64,
    ) -> Option<ElementEvidence> {
        if frame.width() != self.raw_width || frame.height() != self.raw_height {
            return None;
        }
        self.next_pass_us = time_us.saturating_add(self.config.period_us);
        let (cols, rows) = (self.regions.cols, self.regions.rows);
        // Cells under a detection, grown by one cell, with the lowest image row of the
        // nearest detection there (its foot on the ground: lower in the image is nearer).
        let mut masked: Vec<Option<i64>> = vec![None; usize::from(cols) * usize::from(rows)];
        for d in detections {
            let to = |v: u16, n: u16| (f64::from(v) / 65535.0 * f64::from(n)) as i64;
            let foot = to(d.bbox.0[3], rows);
            let (c0, r0) = (to(d.bbox.0[0], cols) - 1, to(d.bbox.0[1], rows) - 1);
            let (c1, r1) = (to(d.bbox.0[2], cols) + 1, foot + 1);
            for r in r0.max(0)..=r1.min(i64::from(rows) - 1) {
                for c in c0.max(0)..=c1.min(i64::from(cols) - 1) {
                    let m = &mut masked[r as usize * usize::from(cols) + c as usize];
                    *m = Some(m.map_or(foot, |f| f.max(foot)));
                }
            }
        }
        let raw = frame.as_raw();
        let mean_of = |samples: &[u32]| {
            let mut sum = [0.0f32; 3];
            for &s in samples {
                let i = s as usize * 3;
                for k in 0..3 {
                    sum[k] += f32::from(raw[i + k]);
                }
            }
            sum.map(|v| v / samples.len().max(1) as f32)
        };
        let grid_at =
            |row: u16, col: u16| masked[usize::from(row) * usize::from(cols) + usize::from(col)];
        // A detection whose foot is above the element's lowest cell in that column stands
        // farther away than the element's base: it is behind the element and hides nothing
        // of it (a machine passing behind a wall).
        let foot_at = |cell: &Cell| grid_at(cell.row, cell.col);
        let is_masked =
            |cell: &Cell| foot_at(cell).is_some_and(|foot| foot + 1 >= i64::from(cell.base_row));
        // Under a detection at all: while the element is not built there, the one behind
        // shows through, so such cells never learn the background nor give the material.
        let under_detection = |cell: &Cell| foot_at(cell).is_some();
        self.passes += 1;
        if self.passes <= self.config.commissioning_passes {
            for i in 0..self.cells.len() {
                if !under_detection(&self.cells[i]) {
                    let c = mean_of(&self.cells[i].samples);
                    self.cells[i].learning.push(c);
                }
            }
            for rf in &mut self.references {
                if grid_at(rf.row, rf.col).is_none() {
                    rf.learning.push(mean_of(&rf.samples));
                }
            }
            if self.passes == self.config.commissioning_passes {
                // A cell whose clear passes disagree had something pass through it that the
                // detector missed (a truck half outside its box): its median may be that
                // passer-by, so it goes on learning until its latest passes agree.
                let need = self.config.commissioning_passes.clamp(1, 3);
                let thr = self.config.change_threshold;
                for cell in &mut self.cells {
                    cell.background = settled(&cell.learning, need, thr);
                    if cell.background.is_some() {
                        cell.learning = Vec::new();
                    }
                }
                for rf in &mut self.references {
                    rf.background = median3(&mut rf.learning);
                    rf.learning = Vec::new();
                }
            }
            self.photometry = Photometry::Unreferenced;
            return None;
        }
        // The global photometric change (a cloud, dusk, rain-darkened ground, an exposure
        // step) on the static scene: divided out of every colour, or the pass refused.
        let references: Vec<([f32; 3], [f32; 3])> = self
            .references
            .iter()
            .filter_map(|rf| Some((rf.background?, rf)))
            .filter(|(_, rf)| grid_at(rf.row, rf.col).is_none())
            .map(|(bg, rf)| (bg, mean_of(&rf.samples)))
            .collect();
        self.photometry = photometry(&references, self.learnt_references(), &self.config);
        let gain = match self.photometry {
            Photometry::Normalised { gain, .. } => gain,
            Photometry::Unreferenced => [1.0; 3],
            Photometry::Refused(why) => {
                // Only a change of light re-references. A change the gain does not explain (a
                // knocked camera, snow, a new structure's shadow over the references) is a
                // changed scene: the host's regions no longer fit it, so it stays refused
                // (and visible as refusing) until the camera is re-commissioned.
                if matches!(why, Refusal::NotGlobal { .. }) {
                    self.refused_in_a_row = 0;
                    for rf in &mut self.references {
                        rf.learning.clear();
                    }
                }
                if matches!(why, Refusal::Gain { .. }) {
                    self.refused_in_a_row += 1;
                    let keep = self.config.rereference_passes.max(3);
                    for rf in &mut self.references {
                        if grid_at(rf.row, rf.col).is_none() {
                            rf.learning.push(mean_of(&rf.samples));
                            if rf.learning.len() > keep {
                                rf.learning.remove(0);
                            }
                        }
                    }
                    if self.refused_in_a_row >= self.config.rereference_passes.max(1)
                        && self.rereference()
                    {
                        tracing::warn!(
                            time_us,
                            ?why,
                            rereferences = self.rereferences,
                            "evidence refused for a run of passes on a steady new scene: re-referenced (unbuilt cells learn it again)"
                        );
                    }
                }
                tracing::debug!(
                    view_cells = self.cells.len(),
                    time_us,
                    ?why,
                    "evidence pass not measurable"
                );
                return Some(ElementEvidence {
                    time_us,
                    version: self.regions.version,
                    camera: self.regions.camera,
                    observations: self
                        .regions
                        .elements
                        .iter()
                        .map(|e| ElementObservation {
                            element: e.element,
                            fraction_e4: 0,
                            confidence: 0,
                            pixels: 0,
                        })
                        .collect(),
                });
            }
        };
        self.refused_in_a_row = 0;
        for rf in &mut self.references {
            rf.learning = Vec::new();
        }
        let colour = |cell: &Cell| {
            let c = mean_of(&cell.samples);
            [c[0] / gain[0], c[1] / gain[1], c[2] / gain[2]]
        };
        if self.passes <= self.learn_until {
            let last = self.passes == self.learn_until;
            for i in 0..self.cells.len() {
                if self.cells[i].background.is_some() {
                    continue;
                }
                if !under_detection(&self.cells[i]) {
                    let c = colour(&self.cells[i]);
                    self.cells[i].learning.push(c);
                }
                // Learnt once its latest clear passes (as many as commissioning gives, at
                // most 3) agree, or at the end of the late passes from what it has.
                let need = self.config.commissioning_passes.clamp(1, 3);
                let cell = &mut self.cells[i];
                cell.background = settled(&cell.learning, need, self.config.change_threshold);
                if cell.background.is_none() && last {
                    cell.background = median3(&mut cell.learning);
                }
                if cell.background.is_some() {
                    cell.learning = Vec::new();
                }
            }
        }
        let n = self.regions.elements.len();
        let tol = self.config.material_tolerance;
        // Per measurable cell: (colour, changed from the background).
        let seen: Vec<Option<([f32; 3], bool)>> = self
            .cells
            .iter()
            .map(|cell| {
                let bg = cell.background?;
                if is_masked(cell) {
                    return None;
                }
                let c = colour(cell);
                Some((c, distance(c, bg) > self.config.change_threshold))
            })
            .collect();
        // Material of each element: its changed cells with nothing behind them, then (for an
        // element only seen in front of others) those that do not show the one behind.
        let median_of = |pick: &dyn Fn(usize, &Cell, [f32; 3]) -> bool| {
            let mut by: Vec<Vec<[f32; 3]>> = vec![Vec::new(); n];
            for (k, cell) in self.cells.iter().enumerate() {
                if let Some((c, true)) = seen[k] {
                    if !under_detection(cell) && pick(k, cell, c) {
                        by[cell.element].push(c);
                    }
                }
            }
            by.into_iter()
                .map(|mut v| median3(&mut v))
                .collect::<Vec<_>>()
        };
        let free = median_of(&|_, cell, _| cell.behind.is_none());
        // The materials of every element seen behind each element somewhere in its region.
        let mut others: Vec<Vec<[f32; 3]>> = vec![Vec::new(); n];
        for cell in &self.cells {
            if let Some(m) = cell.behind.and_then(|b| free[b]) {
                if !others[cell.element].contains(&m) {
                    others[cell.element].push(m);
                }
            }
        }
        // A colour the elements behind explain (a pose error can show them even in cells
        // marked as having nothing behind).
        let explained = |e: usize, c: [f32; 3]| others[e].iter().any(|m| distance(c, *m) <= tol);
        // The element's own material: from its cells with nothing behind first (there a
        // changed cell can only be this element, a passer-by or a pose error), even when an
        // element behind it is of the same material (a wall seen in front of a wall, a slab
        // next to a slab); only an element seen nowhere but in front of others takes the
        // changed cells the elements behind do not explain.
        let free_unexplained =
            median_of(&|_, cell, c| cell.behind.is_none() && !explained(cell.element, c));
        let any_unexplained = median_of(&|_, cell, c| !explained(cell.element, c));
        // (Only where such cells are a real part of the region, not the few at its border
        // that a pose error shows the element behind in.)
        let (mut free_w, mut all_w) = (vec![0.0f32; n], vec![0.0f32; n]);
        for cell in &self.cells {
            all_w[cell.element] += cell.weight;
            if cell.behind.is_none() {
                free_w[cell.element] += cell.weight;
            }
        }
        // Measured and changed weight of the cells with nothing behind (clear of detections).
        let (mut free_seen_w, mut free_changed_w) = (vec![0.0f32; n], vec![0.0f32; n]);
        for (k, cell) in self.cells.iter().enumerate() {
            if let (None, Some((_, changed))) = (cell.behind, seen[k]) {
                if !under_detection(cell) {
                    free_seen_w[cell.element] += cell.weight;
                    if changed {
                        free_changed_w[cell.element] += cell.weight;
                    }
                }
            }
        }
        let own: Vec<Option<[f32; 3]>> = (0..n)
            .map(|e| {
                // A colour the elements behind explain is taken as this one's only where it
                // covers most of its free cells (a wall built in front of a wall of one
                // brick), not a strip of them: there it is the neighbour a pose error shows
                // (a cabinet's free cells at the edge of the slab it stands on, being poured).
                let free_part = free[e].filter(|_| {
                    free_w[e] >= FREE_SHARE * all_w[e] && free_changed_w[e] * 2.0 >= free_seen_w[e]
                });
                free_unexplained[e].or(free_part).or(any_unexplained[e])
            })
            .collect();
        // A material is only taken once two passes in a row agree on it cell by cell: enough
        // of the cells that show it now showed the same colour in the pass before. A built
        // part stays, a passer-by the detector missed is elsewhere by the next pass; one
        // colour per element compared across passes could agree on a colour seen in other
        // cells each time (two passers-by of a colour, or a passer-by where part is built).
        let (mut own_w, mut kept_w, mut kept_cells) =
            (vec![0.0f32; n], vec![0.0f32; n], vec![0u32; n]);
        for (k, cell) in self.cells.iter().enumerate() {
            let e = cell.element;
            let Some((c, true)) = seen[k] else { continue };
            if under_detection(cell) || !own[e].is_some_and(|m| distance(c, m) <= tol) {
                continue;
            }
            own_w[e] += cell.weight;
            if cell.last_changed.is_some_and(|p| distance(c, p) <= tol) {
                kept_w[e] += cell.weight;
                kept_cells[e] += 1;
            }
        }
        let confirmed: Vec<bool> = (0..n)
            .map(|e| kept_cells[e] >= CONFIRM_CELLS && kept_w[e] >= CONFIRM_SHARE * own_w[e])
            .collect();
        // Where the element behind is of this element's material, colour cannot tell them
        // apart: such cells are not measured (rather than read as "not built").
        let ambiguous: Vec<bool> = (0..n)
            .map(|e| own[e].is_some_and(|m| explained(e, m)))
            .collect();
        // A cell shows the element behind it only where the model puts one behind it; a
        // cell with nothing behind that looks like a neighbour (a pose error at the border of
        // a built element) is not measured rather than read as "not built".
        let shows_behind =
            |cell: &Cell, c: [f32; 3]| cell.behind.is_some() && explained(cell.element, c);
        let mut total_w = vec![0.0f32; n];
        let (mut built_w, mut seen_w, mut cells_used) =
            (vec![0.0f32; n], vec![0.0f32; n], vec![0u32; n]);
        // Per element, weight of cells: not measurable (masked or no background), changed
        // but unexplained (a missed occluder), for the debug log.
        let (mut unmeasurable_w, mut unexplained_w) = (vec![0.0f32; n], vec![0.0f32; n]);
        // Weight of cells of a material not confirmed yet, for the debug log.
        let mut unconfirmed_w = vec![0.0f32; n];
        // Weight of cells under a detection that stands behind the element (measured) and
        // of the built ones among them, for the debug log.
        let (mut behind_det_w, mut behind_det_built_w) = (vec![0.0f32; n], vec![0.0f32; n]);
        let mut last_built: Vec<bool> = self.cells.iter().map(|c| c.last_built).collect();
        for (k, cell) in self.cells.iter().enumerate() {
            let e = cell.element;
            total_w[e] += cell.weight;
            if under_detection(cell) && !is_masked(cell) {
                behind_det_w[e] += cell.weight;
                if let Some((c, true)) = seen[k] {
                    if own[e].is_some_and(|m| distance(c, m) <= tol) {
                        behind_det_built_w[e] += cell.weight;
                    }
                }
            }
            let Some((c, changed)) = seen[k] else {
                unmeasurable_w[e] += cell.weight;
                continue;
            };
            let is_own = own[e].is_some_and(|m| distance(c, m) <= tol);
            let counted = if changed && is_own && ambiguous[e] && cell.behind.is_some() {
                None
            } else if !changed || (shows_behind(cell, c) && !is_own) {
                // Ground, sky or the element behind: this one is not built here.
                Some(false)
            } else if is_own && confirmed[e] {
                Some(true)
            } else if is_own {
                // This element's material for the first pass: not measured until the next
                // pass confirms it.
                unconfirmed_w[e] += cell.weight;
                None
            } else {
                // Changed, but neither this element's material nor what is behind it: an
                // occluder the detector missed. Not measured.
                None
            };
            if counted.is_none() {
                unexplained_w[e] += cell.weight;
            }
            if let Some(built) = counted {
                last_built[k] = built;
                seen_w[e] += cell.weight;
                cells_used[e] += 1;
                if built {
                    built_w[e] += cell.weight;
                }
            }
        }
        for (k, cell) in self.cells.iter_mut().enumerate() {
            cell.last_built = last_built[k];
            match seen[k] {
                Some((c, true)) if foot_at(cell).is_none() => cell.last_changed = Some(c),
                Some((_, false)) => cell.last_changed = None,
                // Masked, under a detection or not learnt: what it showed before stands.
                _ => {}
            }
        }
        if tracing::enabled!(tracing::Level::DEBUG) {
            for e in 0..n {
                tracing::debug!(
                    view_cells = self.cells.len(),
                    time_us,
                    element = %self.regions.elements[e].global_id,
                    total = total_w[e],
                    behind_detection = behind_det_w[e],
                    behind_detection_built = behind_det_built_w[e],
                    built = built_w[e],
                    measured = seen_w[e],
                    unmeasurable = unmeasurable_w[e],
                    unexplained = unexplained_w[e],
                    own = ?own[e],
                    confirmed = confirmed[e],
                    unconfirmed = unconfirmed_w[e],
                    ambiguous = ambiguous[e],
                    "evidence cells"
                );
            }
        }
        let cell_px = u32::from(self.regions.cell_px);
        let observations = (0..n)
            .map(|i| {
                let fraction = if seen_w[i] > 0.0 {
                    built_w[i] / seen_w[i]
                } else {
                    0.0
                };
                let confidence = if total_w[i] > 0.0 {
                    seen_w[i] / total_w[i]
                } else {
                    0.0
                };
                ElementObservation {
                    element: self.regions.elements[i].element,
                    fraction_e4: (fraction * 1e4).round().clamp(0.0, 1e4) as u16,
                    confidence: (confidence * 255.0).round().clamp(0.0, 255.0) as u8,
                    pixels: cells_used[i] * cell_px * cell_px,
                }
            })
            .collect();
        Some(ElementEvidence {
            time_us,
            version: self.regions.version,
            camera: self.regions.camera,
            observations,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{CameraKind, CellRun, ElementRegion, QBox};

    fn pinhole(w: u32, h: u32) -> CameraCalibration {
        CameraCalibration {
            width: w,
            height: h,
            fx: 100.0,
            fy: 100.0,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            distortion: [0.0; 5],
            site_from_camera: None,
        }
    }

    /// One element over cell rows 2..6, columns 2..10 of a 16×8 grid of 8 px cells.
    fn regions() -> ElementRegions {
        ElementRegions {
            time_us: 0,
            version: 7,
            camera: CameraKind::Rgb,
            cell_px: 8,
            cols: 16,
            rows: 8,
            elements: vec![ElementRegion {
                element: 3,
                global_id: "slab".into(),
                runs: (2..6)
                    .map(|row| CellRun {
                        row,
                        col: 2,
                        len: 8,
                        weight: 200,
                        behind: 0,
                    })
                    .collect(),
            }],
        }
    }

    fn ground() -> image::RgbImage {
        image::RgbImage::from_fn(128, 64, |x, y| {
            let t = ((x * 7 + y * 13) % 17) as u8;
            image::Rgb([120 + t, 112 + t, 104 + t])
        })
    }

    /// Paints the slab's cells from column 2 up to (not including) column `to` concrete.
    fn built_to(to: u32) -> image::RgbImage {
        let mut img = ground();
        for y in 16..48 {
            for x in 16..(to * 8) {
                img.put_pixel(x, y, image::Rgb([200, 200, 205]));
            }
        }
        img
    }

    /// Two passes over the same frame (a material is taken once two passes agree), the
    /// second's evidence.
    fn twice(
        ev: &mut CameraEvidence,
        img: &image::RgbImage,
        detections: &[Detection],
        time_us: u64,
    ) -> ElementEvidence {
        let _ = ev.pass(img, detections, time_us);
        ev.pass(img, detections, time_us).unwrap()
    }

    fn commissioned(config: EvidenceConfig) -> CameraEvidence {
        let cal = pinhole(128, 64);
        let mut ev = CameraEvidence::new(regions(), &cal, &cal, config).unwrap();
        for k in 0..5 {
            assert!(ev.pass(&ground(), &[], k).is_none(), "commissioning");
        }
        ev
    }

    #[test]
    fn the_built_share_of_the_region_is_measured() {
        let mut ev = commissioned(EvidenceConfig::default());
        assert_eq!(ev.cell_count(), 32);
        let e = twice(&mut ev, &ground(), &[], 10);
        assert_eq!(e.version, 7);
        assert_eq!(e.observations[0].element, 3);
        assert_eq!(e.observations[0].fraction_e4, 0);
        assert_eq!(e.observations[0].confidence, 255);
        let e = twice(&mut ev, &built_to(6), &[], 11);
        assert_eq!(e.observations[0].fraction_e4, 5000, "4 of 8 columns");
        let e = twice(&mut ev, &built_to(10), &[], 12);
        assert_eq!(e.observations[0].fraction_e4, 10_000);
        assert_eq!(e.observations[0].pixels, 32 * 64);
    }

    #[test]
    fn a_detected_worker_is_not_measured_and_a_missed_one_is_not_material() {
        let mut ev = commissioned(EvidenceConfig::default());
        let mut img = built_to(6);
        // A dark-blue worker over cells (8..10, 3..5), not built yet.
        for y in 24..40 {
            for x in 64..80 {
                img.put_pixel(x, y, image::Rgb([40, 50, 90]));
            }
        }
        let e = twice(&mut ev, &img, &[], 20);
        assert_eq!(
            e.observations[0].fraction_e4,
            (16 * 10_000 / 28) as u16,
            "worker cells not measured"
        );
        assert_eq!(
            e.observations[0].pixels,
            28 * 64,
            "changed, but not the material"
        );
        let worker = Detection {
            class: 0,
            score: 200,
            bbox: QBox([
                (64 * 65535 / 128) as u16,
                (24 * 65535 / 64) as u16,
                (80 * 65535 / 128) as u16,
                (40 * 65535 / 64) as u16,
            ]),
        };
        let e = twice(&mut ev, &img, &[worker], 21);
        assert!(
            e.observations[0].confidence < 200,
            "cells under the worker not measured"
        );
        assert!(e.observations[0].pixels < 32 * 64);
    }

    #[test]
    fn a_detection_standing_behind_the_element_hides_none_of_it() {
        let mut ev = commissioned(EvidenceConfig::default());
        // A machine whose foot is at pixel row 20 (cell row 2), above the slab's base (cell
        // row 5): farther away than the element, seen over it.
        let behind = Detection {
            class: 1,
            score: 200,
            bbox: QBox([
                (16 * 65535 / 128) as u16,
                0,
                (80 * 65535 / 128) as u16,
                (20 * 65535 / 64) as u16,
            ]),
        };
        let e = twice(&mut ev, &built_to(6), &[behind], 20);
        assert_eq!(e.observations[0].confidence, 255, "nothing of it masked");
        assert_eq!(e.observations[0].fraction_e4, 5000);
        // The same machine with its foot below the base (nearer): its cells are masked.
        let mut front = behind;
        front.bbox.0[3] = (60 * 65535 / 64) as u16;
        let e = twice(&mut ev, &built_to(6), &[front], 21);
        assert!(e.observations[0].confidence < 100);
    }

    #[test]
    fn the_background_ignores_passers_by_under_detections() {
        let cal = pinhole(128, 64);
        let mut ev = CameraEvidence::new(regions(), &cal, &cal, EvidenceConfig::default()).unwrap();
        let whole = Detection {
            class: 0,
            score: 200,
            bbox: QBox([0, 0, 65535, 65535]),
        };
        // Two commissioning passes show a machine over everything, detected: not learnt.
        for k in 0..2 {
            assert!(ev.pass(&built_to(10), &[whole], k).is_none());
        }
        for k in 2..5 {
            assert!(ev.pass(&ground(), &[], k).is_none());
        }
        let e = twice(&mut ev, &ground(), &[], 6);
        assert_eq!(e.observations[0].fraction_e4, 0);
    }

    #[test]
    fn the_element_behind_is_not_taken_for_the_one_in_front() {
        // Element 1 (rows 2..4) has nothing behind; element 2 (rows 4..6) is seen in front
        // of element 1 (a transformer in front of its slab).
        let mut r = regions();
        let run = |row, behind| CellRun {
            row,
            col: 2,
            len: 8,
            weight: 100,
            behind,
        };
        r.elements = vec![
            ElementRegion {
                element: 1,
                global_id: "slab".into(),
                runs: vec![run(2, 0), run(3, 0)],
            },
            ElementRegion {
                element: 2,
                global_id: "trafo".into(),
                runs: vec![run(4, 2), run(5, 2)],
            },
        ];
        let cal = pinhole(128, 64);
        let mut ev = CameraEvidence::new(r, &cal, &cal, EvidenceConfig::default()).unwrap();
        for k in 0..5 {
            assert!(ev.pass(&ground(), &[], k).is_none());
        }
        // The slab is poured everywhere (its colour also where the transformer will stand).
        let slab = built_to(10);
        let e = twice(&mut ev, &slab, &[], 10);
        assert_eq!(e.observations[0].fraction_e4, 10_000);
        assert_eq!(
            e.observations[1].fraction_e4, 0,
            "slab seen through the transformer's cells"
        );
        assert_eq!(e.observations[1].confidence, 255);
        let mut set = slab.clone();
        for y in 32..48 {
            for x in 16..80 {
                set.put_pixel(x, y, image::Rgb([92, 126, 96]));
            }
        }
        let e = twice(&mut ev, &set, &[], 11);
        assert_eq!(e.observations[1].fraction_e4, 10_000);
    }

    /// Element 1 (rows 2..4, columns 2..10) with nothing behind, and element 2 (rows 4..6)
    /// in front of it in columns 2..6, with nothing behind in columns 6..10.
    fn front_and_back(back: &str, front: &str) -> ElementRegions {
        let mut r = regions();
        let run = |row, col, behind| CellRun {
            row,
            col,
            len: 4,
            weight: 100,
            behind,
        };
        r.elements = vec![
            ElementRegion {
                element: 1,
                global_id: back.into(),
                runs: vec![run(2, 2, 0), run(2, 6, 0), run(3, 2, 0), run(3, 6, 0)],
            },
            ElementRegion {
                element: 2,
                global_id: front.into(),
                runs: vec![run(4, 2, 2), run(4, 6, 0), run(5, 2, 2), run(5, 6, 0)],
            },
        ];
        r
    }

    #[test]
    fn an_element_in_front_of_one_of_its_own_material_is_still_measured() {
        // Element 1 (rows 2..4) has nothing behind; element 2 (rows 4..6, columns 2..6) has
        // element 1 behind it, columns 6..10 nothing: two walls of one brick.
        let r = front_and_back("far wall", "near wall");
        let cal = pinhole(128, 64);
        let mut ev = CameraEvidence::new(r, &cal, &cal, EvidenceConfig::default()).unwrap();
        for k in 0..5 {
            assert!(ev.pass(&ground(), &[], k).is_none());
        }
        // Both built, one colour: the near wall's cells with nothing behind are its material,
        // those in front of the far wall cannot be told apart and are not measured.
        let both = built_to(10);
        let e = twice(&mut ev, &both, &[], 10);
        assert_eq!(e.observations[0].fraction_e4, 10_000);
        assert_eq!(
            e.observations[1].fraction_e4, 10_000,
            "not read as not built"
        );
        assert_eq!(
            e.observations[1].pixels,
            8 * 64,
            "ambiguous cells not measured"
        );
        // Only the far wall built: seen through the near wall's cells in front of it; the
        // near wall's other cells show the ground.
        let mut far = ground();
        for (ys, xs) in [(16..32, 16..80), (32..48, 16..48)] {
            for y in ys {
                for x in xs.clone() {
                    far.put_pixel(x, y, image::Rgb([200, 200, 205]));
                }
            }
        }
        let e = twice(&mut ev, &far, &[], 11);
        assert_eq!(e.observations[0].fraction_e4, 10_000);
        assert_eq!(e.observations[1].fraction_e4, 0);
    }

    /// `img` with a dark worker the detector missed over cells (`col`..`col + 2`, 3..5).
    fn with_worker(img: &image::RgbImage, col: u32, rgb: [u8; 3]) -> image::RgbImage {
        let mut out = img.clone();
        for y in 24..40 {
            for x in col * 8..(col + 2) * 8 {
                out.put_pixel(x, y, image::Rgb(rgb));
            }
        }
        out
    }

    #[test]
    fn a_passer_by_the_detector_missed_does_not_start_an_element() {
        let mut ev = commissioned(EvidenceConfig::default());
        // Two passes, a different missed worker in each: changed cells of a colour no pass
        // confirms, not measured (before: 4 of 32 cells "built", a false start).
        for (t, col, rgb) in [(10, 3, [40, 50, 90]), (11, 7, [150, 60, 40])] {
            let e = ev.pass(&with_worker(&ground(), col, rgb), &[], t).unwrap();
            assert_eq!(e.observations[0].fraction_e4, 0, "pass {t}");
            assert_eq!(
                e.observations[0].pixels,
                28 * 64,
                "worker cells not measured"
            );
        }
        // A pour that stays is measured from its second pass.
        let e = ev.pass(&built_to(6), &[], 12).unwrap();
        assert_eq!(
            e.observations[0].fraction_e4, 0,
            "first pass of a new material"
        );
        assert_eq!(e.observations[0].pixels, 16 * 64, "its cells not measured");
        let e = ev.pass(&built_to(6), &[], 13).unwrap();
        assert_eq!(e.observations[0].fraction_e4, 5000);
    }

    #[test]
    fn materials_agree_cell_by_cell_not_by_one_colour_per_element() {
        let mut ev = commissioned(EvidenceConfig::default());
        // Two missed workers of one colour, in other cells each pass: the element's colour
        // agrees across the passes, no cell does (one colour per element started it).
        for (t, col) in [(10, 3), (11, 7)] {
            let e = ev
                .pass(&with_worker(&ground(), col, [40, 50, 90]), &[], t)
                .unwrap();
            assert_eq!(e.observations[0].fraction_e4, 0, "pass {t}");
        }
        // A part built in one pass and kept confirms itself; what grows next to it counts
        // as soon as it is there (no pass of delay per cell).
        let _ = ev.pass(&built_to(4), &[], 12).unwrap();
        let e = ev.pass(&built_to(4), &[], 13).unwrap();
        assert_eq!(e.observations[0].fraction_e4, 2500);
        let e = ev.pass(&built_to(8), &[], 14).unwrap();
        assert_eq!(e.observations[0].fraction_e4, 7500);
        // A missed worker of the material's colour over the unbuilt part reads built (colour
        // cannot tell) only while it stands there; one that was not there the pass before
        // on a new element cannot start it.
        let mut other = commissioned(EvidenceConfig::default());
        let grey = [200, 200, 205];
        let _ = other
            .pass(&with_worker(&ground(), 3, grey), &[], 10)
            .unwrap();
        let e = other
            .pass(&with_worker(&ground(), 7, grey), &[], 11)
            .unwrap();
        assert_eq!(e.observations[0].fraction_e4, 0);
    }

    #[test]
    fn a_passer_by_in_most_commissioning_passes_is_not_learnt_as_background() {
        let cal = pinhole(128, 64);
        let mut ev = CameraEvidence::new(regions(), &cal, &cal, EvidenceConfig::default()).unwrap();
        // A worker the detector missed stands on the same cells in three of the five
        // commissioning passes: the median there is the worker.
        for k in 0..5 {
            let img = if k < 3 {
                with_worker(&ground(), 4, [40, 50, 90])
            } else {
                ground()
            };
            assert!(ev.pass(&img, &[], k).is_none());
        }
        // Those cells went on learning; once their latest passes agree they are the ground,
        // and nothing reads built.
        for t in 10..13 {
            let e = ev.pass(&ground(), &[], t).unwrap();
            assert_eq!(e.observations[0].fraction_e4, 0, "pass {t}");
            assert_eq!(e.observations[0].confidence, 255, "pass {t}");
        }
    }

    #[test]
    fn a_strip_of_the_slab_beside_a_cabinet_is_not_the_cabinet() {
        // Element 1, a slab (rows 2..4), nothing behind; element 2, a cabinet on it (rows
        // 4..6): columns 2..6 in front of the slab, 6..10 with nothing behind.
        let r = front_and_back("slab", "cabinet");
        let cal = pinhole(128, 64);
        let mut ev = CameraEvidence::new(r, &cal, &cal, EvidenceConfig::default()).unwrap();
        for k in 0..5 {
            assert!(ev.pass(&ground(), &[], k).is_none());
        }
        // The slab poured, its concrete seen through the cabinet's cells in front of it and,
        // by a pose error, in one column of the cabinet's free cells.
        let mut img = ground();
        for (ys, xs) in [(16..32, 16..80), (32..48, 16..56)] {
            for y in ys {
                for x in xs.clone() {
                    img.put_pixel(x, y, image::Rgb([200, 200, 205]));
                }
            }
        }
        let e = twice(&mut ev, &img, &[], 10);
        assert_eq!(e.observations[0].fraction_e4, 10_000);
        assert_eq!(
            e.observations[1].fraction_e4, 0,
            "the cabinet is not started by the slab's concrete"
        );
    }

    /// `img` with every channel scaled by `gain` (a global change of light).
    fn lit(img: &image::RgbImage, gain: f32) -> image::RgbImage {
        let mut out = img.clone();
        for p in out.pixels_mut() {
            for ch in p.0.iter_mut() {
                *ch = (f32::from(*ch) * gain).round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    #[test]
    fn a_global_change_of_light_does_not_change_the_fractions() {
        let mut ev = commissioned(EvidenceConfig::default());
        assert!(
            ev.reference_count() >= MIN_REFERENCE,
            "{}",
            ev.reference_count()
        );
        for (to, truth) in [(2u32, 0u16), (6, 5000), (10, 10_000)] {
            // A cloud (0.55), dusk (0.45), a brighter exposure (1.25): every unbuilt cell
            // changes by 19–72 grey levels, far beyond the change threshold.
            for gain in [1.0, 0.55, 0.45, 1.25] {
                let e = twice(&mut ev, &lit(&built_to(to), gain), &[], 10);
                let o = e.observations[0];
                assert!(
                    o.fraction_e4.abs_diff(truth) <= 500,
                    "built to {to}, light ×{gain}: {} (truth {truth})",
                    o.fraction_e4
                );
                assert_eq!(o.confidence, 255, "light ×{gain} measured");
                assert!(
                    matches!(ev.photometry(), Photometry::Normalised { gain: g, .. }
                        if g.iter().all(|g| (g - gain).abs() < 0.05)),
                    "{:?}",
                    ev.photometry()
                );
            }
        }
    }

    #[test]
    fn night_an_exposure_jump_or_a_partial_shadow_is_not_measurable() {
        let mut ev = commissioned(EvidenceConfig::default());
        let refused = |ev: &mut CameraEvidence, img: &image::RgbImage| {
            let e = twice(ev, img, &[], 10);
            e.observations
                .iter()
                .all(|o| o.confidence == 0 && o.pixels == 0)
        };
        // Night: everything near black.
        assert!(refused(&mut ev, &lit(&ground(), 0.1)));
        assert!(matches!(
            ev.photometry(),
            Photometry::Refused(Refusal::LowLight { .. })
        ));
        // An exposure jump beyond what is undone.
        assert!(refused(&mut ev, &lit(&ground(), 0.3)));
        assert!(matches!(
            ev.photometry(),
            Photometry::Refused(Refusal::Gain { .. })
        ));
        // Long shadows over the left 10 of 16 columns of the image (element and reference cells alike):
        // not a global change, so it cannot be divided out.
        let mut shadow = ground();
        for y in 0..64 {
            for x in 0..80 {
                let p = shadow.get_pixel_mut(x, y);
                p.0 = p.0.map(|c| c / 2);
            }
        }
        assert!(refused(&mut ev, &shadow));
        assert!(matches!(
            ev.photometry(),
            Photometry::Refused(Refusal::NotGlobal { .. })
        ));
        // The light back: measured again, nothing built.
        let e = twice(&mut ev, &ground(), &[], 11);
        assert_eq!(e.observations[0].fraction_e4, 0);
        assert_eq!(e.observations[0].confidence, 255);
    }

    #[test]
    fn a_lasting_change_is_re_referenced_after_a_run_of_refusals_a_flicker_is_not() {
        let mut ev = commissioned(EvidenceConfig::default());
        let e = twice(&mut ev, &built_to(6), &[], 10);
        assert_eq!(e.observations[0].fraction_e4, 5000);
        let refused = |e: &ElementEvidence| e.observations.iter().all(|o| o.confidence == 0);
        // An unsteady scene (clouds' shadows over part of the site between passes dimmed
        // beyond what is divided out): refused, however long, and never taken as the new
        // reference.
        let mut shadow = built_to(6);
        for y in 0..64 {
            for x in 0..80 {
                let p = shadow.get_pixel_mut(x, y);
                p.0 = p.0.map(|c| c / 2);
            }
        }
        for k in 0..30 {
            let img = if k % 2 == 0 {
                lit(&built_to(6), 0.3)
            } else {
                shadow.clone()
            };
            let e = ev.pass(&img, &[], 20 + k).unwrap();
            assert!(refused(&e), "pass {k}");
        }
        assert_eq!(ev.rereferences(), 0);
        // A steady change the gain does not explain (the shadow stays: a knocked camera, snow
        // on part of the site) is a changed scene, never a new reference.
        for k in 0..2 * EvidenceConfig::default().rereference_passes {
            let e = ev.pass(&shadow, &[], 60 + k as u64).unwrap();
            assert!(refused(&e), "steady shadow, pass {k}");
        }
        assert_eq!(ev.rereferences(), 0);
        // A lasting change beyond what is divided out (a lamp replaced, the camera's gain
        // reset): refused for `rereference_passes`, then re-referenced and measured again.
        let dim = lit(&built_to(6), 0.3);
        for k in 0..EvidenceConfig::default().rereference_passes {
            let e = ev.pass(&dim, &[], 100 + k as u64).unwrap();
            assert!(refused(&e), "pass {k}");
        }
        assert_eq!(ev.rereferences(), 1);
        // The built half keeps its change cue in the new light; the unbuilt half learns the
        // new scene in its next clear passes (not measured meanwhile).
        let mut last = None;
        for k in 0..5 {
            last = ev.pass(&dim, &[], 200 + k);
        }
        let o = last.unwrap().observations[0];
        assert_eq!((o.fraction_e4, o.confidence), (5000, 255));
        // And it grows as before.
        let e = twice(&mut ev, &lit(&built_to(10), 0.3), &[], 300);
        assert_eq!(e.observations[0].fraction_e4, 10_000);
    }

    #[test]
    fn passes_follow_the_period_and_a_bad_grid_is_refused() {
        let mut ev = commissioned(EvidenceConfig {
            period_us: 1000,
            ..EvidenceConfig::default()
        });
        assert!(!ev.due(4 + 999));
        assert!(ev.due(4 + 1000));
        let _ = ev.pass(&ground(), &[], 5000);
        assert!(!ev.due(5500));
        let mut small = regions();
        small.cols = 4;
        let cal = pinhole(128, 64);
        assert!(matches!(
            CameraEvidence::new(small, &cal, &cal, EvidenceConfig::default()),
            Err(EvidenceError::Grid { .. })
        ));
    }
}
