//! Intrinsic calibration from planar views: Zhang's closed form (zero skew), per-view poses
//! from homographies, then Levenberg–Marquardt over fx fy cx cy k1 k2 p1 p2 k3 and every pose.
//! RMS follows OpenCV: `sqrt(sum of squared pixel errors / number of points)`.

use super::homography::homography_dlt;
use super::lm::{minimize, LmOptions};
use super::CalibError;
use crate::{Camera, Distortion, Intrinsics, Iso3};
use nalgebra::{
    DMatrix, DVector, Matrix3, Point2, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3,
    Vector6,
};

/// One view of a planar target: board points (z = 0, board units) and their pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanarView {
    /// Board-plane points in board units (x, y; z = 0).
    pub object: Vec<Point2<f64>>,
    /// Detected pixels, same order.
    pub image: Vec<Point2<f64>>,
}

/// Result of [`calibrate_intrinsics`].
#[derive(Debug, Clone, PartialEq)]
pub struct IntrinsicsCalibration {
    /// The calibrated camera.
    pub camera: Camera,
    /// Overall RMS reprojection error, px (OpenCV's definition).
    pub rms_px: f64,
    /// Per-view RMS reprojection error, px.
    pub per_view_rms_px: Vec<f64>,
    /// Board poses `camera_from_board` per view.
    pub camera_from_board: Vec<Iso3>,
    /// LM iterations used.
    pub iterations: usize,
}

/// Rigid transform from OpenCV's (rvec, tvec).
pub fn iso_from_rvec_tvec(rvec: &Vector3<f64>, tvec: &Vector3<f64>) -> Iso3 {
    Iso3::from_parts(
        Translation3::from(*tvec),
        UnitQuaternion::from_scaled_axis(*rvec),
    )
}

/// OpenCV's (rvec, tvec) of a rigid transform.
pub fn rvec_tvec_from_iso(iso: &Iso3) -> (Vector3<f64>, Vector3<f64>) {
    (iso.rotation.scaled_axis(), iso.translation.vector)
}

/// Pose as a 6-vector (rvec, tvec).
fn pose_vec(iso: &Iso3) -> Vector6<f64> {
    let (r, t) = rvec_tvec_from_iso(iso);
    Vector6::new(r.x, r.y, r.z, t.x, t.y, t.z)
}

/// Distorted pixel of a board point through a pose given as 6 numbers and 9 camera params.
#[inline]
pub(crate) fn project_params(
    params: &[f64],
    rotation: &Matrix3<f64>,
    t: &Vector3<f64>,
    p: &Vector3<f64>,
) -> Option<Point2<f64>> {
    let pc = rotation * p + t;
    if pc.z <= 1e-12 {
        return None;
    }
    let (x, y) = (pc.x / pc.z, pc.y / pc.z);
    let (k1, k2, p1, p2, k3) = (params[4], params[5], params[6], params[7], params[8]);
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    Some(Point2::new(
        params[0] * xd + params[2],
        params[1] * yd + params[3],
    ))
}

fn rotation_of(r: &[f64]) -> Matrix3<f64> {
    *Rotation3::from_scaled_axis(Vector3::new(r[0], r[1], r[2])).matrix()
}

/// Residuals (u, v interleaved) of one view.
fn view_residuals(params: &[f64], pose: &[f64], view: &PlanarView, out: &mut [f64]) -> Option<()> {
    let rot = rotation_of(&pose[0..3]);
    let t = Vector3::new(pose[3], pose[4], pose[5]);
    for (k, (o, i)) in view.object.iter().zip(&view.image).enumerate() {
        let p = project_params(params, &rot, &t, &Vector3::new(o.x, o.y, 0.0))?;
        out[2 * k] = p.x - i.x;
        out[2 * k + 1] = p.y - i.y;
    }
    Some(())
}

