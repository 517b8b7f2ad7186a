//! `hil-sim replay`: feeds the frames of a recording back into real edge pipelines (one per
//! recorded box: heat spots, masks, and detection when `--model` is given) and prints what
//! each box found.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use edge::pipeline::{Pipeline, PipelineConfig};

/// Arguments of `hil-sim replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A recording written by `hil-sim record`.
    pub file: PathBuf,
    /// ONNX model to detect objects with (needs ORT_DYLIB_PATH: `eval "$(scripts/setup)"`).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

#[derive(Debug, Default)]
struct Counts {
    rgb_frames: u64,
    ir_frames: u64,
    detections: u64,
    heat_spots: u64,
    failures: u64,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let reader = edge::sources::mcap_frames::McapFrameReader::open(&args.file)
        .with_context(|| format!("opening {}", args.file.display()))?;
    let mut pipelines: BTreeMap<u16, Pipeline> = BTreeMap::new();
    let mut counts: BTreeMap<u16, Counts> = BTreeMap::new();
    for item in reader {
        let rec = item.with_context(|| format!("reading {}", args.file.display()))?;
        let device = rec.device.unwrap_or(0);
        if let std::collections::btree_map::Entry::Vacant(slot) = pipelines.entry(device) {
            let mut p = Pipeline::new(PipelineConfig::default());
            if let Some(model) = &args.model {
                let det = edge::detect::OrtDetector::new(&edge::detect::OrtDetectorConfig::new(
                    model.clone(),
                ))
                .with_context(|| format!("loading {}", model.display()))?;
                p = p.with_detector(Box::new(det));
            }
            slot.insert(p);
        }
        let c = counts.entry(device).or_default();
        match rec.frame.camera {
            protocol::CameraKind::Rgb => c.rgb_frames += 1,
            protocol::CameraKind::Ir => c.ir_frames += 1,
        }
        if let Some(p) = pipelines.get_mut(&device) {
            match p.process(&rec.frame) {
                Ok(content) => {
                    c.detections += content.detections.len() as u64;
                    c.heat_spots += content.heat_spots.len() as u64;
                }
                Err(e) => {
                    c.failures += 1;
                    tracing::warn!(device, error = %e, "frame failed");
                }
            }
        }
    }
    for (device, c) in &counts {
        println!(
            "box {device}: {} RGB + {} IR frames, {} detections, {} heat spots, {} failures",
            c.rgb_frames, c.ir_frames, c.detections, c.heat_spots, c.failures
        );
    }
    if counts.is_empty() {
        anyhow::bail!("{} holds no frames", args.file.display());
    }
    Ok(())
}
