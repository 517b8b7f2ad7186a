//! Rigid transforms and rig chains, named `a_from_b` (`point_in_a = a_from_b * point_in_b`).
//!
//! Frames and axes:
//! - **site**: local ENU, x east, y north, z up, metres (origin from the site config; see
//!   [`crate::geo`] for WGS84).
//! - **rig** (a camera box): x right, y forward, z up; a level rig at yaw 0 has the site's axes.
//! - **camera**: OpenCV, x right, y down, z forward (optical axis).
//!
//! Chains compose left to right: `site_from_camera = site_from_rig * rig_from_camera`.
//!
//! Yaw/pitch/roll follow S2 Eq. 2.5, `R = Rz(yaw)·Ry(pitch)·Rx(roll)` ([`rotation_from_ypr`]),
//! read the aerospace way: R maps a forward-right-down body frame into north-east-down.
//! Hence, in degrees: **yaw** is the compass heading, clockwise from north (0 = looking
//! north, 90 = east); **pitch** is positive looking up (−90 = straight down); **roll** is
//! positive turning clockwise as seen from behind the camera (right side down). S2 Eq. 3.1's
//! 4×4 matrix `M = [R | t; 0 1]` is [`Iso3::to_homogeneous`] of the result.

use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::skew;
use crate::Iso3;

/// Errors of transform construction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransformError {
    /// `look_at` was given a target at (or numerically at) the camera position.
    #[error("look_at target {target:?} coincides with the position {position:?}")]
    TargetAtPosition {
        /// Camera position, metres.
        position: [f64; 3],
        /// Target, metres.
        target: [f64; 3],
    },
}

/// S2 Eq. 2.5: `Rz(yaw)·Ry(pitch)·Rx(roll)`, angles in radians, written out as in the paper.
pub fn rotation_from_ypr(yaw_rad: f64, pitch_rad: f64, roll_rad: f64) -> Matrix3<f64> {
    let (sa, ca) = yaw_rad.sin_cos();
    let (sb, cb) = pitch_rad.sin_cos();
    let (sg, cg) = roll_rad.sin_cos();
    Matrix3::new(
        ca * cb,
        ca * sb * sg - sa * cg,
        ca * sb * cg + sa * sg,
        sa * cb,
        sa * sb * sg + ca * cg,
        sa * sb * cg - ca * sg,
        -sb,
        cb * sg,
        cb * cg,
    )
}

/// Inverse of [`rotation_from_ypr`] on a rotation matrix: `(yaw, pitch, roll)` in radians,
/// pitch in [−π/2, π/2]. At pitch ±90° (gimbal lock) roll is reported as 0.
pub fn ypr_from_rotation(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let pitch = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
    if r[(2, 0)].abs() > 1.0 - 1e-12 {
        let yaw = (-r[(0, 1)]).atan2(r[(1, 1)]);
        return (yaw, pitch, 0.0);
    }
    (
        r[(1, 0)].atan2(r[(0, 0)]),
        pitch,
        r[(2, 1)].atan2(r[(2, 2)]),
    )
}

/// ENU ↔ NED axis swap (its own inverse); also the map between the rig frame
/// (right, forward, up) and a forward-right-down body frame.
fn enu_from_ned() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// Forward-right-down body frame from the OpenCV camera frame (right, down, forward).
fn frd_from_camera() -> Matrix3<f64> {
    Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
}

fn iso_from_matrix(position_m: Vector3<f64>, r: Matrix3<f64>) -> Iso3 {
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Iso3::from_parts(Translation3::from(position_m), rotation)
}

/// Pose of a camera in the site (or in a rig: pass rig coordinates) from its position and
/// yaw/pitch/roll in degrees (module docs give the exact convention). Yaw 0, pitch 0, roll 0
/// looks horizontally north (+y) with image right = east and image down = down.
pub fn site_from_camera_ypr(
    position_m: Vector3<f64>,
    yaw_deg: f64,
    pitch_deg: f64,
    roll_deg: f64,
) -> Iso3 {
    let r = rotation_from_ypr(
        yaw_deg.to_radians(),
        pitch_deg.to_radians(),
        roll_deg.to_radians(),
    );
    iso_from_matrix(position_m, enu_from_ned() * r * frd_from_camera())
}

/// Pose of a rig (x right, y forward, z up) in the site from position and yaw/pitch/roll in
/// degrees, same convention as [`site_from_camera_ypr`]; all zero = the site's axes.
pub fn site_from_rig_ypr(
    position_m: Vector3<f64>,
    yaw_deg: f64,
    pitch_deg: f64,
    roll_deg: f64,
) -> Iso3 {
    let r = rotation_from_ypr(
        yaw_deg.to_radians(),
        pitch_deg.to_radians(),
        roll_deg.to_radians(),
    );
    let m = enu_from_ned();
    iso_from_matrix(position_m, m * r * m)
}

