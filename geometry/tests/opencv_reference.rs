//! The camera model and undistortion checked against OpenCV 5.1's own numbers and images on
//! the real chessboard photographs (testdata/chessboard/opencv_reference_left.json).

use std::path::PathBuf;

use geometry::undistort::{self, UndistortMap};
use geometry::{Camera, Distortion, Intrinsics};
use nalgebra::{Point2, Vector2, Vector3};
use serde_json::Value;

fn testdata(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../testdata/chessboard")
        .join(name)
}

fn reference() -> Value {
    let path = testdata("opencv_reference_left.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{} is missing ({e}); it is vendored in testdata/",
            path.display()
        )
    });
    serde_json::from_str(&text).expect("reference JSON parses")
}

fn f(v: &Value) -> f64 {
    v.as_f64().expect("number")
}

fn pairs(v: &Value) -> Vec<[f64; 2]> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|p| [f(&p[0]), f(&p[1])])
        .collect()
}

fn camera_from(k: &Value, d: &Value, size: (u32, u32)) -> Camera {
    let k = Intrinsics {
        fx: f(&k[0][0]),
        fy: f(&k[1][1]),
        cx: f(&k[0][2]),
        cy: f(&k[1][2]),
    };
    let d = Distortion::from_array([f(&d[0]), f(&d[1]), f(&d[2]), f(&d[3]), f(&d[4])]);
    Camera::new(size.0, size.1, k, d)
}

#[test]
fn forward_projection_matches_project_points() {
    let r = reference();
    let refs = &r["distortion_point_refs_left"];
    let cam = camera_from(&refs["K"], &refs["D"], (640, 480));
    let normalized = pairs(&refs["forward_normalized_xy"]);
    let expected = pairs(&refs["forward_pixels_projectPoints"]);
    assert_eq!(normalized.len(), expected.len());
    let mut worst: f64 = 0.0;
    for (n, e) in normalized.iter().zip(&expected) {
        let p = cam
            .project(&Vector3::new(n[0], n[1], 1.0))
            .expect("in front");
        worst = worst.max((p - Point2::new(e[0], e[1])).norm());
    }
    assert!(
        worst < 1e-9,
        "worst forward projection difference {worst} px"
    );
}

#[test]
fn undistort_points_matches_converged_opencv() {
    let r = reference();
    let refs = &r["distortion_point_refs_left"];
    let cam = camera_from(&refs["K"], &refs["D"], (640, 480));
    let inputs = pairs(&refs["undistort_input_pixels"]);
    let expected = pairs(&refs["undistortPoints_converged_normalized"]);
    let mut worst: f64 = 0.0;
    for (px, e) in inputs.iter().zip(&expected) {
        let n = cam.undistort_to_normalized(&Point2::new(px[0], px[1]));
        worst = worst.max((n - Vector2::new(e[0], e[1])).norm());
    }
    // 1e-12 normalised ≈ 5e-10 px.
    assert!(
        worst < 1e-11,
        "worst undistortPoints difference {worst} (normalised)"
    );
}

fn alpha_case(r: &Value, alpha: &str) -> (Camera, Intrinsics, [i32; 4]) {
    let u = &r["undistortion_left01"];
    let cam = camera_from(&u["K"], &u["D"], (640, 480));
    let k = &u[alpha]["newK"];
    let new_k = Intrinsics {
        fx: f(&k[0][0]),
        fy: f(&k[1][1]),
        cx: f(&k[0][2]),
        cy: f(&k[1][2]),
    };
    let roi = &u[alpha]["roi_xywh"];
    let roi = [0, 1, 2, 3].map(|i| roi[i].as_i64().expect("int") as i32);
    (cam, new_k, roi)
}

#[test]
fn new_camera_matrix_matches_get_optimal_new_camera_matrix() {
    let r = reference();
    for (name, alpha) in [("alpha0", 0.0), ("alpha1", 1.0)] {
        let (cam, expected_k, expected_roi) = alpha_case(&r, name);
        let (k, roi) = undistort::new_camera_matrix(&cam, alpha, (640, 480));
        let diffs = [
            k.fx - expected_k.fx,
            k.fy - expected_k.fy,
            k.cx - expected_k.cx,
            k.cy - expected_k.cy,
        ];
        eprintln!("{name}: ours {k:?} roi {roi:?}; diff {diffs:?}");
        for d in diffs {
            assert!(d.abs() < 0.05, "{name}: new K differs by {diffs:?} px");
        }
        let got = [roi.x, roi.y, roi.width, roi.height];
        for (g, e) in got.iter().zip(&expected_roi) {
            assert!(
                (g - e).abs() <= 1,
                "{name}: ROI {got:?} vs OpenCV {expected_roi:?}"
            );
        }
    }
}

fn load_gray(name: &str) -> image::GrayImage {
    let path = testdata(name);
    image::open(&path)
        .unwrap_or_else(|e| {
            panic!(
                "cannot read {} ({e}); it is vendored in testdata/",
                path.display()
            )
        })
        .to_luma8()
}

#[test]
fn remap_matches_cv2_remap_on_left01() {
    let r = reference();
    let src = load_gray("left01.jpg");
    for name in ["alpha0", "alpha1"] {
        let (cam, new_k, _) = alpha_case(&r, name);
        let expected = load_gray(&format!("left01_undistorted_{name}.png"));
        let map = UndistortMap::new(&cam, &new_k, (640, 480)).expect("map");
        let mut out = vec![0u8; 640 * 480];
        undistort::remap_gray8(&map, src.as_raw(), &mut out).expect("sizes match");
        let mut sum = 0u64;
        let mut max = 0u8;
        let mut differing = 0usize;
        for (a, b) in out.iter().zip(expected.as_raw()) {
            let d = a.abs_diff(*b);
            sum += u64::from(d);
            max = max.max(d);
            differing += usize::from(d > 0);
        }
        let mean = sum as f64 / out.len() as f64;
        eprintln!(
            "{name}: mean |ours - cv2.remap| = {mean:.5}, max {max}, {differing} pixels differ"
        );
        // Measured: mean 0.016, max 1 (the JPEG decoders alone differ by 1 on 2035 pixels).
        assert!(
            mean < 0.05,
            "{name}: mean abs difference {mean} grey levels"
        );
        assert!(max <= 2, "{name}: max abs difference {max} grey levels");
    }
}
