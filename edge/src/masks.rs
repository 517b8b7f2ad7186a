//! Background masks of S0 §2 (Eq. 9–11): green vegetation (G−R > 0 and (G−R)(G−B) > 0),
//! the green view index GVI = green pixels / all pixels, a sky mask and the sky openness
//! index SOI = Σ|sky regions| / N.
//!
//! Sky: S0 segments by colour homogeneity; we take the pixels that are bright and bluish or
//! bright and unsaturated (overcast) and keep only the connected regions that touch the top
//! edge of the image, which removes white helmets, vests and walls below the horizon.
//! Connectivity is 4-connectivity by default; [`SkyParams::gap_px`] may bridge thin non-sky
//! structures: a substation's sky is crossed by 1–2 px conductors and lattice gantries, and
//! the sky between them is sky (S0 counts every sky region), not a region cut off from the
//! top. The bridge is opt-in because it also lets the sky spread into sky-coloured ground
//! (overcast gravel, galvanised steel, light tanks) behind a thin dark line or a fence rail.

use geometry::resample::coverage::{Coverage, COUNT_MASK, INSIDE, TOP};
use geometry::resample::RgbRef;
use serde::{Deserialize, Serialize};

/// Sky colour thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkyParams {
    /// Minimum brightness (max of R, G, B) of a sky pixel.
    pub min_brightness: u8,
    /// Maximum saturation (max−min) of an overcast sky pixel.
    pub max_grey_saturation: u8,
    /// `None` (the default): 4-connectivity, S0's rule as first built. `Some(g)`: the widest
    /// gap of non-sky pixels (in any direction, diagonals included) that does not separate
    /// two sky-coloured pixels' regions, so conductors, wires and lattice members up to `g`
    /// wide do not cut the sky beyond them off the top edge; `Some(0)` = 8-connectivity. In
    /// pixels of the camera's full-resolution frame ([`SkyParams::at_scale`] for others); 2 is
    /// the smallest that keeps a 1–2 px conductor-crossed sky (`tests/composed_parity.rs`).
    /// Opt-in: with it, the sky leaks into sky-coloured ground behind a thin dark line
    /// (`edge/VISION.md`, the review of the gap rule).
    #[serde(default)]
    pub gap_px: Option<u8>,
}

impl SkyParams {
    /// The same rule for an image `scale` times as wide as the camera's frame (a reduced
    /// masks image): the gap scaled, rounded down.
    pub fn at_scale(self, scale: f64) -> Self {
        Self {
            gap_px: self
                .gap_px
                .map(|g| (f64::from(g) * scale).floor().clamp(0.0, 255.0) as u8),
            ..self
        }
    }
}

impl Default for SkyParams {
    fn default() -> Self {
        Self {
            min_brightness: 130,
            max_grey_saturation: 30,
            gap_px: None,
        }
    }
}

/// Mask statistics of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MaskFractions {
    /// Green view index (S0 Eq. 9), 0–1.
    pub gvi: f32,
    /// Sky openness index (S0 Eq. 11), 0–1.
    pub soi: f32,
}

/// Whether a pixel is green vegetation (S0 Eq. 10: diff1 = G−R > 0 and diff1·diff2 > 0).
#[inline]
pub fn is_vegetation(r: u8, g: u8, b: u8) -> bool {
    let d1 = g as i32 - r as i32;
    let d2 = g as i32 - b as i32;
    d1 > 0 && d1 * d2 > 0
}

/// Writes the vegetation mask (1 = vegetation) into `mask` and returns the GVI.
pub fn vegetation_mask_into(img: &image::RgbImage, mask: &mut Vec<u8>) -> f32 {
    mask.clear();
    mask.extend(
        img.as_raw()
            .chunks_exact(3)
            .map(|p| is_vegetation(p[0], p[1], p[2]) as u8),
    );
    let n = mask.len().max(1);
    mask.iter().map(|&m| m as usize).sum::<usize>() as f32 / n as f32
}

