//! Heat spots per S1 §2.4.1 ([`find_heat_spots`]): regions hotter than `k` times the hottest,
//! kept where enough neighbours are hot too, grouped into spots with a temperature-weighted
//! centroid. A spot's level is typed ([`SpotLevel`]): °C only from a °C field.

use serde::{Deserialize, Serialize};

use super::IrView;

/// Heat-spot parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeatParams {
    /// Sub-region side as a share of the image's shorter side (S1 Eq. 11 `p_r`).
    pub region_ratio: f32,
    /// Proportionality coefficient `k` of S1 Eq. 10: hot when `R_i > k · R_max`.
    pub k: f32,
    /// On radiometric input, a region is hot only if its mean is also ≥ this (°C).
    pub min_temperature_c: f32,
    /// Hot neighbours (of 8) a hot region needs to be part of a heat source (S1: 4).
    pub min_hot_neighbours: u8,
    /// Spots with fewer hot pixels are dropped (noise).
    pub min_pixels: u32,
    /// At most this many spots per frame (hottest kept).
    pub max_spots: usize,
}

impl Default for HeatParams {
    /// 2-px regions at 512 rows (p_r = 1/256) and k = 0.7 find the 6–8 px animals of the
    /// aerial 8-bit test frame; 45 °C absolute (hot equipment); S1's 4 of 8 neighbours.
    fn default() -> Self {
        Self {
            region_ratio: 1.0 / 256.0,
            k: 0.7,
            min_temperature_c: 45.0,
            min_hot_neighbours: 4,
            min_pixels: 4,
            max_spots: 32,
        }
    }
}

/// How hot a spot is: in °C from a radiometric field, or as the relative 0–255 level of a
/// palette or grey frame, which is not a temperature and never reads as one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum SpotLevel {
    /// Peak and mean over the spot's hot pixels, °C.
    Celsius { peak_c: f32, mean_c: f32 },
    /// Peak and mean relative level (0–255, proportional to temperature per S1), no unit.
    Relative { peak: f32, mean: f32 },
}

impl SpotLevel {
    /// The peak in the field's own scale (°C or relative), for ranking spots of one frame.
    pub fn peak_value(&self) -> f32 {
        match *self {
            SpotLevel::Celsius { peak_c, .. } => peak_c,
            SpotLevel::Relative { peak, .. } => peak,
        }
    }
}

/// One heat spot in IR pixel coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeatSpotPx {
    /// `[x0, y0, x1, y1]` in pixels (x1, y1 exclusive).
    pub bbox_px: [f32; 4],
    /// Temperature-weighted centroid `[x, y]` in pixels (pixel centres at +0.5).
    pub centroid_px: [f32; 2],
    /// Peak and mean, in °C only when the field was radiometric.
    pub level: SpotLevel,
    /// Number of hot pixels in the spot.
    pub pixels: u32,
}

impl HeatSpotPx {
    /// Peak temperature, °C; `None` for a spot of a non-radiometric frame.
    pub fn peak_c(&self) -> Option<f32> {
        match self.level {
            SpotLevel::Celsius { peak_c, .. } => Some(peak_c),
            SpotLevel::Relative { .. } => None,
        }
    }

    /// Mean temperature over the hot pixels, °C; `None` for a non-radiometric frame.
    pub fn mean_c(&self) -> Option<f32> {
        match self.level {
            SpotLevel::Celsius { mean_c, .. } => Some(mean_c),
            SpotLevel::Relative { .. } => None,
        }
    }
}

/// Reusable buffers for [`find_heat_spots_with`] (no allocation per frame once warm).
#[derive(Debug, Default, Clone)]
pub struct HeatScratch {
    means: Vec<f32>,
    hot: Vec<bool>,
    core: Vec<bool>,
    label: Vec<u32>,
    stack: Vec<u32>,
}

/// Finds heat spots in an IR field (S1 §2.4.1); a °C field also gets the absolute threshold
/// [`HeatParams::min_temperature_c`].
pub fn find_heat_spots(field: IrView<'_>, params: &HeatParams) -> Vec<HeatSpotPx> {
    find_heat_spots_with(field, params, &mut HeatScratch::default())
}

