//! Triangulation for the host: N-view linear DLT on undistorted normalised coordinates, then
//! Levenberg–Marquardt refinement of the reprojection error in pixels; per point the
//! reprojection RMS, the widest intersection angle (S2 §4.4: sharp angles give large
//! errors) and a covariance. Also ray–ray closest approach (for associating detections
//! across cameras) and a single view intersected with a horizontal plane `z = h`.
//!
//! An [`Observation`] is one camera at one pose seeing one pixel; several poses of one moving
//! camera are simply several observations.

use nalgebra::{Matrix3, Matrix3x4, Point2, Vector2, Vector3};

use crate::camera::Camera;
use crate::Iso3;

/// Errors of triangulation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TriangulateError {
    /// Fewer than two observations were given.
    #[error("triangulation needs at least 2 observations, got {n_views}")]
    TooFewViews {
        /// Observations supplied.
        n_views: usize,
    },
    /// The linear system is singular: rays parallel, or all cameras at one centre.
    #[error("degenerate geometry: the {n_views} rays do not fix a point")]
    Degenerate {
        /// Observations supplied.
        n_views: usize,
    },
    /// The solution lies behind (or in the plane of) one of the cameras.
    #[error("triangulated point is behind camera of observation {view}")]
    BehindCamera {
        /// Index of the observation.
        view: usize,
    },
}

/// One camera at one pose seeing one (distorted) pixel.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// The camera model (intrinsics and distortion).
    pub camera: &'a Camera,
    /// Camera pose in the site frame at the time of the pixel.
    pub site_from_camera: &'a Iso3,
    /// The observed pixel, distorted (as in the raw image).
    pub pixel: Point2<f64>,
}

/// A ray in the site frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Ray origin (the camera centre), metres.
    pub origin_in_site: Vector3<f64>,
    /// Unit direction.
    pub direction_in_site: Vector3<f64>,
}

impl Observation<'_> {
    /// The viewing ray of this observation in the site frame.
    pub fn ray(&self) -> Ray {
        Ray {
            origin_in_site: self.site_from_camera.translation.vector,
            direction_in_site: self.site_from_camera.rotation * self.camera.unproject(&self.pixel),
        }
    }
}

/// Tuning of [`triangulate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulateOptions {
    /// Maximum Levenberg–Marquardt iterations (0 = DLT only).
    pub max_iterations: usize,
    /// Pixel noise standard deviation assumed for the covariance, pixels.
    pub pixel_sigma_px: f64,
}

impl Default for TriangulateOptions {
    fn default() -> Self {
        Self {
            max_iterations: 10,
            pixel_sigma_px: 1.0,
        }
    }
}

/// A triangulated point with its quality figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangulation {
    /// The point, metres, site frame.
    pub point_in_site: Vector3<f64>,
    /// RMS over observations of the reprojection error norm, pixels.
    pub reprojection_rms_px: f64,
    /// Widest angle between any two viewing rays, as lines (0–90°); small = ill-conditioned.
    pub max_intersection_angle_deg: f64,
    /// `σ²·(JᵀJ)⁻¹` at the solution with σ = [`TriangulateOptions::pixel_sigma_px`], m².
    pub covariance_m2: Matrix3<f64>,
    /// Observations used.
    pub n_views: usize,
}

/// `camera_from_site` as a 3×4 matrix `[R | t]`.
fn camera_from_site_matrix(site_from_camera: &Iso3) -> Matrix3x4<f64> {
    let camera_from_site = site_from_camera.inverse();
    let r = camera_from_site.rotation.to_rotation_matrix();
    let t = camera_from_site.translation.vector;
    let mut m = Matrix3x4::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m.set_column(3, &t);
    m
}

/// Linear DLT on ideal normalised coordinates: each view `(camera_from_site = [R|t], (x, y))`
/// contributes the rows `x·P₃ − P₁`, `y·P₃ − P₂`; the point (w = 1) solves them in least
/// squares through 3×3 normal equations. Needs two views or more.
pub fn dlt_normalized(
    views: &[(Matrix3x4<f64>, Vector2<f64>)],
) -> Result<Vector3<f64>, TriangulateError> {
    if views.len() < 2 {
        return Err(TriangulateError::TooFewViews {
            n_views: views.len(),
        });
    }
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for (p, n) in views {
        for (coord, row) in [(n.x, 0usize), (n.y, 1usize)] {
            // Row = coord·P₃ − P_row, split into its 3 point columns and the constant.
            let r = Vector3::new(
                coord * p[(2, 0)] - p[(row, 0)],
                coord * p[(2, 1)] - p[(row, 1)],
                coord * p[(2, 2)] - p[(row, 2)],
            );
            let c = coord * p[(2, 3)] - p[(row, 3)];
            a += r * r.transpose();
            b -= r * c;
        }
    }
    solve_symmetric3(&a, &b).ok_or(TriangulateError::Degenerate {
        n_views: views.len(),
    })
}

