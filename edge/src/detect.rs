//! Object detection: the [`ObjectDetector`] seam, YOLO pre-processing (letterbox), output
//! decoding (YOLOv8/YOLO11 `[1, 4+nc, N]` and YOLOX `[1, N, 5+nc]`), class-aware NMS, the
//! model-class → site-class map, and the ONNX Runtime implementation [`OrtDetector`].
//!
//! Everything except the ONNX Runtime session is plain Rust on plain slices, so the
//! simulator and the tests use the same decoding and NMS as the box.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use serde::{Deserialize, Serialize};

/// The 80 COCO class names in the standard order used by YOLO models trained on COCO.
pub const COCO_CLASSES: [&str; 80] = [
    "person",
    "bicycle",
    "car",
    "motorcycle",
    "airplane",
    "bus",
    "train",
    "truck",
    "boat",
    "traffic light",
    "fire hydrant",
    "stop sign",
    "parking meter",
    "bench",
    "bird",
    "cat",
    "dog",
    "horse",
    "sheep",
    "cow",
    "elephant",
    "bear",
    "zebra",
    "giraffe",
    "backpack",
    "umbrella",
    "handbag",
    "tie",
    "suitcase",
    "frisbee",
    "skis",
    "snowboard",
    "sports ball",
    "kite",
    "baseball bat",
    "baseball glove",
    "skateboard",
    "surfboard",
    "tennis racket",
    "bottle",
    "wine glass",
    "cup",
    "fork",
    "knife",
    "spoon",
    "bowl",
    "banana",
    "apple",
    "sandwich",
    "orange",
    "broccoli",
    "carrot",
    "hot dog",
    "pizza",
    "donut",
    "cake",
    "chair",
    "couch",
    "potted plant",
    "bed",
    "dining table",
    "toilet",
    "tv",
    "laptop",
    "mouse",
    "remote",
    "keyboard",
    "cell phone",
    "microwave",
    "oven",
    "toaster",
    "sink",
    "refrigerator",
    "book",
    "clock",
    "vase",
    "scissors",
    "teddy bear",
    "hair drier",
    "toothbrush",
];

/// One detection in pixel coordinates of the image given to the detector, with the site
/// class already applied (what the pipeline quantises into `protocol::Detection`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PixelDetection {
    /// Site class index (into [`ClassMap::site_classes`]).
    pub class: u8,
    /// Confidence 0.0–1.0.
    pub score: f32,
    /// `[x0, y0, x1, y1]` in pixels of the input image.
    pub bbox_px: [f32; 4],
}

/// A detection before the class map: the model's own class index.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelDetection {
    /// Class index in the model's output.
    pub model_class: u16,
    /// Confidence 0.0–1.0 (YOLOX: objectness × class score).
    pub score: f32,
    /// `[x0, y0, x1, y1]` in pixels of the input image.
    pub bbox_px: [f32; 4],
}

/// Finds objects in an RGB image. The box uses [`OrtDetector`]; the simulator plugs in a
/// ground-truth detector.
pub trait ObjectDetector: Send {
    /// Detects objects; boxes are in pixels of `image`, classes are site class indices.
    fn detect(&mut self, image: &image::RgbImage) -> Result<Vec<PixelDetection>, DetectError>;

    /// Site class names indexed by [`PixelDetection::class`] (sent in `Hello`).
    fn site_classes(&self) -> Vec<String>;
}

/// Errors of the detector.
#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    /// `ORT_DYLIB_PATH` is not set or names a missing file.
    #[error("ONNX Runtime library not found ({reason}); run `eval \"$(scripts/setup)\"` to install it and set ORT_DYLIB_PATH")]
    RuntimeMissing { reason: String },
    /// ONNX Runtime could not be loaded or initialised.
    #[error("cannot initialise ONNX Runtime from {path}: {message}")]
    RuntimeInit { path: PathBuf, message: String },
    /// The model file could not be loaded into a session.
    #[error("cannot load model {path}: {message}")]
    ModelLoad { path: PathBuf, message: String },
    /// The model's input or output shape is not one this decoder understands.
    #[error("unsupported model shape: {message}")]
    UnsupportedModel { message: String },
    /// Inference failed.
    #[error("inference failed: {message}")]
    Inference { message: String },
    /// The class map names a site class that is not in the site class list.
    #[error("class map sends model class {model_class:?} to unknown site class {site_class:?}")]
    UnknownSiteClass {
        model_class: String,
        site_class: String,
    },
    /// More than 255 site classes (the wire carries a u8).
    #[error("{count} site classes, at most 255 fit the wire format")]
    TooManySiteClasses { count: usize },
    /// The image is empty.
    #[error("empty image {width}x{height}")]
    EmptyImage { width: u32, height: u32 },
}

// ---------------------------------------------------------------------------------------------
// Class map
// ---------------------------------------------------------------------------------------------

/// Class map configuration: model class names → site class names.
///
/// Model classes not in `map` are dropped, unless `unmapped_as` names a site class (e.g.
/// "other") to keep them under. Defaults: COCO → `worker`/`vehicle`/`truck`, others dropped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassMapConfig {
    /// Site class names; their order is the wire class index.
    pub site_classes: Vec<String>,
    /// Model class name → site class name.
    pub map: BTreeMap<String, String>,
    /// Site class for model classes missing from `map`; `None` drops them.
    #[serde(default)]
    pub unmapped_as: Option<String>,
}

impl Default for ClassMapConfig {
    fn default() -> Self {
        let site_classes = ["worker", "vehicle", "truck", "excavator", "crane", "other"]
            .map(String::from)
            .to_vec();
        let map = [
            ("person", "worker"),
            ("car", "vehicle"),
            ("motorcycle", "vehicle"),
            ("bus", "vehicle"),
            ("truck", "truck"),
            // Site models trained on site data name these directly.
            ("worker", "worker"),
            ("excavator", "excavator"),
            ("crane", "crane"),
        ]
        .into_iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
        Self {
            site_classes,
            map,
            unmapped_as: None,
        }
    }
}

impl ClassMapConfig {
    /// Identity map: every model class is its own site class (tests, evaluation).
    pub fn identity(model_classes: &[String]) -> Self {
        Self {
            site_classes: model_classes.to_vec(),
            map: model_classes
                .iter()
                .map(|c| (c.clone(), c.clone()))
                .collect(),
            unmapped_as: None,
        }
    }
}

/// Resolved class map: a lookup table model class index → site class index.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassMap {
    site_classes: Vec<String>,
    model_classes: Vec<String>,
    site_from_model: Vec<Option<u8>>,
}

impl ClassMap {
    /// Resolves `config` against the model's class names.
    pub fn new(config: &ClassMapConfig, model_classes: &[String]) -> Result<Self, DetectError> {
        if config.site_classes.len() > 255 {
            return Err(DetectError::TooManySiteClasses {
                count: config.site_classes.len(),
            });
        }
        let index_of = |model_class: &str, site: &str| {
            config
                .site_classes
                .iter()
                .position(|s| s == site)
                .map(|i| i as u8)
                .ok_or_else(|| DetectError::UnknownSiteClass {
                    model_class: model_class.to_string(),
                    site_class: site.to_string(),
                })
        };
        for (model_class, site) in &config.map {
            index_of(model_class, site)?;
        }
        let unmapped = match &config.unmapped_as {
            Some(site) => Some(index_of("(unmapped)", site)?),
            None => None,
        };
        let site_from_model = model_classes
            .iter()
            .map(|m| match config.map.get(m) {
                Some(site) => index_of(m, site).ok(),
                None => unmapped,
            })
            .collect();
        Ok(Self {
            site_classes: config.site_classes.clone(),
            model_classes: model_classes.to_vec(),
            site_from_model,
        })
    }

    /// Site class names indexed by site class index.
    pub fn site_classes(&self) -> &[String] {
        &self.site_classes
    }

    /// Model class names indexed by model class index.
    pub fn model_classes(&self) -> &[String] {
        &self.model_classes
    }

    /// Site class of a model class, `None` when it is dropped.
    pub fn site_class(&self, model_class: u16) -> Option<u8> {
        self.site_from_model
            .get(model_class as usize)
            .copied()
            .flatten()
    }

    /// Applies the map, dropping unmapped detections.
    pub fn apply(&self, detections: &[ModelDetection]) -> Vec<PixelDetection> {
        detections
            .iter()
            .filter_map(|d| {
                self.site_class(d.model_class).map(|class| PixelDetection {
                    class,
                    score: d.score,
                    bbox_px: d.bbox_px,
                })
            })
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Pre-processing
// ---------------------------------------------------------------------------------------------

/// How a model wants its input image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Letterbox {
    /// YOLOX: BGR, raw 0–255, resized image pasted at the top-left, pad 114.
    YoloxTopLeftBgr,
    /// YOLOv8/YOLO11 (ultralytics): RGB /255, resized image centred, pad 114/255.
    CentredRgbUnit,
}

/// The output tensor layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputLayout {
    /// `[1, N, 5+nc]`: grid offsets, log sizes, objectness, class scores (needs grid decode).
    Yolox,
    /// `[1, 4+nc, N]`: cx, cy, w, h in input pixels, then class scores.
    Yolov8,
}

impl OutputLayout {
    /// Guesses the layout from an output shape `[1, a, b]`: YOLOv8 has far fewer rows
    /// (4+nc) than candidates, YOLOX the other way round.
    pub fn from_shape(shape: &[i64]) -> Result<Self, DetectError> {
        match shape {
            [1, a, b] if *a > 4 && *b > 4 => Ok(if a < b {
                OutputLayout::Yolov8
            } else {
                OutputLayout::Yolox
            }),
            _ => Err(DetectError::UnsupportedModel {
                message: format!("output shape {shape:?}, expected [1, N, 5+nc] or [1, 4+nc, N]"),
            }),
        }
    }
}