/// Zhang's closed-form K (zero skew) from board→image homographies; `None` when degenerate.
pub fn zhang_intrinsics(
    homographies: &[Matrix3<f64>],
    width: u32,
    height: u32,
) -> Option<Intrinsics> {
    // Condition: work in image coordinates scaled to about unit size around the centre.
    let s = 2.0 / f64::from(width + height);
    let (c0x, c0y) = (f64::from(width) / 2.0, f64::from(height) / 2.0);
    let t = Matrix3::new(s, 0.0, -s * c0x, 0.0, s, -s * c0y, 0.0, 0.0, 1.0);
    let v = |h: &Matrix3<f64>, i: usize, j: usize| {
        [
            h[(0, i)] * h[(0, j)],
            h[(0, i)] * h[(1, j)] + h[(1, i)] * h[(0, j)],
            h[(1, i)] * h[(1, j)],
            h[(2, i)] * h[(0, j)] + h[(0, i)] * h[(2, j)],
            h[(2, i)] * h[(1, j)] + h[(1, i)] * h[(2, j)],
            h[(2, i)] * h[(2, j)],
        ]
    };
    let mut rows: Vec<[f64; 6]> = Vec::new();
    for h in homographies {
        let hn = t * h;
        let hn = hn / hn.norm();
        let v12 = v(&hn, 0, 1);
        let v11 = v(&hn, 0, 0);
        let v22 = v(&hn, 1, 1);
        rows.push(v12);
        rows.push(std::array::from_fn(|k| v11[k] - v22[k]));
    }
    // Zero skew: B12 = 0, weighted strongly.
    rows.push([0.0, 1e3, 0.0, 0.0, 0.0, 0.0]);
    if rows.len() < 6 {
        return None;
    }
    let a = DMatrix::from_fn(rows.len(), 6, |r, c| rows[r][c]);
    let eig = (a.transpose() * &a).symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .fold(
            (0, f64::INFINITY),
            |b, (i, &x)| if x < b.1 { (i, x) } else { b },
        );
    let mut b = eig.eigenvectors.column(imin).into_owned();
    if b[0] < 0.0 {
        b = -b;
    }
    let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
    let den = b11 * b22 - b12 * b12;
    if den <= 0.0 {
        return None;
    }
    let v0 = (b12 * b13 - b11 * b23) / den;
    let lambda = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
    if lambda / b11 <= 0.0 {
        return None;
    }
    let alpha = (lambda / b11).sqrt();
    let beta = (lambda * b11 / den).sqrt();
    let u0 = -b13 * alpha * alpha / lambda;
    let kn = Matrix3::new(alpha, 0.0, u0, 0.0, beta, v0, 0.0, 0.0, 1.0);
    let k = t.try_inverse()? * kn;
    let out = Intrinsics {
        fx: k[(0, 0)],
        fy: k[(1, 1)],
        cx: k[(0, 2)],
        cy: k[(1, 2)],
    };
    let inside =
        out.cx > 0.0 && out.cy > 0.0 && out.cx < f64::from(width) && out.cy < f64::from(height);
    (out.fx.is_finite() && out.fy.is_finite() && out.fx > 0.0 && out.fy > 0.0 && inside)
        .then_some(out)
}

/// OpenCV-style fallback: principal point at the centre, one least-squares focal per axis.
fn centred_intrinsics(
    homographies: &[Matrix3<f64>],
    width: u32,
    height: u32,
) -> Option<Intrinsics> {
    let (cx, cy) = (f64::from(width - 1) / 2.0, f64::from(height - 1) / 2.0);
    let mut ata = nalgebra::Matrix2::zeros();
    let mut atb = Vector2::zeros();
    for h in homographies {
        let c = Matrix3::new(1.0, 0.0, -cx, 0.0, 1.0, -cy, 0.0, 0.0, 1.0) * h;
        let (h1, h2) = (c.column(0), c.column(1));
        // Orthogonality and equal norm of K^-1 h1, K^-1 h2 with K = diag(f, f, 1) per axis.
        let rows = [
            ([h1[0] * h2[0], h1[1] * h2[1]], -h1[2] * h2[2]),
            (
                [h1[0] * h1[0] - h2[0] * h2[0], h1[1] * h1[1] - h2[1] * h2[1]],
                -(h1[2] * h1[2] - h2[2] * h2[2]),
            ),
        ];
        for (a, b) in rows {
            let av = Vector2::new(a[0], a[1]);
            ata += av * av.transpose();
            atb += av * b;
        }
    }
    let x = ata.try_inverse()? * atb;
    (x[0] > 0.0 && x[1] > 0.0).then(|| Intrinsics {
        fx: (1.0 / x[0]).sqrt(),
        fy: (1.0 / x[1]).sqrt(),
        cx,
        cy,
    })
}

