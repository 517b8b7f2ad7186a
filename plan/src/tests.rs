//! Planner tests on small problems: Eq. 1 by hand, hard limits, occlusion, seeded runs.

use std::path::Path;

use geometry::nalgebra::Vector3;
use proptest::prelude::*;

use super::*;

const FLAT_CURVE: &str = "height_lo,height_hi,recall\n0,10000,1.0\n";

/// A 10 × 10 m site, 1 m units, the west half weighing 3, masts on the south fence.
fn small(extra: &str) -> Problem {
    let text = format!(
        r#"
[site]
outline_m = [[0, 0], [10, 0], [10, 10], [0, 10]]
cell_m = 1.0
[[areas]]
polygon_m = [[0, 0], [5, 0], [5, 10], [0, 10]]
weight = 3.0
[masts]
count = 2
region_m = [[[0, -1], [10, -1], [10, 0], [0, 0]]]
height_m = [4.0, 8.0]
pan_deg = [30.0, 150.0]
tilt_deg = [10.0, 60.0]
[cameras]
rgb = {{ width = 100, height = 220, fx = 353.57 }}
ir = {{ width = 64, height = 48, hfov_deg = 50.0 }}
[detector]
curve = "c.csv"
model_px_per_image_px = 1.0
{extra}
"#
    );
    let cfg = PlanConfig::from_toml(&text, Path::new("small.toml")).unwrap();
    Problem::new(cfg, RecallCurve::parse(FLAT_CURVE, "flat").unwrap())
}

#[test]
fn eq1_coverage_of_a_camera_over_the_west_half_is_three_quarters() {
    // Straight down from 20 m: the image spans x ∈ [-0.3, 5.3] at the ground, so the 50 west
    // units (weight 3) are covered and the 50 east ones (weight 1) are not, heads included:
    // Eq. 1 = 3·50 / (3·50 + 1·50) = 0.75.
    let p = small("");
    assert_eq!(p.cells.len(), 100);
    let pose =
        geometry::transform::look_at(Vector3::new(2.5, 5.0, 20.0), Vector3::new(2.5, 5.0, 0.0))
            .unwrap();
    let s = p.score_poses(&[pose]);
    assert!((s.coverage - 0.75).abs() < 1e-12, "{s:?}");
    assert!((s.recall - 0.75).abs() < 1e-12);
    assert_eq!(s.stereo, 0.0);
    // The same camera twice is still one angle: no stereo.
    assert_eq!(p.score_poses(&[pose, pose]).stereo, 0.0);
    // One camera never gives two detections; the same one twice (recall 1) always does where
    // it sees: the west half, 0.75 of the weight.
    assert_eq!(s.two_views, 0.0);
    assert!((p.score_poses(&[pose, pose]).two_views - 0.75).abs() < 1e-12);
}

#[test]
fn two_detections_follow_the_poisson_binomial() {
    // Recalls 0.5, 0.5, 0.2: P(0) = 0.25 · 0.8 = 0.2; P(1) = 2 · 0.25 · 0.8 + 0.25 · 0.2 = 0.45.
    let (p0, p1) = eval::none_and_one([0.5, 0.5, 0.2]);
    assert!(
        (p0 - 0.2).abs() < 1e-12 && (p1 - 0.45).abs() < 1e-12,
        "{p0} {p1}"
    );
    assert_eq!(eval::none_and_one([]), (1.0, 0.0));
}

#[test]
fn two_cameras_at_a_right_angle_give_stereo_one_at_a_shallow_angle_not() {
    let p = small("");
    let c = Vector3::new(5.0, 5.0, 0.0);
    let a = geometry::transform::look_at(Vector3::new(5.0, -60.0, 40.0), c).unwrap();
    let b = geometry::transform::look_at(Vector3::new(-60.0, 5.0, 40.0), c).unwrap();
    let near = geometry::transform::look_at(Vector3::new(-5.0, -60.0, 40.0), c).unwrap();
    let wide = p.score_poses(&[a, b]);
    let narrow = p.score_poses(&[a, near]);
    assert!(wide.coverage > 0.99 && wide.stereo > 0.99, "{wide:?}");
    assert!(narrow.stereo < 0.01, "{narrow:?}");
}

#[test]
fn a_keepout_building_blocks_the_view_behind_it() {
    let open = small("");
    let walled =
        small("[[keepout]]\npolygon_m = [[0, 2], [10, 2], [10, 3], [0, 3]]\nheight_m = 30.0\n");
    let pose =
        geometry::transform::look_at(Vector3::new(5.0, -20.0, 6.0), Vector3::new(5.0, 6.0, 0.0))
            .unwrap();
    let (a, b) = (open.score_poses(&[pose]), walled.score_poses(&[pose]));
    assert!(a.coverage > 0.5, "{a:?}");
    // Only the two rows in front of the wall remain (and the wall's own units are gone).
    assert!(b.coverage < 0.25 && b.coverage > 0.0, "{b:?}");
}