/// `(yaw_deg, pitch_deg, roll_deg)` of a camera pose, inverse of [`site_from_camera_ypr`].
pub fn ypr_deg_from_site_from_camera(site_from_camera: &Iso3) -> (f64, f64, f64) {
    let r_site = site_from_camera.rotation.to_rotation_matrix().into_inner();
    let r = enu_from_ned() * r_site * frd_from_camera().transpose();
    let (y, p, r) = ypr_from_rotation(&r);
    (y.to_degrees(), p.to_degrees(), r.to_degrees())
}

/// Camera pose at `position` whose optical axis points at `target`, image x horizontal
/// (to the right), image y pointing downwards. Looking straight up or down, image up is
/// north. For the simulator and tests.
pub fn look_at(position: Vector3<f64>, target: Vector3<f64>) -> Result<Iso3, TransformError> {
    let d = target - position;
    let norm = d.norm();
    if norm <= 1e-12 * (1.0 + position.norm()) {
        return Err(TransformError::TargetAtPosition {
            position: position.into(),
            target: target.into(),
        });
    }
    let forward = d / norm;
    let mut right = forward.cross(&Vector3::z());
    if right.norm() < 1e-9 {
        // Vertical axis: choose east as image right (image up = north when looking down).
        right = Vector3::x();
        right -= forward * forward.dot(&right);
    }
    let right = right.normalize();
    let down = forward.cross(&right);
    let r = Matrix3::from_columns(&[right, down, forward]);
    Ok(iso_from_matrix(position, r))
}

/// A pose as position + yaw/pitch/roll in degrees, the form site.toml and calibration
/// files use (convention in the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct YprPose {
    /// Position `[x, y, z]` in metres in the parent frame (site ENU or rig).
    pub position_m: [f64; 3],
    /// Compass heading, degrees clockwise from the parent's +y (north).
    pub yaw_deg: f64,
    /// Elevation of the optical axis, degrees, positive up.
    pub pitch_deg: f64,
    /// Roll about the optical axis, degrees, positive clockwise seen from behind.
    pub roll_deg: f64,
}

impl YprPose {
    /// `parent_from_camera` of a camera with this pose.
    pub fn parent_from_camera(&self) -> Iso3 {
        site_from_camera_ypr(
            Vector3::from(self.position_m),
            self.yaw_deg,
            self.pitch_deg,
            self.roll_deg,
        )
    }

    /// `parent_from_rig` of a rig with this pose.
    pub fn parent_from_rig(&self) -> Iso3 {
        site_from_rig_ypr(
            Vector3::from(self.position_m),
            self.yaw_deg,
            self.pitch_deg,
            self.roll_deg,
        )
    }

    /// The pose of a camera given as `parent_from_camera`.
    pub fn from_parent_from_camera(parent_from_camera: &Iso3) -> Self {
        let (yaw_deg, pitch_deg, roll_deg) = ypr_deg_from_site_from_camera(parent_from_camera);
        Self {
            position_m: parent_from_camera.translation.vector.into(),
            yaw_deg,
            pitch_deg,
            roll_deg,
        }
    }
}

/// Rig chain `site ← rig ← camera`.
pub fn site_from_camera_via_rig(site_from_rig: &Iso3, rig_from_camera: &Iso3) -> Iso3 {
    site_from_rig * rig_from_camera
}

/// Pose from OpenCV's `rvec` (axis-angle, radians) and `tvec` (as from solvePnP /
/// calibrateCamera: `camera_from_object`).
pub fn iso_from_rvec_tvec(rvec: &Vector3<f64>, tvec: &Vector3<f64>) -> Iso3 {
    Iso3::from_parts(
        Translation3::from(*tvec),
        UnitQuaternion::from_scaled_axis(*rvec),
    )
}

/// OpenCV's `(rvec, tvec)` of a pose.
pub fn rvec_tvec_from_iso(iso: &Iso3) -> (Vector3<f64>, Vector3<f64>) {
    (iso.rotation.scaled_axis(), iso.translation.vector)
}

