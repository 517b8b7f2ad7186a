//! A frame tag burnt into rendered RGB frames (like a camera's timestamp overlay), so the
//! ground-truth detector, which only receives the pipeline's (undistorted) image, knows which
//! frame — hence which instant of the truth — it is looking at, even when the box's bounded
//! queue dropped frames on the way.
//!
//! Layout: a strip of `BITS` black/white square blocks in the distorted image, starting at
//! `(0.2·w, 0.12·h)`; 24 data bits (frame index mod 2²⁴, LSB first) and 4 check bits (sum of
//! the data nibbles mod 16). The reader samples each block centre at its undistorted
//! position, so lens distortion and the remap do not break it.

use geometry::nalgebra::{Point2, Vector2};
use geometry::{Camera, Intrinsics};

/// Data bits of the tag.
pub const DATA_BITS: usize = 24;
/// All bits (data + check).
pub const BITS: usize = DATA_BITS + 4;

/// Geometry of the tag in one camera's distorted image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagLayout {
    /// Top-left corner of the first block, distorted pixels.
    pub origin_px: [u32; 2],
    /// Side of one block, pixels.
    pub block_px: u32,
}

impl TagLayout {
    /// The layout for an image of `width × height`.
    pub fn for_size(width: u32, height: u32) -> Self {
        let block_px = (width / 160).max(4);
        Self {
            origin_px: [width / 5, height * 12 / 100],
            block_px,
        }
    }

    /// Centre of block `i` in distorted pixels.
    fn block_centre(&self, i: usize) -> Point2<f64> {
        let b = self.block_px as f64;
        Point2::new(
            self.origin_px[0] as f64 + (i as f64 + 0.5) * b,
            self.origin_px[1] as f64 + 0.5 * b,
        )
    }
}

fn check_bits(value: u32) -> u32 {
    let mut s = 0;
    for k in 0..DATA_BITS / 4 {
        s += (value >> (4 * k)) & 0xF;
    }
    s & 0xF
}

fn encode(frame_index: u64) -> u32 {
    let v = (frame_index as u32) & ((1 << DATA_BITS) - 1);
    v | (check_bits(v) << DATA_BITS)
}

/// Burns the tag of `frame_index` into `img` (distorted image).
pub fn stamp(img: &mut image::RgbImage, frame_index: u64) {
    let layout = TagLayout::for_size(img.width(), img.height());
    let code = encode(frame_index);
    for i in 0..BITS {
        let on = (code >> i) & 1 == 1;
        let v = if on { 255 } else { 0 };
        for dy in 0..layout.block_px {
            for dx in 0..layout.block_px {
                let x = layout.origin_px[0] + i as u32 * layout.block_px + dx;
                let y = layout.origin_px[1] + dy;
                if x < img.width() && y < img.height() {
                    img.put_pixel(x, y, image::Rgb([v, v, v]));
                }
            }
        }
    }
}

/// Where each block centre lands in the image the detector sees.
#[derive(Debug, Clone)]
pub struct TagReader {
    centres: Vec<Point2<f64>>,
}

impl TagReader {
    /// Reader for images that are the raw (distorted) frames of `camera`.
    pub fn distorted(camera: &Camera) -> Self {
        let layout = TagLayout::for_size(camera.width, camera.height);
        Self {
            centres: (0..BITS).map(|i| layout.block_centre(i)).collect(),
        }
    }

    /// Reader for frames of `camera` undistorted to the pinhole camera `k_new`.
    pub fn undistorted(camera: &Camera, k_new: &Intrinsics) -> Self {
        let layout = TagLayout::for_size(camera.width, camera.height);
        let centres = (0..BITS)
            .map(|i| {
                let n: Vector2<f64> = camera.undistort_to_normalized(&layout.block_centre(i));
                Point2::new(k_new.fx * n.x + k_new.cx, k_new.fy * n.y + k_new.cy)
            })
            .collect();
        Self { centres }
    }

    /// The frame index (mod 2²⁴) in `img`, `None` when the tag is unreadable (black or
    /// glared frame, wrong image).
    pub fn read(&self, img: &image::RgbImage) -> Option<u64> {
        let mut code = 0u32;
        for (i, c) in self.centres.iter().enumerate() {
            let (x, y) = (c.x.round(), c.y.round());
            if x < 0.0 || y < 0.0 || x >= img.width() as f64 || y >= img.height() as f64 {
                return None;
            }
            let p = img.get_pixel(x as u32, y as u32).0;
            let lum = (p[0] as u32 + p[1] as u32 + p[2] as u32) / 3;
            // Blocks are pure black or white; anything in between means no tag here.
            let spread =
                p.iter().max().copied().unwrap_or(0) - p.iter().min().copied().unwrap_or(0);
            if spread > 40 || (60..196).contains(&lum) {
                return None;
            }
            if lum >= 196 {
                code |= 1 << i;
            }
        }
        let data = code & ((1 << DATA_BITS) - 1);
        (code >> DATA_BITS == check_bits(data) && code != 0).then_some(data as u64)
    }
}

/// Recovers a full frame index from its 24-bit tag, given a recent full index `near`.
pub fn unwrap_index(tag: u64, near: u64) -> u64 {
    let m = 1u64 << DATA_BITS;
    let base = near - near % m;
    let candidates = [base.wrapping_sub(m), base, base + m];
    candidates
        .into_iter()
        .map(|c| c.wrapping_add(tag))
        .min_by_key(|c| c.abs_diff(near))
        .unwrap_or(tag)
}

#[cfg(test)]
mod tests {
    use super::*;
    use geometry::Distortion;

    #[test]
    fn tag_round_trips_on_a_raw_frame() {
        let cam = Camera {
            width: 640,
            height: 360,
            k: Intrinsics {
                fx: 500.0,
                fy: 500.0,
                cx: 319.5,
                cy: 179.5,
            },
            dist: Distortion::default(),
        };
        let mut img = image::RgbImage::from_pixel(640, 360, image::Rgb([120, 130, 140]));
        assert_eq!(TagReader::distorted(&cam).read(&img), None);
        for idx in [1u64, 77, 123_456, (1 << 24) - 1] {
            stamp(&mut img, idx);
            assert_eq!(TagReader::distorted(&cam).read(&img), Some(idx));
        }
    }

    #[test]
    fn black_frame_has_no_tag() {
        let cam = Camera {
            width: 320,
            height: 240,
            k: Intrinsics {
                fx: 300.0,
                fy: 300.0,
                cx: 159.5,
                cy: 119.5,
            },
            dist: Distortion::default(),
        };
        let img = image::RgbImage::new(320, 240);
        assert_eq!(TagReader::distorted(&cam).read(&img), None);
    }

    #[test]
    fn unwrap_picks_the_nearest_full_index() {
        let m = 1u64 << DATA_BITS;
        assert_eq!(unwrap_index(5, 3), 5);
        assert_eq!(unwrap_index(m - 2, m + 1), m - 2);
        assert_eq!(unwrap_index(1, m - 1), m + 1);
    }
}
