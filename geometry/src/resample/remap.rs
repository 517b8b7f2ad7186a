//! Bilinear remap through a precomputed fixed-point map ([`UndistortMap`]): RGB8, Gray8,
//! Gray16 and f32 images into caller-supplied buffers, one or more threads; RGB8 in AVX2
//! (eight pixels per iteration, picked at run time), SSE2 or NEON (one pixel), all giving
//! the bytes of the portable blend.
//!
//! Sampling follows `cv2.remap(INTER_LINEAR, BORDER_CONSTANT, 0)`: source coordinates are
//! quantised to 1/256 pixel, weights are 16-bit fixed point, taps that fall outside the
//! source read as 0, integer results are rounded to nearest.

use nalgebra::{Point2, Vector2};

use super::area::Kernels;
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
        // The kernel switch is checked where the pipeline sets up, not per frame.
        no_gather_env()?;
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

/// [`remap`] split in 16-row chunks over the calling thread and `threads − 1` persistent
/// helpers ([`super::pool`]; 1 = same as [`remap`]).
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

/// Rows per chunk of a threaded remap: ~16 × 5.8 kB of a 1080p frame, 68 chunks, small
/// enough that a preempted thread's chunk delays the call little, large enough that taking
/// one (an atomic add) costs nothing.
const CHUNK_ROWS: usize = 16;

/// The destination of a threaded remap, shared by the chunks that each write their own rows.
struct SharedOut<'a, T> {
    ptr: *mut T,
    len: usize,
    _dst: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: chunks write disjoint ranges (see `SharedOut::slice`); `T` is sent between threads.
unsafe impl<T: Send> Sync for SharedOut<'_, T> {}

impl<'a, T> SharedOut<'a, T> {
    fn new(dst: &'a mut [T]) -> Self {
        Self {
            ptr: dst.as_mut_ptr(),
            len: dst.len(),
            _dst: std::marker::PhantomData,
        }
    }

    /// `len` elements from `start`.
    ///
    /// # Safety
    /// No two live slices may overlap, and none may outlive the `&mut` the value was made of.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self, start: usize, len: usize) -> &mut [T] {
        assert!(start + len <= self.len, "chunk outside the destination");
        // SAFETY: in bounds (asserted); exclusivity is the caller's promise.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(start), len) }
    }
}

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
        // Short row chunks handed out by the persistent pool (`super::pool`): no thread is
        // started and nothing allocated per frame, and a thread the scheduler runs late
        // leaves its chunks to the others instead of holding a fixed half of the frame.
        let width = map.dst_width as usize;
        let height = map.dst_height as usize;
        let chunk_rows = CHUNK_ROWS.min(height.div_ceil(threads));
        let chunks = height.div_ceil(chunk_rows);
        let out = SharedOut::new(&mut *dst);
        super::pool::run_chunks(threads, chunks, &|i| {
            let first_row = i * chunk_rows;
            let rows = chunk_rows.min(height - first_row);
            // SAFETY: chunk `i` covers rows `first_row..first_row + rows`, disjoint from
            // every other chunk's, and `run_chunks` runs each chunk once.
            let part = unsafe { out.slice(first_row * width * C, rows * width * C) };
            span(map, src, part, first_row * width);
        });
    }
    remap_border::<T, C>(map, src, dst);
    Ok(())
}

/// The environment variable that keeps `Auto` off the AVX2 RGB8 remap: its `vpgatherdq`
/// loads are slow on CPUs with the Downfall (GDS) microcode mitigation and on AMD Zen 1/2,
/// where the SSE2 kernel (no gathers, same bytes) may be faster. Set to `1` to force SSE2.
pub const NO_GATHER_ENV: &str = "SITE_VISION_REMAP_NO_GATHER";

/// Whether a value of [`NO_GATHER_ENV`] asks for the gather-free kernel: `1`, `true`, `yes`,
/// `on` (any case, spaces trimmed) ask for it; unset, empty, `0`, `false`, `no`, `off` do
/// not; anything else is an error naming the variable and the accepted values (a typo must
/// not silently keep the default).
pub fn no_gather_setting(value: Option<&str>) -> Result<bool, UndistortError> {
    let Some(raw) = value else {
        return Ok(false);
    };
    match raw.trim().to_ascii_lowercase().as_str() {
        "1" | "true" | "yes" | "on" => Ok(true),
        "" | "0" | "false" | "no" | "off" => Ok(false),
        _ => Err(UndistortError::Setting {
            name: NO_GATHER_ENV,
            value: raw.to_string(),
            accepted: "1, true, yes, on (SSE2 kernel) or 0, false, no, off, empty, unset (AVX2 where the CPU has it)",
        }),
    }
}

