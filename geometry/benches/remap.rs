//! The per-frame resampling budget of a 1920×1080 RGB8 camera, ours against OpenCV in the
//! same run (`geometry/benches/remap_opencv.py`, interleaved round by round):
//!
//! - full-frame undistortion: `remap_rgb8` (1 thread) and `remap_rgb8_threads(.., 2)` vs
//!   `cv2.remap` with float and fixed-point (CV_16SC2) maps at 1 and 2 threads;
//! - everything before inference: our composed map (box reduction + one tap set per output
//!   pixel from the raw frame into the 416×234 letterbox, written as the f32 BGR tensor with
//!   its padding) vs OpenCV's chain `cv2.remap` (CV_16SC2) + `cv2.resize(INTER_AREA)`, 1 thread;
//!   also with the 480×270 masks image from the same reduction;
//! - our own two-step path (full-frame remap + area resize into the tensor, the detector's
//!   default) against the composed one, hot and with cold caches, alternated frame by frame;
//! - the instruction counts of both (`valgrind --tool=callgrind`, which load does not move):
//!   each side run for two repeat counts, the difference divided by the difference.
//!
//! `cargo bench -j 1 -p geometry --bench remap` (OpenCV in `.cache/py`, see the script);
//! `REMAP_BENCH_CALLGRIND=0` skips the valgrind part. Figures: geometry/BENCHMARKS.md.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use geometry::nalgebra::Point2;
use geometry::resample::area::{resize_into_planes, PlaneTarget, ResizeScratch};
use geometry::resample::composed::{
    area_reduction_for, min_footprint_px, rgb8_into_planes, AreaMap, ComposedMap, RawFrame,
    Reductions,
};
use geometry::resample::RgbRef;
use geometry::undistort::{self, UndistortLens, UndistortMap};
use geometry::{Camera, Distortion, Intrinsics};

const REPEATS: usize = 30;
const ROUNDS: usize = 5;
/// The detector's input and the letterboxed image inside it (YOLOX: top-left, 416 wide).
const INPUT: u32 = 416;
const LETTERBOX: (u32, u32) = (416, 234);
/// The masks image: the undistorted frame reduced 4×.
const MASKS: (u32, u32) = (480, 270);

fn median_ms(mut f: impl FnMut(), repeats: usize) -> f64 {
    f();
    let mut times: Vec<f64> = (0..repeats)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn camera() -> Camera {
    Camera::new(
        1920,
        1080,
        Intrinsics {
            fx: 1100.0,
            fy: 1101.0,
            cx: 961.3,
            cy: 538.2,
        },
        Distortion::from_array([-0.29, 0.11, 0.0012, -0.00014, -0.02]),
    )
}

/// Deterministic noise (content does not change the timing of either side).
fn noise(len: usize) -> Vec<u8> {
    let mut state = 0x2545_f491_4f6c_dd1du64;
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 56) as u8
        })
        .collect()
}