/// Reusable buffers for [`mask_fractions_with`].
#[derive(Debug, Default, Clone)]
pub struct MaskScratch {
    row: Vec<u8>,
    /// The cell bytes of a full-resolution image's rows (every pixel counts once, inside):
    /// `[top row | other rows]`, so both masks go through the raw frame's [`classify_row`].
    cells: Vec<u8>,
    regions: SkyRegions,
}

/// GVI and SOI of one RGB frame.
pub fn mask_fractions(img: &image::RgbImage, sky: &SkyParams) -> MaskFractions {
    mask_fractions_with(img, sky, &mut MaskScratch::default())
}

/// [`mask_fractions`] with caller-owned buffers (no allocation per frame once warm). One
/// pass per row classifies green and sky together ([`classify_row`]); the sky rows feed the
/// SOI's regions ([`SkyRegions`]: sky-coloured pixels in regions touching the top row).
pub fn mask_fractions_with(
    img: &image::RgbImage,
    sky: &SkyParams,
    scratch: &mut MaskScratch,
) -> MaskFractions {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw = img.as_raw();
    let n = (w * h).max(1);
    scratch.row.clear();
    scratch.row.resize(w, 0);
    scratch.cells.clear();
    scratch.cells.resize(w, 1 | INSIDE | TOP);
    scratch.cells.resize(2 * w, 1 | INSIDE);
    scratch.regions.reset(w, sky.gap_px);
    let kernel = ClassifyKernel::detect();
    let (top, rest) = scratch.cells.split_at(w);
    let mut green = 0u64;
    for y in 0..h {
        let cells = if y == 0 { top } else { rest };
        let px = &raw[y * w * 3..(y + 1) * w * 3];
        green += u64::from(kernel.classify_row(px, cells, sky, &mut scratch.row));
        scratch.regions.add_row(&scratch.row);
    }
    MaskFractions {
        gvi: (green as f64 / n as f64) as f32,
        soi: (scratch.regions.sky_count() as f64 / n as f64) as f32,
    }
}

/// Classifies one row of pixels `px` (RGB) whose cell bytes ([`COUNT_MASK`], [`INSIDE`],
/// [`TOP`]) are `cells`: returns the green pixels' counts summed, and writes into `row` each
/// pixel's cell byte where it is sky-coloured and inside the output, 0 elsewhere. Branch-free
/// per pixel ([`is_vegetation`] is G > R and G > B) so the compiler vectorises it.
#[inline(always)]
fn classify_row_portable(px: &[u8], cells: &[u8], p: &SkyParams, row: &mut [u8]) -> u32 {
    let (min_b, max_sat) = (p.min_brightness, p.max_grey_saturation);
    let mut green = 0u32;
    for ((q, &c), r) in px.chunks_exact(3).zip(cells).zip(row.iter_mut()) {
        let (pr, pg, pb) = (q[0], q[1], q[2]);
        // S0 Eq. 10: G−R > 0 and (G−R)(G−B) > 0, i.e. G > R and G > B.
        let green_px = (pg > pr) & (pg > pb);
        green += u32::from(c & COUNT_MASK & 0u8.wrapping_sub(u8::from(green_px)));
        let hi = pr.max(pg).max(pb);
        let lo = pr.min(pg).min(pb);
        let bluish = (pb >= pg) & (pg >= pr.saturating_sub(10)) & (pb > pr);
        let grey = hi - lo <= max_sat;
        let sky = (hi >= min_b) & (bluish | grey) & (c & INSIDE != 0);
        *r = c & 0u8.wrapping_sub(u8::from(sky));
    }
    green
}

