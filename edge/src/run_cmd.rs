//! `edge run`: reads this box's part of the site (`host keys enrol` writes it: `[site]` and
//! its own `[[devices]]` entry, nothing of other boxes) and its key file, builds its sources
//! and pipeline from its `[devices.edge]` settings, and runs [`crate::runtime::run_box`] until Ctrl-C (or
//! `--duration-s`). A dead camera is logged, reported in `Health` and retried; only a broken
//! configuration (file, model) stops the command.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use protocol::time::{SharedClock, SystemClock};
use protocol::CameraKind;
use site::devices::{DeviceConfig, LinkConfig};
use site::edge::{EdgeSettings, SourceSettings};

use crate::detect::{ClassMapConfig, DecodeParams, OrtDetector, OrtDetectorConfig};
use crate::pipeline::{Pipeline, PipelineConfig};
use crate::runtime::{run_box, BoxSpec, BoxStats, LinkTarget, RuntimeOptions};
use crate::sources::{FrameSource, ReopeningSource};
use crate::stages::{undistorted_calibration, HeatSpotUndistort, UndistortStage};
use crate::thermal::{HeatParams, Y16Semantics};
use crate::tiling::TiledDetector;

/// Arguments of `edge run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// This box's part of the site (`box-<id>.toml` from `host keys enrol`): one device.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// This box's key file (`box-<id>.key`, mode 0600); re-read before every handshake, so a
    /// rotated key is picked up without a restart.
    #[arg(long, value_name = "FILE")]
    pub key: PathBuf,
    /// This box: its numeric device id or its name (default: the file's one device).
    #[arg(long, value_name = "ID|NAME")]
    pub device: Option<String>,
    /// Directory of the on-disk buffer of un-acked reports (overrides `buffer_dir`; default
    /// `edge-buffer/device-<id>` in the working directory).
    #[arg(long, value_name = "DIR")]
    pub buffer_dir: Option<PathBuf>,
    /// Connect to this `host:port` over TCP instead of the link in the site file.
    #[arg(long, value_name = "HOST:PORT")]
    pub host: Option<String>,
    /// Stop after this many seconds instead of waiting for Ctrl-C (measurements, tests).
    #[arg(long, value_name = "SECONDS")]
    pub duration_s: Option<f64>,
    /// Append one line per report made (`seq capture_time_us crc32`, the CRC-32 of the
    /// report's postcard bytes) to this file, outside the store: the record crash tests and
    /// audits check the host against.
    #[arg(long, value_name = "FILE")]
    pub made_log: Option<PathBuf>,
}

/// Runs `edge run`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colour codes only on a terminal: under systemd the journal would store every line
        // as raw bytes.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
    let (device, mut spec) = prepare(&args)?;
    let heartbeat = Arc::new(std::sync::atomic::AtomicU64::new(0));
    spec.options.heartbeat = Some(heartbeat.clone());

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("edge-io")
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let duration = args.duration_s.map(Duration::from_secs_f64);
    // Under systemd (Type=notify): ready once the site, key and detector are loaded and the
    // runtime is up; the watchdog is pinged only while the processing thread's heartbeat
    // moves (it beats at least every 100 ms), so a box whose processing died or hangs in the
    // detector is restarted, not left sending Health without reports.
    let notifier = crate::service::Notifier::from_env();
    let stats = runtime.block_on(async move {
        if let Some(every) = crate::service::watchdog_interval() {
            tokio::spawn(crate::service::watchdog_while_beating(
                notifier.clone(),
                every,
                heartbeat,
            ));
        }
        notifier.notify_or_log("READY=1");
        let shutdown = async move {
            match duration {
                Some(d) => tokio::time::sleep(d).await,
                None => {
                    if let Err(e) = tokio::signal::ctrl_c().await {
                        tracing::error!(error = %e, "cannot wait for Ctrl-C; running until killed");
                        std::future::pending::<()>().await;
                    }
                }
            }
        };
        let stats = run_box(spec, shutdown).await;
        notifier.notify_or_log("STOPPING=1");
        stats
    })?;
    print_stats(device.id, &stats);
    Ok(())
}