/// Where the resized image sits in the model input: `input = image * scale + pad`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LetterboxTransform {
    /// Resize factor from image pixels to input pixels.
    pub scale: f32,
    /// Offset of the pasted image in input pixels `[x, y]`.
    pub pad_px: [f32; 2],
    /// Size of the resized image inside the input `[w, h]`.
    pub resized_size: [u32; 2],
}

impl LetterboxTransform {
    /// The transform for an image of `width`×`height` into a square-or-not input.
    pub fn new(width: u32, height: u32, input_w: u32, input_h: u32, style: Letterbox) -> Self {
        let scale = (input_w as f32 / width as f32).min(input_h as f32 / height as f32);
        // YOLOX's reference pre-processing truncates (`int(w * r)`), ultralytics rounds.
        let size = |v: u32, max: u32| {
            let x = v as f32 * scale;
            let x = match style {
                Letterbox::YoloxTopLeftBgr => (x + 1e-3).floor(),
                Letterbox::CentredRgbUnit => x.round(),
            };
            (x as u32).clamp(1, max)
        };
        let (rw, rh) = (size(width, input_w), size(height, input_h));
        let pad_px = match style {
            Letterbox::YoloxTopLeftBgr => [0.0, 0.0],
            Letterbox::CentredRgbUnit => [((input_w - rw) / 2) as f32, ((input_h - rh) / 2) as f32],
        };
        Self {
            scale,
            pad_px,
            resized_size: [rw, rh],
        }
    }

    /// Maps a box in input pixels back to image pixels, clamped to the image.
    pub fn image_from_input(&self, b: [f32; 4], width: u32, height: u32) -> [f32; 4] {
        let (w, h) = (width as f32, height as f32);
        [
            ((b[0] - self.pad_px[0]) / self.scale).clamp(0.0, w),
            ((b[1] - self.pad_px[1]) / self.scale).clamp(0.0, h),
            ((b[2] - self.pad_px[0]) / self.scale).clamp(0.0, w),
            ((b[3] - self.pad_px[1]) / self.scale).clamp(0.0, h),
        ]
    }
}

/// Fixed-point precision of the filter weights: each output sample's weights sum to `1 << 14`
/// (fits an i16, so AVX2 `vpmaddwd` can multiply-add two taps at once).
const WEIGHT_BITS: u32 = 14;
/// Fractional bits kept between the vertical and the horizontal pass: 255·2⁷ = 32640 still
/// fits the i16 intermediate that `vpmaddwd` needs.
const MID_BITS: u32 = 7;

/// Precomputed taps of a 1-D resampling filter (PIL-style bilinear: a triangle filter whose
/// support widens with the downscale factor, so downscaling averages instead of aliasing),
/// in fixed point, padded with zero weights to an even count so taps go in pairs.
#[derive(Debug, Clone, Default)]
struct Taps {
    /// First source index per output sample.
    start: Vec<u32>,
    /// Number of real (not padding) taps per output sample.
    len: Vec<u32>,
    /// Weights, `stride` per output sample (zeros after the real taps), summing to
    /// `1 << WEIGHT_BITS`.
    weights: Vec<i16>,
    /// The same weights two by two, `(w[2j] as u16) | w[2j+1] << 16`, `stride / 2` per
    /// output sample: the operand of one `vpmaddwd` broadcast.
    pairs: Vec<i32>,
    /// The pairs again four taps at a time for the 256-bit horizontal pass: pair `2q`
    /// broadcast over the low 128-bit lane, pair `2q + 1` (zero past the end) over the high
    /// one; `quads_per` per output sample.
    quads: Vec<[i32; 8]>,
    /// Quads per output sample (`stride / 2` pairs rounded up to even, halved).
    quads_per: usize,
    /// Weights per output sample: the widest support rounded up to even.
    stride: usize,
    /// The largest of `start` (bounds every read of the SIMD passes).
    max_start: usize,
}

impl Taps {
    /// PIL's `precompute_coeffs` for the triangle filter, then quantised so each sample's
    /// weights sum exactly to `1 << WEIGHT_BITS` (a flat image stays flat).
    fn new(src: u32, dst: u32) -> Self {
        let scale = src as f64 / dst as f64;
        let filter_scale = scale.max(1.0);
        let support = filter_scale; // triangle support 1.0 scaled
        let max_len = (support * 2.0).ceil() as usize + 1;
        let stride = max_len.next_multiple_of(2);
        let mut start = Vec::with_capacity(dst as usize);
        let mut len = Vec::with_capacity(dst as usize);
        let mut weights = vec![0i16; dst as usize * stride];
        let mut real = vec![0f64; max_len];
        let one = (1u32 << WEIGHT_BITS) as f64;
        for i in 0..dst as usize {
            let centre = (i as f64 + 0.5) * scale;
            let lo = ((centre - support + 0.5).floor().max(0.0)) as usize;
            let hi = ((centre + support + 0.5).floor() as usize).min(src as usize);
            let n = hi.saturating_sub(lo).clamp(1, max_len);
            let mut sum = 0.0;
            for (k, wk) in real[..n].iter_mut().enumerate() {
                let x = ((lo + k) as f64 - centre + 0.5) / filter_scale;
                *wk = (1.0 - x.abs()).max(0.0);
                sum += *wk;
            }
            let w = &mut weights[i * stride..i * stride + n];
            if sum <= 0.0 {
                w[0] = 1 << WEIGHT_BITS;
            } else {
                let mut total = 0i32;
                for (q, r) in w.iter_mut().zip(&real[..n]) {
                    *q = (r / sum * one).round() as i16;
                    total += i32::from(*q);
                }
                let biggest = (0..n).fold(0, |b, k| if real[k] > real[b] { k } else { b });
                // Put the rounding remainder on the largest tap.
                let fix = (1i32 << WEIGHT_BITS) - total;
                w[biggest] = (i32::from(w[biggest]) + fix).max(0) as i16;
            }
            start.push(lo.min(src.saturating_sub(1) as usize) as u32);
            len.push(n as u32);
        }
        let pairs: Vec<i32> = weights
            .chunks_exact(2)
            .map(|p| i32::from(p[0] as u16) | (i32::from(p[1]) << 16))
            .collect();
        let half = stride / 2;
        let quads_per = half.div_ceil(2);
        let mut quads = Vec::with_capacity(dst as usize * quads_per);
        for sample in pairs.chunks_exact(half) {
            for q in 0..quads_per {
                let (a, b) = (sample[2 * q], sample.get(2 * q + 1).copied().unwrap_or(0));
                quads.push([a, a, a, a, b, b, b, b]);
            }
        }
        Self {
            max_start: start.iter().copied().max().unwrap_or(0) as usize,
            start,
            len,
            weights,
            pairs,
            quads,
            quads_per,
            stride,
        }
    }

    /// First source index and the `stride` (padded) weights of output sample `i`.
    fn taps(&self, i: usize) -> (usize, &[i16]) {
        (
            self.start[i] as usize,
            &self.weights[i * self.stride..(i + 1) * self.stride],
        )
    }

    /// The weight quads of output sample `i` that hold real taps (all-zero quads of the
    /// padding are skipped).
    fn quads(&self, i: usize) -> &[[i32; 8]] {
        let used = (self.len[i] as usize).div_ceil(4);
        &self.quads[i * self.quads_per..i * self.quads_per + used]
    }

    /// The weight pairs of output sample `i` that hold real taps (at most `stride / 2`).
    fn pairs(&self, i: usize) -> &[i32] {
        let (half, used) = (self.stride / 2, (self.len[i] as usize).div_ceil(2));
        &self.pairs[i * half..i * half + used]
    }
}

/// Size pairs besides the current one whose taps [`ResizeScratch`] keeps.
const RECENT_TAPS: usize = 3;

/// Reusable buffers of the fixed-point resize: taps cached for the last (source, output)
/// size pair and one row of intermediates; nothing is allocated per frame once sizes repeat.
#[derive(Debug, Clone, Default)]
pub struct ResizeScratch {
    key: Option<[u32; 4]>,
    hx: Taps,
    vy: Taps,
    /// Taps of the last few other size pairs (at most `RECENT_TAPS`, oldest first).
    recent: Vec<([u32; 4], Taps, Taps)>,
    /// Byte offsets of the source rows of one output row's (padded) vertical taps.
    row_offsets: Vec<usize>,
    /// Byte offsets of the source rows the next output row adds (prefetched).
    ahead_offsets: Vec<usize>,
    /// Vertical-pass sums of one output row over the full source width (portable path).
    acc: Vec<i32>,
    /// The vertical pass of one output row, interleaved RGB with `MID_BITS` fractional bits,
    /// followed by a zero tail so padded horizontal taps and 8-lane loads stay in bounds.
    column: Vec<i16>,
    /// One output row as three planes: R, then G, then B (`dst_w` bytes each).
    planes: Vec<u8>,
}

impl ResizeScratch {
    fn prepare(&mut self, sw: u32, sh: u32, dw: u32, dh: u32) {
        let key = [sw, sh, dw, dh];
        if self.key != Some(key) {
            // A few streams of different sizes through one detector keep their taps.
            let (hx, vy) = match self.recent.iter().position(|e| e.0 == key) {
                Some(i) => {
                    let (_, hx, vy) = self.recent.remove(i);
                    (hx, vy)
                }
                None => (Taps::new(sw, dw), Taps::new(sh, dh)),
            };
            let old = (
                std::mem::replace(&mut self.hx, hx),
                std::mem::replace(&mut self.vy, vy),
            );
            if let Some(old_key) = self.key {
                if self.recent.len() >= RECENT_TAPS {
                    self.recent.remove(0); // least recently used
                }
                self.recent.push((old_key, old.0, old.1));
            }
            self.key = Some(key);
        }
        let src_row = sw as usize * 3;
        self.acc.resize(src_row, 0);
        // The last output's padded taps (quads: up to 2 more) read up to
        // `3 * (start + stride + 2) + 2`, start < sw.
        self.column.resize(src_row + 3 * self.hx.stride + 16, 0);
        self.column[src_row..].fill(0);
        self.row_offsets.resize(self.vy.stride, 0);
        self.ahead_offsets.reserve(self.vy.stride);
        self.planes.resize(dw as usize * 3, 0);
    }
}

