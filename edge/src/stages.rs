//! Geometric stages on the box: undistortion of RGB frames with the shared
//! [`geometry::undistort::UndistortMap`], IR→RGB registration (a homography `rgb_from_ir`,
//! which covers S1's scale + offset model as a special case) and the fused RGB+IR overlay.
//!
//! The registration file is TOML:
//!
//! ```toml
//! ir_size = [640, 512]
//! rgb_size = [1920, 1080]
//! # Row-major 3×3 homography from IR pixels to RGB pixels.
//! rgb_from_ir = [[2.8, 0.0, 60.0], [0.0, 2.8, 20.0], [0.0, 0.0, 1.0]]
//! ```

use std::path::Path;

use geometry::nalgebra::{Matrix3, Point2, Vector3};
use geometry::undistort::{new_camera_matrix, remap_f32, remap_rgb8, UndistortError, UndistortMap};
use geometry::Camera;
use serde::{Deserialize, Serialize};

use crate::frame::ThermalImage;

/// Errors of the geometric stages.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The undistortion map could not be built or applied.
    #[error("undistortion: {source}")]
    Undistort {
        #[from]
        source: UndistortError,
    },
    /// The registration file could not be read.
    #[error("cannot read registration file {path}: {source}")]
    ReadRegistration {
        path: String,
        source: std::io::Error,
    },
    /// The registration file is not valid TOML of the expected shape.
    #[error("bad registration file {path}: {message}")]
    ParseRegistration { path: String, message: String },
    /// The homography is singular (cannot map RGB back to IR).
    #[error("registration homography is singular")]
    SingularHomography,
    /// An image does not have the size the stage was built for.
    #[error("{which} image is {actual_w}x{actual_h}, expected {expected_w}x{expected_h}")]
    ImageSize {
        which: &'static str,
        actual_w: u32,
        actual_h: u32,
        expected_w: u32,
        expected_h: u32,
    },
}

/// Undistorts RGB frames of one camera with a precomputed map (bilinear, OpenCV `alpha`).
#[derive(Debug, Clone)]
pub struct UndistortStage {
    map: UndistortMap,
    /// Intrinsics of the undistorted image (what detections are expressed in).
    pub new_k: geometry::Intrinsics,
}

impl UndistortStage {
    /// Builds the map for `camera`; `alpha` 0 = no black borders, 1 = keep all pixels.
    pub fn new(camera: &Camera, alpha: f64) -> Result<Self, StageError> {
        let size = (camera.width, camera.height);
        let (new_k, _roi) = new_camera_matrix(camera, alpha, size);
        let map = UndistortMap::new(camera, &new_k, size)?;
        Ok(Self { map, new_k })
    }

    /// Undistorts into a caller-supplied image of the map's size.
    pub fn apply_into(
        &self,
        src: &image::RgbImage,
        dst: &mut image::RgbImage,
    ) -> Result<(), StageError> {
        let (w, h) = self.map.dst_size();
        if dst.dimensions() != (w, h) {
            *dst = image::RgbImage::new(w, h);
        }
        remap_rgb8(&self.map, src.as_raw(), dst)?;
        Ok(())
    }

    /// Undistorts into a new image; a frame of the wrong size is passed through unchanged
    /// (and counted by the caller as not undistorted).
    pub fn apply(&self, src: &image::RgbImage) -> image::RgbImage {
        let mut dst = image::RgbImage::new(0, 0);
        match self.apply_into(src, &mut dst) {
            Ok(()) => dst,
            Err(_) => src.clone(),
        }
    }
}

/// The registration file's contents.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrationFile {
    /// IR image size `[w, h]`.
    pub ir_size: [u32; 2],
    /// RGB image size `[w, h]`.
    pub rgb_size: [u32; 2],
    /// Row-major homography from IR pixels to RGB pixels.
    pub rgb_from_ir: [[f64; 3]; 3],
}

/// IR→RGB registration: a homography and its inverse.
#[derive(Debug, Clone, PartialEq)]
pub struct Registration {
    pub ir_size: [u32; 2],
    pub rgb_size: [u32; 2],
    rgb_from_ir: Matrix3<f64>,
    ir_from_rgb: Matrix3<f64>,
}

impl Registration {
    /// From a homography `rgb_from_ir`.
    pub fn new(
        ir_size: [u32; 2],
        rgb_size: [u32; 2],
        rgb_from_ir: Matrix3<f64>,
    ) -> Result<Self, StageError> {
        let ir_from_rgb = rgb_from_ir
            .try_inverse()
            .ok_or(StageError::SingularHomography)?;
        Ok(Self {
            ir_size,
            rgb_size,
            rgb_from_ir,
            ir_from_rgb,
        })
    }

