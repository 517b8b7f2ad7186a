//! Infrared decoding and heat spots.
//!
//! - 16-bit radiometric frames: `celsius = raw * gain + offset` ([`LinearRadiometry`]).
//! - Radiometric FLIR JPEGs: the APP1 "FLIR" segments form an FFF container; its RawData
//!   record holds the raw thermal image (a 16-bit PNG stored little-endian, or raw 16-bit
//!   words), its CameraInfo record the Planck and atmospheric constants; raw → °C with the
//!   standard FLIR formula ([`FlirParams::celsius_from_raw`]). No exiftool at run time.
//! - 8-bit palette or grey frames: S1 takes the R channel as proportional to temperature.
//! - Heat spots per S1 §2.4.1 ([`find_heat_spots`]).

use serde::{Deserialize, Serialize};

use crate::frame::{Gray16Image, ThermalImage};

/// Errors while decoding infrared images.
#[derive(Debug, thiserror::Error)]
pub enum ThermalError {
    /// The bytes are not a JPEG.
    #[error("not a JPEG (no SOI marker)")]
    NotJpeg,
    /// The JPEG carries no APP1 "FLIR" segment.
    #[error("JPEG has no FLIR metadata segments")]
    NoFlirSegments,
    /// A JPEG segment runs past the end of the file.
    #[error("truncated JPEG segment at byte {offset}")]
    TruncatedSegment { offset: usize },
    /// The FFF container header or record directory is malformed.
    #[error("malformed FFF container: {reason}")]
    BadContainer { reason: String },
    /// A required FFF record is missing.
    #[error("FFF container has no {record} record")]
    MissingRecord { record: &'static str },
    /// The raw thermal image could not be decoded.
    #[error("cannot decode the raw thermal image: {reason}")]
    BadRawImage { reason: String },
    /// The image could not be read.
    #[error("cannot decode image: {source}")]
    Image {
        #[from]
        source: image::ImageError,
    },
}

// ---------------------------------------------------------------------------------------------
// Linear radiometric and 8-bit frames
// ---------------------------------------------------------------------------------------------

/// Linear map of a 16-bit radiometric camera: `celsius = raw * gain + offset`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearRadiometry {
    /// °C per raw count.
    pub gain_c_per_count: f32,
    /// °C at raw 0.
    pub offset_c: f32,
}

impl Default for LinearRadiometry {
    /// FLIR Lepton in TLinear mode at 0.01 K resolution: centi-kelvin counts.
    fn default() -> Self {
        Self {
            gain_c_per_count: 0.01,
            offset_c: -273.15,
        }
    }
}

/// Converts raw 16-bit counts to °C with a linear map.
pub fn thermal_from_gray16(raw: &Gray16Image, map: LinearRadiometry) -> ThermalImage {
    ThermalImage {
        width: raw.width(),
        height: raw.height(),
        celsius: raw
            .as_raw()
            .iter()
            .map(|&r| r as f32 * map.gain_c_per_count + map.offset_c)
            .collect(),
    }
}

/// The relative temperature field of an 8-bit IR frame: the R channel (S1), as f32 0–255.
pub fn relative_from_rgb(img: &image::RgbImage) -> ThermalImage {
    ThermalImage {
        width: img.width(),
        height: img.height(),
        celsius: img.pixels().map(|p| p[0] as f32).collect(),
    }
}

/// The relative temperature field of an 8-bit grey IR frame, as f32 0–255.
pub fn relative_from_gray(img: &image::GrayImage) -> ThermalImage {
    ThermalImage {
        width: img.width(),
        height: img.height(),
        celsius: img.as_raw().iter().map(|&v| v as f32).collect(),
    }
}

// ---------------------------------------------------------------------------------------------
// FLIR radiometric JPEG
// ---------------------------------------------------------------------------------------------

/// Planck and atmospheric constants of a FLIR camera (the CameraInfo record), °C and metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FlirParams {
    pub planck_r1: f64,
    pub planck_b: f64,
    pub planck_f: f64,
    pub planck_o: f64,
    pub planck_r2: f64,
    pub emissivity: f64,
    pub object_distance_m: f64,
    pub reflected_temperature_c: f64,
    pub atmospheric_temperature_c: f64,
    pub ir_window_temperature_c: f64,
    pub ir_window_transmission: f64,
    /// Relative humidity as a fraction 0–1.
    pub relative_humidity: f64,
    pub atm_alpha1: f64,
    pub atm_alpha2: f64,
    pub atm_beta1: f64,
    pub atm_beta2: f64,
    pub atm_x: f64,
}

