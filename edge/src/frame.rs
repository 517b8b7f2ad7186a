//! Frames as they travel from sources through the stages.

use protocol::{CameraKind, PoseF32};

/// 16-bit grey image (raw radiometric IR counts).
pub type Gray16Image = image::ImageBuffer<image::Luma<u16>, Vec<u16>>;

/// A temperature image in °C, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct ThermalImage {
    pub width: u32,
    pub height: u32,
    pub celsius: Vec<f32>,
}

/// Pixels of one frame, in the encoding the source delivered.
#[derive(Debug, Clone)]
pub enum FrameData {
    /// Colour, 8 bits per channel.
    Rgb(image::RgbImage),
    /// Grey or palette-free 8-bit IR (S1: value proportional to temperature).
    Gray8(image::GrayImage),
    /// Raw 16-bit radiometric counts, converted to °C by the source's linear map.
    Gray16(Gray16Image),
    /// Temperatures already in °C (FLIR JPEG, MLX90640, simulator).
    Thermal(ThermalImage),
}

/// One captured frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub camera: CameraKind,
    /// Capture time, UTC microseconds on the box's clock.
    pub capture_time_us: u64,
    /// Per-source frame counter (gaps mean dropped frames).
    pub frame_index: u64,
    pub data: FrameData,
    /// Pose of the rig in the site frame at capture, for a moving unit (copied into the
    /// report); `None` for a fixed box.
    pub site_from_rig: Option<PoseF32>,
}

impl Frame {
    /// A frame of a fixed box (no rig pose).
    pub fn new(
        camera: CameraKind,
        capture_time_us: u64,
        frame_index: u64,
        data: FrameData,
    ) -> Self {
        Self {
            camera,
            capture_time_us,
            frame_index,
            data,
            site_from_rig: None,
        }
    }
}

impl FrameData {
    /// Width and height in pixels.
    pub fn dimensions(&self) -> (u32, u32) {
        match self {
            FrameData::Rgb(img) => img.dimensions(),
            FrameData::Gray8(img) => img.dimensions(),
            FrameData::Gray16(img) => img.dimensions(),
            FrameData::Thermal(t) => (t.width, t.height),
        }
    }

    /// Bytes of pixel data held (for memory accounting).
    pub fn byte_len(&self) -> usize {
        match self {
            FrameData::Rgb(img) => img.as_raw().len(),
            FrameData::Gray8(img) => img.as_raw().len(),
            FrameData::Gray16(img) => img.as_raw().len() * 2,
            FrameData::Thermal(t) => t.celsius.len() * 4,
        }
    }
}
