//! Camera calibration in pure Rust with OpenCV's conventions: chessboard corners, intrinsics
//! (Zhang + Levenberg–Marquardt), stereo extrinsics, RGB↔IR registration (S1 §2.3) and PnP
//! from surveyed ground control points. See `geometry/CALIBRATION.md`.

pub mod corners;
pub mod homography;
pub mod intrinsics;
pub mod lm;
pub mod pnp;
pub mod registration;
pub mod stereo;

pub use corners::{
    corner_subpix, detect_chessboard, CornerError, Corners, DetectOptions, GrayView, Pattern,
};
pub use intrinsics::{
    calibrate_intrinsics, iso_from_rvec_tvec, rvec_tvec_from_iso, IntrinsicsCalibration, PlanarView,
};
pub use pnp::{solve_pnp, PnpSolution};
pub use registration::{
    calibrate_registration, parallax_error_px, Registration, RegistrationCalibration,
    RegistrationError, RegistrationSizes,
};
pub use stereo::{calibrate_stereo, StereoCalibration};

/// Why a calibration solve failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    /// Not enough views to constrain the unknowns.
    #[error("need at least {needed} views, got {got}")]
    TooFewViews { needed: usize, got: usize },
    /// Not enough point correspondences (or mismatched list lengths).
    #[error("need at least {needed} point correspondences, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    /// The data are degenerate for this solve (collinear points, a single view direction, …).
    #[error("degenerate configuration: {what}")]
    Degenerate { what: &'static str },
    /// The optimiser left the model's valid region (e.g. points behind the camera).
    #[error("optimisation diverged: {what}")]
    Diverged { what: &'static str },
}
