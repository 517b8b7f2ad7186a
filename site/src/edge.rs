//! Per-box pipeline settings (`[devices.edge]` in `site.toml`): where each camera's frames
//! come from, how raw infrared counts map to °C, the detector model and class map, the
//! heat-spot parameters, the detector's tiling, and the sizes of the box's queues and on-disk
//! buffer.
//!
//! Every field has a default, so a device without an `edge` table runs with no cameras
//! (`kind = "none"`), no detector, and the default heat parameters.
//!
//! Values are checked as they are read (a zero watchdog, a NaN or > 1 `min_score`, an empty
//! queue, a class map to a class that is not in `classes`, …): the site loader's error names
//! the file and the field path (`devices[0].edge.min_score`), so a box never starts with a
//! setting that would spin, hang or mislabel.
//!
//! ```toml
//! [devices.edge]
//! buffer_dir = "/var/lib/sitevision/buffer"   # un-acked reports survive a reboot here
//! buffer_capacity = 20000                     # reports; the oldest drop when full
//! queue_capacity = 4                          # frames between capture and processing
//! remap_threads = 1                           # threads of the full-frame undistortion
//! health_period_ms = 1000
//! stall_timeout_ms = 3000
//! model = "models/yolox_nano.onnx"
//! classes = ["worker", "excavator", "truck", "crane"]
//! class_map = { person = "worker", truck = "truck" }
//!
//! [devices.edge.rgb]
//! kind = "v4l"
//! device = "/dev/video0"
//! width = 1920
//! height = 1080
//!
//! [devices.edge.ir]
//! kind = "images"
//! path = "testdata/thermal"
//! fps = 2.0
//!
//! [devices.edge.ir_y16]                       # what 16-bit IR values mean; absent: an error
//! kind = "tlinear"                            # or "centi_kelvin", "linear", "planck"
//! resolution_k = 0.01
//!
//! [devices.edge.heat]
//! k = 0.8
//! min_temperature_c = 45.0
//!
//! [devices.edge.tiling]                       # tiled (SAHI-style) inference; absent: none
//! cols = 3
//! rows = 2
//! overlap = 0.2
//! full_frame = true
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Everything one camera box needs beyond its id, key and calibration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default, remote = "Self")]
pub struct EdgeSettings {
    /// Where the visible-light frames come from.
    pub rgb: SourceSettings,
    /// Where the infrared frames come from.
    pub ir: SourceSettings,
    /// Raw 16-bit IR counts → °C by a linear map (kept for older site files; `ir_y16` says
    /// more and wins). Neither given: a 16-bit IR frame is an error, no meaning is assumed.
    pub ir_linear: Option<LinearMap>,
    /// What the values of 16-bit IR frames mean (`[devices.edge.ir_y16]`, see [`Y16Setting`]).
    pub ir_y16: Option<Y16Setting>,
    /// ONNX detector model; `None` runs without object detection.
    pub model: Option<PathBuf>,
    /// Site class names, indexed by `Detection::class` on the wire (sent in `Hello`).
    pub classes: Vec<String>,
    /// Model class name → site class name; model classes not listed are not reported.
    pub class_map: BTreeMap<String, String>,
    /// Minimum detection score reported, 0–1.
    #[serde(deserialize_with = "unit_score")]
    pub min_score: f32,
    /// Heat-spot parameters (S1 §2.4.1).
    pub heat: HeatSettings,
    /// Frames waiting between capture and processing; the oldest drop when full.
    #[serde(deserialize_with = "queue_capacity")]
    pub queue_capacity: usize,
    /// Threads of the full-frame RGB undistortion (1–8; default 1: the box's other cores
    /// are the detector's). More only where a core is idle while the frame is undistorted.
    #[serde(deserialize_with = "remap_threads")]
    pub remap_threads: usize,
    /// Directory of the on-disk buffer of un-acked reports; `None` keeps them in memory only
    /// (lost on restart).
    pub buffer_dir: Option<PathBuf>,
    /// Reports kept until acked; the oldest drop (counted in `Health`) when full.
    #[serde(deserialize_with = "buffer_capacity")]
    pub buffer_capacity: usize,
    /// Period of `Health` messages, milliseconds.
    #[serde(deserialize_with = "period_ms")]
    pub health_period_ms: u64,
    /// A source with no frame for this long is reported `Stalled`, milliseconds.
    #[serde(deserialize_with = "period_ms")]
    pub stall_timeout_ms: u64,
    /// Largest reconnect back-off of the uplink, milliseconds.
    #[serde(deserialize_with = "period_ms")]
    pub max_backoff_ms: u64,
    /// Tiled inference (`[devices.edge.tiling]`); `None` (the default) runs the detector
    /// once on the whole frame.
    pub tiling: Option<TilingSettings>,
    /// Privacy masks (`[devices.edge.privacy]`): areas blanked on the box in every frame
    /// before any processing or recording.
    pub privacy: PrivacySettings,
}

