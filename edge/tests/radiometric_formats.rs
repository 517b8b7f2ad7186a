//! Radiometric files by their real formats, checked against exiftool run in the test set-up:
//! a DJI Zenmuse XT R frame (FLIR-format R-JPEG, little-endian FFF, raw words that exiftool
//! extracts as a TIFF) decodes to the temperatures of exiftool's raw image and constants
//! through the standard FLIR formula (written out here on its own, from Thermimage's
//! `raw2temp`, not through our converter); a DJI-encoded R-JPEG is refused.
//!
//! Needs `exiftool` (Debian package `libimage-exiftool-perl`; `scripts/setup-system` installs
//! it) and fails saying so when it is missing.

use std::path::{Path, PathBuf};
use std::process::Command;

use edge::frame::FrameData;
use edge::sources::images::decode_image_bytes;
use edge::thermal::{decode_flir_jpeg, decode_ir_bytes, IrField, RawFormat, ThermalError};
use protocol::CameraKind;
use serde_json::Value;

fn testdata(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../testdata")
        .join(rel)
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

/// Runs exiftool, or fails saying what to install.
fn exiftool(args: &[&str]) -> Vec<u8> {
    let out = Command::new("exiftool")
        .args(args)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "exiftool is missing ({e}): install the Debian package libimage-exiftool-perl \
             (scripts/setup-system does it)"
            )
        });
    assert!(
        out.status.success(),
        "exiftool {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// exiftool's numeric value of `tag` (with `-n`: temperatures in °C, humidity as a fraction;
/// its JSON writes some long decimals as strings).
fn num(tags: &Value, tag: &str) -> f64 {
    let v = &tags[tag];
    v.as_f64()
        .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
        .unwrap_or_else(|| panic!("exiftool gave no number for {tag}: {tags}"))
}

/// The FLIR raw → °C formula (Thermimage `raw2temp`), written out independently of
/// `edge::thermal::FlirParams`.
fn raw2temp(raw: f64, t: &Value) -> f64 {
    let e = num(t, "Emissivity");
    let od = num(t, "ObjectDistance");
    let rtemp = num(t, "ReflectedApparentTemperature");
    let atemp = num(t, "AtmosphericTemperature");
    let irwtemp = num(t, "IRWindowTemperature");
    let irt = num(t, "IRWindowTransmission");
    let rh = num(t, "RelativeHumidity");
    let (pr1, pb, pf, po, pr2) = (
        num(t, "PlanckR1"),
        num(t, "PlanckB"),
        num(t, "PlanckF"),
        num(t, "PlanckO"),
        num(t, "PlanckR2"),
    );
    let (ata1, ata2, atb1, atb2, atx) = (
        num(t, "AtmosphericTransAlpha1"),
        num(t, "AtmosphericTransAlpha2"),
        num(t, "AtmosphericTransBeta1"),
        num(t, "AtmosphericTransBeta2"),
        num(t, "AtmosphericTransX"),
    );
    let emiss_wind = 1.0 - irt;
    let refl_wind = 0.0;
    let h2o = rh
        * (1.5587 + 0.06939 * atemp - 0.00027816 * atemp.powi(2) + 0.00000068455 * atemp.powi(3))
            .exp();
    let tau = |d: f64| {
        atx * (-(d / 2.0).sqrt() * (ata1 + atb1 * h2o.sqrt())).exp()
            + (1.0 - atx) * (-(d / 2.0).sqrt() * (ata2 + atb2 * h2o.sqrt())).exp()
    };
    let (tau1, tau2) = (tau(od), tau(od));
    let planck_raw = |c: f64| pr1 / (pr2 * ((pb / (c + 273.15)).exp() - pf)) - po;
    let raw_refl1_attn = (1.0 - e) / e * planck_raw(rtemp);
    let raw_atm1_attn = (1.0 - tau1) / e / tau1 * planck_raw(atemp);
    let raw_wind_attn = emiss_wind / e / tau1 / irt * planck_raw(irwtemp);
    let raw_refl2_attn = refl_wind / e / tau1 / irt / tau2 * planck_raw(rtemp);
    let raw_atm2_attn = (1.0 - tau2) / e / tau1 / irt / tau2 * planck_raw(atemp);
    let raw_obj = raw / e / tau1 / irt / tau2
        - raw_atm1_attn
        - raw_atm2_attn
        - raw_wind_attn
        - raw_refl1_attn
        - raw_refl2_attn;
    pb / (pr1 / (pr2 * (raw_obj + po)) + pf).ln() - 273.15
}

#[test]
fn zenmuse_xt_r_frame_matches_exiftool_and_the_planck_formula() {
    let path = testdata("thermal/thermal_dji_xtr.jpg");
    let p = path.to_str().expect("utf-8 path");
    // exiftool's constants and raw image.
    let tags: Value = serde_json::from_slice(&exiftool(&[
        "-j",
        "-n",
        "-RawThermalImageType",
        "-PlanckR1",
        "-PlanckB",
        "-PlanckF",
        "-PlanckO",
        "-PlanckR2",
        "-Emissivity",
        "-ObjectDistance",
        "-ReflectedApparentTemperature",
        "-AtmosphericTemperature",
        "-IRWindowTemperature",
        "-IRWindowTransmission",
        "-RelativeHumidity",
        "-AtmosphericTransAlpha1",
        "-AtmosphericTransAlpha2",
        "-AtmosphericTransBeta1",
        "-AtmosphericTransBeta2",
        "-AtmosphericTransX",
        p,
    ]))
    .expect("exiftool JSON");
    let tags = &tags[0];
    assert_eq!(tags["RawThermalImageType"], "TIFF", "{tags}");
    let tiff = exiftool(&["-b", "-RawThermalImage", p]);
    let reference_raw = image::load_from_memory_with_format(&tiff, image::ImageFormat::Tiff)
        .expect("exiftool's raw TIFF")
        .into_luma16();
    assert_eq!(reference_raw.dimensions(), (640, 512));

    // Our decoder: same raw words, same constants.
    let bytes = read(&path);
    let flir = decode_flir_jpeg(&bytes).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(flir.raw_format, RawFormat::Words);
    assert_eq!(flir.raw.dimensions(), reference_raw.dimensions());
    assert!(
        flir.raw.as_raw() == reference_raw.as_raw(),
        "raw words differ from exiftool's"
    );
    for (got, key) in [
        (flir.params.planck_r1, "PlanckR1"),
        (flir.params.planck_b, "PlanckB"),
        (flir.params.planck_o, "PlanckO"),
        (flir.params.planck_r2, "PlanckR2"),
        (flir.params.emissivity, "Emissivity"),
        (flir.params.object_distance_m, "ObjectDistance"),
        (
            flir.params.atmospheric_temperature_c,
            "AtmosphericTemperature",
        ),
        (flir.params.relative_humidity, "RelativeHumidity"),
    ] {
        let want = num(tags, key);
        assert!(
            (got - want).abs() <= 1e-4 * want.abs().max(1.0),
            "{key}: {got} vs exiftool {want}"
        );
    }

    // Temperatures: every pixel within 0.5 °C of exiftool + the formula.
    let IrField::Celsius(t) = decode_ir_bytes(&bytes, None).unwrap_or_else(|e| panic!("{e}"))
    else {
        panic!("the Zenmuse XT R frame decoded as a relative picture");
    };
    let (mut worst, mut ref_max, mut our_max) = (0f64, f64::MIN, f64::MIN);
    for (c, &raw) in t.celsius.iter().zip(reference_raw.as_raw()) {
        let want = raw2temp(f64::from(raw), tags);
        worst = worst.max((f64::from(*c) - want).abs());
        ref_max = ref_max.max(want);
        our_max = our_max.max(f64::from(*c));
    }
    eprintln!(
        "Zenmuse XT R: hottest {our_max:.2} °C vs exiftool + Planck {ref_max:.2} °C; worst pixel \
         difference {worst:.4} °C"
    );
    assert!(worst <= 0.5, "worst pixel {worst} °C off");
    assert!(
        ref_max > 30.0 && ref_max < 150.0,
        "reference {ref_max} °C: a scene, not a palette level"
    );

    // The images source delivers it in °C too, never as its palette picture.
    match decode_image_bytes(&bytes, CameraKind::Ir).unwrap_or_else(|e| panic!("{e}")) {
        FrameData::Thermal(th) => assert_eq!(th.celsius, t.celsius),
        other => panic!("images source gave {:?}", other.dimensions()),
    }
}

#[test]
fn dji_encoded_r_jpeg_is_refused_with_a_message() {
    // The first segments (Exif, one APP3 raw segment, APP4 parameters) of a real H20T frame.
    let bytes =
        read(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/dji_h20t_r_segments.jpg"));
    let err = decode_ir_bytes(&bytes, None).unwrap_err();
    assert!(matches!(err, ThermalError::DjiRJpeg), "{err}");
    assert!(err.to_string().contains("DJI's Thermal SDK"), "{err}");
    let err = decode_image_bytes(&bytes, CameraKind::Ir).unwrap_err();
    assert!(err.contains("DJI's Thermal SDK"), "{err}");
    // The FLIR-format DJI frame is not mistaken for it.
    let xtr = read(&testdata("thermal/thermal_dji_xtr.jpg"));
    assert!(!edge::thermal::is_dji_rjpeg(&xtr));
}
