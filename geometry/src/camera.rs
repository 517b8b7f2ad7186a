//! Pinhole camera with Brown–Conrady distortion (OpenCV's model and parameter order):
//! projection, iterative unprojection, and the analytic Jacobians the solvers need.
//!
//! Conventions (OpenCV's): the camera frame has x right, y down, z forward; pixel centres
//! sit at integer coordinates; a camera-frame point `(X, Y, Z)` maps to the ideal normalised
//! point `(x, y) = (X/Z, Y/Z)`, is distorted to `(xd, yd)`, then `u = fx·xd + cx`,
//! `v = fy·yd + cy`. No skew.
//!
//! Intrinsic parameter vectors (for Jacobians and solvers) are always in the order
//! `[fx, fy, cx, cy, k1, k2, p1, p2, k3]` ([`CameraParams`]).

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Point2, SMatrix, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::Iso3;

/// Number of intrinsic + distortion parameters in [`CameraParams`] order.
pub const N_CAMERA_PARAMS: usize = 9;

/// Intrinsic + distortion parameters as one vector, `[fx, fy, cx, cy, k1, k2, p1, p2, k3]`.
pub type CameraParams = [f64; N_CAMERA_PARAMS];

/// Focal lengths and principal point in pixels (OpenCV's camera matrix K).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// OpenCV's 3×3 camera matrix K.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// From a 3×3 camera matrix (skew and the last row are ignored).
    pub fn from_matrix(k: &Matrix3<f64>) -> Self {
        Self {
            fx: k[(0, 0)],
            fy: k[(1, 1)],
            cx: k[(0, 2)],
            cy: k[(1, 2)],
        }
    }

    /// Normalised coordinates `((u-cx)/fx, (v-cy)/fy)` of a pixel (no distortion involved).
    pub fn normalized_from_pixel(&self, pixel: &Point2<f64>) -> Vector2<f64> {
        Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy)
    }

    /// Pixel `(fx·x + cx, fy·y + cy)` of a normalised coordinate (no distortion involved).
    pub fn pixel_from_normalized(&self, n: &Vector2<f64>) -> Point2<f64> {
        Point2::new(self.fx * n.x + self.cx, self.fy * n.y + self.cy)
    }
}

/// Brown–Conrady distortion coefficients in OpenCV's order.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Distortion {
    /// Radial coefficient of r².
    pub k1: f64,
    /// Radial coefficient of r⁴.
    pub k2: f64,
    /// Tangential coefficient p1.
    pub p1: f64,
    /// Tangential coefficient p2.
    pub p2: f64,
    /// Radial coefficient of r⁶.
    pub k3: f64,
}

impl Distortion {
    /// From OpenCV's `[k1, k2, p1, p2, k3]` array.
    pub fn from_array(d: [f64; 5]) -> Self {
        Self {
            k1: d[0],
            k2: d[1],
            p1: d[2],
            p2: d[3],
            k3: d[4],
        }
    }

    /// As OpenCV's `[k1, k2, p1, p2, k3]` array.
    pub fn to_array(self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// True when all coefficients are zero (pure pinhole).
    pub fn is_zero(&self) -> bool {
        self.to_array().iter().all(|c| *c == 0.0)
    }

    /// Applies the distortion to an ideal normalised image point (x/z, y/z).
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        Vector2::new(xd, yd)
    }