/// Everything `edge run` loads before it starts (site file, key, detector, privacy masks,
/// sources built but not opened); `edge self-check` stops here.
pub(crate) fn prepare(args: &Args) -> anyhow::Result<(DeviceConfig, BoxSpec)> {
    let site = site::SiteConfig::load(&args.config)
        .with_context(|| format!("reading site file {}", args.config.display()))?;
    if site.devices.len() != 1 {
        bail!(
            "{} describes {} devices: a box reads only its own part of the site (no other \
             box's calibration); give it the box-<id>.toml that `host keys enrol` writes",
            args.config.display(),
            site.devices.len()
        );
    }
    let device = site.devices[0].clone();
    if let Some(which) = &args.device {
        if which != &device.id.to_string() && which != &device.name {
            bail!(
                "{} is the part of device {} ({}), not `{which}`",
                args.config.display(),
                device.id,
                device.name
            );
        }
    }
    let key_file = site::keys::BoxKeyFile::load(&args.key)
        .with_context(|| format!("reading the key file {}", args.key.display()))?;
    if key_file.device != device.id {
        bail!(
            "{} is the key of device {}, but {} is device {}",
            args.key.display(),
            key_file.device,
            args.config.display(),
            device.id
        );
    }
    let base = args
        .config
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let clock: SharedClock = Arc::new(SystemClock);
    let mut spec = box_spec(&device, &base, args, clock, key_file.box_keys())?;
    spec.options.key_file = Some(args.key.clone());
    spec.options.privacy = privacy_masks(&device)?;
    Ok((device, spec))
}

/// The privacy masks of `device`'s cameras at their calibrated (raw) sizes.
fn privacy_masks(device: &DeviceConfig) -> anyhow::Result<crate::runtime::PrivacyMasks> {
    let build = |polygons: &[Vec<[f64; 2]>], cam: &geometry::Camera, which: &str| {
        crate::privacy::PrivacyMask::new(polygons, cam.width, cam.height)
            .with_context(|| format!("device {}: [devices.edge.privacy] {which}", device.id))
    };
    let masks = crate::runtime::PrivacyMasks {
        rgb: build(&device.edge.privacy.rgb, &device.rgb.camera, "rgb")?,
        ir: build(&device.edge.privacy.ir, &device.ir.camera, "ir")?,
    };
    for (which, m) in [("rgb", &masks.rgb), ("ir", &masks.ir)] {
        if let Some(m) = m {
            tracing::info!(
                device = device.id,
                camera = which,
                masked_percent = m.masked_fraction() * 100.0,
                "privacy mask"
            );
        }
    }
    Ok(masks)
}

fn print_stats(device: protocol::DeviceId, stats: &BoxStats) {
    println!(
        "box {device}: {} reports made, {} sent, last acked seq {}, {} waiting in the buffer, \
         {} lost to a full buffer, {} frames dropped by the queue, {} sessions, {} link errors",
        stats.reports_made,
        stats.reports_sent,
        stats.last_acked_seq,
        stats.buffer_len,
        stats.buffer_overflowed,
        stats.queue_dropped,
        stats.connects,
        stats.link_errors
    );
    if let Some(vm_hwm_kib) = peak_rss_kib() {
        println!(
            "peak resident memory (VmHWM): {:.1} MiB",
            vm_hwm_kib as f64 / 1024.0
        );
    }
}

/// A hook appending one line per report made to `path` (one write(2) per line, so a
/// `kill -9` leaves whole lines behind, at most the last one missing).
fn made_log(path: &Path) -> anyhow::Result<crate::runtime::MadeHook> {
    use std::io::Write;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening the made log {}", path.display()))?;
    let file = std::sync::Mutex::new(file);
    let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    Ok(crate::runtime::MadeHook(Arc::new(
        move |report: &protocol::FrameReport| {
            let body = postcard::to_stdvec(report).unwrap_or_default();
            let line = format!(
                "{} {} {:08x}\n",
                report.seq,
                report.capture_time_us,
                crc.checksum(&body)
            );
            let mut f = file.lock().unwrap_or_else(|e| e.into_inner());
            if let Err(e) = f.write_all(line.as_bytes()) {
                tracing::warn!(error = %e, "made log write failed");
            }
        },
    )))
}

/// Peak resident set size of this process, KiB (Linux `VmHWM`).
pub fn peak_rss_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
}

/// A relative path in the site file: against the site file's folder if it exists there,
/// else against the working directory.
fn resolve(base: &Path, path: &Path) -> PathBuf {
    if path.is_absolute() {
        return path.to_path_buf();
    }
    let beside = base.join(path);
    if beside.exists() {
        beside
    } else {
        path.to_path_buf()
    }
}

fn resolve_source(base: &Path, settings: &SourceSettings) -> SourceSettings {
    let mut s = settings.clone();
    match &mut s {
        SourceSettings::Images { path, .. } | SourceSettings::Mcap { path, .. } => {
            *path = resolve(base, path)
        }
        SourceSettings::None
        | SourceSettings::V4l { .. }
        | SourceSettings::Sim
        | SourceSettings::I2c { .. } => {}
    }
    s
}

