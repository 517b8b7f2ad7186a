//! Bilinear remap through a precomputed fixed-point map ([`UndistortMap`]): RGB8, Gray8,
//! Gray16 and f32 images into caller-supplied buffers, one or more threads, SSE2 for RGB8.
//!
//! Sampling follows `cv2.remap(INTER_LINEAR, BORDER_CONSTANT, 0)`: source coordinates are
//! quantised to 1/256 pixel, weights are 16-bit fixed point, taps that fall outside the
//! source read as 0, integer results are rounded to nearest.

use nalgebra::{Point2, Vector2};

use super::ResampleError as UndistortError;
use crate::camera::{Camera, Intrinsics};

/// Sub-pixel bits of the map: 1/256 px (OpenCV 4's `INTER_BITS` is 5; OpenCV 5's remap
/// interpolates in floating point, which 8 bits matches to within rounding).
pub const MAP_FRAC_BITS: u32 = 8;
const FRAC_ONE: u32 = 1 << MAP_FRAC_BITS;
const WEIGHT_BITS: u32 = 2 * MAP_FRAC_BITS;
const OUTSIDE: u32 = u32::MAX;

/// A precomputed undistortion map: for each destination pixel, the top-left source tap and
/// the 1/256-pixel fractions. Pixels whose four taps are all inside the source take the fast
/// path; pixels straddling the border are kept in a short side list; the rest are 0.
#[derive(Debug, Clone, PartialEq)]
pub struct UndistortMap {
    src_width: u32,
    src_height: u32,
    dst_width: u32,
    dst_height: u32,
    /// Per destination pixel: `y0 * src_width + x0` of the top-left tap, or `OUTSIDE`.
    tap_index: Vec<u32>,
    /// Per destination pixel: x fraction in the low byte, y fraction in the high byte.
    frac: Vec<u16>,
    /// Destination pixels with some (not all) taps outside the source.
    border: Vec<BorderPixel>,
}

/// A destination pixel whose bilinear taps straddle the source border.
#[derive(Debug, Clone, Copy, PartialEq)]
struct BorderPixel {
    dst_index: u32,
    x0: i32,
    y0: i32,
    fx: u16,
    fy: u16,
}

impl UndistortMap {
    /// The map that undistorts images of `camera` into a `new_size` image with intrinsics
    /// `new_k` (OpenCV's `initUndistortRectifyMap(K, D, None, new_k, new_size)`).
    pub fn new(
        camera: &Camera,
        new_k: &Intrinsics,
        new_size: (u32, u32),
    ) -> Result<Self, UndistortError> {
        Self::from_fn(camera.width, camera.height, new_size, |u, v| {
            let n = Vector2::new((u - new_k.cx) / new_k.fx, (v - new_k.cy) / new_k.fy);
            camera.pixel_from_normalized(camera.dist.distort(n))
        })
    }

