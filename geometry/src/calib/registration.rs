//! RGB↔IR registration of two cameras on one box (S1 §2.3): the paper's per-axis scale
//! (Eq. 7) and offset (Eq. 8–9), its parallax error model (Eq. 6), and a homography over all
//! corners (normalised DLT + LM), each with residuals in RGB pixels.
//!
//! Convention: `ir = scale * rgb + offset` per axis (S1 scales the visible image to the IR one,
//! then offsets); [`Registration::rgb_from_ir`] maps IR pixels onto the RGB image.

use super::homography::{apply, homography_refined};
use super::{CalibError, Pattern};
use nalgebra::{Matrix3, Point2};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A saved registration (the `[registration]` table written by `edge calibrate register`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Registration {
    /// RGB image width the registration was made for, px.
    pub rgb_width: u32,
    /// RGB image height, px.
    pub rgb_height: u32,
    /// IR image width, px.
    pub ir_width: u32,
    /// IR image height, px.
    pub ir_height: u32,
    /// S1 Eq. 7 along x: IR px per RGB px.
    pub scale_x: f64,
    /// S1 Eq. 7 along y: IR px per RGB px.
    pub scale_y: f64,
    /// S1 Eq. 8: `X_diff`, IR px (`ir_x = scale_x * rgb_x + offset_x_px`).
    pub offset_x_px: f64,
    /// S1 Eq. 9: `Y_diff`, IR px.
    pub offset_y_px: f64,
    /// Homography RGB ← IR, row-major, `h[2][2] = 1`.
    pub rgb_from_ir_h: [[f64; 3]; 3],
    /// RMS of the scale/offset model over the calibration corners, RGB px.
    pub rms_scale_offset_px: f64,
    /// RMS of the homography over the calibration corners, RGB px.
    pub rms_homography_px: f64,
}

/// File shape: `[registration]` table.
#[derive(Debug, Serialize, Deserialize)]
struct RegistrationFile {
    registration: Registration,
}

/// Why a registration file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RegistrationError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    /// The file is not valid TOML with a `[registration]` table of the expected fields.
    #[error("{path} is not a registration file: {source}")]
    Parse {
        path: String,
        source: toml::de::Error,
    },
    /// The homography is singular or not finite.
    #[error("{path}: registration homography is singular or not finite")]
    Singular { path: String },
}

impl Registration {
    /// S1's model alone (Eq. 7–9, `ir = scale * rgb + offset` per axis), with the equivalent
    /// homography; residual fields are 0 (no calibration data behind it).
    pub fn from_scale_offset(
        sizes: RegistrationSizes,
        scale: [f64; 2],
        offset_px: [f64; 2],
    ) -> Result<Self, CalibError> {
        if !(scale[0].is_finite() && scale[1].is_finite()) || scale[0] == 0.0 || scale[1] == 0.0 {
            return Err(CalibError::Degenerate {
                what: "registration scale must be finite and non-zero",
            });
        }
        let (sx, sy) = (scale[0], scale[1]);
        Ok(Self {
            rgb_width: sizes.rgb_width,
            rgb_height: sizes.rgb_height,
            ir_width: sizes.ir_width,
            ir_height: sizes.ir_height,
            scale_x: sx,
            scale_y: sy,
            offset_x_px: offset_px[0],
            offset_y_px: offset_px[1],
            rgb_from_ir_h: [
                [1.0 / sx, 0.0, -offset_px[0] / sx],
                [0.0, 1.0 / sy, -offset_px[1] / sy],
                [0.0, 0.0, 1.0],
            ],
            rms_scale_offset_px: 0.0,
            rms_homography_px: 0.0,
        })
    }