/// What the box's 16-bit IR values mean: `ir_y16`, else the older `ir_linear` map, else
/// nothing (a 16-bit frame is then an error).
pub fn y16_semantics(edge: &EdgeSettings) -> Option<Y16Semantics> {
    use site::edge::Y16Setting;
    match (edge.ir_y16, edge.ir_linear) {
        (Some(s), _) => Some(match s {
            Y16Setting::CentiKelvin => Y16Semantics::CentiKelvin,
            Y16Setting::Tlinear { resolution_k } => Y16Semantics::Tlinear { resolution_k },
            Y16Setting::Linear {
                gain_c_per_count,
                offset_c,
            } => Y16Semantics::Linear {
                gain_c_per_count,
                offset_c,
            },
            Y16Setting::Planck { r1, b, f, o, r2 } => Y16Semantics::Planck { r1, b, f, o, r2 },
        }),
        (None, Some(m)) => Some(Y16Semantics::Linear {
            gain_c_per_count: m.gain_c_per_count,
            offset_c: m.offset_c,
        }),
        (None, None) => None,
    }
}

/// The pipeline settings of a site file's `[devices.edge]`.
pub fn pipeline_config(edge: &EdgeSettings) -> PipelineConfig {
    let d = HeatParams::default();
    let h = &edge.heat;
    PipelineConfig {
        heat: HeatParams {
            k: h.k.unwrap_or(d.k),
            region_ratio: h.region_ratio.unwrap_or(d.region_ratio),
            min_temperature_c: h.min_temperature_c.unwrap_or(d.min_temperature_c),
            min_hot_neighbours: h.min_hot_neighbours.unwrap_or(d.min_hot_neighbours),
            min_pixels: h.min_pixels.unwrap_or(d.min_pixels),
            max_spots: h.max_spots.unwrap_or(d.max_spots),
        },
        ir_y16: y16_semantics(edge),
        ..PipelineConfig::default()
    }
}