    /// A map from any function giving the source pixel (fractional, pixel centres at
    /// integers) of each destination pixel `(u, v)` — e.g. IR→RGB registration warps.
    pub fn from_fn(
        src_width: u32,
        src_height: u32,
        dst_size: (u32, u32),
        mut source_of: impl FnMut(f64, f64) -> Point2<f64>,
    ) -> Result<Self, UndistortError> {
        let (dst_width, dst_height) = dst_size;
        for (width, height) in [(src_width, src_height), dst_size] {
            if width == 0
                || height == 0
                || u64::from(width) * u64::from(height) >= u64::from(OUTSIDE)
            {
                return Err(UndistortError::ImageSize { width, height });
            }
        }
        let n = dst_width as usize * dst_height as usize;
        let mut tap_index = Vec::with_capacity(n);
        let mut frac = Vec::with_capacity(n);
        let mut border = Vec::new();
        let (sw, sh) = (i64::from(src_width), i64::from(src_height));
        for v in 0..dst_height {
            for u in 0..dst_width {
                let s = source_of(f64::from(u), f64::from(v));
                // Like OpenCV: round(x · 2^bits), integer part by shift, fraction by mask.
                let (qx, qy) = (quantise(s.x), quantise(s.y));
                let (x0, y0) = (qx >> MAP_FRAC_BITS, qy >> MAP_FRAC_BITS);
                let fx = (qx & i64::from(FRAC_ONE - 1)) as u16;
                let fy = (qy & i64::from(FRAC_ONE - 1)) as u16;
                if x0 >= 0 && y0 >= 0 && x0 + 1 < sw && y0 + 1 < sh {
                    tap_index.push((y0 * sw + x0) as u32);
                    frac.push(fx | (fy << 8));
                } else {
                    tap_index.push(OUTSIDE);
                    frac.push(0);
                    if x0 >= -1 && y0 >= -1 && x0 < sw && y0 < sh {
                        border.push(BorderPixel {
                            dst_index: v * dst_width + u,
                            x0: x0 as i32,
                            y0: y0 as i32,
                            fx,
                            fy,
                        });
                    }
                }
            }
        }
        Ok(Self {
            src_width,
            src_height,
            dst_width,
            dst_height,
            tap_index,
            frac,
            border,
        })
    }

    /// Source image size `(width, height)` the map reads.
    pub fn src_size(&self) -> (u32, u32) {
        (self.src_width, self.src_height)
    }

    /// Destination image size `(width, height)` the map writes.
    pub fn dst_size(&self) -> (u32, u32) {
        (self.dst_width, self.dst_height)
    }

    /// Source pixel (1/256-px quantised) read for a destination pixel; `None` when the pixel
    /// is not fully inside the source.
    pub fn source_pixel(&self, u: u32, v: u32) -> Option<Point2<f64>> {
        let i = (v as usize) * self.dst_width as usize + u as usize;
        let idx = *self.tap_index.get(i)?;
        if idx == OUTSIDE {
            return None;
        }
        let (x0, y0) = (idx % self.src_width, idx / self.src_width);
        let f = self.frac[i];
        let scale = f64::from(FRAC_ONE);
        Some(Point2::new(
            f64::from(x0) + f64::from(f & 0xff) / scale,
            f64::from(y0) + f64::from(f >> 8) / scale,
        ))
    }

    fn check<T>(&self, src: &[T], dst: &[T], channels: usize) -> Result<(), UndistortError> {
        let src_len = self.src_width as usize * self.src_height as usize * channels;
        let dst_len = self.dst_width as usize * self.dst_height as usize * channels;
        if src.len() != src_len {
            return Err(UndistortError::BufferSize {
                which: "source",
                actual: src.len(),
                expected: src_len,
                width: self.src_width,
                height: self.src_height,
                channels,
            });
        }
        if dst.len() != dst_len {
            return Err(UndistortError::BufferSize {
                which: "destination",
                actual: dst.len(),
                expected: dst_len,
                width: self.dst_width,
                height: self.dst_height,
                channels,
            });
        }
        Ok(())
    }
}

fn quantise(x: f64) -> i64 {
    if x.is_finite() {
        (x * f64::from(FRAC_ONE)).round().clamp(-1e15, 1e15) as i64
    } else {
        i64::MIN / 4
    }
}

/// Pixel types [`remap`] handles (integers rounded to nearest, floats exact).
pub trait RemapPixel: Copy + Default {
    /// Bilinear blend of taps `[top-left, top-right, bottom-left, bottom-right]` at
    /// fractions `fx`, `fy` in 1/2^MAP_FRAC_BITS: `Σ wᵢ·tapᵢ` with the usual weights
    /// `(1-fx)(1-fy), fx(1-fy), (1-fx)fy, fx·fy`, computed separably (3 multiplies).
    fn blend(taps: [Self; 4], fx: i32, fy: i32) -> Self;
}

