//! Geometric stages on the box: undistortion of RGB frames with the shared
//! [`geometry::undistort::UndistortMap`], undistortion of heat-spot geometry found on raw IR
//! frames ([`HeatSpotUndistort`]: only the points, not the image), IR→RGB registration (a homography `rgb_from_ir`,
//! which covers S1's scale + offset model as a special case) and the fused RGB+IR overlay.
//!
//! The registration is [`geometry::calib::Registration`], exactly the file
//! `edge calibrate register --out` writes (`[registration]` table, plus `[quality]` which is
//! ignored here); [`RegistrationStage`] precomputes its inverse for per-frame use.

use std::path::Path;

use geometry::nalgebra::{Matrix3, Point2, Vector3};
use geometry::resample::composed::RawFrame;
use geometry::undistort::{
    new_camera_matrix, remap_f32, remap_rgb8, remap_rgb8_threads, undistort_points, UndistortError,
    UndistortLens, UndistortMap,
};
use geometry::{Camera, Intrinsics};
use protocol::CameraCalibration;

use crate::thermal::{HeatSpotPx, IrView};

/// Errors of the geometric stages.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The undistortion map could not be built or applied.
    #[error("undistortion: {source}")]
    Undistort {
        #[from]
        source: UndistortError,
    },
    /// The registration file (written by `edge calibrate register`) could not be loaded.
    #[error("registration: {source}")]
    Registration {
        source: Box<geometry::calib::RegistrationError>,
    },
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

/// Undistortion of one RGB camera's frames (OpenCV `alpha`): the lens (raw ↔ undistorted)
/// that composed maps sample raw frames through, and the full-frame map (bilinear), used
/// only on demand (detectors that need the whole undistorted image, overlays, recordings).
#[derive(Debug, Clone)]
pub struct UndistortStage {
    map: UndistortMap,
    lens: UndistortLens,
    /// Intrinsics of the undistorted image (what detections are expressed in).
    pub new_k: geometry::Intrinsics,
    /// Threads of the remap (`[devices.edge] remap_threads`).
    threads: usize,
}

impl UndistortStage {
    /// Builds the map for `camera`; `alpha` 0 = no black borders, 1 = keep all pixels.
    pub fn new(camera: &Camera, alpha: f64) -> Result<Self, StageError> {
        let size = (camera.width, camera.height);
        let (new_k, _roi) = new_camera_matrix(camera, alpha, size);
        let map = UndistortMap::new(camera, &new_k, size)?;
        Ok(Self {
            map,
            lens: UndistortLens::new(*camera, new_k),
            new_k,
            threads: 1,
        })
    }

    /// Undistorts on `threads` threads (the geometry crate's persistent pool; 1 = the
    /// calling thread alone, the default). The result is the same bit for bit.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// The raw ↔ undistorted relation (undistorted image of the same size as the raw frame).
    pub fn lens(&self) -> &UndistortLens {
        &self.lens
    }

    /// Size `(w, h)` of the frames this stage takes (the calibration's) and gives.
    pub fn size(&self) -> (u32, u32) {
        self.map.src_size()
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
        if self.threads > 1 {
            remap_rgb8_threads(&self.map, src.as_raw(), dst, self.threads)?;
        } else {
            remap_rgb8(&self.map, src.as_raw(), dst)?;
        }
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

/// A raw (distorted) RGB frame as detectors sample it through composed maps: the pixels with
/// their box reductions (made at most once per frame, shared by every map) and the lens to
/// the undistorted image the reports are in (same size as the raw frame).
#[derive(Debug)]
pub struct RawRgb<'a> {
    /// The raw pixels and their reductions.
    pub frame: RawFrame<'a>,
    /// Raw ↔ undistorted.
    pub lens: &'a UndistortLens,
}

impl RawRgb<'_> {
    /// Size `(w, h)` of the undistorted image (and of the raw frame).
    pub fn size(&self) -> (u32, u32) {
        let raw = self.frame.raw();
        (raw.width, raw.height)
    }
}

