//! Camera geometry in one place, on nalgebra, with OpenCV's conventions (pixel centres at
//! integer coordinates, distortion k1 k2 p1 p2 k3, `alpha` for new camera matrices) so that
//! numbers compare one to one with OpenCV's.
//!
//! - [`camera`]: pinhole + Brown–Conrady model, projection, unprojection, Jacobians.
//! - [`transform`]: rigid transforms `a_from_b`, rig chains, yaw/pitch/roll (S2 Eq. 2.5), look-at.
//! - [`geo`]: site ENU ↔ WGS84 through ECEF.
//! - [`undistort`]: new camera matrix with OpenCV's `alpha`, the raw ↔ undistorted lens.
//! - [`resample`]: map building and resampling in one place: remap kernels, area resize
//!   (the detector's letterbox), box reduction, composed raw → undistorted-output maps.
//! - [`triangulate`]: N-view DLT + refinement, ray–ray closest approach, ground-plane intersection.
//! - [`terrain`]: the ground — a plane plus an optional bilinear height grid, exact ray hits.
//! - `calib`: chessboard corners, intrinsics, stereo, RGB↔IR registration, PnP.
//!
//! Frames: site = ENU (x east, y north, z up, metres); camera = OpenCV (x right, y down,
//! z forward). Poses are `Iso3` named `a_from_b`, so `point_in_site = site_from_camera * point_in_camera`.
//!
//! ```
//! use geometry::nalgebra::{Point2, Vector3};
//! use geometry::transform::{look_at, site_from_camera_ypr};
//! use geometry::triangulate::{triangulate, Observation, TriangulateOptions};
//! use geometry::undistort::{new_camera_matrix, remap_rgb8, UndistortMap};
//! use geometry::{Camera, Distortion, Intrinsics};
//!
//! let camera = Camera::new(
//!     1920, 1080,
//!     Intrinsics { fx: 1100.0, fy: 1100.0, cx: 959.5, cy: 539.5 },
//!     Distortion::from_array([-0.29, 0.11, 0.0, 0.0, 0.0]),
//! );
//! // Two poles looking at the site centre; yaw 0 / pitch 0 would look north, level.
//! let a = look_at(Vector3::new(0.0, 0.0, 6.0), Vector3::new(20.0, 15.0, 0.0)).unwrap();
//! let b = site_from_camera_ypr(Vector3::new(40.0, 0.0, 6.0), -53.13, -9.0, 0.0);
//! let point_in_site = Vector3::new(18.0, 14.0, 1.0);
//! let obs: Vec<Observation> = [&a, &b]
//!     .into_iter()
//!     .map(|pose| Observation {
//!         camera: &camera,
//!         site_from_camera: pose,
//!         pixel: camera.project_world(&pose.inverse(), &point_in_site).unwrap(),
//!     })
//!     .collect();
//! let t = triangulate(&obs, &TriangulateOptions::default()).unwrap();
//! assert!((t.point_in_site - point_in_site).norm() < 1e-6);
//!
//! // Undistort frames: build the map once, remap every frame into a reused buffer.
//! let (new_k, _valid_roi) = new_camera_matrix(&camera, 0.0, (1920, 1080));
//! let map = UndistortMap::new(&camera, &new_k, (1920, 1080)).unwrap();
//! let frame = vec![128u8; 1920 * 1080 * 3];
//! let mut undistorted = vec![0u8; frame.len()];
//! remap_rgb8(&map, &frame, &mut undistorted).unwrap();
//! ```

pub mod calib;
pub mod camera;
pub mod geo;
pub mod resample;
pub mod terrain;
pub mod transform;
pub mod triangulate;
pub mod undistort;

pub use camera::{Camera, CameraParams, Distortion, Intrinsics, N_CAMERA_PARAMS};
pub use nalgebra;

/// A rigid transform `a_from_b` (rotation then translation, metres).
pub type Iso3 = nalgebra::Isometry3<f64>;
