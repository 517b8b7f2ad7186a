//! `edge calibrate …` end to end: intrinsics on the real photographs (compared with OpenCV's
//! numbers), stereo / register on synthetic corner files (there are no real RGB+IR chessboard
//! pairs in the data), extrinsics on synthetic ground control points.

mod common;

use geometry::calib::{iso_from_rvec_tvec, Registration};
use geometry::nalgebra::{Point2, Vector3};
use geometry::{Camera, Distortion, Intrinsics, Iso3};
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn tmp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("edge-calibrate-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn edge(args: &[String]) -> serde_json::Value {
    let out = common::edge_command()
        .args(args)
        .output()
        .expect("run edge");
    assert!(
        out.status.success(),
        "edge {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn write_camera(path: &Path, c: &Camera) {
    let d = c.dist;
    let text = format!(
        "[intrinsics]\nwidth = {}\nheight = {}\nfx = {}\nfy = {}\ncx = {}\ncy = {}\nk1 = {}\nk2 = {}\np1 = {}\np2 = {}\nk3 = {}\n",
        c.width, c.height, c.k.fx, c.k.fy, c.k.cx, c.k.cy, d.k1, d.k2, d.p1, d.p2, d.k3
    );
    std::fs::write(path, text).unwrap();
}

#[test]
fn intrinsics_json_on_real_photographs_matches_opencv() {
    let dir = repo().join("testdata/chessboard");
    let mut images: Vec<String> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| {
            panic!(
                "{} missing ({e}); it is vendored in the repo",
                dir.display()
            )
        })
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("left") && n.ends_with(".jpg"))
        })
        .map(|p| p.display().to_string())
        .collect();
    images.sort();
    assert_eq!(images.len(), 13);
    let out = tmp_dir("intr").join("left.toml");
    let mut args: Vec<String> = [
        "calibrate",
        "intrinsics",
        "--pattern",
        "9x6",
        "--square",
        "1.0",
        "--json",
        "--out",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.push(out.display().to_string());
    args.extend(images);
    let j = edge(&args);
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("opencv_reference_left.json")).unwrap(),
    )
    .unwrap();
    let cv = &reference["calibrate_left"];
    for key in ["fx", "fy", "cx", "cy"] {
        let (a, b) = (j[key].as_f64().unwrap(), cv[key].as_f64().unwrap());
        assert!((a - b).abs() / b < 0.01, "{key}: {a} vs OpenCV {b}");
    }
    for key in [
        "rms_px",
        "k1",
        "k2",
        "p1",
        "p2",
        "k3",
        "images_used",
        "images_rejected",
    ] {
        assert!(j.get(key).is_some(), "JSON lacks {key}: {j}");
    }
    assert!(j["rms_px"].as_f64().unwrap() <= 1.1 * cv["rms_px"].as_f64().unwrap());
    assert_eq!(j["images_used"], 13);
    assert_eq!(j["images_rejected"], 0);
    // The [intrinsics] table has exactly the keys the site config reads.
    let file: toml::Table = toml::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let mut keys: Vec<&str> = file["intrinsics"]
        .as_table()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    keys.sort();
    assert_eq!(
        keys,
        ["cx", "cy", "fx", "fy", "height", "k1", "k2", "k3", "p1", "p2", "width"]
    );
    assert!(file["quality"]["rms_px"].as_float().is_some());
}

