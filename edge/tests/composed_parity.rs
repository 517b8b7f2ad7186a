//! The composed path (raw frame → model input / masks image in one resampling pass,
//! `geometry::resample::composed`) against the two-step path (undistort the full frame,
//! then letterbox it / compute the masks on it), on the real photographs: as they are (no
//! distortion) and upscaled to 1920×1080 and distorted synthetically through a real wide
//! lens (k1 = −0.29), so the undistortion part is exercised.
//!
//! Detections: same count, same classes, IoU ≥ 0.98, score within 0.01, real YOLOX-Nano
//! through real ONNX Runtime (`eval "$(scripts/setup)"` first). Masks: GVI and SOI within
//! 0.5 percentage points of the full-resolution result. Each test prints its worst case.
//!
//! The vendored photos are 512–825 px wide, so their own cases take the exact path and their
//! 1080p cases are upscaled (no sensor-scale texture). The tent path (1080p frames) on native
//! texture runs in CI on a 1920×1080 mosaic of the vendored photos at their native
//! resolution; the ignored tests at the end repeat the comparisons on native ≥ 1080p
//! photographs (Debian's `mate-backgrounds`), cropped, not resampled.

use std::path::{Path, PathBuf};

use edge::detect::{
    iou, ClassMapConfig, ModelDetection, ObjectDetector, OrtDetector, OrtDetectorConfig,
    PixelDetection, COCO_CLASSES,
};
use edge::detect::{Letterbox, LetterboxTransform};
use edge::masks::{mask_fractions, MaskFractions, SkyParams};
use edge::stages::{RawRgb, UndistortStage};
use edge::tiling::{TileRect, TiledDetector, TilingSettings};
use geometry::nalgebra::Point2;
use geometry::resample::composed::{
    area_reduction_for, min_footprint_px, RawFrame, Reduction, Reductions,
};
use geometry::resample::RgbRef;
use geometry::undistort::{new_camera_matrix, remap_rgb8, UndistortMap};
use geometry::{Camera, Distortion, Intrinsics};

fn testdata(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../testdata")
        .join(rel)
}

/// `name` from testdata/photos, or (`shwd_image_5.jpg`, not vendorable) from the shared data.
fn photo(name: &str) -> image::RgbImage {
    let mut candidates = vec![testdata(&format!("photos/{name}"))];
    if let Some(dir) = std::env::var_os("SITE_VISION_SHARED_DATA") {
        candidates.push(PathBuf::from(dir).join("photos").join(name));
    }
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    candidates.extend(
        workspace
            .ancestors()
            .map(|a| a.join("../shared/data/photos").join(name)),
    );
    candidates.push(PathBuf::from("/work/shared/data/photos").join(name));
    let path = candidates
        .iter()
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("{name} not found (looked in {candidates:?})"));
    image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8()
}

const PHOTOS: [&str; 4] = [
    "astronaut.png",
    "darknet_dog.jpg",
    "darknet_person.jpg",
    "shwd_image_5.jpg",
];

/// A 1080p camera behind a wide lens (the geometry bench's lens: k1 = −0.29).
fn wide_lens(w: u32, h: u32) -> Camera {
    let s = f64::from(w) / 1920.0;
    Camera::new(
        w,
        h,
        Intrinsics {
            fx: 1100.0 * s,
            fy: 1101.0 * s,
            cx: 961.3 * s,
            cy: 538.2 * s,
        },
        Distortion::from_array([-0.29, 0.11, 0.0012, -0.00014, -0.02]),
    )
}

/// The raw frame `camera` would take of a scene whose pinhole image (intrinsics of
/// `new_camera_matrix(camera, alpha = 1)`, which keeps every raw pixel inside it) is `scene`.
fn distort(scene: &image::RgbImage, camera: &Camera) -> image::RgbImage {
    let (w, h) = (camera.width, camera.height);
    let (k_scene, _) = new_camera_matrix(camera, 1.0, (w, h));
    let map = UndistortMap::from_fn(w, h, (w, h), |u, v| {
        k_scene.pixel_from_normalized(&camera.undistort_to_normalized(&Point2::new(u, v)))
    })
    .expect("map");
    let mut raw = image::RgbImage::new(w, h);
    remap_rgb8(&map, scene.as_raw(), &mut raw).expect("sizes");
    raw
}

/// The camera cases: each photo as it is with a distortion-free camera, and each photo
/// upscaled to 1920×1080 and distorted through [`wide_lens`]. `(label, raw frame, camera)`.
fn cases() -> Vec<(String, image::RgbImage, Camera)> {
    let mut out = Vec::new();
    for name in PHOTOS {
        let img = photo(name);
        let (w, h) = img.dimensions();
        let k = Intrinsics {
            fx: f64::from(w),
            fy: f64::from(w),
            cx: f64::from(w) / 2.0 - 0.5,
            cy: f64::from(h) / 2.0 - 0.5,
        };
        let pinhole = Camera::new(w, h, k, Distortion::from_array([0.0; 5]));
        let big = image::imageops::resize(&img, 1920, 1080, image::imageops::FilterType::Triangle);
        let lens = wide_lens(1920, 1080);
        out.push((format!("{name} {w}x{h} no distortion"), img, pinhole));
        out.push((
            format!("{name} 1920x1080 k1=-0.29"),
            distort(&big, &lens),
            lens,
        ));
    }
    out
}