/// The calibration a box announces for coordinates it reports in the undistorted image of
/// `new_k`: `calibration`'s size and pose, the intrinsics of `new_k`, no distortion.
pub fn undistorted_calibration(
    calibration: &CameraCalibration,
    new_k: &Intrinsics,
) -> CameraCalibration {
    CameraCalibration {
        fx: new_k.fx,
        fy: new_k.fy,
        cx: new_k.cx,
        cy: new_k.cy,
        distortion: [0.0; 5],
        ..calibration.clone()
    }
}

/// Maps heat-spot geometry found on raw (distorted) IR frames to the undistorted image of a
/// new camera matrix of the same size. Heat spots are found on the raw frame (a remap would
/// blur the temperatures); only the centroid and the box are moved.
///
/// The new matrix keeps every raw pixel (`alpha` = 1): no image is resampled, so black
/// borders cost nothing, while `alpha` = 0 would push spots near the raw corners outside the
/// reported image (a barrel lens's corners undistort outwards).
#[derive(Debug, Clone, PartialEq)]
pub struct HeatSpotUndistort {
    camera: Camera,
    /// Intrinsics of the undistorted image the spots are expressed in.
    pub new_k: Intrinsics,
}

impl HeatSpotUndistort {
    /// Share of the raw image kept by the new camera matrix (OpenCV `alpha`).
    pub const ALPHA: f64 = 1.0;

    /// The stage for the IR `camera` (its calibrated model, with distortion).
    pub fn new(camera: &Camera) -> Self {
        let (new_k, _roi) = new_camera_matrix(camera, Self::ALPHA, (camera.width, camera.height));
        Self {
            camera: *camera,
            new_k,
        }
    }

    /// Size `(w, h)` of the frames the spots come from (the calibration's).
    pub fn size(&self) -> (u32, u32) {
        (self.camera.width, self.camera.height)
    }

    /// `spot` with its centroid and box in undistorted pixels of `new_k` (same convention as
    /// [`HeatSpotPx`]: pixel edges at integers, centres at +0.5). The box is the bounds of the
    /// mapped corners and edge midpoints.
    pub fn apply(&self, spot: &HeatSpotPx) -> HeatSpotPx {
        let [x0, y0, x1, y1] = spot.bbox_px.map(f64::from);
        let (mx, my) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let [cx, cy] = spot.centroid_px.map(f64::from);
        // Edge coordinates → OpenCV pixel-centre coordinates (−0.5) and back (+0.5).
        let raw: Vec<Point2<f64>> = [
            (cx, cy),
            (x0, y0),
            (mx, y0),
            (x1, y0),
            (x1, my),
            (x1, y1),
            (mx, y1),
            (x0, y1),
            (x0, my),
        ]
        .into_iter()
        .map(|(x, y)| Point2::new(x - 0.5, y - 0.5))
        .collect();
        let mut ideal = Vec::with_capacity(raw.len());
        undistort_points(&self.camera, &self.new_k, &raw, &mut ideal);
        let mut bbox = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
        for p in &ideal[1..] {
            let (x, y) = ((p.x + 0.5) as f32, (p.y + 0.5) as f32);
            bbox = [
                bbox[0].min(x),
                bbox[1].min(y),
                bbox[2].max(x),
                bbox[3].max(y),
            ];
        }
        HeatSpotPx {
            bbox_px: bbox,
            centroid_px: [(ideal[0].x + 0.5) as f32, (ideal[0].y + 0.5) as f32],
            ..*spot
        }
    }
}

/// IR→RGB registration: the one type, written by `edge calibrate register --out`
/// (`[registration]` + `[quality]` tables) and read with [`Registration::load`].
pub use geometry::calib::Registration;

/// The registration prepared for per-frame use: the homography and its inverse, computed once.
#[derive(Debug, Clone, PartialEq)]
pub struct RegistrationStage {
    /// The calibrated registration (sizes, S1 scale/offset, homography, residuals).
    pub registration: Registration,
    rgb_from_ir: Matrix3<f64>,
    ir_from_rgb: Matrix3<f64>,
}

