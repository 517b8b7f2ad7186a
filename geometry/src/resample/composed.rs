//! Composed maps: raw, distorted frame → any undistorted output (the detector's letterbox of
//! the whole frame or of a tile, a reduced image for the masks) in one pass over the raw
//! pixels, with area averaging when the output is smaller. No undistorted full frame.
//!
//! Both maps start from the raw frame box-reduced by an integer factor `f` (exact means of
//! `f × f` blocks, [`super::reduce`]), made once per frame and factor however many outputs
//! use it ([`RawFrame`] keeps the reductions). Then:
//!
//! - [`AreaMap`] (the detector's input): per output pixel a fixed-point tap set over a small
//!   block of the reduced frame, made by folding the two-step path into it: PIL's triangle
//!   taps of the output pixel over the undistorted image, each tap's bilinear read of the raw
//!   frame moved onto the reduced frame. `f = ⌊footprint / 2⌋` (footprint = the fewest raw
//!   pixels an output pixel covers, see [`area_factor_for`]); for a k1 = −0.29 lens at 1080p
//!   that is 1 (corners cover ≈ 2.9 raw px), i.e. the two-step path exactly, 14 × 12 taps.
//! - [`ComposedMap`] (the masks image): one bilinear remap (the SSE2 kernel) of the reduced
//!   frame, `f = ⌊footprint⌋`: cheaper, but its blur varies with the sub-pixel phase.
//!
//! Chosen by measurement (`edge/tests/composed_parity.rs`, real photos, also distorted
//! through a k1 = −0.29 lens; YOLOX-Nano through ONNX Runtime): with [`ComposedMap`] for
//! the detector (box 4 + bilinear) scores moved by up to 0.033 and low-score detections
//! came and went, failing the ±0.01 parity; [`AreaMap`] gives worst IoU 0.9987 and worst
//! score difference 0.0016 against the two-step path over 36 detections. Each pixel keeps only
//! the rectangle of its non-zero weights (widened to whole quads of taps), summed four
//! taps per `vpmaddwd` in AVX2, the same bytes as the scalar sum; geometry/BENCHMARKS.md
//! has the cost. The masks'
//! fractions are means over the image, and the bilinear map keeps them within 0.5 pp.

use nalgebra::Point2;

use super::area::Kernels;
use super::reduce::{box_reduce_rgb8, reduced_size, ReduceScratch, MAX_FACTOR};
use super::remap::{remap_rgb8, UndistortMap};
use super::{ResampleError, RgbRef};

/// One output's composed map: the box-reduction factor of the raw frame and the bilinear
/// map from the reduced raw frame to the output.
#[derive(Debug, Clone, PartialEq)]
pub struct ComposedMap {
    factor: u32,
    raw_size: (u32, u32),
    map: UndistortMap,
}

/// Distances, in raw pixels, between the raw positions of neighbouring output pixel centres
/// (along x and along y) over a 17 × 17 grid of the output, sorted.
fn footprints_px(out_size: (u32, u32), raw_of: impl Fn(f64, f64) -> Point2<f64>) -> Vec<f64> {
    const N: u32 = 17;
    let (w, h) = (f64::from(out_size.0), f64::from(out_size.1));
    let mut all = Vec::with_capacity((2 * N * N) as usize);
    for gy in 0..N {
        for gx in 0..N {
            let u = (w - 1.0) * f64::from(gx) / f64::from(N - 1);
            let v = (h - 1.0) * f64::from(gy) / f64::from(N - 1);
            let p = raw_of(u, v);
            all.push((raw_of(u + 1.0, v) - p).norm());
            all.push((raw_of(u, v + 1.0) - p).norm());
        }
    }
    all.retain(|d| d.is_finite());
    all.sort_by(f64::total_cmp);
    all
}

/// How many raw pixels an output pixel covers where it covers the fewest (see
/// [`footprints_px`]); 1 when nothing is finite.
pub fn min_footprint_px(out_size: (u32, u32), raw_of: impl Fn(f64, f64) -> Point2<f64>) -> f64 {
    footprints_px(out_size, raw_of)
        .first()
        .copied()
        .unwrap_or(1.0)
}

/// The box-reduction factor for an output whose pixels cover at least `footprint_px` raw
/// pixels: the largest integer not above it, 1 to [`MAX_FACTOR`].
pub fn factor_for(footprint_px: f64) -> u32 {
    // A hair of slack so an exact 4.0 (1920 → 480) is 4, not 3.
    ((footprint_px + 1e-6).floor() as u32).clamp(1, MAX_FACTOR)
}

impl ComposedMap {
    /// The map for an `out_size` output of a `raw_size` frame, `raw_of(u, v)` giving the raw
    /// pixel (centres at integers, OpenCV's convention) seen at the centre of output pixel
    /// `(u, v)`; the reduction factor from [`min_footprint_px`] and [`factor_for`].
    pub fn new(
        raw_size: (u32, u32),
        out_size: (u32, u32),
        raw_of: impl Fn(f64, f64) -> Point2<f64>,
    ) -> Result<Self, ResampleError> {
        let factor = factor_for(min_footprint_px(out_size, &raw_of));
        Self::with_factor(raw_size, out_size, factor, raw_of)
    }

