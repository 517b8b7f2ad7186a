//! Area-aware resize (PIL's `resize(BILINEAR)`: a triangle filter whose support widens with
//! the downscale factor, so downscaling averages instead of aliasing) of interleaved RGB8,
//! in fixed point, one output row at a time into bytes or straight into f32 planes (the
//! detector's letterbox tensor). AVX2 / AVX-512BW kernels picked at run time on x86_64, and
//! NEON kernels on aarch64 (baseline there), give the same bytes as the portable one
//! ([`Kernels`] lets tests force each).

use super::RgbRef;

/// Which kernels a resize runs (tests pin the SIMD ones to [`Kernels::Portable`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Kernels {
    /// The fastest this CPU has (x86_64: AVX-512BW, AVX2, else portable; aarch64: NEON).
    #[default]
    Auto,
    /// Plain Rust on every target.
    Portable,
    /// The AVX2 kernels (portable where the CPU lacks AVX2; see [`Kernels::available`]).
    Avx2,
}

impl Kernels {
    /// Whether this CPU runs these kernels as named (not the portable fallback).
    pub fn available(self) -> bool {
        match self {
            Kernels::Auto | Kernels::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
            #[cfg(not(target_arch = "x86_64"))]
            Kernels::Avx2 => false,
        }
    }
}

/// Fixed-point precision of the filter weights: each output sample's weights sum to `1 << 14`
/// (fits an i16, so AVX2 `vpmaddwd` can multiply-add two taps at once).
const WEIGHT_BITS: u32 = 14;
/// Fractional bits kept between the vertical and the horizontal pass: 255·2⁷ = 32640 still
/// fits the i16 intermediate that `vpmaddwd` needs.
const MID_BITS: u32 = 7;

/// Precomputed taps of a 1-D resampling filter (PIL-style bilinear: a triangle filter whose
/// support widens with the downscale factor, so downscaling averages instead of aliasing),
/// in fixed point, padded with zero weights to an even count so taps go in pairs.
#[derive(Debug, Clone, Default)]
struct Taps {
    /// First source index per output sample.
    start: Vec<u32>,
    /// Number of real (not padding) taps per output sample.
    len: Vec<u32>,
    /// Weights, `stride` per output sample (zeros after the real taps), summing to
    /// `1 << WEIGHT_BITS`.
    weights: Vec<i16>,
    /// The same weights two by two, `(w[2j] as u16) | w[2j+1] << 16`, `stride / 2` per
    /// output sample: the operand of one `vpmaddwd` broadcast.
    #[cfg(target_arch = "x86_64")]
    pairs: Vec<i32>,
    /// The pairs again four taps at a time for the 256-bit horizontal pass: pair `2q`
    /// broadcast over the low 128-bit lane, pair `2q + 1` (zero past the end) over the high
    /// one; `quads_per` per output sample.
    #[cfg(target_arch = "x86_64")]
    quads: Vec<[i32; 8]>,
    /// Quads per output sample (`stride / 2` pairs rounded up to even, halved).
    #[cfg(target_arch = "x86_64")]
    quads_per: usize,
    /// Weights per output sample: the widest support rounded up to even.
    stride: usize,
    /// The largest of `start` (bounds every read of the x86 SIMD passes).
    #[cfg(target_arch = "x86_64")]
    max_start: usize,
}

impl Taps {
    /// PIL's `precompute_coeffs` for the triangle filter, then quantised so each sample's
    /// weights sum exactly to `1 << WEIGHT_BITS` (a flat image stays flat).
    fn new(src: u32, dst: u32) -> Self {
        let scale = src as f64 / dst as f64;
        let filter_scale = scale.max(1.0);
        let support = filter_scale; // triangle support 1.0 scaled
        let max_len = (support * 2.0).ceil() as usize + 1;
        let stride = max_len.next_multiple_of(2);
        let mut start = Vec::with_capacity(dst as usize);
        let mut len = Vec::with_capacity(dst as usize);
        let mut weights = vec![0i16; dst as usize * stride];
        let mut real = vec![0f64; max_len];
        let one = (1u32 << WEIGHT_BITS) as f64;
        for i in 0..dst as usize {
            let centre = (i as f64 + 0.5) * scale;
            let lo = ((centre - support + 0.5).floor().max(0.0)) as usize;
            let hi = ((centre + support + 0.5).floor() as usize).min(src as usize);
            let n = hi.saturating_sub(lo).clamp(1, max_len);
            let mut sum = 0.0;
            for (k, wk) in real[..n].iter_mut().enumerate() {
                let x = ((lo + k) as f64 - centre + 0.5) / filter_scale;
                *wk = (1.0 - x.abs()).max(0.0);
                sum += *wk;
            }
            let w = &mut weights[i * stride..i * stride + n];
            if sum <= 0.0 {
                w[0] = 1 << WEIGHT_BITS;
            } else {
                let mut total = 0i32;
                for (q, r) in w.iter_mut().zip(&real[..n]) {
                    *q = (r / sum * one).round() as i16;
                    total += i32::from(*q);
                }
                let biggest = (0..n).fold(0, |b, k| if real[k] > real[b] { k } else { b });
                // Put the rounding remainder on the largest tap.
                let fix = (1i32 << WEIGHT_BITS) - total;
                w[biggest] = (i32::from(w[biggest]) + fix).max(0) as i16;
            }
            start.push(lo.min(src.saturating_sub(1) as usize) as u32);
            len.push(n as u32);
        }
        // The x86 kernels' operands (the NEON ones read `weights` directly).
        #[cfg(target_arch = "x86_64")]
        let (pairs, quads, quads_per) = {
            let pairs: Vec<i32> = weights
                .chunks_exact(2)
                .map(|p| i32::from(p[0] as u16) | (i32::from(p[1]) << 16))
                .collect();
            let half = stride / 2;
            let quads_per = half.div_ceil(2);
            let mut quads = Vec::with_capacity(dst as usize * quads_per);
            for sample in pairs.chunks_exact(half) {
                for q in 0..quads_per {
                    let (a, b) = (sample[2 * q], sample.get(2 * q + 1).copied().unwrap_or(0));
                    quads.push([a, a, a, a, b, b, b, b]);
                }
            }
            (pairs, quads, quads_per)
        };
        Self {
            #[cfg(target_arch = "x86_64")]
            max_start: start.iter().copied().max().unwrap_or(0) as usize,
            start,
            len,
            weights,
            #[cfg(target_arch = "x86_64")]
            pairs,
            #[cfg(target_arch = "x86_64")]
            quads,
            #[cfg(target_arch = "x86_64")]
            quads_per,
            stride,
        }
    }