impl RemapPixel for u8 {
    #[inline(always)]
    fn blend(t: [u8; 4], fx: i32, fy: i32) -> u8 {
        let [a, b, c, d] = t.map(i32::from);
        // Exactly Σ wᵢ·tapᵢ in 16-bit fixed point: top·(1−fy) + bottom·fy.
        let top = (a << MAP_FRAC_BITS) + (b - a) * fx;
        let bottom = (c << MAP_FRAC_BITS) + (d - c) * fx;
        let v = (top << MAP_FRAC_BITS) + (bottom - top) * fy;
        ((v + (1 << (WEIGHT_BITS - 1))) >> WEIGHT_BITS) as u8
    }
}

impl RemapPixel for u16 {
    #[inline(always)]
    fn blend(t: [u16; 4], fx: i32, fy: i32) -> u16 {
        let [a, b, c, d] = t.map(i64::from);
        let (fx, fy) = (i64::from(fx), i64::from(fy));
        let top = (a << MAP_FRAC_BITS) + (b - a) * fx;
        let bottom = (c << MAP_FRAC_BITS) + (d - c) * fx;
        let v = (top << MAP_FRAC_BITS) + (bottom - top) * fy;
        ((v + (1 << (WEIGHT_BITS - 1))) >> WEIGHT_BITS) as u16
    }
}

impl RemapPixel for f32 {
    #[inline(always)]
    fn blend(t: [f32; 4], fx: i32, fy: i32) -> f32 {
        let scale = 1.0 / FRAC_ONE as f32;
        let (fx, fy) = (fx as f32 * scale, fy as f32 * scale);
        let top = t[0] + (t[1] - t[0]) * fx;
        let bottom = t[2] + (t[3] - t[2]) * fx;
        top + (bottom - top) * fy
    }
}

/// Bilinear remap of an interleaved image with `C` channels (`C = 1` grey, `C = 3` RGB) into
/// `dst` (row-major, `dst_size` of the map); pixels outside the source become 0. Portable
/// scalar code; [`remap_rgb8`] has a faster RGB path with identical results.
pub fn remap<T: RemapPixel + Send + Sync, const C: usize>(
    map: &UndistortMap,
    src: &[T],
    dst: &mut [T],
) -> Result<(), UndistortError> {
    run::<T, C>(map, src, dst, 1, remap_span::<T, C>)
}

/// [`remap`] split by rows over `threads` scoped threads (1 = same as [`remap`]).
pub fn remap_threads<T: RemapPixel + Send + Sync, const C: usize>(
    map: &UndistortMap,
    src: &[T],
    dst: &mut [T],
    threads: usize,
) -> Result<(), UndistortError> {
    run::<T, C>(map, src, dst, threads, remap_span::<T, C>)
}

/// A function filling destination pixels `first_pixel..` (the slice it is given).
type SpanFn<T> = fn(&UndistortMap, &[T], &mut [T], usize);

fn run<T: RemapPixel + Send + Sync, const C: usize>(
    map: &UndistortMap,
    src: &[T],
    dst: &mut [T],
    threads: usize,
    span: SpanFn<T>,
) -> Result<(), UndistortError> {
    map.check(src, dst, C)?;
    let threads = threads.clamp(1, map.dst_height as usize);
    if threads == 1 {
        span(map, src, dst, 0);
    } else {
        let rows_per = (map.dst_height as usize).div_ceil(threads);
        let chunk = rows_per * map.dst_width as usize * C;
        std::thread::scope(|scope| {
            for (i, part) in dst.chunks_mut(chunk).enumerate() {
                let first_pixel = i * rows_per * map.dst_width as usize;
                scope.spawn(move || span(map, src, part, first_pixel));
            }
        });
    }
    remap_border::<T, C>(map, src, dst);
    Ok(())
}