    /// [`ComposedMap::new`] with the reduction factor given (1 = bilinear from the raw frame).
    pub fn with_factor(
        raw_size: (u32, u32),
        out_size: (u32, u32),
        factor: u32,
        raw_of: impl Fn(f64, f64) -> Point2<f64>,
    ) -> Result<Self, ResampleError> {
        if factor == 0 || factor > MAX_FACTOR || raw_size.0 == 0 || raw_size.1 == 0 {
            return Err(ResampleError::ImageSize {
                width: raw_size.0,
                height: raw_size.1,
            });
        }
        let (rw, rh) = reduced_size(raw_size.0, raw_size.1, factor);
        let f = f64::from(factor);
        // Reduced pixel j averages raw pixels j·f .. j·f + f − 1: its centre is j·f + (f−1)/2.
        let half = (f - 1.0) / 2.0;
        // Within a pixel of the edge, sample the edge (as a resize renormalises its taps at
        // the image border); farther out the remap reads 0, as `cv2.remap` would.
        let clamp = |x: f64, n: u32| {
            let last = f64::from(n) - 1.0;
            if (-1.0..=last + 1.0).contains(&x) {
                x.clamp(0.0, last)
            } else {
                x
            }
        };
        let map = UndistortMap::from_fn(rw, rh, out_size, |u, v| {
            let p = raw_of(u, v);
            Point2::new(clamp((p.x - half) / f, rw), clamp((p.y - half) / f, rh))
        })?;
        Ok(Self {
            factor,
            raw_size,
            map,
        })
    }

    /// The box-reduction factor of the raw frame.
    pub fn factor(&self) -> u32 {
        self.factor
    }

    /// Size `(w, h)` of the raw frames the map reads.
    pub fn raw_size(&self) -> (u32, u32) {
        self.raw_size
    }

    /// Size `(w, h)` of the output.
    pub fn out_size(&self) -> (u32, u32) {
        self.map.dst_size()
    }

    /// Resamples `frame` into `dst` (`out_size` RGB8, interleaved).
    pub fn apply(&self, frame: &mut RawFrame<'_>, dst: &mut [u8]) -> Result<(), ResampleError> {
        let raw = frame.raw();
        if (raw.width, raw.height) != self.raw_size {
            return Err(ResampleError::BufferSize {
                which: "source",
                actual: raw.pixels.len(),
                expected: self.raw_size.0 as usize * self.raw_size.1 as usize * 3,
                width: self.raw_size.0,
                height: self.raw_size.1,
                channels: 3,
            });
        }
        let reduced = frame.reduced(self.factor)?;
        remap_rgb8(&self.map, reduced.pixels, dst)
    }
}

/// One box reduction of the current frame.
#[derive(Debug, Clone, Default)]
struct Level {
    factor: u32,
    pixels: Vec<u8>,
    /// Computed for the current frame.
    fresh: bool,
}

/// The buffers of a frame's box reductions, kept between frames (one per factor in use).
#[derive(Debug, Clone, Default)]
pub struct Reductions {
    levels: Vec<Level>,
    scratch: ReduceScratch,
}

/// A raw RGB8 frame with its box reductions, each computed at most once for this frame,
/// when a map first asks for its factor.
#[derive(Debug)]
pub struct RawFrame<'a> {
    raw: RgbRef<'a>,
    cache: &'a mut Reductions,
}

impl<'a> RawFrame<'a> {
    /// A new frame: the reductions in `cache` are from the previous frame and are redone on
    /// demand (their buffers are reused).
    pub fn new(raw: RgbRef<'a>, cache: &'a mut Reductions) -> Self {
        for level in &mut cache.levels {
            level.fresh = false;
        }
        Self { raw, cache }
    }

    /// The raw frame.
    pub fn raw(&self) -> RgbRef<'a> {
        self.raw
    }

    /// The frame box-reduced by `factor` (1 = the raw frame itself).
    pub fn reduced(&mut self, factor: u32) -> Result<RgbRef<'_>, ResampleError> {
        if factor == 1 {
            return Ok(self.raw);
        }
        let (w, h) = reduced_size(self.raw.width, self.raw.height, factor);
        let i = match self.cache.levels.iter().position(|l| l.factor == factor) {
            Some(i) => i,
            None => {
                self.cache.levels.push(Level {
                    factor,
                    ..Level::default()
                });
                self.cache.levels.len() - 1
            }
        };
        let Reductions { levels, scratch } = &mut *self.cache;
        let level = &mut levels[i];
        if !level.fresh {
            box_reduce_rgb8(self.raw, factor, scratch, &mut level.pixels)?;
            level.fresh = true;
        }
        RgbRef::new(&level.pixels, w, h)
    }
}

