//! Undistortion: OpenCV's `getOptimalNewCameraMatrix` (`alpha`, valid ROI), a precomputed
//! fixed-point [`UndistortMap`] (`initUndistortRectifyMap` with R = I) and bilinear
//! [`remap`] of RGB8, Gray8, Gray16 and f32 images into caller-supplied buffers.
//!
//! Sampling follows `cv2.remap(INTER_LINEAR, BORDER_CONSTANT, 0)`: source coordinates are
//! quantised to 1/256 pixel, weights are 16-bit fixed point, taps that fall outside the
//! source read as 0, integer results are rounded to nearest.

use nalgebra::{Point2, Vector2};

use crate::camera::{Camera, Intrinsics};

/// Sub-pixel bits of the map: 1/256 px (OpenCV 4's `INTER_BITS` is 5; OpenCV 5's remap
/// interpolates in floating point, which 8 bits matches to within rounding).
pub const MAP_FRAC_BITS: u32 = 8;
const FRAC_ONE: u32 = 1 << MAP_FRAC_BITS;
const WEIGHT_BITS: u32 = 2 * MAP_FRAC_BITS;
const OUTSIDE: u32 = u32::MAX;

/// Errors of the undistortion module.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UndistortError {
    /// A buffer's length does not match the map's image size.
    #[error("{which} buffer has {actual} elements, the map needs {expected} ({width}×{height}×{channels})")]
    BufferSize {
        /// "source" or "destination".
        which: &'static str,
        /// Elements supplied.
        actual: usize,
        /// Elements required.
        expected: usize,
        /// Image width, pixels.
        width: u32,
        /// Image height, pixels.
        height: u32,
        /// Channels per pixel.
        channels: usize,
    },
    /// An image side is zero or too large for the 32-bit map indices.
    #[error("unsupported image size {width}×{height}")]
    ImageSize {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
}

/// An integer pixel rectangle (OpenCV's `cv::Rect`: x, y, width, height).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Roi {
    /// Left column.
    pub x: i32,
    /// Top row.
    pub y: i32,
    /// Width, pixels.
    pub width: i32,
    /// Height, pixels.
    pub height: i32,
}

/// A rectangle in floating point (normalised or pixel coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
struct RectF {
    x: f64,
    y: f64,
    width: f64,
    height: f64,
}

/// OpenCV's `undistortPoints` with its default 5 fixed-point iterations (what OpenCV uses
/// inside `getOptimalNewCameraMatrix`), for bit-compatible new camera matrices.
fn undistort_opencv_5_iterations(camera: &Camera, pixel: &Point2<f64>) -> Vector2<f64> {
    let d = camera.dist;
    let pd = camera.k.normalized_from_pixel(pixel);
    let (mut x, mut y) = (pd.x, pd.y);
    for _ in 0..5 {
        let r2 = x * x + y * y;
        let icdist = 1.0 / (1.0 + ((d.k3 * r2 + d.k2) * r2 + d.k1) * r2);
        if icdist < 0.0 {
            return pd;
        }
        let dx = 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
        let dy = d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
        x = (pd.x - dx) * icdist;
        y = (pd.y - dy) * icdist;
    }
    Vector2::new(x, y)
}