    /// Loads a file holding a `[registration]` table.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, RegistrationError> {
        let path_s = path.as_ref().display().to_string();
        let text =
            std::fs::read_to_string(path.as_ref()).map_err(|source| RegistrationError::Read {
                path: path_s.clone(),
                source,
            })?;
        Self::from_toml_str(&text, &path_s)
    }

    /// Parses TOML text holding a `[registration]` table (`origin` names it in errors).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, RegistrationError> {
        let file: RegistrationFile =
            toml::from_str(text).map_err(|source| RegistrationError::Parse {
                path: origin.to_string(),
                source,
            })?;
        let r = file.registration;
        if r.homography().try_inverse().is_none()
            || !r.rgb_from_ir_h.iter().flatten().all(|v| v.is_finite())
        {
            return Err(RegistrationError::Singular {
                path: origin.to_string(),
            });
        }
        Ok(r)
    }

    /// The `[registration]` table as TOML text.
    pub fn to_toml_string(&self) -> String {
        let file = RegistrationFile {
            registration: self.clone(),
        };
        // Plain numbers and arrays: serialisation cannot fail.
        toml::to_string(&file).unwrap_or_default()
    }

    /// The homography RGB ← IR as a matrix.
    pub fn homography(&self) -> Matrix3<f64> {
        let h = &self.rgb_from_ir_h;
        Matrix3::new(
            h[0][0], h[0][1], h[0][2], h[1][0], h[1][1], h[1][2], h[2][0], h[2][1], h[2][2],
        )
    }

    /// RGB pixel of an IR pixel, through the homography.
    pub fn rgb_from_ir(&self, p: Point2<f64>) -> Point2<f64> {
        apply(&self.homography(), p)
    }

    /// IR pixel of an RGB pixel, through the inverse homography.
    pub fn ir_from_rgb(&self, p: Point2<f64>) -> Point2<f64> {
        match self.homography().try_inverse() {
            Some(inv) => apply(&inv, p),
            None => Point2::new(f64::NAN, f64::NAN),
        }
    }

    /// RGB pixel of an IR pixel by S1's scale and offset (inverse of Eq. 7–9).
    pub fn rgb_from_ir_scale_offset(&self, p: Point2<f64>) -> Point2<f64> {
        Point2::new(
            (p.x - self.offset_x_px) / self.scale_x,
            (p.y - self.offset_y_px) / self.scale_y,
        )
    }
}

/// S1 Eq. 6: registration error in px of an object at `target_distance_m` when the two
/// cameras (baseline `baseline_m`) are aligned for `optimal_distance_m`; `focal_px` is f / l_pix.
pub fn parallax_error_px(
    focal_px: f64,
    baseline_m: f64,
    target_distance_m: f64,
    optimal_distance_m: f64,
) -> f64 {
    focal_px * baseline_m * (1.0 / target_distance_m - 1.0 / optimal_distance_m)
}

/// A registration with its per-corner residuals.
#[derive(Debug, Clone, PartialEq)]
pub struct RegistrationCalibration {
    /// The fitted registration.
    pub registration: Registration,
    /// Per corner error of the homography, RGB px.
    pub residuals_homography_px: Vec<f64>,
    /// Per corner error of the scale/offset model, RGB px.
    pub residuals_scale_offset_px: Vec<f64>,
}

/// Image sizes of the two cameras, px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegistrationSizes {
    pub rgb_width: u32,
    pub rgb_height: u32,
    pub ir_width: u32,
    pub ir_height: u32,
}

