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
    decode_ir_bytes, find_heat_spots_with, HeatParams, HeatScratch, IrField, IrView,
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
        None,
    )?;
    let IrField::Relative(field_rel) = ir else {
        anyhow::bail!("the 8-bit aerial frame decoded as °C");
    };
    // Radiometric 640×512: the aerial frame mapped to 15–80 °C.
    let field_c = ThermalImage {
        width: field_rel.width,
        height: field_rel.height,
        celsius: field_rel
            .level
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
        register_ir_into(&map, IrView::Celsius(black_box(&field_c)), &mut on_rgb)
            .expect("sizes match")
    });
    println!("| register IR→RGB (warp °C) | 640×512 f32 → 1920×1080 | {t:.2} |");

    let params = HeatParams::default();
    let mut scratch = HeatScratch::default();
    let mut n_rel = 0;
    let t = median_ms(runs, || {
        n_rel = find_heat_spots_with(
            IrView::Relative(black_box(&field_rel)),
            &params,
            &mut scratch,
        )
        .len()
    });
    println!("| heat spots, 8-bit relative (S1, 2-px regions) | 640×512 | {t:.3} |");
    let mut n_c = 0;
    let t = median_ms(runs, || {
        n_c =
            find_heat_spots_with(IrView::Celsius(black_box(&field_c)), &params, &mut scratch).len()
    });
    println!("| heat spots, radiometric (+45 °C threshold) | 640×512 | {t:.3} |");
    let coarse = HeatParams {
        region_ratio: 8.0 / 512.0,
        ..params
    };
    let t = median_ms(runs, || {
        find_heat_spots_with(IrView::Celsius(black_box(&field_c)), &coarse, &mut scratch);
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
    // Letterbox alone on each image, current code against the Run 3 code (edge/VISION.md),
    // alternating call by call so both see the same load; warm cache, and cold (64 MB
    // touched before each call, as after inference), to set against the "ours pre" column
    // below, measured inside detection right after inference.
    let mut old_scratch = run3::ResizeScratch::default();
    let mut time_pair = |img: &image::RgbImage, cold: bool| -> [f64; 2] {
        let (mut new_ms, mut old_ms) = (Vec::new(), Vec::new());
        for i in 0..runs + 3 {
            for (which, out) in [&mut new_ms, &mut old_ms].into_iter().enumerate() {
                if cold {
                    for v in evict.iter_mut().step_by(64) {
                        *v = v.wrapping_add(1);
                    }
                    black_box(&evict);
                }
                let t = Instant::now();
                if which == 0 {
                    letterbox_into(
                        black_box(img),
                        416,
                        416,
                        Letterbox::YoloxTopLeftBgr,
                        &mut resized,
                        &mut tensor,
                    );
                } else {
                    run3::letterbox_into(
                        black_box(img),
                        416,
                        416,
                        Letterbox::YoloxTopLeftBgr,
                        &mut old_scratch,
                        &mut tensor,
                    );
                }
                if i >= 3 {
                    out.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        [median(new_ms), median(old_ms)]
    };
    println!(
        "\n| letterbox 416 alone | input | Run 3 code ms | current ms | speed-up |\n|---|---|---|---|---|"
    );
    for (img, path) in decoded.iter().zip(&images) {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        for cold in [false, true] {
            if cold && img.width() < 1920 {
                continue;
            }
            let [new_ms, old_ms] = time_pair(img, cold);
            println!(
                "| {name}{} | {}×{} | {old_ms:.3} | {new_ms:.3} | {:.2}× |",
                if cold { ", cold cache" } else { "" },
                img.width(),
                img.height(),
                old_ms / new_ms
            );
        }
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

/// The letterbox of edge/VISION.md "Run 3" (u32 vertical sums, scalar-gather horizontal pass,
/// u8 row + table to f32), kept verbatim here only as the baseline that the current
/// `edge::detect::letterbox_into` is timed against in the same run.
mod run3 {
    use edge::detect::{Letterbox, LetterboxTransform};

    /// Fixed-point precision of the filter weights: each output sample's weights sum to `1 << 14`.
    const WEIGHT_BITS: u32 = 14;
    /// Fractional bits kept between the vertical and the horizontal pass (u16 intermediate).
    const MID_BITS: u32 = 8;

    /// Precomputed taps of a 1-D resampling filter (PIL-style bilinear: a triangle filter whose
    /// support widens with the downscale factor, so downscaling averages instead of aliasing),
    /// in fixed point.
    #[derive(Debug, Clone, Default)]
    struct Taps {
        /// First source index per output sample.
        start: Vec<u32>,
        /// Number of taps per output sample.
        len: Vec<u32>,
        /// Weights, `max_len` per output sample, summing to `1 << WEIGHT_BITS`.
        weights: Vec<u16>,
        max_len: usize,
    }

    impl Taps {
        /// PIL's `precompute_coeffs` for the triangle filter, then quantised so each sample's
        /// weights sum exactly to `1 << WEIGHT_BITS` (a flat image stays flat).
        fn new(src: u32, dst: u32) -> Self {
            let scale = src as f64 / dst as f64;
            let filter_scale = scale.max(1.0);
            let support = filter_scale; // triangle support 1.0 scaled
            let max_len = (support * 2.0).ceil() as usize + 1;
            let mut start = Vec::with_capacity(dst as usize);
            let mut len = Vec::with_capacity(dst as usize);
            let mut weights = vec![0u16; dst as usize * max_len];
            let mut real = vec![0f64; max_len];
            let one = (1u32 << WEIGHT_BITS) as f64;
            for i in 0..dst as usize {
                let centre = (i as f64 + 0.5) * scale;
                let lo = ((centre - support + 0.5).floor().max(0.0)) as usize;
                let hi = ((centre + support + 0.5).floor() as usize).min(src as usize);
                let n = hi.saturating_sub(lo).clamp(1, max_len);
                let mut sum = 0.0;
                for (k, wk) in real[..n].iter_mut().enumerate() {
                    let x = ((lo + k) as f64 - centre + 0.5) / filter_scale;
                    *wk = (1.0 - x.abs()).max(0.0);
                    sum += *wk;
                }
                let w = &mut weights[i * max_len..i * max_len + n];
                if sum <= 0.0 {
                    w[0] = 1 << WEIGHT_BITS;
                } else {
                    let mut total = 0u32;
                    for (q, r) in w.iter_mut().zip(&real[..n]) {
                        *q = (r / sum * one).round() as u16;
                        total += u32::from(*q);
                    }
                    let biggest = (0..n).fold(0, |b, k| if real[k] > real[b] { k } else { b });
                    // Put the rounding remainder on the largest tap.
                    let fix = (1i32 << WEIGHT_BITS) - total as i32;
                    w[biggest] = (i32::from(w[biggest]) + fix).max(0) as u16;
                }
                start.push(lo.min(src.saturating_sub(1) as usize) as u32);
                len.push(n as u32);
            }
            Self {
                start,
                len,
                weights,
                max_len,
            }
        }

        fn taps(&self, i: usize) -> (usize, &[u16]) {
            let n = self.len[i] as usize;
            (
                self.start[i] as usize,
                &self.weights[i * self.max_len..i * self.max_len + n],
            )
        }
    }

    /// Reusable buffers of the fixed-point resize: taps cached for the last (source, output)
    /// size pair and one row of intermediates; nothing is allocated per frame once sizes repeat.
    #[derive(Debug, Clone, Default)]
    pub struct ResizeScratch {
        key: Option<[u32; 4]>,
        hx: Taps,
        vy: Taps,
        /// Vertical-pass sums of one output row over the full source width (u32).
        acc: Vec<u32>,
        /// The same row with `MID_BITS` fractional bits.
        column: Vec<u16>,
        /// One output row, interleaved RGB8.
        row: Vec<u8>,
    }

    impl ResizeScratch {
        fn prepare(&mut self, sw: u32, sh: u32, dw: u32, dh: u32) {
            if self.key != Some([sw, sh, dw, dh]) {
                self.hx = Taps::new(sw, dw);
                self.vy = Taps::new(sh, dh);
                self.key = Some([sw, sh, dw, dh]);
            }
            let src_row = sw as usize * 3;
            self.acc.resize(src_row, 0);
            self.column.resize(src_row, 0);
            self.row.resize(dw as usize * 3, 0);
        }
    }

    /// Fixed-point separable PIL-style bilinear resize of an interleaved RGB8 image, one output
    /// row at a time: vertical pass first (contiguous, vectorises) keeping `MID_BITS` fractional
    /// bits, then the horizontal pass rounded to 8 bits; `emit(y, row)` receives each output row.
    /// Matches PIL's `resize(BILINEAR)` to within one grey level.
    fn resize_rows(
        src: &image::RgbImage,
        dst_w: u32,
        dst_h: u32,
        scratch: &mut ResizeScratch,
        emit: impl FnMut(usize, &[u8]),
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above); the function is the portable
            // integer code compiled with AVX2 enabled, so its result is bit-identical.
            unsafe { resize_rows_avx2(src, dst_w, dst_h, scratch, emit) };
            return;
        }
        resize_rows_portable(src, dst_w, dst_h, scratch, emit)
    }

    /// [`resize_rows_portable`] compiled with AVX2 (the vertical pass vectorises 8 lanes wide).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn resize_rows_avx2(
        src: &image::RgbImage,
        dst_w: u32,
        dst_h: u32,
        scratch: &mut ResizeScratch,
        emit: impl FnMut(usize, &[u8]),
    ) {
        resize_rows_portable(src, dst_w, dst_h, scratch, emit)
    }

    /// The resize itself (integer arithmetic only, so every instruction set gives the same bytes).
    #[inline(always)]
    fn resize_rows_portable(
        src: &image::RgbImage,
        dst_w: u32,
        dst_h: u32,
        scratch: &mut ResizeScratch,
        mut emit: impl FnMut(usize, &[u8]),
    ) {
        let (sw, sh) = src.dimensions();
        if sw == 0 || sh == 0 || dst_w == 0 || dst_h == 0 {
            return;
        }
        scratch.prepare(sw, sh, dst_w, dst_h);
        let s = src.as_raw();
        let row_len = sw as usize * 3;
        let ResizeScratch {
            hx,
            vy,
            acc,
            column,
            row,
            ..
        } = scratch;
        let mid_round = 1u32 << (WEIGHT_BITS - MID_BITS - 1);
        let out_shift = WEIGHT_BITS + MID_BITS;
        let out_round = 1u32 << (out_shift - 1);
        for y in 0..dst_h as usize {
            let (lo, w) = vy.taps(y);
            let first = &s[lo * row_len..(lo + 1) * row_len];
            let w0 = u32::from(w[0]);
            for (a, &v) in acc.iter_mut().zip(first) {
                *a = u32::from(v) * w0;
            }
            for (k, &wk) in w.iter().enumerate().skip(1) {
                let r = &s[(lo + k) * row_len..(lo + k + 1) * row_len];
                let wk = u32::from(wk);
                for (a, &v) in acc.iter_mut().zip(r) {
                    *a += u32::from(v) * wk;
                }
            }
            for (c, &a) in column.iter_mut().zip(acc.iter()) {
                *c = ((a + mid_round) >> (WEIGHT_BITS - MID_BITS)) as u16;
            }
            for (x, out) in row.chunks_exact_mut(3).enumerate() {
                let (lo, w) = hx.taps(x);
                let px = &column[lo * 3..(lo + w.len()) * 3];
                let (mut r, mut g, mut b) = (out_round, out_round, out_round);
                for (&wk, p) in w.iter().zip(px.chunks_exact(3)) {
                    let wk = u32::from(wk);
                    r += u32::from(p[0]) * wk;
                    g += u32::from(p[1]) * wk;
                    b += u32::from(p[2]) * wk;
                }
                out[0] = (r >> out_shift).min(255) as u8;
                out[1] = (g >> out_shift).min(255) as u8;
                out[2] = (b >> out_shift).min(255) as u8;
            }
            emit(y, row);
        }
    }

    /// Letterboxes `image` into a planar NCHW f32 tensor of `input_w`×`input_h` (written into
    /// `tensor`, reused between frames): the resize writes each output row straight into the
    /// three channel planes, and only the padding is filled separately. Returns where the
    /// image landed.
    pub fn letterbox_into(
        image: &image::RgbImage,
        input_w: u32,
        input_h: u32,
        style: Letterbox,
        scratch: &mut ResizeScratch,
        tensor: &mut Vec<f32>,
    ) -> LetterboxTransform {
        let t = LetterboxTransform::new(image.width(), image.height(), input_w, input_h, style);
        let [rw, rh] = t.resized_size;
        let (iw, plane) = (input_w as usize, input_w as usize * input_h as usize);
        let (pad_value, norm, bgr) = match style {
            Letterbox::YoloxTopLeftBgr => (114.0, 1.0, true),
            Letterbox::CentredRgbUnit => (114.0 / 255.0, 1.0 / 255.0, false),
        };
        // Same length every frame: no allocation after the first.
        tensor.resize(plane * 3, pad_value);
        let (px, py) = (t.pad_px[0] as usize, t.pad_px[1] as usize);
        let (rw, rh) = (rw as usize, rh as usize);
        for c in 0..3 {
            let out = &mut tensor[c * plane..(c + 1) * plane];
            for (y, orow) in out.chunks_exact_mut(iw).enumerate() {
                if y < py || y >= py + rh {
                    orow.fill(pad_value);
                } else {
                    orow[..px].fill(pad_value);
                    orow[px + rw..].fill(pad_value);
                }
            }
        }
        let lut: [f32; 256] = std::array::from_fn(|v| v as f32 * norm);
        let (first, rest) = tensor.split_at_mut(plane);
        let (second, third) = rest.split_at_mut(plane);
        let planes: [&mut [f32]; 3] = if bgr {
            [third, second, first] // plane of R, G, B
        } else {
            [first, second, third]
        };
        let [pr, pg, pb] = planes;
        resize_rows(image, rw as u32, rh as u32, scratch, |y, row| {
            let at = (y + py) * iw + px;
            let (r, g, b) = (
                &mut pr[at..at + rw],
                &mut pg[at..at + rw],
                &mut pb[at..at + rw],
            );
            for (((p, r), g), b) in row
                .chunks_exact(3)
                .zip(r.iter_mut())
                .zip(g.iter_mut())
                .zip(b.iter_mut())
            {
                *r = lut[p[0] as usize];
                *g = lut[p[1] as usize];
                *b = lut[p[2] as usize];
            }
        });
        t
    }
}
