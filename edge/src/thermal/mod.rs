//! Infrared decoding and heat spots.
//!
//! An IR image becomes an [`IrField`]: temperatures in °C ([`IrField::Celsius`]) or, for an
//! image that carries no temperatures (an 8-bit palette or grey frame), a relative level
//! ([`IrField::Relative`], S1: the R channel is proportional to temperature). The two never mix:
//! heat spots of a relative field carry no °C ([`SpotLevel`]), and a file that claims to be
//! radiometric but cannot be decoded is an error, never read as its palette picture.
//!
//! - [`flir`]: radiometric FLIR JPEGs (FFF container; PNG, TIFF or bare raw words).
//! - [`y16`]: 16-bit frames and files by their configured meaning ([`Y16Semantics`]).
//! - DJI's own R-JPEG (H20T, M30T, M2EA, M3T: raw in APP3 segments, no FLIR records) needs
//!   DJI's Thermal SDK and is recognised and refused ([`ThermalError::DjiRJpeg`]).
//! - [`heat`]: heat spots per S1 §2.4.1.

pub mod flir;
pub mod heat;
pub mod y16;

pub use flir::{decode_flir_jpeg, flir_segments, FlirConverter, FlirImage, FlirParams, RawFormat};
pub use heat::{
    find_heat_spots, find_heat_spots_with, HeatParams, HeatScratch, HeatSpotPx, SpotLevel,
};
pub use y16::Y16Semantics;

use crate::frame::ThermalImage;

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
    /// A DJI R-JPEG (DJI's own encoding, not FLIR's), which only DJI's Thermal SDK decodes.
    #[error(
        "DJI R-JPEG (raw thermal data in APP3 segments, DJI's own encoding): it needs DJI's \
         Thermal SDK, which this edge does not include; export temperatures with DJI Thermal \
         Analysis Tool or the SDK's dji_irp, or use a FLIR-format camera (Zenmuse XT / XT2)"
    )]
    DjiRJpeg,
    /// 16-bit values whose meaning was not configured.
    #[error(
        "16-bit IR values without a configured meaning: set the Y16 semantics (centi-kelvin, \
         TLinear with its resolution, or the core's radiometric calibration); raw counts are \
         not temperatures"
    )]
    Y16Unconfigured,
    /// The conversion gives values that cannot be a scene's temperatures.
    #[error(
        "IR values read as {semantics} give {median_c:.1} °C (median; range {min_c:.1} to \
         {max_c:.1} °C), which cannot be a scene's temperatures: check the IR value semantics"
    )]
    NotTemperatures {
        semantics: String,
        median_c: f32,
        min_c: f32,
        max_c: f32,
    },
    /// The image could not be read.
    #[error("cannot decode image: {source}")]
    Image {
        #[from]
        source: image::ImageError,
    },
}

/// The lowest median temperature a frame can have, °C (uncooled cores' ranges start at −40 to
/// −60 °C; raw ADC counts read as centi-kelvin give about −190 °C).
pub const PLAUSIBLE_MIN_C: f32 = -100.0;
/// The highest median temperature a frame can have, °C (above any uncooled core's high range).
pub const PLAUSIBLE_MAX_C: f32 = 2000.0;

/// Share of pixels that may be non-finite (dead pixels: a Planck conversion of a raw 0 is
/// NaN) before a frame is refused; the heat stage skips them.
pub const MAX_NON_FINITE_SHARE: f64 = 0.01;

/// An error unless `t` can be a scene's temperatures: at most [`MAX_NON_FINITE_SHARE`] of the
/// values non-finite, the median of the finite ones within [`PLAUSIBLE_MIN_C`]..=
/// [`PLAUSIBLE_MAX_C`] (a median, so dead pixels do not fail a frame).
pub fn check_celsius(t: &ThermalImage, semantics: &str) -> Result<(), ThermalError> {
    if t.celsius.is_empty() {
        return Ok(());
    }
    let mut sorted: Vec<f32> = t
        .celsius
        .iter()
        .copied()
        .filter(|c| c.is_finite())
        .collect();
    let non_finite = t.celsius.len() - sorted.len();
    sorted.sort_by(f32::total_cmp);
    let (lo, hi) = (
        sorted.first().copied().unwrap_or(f32::NAN),
        sorted.last().copied().unwrap_or(f32::NAN),
    );
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(f32::NAN);
    let too_many = non_finite as f64 > MAX_NON_FINITE_SHARE * t.celsius.len() as f64;
    if too_many || !(PLAUSIBLE_MIN_C..=PLAUSIBLE_MAX_C).contains(&median) {
        return Err(ThermalError::NotTemperatures {
            semantics: semantics.to_string(),
            median_c: median,
            min_c: lo,
            max_c: hi,
        });
    }
    Ok(())
}