    /// First source index and the `stride` (padded) weights of output sample `i`.
    fn taps(&self, i: usize) -> (usize, &[i16]) {
        (
            self.start[i] as usize,
            &self.weights[i * self.stride..(i + 1) * self.stride],
        )
    }

    /// The weight quads of output sample `i` that hold real taps (all-zero quads of the
    /// padding are skipped).
    #[cfg(target_arch = "x86_64")]
    fn quads(&self, i: usize) -> &[[i32; 8]] {
        let used = (self.len[i] as usize).div_ceil(4);
        &self.quads[i * self.quads_per..i * self.quads_per + used]
    }

    /// The weight pairs of output sample `i` that hold real taps (at most `stride / 2`).
    #[cfg(target_arch = "x86_64")]
    fn pairs(&self, i: usize) -> &[i32] {
        let (half, used) = (self.stride / 2, (self.len[i] as usize).div_ceil(2));
        &self.pairs[i * half..i * half + used]
    }
}

/// Size pairs besides the current one whose taps [`ResizeScratch`] keeps.
const RECENT_TAPS: usize = 3;

/// Reusable buffers of the fixed-point resize: taps cached for the last (source, output)
/// size pair and one row of intermediates; nothing is allocated per frame once sizes repeat.
#[derive(Debug, Clone, Default)]
pub struct ResizeScratch {
    key: Option<[u32; 4]>,
    hx: Taps,
    vy: Taps,
    /// Taps of the last few other size pairs (at most `RECENT_TAPS`, oldest first).
    recent: Vec<([u32; 4], Taps, Taps)>,
    /// Byte offsets of the source rows of one output row's (padded) vertical taps.
    row_offsets: Vec<usize>,
    /// Byte offsets of the source rows the next output row adds (prefetched).
    ahead_offsets: Vec<usize>,
    /// Vertical-pass sums of one output row over the full source width (portable path).
    acc: Vec<i32>,
    /// The vertical pass of one output row, interleaved RGB with `MID_BITS` fractional bits,
    /// followed by a zero tail so padded horizontal taps and 8-lane loads stay in bounds.
    column: Vec<i16>,
    /// One output row as three planes: R, then G, then B (`dst_w` bytes each).
    planes: Vec<u8>,
}

impl ResizeScratch {
    fn prepare(&mut self, sw: u32, sh: u32, dw: u32, dh: u32) {
        let key = [sw, sh, dw, dh];
        if self.key != Some(key) {
            // A few streams of different sizes through one detector keep their taps.
            let (hx, vy) = match self.recent.iter().position(|e| e.0 == key) {
                Some(i) => {
                    let (_, hx, vy) = self.recent.remove(i);
                    (hx, vy)
                }
                None => (Taps::new(sw, dw), Taps::new(sh, dh)),
            };
            let old = (
                std::mem::replace(&mut self.hx, hx),
                std::mem::replace(&mut self.vy, vy),
            );
            if let Some(old_key) = self.key {
                if self.recent.len() >= RECENT_TAPS {
                    self.recent.remove(0); // least recently used
                }
                self.recent.push((old_key, old.0, old.1));
            }
            self.key = Some(key);
        }
        let src_row = sw as usize * 3;
        self.acc.resize(src_row, 0);
        // The last output's padded taps (quads: up to 2 more) read up to
        // `3 * (start + stride + 2) + 2`, start < sw.
        self.column.resize(src_row + 3 * self.hx.stride + 16, 0);
        self.column[src_row..].fill(0);
        self.row_offsets.resize(self.vy.stride, 0);
        self.ahead_offsets.reserve(self.vy.stride);
        self.planes.resize(dw as usize * 3, 0);
    }
}

/// Fixed-point separable PIL-style bilinear resize of an interleaved RGB8 image, one output
/// row at a time: vertical pass first (contiguous) keeping `MID_BITS` fractional bits, then
/// the horizontal pass rounded to 8 bits; `sink` receives each output row as three byte
/// planes or has it written as f32 ([`RowSink`]). Matches PIL's `resize(BILINEAR)` to within
/// one grey level. On x86_64 with AVX2 both passes use `vpmaddwd` (two taps per
/// multiply-add; the vertical one 512 bits wide with AVX-512BW); the portable path does the
/// same integer arithmetic, so all give the same bytes.
fn resize_rows(
    kernels: Kernels,
    src: RgbRef<'_>,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    sink: impl RowSink,
) {
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = std::arch::is_x86_feature_detected!("avx2");
        let avx512 = avx2 && std::arch::is_x86_feature_detected!("avx512bw");
        if kernels == Kernels::Auto && avx512 {
            // SAFETY: the CPU supports AVX-512BW and AVX2 (checked just above).
            unsafe { resize_rows_avx512(src, dst_w, dst_h, scratch, sink) };
            return;
        }
        if matches!(kernels, Kernels::Auto | Kernels::Avx2) && avx2 {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { resize_rows_avx2(src, dst_w, dst_h, scratch, sink) };
            return;
        }
    }
    #[cfg(target_arch = "aarch64")]
    if kernels == Kernels::Auto {
        // NEON is in the aarch64 baseline: nothing to detect.
        resize_rows_with::<SIMD_NEON>(src, dst_w, dst_h, scratch, sink);
        return;
    }
    let _ = kernels;
    resize_rows_with::<SIMD_NONE>(src, dst_w, dst_h, scratch, sink)
}

/// Kernel sets of [`resize_rows_with`]: portable, AVX2, AVX2 + an AVX-512BW vertical pass.
const SIMD_NONE: u8 = 0;
/// AVX2 kernels (both passes).
#[cfg(target_arch = "x86_64")]
const SIMD_AVX2: u8 = 1;
/// The AVX-512BW vertical pass (twice the lanes of the AVX2 one), AVX2 horizontal pass.
#[cfg(target_arch = "x86_64")]
const SIMD_AVX512: u8 = 2;
/// The NEON kernels (aarch64; both passes).
#[cfg(target_arch = "aarch64")]
const SIMD_NEON: u8 = 3;

