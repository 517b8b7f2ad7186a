//! Integer box reduction of RGB8: output pixel `(i, j)` is the rounded mean of the raw
//! pixels of block `[i·f, i·f + f) × [j·f, j·f + f)` (blocks at the right and bottom edge
//! may be narrower; they average what they hold). This is exact area averaging for an
//! integer factor, and the first level of [`super::composed`].
//!
//! One pass over the source: the `f` rows of a block row are summed into a u16 row (plain
//! loops the compiler vectorises), then each block's `f` columns; the mean is a multiply by
//! an f32 reciprocal and a round (values stay below 2^24, so it is exact to the rounding).

use super::{ResampleError, RgbRef};

/// The largest factor: `f² · 255` must fit the u16 row sums of `f` rows times `f` columns
/// in u32, and f · 255 the u16 row sums.
pub const MAX_FACTOR: u32 = 64;

/// Size `(w, h)` of the reduction of a `width × height` image by `factor`.
pub fn reduced_size(width: u32, height: u32, factor: u32) -> (u32, u32) {
    let f = factor.max(1);
    (width.div_ceil(f), height.div_ceil(f))
}

/// Reusable buffer of [`box_reduce_rgb8`]: one row of column sums.
#[derive(Debug, Clone, Default)]
pub struct ReduceScratch {
    rows: Vec<u16>,
}

/// Box-reduces `src` by `factor` (1..=[`MAX_FACTOR`]) into `dst`, resized to
/// [`reduced_size`] × 3 bytes (no allocation once the size repeats). Returns the size.
pub fn box_reduce_rgb8(
    src: RgbRef<'_>,
    factor: u32,
    scratch: &mut ReduceScratch,
    dst: &mut Vec<u8>,
) -> Result<(u32, u32), ResampleError> {
    let (w, h) = (src.width, src.height);
    if w == 0 || h == 0 || factor == 0 || factor > MAX_FACTOR {
        return Err(ResampleError::ImageSize {
            width: w,
            height: h,
        });
    }
    let (ow, oh) = reduced_size(w, h, factor);
    dst.clear();
    dst.resize(ow as usize * oh as usize * 3, 0);
    if factor == 1 {
        dst.copy_from_slice(src.pixels);
        return Ok((ow, oh));
    }
    match factor {
        2 => reduce_with::<2>(src, scratch, dst),
        3 => reduce_with::<3>(src, scratch, dst),
        4 => reduce_with::<4>(src, scratch, dst),
        _ => reduce_dyn(src, factor as usize, scratch, dst),
    }
    Ok((ow, oh))
}

/// Sums rows `y0..y1` of `src` into `rows` (u16 per byte; at most 64 · 255).
#[inline(always)]
fn sum_rows(src: &[u8], row_len: usize, y0: usize, y1: usize, rows: &mut [u16]) {
    rows.fill(0);
    for y in y0..y1 {
        for (a, &v) in rows.iter_mut().zip(&src[y * row_len..(y + 1) * row_len]) {
            *a += u16::from(v);
        }
    }
}

/// Rounded mean of a block sum over `count` pixels (`inv = 1 / count`).
#[inline(always)]
fn mean(sum: u32, inv: f32) -> u8 {
    // sum < 2^24: exact in f32; the product is within half an ulp of sum / count.
    (sum as f32 * inv + 0.5) as u8
}

/// The reduction with the factor known at compile time (the common 2, 3, 4).
fn reduce_with<const F: usize>(src: RgbRef<'_>, scratch: &mut ReduceScratch, dst: &mut [u8]) {
    let (w, h) = (src.width as usize, src.height as usize);
    let row_len = w * 3;
    scratch.rows.resize(row_len, 0);
    let rows = &mut scratch.rows[..];
    let full_w = w / F;
    let out_row = w.div_ceil(F) * 3;
    for (oy, out) in dst.chunks_exact_mut(out_row).enumerate() {
        let y0 = oy * F;
        let y1 = (y0 + F).min(h);
        sum_rows(src.pixels, row_len, y0, y1, rows);
        let bh = y1 - y0;
        let inv = 1.0 / (F * bh) as f32;
        for (block, o) in rows
            .chunks_exact(3 * F)
            .zip(out.chunks_exact_mut(3))
            .take(full_w)
        {
            let mut s = [0u32; 3];
            for p in block.chunks_exact(3) {
                s[0] += u32::from(p[0]);
                s[1] += u32::from(p[1]);
                s[2] += u32::from(p[2]);
            }
            o[0] = mean(s[0], inv);
            o[1] = mean(s[1], inv);
            o[2] = mean(s[2], inv);
        }
        if full_w * F < w {
            edge_block(&rows[full_w * F * 3..], bh, &mut out[full_w * 3..]);
        }
    }
}