/// A 1920×1080 mosaic of the vendored photographs at their native resolution (no resampling,
/// so their own fine texture stays at pixel scale): packed row by row, repeats mirrored.
fn mosaic() -> image::RgbImage {
    let photos: Vec<image::RgbImage> = PHOTOS.iter().map(|n| photo(n)).collect();
    let mut canvas = image::RgbImage::new(1920, 1080);
    let (mut x, mut y, mut row_h, mut k) = (0u32, 0u32, 0u32, 0usize);
    while y < 1080 {
        let mut p = photos[k % photos.len()].clone();
        if (k / photos.len()) % 2 == 1 {
            image::imageops::flip_horizontal_in_place(&mut p);
        }
        image::imageops::replace(&mut canvas, &p, i64::from(x), i64::from(y));
        x += p.width();
        row_h = row_h.max(p.height());
        k += 1;
        if x >= 1920 {
            (x, y, row_h) = (0, y + row_h, 0);
        }
    }
    canvas
}

/// The reduction the detector's composed map reads for the whole `camera` frame (what
/// `OrtDetector` picks: `area_reduction_for` its smallest footprint).
fn detector_reduction(stage: &UndistortStage, input: (u32, u32)) -> Reduction {
    let lens = stage.lens();
    let (w, h) = stage.size();
    let t = LetterboxTransform::new(w, h, input.0, input.1, Letterbox::YoloxTopLeftBgr);
    let [rw, rh] = t.resized_size;
    let (sx, sy) = (f64::from(w) / f64::from(rw), f64::from(h) / f64::from(rh));
    area_reduction_for(min_footprint_px((rw, rh), |u, v| {
        lens.raw_from_undistorted(Point2::new((u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5))
    }))
}

/// The tent path in CI: the 1080p mosaic (native texture, [`mosaic`]) without distortion and
/// through [`wide_lens`], composed vs two-step. Both frames take the tent reduction (checked),
/// which the vendored photos alone (≤ 825 px wide) never reach.
#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn composed_detections_on_a_native_texture_mosaic_match_the_two_step_path() {
    let mut det = detector();
    let mut reductions = Reductions::default();
    let scene = mosaic();
    let k = Intrinsics {
        fx: 1920.0,
        fy: 1920.0,
        cx: 959.5,
        cy: 539.5,
    };
    let pinhole = Camera::new(1920, 1080, k, Distortion::from_array([0.0; 5]));
    let lens = wide_lens(1920, 1080);
    let (mut worst_iou, mut worst_score, mut n) = (1f32, 0f32, 0usize);
    for (label, raw, camera) in [
        ("mosaic 1920x1080, no distortion", scene.clone(), pinhole),
        ("mosaic 1920x1080, k1=-0.29", distort(&scene, &lens), lens),
    ] {
        let stage = UndistortStage::new(&camera, 0.0).expect("stage");
        assert_eq!(
            detector_reduction(&stage, (416, 416)),
            Reduction::Tent2,
            "{label}: the composed map must read the tent-reduced frame"
        );
        let two_step = det
            .detect_model_classes(&stage.apply(&raw))
            .expect("two-step");
        let mut frame = RawRgb {
            frame: RawFrame::new(
                RgbRef::new(raw.as_raw(), 1920, 1080).expect("rgb"),
                &mut reductions,
            ),
            lens: stage.lens(),
        };
        let region = TileRect {
            x: 0,
            y: 0,
            width: 1920,
            height: 1080,
        };
        let composed = det
            .detect_raw_model_classes(&mut frame, region)
            .expect("composed");
        let (i, s) = compare(label, &model(&two_step), &model(&composed));
        eprintln!(
            "{label}: {} detections, worst IoU {i:.4}, worst score difference {s:.4}",
            two_step.len()
        );
        n += two_step.len();
        worst_iou = worst_iou.min(i);
        worst_score = worst_score.max(s);
    }
    assert!(
        n >= MOSAIC_MIN_DETECTIONS,
        "only {n} detections on the mosaic: the test would prove little"
    );
    eprintln!(
        "mosaic, composed vs two-step over {n} detections: worst IoU {worst_iou:.4}, worst score difference {worst_score:.4}"
    );
}

/// Detections the mosaic test needs over its two frames to mean something (30 on 2026-12-18).
const MOSAIC_MIN_DETECTIONS: usize = 20;

fn require_ort() {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if Path::new(&p).is_file() => {}
        _ => panic!("ONNX Runtime is missing: run `eval \"$(scripts/setup)\"` (sets ORT_DYLIB_PATH) before the tests"),
    }
}

fn detector() -> OrtDetector {
    require_ort();
    let names: Vec<String> = COCO_CLASSES.iter().map(|s| s.to_string()).collect();
    let mut config = OrtDetectorConfig::new(testdata("models/yolox_nano.onnx"));
    config.class_map = ClassMapConfig::identity(&names);
    config.composed_input = true;
    OrtDetector::new(&config).unwrap_or_else(|e| panic!("{e}"))
}