/// [`NO_GATHER_ENV`] as this process found it (read once); a value that is not valid UTF-8
/// is an error like any unknown value.
pub fn no_gather_env() -> Result<bool, UndistortError> {
    static SETTING: std::sync::OnceLock<Result<bool, UndistortError>> = std::sync::OnceLock::new();
    SETTING
        .get_or_init(|| match std::env::var(NO_GATHER_ENV) {
            Ok(v) => no_gather_setting(Some(&v)),
            Err(std::env::VarError::NotPresent) => Ok(false),
            Err(std::env::VarError::NotUnicode(v)) => Err(UndistortError::Setting {
                name: NO_GATHER_ENV,
                value: v.to_string_lossy().into_owned(),
                accepted: "1, true, yes, on or 0, false, no, off (not valid UTF-8)",
            }),
        })
        .clone()
}

/// Whether `Auto` keeps off the AVX2 RGB8 kernel. An invalid [`NO_GATHER_ENV`] never gets
/// here in use: building a map ([`UndistortMap::from_fn`]) fails on it first.
fn gathers_disabled() -> bool {
    no_gather_env().unwrap_or(false)
}

/// The RGB8 span function for `kernels`: `Auto` is AVX2 where the CPU has it (checked at
/// run time) unless [`NO_GATHER_ENV`] says otherwise, else SSE2 on x86_64 and NEON on
/// aarch64 (both baseline), scalar elsewhere; `Avx2` is AVX2 or, without it, the portable
/// code; `Portable` the scalar blend.
fn rgb8_span(kernels: Kernels) -> SpanFn<u8> {
    match kernels {
        Kernels::Portable => return remap_span::<u8, 3>,
        Kernels::Avx2 if !Kernels::Avx2.available() => return remap_span::<u8, 3>,
        _ => {}
    }
    #[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
    if Kernels::Avx2.available() && (kernels == Kernels::Avx2 || !gathers_disabled()) {
        return remap_span_rgb8_avx2;
    }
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

/// RGB8 with AVX2, eight destination pixels per iteration, bit-identical to
/// [`RemapPixel::blend`] for `u8`: the 8-byte rows of each pixel's 2×2 neighbourhood come in
/// by `vpgatherdq`, the horizontal blend `a·(256−fx) + b·fx` is one `vpmaddwd` per two
/// pixels, the vertical one a second `vpmaddwd` on the (top, bottom) pairs biased by −2¹⁵
/// (to fit i16; the bias comes back as a constant), then `(v + 2¹⁵) >> 16`. Groups with a
/// pixel outside the source, or too near the end of the buffer for an 8-byte read, and the
/// last `n mod 8` pixels go through the one-pixel SSE2 path.
#[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
fn remap_span_rgb8_avx2(map: &UndistortMap, src: &[u8], dst: &mut [u8], first_pixel: usize) {
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above), the kernel's only requirement; its
        // memory reads are bounds-checked as its comments say.
        unsafe { remap_span_rgb8_avx2_kernel(map, src, dst, first_pixel) }
    } else {
        remap_span_rgb8(map, src, dst, first_pixel)
    }
}