/// Fits the registration from simultaneous corner sets (OpenCV order, `pattern` sized).
pub fn calibrate_registration(
    rgb_views: &[Vec<Point2<f64>>],
    ir_views: &[Vec<Point2<f64>>],
    pattern: Pattern,
    sizes: RegistrationSizes,
) -> Result<RegistrationCalibration, CalibError> {
    if rgb_views.len() != ir_views.len() || rgb_views.is_empty() {
        return Err(CalibError::TooFewViews {
            needed: 1,
            got: rgb_views.len().min(ir_views.len()),
        });
    }
    let n = pattern.count();
    for (a, b) in rgb_views.iter().zip(ir_views) {
        if a.len() != n || b.len() != n {
            return Err(CalibError::TooFewPoints {
                needed: n,
                got: a.len().min(b.len()),
            });
        }
    }
    // Eq. 7 over every pair of consecutive corners: along rows for x, down columns for y
    // (consecutive corners in a row barely differ in y, so y uses the column neighbour).
    // Ratio of summed differences, which is robust to small single differences.
    let (mut ir_dx, mut rgb_dx, mut ir_dy, mut rgb_dy) = (0.0, 0.0, 0.0, 0.0);
    for (rgb, ir) in rgb_views.iter().zip(ir_views) {
        for r in 0..pattern.rows {
            for c in 0..pattern.cols {
                let i = r * pattern.cols + c;
                if c > 0 {
                    let s = (rgb[i].x - rgb[i - 1].x).signum();
                    ir_dx += s * (ir[i].x - ir[i - 1].x);
                    rgb_dx += s * (rgb[i].x - rgb[i - 1].x);
                }
                if r > 0 {
                    let j = i - pattern.cols;
                    let s = (rgb[i].y - rgb[j].y).signum();
                    ir_dy += s * (ir[i].y - ir[j].y);
                    rgb_dy += s * (rgb[i].y - rgb[j].y);
                }
            }
        }
    }
    if rgb_dx.abs() < 1e-9 || rgb_dy.abs() < 1e-9 {
        return Err(CalibError::Degenerate {
            what: "board spans no pixels along an axis",
        });
    }
    let (scale_x, scale_y) = (ir_dx / rgb_dx, ir_dy / rgb_dy);
    // Eq. 8-9 after scaling, averaged over all corners.
    let (mut ox, mut oy, mut count) = (0.0, 0.0, 0.0);
    for (rgb, ir) in rgb_views.iter().zip(ir_views) {
        for (p, q) in rgb.iter().zip(ir) {
            ox += q.x - scale_x * p.x;
            oy += q.y - scale_y * p.y;
            count += 1.0;
        }
    }
    let (offset_x_px, offset_y_px) = (ox / count, oy / count);
    let rgb_all: Vec<Point2<f64>> = rgb_views.iter().flatten().copied().collect();
    let ir_all: Vec<Point2<f64>> = ir_views.iter().flatten().copied().collect();
    let (h, rms_homography_px) = homography_refined(&ir_all, &rgb_all)?;
    let mut registration = Registration {
        rgb_width: sizes.rgb_width,
        rgb_height: sizes.rgb_height,
        ir_width: sizes.ir_width,
        ir_height: sizes.ir_height,
        scale_x,
        scale_y,
        offset_x_px,
        offset_y_px,
        rgb_from_ir_h: [
            [h[(0, 0)], h[(0, 1)], h[(0, 2)]],
            [h[(1, 0)], h[(1, 1)], h[(1, 2)]],
            [h[(2, 0)], h[(2, 1)], h[(2, 2)]],
        ],
        rms_scale_offset_px: 0.0,
        rms_homography_px,
    };
    let residuals_homography_px: Vec<f64> = ir_all
        .iter()
        .zip(&rgb_all)
        .map(|(q, p)| (registration.rgb_from_ir(*q) - p).norm())
        .collect();
    let residuals_scale_offset_px: Vec<f64> = ir_all
        .iter()
        .zip(&rgb_all)
        .map(|(q, p)| (registration.rgb_from_ir_scale_offset(*q) - p).norm())
        .collect();
    registration.rms_scale_offset_px =
        (residuals_scale_offset_px.iter().map(|r| r * r).sum::<f64>() / count).sqrt();
    Ok(RegistrationCalibration {
        registration,
        residuals_homography_px,
        residuals_scale_offset_px,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::intrinsics::iso_from_rvec_tvec;
    use crate::calib::intrinsics::tests::{synthetic_views, test_poses};
    use crate::{Camera, Distortion, Intrinsics, Iso3};
    use nalgebra::Vector3;

    fn pinhole(width: u32, height: u32, f: f64) -> Camera {
        Camera {
            width,
            height,
            k: Intrinsics {
                fx: f,
                fy: f,
                cx: f64::from(width) / 2.0,
                cy: f64::from(height) / 2.0,
            },
            dist: Distortion::default(),
        }
    }

    #[test]
    fn scale_offset_and_homography_from_synthetic_pairs() {
        let rgb = pinhole(640, 480, 530.0);
        let ir = pinhole(384, 288, 300.0);
        // Parallel cameras, 5 cm baseline: far boards register almost exactly (Eq. 6).
        let ir_from_rgb = iso_from_rvec_tvec(&Vector3::zeros(), &Vector3::new(0.0, -0.05, 0.0));
        let poses: Vec<Iso3> = test_poses()
            .iter()
            .map(|p| Iso3::from_parts((p.translation.vector * 20.0).into(), p.rotation))
            .collect();
        let rgb_views: Vec<Vec<Point2<f64>>> = synthetic_views(&rgb, &poses, 0.0)
            .into_iter()
            .map(|v| v.image)
            .collect();
        let ir_poses: Vec<Iso3> = poses.iter().map(|p| ir_from_rgb * p).collect();
        let ir_views: Vec<Vec<Point2<f64>>> = synthetic_views(&ir, &ir_poses, 0.1)
            .into_iter()
            .map(|v| v.image)
            .collect();
        let sizes = RegistrationSizes {
            rgb_width: 640,
            rgb_height: 480,
            ir_width: 384,
            ir_height: 288,
        };
        let cal =
            calibrate_registration(&rgb_views, &ir_views, Pattern { cols: 9, rows: 6 }, sizes)
                .unwrap();
        let r = &cal.registration;
        assert!((r.scale_x - 300.0 / 530.0).abs() < 2e-3, "{r:?}");
        assert!((r.scale_y - 300.0 / 530.0).abs() < 2e-3, "{r:?}");
        // Offset: ir = s*(rgb - c_rgb) + c_ir + parallax.
        assert!(
            (r.offset_x_px - (192.0 - 320.0 * 300.0 / 530.0)).abs() < 1.0,
            "{r:?}"
        );
        assert!(
            r.rms_homography_px < 1.0 && r.rms_scale_offset_px < 1.5,
            "{r:?}"
        );
        // Round trip through the file.
        let back = Registration::from_toml_str(&r.to_toml_string(), "test").unwrap();
        assert_eq!(&back, r);
        let p = Point2::new(100.0, 80.0);
        let q = back.ir_from_rgb(back.rgb_from_ir(p));
        assert!((q - p).norm() < 1e-9);
    }

    #[test]
    fn parallax_error_vanishes_at_the_optimal_distance() {
        assert_eq!(parallax_error_px(500.0, 0.05, 10.0, 10.0), 0.0);
        assert!((parallax_error_px(500.0, 0.05, 5.0, 10.0) - 2.5).abs() < 1e-12);
    }

    #[test]
    fn scale_offset_constructor_agrees_with_its_homography() {
        let sizes = RegistrationSizes {
            rgb_width: 1920,
            rgb_height: 1080,
            ir_width: 640,
            ir_height: 512,
        };
        let r = Registration::from_scale_offset(sizes, [0.5, 0.4], [-160.0, 30.0]).unwrap();
        let ir = Point2::new(100.0, 200.0);
        let a = r.rgb_from_ir(ir);
        let b = r.rgb_from_ir_scale_offset(ir);
        assert!((a - b).norm() < 1e-9, "{a} {b}");
        assert!((a - Point2::new(520.0, 425.0)).norm() < 1e-9, "{a}");
        assert!(Registration::from_scale_offset(sizes, [0.0, 1.0], [0.0, 0.0]).is_err());
    }

    #[test]
    fn rejects_unknown_fields() {
        let text = "[registration]\nbogus = 1\n";
        assert!(Registration::from_toml_str(text, "t").is_err());
    }
}
