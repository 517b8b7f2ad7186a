//! The vision stages on real files (testdata/, see testdata/NOTICE.md): FLIR radiometric
//! JPEGs against `reference_temperatures.json`, the 8-bit aerial frame's animals, and the
//! YOLOX-Nano detector against `reference_detections.json` (Python onnxruntime).
//!
//! The detector tests need ONNX Runtime: `eval "$(scripts/setup)"` sets ORT_DYLIB_PATH; they
//! fail with that instruction when it is missing. `shwd_image_5.jpg` is read from
//! `../shared/data/photos/` (or `$SITE_VISION_SHARED_DATA/photos/`).

use std::path::{Path, PathBuf};

use edge::detect::{ClassMapConfig, OrtDetector, OrtDetectorConfig, COCO_CLASSES};
use edge::thermal::{
    decode_flir_jpeg, decode_ir_bytes, find_heat_spots, HeatParams, IrField, IrView, RawFormat,
};
use serde_json::Value;

fn testdata(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../testdata")
        .join(rel)
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

fn json(path: &Path) -> Value {
    serde_json::from_slice(&read(path))
        .unwrap_or_else(|e| panic!("bad JSON {}: {e}", path.display()))
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Boxes `[x0, y0, x1, y1]` overlap.
fn overlaps(a: [f64; 4], b: [f64; 4]) -> bool {
    a[0] < b[2] && b[0] < a[2] && a[1] < b[3] && b[1] < a[3]
}

#[test]
fn flir_jpegs_match_reference_temperatures() {
    let reference = json(&testdata("thermal/reference_temperatures.json"));
    let images = reference["images"].as_object().expect("images object");
    assert_eq!(images.len(), 2, "expected the mug and the AX8 file");
    for (name, r) in images {
        let flir = decode_flir_jpeg(&read(&testdata(&format!("thermal/{name}"))))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(
            flir.raw_format,
            RawFormat::Png,
            "{name}: raw type {}",
            r["raw_type"]
        );
        assert_eq!(
            flir.raw.width() as u64,
            r["raw_width"].as_u64().unwrap(),
            "{name} width"
        );
        assert_eq!(
            flir.raw.height() as u64,
            r["raw_height"].as_u64().unwrap(),
            "{name} height"
        );
        let raw = flir.raw.as_raw();
        assert_eq!(
            *raw.iter().min().unwrap() as u64,
            r["raw_min"].as_u64().unwrap(),
            "{name} raw min"
        );
        assert_eq!(
            *raw.iter().max().unwrap() as u64,
            r["raw_max"].as_u64().unwrap(),
            "{name} raw max"
        );
        let m = &r["metadata"];
        let p = flir.params;
        for (got, key) in [
            (p.planck_r1, "PlanckR1"),
            (p.planck_b, "PlanckB"),
            (p.planck_f, "PlanckF"),
            (p.planck_o, "PlanckO"),
            (p.planck_r2, "PlanckR2"),
            (p.emissivity, "Emissivity"),
            (p.object_distance_m, "ObjectDistance"),
            (p.reflected_temperature_c, "ReflectedApparentTemperature"),
            (p.atmospheric_temperature_c, "AtmosphericTemperature"),
            (p.relative_humidity, "RelativeHumidity"),
        ] {
            let want = f(&m[key]);
            assert!(
                (got - want).abs() <= 1e-4 * want.abs().max(1.0),
                "{name} {key}: {got} vs {want}"
            );
        }
        let t = flir.to_thermal().unwrap_or_else(|e| panic!("{name}: {e}"));
        let (mut lo, mut hi, mut hot) = (f32::MAX, f32::MIN, 0usize);
        for (i, &c) in t.celsius.iter().enumerate() {
            lo = lo.min(c);
            if c > hi {
                hi = c;
                hot = i;
            }
        }
        let w = t.width as usize;
        assert!(
            (lo as f64 - f(&r["min_c"])).abs() <= 0.5,
            "{name} min {lo} vs {}",
            r["min_c"]
        );
        assert!(
            (hi as f64 - f(&r["max_c"])).abs() <= 0.5,
            "{name} max {hi} vs {}",
            r["max_c"]
        );
        let hx = r["hottest_xy"][0].as_u64().unwrap() as usize;
        let hy = r["hottest_xy"][1].as_u64().unwrap() as usize;
        assert_eq!(
            raw[hot],
            raw[hy * w + hx],
            "{name}: hottest pixel raw value differs"
        );
        let at_ref = t.celsius[hy * w + hx] as f64;
        assert!(
            (at_ref - f(&r["max_c"])).abs() <= 0.5,
            "{name} hottest pixel {at_ref} vs {}",
            r["max_c"]
        );
        let mut sorted = t.celsius.clone();
        sorted.sort_by(f32::total_cmp);
        let median = sorted[sorted.len() / 2] as f64;
        assert!(
            (median - f(&r["median_c"])).abs() <= 0.5,
            "{name} median {median} vs {}",
            r["median_c"]
        );

        // Heat spots: the mug gives exactly one, overlapping the reference region; AX8 none.
        let spots = find_heat_spots(IrView::Celsius(&t), &HeatParams::default());
        let regions = r["regions_above_threshold_min20px"].as_array().unwrap();
        assert_eq!(spots.len(), regions.len(), "{name}: spots {spots:?}");
        for (s, reg) in spots.iter().zip(regions) {
            let rb = [0, 1, 2, 3].map(|i| f(&reg["bbox"][i]));
            let sb = s.bbox_px.map(|v| v as f64);
            assert!(overlaps(sb, rb), "{name}: spot {sb:?} vs reference {rb:?}");
            let peak = s.peak_c().expect("a radiometric spot has a °C peak");
            assert!(
                (peak as f64 - f(&reg["peak_c"])).abs() <= 0.5,
                "{name}: peak {peak}"
            );
            // The spot's centroid lies inside the reference region.
            let [cx, cy] = s.centroid_px.map(|v| v as f64);
            assert!(
                cx >= rb[0] && cx <= rb[2] && cy >= rb[1] && cy <= rb[3],
                "{name}: centroid {cx},{cy}"
            );
        }
    }
}

#[test]
fn aerial_8bit_frame_gives_the_warm_animals() {
    let ir = decode_ir_bytes(&read(&testdata("thermal/thermal_flirpy_baboons.jpg")), None)
        .expect("decode baboons");
    let IrField::Relative(field) = &ir else {
        panic!("the 8-bit aerial frame decoded as °C");
    };
    assert_eq!((field.width, field.height), (640, 512));
    let spots = find_heat_spots(ir.view(), &HeatParams::default());
    // A palette frame's spots carry no temperature.
    assert!(spots
        .iter()
        .all(|s| s.peak_c().is_none() && s.mean_c().is_none()));
    for (ax, ay) in [(407.0f32, 181.0f32), (390.0, 192.0), (421.0, 222.0)] {
        let near = spots.iter().find(|s| {
            let [cx, cy] = s.centroid_px;
            (cx - ax).hypot(cy - ay) <= 4.0 && (s.bbox_px[2] - s.bbox_px[0]) <= 16.0
        });
        assert!(
            near.is_some(),
            "no compact spot near ({ax},{ay}); spots: {spots:?}"
        );
    }
    // The three animals are the three hottest spots.
    for s in &spots[..3] {
        assert!(
            s.centroid_px[0] > 380.0 && s.centroid_px[0] < 430.0,
            "{s:?}"
        );
    }
}

/// The ONNX Runtime library, or a failure naming the set-up command.
fn require_ort() {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if Path::new(&p).is_file() => {}
        _ => panic!("ONNX Runtime is missing: run `eval \"$(scripts/setup)\"` (sets ORT_DYLIB_PATH) before the tests"),
    }
}

fn shared_photo(name: &str) -> PathBuf {
    // `$SITE_VISION_SHARED_DATA`, else a `shared/data` beside the checkout or beside any of
    // its parent folders (the project's layout keeps it at `../shared/data`).
    let mut candidates: Vec<PathBuf> = std::env::var_os("SITE_VISION_SHARED_DATA")
        .map(PathBuf::from)
        .into_iter()
        .collect();
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    candidates.extend(workspace.ancestors().map(|a| a.join("../shared/data")));
    // This workplace keeps the shared folder here whatever the checkout's own path.
    candidates.push(PathBuf::from("/work/shared/data"));
    candidates
        .iter()
        .map(|dir| dir.join("photos").join(name))
        .find(|p| p.is_file())
        .unwrap_or_else(|| {
            panic!(
                "{name} is missing: it is not vendored (unclear copyright); put the shared data at \
                 ../shared/data beside the checkout or set SITE_VISION_SHARED_DATA (looked in {candidates:?})"
            )
        })
}

#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn yolox_matches_python_reference_on_photos() {
    require_ort();
    let reference = json(&testdata("photos/reference_detections.json"));
    let model = testdata("models/yolox_nano.onnx");
    let names: Vec<String> = COCO_CLASSES.iter().map(|s| s.to_string()).collect();
    let mut config = OrtDetectorConfig::new(&model);
    config.class_map = ClassMapConfig::identity(&names);
    config.decode.score_threshold = f(&reference["score_threshold"]) as f32;
    config.decode.nms_iou = f(&reference["nms_iou"]) as f32;
    let mut det = OrtDetector::new(&config).unwrap_or_else(|e| panic!("{e}"));
    let images = reference["images"].as_object().expect("images");
    let (mut worst_iou, mut worst_score) = (1f32, 0f64);
    assert!(
        images.contains_key("shwd_image_5.jpg"),
        "reference lists shwd_image_5.jpg"
    );
    for (name, r) in images {
        let path = if name == "shwd_image_5.jpg" {
            shared_photo(name)
        } else {
            testdata(&format!("photos/{name}"))
        };
        let img = image::open(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .to_rgb8();
        assert_eq!(img.width() as u64, r["width"].as_u64().unwrap());
        let got = det
            .detect_model_classes(&img)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let want = r["detections"].as_array().unwrap();
        assert_eq!(got.len(), want.len(), "{name}: got {got:?}");
        // Match each reference detection to an unused one of ours: same class, best IoU.
        let mut used = vec![false; got.len()];
        for w in want {
            let class = w["class"].as_str().unwrap();
            let wb = [0, 1, 2, 3].map(|i| f(&w["bbox"][i]) as f32);
            let best = got
                .iter()
                .enumerate()
                .filter(|(i, g)| !used[*i] && names[g.model_class as usize] == class)
                .map(|(i, g)| (i, edge::detect::iou(&g.bbox_px, &wb)))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let (i, iou) =
                best.unwrap_or_else(|| panic!("{name}: no {class} detection; got {got:?}"));
            used[i] = true;
            assert!(
                iou >= 0.95,
                "{name} {class}: IoU {iou} ({:?} vs {wb:?})",
                got[i].bbox_px
            );
            let ds = (got[i].score as f64 - f(&w["score"])).abs();
            assert!(
                ds <= 0.01,
                "{name} {class}: score {} vs {}",
                got[i].score,
                w["score"]
            );
            worst_iou = worst_iou.min(iou);
            worst_score = worst_score.max(ds);
        }
    }
    eprintln!("detector vs Python reference: worst IoU {worst_iou:.4}, worst score difference {worst_score:.4}");
}