impl RegistrationStage {
    /// Prepares `registration`; fails if its homography is singular.
    pub fn new(registration: Registration) -> Result<Self, StageError> {
        let rgb_from_ir = registration.homography();
        let ir_from_rgb = rgb_from_ir
            .try_inverse()
            .ok_or(StageError::SingularHomography)?;
        Ok(Self {
            registration,
            rgb_from_ir,
            ir_from_rgb,
        })
    }

    /// Reads the file `edge calibrate register --out` writes.
    pub fn load(path: &Path) -> Result<Self, StageError> {
        let registration = Registration::load(path).map_err(|source| StageError::Registration {
            source: Box::new(source),
        })?;
        Self::new(registration)
    }

    /// IR image size `[w, h]` the registration was made for.
    pub fn ir_size(&self) -> [u32; 2] {
        [self.registration.ir_width, self.registration.ir_height]
    }

    /// RGB image size `[w, h]` the registration was made for.
    pub fn rgb_size(&self) -> [u32; 2] {
        [self.registration.rgb_width, self.registration.rgb_height]
    }

    /// RGB pixel of an IR pixel.
    pub fn rgb_from_ir(&self, p: Point2<f64>) -> Point2<f64> {
        apply_h(&self.rgb_from_ir, p)
    }

    /// IR pixel of an RGB pixel.
    pub fn ir_from_rgb(&self, p: Point2<f64>) -> Point2<f64> {
        apply_h(&self.ir_from_rgb, p)
    }

    /// True when RGB pixel `(u, v)` lies inside the IR image once mapped back.
    pub fn rgb_pixel_seen_by_ir(&self, u: f64, v: f64) -> bool {
        let p = self.ir_from_rgb(Point2::new(u, v));
        let [w, h] = self.ir_size();
        p.x >= 0.0
            && p.y >= 0.0
            && p.x <= f64::from(w.saturating_sub(1))
            && p.y <= f64::from(h.saturating_sub(1))
    }

    /// An IR box mapped into RGB pixels (bounding box of the four mapped corners).
    pub fn rgb_box_from_ir(&self, b: [f32; 4]) -> [f32; 4] {
        let corners = [(b[0], b[1]), (b[2], b[1]), (b[0], b[3]), (b[2], b[3])];
        let mut out = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
        for (x, y) in corners {
            let q = self.rgb_from_ir(Point2::new(f64::from(x), f64::from(y)));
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
        let [iw, ih] = self.ir_size();
        let [rw, rh] = self.rgb_size();
        Ok(UndistortMap::from_fn(iw, ih, (rw, rh), |u, v| {
            apply_h(&h, Point2::new(u, v))
        })?)
    }
}

fn apply_h(h: &Matrix3<f64>, p: Point2<f64>) -> Point2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    Point2::new(q.x / q.z, q.y / q.z)
}