/// [`resize_rows_with`] with the AVX-512BW vertical pass, the rest as with AVX2.
///
/// # Safety
/// The CPU must support AVX-512BW and AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avx512f,avx512bw")]
unsafe fn resize_rows_avx512(
    src: RgbRef<'_>,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    sink: impl RowSink,
) {
    resize_rows_with::<SIMD_AVX512>(src, dst_w, dst_h, scratch, sink)
}

/// [`resize_rows_with`] with the AVX2 kernels, the glue compiled with AVX2 too.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn resize_rows_avx2(
    src: RgbRef<'_>,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    sink: impl RowSink,
) {
    resize_rows_with::<SIMD_AVX2>(src, dst_w, dst_h, scratch, sink)
}

/// The resize itself; `SIMD` selects the kernels (`SIMD_AVX2` only when called from
/// [`resize_rows_avx2`], `SIMD_AVX512` only from [`resize_rows_avx512`], i.e. after the CPU
/// check).
#[inline(always)]
fn resize_rows_with<const SIMD: u8>(
    src: RgbRef<'_>,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    mut sink: impl RowSink,
) {
    let (sw, sh) = (src.width, src.height);
    if sw == 0 || sh == 0 || dst_w == 0 || dst_h == 0 {
        return;
    }
    scratch.prepare(sw, sh, dst_w, dst_h);
    let s = src.pixels;
    let row_len = sw as usize * 3;
    let dw = dst_w as usize;
    let ResizeScratch {
        hx,
        vy,
        row_offsets,
        ahead_offsets,
        acc,
        column,
        planes,
        ..
    } = scratch;
    for y in 0..dst_h as usize {
        let (lo, _) = vy.taps(y);
        let last_row = sh as usize - 1;
        for (k, off) in row_offsets.iter_mut().enumerate() {
            // Padded taps (weight 0) reuse the last row so every offset is a real row.
            *off = (lo + k).min(last_row) * row_len;
        }
        // Rows that output row y + 2 reads and y + 1 does not: prefetched into L2 on the
        // way, two rows ahead so they arrive in time even from a loaded memory bus.
        ahead_offsets.clear();
        let end = |y: usize| (vy.start[y] + vy.len[y]) as usize;
        if y + 2 < dst_h as usize {
            ahead_offsets.extend((end(y + 1)..end(y + 2).min(last_row + 1)).map(|r| r * row_len));
        }
        let ahead = &ahead_offsets[..];
        #[cfg(not(target_arch = "x86_64"))]
        let _ = ahead; // prefetching is only done by the x86_64 kernels
        #[cfg(target_arch = "x86_64")]
        if SIMD == SIMD_AVX512 {
            // SAFETY: only on the path checked by `resize_rows`; every offset is a whole row
            // of `s` and `column` holds at least `row_len` values.
            unsafe { vertical_avx512(s, row_len, row_offsets, vy.pairs(y), ahead, column) };
        } else if SIMD == SIMD_AVX2 {
            // SAFETY: as above.
            unsafe { vertical_avx2(s, row_len, row_offsets, vy.pairs(y), ahead, column) };
        } else {
            vertical_portable(s, row_len, row_offsets, vy.taps(y).1, acc, column);
        }
        #[cfg(target_arch = "aarch64")]
        if SIMD == SIMD_NEON {
            // SAFETY: NEON is in the aarch64 baseline (every aarch64 CPU has it).
            unsafe { vertical_neon(s, row_len, row_offsets, vy.taps(y).1, column) };
        } else {
            vertical_portable(s, row_len, row_offsets, vy.taps(y).1, acc, column);
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        vertical_portable(s, row_len, row_offsets, vy.taps(y).1, acc, column);
        let (r, gb) = planes.split_at_mut(dw);
        let (g, b) = gb.split_at_mut(dw);
        if !sink.wants_floats() {
            #[cfg(target_arch = "x86_64")]
            if SIMD != SIMD_NONE {
                // SAFETY: as above; `prepare` sized `column` for the padded taps plus 8 lanes.
                unsafe { horizontal_avx2(column, hx, [&mut *r, &mut *g, &mut *b], None) };
            } else {
                horizontal_portable(column, hx, [&mut *r, &mut *g, &mut *b]);
            }
            #[cfg(target_arch = "aarch64")]
            if SIMD == SIMD_NEON {
                // SAFETY: NEON is in the aarch64 baseline (every aarch64 CPU has it).
                unsafe { horizontal_neon(column, hx, [&mut *r, &mut *g, &mut *b]) };
            } else {
                horizontal_portable(column, hx, [&mut *r, &mut *g, &mut *b]);
            }
            #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
            horizontal_portable(column, hx, [&mut *r, &mut *g, &mut *b]);
            sink.byte_row(y, [&*r, &*g, &*b]);
        } else if let Some((floats, norm)) = sink.float_row(y) {
            #[cfg(target_arch = "x86_64")]
            if SIMD != SIMD_NONE {
                // SAFETY: as above.
                unsafe { horizontal_avx2(column, hx, [r, g, b], Some((floats, norm))) };
                continue;
            }
            #[cfg(target_arch = "aarch64")]
            if SIMD == SIMD_NEON {
                // SAFETY: NEON is in the aarch64 baseline (every aarch64 CPU has it).
                unsafe { horizontal_neon(column, hx, [&mut *r, &mut *g, &mut *b]) };
            } else {
                horizontal_portable(column, hx, [&mut *r, &mut *g, &mut *b]);
            }
            #[cfg(not(target_arch = "aarch64"))]
            horizontal_portable(column, hx, [&mut *r, &mut *g, &mut *b]);
            for (dst, row) in floats.into_iter().zip([&*r, &*g, &*b]) {
                bytes_to_f32(row, dst, norm);
            }
        }
    }
}

/// Receives the output rows of [`resize_rows`]: as three u8 planes, or written by the
/// horizontal pass straight into three f32 rows (`byte as f32 * norm`, the letterbox).
trait RowSink {
    /// Whether rows go to [`RowSink::float_row`] instead of [`RowSink::byte_row`].
    fn wants_floats(&self) -> bool;
    /// The R, G, B f32 rows of output row `y` and the factor applied to each byte.
    fn float_row(&mut self, y: usize) -> Option<([&mut [f32]; 3], f32)>;
    /// Output row `y` as R, G, B byte planes.
    fn byte_row(&mut self, y: usize, rows: [&[u8]; 3]);
}

/// A [`RowSink`] that hands each row's byte planes to a closure.
struct ByteRows<F: FnMut(usize, [&[u8]; 3])>(F);

impl<F: FnMut(usize, [&[u8]; 3])> RowSink for ByteRows<F> {
    fn wants_floats(&self) -> bool {
        false
    }
    fn float_row(&mut self, _y: usize) -> Option<([&mut [f32]; 3], f32)> {
        None
    }
    fn byte_row(&mut self, y: usize, rows: [&[u8]; 3]) {
        (self.0)(y, rows)
    }
}

/// A [`RowSink`] writing `byte as f32 * norm` into three f32 planes (e.g. the R, G, B planes
/// of a letterbox tensor), at an offset inside each plane.
struct PlaneRows<'a> {
    /// Planes of R, G, B (whatever their order in the tensor).
    planes: [&'a mut [f32]; 3],
    /// Tensor row length.
    input_w: usize,
    /// Where the resized image starts in the tensor.
    pad_px: [usize; 2],
    /// Resized width.
    width: usize,
    /// Factor applied to each byte (1 or 1/255).
    norm: f32,
}

impl RowSink for PlaneRows<'_> {
    fn wants_floats(&self) -> bool {
        true
    }
    fn float_row(&mut self, y: usize) -> Option<([&mut [f32]; 3], f32)> {
        let at = (y + self.pad_px[1]) * self.input_w + self.pad_px[0];
        let end = at + self.width;
        let [r, g, b] = &mut self.planes;
        Some((
            [
                r.get_mut(at..end)?,
                g.get_mut(at..end)?,
                b.get_mut(at..end)?,
            ],
            self.norm,
        ))
    }
    fn byte_row(&mut self, _y: usize, _rows: [&[u8]; 3]) {}
}