#[test]
fn rejects_an_image_without_a_board_with_a_reason() {
    let dir = tmp_dir("reject");
    let blank = dir.join("blank.png");
    image::GrayImage::from_pixel(640, 480, image::Luma([128u8]))
        .save(&blank)
        .unwrap();
    let mut args: Vec<String> = ["calibrate", "intrinsics", "--json"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    for n in ["left01.jpg", "left02.jpg", "left03.jpg", "left04.jpg"] {
        args.push(
            repo()
                .join("testdata/chessboard")
                .join(n)
                .display()
                .to_string(),
        );
    }
    args.push(blank.display().to_string());
    let j = edge(&args);
    assert_eq!(j["images_used"], 4);
    assert_eq!(j["images_rejected"], 1);
    assert!(
        j["rejected"][0]["reason"]
            .as_str()
            .unwrap()
            .contains("saddle"),
        "{j}"
    );
}

/// Synthetic board corners of two cameras on one box, in a corner file.
fn synthetic_pair(
    dir: &Path,
    first: &Camera,
    second: &Camera,
    second_from_first: &Iso3,
    scale: f64,
) -> PathBuf {
    let object: Vec<Vector3<f64>> = (0..6)
        .flat_map(|r| (0..9).map(move |c| Vector3::new(c as f64, r as f64, 0.0)))
        .collect();
    let mut v1 = Vec::new();
    let mut v2 = Vec::new();
    for i in 0..8 {
        let a = i as f64 * 0.7;
        let pose = iso_from_rvec_tvec(
            &Vector3::new(0.35 * a.cos(), 0.35 * a.sin(), 0.05 * i as f64),
            &(Vector3::new(-4.0, -2.5, 12.0 + 0.5 * i as f64) * scale),
        );
        let pose = Iso3::from_parts(pose.translation, pose.rotation);
        let board_scale = |p: &Vector3<f64>| p * scale;
        let project = |cam: &Camera, pose: &Iso3, k: usize| -> Vec<[f64; 2]> {
            object
                .iter()
                .enumerate()
                .map(|(j, o)| {
                    let p = cam.project_world(pose, &board_scale(o)).unwrap();
                    let n = 0.1 * (((j * 7 + k * 13) % 11) as f64 / 5.0 - 1.0);
                    [p.x + n, p.y - n]
                })
                .collect()
        };
        v1.push(project(first, &pose, i));
        v2.push(project(second, &(second_from_first * pose), i + 100));
    }
    let j = serde_json::json!({
        "pattern": "9x6",
        "first": {"width": first.width, "height": first.height, "views": v1},
        "second": {"width": second.width, "height": second.height, "views": v2},
    });
    let path = dir.join("corners.json");
    std::fs::write(&path, j.to_string()).unwrap();
    path
}

fn rgb_camera() -> Camera {
    Camera {
        width: 640,
        height: 480,
        k: Intrinsics {
            fx: 530.0,
            fy: 528.0,
            cx: 330.0,
            cy: 240.0,
        },
        dist: Distortion {
            k1: -0.2,
            k2: 0.05,
            ..Default::default()
        },
    }
}

fn ir_camera() -> Camera {
    Camera {
        width: 384,
        height: 288,
        k: Intrinsics {
            fx: 300.0,
            fy: 300.0,
            cx: 190.0,
            cy: 146.0,
        },
        dist: Distortion::default(),
    }
}

#[test]
fn stereo_on_synthetic_corners_recovers_the_baseline() {
    let dir = tmp_dir("stereo");
    let truth = iso_from_rvec_tvec(
        &Vector3::new(0.01, -0.02, 0.0),
        &Vector3::new(-0.6, 0.04, 0.0),
    );
    let corners = synthetic_pair(&dir, &rgb_camera(), &ir_camera(), &truth, 1.0);
    let (c1, c2) = (dir.join("c1.toml"), dir.join("c2.toml"));
    write_camera(&c1, &rgb_camera());
    write_camera(&c2, &ir_camera());
    let out = dir.join("stereo.toml");
    let args: Vec<String> = [
        "calibrate",
        "stereo",
        "--json",
        "--cam1",
        &c1.display().to_string(),
        "--cam2",
        &c2.display().to_string(),
        "--corners",
        &corners.display().to_string(),
        "--out",
        &out.display().to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let j = edge(&args);
    let t: Vec<f64> = j["translation"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let err = (Vector3::new(t[0], t[1], t[2]) - truth.translation.vector).norm();
    assert!(err < 0.02, "T error {err}: {j}");
    assert!(j["rms_px"].as_f64().unwrap() < 0.2, "{j}");
    let file: toml::Table = toml::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert!(file["stereo"]["rotation"].as_array().is_some());
}

#[test]
fn register_on_synthetic_corners_writes_a_loadable_registration() {
    let dir = tmp_dir("register");
    let rgb = Camera {
        dist: Distortion::default(),
        ..rgb_camera()
    };
    let truth = iso_from_rvec_tvec(&Vector3::zeros(), &Vector3::new(0.0, -0.05, 0.0));
    let corners = synthetic_pair(&dir, &rgb, &ir_camera(), &truth, 20.0);
    let out = dir.join("reg.toml");
    let args: Vec<String> = [
        "calibrate",
        "register",
        "--json",
        "--corners",
        &corners.display().to_string(),
        "--out",
        &out.display().to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let j = edge(&args);
    assert!(
        (j["scale_x"].as_f64().unwrap() - 300.0 / 530.0).abs() < 3e-3,
        "{j}"
    );
    let reg = Registration::load(&out).unwrap();
    assert!(reg.rms_homography_px < 1.0, "{reg:?}");
    // The IR principal point maps near the RGB one (tiny baseline, far board).
    let p = reg.rgb_from_ir(Point2::new(190.0, 146.0));
    assert!((p - Point2::new(330.0, 240.0)).norm() < 3.0, "{p}");
}

#[test]
fn extrinsics_from_ground_control_points() {
    let dir = tmp_dir("gcp");
    let cam = rgb_camera();
    let cam_path = dir.join("cam.toml");
    write_camera(&cam_path, &cam);
    // Camera 6 m up at (-5, -5) looking at the site centre.
    let eye = Vector3::new(-5.0, -5.0, 6.0);
    let z = (Vector3::new(8.0, 6.0, 0.0) - eye).normalize();
    let x = z.cross(&Vector3::z()).normalize();
    let y = z.cross(&x);
    let rot = geometry::nalgebra::Rotation3::from_matrix_unchecked(
        geometry::nalgebra::Matrix3::from_columns(&[x, y, z]),
    );
    let site_from_camera = Iso3::from_parts(
        eye.into(),
        geometry::nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
    );
    let mut csv = String::from("x_m,y_m,z_m,u_px,v_px\n");
    for i in 0..10 {
        let p = Vector3::new(
            2.0 + (i % 5) as f64 * 3.0,
            1.0 + (i / 5) as f64 * 6.0,
            if i == 3 { 1.2 } else { 0.0 },
        );
        let q = cam.project_world(&site_from_camera.inverse(), &p).unwrap();
        csv.push_str(&format!("{},{},{},{},{}\n", p.x, p.y, p.z, q.x, q.y));
    }
    let gcp = dir.join("gcp.csv");
    std::fs::write(&gcp, csv).unwrap();
    let args: Vec<String> = [
        "calibrate",
        "extrinsics",
        "--json",
        "--camera",
        &cam_path.display().to_string(),
        "--gcp",
        &gcp.display().to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let j = edge(&args);
    let t: Vec<f64> = j["site_from_camera_translation_m"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!((Vector3::new(t[0], t[1], t[2]) - eye).norm() < 1e-4, "{j}");
    assert!(j["rms_px"].as_f64().unwrap() < 1e-4);
}

/// The file `edge calibrate register --out` writes is what `edge fuse --registration` reads:
/// synthetic corners for a 512×512 RGB camera and a 240×320 IR camera (the sizes of the
/// vendored astronaut photo and FLIR One mug), then the overlay on those real images.
#[test]
fn register_then_fuse_on_vendored_images() {
    let dir = tmp_dir("register-fuse");
    let rgb = Camera {
        width: 512,
        height: 512,
        k: Intrinsics {
            fx: 400.0,
            fy: 400.0,
            cx: 256.0,
            cy: 256.0,
        },
        dist: Distortion::default(),
    };
    let ir = Camera {
        width: 240,
        height: 320,
        k: Intrinsics {
            fx: 180.0,
            fy: 180.0,
            cx: 120.0,
            cy: 160.0,
        },
        dist: Distortion::default(),
    };
    let truth = iso_from_rvec_tvec(&Vector3::zeros(), &Vector3::new(0.03, 0.0, 0.0));
    let corners = synthetic_pair(&dir, &rgb, &ir, &truth, 20.0);
    let reg_path = dir.join("reg.toml");
    let args: Vec<String> = [
        "calibrate",
        "register",
        "--json",
        "--corners",
        &corners.display().to_string(),
        "--out",
        &reg_path.display().to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let j = edge(&args);
    assert_eq!(j["ir_width"].as_u64(), Some(240), "{j}");
    assert_eq!(j["rgb_width"].as_u64(), Some(512), "{j}");
    let text = std::fs::read_to_string(&reg_path).unwrap();
    assert!(
        text.contains("[registration]") && text.contains("[quality]"),
        "{text}"
    );
    let reg = Registration::load(&reg_path).unwrap();
    // The IR principal point lands near the RGB one (3 cm baseline, board ~20 m away).
    let p = reg.rgb_from_ir(Point2::new(120.0, 160.0));
    assert!((p - Point2::new(256.0, 256.0)).norm() < 3.0, "{p}");

    let photo = repo().join("testdata/photos/astronaut.png");
    let mug = repo().join("testdata/thermal/thermal_flirone_mug.jpg");
    let overlay = dir.join("overlay.png");
    let out = common::edge_command()
        .args(["fuse", "--rgb"])
        .arg(&photo)
        .arg("--ir")
        .arg(&mug)
        .arg("--registration")
        .arg(&reg_path)
        .arg("--out")
        .arg(&overlay)
        .output()
        .expect("run edge fuse");
    assert!(
        out.status.success(),
        "edge fuse failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let fused = image::open(&overlay)
        .unwrap_or_else(|e| panic!("overlay {} not written: {e}", overlay.display()))
        .to_rgb8();
    assert_eq!(fused.dimensions(), (512, 512));
    let original = image::open(&photo).unwrap().to_rgb8();
    // The IR view (about 2.2× larger in RGB pixels) covers the centre: it is blended there.
    assert_ne!(fused.get_pixel(256, 256), original.get_pixel(256, 256));
}
