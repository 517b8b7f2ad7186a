//! The camera-box pipeline as a library, so the `edge` binary, the simulator and the tests
//! all run the same code.
//!
//! - [`frame`]: the frame types every stage takes.
//! - [`sources`]: frame sources (V4L2, image files, MCAP replay, simulator, I2C thermal array).
//! - [`thermal`]: infrared decoding (16-bit radiometric, FLIR JPEG, 8-bit palette) and heat spots.
//! - [`masks`]: vegetation and sky masks, GVI and SOI (S0 Eq. 9–11).
//! - [`detect`]: YOLO through ONNX Runtime: model input layout, decoding, NMS, class map
//!   (the resampling is `geometry::resample`).
//! - [`tiling`]: tiled (SAHI-style) inference: tile geometry and the merging detector wrapper.
//! - [`stages`]: undistortion (the lens, raw frames for composed maps, the full frame on
//!   demand) and IR→RGB registration with the shared camera model.
//! - [`runtime`]: the run loop, bounded queues, on-disk report buffer, uplink, health.
//! - `*_cmd`: the CLI subcommands' arguments and bodies (main.rs only dispatches).

pub mod appearance;
pub mod calibrate_cmd;
pub mod detect;
pub mod detect_cmd;
pub mod frame;
pub mod masks;
pub mod pipeline;
pub mod privacy;
pub mod progress;
pub mod run_cmd;
pub mod runtime;
pub mod self_check_cmd;
pub mod service;
pub mod sources;
pub mod stages;
pub mod thermal;
pub mod tiling;
