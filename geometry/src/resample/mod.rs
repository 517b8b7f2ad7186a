//! Resampling in one place: map building and every kernel that reads an image at other
//! positions than its own pixels.
//!
//! - [`remap`]: the fixed-point bilinear map ([`remap::UndistortMap`]) and its kernels
//!   (RGB8 in AVX2 / SSE2 / NEON, Gray8, Gray16, f32; 16-row chunks over threads).
//! - [`area`]: PIL-style area-aware resize (triangle filter widening with the downscale)
//!   into bytes or straight into the f32 planes of a letterbox tensor (AVX2 / AVX-512BW).
//! - [`reduce`]: integer box reduction (the area average of `f × f` blocks).
//! - [`composed`]: one map from a raw, distorted frame to any undistorted output (a model's
//!   letterbox, a tile, a reduced image for the masks): box reduction, then one bilinear
//!   remap whose map already holds undistortion and scaling; or a per-pixel tap set
//!   ([`composed::AreaMap`], AVX2) that folds the two-step path exactly.
//! - [`pool`]: persistent helper threads that split one image's rows in short chunks
//!   (the threaded remap).
//! - [`coverage`]: how many undistorted output pixels each raw pixel is the nearest of, so
//!   per-pixel statistics of the undistorted image are taken on the raw frame (the masks).
//!
//! Everything writes into caller-supplied buffers and keeps its scratch between frames: no
//! allocation per frame once the sizes repeat.

pub mod area;
pub mod composed;
pub mod coverage;
pub mod pool;
pub mod reduce;
pub mod remap;

/// Errors of map building and resampling.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResampleError {
    /// A buffer's length does not match the map's image size.
    #[error("{which} buffer has {actual} elements, the map needs {expected} ({width}×{height}×{channels})")]
    BufferSize {
        /// "source" or "destination".
        which: &'static str,
        /// Elements supplied.
        actual: usize,
        /// Elements required.
        expected: usize,
        /// Image width, pixels.
        width: u32,
        /// Image height, pixels.
        height: u32,
        /// Channels per pixel.
        channels: usize,
    },
    /// An environment setting of the resampling kernels has a value it does not know.
    #[error("{name}={value:?} is not a known value; use one of: {accepted}")]
    Setting {
        /// The variable.
        name: &'static str,
        /// Its value as found.
        value: String,
        /// What it accepts.
        accepted: &'static str,
    },
    /// A raw pixel would be the nearest of more output pixels than a coverage cell counts.
    #[error("raw pixel ({x}, {y}) is the nearest of more than 63 output pixels")]
    Coverage {
        /// Column of the raw pixel.
        x: u32,
        /// Row of the raw pixel.
        y: u32,
    },
    /// An image side is zero or too large for the 32-bit map indices.
    #[error("unsupported image size {width}×{height}")]
    ImageSize {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
}

/// A borrowed interleaved RGB8 image: `width × height` pixels, rows packed, R G B per pixel.
#[derive(Debug, Clone, Copy)]
pub struct RgbRef<'a> {
    /// `width * height * 3` bytes.
    pub pixels: &'a [u8],
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
}

impl<'a> RgbRef<'a> {
    /// Wraps `pixels`; an error when its length is not `width * height * 3`.
    pub fn new(pixels: &'a [u8], width: u32, height: u32) -> Result<Self, ResampleError> {
        let expected = width as usize * height as usize * 3;
        if pixels.len() != expected {
            return Err(ResampleError::BufferSize {
                which: "source",
                actual: pixels.len(),
                expected,
                width,
                height,
                channels: 3,
            });
        }
        Ok(Self {
            pixels,
            width,
            height,
        })
    }
}