/// Which build of [`classify_row_portable`] runs: the same source compiled for the
/// baseline, or with AVX2 enabled (picked once per frame by CPU detection).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ClassifyKernel {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl ClassifyKernel {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            return Self::Avx2;
        }
        Self::Portable
    }

    #[inline]
    fn classify_row(self, px: &[u8], cells: &[u8], p: &SkyParams, row: &mut [u8]) -> u32 {
        match self {
            Self::Portable => classify_row_portable(px, cells, p, row),
            // SAFETY: `detect` chose AVX2 only where the CPU has it.
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => unsafe { classify_row_avx2(px, cells, p, row) },
        }
    }
}

/// [`classify_row_portable`] compiled with AVX2 (same source, so the same results; the
/// test `every_classify_kernel_matches_the_rules` checks it).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn classify_row_avx2(px: &[u8], cells: &[u8], p: &SkyParams, row: &mut [u8]) -> u32 {
    classify_row_portable(px, cells, p, row)
}

/// One run of sky-coloured pixels on one row, as a union-find node.
#[derive(Debug, Clone, Copy)]
struct SkyRun {
    /// First and one-past-last column.
    x0: u32,
    x1: u32,
    /// Union-find parent (index into the runs).
    parent: u32,
    /// Output pixels the run's pixels cover (summed into the root).
    count: u64,
    /// The run (the root: its component) touches the output's top row.
    top: bool,
}

/// The sky regions of an image fed row by row: runs of sky-coloured pixels joined by
/// union-find when 4-connected, or with a gap `g` when they come within `g + 1` pixels of
/// each other (Chebyshev distance, so a non-sky gap up to `g` pixels wide, of any
/// orientation, does not separate them). The one connectivity rule of both the
/// full-resolution masks and the masks on the raw grid.
#[derive(Debug, Default, Clone)]
struct SkyRegions {
    width: usize,
    /// Rows above a run that may join it.
    rows_back: usize,
    /// How far apart (columns) two runs' ends may be and still join: 0 = overlapping.
    slack: u32,
    runs: Vec<SkyRun>,
    /// Index of each fed row's first run.
    row_start: Vec<usize>,
}

impl SkyRegions {
    /// Starts a frame of `width` with the connectivity of `gap` ([`SkyParams::gap_px`]).
    fn reset(&mut self, width: usize, gap: Option<u8>) {
        self.width = width;
        // 4-connectivity: the row above only, columns overlapping (`slack` 0); a gap g: g + 1
        // rows above, columns within g + 1.
        (self.rows_back, self.slack) = match gap {
            None => (1, 0),
            Some(g) => (usize::from(g) + 1, u32::from(g) + 1),
        };
        self.runs.clear();
        self.row_start.clear();
    }

    /// Adds the next row: one cell byte per pixel ([`COUNT_MASK`], [`TOP`]), 0 = not sky.
    fn add_row(&mut self, row: &[u8]) {
        let runs = &mut self.runs;
        let start = runs.len();
        let d = self.slack;
        let mut x = 0usize;
        while x < row.len() {
            if row[x] == 0 {
                // Non-sky stretches (most of a frame below the horizon) 8 bytes at a time.
                x += 1;
                while let Some(word) = word_at(row, x) {
                    if word != 0 {
                        break;
                    }
                    x += 8;
                }
                continue;
            }
            let x0 = x;
            let (mut count, mut top) = (0u64, false);
            // Inside a run: 8 sky cells at a time while no byte of the word is 0.
            while let Some(word) = word_at(row, x) {
                if has_zero_byte(word) {
                    break;
                }
                count += byte_sum(word & COUNT_WORD);
                top |= word & TOP_WORD != 0;
                x += 8;
            }
            while x < row.len() && row[x] != 0 {
                count += u64::from(row[x] & COUNT_MASK);
                top |= row[x] & TOP != 0;
                x += 1;
            }
            let id = runs.len() as u32;
            runs.push(SkyRun {
                x0: x0 as u32,
                x1: x as u32,
                parent: id,
                count,
                top,
            });
            // A run of this row within reach of the previous one.
            if id as usize > start && runs[id as usize - 1].x1 + d > x0 as u32 {
                union(runs, id - 1, id);
            }
        }
        // Runs of the `rows_back` rows above whose columns come within reach of this row's.
        let rows = self.row_start.len();
        for back in 1..=self.rows_back.min(rows) {
            let lo = self.row_start[rows - back];
            let hi = if back == 1 {
                start
            } else {
                self.row_start[rows - back + 1]
            };
            let mut j = lo;
            for i in start..runs.len() {
                let (a0, a1) = (runs[i].x0, runs[i].x1);
                while j < hi && runs[j].x1 + d <= a0 {
                    j += 1;
                }
                let mut k = j;
                while k < hi && runs[k].x0 < a1 + d {
                    union(runs, i as u32, k as u32);
                    k += 1;
                }
            }
        }
        self.row_start.push(start);
    }