impl FlirParams {
    /// The raw signal a blackbody at `temperature_c` gives (inverse Planck curve).
    fn raw_from_celsius(&self, temperature_c: f64) -> f64 {
        self.planck_r1
            / (self.planck_r2 * ((self.planck_b / (temperature_c + 273.15)).exp() - self.planck_f))
            - self.planck_o
    }

    /// Precomputes the per-image terms of the FLIR formula.
    pub fn converter(&self) -> FlirConverter {
        let e = self.emissivity.clamp(1e-3, 1.0);
        let irt = self.ir_window_transmission.clamp(1e-3, 1.0);
        let t_atm = self.atmospheric_temperature_c;
        // Water vapour content from relative humidity and air temperature.
        // Thermimage: h2o = (RH% / 100) · exp(…), i.e. the fraction times exp(…).
        let h2o = self.relative_humidity
            * (1.5587 + 0.06939 * t_atm - 0.00027816 * t_atm * t_atm
                + 0.00000068455 * t_atm.powi(3))
            .exp();
        // Atmospheric transmission over half the distance (before and after the window).
        let half = (self.object_distance_m / 2.0).max(0.0).sqrt();
        let sq = h2o.sqrt();
        let tau = self.atm_x * (-half * (self.atm_alpha1 + self.atm_beta1 * sq)).exp()
            + (1.0 - self.atm_x) * (-half * (self.atm_alpha2 + self.atm_beta2 * sq)).exp();
        let (tau1, tau2) = (tau, tau);
        let raw_refl = self.raw_from_celsius(self.reflected_temperature_c);
        let raw_atm = self.raw_from_celsius(t_atm);
        let raw_wind = self.raw_from_celsius(self.ir_window_temperature_c);
        let emiss_wind = 1.0 - irt;
        let refl_wind = 0.0;
        let raw_refl1_attn = (1.0 - e) / e * raw_refl;
        let raw_atm1_attn = (1.0 - tau1) / e / tau1 * raw_atm;
        let raw_wind_attn = emiss_wind / e / tau1 / irt * raw_wind;
        let raw_refl2_attn = refl_wind / e / tau1 / irt * raw_refl;
        let raw_atm2_attn = (1.0 - tau2) / e / tau1 / irt / tau2 * raw_atm;
        FlirConverter {
            gain: 1.0 / (e * tau1 * irt * tau2),
            subtract: raw_atm1_attn
                + raw_atm2_attn
                + raw_wind_attn
                + raw_refl1_attn
                + raw_refl2_attn,
            r1: self.planck_r1,
            r2: self.planck_r2,
            b: self.planck_b,
            f: self.planck_f,
            o: self.planck_o,
        }
    }

    /// °C of one raw value with the standard FLIR formula.
    pub fn celsius_from_raw(&self, raw: f64) -> f64 {
        self.converter().celsius(raw)
    }
}

/// Raw → °C for one image: the atmospheric terms folded into a gain and an offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlirConverter {
    gain: f64,
    subtract: f64,
    r1: f64,
    r2: f64,
    b: f64,
    f: f64,
    o: f64,
}

impl FlirConverter {
    /// °C of one raw value.
    pub fn celsius(&self, raw: f64) -> f64 {
        let raw_obj = raw * self.gain - self.subtract;
        self.b / (self.r1 / (self.r2 * (raw_obj + self.o)) + self.f).ln() - 273.15
    }
}

/// A decoded radiometric FLIR JPEG.
#[derive(Debug, Clone, PartialEq)]
pub struct FlirImage {
    /// Raw thermal counts.
    pub raw: Gray16Image,
    /// Constants from the CameraInfo record.
    pub params: FlirParams,
    /// Whether the raw image was a PNG (else raw 16-bit words).
    pub raw_was_png: bool,
}

