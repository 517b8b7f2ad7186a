//! Edge CPU of the appearance descriptor (issue 18) per detection, on a 960×540 frame with
//! 20 worker boxes of 30–120 px height: straight from the image (a camera without
//! undistortion) and through the lens from the raw frame (the usual case: boxes in the
//! undistorted image), calls interleaved round by round in one run so load lands on both.
//!
//! `eval "$(scripts/setup)"; cargo bench -p edge --bench appearance`. Figures go into
//! edge/VISION.md ("Appearance descriptor").

use std::hint::black_box;
use std::time::Instant;

use edge::appearance::{describe_image, describe_raw};
use geometry::undistort::UndistortLens;
use geometry::{Camera, Distortion, Intrinsics};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let (w, h) = (960u32, 540u32);
    // Textured frame (the values do not matter for the cost, only that they vary).
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 7 + y) as u8, (y * 3 + x / 2) as u8, (x ^ y) as u8])
    });
    let f = f64::from(w) / 2.0 / (40f64).to_radians().tan();
    let camera = Camera {
        width: w,
        height: h,
        k: Intrinsics {
            fx: f,
            fy: f,
            cx: (f64::from(w) - 1.0) / 2.0,
            cy: (f64::from(h) - 1.0) / 2.0,
        },
        dist: Distortion::from_array([-0.1, 0.03, 0.0, 0.0, 0.0]),
    };
    let k = camera.k;
    let lens = UndistortLens::new(camera, k);
    let boxes: Vec<[f32; 4]> = (0..20)
        .map(|i| {
            let bh = 30.0 + 4.5 * i as f32;
            let x0 = 20.0 + 45.0 * i as f32;
            [x0, 100.0, x0 + bh * 0.35, 100.0 + bh]
        })
        .collect();
    let runs: usize = std::env::var("APPEARANCE_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000);
    let (mut plain, mut raw) = (Vec::new(), Vec::new());
    for _ in 0..runs {
        let t = Instant::now();
        for b in &boxes {
            black_box(describe_image(black_box(&img), *b));
        }
        plain.push(t.elapsed().as_secs_f64() * 1e6 / boxes.len() as f64);
        let t = Instant::now();
        for b in &boxes {
            black_box(describe_raw(black_box(&img), &lens, *b));
        }
        raw.push(t.elapsed().as_secs_f64() * 1e6 / boxes.len() as f64);
    }
    println!("appearance descriptor, µs per detection (median of {runs} rounds of 20 boxes):");
    println!("  from the image itself          {:>7.2}", median(plain));
    println!("  from the raw frame via the lens {:>7.2}", median(raw));
}