/// Fixed-point separable PIL-style bilinear resize of an interleaved RGB8 image, one output
/// row at a time: vertical pass first (contiguous) keeping `MID_BITS` fractional bits, then
/// the horizontal pass rounded to 8 bits; `sink` receives each output row as three byte
/// planes or has it written as f32 ([`RowSink`]). Matches PIL's `resize(BILINEAR)` to within
/// one grey level. On x86_64 with AVX2 both passes use `vpmaddwd` (two taps per
/// multiply-add; the vertical one 512 bits wide with AVX-512BW); the portable path does the
/// same integer arithmetic, so all give the same bytes.
fn resize_rows(
    src: &image::RgbImage,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    sink: impl RowSink,
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx2")
    {
        // SAFETY: the CPU supports AVX-512BW and AVX2 (checked just above).
        unsafe { resize_rows_avx512(src, dst_w, dst_h, scratch, sink) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        unsafe { resize_rows_avx2(src, dst_w, dst_h, scratch, sink) };
        return;
    }
    resize_rows_with::<SIMD_NONE>(src, dst_w, dst_h, scratch, sink)
}

/// Kernel sets of [`resize_rows_with`]: portable, AVX2, AVX2 + an AVX-512BW vertical pass.
const SIMD_NONE: u8 = 0;
/// AVX2 kernels (both passes).
const SIMD_AVX2: u8 = 1;
/// The AVX-512BW vertical pass (twice the lanes of the AVX2 one), AVX2 horizontal pass.
const SIMD_AVX512: u8 = 2;

/// [`resize_rows_with`] with the AVX-512BW vertical pass, the rest as with AVX2.
///
/// # Safety
/// The CPU must support AVX-512BW and AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avx512f,avx512bw")]
unsafe fn resize_rows_avx512(
    src: &image::RgbImage,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    sink: impl RowSink,
) {
    resize_rows_with::<SIMD_AVX512>(src, dst_w, dst_h, scratch, sink)
}

/// [`resize_rows_with`] with the AVX2 kernels, the glue compiled with AVX2 too.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn resize_rows_avx2(
    src: &image::RgbImage,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    sink: impl RowSink,
) {
    resize_rows_with::<SIMD_AVX2>(src, dst_w, dst_h, scratch, sink)
}

/// The resize itself; `SIMD` selects the kernels (`SIMD_AVX2` only when called from
/// [`resize_rows_avx2`], `SIMD_AVX512` only from [`resize_rows_avx512`], i.e. after the CPU
/// check).
#[inline(always)]
fn resize_rows_with<const SIMD: u8>(
    src: &image::RgbImage,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    mut sink: impl RowSink,
) {
    let (sw, sh) = src.dimensions();
    if sw == 0 || sh == 0 || dst_w == 0 || dst_h == 0 {
        return;
    }
    scratch.prepare(sw, sh, dst_w, dst_h);
    let s = src.as_raw();
    let row_len = sw as usize * 3;
    let dw = dst_w as usize;
    let ResizeScratch {
        hx,
        vy,
        row_offsets,
        ahead_offsets,
        acc,
        column,
        planes,
        ..
    } = scratch;
    for y in 0..dst_h as usize {
        let (lo, _) = vy.taps(y);
        let last_row = sh as usize - 1;
        for (k, off) in row_offsets.iter_mut().enumerate() {
            // Padded taps (weight 0) reuse the last row so every offset is a real row.
            *off = (lo + k).min(last_row) * row_len;
        }
        // Rows that output row y + 2 reads and y + 1 does not: prefetched into L2 on the
        // way, two rows ahead so they arrive in time even from a loaded memory bus.
        ahead_offsets.clear();
        let end = |y: usize| (vy.start[y] + vy.len[y]) as usize;
        if y + 2 < dst_h as usize {
            ahead_offsets.extend((end(y + 1)..end(y + 2).min(last_row + 1)).map(|r| r * row_len));
        }
        let ahead = &ahead_offsets[..];
        #[cfg(not(target_arch = "x86_64"))]
        let _ = ahead; // prefetching is only done by the x86_64 kernels
        #[cfg(target_arch = "x86_64")]
        if SIMD == SIMD_AVX512 {
            // SAFETY: only on the path checked by `resize_rows`; every offset is a whole row
            // of `s` and `column` holds at least `row_len` values.
            unsafe { vertical_avx512(s, row_len, row_offsets, vy.pairs(y), ahead, column) };
        } else if SIMD == SIMD_AVX2 {
            // SAFETY: as above.
            unsafe { vertical_avx2(s, row_len, row_offsets, vy.pairs(y), ahead, column) };
        } else {
            vertical_portable(s, row_len, row_offsets, vy.taps(y).1, acc, column);
        }
        #[cfg(not(target_arch = "x86_64"))]
        vertical_portable(s, row_len, row_offsets, vy.taps(y).1, acc, column);
        let (r, gb) = planes.split_at_mut(dw);
        let (g, b) = gb.split_at_mut(dw);
        if !sink.wants_floats() {
            #[cfg(target_arch = "x86_64")]
            if SIMD != SIMD_NONE {
                // SAFETY: as above; `prepare` sized `column` for the padded taps plus 8 lanes.
                unsafe { horizontal_avx2(column, hx, [&mut *r, &mut *g, &mut *b], None) };
            } else {
                horizontal_portable(column, hx, [&mut *r, &mut *g, &mut *b]);
            }
            #[cfg(not(target_arch = "x86_64"))]
            horizontal_portable(column, hx, [&mut *r, &mut *g, &mut *b]);
            sink.byte_row(y, [&*r, &*g, &*b]);
        } else if let Some((floats, norm)) = sink.float_row(y) {
            #[cfg(target_arch = "x86_64")]
            if SIMD != SIMD_NONE {
                // SAFETY: as above.
                unsafe { horizontal_avx2(column, hx, [r, g, b], Some((floats, norm))) };
                continue;
            }
            horizontal_portable(column, hx, [&mut *r, &mut *g, &mut *b]);
            for (dst, row) in floats.into_iter().zip([&*r, &*g, &*b]) {
                bytes_to_f32(row, dst, norm);
            }
        }
    }
}

/// Receives the output rows of [`resize_rows`]: as three u8 planes, or written by the
/// horizontal pass straight into three f32 rows (`byte as f32 * norm`, the letterbox).
trait RowSink {
    /// Whether rows go to [`RowSink::float_row`] instead of [`RowSink::byte_row`].
    fn wants_floats(&self) -> bool;
    /// The R, G, B f32 rows of output row `y` and the factor applied to each byte.
    fn float_row(&mut self, y: usize) -> Option<([&mut [f32]; 3], f32)>;
    /// Output row `y` as R, G, B byte planes.
    fn byte_row(&mut self, y: usize, rows: [&[u8]; 3]);
}

/// A [`RowSink`] that hands each row's byte planes to a closure.
struct ByteRows<F: FnMut(usize, [&[u8]; 3])>(F);

impl<F: FnMut(usize, [&[u8]; 3])> RowSink for ByteRows<F> {
    fn wants_floats(&self) -> bool {
        false
    }
    fn float_row(&mut self, _y: usize) -> Option<([&mut [f32]; 3], f32)> {
        None
    }
    fn byte_row(&mut self, y: usize, rows: [&[u8]; 3]) {
        (self.0)(y, rows)
    }
}

/// A [`RowSink`] writing into the R, G, B planes of a letterbox tensor.
struct TensorRows<'a> {
    /// Planes of R, G, B (whatever their order in the tensor).
    planes: [&'a mut [f32]; 3],
    /// Tensor row length.
    input_w: usize,
    /// Where the resized image starts in the tensor.
    pad_px: [usize; 2],
    /// Resized width.
    width: usize,
    /// Factor applied to each byte (1 or 1/255).
    norm: f32,
}

impl RowSink for TensorRows<'_> {
    fn wants_floats(&self) -> bool {
        true
    }
    fn float_row(&mut self, y: usize) -> Option<([&mut [f32]; 3], f32)> {
        let at = (y + self.pad_px[1]) * self.input_w + self.pad_px[0];
        let end = at + self.width;
        let [r, g, b] = &mut self.planes;
        Some((
            [
                r.get_mut(at..end)?,
                g.get_mut(at..end)?,
                b.get_mut(at..end)?,
            ],
            self.norm,
        ))
    }
    fn byte_row(&mut self, _y: usize, _rows: [&[u8]; 3]) {}
}

/// Vertical pass, portable: `column[i] = round(Σ_k w_k · src[off_k + i] / 2^(14-7))`.
fn vertical_portable(
    s: &[u8],
    row_len: usize,
    row_offsets: &[usize],
    weights: &[i16],
    acc: &mut [i32],
    column: &mut [i16],
) {
    acc.fill(1 << (WEIGHT_BITS - MID_BITS - 1));
    for (&off, &wk) in row_offsets.iter().zip(weights) {
        if wk == 0 {
            continue;
        }
        let wk = i32::from(wk);
        for (a, &v) in acc.iter_mut().zip(&s[off..off + row_len]) {
            *a += i32::from(v) * wk;
        }
    }
    for (c, &a) in column.iter_mut().zip(acc.iter()) {
        *c = (a >> (WEIGHT_BITS - MID_BITS)) as i16;
    }
}