/// Writes interleaved RGB8 `rgb` (`width` pixels per row) into the f32 planes of `target`
/// (`byte as f32 * norm`, the same value the letterbox's resize writes).
pub fn rgb8_into_planes(rgb: &[u8], width: usize, target: super::area::PlaneTarget<'_>) {
    let super::area::PlaneTarget {
        planes,
        plane_w,
        offset_px: [ox, oy],
        norm,
    } = target;
    let [r, g, b] = planes;
    if width == 0 {
        return;
    }
    for (y, row) in rgb.chunks_exact(width * 3).enumerate() {
        let at = (y + oy) * plane_w + ox;
        let (Some(r), Some(g), Some(b)) = (
            r.get_mut(at..at + width),
            g.get_mut(at..at + width),
            b.get_mut(at..at + width),
        ) else {
            return;
        };
        for (((p, r), g), b) in row.chunks_exact(3).zip(r).zip(g).zip(b) {
            *r = f32::from(p[0]) * norm;
            *g = f32::from(p[1]) * norm;
            *b = f32::from(p[2]) * norm;
        }
    }
}

/// PIL's `precompute_coeffs` for the triangle filter (what the two-step letterbox uses), in
/// f64: per output sample the first source index and the normalised weights.
fn pil_triangle_taps(src: u32, dst: u32) -> Vec<(usize, Vec<f64>)> {
    let scale = f64::from(src) / f64::from(dst);
    let support = scale.max(1.0);
    (0..dst)
        .map(|i| {
            let centre = (f64::from(i) + 0.5) * scale;
            let lo = (centre - support + 0.5).floor().max(0.0) as usize;
            let hi = ((centre + support + 0.5).floor() as usize).min(src as usize);
            let mut w: Vec<f64> = (lo..hi.max(lo + 1))
                .map(|k| (1.0 - ((k as f64 - centre + 0.5) / support).abs()).max(0.0))
                .collect();
            let sum: f64 = w.iter().sum();
            if sum > 0.0 {
                w.iter_mut().for_each(|v| *v /= sum);
            } else {
                w[0] = 1.0;
            }
            (lo.min(src as usize - 1), w)
        })
        .collect()
}

/// The box-reduction factor for an [`AreaMap`] whose output pixels cover at least
/// `footprint_px` raw pixels ([`min_footprint_px`]): at least two reduced pixels per output
/// pixel remain everywhere. Measured on the parity test (YOLOX-Nano, real photos through a
/// k1 = −0.29 lens): a factor near the footprint moved scores by 0.02, a factor near half
/// the *median* footprint (2 at 1080p) still let a detection at score 0.313 (threshold 0.3)
/// appear; half the smallest footprint gives 1 for that lens at 1080p, i.e. the two-step
/// path folded exactly into one tap set.
pub fn area_factor_for(footprint_px: f64) -> u32 {
    factor_for(footprint_px / 2.0)
}

/// Fixed-point precision of [`AreaMap`] weights: each output pixel's sum to `1 << 14`.
const AREA_WEIGHT_BITS: u32 = 14;

/// A composed map with a full tap set per output pixel: the two-step path (bilinear
/// undistortion, then PIL's triangle resize) folded into one weighted sum over a `kx × ky`
/// block of the raw frame box-reduced by `factor`.
///
/// Built by splatting: each triangle tap of an output pixel is an undistorted pixel, which
/// the two-step path would have read bilinearly from the raw frame; here its bilinear
/// weights land on the reduced frame's pixels instead. With `factor` 1 this is the two-step
/// path exactly (up to the 14-bit weights); a larger factor trades a little extra blur
/// (the box) for fewer taps.
#[derive(Debug, Clone, PartialEq)]
pub struct AreaMap {
    factor: u32,
    raw_size: (u32, u32),
    out_size: (u32, u32),
    reduced_size: (u32, u32),
    kx: usize,
    ky: usize,
    /// Per output pixel: its trimmed block (see [`TapBlock`]).
    blocks: Vec<TapBlock>,
    /// All pixels' weights, each pixel's `rows × 4·quads` row by row.
    weights: Vec<i16>,
    /// One past the last byte of the reduced frame any non-zero weight reads.
    reads_to: usize,
}

/// One output pixel's taps: the smallest rectangle of the reduced frame holding its
/// non-zero weights, widened to a multiple of four taps (zero weights) for the AVX2 quads.
/// Dropping zero weights leaves every sum as it was; the blocks cover on average ≈ 0.6 of
/// the largest one at 1080p (the footprint shrinks towards the image centre).
#[derive(Debug, Clone, Copy, PartialEq)]
struct TapBlock {
    /// Reduced-frame pixel index of the rectangle's top-left tap.
    start: u32,
    /// Index of its first weight in [`AreaMap::weights`].
    weights_at: u32,
    /// Rows of taps.
    rows: u16,
    /// Taps per row / 4.
    quads: u16,
}

