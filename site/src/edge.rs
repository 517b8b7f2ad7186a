//! Per-box pipeline settings (`[devices.edge]` in `site.toml`): where each camera's frames
//! come from, how raw infrared counts map to °C, the detector model and class map, the
//! heat-spot parameters, the detector's tiling, and the sizes of the box's queues and on-disk
//! buffer.
//!
//! Every field has a default, so a device without an `edge` table runs with no cameras
//! (`kind = "none"`), no detector, and the default heat parameters.
//!
//! ```toml
//! [devices.edge]
//! buffer_dir = "/var/lib/sitevision/buffer"   # un-acked reports survive a reboot here
//! buffer_capacity = 20000                     # reports; the oldest drop when full
//! queue_capacity = 4                          # frames between capture and processing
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
#[serde(deny_unknown_fields, default)]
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
    pub min_score: f32,
    /// Heat-spot parameters (S1 §2.4.1).
    pub heat: HeatSettings,
    /// Frames waiting between capture and processing; the oldest drop when full.
    pub queue_capacity: usize,
    /// Directory of the on-disk buffer of un-acked reports; `None` keeps them in memory only
    /// (lost on restart).
    pub buffer_dir: Option<PathBuf>,
    /// Reports kept until acked; the oldest drop (counted in `Health`) when full.
    pub buffer_capacity: usize,
    /// Period of `Health` messages, milliseconds.
    pub health_period_ms: u64,
    /// A source with no frame for this long is reported `Stalled`, milliseconds.
    pub stall_timeout_ms: u64,
    /// Largest reconnect back-off of the uplink, milliseconds.
    pub max_backoff_ms: u64,
    /// Tiled inference (`[devices.edge.tiling]`); `None` (the default) runs the detector
    /// once on the whole frame.
    pub tiling: Option<TilingSettings>,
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
            buffer_dir: None,
            buffer_capacity: 20_000,
            health_period_ms: 1000,
            stall_timeout_ms: 3000,
            max_backoff_ms: 10_000,
            tiling: None,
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
        /// Requested width, pixels.
        #[serde(default = "default_width")]
        width: u32,
        /// Requested height, pixels.
        #[serde(default = "default_height")]
        height: u32,
        /// FourCC of the pixel format: `MJPG`, `YUYV`, `RGB3`, `GREY` or `Y16 `; empty lets
        /// the source pick (RGB: MJPG/YUYV, IR: Y16).
        #[serde(default)]
        fourcc: String,
        /// A read that takes longer than this reopens the device, milliseconds.
        #[serde(default = "default_watchdog_ms")]
        watchdog_ms: u64,
    },
    /// Image files: one file or a directory (sorted by name); JPEG, PNG (8/16-bit), TIFF,
    /// radiometric FLIR JPEG.
    Images {
        /// File or directory.
        path: PathBuf,
        /// Frames per second delivered.
        #[serde(default = "default_fps")]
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
        #[serde(default = "default_mlx_address")]
        address: u8,
        /// Frame refresh rate, Hz (0.5–64, the device's steps).
        #[serde(default = "default_mlx_hz")]
        refresh_hz: f32,
        /// Object emissivity for the conversion to °C.
        #[serde(default = "default_emissivity")]
        emissivity: f32,
    },
}

/// `celsius = raw * gain_c_per_count + offset_c` for 16-bit radiometric frames.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinearMap {
    /// °C per raw count (FLIR "TLinear" high resolution: 0.01 K per count).
    pub gain_c_per_count: f32,
    /// °C at raw count 0 (−273.15 for counts in centi-kelvin).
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
    /// Proportionality coefficient k of Eq. 10: a region is hot when R_i > k·R_max.
    pub k: Option<f32>,
    /// Sub-region side as a share of the image's shorter side, p_r of Eq. 11.
    pub region_ratio: Option<f32>,
    /// Hot regions need at least this many hot neighbours out of 8 (S1: 4).
    pub min_hot_neighbours: Option<u8>,
    /// On radiometric input, regions below this temperature are never hot, °C.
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
