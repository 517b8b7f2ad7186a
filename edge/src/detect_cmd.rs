//! CLI subcommands on image files: `edge detect` (YOLO through ONNX Runtime), `edge heat`
//! (IR decoding + heat spots) and `edge fuse` (IR registered onto RGB, overlay PNG).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use serde_json::json;

use crate::detect::{ClassMapConfig, DecodeParams, OrtDetector, OrtDetectorConfig};
use crate::stages::{fuse_overlay, register_ir_into, RegistrationStage};
use crate::thermal::{
    decode_ir_bytes, find_heat_spots, HeatParams, IrField, SpotLevel, Y16Semantics,
};

/// The one-shot image commands.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Detect objects in an image with a YOLO ONNX model (YOLOX or YOLOv8/YOLO11 layout).
    Detect(DetectArgs),
    /// Decode an IR image (FLIR JPEG, 16-bit, 8-bit) and find its heat spots.
    Heat(HeatArgs),
    /// Register an IR image onto an RGB image and write a false-colour overlay.
    Fuse(FuseArgs),
}

/// Arguments of `edge detect`.
#[derive(Debug, clap::Args)]
pub struct DetectArgs {
    /// The ONNX model file.
    #[arg(long)]
    pub model: PathBuf,
    /// The image (JPEG, PNG, TIFF).
    #[arg(long)]
    pub image: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// Minimum score.
    #[arg(long, default_value_t = DecodeParams::default().score_threshold)]
    pub score_threshold: f32,
    /// NMS IoU threshold (class-aware).
    #[arg(long, default_value_t = DecodeParams::default().nms_iou)]
    pub nms_iou: f32,
    /// A TOML class map (`site_classes`, `map`, `unmapped_as`); default: COCO → worker,
    /// vehicle, truck, with other classes reported as "other".
    #[arg(long)]
    pub class_map: Option<PathBuf>,
    /// Report the model's own class names (identity class map; overrides `--class-map`).
    #[arg(long)]
    pub model_labels: bool,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

/// Arguments of `edge heat`.
#[derive(Debug, clap::Args)]
pub struct HeatArgs {
    /// The IR image: radiometric FLIR JPEG, 16-bit grey PNG/TIFF, or 8-bit grey/palette.
    #[arg(long)]
    pub image: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub y16: Y16Args,
    /// S1 Eq. 10 coefficient k (hot when region mean > k · max region mean).
    #[arg(long, default_value_t = HeatParams::default().k)]
    pub k: f32,
    /// S1 Eq. 11 region side as a share of the shorter image side.
    #[arg(long, default_value_t = HeatParams::default().region_ratio)]
    pub region_ratio: f32,
    /// Absolute threshold on radiometric input, °C.
    #[arg(long, default_value_t = HeatParams::default().min_temperature_c, allow_hyphen_values = true)]
    pub min_temperature_c: f32,
}

/// What 16-bit input means (no default: a 16-bit image without one of these is an error).
#[derive(Debug, clap::Args)]
pub struct Y16Args {
    /// Meaning of 16-bit values: `centi-kelvin` or `tlinear` (with `--tlinear-resolution-k`).
    #[arg(long, value_enum)]
    pub y16: Option<Y16Kind>,
    /// Kelvin per count of FLIR TLinear input (Lepton: 0.01 or 0.1).
    #[arg(long, default_value_t = 0.01)]
    pub tlinear_resolution_k: f32,
    /// °C per raw count of a calibrated core (`celsius = raw * gain + offset`; with
    /// `--radiometric-offset`).
    #[arg(long, requires = "radiometric_offset", conflicts_with = "y16")]
    pub radiometric_gain: Option<f32>,
    /// °C at raw 0 of a calibrated core.
    #[arg(long, requires = "radiometric_gain", allow_hyphen_values = true)]
    pub radiometric_offset: Option<f32>,
}

/// Named meanings of 16-bit values on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Y16Kind {
    /// Kelvin × 100.
    CentiKelvin,
    /// FLIR TLinear at `--tlinear-resolution-k`.
    Tlinear,
}

impl Y16Args {
    /// The semantics asked for, if any.
    pub fn semantics(&self) -> Option<Y16Semantics> {
        if let (Some(gain_c_per_count), Some(offset_c)) =
            (self.radiometric_gain, self.radiometric_offset)
        {
            return Some(Y16Semantics::Linear {
                gain_c_per_count,
                offset_c,
            });
        }
        self.y16.map(|k| match k {
            Y16Kind::CentiKelvin => Y16Semantics::CentiKelvin,
            Y16Kind::Tlinear => Y16Semantics::Tlinear {
                resolution_k: self.tlinear_resolution_k,
            },
        })
    }
}

