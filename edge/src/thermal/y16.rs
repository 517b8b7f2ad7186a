//! What the 16-bit values of a Y16 frame (V4L2, MCAP) or a 16-bit grey image file mean.
//!
//! Nothing is assumed: a thermal core's 16-bit output is centi-kelvin only in FLIR's TLinear
//! modes at 0.01 K; a Lepton in TLinear at low gain counts 0.1 K; a core in raw mode gives
//! ADC counts that are a temperature only through that core's radiometric calibration. Without
//! a configured [`Y16Semantics`] a 16-bit frame is an error ([`super::ThermalError::Y16Unconfigured`]),
//! and a conversion whose result cannot be a scene's temperatures (e.g. raw counts read as
//! centi-kelvin: about −190 °C) is an error too ([`super::check_celsius`]).

use serde::{Deserialize, Serialize};

use super::ThermalError;
use crate::frame::{Gray16Image, ThermalImage};

/// The meaning of 16-bit IR values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Y16Semantics {
    /// Kelvin × 100 (FLIR Lepton / Boson TLinear at 0.01 K per count).
    CentiKelvin,
    /// FLIR TLinear: kelvin = value × `resolution_k` (Lepton: 0.01 K at high gain, 0.1 K at
    /// low gain, as set by the core's `RAD TLINEAR RESOLUTION` command).
    Tlinear {
        /// Kelvin per count.
        resolution_k: f32,
    },
    /// Raw counts through a linear radiometric calibration: °C = value × gain + offset.
    Linear {
        /// °C per count.
        gain_c_per_count: f32,
        /// °C at count 0.
        offset_c: f32,
    },
    /// Raw counts through a Planck calibration (the constants FLIR gives per core; emissivity
    /// 1, no atmosphere): °C = B / ln(R1 / (R2 · (value + O)) + F) − 273.15.
    Planck {
        r1: f64,
        b: f64,
        f: f64,
        o: f64,
        r2: f64,
    },
}

impl Y16Semantics {
    /// °C of one 16-bit value (may be NaN for a Planck calibration outside its domain).
    pub fn celsius(&self, value: u16) -> f64 {
        let v = f64::from(value);
        match *self {
            Y16Semantics::CentiKelvin => v * 0.01 - 273.15,
            Y16Semantics::Tlinear { resolution_k } => v * f64::from(resolution_k) - 273.15,
            Y16Semantics::Linear {
                gain_c_per_count,
                offset_c,
            } => v * f64::from(gain_c_per_count) + f64::from(offset_c),
            Y16Semantics::Planck { r1, b, f, o, r2 } => b / (r1 / (r2 * (v + o)) + f).ln() - 273.15,
        }
    }

    /// A short name for messages.
    pub fn name(&self) -> &'static str {
        match self {
            Y16Semantics::CentiKelvin => "centi-kelvin",
            Y16Semantics::Tlinear { .. } => "TLinear",
            Y16Semantics::Linear { .. } => "linear calibration",
            Y16Semantics::Planck { .. } => "Planck calibration",
        }
    }

    /// The frame in °C, or an error when the result cannot be a scene's temperatures.
    pub fn to_celsius(&self, raw: &Gray16Image) -> Result<ThermalImage, ThermalError> {
        let t = ThermalImage {
            width: raw.width(),
            height: raw.height(),
            celsius: raw
                .as_raw()
                .iter()
                .map(|&v| self.celsius(v) as f32)
                .collect(),
        };
        super::check_celsius(&t, self.name())?;
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(values: &[u16]) -> Gray16Image {
        Gray16Image::from_raw(values.len() as u32, 1, values.to_vec()).unwrap()
    }

    #[test]
    fn centi_kelvin_and_tlinear_resolutions() {
        let t = Y16Semantics::CentiKelvin
            .to_celsius(&frame(&[29315, 27315]))
            .unwrap();
        assert!((t.celsius[0] - 20.0).abs() < 1e-3 && t.celsius[1].abs() < 1e-3);
        // Lepton TLinear at 0.1 K: 2931.5 K·10 → 20 °C.
        let t = Y16Semantics::Tlinear { resolution_k: 0.1 }
            .to_celsius(&frame(&[2932, 2732]))
            .unwrap();
        assert!((t.celsius[0] - 20.05).abs() < 1e-3, "{:?}", t.celsius);
    }

    #[test]
    fn raw_counts_read_as_centi_kelvin_are_an_error() {
        // A core in raw mode: counts around 8000 (≈ −193 °C if read as centi-kelvin).
        let raw = frame(&[7900, 8000, 8100, 8050]);
        let err = Y16Semantics::CentiKelvin.to_celsius(&raw).unwrap_err();
        assert!(matches!(err, ThermalError::NotTemperatures { .. }), "{err}");
        assert!(err.to_string().contains("centi-kelvin"), "{err}");
        // The same counts through the core's linear calibration are a scene at 20–30 °C.
        let cal = Y16Semantics::Linear {
            gain_c_per_count: 0.05,
            offset_c: -375.0,
        };
        let t = cal.to_celsius(&raw).unwrap();
        assert!((t.celsius[1] - 25.0).abs() < 1e-3, "{:?}", t.celsius);
    }

    #[test]
    fn planck_calibration_inverts_its_curve() {
        // Constants of the vendored Zenmuse XT R frame.
        let (r1, b, f, o, r2) = (17096.453, 1428.0, 1.0, -370.0, 0.048084795);
        let raw_at = |c: f64| r1 / (r2 * ((b / (c + 273.15)).exp() - f)) - o;
        let s = Y16Semantics::Planck { r1, b, f, o, r2 };
        for c in [-20.0, 25.0, 80.0] {
            let v = raw_at(c);
            // Within the rounding of the count to an integer.
            let step = (s.celsius(v.ceil() as u16) - s.celsius(v.floor() as u16)).abs();
            assert!((s.celsius(v.round() as u16) - c).abs() <= step, "{c}");
        }
    }
}