/// The last, narrower block of a block row.
fn edge_block(cols: &[u16], bh: usize, o: &mut [u8]) {
    let n = cols.len() / 3;
    let inv = 1.0 / (n * bh) as f32;
    let mut s = [0u32; 3];
    for p in cols.chunks_exact(3) {
        for c in 0..3 {
            s[c] += u32::from(p[c]);
        }
    }
    for c in 0..3 {
        o[c] = mean(s[c], inv);
    }
}

/// The reduction for any factor.
fn reduce_dyn(src: RgbRef<'_>, f: usize, scratch: &mut ReduceScratch, dst: &mut [u8]) {
    let (w, h) = (src.width as usize, src.height as usize);
    let row_len = w * 3;
    scratch.rows.resize(row_len, 0);
    let rows = &mut scratch.rows[..];
    let out_row = w.div_ceil(f) * 3;
    for (oy, out) in dst.chunks_exact_mut(out_row).enumerate() {
        let y0 = oy * f;
        let y1 = (y0 + f).min(h);
        sum_rows(src.pixels, row_len, y0, y1, rows);
        for (block, o) in rows.chunks(3 * f).zip(out.chunks_exact_mut(3)) {
            edge_block(block, y1 - y0, o);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The definition: the rounded mean of each block, in f64.
    fn reference(src: &[u8], w: usize, h: usize, f: usize) -> Vec<u8> {
        let (ow, oh) = (w.div_ceil(f), h.div_ceil(f));
        let mut out = vec![0u8; ow * oh * 3];
        for oy in 0..oh {
            for ox in 0..ow {
                for c in 0..3 {
                    let (mut s, mut n) = (0f64, 0f64);
                    for y in oy * f..((oy + 1) * f).min(h) {
                        for x in ox * f..((ox + 1) * f).min(w) {
                            s += f64::from(src[(y * w + x) * 3 + c]);
                            n += 1.0;
                        }
                    }
                    out[(oy * ow + ox) * 3 + c] = (s / n + 0.5).floor() as u8;
                }
            }
        }
        out
    }

    proptest! {
        #[test]
        fn box_reduction_is_the_rounded_block_mean(w in 1u32..70, h in 1u32..40,
                                                   f in 1u32..9, seed in any::<u32>()) {
            let src: Vec<u8> = (0..w * h * 3)
                .map(|i| ((i ^ seed).wrapping_mul(2_654_435_761) >> 24) as u8)
                .collect();
            let mut dst = Vec::new();
            let size = box_reduce_rgb8(RgbRef::new(&src, w, h).unwrap(), f,
                                       &mut ReduceScratch::default(), &mut dst).unwrap();
            prop_assert_eq!(size, reduced_size(w, h, f));
            prop_assert_eq!(dst, reference(&src, w as usize, h as usize, f as usize));
        }
    }

    #[test]
    fn flat_stays_flat_and_bad_factors_are_errors() {
        let src = vec![77u8; 1920 * 1080 * 3];
        let mut dst = Vec::new();
        let mut scratch = ReduceScratch::default();
        let view = RgbRef::new(&src, 1920, 1080).unwrap();
        assert_eq!(
            box_reduce_rgb8(view, 4, &mut scratch, &mut dst).unwrap(),
            (480, 270)
        );
        assert!(dst.iter().all(|&v| v == 77));
        assert!(box_reduce_rgb8(view, 0, &mut scratch, &mut dst).is_err());
        assert!(box_reduce_rgb8(view, MAX_FACTOR + 1, &mut scratch, &mut dst).is_err());
    }
}
