//! The edge frame budget: milliseconds per stage and in total for one frame, one core, on
//! the box's real code: RGB 1920×1080 and 1280×720 (a real photo distorted through a wide
//! lens, k1 = −0.29), IR 640×512 (the real aerial thermal frame), and the peak RSS.
//!
//! RGB per frame: the model input sampled from the raw frame by the composed map, inference,
//! decoding + NMS, masks (reduced undistorted image + GVI/SOI, on the raw frame, on the
//! full frame), and the whole `Pipeline::process` in three configurations interleaved frame
//! by frame over 5 rounds: the default (full-frame remap, letterbox of it, masks on it), the
//! composed input with full-frame masks, and the composed input with raw-frame masks. IR: heat spots on the raw
//! field and their undistortion (points only), and the whole `Pipeline::process`.
//!
//! `eval "$(scripts/setup)"; cargo bench -j 1 -p edge --bench frame_budget` (without ONNX
//! Runtime the detector rows are skipped). Figures: edge/VISION.md "Frame budget".

use std::path::{Path, PathBuf};
use std::time::Instant;

use edge::detect::{OrtDetector, OrtDetectorConfig};
use edge::frame::{Frame, FrameData, ThermalImage};
use edge::masks::{
    mask_fractions_with, raw_mask_fractions_with, MaskScratch, RawMaskScratch, SkyParams,
};
use edge::pipeline::{mask_map, Pipeline, PipelineConfig};
use edge::stages::{HeatSpotUndistort, RawRgb, UndistortStage};
use edge::thermal::{
    decode_ir_bytes, find_heat_spots_with, HeatParams, HeatScratch, IrField, IrView,
};
use edge::tiling::TileRect;
use geometry::nalgebra::Point2;
use geometry::resample::composed::{RawFrame, Reductions};
use geometry::resample::RgbRef;
use geometry::undistort::{new_camera_matrix, remap_rgb8, UndistortMap};
use geometry::{Camera, Distortion, Intrinsics};
use protocol::CameraKind;