/// Everything `run_box` needs for a device of the site file.
fn box_spec(
    device: &DeviceConfig,
    base: &Path,
    args: &Args,
    clock: SharedClock,
    key: protocol::session::BoxKeys,
) -> anyhow::Result<BoxSpec> {
    let edge = &device.edge;
    if matches!(edge.rgb, SourceSettings::Sim) || matches!(edge.ir, SourceSettings::Sim) {
        bail!(
            "device {}: source kind `sim` is only for hil-sim; configure images, mcap, v4l or i2c",
            device.id
        );
    }
    // A camera asked for another size than its calibration would give reports in the wrong
    // image: refused at start, not discovered frame by frame.
    for (which, settings, cam) in [
        ("rgb", &edge.rgb, &device.rgb.camera),
        ("ir", &edge.ir, &device.ir.camera),
    ] {
        if let SourceSettings::V4l { width, height, .. } = settings {
            if (*width, *height) != (cam.width, cam.height) {
                bail!(
                    "device {}: [devices.edge.{which}] asks the camera for {width}x{height} but \
                     its calibration is {}x{}: calibrate at the capture size or fix width/height",
                    device.id,
                    cam.width,
                    cam.height
                );
            }
        }
    }
    let mut pipeline = Pipeline::new(pipeline_config(edge));
    let mut rgb_calibration = device.rgb.to_calibration();
    let mut ir_calibration = device.ir.to_calibration();
    // Frames must be their calibration's size (a mismatch is a failed frame, not a report
    // in the wrong image).
    for (kind, cam) in [
        (CameraKind::Rgb, &device.rgb.camera),
        (CameraKind::Ir, &device.ir.camera),
    ] {
        pipeline = pipeline.with_frame_size(kind, (cam.width, cam.height));
    }
    let distorted = |c: &geometry::Camera| c.dist.to_array().iter().any(|k| *k != 0.0);
    if !matches!(edge.rgb, SourceSettings::None) && distorted(&device.rgb.camera) {
        let stage = UndistortStage::new(&device.rgb.camera, 0.0)
            .with_context(|| format!("device {}: building the RGB undistortion map", device.id))?
            .with_threads(edge.remap_threads);
        // Detections are in the undistorted image: tell the host its intrinsics.
        rgb_calibration = undistorted_calibration(&rgb_calibration, &stage.new_k);
        pipeline = pipeline.with_rgb_undistort(stage);
    }
    if !matches!(edge.ir, SourceSettings::None) && distorted(&device.ir.camera) {
        // Heat spots are found on the raw IR frame; their centroids and boxes are mapped to
        // the undistorted image, whose intrinsics the host is told.
        let stage = HeatSpotUndistort::new(&device.ir.camera);
        ir_calibration = undistorted_calibration(&ir_calibration, &stage.new_k);
        pipeline = pipeline.with_ir_undistort(stage);
    }
    if let Some(model) = &edge.model {
        let model = resolve(base, model);
        let mut config = OrtDetectorConfig::new(&model);
        let defaults = ClassMapConfig::default();
        config.class_map = ClassMapConfig {
            site_classes: if edge.classes.is_empty() {
                defaults.site_classes
            } else {
                edge.classes.clone()
            },
            map: if edge.class_map.is_empty() {
                defaults.map
            } else {
                edge.class_map.clone()
            },
            unmapped_as: None,
        };
        config.decode = DecodeParams {
            score_threshold: edge.min_score,
            ..DecodeParams::default()
        };
        let detector = OrtDetector::new(&config).with_context(|| {
            format!(
                "device {}: loading detector {} (ONNX Runtime: run `eval \"$(scripts/setup)\"` to set ORT_DYLIB_PATH)",
                device.id,
                model.display()
            )
        })?;
        pipeline = match edge.tiling {
            Some(tiling) => {
                tracing::info!(
                    device = device.id,
                    cols = tiling.cols,
                    rows = tiling.rows,
                    overlap = tiling.overlap,
                    full_frame = tiling.full_frame,
                    passes = tiling.passes(),
                    "tiled inference"
                );
                pipeline.with_detector(Box::new(TiledDetector::new(detector, tiling)))
            }
            None => pipeline.with_detector(Box::new(detector)),
        };
    }
    let classes = if edge.model.is_some() {
        pipeline.site_classes()
    } else {
        edge.classes.clone()
    };

    let mut sources: Vec<Box<dyn FrameSource>> = Vec::new();
    for (camera, settings) in [(CameraKind::Rgb, &edge.rgb), (CameraKind::Ir, &edge.ir)] {
        if matches!(settings, SourceSettings::None) {
            continue;
        }
        let settings = resolve_source(base, settings);
        sources.push(Box::new(ReopeningSource::new(
            settings,
            camera,
            clock.clone(),
        )));
    }
    if sources.is_empty() {
        tracing::warn!(
            device = device.id,
            "no camera configured: the box will only send health"
        );
    }

    let link = match (&args.host, &device.link) {
        (Some(addr), _) => LinkTarget::Tcp(addr.clone()),
        (None, LinkConfig::Tcp { addr }) => LinkTarget::Tcp(addr.clone()),
        (None, LinkConfig::Serial { path, baud }) => LinkTarget::Serial {
            path: path.clone(),
            baud: *baud,
        },
    };
    let mut options = RuntimeOptions::from_settings(edge);
    // The evidence pass over the design elements the host sends (issue 14; default period
    // two minutes): a host without a design model sends no regions and it never runs.
    if !matches!(edge.rgb, SourceSettings::None) {
        options.evidence = Some(crate::runtime::EvidenceOptions {
            config: crate::progress::EvidenceConfig::default(),
            raw_rgb: device.rgb.to_calibration(),
        });
    }
    if let Some(path) = &args.made_log {
        options.on_made = Some(made_log(path)?);
    }
    options.buffer_dir = Some(match (&args.buffer_dir, &edge.buffer_dir) {
        (Some(dir), _) => dir.clone(),
        (None, Some(dir)) => resolve(base, dir),
        (None, None) => PathBuf::from("edge-buffer").join(format!("device-{}", device.id)),
    });
    tracing::info!(
        device = device.id,
        name = %device.name,
        link = ?link,
        buffer = %options.buffer_dir.as_deref().unwrap_or(Path::new("-")).display(),
        "starting box"
    );
    Ok(BoxSpec {
        device: device.id,
        key,
        link,
        rgb_calibration: Some(rgb_calibration),
        ir_calibration: Some(ir_calibration),
        classes,
        sources,
        processor: Box::new(pipeline),
        clock,
        options,
        health_out: None,
    })
}

#[cfg(test)]
mod y16_tests {
    use super::*;

    fn edge_settings(toml_text: &str) -> EdgeSettings {
        toml::from_str(toml_text).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn y16_semantics_come_from_the_site_file_or_nowhere() {
        assert_eq!(y16_semantics(&edge_settings("")), None);
        assert_eq!(
            y16_semantics(&edge_settings(
                "[ir_y16]\nkind = \"tlinear\"\nresolution_k = 0.1\n"
            )),
            Some(Y16Semantics::Tlinear { resolution_k: 0.1 })
        );
        assert_eq!(
            y16_semantics(&edge_settings(
                "[ir_linear]\ngain_c_per_count = 0.05\noffset_c = -375.0\n"
            )),
            Some(Y16Semantics::Linear {
                gain_c_per_count: 0.05,
                offset_c: -375.0
            })
        );
        assert!(toml::from_str::<EdgeSettings>("[ir_y16]\nkind = \"kelvin\"\n").is_err());
    }
}