/// The relative level of an IR frame that carries no temperatures (8-bit palette or grey),
/// 0–255, row-major. Not °C.
#[derive(Debug, Clone, PartialEq)]
pub struct RelativeImage {
    pub width: u32,
    pub height: u32,
    /// Level per pixel, 0–255 (S1: proportional to temperature).
    pub level: Vec<f32>,
}

/// A decoded IR image: temperatures, or a relative level that is not a temperature.
#[derive(Debug, Clone, PartialEq)]
pub enum IrField {
    /// Temperatures, °C.
    Celsius(ThermalImage),
    /// A relative level (a palette or grey picture).
    Relative(RelativeImage),
}

/// A borrowed [`IrField`], what the heat-spot stage reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IrView<'a> {
    /// Temperatures, °C.
    Celsius(&'a ThermalImage),
    /// A relative level.
    Relative(&'a RelativeImage),
}

impl IrField {
    /// The borrowed view.
    pub fn view(&self) -> IrView<'_> {
        match self {
            IrField::Celsius(t) => IrView::Celsius(t),
            IrField::Relative(r) => IrView::Relative(r),
        }
    }

    /// `(width, height)` in pixels.
    pub fn dimensions(&self) -> (u32, u32) {
        match self {
            IrField::Celsius(t) => (t.width, t.height),
            IrField::Relative(r) => (r.width, r.height),
        }
    }

    /// Whether the field is in °C.
    pub fn is_celsius(&self) -> bool {
        matches!(self, IrField::Celsius(_))
    }

    /// The per-pixel values in the field's own scale (°C or relative), for drawing.
    pub fn values(&self) -> &[f32] {
        match self {
            IrField::Celsius(t) => &t.celsius,
            IrField::Relative(r) => &r.level,
        }
    }
}

/// The relative level of an 8-bit colour IR frame: its R channel (S1).
pub fn relative_from_rgb(img: &image::RgbImage) -> RelativeImage {
    RelativeImage {
        width: img.width(),
        height: img.height(),
        level: img.pixels().map(|p| p[0] as f32).collect(),
    }
}

/// The relative level of an 8-bit grey IR frame.
pub fn relative_from_gray(img: &image::GrayImage) -> RelativeImage {
    RelativeImage {
        width: img.width(),
        height: img.height(),
        level: img.as_raw().iter().map(|&v| v as f32).collect(),
    }
}

/// JPEG APP segments `(marker, payload)` before the first scan.
fn app_segments(jpeg: &[u8]) -> Vec<(u8, &[u8])> {
    let mut out = Vec::new();
    if jpeg.len() < 4 || jpeg[0] != 0xFF || jpeg[1] != 0xD8 {
        return out;
    }
    let mut i = 2;
    while i + 4 <= jpeg.len() && jpeg[i] == 0xFF {
        let marker = jpeg[i + 1];
        if marker == 0xD9 || marker == 0xDA {
            break;
        }
        let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        let Some(payload) = jpeg.get(i + 4..i + 2 + len.max(2)) else {
            break;
        };
        out.push((marker, payload));
        i += 2 + len.max(2);
    }
    out
}

/// Whether a JPEG is a DJI R-JPEG in DJI's own encoding: APP3 raw-data segments, DJI in the
/// Exif block, and no FLIR records (a Zenmuse XT / XT2 frame is FLIR-format and decodes).
pub fn is_dji_rjpeg(jpeg: &[u8]) -> bool {
    let segments = app_segments(jpeg);
    let flir = segments
        .iter()
        .any(|(m, p)| *m == 0xE1 && p.starts_with(b"FLIR\0"));
    let app3 = segments.iter().any(|(m, _)| *m == 0xE3);
    let dji_exif = segments.iter().any(|(m, p)| {
        *m == 0xE1 && p.starts_with(b"Exif\0\0") && p.windows(4).any(|w| w == b"DJI\0")
    });
    !flir && app3 && dji_exif
}