/// Vertical pass, portable: `column[i] = round(Σ_k w_k · src[off_k + i] / 2^(14-7))`.
fn vertical_portable(
    s: &[u8],
    row_len: usize,
    row_offsets: &[usize],
    weights: &[i16],
    acc: &mut [i32],
    column: &mut [i16],
) {
    acc.fill(1 << (WEIGHT_BITS - MID_BITS - 1));
    for (&off, &wk) in row_offsets.iter().zip(weights) {
        if wk == 0 {
            continue;
        }
        let wk = i32::from(wk);
        for (a, &v) in acc.iter_mut().zip(&s[off..off + row_len]) {
            *a += i32::from(v) * wk;
        }
    }
    for (c, &a) in column.iter_mut().zip(acc.iter()) {
        *c = (a >> (WEIGHT_BITS - MID_BITS)) as i16;
    }
}

/// Horizontal pass, portable: each output channel is `round(Σ_k w_k · column / 2^21)`, at
/// most 255, written to its plane.
fn horizontal_portable(column: &[i16], hx: &Taps, planes: [&mut [u8]; 3]) {
    let shift = WEIGHT_BITS + MID_BITS;
    let [r, g, b] = planes;
    for (x, ((r, g), b)) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()).enumerate() {
        let (lo, w) = hx.taps(x);
        let px = &column[lo * 3..(lo + w.len()) * 3];
        let mut sum = [1i32 << (shift - 1); 3];
        for (&wk, p) in w.iter().zip(px.chunks_exact(3)) {
            for (s, &v) in sum.iter_mut().zip(p) {
                *s += i32::from(v) * i32::from(wk);
            }
        }
        let [sr, sg, sb] = sum.map(|v| (v >> shift).clamp(0, 255) as u8);
        (*r, *g, *b) = (sr, sg, sb);
    }
}

/// Vertical pass with NEON: 16 bytes of the row at a time, widened to i16 and multiplied by
/// each tap's weight into four i32x4 sums (`vmlal`), then shifted and narrowed like the
/// portable pass (`vshrn`: arithmetic shift, truncation to i16, as `(a >> 7) as i16`); the
/// tail (< 16 bytes) is done like the portable pass. Same integer sums, so the same bytes.
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
fn vertical_neon(
    s: &[u8],
    row_len: usize,
    row_offsets: &[usize],
    weights: &[i16],
    column: &mut [i16],
) {
    use std::arch::aarch64::*;
    const SHIFT: i32 = (WEIGHT_BITS - MID_BITS) as i32;
    let round = 1i32 << (SHIFT - 1);
    let column = &mut column[..row_len];
    let mut i = 0;
    while i + 16 <= row_len {
        let mut acc = [vdupq_n_s32(round); 4];
        for (&off, &w) in row_offsets.iter().zip(weights) {
            if w == 0 {
                continue;
            }
            let row = &s[off + i..off + i + 16];
            // SAFETY: `row` is 16 bytes (the slice above), what vld1q_u8 reads.
            let v = unsafe { vld1q_u8(row.as_ptr()) };
            let lo = vreinterpretq_s16_u16(vmovl_u8(vget_low_u8(v)));
            let hi = vreinterpretq_s16_u16(vmovl_high_u8(v));
            acc[0] = vmlal_n_s16(acc[0], vget_low_s16(lo), w);
            acc[1] = vmlal_high_n_s16(acc[1], lo, w);
            acc[2] = vmlal_n_s16(acc[2], vget_low_s16(hi), w);
            acc[3] = vmlal_high_n_s16(acc[3], hi, w);
        }
        let lo = vcombine_s16(vshrn_n_s32::<SHIFT>(acc[0]), vshrn_n_s32::<SHIFT>(acc[1]));
        let hi = vcombine_s16(vshrn_n_s32::<SHIFT>(acc[2]), vshrn_n_s32::<SHIFT>(acc[3]));
        let out = &mut column[i..i + 16];
        // SAFETY: `out` is 16 i16 (the slice above), what the two 8-lane stores write.
        unsafe {
            vst1q_s16(out.as_mut_ptr(), lo);
            vst1q_s16(out.as_mut_ptr().add(8), hi);
        }
        i += 16;
    }
    for (t, c) in column.iter_mut().enumerate().skip(i) {
        let mut a = round;
        for (&off, &w) in row_offsets.iter().zip(weights) {
            a += i32::from(s[off + t]) * i32::from(w);
        }
        *c = (a >> SHIFT) as i16;
    }
}