impl AreaMap {
    /// The map from raw frames of `raw_size` to the `out_size` resize of a `region_size`
    /// region of the undistorted image; `raw_of(x, y)` is the raw pixel (centres at
    /// integers) of the region's undistorted pixel `(x, y)`.
    pub fn new(
        raw_size: (u32, u32),
        region_size: (u32, u32),
        out_size: (u32, u32),
        factor: u32,
        raw_of: impl Fn(f64, f64) -> Point2<f64>,
    ) -> Result<Self, ResampleError> {
        for (width, height) in [raw_size, region_size, out_size] {
            if width == 0 || height == 0 || u64::from(width) * u64::from(height) >= 1 << 31 {
                return Err(ResampleError::ImageSize { width, height });
            }
        }
        if factor == 0 || factor > MAX_FACTOR {
            return Err(ResampleError::ImageSize {
                width: raw_size.0,
                height: raw_size.1,
            });
        }
        let (rw, rh) = reduced_size(raw_size.0, raw_size.1, factor);
        let f = f64::from(factor);
        let half = (f - 1.0) / 2.0;
        let xt = pil_triangle_taps(region_size.0, out_size.0);
        let yt = pil_triangle_taps(region_size.1, out_size.1);
        // Reduced-frame position of every undistorted pixel of the region (computed once).
        let (gw, gh) = (region_size.0 as usize, region_size.1 as usize);
        let mut pos = Vec::with_capacity(gw * gh);
        for y in 0..gh {
            for x in 0..gw {
                let p = raw_of(x as f64, y as f64);
                let q = [
                    ((p.x - half) / f).clamp(0.0, f64::from(rw - 1)),
                    ((p.y - half) / f).clamp(0.0, f64::from(rh - 1)),
                ];
                pos.push([q[0] as f32, q[1] as f32]);
            }
        }
        // Bilinear top-left tap of a position (the last pixel splits towards its left).
        let tap = |v: f32, n: u32| -> (usize, f64) {
            let x0 = (v.floor() as usize).min(n.saturating_sub(2) as usize);
            (x0, (f64::from(v) - x0 as f64).clamp(0.0, 1.0))
        };
        // Pass 1: the block size every output pixel fits in.
        let (mut kx, mut ky) = (1usize, 1usize);
        let bounds = |u: usize, v: usize| {
            let (x0, xw) = (&xt[u].0, &xt[u].1);
            let (y0, yw) = (&yt[v].0, &yt[v].1);
            let (mut lx, mut ly, mut hx, mut hy) = (usize::MAX, usize::MAX, 0, 0);
            for b in 0..yw.len() {
                for a in 0..xw.len() {
                    let q = pos[(y0 + b).min(gh - 1) * gw + (x0 + a).min(gw - 1)];
                    let (tx, _) = tap(q[0], rw);
                    let (ty, _) = tap(q[1], rh);
                    lx = lx.min(tx);
                    ly = ly.min(ty);
                    hx = hx.max(tx + 1);
                    hy = hy.max(ty + 1);
                }
            }
            (lx, ly, hx.min(rw as usize - 1), hy.min(rh as usize - 1))
        };
        let (ow, oh) = (out_size.0 as usize, out_size.1 as usize);
        for v in 0..oh {
            for u in 0..ow {
                let (lx, ly, hx, hy) = bounds(u, v);
                kx = kx.max(hx - lx + 1);
                ky = ky.max(hy - ly + 1);
            }
        }
        kx = kx.min(rw as usize);
        ky = ky.min(rh as usize);
        // Pass 2: the weights, splatted into each pixel's block, quantised, then trimmed to
        // the non-zero rectangle (widened to whole quads).
        let mut blocks = Vec::with_capacity(ow * oh);
        let mut weights = Vec::new();
        let mut block = vec![0f64; kx * ky];
        let mut quantised = vec![0i16; kx * ky];
        let mut reads_to = 0usize;
        for (v, (y0, yw)) in yt.iter().enumerate() {
            for (u, (x0, xw)) in xt.iter().enumerate() {
                let (lx, ly, _, _) = bounds(u, v);
                let bx = lx.min(rw as usize - kx);
                let by = ly.min(rh as usize - ky);
                block.fill(0.0);
                let (x0, y0) = (*x0, *y0);
                for (b, &wy) in yw.iter().enumerate() {
                    for (a, &wx) in xw.iter().enumerate() {
                        let q = pos[(y0 + b).min(gh - 1) * gw + (x0 + a).min(gw - 1)];
                        let (tx, fx) = tap(q[0], rw);
                        let (ty, fy) = tap(q[1], rh);
                        let w = wx * wy;
                        let (cx, cy) = (tx - bx, ty - by);
                        let at = |x: usize, y: usize| y * kx + x;
                        block[at(cx, cy)] += w * (1.0 - fx) * (1.0 - fy);
                        if cx + 1 < kx {
                            block[at(cx + 1, cy)] += w * fx * (1.0 - fy);
                        }
                        if cy + 1 < ky {
                            block[at(cx, cy + 1)] += w * (1.0 - fx) * fy;
                            if cx + 1 < kx {
                                block[at(cx + 1, cy + 1)] += w * fx * fy;
                            }
                        }
                    }
                }
                quantise_weights(&block, &mut quantised);
                // The non-zero rectangle, in block coordinates.
                let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (kx, 0, ky, 0);
                for (i, _) in quantised.iter().enumerate().filter(|(_, &w)| w != 0) {
                    x_lo = x_lo.min(i % kx);
                    x_hi = x_hi.max(i % kx + 1);
                    y_lo = y_lo.min(i / kx);
                    y_hi = y_hi.max(i / kx + 1);
                }
                if x_lo >= x_hi {
                    (x_lo, x_hi, y_lo, y_hi) = (0, 1, 0, 1);
                }
                let quads = (x_hi - x_lo).div_ceil(4);
                let width = 4 * quads;
                // Frame column of the widened rectangle: to the right of the non-zero taps,
                // or ending at the frame's right edge when that is nearer.
                let col = (bx + x_lo).min((rw as usize).saturating_sub(width));
                let rows = y_hi - y_lo;
                let row0 = by + y_lo;
                let too_big = || ResampleError::ImageSize {
                    width: out_size.0,
                    height: out_size.1,
                };
                blocks.push(TapBlock {
                    start: (row0 * rw as usize + col) as u32,
                    weights_at: u32::try_from(weights.len()).map_err(|_| too_big())?,
                    rows: u16::try_from(rows).map_err(|_| too_big())?,
                    quads: u16::try_from(quads).map_err(|_| too_big())?,
                });
                for y in y_lo..y_hi {
                    for c in col..col + width {
                        let w = if (bx..bx + kx).contains(&c) {
                            quantised[y * kx + (c - bx)]
                        } else {
                            0
                        };
                        if w != 0 {
                            reads_to = reads_to.max(((by + y) * rw as usize + c) * 3 + 3);
                        }
                        weights.push(w);
                    }
                }
            }
        }
        Ok(Self {
            factor,
            raw_size,
            out_size,
            reduced_size: (rw, rh),
            kx,
            ky,
            blocks,
            weights,
            reads_to,
        })
    }