/// `[devices.edge.privacy]`: polygons per camera, corners `[x, y]` in pixels of the raw
/// (distorted) image as the camera delivers it, e.g. `rgb = [[[0, 0], [400, 0], [400, 300]]]`.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrivacySettings {
    /// Polygons blanked in every RGB frame.
    pub rgb: Vec<Vec<[f64; 2]>>,
    /// Polygons blanked in every IR frame.
    pub ir: Vec<Vec<[f64; 2]>>,
}

impl<'de> Deserialize<'de> for EdgeSettings {
    /// The derived reader (each field checked on its own), then the checks across fields.
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let edge = EdgeSettings::deserialize(deserializer)?;
        edge.check().map_err(serde::de::Error::custom)?;
        Ok(edge)
    }
}

impl EdgeSettings {
    /// Most site classes: `Detection::class` is a u8 on the wire.
    pub const MAX_CLASSES: usize = 255;

    /// The checks that involve more than one field; the message names the field.
    fn check(&self) -> Result<(), String> {
        for (camera, polygons) in [("rgb", &self.privacy.rgb), ("ir", &self.privacy.ir)] {
            for (i, p) in polygons.iter().enumerate() {
                if p.len() < 3 {
                    return Err(format!(
                        "privacy.{camera}[{i}]: a polygon needs at least three corners"
                    ));
                }
                if p.iter().flatten().any(|v| !v.is_finite()) {
                    return Err(format!(
                        "privacy.{camera}[{i}]: corners must be finite pixels"
                    ));
                }
            }
        }
        if self.classes.len() > Self::MAX_CLASSES {
            return Err(format!(
                "classes: {} names, at most {} fit the wire format",
                self.classes.len(),
                Self::MAX_CLASSES
            ));
        }
        for (i, c) in self.classes.iter().enumerate() {
            if c.trim().is_empty() {
                return Err(format!("classes[{i}]: expected a non-empty class name"));
            }
            if let Some(j) = self.classes[..i].iter().position(|o| o == c) {
                return Err(format!(
                    "classes[{i}]: {c:?} is also classes[{j}]; expected unique names (the host labels by index)"
                ));
            }
        }
        if !self.classes.is_empty() {
            for (model_class, site) in &self.class_map {
                if !self.classes.contains(site) {
                    return Err(format!(
                        "class_map.{model_class:?} = {site:?}: not one of classes {:?}",
                        self.classes
                    ));
                }
            }
        }
        if self.stall_timeout_ms < self.health_period_ms {
            return Err(format!(
                "stall_timeout_ms = {}: shorter than health_period_ms = {} (every source would \
                 be reported stalled between two health messages)",
                self.stall_timeout_ms, self.health_period_ms
            ));
        }
        if let Some(dir) = &self.buffer_dir {
            if dir.as_os_str().is_empty() {
                return Err(
                    "buffer_dir: empty path; leave it out to keep reports in memory".into(),
                );
            }
        }
        if let Some(model) = &self.model {
            if model.as_os_str().is_empty() {
                return Err("model: empty path; leave it out to run without a detector".into());
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Field checks: each reads the value and refuses it with what was expected; the site loader
// puts the field path in front.
// ---------------------------------------------------------------------------------------------

fn refuse<E: serde::de::Error>(value: impl std::fmt::Display, expected: &str) -> E {
    E::custom(format!("{value}: expected {expected}"))
}

/// As [`refuse`], naming the field: inside a source table (`kind = …`, an internally tagged
/// enum) the loader's path stops at the table, so the message carries the field.
fn refuse_named<E: serde::de::Error>(
    field: &str,
    value: impl std::fmt::Display,
    expected: &str,
) -> E {
    E::custom(format!("{field} = {value}: expected {expected}"))
}

/// A score 0–1 (NaN refused).
fn unit_score<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    let v = f32::deserialize(d)?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(refuse(v, "a score from 0 to 1"))
    }
}

/// Largest frame queue accepted (each frame can be a 1080p image).
const MAX_QUEUE: usize = 256;

fn queue_capacity<'de, D: serde::Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    let v = usize::deserialize(d)?;
    if (1..=MAX_QUEUE).contains(&v) {
        Ok(v)
    } else {
        Err(refuse(v, &format!("1 to {MAX_QUEUE} frames")))
    }
}

fn remap_threads<'de, D: serde::Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    let v = usize::deserialize(d)?;
    if (1..=8).contains(&v) {
        Ok(v)
    } else {
        Err(refuse(v, "1 to 8 threads"))
    }
}

