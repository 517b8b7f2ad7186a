//! Stereo extrinsics of two calibrated cameras on one box from simultaneous board views:
//! `cam2_from_cam1` (OpenCV's R, T: `X2 = R X1 + T`), intrinsics held fixed (OpenCV's
//! `CALIB_FIX_INTRINSIC`), refined by LM jointly with every board pose.

use super::intrinsics::{iso_from_rvec_tvec, rvec_tvec_from_iso, PlanarView};
use super::lm::{minimize, LmOptions};
use super::pnp::camera_from_world;
use super::CalibError;
use crate::{Camera, Iso3};
use nalgebra::{DMatrix, DVector, Point2, Quaternion, UnitQuaternion, Vector3};

/// Result of [`calibrate_stereo`].
#[derive(Debug, Clone, PartialEq)]
pub struct StereoCalibration {
    /// Camera 2 from camera 1 (R, T as OpenCV's `stereoCalibrate`).
    pub cam2_from_cam1: Iso3,
    /// RMS over both cameras' points, px.
    pub rms_px: f64,
    /// RMS of camera 1's points, px.
    pub rms_cam1_px: f64,
    /// RMS of camera 2's points, px.
    pub rms_cam2_px: f64,
    /// Per view RMS over both cameras, px.
    pub per_view_rms_px: Vec<f64>,
}

fn board3(o: &Point2<f64>) -> Vector3<f64> {
    Vector3::new(o.x, o.y, 0.0)
}

