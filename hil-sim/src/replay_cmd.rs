//! `hil-sim replay`: feeds the frames of a recording back into real edge pipelines (one per
//! recorded box) and, when the recording holds the boxes' FrameReports, compares what the
//! pipelines find with what the boxes reported ([`crate::replay`] says what is compared);
//! prints per box what was found and matched, `--strict` fails on any difference.

use std::path::PathBuf;

use anyhow::Context;

use crate::replay::{replay, ReplayOptions, ReplaySummary};

/// Arguments of `hil-sim replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A recording written by `hil-sim record`.
    pub file: PathBuf,
    /// Rebuild the boxes' pipelines from this scenario instead of the one recorded in the
    /// file (the recorded duration is kept: it shapes the world).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// ONNX model to detect objects with (needs ORT_DYLIB_PATH: `eval "$(scripts/setup)"`);
    /// detections are then counted, not compared.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Exit non-zero if any replayed frame differs from its recorded report.
    #[arg(long)]
    pub strict: bool,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let opts = ReplayOptions {
        scenario: args.scenario.clone(),
        model: args.model.clone(),
    };
    let summary =
        replay(&args.file, &opts).with_context(|| format!("replaying {}", args.file.display()))?;
    print!("{}", render(&summary));
    if args.strict && summary.differing() > 0 {
        anyhow::bail!(
            "{} replayed frames differ from their recorded reports",
            summary.differing()
        );
    }
    Ok(())
}

/// The printout of a replay.
pub fn render(s: &ReplaySummary) -> String {
    let mut out = format!(
        "pipelines: {}; compared: heat spots{}{}; {} recorded reports\n",
        s.pipeline_source,
        if s.compared_masks { ", masks" } else { "" },
        if s.compared_detections {
            ", detections"
        } else {
            ""
        },
        s.recorded_reports
    );
    for (device, b) in &s.boxes {
        out.push_str(&format!(
            "box {device}: {} RGB + {} IR frames, {} detections, {} heat spots, {} failures; \
             {} matched, {} differing (heat {}, detections {}, mask {}), \
             {} frames without report, {} reports without frame\n",
            b.rgb_frames,
            b.ir_frames,
            b.detections,
            b.heat_spots,
            b.failures,
            b.matched,
            b.differing,
            b.heat_differ,
            b.detections_differ,
            b.mask_differ,
            b.frames_without_report,
            b.reports_without_frame
        ));
        for e in &b.examples {
            out.push_str(&format!("  differs: {e}\n"));
        }
    }
    out.push_str(&format!(
        "total: {} matched, {} differing\n",
        s.matched(),
        s.differing()
    ));
    out
}
