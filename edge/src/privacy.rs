//! Privacy masks: polygons per camera, in raw image pixels, blanked in every frame as it
//! leaves its source — before the queue, the pipeline, or anything that could record or
//! send it. A neighbour's garden, a public footpath, the site office's windows (S0 lists
//! privacy zones among the placement constraints) never reach the detector.
//!
//! A pixel is masked when its centre lies inside any polygon (even–odd rule). Colour and
//! 8-bit frames are blanked to black; 16-bit and °C frames to the median of their unmasked
//! pixels, so the blanked area is neither a heat spot nor a cold hole that shifts the
//! statistics heat-spot thresholds are drawn from.

use crate::frame::FrameData;

/// Errors of privacy masks.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PrivacyError {
    /// A polygon with fewer than three corners or a corner that is not finite.
    #[error("privacy polygon {index}: {why}")]
    BadPolygon {
        /// Index of the polygon in its camera's list.
        index: usize,
        /// What is wrong.
        why: &'static str,
    },
    /// The frame is not the size the mask was built for.
    #[error("privacy mask built for {expected:?}, frame is {got:?}")]
    SizeMismatch {
        /// Mask size (width, height).
        expected: (u32, u32),
        /// Frame size.
        got: (u32, u32),
    },
}

/// A mask for one camera: the masked pixels as row spans, built once.
#[derive(Debug, Clone, PartialEq)]
pub struct PrivacyMask {
    width: u32,
    height: u32,
    /// `(row, x0, x1)`: pixels `x0..x1` of `row` are masked.
    spans: Vec<(u32, u32, u32)>,
}

impl PrivacyMask {
    /// The mask of `polygons` (corners `[x, y]` in pixels of the raw image) for frames of
    /// `width × height`; `None` when there are no polygons.
    pub fn new(
        polygons: &[Vec<[f64; 2]>],
        width: u32,
        height: u32,
    ) -> Result<Option<Self>, PrivacyError> {
        if polygons.is_empty() {
            return Ok(None);
        }
        for (index, p) in polygons.iter().enumerate() {
            if p.len() < 3 {
                return Err(PrivacyError::BadPolygon {
                    index,
                    why: "needs at least three corners",
                });
            }
            if p.iter().flatten().any(|v| !v.is_finite()) {
                return Err(PrivacyError::BadPolygon {
                    index,
                    why: "a corner is not a finite number",
                });
            }
        }
        let mut spans = Vec::new();
        let mut crossings: Vec<f64> = Vec::new();
        for row in 0..height {
            let y = f64::from(row) + 0.5;
            crossings.clear();
            for p in polygons {
                for (i, a) in p.iter().enumerate() {
                    let b = p[(i + 1) % p.len()];
                    // Half-open rule: an edge counts when y is in [min, max).
                    if (a[1] <= y) != (b[1] <= y) {
                        let t = (y - a[1]) / (b[1] - a[1]);
                        crossings.push(a[0] + t * (b[0] - a[0]));
                    }
                }
            }
            crossings.sort_by(f64::total_cmp);
            for pair in crossings.chunks_exact(2) {
                // Pixel centres x + 0.5 inside [pair[0], pair[1]).
                let x0 = (pair[0] - 0.5).ceil().clamp(0.0, f64::from(width)) as u32;
                let x1 = (pair[1] - 0.5).ceil().clamp(0.0, f64::from(width)) as u32;
                if x1 > x0 {
                    spans.push((row, x0, x1));
                }
            }
        }
        Ok(Some(Self {
            width,
            height,
            spans,
        }))
    }

    /// Share of the image the mask covers (overlapping polygons counted once per span).
    pub fn masked_fraction(&self) -> f64 {
        let px: u64 = self.spans.iter().map(|&(_, a, b)| u64::from(b - a)).sum();
        px as f64 / (f64::from(self.width) * f64::from(self.height)).max(1.0)
    }

    /// Blanks the masked pixels of `frame` in place.
    pub fn apply(&self, frame: &mut FrameData) -> Result<(), PrivacyError> {
        let got = frame.dimensions();
        if got != (self.width, self.height) {
            return Err(PrivacyError::SizeMismatch {
                expected: (self.width, self.height),
                got,
            });
        }
        let w = self.width as usize;
        match frame {
            FrameData::Rgb(img) => {
                let buf: &mut [u8] = img;
                for &(row, a, b) in &self.spans {
                    let at = (row as usize * w + a as usize) * 3;
                    buf[at..at + (b - a) as usize * 3].fill(0);
                }
            }
            FrameData::Gray8(img) => {
                let buf: &mut [u8] = img;
                for &(row, a, b) in &self.spans {
                    let at = row as usize * w + a as usize;
                    buf[at..at + (b - a) as usize].fill(0);
                }
            }
            FrameData::Gray16(img) => {
                let fill = self.unmasked_median(img.as_raw(), |v| f64::from(*v)) as u16;
                let buf: &mut [u16] = img;
                for &(row, a, b) in &self.spans {
                    let at = row as usize * w + a as usize;
                    buf[at..at + (b - a) as usize].fill(fill);
                }
            }
            FrameData::Thermal(t) => {
                let fill = self.unmasked_median(&t.celsius, |v| f64::from(*v)) as f32;
                for &(row, a, b) in &self.spans {
                    let at = row as usize * w + a as usize;
                    t.celsius[at..at + (b - a) as usize].fill(fill);
                }
            }
        }
        Ok(())
    }