#[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
#[target_feature(enable = "avx2")]
fn remap_span_rgb8_avx2_kernel(map: &UndistortMap, src: &[u8], dst: &mut [u8], first_pixel: usize) {
    use std::arch::x86_64::{
        __m256i, _mm256_add_epi32, _mm256_and_si256, _mm256_castsi256_si128, _mm256_cmpeq_epi32,
        _mm256_cvtepu16_epi32, _mm256_extracti128_si256, _mm256_i32gather_epi64,
        _mm256_loadu_si256, _mm256_madd_epi16, _mm256_max_epu32, _mm256_movemask_epi8,
        _mm256_or_si256, _mm256_packs_epi32, _mm256_packus_epi16, _mm256_permutevar8x32_epi32,
        _mm256_set1_epi32, _mm256_setr_epi32, _mm256_setr_epi8, _mm256_shuffle_epi8,
        _mm256_slli_epi32, _mm256_srli_epi32, _mm256_sub_epi32, _mm256_xor_si256, _mm_loadu_si128,
        _mm_storel_epi64, _mm_storeu_si128,
    };
    let stride = map.src_width as usize * 3;
    let n = dst.len() / 3;
    let taps = &map.tap_index[first_pixel..first_pixel + n];
    let fracs = &map.frac[first_pixel..first_pixel + n];
    // The largest tap index whose two 8-byte reads (at 3·idx and 3·idx + stride) stay inside
    // `src`; the gathers take i32 offsets, so the buffer must also fit an i32.
    if src.len() < stride + 8 || src.len() > i32::MAX as usize {
        remap_span_rgb8(map, src, dst, first_pixel);
        return;
    }
    let max_ok = _mm256_set1_epi32(((src.len() - stride - 8) / 3) as i32);
    let stride_v = _mm256_set1_epi32(stride as i32);
    let low_byte = _mm256_set1_epi32(0xff);
    let one = _mm256_set1_epi32(FRAC_ONE as i32);
    let bias = _mm256_set1_epi32(0x8000_8000u32 as i32);
    // 2²³ undoes the −2¹⁵ bias times the weights' sum 2⁸; 2¹⁵ rounds.
    let round = _mm256_set1_epi32((1 << 23) + (1 << (WEIGHT_BITS - 1)));
    const Z: i8 = -128;
    // Per 128-bit lane, [r0 g0 b0 r1 g1 b1 . .] of one pixel (the first or the second qword)
    // to the u16 pairs (r0 r1) (g0 g1) (b0 b1) (0 0).
    #[rustfmt::skip]
    let pairs_first = _mm256_setr_epi8(
        0, Z, 3, Z, 1, Z, 4, Z, 2, Z, 5, Z, Z, Z, Z, Z,
        0, Z, 3, Z, 1, Z, 4, Z, 2, Z, 5, Z, Z, Z, Z, Z,
    );
    #[rustfmt::skip]
    let pairs_second = _mm256_setr_epi8(
        8, Z, 11, Z, 9, Z, 12, Z, 10, Z, 13, Z, Z, Z, Z, Z,
        8, Z, 11, Z, 9, Z, 12, Z, 10, Z, 13, Z, Z, Z, Z, Z,
    );
    // Which pixel's weights each register's lanes need: [p0 | p2], [p1 | p3], [p4 | p6], [p5 | p7].
    let lanes_of = [
        _mm256_setr_epi32(0, 0, 0, 0, 2, 2, 2, 2),
        _mm256_setr_epi32(1, 1, 1, 1, 3, 3, 3, 3),
        _mm256_setr_epi32(4, 4, 4, 4, 6, 6, 6, 6),
        _mm256_setr_epi32(5, 5, 5, 5, 7, 7, 7, 7),
    ];
    let order = _mm256_setr_epi32(0, 1, 4, 5, 2, 3, 6, 7);
    #[rustfmt::skip]
    let compact = _mm256_setr_epi8(
        0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, Z, Z, Z, Z,
        0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, Z, Z, Z, Z,
    );
    let join = _mm256_setr_epi32(0, 1, 2, 4, 5, 6, 3, 7);
    let base = src.as_ptr().cast::<i64>();
    let groups = n / 8;
    for g in 0..groups {
        let p = g * 8;
        let (Some(idx8), Some(frac8)) = (taps.get(p..p + 8), fracs.get(p..p + 8)) else {
            break;
        };
        // SAFETY: `idx8` is 8 u32 (32 bytes), `frac8` 8 u16 (16 bytes); unaligned loads.
        let (idx, f) = unsafe {
            (
                _mm256_loadu_si256(idx8.as_ptr().cast::<__m256i>()),
                _mm256_cvtepu16_epi32(_mm_loadu_si128(frac8.as_ptr().cast())),
            )
        };
        let out = &mut dst[3 * p..3 * p + 24];
        // Unsigned idx ≤ max_ok for all 8 (OUTSIDE = u32::MAX fails it).
        let ok = _mm256_cmpeq_epi32(_mm256_max_epu32(idx, max_ok), max_ok);
        if _mm256_movemask_epi8(ok) != -1 {
            remap_span_rgb8(map, src, out, first_pixel + p);
            continue;
        }
        let top_at = _mm256_add_epi32(_mm256_add_epi32(idx, idx), idx);
        let bottom_at = _mm256_add_epi32(top_at, stride_v);
        // (fx << 16) | (256 − fx): the (left, right) weights of one vpmaddwd pair.
        let fx = _mm256_and_si256(f, low_byte);
        let fy = _mm256_srli_epi32::<8>(f);
        let wx = _mm256_add_epi32(_mm256_slli_epi32::<16>(fx), _mm256_sub_epi32(one, fx));
        let wy = _mm256_add_epi32(_mm256_slli_epi32::<16>(fy), _mm256_sub_epi32(one, fy));
        // SAFETY: every offset is 3·idx or 3·idx + stride with idx ≤ max_ok, so each 8-byte
        // read ends at or before src.len() (checked above), and offsets fit an i32.
        let rows = unsafe {
            [
                _mm256_i32gather_epi64::<1>(base, _mm256_castsi256_si128(top_at)),
                _mm256_i32gather_epi64::<1>(base, _mm256_extracti128_si256::<1>(top_at)),
                _mm256_i32gather_epi64::<1>(base, _mm256_castsi256_si128(bottom_at)),
                _mm256_i32gather_epi64::<1>(base, _mm256_extracti128_si256::<1>(bottom_at)),
            ]
        };
        let [top_lo, top_hi, bottom_lo, bottom_hi] = rows;
        let blend = |top: __m256i, bottom: __m256i, pick: __m256i, lanes: __m256i| {
            let wx = _mm256_permutevar8x32_epi32(wx, lanes);
            let wy = _mm256_permutevar8x32_epi32(wy, lanes);
            let h_top = _mm256_madd_epi16(_mm256_shuffle_epi8(top, pick), wx);
            let h_bottom = _mm256_madd_epi16(_mm256_shuffle_epi8(bottom, pick), wx);
            // (top − 2¹⁵, bottom − 2¹⁵) as an i16 pair (both are below 2¹⁶).
            let pair = _mm256_xor_si256(
                _mm256_or_si256(h_top, _mm256_slli_epi32::<16>(h_bottom)),
                bias,
            );
            _mm256_srli_epi32::<{ WEIGHT_BITS as i32 }>(_mm256_add_epi32(
                _mm256_madd_epi16(pair, wy),
                round,
            ))
        };
        let p02 = blend(top_lo, bottom_lo, pairs_first, lanes_of[0]);
        let p13 = blend(top_lo, bottom_lo, pairs_second, lanes_of[1]);
        let p46 = blend(top_hi, bottom_hi, pairs_first, lanes_of[2]);
        let p57 = blend(top_hi, bottom_hi, pairs_second, lanes_of[3]);
        // [p0 p1 p4 p5 | p2 p3 p6 p7] as RGB0 bytes → p0..p7 → 24 packed bytes.
        let bytes = _mm256_packus_epi16(_mm256_packs_epi32(p02, p13), _mm256_packs_epi32(p46, p57));
        let bytes = _mm256_permutevar8x32_epi32(bytes, order);
        let bytes = _mm256_permutevar8x32_epi32(_mm256_shuffle_epi8(bytes, compact), join);
        // SAFETY: `out` is exactly 24 bytes: 16 then 8 at offset 16.
        unsafe {
            _mm_storeu_si128(out.as_mut_ptr().cast(), _mm256_castsi256_si128(bytes));
            _mm_storel_epi64(
                out.as_mut_ptr().add(16).cast(),
                _mm256_extracti128_si256::<1>(bytes),
            );
        }
    }
    let done = groups * 8;
    remap_span_rgb8(map, src, &mut dst[3 * done..], first_pixel + done);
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
    run::<u8, 3>(map, src, dst, 1, rgb8_span(Kernels::Auto))
}