/// The composed map raw frame → `out` image of the whole undistorted frame.
fn composed(lens: &UndistortLens, out: (u32, u32)) -> ComposedMap {
    let (w, h) = (lens.camera.width, lens.camera.height);
    let sx = f64::from(w) / f64::from(out.0);
    let sy = f64::from(h) / f64::from(out.1);
    ComposedMap::new((w, h), out, |u, v| {
        lens.raw_from_undistorted(Point2::new((u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5))
    })
    .expect("valid sizes")
}

/// The detector's map raw frame → letterbox (what `edge::detect::OrtDetector` builds).
fn area(lens: &UndistortLens, out: (u32, u32)) -> AreaMap {
    let (w, h) = (lens.camera.width, lens.camera.height);
    let sx = f64::from(w) / f64::from(out.0);
    let sy = f64::from(h) / f64::from(out.1);
    let footprint = min_footprint_px(out, |u, v| {
        lens.raw_from_undistorted(Point2::new((u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5))
    });
    AreaMap::with_reduction(
        (w, h),
        (w, h),
        out,
        area_reduction_for(footprint),
        |x, y| lens.raw_from_undistorted(Point2::new(x, y)),
    )
    .expect("valid sizes")
}

/// Everything our detector does before inference, on its own buffers: the composed path
/// ([`Preprocess::run`]) and the two-step path it replaces ([`Preprocess::run_two_step`]).
struct Preprocess {
    letterbox: AreaMap,
    full: UndistortMap,
    undistorted: Vec<u8>,
    resize: ResizeScratch,
    masks: ComposedMap,
    reductions: Reductions,
    rgb: Vec<u8>,
    tensor: Vec<f32>,
    masks_rgb: Vec<u8>,
}

/// The BGR planes of an `INPUT` × `INPUT` tensor as a resize target, image at the top left.
fn bgr_planes(tensor: &mut [f32]) -> PlaneTarget<'_> {
    let plane = (INPUT * INPUT) as usize;
    let (b, rest) = tensor.split_at_mut(plane);
    let (g, r) = rest.split_at_mut(plane);
    PlaneTarget {
        planes: [r, g, b],
        plane_w: INPUT as usize,
        offset_px: [0, 0],
        norm: 1.0,
    }
}

impl Preprocess {
    fn new(lens: &UndistortLens, full: UndistortMap) -> Self {
        // The padding below the image is constant: filled once, as the detector does.
        let mut tensor = vec![0.0; (INPUT * INPUT * 3) as usize];
        let image_end = (LETTERBOX.1 * INPUT) as usize;
        for p in tensor.chunks_exact_mut((INPUT * INPUT) as usize) {
            p[image_end..].fill(114.0);
        }
        let (w, h) = (lens.camera.width, lens.camera.height);
        Self {
            letterbox: area(lens, LETTERBOX),
            full,
            undistorted: vec![0; (w * h * 3) as usize],
            resize: ResizeScratch::default(),
            masks: composed(lens, MASKS),
            reductions: Reductions::default(),
            rgb: vec![0; (LETTERBOX.0 * LETTERBOX.1 * 3) as usize],
            tensor,
            masks_rgb: vec![0; (MASKS.0 * MASKS.1 * 3) as usize],
        }
    }

    /// Only the raw frame's reduction the letterbox reads (part of [`Preprocess::run`]).
    fn reduce(&mut self, raw: &[u8]) {
        let mut frame = RawFrame::new(
            RgbRef::new(raw, 1920, 1080).expect("size"),
            &mut self.reductions,
        );
        frame
            .reduced_by(self.letterbox.reduction())
            .expect("valid reduction");
    }

    /// The two-step path (the detector's default, `composed_input = false`): the full-frame
    /// remap, then the area resize of the undistorted frame into the same tensor.
    fn run_two_step(&mut self, raw: &[u8]) {
        undistort::remap_rgb8(&self.full, raw, &mut self.undistorted).expect("sizes");
        let target = bgr_planes(&mut self.tensor);
        let (w, h) = self.full.dst_size();
        let src = RgbRef::new(&self.undistorted, w, h).expect("size");
        resize_into_planes(src, LETTERBOX.0, LETTERBOX.1, &mut self.resize, target);
    }

    /// Raw frame → BGR f32 tensor (pad 114 below the image), and optionally the masks image.
    fn run(&mut self, raw: &[u8], with_masks: bool) {
        let mut frame = RawFrame::new(
            RgbRef::new(raw, 1920, 1080).expect("size"),
            &mut self.reductions,
        );
        self.letterbox
            .apply(&mut frame, &mut self.rgb)
            .expect("sizes");
        let target = bgr_planes(&mut self.tensor);
        rgb8_into_planes(&self.rgb, LETTERBOX.0 as usize, target);
        if with_masks {
            self.masks
                .apply(&mut frame, &mut self.masks_rgb)
                .expect("sizes");
        }
    }
}

/// The full-frame undistortion as two maps, the top and the bottom half of the rows: the
/// threaded remap's old fixed split, for timing it against the pool's chunks.
struct Halves {
    top: UndistortMap,
    bottom: UndistortMap,
}

impl Halves {
    fn new(camera: &Camera, new_k: &Intrinsics) -> Self {
        let (w, h) = (camera.width, camera.height);
        let half = |first_row: u32, rows: u32| {
            UndistortMap::from_fn(w, h, (w, rows), |u, v| {
                let v = v + f64::from(first_row);
                let n = geometry::nalgebra::Vector2::new(
                    (u - new_k.cx) / new_k.fx,
                    (v - new_k.cy) / new_k.fy,
                );
                camera.pixel_from_normalized(camera.dist.distort(n))
            })
            .expect("valid size")
        };
        Self {
            top: half(0, h / 2),
            bottom: half(h / 2, h - h / 2),
        }
    }

    /// The two halves into `dst`'s two halves.
    fn split<'a>(&self, dst: &'a mut [u8]) -> (&'a mut [u8], &'a mut [u8]) {
        let (w, rows) = self.top.dst_size();
        dst.split_at_mut((w * rows * 3) as usize)
    }

    /// The bottom half on a thread started for this call, the top one on the caller's.
    fn run_spawned(&self, src: &[u8], dst: &mut [u8]) {
        let (a, b) = self.split(dst);
        std::thread::scope(|s| {
            s.spawn(|| undistort::remap_rgb8(&self.bottom, src, b).expect("sizes"));
            undistort::remap_rgb8(&self.top, src, a).expect("sizes");
        });
    }

    /// The two halves as the two chunks of one pool call.
    fn run_pooled(&self, src: &[u8], dst: &mut [u8]) {
        let (a, b) = self.split(dst);
        let parts = [std::sync::Mutex::new(a), std::sync::Mutex::new(b)];
        geometry::resample::pool::run_chunks(2, 2, &|i| {
            let map = if i == 0 { &self.top } else { &self.bottom };
            let mut part = parts[i].lock().expect("not poisoned");
            undistort::remap_rgb8(map, src, &mut part).expect("sizes");
        });
    }
}