impl FlirImage {
    /// Temperatures in °C, via a lookup table over the raw range in the image.
    pub fn to_thermal(&self) -> ThermalImage {
        let conv = self.params.converter();
        let raw = self.raw.as_raw();
        let (lo, hi) = raw
            .iter()
            .fold((u16::MAX, 0u16), |(lo, hi), &r| (lo.min(r), hi.max(r)));
        let lut: Vec<f32> = if lo <= hi {
            (lo..=hi).map(|r| conv.celsius(r as f64) as f32).collect()
        } else {
            Vec::new()
        };
        ThermalImage {
            width: self.raw.width(),
            height: self.raw.height(),
            celsius: raw.iter().map(|&r| lut[(r - lo) as usize]).collect(),
        }
    }
}

/// Concatenates the payloads of the APP1 "FLIR" segments of a JPEG (the FFF container).
pub fn flir_segments(jpeg: &[u8]) -> Result<Vec<u8>, ThermalError> {
    if jpeg.len() < 4 || jpeg[0] != 0xFF || jpeg[1] != 0xD8 {
        return Err(ThermalError::NotJpeg);
    }
    let mut parts: Vec<(u8, &[u8])> = Vec::new();
    let mut i = 2;
    while i + 4 <= jpeg.len() {
        if jpeg[i] != 0xFF {
            return Err(ThermalError::TruncatedSegment { offset: i });
        }
        let marker = jpeg[i + 1];
        if marker == 0xFF {
            i += 1;
            continue;
        }
        if marker == 0xD9 || marker == 0xDA {
            break; // EOI or start of scan: no more metadata
        }
        if (0xD0..=0xD7).contains(&marker) || marker == 0x01 {
            i += 2;
            continue;
        }
        let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        let end = i + 2 + len;
        if len < 2 || end > jpeg.len() {
            return Err(ThermalError::TruncatedSegment { offset: i });
        }
        let payload = &jpeg[i + 4..end];
        // "FLIR\0", 0x01, part index, last part index, then data.
        if marker == 0xE1 && payload.len() >= 8 && &payload[..5] == b"FLIR\0" {
            parts.push((payload[6], &payload[8..]));
        }
        i = end;
    }
    if parts.is_empty() {
        return Err(ThermalError::NoFlirSegments);
    }
    parts.sort_by_key(|(idx, _)| *idx);
    Ok(parts
        .into_iter()
        .flat_map(|(_, d)| d.iter().copied())
        .collect())
}

/// One entry of the FFF record directory.
#[derive(Debug, Clone, Copy)]
struct FffRecord {
    kind: u16,
    offset: usize,
    len: usize,
}

fn be_u16(b: &[u8], at: usize) -> Option<u16> {
    b.get(at..at + 2).map(|s| u16::from_be_bytes([s[0], s[1]]))
}

fn be_u32(b: &[u8], at: usize) -> Option<u32> {
    b.get(at..at + 4)
        .map(|s| u32::from_be_bytes([s[0], s[1], s[2], s[3]]))
}

/// Reads the record directory of an FFF container.
fn fff_records(fff: &[u8]) -> Result<Vec<FffRecord>, ThermalError> {
    let bad = |reason: &str| ThermalError::BadContainer {
        reason: reason.to_string(),
    };
    if fff.len() < 64 || (&fff[..4] != b"FFF\0" && &fff[..4] != b"AFF\0") {
        return Err(bad("no FFF magic"));
    }
    let dir_offset = be_u32(fff, 24).ok_or_else(|| bad("short header"))? as usize;
    let count = be_u32(fff, 28).ok_or_else(|| bad("short header"))? as usize;
    if count > 4096 {
        return Err(bad("implausible record count"));
    }
    let mut out = Vec::with_capacity(count);
    for k in 0..count {
        let at = dir_offset + k * 32;
        let kind = be_u16(fff, at).ok_or_else(|| bad("directory past end"))?;
        let offset = be_u32(fff, at + 12).ok_or_else(|| bad("directory past end"))? as usize;
        let len = be_u32(fff, at + 16).ok_or_else(|| bad("directory past end"))? as usize;
        if kind == 0 {
            continue; // free slot
        }
        if offset.checked_add(len).is_none_or(|e| e > fff.len()) {
            return Err(bad("record past end"));
        }
        out.push(FffRecord { kind, offset, len });
    }
    Ok(out)
}

/// Byte order of a record: its first u16 is 2 in the record's own byte order.
fn record_is_le(rec: &[u8]) -> bool {
    rec.len() >= 2 && u16::from_le_bytes([rec[0], rec[1]]) == 2
}