/// Horizontal pass with NEON: per output pixel, each real tap's source pixel loaded as four
/// i16 (`R G B` and the next pixel's R, a lane that is ignored) and multiplied into one i32x4
/// sum (`vmlal`), then rounded, shifted and clamped to 0..=255 as in the portable pass.
/// `column` must extend at least 3 values past the last tap (as `ResizeScratch::prepare`
/// sizes it: `3 * hx.stride + 16` past the row).
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
fn horizontal_neon(column: &[i16], hx: &Taps, planes: [&mut [u8]; 3]) {
    use std::arch::aarch64::*;
    const SHIFT: i32 = (WEIGHT_BITS + MID_BITS) as i32;
    let [r, g, b] = planes;
    let (zero, top) = (vdupq_n_s32(0), vdupq_n_s32(255));
    for (x, ((r, g), b)) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()).enumerate() {
        let (lo, w) = hx.taps(x);
        let n = hx.len[x] as usize;
        let mut acc = vdupq_n_s32(1 << (SHIFT - 1));
        for (k, &wk) in w[..n].iter().enumerate() {
            let at = 3 * (lo + k);
            let px = &column[at..at + 4];
            // SAFETY: `px` is 4 i16 (the slice above), what vld1_s16 reads.
            let v = unsafe { vld1_s16(px.as_ptr()) };
            acc = vmlal_n_s16(acc, v, wk);
        }
        let v = vminq_s32(vmaxq_s32(vshrq_n_s32::<SHIFT>(acc), zero), top);
        (*r, *g, *b) = (
            vgetq_lane_s32::<0>(v) as u8,
            vgetq_lane_s32::<1>(v) as u8,
            vgetq_lane_s32::<2>(v) as u8,
        );
    }
}

/// Vertical pass with AVX2: 16 bytes of the row at a time, two source rows per `vpmaddwd`
/// (bytes widened to i16 and interleaved with the next row's), all taps summed in registers
/// before one rounded store; the tail (< 16 bytes) is done like the portable pass.
///
/// # Safety
/// The CPU must support AVX2; `off + row_len <= s.len()` for every offset, and
/// `column.len() >= row_len`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn vertical_avx2(
    s: &[u8],
    row_len: usize,
    row_offsets: &[usize],
    pairs: &[i32],
    ahead: &[usize],
    column: &mut [i16],
) {
    use std::arch::x86_64::*;
    assert!(row_offsets.iter().all(|&o| o + row_len <= s.len()));
    assert!(ahead.iter().all(|&o| o + row_len <= s.len()));
    assert!(column.len() >= row_len && row_offsets.len() >= pairs.len() * 2);
    let shift = WEIGHT_BITS - MID_BITS;
    let round = _mm256_set1_epi32(1 << (shift - 1));
    let base = s.as_ptr();
    let mut i = 0;
    let out = column.as_mut_ptr();
    // Round, shift and pack two accumulators (values 0-3 and 4-7 of each 128-bit lane, as
    // `vpunpck*` left them) back into 16 ordered i16: at most 255·2⁷, no saturation.
    let pack = |lo: __m256i, hi: __m256i| {
        _mm256_packus_epi32(
            _mm256_srli_epi32::<{ (WEIGHT_BITS - MID_BITS) as i32 }>(lo),
            _mm256_srli_epi32::<{ (WEIGHT_BITS - MID_BITS) as i32 }>(hi),
        )
    };
    // 32 bytes per step: the row offsets and the weight broadcast serve four multiply-adds.
    while i + 32 <= row_len {
        if i % 64 == 0 {
            // Source rows a later output row adds: fetched while this one computes (the
            // 1080p frame does not fit the cache; without this the loads stall).
            for &o in ahead {
                // SAFETY: inside `s` (asserted); a prefetch never faults anyway.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(base.add(o + i) as *const i8) };
            }
        }
        let (mut lo0, mut hi0, mut lo1, mut hi1) = (round, round, round, round);
        for (j, &wp) in pairs.iter().enumerate() {
            // SAFETY: i + 32 <= row_len and each offset + row_len is inside `s` (asserted).
            let (a0, a1, b0, b1) = unsafe {
                let (pa, pb) = (
                    base.add(row_offsets[2 * j] + i),
                    base.add(row_offsets[2 * j + 1] + i),
                );
                (
                    _mm_loadu_si128(pa as *const __m128i),
                    _mm_loadu_si128(pa.add(16) as *const __m128i),
                    _mm_loadu_si128(pb as *const __m128i),
                    _mm_loadu_si128(pb.add(16) as *const __m128i),
                )
            };
            let (a0, a1) = (_mm256_cvtepu8_epi16(a0), _mm256_cvtepu8_epi16(a1));
            let (b0, b1) = (_mm256_cvtepu8_epi16(b0), _mm256_cvtepu8_epi16(b1));
            let w = _mm256_set1_epi32(wp);
            lo0 = _mm256_add_epi32(lo0, _mm256_madd_epi16(_mm256_unpacklo_epi16(a0, b0), w));
            hi0 = _mm256_add_epi32(hi0, _mm256_madd_epi16(_mm256_unpackhi_epi16(a0, b0), w));
            lo1 = _mm256_add_epi32(lo1, _mm256_madd_epi16(_mm256_unpacklo_epi16(a1, b1), w));
            hi1 = _mm256_add_epi32(hi1, _mm256_madd_epi16(_mm256_unpackhi_epi16(a1, b1), w));
        }
        // SAFETY: i + 32 <= row_len <= column.len().
        unsafe {
            _mm256_storeu_si256(out.add(i) as *mut __m256i, pack(lo0, hi0));
            _mm256_storeu_si256(out.add(i + 16) as *mut __m256i, pack(lo1, hi1));
        }
        i += 32;
    }
    while i + 16 <= row_len {
        let (mut lo, mut hi) = (round, round);
        for (j, &wp) in pairs.iter().enumerate() {
            // SAFETY: i + 16 <= row_len and each offset + row_len is inside `s` (asserted).
            let (a, b) = unsafe {
                (
                    _mm_loadu_si128(base.add(row_offsets[2 * j] + i) as *const __m128i),
                    _mm_loadu_si128(base.add(row_offsets[2 * j + 1] + i) as *const __m128i),
                )
            };
            let (a, b) = (_mm256_cvtepu8_epi16(a), _mm256_cvtepu8_epi16(b));
            let w = _mm256_set1_epi32(wp);
            lo = _mm256_add_epi32(lo, _mm256_madd_epi16(_mm256_unpacklo_epi16(a, b), w));
            hi = _mm256_add_epi32(hi, _mm256_madd_epi16(_mm256_unpackhi_epi16(a, b), w));
        }
        // SAFETY: i + 16 <= row_len <= column.len().
        unsafe { _mm256_storeu_si256(out.add(i) as *mut __m256i, pack(lo, hi)) };
        i += 16;
    }
    for (t, c) in column[..row_len].iter_mut().enumerate().skip(i) {
        let mut a = 1i32 << (shift - 1);
        for (j, &wp) in pairs.iter().enumerate() {
            let (w0, w1) = (i32::from(wp as i16), wp >> 16);
            a += i32::from(s[row_offsets[2 * j] + t]) * w0
                + i32::from(s[row_offsets[2 * j + 1] + t]) * w1;
        }
        *c = (a >> shift) as i16;
    }
}