/// Solves the stereo extrinsics; `views1[i]` and `views2[i]` are the same instant.
pub fn calibrate_stereo(
    cam1: &Camera,
    cam2: &Camera,
    views1: &[PlanarView],
    views2: &[PlanarView],
) -> Result<StereoCalibration, CalibError> {
    if views1.len() != views2.len() || views1.is_empty() {
        return Err(CalibError::TooFewViews {
            needed: 1,
            got: views1.len().min(views2.len()),
        });
    }
    // Start: per-view poses in each camera, relative pose averaged over views.
    let mut c1_from_board = Vec::new();
    let mut quats = Vec::new();
    let mut trans = Vector3::zeros();
    for (v1, v2) in views1.iter().zip(views2) {
        let w1: Vec<Vector3<f64>> = v1.object.iter().map(board3).collect();
        let w2: Vec<Vector3<f64>> = v2.object.iter().map(board3).collect();
        let (p1, _) = camera_from_world(cam1, &w1, &v1.image)?;
        let (p2, _) = camera_from_world(cam2, &w2, &v2.image)?;
        let rel = p2 * p1.inverse();
        c1_from_board.push(p1);
        quats.push(rel.rotation);
        trans += rel.translation.vector;
    }
    let q0 = quats[0];
    let sum = quats
        .iter()
        .fold(Quaternion::new(0.0, 0.0, 0.0, 0.0), |acc, q| {
            let q = if q.coords.dot(&q0.coords) < 0.0 {
                -q.into_inner()
            } else {
                q.into_inner()
            };
            acc + q
        });
    let rel0 = Iso3::from_parts(
        (trans / views1.len() as f64).into(),
        UnitQuaternion::from_quaternion(sum),
    );

    let nv = views1.len();
    let np = 6 + 6 * nv;
    let mut x = DVector::zeros(np);
    let put = |x: &mut DVector<f64>, at: usize, iso: &Iso3| {
        let (r, t) = rvec_tvec_from_iso(iso);
        for k in 0..3 {
            x[at + k] = r[k];
            x[at + 3 + k] = t[k];
        }
    };
    put(&mut x, 0, &rel0);
    for (i, p) in c1_from_board.iter().enumerate() {
        put(&mut x, 6 + 6 * i, p);
    }
    let pose_at = |x: &[f64], at: usize| {
        iso_from_rvec_tvec(
            &Vector3::new(x[at], x[at + 1], x[at + 2]),
            &Vector3::new(x[at + 3], x[at + 4], x[at + 5]),
        )
    };
    let sizes: Vec<usize> = views1
        .iter()
        .zip(views2)
        .map(|(a, b)| 2 * (a.object.len() + b.object.len()))
        .collect();
    let offsets: Vec<usize> = sizes
        .iter()
        .scan(0, |acc, s| {
            let o = *acc;
            *acc += s;
            Some(o)
        })
        .collect();
    let m: usize = sizes.iter().sum();
    let view_res = |rel: &Iso3, board: &Iso3, i: usize, out: &mut [f64]| -> Option<()> {
        let mut k = 0;
        for (o, p) in views1[i].object.iter().zip(&views1[i].image) {
            let q = cam1.project_world(board, &board3(o))?;
            out[k] = q.x - p.x;
            out[k + 1] = q.y - p.y;
            k += 2;
        }
        let c2 = rel * board;
        for (o, p) in views2[i].object.iter().zip(&views2[i].image) {
            let q = cam2.project_world(&c2, &board3(o))?;
            out[k] = q.x - p.x;
            out[k + 1] = q.y - p.y;
            k += 2;
        }
        Some(())
    };
    let residuals = |x: &DVector<f64>| {
        let xs = x.as_slice();
        let rel = pose_at(xs, 0);
        let mut r = DVector::zeros(m);
        for i in 0..nv {
            view_res(
                &rel,
                &pose_at(xs, 6 + 6 * i),
                i,
                &mut r.as_mut_slice()[offsets[i]..offsets[i] + sizes[i]],
            )?;
        }
        Some(r)
    };
    let jacobian = |x: &DVector<f64>| {
        let xs = x.as_slice();
        let mut j = DMatrix::zeros(m, np);
        let mut plus = xs.to_vec();
        let mut minus = xs.to_vec();
        for i in 0..nv {
            let mut rp = vec![0.0; sizes[i]];
            let mut rm = vec![0.0; sizes[i]];
            for col in (0..6).chain(6 + 6 * i..12 + 6 * i) {
                let h = 1e-7 * xs[col].abs().max(1e-2);
                plus[col] = xs[col] + h;
                minus[col] = xs[col] - h;
                view_res(&pose_at(&plus, 0), &pose_at(&plus, 6 + 6 * i), i, &mut rp)?;
                view_res(&pose_at(&minus, 0), &pose_at(&minus, 6 + 6 * i), i, &mut rm)?;
                plus[col] = xs[col];
                minus[col] = xs[col];
                for k in 0..sizes[i] {
                    j[(offsets[i] + k, col)] = (rp[k] - rm[k]) / (2.0 * h);
                }
            }
        }
        Some(j)
    };
    let report = minimize(&mut x, residuals, jacobian, &LmOptions::default());
    if !report.final_cost.is_finite() {
        return Err(CalibError::Diverged { what: "stereo" });
    }
    let xs = x.as_slice();
    let rel = pose_at(xs, 0);
    let (mut s1, mut n1, mut s2, mut n2) = (0.0, 0usize, 0.0, 0usize);
    let mut per_view = Vec::with_capacity(nv);
    for i in 0..nv {
        let mut r = vec![0.0; sizes[i]];
        view_res(&rel, &pose_at(xs, 6 + 6 * i), i, &mut r)
            .ok_or(CalibError::Diverged { what: "stereo" })?;
        let split = 2 * views1[i].object.len();
        let a: f64 = r[..split].iter().map(|e| e * e).sum();
        let b: f64 = r[split..].iter().map(|e| e * e).sum();
        s1 += a;
        s2 += b;
        n1 += views1[i].object.len();
        n2 += views2[i].object.len();
        per_view.push(((a + b) / (sizes[i] / 2) as f64).sqrt());
    }
    Ok(StereoCalibration {
        cam2_from_cam1: rel,
        rms_px: ((s1 + s2) / (n1 + n2) as f64).sqrt(),
        rms_cam1_px: (s1 / n1 as f64).sqrt(),
        rms_cam2_px: (s2 / n2 as f64).sqrt(),
        per_view_rms_px: per_view,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::intrinsics::tests::{synthetic_views, test_camera, test_poses};
    use crate::{Distortion, Intrinsics};

    #[test]
    fn recovers_a_known_baseline_from_noisy_synthetic_corners() {
        let rgb = test_camera();
        let ir = Camera {
            width: 384,
            height: 288,
            k: Intrinsics {
                fx: 300.0,
                fy: 300.0,
                cx: 190.0,
                cy: 146.0,
            },
            dist: Distortion {
                k1: -0.1,
                ..Default::default()
            },
        };
        let ir_from_rgb = iso_from_rvec_tvec(
            &Vector3::new(0.01, -0.02, 0.005),
            &Vector3::new(-0.8, 0.05, 0.02),
        );
        let poses = test_poses();
        let ir_poses: Vec<Iso3> = poses.iter().map(|p| ir_from_rgb * p).collect();
        let v1 = synthetic_views(&rgb, &poses, 0.2);
        let v2 = synthetic_views(&ir, &ir_poses, 0.2);
        let s = calibrate_stereo(&rgb, &ir, &v1, &v2).unwrap();
        assert!(s.rms_px < 0.2, "{s:?}");
        let dt = (s.cam2_from_cam1.translation.vector - ir_from_rgb.translation.vector).norm();
        let dr = s.cam2_from_cam1.rotation.angle_to(&ir_from_rgb.rotation);
        assert!(dt < 0.02 && dr < 1e-3, "dt {dt} dr {dr}");
    }
}
