//! The `edge detect|heat|fuse` commands run as a user runs them, on the vendored real files.
//! `detect` needs ONNX Runtime (`eval "$(scripts/setup)"`).

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use serde_json::Value;

fn testdata(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../testdata")
        .join(rel)
}

fn edge(args: &[&str]) -> Output {
    common::edge_command()
        .args(args)
        .output()
        .expect("run the edge binary")
}

fn ok_json(args: &[&str]) -> Value {
    let out = edge(args);
    assert!(
        out.status.success(),
        "edge {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "edge {args:?}: bad JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn tmp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("edge-vision-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

#[test]
fn heat_json_on_flir_jpegs() {
    let mug = testdata("thermal/thermal_flirone_mug.jpg");
    let v = ok_json(&["heat", "--image", mug.to_str().unwrap(), "--json"]);
    assert_eq!(v["radiometric"], true);
    assert_eq!(v["hottest_xy"], serde_json::json!([99, 215]));
    let spots = v["spots"].as_array().unwrap();
    assert_eq!(spots.len(), 1, "{v}");
    let peak = spots[0]["peak_c"].as_f64().unwrap();
    assert!((peak - 62.1).abs() < 0.5, "{peak}");
    assert!(v["timings_ms"]["heat"].as_f64().is_some());

    let ax8 = testdata("thermal/thermal_flir_ax8.jpg");
    let v = ok_json(&["heat", "--image", ax8.to_str().unwrap(), "--json"]);
    assert_eq!(v["spots"].as_array().unwrap().len(), 0, "{v}");
    // Lowering the absolute threshold below the wall's temperature turns the pipe into spots.
    let v = ok_json(&[
        "heat",
        "--image",
        ax8.to_str().unwrap(),
        "--json",
        "--min-temperature-c",
        "20",
    ]);
    assert!(!v["spots"].as_array().unwrap().is_empty(), "{v}");
}

#[test]
fn heat_on_16bit_png_needs_its_semantics() {
    let dir = tmp_dir("png16");
    let path = dir.join("ir16.png");
    // 300 K background (26.85 °C), a 350 K square (76.85 °C) in centi-kelvin counts.
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(64, 48, |x, y| {
        image::Luma([if (20..30).contains(&x) && (10..20).contains(&y) {
            35000
        } else {
            30000
        }])
    });
    img.save(&path).unwrap();
    // No meaning given: an error naming what to set, never a silent centi-kelvin reading.
    let out = edge(&["heat", "--image", path.to_str().unwrap(), "--json"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("Y16 semantics"), "{err}");
    let v = ok_json(&[
        "heat",
        "--image",
        path.to_str().unwrap(),
        "--json",
        "--y16",
        "centi-kelvin",
    ]);
    let spots = v["spots"].as_array().unwrap();
    assert_eq!(spots.len(), 1, "{v}");
    assert!((spots[0]["peak_c"].as_f64().unwrap() - 76.85).abs() < 1e-3);
    assert_eq!(
        spots[0]["bbox"],
        serde_json::json!([20.0, 10.0, 30.0, 20.0])
    );
    // A different map: raw / 1000 °C → 30 and 35 °C, below 45 °C: no spot.
    let v = ok_json(&[
        "heat",
        "--image",
        path.to_str().unwrap(),
        "--json",
        "--radiometric-gain",
        "0.001",
        "--radiometric-offset",
        "0",
    ]);
    assert!((v["max_c"].as_f64().unwrap() - 35.0).abs() < 1e-3, "{v}");
    assert_eq!(v["spots"].as_array().unwrap().len(), 0);
}

#[test]
fn heat_json_on_a_palette_frame_has_no_celsius_fields() {
    let path = testdata("thermal/thermal_flirpy_baboons.jpg");
    let v = ok_json(&["heat", "--image", path.to_str().unwrap(), "--json"]);
    assert_eq!(v["radiometric"], false);
    assert!(v.get("max_c").is_none() && v.get("min_c").is_none(), "{v}");
    assert!(v["max_level"].as_f64().is_some(), "{v}");
    let spots = v["spots"].as_array().unwrap();
    assert!(!spots.is_empty(), "{v}");
    for s in spots {
        assert!(
            s.get("peak_c").is_none() && s.get("mean_c").is_none(),
            "{s}"
        );
        assert!(s["peak_level"].as_f64().is_some(), "{s}");
    }
}

#[test]
fn heat_on_the_zenmuse_xt_r_frame_reports_celsius() {
    let path = testdata("thermal/thermal_dji_xtr.jpg");
    let v = ok_json(&["heat", "--image", path.to_str().unwrap(), "--json"]);
    assert_eq!(v["radiometric"], true, "{v}");
    let max = v["max_c"].as_f64().unwrap();
    // radiometric_formats.rs checks every pixel against exiftool + the FLIR formula; here the
    // CLI must report the scene (a hot roof, about 60 °C), not a palette level (255).
    assert!(max > 40.0 && max < 80.0, "{max}");
}

#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn detect_json_in_original_pixels_with_site_classes() {
    if std::env::var_os("ORT_DYLIB_PATH").is_none() {
        // The command must say how to fix it.
        let out = edge(&[
            "detect",
            "--model",
            testdata("models/yolox_nano.onnx").to_str().unwrap(),
            "--image",
            testdata("photos/astronaut.png").to_str().unwrap(),
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("scripts/setup"), "{err}");
        panic!("ONNX Runtime is missing: run `eval \"$(scripts/setup)\"` before the tests (the CLI said: {err})");
    }
    let model = testdata("models/yolox_nano.onnx");
    let img = testdata("photos/darknet_dog.jpg");
    let v = ok_json(&[
        "detect",
        "--model",
        model.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--json",
    ]);
    let dets = v["detections"].as_array().unwrap();
    let find = |model_class: &str| {
        dets.iter()
            .find(|d| d["model_class"] == model_class)
            .cloned()
    };
    let car = find("car").unwrap_or_else(|| panic!("no car in {v}"));
    assert_eq!(car["class"], "vehicle");
    let b: Vec<f64> = car["bbox"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    // Reference box [466.7, 78.2, 691.5, 171.5] in the 768×576 original.
    for (got, want) in b.iter().zip([466.7, 78.2, 691.5, 171.5]) {
        assert!((got - want).abs() < 3.0, "{b:?}");
    }
    assert_eq!(find("dog").unwrap()["class"], "other");
    for key in ["preprocess", "inference", "postprocess", "total"] {
        assert!(
            v["timings_ms"][key].as_f64().is_some_and(|t| t >= 0.0),
            "{key} in {v}"
        );
    }
    // A missing model file is named in the error.
    let out = edge(&[
        "detect",
        "--model",
        "/nonexistent/m.onnx",
        "--image",
        img.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/m.onnx"));
}

/// A `[registration]` file as `edge calibrate register` writes it, for a 240×320 IR image
/// mapped by `rgb = k·ir + t`.
fn registration_toml(rgb_size: [u32; 2], k: f64, t: [f64; 2]) -> String {
    format!(
        "[registration]\nrgb_width = {}\nrgb_height = {}\nir_width = 240\nir_height = 320\n\
         scale_x = {s}\nscale_y = {s}\noffset_x_px = {ox}\noffset_y_px = {oy}\n\
         rgb_from_ir_h = [[{k}, 0.0, {tx}], [0.0, {k}, {ty}], [0.0, 0.0, 1.0]]\n\
         rms_scale_offset_px = 0.0\nrms_homography_px = 0.0\n",
        rgb_size[0],
        rgb_size[1],
        s = 1.0 / k,
        ox = -t[0] / k,
        oy = -t[1] / k,
        tx = t[0],
        ty = t[1],
    )
}

#[test]
fn fuse_writes_an_overlay_of_the_rgb_size() {
    let dir = tmp_dir("fuse");
    let reg = dir.join("registration.toml");
    // rgb = 1.5·ir + (76, 16), i.e. ir = rgb / 1.5 − (76, 16) / 1.5.
    std::fs::write(&reg, registration_toml([512, 512], 1.5, [76.0, 16.0])).unwrap();
    let out_png = dir.join("overlay.png");
    let rgb = testdata("photos/astronaut.png");
    let ir = testdata("thermal/thermal_flirone_mug.jpg");
    let out = edge(&[
        "fuse",
        "--rgb",
        rgb.to_str().unwrap(),
        "--ir",
        ir.to_str().unwrap(),
        "--registration",
        reg.to_str().unwrap(),
        "--out",
        out_png.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let overlay = image::open(&out_png).unwrap().to_rgb8();
    assert_eq!(overlay.dimensions(), (512, 512));
    let original = image::open(&rgb).unwrap().to_rgb8();
    // Outside the IR view (left strip) the photo is untouched; inside it is blended.
    assert_eq!(overlay.get_pixel(10, 200), original.get_pixel(10, 200));
    assert_ne!(overlay.get_pixel(250, 250), original.get_pixel(250, 250));
    // A registration for another RGB size is refused with both sizes named.
    std::fs::write(&reg, registration_toml([640, 480], 1.0, [0.0, 0.0])).unwrap();
    let out = edge(&[
        "fuse",
        "--rgb",
        rgb.to_str().unwrap(),
        "--ir",
        ir.to_str().unwrap(),
        "--registration",
        reg.to_str().unwrap(),
        "--out",
        out_png.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("512x512"));
}