/// `camera_from_board` from a homography and K (no distortion), orthonormalised.
pub fn pose_from_homography(h: &Matrix3<f64>, k: &Intrinsics) -> Option<Iso3> {
    let km = Matrix3::new(k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0);
    let m = km.try_inverse()? * h;
    let mut scale = 1.0 / m.column(0).norm();
    if m[(2, 2)] * scale < 0.0 {
        scale = -scale;
    }
    let r1 = m.column(0) * scale;
    let r2 = m.column(1) * scale;
    let r3 = r1.cross(&r2);
    let t = m.column(2) * scale;
    let r = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = r.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut rot = u * vt;
    if rot.determinant() < 0.0 {
        rot = -rot;
    }
    let rot = Rotation3::from_matrix_unchecked(rot);
    Some(Iso3::from_parts(
        Translation3::from(t.into_owned()),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// Full intrinsic calibration (Zhang, then LM over all parameters and poses).
pub fn calibrate_intrinsics(
    views: &[PlanarView],
    width: u32,
    height: u32,
) -> Result<IntrinsicsCalibration, CalibError> {
    if views.len() < 3 {
        return Err(CalibError::TooFewViews {
            needed: 3,
            got: views.len(),
        });
    }
    let mut homographies = Vec::with_capacity(views.len());
    for v in views {
        if v.object.len() != v.image.len() || v.object.len() < 6 {
            return Err(CalibError::TooFewPoints {
                needed: 6,
                got: v.object.len().min(v.image.len()),
            });
        }
        homographies.push(homography_dlt(&v.object, &v.image)?);
    }
    let k0 = zhang_intrinsics(&homographies, width, height)
        .or_else(|| centred_intrinsics(&homographies, width, height))
        .ok_or(CalibError::Degenerate {
            what: "views do not constrain the focal length",
        })?;
    let mut poses = Vec::with_capacity(views.len());
    for h in &homographies {
        poses.push(pose_from_homography(h, &k0).ok_or(CalibError::Degenerate {
            what: "board pose from homography",
        })?);
    }
    refine_intrinsics(
        views,
        Camera {
            width,
            height,
            k: k0,
            dist: Distortion::default(),
        },
        &poses,
    )
}

/// LM over the 9 camera parameters and all poses from a starting camera and poses.
pub fn refine_intrinsics(
    views: &[PlanarView],
    start: Camera,
    camera_from_board: &[Iso3],
) -> Result<IntrinsicsCalibration, CalibError> {
    let nv = views.len();
    let offsets: Vec<usize> = views
        .iter()
        .scan(0, |acc, v| {
            let o = *acc;
            *acc += 2 * v.object.len();
            Some(o)
        })
        .collect();
    let m: usize = views.iter().map(|v| 2 * v.object.len()).sum();
    let np = 9 + 6 * nv;
    let mut x = DVector::zeros(np);
    let p0 = [
        start.k.fx,
        start.k.fy,
        start.k.cx,
        start.k.cy,
        start.dist.k1,
        start.dist.k2,
        start.dist.p1,
        start.dist.p2,
        start.dist.k3,
    ];
    for (i, v) in p0.iter().enumerate() {
        x[i] = *v;
    }
    for (i, pose) in camera_from_board.iter().enumerate() {
        x.fixed_rows_mut::<6>(9 + 6 * i).copy_from(&pose_vec(pose));
    }
    let residuals = |x: &DVector<f64>| {
        let mut r = DVector::zeros(m);
        let xs = x.as_slice();
        for (i, v) in views.iter().enumerate() {
            let n = 2 * v.object.len();
            view_residuals(
                &xs[0..9],
                &xs[9 + 6 * i..15 + 6 * i],
                v,
                &mut r.as_mut_slice()[offsets[i]..offsets[i] + n],
            )?;
        }
        Some(r)
    };
    // Block-sparse central differences: intrinsics touch every view, a pose only its own.
    let jacobian = |x: &DVector<f64>| {
        let mut j = DMatrix::zeros(m, np);
        let xs = x.as_slice().to_vec();
        let mut plus = xs.clone();
        let mut minus = xs.clone();
        for (i, v) in views.iter().enumerate() {
            let n = 2 * v.object.len();
            let mut rp = vec![0.0; n];
            let mut rm = vec![0.0; n];
            let pose = &xs[9 + 6 * i..15 + 6 * i];
            for c in 0..9 {
                let h = 1e-6 * xs[c].abs().max(1e-2);
                plus[c] = xs[c] + h;
                minus[c] = xs[c] - h;
                view_residuals(&plus[0..9], pose, v, &mut rp)?;
                view_residuals(&minus[0..9], pose, v, &mut rm)?;
                plus[c] = xs[c];
                minus[c] = xs[c];
                for k in 0..n {
                    j[(offsets[i] + k, c)] = (rp[k] - rm[k]) / (2.0 * h);
                }
            }
            for c in 0..6 {
                let col = 9 + 6 * i + c;
                let h = 1e-7 * xs[col].abs().max(1e-2);
                let mut pp: Vec<f64> = pose.to_vec();
                let mut pm: Vec<f64> = pose.to_vec();
                pp[c] += h;
                pm[c] -= h;
                view_residuals(&xs[0..9], &pp, v, &mut rp)?;
                view_residuals(&xs[0..9], &pm, v, &mut rm)?;
                for k in 0..n {
                    j[(offsets[i] + k, col)] = (rp[k] - rm[k]) / (2.0 * h);
                }
            }
        }
        Some(j)
    };
    let report = minimize(
        &mut x,
        residuals,
        jacobian,
        &LmOptions {
            max_iters: 100,
            cost_rel_tol: 1e-14,
            step_rel_tol: 1e-14,
        },
    );
    if !report.final_cost.is_finite() {
        return Err(CalibError::Diverged { what: "intrinsics" });
    }
    let xs = x.as_slice();
    let camera = Camera {
        width: start.width,
        height: start.height,
        k: Intrinsics {
            fx: xs[0],
            fy: xs[1],
            cx: xs[2],
            cy: xs[3],
        },
        dist: Distortion {
            k1: xs[4],
            k2: xs[5],
            p1: xs[6],
            p2: xs[7],
            k3: xs[8],
        },
    };
    let mut per_view = Vec::with_capacity(nv);
    let mut total = 0.0;
    let mut count = 0usize;
    let mut poses = Vec::with_capacity(nv);
    for (i, v) in views.iter().enumerate() {
        let mut r = vec![0.0; 2 * v.object.len()];
        view_residuals(&xs[0..9], &xs[9 + 6 * i..15 + 6 * i], v, &mut r).ok_or(
            CalibError::Diverged {
                what: "board behind the camera",
            },
        )?;
        let ss: f64 = r.iter().map(|e| e * e).sum();
        per_view.push((ss / v.object.len() as f64).sqrt());
        total += ss;
        count += v.object.len();
        let p = &xs[9 + 6 * i..15 + 6 * i];
        poses.push(iso_from_rvec_tvec(
            &Vector3::new(p[0], p[1], p[2]),
            &Vector3::new(p[3], p[4], p[5]),
        ));
    }
    Ok(IntrinsicsCalibration {
        camera,
        rms_px: (total / count as f64).sqrt(),
        per_view_rms_px: per_view,
        camera_from_board: poses,
        iterations: report.iterations,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A board of `cols x rows` points seen by `camera` from a handful of poses, with optional
    /// deterministic pseudo-noise of `noise_px` amplitude.
    pub(crate) fn synthetic_views(
        camera: &Camera,
        poses: &[Iso3],
        noise_px: f64,
    ) -> Vec<PlanarView> {
        let object: Vec<Point2<f64>> = (0..6)
            .flat_map(|r| (0..9).map(move |c| Point2::new(c as f64, r as f64)))
            .collect();
        let mut seed = 12345u64;
        let mut noise = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * noise_px
        };
        poses
            .iter()
            .map(|pose| {
                let image = object
                    .iter()
                    .map(|o| {
                        let p = camera
                            .project_world(pose, &Vector3::new(o.x, o.y, 0.0))
                            .unwrap();
                        Point2::new(p.x + noise(), p.y + noise())
                    })
                    .collect();
                PlanarView {
                    object: object.clone(),
                    image,
                }
            })
            .collect()
    }

    pub(crate) fn test_camera() -> Camera {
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
                k1: -0.25,
                k2: 0.1,
                p1: 0.001,
                p2: -0.0005,
                k3: -0.02,
            },
        }
    }

    pub(crate) fn test_poses() -> Vec<Iso3> {
        (0..8)
            .map(|i| {
                let a = i as f64 * 0.7;
                let rvec =
                    Vector3::new(0.35 * a.cos(), 0.35 * a.sin(), 0.1 * (i as f64 - 4.0) / 4.0);
                iso_from_rvec_tvec(
                    &rvec,
                    &Vector3::new(-4.0 + 0.3 * a.sin(), -2.5, 12.0 + i as f64 * 0.5),
                )
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_camera_from_noise_free_views() {
        let cam = test_camera();
        let views = synthetic_views(&cam, &test_poses(), 0.0);
        let calib = calibrate_intrinsics(&views, 640, 480).unwrap();
        assert!(calib.rms_px < 1e-6, "rms {}", calib.rms_px);
        assert!(
            (calib.camera.k.fx - cam.k.fx).abs() < 1e-4,
            "{:?}",
            calib.camera
        );
        assert!(
            (calib.camera.dist.k1 - cam.dist.k1).abs() < 1e-5,
            "{:?}",
            calib.camera
        );
    }

    #[test]
    fn rms_matches_the_noise_level() {
        let cam = test_camera();
        let views = synthetic_views(&cam, &test_poses(), 0.5);
        let calib = calibrate_intrinsics(&views, 640, 480).unwrap();
        // Uniform noise of ±0.5 px per axis: sqrt(2 * 0.25 / 3) ≈ 0.41 px, minus fitted dof.
        assert!(
            calib.rms_px > 0.3 && calib.rms_px < 0.45,
            "rms {}",
            calib.rms_px
        );
        assert!((calib.camera.k.fx - cam.k.fx).abs() / cam.k.fx < 0.01);
    }

    #[test]
    fn rvec_round_trip() {
        let r = Vector3::new(0.3, -0.2, 1.1);
        let t = Vector3::new(1.0, 2.0, 3.0);
        let (r2, t2) = rvec_tvec_from_iso(&iso_from_rvec_tvec(&r, &t));
        assert!((r - r2).norm() < 1e-12 && (t - t2).norm() < 1e-12);
    }
}