/// The RGB8 span function: SSE2 on x86_64, NEON on aarch64 (both baseline), scalar elsewhere.
fn rgb8_span() -> SpanFn<u8> {
    #[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
    {
        remap_span_rgb8
    }
    #[cfg(target_arch = "aarch64")]
    {
        remap_span_rgb8_neon
    }
    #[cfg(not(any(
        all(target_arch = "x86_64", target_feature = "sse2"),
        target_arch = "aarch64"
    )))]
    {
        remap_span::<u8, 3>
    }
}

/// The fast path over destination pixels `first_pixel..` covered by `dst`; border pixels are
/// left 0 here and filled by [`remap_border`].
#[inline(always)]
fn remap_span<T: RemapPixel, const C: usize>(
    map: &UndistortMap,
    src: &[T],
    dst: &mut [T],
    first_pixel: usize,
) {
    let stride = map.src_width as usize * C;
    let n = dst.len() / C;
    let taps = &map.tap_index[first_pixel..first_pixel + n];
    let fracs = &map.frac[first_pixel..first_pixel + n];
    for ((out, &idx), &f) in dst.chunks_exact_mut(C).zip(taps).zip(fracs) {
        if idx == OUTSIDE {
            out.fill(T::default());
            continue;
        }
        let (fx, fy) = (i32::from(f & 0xff), i32::from(f >> 8));
        let base = idx as usize * C;
        // One bounds check for the whole 2×2 neighbourhood.
        let Some(top) = src.get(base..base + 2 * C) else {
            continue;
        };
        let Some(bottom) = src.get(base + stride..base + stride + 2 * C) else {
            continue;
        };
        for c in 0..C {
            out[c] = T::blend([top[c], top[C + c], bottom[c], bottom[C + c]], fx, fy);
        }
    }
}

/// RGB8 fast path: the same arithmetic as [`RemapPixel::blend`] for `u8` (bit-identical),
/// three channels at once in SSE2 (baseline on x86_64, so no runtime detection): horizontal
/// blend by `pmaddwd`, vertical in f32 (exact: every value stays below 2^24).
#[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
fn remap_span_rgb8(map: &UndistortMap, src: &[u8], dst: &mut [u8], first_pixel: usize) {
    // SAFETY: the only requirement of the call is that the CPU has SSE2, which every x86_64
    // CPU has (it is in the target's baseline, checked by the cfg on this function). The
    // function itself is safe code: slices only, no pointers.
    unsafe { remap_span_rgb8_sse2(map, src, dst, first_pixel) }
}

