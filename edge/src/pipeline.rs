//! The per-frame vision pipeline: one [`Frame`] in, the content of a protocol
//! `FrameReport` out (detections, heat spots, mask statistics), quantised for the wire.
//!
//! The run loop and the simulator both call it:
//!
//! ```no_run
//! use edge::pipeline::{Pipeline, PipelineConfig};
//! # fn demo(frame: &edge::frame::Frame, detector: Box<dyn edge::detect::ObjectDetector>) {
//! let mut pipeline = Pipeline::new(PipelineConfig::default()).with_detector(detector);
//! let report = pipeline.report(frame, 7).unwrap();   // protocol::FrameReport, seq 7
//! # }
//! ```
//!
//! RGB frames go through optional undistortion, the detector (if any) and the masks; IR
//! frames (°C, 16-bit raw, 8-bit grey or palette) through the heat-spot stage.

use std::time::Instant;

use protocol::{CameraKind, Detection, FrameReport, HeatSpot, MaskStats, QBox, QPoint};
use serde::{Deserialize, Serialize};

use crate::detect::{DetectError, ObjectDetector, PixelDetection};
use crate::frame::{Frame, FrameData, ThermalImage};
use crate::masks::{mask_fractions_with, MaskFractions, MaskScratch, SkyParams};
use crate::stages::UndistortStage;
use crate::thermal::{
    find_heat_spots_with, relative_from_gray, relative_from_rgb, thermal_from_gray16, HeatParams,
    HeatScratch, HeatSpotPx, LinearRadiometry,
};

/// Errors of the pipeline.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The detector failed on this frame.
    #[error("detector failed: {source}")]
    Detect {
        #[from]
        source: DetectError,
    },
    /// The frame's pixels do not fit its camera (e.g. 16-bit data from the RGB camera).
    #[error("{camera:?} frame carries {data} pixels, which this pipeline cannot process")]
    UnsupportedFrame {
        camera: CameraKind,
        data: &'static str,
    },
}

/// Pipeline settings (all with documented defaults; the detector is injected separately).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Heat-spot parameters (S1 §2.4.1).
    #[serde(default)]
    pub heat: HeatParams,
    /// Sky colour thresholds for the SOI.
    #[serde(default)]
    pub sky: SkyParams,
    /// Raw → °C of 16-bit IR frames.
    #[serde(default)]
    pub ir_linear: LinearRadiometry,
    /// Skip the masks (saves a pass over the RGB frame).
    #[serde(default)]
    pub disable_masks: bool,
}

/// Milliseconds per stage for the last frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StageTimings {
    pub undistort_ms: f64,
    pub detect_ms: f64,
    pub masks_ms: f64,
    pub heat_ms: f64,
}

/// What one frame produced, in pixels and quantised.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameContent {
    /// Detections in pixels of the (undistorted) image, site classes.
    pub detections_px: Vec<PixelDetection>,
    /// Heat spots in IR pixels.
    pub heat_spots_px: Vec<HeatSpotPx>,
    /// GVI and SOI (RGB frames; zero for IR).
    pub masks: MaskFractions,
    /// Wire form of `detections_px`.
    pub detections: Vec<Detection>,
    /// Wire form of `heat_spots_px`.
    pub heat_spots: Vec<HeatSpot>,
    /// Wire form of `masks`.
    pub mask: MaskStats,
    /// Image size `[w, h]` the boxes are normalised by.
    pub image_size: [u32; 2],
    /// Time per stage.
    pub timings: StageTimings,
}

/// The vision pipeline of one box. Cheap to build; keeps its scratch buffers between frames.
pub struct Pipeline {
    config: PipelineConfig,
    detector: Option<Box<dyn ObjectDetector>>,
    undistort_rgb: Option<UndistortStage>,
    heat_scratch: HeatScratch,
    mask_scratch: MaskScratch,
    /// Frames whose detector call failed (the frame still reports heat/masks).
    detector_failures: u64,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("config", &self.config)
            .field("has_detector", &self.detector.is_some())
            .field("undistort_rgb", &self.undistort_rgb.is_some())
            .field("detector_failures", &self.detector_failures)
            .finish()
    }
}