/// Worst IoU and worst score difference of `got` against `want` (same classes, matched
/// greedily by IoU); panics when the counts or a match fail the limits.
fn compare(label: &str, want: &[(u16, f32, [f32; 4])], got: &[(u16, f32, [f32; 4])]) -> (f32, f32) {
    assert_eq!(
        got.len(),
        want.len(),
        "{label}: {} detections composed vs {} two-step\ncomposed {got:?}\ntwo-step {want:?}",
        got.len(),
        want.len()
    );
    let mut used = vec![false; got.len()];
    let (mut worst_iou, mut worst_score) = (1f32, 0f32);
    for w in want {
        let (i, overlap) = got
            .iter()
            .enumerate()
            .filter(|(i, g)| !used[*i] && g.0 == w.0)
            .map(|(i, g)| (i, iou(&g.2, &w.2)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or_else(|| panic!("{label}: no class {} in {got:?}", w.0));
        used[i] = true;
        let ds = (got[i].1 - w.1).abs();
        assert!(
            overlap >= 0.98,
            "{label}: class {} IoU {overlap} ({:?} vs {:?})",
            w.0,
            got[i].2,
            w.2
        );
        assert!(
            ds <= 0.01,
            "{label}: class {} score {} vs {}",
            w.0,
            got[i].1,
            w.1
        );
        worst_iou = worst_iou.min(overlap);
        worst_score = worst_score.max(ds);
    }
    (worst_iou, worst_score)
}

fn model(d: &[ModelDetection]) -> Vec<(u16, f32, [f32; 4])> {
    d.iter()
        .map(|d| (d.model_class, d.score, d.bbox_px))
        .collect()
}

fn site(d: &[PixelDetection]) -> Vec<(u16, f32, [f32; 4])> {
    d.iter()
        .map(|d| (u16::from(d.class), d.score, d.bbox_px))
        .collect()
}

#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn composed_detections_match_the_two_step_path() {
    let mut det = detector();
    let mut reductions = Reductions::default();
    let (mut worst_iou, mut worst_score, mut n) = (1f32, 0f32, 0usize);
    for (label, raw, camera) in cases() {
        let stage = UndistortStage::new(&camera, 0.0).expect("stage");
        let undistorted = stage.apply(&raw);
        let two_step = det.detect_model_classes(&undistorted).expect("two-step");
        let (w, h) = raw.dimensions();
        let mut frame = RawRgb {
            frame: RawFrame::new(
                RgbRef::new(raw.as_raw(), w, h).expect("rgb"),
                &mut reductions,
            ),
            lens: stage.lens(),
        };
        let region = TileRect {
            x: 0,
            y: 0,
            width: w,
            height: h,
        };
        let composed = det
            .detect_raw_model_classes(&mut frame, region)
            .expect("composed");
        let (i, s) = compare(&label, &model(&two_step), &model(&composed));
        eprintln!(
            "{label}: {} detections, worst IoU {i:.4}, worst score difference {s:.4}",
            two_step.len()
        );
        n += two_step.len();
        worst_iou = worst_iou.min(i);
        worst_score = worst_score.max(s);
    }
    assert!(
        n >= 10,
        "only {n} detections over all cases: the test would prove little"
    );
    eprintln!(
        "composed vs two-step over {n} detections: worst IoU {worst_iou:.4}, worst score difference {worst_score:.4}"
    );
}

#[test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "needs ONNX Runtime, which does not start under qemu-aarch64 (scripts/test-aarch64); on aarch64 hardware run with --include-ignored"
)]
fn composed_tiles_match_the_two_step_tiles() {
    // Tiles are regions of the undistorted frame with their own composed maps.
    let inner = detector();
    let spec = TilingSettings {
        cols: 2,
        rows: 1,
        overlap: 0.2,
        full_frame: true,
    };
    let mut tiled = TiledDetector::new(inner, spec);
    let mut reductions = Reductions::default();
    let camera = wide_lens(1920, 1080);
    let stage = UndistortStage::new(&camera, 0.0).expect("stage");
    for name in ["shwd_image_5.jpg", "darknet_dog.jpg"] {
        let big = image::imageops::resize(
            &photo(name),
            1920,
            1080,
            image::imageops::FilterType::Triangle,
        );
        let raw = distort(&big, &camera);
        let two_step = tiled.detect(&stage.apply(&raw)).expect("two-step");
        let mut frame = RawRgb {
            frame: RawFrame::new(
                RgbRef::new(raw.as_raw(), 1920, 1080).expect("rgb"),
                &mut reductions,
            ),
            lens: stage.lens(),
        };
        let region = TileRect {
            x: 0,
            y: 0,
            width: 1920,
            height: 1080,
        };
        let composed = tiled
            .detect_raw(&mut frame, region)
            .expect("the ORT detector samples raw frames")
            .expect("composed");
        let (i, s) = compare(name, &site(&two_step), &site(&composed));
        eprintln!(
            "{name} 2x1 tiles + full frame: {} detections, worst IoU {i:.4}, worst score difference {s:.4}",
            two_step.len()
        );
    }
}