fn buffer_capacity<'de, D: serde::Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    let v = usize::deserialize(d)?;
    if v >= 1 {
        Ok(v)
    } else {
        Err(refuse(v, "at least 1 report"))
    }
}

/// Longest period or timeout accepted: one day.
const MAX_MS: u64 = 86_400_000;

/// A period or timeout: at least 1 ms (0 would spin or fire at once), at most a day.
fn period_ms<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
    let v = u64::deserialize(d)?;
    if (1..=MAX_MS).contains(&v) {
        Ok(v)
    } else {
        Err(refuse(v, &format!("1 to {MAX_MS} milliseconds")))
    }
}

/// A V4L2 watchdog: at least 10 ms (a frame period of a 100 fps camera), at most a day.
fn watchdog_ms<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
    let v = u64::deserialize(d)?;
    if (10..=MAX_MS).contains(&v) {
        Ok(v)
    } else {
        Err(refuse_named(
            "watchdog_ms",
            v,
            &format!("10 to {MAX_MS} milliseconds"),
        ))
    }
}

/// Largest frame side accepted, pixels.
const MAX_SIDE: u32 = 16_384;

fn frame_side<E: serde::de::Error>(field: &str, v: u32) -> Result<u32, E> {
    if (1..=MAX_SIDE).contains(&v) {
        Ok(v)
    } else {
        Err(refuse_named(field, v, &format!("1 to {MAX_SIDE} pixels")))
    }
}

fn width_px<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    frame_side("width", u32::deserialize(d)?)
}

fn height_px<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    frame_side("height", u32::deserialize(d)?)
}

/// The FourCCs the V4L2 source converts (`edge::sources::pixfmt`); empty lets it pick.
pub const V4L_FOURCCS: [&str; 13] = [
    "MJPG", "JPEG", "YUYV", "UYVY", "NV12", "GREY", "Y16 ", "RGB3", "BGR3", "RGGB", "BA81", "GRBG",
    "GBRG",
];

fn fourcc<'de, D: serde::Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    let v = String::deserialize(d)?;
    if v.is_empty() || V4L_FOURCCS.contains(&v.as_str()) {
        Ok(v)
    } else {
        Err(refuse_named(
            "fourcc",
            format!("{v:?}"),
            &format!("one of {V4L_FOURCCS:?} (4 characters, `Y16 ` with its space) or empty"),
        ))
    }
}

/// Frames per second of an image source: finite, above 0, at most 1000.
fn fps<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if v > 0.0 && v <= 1000.0 {
        Ok(v)
    } else {
        Err(refuse_named(
            "fps",
            v,
            "frames per second above 0, at most 1000",
        ))
    }
}

/// The MLX90640's refresh steps, Hz.
const MLX_RATES: [f32; 8] = [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0];

fn mlx_hz<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    let v = f32::deserialize(d)?;
    if MLX_RATES.contains(&v) {
        Ok(v)
    } else {
        Err(refuse_named(
            "refresh_hz",
            v,
            &format!("one of the device's rates {MLX_RATES:?} Hz"),
        ))
    }
}