    /// The box-reduction factor of the raw frame.
    pub fn factor(&self) -> u32 {
        self.factor
    }

    /// Size `(w, h)` of the output.
    pub fn out_size(&self) -> (u32, u32) {
        self.out_size
    }

    /// Taps per output pixel `(kx, ky)` (a block of the reduced frame).
    pub fn block(&self) -> (usize, usize) {
        (self.kx, self.ky)
    }

    /// Resamples `frame` into `dst` (`out_size` RGB8, interleaved): per output pixel the
    /// rounded weighted sum of its block, per channel (AVX2 where the CPU has it).
    pub fn apply(&self, frame: &mut RawFrame<'_>, dst: &mut [u8]) -> Result<(), ResampleError> {
        self.apply_with(Kernels::Auto, frame, dst)
    }

    /// [`AreaMap::apply`] with the kernels chosen (all give the same bytes: the sums are
    /// exact in i32 whatever their order).
    pub fn apply_with(
        &self,
        kernels: Kernels,
        frame: &mut RawFrame<'_>,
        dst: &mut [u8],
    ) -> Result<(), ResampleError> {
        let raw = frame.raw();
        let expected = self.out_size.0 as usize * self.out_size.1 as usize * 3;
        if (raw.width, raw.height) != self.raw_size || dst.len() != expected {
            return Err(ResampleError::BufferSize {
                which: if dst.len() != expected {
                    "destination"
                } else {
                    "source"
                },
                actual: if dst.len() != expected {
                    dst.len()
                } else {
                    raw.pixels.len()
                },
                expected: if dst.len() != expected {
                    expected
                } else {
                    self.raw_size.0 as usize * self.raw_size.1 as usize * 3
                },
                width: self.raw_size.0,
                height: self.raw_size.1,
                channels: 3,
            });
        }
        let src = frame.reduced(self.factor)?;
        let stride = self.reduced_size.0 as usize * 3;
        // Every non-zero weight reads inside the reduced frame (the builder keeps it there).
        if self.reads_to > src.pixels.len() {
            return Err(ResampleError::BufferSize {
                which: "source",
                actual: src.pixels.len(),
                expected: self.reads_to,
                width: self.reduced_size.0,
                height: self.reduced_size.1,
                channels: 3,
            });
        }
        #[cfg(target_arch = "x86_64")]
        if kernels != Kernels::Portable && Kernels::Avx2.available() {
            // SAFETY: the CPU has AVX2 (checked on this line); the kernel bounds-checks
            // every block it reads with SIMD and sends the others to the scalar sum.
            unsafe { self.apply_avx2(src.pixels, stride, dst) };
            return Ok(());
        }
        let _ = kernels;
        for (out, b) in dst.chunks_exact_mut(3).zip(&self.blocks) {
            self.pixel_scalar(src.pixels, stride, b, out);
        }
        Ok(())
    }
}

