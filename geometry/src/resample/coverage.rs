//! How a raw (distorted) frame covers one of its undistorted images, pixel by pixel, so that
//! statistics of per-pixel classes of the undistorted image (the masks' fractions, S0 Eq. 9
//! and 11) can be taken on the raw frame without resampling it.
//!
//! Each raw pixel carries a count: how many pixels of the undistorted output have it as their
//! nearest raw pixel (their centre maps closest to its centre). Summing a per-pixel class
//! over the raw frame with these counts gives exactly the class count of the
//! nearest-neighbour undistorted image; the bilinear undistorted image differs from it only on
//! the mixed pixels its interpolation makes. Each raw pixel also says whether its centre lies
//! inside the output image and whether it lies in the output's top row, which is what a
//! connectivity rule "connected to the top edge" of the output needs on the raw grid.

use nalgebra::Point2;

use super::ResampleError;

/// Bits 0–5 of a cell: the pixel's count (output pixels whose nearest raw pixel it is).
pub const COUNT_MASK: u8 = 0x3f;
/// Bit 6 of a cell: the raw pixel's centre maps inside the output image.
pub const INSIDE: u8 = 0x40;
/// Bit 7 of a cell: the raw pixel's centre maps into the output's top row (implies
/// [`INSIDE`]).
pub const TOP: u8 = 0x80;

/// The coverage of a raw frame by one undistorted output: one byte per raw pixel
/// ([`COUNT_MASK`], [`INSIDE`], [`TOP`]), row-major. Built once per camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Coverage {
    raw_size: (u32, u32),
    out_size: (u32, u32),
    cells: Vec<u8>,
    /// Per raw row, the columns `[first, end)` outside which every cell is 0 (no count, not
    /// inside): a raw frame's corners and edges that the undistorted output does not see.
    row_spans: Vec<(u32, u32)>,
}

impl Coverage {
    /// The coverage of raw frames of `raw_size` by an output of `out_size` whose pixel
    /// `(u, v)` (centres at integers) samples the raw frame at `raw_from_out(u, v)` and whose
    /// pixel position of a raw pixel centre is `out_from_raw(x, y)`. An error when a raw pixel
    /// would be the nearest of more than 63 output pixels (an output more than ≈ 8× finer
    /// than the raw frame per axis), or a side is zero or beyond the 32-bit indices.
    pub fn new(
        raw_size: (u32, u32),
        out_size: (u32, u32),
        raw_from_out: impl Fn(f64, f64) -> Point2<f64>,
        out_from_raw: impl Fn(f64, f64) -> Point2<f64>,
    ) -> Result<Self, ResampleError> {
        for (width, height) in [raw_size, out_size] {
            if width == 0
                || height == 0
                || u64::from(width) * u64::from(height) > u64::from(u32::MAX)
            {
                return Err(ResampleError::ImageSize { width, height });
            }
        }
        let (w, h) = (raw_size.0 as usize, raw_size.1 as usize);
        let (ow, oh) = (f64::from(out_size.0), f64::from(out_size.1));
        let mut cells = vec![0u8; w * h];
        for v in 0..out_size.1 {
            for u in 0..out_size.0 {
                let p = raw_from_out(f64::from(u), f64::from(v));
                let (x, y) = (p.x.round(), p.y.round());
                // An output pixel whose nearest raw pixel is outside the frame is black in the
                // undistorted image: it counts in the output's size, on no raw pixel.
                if !(x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64) {
                    continue;
                }
                let c = &mut cells[y as usize * w + x as usize];
                if *c & COUNT_MASK == COUNT_MASK {
                    return Err(ResampleError::Coverage {
                        x: x as u32,
                        y: y as u32,
                    });
                }
                *c += 1;
            }
        }
        for y in 0..h {
            for x in 0..w {
                let q = out_from_raw(x as f64, y as f64);
                let inside = q.x >= -0.5 && q.x < ow - 0.5 && q.y >= -0.5 && q.y < oh - 0.5;
                let c = &mut cells[y * w + x];
                if inside {
                    *c |= INSIDE;
                    if q.y < 0.5 {
                        *c |= TOP;
                    }
                }
            }
        }
        let row_spans = cells
            .chunks_exact(w)
            .map(|row| match row.iter().position(|&c| c != 0) {
                Some(first) => {
                    let end = w - row.iter().rev().position(|&c| c != 0).unwrap_or(0);
                    (first as u32, end as u32)
                }
                None => (0, 0),
            })
            .collect();
        Ok(Self {
            raw_size,
            out_size,
            cells,
            row_spans,
        })
    }

    /// The coverage of a raw frame by itself (no distortion): every pixel counts once.
    pub fn identity(size: (u32, u32)) -> Result<Self, ResampleError> {
        Self::new(size, size, Point2::new, Point2::new)
    }

