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
//! frames (°C, 16-bit raw, 8-bit grey or palette) through the heat-spot stage, whose
//! centroids and boxes are then optionally mapped to the undistorted IR image
//! ([`HeatSpotUndistort`]). A frame whose size is not its camera's calibrated size (known
//! from an undistortion stage or [`Pipeline::with_frame_size`]) is an error, never passed
//! through: its coordinates would be read in the wrong image.

use std::time::Instant;

use protocol::{Appearance, CameraKind, Detection, FrameReport, HeatSpot, MaskStats, QBox, QPoint};
use serde::{Deserialize, Serialize};

use crate::detect::{DetectError, ObjectDetector, PixelDetection};
use crate::frame::{Frame, FrameData};
use crate::masks::{
    mask_fractions_with, raw_mask_fractions_with, MaskError, MaskFractions, MaskScratch,
    RawMaskScratch, SkyParams,
};
use crate::stages::{HeatSpotUndistort, RawRgb, StageError, UndistortStage};
use crate::thermal::{
    find_heat_spots_with, relative_from_gray, relative_from_rgb, HeatParams, HeatScratch,
    HeatSpotPx, IrView, SpotLevel, ThermalError, Y16Semantics,
};
use crate::tiling::TileRect;
use geometry::nalgebra::Point2;
use geometry::resample::composed::{ComposedMap, RawFrame, Reductions};
use geometry::resample::coverage::Coverage;
use geometry::resample::{ResampleError, RgbRef};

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
    /// The undistortion of the frame failed (full frame on demand, or the reduced masks image).
    #[error("undistortion: {source}")]
    Undistort {
        #[from]
        source: StageError,
    },
    /// Sampling the raw frame through a composed map failed.
    #[error("resampling the raw frame: {source}")]
    Resample {
        #[from]
        source: ResampleError,
    },
    /// The masks could not be taken on the raw frame.
    #[error("masks: {source}")]
    Masks {
        #[from]
        source: MaskError,
    },
    /// A 16-bit IR frame could not be read as temperatures (no or wrong Y16 semantics).
    #[error("IR frame: {source}")]
    Thermal {
        #[from]
        source: ThermalError,
    },
    /// The frame is not the size its camera is calibrated for.
    #[error(
        "{camera:?} frame is {}x{} pixels but the {camera:?} calibration is {}x{}",
        frame[0], frame[1], calibration[0], calibration[1]
    )]
    FrameSize {
        camera: CameraKind,
        /// `[w, h]` of the frame.
        frame: [u32; 2],
        /// `[w, h]` of the calibration.
        calibration: [u32; 2],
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
    /// What the values of 16-bit IR frames mean; `None`: such a frame is an error (raw
    /// counts are not temperatures, and no meaning is assumed).
    #[serde(default)]
    pub ir_y16: Option<Y16Semantics>,
    /// Skip the masks (saves a pass over the RGB frame).
    #[serde(default)]
    pub disable_masks: bool,
    /// Masks on the raw frame through its coverage ([`mask_coverage`]: one pass over the raw
    /// pixels, within 0.5 pp of the full-frame masks on the photographs tried) instead of on
    /// the full undistorted frame (the reference, the default). Opt-in (review of frame31);
    /// with the opt-in sky gap (`SkyParams::gap_px`) a synthetic conductor-crossed sky reads
    /// within 0.5 pp of its true sky fraction on the raw grid; at 1080p they cost more than
    /// the full-frame masks alone (`edge/VISION.md`), so they pay only with the composed input.
    #[serde(default)]
    pub raw_masks: bool,
}

/// Width of the reduced undistorted image of [`mask_map`] (an alternative measured and not
/// used: its masks miss the 0.5 pp bar on native photographs, `edge/VISION.md`).
pub const MASK_WIDTH_PX: u32 = 480;