    /// [`Distortion::distort`] and its 2×2 Jacobian ∂(xd, yd)/∂(x, y).
    pub fn distort_with_jacobian(&self, p: Vector2<f64>) -> (Vector2<f64>, Matrix2<f64>) {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let d_radial_d_r2 = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3);
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        let cross = 2.0 * x * y * d_radial_d_r2 + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let j = Matrix2::new(
            radial + 2.0 * x * x * d_radial_d_r2 + 2.0 * self.p1 * y + 6.0 * self.p2 * x,
            cross,
            cross,
            radial + 2.0 * y * y * d_radial_d_r2 + 6.0 * self.p1 * y + 2.0 * self.p2 * x,
        );
        (Vector2::new(xd, yd), j)
    }

    /// Inverts [`Distortion::distort`]: OpenCV's fixed-point iteration as a start, then
    /// damped Newton steps until the residual is below 1e-15 (normalised units). Converges
    /// wherever the model is monotonic, which covers the image of any sane calibration,
    /// including strong barrel distortion (k1 ≈ -0.3).
    pub fn undistort(&self, pd: Vector2<f64>) -> Vector2<f64> {
        if self.is_zero() {
            return pd;
        }
        // A few fixed-point steps (OpenCV's scheme) give a good start cheaply.
        let mut p = pd;
        for _ in 0..3 {
            let (x, y) = (p.x, p.y);
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            let next = Vector2::new((pd.x - dx) / radial, (pd.y - dy) / radial);
            if !next.x.is_finite() || !next.y.is_finite() {
                break;
            }
            p = next;
        }
        let (f, _) = self.distort_with_jacobian(p);
        let mut residual = (f - pd).norm();
        if !residual.is_finite() {
            p = pd;
            residual = (self.distort(p) - pd).norm();
        }
        for _ in 0..50 {
            if residual < 1e-15 {
                break;
            }
            let (f, j) = self.distort_with_jacobian(p);
            let Some(j_inv) = j.try_inverse() else { break };
            let step = j_inv * (pd - f);
            // Damped: halve the step until the residual decreases.
            let mut scale = 1.0;
            let mut improved = false;
            for _ in 0..20 {
                let candidate = p + step * scale;
                let r = (self.distort(candidate) - pd).norm();
                if r < residual {
                    p = candidate;
                    residual = r;
                    improved = true;
                    break;
                }
                scale *= 0.5;
            }
            if !improved {
                break;
            }
        }
        p
    }
}

/// A calibrated camera: image size, intrinsics and distortion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Camera matrix.
    pub k: Intrinsics,
    /// Lens distortion.
    pub dist: Distortion,
}

/// Projection of a camera-frame point with its Jacobians (see [`Camera::project_with_jacobians`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectionJacobians {
    /// The distorted pixel.
    pub pixel: Point2<f64>,
    /// ∂pixel/∂point_in_camera (2×3).
    pub d_pixel_d_point: Matrix2x3<f64>,
    /// ∂pixel/∂params in [`CameraParams`] order `[fx, fy, cx, cy, k1, k2, p1, p2, k3]` (2×9).
    pub d_pixel_d_params: SMatrix<f64, 2, N_CAMERA_PARAMS>,
}

/// Projection of a world point through a pose, with Jacobians (see [`Camera::project_pose_with_jacobians`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseProjectionJacobians {
    /// The distorted pixel.
    pub pixel: Point2<f64>,
    /// The point in the camera frame.
    pub point_in_camera: Vector3<f64>,
    /// ∂pixel/∂ω for the left perturbation `camera_from_world ← exp(ω)·camera_from_world`
    /// of the rotation only: `R ← exp([ω]×)·R`, `t` unchanged (2×3).
    pub d_pixel_d_rotation: Matrix2x3<f64>,
    /// ∂pixel/∂t for `t ← t + δt` (2×3).
    pub d_pixel_d_translation: Matrix2x3<f64>,
    /// ∂pixel/∂point_in_world (2×3).
    pub d_pixel_d_point_in_world: Matrix2x3<f64>,
    /// ∂pixel/∂params in [`CameraParams`] order (2×9).
    pub d_pixel_d_params: SMatrix<f64, 2, N_CAMERA_PARAMS>,
}

impl Camera {
    /// A camera from its size, K and distortion.
    pub fn new(width: u32, height: u32, k: Intrinsics, dist: Distortion) -> Self {
        Self {
            width,
            height,
            k,
            dist,
        }
    }

    /// Intrinsics + distortion as `[fx, fy, cx, cy, k1, k2, p1, p2, k3]`.
    pub fn params(&self) -> CameraParams {
        let d = self.dist;
        [
            self.k.fx, self.k.fy, self.k.cx, self.k.cy, d.k1, d.k2, d.p1, d.p2, d.k3,
        ]
    }

    /// The same camera with intrinsics + distortion replaced from [`CameraParams`] order.
    pub fn with_params(&self, p: &CameraParams) -> Self {
        Self {
            width: self.width,
            height: self.height,
            k: Intrinsics {
                fx: p[0],
                fy: p[1],
                cx: p[2],
                cy: p[3],
            },
            dist: Distortion {
                k1: p[4],
                k2: p[5],
                p1: p[6],
                p2: p[7],
                k3: p[8],
            },
        }
    }