    /// One byte per raw pixel, row-major: count ([`COUNT_MASK`]), [`INSIDE`], [`TOP`].
    pub fn cells(&self) -> &[u8] {
        &self.cells
    }

    /// The columns of raw row `y` that hold a non-zero cell, as a range (empty when none
    /// does, or `y` is beyond the frame): every cell outside it is 0, so a per-pixel
    /// statistic may skip those pixels.
    pub fn row_span(&self, y: u32) -> std::ops::Range<usize> {
        self.row_spans
            .get(y as usize)
            .map_or(0..0, |&(a, b)| a as usize..b as usize)
    }

    /// Size `(w, h)` of the raw frames.
    pub fn raw_size(&self) -> (u32, u32) {
        self.raw_size
    }

    /// Size `(w, h)` of the output (its pixel count is the denominator of a fraction).
    pub fn out_size(&self) -> (u32, u32) {
        self.out_size
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_counts_each_pixel_once_and_marks_the_top_row() {
        let c = Coverage::identity((5, 3)).expect("coverage");
        for (i, &cell) in c.cells().iter().enumerate() {
            assert_eq!(cell & COUNT_MASK, 1);
            assert_ne!(cell & INSIDE, 0);
            assert_eq!(cell & TOP != 0, i < 5, "cell {i}");
        }
    }

    #[test]
    fn a_twice_finer_output_counts_four_per_raw_pixel_inside() {
        // Output 8×6 over raw 4×3: output (u, v) samples raw ((u − 0.5) / 2, (v − 0.5) / 2).
        let c = Coverage::new(
            (4, 3),
            (8, 6),
            |u, v| Point2::new((u - 0.5) / 2.0 + 0.001, (v - 0.5) / 2.0 + 0.001),
            |x, y| Point2::new(2.0 * x + 0.5, 2.0 * y + 0.5),
        )
        .expect("coverage");
        let total: u32 = c.cells().iter().map(|&b| u32::from(b & COUNT_MASK)).sum();
        assert_eq!(total, 48);
        assert!(
            c.cells().iter().all(|&b| b & COUNT_MASK == 4),
            "{:?}",
            c.cells()
        );
        // Raw row 0 maps to output row 0.5: not the top row (centres below 0.5 are).
        assert!(c.cells().iter().all(|&b| b & TOP == 0));
    }

    #[test]
    fn raw_pixels_outside_the_output_are_neither_counted_nor_inside() {
        // The output is the raw frame's middle 2×1 pixels.
        let c = Coverage::new(
            (4, 3),
            (2, 1),
            |u, v| Point2::new(u + 1.0, v + 1.0),
            |x, y| Point2::new(x - 1.0, y - 1.0),
        )
        .expect("coverage");
        let inside: Vec<usize> = (0..12).filter(|&i| c.cells()[i] & INSIDE != 0).collect();
        assert_eq!(inside, vec![5, 6]);
        assert_eq!(c.cells()[5], 1 | INSIDE | TOP);
        assert_eq!(c.cells()[0], 0);
        // Row 1 holds its only non-zero cells at columns 1 and 2; rows 0 and 2 none.
        assert_eq!(c.row_span(1), 1..3);
        assert_eq!(c.row_span(0), 0..0);
        assert_eq!(c.row_span(2), 0..0);
        assert_eq!(c.row_span(3), 0..0);
    }

    #[test]
    fn row_spans_hold_every_non_zero_cell_of_a_rotated_output() {
        // A 20×14 output rotated 30° inside a 40×30 raw frame: ragged rows.
        let (sin, cos) = 30f64.to_radians().sin_cos();
        let c = Coverage::new(
            (40, 30),
            (20, 14),
            |u, v| {
                let (x, y) = (u - 9.5, v - 6.5);
                Point2::new(19.5 + cos * x - sin * y, 14.5 + sin * x + cos * y)
            },
            |x, y| {
                let (x, y) = (x - 19.5, y - 14.5);
                Point2::new(9.5 + cos * x + sin * y, 6.5 - sin * x + cos * y)
            },
        )
        .expect("coverage");
        let mut spanned = 0;
        for (y, row) in c.cells().chunks_exact(40).enumerate() {
            let span = c.row_span(y as u32);
            for (x, &cell) in row.iter().enumerate() {
                assert!(
                    span.contains(&x) || cell == 0,
                    "({x}, {y}) outside {span:?}"
                );
            }
            if !span.is_empty() {
                assert_ne!(row[span.start], 0);
                assert_ne!(row[span.end - 1], 0);
                spanned += span.len();
            }
        }
        assert!(spanned > 0 && spanned < 40 * 30, "{spanned}");
    }

    #[test]
    fn too_fine_an_output_is_an_error() {
        let e = Coverage::new((1, 1), (9, 9), |_, _| Point2::new(0.0, 0.0), Point2::new);
        assert_eq!(e, Err(ResampleError::Coverage { x: 0, y: 0 }));
    }
}