/// Milliseconds per stage for the last frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StageTimings {
    /// Full-frame undistortion (only when the detector needs the undistorted image).
    pub undistort_ms: f64,
    /// Detection, including its model input sampled from the raw frame.
    pub detect_ms: f64,
    /// Masks, including their reduced undistorted image.
    pub masks_ms: f64,
    /// Heat spots.
    pub heat_ms: f64,
    /// Appearance descriptors of the detections.
    #[serde(default)]
    pub appearance_ms: f64,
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
    /// One appearance descriptor per detection (RGB frames; empty for IR), see
    /// [`crate::appearance`].
    pub appearance: Vec<Appearance>,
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
    undistort_ir: Option<HeatSpotUndistort>,
    /// Calibrated `(w, h)` of the RGB and IR cameras, when known.
    rgb_size: Option<(u32, u32)>,
    ir_size: Option<(u32, u32)>,
    heat_scratch: HeatScratch,
    mask_scratch: MaskScratch,
    /// Box reductions of the current raw RGB frame, shared by the composed maps.
    reductions: Reductions,
    /// The undistorted full frame, made only for detectors that need it.
    undistorted: image::RgbImage,
    /// How the raw frame covers the undistorted frame: the masks are taken through it.
    mask_coverage: Option<Coverage>,
    /// Buffers of the masks taken on the raw frame.
    raw_mask_scratch: RawMaskScratch,
    /// Frames whose detector call failed (the frame still reports heat/masks).
    detector_failures: u64,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("config", &self.config)
            .field("has_detector", &self.detector.is_some())
            .field("undistort_rgb", &self.undistort_rgb.is_some())
            .field("undistort_ir", &self.undistort_ir.is_some())
            .field("rgb_size", &self.rgb_size)
            .field("ir_size", &self.ir_size)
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
            undistort_ir: None,
            rgb_size: None,
            ir_size: None,
            heat_scratch: HeatScratch::default(),
            mask_scratch: MaskScratch::default(),
            reductions: Reductions::default(),
            undistorted: image::RgbImage::new(0, 0),
            mask_coverage: None,
            raw_mask_scratch: RawMaskScratch::default(),
            detector_failures: 0,
        }
    }

    /// Adds the object detector (ONNX Runtime on the box, ground truth in the simulator).
    pub fn with_detector(mut self, detector: Box<dyn ObjectDetector>) -> Self {
        self.detector = Some(detector);
        self.prepare_detector();
        self
    }

    /// With both a detector and the RGB undistortion stage: the detector builds its composed
    /// map of the whole frame now ([`ObjectDetector::prepare_raw`]), not inside the first
    /// frame's budget. A failure is logged; the frame path then builds it (and reports it).
    fn prepare_detector(&mut self) {
        let (Some(d), Some(stage)) = (&mut self.detector, &self.undistort_rgb) else {
            return;
        };
        let (width, height) = stage.size();
        let region = TileRect {
            x: 0,
            y: 0,
            width,
            height,
        };
        let t = Instant::now();
        match d.prepare_raw(stage.lens(), (width, height), region) {
            Ok(()) => tracing::info!(
                ms = ms(t, Instant::now()),
                "detector input maps built at pipeline start"
            ),
            Err(e) => tracing::warn!(error = %e, "detector input maps not built at start"),
        }
    }

    /// Undistorts RGB frames before detection (boxes then are in undistorted pixels, as
    /// the protocol wants); RGB frames must then be the stage's size. Detectors that can
    /// (`ObjectDetector::detect_raw`) sample the raw frame straight into their model input,
    /// and the masks are taken on the raw frame through its coverage ([`mask_coverage`]); the
    /// full frame is undistorted only when something needs it.
    pub fn with_rgb_undistort(mut self, stage: UndistortStage) -> Self {
        self.rgb_size = Some(stage.size());
        self.mask_coverage = if !self.config.raw_masks || self.config.disable_masks {
            None
        } else {
            match mask_coverage(&stage) {
                Ok(c) => Some(c),
                Err(e) => {
                    tracing::warn!(error = %e, "no mask coverage: masks on the full undistorted frame");
                    None
                }
            }
        };
        self.undistort_rgb = Some(stage);
        self.prepare_detector();
        self
    }

    /// Maps heat spots found on raw IR frames to the undistorted IR image of the stage's
    /// new camera matrix (centroids and boxes then are in undistorted pixels, as the
    /// protocol wants); IR frames must then be the stage's size.
    pub fn with_ir_undistort(mut self, stage: HeatSpotUndistort) -> Self {
        self.ir_size = Some(stage.size());
        self.undistort_ir = Some(stage);
        self
    }

    /// Frames of `camera` must be `(w, h)` pixels, its calibrated size (set by the
    /// undistortion stages; use this for a camera without distortion).
    pub fn with_frame_size(mut self, camera: CameraKind, size: (u32, u32)) -> Self {
        match camera {
            CameraKind::Rgb => self.rgb_size = Some(size),
            CameraKind::Ir => self.ir_size = Some(size),
        }
        self
    }

    /// An error when a frame of `camera` of `(w, h)` pixels is not its calibrated size.
    fn check_size(&self, camera: CameraKind, w: u32, h: u32) -> Result<(), PipelineError> {
        let expected = match camera {
            CameraKind::Rgb => self.rgb_size,
            CameraKind::Ir => self.ir_size,
        };
        match expected {
            Some((cw, ch)) if (cw, ch) != (w, h) => Err(PipelineError::FrameSize {
                camera,
                frame: [w, h],
                calibration: [cw, ch],
            }),
            _ => Ok(()),
        }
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
                self.process_ir(IrView::Relative(&relative_from_rgb(img)))
            }
            (FrameData::Gray8(img), CameraKind::Ir) => {
                self.process_ir(IrView::Relative(&relative_from_gray(img)))
            }
            // A monochrome visible camera: the detector's input, never heat.
            (FrameData::Gray8(img), CameraKind::Rgb) => {
                let rgb = image::DynamicImage::ImageLuma8(img.clone()).into_rgb8();
                self.process_rgb(&rgb)
            }
            (FrameData::Gray16(raw), CameraKind::Ir) => {
                let y16 = self.config.ir_y16.ok_or(ThermalError::Y16Unconfigured)?;
                self.process_ir(IrView::Celsius(&y16.to_celsius(raw)?))
            }
            (FrameData::Thermal(t), CameraKind::Ir) => self.process_ir(IrView::Celsius(t)),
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
    pub fn report(&mut self, frame: &Frame, seq: u64) -> Result<FrameReport, PipelineError> {
        let c = self.process(frame)?;
        Ok(FrameReport {
            seq,
            camera: frame.camera,
            capture_time_us: frame.capture_time_us,
            detections: c.detections,
            heat_spots: c.heat_spots,
            mask: c.mask,
            site_from_rig: frame.site_from_rig,
            appearance: c.appearance,
        })
    }

    /// Detection and masks on one RGB image (an error if it is not the calibrated size).
    pub fn process_rgb(&mut self, img: &image::RgbImage) -> Result<FrameContent, PipelineError> {
        self.check_size(CameraKind::Rgb, img.width(), img.height())?;
        let (w, h) = img.dimensions();
        let (detections_px, masks, mut timings) = if self.undistort_rgb.is_some() {
            self.rgb_from_raw(img)?
        } else {
            self.rgb_plain(img)?
        };
        // Appearance from the undistorted box: through the lens on the raw frame.
        let t = Instant::now();
        let appearance = detections_px
            .iter()
            .map(|d| match &self.undistort_rgb {
                Some(stage) => crate::appearance::describe_raw(img, stage.lens(), d.bbox_px),
                None => crate::appearance::describe_image(img, d.bbox_px),
            })
            .collect();
        timings.appearance_ms = ms(t, Instant::now());
        Ok(FrameContent {
            appearance,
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

    /// A camera without undistortion: detector and masks on the frame itself.
    fn rgb_plain(
        &mut self,
        img: &image::RgbImage,
    ) -> Result<(Vec<PixelDetection>, MaskFractions, StageTimings), PipelineError> {
        let mut timings = StageTimings::default();
        let t1 = Instant::now();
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
        Ok((detections_px, masks, timings))
    }

    /// A raw frame of an undistorted camera: the detector samples the raw frame through its
    /// composed maps (or, if it cannot, gets the undistorted full frame, made here); the
    /// masks are taken on the raw frame through [`mask_coverage`].
    fn rgb_from_raw(
        &mut self,
        img: &image::RgbImage,
    ) -> Result<(Vec<PixelDetection>, MaskFractions, StageTimings), PipelineError> {
        let Some(stage) = &self.undistort_rgb else {
            return self.rgb_plain(img);
        };
        let mut timings = StageTimings::default();
        let (w, h) = img.dimensions();
        let mut raw = RawRgb {
            frame: RawFrame::new(RgbRef::new(img.as_raw(), w, h)?, &mut self.reductions),
            lens: stage.lens(),
        };
        let t1 = Instant::now();
        let detections_px = match &mut self.detector {
            Some(d) => {
                let region = TileRect {
                    x: 0,
                    y: 0,
                    width: w,
                    height: h,
                };
                let result = match d.detect_raw(&mut raw, region) {
                    Some(r) => r,
                    None => {
                        let t = Instant::now();
                        stage.apply_into(img, &mut self.undistorted)?;
                        timings.undistort_ms = ms(t, Instant::now());
                        d.detect(&self.undistorted)
                    }
                };
                match result {
                    Ok(v) => v,
                    Err(e) => {
                        self.detector_failures += 1;
                        return Err(e.into());
                    }
                }
            }
            None => Vec::new(),
        };
        let t2 = Instant::now();
        timings.detect_ms = ms(t1, t2) - timings.undistort_ms;
        let masks = if self.config.disable_masks {
            MaskFractions::default()
        } else if let Some(coverage) = &self.mask_coverage {
            raw_mask_fractions_with(
                RgbRef::new(img.as_raw(), w, h)?,
                coverage,
                &self.config.sky,
                &mut self.raw_mask_scratch,
            )?
        } else {
            // Asked for (or no coverage could be built): the masks on the full undistorted frame.
            if timings.undistort_ms == 0.0 {
                stage.apply_into(img, &mut self.undistorted)?;
            }
            mask_fractions_with(&self.undistorted, &self.config.sky, &mut self.mask_scratch)
        };
        timings.masks_ms = ms(t2, Instant::now());
        Ok((detections_px, masks, timings))
    }

    /// Heat spots on one IR field (°C or relative 0–255), in undistorted pixels when the
    /// pipeline has an IR undistortion stage; an error if the field is not the calibrated size.
    pub fn process_ir(&mut self, field: IrView<'_>) -> Result<FrameContent, PipelineError> {
        let (w, h) = match field {
            IrView::Celsius(t) => (t.width, t.height),
            IrView::Relative(r) => (r.width, r.height),
        };
        self.check_size(CameraKind::Ir, w, h)?;
        let t0 = Instant::now();
        let mut spots = find_heat_spots_with(field, &self.config.heat, &mut self.heat_scratch);
        if let Some(stage) = &self.undistort_ir {
            for s in &mut spots {
                *s = stage.apply(s);
            }
        }
        let timings = StageTimings {
            heat_ms: ms(t0, Instant::now()),
            ..StageTimings::default()
        };
        Ok(FrameContent {
            heat_spots: spots.iter().map(|s| quantise_heat_spot(s, w, h)).collect(),
            heat_spots_px: spots,
            image_size: [w, h],
            timings,
            ..FrameContent::default()
        })
    }
}

/// The composed map from raw frames of `stage`'s camera to their undistorted image reduced
/// to about [`MASK_WIDTH_PX`] wide (by an integer factor: 1920×1080 → 480×270), which the
/// masks are computed on.
pub fn mask_map(stage: &UndistortStage) -> Result<ComposedMap, ResampleError> {
    let (w, h) = stage.size();
    let factor = (w / MASK_WIDTH_PX).max(1);
    let (mw, mh) = (w.div_ceil(factor), h.div_ceil(factor));
    let (sx, sy) = (f64::from(w) / f64::from(mw), f64::from(h) / f64::from(mh));
    let lens = *stage.lens();
    ComposedMap::with_factor((w, h), (mw, mh), factor, |u, v| {
        lens.raw_from_undistorted(Point2::new((u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5))
    })
}

/// How raw frames of `stage`'s camera cover their full-resolution undistorted image (what
/// the masks are taken on the raw frame through, [`crate::masks::raw_mask_fractions_with`]).
pub fn mask_coverage(stage: &UndistortStage) -> Result<Coverage, ResampleError> {
    let size = stage.size();
    let lens = *stage.lens();
    Coverage::new(
        size,
        size,
        |u, v| lens.raw_from_undistorted(Point2::new(u, v)),
        |x, y| lens.undistorted_from_raw(Point2::new(x, y)),
    )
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
        .clamp(f32::from(i16::MIN) + 1.0, f32::from(i16::MAX)) as i16
}

/// Sent as a heat spot's peak and mean when the frame has no temperatures (a palette or grey
/// frame): −327.68 °C, below absolute zero, so no reader can take it for a temperature and no
/// over-temperature rule fires on it.
pub use protocol::NO_TEMPERATURE_CENTI_C;

/// Pixel heat spot → wire heat spot. A relative spot (non-radiometric frame) sends
/// [`NO_TEMPERATURE_CENTI_C`], never its 0–255 level, in the °C fields.
pub fn quantise_heat_spot(s: &HeatSpotPx, width: u32, height: u32) -> HeatSpot {
    let (peak_centi_c, mean_centi_c) = match s.level {
        SpotLevel::Celsius { peak_c, mean_c } => (centi_c(peak_c), centi_c(mean_c)),
        SpotLevel::Relative { .. } => (NO_TEMPERATURE_CENTI_C, NO_TEMPERATURE_CENTI_C),
    };
    HeatSpot {
        bbox: quantise_box(s.bbox_px, width, height),
        centroid: QPoint([
            quantise_coord(s.centroid_px[0], width),
            quantise_coord(s.centroid_px[1], height),
        ]),
        peak_centi_c,
        mean_centi_c,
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
    use crate::frame::ThermalImage;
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

    /// The `(raw_size, region)` of each `prepare_raw` call.
    type PrepareCalls = std::sync::Arc<std::sync::Mutex<Vec<((u32, u32), TileRect)>>>;

    /// Records the regions it was asked to prepare.
    struct Preparing(PrepareCalls);

    impl ObjectDetector for Preparing {
        fn detect(&mut self, _image: &image::RgbImage) -> Result<Vec<PixelDetection>, DetectError> {
            Ok(Vec::new())
        }
        fn site_classes(&self) -> Vec<String> {
            vec!["worker".into()]
        }
        fn prepare_raw(
            &mut self,
            _lens: &geometry::undistort::UndistortLens,
            raw_size: (u32, u32),
            region: TileRect,
        ) -> Result<(), DetectError> {
            self.0.lock().expect("lock").push((raw_size, region));
            Ok(())
        }
    }

    #[test]
    fn the_detector_prepares_its_raw_input_when_the_pipeline_is_built() {
        let cam = geometry::Camera {
            width: 64,
            height: 48,
            ..thermal_lens()
        };
        let full = TileRect {
            x: 0,
            y: 0,
            width: 64,
            height: 48,
        };
        // Either order of the two builders: one preparation, of the whole frame.
        for detector_first in [true, false] {
            let calls = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
            let p = Pipeline::new(PipelineConfig::default());
            let stage = UndistortStage::new(&cam, 0.0).unwrap();
            let _p = if detector_first {
                p.with_detector(Box::new(Preparing(calls.clone())))
                    .with_rgb_undistort(stage)
            } else {
                p.with_rgb_undistort(stage)
                    .with_detector(Box::new(Preparing(calls.clone())))
            };
            assert_eq!(*calls.lock().unwrap(), vec![((64, 48), full)]);
        }
        // Without the undistortion stage there is no raw path to prepare.
        let calls = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let _p = Pipeline::new(PipelineConfig::default())
            .with_detector(Box::new(Preparing(calls.clone())));
        assert!(calls.lock().unwrap().is_empty());
    }

    #[test]
    fn a_tiled_detector_prepares_every_tile_and_the_whole_frame() {
        let cam = geometry::Camera {
            width: 64,
            height: 48,
            ..thermal_lens()
        };
        let spec = crate::tiling::TilingSettings {
            cols: 3,
            rows: 2,
            ..Default::default()
        };
        let calls = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let tiled = crate::tiling::TiledDetector::new(Preparing(calls.clone()), spec);
        let _p = Pipeline::new(PipelineConfig::default())
            .with_rgb_undistort(UndistortStage::new(&cam, 0.0).unwrap())
            .with_detector(Box::new(tiled));
        let mut want: Vec<_> = crate::tiling::tiles(64, 48, &spec)
            .into_iter()
            .map(|t| ((64, 48), t))
            .collect();
        want.push((
            (64, 48),
            TileRect {
                x: 0,
                y: 0,
                width: 64,
                height: 48,
            },
        ));
        assert_eq!(want.len(), 7);
        assert_eq!(*calls.lock().unwrap(), want);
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
        // One descriptor per detection: the frame's green in every band.
        assert_eq!(r.appearance.len(), 1);
        let bands = r.appearance[0].bands().unwrap();
        assert!(bands.upper[1] > 0.5 && bands.lower[1] > 0.5, "{bands:?}");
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
    fn palette_frame_spots_never_carry_a_temperature() {
        // An 8-bit frame with a bright square: spots, but no °C on the wire.
        let img = image::GrayImage::from_fn(64, 64, |x, y| {
            image::Luma([if (10..20).contains(&x) && (10..20).contains(&y) {
                255
            } else {
                30
            }])
        });
        let mut p = Pipeline::new(PipelineConfig::default());
        let r = p
            .report(&frame(CameraKind::Ir, FrameData::Gray8(img)), 1)
            .unwrap();
        assert_eq!(r.heat_spots.len(), 1, "{:?}", r.heat_spots);
        assert_eq!(r.heat_spots[0].peak_centi_c, NO_TEMPERATURE_CENTI_C);
        assert_eq!(r.heat_spots[0].mean_centi_c, NO_TEMPERATURE_CENTI_C);
    }

    #[test]
    fn y16_frames_need_their_semantics() {
        let raw = crate::frame::Gray16Image::from_fn(64, 64, |x, y| {
            image::Luma([if (10..20).contains(&x) && (10..20).contains(&y) {
                34315 // 70 °C in centi-kelvin
            } else {
                29315
            }])
        });
        let f = frame(CameraKind::Ir, FrameData::Gray16(raw.clone()));
        let mut p = Pipeline::new(PipelineConfig::default());
        assert!(matches!(
            p.process(&f),
            Err(PipelineError::Thermal {
                source: ThermalError::Y16Unconfigured
            })
        ));
        let mut p = Pipeline::new(PipelineConfig {
            ir_y16: Some(Y16Semantics::CentiKelvin),
            ..PipelineConfig::default()
        });
        let r = p.report(&f, 1).unwrap();
        assert_eq!(r.heat_spots[0].peak_centi_c, 7000);
        // Raw counts of a core (≈ 8000) read as centi-kelvin: an error, not −193 °C.
        let counts = crate::frame::Gray16Image::from_pixel(64, 64, image::Luma([8000]));
        let err = p
            .process(&frame(CameraKind::Ir, FrameData::Gray16(counts)))
            .unwrap_err();
        assert!(err.to_string().contains("cannot be a scene"), "{err}");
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

    /// A 640×512 thermal camera (56° HFOV) behind a k1 = −0.25 lens.
    fn thermal_lens() -> geometry::Camera {
        let fx = 320.0 / 28f64.to_radians().tan();
        geometry::Camera {
            width: 640,
            height: 512,
            k: geometry::Intrinsics {
                fx,
                fy: fx,
                cx: 319.5,
                cy: 255.5,
            },
            dist: geometry::Distortion::from_array([-0.25, 0.08, 0.0, 0.0, 0.0]),
        }
    }

    #[test]
    fn heat_spot_at_a_lens_corner_reports_the_pinhole_projection() {
        use geometry::nalgebra::{Point2, Vector2};
        let cam = thermal_lens();
        // A hot disc whose centre (a 3D point on the ray) falls 45 px from the top-left
        // corner of the raw image, where k1 = −0.25 moves pixels the most: its pinhole
        // projection is ~20 px away from where the raw image shows it.
        let centre_n: Vector2<f64> = cam.undistort_to_normalized(&Point2::new(45.0, 40.0));
        let point_in_camera = geometry::nalgebra::Vector3::new(centre_n.x, centre_n.y, 1.0) * 25.0;
        let radius_n = 6.0 / cam.k.fx;
        // Render the raw frame: 4×4 samples per pixel, each through the lens model.
        let (w, h) = (cam.width, cam.height);
        let mut celsius = Vec::with_capacity((w * h) as usize);
        for v in 0..h {
            for u in 0..w {
                let mut hot = 0;
                for sy in 0..4 {
                    for sx in 0..4 {
                        let p = Point2::new(
                            u as f64 - 0.375 + 0.25 * sx as f64,
                            v as f64 - 0.375 + 0.25 * sy as f64,
                        );
                        if (cam.undistort_to_normalized(&p) - centre_n).norm() < radius_n {
                            hot += 1;
                        }
                    }
                }
                celsius.push(20.0 + 70.0 * hot as f32 / 16.0);
            }
        }
        let field = ThermalImage {
            width: w,
            height: h,
            celsius,
        };
        let stage = HeatSpotUndistort::new(&cam);
        let new_k = stage.new_k;
        let mut raw = Pipeline::new(PipelineConfig::default());
        let mut p = Pipeline::new(PipelineConfig::default()).with_ir_undistort(stage);
        let c = p
            .process(&frame(CameraKind::Ir, FrameData::Thermal(field.clone())))
            .unwrap();
        assert_eq!(c.heat_spots_px.len(), 1, "{:?}", c.heat_spots_px);
        let spot = c.heat_spots_px[0];
        // Pinhole projection through the announced intrinsics (pixel edges at integers).
        let n = point_in_camera.xy() / point_in_camera.z;
        let want = new_k.pixel_from_normalized(&n) + Vector2::new(0.5, 0.5);
        let err =
            (Point2::new(spot.centroid_px[0] as f64, spot.centroid_px[1] as f64) - want).norm();
        assert!(
            err < 0.1,
            "centroid {:?} vs pinhole {want}: {err} px",
            spot.centroid_px
        );
        // Without the stage the raw centroid is far off: the test can fail.
        let r = raw
            .process(&frame(CameraKind::Ir, FrameData::Thermal(field)))
            .unwrap();
        let raw_err = (Point2::new(
            r.heat_spots_px[0].centroid_px[0] as f64,
            r.heat_spots_px[0].centroid_px[1] as f64,
        ) - want)
            .norm();
        assert!(raw_err > 5.0, "raw centroid only {raw_err} px off");
        // The box is the undistorted disc's (the heat stage's box covers the hot regions,
        // which stop within a pixel of the disc's rim).
        let r_px = radius_n * new_k.fx;
        let b = spot.bbox_px.map(f64::from);
        let disc = [want.x - r_px, want.y - r_px, want.x + r_px, want.y + r_px];
        for (i, (got, edge)) in b.iter().zip(disc).enumerate() {
            let outward = if i < 2 { edge - got } else { got - edge };
            assert!(
                (-1.0..3.0).contains(&outward),
                "box {b:?} vs disc {disc:?} (edge {i})"
            );
        }
        // The wire form is normalised by the same image size the intrinsics are for.
        assert_eq!(c.image_size, [640, 512]);
    }

    #[test]
    fn frame_of_another_size_than_its_calibration_is_an_error() {
        let cam = thermal_lens();
        let mut p = Pipeline::new(PipelineConfig::default())
            .with_ir_undistort(HeatSpotUndistort::new(&cam));
        let small = ThermalImage {
            width: 320,
            height: 256,
            celsius: vec![20.0; 320 * 256],
        };
        let err = p
            .process(&frame(CameraKind::Ir, FrameData::Thermal(small)))
            .unwrap_err();
        assert!(matches!(
            err,
            PipelineError::FrameSize {
                camera: CameraKind::Ir,
                frame: [320, 256],
                calibration: [640, 512]
            }
        ));
        let msg = err.to_string();
        assert!(
            msg.contains("Ir") && msg.contains("320x256") && msg.contains("640x512"),
            "{msg}"
        );
        // RGB through its undistortion stage.
        let rgb_cam = geometry::Camera {
            width: 64,
            height: 48,
            ..thermal_lens()
        };
        let mut p = Pipeline::new(PipelineConfig::default())
            .with_rgb_undistort(UndistortStage::new(&rgb_cam, 0.0).unwrap());
        let img = image::RgbImage::new(48, 64);
        let err = p
            .process(&frame(CameraKind::Rgb, FrameData::Rgb(img)))
            .unwrap_err();
        assert!(
            err.to_string().contains("48x64") && err.to_string().contains("64x48"),
            "{err}"
        );
        let ok = image::RgbImage::new(64, 48);
        assert!(p
            .process(&frame(CameraKind::Rgb, FrameData::Rgb(ok)))
            .is_ok());
        // A camera without distortion: the size comes from its calibration.
        let mut p =
            Pipeline::new(PipelineConfig::default()).with_frame_size(CameraKind::Ir, (32, 24));
        let gray = image::GrayImage::new(24, 32);
        assert!(matches!(
            p.process(&frame(CameraKind::Ir, FrameData::Gray8(gray))),
            Err(PipelineError::FrameSize { .. })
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
                // The lowest value is the "no temperature" sentinel, never a reading.
                prop_assert!(c == i16::MAX || c == i16::MIN + 1);
            }
        }
    }
}