    /// Projects a point in the camera frame (z forward) to distorted pixels; `None` behind
    /// the camera (z ≤ 0).
    pub fn project(&self, point_in_camera: &Vector3<f64>) -> Option<Point2<f64>> {
        if point_in_camera.z <= 0.0 {
            return None;
        }
        let n = Vector2::new(
            point_in_camera.x / point_in_camera.z,
            point_in_camera.y / point_in_camera.z,
        );
        Some(self.pixel_from_normalized(self.dist.distort(n)))
    }

    /// Projects a point given in another frame through `camera_from_world`.
    pub fn project_world(
        &self,
        camera_from_world: &Iso3,
        point_in_world: &Vector3<f64>,
    ) -> Option<Point2<f64>> {
        self.project(
            &(camera_from_world.rotation * point_in_world + camera_from_world.translation.vector),
        )
    }

    /// Projection with its Jacobians w.r.t. the camera-frame point and the 9 parameters;
    /// `None` behind the camera.
    pub fn project_with_jacobians(
        &self,
        point_in_camera: &Vector3<f64>,
    ) -> Option<ProjectionJacobians> {
        let (px, py, pz) = (point_in_camera.x, point_in_camera.y, point_in_camera.z);
        if pz <= 0.0 {
            return None;
        }
        let inv_z = 1.0 / pz;
        let (x, y) = (px * inv_z, py * inv_z);
        let (d, j_dist) = self.dist.distort_with_jacobian(Vector2::new(x, y));
        let (fx, fy) = (self.k.fx, self.k.fy);
        let pixel = Point2::new(fx * d.x + self.k.cx, fy * d.y + self.k.cy);
        let d_norm_d_point = Matrix2x3::new(inv_z, 0.0, -x * inv_z, 0.0, inv_z, -y * inv_z);
        let k_diag = Matrix2::new(fx, 0.0, 0.0, fy);
        let d_pixel_d_point = k_diag * j_dist * d_norm_d_point;
        let r2 = x * x + y * y;
        let r4 = r2 * r2;
        let r6 = r4 * r2;
        #[rustfmt::skip]
        let d_pixel_d_params = SMatrix::<f64, 2, N_CAMERA_PARAMS>::from_row_slice(&[
            d.x, 0.0, 1.0, 0.0, fx * x * r2, fx * x * r4, fx * 2.0 * x * y, fx * (r2 + 2.0 * x * x), fx * x * r6,
            0.0, d.y, 0.0, 1.0, fy * y * r2, fy * y * r4, fy * (r2 + 2.0 * y * y), fy * 2.0 * x * y, fy * y * r6,
        ]);
        Some(ProjectionJacobians {
            pixel,
            d_pixel_d_point,
            d_pixel_d_params,
        })
    }

    /// Projection of a world point through `camera_from_world` with Jacobians w.r.t. the
    /// pose (rotation tangent, translation), the world point and the parameters; `None`
    /// behind the camera. For an axis-angle parameterisation (OpenCV's rvec) multiply
    /// `d_pixel_d_rotation` by [`crate::transform::so3_left_jacobian`]`(rvec)`.
    pub fn project_pose_with_jacobians(
        &self,
        camera_from_world: &Iso3,
        point_in_world: &Vector3<f64>,
    ) -> Option<PoseProjectionJacobians> {
        let rotation = camera_from_world.rotation.to_rotation_matrix();
        let rotated = rotation * point_in_world;
        let point_in_camera = rotated + camera_from_world.translation.vector;
        let j = self.project_with_jacobians(&point_in_camera)?;
        // ∂(exp(ω)·R·p)/∂ω at ω = 0 is -[R·p]×.
        let d_point_d_rotation = -skew(&rotated);
        Some(PoseProjectionJacobians {
            pixel: j.pixel,
            point_in_camera,
            d_pixel_d_rotation: j.d_pixel_d_point * d_point_d_rotation,
            d_pixel_d_translation: j.d_pixel_d_point,
            d_pixel_d_point_in_world: j.d_pixel_d_point * rotation.matrix(),
            d_pixel_d_params: j.d_pixel_d_params,
        })
    }

