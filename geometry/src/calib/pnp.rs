//! Camera pose from known 3D points (PnP): planar (homography) or general (DLT) start on
//! undistorted normalised coordinates, then LM on the pixel reprojection error. Used for a
//! box's site extrinsics from surveyed ground control points, and for board poses.

use super::homography::homography_dlt;
use super::intrinsics::{iso_from_rvec_tvec, pose_from_homography, rvec_tvec_from_iso};
use super::lm::{minimize, numeric_jacobian, LmOptions};
use super::CalibError;
use crate::{Camera, Intrinsics, Iso3};
use nalgebra::{
    DMatrix, DVector, Matrix3, Point2, Rotation3, Translation3, UnitQuaternion, Vector3,
};

/// Result of [`solve_pnp`].
#[derive(Debug, Clone, PartialEq)]
pub struct PnpSolution {
    /// Pose of the camera in the points' frame (e.g. the site frame).
    pub site_from_camera: Iso3,
    /// Per point reprojection error, px.
    pub residuals_px: Vec<f64>,
    /// RMS reprojection error, px.
    pub rms_px: f64,
}

/// Unit K, for working on normalised coordinates.
const UNIT_K: Intrinsics = Intrinsics {
    fx: 1.0,
    fy: 1.0,
    cx: 0.0,
    cy: 0.0,
};

/// `camera_from_world` by DLT on normalised coordinates (needs ≥ 6 non-coplanar points).
fn dlt_pose(world: &[Vector3<f64>], normalised: &[Point2<f64>]) -> Option<Iso3> {
    let mean = world.iter().fold(Vector3::zeros(), |a, p| a + p) / world.len() as f64;
    let spread = world.iter().map(|p| (p - mean).norm()).sum::<f64>() / world.len() as f64;
    let s = if spread > 0.0 { 1.0 / spread } else { 1.0 };
    let mut a = DMatrix::zeros(2 * world.len(), 12);
    for (k, (w, n)) in world.iter().zip(normalised).enumerate() {
        let p = (w - mean) * s;
        let x = [p.x, p.y, p.z, 1.0];
        for c in 0..4 {
            a[(2 * k, c)] = x[c];
            a[(2 * k, 8 + c)] = -n.x * x[c];
            a[(2 * k + 1, 4 + c)] = x[c];
            a[(2 * k + 1, 8 + c)] = -n.y * x[c];
        }
    }
    let eig = (a.transpose() * &a).symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .fold(
            (0, f64::INFINITY),
            |b, (i, &v)| if v < b.1 { (i, v) } else { b },
        );
    let p = eig.eigenvectors.column(imin);
    let m = Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
    let mut t = Vector3::new(p[3], p[7], p[11]);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut scale = 3.0 / svd.singular_values.sum();
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        r = -r;
        scale = -scale;
    }
    t *= scale;
    // Undo the normalisation: X' = s (X - mean)  =>  t_world = t - s R mean, R_world = s R / s.
    let rot = Rotation3::from_matrix_unchecked(r);
    let t_world = t - rot * (mean * s);
    // Scale: the normalised frame is s times the world, so translation divides by s.
    let t_world = t_world / s;
    let iso = Iso3::from_parts(
        Translation3::from(t_world),
        UnitQuaternion::from_rotation_matrix(&rot),
    );
    // Cheirality: most points in front.
    let front = world
        .iter()
        .filter(|w| (iso * nalgebra::Point3::from(**w)).z > 0.0)
        .count();
    (front * 2 > world.len()).then_some(iso)
}

/// `camera_from_world` for coplanar points, through a homography of their plane.
fn planar_pose(
    world: &[Vector3<f64>],
    normalised: &[Point2<f64>],
    plane_from_world: &Iso3,
) -> Option<Iso3> {
    let in_plane: Vec<Point2<f64>> = world
        .iter()
        .map(|w| {
            let p = plane_from_world * nalgebra::Point3::from(*w);
            Point2::new(p.x, p.y)
        })
        .collect();
    let h = homography_dlt(&in_plane, normalised).ok()?;
    let camera_from_plane = pose_from_homography(&h, &UNIT_K)?;
    Some(camera_from_plane * plane_from_world)
}