#[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
#[target_feature(enable = "sse2")]
fn remap_span_rgb8_sse2(map: &UndistortMap, src: &[u8], dst: &mut [u8], first_pixel: usize) {
    use std::arch::x86_64::{
        _mm_add_epi32, _mm_add_ps, _mm_cvtepi32_ps, _mm_cvtsi128_si32, _mm_cvtsi64_si128,
        _mm_cvttps_epi32, _mm_madd_epi16, _mm_mul_ps, _mm_packs_epi32, _mm_packus_epi16,
        _mm_set1_epi32, _mm_set1_ps, _mm_setzero_si128, _mm_srli_epi32, _mm_unpacklo_epi8,
    };
    let stride = map.src_width as usize * 3;
    let n = dst.len() / 3;
    let taps = &map.tap_index[first_pixel..first_pixel + n];
    let fracs = &map.frac[first_pixel..first_pixel + n];
    let zero = _mm_setzero_si128();
    let round = _mm_set1_epi32(1 << (WEIGHT_BITS - 1));
    let load8 = |at: usize| -> Option<u64> {
        let bytes: [u8; 8] = src.get(at..at + 8)?.try_into().ok()?;
        Some(u64::from_le_bytes(bytes))
    };
    for ((out, &idx), &f) in dst.chunks_exact_mut(3).zip(taps).zip(fracs) {
        if idx == OUTSIDE {
            out.fill(0);
            continue;
        }
        let base = idx as usize * 3;
        let (fx, fy) = (i32::from(f & 0xff), i32::from(f >> 8));
        let (Some(top), Some(bottom)) = (load8(base), load8(base + stride)) else {
            // The last pixels of the buffer: fewer than 8 readable bytes, go scalar.
            let (Some(t), Some(b)) = (
                src.get(base..base + 6),
                src.get(base + stride..base + stride + 6),
            ) else {
                continue;
            };
            for c in 0..3 {
                out[c] = u8::blend([t[c], t[3 + c], b[c], b[3 + c]], fx, fy);
            }
            continue;
        };
        // Bytes [r0 r1 g0 g1 b0 b1 ..] widened to u16: left/right taps side by side per channel.
        let widen = |row: u64| {
            let left = _mm_cvtsi64_si128(row as i64);
            let right = _mm_cvtsi64_si128((row >> 24) as i64);
            _mm_unpacklo_epi8(_mm_unpacklo_epi8(left, right), zero)
        };
        let wx = _mm_set1_epi32((fx << 16) | ((FRAC_ONE as i32) - fx));
        let h_top = _mm_cvtepi32_ps(_mm_madd_epi16(widen(top), wx));
        let h_bottom = _mm_cvtepi32_ps(_mm_madd_epi16(widen(bottom), wx));
        let v = _mm_add_ps(
            _mm_mul_ps(h_top, _mm_set1_ps((FRAC_ONE as i32 - fy) as f32)),
            _mm_mul_ps(h_bottom, _mm_set1_ps(fy as f32)),
        );
        let v = _mm_srli_epi32::<{ WEIGHT_BITS as i32 }>(_mm_add_epi32(_mm_cvttps_epi32(v), round));
        let px = _mm_cvtsi128_si32(_mm_packus_epi16(_mm_packs_epi32(v, zero), zero)) as u32;
        out.copy_from_slice(&px.to_le_bytes()[..3]);
    }
}

/// RGB8 fast path with NEON (baseline on aarch64, so no run-time detection): the three
/// channels of one pixel in the lanes of one vector, the same integer arithmetic as
/// [`RemapPixel::blend`] for `u8` (`top = a·(256−fx) + b·fx`, then
/// `(top·(256−fy) + bottom·fy + 2¹⁵) >> 16`, all below 2²⁵), so the bytes are identical.
#[cfg(target_arch = "aarch64")]
fn remap_span_rgb8_neon(map: &UndistortMap, src: &[u8], dst: &mut [u8], first_pixel: usize) {
    // SAFETY: the only requirement of the call is NEON, which every aarch64 CPU has (it is in
    // the target's baseline). The function itself reads memory through slices only.
    unsafe { remap_span_rgb8_neon_kernel(map, src, dst, first_pixel) }
}