/// Vertical pass with AVX-512BW: [`vertical_avx2`] with 512-bit registers (32 bytes of the
/// row widened to 32 i16 per source row and step); the tail (< 32 bytes) like the portable
/// pass. Same integer sums, so the same bytes.
///
/// # Safety
/// The CPU must support AVX-512BW; `off + row_len <= s.len()` for every offset, and
/// `column.len() >= row_len`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avx512f,avx512bw")]
unsafe fn vertical_avx512(
    s: &[u8],
    row_len: usize,
    row_offsets: &[usize],
    pairs: &[i32],
    ahead: &[usize],
    column: &mut [i16],
) {
    use std::arch::x86_64::*;
    assert!(row_offsets.iter().all(|&o| o + row_len <= s.len()));
    assert!(ahead.iter().all(|&o| o + row_len <= s.len()));
    assert!(column.len() >= row_len && row_offsets.len() >= pairs.len() * 2);
    let shift = WEIGHT_BITS - MID_BITS;
    let round = _mm512_set1_epi32(1 << (shift - 1));
    let base = s.as_ptr();
    let out = column.as_mut_ptr();
    let mut i = 0;
    while i + 32 <= row_len {
        if i % 64 == 0 {
            for &o in ahead {
                // SAFETY: inside `s` (asserted); a prefetch never faults anyway.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(base.add(o + i) as *const i8) };
            }
        }
        let (mut lo, mut hi) = (round, round);
        for (j, &wp) in pairs.iter().enumerate() {
            // SAFETY: i + 32 <= row_len and each offset + row_len is inside `s` (asserted).
            let (a, b) = unsafe {
                (
                    _mm256_loadu_si256(base.add(row_offsets[2 * j] + i) as *const __m256i),
                    _mm256_loadu_si256(base.add(row_offsets[2 * j + 1] + i) as *const __m256i),
                )
            };
            let (a, b) = (_mm512_cvtepu8_epi16(a), _mm512_cvtepu8_epi16(b));
            let w = _mm512_set1_epi32(wp);
            lo = _mm512_add_epi32(lo, _mm512_madd_epi16(_mm512_unpacklo_epi16(a, b), w));
            hi = _mm512_add_epi32(hi, _mm512_madd_epi16(_mm512_unpackhi_epi16(a, b), w));
        }
        // As with AVX2, per 128-bit lane: the in-lane pack restores the order.
        let v = _mm512_packus_epi32(
            _mm512_srli_epi32::<{ WEIGHT_BITS - MID_BITS }>(lo),
            _mm512_srli_epi32::<{ WEIGHT_BITS - MID_BITS }>(hi),
        );
        // SAFETY: i + 32 <= row_len <= column.len().
        unsafe { _mm512_storeu_si512(out.add(i) as *mut __m512i, v) };
        i += 32;
    }
    for (t, c) in column[..row_len].iter_mut().enumerate().skip(i) {
        let mut a = 1i32 << (shift - 1);
        for (j, &wp) in pairs.iter().enumerate() {
            let (w0, w1) = (i32::from(wp as i16), wp >> 16);
            a += i32::from(s[row_offsets[2 * j] + t]) * w0
                + i32::from(s[row_offsets[2 * j + 1] + t]) * w1;
        }
        *c = (a >> shift) as i16;
    }
}