    /// Median of a sample of the unmasked pixels (every 7th one; all masked: the median of
    /// the whole sample).
    fn unmasked_median<T>(&self, data: &[T], value: impl Fn(&T) -> f64) -> f64 {
        let w = self.width as usize;
        let mut masked = vec![false; data.len()];
        for &(row, a, b) in &self.spans {
            let at = row as usize * w + a as usize;
            masked[at..at + (b - a) as usize].fill(true);
        }
        let mut sample: Vec<f64> = data
            .iter()
            .zip(&masked)
            .step_by(7)
            .filter(|(_, m)| !**m)
            .map(|(v, _)| value(v))
            .filter(|v| v.is_finite())
            .collect();
        if sample.is_empty() {
            sample = data.iter().step_by(7).map(&value).collect();
        }
        if sample.is_empty() {
            return 0.0;
        }
        let mid = sample.len() / 2;
        sample.select_nth_unstable_by(mid, f64::total_cmp);
        sample[mid]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::ThermalImage;

    #[test]
    fn a_rectangle_masks_exactly_its_pixels() {
        let rect = vec![vec![[2.0, 1.0], [6.0, 1.0], [6.0, 3.0], [2.0, 3.0]]];
        let mask = PrivacyMask::new(&rect, 8, 5).unwrap().unwrap();
        let mut data = FrameData::Gray8(image::GrayImage::from_pixel(8, 5, image::Luma([200])));
        mask.apply(&mut data).unwrap();
        let FrameData::Gray8(img) = data else {
            unreachable!()
        };
        for y in 0..5 {
            for x in 0..8 {
                let inside = (2..6).contains(&x) && (1..3).contains(&y);
                assert_eq!(img.get_pixel(x, y)[0] == 0, inside, "({x}, {y})");
            }
        }
        assert!((mask.masked_fraction() - 8.0 / 40.0).abs() < 1e-12);
    }

    #[test]
    fn thermal_frames_are_filled_with_the_unmasked_median_and_colour_with_black() {
        let tri = vec![vec![[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]];
        let mask = PrivacyMask::new(&tri, 4, 4).unwrap().unwrap();
        let mut celsius = vec![20.0f32; 16];
        celsius[0] = 95.0; // a hot pixel inside the mask (a person's face)
        let mut t = FrameData::Thermal(ThermalImage {
            width: 4,
            height: 4,
            celsius,
        });
        mask.apply(&mut t).unwrap();
        let FrameData::Thermal(t) = t else {
            unreachable!()
        };
        assert_eq!(t.celsius[0], 20.0);
        let mut rgb = FrameData::Rgb(image::RgbImage::from_pixel(4, 4, image::Rgb([9, 9, 9])));
        mask.apply(&mut rgb).unwrap();
        let FrameData::Rgb(img) = rgb else {
            unreachable!()
        };
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(3, 3).0, [9, 9, 9]);
    }

    #[test]
    fn bad_polygons_and_wrong_sizes_are_errors() {
        assert!(PrivacyMask::new(&[], 4, 4).unwrap().is_none());
        assert!(matches!(
            PrivacyMask::new(&[vec![[0.0, 0.0], [1.0, 1.0]]], 4, 4),
            Err(PrivacyError::BadPolygon { index: 0, .. })
        ));
        assert!(PrivacyMask::new(&[vec![[0.0, 0.0], [f64::NAN, 1.0], [2.0, 0.0]]], 4, 4).is_err());
        let mask = PrivacyMask::new(&[vec![[0.0, 0.0], [9.0, 0.0], [0.0, 9.0]]], 4, 4)
            .unwrap()
            .unwrap();
        let mut small = FrameData::Gray8(image::GrayImage::new(3, 3));
        assert!(matches!(
            mask.apply(&mut small),
            Err(PrivacyError::SizeMismatch { .. })
        ));
        // Corners outside the image are clipped, not an error.
        let mut ok = FrameData::Gray8(image::GrayImage::new(4, 4));
        mask.apply(&mut ok).unwrap();
    }
}
