//! Calibration on real photographs (OpenCV's `samples/data` left*.jpg, 9x6) compared with
//! OpenCV 5.1's own results in `testdata/chessboard/opencv_reference_left.json`.

use geometry::calib::{self, DetectOptions, GrayView, Pattern};
use nalgebra::Point2;
use std::path::PathBuf;

fn chessboard_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../testdata/chessboard")
}

fn reference() -> serde_json::Value {
    let path = chessboard_dir().join("opencv_reference_left.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{} missing ({e}); it is vendored in testdata/chessboard",
            path.display()
        )
    });
    serde_json::from_str(&text).expect("reference JSON parses")
}

/// The 13 image names in the reference, sorted.
fn image_names(reference: &serde_json::Value) -> Vec<String> {
    let mut names: Vec<String> = reference["detection"]
        .as_object()
        .expect("detection table")
        .keys()
        .cloned()
        .collect();
    names.sort();
    names
}

fn load_gray(name: &str) -> (usize, usize, Vec<u8>) {
    let path = chessboard_dir().join(name);
    let img = image::open(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
        .to_luma8();
    (img.width() as usize, img.height() as usize, img.into_raw())
}

fn points(v: &serde_json::Value) -> Vec<Point2<f64>> {
    v.as_array()
        .expect("corner list")
        .iter()
        .map(|p| Point2::new(p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

#[test]
fn subpix_refiner_matches_opencv_from_opencv_raw_corners() {
    let reference = reference();
    let mut dists = Vec::new();
    for name in image_names(&reference) {
        let (w, h, px) = load_gray(&name);
        let view = GrayView::new(w, h, &px).unwrap();
        let det = &reference["detection"][&name];
        let raw = points(&det["corners_raw_findChessboardCorners"]);
        let sub = points(&det["corners_subpix"]);
        for (r, s) in raw.iter().zip(&sub) {
            let mine = calib::corner_subpix(&view, *r, &DetectOptions::default());
            dists.push((mine - s).norm());
        }
    }
    let med = median(dists.clone());
    let max = dists.iter().cloned().fold(0.0, f64::max);
    eprintln!("cornerSubPix from OpenCV's raw corners: median {med:.4} px, max {max:.4} px");
    assert!(med < 0.01, "median {med}");
}

#[test]
fn detected_corners_match_opencv() {
    let reference = reference();
    let pattern = Pattern { cols: 9, rows: 6 };
    let mut dists = Vec::new();
    for name in image_names(&reference) {
        let (w, h, px) = load_gray(&name);
        let view = GrayView::new(w, h, &px).unwrap();
        let found = calib::detect_chessboard(&view, pattern, &DetectOptions::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let sub = points(&reference["detection"][&name]["corners_subpix"]);
        let d: Vec<f64> = found
            .points
            .iter()
            .zip(&sub)
            .map(|(a, b)| (a - b).norm())
            .collect();
        eprintln!(
            "{name}: median {:.3} px, max {:.3} px",
            median(d.clone()),
            d.iter().cloned().fold(0.0, f64::max)
        );
        dists.extend(d);
    }
    let med = median(dists);
    eprintln!("all corners: median {med:.4} px");
    assert!(med < 0.1, "median distance to OpenCV's corners {med} px");
}

/// Detects all 13 boards and calibrates; shared by the checks below.
fn calibrate_left(options: &DetectOptions) -> calib::IntrinsicsCalibration {
    let reference = reference();
    let pattern = Pattern { cols: 9, rows: 6 };
    let mut views = Vec::new();
    let (mut w, mut h) = (0, 0);
    for name in image_names(&reference) {
        let (iw, ih, px) = load_gray(&name);
        (w, h) = (iw as u32, ih as u32);
        let view = GrayView::new(iw, ih, &px).unwrap();
        let found = calib::detect_chessboard(&view, pattern, options)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        views.push(calib::PlanarView {
            object: pattern.object_points(1.0),
            image: found.points,
        });
    }
    calib::calibrate_intrinsics(&views, w, h).expect("calibration converges")
}

#[test]
fn intrinsics_match_opencv_calibrate_camera() {
    let reference = reference();
    let cv = &reference["calibrate_left"];
    let calib = calibrate_left(&DetectOptions::default());
    let k = calib.camera.k;
    eprintln!(
        "ours: rms {:.4} fx {:.3} fy {:.3} cx {:.3} cy {:.3} dist {:?}",
        calib.rms_px, k.fx, k.fy, k.cx, k.cy, calib.camera.dist
    );
    for (name, ours) in [("fx", k.fx), ("fy", k.fy), ("cx", k.cx), ("cy", k.cy)] {
        let theirs = cv[name].as_f64().unwrap();
        assert!(
            (ours - theirs).abs() / theirs < 0.01,
            "{name}: ours {ours}, OpenCV {theirs}"
        );
    }
    let cv_dist: Vec<f64> = cv["dist_k1_k2_p1_p2_k3"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let ours = calib.camera.dist.to_array();
    for (i, tol) in [0.005, 0.005, 1e-4, 1e-4, 0.01].iter().enumerate() {
        assert!(
            (ours[i] - cv_dist[i]).abs() < *tol,
            "distortion[{i}]: ours {}, OpenCV {}",
            ours[i],
            cv_dist[i]
        );
    }
    let cv_rms = cv["rms_px"].as_f64().unwrap();
    assert!(
        calib.rms_px <= cv_rms * 1.10,
        "RMS {} px vs OpenCV {cv_rms} px",
        calib.rms_px
    );
    // Per-view RMS in the same order as OpenCV's views.
    let views = cv["views"].as_array().unwrap();
    for (mine, theirs) in calib.per_view_rms_px.iter().zip(views) {
        let t = theirs["per_view_rms_px_opencv"].as_f64().unwrap();
        assert!(
            (mine - t).abs() < 0.05,
            "{}: per-view RMS {mine} vs {t}",
            theirs["file"]
        );
    }
}

#[test]
fn a_smaller_window_beats_opencv_rms() {
    // The README: OpenCV's 23x23 window drags edge corners; 5x5 gives about 0.195 px.
    let calib = calibrate_left(&DetectOptions {
        subpix_half_window: 5,
        ..Default::default()
    });
    let reference = reference();
    let cv = reference["calibrate_left"]["rms_px"].as_f64().unwrap();
    eprintln!(
        "half-window 5 (OpenCV winSize (5,5)): rms {:.4}",
        calib.rms_px
    );
    assert!(
        calib.rms_px < cv,
        "rms {} not below OpenCV's {cv}",
        calib.rms_px
    );
}