/// [`remap_threads`] of interleaved RGB8.
pub fn remap_rgb8_threads(
    map: &UndistortMap,
    src: &[u8],
    dst: &mut [u8],
    threads: usize,
) -> Result<(), UndistortError> {
    run::<u8, 3>(map, src, dst, threads, rgb8_span(Kernels::Auto))
}

/// [`remap_rgb8_threads`] with the kernels chosen (tests pin each SIMD path to
/// [`Kernels::Portable`]; all give the same bytes).
pub fn remap_rgb8_with(
    kernels: Kernels,
    map: &UndistortMap,
    src: &[u8],
    dst: &mut [u8],
    threads: usize,
) -> Result<(), UndistortError> {
    run::<u8, 3>(map, src, dst, threads, rgb8_span(kernels))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_no_gather_switch_reads_its_values() {
        for v in ["1", "true", " YES ", "on"] {
            assert_eq!(no_gather_setting(Some(v)), Ok(true), "{v}");
        }
        for v in [
            None,
            Some(""),
            Some("0"),
            Some("no"),
            Some(" False"),
            Some("off"),
        ] {
            assert_eq!(no_gather_setting(v), Ok(false), "{v:?}");
        }
        for v in ["avx2", "2", "ture", "-1"] {
            let e = no_gather_setting(Some(v)).expect_err(v);
            let text = e.to_string();
            assert!(
                text.contains(NO_GATHER_ENV) && text.contains(v) && text.contains("true"),
                "{text}"
            );
        }
    }
    use proptest::prelude::*;

    /// Every RGB8 span function this target has, with its name.
    fn rgb8_kernels() -> Vec<(&'static str, SpanFn<u8>)> {
        let mut all: Vec<(&'static str, SpanFn<u8>)> = vec![("portable", remap_span::<u8, 3>)];
        #[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
        {
            all.push(("sse2", remap_span_rgb8));
            // A box without AVX2 (Atom, Celeron J) runs SSE2, which is checked above; the
            // AVX2 kernel is checked where the CPU has it, and the test says when it is not.
            if Kernels::Avx2.available() {
                all.push(("avx2", remap_span_rgb8_avx2));
            } else {
                eprintln!("no AVX2 on this CPU: the AVX2 remap kernel is not exercised");
            }
        }
        #[cfg(target_arch = "aarch64")]
        all.push(("neon", remap_span_rgb8_neon));
        all
    }

    fn warp_and_image(
        (sw, sh, dw, dh): (u32, u32, u32, u32),
        [a, b, c, d, tx, ty]: [f64; 6],
        seed: u32,
    ) -> (UndistortMap, Vec<u8>) {
        let map = UndistortMap::from_fn(sw, sh, (dw, dh), |u, v| {
            Point2::new(a * u + b * v + tx, c * u + d * v + ty)
        })
        .unwrap();
        let src: Vec<u8> = (0..sw * sh * 3)
            .map(|i| ((i ^ seed).wrapping_mul(2_654_435_761) >> 11) as u8)
            .collect();
        (map, src)
    }

    #[test]
    fn every_rgb8_kernel_matches_the_portable_blend_on_extremes() {
        // All-255 and a 0/255 checkerboard: the largest sums the exact arithmetic must hold.
        let (sw, sh) = (67u32, 41u32);
        let map = UndistortMap::from_fn(sw, sh, (61, 37), |u, v| {
            Point2::new(u * 1.07 + 0.3, v * 1.05 + 0.6)
        })
        .unwrap();
        for src in [
            vec![255u8; (sw * sh * 3) as usize],
            (0..sw * sh * 3)
                .map(|i| {
                    if (i / 3 + i / 3 / sw) % 2 == 0 {
                        255
                    } else {
                        0
                    }
                })
                .collect(),
        ] {
            let n = 61 * 37 * 3;
            let mut want = vec![7u8; n];
            run::<u8, 3>(&map, &src, &mut want, 1, remap_span::<u8, 3>).unwrap();
            for (name, span) in rgb8_kernels() {
                let mut got = vec![9u8; n];
                run::<u8, 3>(&map, &src, &mut got, 1, span).unwrap();
                assert!(got == want, "{name} differs from the portable blend");
            }
        }
    }

    proptest! {
        /// Each RGB8 kernel (SSE2 and AVX2 on x86_64, NEON on aarch64), at 1 to 4 threads,
        /// against the portable blend on random warps: scaled, sheared, shifted partly
        /// outside the source (groups of 8 with outside pixels go one by one), widths not a
        /// multiple of 8, taps next to the end of the buffer.
        #[test]
        fn every_rgb8_kernel_is_bit_identical_on_random_warps(
            sw in 2u32..90, sh in 2u32..40, dw in 1u32..90, dh in 1u32..30,
            a in 0.3f64..2.5, b in -0.5f64..0.5, c in -0.5f64..0.5, d in 0.3f64..2.5,
            tx in -8.0f64..8.0, ty in -8.0f64..8.0, seed in any::<u32>(), threads in 1usize..5,
        ) {
            let (map, src) = warp_and_image((sw, sh, dw, dh), [a, b, c, d, tx, ty], seed);
            let n = (dw * dh * 3) as usize;
            let mut want = vec![1u8; n];
            run::<u8, 3>(&map, &src, &mut want, 1, remap_span::<u8, 3>).unwrap();
            for (name, span) in rgb8_kernels() {
                let mut got = vec![2u8; n];
                run::<u8, 3>(&map, &src, &mut got, threads, span).unwrap();
                prop_assert!(got == want, "{} at {} threads differs", name, threads);
            }
            let mut auto = vec![3u8; n];
            remap_rgb8_with(Kernels::Auto, &map, &src, &mut auto, threads).unwrap();
            prop_assert!(auto == want, "dispatched kernel differs");
        }
    }
}
