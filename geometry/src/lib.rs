//! Camera geometry in one place, on nalgebra, with OpenCV's conventions (pixel centres at
//! integer coordinates, distortion k1 k2 p1 p2 k3, `alpha` for new camera matrices) so that
//! numbers compare one to one with OpenCV's.

pub mod camera;

pub use camera::{Camera, Distortion, Intrinsics};
pub use nalgebra;

/// A rigid transform `a_from_b` (rotation then translation, metres).
pub type Iso3 = nalgebra::Isometry3<f64>;