/// Frame with z along the points' best-fit normal when they are coplanar within `flatness`
/// (smallest spread over the largest), else `None`.
fn plane_frame(world: &[Vector3<f64>], flatness: f64) -> Option<Iso3> {
    let mean = world.iter().fold(Vector3::zeros(), |a, p| a + p) / world.len() as f64;
    let mut cov = Matrix3::zeros();
    for p in world {
        let d = p - mean;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|a, b| eig.eigenvalues[*b].total_cmp(&eig.eigenvalues[*a]));
    let (l0, l2) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[2]]);
    if l0 <= 0.0
        || eig.eigenvalues[order[1]] <= 1e-12 * l0
        || l2.max(0.0).sqrt() > flatness * l0.sqrt()
    {
        return None;
    }
    let e1: Vector3<f64> = eig.eigenvectors.column(order[0]).into_owned();
    let e2: Vector3<f64> = eig.eigenvectors.column(order[1]).into_owned();
    let e3 = e1.cross(&e2);
    let r = Matrix3::from_rows(&[e1.transpose(), e2.transpose(), e3.transpose()]);
    let rot = Rotation3::from_matrix_unchecked(r);
    Some(Iso3::from_parts(
        Translation3::from(-(rot * mean)),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// Refines `camera_from_world` by LM on pixel residuals; returns it with per-point errors.
pub fn refine_pose(
    camera: &Camera,
    world: &[Vector3<f64>],
    pixels: &[Point2<f64>],
    start: &Iso3,
) -> Result<(Iso3, Vec<f64>), CalibError> {
    let (r0, t0) = rvec_tvec_from_iso(start);
    let mut x = DVector::from_vec(vec![r0.x, r0.y, r0.z, t0.x, t0.y, t0.z]);
    let pose_of = |x: &DVector<f64>| {
        iso_from_rvec_tvec(
            &Vector3::new(x[0], x[1], x[2]),
            &Vector3::new(x[3], x[4], x[5]),
        )
    };
    let f = |x: &DVector<f64>| {
        let pose = pose_of(x);
        let mut r = DVector::zeros(2 * world.len());
        for (k, (w, p)) in world.iter().zip(pixels).enumerate() {
            let q = camera.project_world(&pose, w)?;
            r[2 * k] = q.x - p.x;
            r[2 * k + 1] = q.y - p.y;
        }
        Some(r)
    };
    let m = 2 * world.len();
    let report = minimize(
        &mut x,
        f,
        |x| numeric_jacobian(&f, x, m),
        &LmOptions {
            max_iters: 100,
            ..Default::default()
        },
    );
    if !report.final_cost.is_finite() {
        return Err(CalibError::Diverged {
            what: "points behind the camera",
        });
    }
    let pose = pose_of(&x);
    let residuals = world
        .iter()
        .zip(pixels)
        .map(|(w, p)| {
            camera
                .project_world(&pose, w)
                .map(|q| (q - p).norm())
                .unwrap_or(f64::INFINITY)
        })
        .collect();
    Ok((pose, residuals))
}

/// `camera_from_world` from ≥ 4 coplanar or ≥ 6 general points and their distorted pixels.
pub fn camera_from_world(
    camera: &Camera,
    world: &[Vector3<f64>],
    pixels: &[Point2<f64>],
) -> Result<(Iso3, Vec<f64>), CalibError> {
    if world.len() != pixels.len() || world.len() < 4 {
        return Err(CalibError::TooFewPoints {
            needed: 4,
            got: world.len().min(pixels.len()),
        });
    }
    let normalised: Vec<Point2<f64>> = pixels
        .iter()
        .map(|p| Point2::from(camera.undistort_to_normalized(p)))
        .collect();
    // Starts: the (best-fit) plane's homography, and the 3D DLT when there are enough points;
    // nearly planar sets make the DLT ill-conditioned, so both are refined and the best kept.
    let (plane_from_world, planar) = match plane_frame(world, 1e-3) {
        Some(f) => (Some(f), true),
        None => (plane_frame(world, f64::INFINITY), false),
    };
    let mut starts = Vec::new();
    if let Some(f) = plane_from_world {
        starts.extend(planar_pose(world, &normalised, &f));
    }
    if !planar && world.len() >= 6 {
        starts.extend(dlt_pose(world, &normalised));
    }
    let mut best: Option<(Iso3, Vec<f64>)> = None;
    let mut last_err = CalibError::Degenerate {
        what: "PnP start (collinear points?)",
    };
    for start in starts {
        match refine_pose(camera, world, pixels, &start) {
            Ok((pose, res)) => {
                let ss: f64 = res.iter().map(|r| r * r).sum();
                if best
                    .as_ref()
                    .is_none_or(|(_, b)| ss < b.iter().map(|r| r * r).sum::<f64>())
                {
                    best = Some((pose, res));
                }
            }
            Err(e) => last_err = e,
        }
    }
    best.ok_or(last_err)
}

/// Site extrinsics of a camera from surveyed ground control points (site frame, metres).
pub fn solve_pnp(
    camera: &Camera,
    points_in_site: &[Vector3<f64>],
    pixels: &[Point2<f64>],
) -> Result<PnpSolution, CalibError> {
    let (camera_from_site, residuals_px) = camera_from_world(camera, points_in_site, pixels)?;
    let rms_px =
        (residuals_px.iter().map(|r| r * r).sum::<f64>() / residuals_px.len() as f64).sqrt();
    Ok(PnpSolution {
        site_from_camera: camera_from_site.inverse(),
        residuals_px,
        rms_px,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::intrinsics::tests::test_camera;
    use proptest::prelude::*;

    fn look(
        site_from_camera: &Iso3,
        camera: &Camera,
        points: &[Vector3<f64>],
        noise: f64,
    ) -> Vec<Point2<f64>> {
        let camera_from_site = site_from_camera.inverse();
        points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let q = camera.project_world(&camera_from_site, p).unwrap();
                let n = if i % 2 == 0 { noise } else { -noise };
                Point2::new(q.x + n, q.y - n)
            })
            .collect()
    }

    /// A camera on a 6 m pole looking down at the site, with yaw `yaw`.
    fn pole_camera(yaw: f64) -> Iso3 {
        let eye = nalgebra::Point3::new(-10.0, -10.0, 6.0);
        let target = nalgebra::Point3::new(10.0 * yaw.cos(), 10.0 * yaw.sin(), 0.0);
        // Camera z forward, y down: look_at_rh gives view (camera_from_world) with -z forward.
        let z = (target - eye).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Iso3::from_parts(
            Translation3::from(eye.coords),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }

    proptest! {
        #[test]
        fn recovers_pose_from_ground_points(yaw in 0.3f64..1.2) {
            let cam = test_camera();
            let truth = pole_camera(yaw);
            let ground: Vec<Vector3<f64>> = (0..12).map(|i| Vector3::new((i % 4) as f64 * 6.0 - 6.0, (i / 4) as f64 * 5.0, 0.0)).collect();
            let pixels = look(&truth, &cam, &ground, 0.0);
            let sol = solve_pnp(&cam, &ground, &pixels).unwrap();
            prop_assert!(sol.rms_px < 1e-6);
            prop_assert!((sol.site_from_camera.translation.vector - truth.translation.vector).norm() < 1e-6);
        }
    }

    #[test]
    fn recovers_pose_from_3d_points_with_noise() {
        let cam = test_camera();
        let truth = pole_camera(0.8);
        let points: Vec<Vector3<f64>> = (0..15)
            .map(|i| {
                Vector3::new(
                    (i % 5) as f64 * 4.0 - 6.0,
                    (i / 5) as f64 * 5.0,
                    (i % 3) as f64 * 1.5,
                )
            })
            .collect();
        let pixels = look(&truth, &cam, &points, 0.3);
        let sol = solve_pnp(&cam, &points, &pixels).unwrap();
        assert!(sol.rms_px < 0.5, "{}", sol.rms_px);
        assert!((sol.site_from_camera.translation.vector - truth.translation.vector).norm() < 0.1);
        assert_eq!(sol.residuals_px.len(), points.len());
    }
}
