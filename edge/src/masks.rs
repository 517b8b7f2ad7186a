//! Background masks of S0 §2 (Eq. 9–11): green vegetation (G−R > 0 and (G−R)(G−B) > 0),
//! the green view index GVI = green pixels / all pixels, a sky mask and the sky openness
//! index SOI = Σ|sky regions| / N.
//!
//! Sky: S0 segments by colour homogeneity; we take the pixels that are bright and bluish or
//! bright and unsaturated (overcast) and keep only the connected regions that touch the top
//! edge of the image, which removes white helmets, vests and walls below the horizon.

use serde::{Deserialize, Serialize};

/// Sky colour thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkyParams {
    /// Minimum brightness (max of R, G, B) of a sky pixel.
    pub min_brightness: u8,
    /// Maximum saturation (max−min) of an overcast sky pixel.
    pub max_grey_saturation: u8,
}

impl Default for SkyParams {
    fn default() -> Self {
        Self {
            min_brightness: 130,
            max_grey_saturation: 30,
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

/// Whether a pixel has sky colour (before the top-edge connectivity rule).
#[inline]
fn is_sky_colour(r: u8, g: u8, b: u8, p: &SkyParams) -> bool {
    let hi = r.max(g).max(b);
    let lo = r.min(g).min(b);
    if hi < p.min_brightness {
        return false;
    }
    let bluish = b >= g && g >= r.saturating_sub(10) && b > r;
    bluish || hi - lo <= p.max_grey_saturation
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
    sky: Vec<u8>,
    stack: Vec<u32>,
}

/// Writes the sky mask (1 = sky) into `scratch` and returns the SOI.
fn sky_soi(img: &image::RgbImage, p: &SkyParams, scratch: &mut MaskScratch) -> f32 {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw = img.as_raw();
    // 0 = not sky colour, 1 = sky colour, 2 = sky (connected to the top edge).
    let sky = &mut scratch.sky;
    sky.clear();
    sky.extend(
        raw.chunks_exact(3)
            .map(|q| is_sky_colour(q[0], q[1], q[2], p) as u8),
    );
    let stack = &mut scratch.stack;
    stack.clear();
    for (x, v) in sky.iter_mut().take(w).enumerate() {
        if *v == 1 {
            *v = 2;
            stack.push(x as u32);
        }
    }
    let mut count = 0usize;
    while let Some(i) = stack.pop() {
        count += 1;
        let (x, y) = (i as usize % w, i as usize / w);
        let visit = |j: usize, sky: &mut Vec<u8>, stack: &mut Vec<u32>| {
            if sky[j] == 1 {
                sky[j] = 2;
                stack.push(j as u32);
            }
        };
        if x > 0 {
            visit(i as usize - 1, sky, stack);
        }
        if x + 1 < w {
            visit(i as usize + 1, sky, stack);
        }
        if y > 0 {
            visit(i as usize - w, sky, stack);
        }
        if y + 1 < h {
            visit(i as usize + w, sky, stack);
        }
    }
    count as f32 / (w * h).max(1) as f32
}

/// GVI and SOI of one RGB frame.
pub fn mask_fractions(img: &image::RgbImage, sky: &SkyParams) -> MaskFractions {
    mask_fractions_with(img, sky, &mut MaskScratch::default())
}

/// [`mask_fractions`] with caller-owned buffers (no allocation per frame once warm).
pub fn mask_fractions_with(
    img: &image::RgbImage,
    sky: &SkyParams,
    scratch: &mut MaskScratch,
) -> MaskFractions {
    let n = (img.width() as usize * img.height() as usize).max(1);
    let green = img
        .as_raw()
        .chunks_exact(3)
        .filter(|p| is_vegetation(p[0], p[1], p[2]))
        .count();
    MaskFractions {
        gvi: green as f32 / n as f32,
        soi: sky_soi(img, sky, scratch),
    }
}

/// The sky mask of the last [`mask_fractions_with`] call (1 = sky), row-major.
pub fn sky_mask(scratch: &MaskScratch) -> impl Iterator<Item = bool> + '_ {
    scratch.sky.iter().map(|&v| v == 2)
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