    /// Pixels (their counts) of the regions that touch the top row.
    fn sky_count(&self) -> u64 {
        self.runs
            .iter()
            .enumerate()
            .filter(|(i, r)| r.parent == *i as u32 && r.top)
            .map(|(_, r)| r.count)
            .sum()
    }
}

/// [`COUNT_MASK`] in every byte of a word.
const COUNT_WORD: u64 = u64::from_ne_bytes([COUNT_MASK; 8]);
/// [`TOP`] in every byte of a word.
const TOP_WORD: u64 = u64::from_ne_bytes([TOP; 8]);

/// The 8 cell bytes of `row` from `x` as one word, if there are 8.
#[inline(always)]
fn word_at(row: &[u8], x: usize) -> Option<u64> {
    let bytes: [u8; 8] = row.get(x..x + 8)?.try_into().ok()?;
    Some(u64::from_ne_bytes(bytes))
}

/// Whether some byte of `w` is 0 (the classic bit trick: exact, no false positives).
#[inline(always)]
fn has_zero_byte(w: u64) -> bool {
    const LOW: u64 = 0x0101_0101_0101_0101;
    const HIGH: u64 = 0x8080_8080_8080_8080;
    w.wrapping_sub(LOW) & !w & HIGH != 0
}

/// The sum of the 8 bytes of `w`.
#[inline(always)]
fn byte_sum(w: u64) -> u64 {
    const EVEN: u64 = 0x00ff_00ff_00ff_00ff;
    let pairs = (w & EVEN) + ((w >> 8) & EVEN);
    pairs.wrapping_mul(0x0001_0001_0001_0001) >> 48
}

/// Reusable buffers for [`raw_mask_fractions_with`].
#[derive(Debug, Default, Clone)]
pub struct RawMaskScratch {
    row: Vec<u8>,
    regions: SkyRegions,
}

fn find(runs: &mut [SkyRun], mut i: u32) -> u32 {
    while runs[i as usize].parent != i {
        let p = runs[i as usize].parent;
        runs[i as usize].parent = runs[p as usize].parent;
        i = p;
    }
    i
}

fn union(runs: &mut [SkyRun], a: u32, b: u32) {
    let (ra, rb) = (find(runs, a), find(runs, b));
    if ra == rb {
        return;
    }
    let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
    runs[hi as usize].parent = lo;
    let (count, top) = (runs[hi as usize].count, runs[hi as usize].top);
    runs[lo as usize].count += count;
    runs[lo as usize].top |= top;
}

