//! Radiometric FLIR JPEGs (FLIR cameras and FLIR cores in other makers' bodies, e.g. DJI
//! Zenmuse XT / XT2 R): the APP1 "FLIR" segments form an FFF container; its RawData record
//! holds the raw thermal image, its CameraInfo record the Planck and atmospheric constants.
//! Raw → °C with the standard FLIR formula ([`FlirParams::celsius_from_raw`]).
//!
//! Byte order is per structure, never assumed: the FFF header and directory are big-endian in
//! FLIR's own cameras and little-endian in the Zenmuse XT ones (told by the format version,
//! 100–199, at byte 20); each record announces its own (its first u16 is 2). The raw image is
//! a 16-bit PNG (samples little-endian against the PNG convention), a 16-bit TIFF (its own
//! `II`/`MM` order) or bare 16-bit words in the record's order (what exiftool calls "TIFF",
//! since it wraps them into one on extraction). No exiftool at run time.

use serde::{Deserialize, Serialize};

use super::ThermalError;
use crate::frame::{Gray16Image, ThermalImage};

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

/// How a RawData record stores the raw thermal image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawFormat {
    /// A 16-bit grey PNG (FLIR ONE, AX8, most handheld FLIR cameras).
    Png,
    /// A 16-bit grey TIFF.
    Tiff,
    /// Bare 16-bit words, width × height, in the record's byte order (Zenmuse XT / XT2 R).
    Words,
}

/// A decoded radiometric FLIR JPEG.
#[derive(Debug, Clone, PartialEq)]
pub struct FlirImage {
    /// Raw thermal counts.
    pub raw: Gray16Image,
    /// Constants from the CameraInfo record.
    pub params: FlirParams,
    /// How the RawData record stored the raw image.
    pub raw_format: RawFormat,
}

impl FlirImage {
    /// Temperatures in °C, via a lookup table over the raw range in the image; an error when
    /// the constants give values that cannot be temperatures (NaN, below absolute zero).
    pub fn to_thermal(&self) -> Result<ThermalImage, ThermalError> {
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
        let t = ThermalImage {
            width: self.raw.width(),
            height: self.raw.height(),
            celsius: raw.iter().map(|&r| lut[(r - lo) as usize]).collect(),
        };
        super::check_celsius(&t, "FLIR raw values through the file's Planck constants")?;
        Ok(t)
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

/// Reads the record directory of an FFF container, in the header's byte order (told by the
/// format version at byte 20, 100–199 in the right order).
fn fff_records(fff: &[u8]) -> Result<Vec<FffRecord>, ThermalError> {
    let bad = |reason: &str| ThermalError::BadContainer {
        reason: reason.to_string(),
    };
    if fff.len() < 64 || (&fff[..4] != b"FFF\0" && &fff[..4] != b"AFF\0") {
        return Err(bad("no FFF magic"));
    }
    let version_is = |le: bool| {
        let r = Reader { b: fff, le };
        r.u32(20).is_some_and(|v| (100..200).contains(&v))
    };
    let le = match (version_is(false), version_is(true)) {
        (true, _) => false,
        (false, true) => true,
        (false, false) => {
            return Err(bad(
                "unknown FFF format version (neither byte order gives 100-199)",
            ))
        }
    };
    let r = Reader { b: fff, le };
    let dir_offset = r.u32(24).ok_or_else(|| bad("short header"))? as usize;
    let count = r.u32(28).ok_or_else(|| bad("short header"))? as usize;
    if count > 4096 {
        return Err(bad("implausible record count"));
    }
    let mut out = Vec::with_capacity(count);
    for k in 0..count {
        let at = dir_offset
            .checked_add(k * 32)
            .ok_or_else(|| bad("directory past end"))?;
        let kind = r.u16(at).ok_or_else(|| bad("directory past end"))?;
        let offset = r.u32(at + 12).ok_or_else(|| bad("directory past end"))? as usize;
        let len = r.u32(at + 16).ok_or_else(|| bad("directory past end"))? as usize;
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
    fn u32(&self, at: usize) -> Option<u32> {
        let b = self.bytes4(at)?;
        Some(if self.le {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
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

/// Parses the RawData record (FFF record type 0x01): a 16-bit PNG, a 16-bit TIFF or bare
/// 16-bit words in the record's byte order.
fn parse_raw_data(rec: &[u8]) -> Result<(Gray16Image, RawFormat), ThermalError> {
    let bad = |reason: String| ThermalError::BadRawImage { reason };
    let r = Reader {
        b: rec,
        le: record_is_le(rec),
    };
    let short = || bad(format!("RawData record too short ({} bytes)", rec.len()));
    let width = r.u16(2).ok_or_else(short)? as u32;
    let height = r.u16(4).ok_or_else(short)? as u32;
    let data = rec.get(32..).ok_or_else(short)?;
    let embedded = if data.starts_with(b"\x89PNG") {
        Some((RawFormat::Png, image::ImageFormat::Png))
    } else if data.starts_with(b"II*\0") || data.starts_with(b"MM\0*") {
        Some((RawFormat::Tiff, image::ImageFormat::Tiff))
    } else {
        None
    };
    if let Some((format, image_format)) = embedded {
        let img = image::load_from_memory_with_format(data, image_format)
            .map_err(|e| bad(format!("{format:?}: {e}")))?;
        let image::DynamicImage::ImageLuma16(img) = img else {
            return Err(bad(format!(
                "{format:?} is {:?}, expected 16-bit grey",
                img.color()
            )));
        };
        let (w, h) = img.dimensions();
        if (width, height) != (0, 0) && (width, height) != (w, h) {
            return Err(bad(format!(
                "{format:?} is {w}x{h} but the record says {width}x{height}"
            )));
        }
        let img = if format == RawFormat::Png {
            // FLIR writes the PNG's 16-bit samples little-endian, against the PNG convention.
            let swapped: Vec<u16> = img.into_raw().into_iter().map(u16::swap_bytes).collect();
            Gray16Image::from_raw(w, h, swapped).ok_or_else(|| bad("PNG size".into()))?
        } else {
            img // a TIFF carries its own byte order, which the decoder applied
        };
        return Ok((img, format));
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
    Ok((img, RawFormat::Words))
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
    let (raw, raw_format) = parse_raw_data(raw_rec)?;
    let params = parse_camera_info(info_rec)?;
    Ok(FlirImage {
        raw,
        params,
        raw_format,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flir_formula_inverts_the_planck_curve() {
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