/// Little/big-endian readers over one record.
struct Reader<'a> {
    b: &'a [u8],
    le: bool,
}

impl Reader<'_> {
    fn u16(&self, at: usize) -> Option<u16> {
        let s = self.b.get(at..at + 2)?;
        Some(if self.le {
            u16::from_le_bytes([s[0], s[1]])
        } else {
            u16::from_be_bytes([s[0], s[1]])
        })
    }
    fn bytes4(&self, at: usize) -> Option<[u8; 4]> {
        let s = self.b.get(at..at + 4)?;
        Some([s[0], s[1], s[2], s[3]])
    }
    fn f32(&self, at: usize) -> Option<f64> {
        let b = self.bytes4(at)?;
        Some(if self.le {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        } as f64)
    }
    fn i32(&self, at: usize) -> Option<f64> {
        let b = self.bytes4(at)?;
        Some(if self.le {
            i32::from_le_bytes(b)
        } else {
            i32::from_be_bytes(b)
        } as f64)
    }
}

/// Parses the CameraInfo record (FFF record type 0x20).
fn parse_camera_info(rec: &[u8]) -> Result<FlirParams, ThermalError> {
    let r = Reader {
        b: rec,
        le: record_is_le(rec),
    };
    let short = || ThermalError::BadContainer {
        reason: format!("CameraInfo record too short ({} bytes)", rec.len()),
    };
    let f = |at: usize| r.f32(at).ok_or_else(short);
    let k = 273.15;
    let mut rh = f(0x3c)?;
    if rh > 2.0 {
        rh /= 100.0; // some cameras store percent
    }
    Ok(FlirParams {
        emissivity: f(0x20)?,
        object_distance_m: f(0x24)?,
        reflected_temperature_c: f(0x28)? - k,
        atmospheric_temperature_c: f(0x2c)? - k,
        ir_window_temperature_c: f(0x30)? - k,
        ir_window_transmission: f(0x34)?,
        relative_humidity: rh,
        planck_r1: f(0x58)?,
        planck_b: f(0x5c)?,
        planck_f: f(0x60)?,
        atm_alpha1: f(0x70)?,
        atm_alpha2: f(0x74)?,
        atm_beta1: f(0x78)?,
        atm_beta2: f(0x7c)?,
        atm_x: f(0x80)?,
        planck_o: r.i32(0x308).ok_or_else(short)?,
        planck_r2: f(0x30c)?,
    })
}

/// Parses the RawData record (FFF record type 0x01): a 16-bit PNG or raw 16-bit words.
fn parse_raw_data(rec: &[u8]) -> Result<(Gray16Image, bool), ThermalError> {
    let bad = |reason: String| ThermalError::BadRawImage { reason };
    let r = Reader {
        b: rec,
        le: record_is_le(rec),
    };
    let width = r
        .u16(2)
        .ok_or_else(|| bad("RawData record too short".into()))? as u32;
    let height = r
        .u16(4)
        .ok_or_else(|| bad("RawData record too short".into()))? as u32;
    let data = rec
        .get(32..)
        .ok_or_else(|| bad("RawData record too short".into()))?;
    if data.starts_with(b"\x89PNG") {
        let img = image::load_from_memory_with_format(data, image::ImageFormat::Png)
            .map_err(|e| bad(format!("PNG: {e}")))?;
        let img = match img {
            image::DynamicImage::ImageLuma16(g) => g,
            other => {
                return Err(bad(format!(
                    "PNG is {:?}, expected 16-bit grey",
                    other.color()
                )))
            }
        };
        // FLIR writes the PNG's 16-bit samples little-endian, against the PNG convention.
        let (w, h) = img.dimensions();
        let swapped: Vec<u16> = img.into_raw().into_iter().map(u16::swap_bytes).collect();
        let img = Gray16Image::from_raw(w, h, swapped).ok_or_else(|| bad("PNG size".into()))?;
        return Ok((img, true));
    }
    let n = width as usize * height as usize;
    if n == 0 || data.len() < 2 * n {
        return Err(bad(format!(
            "{width}x{height} raw words need {} bytes, have {}",
            2 * n,
            data.len()
        )));
    }
    let words: Vec<u16> = data[..2 * n]
        .chunks_exact(2)
        .map(|c| {
            if r.le {
                u16::from_le_bytes([c[0], c[1]])
            } else {
                u16::from_be_bytes([c[0], c[1]])
            }
        })
        .collect();
    let img = Gray16Image::from_raw(width, height, words).ok_or_else(|| bad("raw size".into()))?;
    Ok((img, false))
}