/// Horizontal pass with AVX2 (128-bit lanes): per output pixel, two source pixels at a time:
/// one load of 8 i16 (`R G B R' G' B' . .`), a shuffle to `R R' G G' B B' 0 0` and one
/// `vpmaddwd` with the tap pair, giving the three channel sums together; then round, shift,
/// saturate to u8 and store into the three planes.
///
/// # Safety
/// The CPU must support AVX2; `column` must extend at least `3 * hx.stride + 8` values past
/// the last source pixel (as `ResizeScratch::prepare` sizes it).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn horizontal_avx2(
    column: &[i16],
    hx: &Taps,
    planes: [&mut [u8]; 3],
    mut floats: Option<([&mut [f32]; 3], f32)>,
) {
    use std::arch::x86_64::*;
    let [r, g, b] = planes;
    let mut dw = r.len().min(g.len()).min(b.len());
    if let Some(([fr, fg, fb], _)) = &floats {
        dw = dw.min(fr.len()).min(fg.len()).min(fb.len());
    }
    // Reads of output x end at 3·start + 12·quads + 2 ≤ 3·(max_start + 4·quads_per) + 2.
    assert!(3 * (hx.max_start + 4 * hx.quads_per) + 2 <= column.len());
    assert!(dw <= hx.start.len());
    let shuffle = _mm256_setr_epi8(
        0, 1, 6, 7, 2, 3, 8, 9, 4, 5, 10, 11, -1, -1, -1, -1, //
        0, 1, 6, 7, 2, 3, 8, 9, 4, 5, 10, 11, -1, -1, -1, -1,
    );
    // Bytes `R0 G0 B0 0 R1 G1 B1 0 ...` → `R0 R1 R2 R3 G0 .. G3 B0 .. B3`.
    let planar = _mm_setr_epi8(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, -1, -1, -1, -1);
    let round = _mm_set1_epi32(1 << (WEIGHT_BITS + MID_BITS - 1));
    let base = column.as_ptr();
    // The three channel sums of output x, shifted back to 0..=255 (one i32 lane each): four
    // taps per step, pixels k, k+1 in the low lane and k+2, k+3 in the high lane.
    let pixel = |x: usize| {
        let lo = hx.start[x] as usize;
        let mut acc = _mm256_setzero_si256();
        for (q, w) in hx.quads(x).iter().enumerate() {
            // SAFETY: inside `column` (asserted above); `w` is 8 i32 = 32 bytes.
            let (v, w) = unsafe {
                let p = base.add(3 * lo + 12 * q);
                (
                    _mm256_loadu2_m128i(p.add(6) as *const __m128i, p as *const __m128i),
                    _mm256_loadu_si256(w.as_ptr() as *const __m256i),
                )
            };
            let v = _mm256_shuffle_epi8(v, shuffle);
            acc = _mm256_add_epi32(acc, _mm256_madd_epi16(v, w));
        }
        let sum = _mm_add_epi32(
            _mm256_castsi256_si128(acc),
            _mm256_extracti128_si256::<1>(acc),
        );
        _mm_srli_epi32::<{ (WEIGHT_BITS + MID_BITS) as i32 }>(_mm_add_epi32(sum, round))
    };
    let mut x = 0;
    // Four pixels at a time: saturate to bytes, regroup per channel, three 4-byte stores.
    while x + 4 <= dw {
        let (p0, p1, p2, p3) = (pixel(x), pixel(x + 1), pixel(x + 2), pixel(x + 3));
        let bytes = _mm_packus_epi16(_mm_packus_epi32(p0, p1), _mm_packus_epi32(p2, p3));
        let v = _mm_shuffle_epi8(bytes, planar);
        if let Some(([fr, fg, fb], norm)) = &mut floats {
            // `byte as f32 * norm` four at a time (the same IEEE operations as the scalar).
            let n = _mm_set1_ps(*norm);
            let to_f32 = |v: __m128i| _mm_mul_ps(_mm_cvtepi32_ps(_mm_cvtepu8_epi32(v)), n);
            for (dst, v) in [
                (&mut fr[x..x + 4], v),
                (&mut fg[x..x + 4], _mm_srli_si128::<4>(v)),
                (&mut fb[x..x + 4], _mm_srli_si128::<8>(v)),
            ] {
                // SAFETY: `dst` is 4 f32 long (the slice above is bounds-checked).
                unsafe { _mm_storeu_ps(dst.as_mut_ptr(), to_f32(v)) };
            }
        } else {
            r[x..x + 4].copy_from_slice(&_mm_cvtsi128_si32(v).to_le_bytes());
            g[x..x + 4].copy_from_slice(&_mm_extract_epi32::<1>(v).to_le_bytes());
            b[x..x + 4].copy_from_slice(&_mm_extract_epi32::<2>(v).to_le_bytes());
        }
        x += 4;
    }
    while x < dw {
        let p = pixel(x);
        let zero = _mm_setzero_si128();
        let rgb = _mm_cvtsi128_si32(_mm_packus_epi16(_mm_packus_epi32(p, zero), zero)) as u32;
        let px = [rgb as u8, (rgb >> 8) as u8, (rgb >> 16) as u8];
        if let Some(([fr, fg, fb], norm)) = &mut floats {
            (fr[x], fg[x], fb[x]) = (
                f32::from(px[0]) * *norm,
                f32::from(px[1]) * *norm,
                f32::from(px[2]) * *norm,
            );
        } else {
            (r[x], g[x], b[x]) = (px[0], px[1], px[2]);
        }
        x += 1;
    }
}

/// Resizes an interleaved RGB8 image with the PIL-style bilinear filter into `dst`
/// (`dst_w*dst_h*3` bytes, resized in place: no allocation once the size repeats).
pub fn resize_rgb8_into(
    src: RgbRef<'_>,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    dst: &mut Vec<u8>,
) {
    resize_rgb8_with(Kernels::Auto, src, dst_w, dst_h, scratch, dst)
}

/// [`resize_rgb8_into`] with the given kernels.
pub fn resize_rgb8_with(
    kernels: Kernels,
    src: RgbRef<'_>,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    dst: &mut Vec<u8>,
) {
    let row_len = dst_w as usize * 3;
    dst.clear();
    dst.resize(dst_h as usize * row_len, 0);
    let sink = ByteRows(|y, [r, g, b]: [&[u8]; 3]| {
        let out = &mut dst[y * row_len..(y + 1) * row_len];
        for (((o, &r), &g), &b) in out.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
            o.copy_from_slice(&[r, g, b]);
        }
    });
    resize_rows(kernels, src, dst_w, dst_h, scratch, sink);
}

/// Where [`resize_into_planes`] writes: three f32 planes (those of R, G and B, in that
/// order, whatever their order in the tensor), `plane_w` values per row, the resized image
/// starting at `offset_px = [x, y]`, each byte written as `byte as f32 * norm`.
#[derive(Debug)]
pub struct PlaneTarget<'a> {
    /// The planes of R, G, B.
    pub planes: [&'a mut [f32]; 3],
    /// Values per plane row.
    pub plane_w: usize,
    /// Top-left of the resized image inside each plane, pixels.
    pub offset_px: [usize; 2],
    /// Factor applied to each byte (1 or 1/255).
    pub norm: f32,
}

/// Resizes `src` to `dst_w`×`dst_h` straight into the f32 planes of `target` (the
/// letterbox tensor without an intermediate image).
pub fn resize_into_planes(
    src: RgbRef<'_>,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    target: PlaneTarget<'_>,
) {
    let sink = PlaneRows {
        planes: target.planes,
        input_w: target.plane_w,
        pad_px: target.offset_px,
        width: dst_w as usize,
        norm: target.norm,
    };
    resize_rows(Kernels::Auto, src, dst_w, dst_h, scratch, sink);
}