/// Solves `a·x = b` for a symmetric 3×3 `a` by Cholesky; `None` if not positive definite
/// (relative to its scale).
fn solve_symmetric3(a: &Matrix3<f64>, b: &Vector3<f64>) -> Option<Vector3<f64>> {
    let scale = a.trace();
    if scale.is_nan() || scale <= 0.0 || !scale.is_finite() {
        return None;
    }
    let chol = a.cholesky()?;
    let l = chol.l_dirty();
    if l[(2, 2)] * l[(2, 2)] < 1e-14 * scale || l[(1, 1)] * l[(1, 1)] < 1e-14 * scale {
        return None;
    }
    Some(chol.solve(b))
}

/// DLT only: undistorts each pixel and runs [`dlt_normalized`].
pub fn triangulate_dlt(observations: &[Observation<'_>]) -> Result<Vector3<f64>, TriangulateError> {
    let views: Vec<(Matrix3x4<f64>, Vector2<f64>)> = observations
        .iter()
        .map(|o| {
            (
                camera_from_site_matrix(o.site_from_camera),
                o.camera.undistort_to_normalized(&o.pixel),
            )
        })
        .collect();
    dlt_normalized(&views)
}

/// Two-view DLT without allocation (the host's hot path for pairs).
pub fn triangulate_dlt2(
    a: &Observation<'_>,
    b: &Observation<'_>,
) -> Result<Vector3<f64>, TriangulateError> {
    dlt_normalized(&[
        (
            camera_from_site_matrix(a.site_from_camera),
            a.camera.undistort_to_normalized(&a.pixel),
        ),
        (
            camera_from_site_matrix(b.site_from_camera),
            b.camera.undistort_to_normalized(&b.pixel),
        ),
    ])
}

/// Sum of squared pixel residuals and normal equations at `x`; `None` if behind a camera.
fn normal_equations(
    observations: &[Observation<'_>],
    poses: &[Matrix3x4<f64>],
    x: &Vector3<f64>,
) -> Result<(f64, Matrix3<f64>, Vector3<f64>), TriangulateError> {
    let mut cost = 0.0;
    let mut h = Matrix3::zeros();
    let mut g = Vector3::zeros();
    for (view, (o, p)) in observations.iter().zip(poses).enumerate() {
        let r = p.fixed_view::<3, 3>(0, 0);
        let point_in_camera = r * x + p.column(3);
        let j = o
            .camera
            .project_with_jacobians(&point_in_camera)
            .ok_or(TriangulateError::BehindCamera { view })?;
        let residual = j.pixel - o.pixel;
        let jx = j.d_pixel_d_point * r;
        cost += residual.norm_squared();
        h += jx.transpose() * jx;
        g += jx.transpose() * residual;
    }
    Ok((cost, h, g))
}

/// Widest angle between pairs of viewing rays taken as lines, degrees in [0, 90].
pub fn max_intersection_angle_deg(observations: &[Observation<'_>]) -> f64 {
    let dirs: Vec<Vector3<f64>> = observations
        .iter()
        .map(|o| o.ray().direction_in_site)
        .collect();
    let mut min_abs_cos: f64 = 1.0;
    for (i, a) in dirs.iter().enumerate() {
        for b in &dirs[i + 1..] {
            min_abs_cos = min_abs_cos.min(a.dot(b).abs());
        }
    }
    min_abs_cos.clamp(0.0, 1.0).acos().to_degrees()
}

/// N-view triangulation: DLT, then Levenberg–Marquardt on the reprojection error of the
/// distorted pixels. Callers should reject results whose
/// [`Triangulation::max_intersection_angle_deg`] is below their threshold.
pub fn triangulate(
    observations: &[Observation<'_>],
    options: &TriangulateOptions,
) -> Result<Triangulation, TriangulateError> {
    let n_views = observations.len();
    if n_views < 2 {
        return Err(TriangulateError::TooFewViews { n_views });
    }
    let poses: Vec<Matrix3x4<f64>> = observations
        .iter()
        .map(|o| camera_from_site_matrix(o.site_from_camera))
        .collect();
    let views: Vec<(Matrix3x4<f64>, Vector2<f64>)> = observations
        .iter()
        .zip(&poses)
        .map(|(o, p)| (*p, o.camera.undistort_to_normalized(&o.pixel)))
        .collect();
    let mut x = dlt_normalized(&views)?;
    let (mut cost, mut h, mut g) = normal_equations(observations, &poses, &x)?;
    let mut lambda = 1e-4;
    for _ in 0..options.max_iterations {
        let mut damped = h;
        for i in 0..3 {
            damped[(i, i)] *= 1.0 + lambda;
        }
        let Some(step) = solve_symmetric3(&damped, &(-g)) else {
            break;
        };
        let candidate = x + step;
        match normal_equations(observations, &poses, &candidate) {
            Ok((c, h2, g2)) if c <= cost => {
                let converged =
                    step.norm() <= 1e-12 * (1.0 + x.norm()) || cost - c <= 1e-15 * (1.0 + cost);
                x = candidate;
                cost = c;
                h = h2;
                g = g2;
                lambda = (lambda * 0.1).max(1e-12);
                if converged {
                    break;
                }
            }
            _ => {
                lambda *= 10.0;
                if lambda > 1e8 {
                    break;
                }
            }
        }
    }
    let covariance_m2 = h
        .try_inverse()
        .map(|inv| inv * options.pixel_sigma_px.powi(2))
        .unwrap_or_else(|| Matrix3::from_diagonal_element(f64::INFINITY));
    Ok(Triangulation {
        point_in_site: x,
        reprojection_rms_px: (cost / n_views as f64).sqrt(),
        max_intersection_angle_deg: max_intersection_angle_deg(observations),
        covariance_m2,
        n_views,
    })
}

/// Closest approach of two rays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayRayClosest {
    /// Distance between the closest points, metres.
    pub distance_m: f64,
    /// Parameter along ray a (metres from its origin, negative = behind).
    pub t_a_m: f64,
    /// Parameter along ray b.
    pub t_b_m: f64,
    /// Midpoint of the two closest points, site frame.
    pub midpoint_in_site: Vector3<f64>,
}

/// Closest approach of two rays (as infinite lines; check `t_a_m`, `t_b_m` > 0 for points in
/// front). `None` when the rays are parallel (to 1e-12).
pub fn ray_ray_closest(a: &Ray, b: &Ray) -> Option<RayRayClosest> {
    let (da, db) = (a.direction_in_site, b.direction_in_site);
    let w = a.origin_in_site - b.origin_in_site;
    let (aa, bb, ab) = (da.dot(&da), db.dot(&db), da.dot(&db));
    let (aw, bw) = (da.dot(&w), db.dot(&w));
    let denom = aa * bb - ab * ab;
    if denom <= 1e-12 * aa * bb {
        return None;
    }
    let t_a = (ab * bw - bb * aw) / denom;
    let t_b = (aa * bw - ab * aw) / denom;
    let pa = a.origin_in_site + da * t_a;
    let pb = b.origin_in_site + db * t_b;
    Some(RayRayClosest {
        distance_m: (pa - pb).norm(),
        t_a_m: t_a * aa.sqrt(),
        t_b_m: t_b * bb.sqrt(),
        midpoint_in_site: (pa + pb) * 0.5,
    })
}

/// Intersection of a ray with the horizontal plane `z = height_m`; `None` if the ray is
/// parallel to the plane or the plane is behind the ray origin.
pub fn intersect_plane_z(ray: &Ray, height_m: f64) -> Option<Vector3<f64>> {
    let dz = ray.direction_in_site.z;
    if dz.abs() < 1e-12 {
        return None;
    }
    let t = (height_m - ray.origin_in_site.z) / dz;
    (t > 0.0).then(|| ray.origin_in_site + ray.direction_in_site * t)
}

/// A single view intersected with the ground plane `z = height_m` (e.g. a worker's feet).
pub fn intersect_ground(observation: &Observation<'_>, height_m: f64) -> Option<Vector3<f64>> {
    intersect_plane_z(&observation.ray(), height_m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Distortion, Intrinsics};
    use crate::transform::look_at;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn camera_1080p() -> Camera {
        Camera::new(
            1920,
            1080,
            Intrinsics {
                fx: 880.0,
                fy: 880.0,
                cx: 959.5,
                cy: 539.5,
            },
            Distortion::from_array([-0.28, 0.09, 0.0005, -0.0003, -0.01]),
        )
    }

    /// Four cameras on 6 m poles at the corners of a 40 × 30 m site, looking at the centre.
    fn corner_poses() -> Vec<Iso3> {
        let centre = Vector3::new(20.0, 15.0, 0.0);
        [(0.0, 0.0), (40.0, 0.0), (40.0, 30.0), (0.0, 30.0)]
            .iter()
            .map(|&(x, y)| look_at(Vector3::new(x, y, 6.0), centre).unwrap())
            .collect()
    }

    fn observe<'a>(
        cam: &'a Camera,
        poses: &'a [Iso3],
        point: &Vector3<f64>,
    ) -> Vec<Observation<'a>> {
        poses
            .iter()
            .filter_map(|pose| {
                let pixel = cam.project_world(&pose.inverse(), point)?;
                cam.contains(&pixel).then_some(Observation {
                    camera: cam,
                    site_from_camera: pose,
                    pixel,
                })
            })
            .collect()
    }

    proptest! {
        #[test]
        fn noise_free_round_trip(x in 1.0f64..39.0, y in 1.0f64..29.0, z in 0.0f64..4.0) {
            let cam = camera_1080p();
            let poses = corner_poses();
            let point = Vector3::new(x, y, z);
            let obs = observe(&cam, &poses, &point);
            prop_assume!(obs.len() >= 2);
            let t = triangulate(&obs, &TriangulateOptions::default()).unwrap();
            prop_assert!((t.point_in_site - point).norm() <= 1e-6, "{:?} vs {point:?}", t.point_in_site);
            prop_assert!(t.reprojection_rms_px < 1e-6);
            let dlt = triangulate_dlt(&obs).unwrap();
            prop_assert!((dlt - point).norm() <= 1e-6);
            let pair = triangulate_dlt2(&obs[0], &obs[1]).unwrap();
            prop_assert!((pair - point).norm() <= 1e-6);
        }
    }

    #[test]
    fn four_poles_with_half_pixel_noise_rmse_below_3_cm() {
        let cam = camera_1080p();
        let poses = corner_poses();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let noise = Normal::new(0.0, 0.5).unwrap();
        let (mut sum_sq, mut n, mut sum_sq_dlt) = (0.0, 0usize, 0.0);
        for _ in 0..2000 {
            let point = Vector3::new(
                rng.random_range(0.5..39.5),
                rng.random_range(0.5..29.5),
                rng.random_range(0.0..3.0),
            );
            let mut obs = observe(&cam, &poses, &point);
            if obs.len() < 2 {
                continue;
            }
            for o in &mut obs {
                o.pixel += Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng));
            }
            let t = triangulate(
                &obs,
                &TriangulateOptions {
                    pixel_sigma_px: 0.5,
                    ..Default::default()
                },
            )
            .unwrap();
            sum_sq += (t.point_in_site - point).norm_squared();
            sum_sq_dlt += (triangulate_dlt(&obs).unwrap() - point).norm_squared();
            n += 1;
            assert!(
                t.reprojection_rms_px < 3.0,
                "rms {} px",
                t.reprojection_rms_px
            );
            assert!(t.max_intersection_angle_deg > 10.0);
        }
        let rmse = (sum_sq / n as f64).sqrt();
        let rmse_dlt = (sum_sq_dlt / n as f64).sqrt();
        eprintln!(
            "{n} points: RMSE refined {:.2} cm, DLT only {:.2} cm",
            rmse * 100.0,
            rmse_dlt * 100.0
        );
        assert!(n > 1500, "only {n} points seen by two cameras");
        assert!(rmse <= 0.03, "RMSE {rmse} m");
        assert!(
            rmse <= rmse_dlt * 1.01,
            "refinement made it worse: {rmse} vs {rmse_dlt}"
        );
    }

    #[test]
    fn covariance_matches_scatter() {
        // The predicted standard deviation is of the order of the observed error.
        let cam = camera_1080p();
        let poses = corner_poses();
        let point = Vector3::new(12.0, 9.0, 1.5);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.5).unwrap();
        let mut sum_sq = 0.0;
        let mut predicted = 0.0;
        for _ in 0..300 {
            let mut obs = observe(&cam, &poses, &point);
            for o in &mut obs {
                o.pixel += Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng));
            }
            let t = triangulate(
                &obs,
                &TriangulateOptions {
                    pixel_sigma_px: 0.5,
                    ..Default::default()
                },
            )
            .unwrap();
            sum_sq += (t.point_in_site - point).norm_squared();
            predicted += t.covariance_m2.trace();
        }
        let ratio = (sum_sq / predicted).sqrt();
        assert!(
            (0.7..1.4).contains(&ratio),
            "observed/predicted spread {ratio}"
        );
    }

    #[test]
    fn moving_camera_frames_triangulate() {
        // One camera driving east along y = 0 at 2 m height, looking north-ish: 6 frames.
        let cam = camera_1080p();
        let point = Vector3::new(7.0, 12.0, 1.0);
        let poses: Vec<Iso3> = (0..6)
            .map(|i| {
                let position = Vector3::new(f64::from(i) * 2.0, 0.0, 2.0);
                crate::transform::site_from_camera_ypr(position, 10.0, -3.0, 0.0)
            })
            .collect();
        let obs = observe(&cam, &poses, &point);
        assert_eq!(obs.len(), 6);
        let t = triangulate(&obs, &TriangulateOptions::default()).unwrap();
        assert!((t.point_in_site - point).norm() < 1e-6);
        assert!(t.max_intersection_angle_deg > 20.0);
    }

    #[test]
    fn errors_and_sharp_angles() {
        let cam = camera_1080p();
        let pose = look_at(Vector3::new(0.0, 0.0, 6.0), Vector3::new(20.0, 15.0, 0.0)).unwrap();
        let o = Observation {
            camera: &cam,
            site_from_camera: &pose,
            pixel: Point2::new(900.0, 500.0),
        };
        assert_eq!(
            triangulate(&[o], &TriangulateOptions::default()),
            Err(TriangulateError::TooFewViews { n_views: 1 })
        );
        // Same camera twice: all rays through one centre.
        assert_eq!(
            triangulate_dlt(&[o, o]),
            Err(TriangulateError::Degenerate { n_views: 2 })
        );
        // Two cameras 10 cm apart looking 30 m away: a sharp angle the caller can reject.
        let near = Iso3::from_parts(
            (pose.translation.vector + Vector3::new(0.1, 0.0, 0.0)).into(),
            pose.rotation,
        );
        let point = Vector3::new(20.0, 15.0, 0.0);
        let poses = [pose, near];
        let obs = observe(&cam, &poses, &point);
        let t = triangulate(&obs, &TriangulateOptions::default()).unwrap();
        assert!(
            t.max_intersection_angle_deg < 0.3,
            "{}",
            t.max_intersection_angle_deg
        );
        assert!(
            t.covariance_m2.trace().sqrt() > 1.0,
            "covariance should be large at sharp angles"
        );
    }

    #[test]
    fn rays_and_ground() {
        let a = Ray {
            origin_in_site: Vector3::new(0.0, 0.0, 0.0),
            direction_in_site: Vector3::x(),
        };
        let b = Ray {
            origin_in_site: Vector3::new(5.0, -3.0, 2.0),
            direction_in_site: Vector3::y(),
        };
        let c = ray_ray_closest(&a, &b).unwrap();
        assert!(
            (c.distance_m - 2.0).abs() < 1e-12
                && (c.t_a_m - 5.0).abs() < 1e-12
                && (c.t_b_m - 3.0).abs() < 1e-12
        );
        assert!((c.midpoint_in_site - Vector3::new(5.0, 0.0, 1.0)).norm() < 1e-12);
        assert!(ray_ray_closest(&a, &a).is_none());

        let cam = camera_1080p();
        let pose = look_at(Vector3::new(0.0, 0.0, 6.0), Vector3::new(20.0, 15.0, 0.0)).unwrap();
        let foot = Vector3::new(14.0, 6.0, 0.0);
        let pixel = cam.project_world(&pose.inverse(), &foot).unwrap();
        let o = Observation {
            camera: &cam,
            site_from_camera: &pose,
            pixel,
        };
        assert!((intersect_ground(&o, 0.0).unwrap() - foot).norm() < 1e-6);
        // The plane z = 10 m is above the camera while the ray goes down: behind.
        assert!(intersect_ground(&o, 10.0).is_none());
        let level = Ray {
            origin_in_site: Vector3::zeros(),
            direction_in_site: Vector3::x(),
        };
        assert!(intersect_plane_z(&level, 0.0).is_none());
    }
}