/// The instruction count callgrind reports for `cmd` (its "Collected" line).
fn callgrind_instructions(mut cmd: Command) -> Option<u64> {
    let out = cmd.output().ok()?;
    let text = String::from_utf8_lossy(&out.stderr);
    text.lines()
        .find_map(|l| l.split("Collected :").nth(1))
        .and_then(|n| n.trim().parse().ok())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let camera = camera();
    let (w, h) = (camera.width, camera.height);
    let (new_k, _) = undistort::new_camera_matrix(&camera, 0.0, (w, h));
    let lens = UndistortLens::new(camera, new_k);
    let src = noise((w * h * 3) as usize);
    let mut dst = vec![0u8; src.len()];

    // `--count remap|preprocess N`: the work alone, N times (for callgrind).
    if let Some(i) = args.iter().position(|a| a == "--count") {
        let what = args.get(i + 1).map(String::as_str).unwrap_or("remap");
        let n: usize = args.get(i + 2).and_then(|v| v.parse().ok()).unwrap_or(1);
        let map = UndistortMap::new(&camera, &new_k, (w, h)).expect("valid size");
        let mut pre = Preprocess::new(&lens, map.clone());
        for _ in 0..n {
            match what {
                "remap" => undistort::remap_rgb8(&map, &src, &mut dst).expect("sizes"),
                "twostep" => pre.run_two_step(&src),
                _ => pre.run(&src, false),
            }
        }
        return;
    }

    let t0 = Instant::now();
    let map = UndistortMap::new(&camera, &new_k, (w, h)).expect("valid size");
    let build_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t0 = Instant::now();
    let mut pre = Preprocess::new(&lens, map.clone());
    let composed_build_ms = t0.elapsed().as_secs_f64() * 1e3;
    println!(
        "machine: {} cores, {}; load: {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::env::consts::ARCH,
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    println!(
        "map build: full frame {build_ms:.1} ms; composed letterbox {:?} ({:?}, {:?} taps at most, {:.1} on average) + masks {:?} (box {}, bilinear) {composed_build_ms:.1} ms",
        LETTERBOX,
        pre.letterbox.reduction(),
        pre.letterbox.block(),
        pre.letterbox.mean_taps(),
        MASKS,
        pre.masks.factor()
    );
    let gray: Vec<u8> = src.iter().step_by(3).copied().collect();
    let mut dst_gray = vec![0u8; gray.len()];
    let gray_ms = median_ms(
        || undistort::remap_gray8(&map, &gray, &mut dst_gray).expect("sizes"),
        REPEATS,
    );
    let scalar_ms = median_ms(
        || undistort::remap::<u8, 3>(&map, &src, &mut dst).expect("sizes"),
        REPEATS,
    );
    println!("ours RGB8 portable scalar {scalar_ms:.3} ms; Gray8 {gray_ms:.3} ms (1 thread)");

    let cfg = format!(
        r#"{{"width":{w},"height":{h},"K":[[{},0,{}],[0,{},{}],[0,0,1]],"D":{:?},"newK":[[{},0,{}],[0,{},{}],[0,0,1]],"repeats":{REPEATS},"letterbox":[{},{}]}}"#,
        camera.k.fx,
        camera.k.cx,
        camera.k.fy,
        camera.k.cy,
        camera.dist.to_array(),
        new_k.fx,
        new_k.cx,
        new_k.fy,
        new_k.cy,
        LETTERBOX.0,
        LETTERBOX.1,
    );
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/remap_opencv.py");
    // `.cache/py` first, then any PYTHONPATH of the caller (OpenCV installed elsewhere).
    let pythonpath = std::env::join_paths(
        std::iter::once(root.join(".cache/py")).chain(
            std::env::var_os("PYTHONPATH")
                .map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
                .unwrap_or_default(),
        ),
    )
    .unwrap_or_else(|_| root.join(".cache/py").into_os_string());
    let python = |extra: &[&str]| {
        let mut c = Command::new("python3");
        c.arg(&script)
            .arg(&cfg)
            .args(extra)
            .env("PYTHONPATH", &pythonpath);
        c
    };
    // `REMAP_BENCH_ROUNDS=0`: only the instruction counts.
    let rounds = std::env::var("REMAP_BENCH_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(ROUNDS);
    // Alternate ours and OpenCV in rounds so that load changes hit both; ratios per round.
    let mut ratios: Vec<(String, f64)> = Vec::new();
    let mut ours_all: Vec<(&str, f64)> = Vec::new();
    let mut flush = vec![0u8; 64 << 20];
    let halves = Halves::new(&camera, &new_k);
    for round in 0..rounds {
        let ours_1t = median_ms(
            || undistort::remap_rgb8(&map, &src, &mut dst).expect("sizes match"),
            REPEATS,
        );
        let ours_2t = median_ms(
            || undistort::remap_rgb8_threads(&map, &src, &mut dst, 2).expect("sizes match"),
            REPEATS,
        );
        // Where the two-thread time goes: the same frame in two fixed halves (one map per
        // half), on two threads spawned per call (the scheme before the pool) and on the
        // pool (thread start-up cost removed, the fixed split kept).
        let spawned_halves = median_ms(|| halves.run_spawned(&src, &mut dst), REPEATS);
        let pooled_halves = median_ms(|| halves.run_pooled(&src, &mut dst), REPEATS);
        println!(
            "round {round}: ours 2 threads, fixed halves: spawned per call {spawned_halves:.3} ms, \
             on the pool {pooled_halves:.3} ms (the pool's 16-row chunks: {ours_2t:.3} ms)"
        );
        ours_all.extend([
            (
                "remap 2 threads, fixed halves spawned per call",
                spawned_halves,
            ),
            ("remap 2 threads, fixed halves on the pool", pooled_halves),
        ]);
        ratios.push((
            "ours 2-thread speed-up (1 thread / 2 threads)".into(),
            ours_1t / ours_2t,
        ));
        ratios.push((
            "ours 2-thread speed-up, fixed halves spawned per call".into(),
            ours_1t / spawned_halves,
        ));
        let ours_pre = median_ms(|| pre.run(&src, false), REPEATS);
        let ours_pre_masks = median_ms(|| pre.run(&src, true), REPEATS);
        let ours_reduce = median_ms(|| pre.reduce(&src), REPEATS);
        // As in the pipeline, where an inference runs between frames: 64 MB written before
        // each timed frame push the raw frame, the reduction and the tap weights out of the
        // caches (the write is not timed).
        let ours_pre_cold = {
            let mut times: Vec<f64> = (0..REPEATS)
                .map(|i| {
                    flush.fill(i as u8);
                    std::hint::black_box(&flush);
                    let t0 = Instant::now();
                    pre.run(&src, false);
                    t0.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            times.sort_by(f64::total_cmp);
            times[times.len() / 2]
        };
        // The two-step path in the same round, hot and cold, each cold frame right after the
        // composed one's flush pattern so that both meet the same caches.
        let ours_two = median_ms(|| pre.run_two_step(&src), REPEATS);
        let (pre_cold_ab, two_cold) = {
            let (mut a, mut b): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
            for i in 0..REPEATS {
                flush.fill(i as u8);
                std::hint::black_box(&flush);
                let t0 = Instant::now();
                pre.run(&src, false);
                a.push(t0.elapsed().as_secs_f64() * 1e3);
                flush.fill(i as u8 ^ 0x55);
                std::hint::black_box(&flush);
                let t0 = Instant::now();
                pre.run_two_step(&src);
                b.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            a.sort_by(f64::total_cmp);
            b.sort_by(f64::total_cmp);
            (a[a.len() / 2], b[b.len() / 2])
        };
        println!("round {round}: ours pre-processing with cold caches {ours_pre_cold:.3} ms");
        println!(
            "round {round}: composed vs two-step (remap + area resize into the tensor), alternated: \
             hot {ours_pre:.3} vs {ours_two:.3} ms, cold {pre_cold_ab:.3} vs {two_cold:.3} ms"
        );
        ours_all.push(("pre-processing, cold caches", ours_pre_cold));
        ours_all.extend([
            ("two-step (remap + letterbox)", ours_two),
            ("composed, cold, alternated with two-step", pre_cold_ab),
            ("two-step, cold, alternated with composed", two_cold),
        ]);
        ratios.push(("ours two-step/composed hot".into(), ours_two / ours_pre));
        ratios.push(("ours two-step/composed cold".into(), two_cold / pre_cold_ab));
        println!(
            "round {round}: ours remap_rgb8 1 thread {ours_1t:.3} ms, 2 threads {ours_2t:.3} ms; \
             pre-processing (composed letterbox tensor) {ours_pre:.3} ms (of which the raw frame's \
             reduction {ours_reduce:.3} ms), + masks image {ours_pre_masks:.3} ms"
        );
        ours_all.extend([
            ("remap 1 thread", ours_1t),
            ("remap 2 threads", ours_2t),
            ("pre-processing", ours_pre),
            ("pre-processing + masks image", ours_pre_masks),
            ("pre-processing: the reduction alone", ours_reduce),
        ]);
        let output = python(&[]).output();
        match output {
            Ok(out) if out.status.success() => {
                for line in String::from_utf8_lossy(&out.stdout).lines() {
                    let mut parts = line.split_whitespace();
                    let (Some(key), Some(value)) = (parts.next(), parts.next()) else {
                        continue;
                    };
                    match value.parse::<f64>() {
                        Ok(ms) => {
                            let ours = if key.contains("chain") {
                                ours_pre
                            } else if key.contains("threads1_") {
                                ours_1t
                            } else {
                                ours_2t
                            };
                            println!(
                                "round {round}: {key} {ms:.3} ms -> OpenCV/ours = {:.2}",
                                ms / ours
                            );
                            ratios.push((key.to_string(), ms / ours));
                        }
                        Err(_) => println!("{key}: {value}"),
                    }
                }
            }
            Ok(out) => {
                println!(
                    "OpenCV reference failed ({}): {}\ninstall: python3 -m pip install --quiet --root-user-action=ignore --target .cache/py opencv-python-headless numpy",
                    out.status,
                    String::from_utf8_lossy(&out.stderr).trim()
                );
                return;
            }
            Err(e) => {
                println!("cannot run python3 for the OpenCV reference: {e}");
                return;
            }
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        match v.len() {
            0 => (f64::NAN, f64::NAN, f64::NAN),
            n => (v[n / 2], v[0], v[n - 1]),
        }
    };
    for what in [
        "remap 1 thread",
        "remap 2 threads",
        "remap 2 threads, fixed halves spawned per call",
        "remap 2 threads, fixed halves on the pool",
        "pre-processing",
        "pre-processing + masks image",
        "pre-processing, cold caches",
        "two-step (remap + letterbox)",
        "composed, cold, alternated with two-step",
        "two-step, cold, alternated with composed",
    ] {
        let (m, lo, hi) = median(
            ours_all
                .iter()
                .filter(|(k, _)| *k == what)
                .map(|(_, v)| *v)
                .collect(),
        );
        println!("median over {rounds} rounds: ours {what} {m:.3} ms (min {lo:.3}, max {hi:.3})");
    }
    let mut keys: Vec<&String> = ratios.iter().map(|(k, _)| k).collect();
    keys.sort();
    keys.dedup();
    for key in keys {
        let (m, lo, hi) = median(
            ratios
                .iter()
                .filter(|(k, _)| k == key)
                .map(|(_, v)| *v)
                .collect(),
        );
        // Our own two-step/composed keys are their own ratio; the others are OpenCV's.
        let of = if key.starts_with("ours") {
            ""
        } else {
            " OpenCV/ours"
        };
        println!("median over {rounds} rounds: {key}{of} = {m:.2} (min {lo:.2}, max {hi:.2})");
    }

    if std::env::var("REMAP_BENCH_CALLGRIND").as_deref() == Ok("0") {
        return;
    }
    if Command::new("valgrind").arg("--version").output().is_err() {
        println!("callgrind: valgrind not installed (apt-get install valgrind), skipped");
        return;
    }
    let Ok(exe) = std::env::current_exe() else {
        return;
    };
    let (n1, n2) = (1usize, 6usize);
    let interpreter = Command::new("python3")
        .args(["-c", "import sys; print(sys.executable)"])
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .filter(|p| !p.is_empty())
        .unwrap_or_else(|| "python3".into());
    let valgrind = || {
        let mut c = Command::new("valgrind");
        // Callgrind cannot write its profile to /dev/null; a scratch file it overwrites.
        let out = std::env::temp_dir().join(format!("remap-callgrind-{}.out", std::process::id()));
        c.arg("--tool=callgrind")
            .arg(format!("--callgrind-out-file={}", out.display()));
        c
    };
    for (ours_op, cv_op, label) in [
        ("remap", "remap", "full-frame remap"),
        ("preprocess", "chain", "pre-processing"),
        (
            "twostep",
            "chain",
            "our two-step pre-processing (remap + letterbox)",
        ),
    ] {
        let count = |n: usize, ours: bool| {
            let mut c = valgrind();
            if ours {
                c.arg(&exe).args(["--count", ours_op, &n.to_string()]);
            } else {
                // The interpreter itself, not a launcher script (pyenv's `python3` is a shell
                // script, and callgrind would count the shell).
                let py = python(&["--count", cv_op, &n.to_string()]);
                c.arg(&interpreter).args(py.get_args());
                c.env("PYTHONPATH", &pythonpath);
            }
            callgrind_instructions(c)
        };
        let per_frame = |ours: bool| -> Option<f64> {
            let (a, b) = (count(n1, ours)?, count(n2, ours)?);
            Some((b as f64 - a as f64) / (n2 - n1) as f64)
        };
        match (per_frame(true), per_frame(false)) {
            (Some(ours), Some(cv)) => println!(
                "callgrind {label}: ours {:.1} M instructions/frame, OpenCV {:.1} M ({}) -> OpenCV/ours = {:.2}",
                ours / 1e6,
                cv / 1e6,
                if cv_op == "chain" {
                    "cv2.remap CV_16SC2 + cv2.resize INTER_AREA"
                } else {
                    "cv2.remap CV_16SC2"
                },
                cv / ours
            ),
            _ => println!("callgrind {label}: no instruction count (valgrind failed)"),
        }
    }
}