    /// S1's model (Eq. 7–9): a scale and an offset, `rgb = ir * scale + offset`.
    pub fn from_scale_offset(
        ir_size: [u32; 2],
        rgb_size: [u32; 2],
        scale: [f64; 2],
        offset_px: [f64; 2],
    ) -> Self {
        let h = Matrix3::new(
            scale[0],
            0.0,
            offset_px[0],
            0.0,
            scale[1],
            offset_px[1],
            0.0,
            0.0,
            1.0,
        );
        let inv = Matrix3::new(
            1.0 / scale[0],
            0.0,
            -offset_px[0] / scale[0],
            0.0,
            1.0 / scale[1],
            -offset_px[1] / scale[1],
            0.0,
            0.0,
            1.0,
        );
        Self {
            ir_size,
            rgb_size,
            rgb_from_ir: h,
            ir_from_rgb: inv,
        }
    }

    /// Parses the TOML registration file text (`path` only names it in errors).
    pub fn from_toml_str(text: &str, path: &str) -> Result<Self, StageError> {
        let f: RegistrationFile =
            toml::from_str(text).map_err(|e| StageError::ParseRegistration {
                path: path.to_string(),
                message: e.to_string(),
            })?;
        let m = f.rgb_from_ir;
        let h = Matrix3::new(
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
        );
        Self::new(f.ir_size, f.rgb_size, h)
    }