/// A 7-bit I2C address outside the reserved ranges.
fn i2c_address<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u8, D::Error> {
    let v = u8::deserialize(d)?;
    if (0x08..=0x77).contains(&v) {
        Ok(v)
    } else {
        Err(refuse_named(
            "address",
            format!("{v:#04x}"),
            "a 7-bit address from 0x08 to 0x77",
        ))
    }
}

fn emissivity<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    let v = f32::deserialize(d)?;
    if v > 0.0 && v <= 1.0 {
        Ok(v)
    } else {
        Err(refuse_named(
            "emissivity",
            v,
            "an emissivity above 0, at most 1",
        ))
    }
}

/// A finite number (NaN and infinities refused).
fn finite<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    let v = f32::deserialize(d)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(refuse(v, "a finite number"))
    }
}

/// A finite, non-zero gain.
fn gain<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    let v = f32::deserialize(d)?;
    if v.is_finite() && v != 0.0 {
        Ok(v)
    } else {
        Err(refuse(v, "a finite, non-zero °C per count"))
    }
}

/// An optional share in (0, 1].
fn opt_share<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<f32>, D::Error> {
    let v = f32::deserialize(d)?;
    if v > 0.0 && v <= 1.0 {
        Ok(Some(v))
    } else {
        Err(refuse(v, "a share above 0, at most 1"))
    }
}

fn opt_finite<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<f32>, D::Error> {
    finite(d).map(Some)
}

fn opt_neighbours<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<u8>, D::Error> {
    let v = u8::deserialize(d)?;
    if v <= 8 {
        Ok(Some(v))
    } else {
        Err(refuse(v, "0 to 8 of the 8 neighbours"))
    }
}

impl Default for EdgeSettings {
    fn default() -> Self {
        Self {
            rgb: SourceSettings::None,
            ir: SourceSettings::None,
            ir_linear: None,
            ir_y16: None,
            model: None,
            classes: Vec::new(),
            class_map: BTreeMap::new(),
            min_score: 0.3,
            heat: HeatSettings::default(),
            queue_capacity: 4,
            remap_threads: 1,
            buffer_dir: None,
            buffer_capacity: 20_000,
            health_period_ms: 1000,
            stall_timeout_ms: 3000,
            max_backoff_ms: 10_000,
            tiling: None,
            privacy: PrivacySettings::default(),
        }
    }
}

/// Tiled (SAHI-style) inference: the frame is cut into `cols × rows` equal tiles that overlap
/// by `overlap` of a tile's side, each run through the detector at the model's input size,
/// so a small far object is seen larger (`edge::tiling` computes the rectangles).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, try_from = "RawTiling")]
pub struct TilingSettings {
    /// Tiles across (1–16; default 1).
    pub cols: u32,
    /// Tiles down (1–16; default 1).
    pub rows: u32,
    /// Share of a tile's width (height) that neighbouring tiles have in common, 0 ≤ overlap
    /// < 0.9 (default 0.2).
    pub overlap: f64,
    /// Also run the detector on the whole frame, for near objects larger than a tile
    /// (default true).
    pub full_frame: bool,
}

impl Default for TilingSettings {
    /// One tile, i.e. the whole frame once.
    fn default() -> Self {
        Self {
            cols: 1,
            rows: 1,
            overlap: 0.2,
            full_frame: true,
        }
    }
}

impl TilingSettings {
    /// Largest `cols` or `rows` accepted.
    pub const MAX_TILES_PER_SIDE: u32 = 16;
    /// Largest `overlap` accepted (exclusive).
    pub const MAX_OVERLAP: f64 = 0.9;

    /// Detector passes per frame: the tiles, plus the whole frame when `full_frame` (a
    /// 1 × 1 grid is the whole frame already).
    pub fn passes(&self) -> u32 {
        let tiles = self.cols * self.rows;
        if tiles > 1 && self.full_frame {
            tiles + 1
        } else {
            tiles
        }
    }
}

/// `[devices.edge.tiling]` as written, before the range checks.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawTiling {
    cols: u32,
    rows: u32,
    overlap: f64,
    full_frame: bool,
}

