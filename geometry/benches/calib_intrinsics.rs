//! Full intrinsic calibration of the 13 shared photographs (decode, detection, cornerSubPix,
//! Zhang and LM), timed next to OpenCV (`scripts/bench/calib_opencv.py`) in the same run.
//! Run: `cargo bench -p geometry --bench calib_intrinsics` (OpenCV from `.cache/py`).

use geometry::calib::{self, DetectOptions, GrayView, Pattern, PlanarView};
use std::path::PathBuf;
use std::time::Instant;

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = root.join("testdata/chessboard");
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("left") && n.ends_with(".jpg"))
        })
        .collect();
    paths.sort();
    let pattern = Pattern { cols: 9, rows: 6 };
    let options = DetectOptions::default();
    let repeats = 5;
    let mut best = (f64::INFINITY, 0.0, 0.0, 0.0);
    let mut result = None;
    for _ in 0..repeats {
        let t0 = Instant::now();
        let mut views = Vec::new();
        let (mut w, mut h) = (0, 0);
        let mut decode_s = 0.0;
        for p in &paths {
            let td = Instant::now();
            let img = image::open(p).expect("decodable JPEG").to_luma8();
            (w, h) = (img.width(), img.height());
            let px = img.into_raw();
            decode_s += td.elapsed().as_secs_f64();
            let view = GrayView::new(w as usize, h as usize, &px).expect("sized buffer");
            if let Ok(c) = calib::detect_chessboard(&view, pattern, &options) {
                views.push(PlanarView {
                    object: pattern.object_points(1.0),
                    image: c.points,
                });
            }
        }
        let t1 = Instant::now();
        let cal = calib::calibrate_intrinsics(&views, w, h).expect("calibration");
        let t2 = Instant::now();
        let run = (
            (t2 - t0).as_secs_f64(),
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64(),
            decode_s,
        );
        if run.0 < best.0 {
            best = run;
        }
        result = Some((cal, views.len()));
    }
    let (cal, n) = result.expect("ran");
    println!(
        "rust   : total {:.1} ms (detect {:.1} ms incl. JPEG decode {:.1} ms, calibrate {:.1} ms), {} images, rms {:.4} px, fx {:.3}  [best of {repeats}, one thread]",
        best.0 * 1e3,
        best.1 * 1e3,
        best.3 * 1e3,
        best.2 * 1e3,
        n,
        cal.rms_px,
        cal.camera.k.fx
    );
    let script = root.join("scripts/bench/calib_opencv.py");
    let out = std::process::Command::new("python3")
        .arg(&script)
        .arg(repeats.to_string())
        .env("PYTHONPATH", root.join(".cache/py"))
        .output();
    match out {
        Ok(o) if o.status.success() => {
            let line = String::from_utf8_lossy(&o.stdout);
            match serde_json::from_str::<serde_json::Value>(line.trim()) {
                Ok(j) => {
                    let total = j["total_s"].as_f64().unwrap_or(f64::NAN);
                    println!(
                        "opencv : total {:.1} ms (detect {:.1} ms, calibrate {:.1} ms), {} images, rms {:.4} px, fx {:.3}  [OpenCV {}, best of {repeats}, setNumThreads(1)]",
                        total * 1e3,
                        j["detect_s"].as_f64().unwrap_or(f64::NAN) * 1e3,
                        j["calibrate_s"].as_f64().unwrap_or(f64::NAN) * 1e3,
                        j["images"],
                        j["rms_px"].as_f64().unwrap_or(f64::NAN),
                        j["fx"].as_f64().unwrap_or(f64::NAN),
                        j["opencv"].as_str().unwrap_or("?")
                    );
                    println!("ratio  : rust / opencv = {:.2}", best.0 / total);
                }
                Err(e) => println!("opencv : unreadable output ({e}): {line}"),
            }
        }
        Ok(o) => println!(
            "opencv : not measured: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => println!("opencv : not measured: cannot run python3 ({e})"),
    }
}
