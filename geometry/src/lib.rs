//! Camera geometry in one place, on nalgebra, with OpenCV's conventions (pixel centres at
//! integer coordinates, distortion k1 k2 p1 p2 k3, `alpha` for new camera matrices) so that
//! numbers compare one to one with OpenCV's.
//!
//! - [`camera`]: pinhole + Brown–Conrady model, projection, unprojection, Jacobians.
//! - [`transform`]: rigid transforms `a_from_b`, rig chains, yaw/pitch/roll (S2 Eq. 2.5), look-at.
//! - [`geo`]: site ENU ↔ WGS84 through ECEF.
//! - [`undistort`]: new camera matrix with OpenCV's `alpha`, precomputed maps, bilinear remap.
//! - [`triangulate`]: N-view DLT + refinement, ray–ray closest approach, ground-plane intersection.

pub mod calib;
pub mod camera;
pub mod geo;
pub mod transform;
pub mod triangulate;
pub mod undistort;

pub use camera::{Camera, CameraParams, Distortion, Intrinsics, N_CAMERA_PARAMS};
pub use nalgebra;

/// A rigid transform `a_from_b` (rotation then translation, metres).
pub type Iso3 = nalgebra::Isometry3<f64>;