impl Default for RawTiling {
    fn default() -> Self {
        let d = TilingSettings::default();
        Self {
            cols: d.cols,
            rows: d.rows,
            overlap: d.overlap,
            full_frame: d.full_frame,
        }
    }
}

impl TryFrom<RawTiling> for TilingSettings {
    type Error = String;

    fn try_from(raw: RawTiling) -> Result<Self, String> {
        let max = Self::MAX_TILES_PER_SIDE;
        for (name, v) in [("cols", raw.cols), ("rows", raw.rows)] {
            if !(1..=max).contains(&v) {
                return Err(format!("{name} = {v}: expected 1 to {max} tiles"));
            }
        }
        if !(0.0..Self::MAX_OVERLAP).contains(&raw.overlap) {
            return Err(format!(
                "overlap = {}: expected a share of the tile side, 0 <= overlap < {}",
                raw.overlap,
                Self::MAX_OVERLAP
            ));
        }
        Ok(Self {
            cols: raw.cols,
            rows: raw.rows,
            overlap: raw.overlap,
            full_frame: raw.full_frame,
        })
    }
}

/// Where one camera's frames come from.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SourceSettings {
    /// No camera of this kind on the box.
    #[default]
    None,
    /// A V4L2 capture device (edge built with feature `v4l`).
    V4l {
        /// Device node, e.g. `/dev/video0`.
        device: PathBuf,
        /// Requested width, pixels (the camera's calibration must have the negotiated size).
        #[serde(default = "default_width", deserialize_with = "width_px")]
        width: u32,
        /// Requested height, pixels.
        #[serde(default = "default_height", deserialize_with = "height_px")]
        height: u32,
        /// FourCC of the pixel format (one of [`V4L_FOURCCS`]: `MJPG`, `YUYV`, `UYVY`,
        /// `NV12`, `RGB3`, `BGR3`, `GREY`, `Y16 `, 8-bit Bayer `RGGB`, `BA81` (BGGR), `GRBG`, `GBRG`); empty
        /// lets the source pick (RGB: MJPG, IR: Y16).
        #[serde(default, deserialize_with = "fourcc")]
        fourcc: String,
        /// A read that takes longer than this reopens the device, milliseconds (≥ 10).
        #[serde(default = "default_watchdog_ms", deserialize_with = "watchdog_ms")]
        watchdog_ms: u64,
    },
    /// Image files: one file or a directory (sorted by name); JPEG, PNG (8/16-bit), TIFF,
    /// radiometric FLIR JPEG.
    Images {
        /// File or directory.
        path: PathBuf,
        /// Frames per second delivered (0 < fps ≤ 1000).
        #[serde(default = "default_fps", deserialize_with = "fps")]
        fps: f64,
        /// Start again at the first file after the last (`false`: the source ends).
        #[serde(default = "default_true", rename = "loop")]
        looping: bool,
    },
    /// Replay of frames this system recorded to MCAP.
    Mcap {
        /// The `.mcap` file.
        path: PathBuf,
        /// Channel topic, e.g. `/box/1/rgb`; default: the first channel of this camera kind.
        #[serde(default)]
        topic: Option<String>,
        /// Replay at the recorded pace (`false`: as fast as processed).
        #[serde(default = "default_true")]
        realtime: bool,
        /// Start again at the beginning after the end.
        #[serde(default, rename = "loop")]
        looping: bool,
    },
    /// Frames pushed in by the simulator (only inside `hil-sim`).
    Sim,
    /// An MLX90640 thermal array on an I2C bus (edge built with feature `i2c`).
    I2c {
        /// Bus device node, e.g. `/dev/i2c-1`.
        bus: PathBuf,
        /// 7-bit device address (the MLX90640 default is 0x33).
        #[serde(default = "default_mlx_address", deserialize_with = "i2c_address")]
        address: u8,
        /// Frame refresh rate, Hz (0.5–64, the device's steps).
        #[serde(default = "default_mlx_hz", deserialize_with = "mlx_hz")]
        refresh_hz: f32,
        /// Object emissivity for the conversion to °C (0 < ε ≤ 1).
        #[serde(default = "default_emissivity", deserialize_with = "emissivity")]
        emissivity: f32,
    },
}