#[test]
fn masks_from_the_reduced_image_match_full_resolution() {
    let sky = SkyParams::default();
    let mut reductions = Reductions::default();
    let (mut worst_gvi, mut worst_soi) = (0f32, 0f32);
    for (label, raw, camera) in cases() {
        let stage = UndistortStage::new(&camera, 0.0).expect("stage");
        let full = mask_fractions(&stage.apply(&raw), &sky);
        let map = edge::pipeline::mask_map(&stage).expect("mask map");
        let (w, h) = raw.dimensions();
        let (mw, mh) = map.out_size();
        let mut small = image::RgbImage::new(mw, mh);
        let mut frame = RawFrame::new(
            RgbRef::new(raw.as_raw(), w, h).expect("rgb"),
            &mut reductions,
        );
        map.apply(&mut frame, &mut small).expect("apply");
        let reduced = mask_fractions(&small, &sky.at_scale(f64::from(mw) / f64::from(w)));
        let (dg, ds) = (
            (reduced.gvi - full.gvi).abs(),
            (reduced.soi - full.soi).abs(),
        );
        eprintln!(
            "{label}: masks image {mw}x{mh}; GVI {:.4} vs {:.4}, SOI {:.4} vs {:.4}",
            reduced.gvi, full.gvi, reduced.soi, full.soi
        );
        assert!(
            dg <= 0.005,
            "{label}: GVI {} vs full {}",
            reduced.gvi,
            full.gvi
        );
        assert!(
            ds <= 0.005,
            "{label}: SOI {} vs full {}",
            reduced.soi,
            full.soi
        );
        worst_gvi = worst_gvi.max(dg);
        worst_soi = worst_soi.max(ds);
    }
    eprintln!("reduced masks vs full resolution: worst |ΔGVI| {worst_gvi:.4}, worst |ΔSOI| {worst_soi:.4}");
}

/// Native ≥ 1080p photographs (real sensor-scale texture: foliage, sky, water, wood): the
/// nature backgrounds of Debian's `mate-backgrounds` package (GPL-2+, not vendorable, so read
/// where the package installs them).
const NATIVE_DIR: &str = "/usr/share/backgrounds/mate/nature";
const NATIVE: [&str; 9] = [
    "Aqua.jpg",
    "Blinds.jpg",
    "Garden.jpg",
    "LadyBird.jpg",
    "RainDrops.jpg",
    "Storm.jpg",
    "TwoWings.jpg",
    "Wood.jpg",
    "YellowFlower.jpg",
];

/// Each native photo's centre 1920×1080 crop (no resampling: the texture stays at sensor
/// scale) with a distortion-free camera, and distorted through [`wide_lens`].
fn native_cases() -> Vec<(String, image::RgbImage, Camera)> {
    let mut out = Vec::new();
    for name in NATIVE {
        let path = Path::new(NATIVE_DIR).join(name);
        let img = image::open(&path)
            .unwrap_or_else(|e| {
                panic!(
                    "{}: {e} (install the native photographs: apt-get install mate-backgrounds)",
                    path.display()
                )
            })
            .to_rgb8();
        let (w, h) = img.dimensions();
        assert!(w >= 1920 && h >= 1080, "{name} is {w}x{h}, not ≥ 1080p");
        let crop =
            image::imageops::crop_imm(&img, (w - 1920) / 2, (h - 1080) / 2, 1920, 1080).to_image();
        let k = Intrinsics {
            fx: 1920.0,
            fy: 1920.0,
            cx: 959.5,
            cy: 539.5,
        };
        let pinhole = Camera::new(1920, 1080, k, Distortion::from_array([0.0; 5]));
        let lens = wide_lens(1920, 1080);
        out.push((
            format!("{name} 1920x1080 crop, no distortion"),
            crop.clone(),
            pinhole,
        ));
        out.push((
            format!("{name} 1920x1080 crop, k1=-0.29"),
            distort(&crop, &lens),
            lens,
        ));
    }
    out
}