/// Horizontal pass, portable: each output channel is `round(Σ_k w_k · column / 2^21)`, at
/// most 255, written to its plane.
fn horizontal_portable(column: &[i16], hx: &Taps, planes: [&mut [u8]; 3]) {
    let shift = WEIGHT_BITS + MID_BITS;
    let [r, g, b] = planes;
    for (x, ((r, g), b)) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()).enumerate() {
        let (lo, w) = hx.taps(x);
        let px = &column[lo * 3..(lo + w.len()) * 3];
        let mut sum = [1i32 << (shift - 1); 3];
        for (&wk, p) in w.iter().zip(px.chunks_exact(3)) {
            for (s, &v) in sum.iter_mut().zip(p) {
                *s += i32::from(v) * i32::from(wk);
            }
        }
        let [sr, sg, sb] = sum.map(|v| (v >> shift).clamp(0, 255) as u8);
        (*r, *g, *b) = (sr, sg, sb);
    }
}

/// Vertical pass with AVX2: 16 bytes of the row at a time, two source rows per `vpmaddwd`
/// (bytes widened to i16 and interleaved with the next row's), all taps summed in registers
/// before one rounded store; the tail (< 16 bytes) is done like the portable pass.
///
/// # Safety
/// The CPU must support AVX2; `off + row_len <= s.len()` for every offset, and
/// `column.len() >= row_len`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn vertical_avx2(
    s: &[u8],
    row_len: usize,
    row_offsets: &[usize],
    pairs: &[i32],
    ahead: &[usize],
    column: &mut [i16],
) {
    use std::arch::x86_64::*;
    assert!(row_offsets.iter().all(|&o| o + row_len <= s.len()));
    assert!(ahead.iter().all(|&o| o + row_len <= s.len()));
    assert!(column.len() >= row_len && row_offsets.len() >= pairs.len() * 2);
    let shift = WEIGHT_BITS - MID_BITS;
    let round = _mm256_set1_epi32(1 << (shift - 1));
    let base = s.as_ptr();
    let mut i = 0;
    let out = column.as_mut_ptr();
    // Round, shift and pack two accumulators (values 0-3 and 4-7 of each 128-bit lane, as
    // `vpunpck*` left them) back into 16 ordered i16: at most 255·2⁷, no saturation.
    let pack = |lo: __m256i, hi: __m256i| {
        _mm256_packus_epi32(
            _mm256_srli_epi32::<{ (WEIGHT_BITS - MID_BITS) as i32 }>(lo),
            _mm256_srli_epi32::<{ (WEIGHT_BITS - MID_BITS) as i32 }>(hi),
        )
    };
    // 32 bytes per step: the row offsets and the weight broadcast serve four multiply-adds.
    while i + 32 <= row_len {
        if i % 64 == 0 {
            // Source rows a later output row adds: fetched while this one computes (the
            // 1080p frame does not fit the cache; without this the loads stall).
            for &o in ahead {
                // SAFETY: inside `s` (asserted); a prefetch never faults anyway.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(base.add(o + i) as *const i8) };
            }
        }
        let (mut lo0, mut hi0, mut lo1, mut hi1) = (round, round, round, round);
        for (j, &wp) in pairs.iter().enumerate() {
            // SAFETY: i + 32 <= row_len and each offset + row_len is inside `s` (asserted).
            let (a0, a1, b0, b1) = unsafe {
                let (pa, pb) = (
                    base.add(row_offsets[2 * j] + i),
                    base.add(row_offsets[2 * j + 1] + i),
                );
                (
                    _mm_loadu_si128(pa as *const __m128i),
                    _mm_loadu_si128(pa.add(16) as *const __m128i),
                    _mm_loadu_si128(pb as *const __m128i),
                    _mm_loadu_si128(pb.add(16) as *const __m128i),
                )
            };
            let (a0, a1) = (_mm256_cvtepu8_epi16(a0), _mm256_cvtepu8_epi16(a1));
            let (b0, b1) = (_mm256_cvtepu8_epi16(b0), _mm256_cvtepu8_epi16(b1));
            let w = _mm256_set1_epi32(wp);
            lo0 = _mm256_add_epi32(lo0, _mm256_madd_epi16(_mm256_unpacklo_epi16(a0, b0), w));
            hi0 = _mm256_add_epi32(hi0, _mm256_madd_epi16(_mm256_unpackhi_epi16(a0, b0), w));
            lo1 = _mm256_add_epi32(lo1, _mm256_madd_epi16(_mm256_unpacklo_epi16(a1, b1), w));
            hi1 = _mm256_add_epi32(hi1, _mm256_madd_epi16(_mm256_unpackhi_epi16(a1, b1), w));
        }
        // SAFETY: i + 32 <= row_len <= column.len().
        unsafe {
            _mm256_storeu_si256(out.add(i) as *mut __m256i, pack(lo0, hi0));
            _mm256_storeu_si256(out.add(i + 16) as *mut __m256i, pack(lo1, hi1));
        }
        i += 32;
    }
    while i + 16 <= row_len {
        let (mut lo, mut hi) = (round, round);
        for (j, &wp) in pairs.iter().enumerate() {
            // SAFETY: i + 16 <= row_len and each offset + row_len is inside `s` (asserted).
            let (a, b) = unsafe {
                (
                    _mm_loadu_si128(base.add(row_offsets[2 * j] + i) as *const __m128i),
                    _mm_loadu_si128(base.add(row_offsets[2 * j + 1] + i) as *const __m128i),
                )
            };
            let (a, b) = (_mm256_cvtepu8_epi16(a), _mm256_cvtepu8_epi16(b));
            let w = _mm256_set1_epi32(wp);
            lo = _mm256_add_epi32(lo, _mm256_madd_epi16(_mm256_unpacklo_epi16(a, b), w));
            hi = _mm256_add_epi32(hi, _mm256_madd_epi16(_mm256_unpackhi_epi16(a, b), w));
        }
        // SAFETY: i + 16 <= row_len <= column.len().
        unsafe { _mm256_storeu_si256(out.add(i) as *mut __m256i, pack(lo, hi)) };
        i += 16;
    }
    for (t, c) in column[..row_len].iter_mut().enumerate().skip(i) {
        let mut a = 1i32 << (shift - 1);
        for (j, &wp) in pairs.iter().enumerate() {
            let (w0, w1) = (i32::from(wp as i16), wp >> 16);
            a += i32::from(s[row_offsets[2 * j] + t]) * w0
                + i32::from(s[row_offsets[2 * j + 1] + t]) * w1;
        }
        *c = (a >> shift) as i16;
    }
}

/// Vertical pass with AVX-512BW: [`vertical_avx2`] with 512-bit registers (32 bytes of the
/// row widened to 32 i16 per source row and step); the tail (< 32 bytes) like the portable
/// pass. Same integer sums, so the same bytes.
///
/// # Safety
/// The CPU must support AVX-512BW; `off + row_len <= s.len()` for every offset, and
/// `column.len() >= row_len`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avx512f,avx512bw")]
unsafe fn vertical_avx512(
    s: &[u8],
    row_len: usize,
    row_offsets: &[usize],
    pairs: &[i32],
    ahead: &[usize],
    column: &mut [i16],
) {
    use std::arch::x86_64::*;
    assert!(row_offsets.iter().all(|&o| o + row_len <= s.len()));
    assert!(ahead.iter().all(|&o| o + row_len <= s.len()));
    assert!(column.len() >= row_len && row_offsets.len() >= pairs.len() * 2);
    let shift = WEIGHT_BITS - MID_BITS;
    let round = _mm512_set1_epi32(1 << (shift - 1));
    let base = s.as_ptr();
    let out = column.as_mut_ptr();
    let mut i = 0;
    while i + 32 <= row_len {
        if i % 64 == 0 {
            for &o in ahead {
                // SAFETY: inside `s` (asserted); a prefetch never faults anyway.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(base.add(o + i) as *const i8) };
            }
        }
        let (mut lo, mut hi) = (round, round);
        for (j, &wp) in pairs.iter().enumerate() {
            // SAFETY: i + 32 <= row_len and each offset + row_len is inside `s` (asserted).
            let (a, b) = unsafe {
                (
                    _mm256_loadu_si256(base.add(row_offsets[2 * j] + i) as *const __m256i),
                    _mm256_loadu_si256(base.add(row_offsets[2 * j + 1] + i) as *const __m256i),
                )
            };
            let (a, b) = (_mm512_cvtepu8_epi16(a), _mm512_cvtepu8_epi16(b));
            let w = _mm512_set1_epi32(wp);
            lo = _mm512_add_epi32(lo, _mm512_madd_epi16(_mm512_unpacklo_epi16(a, b), w));
            hi = _mm512_add_epi32(hi, _mm512_madd_epi16(_mm512_unpackhi_epi16(a, b), w));
        }
        // As with AVX2, per 128-bit lane: the in-lane pack restores the order.
        let v = _mm512_packus_epi32(
            _mm512_srli_epi32::<{ WEIGHT_BITS - MID_BITS }>(lo),
            _mm512_srli_epi32::<{ WEIGHT_BITS - MID_BITS }>(hi),
        );
        // SAFETY: i + 32 <= row_len <= column.len().
        unsafe { _mm512_storeu_si512(out.add(i) as *mut __m512i, v) };
        i += 32;
    }
    for (t, c) in column[..row_len].iter_mut().enumerate().skip(i) {
        let mut a = 1i32 << (shift - 1);
        for (j, &wp) in pairs.iter().enumerate() {
            let (w0, w1) = (i32::from(wp as i16), wp >> 16);
            a += i32::from(s[row_offsets[2 * j] + t]) * w0
                + i32::from(s[row_offsets[2 * j + 1] + t]) * w1;
        }
        *c = (a >> shift) as i16;
    }
}