/// `celsius = raw * gain_c_per_count + offset_c` for 16-bit radiometric frames.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinearMap {
    /// °C per raw count (FLIR "TLinear" high resolution: 0.01 K per count); finite, non-zero.
    #[serde(deserialize_with = "gain")]
    pub gain_c_per_count: f32,
    /// °C at raw count 0 (−273.15 for counts in centi-kelvin).
    #[serde(deserialize_with = "finite")]
    pub offset_c: f32,
}

impl Default for LinearMap {
    fn default() -> Self {
        Self {
            gain_c_per_count: 0.01,
            offset_c: -273.15,
        }
    }
}

/// The meaning of 16-bit IR values (`[devices.edge.ir_y16]`, tagged by `kind`); mirrors
/// `edge::thermal::Y16Semantics`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Y16Setting {
    /// Kelvin × 100 (FLIR TLinear at 0.01 K).
    CentiKelvin,
    /// FLIR TLinear: kelvin = value × `resolution_k` (Lepton: 0.01 or 0.1).
    Tlinear { resolution_k: f32 },
    /// Raw counts: °C = value × `gain_c_per_count` + `offset_c` (the core's calibration).
    Linear {
        gain_c_per_count: f32,
        offset_c: f32,
    },
    /// Raw counts through the core's Planck constants (emissivity 1).
    Planck {
        r1: f64,
        b: f64,
        f: f64,
        o: f64,
        r2: f64,
    },
}

/// Heat-spot detection parameters (S1 §2.4.1, Eq. 10–11); every field left out keeps the
/// edge pipeline's documented default (`edge::thermal::HeatParams`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HeatSettings {
    /// Proportionality coefficient k of Eq. 10: a region is hot when R_i > k·R_max (0–1].
    #[serde(deserialize_with = "opt_share")]
    pub k: Option<f32>,
    /// Sub-region side as a share of the image's shorter side, p_r of Eq. 11 (0–1].
    #[serde(deserialize_with = "opt_share")]
    pub region_ratio: Option<f32>,
    /// Hot regions need at least this many hot neighbours out of 8 (S1: 4).
    #[serde(deserialize_with = "opt_neighbours")]
    pub min_hot_neighbours: Option<u8>,
    /// On radiometric input, regions below this temperature are never hot, °C.
    #[serde(deserialize_with = "opt_finite")]
    pub min_temperature_c: Option<f32>,
    /// Spots with fewer hot pixels are dropped.
    pub min_pixels: Option<u32>,
    /// At most this many spots per frame.
    pub max_spots: Option<usize>,
}