/// Left Jacobian of SO(3) at `phi` (axis-angle): `exp(phi + δ) ≈ exp(J_l(phi)·δ)·exp(phi)`.
/// Multiplying a Jacobian w.r.t. the left rotation tangent by it gives the Jacobian
/// w.r.t. the rvec itself.
pub fn so3_left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = skew(phi);
    if theta2 < 1e-10 {
        return Matrix3::identity() + k * 0.5 + k * k / 6.0;
    }
    let theta = theta2.sqrt();
    let a = (1.0 - theta.cos()) / theta2;
    let b = (theta - theta.sin()) / (theta2 * theta);
    Matrix3::identity() + k * a + k * k * b
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn assert_vec_close(a: Vector3<f64>, b: Vector3<f64>, tol: f64) {
        assert!((a - b).norm() <= tol, "{a:?} vs {b:?}");
    }

    #[test]
    fn ypr_zero_looks_north_level() {
        let pose = site_from_camera_ypr(Vector3::new(1.0, 2.0, 3.0), 0.0, 0.0, 0.0);
        let r = pose.rotation;
        assert_vec_close(r * Vector3::z(), Vector3::y(), 1e-12); // forward = north
        assert_vec_close(r * Vector3::x(), Vector3::x(), 1e-12); // right = east
        assert_vec_close(r * Vector3::y(), -Vector3::z(), 1e-12); // down = down
        assert_vec_close(pose.translation.vector, Vector3::new(1.0, 2.0, 3.0), 0.0);
    }

    #[test]
    fn ypr_signs() {
        let east = site_from_camera_ypr(Vector3::zeros(), 90.0, 0.0, 0.0);
        assert_vec_close(east.rotation * Vector3::z(), Vector3::x(), 1e-12);
        let up = site_from_camera_ypr(Vector3::zeros(), 0.0, 30.0, 0.0);
        let f = up.rotation * Vector3::z();
        assert!((f.z - 0.5).abs() < 1e-12 && f.y > 0.0, "{f:?}");
        let rolled = site_from_camera_ypr(Vector3::zeros(), 0.0, 0.0, 10.0);
        // Right side down: image right points below the horizon.
        assert!((rolled.rotation * Vector3::x()).z < 0.0);
        let rig = site_from_rig_ypr(Vector3::zeros(), 0.0, 0.0, 0.0);
        assert_vec_close(
            rig.rotation * Vector3::new(1.0, 2.0, 3.0),
            Vector3::new(1.0, 2.0, 3.0),
            1e-12,
        );
    }

    #[test]
    fn eq_2_5_is_rz_ry_rx() {
        let (a, b, g) = (0.3, -0.7, 1.1);
        let expected = Rotation3::from_axis_angle(&Vector3::z_axis(), a)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), b)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), g);
        assert!((rotation_from_ypr(a, b, g) - expected.matrix()).norm() < 1e-14);
    }

    #[test]
    fn rig_chain_composes_camera_ypr() {
        // A level camera on a rig: the camera has the rig's yaw/pitch/roll.
        let site_from_rig = site_from_rig_ypr(Vector3::new(5.0, 6.0, 7.0), 40.0, -10.0, 3.0);
        let rig_from_camera = site_from_camera_ypr(Vector3::new(0.1, 0.0, 0.2), 0.0, 0.0, 0.0);
        let chain = site_from_camera_via_rig(&site_from_rig, &rig_from_camera);
        let position = (site_from_rig * nalgebra::Point3::new(0.1, 0.0, 0.2)).coords;
        let direct = site_from_camera_ypr(position, 40.0, -10.0, 3.0);
        assert!((chain.to_homogeneous() - direct.to_homogeneous()).norm() < 1e-12);
    }

    #[test]
    fn look_at_points_the_axis() {
        let pos = Vector3::new(0.0, 0.0, 6.0);
        let target = Vector3::new(20.0, 15.0, 0.0);
        let pose = look_at(pos, target).unwrap();
        let f = pose.rotation * Vector3::z();
        assert_vec_close(f, (target - pos).normalize(), 1e-12);
        assert!(
            (pose.rotation * Vector3::x()).z.abs() < 1e-12,
            "image x is horizontal"
        );
        assert!(
            (pose.rotation * Vector3::y()).z < 0.0,
            "image y points down"
        );
        let down = look_at(pos, Vector3::zeros()).unwrap();
        assert_vec_close(down.rotation * Vector3::z(), -Vector3::z(), 1e-12);
        assert!(look_at(pos, pos).is_err());
    }

    proptest! {
        #[test]
        fn ypr_round_trip(yaw in -179.0f64..179.0, pitch in -89.0f64..89.0, roll in -179.0f64..179.0) {
            let pose = site_from_camera_ypr(Vector3::new(1.0, -2.0, 3.0), yaw, pitch, roll);
            let back = YprPose::from_parent_from_camera(&pose);
            prop_assert!((back.yaw_deg - yaw).abs() < 1e-9);
            prop_assert!((back.pitch_deg - pitch).abs() < 1e-9);
            prop_assert!((back.roll_deg - roll).abs() < 1e-9);
            let again = back.parent_from_camera();
            prop_assert!((again.to_homogeneous() - pose.to_homogeneous()).norm() < 1e-12);
        }

        #[test]
        fn left_jacobian_matches_exp(px in -2.0f64..2.0, py in -2.0f64..2.0, pz in -2.0f64..2.0,
                                     dx in -1.0f64..1.0, dy in -1.0f64..1.0, dz in -1.0f64..1.0) {
            let phi = Vector3::new(px, py, pz);
            let delta = Vector3::new(dx, dy, dz) * 1e-6;
            let lhs = UnitQuaternion::from_scaled_axis(phi + delta);
            let rhs = UnitQuaternion::from_scaled_axis(so3_left_jacobian(&phi) * delta)
                * UnitQuaternion::from_scaled_axis(phi);
            prop_assert!(lhs.angle_to(&rhs) < 1e-11);
        }
    }
}