    /// Reads a TOML registration file.
    pub fn load(path: &Path) -> Result<Self, StageError> {
        let name = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|source| StageError::ReadRegistration {
                path: name.clone(),
                source,
            })?;
        Self::from_toml_str(&text, &name)
    }

    /// The file form (for writing).
    pub fn to_file(&self) -> RegistrationFile {
        let m = &self.rgb_from_ir;
        RegistrationFile {
            ir_size: self.ir_size,
            rgb_size: self.rgb_size,
            rgb_from_ir: [
                [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
                [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
                [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
            ],
        }
    }

    /// RGB pixel of an IR pixel.
    pub fn rgb_from_ir(&self, p: Point2<f64>) -> Point2<f64> {
        apply_h(&self.rgb_from_ir, p)
    }

    /// IR pixel of an RGB pixel.
    pub fn ir_from_rgb(&self, p: Point2<f64>) -> Point2<f64> {
        apply_h(&self.ir_from_rgb, p)
    }

    /// An IR box mapped into RGB pixels (bounding box of the four mapped corners).
    pub fn rgb_box_from_ir(&self, b: [f32; 4]) -> [f32; 4] {
        let corners = [(b[0], b[1]), (b[2], b[1]), (b[0], b[3]), (b[2], b[3])];
        let mut out = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
        for (x, y) in corners {
            let q = self.rgb_from_ir(Point2::new(x as f64, y as f64));
            out[0] = out[0].min(q.x as f32);
            out[1] = out[1].min(q.y as f32);
            out[2] = out[2].max(q.x as f32);
            out[3] = out[3].max(q.y as f32);
        }
        out
    }

    /// The warp map that resamples IR images onto the RGB pixel grid.
    pub fn ir_to_rgb_map(&self) -> Result<UndistortMap, StageError> {
        let h = self.ir_from_rgb;
        Ok(UndistortMap::from_fn(
            self.ir_size[0],
            self.ir_size[1],
            (self.rgb_size[0], self.rgb_size[1]),
            |u, v| apply_h(&h, Point2::new(u, v)),
        )?)
    }
}

fn apply_h(h: &Matrix3<f64>, p: Point2<f64>) -> Point2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    Point2::new(q.x / q.z, q.y / q.z)
}

/// Resamples an IR temperature field onto the RGB grid (°C; 0 outside the IR view).
pub fn register_ir_into(
    map: &UndistortMap,
    field: &ThermalImage,
    out: &mut Vec<f32>,
) -> Result<(), StageError> {
    let (sw, sh) = map.src_size();
    if (field.width, field.height) != (sw, sh) {
        return Err(StageError::ImageSize {
            which: "IR",
            actual_w: field.width,
            actual_h: field.height,
            expected_w: sw,
            expected_h: sh,
        });
    }
    let (w, h) = map.dst_size();
    out.clear();
    out.resize(w as usize * h as usize, 0.0);
    remap_f32(map, &field.celsius, out)?;
    Ok(())
}

/// An "iron" false-colour palette entry for `t` in 0..=1 (black → purple → red → yellow → white).
pub fn iron_colour(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let stops: [(f32, [f32; 3]); 5] = [
        (0.0, [0.0, 0.0, 0.0]),
        (0.3, [110.0, 0.0, 150.0]),
        (0.6, [230.0, 60.0, 0.0]),
        (0.85, [255.0, 200.0, 0.0]),
        (1.0, [255.0, 255.0, 255.0]),
    ];
    for pair in stops.windows(2) {
        let ((t0, c0), (t1, c1)) = (pair[0], pair[1]);
        if t <= t1 {
            let a = (t - t0) / (t1 - t0);
            return [0, 1, 2].map(|i| (c0[i] + a * (c1[i] - c0[i])).round() as u8);
        }
    }
    [255, 255, 255]
}

/// Blends a registered IR field (on the RGB grid, `valid` where the IR camera sees) onto the
/// RGB image in false colour: `out = (1−a)·rgb + a·iron(t)`, `t` scaled over `[lo, hi]` °C.
pub fn fuse_overlay(
    rgb: &image::RgbImage,
    ir_on_rgb: &[f32],
    valid: impl Fn(usize) -> bool,
    range_c: [f32; 2],
    alpha: f32,
) -> image::RgbImage {
    let mut out = rgb.clone();
    let span = (range_c[1] - range_c[0]).max(1e-6);
    for (i, p) in out.pixels_mut().enumerate() {
        let Some(&t) = ir_on_rgb.get(i) else { break };
        if !valid(i) {
            continue;
        }
        let c = iron_colour((t - range_c[0]) / span);
        for k in 0..3 {
            p[k] = ((1.0 - alpha) * p[k] as f32 + alpha * c[k] as f32).round() as u8;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registration_toml_roundtrip_and_box_mapping() {
        let text = "ir_size = [64, 48]\nrgb_size = [640, 480]\nrgb_from_ir = [[10.0, 0.0, 5.0], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]]\n";
        let r = Registration::from_toml_str(text, "test.toml").unwrap();
        let p = r.rgb_from_ir(Point2::new(3.0, 4.0));
        assert!((p.x - 35.0).abs() < 1e-9 && (p.y - 42.0).abs() < 1e-9);
        let q = r.ir_from_rgb(p);
        assert!((q.x - 3.0).abs() < 1e-9 && (q.y - 4.0).abs() < 1e-9);
        assert_eq!(
            r.rgb_box_from_ir([1.0, 1.0, 2.0, 3.0]),
            [15.0, 12.0, 25.0, 32.0]
        );
        let again =
            Registration::from_toml_str(&toml::to_string(&r.to_file()).unwrap(), "x").unwrap();
        assert_eq!(again, r);
        assert!(Registration::from_toml_str("ir_size = [1, 1]\nbogus = 1\n", "bad.toml").is_err());
        let s = Registration::from_scale_offset([64, 48], [640, 480], [10.0, 10.0], [5.0, 2.0]);
        assert!((s.ir_from_rgb(p).x - 3.0).abs() < 1e-9);
    }

    #[test]
    fn ir_warp_lands_hot_pixel_at_mapped_place() {
        let r = Registration::from_scale_offset([16, 16], [64, 64], [4.0, 4.0], [0.0, 0.0]);
        let map = r.ir_to_rgb_map().unwrap();
        let mut celsius = vec![20.0; 256];
        celsius[5 * 16 + 7] = 80.0;
        let field = ThermalImage {
            width: 16,
            height: 16,
            celsius,
        };
        let mut out = Vec::new();
        register_ir_into(&map, &field, &mut out).unwrap();
        // IR (7, 5) → RGB (28, 20).
        assert!(
            (out[20 * 64 + 28] - 80.0).abs() < 1e-3,
            "{}",
            out[20 * 64 + 28]
        );
        assert!((out[40 * 64 + 40] - 20.0).abs() < 1e-3);
        let rgb = image::RgbImage::from_pixel(64, 64, image::Rgb([0, 0, 255]));
        let fused = fuse_overlay(&rgb, &out, |_| true, [20.0, 80.0], 0.5);
        assert_eq!(fused.get_pixel(28, 20).0, [128, 128, 255]);
        assert_eq!(fused.get_pixel(40, 40).0, [0, 0, 128]);
    }

    #[test]
    fn undistort_identity_without_distortion() {
        let cam = Camera {
            width: 32,
            height: 24,
            k: geometry::Intrinsics {
                fx: 30.0,
                fy: 30.0,
                cx: 15.5,
                cy: 11.5,
            },
            dist: geometry::Distortion::default(),
        };
        let stage = UndistortStage::new(&cam, 0.0).unwrap();
        let img =
            image::RgbImage::from_fn(32, 24, |x, y| image::Rgb([(x * 7) as u8, (y * 9) as u8, 5]));
        let out = stage.apply(&img);
        let mid = out.get_pixel(16, 12).0;
        assert_eq!(mid, img.get_pixel(16, 12).0);
    }
}
