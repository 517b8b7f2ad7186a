//! A model a site brings: its class names come from the ONNX metadata (Ultralytics `names`),
//! their count is checked against the output, and NMS runs on the site classes after the
//! class map. The models are written at test time by `tests/data/make_site_model.py` (PyPI
//! `onnx`, installed by `scripts/setup`): a YOLOv8-shaped output with a known candidate table
//! (`site_yolov8.json`), whose expected labels and boxes are worked out here from that table.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use edge::detect::{
    ClassMapConfig, ClassNamesSource, DetectError, ObjectDetector, OrtDetector, OrtDetectorConfig,
};

fn require_ort() {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if Path::new(&p).is_file() => {}
        _ => panic!("ONNX Runtime is missing: run `eval \"$(scripts/setup)\"` (sets ORT_DYLIB_PATH) before the tests"),
    }
}

/// Writes the site models into a fresh folder and returns it.
fn site_models() -> PathBuf {
    let readers = std::env::var("SITE_VISION_PY_READERS").unwrap_or_else(|_| {
        panic!("SITE_VISION_PY_READERS is not set: run `eval \"$(scripts/setup)\"` (installs PyPI onnx)")
    });
    let dir = std::env::temp_dir().join(format!(
        "edge-site-model-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/make_site_model.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(&dir)
        .env("PYTHONPATH", &readers)
        .output()
        .expect("python3 must be installed to write the test models");
    assert!(
        out.status.success(),
        "{} failed (is PyPI onnx in {readers}? run `eval \"$(scripts/setup)\"`): {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

fn table(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("site_yolov8.json")).expect("candidate table");
    serde_json::from_str(&text).expect("candidate table JSON")
}

fn site_map() -> ClassMapConfig {
    ClassMapConfig {
        site_classes: ["worker", "excavator", "vehicle"]
            .map(String::from)
            .to_vec(),
        map: [
            ("hardhat_worker", "worker"),
            ("excavator", "excavator"),
            ("car", "vehicle"),
            ("truck", "vehicle"),
        ]
        .into_iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect(),
        unmapped_as: None,
    }
}

/// The table's candidate `i` as a box in pixels of a `side`×`side` image (the 64×64 input is
/// a centred letterbox of a square image: scale side/64, no padding).
fn image_box(t: &serde_json::Value, i: usize, side: f32) -> [f32; 4] {
    let c = &t["candidates"][i]["cxcywh"];
    let v = |k: usize| c[k].as_f64().expect("number") as f32;
    let s = side / 64.0;
    [
        (v(0) - v(2) / 2.0) * s,
        (v(1) - v(3) / 2.0) * s,
        (v(0) + v(2) / 2.0) * s,
        (v(1) + v(3) / 2.0) * s,
    ]
}

fn close(a: [f32; 4], b: [f32; 4]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-3)
}

#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn site_model_labels_come_from_its_metadata_and_nms_runs_on_site_classes() {
    require_ort();
    let dir = site_models();
    let t = table(&dir);
    let mut config = OrtDetectorConfig::new(dir.join("site_yolov8.onnx"));
    config.class_map = site_map();
    let mut det = OrtDetector::new(&config).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(det.class_names_source(), ClassNamesSource::Metadata);
    let names: Vec<&str> = t["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap())
        .collect();
    assert_eq!(det.class_map().model_classes(), names.as_slice());

    let side = 128u32;
    let img = image::RgbImage::from_pixel(side, side, image::Rgb([90, 90, 90]));
    let got = det.detect(&img).unwrap_or_else(|e| panic!("{e}"));
    let site = det.site_classes();
    let labelled: Vec<(&str, f32, [f32; 4])> = got
        .iter()
        .map(|d| (site[d.class as usize].as_str(), d.score, d.bbox_px))
        .collect();
    // worker (0.9), excavator (0.85; its 0.6 twin suppressed), one vehicle: the car box
    // (0.8) — the truck box on the same vehicle (0.7) is the same site class.
    assert_eq!(labelled.len(), 3, "{labelled:?}");
    let want = [
        ("worker", 0.9, image_box(&t, 0, side as f32)),
        ("excavator", 0.85, image_box(&t, 1, side as f32)),
        ("vehicle", 0.8, image_box(&t, 3, side as f32)),
    ];
    for ((gc, gs, gb), (wc, ws, wb)) in labelled.iter().zip(want) {
        assert_eq!(*gc, wc, "{labelled:?}");
        assert!((gs - ws).abs() < 1e-6, "{gc}: score {gs} vs {ws}");
        assert!(close(*gb, wb), "{gc}: box {gb:?} vs {wb:?}");
    }

    // Model classes (no map): car and truck are two classes, both kept.
    let model = det.detect_model_classes(&img).unwrap();
    let mut classes: Vec<&str> = model
        .iter()
        .map(|d| names[d.model_class as usize])
        .collect();
    classes.sort_unstable();
    assert_eq!(classes, ["car", "excavator", "hardhat_worker", "truck"]);

    // The identity map reports the model's own labels.
    config.class_map =
        ClassMapConfig::identity(&names.iter().map(|s| s.to_string()).collect::<Vec<_>>());
    let mut det = OrtDetector::new(&config).unwrap();
    let got = det.detect(&img).unwrap();
    let site = det.site_classes();
    let mut labels: Vec<&str> = got
        .iter()
        .map(|d| site[d.class as usize].as_str())
        .collect();
    labels.sort_unstable();
    assert_eq!(labels, ["car", "excavator", "hardhat_worker", "truck"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn class_names_that_do_not_fit_the_output_are_refused() {
    require_ort();
    let dir = site_models();
    let mut config = OrtDetectorConfig::new(dir.join("site_yolov8_bad_count.onnx"));
    config.class_map = site_map();
    let err = OrtDetector::new(&config).unwrap_err();
    assert!(
        matches!(
            err,
            DetectError::ClassCountMismatch {
                names: 3,
                outputs: 4,
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string().contains("site_yolov8_bad_count.onnx"),
        "{err}"
    );
    // Configured names must fit too.
    let mut config = OrtDetectorConfig::new(dir.join("site_yolov8.onnx"));
    config.class_map = site_map();
    config.model_classes = Some(vec!["person".into(); 80]);
    let err = OrtDetector::new(&config).unwrap_err();
    assert!(err.to_string().contains("80 class names"), "{err}");
    // A map that names none of the site model's classes (the COCO default) is refused
    // instead of silently dropping every detection.
    let config = OrtDetectorConfig {
        class_map: ClassMapConfig {
            site_classes: vec!["vehicle".into()],
            map: [("bus".to_string(), "vehicle".to_string())].into(),
            unmapped_as: None,
        },
        ..OrtDetectorConfig::new(dir.join("site_yolov8.onnx"))
    };
    let err = OrtDetector::new(&config).unwrap_err();
    assert!(matches!(err, DetectError::NoMappedClass { .. }), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn the_cli_prints_site_and_model_labels() {
    require_ort();
    let dir = site_models();
    let img = dir.join("grey.png");
    image::RgbImage::from_pixel(128, 128, image::Rgb([90, 90, 90]))
        .save(&img)
        .unwrap();
    let out = common::edge_command()
        .args(["detect", "--json", "--model-labels", "--model"])
        .arg(dir.join("site_yolov8.onnx"))
        .arg("--image")
        .arg(&img)
        .output()
        .expect("edge binary");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(v["model"]["classes"], 4);
    assert_eq!(
        v["model"]["class_names_from"],
        "the model's `names` metadata"
    );
    let mut labels: Vec<&str> = v["detections"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["class"].as_str().unwrap())
        .collect();
    labels.sort_unstable();
    assert_eq!(labels, ["car", "excavator", "hardhat_worker", "truck"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn the_coco_model_without_names_is_taken_as_coco80() {
    require_ort();
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../testdata/models/yolox_nano.onnx");
    let det = OrtDetector::new(&OrtDetectorConfig::new(&model)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(det.class_names_source(), ClassNamesSource::Coco80);
    assert_eq!(det.class_map().model_classes()[7], "truck");
}