#[test]
fn seeded_runs_are_reproducible_and_both_methods_respect_the_limits() {
    let p = small("");
    for method in [Method::Ga, Method::Sa] {
        let a = plan(&p, method, 5, 400).unwrap();
        let b = plan(&p, method, 5, 400).unwrap();
        assert_eq!(a.outcome.genes, b.outcome.genes, "{method:?}");
        assert_eq!(a.outcome.evaluations, 400);
        assert!(p.feasible(&a.masts));
        for m in &a.masts {
            assert!((-1.0..=0.0 + 1e-9).contains(&m.position_m[1]), "{m:?}");
            assert!((4.0..=8.0).contains(&m.position_m[2]));
            assert!((30.0..=150.0).contains(&m.pan_deg) && (10.0..=60.0).contains(&m.tilt_deg));
        }
        // Better than the first random layout it saw.
        assert!(a.outcome.score.total > a.outcome.history[0].1, "{method:?}");
    }
}

#[test]
fn a_region_inside_a_keepout_has_no_feasible_layout() {
    let p = small("[[keepout]]\npolygon_m = [[-5, -5], [15, -5], [15, 0.5], [-5, 0.5]]\n");
    assert!(matches!(
        plan(&p, Method::Sa, 1, 50),
        Err(PlanError::NoFeasibleLayout { .. })
    ));
}

#[test]
fn bad_limits_name_their_field() {
    let text = "[site]\noutline_m = [[0,0],[1,0],[1,1]]\n[masts]\ncount = 1\nregion_m = [[[0,0],[1,0],[1,1]]]\nheight_m = [4, 8]\ntilt_deg = [10, 95]\n[cameras]\nrgb = { width = 10, height = 10, hfov_deg = 60 }\nir = { width = 10, height = 10, hfov_deg = 60 }\n[detector]\ncurve = \"c\"\nmodel_px_per_image_px = 1\n";
    let e = PlanConfig::from_toml(text, Path::new("p.toml")).unwrap_err();
    assert!(e.to_string().contains("masts.tilt_deg"), "{e}");
}

proptest! {
    #[test]
    fn any_genes_decode_inside_the_hard_limits(genes in proptest::collection::vec(0.0..=1.0f64, 10)) {
        let p = small("");
        let masts = p.decode(&genes).unwrap();
        prop_assert!(p.feasible(&masts));
    }
}

#[test]
fn workers_are_projected_as_the_detector_sees_them_in_the_alpha0_image() {
    // The calm site's RGB camera: where the raw frame shows a point, undistorting that pixel
    // into the edge's alpha-0 image (`geometry::undistort::undistort_points`, the arithmetic
    // of the edge's stage) lands where `detector_camera` projects it.
    let raw = eval::camera_of(&config::CameraModel {
        width: 1280,
        height: 720,
        hfov_deg: Some(80.0),
        fx: None,
        fy: None,
        cx: None,
        cy: None,
        distortion: [-0.12, 0.04, 0.0005, -0.0003, 0.0],
    });
    let seen = eval::detector_camera(&raw);
    assert!(seen.dist.is_zero());
    // Barrel distortion undistorted to valid pixels only spreads the wider undistorted field
    // over the same width: workers are ≈ 7 % shorter than through the raw intrinsics.
    assert!(seen.k.fx < raw.k.fx * 0.95, "{} vs {}", seen.k.fx, raw.k.fx);
    let pose =
        geometry::transform::look_at(Vector3::new(0.0, 0.0, 6.0), Vector3::new(20.0, 12.0, 0.0))
            .unwrap();
    let inv = pose.inverse();
    let mut raw_px = Vec::new();
    let mut want = Vec::new();
    for (x, y, z) in [
        (20.0, 12.0, 0.0),
        (14.0, 15.0, 1.75),
        (26.0, 6.0, 0.0),
        (12.0, 4.0, 0.0),
    ] {
        let p = Vector3::new(x, y, z);
        if let (Some(r), Some(s)) = (raw.project_world(&inv, &p), seen.project_world(&inv, &p)) {
            raw_px.push(r);
            want.push(s);
        }
    }
    assert!(want.len() >= 3);
    let mut got = Vec::new();
    geometry::undistort::undistort_points(&raw, &seen.k, &raw_px, &mut got);
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).norm() < 1e-3, "{g:?} vs {w:?}");
    }
    // No distortion: the camera as it is.
    let plain = geometry::Camera::new(640, 360, raw.k, geometry::Distortion::from_array([0.0; 5]));
    assert_eq!(eval::detector_camera(&plain), plain);
}

#[test]
fn a_link_that_is_neither_tcp_nor_serial_names_its_field() {
    let base = "[site]\noutline_m = [[0,0],[1,0],[1,1]]\n[masts]\ncount = 1\nregion_m = [[[0,0],[1,0],[1,1]]]\nheight_m = [6, 6]\ntilt_deg = [10, 45]\n[cameras]\nrgb = { width = 10, height = 10, hfov_deg = 60 }\nir = { width = 10, height = 10, hfov_deg = 60 }\n[detector]\ncurve = \"c\"\nmodel_px_per_image_px = 1\n";
    for bad in [
        "[output]\nlink = {}\n",
        "[output]\nlink = { tcp = \"a:1\", serial = \"/dev/x\" }\n",
        "[output]\nlink = { tcp = \"a:1\", baud = 9600 }\n",
        "[output]\nlink = { tcp = \"a \\\"b\" }\n",
    ] {
        let e = PlanConfig::from_toml(&format!("{base}{bad}"), Path::new("p.toml")).unwrap_err();
        assert!(e.to_string().contains("output.link"), "{bad}: {e}");
    }
    let ok = PlanConfig::from_toml(base, Path::new("p.toml")).unwrap();
    assert_eq!(ok.output.link.tcp.as_deref(), Some("127.0.0.1:7700"));
}