impl Pipeline {
    /// A pipeline without detector (heat spots and masks only).
    pub fn new(config: PipelineConfig) -> Self {
        Self {
            config,
            detector: None,
            undistort_rgb: None,
            heat_scratch: HeatScratch::default(),
            mask_scratch: MaskScratch::default(),
            detector_failures: 0,
        }
    }

    /// Adds the object detector (ONNX Runtime on the box, ground truth in the simulator).
    pub fn with_detector(mut self, detector: Box<dyn ObjectDetector>) -> Self {
        self.detector = Some(detector);
        self
    }

    /// Undistorts RGB frames before detection (boxes then are in undistorted pixels, as
    /// the protocol wants).
    pub fn with_rgb_undistort(mut self, stage: UndistortStage) -> Self {
        self.undistort_rgb = Some(stage);
        self
    }

    /// Site class names indexed by `Detection::class` (for `Hello`); empty without detector.
    pub fn site_classes(&self) -> Vec<String> {
        self.detector
            .as_ref()
            .map(|d| d.site_classes())
            .unwrap_or_default()
    }

    /// Frames on which the detector failed so far.
    pub fn detector_failures(&self) -> u64 {
        self.detector_failures
    }

    /// Runs the stages that fit the frame. A detector error is returned (the caller counts
    /// it and moves on to the next frame).
    pub fn process(&mut self, frame: &Frame) -> Result<FrameContent, PipelineError> {
        match (&frame.data, frame.camera) {
            (FrameData::Rgb(img), CameraKind::Rgb) => self.process_rgb(img),
            (FrameData::Rgb(img), CameraKind::Ir) => {
                Ok(self.process_ir(&relative_from_rgb(img), false))
            }
            (FrameData::Gray8(img), _) => Ok(self.process_ir(&relative_from_gray(img), false)),
            (FrameData::Gray16(raw), CameraKind::Ir) => {
                Ok(self.process_ir(&thermal_from_gray16(raw, self.config.ir_linear), true))
            }
            (FrameData::Thermal(t), CameraKind::Ir) => Ok(self.process_ir(t, true)),
            (FrameData::Gray16(_), CameraKind::Rgb) => Err(PipelineError::UnsupportedFrame {
                camera: frame.camera,
                data: "16-bit grey",
            }),
            (FrameData::Thermal(_), CameraKind::Rgb) => Err(PipelineError::UnsupportedFrame {
                camera: frame.camera,
                data: "thermal",
            }),
        }
    }

    /// [`Pipeline::process`] wrapped into a `FrameReport` with sequence number `seq`.
    pub fn report(&mut self, frame: &Frame, seq: u32) -> Result<FrameReport, PipelineError> {
        let c = self.process(frame)?;
        Ok(FrameReport {
            seq,
            camera: frame.camera,
            capture_time_us: frame.capture_time_us,
            detections: c.detections,
            heat_spots: c.heat_spots,
            mask: c.mask,
            site_from_rig: frame.site_from_rig,
        })
    }

    /// Detection and masks on one RGB image.
    pub fn process_rgb(&mut self, img: &image::RgbImage) -> Result<FrameContent, PipelineError> {
        let mut timings = StageTimings::default();
        let t0 = Instant::now();
        let undistorted;
        let img = match &mut self.undistort_rgb {
            Some(stage) => {
                undistorted = stage.apply(img);
                &undistorted
            }
            None => img,
        };
        let t1 = Instant::now();
        timings.undistort_ms = ms(t0, t1);
        let detections_px = match &mut self.detector {
            Some(d) => match d.detect(img) {
                Ok(v) => v,
                Err(e) => {
                    self.detector_failures += 1;
                    return Err(e.into());
                }
            },
            None => Vec::new(),
        };
        let t2 = Instant::now();
        timings.detect_ms = ms(t1, t2);
        let masks = if self.config.disable_masks {
            MaskFractions::default()
        } else {
            mask_fractions_with(img, &self.config.sky, &mut self.mask_scratch)
        };
        timings.masks_ms = ms(t2, Instant::now());
        let (w, h) = img.dimensions();
        Ok(FrameContent {
            detections: detections_px
                .iter()
                .map(|d| quantise_detection(d, w, h))
                .collect(),
            detections_px,
            heat_spots_px: Vec::new(),
            heat_spots: Vec::new(),
            mask: quantise_masks(&masks),
            masks,
            image_size: [w, h],
            timings,
        })
    }