const RUNS: usize = 30;
/// Rounds of the whole-pipeline comparison (each `RUNS` frames per configuration).
const ROUNDS: usize = 5;

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .trim()
        .to_string()
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median wall time of `RUNS` calls after 3 warm-up calls, in ms.
fn median_ms(mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    median(
        (0..RUNS)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// A camera of `w`×`h` behind the geometry bench's wide lens (scaled from 1080p).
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

/// The raw frame `camera` takes of `scene` (its pinhole image with alpha-1 intrinsics).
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

fn detector(root: &Path, composed: bool) -> Option<OrtDetector> {
    let path = std::env::var_os("ORT_DYLIB_PATH")?;
    if !Path::new(&path).is_file() {
        return None;
    }
    let mut config = OrtDetectorConfig::new(root.join("testdata/models/yolox_nano.onnx"));
    config.composed_input = composed;
    OrtDetector::new(&config).ok()
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kib| kib / 1024.0)
}

fn rgb_budget(root: &Path, photo: &image::RgbImage, w: u32, h: u32) -> anyhow::Result<()> {
    let camera = wide_lens(w, h);
    let scene = image::imageops::resize(photo, w, h, image::imageops::FilterType::Triangle);
    let raw = distort(&scene, &camera);
    let stage = UndistortStage::new(&camera, 0.0)?;
    let masks = mask_map(&stage)?;
    let sky = SkyParams::default();
    let (mw, mh) = masks.out_size();
    let mask_sky = sky.at_scale(f64::from(mw) / f64::from(w));
    let mut mask_img = image::RgbImage::new(mw, mh);
    let mut mask_scratch = MaskScratch::default();
    let mut reductions = Reductions::default();
    let region = TileRect {
        x: 0,
        y: 0,
        width: w,
        height: h,
    };
    let raw_ref = RgbRef::new(raw.as_raw(), w, h)?;
    println!("\n### RGB {w}×{h} (darknet_dog.jpg scaled, distorted through k1 = −0.29)\n");
    println!("| stage | median ms |\n|---|---|");
    let masks_ms = median_ms(|| {
        let mut frame = RawFrame::new(raw_ref, &mut reductions);
        masks.apply(&mut frame, &mut mask_img).expect("sizes");
        std::hint::black_box(mask_fractions_with(&mask_img, &mask_sky, &mut mask_scratch));
    });
    let mut undistorted = image::RgbImage::new(w, h);
    let remap_ms = median_ms(|| stage.apply_into(&raw, &mut undistorted).expect("sizes"));
    stage.apply_into(&raw, &mut undistorted)?;
    let full_masks_ms = median_ms(|| {
        std::hint::black_box(mask_fractions_with(&undistorted, &sky, &mut mask_scratch));
    });
    let t0 = Instant::now();
    let coverage = edge::pipeline::mask_coverage(&stage)?;
    let coverage_build_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut raw_scratch = RawMaskScratch::default();
    let raw_masks_ms = median_ms(|| {
        std::hint::black_box(
            raw_mask_fractions_with(raw_ref, &coverage, &sky, &mut raw_scratch).expect("sizes"),
        );
    });
    // The two masks side by side, call by call, and the median of the per-call ratios.
    let mut masks_ratio = Vec::new();
    for _ in 0..RUNS {
        let t0 = Instant::now();
        std::hint::black_box(mask_fractions_with(&undistorted, &sky, &mut mask_scratch));
        let t1 = Instant::now();
        std::hint::black_box(
            raw_mask_fractions_with(raw_ref, &coverage, &sky, &mut raw_scratch).expect("sizes"),
        );
        masks_ratio.push((t1 - t0).as_secs_f64() / t1.elapsed().as_secs_f64());
    }
    let masks_ratio = median(masks_ratio);
    println!(
        "| masks on the raw frame through its coverage (`raw_masks`; coverage built once in {coverage_build_ms:.0} ms) | {raw_masks_ms:.2} (full-frame masks / these, alternated: {masks_ratio:.2}) |"
    );
    let Some(mut det) = detector(root, true) else {
        println!("| masks: {mw}×{mh} undistorted image (composed) + GVI/SOI | {masks_ms:.2} |");
        println!("(no ONNX Runtime: run `eval \"$(scripts/setup)\"` for the detector rows)");
        return Ok(());
    };
    let (mut pre, mut inf, mut post) = (Vec::new(), Vec::new(), Vec::new());
    let (mut pre2, mut inf2, mut remap_cold, mut ratio) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..RUNS + 3 {
        // The two paths interleaved call by call, so load hits both alike, and each after an
        // inference (as in the pipeline: the caches hold the model's bytes, not the frame's).
        let mut frame = RgbRaw::new(raw_ref, &mut reductions, stage.lens());
        det.detect_raw_model_classes(&mut frame.0, region)?;
        let t = det.last_timings();
        let t0 = Instant::now();
        stage.apply_into(&raw, &mut undistorted)?;
        let remap = t0.elapsed().as_secs_f64() * 1e3;
        det.detect_model_classes(&undistorted)?;
        let t2 = det.last_timings();
        if i >= 3 {
            pre.push(t.preprocess_ms);
            inf.push(t.inference_ms);
            post.push(t.postprocess_ms);
            pre2.push(t2.preprocess_ms);
            inf2.push(t2.inference_ms);
            remap_cold.push(remap);
            ratio.push((remap + t2.preprocess_ms) / t.preprocess_ms);
        }
    }
    let (pre, inf, post) = (median(pre), median(inf), median(post));
    let (pre2, inf2) = (median(pre2), median(inf2));
    let (remap_cold, ratio) = (median(remap_cold), median(ratio));
    let frame = Frame::new(CameraKind::Rgb, 0, 0, FrameData::Rgb(raw.clone()));
    // The whole pipeline in three configurations, one frame each in turn (so load hits all
    // alike), `ROUNDS` rounds of `RUNS` frames: the default (two-step detector input,
    // masks on the full undistorted frame), the composed input with those masks, and the
    // composed input with the raw-frame masks (no full-frame remap at all).
    let configs = [(false, false), (true, false), (true, true)];
    let mut pipelines = Vec::new();
    for (composed, raw_masks) in configs {
        let config = PipelineConfig {
            raw_masks,
            ..PipelineConfig::default()
        };
        pipelines.push(
            Pipeline::new(config)
                .with_detector(Box::new(detector(root, composed).expect("second session")))
                .with_rgb_undistort(stage.clone()),
        );
    }
    let mut round_totals: Vec<[f64; 3]> = Vec::new();
    for round in 0..ROUNDS {
        let mut times: [Vec<f64>; 3] = Default::default();
        for i in 0..RUNS + 3 {
            for (pipeline, t) in pipelines.iter_mut().zip(times.iter_mut()) {
                let t0 = Instant::now();
                pipeline.process(&frame).expect("pipeline");
                if i >= 3 {
                    t.push(t0.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        let [a, b, c] = times.map(median);
        println!(
            "round {round}: whole `Pipeline::process` default {a:.2} ms, composed input {b:.2} ms, \
             composed input + raw masks {c:.2} ms -> default / composed + raw masks = {:.2}; load {}",
            a / c,
            loadavg()
        );
        round_totals.push([a, b, c]);
    }
    let over_rounds = |k: usize| median(round_totals.iter().map(|t| t[k]).collect());
    let ratio_over_rounds = |k: usize| median(round_totals.iter().map(|t| t[0] / t[k]).collect());
    let [total_ms, total_composed_ms, total_pair_ms] = [0, 1, 2].map(over_rounds);
    let (ratio_composed, ratio_pair) = (ratio_over_rounds(1), ratio_over_rounds(2));
    println!(
        "| full-frame undistortion (remap, bilinear): back to back / after an inference | {remap_ms:.2} / {remap_cold:.2} |"
    );
    println!("| letterbox of the undistorted frame (area resize into the tensor) | {pre2:.2} |");
    println!("| *or*: model input straight from the raw frame (composed tap sets) | {pre:.2} |");
    println!(
        "| inference (YOLOX-Nano 416, 1 thread) | {inf:.2} (in the two-step calls {inf2:.2}) |"
    );
    println!(
        "| (remap + letterbox) / composed input, after an inference, median of per-frame ratios | {ratio:.2} |"
    );
    println!("| decoding + NMS | {post:.3} |");
    println!("| masks: {mw}×{mh} undistorted image (composed) + GVI/SOI | {masks_ms:.2} |");
    println!("| (masks on the full undistorted frame, as before) | {full_masks_ms:.2} |");
    println!(
        "| **whole `Pipeline::process`, default (two-step input, full-frame masks)**, median of {ROUNDS} rounds | **{total_ms:.2}** |"
    );
    println!(
        "| whole `Pipeline::process`, `composed_input = true` (full-frame masks) | {total_composed_ms:.2} (default / this {ratio_composed:.2}) |"
    );
    println!(
        "| **whole `Pipeline::process`, `composed_input = true`, `raw_masks = true`** | **{total_pair_ms:.2}** (default / this **{ratio_pair:.2}**) |"
    );
    println!(
        "| *everything but inference: default / composed + raw masks* | *{:.2} / {:.2}* |",
        total_ms - inf2,
        total_pair_ms - inf
    );
    Ok(())
}

/// A raw frame with its lens, for the detector's composed path.
struct RgbRaw<'a>(RawRgb<'a>);

impl<'a> RgbRaw<'a> {
    fn new(
        raw: RgbRef<'a>,
        reductions: &'a mut Reductions,
        lens: &'a geometry::undistort::UndistortLens,
    ) -> Self {
        Self(RawRgb {
            frame: RawFrame::new(raw, reductions),
            lens,
        })
    }
}

fn ir_budget(root: &Path) -> anyhow::Result<()> {
    let ir = decode_ir_bytes(
        &std::fs::read(root.join("testdata/thermal/thermal_flirpy_baboons.jpg"))?,
        None,
    )?;
    let IrField::Relative(rel) = ir else {
        anyhow::bail!("the 8-bit aerial frame decoded as °C");
    };
    let field = ThermalImage {
        width: rel.width,
        height: rel.height,
        celsius: rel
            .level
            .iter()
            .map(|v| 15.0 + v * (65.0 / 255.0))
            .collect(),
    };
    let (w, h) = (field.width, field.height);
    // A 640×512 thermal camera, 56° HFOV, behind a k1 = −0.25 lens.
    let fx = 320.0 / 28f64.to_radians().tan();
    let camera = Camera::new(
        w,
        h,
        Intrinsics {
            fx,
            fy: fx,
            cx: 319.5,
            cy: 255.5,
        },
        Distortion::from_array([-0.25, 0.08, 0.0, 0.0, 0.0]),
    );
    let params = HeatParams::default();
    let mut scratch = HeatScratch::default();
    let stage = HeatSpotUndistort::new(&camera);
    let mut spots = Vec::new();
    let heat_ms =
        median_ms(|| spots = find_heat_spots_with(IrView::Celsius(&field), &params, &mut scratch));
    let points_ms = median_ms(|| {
        for s in &spots {
            std::hint::black_box(stage.apply(s));
        }
    });
    let mut pipeline = Pipeline::new(PipelineConfig::default()).with_ir_undistort(stage);
    let frame = Frame::new(CameraKind::Ir, 0, 0, FrameData::Thermal(field.clone()));
    let total_ms = median_ms(|| {
        pipeline.process(&frame).expect("pipeline");
    });
    println!("\n### IR {w}×{h} (thermal_flirpy_baboons.jpg as 15–80 °C, k1 = −0.25)\n");
    println!("| stage | median ms |\n|---|---|");
    println!("| heat spots on the raw field (S1, radiometric) | {heat_ms:.3} |");
    println!(
        "| undistortion of the {} spots (centroid + 8 box points each) | {points_ms:.3} |",
        spots.len()
    );
    println!("| **whole `Pipeline::process`** | **{total_ms:.3}** |");
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let root = root();
    println!(
        "# edge frame budget (one core, medians of {RUNS} frames); load {}",
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    let photo = image::open(root.join("testdata/photos/darknet_dog.jpg"))?.to_rgb8();
    rgb_budget(&root, &photo, 1920, 1080)?;
    rgb_budget(&root, &photo, 1280, 720)?;
    ir_budget(&root)?;
    println!(
        "\npeak RSS of this process (two ONNX Runtime sessions, 1080p buffers): {:.0} MiB; load {}",
        peak_rss_mib(),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    Ok(())
}
