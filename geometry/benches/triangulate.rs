//! Triangulation throughput on one core: two-view DLT (with and without undistorting the
//! pixels) and 4-view DLT + Levenberg–Marquardt refinement, on the 4-pole 40 × 30 m site.
//! `cargo bench -p geometry --bench triangulate`; figures go to geometry/BENCHMARKS.md.

use std::hint::black_box;
use std::time::Instant;

use geometry::nalgebra::{Matrix3x4, Point2, Vector2, Vector3};
use geometry::transform::look_at;
use geometry::triangulate::{self, Observation, TriangulateOptions};
use geometry::{Camera, Distortion, Intrinsics, Iso3};

fn main() {
    let cam = Camera::new(
        1920,
        1080,
        Intrinsics {
            fx: 880.0,
            fy: 880.0,
            cx: 959.5,
            cy: 539.5,
        },
        Distortion::from_array([-0.28, 0.09, 0.0005, -0.0003, -0.01]),
    );
    let centre = Vector3::new(20.0, 15.0, 0.0);
    let poses: Vec<Iso3> = [(0.0, 0.0), (40.0, 0.0), (40.0, 30.0), (0.0, 30.0)]
        .iter()
        .map(|&(x, y)| look_at(Vector3::new(x, y, 6.0), centre).expect("distinct"))
        .collect();
    // Points seen by all four cameras, with a deterministic ±0.5 px perturbation.
    let mut pixels: Vec<[Point2<f64>; 4]> = Vec::new();
    let mut state = 12345u64;
    let mut next = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    while pixels.len() < 20_000 {
        let p = Vector3::new(2.0 + 36.0 * next(), 2.0 + 26.0 * next(), 2.0 * next());
        let mut px = [Point2::origin(); 4];
        let mut ok = true;
        for (i, pose) in poses.iter().enumerate() {
            match cam.project_world(&pose.inverse(), &p) {
                Some(q) if cam.contains(&q) => px[i] = q + Vector2::new(next() - 0.5, next() - 0.5),
                _ => ok = false,
            }
        }
        if ok {
            pixels.push(px);
        }
    }
    let n = pixels.len();
    let rounds = 10;

    // Two-view DLT on already undistorted normalised coordinates (the pure linear solve).
    let camera_from_site: Vec<Matrix3x4<f64>> = poses
        .iter()
        .map(|p| {
            let c = p.inverse();
            let mut m = Matrix3x4::zeros();
            m.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(c.rotation.to_rotation_matrix().matrix());
            m.set_column(3, &c.translation.vector);
            m
        })
        .collect();
    let normalized: Vec<[Vector2<f64>; 2]> = pixels
        .iter()
        .map(|px| {
            [
                cam.undistort_to_normalized(&px[0]),
                cam.undistort_to_normalized(&px[1]),
            ]
        })
        .collect();
    let t0 = Instant::now();
    for _ in 0..rounds {
        for nn in &normalized {
            let views = [(camera_from_site[0], nn[0]), (camera_from_site[1], nn[1])];
            black_box(triangulate::dlt_normalized(black_box(&views)).ok());
        }
    }
    let dlt_norm = (n * rounds) as f64 / t0.elapsed().as_secs_f64();

    // Two-view DLT from distorted pixels (undistortion of both pixels included).
    let t0 = Instant::now();
    for _ in 0..rounds {
        for px in &pixels {
            let a = Observation {
                camera: &cam,
                site_from_camera: &poses[0],
                pixel: px[0],
            };
            let b = Observation {
                camera: &cam,
                site_from_camera: &poses[1],
                pixel: px[1],
            };
            black_box(triangulate::triangulate_dlt2(black_box(&a), black_box(&b)).ok());
        }
    }
    let dlt_pixels = (n * rounds) as f64 / t0.elapsed().as_secs_f64();

    // Four views, DLT + refinement.
    let options = TriangulateOptions::default();
    let t0 = Instant::now();
    for px in &pixels {
        let obs: [Observation<'_>; 4] = std::array::from_fn(|i| Observation {
            camera: &cam,
            site_from_camera: &poses[i],
            pixel: px[i],
        });
        black_box(triangulate::triangulate(black_box(&obs), &options).ok());
    }
    let nview = n as f64 / t0.elapsed().as_secs_f64();

    println!(
        "machine: {} cores, {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::env::consts::ARCH
    );
    println!(
        "two-view DLT, normalised input: {:.2} M points/s (1 thread)",
        dlt_norm / 1e6
    );
    println!(
        "two-view DLT, distorted pixels (incl. undistortion): {:.2} M points/s (1 thread)",
        dlt_pixels / 1e6
    );
    println!(
        "four-view DLT + LM refinement: {:.0} k points/s (1 thread)",
        nview / 1e3
    );
}