#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
fn remap_span_rgb8_neon_kernel(map: &UndistortMap, src: &[u8], dst: &mut [u8], first_pixel: usize) {
    use std::arch::aarch64::{
        vext_u16, vget_high_u16, vget_lane_u16, vget_low_u16, vld1_u8, vmlal_n_u16, vmlaq_n_u32,
        vmovl_u8, vmovn_u32, vmull_n_u16, vmulq_n_u32, vrshrq_n_u32,
    };
    let stride = map.src_width as usize * 3;
    let n = dst.len() / 3;
    let taps = &map.tap_index[first_pixel..first_pixel + n];
    let fracs = &map.frac[first_pixel..first_pixel + n];
    for ((out, &idx), &f) in dst.chunks_exact_mut(3).zip(taps).zip(fracs) {
        if idx == OUTSIDE {
            out.fill(0);
            continue;
        }
        let base = idx as usize * 3;
        let (fx, fy) = (u32::from(f & 0xff), u32::from(f >> 8));
        let (Some(top), Some(bottom)) = (
            src.get(base..base + 8),
            src.get(base + stride..base + stride + 8),
        ) else {
            // The last pixels of the buffer: fewer than 8 readable bytes, go scalar.
            let (Some(t), Some(b)) = (
                src.get(base..base + 6),
                src.get(base + stride..base + stride + 6),
            ) else {
                continue;
            };
            for c in 0..3 {
                out[c] = u8::blend([t[c], t[3 + c], b[c], b[3 + c]], fx as i32, fy as i32);
            }
            continue;
        };
        // SAFETY: `top` and `bottom` are 8 bytes each (the slices above), what vld1_u8 reads.
        let (top, bottom) = unsafe { (vld1_u8(top.as_ptr()), vld1_u8(bottom.as_ptr())) };
        // [r0 g0 b0 r1 g1 b1 . .] widened: lanes 0-3 the left tap, lanes 3-6 the right one.
        let horizontal = |row| {
            let wide = vmovl_u8(row);
            let (lo, hi) = (vget_low_u16(wide), vget_high_u16(wide));
            let right = vext_u16::<3>(lo, hi);
            vmlal_n_u16(vmull_n_u16(lo, (FRAC_ONE - fx) as u16), right, fx as u16)
        };
        let v = vmlaq_n_u32(
            vmulq_n_u32(horizontal(top), FRAC_ONE - fy),
            horizontal(bottom),
            fy,
        );
        let v = vmovn_u32(vrshrq_n_u32::<{ WEIGHT_BITS as i32 }>(v));
        out.copy_from_slice(&[
            vget_lane_u16::<0>(v) as u8,
            vget_lane_u16::<1>(v) as u8,
            vget_lane_u16::<2>(v) as u8,
        ]);
    }
}

/// Destination pixels whose taps straddle the source border: out-of-image taps read 0.
fn remap_border<T: RemapPixel, const C: usize>(map: &UndistortMap, src: &[T], dst: &mut [T]) {
    for b in &map.border {
        let (fx, fy) = (i32::from(b.fx), i32::from(b.fy));
        let tap = |x: i32, y: i32, c: usize| -> T {
            if x < 0 || y < 0 || x >= map.src_width as i32 || y >= map.src_height as i32 {
                T::default()
            } else {
                src[(y as usize * map.src_width as usize + x as usize) * C + c]
            }
        };
        let o = b.dst_index as usize * C;
        for c in 0..C {
            dst[o + c] = T::blend(
                [
                    tap(b.x0, b.y0, c),
                    tap(b.x0 + 1, b.y0, c),
                    tap(b.x0, b.y0 + 1, c),
                    tap(b.x0 + 1, b.y0 + 1, c),
                ],
                fx,
                fy,
            );
        }
    }
}

/// [`remap`] of interleaved RGB8.
pub fn remap_rgb8(map: &UndistortMap, src: &[u8], dst: &mut [u8]) -> Result<(), UndistortError> {
    run::<u8, 3>(map, src, dst, 1, rgb8_span())
}

/// [`remap_threads`] of interleaved RGB8.
pub fn remap_rgb8_threads(
    map: &UndistortMap,
    src: &[u8],
    dst: &mut [u8],
    threads: usize,
) -> Result<(), UndistortError> {
    run::<u8, 3>(map, src, dst, threads, rgb8_span())
}

/// [`remap`] of Gray8.
pub fn remap_gray8(map: &UndistortMap, src: &[u8], dst: &mut [u8]) -> Result<(), UndistortError> {
    remap::<u8, 1>(map, src, dst)
}

/// [`remap`] of Gray16 (raw radiometric counts).
pub fn remap_gray16(
    map: &UndistortMap,
    src: &[u16],
    dst: &mut [u16],
) -> Result<(), UndistortError> {
    remap::<u16, 1>(map, src, dst)
}

/// [`remap`] of a single-channel f32 image (temperatures in °C).
pub fn remap_f32(map: &UndistortMap, src: &[f32], dst: &mut [f32]) -> Result<(), UndistortError> {
    remap::<f32, 1>(map, src, dst)
}