/// OpenCV's `getUndistortRectangles`: inscribed and circumscribed rectangles of the
/// undistorted 9×9 grid over the image, in `k_out` pixels (identity = normalised).
fn undistort_rectangles(camera: &Camera, k_out: Option<&Intrinsics>) -> (RectF, RectF) {
    const N: u32 = 9;
    let (mut ix0, mut ix1, mut iy0, mut iy1) = (f64::MIN, f64::MAX, f64::MIN, f64::MAX);
    let (mut ox0, mut ox1, mut oy0, mut oy1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for gy in 0..N {
        for gx in 0..N {
            let pixel = Point2::new(
                f64::from(gx) * f64::from(camera.width - 1) / f64::from(N - 1),
                f64::from(gy) * f64::from(camera.height - 1) / f64::from(N - 1),
            );
            let n = undistort_opencv_5_iterations(camera, &pixel);
            let p = match k_out {
                Some(k) => k.pixel_from_normalized(&n).coords,
                None => n,
            };
            // OpenCV keeps these bounds in float.
            let (px, py) = (f64::from(p.x as f32), f64::from(p.y as f32));
            ox0 = ox0.min(px);
            ox1 = ox1.max(px);
            oy0 = oy0.min(py);
            oy1 = oy1.max(py);
            if gx == 0 {
                ix0 = ix0.max(px);
            }
            if gx == N - 1 {
                ix1 = ix1.min(px);
            }
            if gy == 0 {
                iy0 = iy0.max(py);
            }
            if gy == N - 1 {
                iy1 = iy1.min(py);
            }
        }
    }
    (
        RectF {
            x: ix0,
            y: iy0,
            width: ix1 - ix0,
            height: iy1 - iy0,
        },
        RectF {
            x: ox0,
            y: oy0,
            width: ox1 - ox0,
            height: oy1 - oy0,
        },
    )
}

/// OpenCV's `getOptimalNewCameraMatrix(K, D, size, alpha, new_size)` (principal point not
/// forced to the centre): `alpha = 0` keeps only valid pixels (no black border), `alpha = 1`
/// keeps every source pixel, values between interpolate. Returns the new intrinsics and the
/// region of the undistorted image where every pixel is valid.
pub fn new_camera_matrix(camera: &Camera, alpha: f64, new_size: (u32, u32)) -> (Intrinsics, Roi) {
    let (inner, outer) = undistort_rectangles(camera, None);
    let (w, h) = (f64::from(new_size.0), f64::from(new_size.1));
    let fx0 = (w - 1.0) / inner.width;
    let fy0 = (h - 1.0) / inner.height;
    let cx0 = -fx0 * inner.x;
    let cy0 = -fy0 * inner.y;
    let fx1 = (w - 1.0) / outer.width;
    let fy1 = (h - 1.0) / outer.height;
    let cx1 = -fx1 * outer.x;
    let cy1 = -fy1 * outer.y;
    let k = Intrinsics {
        fx: fx0 * (1.0 - alpha) + fx1 * alpha,
        fy: fy0 * (1.0 - alpha) + fy1 * alpha,
        cx: cx0 * (1.0 - alpha) + cx1 * alpha,
        cy: cy0 * (1.0 - alpha) + cy1 * alpha,
    };
    let (inner_px, _) = undistort_rectangles(camera, Some(&k));
    // cv::Rect_<double> -> cv::Rect rounds each field, then intersects with the image.
    let (rx, ry) = (inner_px.x.round(), inner_px.y.round());
    let (rw, rh) = (inner_px.width.round(), inner_px.height.round());
    let x0 = rx.max(0.0);
    let y0 = ry.max(0.0);
    let x1 = (rx + rw).min(w);
    let y1 = (ry + rh).min(h);
    let roi = if x1 > x0 && y1 > y0 {
        Roi {
            x: x0 as i32,
            y: y0 as i32,
            width: (x1 - x0) as i32,
            height: (y1 - y0) as i32,
        }
    } else {
        Roi::default()
    };
    (k, roi)
}

/// Ideal pixels (through `new_k`, no distortion) of distorted pixels: OpenCV's
/// `undistortPoints(src, K, D, R=None, P=new_k)` run to convergence.
pub fn undistort_points(
    camera: &Camera,
    new_k: &Intrinsics,
    pixels: &[Point2<f64>],
    out: &mut Vec<Point2<f64>>,
) {
    out.clear();
    out.extend(
        pixels
            .iter()
            .map(|p| new_k.pixel_from_normalized(&camera.undistort_to_normalized(p))),
    );
}

/// Distorted source pixel of an ideal pixel through `new_k` (inverse of
/// [`undistort_points`]); `None` only for non-finite input.
pub fn distort_point(
    camera: &Camera,
    new_k: &Intrinsics,
    ideal_pixel: &Point2<f64>,
) -> Option<Point2<f64>> {
    let n = new_k.normalized_from_pixel(ideal_pixel);
    let p = camera.pixel_from_normalized(camera.dist.distort(n));
    (p.x.is_finite() && p.y.is_finite()).then_some(p)
}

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

/// The RGB8 span function: SSE2 on x86_64, scalar elsewhere.
fn rgb8_span() -> SpanFn<u8> {
    #[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
    {
        remap_span_rgb8
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "sse2")))]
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Distortion;
    use proptest::prelude::*;

    fn camera() -> Camera {
        Camera::new(
            64,
            48,
            Intrinsics {
                fx: 50.0,
                fy: 51.0,
                cx: 32.3,
                cy: 23.8,
            },
            Distortion::from_array([-0.3, 0.1, 0.001, -0.0005, 0.0]),
        )
    }

    #[test]
    fn identity_map_copies_every_format() {
        let (w, h) = (7u32, 5u32);
        let map = UndistortMap::from_fn(w, h, (w, h), Point2::new).unwrap();
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut out = vec![0u8; rgb.len()];
        remap_rgb8(&map, &rgb, &mut out).unwrap();
        assert_eq!(out, rgb);
        let g16: Vec<u16> = (0..w * h).map(|i| (i * 4099 % 65521) as u16).collect();
        let mut out16 = vec![0u16; g16.len()];
        remap_gray16(&map, &g16, &mut out16).unwrap();
        assert_eq!(out16, g16);
        let g8: Vec<u8> = rgb.iter().step_by(3).copied().collect();
        let mut out8 = vec![0u8; g8.len()];
        remap_gray8(&map, &g8, &mut out8).unwrap();
        assert_eq!(out8, g8);
    }

    #[test]
    fn half_pixel_shift_averages_and_border_reads_zero() {
        let map = UndistortMap::from_fn(4, 1, (4, 1), |u, v| Point2::new(u + 0.5, v)).unwrap();
        let src = [10u16, 20, 30, 40];
        let mut dst = [0u16; 4];
        remap_gray16(&map, &src, &mut dst).unwrap();
        // Height 1: the lower taps are outside (0) but have weight 0; the last pixel blends 40 with 0.
        assert_eq!(dst, [15, 25, 35, 20]);
        let far = UndistortMap::from_fn(4, 1, (4, 1), |u, _| Point2::new(u + 100.0, 0.0)).unwrap();
        remap_gray16(&far, &src, &mut dst).unwrap();
        assert_eq!(dst, [0; 4]);
    }

    #[test]
    fn wrong_buffer_sizes_are_errors() {
        let map = UndistortMap::new(&camera(), &camera().k, (64, 48)).unwrap();
        let src = vec![0u8; 64 * 48 * 3];
        let mut dst = vec![0u8; 10];
        assert!(matches!(
            remap_rgb8(&map, &src, &mut dst),
            Err(UndistortError::BufferSize {
                which: "destination",
                ..
            })
        ));
        let mut dst = vec![0u8; 64 * 48];
        assert!(matches!(
            remap_rgb8(&map, &src[..5], &mut dst),
            Err(UndistortError::BufferSize {
                which: "source",
                ..
            })
        ));
        assert!(UndistortMap::from_fn(0, 4, (4, 4), Point2::new).is_err());
    }

    #[test]
    fn alpha_interpolates_between_no_border_and_all_pixels() {
        let cam = camera();
        let (k0, roi0) = new_camera_matrix(&cam, 0.0, (64, 48));
        let (k5, _) = new_camera_matrix(&cam, 0.5, (64, 48));
        let (k1, roi1) = new_camera_matrix(&cam, 1.0, (64, 48));
        assert!(k0.fx > k5.fx && k5.fx > k1.fx, "{k0:?} {k5:?} {k1:?}");
        assert!((k5.fx - 0.5 * (k0.fx + k1.fx)).abs() < 1e-12);
        assert_eq!((roi0.x, roi0.y), (0, 0));
        assert!(roi1.width < 64 && roi1.height < 48 && roi1.x > 0);
        // alpha 0: every destination pixel of the valid ROI reads inside the source.
        let map = UndistortMap::new(&cam, &k0, (64, 48)).unwrap();
        for v in 1..47 {
            for u in 1..63 {
                assert!(
                    map.source_pixel(u, v).is_some(),
                    "({u},{v}) outside with alpha 0"
                );
            }
        }
    }

    #[test]
    fn rgb8_fast_path_is_bit_identical_to_scalar() {
        let cam = camera();
        let (k, _) = new_camera_matrix(&cam, 0.7, (64, 48));
        let map = UndistortMap::new(&cam, &k, (64, 48)).unwrap();
        let src: Vec<u8> = (0..64u32 * 48 * 3)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        let mut fast = vec![1u8; src.len()];
        let mut scalar = vec![2u8; src.len()];
        let mut threaded = vec![3u8; src.len()];
        remap_rgb8(&map, &src, &mut fast).unwrap();
        remap::<u8, 3>(&map, &src, &mut scalar).unwrap();
        remap_rgb8_threads(&map, &src, &mut threaded, 2).unwrap();
        assert_eq!(fast, scalar);
        assert_eq!(threaded, scalar);
        // Extreme values exercise the exactness of the f32 vertical pass.
        let white = vec![255u8; src.len()];
        remap_rgb8(&map, &white, &mut fast).unwrap();
        remap::<u8, 3>(&map, &white, &mut scalar).unwrap();
        assert_eq!(fast, scalar);
    }

    proptest! {
        #[test]
        fn map_and_point_functions_agree(u in 0u32..64, v in 0u32..48) {
            let cam = camera();
            let (k, _) = new_camera_matrix(&cam, 1.0, (64, 48));
            let map = UndistortMap::new(&cam, &k, (64, 48)).unwrap();
            let ideal = Point2::new(f64::from(u), f64::from(v));
            let distorted = distort_point(&cam, &k, &ideal).unwrap();
            if let Some(s) = map.source_pixel(u, v) {
                prop_assert!((s - distorted).norm() <= 1.0 / 256.0, "{s:?} vs {distorted:?}");
            }
            let mut back = Vec::new();
            undistort_points(&cam, &k, &[distorted], &mut back);
            prop_assert!((back[0] - ideal).norm() < 1e-6);
        }
    }
}
