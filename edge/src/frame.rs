//! Frames as they travel from sources through the stages.

use protocol::CameraKind;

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
}
