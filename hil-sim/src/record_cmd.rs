//! `hil-sim record`: runs a scenario like `run` and writes every rendered frame to MCAP with
//! the edge's frame writer (`edge::sources::mcap_frames`, one channel per box and camera), so
//! `hil-sim replay` and the edge's MCAP source can feed the same frames again.

use std::path::PathBuf;

use anyhow::Context;

use crate::scenario::Scenario;
use crate::sim::{run_scenario, RunOptions};

/// Arguments of `hil-sim record`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Scenario file.
    #[arg(long)]
    pub scenario: PathBuf,
    /// Output MCAP file.
    #[arg(long)]
    pub out: PathBuf,
    /// Simulated seconds to record (frames are large: 1280×720 RGB is 2.7 MB raw).
    #[arg(long, default_value_t = 5.0)]
    pub duration: f64,
    /// Also write the scoring report JSON here.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let scenario = Scenario::load(&args.scenario)?;
    let mut writer = edge::sources::mcap_frames::McapFrameWriter::create(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let (tx, rx) = std::sync::mpsc::sync_channel::<(u16, edge::frame::Frame)>(64);
    let out = args.out.clone();
    let writer_thread = std::thread::Builder::new()
        .name("mcap-writer".into())
        .spawn(move || -> anyhow::Result<u64> {
            let mut n = 0;
            for (device, frame) in rx {
                writer
                    .write(device, &frame)
                    .with_context(|| format!("writing a frame to {}", out.display()))?;
                n += 1;
            }
            writer
                .finish()
                .with_context(|| format!("finishing {}", out.display()))?;
            Ok(n)
        })
        .context("starting the MCAP writer thread")?;
    let outcome = run_scenario(
        &scenario,
        RunOptions {
            duration_s: Some(args.duration),
            frame_tap: Some(tx),
            ..RunOptions::default()
        },
    )
    .with_context(|| format!("running scenario {}", args.scenario.display()))?;
    let frames = writer_thread
        .join()
        .map_err(|_| anyhow::anyhow!("the MCAP writer thread panicked"))??;
    eprintln!("recorded {frames} frames to {}", args.out.display());
    if let Some(path) = &args.report {
        let json = serde_json::to_string_pretty(&outcome.report).context("encoding the report")?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