/// Decodes a radiometric FLIR JPEG: raw thermal image and the constants.
pub fn decode_flir_jpeg(jpeg: &[u8]) -> Result<FlirImage, ThermalError> {
    let fff = flir_segments(jpeg)?;
    let records = fff_records(&fff)?;
    let find = |kind: u16| {
        records
            .iter()
            .find(|r| r.kind == kind)
            .map(|r| &fff[r.offset..r.offset + r.len])
    };
    let raw_rec = find(0x01).ok_or(ThermalError::MissingRecord { record: "RawData" })?;
    let info_rec = find(0x20).ok_or(ThermalError::MissingRecord {
        record: "CameraInfo",
    })?;
    let (raw, raw_was_png) = parse_raw_data(raw_rec)?;
    let params = parse_camera_info(info_rec)?;
    Ok(FlirImage {
        raw,
        params,
        raw_was_png,
    })
}

/// What an IR image file turned into.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedIr {
    /// Temperature field: °C when `radiometric`, else the relative 0–255 value.
    pub field: ThermalImage,
    /// Whether `field` is in °C.
    pub radiometric: bool,
}

/// Decodes an IR image file's bytes: FLIR JPEG → °C; 16-bit grey → °C by `linear`;
/// 8-bit grey or colour → relative (R channel).
pub fn decode_ir_bytes(bytes: &[u8], linear: LinearRadiometry) -> Result<DecodedIr, ThermalError> {
    if let Ok(flir) = decode_flir_jpeg(bytes) {
        return Ok(DecodedIr {
            field: flir.to_thermal(),
            radiometric: true,
        });
    }
    let img = image::load_from_memory(bytes)?;
    Ok(match img {
        image::DynamicImage::ImageLuma16(g) => DecodedIr {
            field: thermal_from_gray16(&g, linear),
            radiometric: true,
        },
        image::DynamicImage::ImageLuma8(g) => DecodedIr {
            field: relative_from_gray(&g),
            radiometric: false,
        },
        other => DecodedIr {
            field: relative_from_rgb(&other.to_rgb8()),
            radiometric: false,
        },
    })
}

// ---------------------------------------------------------------------------------------------
// Heat spots (S1 §2.4.1)
// ---------------------------------------------------------------------------------------------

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

/// One heat spot in IR pixel coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeatSpotPx {
    /// `[x0, y0, x1, y1]` in pixels (x1, y1 exclusive).
    pub bbox_px: [f32; 4],
    /// Temperature-weighted centroid `[x, y]` in pixels (pixel centres at +0.5).
    pub centroid_px: [f32; 2],
    /// Peak value (°C when radiometric).
    pub peak_c: f32,
    /// Mean over the spot's hot pixels (°C when radiometric).
    pub mean_c: f32,
    /// Number of hot pixels in the spot.
    pub pixels: u32,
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

/// Finds heat spots in a temperature field (S1 §2.4.1). `radiometric` enables the
/// absolute threshold.
pub fn find_heat_spots(
    field: &ThermalImage,
    radiometric: bool,
    params: &HeatParams,
) -> Vec<HeatSpotPx> {
    find_heat_spots_with(field, radiometric, params, &mut HeatScratch::default())
}