/// The reduced 480×270 undistorted image (the former opt-in `reduced_masks`, gone since the
/// masks are taken on the raw frame, `masks_on_the_raw_frame_*`) against the bar. It
/// is **not met** (2026-12-18: |ΔGVI| 0.025 on `Wood.jpg`, |ΔSOI| 0.010: sky through thin
/// branches, which the reduction merges), so the switch was dropped and this test fails
/// when run; it is ignored for that reason, not skipped silently.
#[test]
#[ignore = "fails: reduced masks miss the 0.5 pp bar on native photographs (why they are not used); needs apt-get install mate-backgrounds; run with --ignored to re-measure"]
fn masks_on_native_1080p_photos_match_full_resolution() {
    let sky = SkyParams::default();
    let mut reductions = Reductions::default();
    let (mut worst_gvi, mut worst_soi) = (0f32, 0f32);
    for (label, raw, camera) in native_cases() {
        let stage = UndistortStage::new(&camera, 0.0).expect("stage");
        let full = mask_fractions(&stage.apply(&raw), &sky);
        let map = edge::pipeline::mask_map(&stage).expect("mask map");
        let (mw, mh) = map.out_size();
        let mut small = image::RgbImage::new(mw, mh);
        let mut frame = RawFrame::new(
            RgbRef::new(raw.as_raw(), 1920, 1080).expect("rgb"),
            &mut reductions,
        );
        map.apply(&mut frame, &mut small).expect("apply");
        let reduced = mask_fractions(&small, &sky.at_scale(f64::from(mw) / 1920.0));
        let (dg, ds) = (
            (reduced.gvi - full.gvi).abs(),
            (reduced.soi - full.soi).abs(),
        );
        eprintln!(
            "{label}: masks image {mw}x{mh}; GVI {:.4} vs {:.4}, SOI {:.4} vs {:.4}",
            reduced.gvi, full.gvi, reduced.soi, full.soi
        );
        worst_gvi = worst_gvi.max(dg);
        worst_soi = worst_soi.max(ds);
    }
    eprintln!("native photos, reduced masks vs full resolution: worst |ΔGVI| {worst_gvi:.4}, worst |ΔSOI| {worst_soi:.4}");
    assert!(worst_gvi <= 0.005, "worst |ΔGVI| {worst_gvi}");
    assert!(worst_soi <= 0.005, "worst |ΔSOI| {worst_soi}");
}

/// Masks from the half-size (960×540) undistorted image, bilinear over the tent reduction
/// the detector's map already reads (one reduction per frame), on native texture: whether
/// they meet the 0.5 pp bar that the 480×270 image misses. **Not met** (2026-12-18:
/// |ΔGVI| 0.011 and |ΔSOI| 0.010 on `Wood.jpg`, the 480×270 image 0.025 / 0.010; every other
/// photo and the mosaic within 0.002), so it is not used; ignored for that.
#[test]
#[ignore = "fails: half-size masks miss the 0.5 pp bar on Wood.jpg (1.1 pp GVI); needs apt-get install mate-backgrounds; run with --ignored to re-measure"]
fn masks_from_the_half_size_tent_image_on_native_photos() {
    let sky = SkyParams::default();
    let mut reductions = Reductions::default();
    let (mut worst_gvi, mut worst_soi) = (0f32, 0f32);
    let mut all = native_cases();
    let lens = wide_lens(1920, 1080);
    let scene = mosaic();
    all.push(("mosaic, k1=-0.29".into(), distort(&scene, &lens), lens));
    for (label, raw, camera) in all {
        let stage = UndistortStage::new(&camera, 0.0).expect("stage");
        let full = mask_fractions(&stage.apply(&raw), &sky);
        let (w, h) = stage.size();
        let (mw, mh) = (w / 2, h / 2);
        let l = *stage.lens();
        let map = geometry::resample::composed::ComposedMap::with_reduction(
            (w, h),
            (mw, mh),
            Reduction::Tent2,
            |u, v| {
                l.raw_from_undistorted(Point2::new((u + 0.5) * 2.0 - 0.5, (v + 0.5) * 2.0 - 0.5))
            },
        )
        .expect("map");
        let mut small = image::RgbImage::new(mw, mh);
        let mut frame = RawFrame::new(
            RgbRef::new(raw.as_raw(), w, h).expect("rgb"),
            &mut reductions,
        );
        map.apply(&mut frame, &mut small).expect("apply");
        let reduced = mask_fractions(&small, &sky.at_scale(f64::from(mw) / f64::from(w)));
        let (dg, ds) = (
            (reduced.gvi - full.gvi).abs(),
            (reduced.soi - full.soi).abs(),
        );
        eprintln!(
            "{label}: half-size tent image; GVI {:.4} vs {:.4}, SOI {:.4} vs {:.4}",
            reduced.gvi, full.gvi, reduced.soi, full.soi
        );
        worst_gvi = worst_gvi.max(dg);
        worst_soi = worst_soi.max(ds);
    }
    eprintln!("half-size tent masks vs full resolution: worst |ΔGVI| {worst_gvi:.4}, worst |ΔSOI| {worst_soi:.4}");
    assert!(worst_gvi <= 0.005, "worst |ΔGVI| {worst_gvi}");
    assert!(worst_soi <= 0.005, "worst |ΔSOI| {worst_soi}");
}