/// Arguments of `edge fuse`.
#[derive(Debug, clap::Args)]
pub struct FuseArgs {
    /// The RGB image.
    #[arg(long)]
    pub rgb: PathBuf,
    /// The IR image (as for `edge heat`).
    #[arg(long)]
    pub ir: PathBuf,
    /// The registration TOML written by `edge calibrate register --out` (`[registration]`).
    #[arg(long)]
    pub registration: PathBuf,
    /// Where to write the overlay PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Opacity of the IR layer, 0–1.
    #[arg(long, default_value_t = 0.5)]
    pub alpha: f32,
    #[command(flatten)]
    pub y16: Y16Args,
}

/// Runs the subcommand.
pub fn run(cmd: Command) -> anyhow::Result<()> {
    match cmd {
        Command::Detect(a) => run_detect(a),
        Command::Heat(a) => run_heat(a),
        Command::Fuse(a) => run_fuse(a),
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn round1(v: f32) -> f64 {
    (v as f64 * 10.0).round() / 10.0
}

fn round4(v: f32) -> f64 {
    (v as f64 * 1e4).round() / 1e4
}

fn load_rgb(path: &Path) -> anyhow::Result<image::RgbImage> {
    Ok(image::open(path)
        .with_context(|| format!("cannot read image {}", path.display()))?
        .to_rgb8())
}

fn run_detect(a: DetectArgs) -> anyhow::Result<()> {
    let t_total = Instant::now();
    let mut config = OrtDetectorConfig::new(&a.model);
    config.decode.score_threshold = a.score_threshold;
    config.decode.nms_iou = a.nms_iou;
    config.intra_threads = a.threads;
    config.class_map = match &a.class_map {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read class map {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("bad class map {}", p.display()))?
        }
        None => ClassMapConfig {
            unmapped_as: Some("other".into()),
            ..ClassMapConfig::default()
        },
    };
    let t_load = Instant::now();
    if a.model_labels {
        let names = OrtDetector::new(&config)
            .context("cannot set up the detector")?
            .class_map()
            .model_classes()
            .to_vec();
        config.class_map = ClassMapConfig::identity(&names);
    }
    let mut detector = OrtDetector::new(&config).context("cannot set up the detector")?;
    let load_ms = ms_since(t_load);
    let t_read = Instant::now();
    let img = load_rgb(&a.image)?;
    let read_ms = ms_since(t_read);
    // Site classes, NMS after the class map (what the box reports), each with the model
    // class of the box that was kept.
    let dets = detector.detect_mapped(&img).context("detection failed")?;
    let timings = detector.last_timings();
    let map = detector.class_map();
    let mut out = Vec::new();
    for d in &dets {
        let model_class = map
            .model_classes()
            .get(d.model_class as usize)
            .cloned()
            .unwrap_or_else(|| d.model_class.to_string());
        let class = map
            .site_classes()
            .get(d.site.class as usize)
            .cloned()
            .unwrap_or_else(|| d.site.class.to_string());
        out.push(json!({
            "class": class,
            "model_class": model_class,
            "score": round4(d.site.score),
            "bbox": d.site.bbox_px.map(round1),
        }));
    }
    let total_ms = ms_since(t_total);
    if a.json {
        let v = json!({
            "image": {"path": a.image.display().to_string(), "width": img.width(), "height": img.height()},
            "model": {
                "path": a.model.display().to_string(),
                "classes": map.model_classes().len(),
                "class_names_from": detector.class_names_source().as_str(),
            },
            "detections": out,
            "timings_ms": {
                "model_load": load_ms,
                "image_read": read_ms,
                "preprocess": timings.preprocess_ms,
                "inference": timings.inference_ms,
                "postprocess": timings.postprocess_ms,
                "total": total_ms,
            },
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for d in &out {
            println!(
                "{} ({}) {:.3} {:?}",
                d["class"], d["model_class"], d["score"], d["bbox"]
            );
        }
        println!(
            "pre {:.2} ms, inference {:.2} ms, post {:.2} ms",
            timings.preprocess_ms, timings.inference_ms, timings.postprocess_ms
        );
    }
    Ok(())
}

fn decode_ir_file(path: &Path, y16: Option<Y16Semantics>) -> anyhow::Result<IrField> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read IR image {}", path.display()))?;
    decode_ir_bytes(&bytes, y16.as_ref())
        .with_context(|| format!("cannot decode IR image {}", path.display()))
}

fn run_heat(a: HeatArgs) -> anyhow::Result<()> {
    let params = HeatParams {
        k: a.k,
        region_ratio: a.region_ratio,
        min_temperature_c: a.min_temperature_c,
        ..HeatParams::default()
    };
    let t0 = Instant::now();
    let ir = decode_ir_file(&a.image, a.y16.semantics())?;
    let decode_ms = ms_since(t0);
    let t1 = Instant::now();
    let spots = find_heat_spots(ir.view(), &params);
    let heat_ms = ms_since(t1);
    let (width, height) = ir.dimensions();
    let values = ir.values();
    let (mut lo, mut hi, mut hot_i) = (f32::MAX, f32::MIN, 0usize);
    for (i, &t) in values.iter().enumerate() {
        lo = lo.min(t);
        if t > hi {
            hi = t;
            hot_i = i;
        }
    }
    if values.is_empty() {
        bail!("IR image {} has no pixels", a.image.display());
    }
    let w = width as usize;
    let celsius = ir.is_celsius();
    // °C fields only for a radiometric image; a relative level is named as such.
    let (min_key, max_key) = if celsius {
        ("min_c", "max_c")
    } else {
        ("min_level", "max_level")
    };
    if a.json {
        let spots_json: Vec<_> = spots
            .iter()
            .map(|s| {
                let mut o = json!({
                    "bbox": s.bbox_px,
                    "centroid": s.centroid_px.map(round1),
                    "pixels": s.pixels,
                });
                match s.level {
                    SpotLevel::Celsius { peak_c, mean_c } => {
                        o["peak_c"] = json!(round4(peak_c));
                        o["mean_c"] = json!(round4(mean_c));
                    }
                    SpotLevel::Relative { peak, mean } => {
                        o["peak_level"] = json!(round4(peak));
                        o["mean_level"] = json!(round4(mean));
                    }
                }
                o
            })
            .collect();
        let mut v = json!({
            "image": {"path": a.image.display().to_string(), "width": width, "height": height},
            "radiometric": celsius,
            "hottest_xy": [hot_i % w, hot_i / w],
            "spots": spots_json,
            "timings_ms": {"decode": decode_ms, "heat": heat_ms},
        });
        v[min_key] = json!(round4(lo));
        v[max_key] = json!(round4(hi));
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let unit = if celsius {
            "°C"
        } else {
            "(relative level, not °C)"
        };
        println!(
            "{width}x{height} {unit}: min {lo:.2} max {hi:.2}; {} spot(s)",
            spots.len()
        );
        for s in &spots {
            let level = match s.level {
                SpotLevel::Celsius { peak_c, mean_c } => {
                    format!("peak {peak_c:.2} °C mean {mean_c:.2} °C")
                }
                SpotLevel::Relative { peak, mean } => {
                    format!("peak level {peak:.2} mean level {mean:.2}")
                }
            };
            println!("  box {:?} centroid {:?} {level}", s.bbox_px, s.centroid_px);
        }
    }
    Ok(())
}

fn run_fuse(a: FuseArgs) -> anyhow::Result<()> {
    let reg = RegistrationStage::load(&a.registration).context("cannot load the registration")?;
    let rgb = load_rgb(&a.rgb)?;
    let [rw, rh] = reg.rgb_size();
    if (rgb.width(), rgb.height()) != (rw, rh) {
        bail!(
            "RGB image {} is {}x{}, the registration {} expects {rw}x{rh}",
            a.rgb.display(),
            rgb.width(),
            rgb.height(),
            a.registration.display(),
        );
    }
    let ir = decode_ir_file(&a.ir, a.y16.semantics())?;
    let map = reg
        .ir_to_rgb_map()
        .context("cannot build the IR→RGB warp")?;
    let mut on_rgb = Vec::new();
    register_ir_into(&map, ir.view(), &mut on_rgb).with_context(|| {
        format!(
            "IR image {} does not match the registration",
            a.ir.display()
        )
    })?;
    let (lo, hi) = ir
        .values()
        .iter()
        .fold((f32::MAX, f32::MIN), |(l, h), &t| (l.min(t), h.max(t)));
    let (rw, rh) = (rw as usize, rh as usize);
    let valid = |i: usize| reg.rgb_pixel_seen_by_ir((i % rw) as f64, (i / rw) as f64);
    let mut overlay = fuse_overlay(&rgb, &on_rgb, valid, [lo, hi], a.alpha.clamp(0.0, 1.0));
    // Heat-spot boxes, mapped into RGB, drawn in white.
    for s in find_heat_spots(ir.view(), &HeatParams::default()) {
        let b = reg.rgb_box_from_ir(s.bbox_px);
        draw_box(&mut overlay, b, [255, 255, 255], rw, rh);
    }
    overlay
        .save(&a.out)
        .with_context(|| format!("cannot write overlay {}", a.out.display()))?;
    println!("wrote {} ({}x{})", a.out.display(), rw, rh);
    Ok(())
}

fn draw_box(img: &mut image::RgbImage, b: [f32; 4], colour: [u8; 3], w: usize, h: usize) {
    let cl = |v: f32, e: usize| (v.max(0.0) as usize).min(e.saturating_sub(1));
    let (x0, y0, x1, y1) = (cl(b[0], w), cl(b[1], h), cl(b[2], w), cl(b[3], h));
    for x in x0..=x1 {
        img.put_pixel(x as u32, y0 as u32, image::Rgb(colour));
        img.put_pixel(x as u32, y1 as u32, image::Rgb(colour));
    }
    for y in y0..=y1 {
        img.put_pixel(x0 as u32, y as u32, image::Rgb(colour));
        img.put_pixel(x1 as u32, y as u32, image::Rgb(colour));
    }
}