/// [`find_heat_spots`] with caller-owned scratch buffers.
pub fn find_heat_spots_with(
    field: &ThermalImage,
    radiometric: bool,
    params: &HeatParams,
    scratch: &mut HeatScratch,
) -> Vec<HeatSpotPx> {
    let (w, h) = (field.width as usize, field.height as usize);
    if w == 0 || h == 0 || field.celsius.len() < w * h {
        return Vec::new();
    }
    let t = &field.celsius;
    // Eq. 11: square regions of side size_p * p_r.
    let side = ((w.min(h) as f32 * params.region_ratio).round() as usize).max(1);
    let (gw, gh) = (w.div_ceil(side), h.div_ceil(side));
    let n = gw * gh;
    let means = &mut scratch.means;
    means.clear();
    means.resize(n, 0.0);
    // Region sums row by row (cache friendly), then divide by the region's pixel count.
    for y in 0..h {
        let row = &t[y * w..(y + 1) * w];
        let mrow = &mut means[(y / side) * gw..(y / side + 1) * gw];
        for (gx, chunk) in row.chunks(side).enumerate() {
            mrow[gx] += chunk.iter().sum::<f32>();
        }
    }
    for gy in 0..gh {
        let rh = (h - gy * side).min(side);
        for gx in 0..gw {
            let rw = (w - gx * side).min(side);
            means[gy * gw + gx] /= (rw * rh) as f32;
        }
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
            peak_c: peak,
            mean_c: (sum / count as f64) as f32,
            pixels: count,
        });
    }
    spots.sort_by(|a, b| b.peak_c.total_cmp(&a.peak_c));
    spots.truncate(params.max_spots);
    spots
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let spots = find_heat_spots(&f, true, &p);
        assert_eq!(spots.len(), 1, "{spots:?}");
        let s = spots[0];
        assert_eq!(s.bbox_px, [20.0, 40.0, 30.0, 50.0]);
        assert!((s.centroid_px[0] - 25.0).abs() < 1e-3 && (s.centroid_px[1] - 45.0).abs() < 1e-3);
        assert_eq!(s.peak_c, 80.0);
        assert_eq!(s.mean_c, 80.0);
        assert_eq!(s.pixels, 100);
    }

    #[test]
    fn cold_scene_and_lone_pixels_give_nothing() {
        let cold = field(32, 32, |x, _| 20.0 + x as f32 * 0.1);
        assert!(find_heat_spots(&cold, true, &HeatParams::default()).is_empty());
        // A single hot pixel has no hot neighbours (1-px regions).
        let lone = field(32, 32, |x, y| if x == 5 && y == 5 { 200.0 } else { 10.0 });
        let p = HeatParams {
            region_ratio: 1.0 / 32.0,
            ..HeatParams::default()
        };
        assert!(find_heat_spots(&lone, false, &p).is_empty());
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
        let spots = find_heat_spots(&f, true, &p);
        assert_eq!(spots.len(), 2, "{spots:?}");
        assert_eq!(spots[0].peak_c, 100.0);
    }

    #[test]
    fn linear_map_and_flir_formula() {
        let raw = Gray16Image::from_raw(2, 1, vec![29315, 27315]).unwrap();
        let t = thermal_from_gray16(&raw, LinearRadiometry::default());
        assert!((t.celsius[0] - 20.0).abs() < 1e-3 && t.celsius[1].abs() < 1e-3);
        // With emissivity 1, no atmosphere (distance 0) and no window, the formula is the
        // inverse Planck curve: raw_from_celsius then celsius_from_raw is the identity.
        let p = FlirParams {
            planck_r1: 17837.5,
            planck_b: 1450.4,
            planck_f: 1.0,
            planck_o: -1143.0,
            planck_r2: 0.0123,
            emissivity: 1.0,
            object_distance_m: 0.0,
            reflected_temperature_c: 20.0,
            atmospheric_temperature_c: 20.0,
            ir_window_temperature_c: 20.0,
            ir_window_transmission: 1.0,
            relative_humidity: 0.5,
            atm_alpha1: 0.006569,
            atm_alpha2: 0.01262,
            atm_beta1: -0.002276,
            atm_beta2: -0.00667,
            atm_x: 1.9,
        };
        for c in [0.0, 25.0, 60.0, 120.0] {
            assert!((p.celsius_from_raw(p.raw_from_celsius(c)) - c).abs() < 1e-6);
        }
    }

    #[test]
    fn flir_parser_rejects_garbage() {
        assert!(matches!(
            decode_flir_jpeg(b"nope"),
            Err(ThermalError::NotJpeg)
        ));
        assert!(matches!(
            flir_segments(&[0xFF, 0xD8, 0xFF, 0xD9]),
            Err(ThermalError::NoFlirSegments)
        ));
        assert!(matches!(
            flir_segments(&[0xFF, 0xD8, 0xFF, 0xE1, 0x40, 0x00, 1, 2]),
            Err(ThermalError::TruncatedSegment { .. })
        ));
    }
}
