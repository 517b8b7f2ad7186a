//! Vision stage timings on one core at 1920×1080 RGB + 640×512 IR, and the whole detection
//! path against Python onnxruntime + numpy on the same images, side by side in one run.
//!
//! `eval "$(scripts/setup)"; cargo bench -p edge --bench vision` (the Python side needs
//! `python3 -m pip install --target .cache/py onnxruntime numpy pillow`; it is reported as
//! missing, with that command, when absent). Figures go into edge/VISION.md.

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::Instant;

use edge::detect::{letterbox_into, Letterbox, OrtDetector, OrtDetectorConfig, ResizeScratch};
use edge::frame::ThermalImage;
use edge::masks::{mask_fractions_with, MaskScratch, SkyParams};
use edge::stages::{register_ir_into, Registration, RegistrationStage, UndistortStage};
use edge::thermal::{
    decode_ir_bytes, find_heat_spots_with, HeatParams, HeatScratch, LinearRadiometry,
};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Median wall time of `runs` calls after 3 warm-up calls, in ms.
fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut v: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let root = root();
    let runs = 30;
    println!("# edge vision bench (one thread; medians of {runs} runs)");

    // Inputs: a real photo scaled to 1920×1080, the real 640×512 aerial IR frame.
    let photo = image::open(root.join("testdata/photos/darknet_dog.jpg"))?.to_rgb8();
    let rgb = image::imageops::resize(&photo, 1920, 1080, image::imageops::FilterType::Triangle);
    let tmp = std::env::temp_dir().join(format!("edge-vision-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    let rgb_path = tmp.join("darknet_dog_1920x1080.png");
    rgb.save(&rgb_path)?;
    let ir = decode_ir_bytes(
        &std::fs::read(root.join("testdata/thermal/thermal_flirpy_baboons.jpg"))?,
        LinearRadiometry::default(),
    )?;
    let field_rel = ir.field;
    // Radiometric 640×512: the aerial frame mapped to 15–80 °C.
    let field_c = ThermalImage {
        width: field_rel.width,
        height: field_rel.height,
        celsius: field_rel
            .celsius
            .iter()
            .map(|v| 15.0 + v * (65.0 / 255.0))
            .collect(),
    };

    println!("\n| stage | input | median ms |\n|---|---|---|");
    let camera = geometry::Camera {
        width: 1920,
        height: 1080,
        k: geometry::Intrinsics {
            fx: 1400.0,
            fy: 1400.0,
            cx: 960.0,
            cy: 540.0,
        },
        dist: geometry::Distortion {
            k1: -0.28,
            k2: 0.09,
            p1: 0.0005,
            p2: -0.0003,
            k3: -0.01,
        },
    };
    let undistort = UndistortStage::new(&camera, 0.0)?;
    let mut undistorted = image::RgbImage::new(1920, 1080);
    let t = median_ms(runs, || {
        undistort
            .apply_into(black_box(&rgb), &mut undistorted)
            .expect("sizes match")
    });
    println!("| undistort (remap, bilinear) | 1920×1080 RGB8 | {t:.2} |");

    // rgb = 2·ir + (320, 28), in geometry's convention ir = 0.5·rgb − (160, 14).
    let sizes = geometry::calib::RegistrationSizes {
        rgb_width: 1920,
        rgb_height: 1080,
        ir_width: 640,
        ir_height: 512,
    };
    let reg = Registration::from_scale_offset(sizes, [0.5, 0.5], [-160.0, -14.0])?;
    let map = RegistrationStage::new(reg)?.ir_to_rgb_map()?;
    let mut on_rgb = Vec::new();
    let t = median_ms(runs, || {
        register_ir_into(&map, black_box(&field_c), &mut on_rgb).expect("sizes match")
    });
    println!("| register IR→RGB (warp °C) | 640×512 f32 → 1920×1080 | {t:.2} |");

    let params = HeatParams::default();
    let mut scratch = HeatScratch::default();
    let mut n_rel = 0;
    let t = median_ms(runs, || {
        n_rel = find_heat_spots_with(black_box(&field_rel), false, &params, &mut scratch).len()
    });
    println!("| heat spots, 8-bit relative (S1, 2-px regions) | 640×512 | {t:.3} |");
    let mut n_c = 0;
    let t = median_ms(runs, || {
        n_c = find_heat_spots_with(black_box(&field_c), true, &params, &mut scratch).len()
    });
    println!("| heat spots, radiometric (+45 °C threshold) | 640×512 | {t:.3} |");
    let coarse = HeatParams {
        region_ratio: 8.0 / 512.0,
        ..params
    };
    let t = median_ms(runs, || {
        find_heat_spots_with(black_box(&field_c), true, &coarse, &mut scratch);
    });
    println!("| heat spots, radiometric, 8-px regions | 640×512 | {t:.3} |");

    let mut mscratch = MaskScratch::default();
    let sky = SkyParams::default();
    let t = median_ms(runs, || {
        black_box(mask_fractions_with(black_box(&rgb), &sky, &mut mscratch));
    });
    println!("| masks: vegetation + sky, GVI + SOI | 1920×1080 RGB8 | {t:.2} |");

    let (mut resized, mut tensor) = (ResizeScratch::default(), Vec::new());
    let t = median_ms(runs, || {
        letterbox_into(
            black_box(&rgb),
            416,
            416,
            Letterbox::YoloxTopLeftBgr,
            &mut resized,
            &mut tensor,
        );
    });
    println!("| detector pre-processing (letterbox 416) | 1920×1080 RGB8 | {t:.2} |");
    // The same with the frame out of the caches (as after inference): 64 MB touched before
    // each timed call.
    let mut evict = vec![0u8; 64 << 20];
    let mut cold = Vec::new();
    for i in 0..runs + 3 {
        for v in evict.iter_mut().step_by(64) {
            *v = v.wrapping_add(1);
        }
        black_box(&evict);
        let t = Instant::now();
        letterbox_into(
            black_box(&rgb),
            416,
            416,
            Letterbox::YoloxTopLeftBgr,
            &mut resized,
            &mut tensor,
        );
        if i >= 3 {
            cold.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    println!(
        "| detector pre-processing, cold cache | 1920×1080 RGB8 | {:.2} |",
        median(cold)
    );
    println!("\n(heat spots found: {n_rel} relative, {n_c} radiometric)");

    // Detector: our whole path vs Python on the same images.
    let model = root.join("testdata/models/yolox_nano.onnx");
    let mut det = match OrtDetector::new(&OrtDetectorConfig::new(&model)) {
        Ok(d) => d,
        Err(e) => {
            println!("\nDETECTOR NOT MEASURED: {e}");
            return Ok(());
        }
    };
    let images: Vec<PathBuf> = vec![
        rgb_path.clone(),
        root.join("testdata/photos/darknet_dog.jpg"),
        root.join("testdata/photos/darknet_person.jpg"),
        root.join("testdata/photos/astronaut.png"),
    ];
    let decoded: Vec<image::RgbImage> = images
        .iter()
        .map(|p| image::open(p).map(|i| i.to_rgb8()))
        .collect::<Result<_, _>>()?;
    // Letterbox alone on each image (warm cache, back to back), to set against the "ours pre"
    // column below, which is measured inside detection right after inference.
    println!("\n| letterbox 416 alone | input | median ms |\n|---|---|---|");
    for (img, path) in decoded.iter().zip(&images) {
        let t = median_ms(runs, || {
            letterbox_into(
                black_box(img),
                416,
                416,
                Letterbox::YoloxTopLeftBgr,
                &mut resized,
                &mut tensor,
            );
        });
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        println!("| {name} | {}×{} | {t:.3} |", img.width(), img.height());
    }
    // Images interleaved (one call per image per round) so a burst of load on the shared
    // machine hits every image alike instead of whichever was being measured.
    let rust_pass = |det: &mut OrtDetector| -> Vec<[f64; 4]> {
        let mut samples = vec![[vec![], vec![], vec![], vec![]]; decoded.len()];
        for i in 0..runs + 2 {
            for (img, s) in decoded.iter().zip(samples.iter_mut()) {
                let t = Instant::now();
                det.detect_model_classes(img).expect("inference");
                let total = t.elapsed().as_secs_f64() * 1e3;
                if i >= 2 {
                    let tm = det.last_timings();
                    s[0].push(tm.preprocess_ms);
                    s[1].push(tm.inference_ms);
                    s[2].push(tm.postprocess_ms);
                    s[3].push(total);
                }
            }
        }
        samples.into_iter().map(|s| s.map(median)).collect()
    };
    let first = rust_pass(&mut det);
    let python = run_python(&root, &model, &images, runs);
    let second = rust_pass(&mut det);
    println!("\n| image | ours pre | ours post | ours inference | pre+post / inference | ours total | Python total | Python / ours |");
    println!("|---|---|---|---|---|---|---|---|");
    for (i, path) in images.iter().enumerate() {
        let r: [f64; 4] = [0, 1, 2, 3].map(|k| first[i][k].min(second[i][k]));
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let (py, ratio) = match &python {
            Ok(v) => {
                let key = path.display().to_string();
                let p = v["images"][&key]["total_ms"].as_f64().unwrap_or(f64::NAN);
                (format!("{p:.2}"), format!("{:.2}", p / r[3]))
            }
            Err(_) => ("—".into(), "—".into()),
        };
        println!(
            "| {name} | {:.2} | {:.3} | {:.2} | {:.1} % | {:.2} | {py} | {ratio} |",
            r[0],
            r[2],
            r[1],
            100.0 * (r[0] + r[2]) / r[1],
            r[3]
        );
    }
    if let Ok(v) = &python {
        println!(
            "\nPython side: onnxruntime {} (numpy + PIL pre/post, 1 intra-op thread)",
            v["onnxruntime"]
        );
        for path in &images {
            let p = &v["images"][&path.display().to_string()];
            println!(
                "  {}: pre {:.2} inf {:.2} post {:.2} ms",
                path.file_name()
                    .map(|n| n.to_string_lossy().to_string())
                    .unwrap_or_default(),
                p["preprocess_ms"].as_f64().unwrap_or(f64::NAN),
                p["inference_ms"].as_f64().unwrap_or(f64::NAN),
                p["postprocess_ms"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    if let Err(e) = python {
        println!("\nPYTHON REFERENCE NOT MEASURED: {e}");
    }
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}

/// Runs scripts/bench/detect_python.py with PYTHONPATH=.cache/py.
fn run_python(
    root: &Path,
    model: &Path,
    images: &[PathBuf],
    runs: usize,
) -> anyhow::Result<serde_json::Value> {
    let script = root.join("scripts/bench/detect_python.py");
    let out = std::process::Command::new("python3")
        .arg(&script)
        .arg("--model")
        .arg(model)
        .arg("--runs")
        .arg(runs.to_string())
        .arg("--json")
        .args(images)
        .env("PYTHONPATH", root.join(".cache/py"))
        .output()?;
    if !out.status.success() {
        anyhow::bail!(
            "{} failed ({}); install its packages with `python3 -m pip install --quiet --root-user-action=ignore \
             --target .cache/py onnxruntime numpy pillow`",
            script.display(),
            String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
        );
    }
    Ok(serde_json::from_slice(&out.stdout)?)
}