/// Horizontal pass with AVX2 (128-bit lanes): per output pixel, two source pixels at a time:
/// one load of 8 i16 (`R G B R' G' B' . .`), a shuffle to `R R' G G' B B' 0 0` and one
/// `vpmaddwd` with the tap pair, giving the three channel sums together; then round, shift,
/// saturate to u8 and store into the three planes.
///
/// # Safety
/// The CPU must support AVX2; `column` must extend at least `3 * hx.stride + 8` values past
/// the last source pixel (as `ResizeScratch::prepare` sizes it).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn horizontal_avx2(
    column: &[i16],
    hx: &Taps,
    planes: [&mut [u8]; 3],
    mut floats: Option<([&mut [f32]; 3], f32)>,
) {
    use std::arch::x86_64::*;
    let [r, g, b] = planes;
    let mut dw = r.len().min(g.len()).min(b.len());
    if let Some(([fr, fg, fb], _)) = &floats {
        dw = dw.min(fr.len()).min(fg.len()).min(fb.len());
    }
    // Reads of output x end at 3·start + 12·quads + 2 ≤ 3·(max_start + 4·quads_per) + 2.
    assert!(3 * (hx.max_start + 4 * hx.quads_per) + 2 <= column.len());
    assert!(dw <= hx.start.len());
    let shuffle = _mm256_setr_epi8(
        0, 1, 6, 7, 2, 3, 8, 9, 4, 5, 10, 11, -1, -1, -1, -1, //
        0, 1, 6, 7, 2, 3, 8, 9, 4, 5, 10, 11, -1, -1, -1, -1,
    );
    // Bytes `R0 G0 B0 0 R1 G1 B1 0 ...` → `R0 R1 R2 R3 G0 .. G3 B0 .. B3`.
    let planar = _mm_setr_epi8(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, -1, -1, -1, -1);
    let round = _mm_set1_epi32(1 << (WEIGHT_BITS + MID_BITS - 1));
    let base = column.as_ptr();
    // The three channel sums of output x, shifted back to 0..=255 (one i32 lane each): four
    // taps per step, pixels k, k+1 in the low lane and k+2, k+3 in the high lane.
    let pixel = |x: usize| {
        let lo = hx.start[x] as usize;
        let mut acc = _mm256_setzero_si256();
        for (q, w) in hx.quads(x).iter().enumerate() {
            // SAFETY: inside `column` (asserted above); `w` is 8 i32 = 32 bytes.
            let (v, w) = unsafe {
                let p = base.add(3 * lo + 12 * q);
                (
                    _mm256_loadu2_m128i(p.add(6) as *const __m128i, p as *const __m128i),
                    _mm256_loadu_si256(w.as_ptr() as *const __m256i),
                )
            };
            let v = _mm256_shuffle_epi8(v, shuffle);
            acc = _mm256_add_epi32(acc, _mm256_madd_epi16(v, w));
        }
        let sum = _mm_add_epi32(
            _mm256_castsi256_si128(acc),
            _mm256_extracti128_si256::<1>(acc),
        );
        _mm_srli_epi32::<{ (WEIGHT_BITS + MID_BITS) as i32 }>(_mm_add_epi32(sum, round))
    };
    let mut x = 0;
    // Four pixels at a time: saturate to bytes, regroup per channel, three 4-byte stores.
    while x + 4 <= dw {
        let (p0, p1, p2, p3) = (pixel(x), pixel(x + 1), pixel(x + 2), pixel(x + 3));
        let bytes = _mm_packus_epi16(_mm_packus_epi32(p0, p1), _mm_packus_epi32(p2, p3));
        let v = _mm_shuffle_epi8(bytes, planar);
        if let Some(([fr, fg, fb], norm)) = &mut floats {
            // `byte as f32 * norm` four at a time (the same IEEE operations as the scalar).
            let n = _mm_set1_ps(*norm);
            let to_f32 = |v: __m128i| _mm_mul_ps(_mm_cvtepi32_ps(_mm_cvtepu8_epi32(v)), n);
            for (dst, v) in [
                (&mut fr[x..x + 4], v),
                (&mut fg[x..x + 4], _mm_srli_si128::<4>(v)),
                (&mut fb[x..x + 4], _mm_srli_si128::<8>(v)),
            ] {
                // SAFETY: `dst` is 4 f32 long (the slice above is bounds-checked).
                unsafe { _mm_storeu_ps(dst.as_mut_ptr(), to_f32(v)) };
            }
        } else {
            r[x..x + 4].copy_from_slice(&_mm_cvtsi128_si32(v).to_le_bytes());
            g[x..x + 4].copy_from_slice(&_mm_extract_epi32::<1>(v).to_le_bytes());
            b[x..x + 4].copy_from_slice(&_mm_extract_epi32::<2>(v).to_le_bytes());
        }
        x += 4;
    }
    while x < dw {
        let p = pixel(x);
        let zero = _mm_setzero_si128();
        let rgb = _mm_cvtsi128_si32(_mm_packus_epi16(_mm_packus_epi32(p, zero), zero)) as u32;
        let px = [rgb as u8, (rgb >> 8) as u8, (rgb >> 16) as u8];
        if let Some(([fr, fg, fb], norm)) = &mut floats {
            (fr[x], fg[x], fb[x]) = (
                f32::from(px[0]) * *norm,
                f32::from(px[1]) * *norm,
                f32::from(px[2]) * *norm,
            );
        } else {
            (r[x], g[x], b[x]) = (px[0], px[1], px[2]);
        }
        x += 1;
    }
}

/// Resizes an interleaved RGB8 image with the PIL-style bilinear filter into `dst`
/// (`dst_w*dst_h*3` bytes), with the same fixed-point code as [`letterbox_into`].
pub fn resize_rgb_bilinear(
    src: &image::RgbImage,
    dst_w: u32,
    dst_h: u32,
    scratch: &mut ResizeScratch,
    dst: &mut Vec<u8>,
) {
    let row_len = dst_w as usize * 3;
    dst.clear();
    dst.resize(dst_h as usize * row_len, 0);
    let sink = ByteRows(|y, [r, g, b]: [&[u8]; 3]| {
        let out = &mut dst[y * row_len..(y + 1) * row_len];
        for (((o, &r), &g), &b) in out.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
            o.copy_from_slice(&[r, g, b]);
        }
    });
    resize_rows(src, dst_w, dst_h, scratch, sink);
}

/// Letterboxes `image` into a planar NCHW f32 tensor of `input_w`×`input_h` (written into
/// `tensor`, reused between frames): the resize writes each output row straight into the
/// three channel planes, and only the padding is filled separately. Returns where the
/// image landed.
pub fn letterbox_into(
    image: &image::RgbImage,
    input_w: u32,
    input_h: u32,
    style: Letterbox,
    scratch: &mut ResizeScratch,
    tensor: &mut Vec<f32>,
) -> LetterboxTransform {
    let t = LetterboxTransform::new(image.width(), image.height(), input_w, input_h, style);
    let [rw, rh] = t.resized_size;
    let (iw, plane) = (input_w as usize, input_w as usize * input_h as usize);
    let (pad_value, norm, bgr) = match style {
        Letterbox::YoloxTopLeftBgr => (114.0, 1.0, true),
        Letterbox::CentredRgbUnit => (114.0 / 255.0, 1.0 / 255.0, false),
    };
    // Same length every frame: no allocation after the first.
    tensor.resize(plane * 3, pad_value);
    let (px, py) = (t.pad_px[0] as usize, t.pad_px[1] as usize);
    let (rw, rh) = (rw as usize, rh as usize);
    for c in 0..3 {
        let out = &mut tensor[c * plane..(c + 1) * plane];
        for (y, orow) in out.chunks_exact_mut(iw).enumerate() {
            if y < py || y >= py + rh {
                orow.fill(pad_value);
            } else {
                orow[..px].fill(pad_value);
                orow[px + rw..].fill(pad_value);
            }
        }
    }
    let (first, rest) = tensor.split_at_mut(plane);
    let (second, third) = rest.split_at_mut(plane);
    let planes: [&mut [f32]; 3] = if bgr {
        [third, second, first] // plane of R, G, B
    } else {
        [first, second, third]
    };
    let sink = TensorRows {
        planes,
        input_w: iw,
        pad_px: [px, py],
        width: rw,
        norm,
    };
    resize_rows(image, rw as u32, rh as u32, scratch, sink);
    t
}

/// `out[i] = row[i] as f32 * norm`: the same value a 256-entry table would hold, computed
/// 8 lanes at a time instead of gathered.
#[inline(always)]
fn bytes_to_f32(row: &[u8], out: &mut [f32], norm: f32) {
    for (o, &v) in out.iter_mut().zip(row) {
        *o = f32::from(v) * norm;
    }
}

// ---------------------------------------------------------------------------------------------
// Decoding and NMS
// ---------------------------------------------------------------------------------------------

/// Decoding thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecodeParams {
    /// Minimum score kept (YOLOX: obj × cls).
    pub score_threshold: f32,
    /// IoU above which a lower-scored box of the same class is suppressed.
    pub nms_iou: f32,
    /// Cap on candidates entering NMS (highest scores kept; bounded work per frame).
    pub max_candidates: usize,
    /// Cap on detections returned per frame.
    pub max_detections: usize,
}

impl Default for DecodeParams {
    /// Defaults of the reference run (`reference_detections.json`): score > 0.3, NMS 0.45.
    fn default() -> Self {
        Self {
            score_threshold: 0.3,
            nms_iou: 0.45,
            max_candidates: 2000,
            max_detections: 300,
        }
    }
}