impl AreaMap {
    /// One output pixel's weighted sums, taps with weight 0 skipped (so the widening of a
    /// block never reads outside the frame): the reference the kernels match.
    #[inline]
    fn pixel_scalar(&self, src: &[u8], stride: usize, b: &TapBlock, out: &mut [u8]) {
        let width = 4 * usize::from(b.quads);
        let n = usize::from(b.rows) * width;
        let at = b.weights_at as usize;
        let mut acc = [1i32 << (AREA_WEIGHT_BITS - 1); 3];
        // Row by row (no division per tap: this is the only tap-set path on aarch64).
        for (r, row) in self.weights[at..at + n].chunks_exact(width).enumerate() {
            let base = b.start as usize * 3 + r * stride;
            for (c, &w) in row.iter().enumerate() {
                if w == 0 {
                    continue;
                }
                let p = base + c * 3;
                let w = i32::from(w);
                acc[0] += i32::from(src[p]) * w;
                acc[1] += i32::from(src[p + 1]) * w;
                acc[2] += i32::from(src[p + 2]) * w;
            }
        }
        for (o, a) in out.iter_mut().zip(acc) {
            *o = (a >> AREA_WEIGHT_BITS).clamp(0, 255) as u8;
        }
    }

    /// The weighted sums in AVX2: per block row, four taps per `vpmaddwd`. The quad's four
    /// weights are broadcast as they are stored, (w0 w1) (w2 w3) in every pair of i32 lanes,
    /// and one byte shuffle of its pixels lines up (R0 R1) (R2 R3) (G0 G1) (G2 G3) |
    /// (B0 B1) (B2 B3) (0 0) (0 0) against them: one shuffle and two loads per quad; the
    /// lane pairs are added once per pixel at the end.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn apply_avx2(&self, src: &[u8], stride: usize, dst: &mut [u8]) {
        use std::arch::x86_64::{
            _mm256_add_epi32, _mm256_broadcastsi128_si256, _mm256_castsi256_si128,
            _mm256_extracti128_si256, _mm256_madd_epi16, _mm256_set1_epi64x, _mm256_setr_epi8,
            _mm256_setzero_si256, _mm256_shuffle_epi8, _mm_add_epi32, _mm_cvtsi128_si32,
            _mm_hadd_epi32, _mm_loadu_si128, _mm_packs_epi32, _mm_packus_epi16, _mm_set1_epi32,
            _mm_setzero_si128, _mm_srai_epi32,
        };
        const Z: i8 = -128;
        #[rustfmt::skip]
        let quad_pick = _mm256_setr_epi8(
            0, Z, 3, Z, 6, Z, 9, Z, 1, Z, 4, Z, 7, Z, 10, Z,
            2, Z, 5, Z, 8, Z, 11, Z, Z, Z, Z, Z, Z, Z, Z, Z,
        );
        let round = _mm_set1_epi32(1 << (AREA_WEIGHT_BITS - 1));
        for (out, b) in dst.chunks_exact_mut(3).zip(&self.blocks) {
            let (rows, quads) = (usize::from(b.rows), usize::from(b.quads));
            let at = b.start as usize * 3;
            let w_at = b.weights_at as usize;
            // The last quad of the last row reads 16 bytes from its first tap.
            let reach = at + rows.saturating_sub(1) * stride + 12 * quads + 4;
            let Some(w) = self.weights.get(w_at..w_at + rows * 4 * quads) else {
                continue;
            };
            if quads == 0 || reach > src.len() {
                self.pixel_scalar(src, stride, b, out);
                continue;
            }
            let mut acc = _mm256_setzero_si256();
            for (r, wr) in w.chunks_exact(4 * quads).enumerate() {
                let row = at + r * stride;
                for (q, wq) in wr.chunks_exact(4).enumerate() {
                    // SAFETY: row + 12q + 16 ≤ reach ≤ src.len() (checked above).
                    let px = unsafe {
                        _mm256_broadcastsi128_si256(_mm_loadu_si128(
                            src.as_ptr().add(row + 12 * q).cast(),
                        ))
                    };
                    let weights = i64::from(wq[0] as u16)
                        | i64::from(wq[1] as u16) << 16
                        | i64::from(wq[2] as u16) << 32
                        | i64::from(wq[3] as u16) << 48;
                    acc = _mm256_add_epi32(
                        acc,
                        _mm256_madd_epi16(
                            _mm256_shuffle_epi8(px, quad_pick),
                            _mm256_set1_epi64x(weights),
                        ),
                    );
                }
            }
            // [R01 R23 G01 G23] and [B01 B23 0 0] → [R G B 0].
            let sum = _mm_add_epi32(
                _mm_hadd_epi32(
                    _mm256_castsi256_si128(acc),
                    _mm256_extracti128_si256::<1>(acc),
                ),
                round,
            );
            let v = _mm_srai_epi32::<{ AREA_WEIGHT_BITS as i32 }>(sum);
            let zero = _mm_setzero_si128();
            let px = _mm_cvtsi128_si32(_mm_packus_epi16(_mm_packs_epi32(v, zero), zero)) as u32;
            out.copy_from_slice(&px.to_le_bytes()[..3]);
        }
    }
}