/// The composed detector input on native-resolution texture (passes: 9 detections, worst
/// IoU 0.9959, worst score difference 0.0098 on 2026-12-18).
#[test]
#[ignore = "needs the native ≥ 1080p photographs of Debian's mate-backgrounds (apt-get install mate-backgrounds) and ONNX Runtime; run with --ignored"]
fn composed_detections_on_native_1080p_photos_match_the_two_step_path() {
    let mut det = detector();
    let mut reductions = Reductions::default();
    let (mut worst_iou, mut worst_score, mut n) = (1f32, 0f32, 0usize);
    for (label, raw, camera) in native_cases() {
        let stage = UndistortStage::new(&camera, 0.0).expect("stage");
        let two_step = det
            .detect_model_classes(&stage.apply(&raw))
            .expect("two-step");
        let mut frame = RawRgb {
            frame: RawFrame::new(
                RgbRef::new(raw.as_raw(), 1920, 1080).expect("rgb"),
                &mut reductions,
            ),
            lens: stage.lens(),
        };
        let region = TileRect {
            x: 0,
            y: 0,
            width: 1920,
            height: 1080,
        };
        let composed = det
            .detect_raw_model_classes(&mut frame, region)
            .expect("composed");
        let (i, s) = compare(&label, &model(&two_step), &model(&composed));
        eprintln!(
            "{label}: {} detections, worst IoU {i:.4}, worst score difference {s:.4}",
            two_step.len()
        );
        n += two_step.len();
        worst_iou = worst_iou.min(i);
        worst_score = worst_score.max(s);
    }
    eprintln!(
        "native photos, composed vs two-step over {n} detections: worst IoU {worst_iou:.4}, worst score difference {worst_score:.4}"
    );
}

/// The masks of `raw`'s full-resolution alpha-0 undistorted image through `camera`, and the
/// masks taken on the raw frame through its coverage of that image: `(full, raw grid)`.
fn full_and_raw_masks(
    raw: &image::RgbImage,
    camera: &Camera,
    sky: &SkyParams,
    scratch: &mut edge::masks::RawMaskScratch,
) -> (MaskFractions, MaskFractions) {
    let stage = UndistortStage::new(camera, 0.0).expect("stage");
    let full = mask_fractions(&stage.apply(raw), sky);
    let coverage = edge::pipeline::mask_coverage(&stage).expect("coverage");
    let (w, h) = raw.dimensions();
    let got = edge::masks::raw_mask_fractions_with(
        RgbRef::new(raw.as_raw(), w, h).expect("rgb"),
        &coverage,
        sky,
        scratch,
    )
    .expect("masks");
    (full, got)
}

/// Masks taken on the raw frame through its coverage of the full-resolution undistorted image
/// (`edge::masks::raw_mask_fractions_with`) against the masks of that undistorted image;
/// `(worst |ΔGVI|, worst |ΔSOI|)`, each case printed.
fn raw_masks_worst(cases: Vec<(String, image::RgbImage, Camera)>) -> (f32, f32) {
    let sky = SkyParams::default();
    let mut scratch = edge::masks::RawMaskScratch::default();
    let (mut worst_gvi, mut worst_soi) = (0f32, 0f32);
    for (label, raw, camera) in cases {
        let (full, got) = full_and_raw_masks(&raw, &camera, &sky, &mut scratch);
        let (dg, ds) = ((got.gvi - full.gvi).abs(), (got.soi - full.soi).abs());
        eprintln!(
            "{label}: raw masks GVI {:.4} vs {:.4}, SOI {:.4} vs {:.4}",
            got.gvi, full.gvi, got.soi, full.soi
        );
        worst_gvi = worst_gvi.max(dg);
        worst_soi = worst_soi.max(ds);
    }
    (worst_gvi, worst_soi)
}

#[test]
fn masks_on_the_raw_frame_match_full_resolution() {
    let mut all = cases();
    let lens = wide_lens(1920, 1080);
    all.push(("mosaic, k1=-0.29".into(), distort(&mosaic(), &lens), lens));
    let (g, s) = raw_masks_worst(all);
    eprintln!("raw masks vs full resolution: worst |ΔGVI| {g:.4}, worst |ΔSOI| {s:.4}");
    assert!(g <= 0.005, "worst |ΔGVI| {g}");
    assert!(s <= 0.005, "worst |ΔSOI| {s}");
}

#[test]
#[ignore = "needs the native ≥ 1080p photographs of Debian's mate-backgrounds (apt-get install mate-backgrounds); run with --ignored"]
fn masks_on_the_raw_frame_match_full_resolution_on_native_photos() {
    let (g, s) = raw_masks_worst(native_cases());
    eprintln!(
        "native photos, raw masks vs full resolution: worst |ΔGVI| {g:.4}, worst |ΔSOI| {s:.4}"
    );
    assert!(g <= 0.005, "worst |ΔGVI| {g}");
    assert!(s <= 0.005, "worst |ΔSOI| {s}");
}