/// Decodes a YOLOX output `[N, 5+nc]` (row-major `data`) on the grids of strides 8, 16, 32
/// for an `input_w`×`input_h` input; boxes in input pixels.
pub fn decode_yolox(
    data: &[f32],
    rows: usize,
    cols: usize,
    input_w: u32,
    input_h: u32,
    params: &DecodeParams,
) -> Result<Vec<ModelDetection>, DetectError> {
    let mut grids = Vec::new();
    for stride in [8u32, 16, 32] {
        grids.push((stride, input_w / stride, input_h / stride));
    }
    let expected: usize = grids.iter().map(|(_, gw, gh)| (*gw * *gh) as usize).sum();
    if expected != rows || cols < 6 || data.len() < rows * cols {
        return Err(DetectError::UnsupportedModel {
            message: format!(
                "YOLOX output [{rows}, {cols}] does not match the {expected} grid cells of a \
                 {input_w}x{input_h} input"
            ),
        });
    }
    let nc = cols - 5;
    let mut out = Vec::new();
    let mut row = 0usize;
    for (stride, gw, gh) in grids {
        let s = stride as f32;
        for gy in 0..gh {
            for gx in 0..gw {
                let r = &data[row * cols..(row + 1) * cols];
                row += 1;
                let obj = r[4];
                if obj < params.score_threshold {
                    continue;
                }
                let (mut best, mut best_c) = (0f32, 0usize);
                for (c, &v) in r[5..5 + nc].iter().enumerate() {
                    if v > best {
                        best = v;
                        best_c = c;
                    }
                }
                let score = obj * best;
                if score <= params.score_threshold {
                    continue;
                }
                let cx = (r[0] + gx as f32) * s;
                let cy = (r[1] + gy as f32) * s;
                let w = r[2].exp() * s;
                let h = r[3].exp() * s;
                out.push(ModelDetection {
                    model_class: best_c as u16,
                    score,
                    bbox_px: [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0],
                });
            }
        }
    }
    Ok(out)
}

/// Decodes a YOLOv8/YOLO11 output `[4+nc, N]` (row-major `data`): boxes in input pixels.
pub fn decode_yolov8(
    data: &[f32],
    channels: usize,
    candidates: usize,
    params: &DecodeParams,
) -> Result<Vec<ModelDetection>, DetectError> {
    if channels < 5 || data.len() < channels * candidates {
        return Err(DetectError::UnsupportedModel {
            message: format!("YOLOv8 output [{channels}, {candidates}] too small"),
        });
    }
    let nc = channels - 4;
    // Column-wise best class: walk class rows (contiguous) to stay cache friendly.
    let mut best = vec![0f32; candidates];
    let mut best_c = vec![0u16; candidates];
    for c in 0..nc {
        let row = &data[(4 + c) * candidates..(5 + c) * candidates];
        for (i, &v) in row.iter().enumerate() {
            if v > best[i] {
                best[i] = v;
                best_c[i] = c as u16;
            }
        }
    }
    let mut out = Vec::new();
    for i in 0..candidates {
        if best[i] <= params.score_threshold {
            continue;
        }
        let cx = data[i];
        let cy = data[candidates + i];
        let w = data[2 * candidates + i];
        let h = data[3 * candidates + i];
        out.push(ModelDetection {
            model_class: best_c[i],
            score: best[i],
            bbox_px: [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0],
        });
    }
    Ok(out)
}

/// Intersection over union of two `[x0, y0, x1, y1]` boxes (0 when either is empty).
pub fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area_a = (a[2] - a[0]).max(0.0) * (a[3] - a[1]).max(0.0);
    let area_b = (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0);
    let union = area_a + area_b - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

/// Class-aware greedy NMS: highest score first; a box suppresses later boxes of the same
/// class whose IoU with it exceeds `params.nms_iou`. Output sorted by descending score.
pub fn nms_class_aware(
    mut dets: Vec<ModelDetection>,
    params: &DecodeParams,
) -> Vec<ModelDetection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    dets.truncate(params.max_candidates);
    let mut kept: Vec<ModelDetection> = Vec::new();
    for d in dets {
        if kept.len() >= params.max_detections {
            break;
        }
        let suppressed = kept.iter().any(|k| {
            k.model_class == d.model_class && iou(&k.bbox_px, &d.bbox_px) > params.nms_iou
        });
        if !suppressed {
            kept.push(d);
        }
    }
    kept
}

// ---------------------------------------------------------------------------------------------
// ONNX Runtime detector
// ---------------------------------------------------------------------------------------------

/// Configuration of the ONNX Runtime detector. The model file is configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrtDetectorConfig {
    /// Path of the `.onnx` file.
    pub model: PathBuf,
    /// Output layout; guessed from the output shape when absent.
    #[serde(default)]
    pub layout: Option<OutputLayout>,
    /// Input style; YOLOX → top-left BGR 0–255, YOLOv8 → centred RGB /255 when absent.
    #[serde(default)]
    pub letterbox: Option<Letterbox>,
    /// Model class names; COCO-80 when absent.
    #[serde(default)]
    pub model_classes: Option<Vec<String>>,
    /// Model class → site class map.
    #[serde(default)]
    pub class_map: ClassMapConfig,
    /// Thresholds.
    #[serde(default)]
    pub decode: DecodeParams,
    /// ONNX Runtime intra-op threads (1 = one core, as on the box's budget).
    #[serde(default = "default_threads")]
    pub intra_threads: usize,
}

fn default_threads() -> usize {
    1
}

impl OrtDetectorConfig {
    /// Config with defaults for a model file.
    pub fn new(model: impl Into<PathBuf>) -> Self {
        Self {
            model: model.into(),
            layout: None,
            letterbox: None,
            model_classes: None,
            class_map: ClassMapConfig::default(),
            decode: DecodeParams::default(),
            intra_threads: default_threads(),
        }
    }
}

/// Milliseconds spent in each part of one detection.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DetectTimings {
    /// Letterbox: resize, colour order, NCHW float.
    pub preprocess_ms: f64,
    /// ONNX Runtime `run`.
    pub inference_ms: f64,
    /// Decode, NMS, back to image pixels.
    pub postprocess_ms: f64,
}

/// The process-wide ONNX Runtime environment (ONNX Runtime allows one per process).
static ORT_ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();

/// Loads ONNX Runtime from `ORT_DYLIB_PATH` once per process.
fn ort_environment() -> Result<&'static ort::environment::Environment, DetectError> {
    let path = match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => {
            return Err(DetectError::RuntimeMissing {
                reason: "ORT_DYLIB_PATH is not set".into(),
            })
        }
    };
    if !path.is_file() {
        return Err(DetectError::RuntimeMissing {
            reason: format!("ORT_DYLIB_PATH={} does not exist", path.display()),
        });
    }
    let env = ORT_ENV.get_or_init(|| {
        ort::init_from(&path)
            .map_err(|e| e.to_string())
            .and_then(|b| {
                b.with_name("edge")
                    .with_telemetry(false)
                    .build()
                    .map_err(|e| e.to_string())
            })
    });
    env.as_ref().map_err(|message| DetectError::RuntimeInit {
        path: path.clone(),
        message: message.clone(),
    })
}

/// YOLO through ONNX Runtime: letterbox → session → decode → NMS → class map.
pub struct OrtDetector {
    session: ort::session::Session,
    input_w: u32,
    input_h: u32,
    layout: OutputLayout,
    letterbox: Letterbox,
    decode: DecodeParams,
    class_map: ClassMap,
    resize: ResizeScratch,
    tensor: Vec<f32>,
    last_timings: DetectTimings,
}

impl std::fmt::Debug for OrtDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OrtDetector")
            .field("input", &(self.input_w, self.input_h))
            .field("layout", &self.layout)
            .field("letterbox", &self.letterbox)
            .finish_non_exhaustive()
    }
}

impl OrtDetector {
    /// Loads the model; needs ONNX Runtime (`eval "$(scripts/setup)"`).
    pub fn new(config: &OrtDetectorConfig) -> Result<Self, DetectError> {
        let env = ort_environment()?;
        let model_err = |e: ort::Error| DetectError::ModelLoad {
            path: config.model.clone(),
            message: e.to_string(),
        };
        if !config.model.is_file() {
            return Err(DetectError::ModelLoad {
                path: config.model.clone(),
                message: "file not found".into(),
            });
        }
        let session = ort::session::Session::builder(env)
            .map_err(model_err)?
            .with_intra_threads(config.intra_threads.max(1))
            .map_err(|e| model_err(e.into()))?
            .commit_from_file(&config.model)
            .map_err(model_err)?;
        let input_shape: Vec<i64> = session
            .inputs()
            .first()
            .and_then(|i| {
                i.dtype()
                    .tensor_shape()
                    .map(|s| s.iter().copied().collect())
            })
            .ok_or_else(|| DetectError::UnsupportedModel {
                message: "model has no tensor input".into(),
            })?;
        let (input_h, input_w) = match input_shape.as_slice() {
            [_, 3, h, w] => (
                if *h > 0 { *h as u32 } else { 640 },
                if *w > 0 { *w as u32 } else { 640 },
            ),
            other => {
                return Err(DetectError::UnsupportedModel {
                    message: format!("input shape {other:?}, expected [1, 3, H, W]"),
                })
            }
        };
        let output_shape: Vec<i64> = session
            .outputs()
            .first()
            .and_then(|o| {
                o.dtype()
                    .tensor_shape()
                    .map(|s| s.iter().copied().collect())
            })
            .ok_or_else(|| DetectError::UnsupportedModel {
                message: "model has no tensor output".into(),
            })?;
        let layout = match config.layout {
            Some(l) => l,
            None => OutputLayout::from_shape(&output_shape)?,
        };
        let letterbox = config.letterbox.unwrap_or(match layout {
            OutputLayout::Yolox => Letterbox::YoloxTopLeftBgr,
            OutputLayout::Yolov8 => Letterbox::CentredRgbUnit,
        });
        let model_classes = config
            .model_classes
            .clone()
            .unwrap_or_else(|| COCO_CLASSES.iter().map(|s| s.to_string()).collect());
        let class_map = ClassMap::new(&config.class_map, &model_classes)?;
        Ok(Self {
            session,
            input_w,
            input_h,
            layout,
            letterbox,
            decode: config.decode,
            class_map,
            resize: ResizeScratch::default(),
            tensor: Vec::new(),
            last_timings: DetectTimings::default(),
        })
    }