    /// Heat spots on one temperature field (°C when `radiometric`, else relative 0–255).
    pub fn process_ir(&mut self, field: &ThermalImage, radiometric: bool) -> FrameContent {
        let t0 = Instant::now();
        let spots = find_heat_spots_with(
            field,
            radiometric,
            &self.config.heat,
            &mut self.heat_scratch,
        );
        let timings = StageTimings {
            heat_ms: ms(t0, Instant::now()),
            ..StageTimings::default()
        };
        let (w, h) = (field.width, field.height);
        FrameContent {
            heat_spots: spots
                .iter()
                .map(|s| quantise_heat_spot(s, w, h, radiometric))
                .collect(),
            heat_spots_px: spots,
            image_size: [w, h],
            timings,
            ..FrameContent::default()
        }
    }
}

fn ms(a: Instant, b: Instant) -> f64 {
    (b - a).as_secs_f64() * 1e3
}

/// Normalises a pixel coordinate to 0..=65535 over `extent` pixels.
pub fn quantise_coord(v_px: f32, extent: u32) -> u16 {
    if extent == 0 {
        return 0;
    }
    (v_px / extent as f32 * 65535.0).round().clamp(0.0, 65535.0) as u16
}

/// Pixel box → normalised wire box.
pub fn quantise_box(b: [f32; 4], width: u32, height: u32) -> QBox {
    QBox([
        quantise_coord(b[0], width),
        quantise_coord(b[1], height),
        quantise_coord(b[2], width),
        quantise_coord(b[3], height),
    ])
}

/// Wire box → pixel box (inverse of [`quantise_box`] up to 1/65535 of the image).
pub fn dequantise_box(b: QBox, width: u32, height: u32) -> [f32; 4] {
    let f = |v: u16, e: u32| v as f32 / 65535.0 * e as f32;
    [
        f(b.0[0], width),
        f(b.0[1], height),
        f(b.0[2], width),
        f(b.0[3], height),
    ]
}

/// Pixel detection → wire detection (score 0–255).
pub fn quantise_detection(d: &PixelDetection, width: u32, height: u32) -> Detection {
    Detection {
        class: d.class,
        score: (d.score * 255.0).round().clamp(0.0, 255.0) as u8,
        bbox: quantise_box(d.bbox_px, width, height),
    }
}

/// °C → centi-°C, saturating at the i16 range.
pub fn centi_c(temperature_c: f32) -> i16 {
    (temperature_c * 100.0)
        .round()
        .clamp(i16::MIN as f32, i16::MAX as f32) as i16
}

/// Pixel heat spot → wire heat spot. Relative (non-radiometric) values are sent ×100 too.
pub fn quantise_heat_spot(s: &HeatSpotPx, width: u32, height: u32, _radiometric: bool) -> HeatSpot {
    HeatSpot {
        bbox: quantise_box(s.bbox_px, width, height),
        centroid: QPoint([
            quantise_coord(s.centroid_px[0], width),
            quantise_coord(s.centroid_px[1], height),
        ]),
        peak_centi_c: centi_c(s.peak_c),
        mean_centi_c: centi_c(s.mean_c),
    }
}