    /// Unit ray in the camera frame through a distorted pixel.
    pub fn unproject(&self, pixel: &Point2<f64>) -> Vector3<f64> {
        let n = self.undistort_to_normalized(pixel);
        Vector3::new(n.x, n.y, 1.0).normalize()
    }

    /// Ideal normalised coordinates (x/z, y/z) of a distorted pixel (undistortPoints run
    /// to convergence, without R or P).
    pub fn undistort_to_normalized(&self, pixel: &Point2<f64>) -> Vector2<f64> {
        self.dist.undistort(self.k.normalized_from_pixel(pixel))
    }

    /// Pixel of a (distorted or ideal) normalised coordinate through K.
    pub fn pixel_from_normalized(&self, n: Vector2<f64>) -> Point2<f64> {
        self.k.pixel_from_normalized(&n)
    }

    /// True when a pixel lies inside the image, `0 ≤ u ≤ width-1`, `0 ≤ v ≤ height-1`.
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= 0.0
            && pixel.y >= 0.0
            && pixel.x <= f64::from(self.width) - 1.0
            && pixel.y <= f64::from(self.height) - 1.0
    }
}

/// The cross-product matrix `[v]×` with `[v]×·w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use proptest::prelude::*;

    /// OpenCV's calibration of left01..left14 (opencv_reference_left.json, calibrate_left).
    pub(crate) fn opencv_left() -> Camera {
        Camera::new(
            640,
            480,
            Intrinsics {
                fx: 536.07345313584,
                fy: 536.0163627416288,
                cx: 342.3704682722715,
                cy: 235.536870640808,
            },
            Distortion::from_array([
                -0.2650903945459082,
                -0.04674220144649841,
                0.0018330155214758277,
                -0.0003146916082697352,
                0.2523122103769944,
            ]),
        )
    }

    /// A strong barrel lens of the kind the brief quotes (k1 ≈ -0.29, k2 ≈ 0.11).
    fn strong_barrel() -> Camera {
        Camera::new(
            640,
            480,
            Intrinsics {
                fx: 532.8,
                fy: 532.9,
                cx: 342.5,
                cy: 233.9,
            },
            Distortion::from_array([-0.29, 0.11, 0.0012, -0.00014, 0.0]),
        )
    }

    fn wide_1080p() -> Camera {
        Camera::new(
            1920,
            1080,
            Intrinsics {
                fx: 1100.0,
                fy: 1102.0,
                cx: 961.0,
                cy: 538.0,
            },
            Distortion::from_array([-0.31, 0.12, 0.0008, -0.0005, -0.02]),
        )
    }

    proptest! {
        #[test]
        fn unproject_project_round_trip(u in 0.0f64..=1.0, v in 0.0f64..=1.0, which in 0usize..3) {
            let cam = [opencv_left(), strong_barrel(), wide_1080p()][which];
            let pixel = Point2::new(u * f64::from(cam.width - 1), v * f64::from(cam.height - 1));
            let ray = cam.unproject(&pixel);
            let back = cam.project(&(ray * 7.5)).unwrap();
            prop_assert!((back - pixel).norm() <= 1e-6, "pixel {pixel:?} back {back:?}");
        }

        #[test]
        fn point_jacobian_matches_finite_differences(
            x in -0.6f64..0.6, y in -0.45f64..0.45, z in 0.5f64..20.0, which in 0usize..3,
        ) {
            let cam = [opencv_left(), strong_barrel(), wide_1080p()][which];
            let p = Vector3::new(x * z, y * z, z);
            let j = cam.project_with_jacobians(&p).unwrap();
            for c in 0..3 {
                let h = 1e-6 * z.max(1.0);
                let mut plus = p;
                plus[c] += h;
                let mut minus = p;
                minus[c] -= h;
                let fd = (cam.project(&plus).unwrap() - cam.project(&minus).unwrap()) / (2.0 * h);
                let an = j.d_pixel_d_point.column(c);
                prop_assert!((fd - an).norm() <= 1e-4 * (1.0 + an.norm()), "col {c}: fd {fd:?} an {an:?}");
            }
        }

        #[test]
        fn param_jacobian_matches_finite_differences(
            x in -0.6f64..0.6, y in -0.45f64..0.45, which in 0usize..3,
        ) {
            let cam = [opencv_left(), strong_barrel(), wide_1080p()][which];
            let p = Vector3::new(x * 3.0, y * 3.0, 3.0);
            let j = cam.project_with_jacobians(&p).unwrap();
            let params = cam.params();
            for c in 0..N_CAMERA_PARAMS {
                let h = 1e-6 * params[c].abs().max(1e-2);
                let mut plus = params;
                plus[c] += h;
                let mut minus = params;
                minus[c] -= h;
                let fd = (cam.with_params(&plus).project(&p).unwrap()
                    - cam.with_params(&minus).project(&p).unwrap()) / (2.0 * h);
                let an = j.d_pixel_d_params.column(c);
                prop_assert!((fd - an).norm() <= 1e-5 * (1.0 + an.norm()), "param {c}: fd {fd:?} an {an:?}");
            }
        }

        #[test]
        fn pose_jacobian_matches_finite_differences(
            rx in -1.0f64..1.0, ry in -1.0f64..1.0, rz in -1.0f64..1.0,
            wx in -1.0f64..1.0, wy in -1.0f64..1.0, wz in 1.0f64..3.0,
        ) {
            let cam = opencv_left();
            let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(rx, ry, rz) * 0.3);
            let point_in_world = Vector3::new(wx, wy, wz);
            // Place the camera so that the point is in front of it.
            let camera_from_world = Iso3::from_parts(
                Translation3::from(Vector3::new(0.0, 0.0, 4.0) - rotation * point_in_world * 0.1),
                rotation,
            );
            let Some(j) = cam.project_pose_with_jacobians(&camera_from_world, &point_in_world) else {
                return Ok(());
            };
            let h = 1e-6;
            for c in 0..3 {
                let mut omega = Vector3::zeros();
                omega[c] = h;
                let perturb = |s: f64| {
                    let r = UnitQuaternion::from_scaled_axis(omega * s) * camera_from_world.rotation;
                    let pose = Iso3::from_parts(camera_from_world.translation, r);
                    cam.project_world(&pose, &point_in_world).unwrap()
                };
                let fd = (perturb(1.0) - perturb(-1.0)) / (2.0 * h);
                let an = j.d_pixel_d_rotation.column(c);
                prop_assert!((fd - an).norm() <= 1e-4 * (1.0 + an.norm()), "rot {c}: fd {fd:?} an {an:?}");

                let mut dt = Vector3::zeros();
                dt[c] = h;
                let shift = |s: f64| {
                    let pose = Iso3::from_parts(
                        Translation3::from(camera_from_world.translation.vector + dt * s),
                        camera_from_world.rotation,
                    );
                    cam.project_world(&pose, &point_in_world).unwrap()
                };
                let fd = (shift(1.0) - shift(-1.0)) / (2.0 * h);
                let an = j.d_pixel_d_translation.column(c);
                prop_assert!((fd - an).norm() <= 1e-4 * (1.0 + an.norm()), "trans {c}: fd {fd:?} an {an:?}");

                let mut dp = Vector3::zeros();
                dp[c] = h;
                let fd = (cam.project_world(&camera_from_world, &(point_in_world + dp)).unwrap()
                    - cam.project_world(&camera_from_world, &(point_in_world - dp)).unwrap()) / (2.0 * h);
                let an = j.d_pixel_d_point_in_world.column(c);
                prop_assert!((fd - an).norm() <= 1e-4 * (1.0 + an.norm()), "point {c}: fd {fd:?} an {an:?}");
            }
        }
    }

    #[test]
    fn behind_camera_is_none() {
        let cam = opencv_left();
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(cam
            .project_with_jacobians(&Vector3::new(1.0, 0.0, 0.0))
            .is_none());
    }

    #[test]
    fn params_round_trip() {
        let cam = wide_1080p();
        assert_eq!(cam.with_params(&cam.params()), cam);
        let k = cam.k.matrix();
        assert_eq!(Intrinsics::from_matrix(&k), cam.k);
    }
}