/// GVI and SOI of the undistorted image that `coverage` describes, taken on the raw frame
/// `raw` without resampling it: each raw pixel is classified by the rules of
/// [`mask_fractions`] and counts as many output pixels as it is the nearest raw pixel of;
/// the sky is the sky-coloured raw pixels inside the output in regions (joined across gaps up
/// to [`SkyParams::gap_px`], the rule of [`mask_fractions`]) on the raw grid that reach the
/// output's top row. Equal to the fractions of the nearest-neighbour undistorted image up to
/// that connectivity being taken on the raw grid; within 0.5 pp of the bilinear
/// full-resolution result on real photographs and on a synthetic conductor-crossed sky
/// (`tests/composed_parity.rs`).
pub fn raw_mask_fractions_with(
    raw: RgbRef<'_>,
    coverage: &Coverage,
    sky: &SkyParams,
    scratch: &mut RawMaskScratch,
) -> Result<MaskFractions, MaskError> {
    let (w, h) = (raw.width as usize, raw.height as usize);
    if coverage.raw_size() != (raw.width, raw.height) {
        return Err(MaskError::Size {
            frame: [raw.width, raw.height],
            coverage: [coverage.raw_size().0, coverage.raw_size().1],
        });
    }
    let (ow, oh) = coverage.out_size();
    let n = (u64::from(ow) * u64::from(oh)).max(1);
    let cells = coverage.cells();
    let row = &mut scratch.row;
    row.clear();
    row.resize(w, 0);
    scratch.regions.reset(w, sky.gap_px);
    let kernel = ClassifyKernel::detect();
    let mut green = 0u64;
    for y in 0..h {
        // Only the columns the output sees: outside them every cell is 0 (neither green
        // nor sky), so those pixels are not classified, their row bytes just cleared.
        let span = coverage.row_span(y as u32);
        let (x0, x1) = (span.start, span.end.max(span.start));
        let px = &raw.pixels[(y * w + x0) * 3..(y * w + x1) * 3];
        let cl = &cells[y * w + x0..y * w + x1];
        row[..x0].fill(0);
        row[x1..].fill(0);
        green += u64::from(kernel.classify_row(px, cl, sky, &mut row[x0..x1]));
        scratch.regions.add_row(row);
    }
    let sky_count = scratch.regions.sky_count();
    Ok(MaskFractions {
        gvi: (green as f64 / n as f64) as f32,
        soi: (sky_count as f64 / n as f64) as f32,
    })
}