    /// The class map in use (model and site class names).
    pub fn class_map(&self) -> &ClassMap {
        &self.class_map
    }

    /// Model input size `[w, h]`.
    pub fn input_size(&self) -> [u32; 2] {
        [self.input_w, self.input_h]
    }

    /// The output layout in use.
    pub fn layout(&self) -> OutputLayout {
        self.layout
    }

    /// Timings of the last call.
    pub fn last_timings(&self) -> DetectTimings {
        self.last_timings
    }

    /// Detections with model classes (before the class map), in image pixels.
    pub fn detect_model_classes(
        &mut self,
        image: &image::RgbImage,
    ) -> Result<Vec<ModelDetection>, DetectError> {
        let (w, h) = image.dimensions();
        if w == 0 || h == 0 {
            return Err(DetectError::EmptyImage {
                width: w,
                height: h,
            });
        }
        let t0 = Instant::now();
        let transform = letterbox_into(
            image,
            self.input_w,
            self.input_h,
            self.letterbox,
            &mut self.resize,
            &mut self.tensor,
        );
        let t1 = Instant::now();
        let shape = [1usize, 3, self.input_h as usize, self.input_w as usize];
        let infer_err = |e: ort::Error| DetectError::Inference {
            message: e.to_string(),
        };
        let input = ort::value::TensorRef::from_array_view((shape, self.tensor.as_slice()))
            .map_err(infer_err)?;
        let outputs = self.session.run(ort::inputs![input]).map_err(infer_err)?;
        let (out_shape, data) = outputs[0].try_extract_tensor::<f32>().map_err(infer_err)?;
        let out_shape: Vec<i64> = out_shape.iter().copied().collect();
        let t2 = Instant::now();
        let (a, b) = match out_shape.as_slice() {
            [1, a, b] => (*a as usize, *b as usize),
            other => {
                return Err(DetectError::UnsupportedModel {
                    message: format!("output shape {other:?} at run time"),
                })
            }
        };
        let raw = match self.layout {
            OutputLayout::Yolox => {
                decode_yolox(data, a, b, self.input_w, self.input_h, &self.decode)?
            }
            OutputLayout::Yolov8 => decode_yolov8(data, a, b, &self.decode)?,
        };
        let mut kept = nms_class_aware(raw, &self.decode);
        for d in &mut kept {
            d.bbox_px = transform.image_from_input(d.bbox_px, w, h);
        }
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        self.last_timings = DetectTimings {
            preprocess_ms: ms(t0, t1),
            inference_ms: ms(t1, t2),
            postprocess_ms: ms(t2, t3),
        };
        Ok(kept)
    }
}

impl ObjectDetector for OrtDetector {
    fn detect(&mut self, image: &image::RgbImage) -> Result<Vec<PixelDetection>, DetectError> {
        let dets = self.detect_model_classes(image)?;
        Ok(self.class_map.apply(&dets))
    }

    fn site_classes(&self) -> Vec<String> {
        self.class_map.site_classes().to_vec()
    }
}