/// Weights summing to 1 → i16 summing exactly to `1 << AREA_WEIGHT_BITS` (the rounding
/// remainder on the largest), so a flat image stays flat.
fn quantise_weights(block: &[f64], out: &mut [i16]) {
    let sum: f64 = block.iter().sum();
    let one = f64::from(1u32 << AREA_WEIGHT_BITS);
    let mut total = 0i32;
    for (q, &w) in out.iter_mut().zip(block) {
        *q = if sum > 0.0 {
            (w / sum * one).round() as i16
        } else {
            0
        };
        total += i32::from(*q);
    }
    let biggest = (0..block.len()).fold(0, |b, k| if block[k] > block[b] { k } else { b });
    out[biggest] = (i32::from(out[biggest]) + (1 << AREA_WEIGHT_BITS) - total) as i16;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Camera, Distortion, Intrinsics};
    use crate::undistort::{new_camera_matrix, remap_rgb8 as remap_full, UndistortLens};

    fn lens_camera() -> Camera {
        Camera::new(
            192,
            108,
            Intrinsics {
                fx: 110.0,
                fy: 110.1,
                cx: 96.1,
                cy: 53.8,
            },
            Distortion::from_array([-0.29, 0.11, 0.0012, -0.00014, -0.02]),
        )
    }

    fn smooth_image(w: u32, h: u32) -> Vec<u8> {
        (0..h)
            .flat_map(|y| {
                (0..w).flat_map(move |x| {
                    let (fx, fy) = (f64::from(x), f64::from(y));
                    [
                        (128.0 + 100.0 * (fx / 13.0).sin()) as u8,
                        (128.0 + 100.0 * (fy / 9.0).cos()) as u8,
                        ((fx + fy) * 0.6) as u8,
                    ]
                })
            })
            .collect()
    }

    #[test]
    fn identity_factor_one_is_a_plain_remap() {
        let (w, h) = (40u32, 30u32);
        let src = smooth_image(w, h);
        let map = ComposedMap::new((w, h), (w, h), Point2::new).unwrap();
        assert_eq!(map.factor(), 1);
        let mut cache = Reductions::default();
        let mut frame = RawFrame::new(RgbRef::new(&src, w, h).unwrap(), &mut cache);
        let mut out = vec![0u8; src.len()];
        map.apply(&mut frame, &mut out).unwrap();
        assert_eq!(out, src);
    }

    #[test]
    fn exact_factor_downscale_is_the_box_mean() {
        // 4:1 with pixel centres lined up: the bilinear taps land on reduced pixel centres.
        let (w, h) = (64u32, 32u32);
        let src = smooth_image(w, h);
        let map = ComposedMap::new((w, h), (16, 8), |u, v| {
            Point2::new((u + 0.5) * 4.0 - 0.5, (v + 0.5) * 4.0 - 0.5)
        })
        .unwrap();
        assert_eq!(map.factor(), 4);
        let mut cache = Reductions::default();
        let mut frame = RawFrame::new(RgbRef::new(&src, w, h).unwrap(), &mut cache);
        let mut out = vec![0u8; 16 * 8 * 3];
        map.apply(&mut frame, &mut out).unwrap();
        let mut want = Vec::new();
        box_reduce_rgb8(
            RgbRef::new(&src, w, h).unwrap(),
            4,
            &mut ReduceScratch::default(),
            &mut want,
        )
        .unwrap();
        assert_eq!(out, want);
    }

    #[test]
    fn composed_undistortion_is_close_to_remap_then_box() {
        // Undistort at full size then average 2 × 2, against the composed map to the
        // half-size undistorted image: a smooth image must agree to a few grey levels.
        let cam = lens_camera();
        let (w, h) = (cam.width, cam.height);
        let (new_k, _) = new_camera_matrix(&cam, 0.0, (w, h));
        let lens = UndistortLens::new(cam, new_k);
        let src = smooth_image(w, h);
        let full_map = UndistortMap::new(&cam, &new_k, (w, h)).unwrap();
        let mut full = vec![0u8; src.len()];
        remap_full(&full_map, &src, &mut full).unwrap();
        let mut two_step = Vec::new();
        box_reduce_rgb8(
            RgbRef::new(&full, w, h).unwrap(),
            2,
            &mut ReduceScratch::default(),
            &mut two_step,
        )
        .unwrap();
        let (ow, oh) = (w / 2, h / 2);
        let map = ComposedMap::new((w, h), (ow, oh), |u, v| {
            lens.raw_from_undistorted(Point2::new((u + 0.5) * 2.0 - 0.5, (v + 0.5) * 2.0 - 0.5))
        })
        .unwrap();
        let mut cache = Reductions::default();
        let mut frame = RawFrame::new(RgbRef::new(&src, w, h).unwrap(), &mut cache);
        let mut out = vec![0u8; (ow * oh * 3) as usize];
        map.apply(&mut frame, &mut out).unwrap();
        let diffs: Vec<i32> = out
            .iter()
            .zip(&two_step)
            .map(|(&a, &b)| (i32::from(a) - i32::from(b)).abs())
            .collect();
        let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
        assert!(mean < 3.0, "mean |composed − two-step| = {mean}");
    }

    #[test]
    fn reductions_are_redone_for_each_frame() {
        let (w, h) = (8u32, 8u32);
        let a = vec![10u8; 8 * 8 * 3];
        let b = vec![200u8; 8 * 8 * 3];
        let mut cache = Reductions::default();
        for (src, want) in [(&a, 10u8), (&b, 200u8)] {
            let mut frame = RawFrame::new(RgbRef::new(src, w, h).unwrap(), &mut cache);
            let r = frame.reduced(2).unwrap();
            assert!(r.pixels.iter().all(|&v| v == want));
            assert_eq!((r.width, r.height), (4, 4));
        }
    }

    #[test]
    fn area_map_without_distortion_is_the_pil_resize() {
        use crate::resample::area::{resize_rgb8_with, Kernels, ResizeScratch};
        let (w, h) = (97u32, 61u32);
        let src = smooth_image(w, h);
        let (ow, oh) = (40u32, 25u32);
        let mut want = Vec::new();
        let view = RgbRef::new(&src, w, h).unwrap();
        resize_rgb8_with(
            Kernels::Portable,
            view,
            ow,
            oh,
            &mut ResizeScratch::default(),
            &mut want,
        );
        let map = AreaMap::new((w, h), (w, h), (ow, oh), 1, Point2::new).unwrap();
        let mut cache = Reductions::default();
        let mut frame = RawFrame::new(view, &mut cache);
        let mut out = vec![0u8; (ow * oh * 3) as usize];
        map.apply(&mut frame, &mut out).unwrap();
        for (i, (&a, &b)) in out.iter().zip(&want).enumerate() {
            assert!(
                (i32::from(a) - i32::from(b)).abs() <= 1,
                "value {i}: {a} vs {b}"
            );
        }
        // Flat stays exactly flat, with a box reduction too.
        let flat = vec![123u8; (w * h * 3) as usize];
        let map = AreaMap::new((w, h), (w, h), (20, 12), 2, Point2::new).unwrap();
        let mut frame = RawFrame::new(RgbRef::new(&flat, w, h).unwrap(), &mut cache);
        let mut out = vec![0u8; 20 * 12 * 3];
        map.apply(&mut frame, &mut out).unwrap();
        assert!(out.iter().all(|&v| v == 123));
    }

    proptest::proptest! {
        /// The AVX2 tap-set kernel against the portable sums on random warps and sizes:
        /// block widths from 2 to ~20 (quads, a pair, an odd tap), blocks at the buffer's
        /// end (the scalar fallback), box factors 1 to 3.
        #[test]
        fn area_map_kernels_are_bit_identical(
            rw in 8u32..70, rh in 6u32..40, ow in 1u32..30, oh in 1u32..20,
            shear in -0.3f64..0.3, bend in -0.004f64..0.004, factor in 1u32..4, seed in 0u32..1000,
        ) {
            // Without AVX2, `Auto` runs the portable sums and this compares them with
            // themselves: say so (the kernel is x86 AVX2 only; aarch64 has no NEON one yet).
            if !Kernels::Avx2.available() {
                eprintln!("no AVX2 on this CPU: the AVX2 tap-set kernel is not exercised");
            }
            let (cx, cy) = (f64::from(rw) / 2.0, f64::from(rh) / 2.0);
            let map = AreaMap::new((rw, rh), (rw, rh), (ow, oh), factor, |x, y| {
                let r2 = (x - cx).powi(2) + (y - cy).powi(2);
                Point2::new(cx + (x - cx + shear * (y - cy)) * (1.0 + bend * r2), cy + (y - cy) * (1.0 + bend * r2))
            })
            .unwrap();
            let src: Vec<u8> = (0..rw * rh * 3)
                .map(|i| ((i ^ seed).wrapping_mul(2_654_435_761) >> 13) as u8)
                .collect();
            let mut cache = Reductions::default();
            let n = (ow * oh * 3) as usize;
            let (mut fast, mut portable) = (vec![1u8; n], vec![2u8; n]);
            let mut frame = RawFrame::new(RgbRef::new(&src, rw, rh).unwrap(), &mut cache);
            map.apply_with(Kernels::Auto, &mut frame, &mut fast).unwrap();
            map.apply_with(Kernels::Portable, &mut frame, &mut portable).unwrap();
            proptest::prop_assert!(fast == portable, "block {:?}", map.block());
        }
    }
}