/// Errors of the masks taken on a raw frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MaskError {
    /// The frame is not the size the coverage was built for.
    #[error("frame is {frame:?} pixels, the masks' coverage map was built for {coverage:?}")]
    Size {
        /// The frame's `[w, h]`.
        frame: [u32; 2],
        /// The coverage's raw `[w, h]`.
        coverage: [u32; 2],
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether a pixel has sky colour (before the top-edge connectivity rule).
    fn is_sky_colour(r: u8, g: u8, b: u8, p: &SkyParams) -> bool {
        let hi = r.max(g).max(b);
        let lo = r.min(g).min(b);
        if hi < p.min_brightness {
            return false;
        }
        let bluish = b >= g && g >= r.saturating_sub(10) && b > r;
        bluish || hi - lo <= p.max_grey_saturation
    }

    #[test]
    fn word_helpers_agree_with_the_bytes() {
        let mut state = 0x1234_5678_9abc_def1u64;
        for i in 0..20_000 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            // Every third word with zero bytes punched in.
            let w = if i % 3 == 0 {
                state & !(0xffu64 << (8 * (state >> 61)))
            } else {
                state
            };
            let bytes = w.to_ne_bytes();
            assert_eq!(has_zero_byte(w), bytes.contains(&0), "{w:#x}");
            let sum: u64 = bytes.iter().map(|&b| u64::from(b)).sum();
            assert_eq!(byte_sum(w), sum, "{w:#x}");
        }
    }

    /// Every build of the branch-free row classification against the rules as written
    /// ([`is_vegetation`], [`is_sky_colour`]): random colours, colours at the thresholds,
    /// random cells (inside or not, any count), rows not a multiple of any vector width.
    #[test]
    fn every_classify_kernel_matches_the_rules() {
        let mut kernels = vec![ClassifyKernel::Portable];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            kernels.push(ClassifyKernel::Avx2);
        } else {
            eprintln!("no AVX2 on this CPU: the AVX2 classification is not exercised");
        }
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let edges = [0u8, 1, 9, 10, 11, 29, 30, 31, 129, 130, 131, 200, 254, 255];
        for (round, params) in [
            SkyParams::default(),
            SkyParams {
                min_brightness: 0,
                max_grey_saturation: 0,
                gap_px: None,
            },
            SkyParams {
                min_brightness: 255,
                max_grey_saturation: 255,
                gap_px: Some(2),
            },
        ]
        .iter()
        .enumerate()
        {
            for width in [1usize, 7, 31, 33, 64, 1000, 1921] {
                let mut px = vec![0u8; width * 3];
                let mut cells = vec![0u8; width];
                for i in 0..px.len() {
                    let r = next();
                    px[i] = if (r >> 60) < 6 {
                        edges[(r as usize >> 8) % edges.len()]
                    } else {
                        (r >> 24) as u8
                    };
                    if i % 3 == 2 && round == 0 && (r >> 40) % 4 == 0 {
                        // Equal channels: the comparisons' ties.
                        px[i - 1] = px[i - 2];
                    }
                }
                for c in cells.iter_mut() {
                    *c = (next() >> 32) as u8;
                }
                let mut want_row = vec![0u8; width];
                let mut want_green = 0u32;
                for ((q, &c), r) in px.chunks_exact(3).zip(&cells).zip(want_row.iter_mut()) {
                    if is_vegetation(q[0], q[1], q[2]) {
                        want_green += u32::from(c & COUNT_MASK);
                    }
                    let sky = is_sky_colour(q[0], q[1], q[2], params) && c & INSIDE != 0;
                    *r = if sky { c } else { 0 };
                }
                for k in &kernels {
                    let mut row = vec![0xaau8; width];
                    let green = k.classify_row(&px, &cells, params, &mut row);
                    assert_eq!(
                        green, want_green,
                        "{k:?} green, width {width}, round {round}"
                    );
                    assert!(
                        row == want_row,
                        "{k:?} sky row, width {width}, round {round}"
                    );
                }
            }
        }
    }

    #[test]
    fn vegetation_rule_of_s0() {
        assert!(is_vegetation(40, 120, 30));
        assert!(!is_vegetation(120, 120, 30)); // G−R = 0
        assert!(!is_vegetation(40, 120, 200)); // G−B < 0
        assert!(!is_vegetation(200, 100, 50));
    }

    #[test]
    fn sky_on_top_vegetation_below() {
        // Top third blue sky, middle grey building, bottom third grass; a white helmet in the
        // grass must not count as sky.
        let img = image::RgbImage::from_fn(30, 30, |x, y| match y {
            0..10 => image::Rgb([120, 170, 230]),
            10..20 => image::Rgb([90, 90, 90]),
            _ if x < 3 && y > 25 => image::Rgb([250, 250, 250]),
            _ => image::Rgb([60, 140, 50]),
        });
        let f = mask_fractions(&img, &SkyParams::default());
        assert!((f.soi - 1.0 / 3.0).abs() < 1e-6, "{f:?}");
        assert!((f.gvi - (300.0 - 12.0) / 900.0).abs() < 1e-6, "{f:?}");
        let mut m = Vec::new();
        assert!((vegetation_mask_into(&img, &mut m) - f.gvi).abs() < 1e-6);
    }

    #[test]
    fn thin_structures_do_not_cut_the_sky_off_the_top() {
        // Sky above row 20 crossed by a 2-px dark horizontal wire at rows 5–6 and a 1-px
        // diagonal wire; a sky-coloured patch below a 3-px band of ground (rows 20–22) and a
        // helmet deep in the ground.
        let img = image::RgbImage::from_fn(40, 40, |x, y| match (x, y) {
            (_, 5..7) => image::Rgb([60, 62, 66]),
            _ if y < 20 && x == y + 3 => image::Rgb([60, 62, 66]),
            (_, 0..20) => image::Rgb([120, 170, 230]),
            (10..20, 23..26) => image::Rgb([240, 240, 240]),
            (30..33, 35..38) => image::Rgb([250, 250, 250]),
            _ => image::Rgb([90, 85, 80]),
        });
        let sky_px = |gap: Option<u8>| {
            let p = SkyParams {
                gap_px: gap,
                ..SkyParams::default()
            };
            (mask_fractions(&img, &p).soi * 1600.0).round() as u32
        };
        // The sky is 40 × 18 rows minus the diagonal's pixel in each of them.
        let sky = 40 * 18 - 18;
        // 4-connectivity (the default) and 8-connectivity: the 2-px wire cuts the sky below
        // it off (above it, both sides of the diagonal touch the top).
        assert_eq!(sky_px(None), 40 * 5 - 5);
        assert_eq!(sky_px(Some(0)), 40 * 5 - 5);
        // Gap 2: the wire is bridged, the 3-px ground band is not.
        assert_eq!(sky_px(Some(2)), sky);
        // Gap 3: the patch under the ground band joins (why the gap stays small).
        assert_eq!(sky_px(Some(3)), sky + 30);
        let gap2 = SkyParams {
            gap_px: Some(2),
            ..SkyParams::default()
        };
        assert_eq!(gap2.at_scale(0.25).gap_px, Some(0));
        assert_eq!(SkyParams::default().at_scale(0.25).gap_px, None);
    }

    #[test]
    fn a_gap_lets_the_sky_leak_into_sky_coloured_ground_behind_a_thin_line() {
        // Sky in rows 0–9, a 2-px dark line (a roof-edge shadow, a fence rail), then ground
        // of which 45 % passes the sky colour test (overcast gravel, galvanised steel). The
        // review's case: why the gap is opt-in.
        let img = image::RgbImage::from_fn(60, 40, |x, y| match y {
            0..10 => image::Rgb([200, 205, 210]),
            10..12 => image::Rgb([40, 40, 40]),
            _ if (x * 7 + y * 13) % 20 < 9 => image::Rgb([190, 190, 190]),
            _ => image::Rgb([90, 90, 90]),
        });
        let soi = |gap| {
            let p = SkyParams {
                gap_px: gap,
                ..SkyParams::default()
            };
            mask_fractions(&img, &p).soi
        };
        assert!((soi(None) - 10.0 / 40.0).abs() < 1e-9, "{}", soi(None));
        assert!(soi(Some(2)) > 0.35, "gap 2 reads {}", soi(Some(2)));
    }

    #[test]
    fn raw_masks_through_the_identity_coverage_equal_the_image_masks() {
        // Sky in two bays split by a grey mast, one bay closed at the top (not sky), a white
        // helmet in the grass, sky-coloured pixels in a diagonal staircase (4-connectivity).
        let img = image::RgbImage::from_fn(40, 30, |x, y| match (x, y) {
            (20..22, _) => image::Rgb([90, 90, 90]),
            (30..40, 0..2) => image::Rgb([90, 90, 90]),
            (_, 0..10) => image::Rgb([120, 170, 230]),
            (0..3, 26..) => image::Rgb([250, 250, 250]),
            _ if x == y => image::Rgb([250, 250, 250]),
            _ => image::Rgb([60, 140, 50]),
        });
        let want = mask_fractions(&img, &SkyParams::default());
        let coverage = Coverage::identity((40, 30)).expect("coverage");
        let got = raw_mask_fractions_with(
            RgbRef::new(img.as_raw(), 40, 30).expect("rgb"),
            &coverage,
            &SkyParams::default(),
            &mut RawMaskScratch::default(),
        )
        .expect("masks");
        assert_eq!(got, want);
        assert!(want.soi > 0.1 && want.gvi > 0.3, "{want:?}");
        let small = Coverage::identity((4, 3)).expect("coverage");
        let e = raw_mask_fractions_with(
            RgbRef::new(img.as_raw(), 40, 30).expect("rgb"),
            &small,
            &SkyParams::default(),
            &mut RawMaskScratch::default(),
        );
        assert!(matches!(e, Err(MaskError::Size { .. })), "{e:?}");
    }
}