/// Whether a path looks like an ONNX model (for CLI checks).
pub fn is_onnx(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("onnx"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn det(c: u16, s: f32, b: [f32; 4]) -> ModelDetection {
        ModelDetection {
            model_class: c,
            score: s,
            bbox_px: b,
        }
    }

    #[test]
    fn nms_suppresses_same_class_only() {
        let p = DecodeParams::default();
        let dets = vec![
            det(0, 0.9, [0.0, 0.0, 10.0, 10.0]),
            det(0, 0.8, [1.0, 1.0, 11.0, 11.0]),
            det(1, 0.7, [1.0, 1.0, 11.0, 11.0]),
            det(0, 0.6, [50.0, 50.0, 60.0, 60.0]),
        ];
        let kept = nms_class_aware(dets, &p);
        assert_eq!(kept.len(), 3);
        assert_eq!(kept[0].score, 0.9);
        assert_eq!(kept[1].model_class, 1);
        assert_eq!(kept[2].score, 0.6);
    }

    #[test]
    fn layout_from_shape() {
        assert_eq!(
            OutputLayout::from_shape(&[1, 3549, 85]).unwrap(),
            OutputLayout::Yolox
        );
        assert_eq!(
            OutputLayout::from_shape(&[1, 84, 8400]).unwrap(),
            OutputLayout::Yolov8
        );
        assert!(OutputLayout::from_shape(&[1, 84]).is_err());
    }

    #[test]
    fn yolox_grid_decode_places_box() {
        // 32x32 input: grids 4x4 (s8), 2x2 (s16), 1x1 (s32) = 21 rows, 1 class.
        let (rows, cols) = (21, 6);
        let mut data = vec![0f32; rows * cols];
        // Row 5 = stride 8, gx=1, gy=1. dx=dy=0.5 → centre (12, 12); log w = ln 2 → w = 16.
        let r = &mut data[5 * cols..6 * cols];
        r.copy_from_slice(&[0.5, 0.5, 2f32.ln(), 2f32.ln(), 0.9, 0.8]);
        let out = decode_yolox(&data, rows, cols, 32, 32, &DecodeParams::default()).unwrap();
        assert_eq!(out.len(), 1);
        let b = out[0].bbox_px;
        for (got, want) in b.iter().zip([4.0, 4.0, 20.0, 20.0]) {
            assert!((got - want).abs() < 1e-4, "{b:?}");
        }
        assert!((out[0].score - 0.72).abs() < 1e-6);
        assert!(decode_yolox(&data, 20, cols, 32, 32, &DecodeParams::default()).is_err());
    }

    #[test]
    fn yolov8_decode_picks_best_class() {
        // 2 classes, 3 candidates.
        let n = 3;
        let mut data = vec![0f32; 6 * n];
        data[1] = 50.0; // cx
        data[n + 1] = 40.0; // cy
        data[2 * n + 1] = 20.0; // w
        data[3 * n + 1] = 10.0; // h
        data[4 * n + 1] = 0.2;
        data[5 * n + 1] = 0.7;
        let out = decode_yolov8(&data, 6, n, &DecodeParams::default()).unwrap();
        assert_eq!(out, vec![det(1, 0.7, [40.0, 35.0, 60.0, 45.0])]);
    }

    #[test]
    fn class_map_drops_unmapped_and_rejects_unknown() {
        let model: Vec<String> = COCO_CLASSES.iter().map(|s| s.to_string()).collect();
        let map = ClassMap::new(&ClassMapConfig::default(), &model).unwrap();
        assert_eq!(map.site_class(0), Some(0)); // person → worker
        assert_eq!(map.site_class(2), Some(1)); // car → vehicle
        assert_eq!(map.site_class(7), Some(2)); // truck → truck
        assert_eq!(map.site_class(16), None); // dog dropped
        let mut cfg = ClassMapConfig {
            unmapped_as: Some("other".into()),
            ..ClassMapConfig::default()
        };
        let map = ClassMap::new(&cfg, &model).unwrap();
        assert_eq!(map.site_class(16), Some(5));
        cfg.map.insert("dog".into(), "wolf".into());
        assert!(matches!(
            ClassMap::new(&cfg, &model),
            Err(DetectError::UnknownSiteClass { .. })
        ));
    }

    #[test]
    fn letterbox_yolox_top_left_bgr() {
        let img = image::RgbImage::from_fn(8, 4, |_, _| image::Rgb([10, 20, 30]));
        let (mut r, mut t) = (ResizeScratch::default(), Vec::new());
        let lb = letterbox_into(&img, 16, 16, Letterbox::YoloxTopLeftBgr, &mut r, &mut t);
        assert_eq!(lb.scale, 2.0);
        assert_eq!(lb.resized_size, [16, 8]);
        assert_eq!(t[0], 30.0); // B first
        assert_eq!(t[256], 20.0);
        assert_eq!(t[512 + 15 * 16], 114.0); // padding below
        let lb = letterbox_into(&img, 16, 16, Letterbox::CentredRgbUnit, &mut r, &mut t);
        assert_eq!(lb.pad_px, [0.0, 4.0]);
        assert_eq!(t[0], 114.0 / 255.0);
        assert!((t[4 * 16] - 10.0 / 255.0).abs() < 1e-6);
        let back = lb.image_from_input([0.0, 4.0, 16.0, 12.0], 8, 4);
        assert_eq!(back, [0.0, 0.0, 8.0, 4.0]);
    }

    #[test]
    fn resize_downscale_averages() {
        // A 1-px checker averaged 2:1 becomes flat grey.
        let img = image::RgbImage::from_fn(8, 8, |x, y| {
            if (x + y) % 2 == 0 {
                image::Rgb([0, 0, 0])
            } else {
                image::Rgb([200, 200, 200])
            }
        });
        let mut out = Vec::new();
        resize_rgb_bilinear(&img, 4, 4, &mut ResizeScratch::default(), &mut out);
        for v in &out[12..36] {
            assert!((*v as i32 - 100).abs() <= 15, "{v}");
        }
    }

    #[test]
    fn fixed_point_resize_keeps_flat_flat_and_matches_float_filter() {
        // A big downscale keeps a flat colour exactly flat (weights sum to 1 exactly).
        let flat = image::RgbImage::from_pixel(1920, 1080, image::Rgb([7, 99, 200]));
        let (mut scratch, mut out) = (ResizeScratch::default(), Vec::new());
        resize_rgb_bilinear(&flat, 416, 234, &mut scratch, &mut out);
        assert!(out.chunks_exact(3).all(|p| p == [7, 99, 200]));
        // On a ramp the result is within one grey level of the float triangle filter.
        let (sw, sh, dw, dh) = (97u32, 61u32, 40u32, 25u32);
        let img = image::RgbImage::from_fn(sw, sh, |x, y| {
            image::Rgb([(x * 2 + y) as u8, (y * 4) as u8, ((x * y) % 256) as u8])
        });
        resize_rgb_bilinear(&img, dw, dh, &mut scratch, &mut out);
        let tri = |src: u32, dst: u32, i: u32| -> Vec<(u32, f64)> {
            let scale = src as f64 / dst as f64;
            let fs = scale.max(1.0);
            let c = (i as f64 + 0.5) * scale;
            let taps: Vec<(u32, f64)> = (0..src)
                .map(|j| (j, (1.0 - ((j as f64 - c + 0.5) / fs).abs()).max(0.0)))
                .filter(|t| t.1 > 0.0)
                .collect();
            let sum: f64 = taps.iter().map(|t| t.1).sum();
            taps.into_iter().map(|(j, w)| (j, w / sum)).collect()
        };
        for y in 0..dh {
            for x in 0..dw {
                for c in 0..3 {
                    let mut want = 0.0;
                    for (sy, wy) in tri(sh, dh, y) {
                        for (sx, wx) in tri(sw, dw, x) {
                            want += wy * wx * img.get_pixel(sx, sy)[c] as f64;
                        }
                    }
                    let got = out[((y * dw + x) * 3 + c as u32) as usize] as f64;
                    assert!((got - want).abs() <= 1.0, "({x},{y},{c}) {got} vs {want}");
                }
            }
        }
    }

    /// Interleaves the three planes of each output row into `out`.
    fn collect_rows(out: &mut [u8], row_len: usize) -> impl RowSink + '_ {
        ByteRows(move |y, [r, g, b]: [&[u8]; 3]| {
            let o = &mut out[y * row_len..(y + 1) * row_len];
            for (((o, &r), &g), &b) in o.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
                o.copy_from_slice(&[r, g, b]);
            }
        })
    }

    /// Runs the portable kernels (the reference the SIMD kernels must match byte for byte).
    fn resize_portable(src: &image::RgbImage, dw: u32, dh: u32) -> Vec<u8> {
        let mut out = vec![0u8; (dw * dh * 3) as usize];
        let sink = collect_rows(&mut out, dw as usize * 3);
        resize_rows_with::<SIMD_NONE>(src, dw, dh, &mut ResizeScratch::default(), sink);
        out
    }

    /// Runs the AVX2 kernels even where AVX-512 would be dispatched; `None` without AVX2.
    fn resize_avx2_only(src: &image::RgbImage, dw: u32, dh: u32) -> Option<Vec<u8>> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            let mut out = vec![0u8; (dw * dh * 3) as usize];
            let sink = collect_rows(&mut out, dw as usize * 3);
            // SAFETY: AVX2 is supported (checked above).
            unsafe { resize_rows_avx2(src, dw, dh, &mut ResizeScratch::default(), sink) };
            return Some(out);
        }
        None
    }

    #[test]
    fn dispatched_resize_equals_portable_at_1080p() {
        // The camera case: 1920×1080 → 416×234, a noisy image so every tap matters.
        let img = image::RgbImage::from_fn(1920, 1080, |x, y| {
            let h = (x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503)) >> 7;
            image::Rgb([h as u8, (h >> 8) as u8, (x / 8 + y / 4) as u8])
        });
        let mut out = Vec::new();
        resize_rgb_bilinear(&img, 416, 234, &mut ResizeScratch::default(), &mut out);
        let portable = resize_portable(&img, 416, 234);
        assert!(out == portable, "dispatched and portable differ");
        if let Some(avx2) = resize_avx2_only(&img, 416, 234) {
            assert!(avx2 == portable, "AVX2 and portable differ");
        }
    }

    #[test]
    fn letterbox_tensor_equals_portable_bytes_scaled() {
        // The SIMD horizontal pass writes f32 straight into the tensor: the values must be
        // exactly the portable bytes times the norm, in the right plane and place.
        let img = image::RgbImage::from_fn(1920, 1080, |x, y| {
            let h = (x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503)) >> 9;
            image::Rgb([h as u8, (h >> 8) as u8, (x / 8 + y / 4) as u8])
        });
        for (style, w, h) in [
            (Letterbox::YoloxTopLeftBgr, 416, 416),
            (Letterbox::CentredRgbUnit, 418, 420),
        ] {
            let mut tensor = Vec::new();
            let t = letterbox_into(
                &img,
                w,
                h,
                style,
                &mut ResizeScratch::default(),
                &mut tensor,
            );
            let [rw, rh] = t.resized_size;
            let bytes = resize_portable(&img, rw, rh);
            let (norm, order) = match style {
                Letterbox::YoloxTopLeftBgr => (1.0f32, [2usize, 1, 0]),
                Letterbox::CentredRgbUnit => (1.0 / 255.0, [0, 1, 2]),
            };
            let plane = (w * h) as usize;
            let (px, py) = (t.pad_px[0] as usize, t.pad_px[1] as usize);
            for y in 0..rh as usize {
                for x in 0..rw as usize {
                    for (c, &p) in order.iter().enumerate() {
                        let want = f32::from(bytes[(y * rw as usize + x) * 3 + c]) * norm;
                        let got = tensor[p * plane + (y + py) * w as usize + x + px];
                        assert!(got == want, "{style:?} ({x},{y},{c}) {got} vs {want}");
                    }
                }
            }
        }
    }

    #[test]
    fn scratch_reused_across_sizes_gives_fresh_results() {
        // Alternating sizes go through the recent-taps cache (and past its bound).
        let img = |w: u32, h: u32| {
            image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 9]))
        };
        let sizes = [
            (64, 48, 20, 15),
            (50, 30, 25, 15),
            (33, 33, 10, 10),
            (40, 20, 13, 7),
        ];
        let mut shared = ResizeScratch::default();
        for &(sw, sh, dw, dh) in sizes.iter().chain(&sizes).chain(sizes.iter().rev()) {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            resize_rgb_bilinear(&img(sw, sh), dw, dh, &mut shared, &mut a);
            resize_rgb_bilinear(&img(sw, sh), dw, dh, &mut ResizeScratch::default(), &mut b);
            assert!(a == b, "{sw}x{sh} -> {dw}x{dh}");
        }
        assert!(shared.recent.len() <= RECENT_TAPS);
    }

    #[test]
    fn missing_runtime_names_setup() {
        // Only meaningful when not set; when it is set this test checks the model error.
        let err = match std::env::var_os("ORT_DYLIB_PATH") {
            None => OrtDetector::new(&OrtDetectorConfig::new("x.onnx"))
                .unwrap_err()
                .to_string(),
            Some(_) => OrtDetector::new(&OrtDetectorConfig::new("/nonexistent/x.onnx"))
                .unwrap_err()
                .to_string(),
        };
        assert!(
            err.contains("scripts/setup") || err.contains("/nonexistent/x.onnx"),
            "{err}"
        );
    }

    proptest! {
        #[test]
        fn iou_is_symmetric_and_bounded(a in proptest::array::uniform4(0f32..100.0),
                                        b in proptest::array::uniform4(0f32..100.0)) {
            let fa = [a[0].min(a[2]), a[1].min(a[3]), a[0].max(a[2]), a[1].max(a[3])];
            let fb = [b[0].min(b[2]), b[1].min(b[3]), b[0].max(b[2]), b[1].max(b[3])];
            let x = iou(&fa, &fb);
            prop_assert!((0.0..=1.0 + 1e-6).contains(&x));
            prop_assert!((x - iou(&fb, &fa)).abs() < 1e-6);
        }

        #[test]
        fn dispatched_resize_equals_portable(sw in 1u32..80, sh in 1u32..40, dw in 1u32..50,
                                             dh in 1u32..30, seed in any::<u32>()) {
            // Down- and upscales, widths that are not a multiple of the 16-byte SIMD step.
            let img = image::RgbImage::from_fn(sw, sh, |x, y| {
                let h = (x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503) ^ seed) >> 5;
                image::Rgb([h as u8, (h >> 8) as u8, (h >> 16) as u8])
            });
            let mut out = Vec::new();
            resize_rgb_bilinear(&img, dw, dh, &mut ResizeScratch::default(), &mut out);
            let portable = resize_portable(&img, dw, dh);
            prop_assert!(out == portable);
            if let Some(avx2) = resize_avx2_only(&img, dw, dh) {
                prop_assert!(avx2 == portable);
            }
        }

        #[test]
        fn letterbox_roundtrip(w in 1u32..3000, h in 1u32..3000, x in 0f32..1.0, y in 0f32..1.0) {
            for style in [Letterbox::YoloxTopLeftBgr, Letterbox::CentredRgbUnit] {
                let t = LetterboxTransform::new(w, h, 416, 416, style);
                let p = [x * w as f32, y * h as f32];
                let q = [p[0] * t.scale + t.pad_px[0], p[1] * t.scale + t.pad_px[1]];
                let back = t.image_from_input([q[0], q[1], q[0], q[1]], w, h);
                prop_assert!((back[0] - p[0]).abs() < 1e-2 * w as f32 + 1e-3);
                prop_assert!((back[1] - p[1]).abs() < 1e-2 * h as f32 + 1e-3);
            }
        }
    }
}