/// A substation's sky, as a scene in normalised camera coordinates (x/z, y/z, y down): a sky
/// gradient above the horizon at y = 0.10, gravel and grass below it with a white helmet and
/// a white wall (sky-coloured, not sky), eight sagging conductors 1.0–2.0 px wide at 1080p
/// (f = 1100 px) at various angles, and a lattice gantry (two columns and a beam of 2–2.5 px
/// chords and diagonals). `(colour, is sky)` at one point; deterministic.
fn substation_scene(x: f64, y: f64) -> ([f64; 3], bool) {
    const PX: f64 = 1.0 / 1100.0;
    const HORIZON: f64 = 0.10;
    let sky = {
        let t = ((y + 0.6) / 0.7).clamp(0.0, 1.0);
        [105.0 + 70.0 * t, 150.0 + 48.0 * t, 220.0 + 8.0 * t]
    };
    let steel = [95.0, 100.0, 108.0];
    // The gantry: columns at x = −0.55 and 0.35 (0.035 wide) from the beam to the ground, the
    // beam between them from y = −0.32 to −0.28.
    let seg = |px: f64, py: f64, (ax, ay): (f64, f64), (bx, by): (f64, f64)| {
        let (dx, dy) = (bx - ax, by - ay);
        let t = (((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
        ((px - ax - t * dx).powi(2) + (py - ay - t * dy).powi(2)).sqrt()
    };
    let (beam_top, beam_bottom) = (-0.32, -0.28);
    for c in [-0.55, 0.35] {
        let (l, r) = (c - 0.0175, c + 0.0175);
        if x > l - 3.0 * PX && x < r + 3.0 * PX && y > beam_top - 3.0 * PX && y < HORIZON + 0.05 {
            if (x - l).abs() < 1.25 * PX || (x - r).abs() < 1.25 * PX {
                return (steel, false);
            }
            // Zigzag diagonals, pitch 0.035.
            let k = ((y - beam_top) / 0.035).floor();
            let y0 = beam_top + k * 0.035;
            let (a, b) = if k as i64 % 2 == 0 {
                ((l, y0), (r, y0 + 0.035))
            } else {
                ((r, y0), (l, y0 + 0.035))
            };
            if seg(x, y, a, b) < 1.0 * PX {
                return (steel, false);
            }
        }
    }
    if x > -0.55 && x < 0.35 && y > beam_top - 3.0 * PX && y < beam_bottom + 3.0 * PX {
        if (y - beam_top).abs() < 1.25 * PX || (y - beam_bottom).abs() < 1.25 * PX {
            return (steel, false);
        }
        let k = ((x + 0.55) / 0.04).floor();
        let x0 = -0.55 + k * 0.04;
        let (a, b) = if k as i64 % 2 == 0 {
            ((x0, beam_top), (x0 + 0.04, beam_bottom))
        } else {
            ((x0, beam_bottom), (x0 + 0.04, beam_top))
        };
        if seg(x, y, a, b) < 1.0 * PX {
            return (steel, false);
        }
    }
    if y >= HORIZON {
        if (x - 0.2).powi(2) + (y - 0.25).powi(2) < 0.01f64.powi(2) {
            return ([245.0, 245.0, 245.0], false); // helmet
        }
        if (0.4..0.6).contains(&x) && (0.14..0.22).contains(&y) {
            return ([230.0, 230.0, 225.0], false); // wall
        }
        // Gravel with a hashed texture, grass on the left.
        let (i, j) = ((x * 700.0).floor() as i64, (y * 700.0).floor() as i64);
        let hsh = (i.wrapping_mul(73_856_093) ^ j.wrapping_mul(19_349_663)).rem_euclid(31);
        let n = hsh as f64 - 15.0;
        return if x < -0.3 {
            ([70.0 + n, 120.0 + n, 50.0 + n], false)
        } else {
            ([105.0 + n, 100.0 + n, 92.0 + n], false)
        };
    }
    // Conductors: y = y0 + slope·x + sag·x², width in pixels at f = 1100.
    let conductors: [(f64, f64, f64, f64); 8] = [
        (-0.42, 0.02, 0.05, 1.0),
        (-0.36, -0.03, 0.06, 1.3),
        (-0.30, 0.05, 0.04, 1.6),
        (-0.22, 0.0, 0.08, 2.0),
        (-0.15, -0.08, 0.03, 1.0),
        (-0.08, 0.10, 0.02, 1.5),
        (-0.51, 0.70, 0.0, 1.2),
        (-0.325, -0.45, 0.0, 1.8),
    ];
    for (y0, slope, sag, width) in conductors {
        let f = y0 + slope * x + sag * x * x;
        let d = (y - f).abs() / (1.0 + (slope + 2.0 * sag * x).powi(2)).sqrt();
        if d < 0.5 * width * PX {
            return ([60.0, 62.0, 66.0], false);
        }
    }
    (sky, true)
}

/// `substation_scene` imaged by `n_of(x, y)` (normalised coordinates of a pixel position,
/// centres at integers) on a `w`×`h` grid, each pixel the mean of 3×3 samples (a sensor’s
/// area integration, which anti-aliases the conductors); `(image, true sky fraction)`.
fn render_substation(
    w: u32,
    h: u32,
    n_of: impl Fn(f64, f64) -> (f64, f64),
) -> (image::RgbImage, f64) {
    const S: usize = 3;
    // Normalised coordinates at the pixel corners, interpolated inside each pixel.
    let (cw, ch) = (w as usize + 1, h as usize + 1);
    let corners: Vec<(f64, f64)> = (0..ch * cw)
        .map(|i| n_of((i % cw) as f64 - 0.5, (i / cw) as f64 - 0.5))
        .collect();
    let mut img = image::RgbImage::new(w, h);
    let mut sky = 0usize;
    for (x, y, p) in img.enumerate_pixels_mut() {
        let (x, y) = (x as usize, y as usize);
        let c00 = corners[y * cw + x];
        let c10 = corners[y * cw + x + 1];
        let c01 = corners[(y + 1) * cw + x];
        let c11 = corners[(y + 1) * cw + x + 1];
        let mut acc = [0.0; 3];
        for j in 0..S {
            for i in 0..S {
                let (a, b) = ((i as f64 + 0.5) / S as f64, (j as f64 + 0.5) / S as f64);
                let nx = (1.0 - b) * ((1.0 - a) * c00.0 + a * c10.0)
                    + b * ((1.0 - a) * c01.0 + a * c11.0);
                let ny = (1.0 - b) * ((1.0 - a) * c00.1 + a * c10.1)
                    + b * ((1.0 - a) * c01.1 + a * c11.1);
                let (c, s) = substation_scene(nx, ny);
                for k in 0..3 {
                    acc[k] += c[k];
                }
                sky += usize::from(s);
            }
        }
        *p = image::Rgb(acc.map(|v| (v / (S * S) as f64).round() as u8));
    }
    (img, sky as f64 / (w as f64 * h as f64 * (S * S) as f64))
}

/// The substation sky cases: `(label, raw frame, camera, true SOI of the undistorted
/// alpha-0 image)`, as is (a distortion-free 1080p camera), through [`wide_lens`], and a
/// variant: the scene mirrored and seen 0.05 (normalised) lower by a 720p [`wide_lens`].
fn substation_cases() -> Vec<(String, image::RgbImage, Camera, f64)> {
    let mut out = Vec::new();
    let k = Intrinsics {
        fx: 1100.0,
        fy: 1100.0,
        cx: 959.5,
        cy: 539.5,
    };
    let pinhole = Camera::new(1920, 1080, k, Distortion::from_array([0.0; 5]));
    let cases = [
        ("substation sky, no distortion", pinhole, 1.0, 0.0),
        ("substation sky, k1=-0.29", wide_lens(1920, 1080), 1.0, 0.0),
        (
            "substation sky mirrored, 0.05 lower, 1280x720 k1=-0.29",
            wide_lens(1280, 720),
            -1.0,
            -0.05,
        ),
    ];
    for (label, camera, mirror, shift) in cases {
        let (w, h) = (camera.width, camera.height);
        let (raw, _) = render_substation(w, h, |x, y| {
            let n = camera.undistort_to_normalized(&Point2::new(x, y));
            (mirror * n.x, n.y + shift)
        });
        let (new_k, _) = new_camera_matrix(&camera, 0.0, (w, h));
        let (_, truth) = render_substation(w, h, |u, v| {
            (
                mirror * (u - new_k.cx) / new_k.fx,
                (v - new_k.cy) / new_k.fy + shift,
            )
        });
        out.push((label.to_string(), raw, camera, truth));
    }
    out
}

/// A conductor-crossed substation sky (the review of frame31: 4-connectivity cut the sky
/// between conductors off the top, 0.14–0.30 SOI against a true 0.58). The right SOI is the
/// scene's true sky fraction (S0: the sky's share of the view; a conductor's pixels are not
/// sky, the sky beyond it is): the masks on the raw grid match it within 0.5 pp, the bilinear
/// full-resolution masks within 1 pp (their interpolation blends thin conductors into sky
/// colour, so they read high), as is, through the k1 = −0.29 lens, and (a variant not tuned
/// on) mirrored, lower and at 720p, where the conductors are 0.7–1.3 px. Raw vs full is
/// printed: it misses 0.5 pp on the 720p variant by the reference's own blending.
#[test]
fn masks_of_a_conductor_crossed_sky() {
    // The opt-in bridge across thin structures (the default 4-connectivity reads 0.144
    // against a true 0.585: every strip between two wires is cut off the top).
    let sky = SkyParams {
        gap_px: Some(2),
        ..SkyParams::default()
    };
    let mut scratch = edge::masks::RawMaskScratch::default();
    let (mut worst_parity, mut worst_raw, mut worst_full) = (0f64, 0f64, 0f64);
    for (label, raw, camera, truth) in substation_cases() {
        let (full, got) = full_and_raw_masks(&raw, &camera, &sky, &mut scratch);
        eprintln!(
            "{label}: true SOI {truth:.4}, full-resolution {:.4}, raw grid {:.4}",
            full.soi, got.soi
        );
        worst_parity = worst_parity.max(f64::from((got.soi - full.soi).abs()));
        worst_raw = worst_raw.max((f64::from(got.soi) - truth).abs());
        worst_full = worst_full.max((f64::from(full.soi) - truth).abs());
    }
    eprintln!(
        "conductor sky: worst |SOI − truth| raw grid {worst_raw:.4}, full resolution {worst_full:.4}; worst |ΔSOI| raw vs full {worst_parity:.4}"
    );
    assert!(
        worst_raw <= 0.005,
        "raw grid |SOI − true sky fraction| {worst_raw}"
    );
    assert!(
        worst_full <= 0.01,
        "full-resolution |SOI − true sky fraction| {worst_full}"
    );
}