/// Resamples an IR field onto the RGB grid, in the field's own scale (°C or relative level; 0
/// outside the IR view).
pub fn register_ir_into(
    map: &UndistortMap,
    field: IrView<'_>,
    out: &mut Vec<f32>,
) -> Result<(), StageError> {
    let (sw, sh) = map.src_size();
    let (fw, fh, values) = match field {
        IrView::Celsius(t) => (t.width, t.height, &t.celsius),
        IrView::Relative(r) => (r.width, r.height, &r.level),
    };
    if (fw, fh) != (sw, sh) {
        return Err(StageError::ImageSize {
            which: "IR",
            actual_w: fw,
            actual_h: fh,
            expected_w: sw,
            expected_h: sh,
        });
    }
    let (w, h) = map.dst_size();
    out.clear();
    out.resize(w as usize * h as usize, 0.0);
    remap_f32(map, values, out)?;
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
    use crate::frame::ThermalImage;

    fn sizes(ir: [u32; 2], rgb: [u32; 2]) -> geometry::calib::RegistrationSizes {
        geometry::calib::RegistrationSizes {
            rgb_width: rgb[0],
            rgb_height: rgb[1],
            ir_width: ir[0],
            ir_height: ir[1],
        }
    }

    /// `rgb = ir * k + t`, written as geometry's `ir = rgb / k - t / k`.
    fn scaled(ir: [u32; 2], rgb: [u32; 2], k: f64, t: [f64; 2]) -> RegistrationStage {
        let reg = Registration::from_scale_offset(
            sizes(ir, rgb),
            [1.0 / k, 1.0 / k],
            [-t[0] / k, -t[1] / k],
        )
        .unwrap();
        RegistrationStage::new(reg).unwrap()
    }

    #[test]
    fn calibrated_registration_file_loads_and_maps_boxes() {
        let reg =
            Registration::from_scale_offset(sizes([64, 48], [640, 480]), [0.1, 0.1], [-0.5, -0.2])
                .unwrap();
        // The file as `edge calibrate register` writes it, with its `[quality]` table.
        let text = format!(
            "{}\n[quality]\nmax_homography_px = 0.1\n",
            reg.to_toml_string()
        );
        let dir = std::env::temp_dir().join(format!("edge-stages-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("reg.toml");
        std::fs::write(&path, text).unwrap();
        let r = RegistrationStage::load(&path).unwrap();
        assert_eq!(r.registration, reg);
        assert_eq!((r.ir_size(), r.rgb_size()), ([64, 48], [640, 480]));
        let p = r.rgb_from_ir(Point2::new(3.0, 4.0));
        assert!(
            (p.x - 35.0).abs() < 1e-9 && (p.y - 42.0).abs() < 1e-9,
            "{p}"
        );
        let q = r.ir_from_rgb(p);
        assert!((q.x - 3.0).abs() < 1e-9 && (q.y - 4.0).abs() < 1e-9);
        let b = r.rgb_box_from_ir([1.0, 1.0, 2.0, 3.0]);
        let want = [15.0, 12.0, 25.0, 32.0];
        assert!(
            b.iter().zip(want).all(|(x, y)| (x - y).abs() < 1e-4),
            "{b:?}"
        );
        assert!(r.rgb_pixel_seen_by_ir(35.0, 42.0) && !r.rgb_pixel_seen_by_ir(1.0, 1.0));
        // The old edge-only format is refused, naming the file.
        std::fs::write(&path, "ir_size = [1, 1]\nrgb_size = [1, 1]\n").unwrap();
        let err = RegistrationStage::load(&path).unwrap_err().to_string();
        assert!(err.contains("reg.toml"), "{err}");
    }

    #[test]
    fn ir_warp_lands_hot_pixel_at_mapped_place() {
        let r = scaled([16, 16], [64, 64], 4.0, [0.0, 0.0]);
        let map = r.ir_to_rgb_map().unwrap();
        let mut celsius = vec![20.0; 256];
        celsius[5 * 16 + 7] = 80.0;
        let field = ThermalImage {
            width: 16,
            height: 16,
            celsius,
        };
        let mut out = Vec::new();
        register_ir_into(&map, IrView::Celsius(&field), &mut out).unwrap();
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
    fn threaded_undistortion_equals_one_thread_on_odd_heights() {
        // 37 and 53 rows are not whole 16-row chunks: the pool's last chunk is partial.
        for (w, h) in [(64u32, 37u32), (50, 53)] {
            let cam = Camera {
                width: w,
                height: h,
                k: geometry::Intrinsics {
                    fx: 40.0,
                    fy: 40.0,
                    cx: w as f64 / 2.0 - 0.5,
                    cy: h as f64 / 2.0 - 0.5,
                },
                dist: geometry::Distortion {
                    k1: -0.25,
                    k2: 0.07,
                    ..Default::default()
                },
            };
            let src = image::RgbImage::from_fn(w, h, |x, y| {
                let v = x
                    .wrapping_mul(2_654_435_761)
                    .wrapping_add(y.wrapping_mul(40_503))
                    >> 3;
                image::Rgb([v as u8, (v >> 8) as u8, (v >> 16) as u8])
            });
            let one = UndistortStage::new(&cam, 0.0).unwrap();
            let reference = one.apply(&src);
            for threads in [2, 3] {
                let many = UndistortStage::new(&cam, 0.0)
                    .unwrap()
                    .with_threads(threads);
                assert_eq!(many.apply(&src), reference, "{w}x{h}, {threads} threads");
            }
        }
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