fn default_width() -> u32 {
    1920
}
fn default_height() -> u32 {
    1080
}
fn default_watchdog_ms() -> u64 {
    2000
}
fn default_fps() -> f64 {
    1.0
}
fn default_true() -> bool {
    true
}
fn default_mlx_address() -> u8 {
    0x33
}
fn default_mlx_hz() -> f32 {
    4.0
}
fn default_emissivity() -> f32 {
    0.95
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    struct Doc {
        devices: Devices,
    }
    #[derive(Debug, Deserialize)]
    struct Devices {
        edge: EdgeSettings,
    }

    #[test]
    fn module_doc_example_parses() {
        let text = include_str!("edge.rs");
        let toml_text: String = text
            .lines()
            .skip_while(|l| !l.starts_with("//! ```toml"))
            .skip(1)
            .take_while(|l| !l.starts_with("//! ```"))
            .map(|l| l.trim_start_matches("//!").trim_start())
            .collect::<Vec<_>>()
            .join("\n");
        let doc: Doc = toml::from_str(&toml_text).unwrap();
        let edge = doc.devices.edge;
        assert_eq!(edge.buffer_capacity, 20_000);
        assert_eq!(
            edge.class_map.get("person").map(String::as_str),
            Some("worker")
        );
        match edge.rgb {
            SourceSettings::V4l {
                ref device,
                width,
                watchdog_ms,
                ..
            } => {
                assert_eq!(device, &PathBuf::from("/dev/video0"));
                assert_eq!(width, 1920);
                assert_eq!(watchdog_ms, 2000);
            }
            ref other => panic!("rgb parsed as {other:?}"),
        }
        match edge.ir {
            SourceSettings::Images { fps, looping, .. } => {
                assert_eq!(fps, 2.0);
                assert!(looping);
            }
            ref other => panic!("ir parsed as {other:?}"),
        }
        assert_eq!(
            edge.tiling,
            Some(TilingSettings {
                cols: 3,
                rows: 2,
                overlap: 0.2,
                full_frame: true
            })
        );
        assert_eq!(edge.tiling.map(|t| t.passes()), Some(7));
    }

    #[test]
    fn tiling_defaults_and_range_checks() {
        let edge: EdgeSettings = toml::from_str("[tiling]\ncols = 2").unwrap();
        let t = edge.tiling.unwrap();
        assert_eq!((t.cols, t.rows, t.overlap, t.full_frame), (2, 1, 0.2, true));
        assert_eq!(t.passes(), 3);
        assert_eq!(TilingSettings::default().passes(), 1);
        for (text, word) in [
            ("[tiling]\ncols = 0", "cols"),
            ("[tiling]\nrows = 17", "rows"),
            ("[tiling]\noverlap = 0.9", "overlap"),
            ("[tiling]\noverlap = -0.1", "overlap"),
            ("[tiling]\ncolumns = 2", "columns"),
        ] {
            let err = toml::from_str::<EdgeSettings>(text).unwrap_err();
            assert!(err.to_string().contains(word), "{text}: {err}");
        }
    }

    /// A one-device site file with `edge` as its `[devices.edge]` table body.
    fn site_with_edge(edge: &str) -> String {
        format!(
            r#"[site]
id = "s"
origin_lat_deg = 47.0
origin_lon_deg = 8.0

[[devices]]
id = 1
name = "a"
link = {{ tcp = "127.0.0.1:7700" }}

[devices.rgb]
width = 1920
height = 1080
fx = 1400.0
fy = 1400.0
cx = 959.5
cy = 539.5
k1 = 0.0
k2 = 0.0
p1 = 0.0
p2 = 0.0
k3 = 0.0
position_m = [0.0, 0.0, 5.0]

[devices.ir]
width = 640
height = 512
fx = 600.0
fy = 600.0
cx = 319.5
cy = 255.5
k1 = 0.0
k2 = 0.0
p1 = 0.0
p2 = 0.0
k3 = 0.0
position_m = [0.0, 0.0, 5.0]

[devices.edge]
{edge}
"#
        )
    }

    #[test]
    fn invalid_settings_are_refused_naming_file_and_field() {
        let ok = crate::SiteConfig::from_str(&site_with_edge("min_score = 0.5"), "box.toml")
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(ok.devices[0].edge.min_score, 0.5);
        for (edge, field, words) in [
            ("min_score = nan", "devices[0].edge.min_score", "0 to 1"),
            ("min_score = 1.5", "devices[0].edge.min_score", "0 to 1"),
            ("min_score = -0.1", "devices[0].edge.min_score", "0 to 1"),
            (
                "queue_capacity = 0",
                "devices[0].edge.queue_capacity",
                "frames",
            ),
            (
                "buffer_capacity = 0",
                "devices[0].edge.buffer_capacity",
                "report",
            ),
            (
                "remap_threads = 0",
                "devices[0].edge.remap_threads",
                "threads",
            ),
            (
                "remap_threads = 9",
                "devices[0].edge.remap_threads",
                "threads",
            ),
            (
                "health_period_ms = 0",
                "devices[0].edge.health_period_ms",
                "milliseconds",
            ),
            (
                "stall_timeout_ms = 0",
                "devices[0].edge.stall_timeout_ms",
                "milliseconds",
            ),
            (
                "max_backoff_ms = 0",
                "devices[0].edge.max_backoff_ms",
                "milliseconds",
            ),
            (
                "[devices.edge.rgb]\nkind = \"v4l\"\ndevice = \"/dev/video0\"\nwatchdog_ms = 0",
                "devices[0].edge.rgb",
                "watchdog_ms = ",
            ),
            (
                "[devices.edge.rgb]\nkind = \"v4l\"\ndevice = \"/dev/video0\"\nwidth = 0",
                "devices[0].edge.rgb",
                "width = ",
            ),
            (
                "[devices.edge.rgb]\nkind = \"v4l\"\ndevice = \"/dev/video0\"\nfourcc = \"Y16\"",
                "devices[0].edge.rgb",
                "fourcc = ",
            ),
            (
                "[devices.edge.rgb]\nkind = \"images\"\npath = \"x\"\nfps = 0.0",
                "devices[0].edge.rgb",
                "fps = ",
            ),
            (
                "[devices.edge.rgb]\nkind = \"images\"\npath = \"x\"\nfps = inf",
                "devices[0].edge.rgb",
                "fps = ",
            ),
            (
                "[devices.edge.ir]\nkind = \"i2c\"\nbus = \"/dev/i2c-1\"\nrefresh_hz = 3.0",
                "devices[0].edge.ir",
                "refresh_hz = ",
            ),
            (
                "[devices.edge.ir]\nkind = \"i2c\"\nbus = \"/dev/i2c-1\"\nemissivity = 0.0",
                "devices[0].edge.ir",
                "emissivity = ",
            ),
            (
                "[devices.edge.ir]\nkind = \"i2c\"\nbus = \"/dev/i2c-1\"\naddress = 0x80",
                "devices[0].edge.ir",
                "address = ",
            ),
            (
                "[devices.edge.ir_linear]\ngain_c_per_count = 0.0",
                "devices[0].edge.ir_linear.gain_c_per_count",
                "non-zero",
            ),
            (
                "[devices.edge.ir_linear]\noffset_c = nan",
                "devices[0].edge.ir_linear.offset_c",
                "finite",
            ),
            (
                "[devices.edge.heat]\nk = 0.0",
                "devices[0].edge.heat.k",
                "share",
            ),
            (
                "[devices.edge.heat]\nregion_ratio = 2.0",
                "devices[0].edge.heat.region_ratio",
                "share",
            ),
            (
                "[devices.edge.heat]\nmin_hot_neighbours = 9",
                "devices[0].edge.heat.min_hot_neighbours",
                "8",
            ),
            (
                "[devices.edge.heat]\nmin_temperature_c = nan",
                "devices[0].edge.heat.min_temperature_c",
                "finite",
            ),
            // Checks across fields (and fields inside a `kind = …` table) name the field in
            // the message; the path stops at the table.
            (
                "classes = [\"worker\"]\nclass_map = {{ person = \"wrkr\" }}",
                "devices[0].edge",
                "class_map.\"person\" = \"wrkr\"",
            ),
            ("classes = [\"a\", \"a\"]", "devices[0].edge", "classes[1]"),
            ("classes = [\" \"]", "devices[0].edge", "classes[0]"),
            (
                "health_period_ms = 5000\nstall_timeout_ms = 1000",
                "devices[0].edge",
                "stall_timeout_ms = 1000",
            ),
            ("model = \"\"", "devices[0].edge", "model: empty path"),
        ] {
            let edge = edge.replace("{{", "{").replace("}}", "}");
            let err = match crate::SiteConfig::from_str(&site_with_edge(&edge), "site/box.toml") {
                Ok(_) => panic!("{edge:?} accepted"),
                Err(e) => e,
            };
            let text = err.to_string();
            assert_eq!(err.field(), Some(field), "{edge:?}: {text}");
            assert!(
                text.contains("site/box.toml"),
                "{edge:?}: no file in {text}"
            );
            assert!(text.contains(words), "{edge:?}: {words:?} not in {text}");
        }
    }

    #[test]
    fn empty_table_is_default() {
        let edge: EdgeSettings = toml::from_str("").unwrap();
        assert_eq!(edge, EdgeSettings::default());
    }

    #[test]
    fn unknown_fields_are_refused() {
        assert!(toml::from_str::<EdgeSettings>("queue_capacty = 3").is_err());
        let err = toml::from_str::<EdgeSettings>("[rgb]\nkind = \"images\"\npath = \"x\"\nfsp = 3")
            .unwrap_err();
        assert!(err.to_string().contains("fsp"), "{err}");
        assert!(toml::from_str::<EdgeSettings>("[rgb]\nkind = \"webcam\"").is_err());
    }
}