/// [`find_heat_spots`] with caller-owned scratch buffers.
pub fn find_heat_spots_with(
    field: IrView<'_>,
    params: &HeatParams,
    scratch: &mut HeatScratch,
) -> Vec<HeatSpotPx> {
    let (width, height, t, radiometric) = match field {
        IrView::Celsius(c) => (c.width, c.height, &c.celsius, true),
        IrView::Relative(r) => (r.width, r.height, &r.level, false),
    };
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || t.len() < w * h {
        return Vec::new();
    }
    // Eq. 11: square regions of side size_p * p_r.
    let side = ((w.min(h) as f32 * params.region_ratio).round() as usize).max(1);
    let (gw, gh) = (w.div_ceil(side), h.div_ceil(side));
    let n = gw * gh;
    let means = &mut scratch.means;
    means.clear();
    means.resize(n, 0.0);
    // Region sums row by row (cache friendly), then divide by the region's count of finite
    // pixels: a dead (non-finite) pixel neither poisons its region nor counts as cold.
    let mut counts = vec![0u32; n];
    for y in 0..h {
        let row = &t[y * w..(y + 1) * w];
        let at = (y / side) * gw;
        for (gx, chunk) in row.chunks(side).enumerate() {
            let (sum, k) = chunk
                .iter()
                .filter(|v| v.is_finite())
                .fold((0.0f32, 0u32), |(s, k), v| (s + v, k + 1));
            means[at + gx] += sum;
            counts[at + gx] += k;
        }
    }
    for (m, k) in means.iter_mut().zip(&counts) {
        *m = if *k > 0 { *m / *k as f32 } else { f32::NAN };
    }
    let r_max = means.iter().copied().fold(f32::MIN, f32::max);
    // Eq. 10 (and the absolute threshold on radiometric input).
    let mut threshold = params.k * r_max;
    if radiometric {
        threshold = threshold.max(params.min_temperature_c);
    }
    let hot = &mut scratch.hot;
    hot.clear();
    hot.extend(means.iter().map(|&m| m > threshold));
    if radiometric && r_max < params.min_temperature_c {
        return Vec::new();
    }
    // A hot region belongs to a heat source when ≥ min_hot_neighbours of its 8 are hot.
    let core = &mut scratch.core;
    core.clear();
    core.resize(n, false);
    for gy in 0..gh {
        for gx in 0..gw {
            if !hot[gy * gw + gx] {
                continue;
            }
            let mut count = 0u8;
            for dy in -1i32..=1 {
                for dx in -1i32..=1 {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let (nx, ny) = (gx as i32 + dx, gy as i32 + dy);
                    if nx >= 0
                        && ny >= 0
                        && (nx as usize) < gw
                        && (ny as usize) < gh
                        && hot[ny as usize * gw + nx as usize]
                    {
                        count += 1;
                    }
                }
            }
            core[gy * gw + gx] = count >= params.min_hot_neighbours;
        }
    }
    // Connected (8-neighbour) core regions → one spot each; its box covers the core regions
    // and their hot neighbours.
    let label = &mut scratch.label;
    label.clear();
    label.resize(n, 0);
    let stack = &mut scratch.stack;
    let mut spots = Vec::new();
    let mut next_label = 0u32;
    for start in 0..n {
        if !core[start] || label[start] != 0 {
            continue;
        }
        next_label += 1;
        let (mut gx0, mut gy0, mut gx1, mut gy1) = (usize::MAX, usize::MAX, 0usize, 0usize);
        stack.clear();
        stack.push(start as u32);
        label[start] = next_label;
        while let Some(i) = stack.pop() {
            let (gx, gy) = (i as usize % gw, i as usize / gw);
            for dy in -1i32..=1 {
                for dx in -1i32..=1 {
                    let (nx, ny) = (gx as i32 + dx, gy as i32 + dy);
                    if nx < 0 || ny < 0 || nx as usize >= gw || ny as usize >= gh {
                        continue;
                    }
                    let j = ny as usize * gw + nx as usize;
                    if hot[j] {
                        gx0 = gx0.min(nx as usize);
                        gy0 = gy0.min(ny as usize);
                        gx1 = gx1.max(nx as usize);
                        gy1 = gy1.max(ny as usize);
                    }
                    if core[j] && label[j] == 0 {
                        label[j] = next_label;
                        stack.push(j as u32);
                    }
                }
            }
        }
        let (x0, y0) = (gx0 * side, gy0 * side);
        let (x1, y1) = (((gx1 + 1) * side).min(w), ((gy1 + 1) * side).min(h));
        // Pixel statistics over the hot pixels inside the box.
        let (mut sum, mut sw, mut sx, mut sy, mut peak, mut count) =
            (0f64, 0f64, 0f64, 0f64, f32::MIN, 0u32);
        for y in y0..y1 {
            for (x, &v) in t[y * w + x0..y * w + x1].iter().enumerate() {
                if v > threshold {
                    let wgt = (v - threshold) as f64;
                    sum += v as f64;
                    sw += wgt;
                    sx += wgt * ((x0 + x) as f64 + 0.5);
                    sy += wgt * (y as f64 + 0.5);
                    peak = peak.max(v);
                    count += 1;
                }
            }
        }
        if count < params.min_pixels || sw <= 0.0 {
            continue;
        }
        spots.push(HeatSpotPx {
            bbox_px: [x0 as f32, y0 as f32, x1 as f32, y1 as f32],
            centroid_px: [(sx / sw) as f32, (sy / sw) as f32],
            level: if radiometric {
                SpotLevel::Celsius {
                    peak_c: peak,
                    mean_c: (sum / count as f64) as f32,
                }
            } else {
                SpotLevel::Relative {
                    peak,
                    mean: (sum / count as f64) as f32,
                }
            },
            pixels: count,
        });
    }
    spots.sort_by(|a, b| b.level.peak_value().total_cmp(&a.level.peak_value()));
    spots.truncate(params.max_spots);
    spots
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::ThermalImage;
    use crate::thermal::RelativeImage;

    fn field(w: u32, h: u32, f: impl Fn(u32, u32) -> f32) -> ThermalImage {
        let mut c = Vec::new();
        for y in 0..h {
            for x in 0..w {
                c.push(f(x, y));
            }
        }
        ThermalImage {
            width: w,
            height: h,
            celsius: c,
        }
    }

    #[test]
    fn one_hot_square_gives_one_spot_with_centred_centroid() {
        let f = field(64, 64, |x, y| {
            if (20..30).contains(&x) && (40..50).contains(&y) {
                80.0
            } else {
                20.0
            }
        });
        let p = HeatParams {
            region_ratio: 2.0 / 64.0,
            ..HeatParams::default()
        };
        let spots = find_heat_spots(IrView::Celsius(&f), &p);
        assert_eq!(spots.len(), 1, "{spots:?}");
        let s = spots[0];
        assert_eq!(s.bbox_px, [20.0, 40.0, 30.0, 50.0]);
        assert!((s.centroid_px[0] - 25.0).abs() < 1e-3 && (s.centroid_px[1] - 45.0).abs() < 1e-3);
        assert_eq!(s.peak_c(), Some(80.0));
        assert_eq!(s.mean_c(), Some(80.0));
        assert_eq!(s.pixels, 100);
    }

    #[test]
    fn cold_scene_and_lone_pixels_give_nothing() {
        let cold = field(32, 32, |x, _| 20.0 + x as f32 * 0.1);
        assert!(find_heat_spots(IrView::Celsius(&cold), &HeatParams::default()).is_empty());
        // A single hot pixel has no hot neighbours (1-px regions).
        let lone = field(32, 32, |x, y| if x == 5 && y == 5 { 200.0 } else { 10.0 });
        let p = HeatParams {
            region_ratio: 1.0 / 32.0,
            ..HeatParams::default()
        };
        let lone = RelativeImage {
            width: lone.width,
            height: lone.height,
            level: lone.celsius,
        };
        assert!(find_heat_spots(IrView::Relative(&lone), &p).is_empty());
    }

    #[test]
    fn two_separate_sources_are_two_spots() {
        let f = field(80, 40, |x, y| {
            let a = (5..15).contains(&x) && (5..15).contains(&y);
            let b = (50..62).contains(&x) && (20..30).contains(&y);
            if a {
                100.0
            } else if b {
                90.0
            } else {
                25.0
            }
        });
        let p = HeatParams {
            region_ratio: 2.0 / 40.0,
            ..HeatParams::default()
        };
        let spots = find_heat_spots(IrView::Celsius(&f), &p);
        assert_eq!(spots.len(), 2, "{spots:?}");
        assert_eq!(spots[0].peak_c(), Some(100.0));
    }

    #[test]
    fn a_relative_field_never_gives_celsius() {
        // The same hot square as 8-bit levels (255 on 20): spots, but no temperature.
        let f = field(64, 64, |x, y| {
            if (20..30).contains(&x) && (40..50).contains(&y) {
                255.0
            } else {
                20.0
            }
        });
        let rel = RelativeImage {
            width: f.width,
            height: f.height,
            level: f.celsius,
        };
        let p = HeatParams {
            region_ratio: 2.0 / 64.0,
            ..HeatParams::default()
        };
        let spots = find_heat_spots(IrView::Relative(&rel), &p);
        assert_eq!(spots.len(), 1, "{spots:?}");
        assert_eq!(spots[0].peak_c(), None);
        assert_eq!(spots[0].mean_c(), None);
        assert_eq!(
            spots[0].level,
            SpotLevel::Relative {
                peak: 255.0,
                mean: 255.0
            }
        );
    }
}
