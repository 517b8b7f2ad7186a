//! Remap of a 1920×1080 RGB8 image with a precomputed undistortion map, against OpenCV's
//! `cv2.remap` (bilinear) run in the same session by scripts/bench/geometry_remap_opencv.py.
//! `cargo bench -p geometry --bench remap`; figures go to geometry/BENCHMARKS.md.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use geometry::undistort::{self, UndistortMap};
use geometry::{Camera, Distortion, Intrinsics};

const REPEATS: usize = 30;
const ROUNDS: usize = 3;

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

fn main() {
    let (w, h) = (1920u32, 1080u32);
    let camera = Camera::new(
        w,
        h,
        Intrinsics {
            fx: 1100.0,
            fy: 1101.0,
            cx: 961.3,
            cy: 538.2,
        },
        Distortion::from_array([-0.29, 0.11, 0.0012, -0.00014, -0.02]),
    );
    let (new_k, _) = undistort::new_camera_matrix(&camera, 0.0, (w, h));
    let t0 = Instant::now();
    let map = UndistortMap::new(&camera, &new_k, (w, h)).expect("valid size");
    let build_ms = t0.elapsed().as_secs_f64() * 1e3;
    // Deterministic noise image (content does not change the timing of either side).
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let src: Vec<u8> = (0..w * h * 3)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 56) as u8
        })
        .collect();
    let mut dst = vec![0u8; src.len()];
    let mut dst_gray = vec![0u8; (w * h) as usize];
    let gray: Vec<u8> = src.iter().step_by(3).copied().collect();
    let gray16: Vec<u16> = gray.iter().map(|&g| u16::from(g) * 257).collect();
    let mut dst16 = vec![0u16; gray16.len()];

    println!(
        "machine: {} cores, {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::env::consts::ARCH
    );
    println!("map build (1920x1080): {build_ms:.1} ms");
    let gray_ms = median_ms(
        || undistort::remap_gray8(&map, &gray, &mut dst_gray).expect("sizes"),
        REPEATS,
    );
    let gray16_ms = median_ms(
        || undistort::remap_gray16(&map, &gray16, &mut dst16).expect("sizes"),
        REPEATS,
    );
    let scalar_ms = median_ms(
        || undistort::remap::<u8, 3>(&map, &src, &mut dst).expect("sizes"),
        REPEATS,
    );
    let fast_ms = median_ms(
        || undistort::remap_rgb8(&map, &src, &mut dst).expect("sizes"),
        REPEATS,
    );
    println!("ours RGB8 portable scalar {scalar_ms:.3} ms vs remap_rgb8 fast path {fast_ms:.3} ms");
    println!(
        "ours remap_gray8 1 thread: {gray_ms:.3} ms; remap_gray16 1 thread: {gray16_ms:.3} ms"
    );

    let k = new_k;
    let cfg = format!(
        r#"{{"width":{w},"height":{h},"K":[[{},0,{}],[0,{},{}],[0,0,1]],"D":{:?},"newK":[[{},0,{}],[0,{},{}],[0,0,1]],"repeats":{REPEATS}}}"#,
        camera.k.fx,
        camera.k.cx,
        camera.k.fy,
        camera.k.cy,
        camera.dist.to_array(),
        k.fx,
        k.cx,
        k.fy,
        k.cy
    );
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let script = root.join("scripts/bench/geometry_remap_opencv.py");
    // Alternate ours and OpenCV in rounds so that load changes hit both; ratios per round.
    let mut ratios: Vec<(String, f64)> = Vec::new();
    for round in 0..ROUNDS {
        let ours_1t = median_ms(
            || undistort::remap_rgb8(&map, &src, &mut dst).expect("sizes match"),
            REPEATS,
        );
        let ours_2t = median_ms(
            || undistort::remap_rgb8_threads(&map, &src, &mut dst, 2).expect("sizes match"),
            REPEATS,
        );
        println!(
            "round {round}: ours remap_rgb8 1 thread {ours_1t:.3} ms, 2 threads {ours_2t:.3} ms"
        );
        let output = Command::new("python3")
            .arg(&script)
            .arg(&cfg)
            .env("PYTHONPATH", root.join(".cache/py"))
            .output();
        match output {
            Ok(out) if out.status.success() => {
                for line in String::from_utf8_lossy(&out.stdout).lines() {
                    let mut parts = line.split_whitespace();
                    let (Some(key), Some(value)) = (parts.next(), parts.next()) else {
                        continue;
                    };
                    match value.parse::<f64>() {
                        Ok(ms) => {
                            let ours = if key.contains("threads1_") {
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
    let mut keys: Vec<&String> = ratios.iter().map(|(k, _)| k).collect();
    keys.sort();
    keys.dedup();
    for key in keys {
        let mut r: Vec<f64> = ratios
            .iter()
            .filter(|(k, _)| k == key)
            .map(|(_, v)| *v)
            .collect();
        r.sort_by(f64::total_cmp);
        println!(
            "median over {} rounds: {key} OpenCV/ours = {:.2} (min {:.2}, max {:.2})",
            r.len(),
            r[r.len() / 2],
            r[0],
            r[r.len() - 1]
        );
    }
}