/// `out[i] = row[i] as f32 * norm`: the same value a 256-entry table would hold, computed
/// 8 lanes at a time instead of gathered.
#[inline(always)]
pub fn bytes_to_f32(row: &[u8], out: &mut [f32], norm: f32) {
    for (o, &v) in out.iter_mut().zip(row) {
        *o = f32::from(v) * norm;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn view(img: &image::RgbImage) -> RgbRef<'_> {
        RgbRef::new(img.as_raw(), img.width(), img.height()).unwrap()
    }

    fn resize(kernels: Kernels, img: &image::RgbImage, dw: u32, dh: u32) -> Vec<u8> {
        let mut out = Vec::new();
        resize_rgb8_with(
            kernels,
            view(img),
            dw,
            dh,
            &mut ResizeScratch::default(),
            &mut out,
        );
        out
    }

    #[test]
    fn resize_downscale_averages() {
        // A 1-px checker averaged 2:1 becomes flat grey.
        let img = image::RgbImage::from_fn(8, 8, |x, y| {
            if (x + y) % 2 == 0 {
                image::Rgb([0, 0, 0])
            } else {
                image::Rgb([200, 200, 200])
            }
        });
        let out = resize(Kernels::Auto, &img, 4, 4);
        for v in &out[12..36] {
            assert!((*v as i32 - 100).abs() <= 15, "{v}");
        }
    }

    #[test]
    fn fixed_point_resize_keeps_flat_flat_and_matches_float_filter() {
        // A big downscale keeps a flat colour exactly flat (weights sum to 1 exactly).
        let flat = image::RgbImage::from_pixel(1920, 1080, image::Rgb([7, 99, 200]));
        let out = resize(Kernels::Auto, &flat, 416, 234);
        assert!(out.chunks_exact(3).all(|p| p == [7, 99, 200]));
        // On a ramp the result is within one grey level of the float triangle filter.
        let (sw, sh, dw, dh) = (97u32, 61u32, 40u32, 25u32);
        let img = image::RgbImage::from_fn(sw, sh, |x, y| {
            image::Rgb([(x * 2 + y) as u8, (y * 4) as u8, ((x * y) % 256) as u8])
        });
        let out = resize(Kernels::Auto, &img, dw, dh);
        let tri = |src: u32, dst: u32, i: u32| -> Vec<(u32, f64)> {
            let scale = src as f64 / dst as f64;
            let fs = scale.max(1.0);
            let c = (i as f64 + 0.5) * scale;
            let taps: Vec<(u32, f64)> = (0..src)
                .map(|j| (j, (1.0 - ((j as f64 - c + 0.5) / fs).abs()).max(0.0)))
                .filter(|t| t.1 > 0.0)
                .collect();
            let sum: f64 = taps.iter().map(|t| t.1).sum();
            taps.into_iter().map(|(j, w)| (j, w / sum)).collect()
        };
        for y in 0..dh {
            for x in 0..dw {
                for c in 0..3 {
                    let mut want = 0.0;
                    for (sy, wy) in tri(sh, dh, y) {
                        for (sx, wx) in tri(sw, dw, x) {
                            want += wy * wx * img.get_pixel(sx, sy)[c] as f64;
                        }
                    }
                    let got = out[((y * dw + x) * 3 + c as u32) as usize] as f64;
                    assert!((got - want).abs() <= 1.0, "({x},{y},{c}) {got} vs {want}");
                }
            }
        }
    }

    #[test]
    fn dispatched_resize_equals_portable_at_1080p() {
        // The camera case: 1920×1080 → 416×234, a noisy image so every tap matters.
        let img = image::RgbImage::from_fn(1920, 1080, |x, y| {
            let h = (x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503)) >> 7;
            image::Rgb([h as u8, (h >> 8) as u8, (x / 8 + y / 4) as u8])
        });
        let portable = resize(Kernels::Portable, &img, 416, 234);
        assert!(
            resize(Kernels::Auto, &img, 416, 234) == portable,
            "dispatched and portable differ"
        );
        if Kernels::Avx2.available() {
            assert!(
                resize(Kernels::Avx2, &img, 416, 234) == portable,
                "AVX2 and portable differ"
            );
        }
    }

    #[test]
    fn planes_equal_portable_bytes_scaled() {
        // The SIMD horizontal pass writes f32 straight into the planes: the values must be
        // exactly the portable bytes times the norm, in the right plane and place.
        let img = image::RgbImage::from_fn(1920, 1080, |x, y| {
            let h = (x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503)) >> 9;
            image::Rgb([h as u8, (h >> 8) as u8, (x / 8 + y / 4) as u8])
        });
        for (dw, dh, pw, ph, off, norm) in [
            (416u32, 234u32, 416usize, 416usize, [0usize, 0usize], 1.0f32),
            (417, 235, 418, 420, [1, 92], 1.0 / 255.0),
        ] {
            let bytes = resize(Kernels::Portable, &img, dw, dh);
            let mut planes = vec![vec![-1f32; pw * ph]; 3];
            let [r, g, b] = &mut planes[..] else {
                unreachable!()
            };
            let target = PlaneTarget {
                planes: [r, g, b],
                plane_w: pw,
                offset_px: off,
                norm,
            };
            resize_into_planes(view(&img), dw, dh, &mut ResizeScratch::default(), target);
            for y in 0..dh as usize {
                for x in 0..dw as usize {
                    for (c, plane) in planes.iter().enumerate() {
                        let want = f32::from(bytes[(y * dw as usize + x) * 3 + c]) * norm;
                        let got = plane[(y + off[1]) * pw + x + off[0]];
                        assert!(got == want, "({x},{y},{c}) {got} vs {want}");
                    }
                }
            }
            // Nothing outside the resized image is touched.
            for plane in &planes {
                let untouched = plane.iter().filter(|&&v| v == -1.0).count();
                assert_eq!(untouched, pw * ph - (dw * dh) as usize);
            }
        }
    }

    #[test]
    fn scratch_reused_across_sizes_gives_fresh_results() {
        // Alternating sizes go through the recent-taps cache (and past its bound).
        let img = |w: u32, h: u32| {
            image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 9]))
        };
        let sizes = [
            (64, 48, 20, 15),
            (50, 30, 25, 15),
            (33, 33, 10, 10),
            (40, 20, 13, 7),
        ];
        let mut shared = ResizeScratch::default();
        for &(sw, sh, dw, dh) in sizes.iter().chain(&sizes).chain(sizes.iter().rev()) {
            let src = img(sw, sh);
            let mut a = Vec::new();
            resize_rgb8_into(view(&src), dw, dh, &mut shared, &mut a);
            assert!(
                a == resize(Kernels::Auto, &src, dw, dh),
                "{sw}x{sh} -> {dw}x{dh}"
            );
        }
        assert!(shared.recent.len() <= RECENT_TAPS);
    }

    proptest! {
        #[test]
        fn dispatched_resize_equals_portable(sw in 1u32..80, sh in 1u32..40, dw in 1u32..50,
                                             dh in 1u32..30, seed in any::<u32>()) {
            // Down- and upscales, widths that are not a multiple of the 16-byte SIMD step.
            let img = image::RgbImage::from_fn(sw, sh, |x, y| {
                let h = (x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503) ^ seed) >> 5;
                image::Rgb([h as u8, (h >> 8) as u8, (h >> 16) as u8])
            });
            let portable = resize(Kernels::Portable, &img, dw, dh);
            prop_assert!(resize(Kernels::Auto, &img, dw, dh) == portable);
            if Kernels::Avx2.available() {
                prop_assert!(resize(Kernels::Avx2, &img, dw, dh) == portable);
            }
        }
    }
}