/// Mask fractions → ×10000 integers.
pub fn quantise_masks(m: &MaskFractions) -> MaskStats {
    let q = |v: f32| (v * 10000.0).round().clamp(0.0, 10000.0) as u16;
    MaskStats {
        gvi_e4: q(m.gvi),
        soi_e4: q(m.soi),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A fixed detector for tests: always returns the same boxes.
    struct Fixed(Vec<PixelDetection>);

    impl ObjectDetector for Fixed {
        fn detect(&mut self, _image: &image::RgbImage) -> Result<Vec<PixelDetection>, DetectError> {
            Ok(self.0.clone())
        }
        fn site_classes(&self) -> Vec<String> {
            vec!["worker".into()]
        }
    }

    fn frame(camera: CameraKind, data: FrameData) -> Frame {
        Frame::new(camera, 1_000, 3, data)
    }

    #[test]
    fn rgb_frame_gives_quantised_detections_and_masks() {
        let det = PixelDetection {
            class: 0,
            score: 0.5,
            bbox_px: [0.0, 50.0, 100.0, 100.0],
        };
        let mut p =
            Pipeline::new(PipelineConfig::default()).with_detector(Box::new(Fixed(vec![det])));
        assert_eq!(p.site_classes(), vec!["worker".to_string()]);
        let img = image::RgbImage::from_pixel(100, 100, image::Rgb([60, 140, 50]));
        let r = p
            .report(&frame(CameraKind::Rgb, FrameData::Rgb(img)), 9)
            .unwrap();
        assert_eq!(r.seq, 9);
        assert_eq!(r.capture_time_us, 1_000);
        assert_eq!(
            r.detections,
            vec![Detection {
                class: 0,
                score: 128,
                bbox: QBox([0, 32768, 65535, 65535])
            }]
        );
        assert_eq!(
            r.mask,
            MaskStats {
                gvi_e4: 10000,
                soi_e4: 0
            }
        );
        assert!(r.heat_spots.is_empty());
    }

    #[test]
    fn thermal_frame_gives_heat_spot_in_centi_c() {
        let (w, h) = (64u32, 64u32);
        let celsius = (0..w * h)
            .map(|i| {
                if (10..20).contains(&(i % w)) && (10..20).contains(&(i / w)) {
                    70.0
                } else {
                    20.0
                }
            })
            .collect();
        let t = ThermalImage {
            width: w,
            height: h,
            celsius,
        };
        let mut p = Pipeline::new(PipelineConfig::default());
        let r = p
            .report(&frame(CameraKind::Ir, FrameData::Thermal(t)), 1)
            .unwrap();
        assert_eq!(r.heat_spots.len(), 1);
        assert_eq!(r.heat_spots[0].peak_centi_c, 7000);
        assert_eq!(r.heat_spots[0].centroid, QPoint([15360, 15360]));
        assert!(r.detections.is_empty());
    }

    #[test]
    fn rgb_camera_with_thermal_pixels_is_an_error() {
        let t = ThermalImage {
            width: 1,
            height: 1,
            celsius: vec![0.0],
        };
        let mut p = Pipeline::new(PipelineConfig::default());
        assert!(matches!(
            p.process(&frame(CameraKind::Rgb, FrameData::Thermal(t))),
            Err(PipelineError::UnsupportedFrame { .. })
        ));
    }

    proptest! {
        #[test]
        fn box_quantisation_roundtrips(x0 in 0f32..1920.0, y0 in 0f32..1080.0, x1 in 0f32..1920.0, y1 in 0f32..1080.0) {
            let q = quantise_box([x0, y0, x1, y1], 1920, 1080);
            let b = dequantise_box(q, 1920, 1080);
            for (got, want) in b.iter().zip([x0, y0, x1, y1]) {
                prop_assert!((got - want).abs() <= 1920.0 / 65535.0);
            }
        }

        #[test]
        fn centi_c_saturates(t in -1000f32..1000.0) {
            let c = centi_c(t);
            if t.abs() < 327.0 {
                prop_assert!((c as f32 / 100.0 - t).abs() <= 0.006);
            } else if t.abs() > 327.7 {
                prop_assert!(c == i16::MAX || c == i16::MIN);
            }
        }
    }
}