/// Decodes an IR image file's bytes:
/// - a radiometric FLIR JPEG → °C (a failure is an error; a FLIR JPEG without a RawData
///   record is a picture only → relative);
/// - a DJI R-JPEG → [`ThermalError::DjiRJpeg`];
/// - a 16-bit grey image (PNG, TIFF, e.g. a Duo Pro R radiometric TIFF) → °C through `y16`,
///   an error without it ([`ThermalError::Y16Unconfigured`]);
/// - an 8-bit grey or colour image → relative (grey level or R channel).
pub fn decode_ir_bytes(bytes: &[u8], y16: Option<&Y16Semantics>) -> Result<IrField, ThermalError> {
    match decode_flir_jpeg(bytes) {
        Ok(flir) => return Ok(IrField::Celsius(flir.to_thermal()?)),
        // Not a JPEG, or a JPEG without FLIR segments: decoded below.
        Err(ThermalError::NotJpeg | ThermalError::NoFlirSegments) => {}
        // A FLIR JPEG without raw data: only its picture (relative) is there.
        Err(ThermalError::MissingRecord { record: "RawData" }) => {
            tracing::debug!("FLIR JPEG without a RawData record: read as a relative picture");
        }
        Err(e) => return Err(e),
    }
    if is_dji_rjpeg(bytes) {
        return Err(ThermalError::DjiRJpeg);
    }
    let img = image::load_from_memory(bytes)?;
    Ok(match img {
        image::DynamicImage::ImageLuma16(_) | image::DynamicImage::ImageLumaA16(_) => {
            let y16 = y16.ok_or(ThermalError::Y16Unconfigured)?;
            IrField::Celsius(y16.to_celsius(&img.into_luma16())?)
        }
        image::DynamicImage::ImageLuma8(g) => IrField::Relative(relative_from_gray(&g)),
        other => IrField::Relative(relative_from_rgb(&other.to_rgb8())),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_few_dead_pixels_do_not_fail_a_frame_many_do() {
        let mut celsius = vec![21.5f32; 1000];
        celsius[3] = f32::NAN;
        celsius[4] = f32::INFINITY;
        let t = ThermalImage {
            width: 100,
            height: 10,
            celsius: celsius.clone(),
        };
        check_celsius(&t, "test").unwrap();
        for c in celsius.iter_mut().take(20) {
            *c = f32::NAN;
        }
        let t = ThermalImage {
            width: 100,
            height: 10,
            celsius,
        };
        assert!(check_celsius(&t, "test").is_err());
    }

    fn png16(values: &[u16], w: u32) -> Vec<u8> {
        let img = crate::frame::Gray16Image::from_raw(w, values.len() as u32 / w, values.to_vec())
            .unwrap();
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn sixteen_bit_files_need_their_semantics() {
        let png = png16(&[30000, 30000, 35000, 30000], 2);
        assert!(matches!(
            decode_ir_bytes(&png, None),
            Err(ThermalError::Y16Unconfigured)
        ));
        match decode_ir_bytes(&png, Some(&Y16Semantics::CentiKelvin)).unwrap() {
            IrField::Celsius(t) => assert!((t.celsius[2] - 76.85).abs() < 1e-3),
            other => panic!("{other:?}"),
        }
        // Raw counts of a core read as centi-kelvin: an error, not −190 °C.
        let raw = png16(&[8000, 8100, 7900, 8050], 2);
        assert!(matches!(
            decode_ir_bytes(&raw, Some(&Y16Semantics::CentiKelvin)),
            Err(ThermalError::NotTemperatures { .. })
        ));
    }

    #[test]
    fn sixteen_bit_tiffs_take_the_explicit_scale_only() {
        // A 16-bit radiometric TIFF (as a Duo Pro R writes): no scale given, no temperatures.
        let img = crate::frame::Gray16Image::from_raw(2, 2, vec![7500, 7500, 8000, 7500]).unwrap();
        let mut tiff = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut tiff),
            image::ImageFormat::Tiff,
        )
        .unwrap();
        assert!(matches!(
            decode_ir_bytes(&tiff, None),
            Err(ThermalError::Y16Unconfigured)
        ));
        let scale = Y16Semantics::Tlinear { resolution_k: 0.04 };
        match decode_ir_bytes(&tiff, Some(&scale)).unwrap() {
            IrField::Celsius(t) => assert!((t.celsius[2] - 46.85).abs() < 1e-3, "{:?}", t.celsius),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn eight_bit_images_are_relative() {
        let rgb = image::RgbImage::from_pixel(3, 2, image::Rgb([255, 0, 0]));
        let mut png = Vec::new();
        rgb.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let field = decode_ir_bytes(&png, Some(&Y16Semantics::CentiKelvin)).unwrap();
        assert!(!field.is_celsius());
        assert_eq!(field.values()[0], 255.0);
    }

    #[test]
    fn a_broken_flir_record_is_an_error_not_a_picture() {
        // A real JPEG whose FLIR container is cut short: the error surfaces.
        let mut jpeg = vec![0xFF, 0xD8];
        let mut payload = b"FLIR\0\x01\x00\x00".to_vec();
        payload.extend_from_slice(b"FFF\0");
        payload.extend_from_slice(&[0u8; 60]); // version 0 in both byte orders
        jpeg.extend_from_slice(&[0xFF, 0xE1]);
        jpeg.extend_from_slice(&((payload.len() + 2) as u16).to_be_bytes());
        jpeg.extend_from_slice(&payload);
        let img = image::RgbImage::from_pixel(8, 8, image::Rgb([200, 10, 10]));
        let mut body = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut body),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        jpeg.extend_from_slice(&body[2..]);
        assert!(
            image::load_from_memory(&jpeg).is_ok(),
            "the picture itself decodes"
        );
        let err = decode_ir_bytes(&jpeg, None).unwrap_err();
        assert!(matches!(err, ThermalError::BadContainer { .. }), "{err}");
    }
}
