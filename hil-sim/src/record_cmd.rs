//! `hil-sim record`: runs a scenario like `run` and writes one MCAP file with every rendered
//! frame (the edge's frame writer, `edge::sources::mcap_frames`: `/box/<id>/<rgb|ir>`),
//! every protocol message each box's link carried (`/box/<id>/messages/<kind>` and
//! `/box/<id>/host_messages/<kind>`, JSON, see [`crate::recording`]) and the effective
//! scenario (`/hil-sim/scenario`), so `hil-sim replay` can feed the frames through the same
//! pipelines again and compare what they find with what the boxes reported.

use std::path::PathBuf;

use anyhow::Context;

use crate::recording::{write_scenario, MessageChannels};
use crate::relay::TappedMessage;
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
    /// Simulated seconds per wall second instead of the scenario's `speed`: a frame the
    /// renderer is over 0.5 simulated s late for is skipped, so a loaded machine records
    /// every frame only at a lower speed.
    #[arg(long)]
    pub speed: Option<f64>,
    /// Also write the scoring report JSON here.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// What a recording run wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordSummary {
    /// Frames written.
    pub frames: u64,
    /// Messages written.
    pub messages: u64,
    /// Frames the bounded frame tap dropped (the writer fell behind).
    pub frames_dropped: u64,
    /// Frames the renderer skipped because it was late (never rendered, never processed).
    pub frames_skipped_render: u64,
    /// Messages the bounded message tap dropped.
    pub messages_dropped: u64,
}

/// One item for the writer thread.
enum Item {
    Frame(u16, edge::frame::Frame),
    Message(Box<TappedMessage>),
}

/// Frames waiting for the writer (each up to a few MB): full = the renderer drops, counted.
const FRAME_TAP_CAPACITY: usize = 64;
/// Messages waiting for the writer (tens of bytes each).
const MESSAGE_TAP_CAPACITY: usize = 8192;

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let summary = record(&args)?;
    eprintln!(
        "recorded {} frames and {} messages to {} ({} frames, {} messages dropped by the taps; \
         {} frames skipped by the renderer)",
        summary.frames,
        summary.messages,
        args.out.display(),
        summary.frames_dropped,
        summary.messages_dropped,
        summary.frames_skipped_render
    );
    Ok(())
}

/// Records a scenario (the library entry point of the command; tests call it directly).
pub fn record(args: &Args) -> anyhow::Result<RecordSummary> {
    let mut scenario = Scenario::load(&args.scenario)?;
    anyhow::ensure!(
        args.duration > 0.0 && args.duration.is_finite(),
        "--duration must be > 0 s, got {}",
        args.duration
    );
    // The recorded scenario is the one that runs: its duration shapes the world's routes.
    scenario.duration_s = args.duration;
    if let Some(speed) = args.speed {
        anyhow::ensure!(
            speed > 0.0 && speed.is_finite(),
            "--speed must be > 0, got {speed}"
        );
        scenario.speed = speed;
    }
    let mut writer = edge::sources::mcap_frames::McapFrameWriter::create(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    write_scenario(writer.mcap_writer(), &scenario, scenario.start_time_us)
        .with_context(|| format!("writing the scenario to {}", args.out.display()))?;

    let (item_tx, item_rx) = std::sync::mpsc::sync_channel::<Item>(16);
    let (frame_tx, frame_rx) =
        std::sync::mpsc::sync_channel::<(u16, edge::frame::Frame)>(FRAME_TAP_CAPACITY);
    let (message_tx, message_rx) =
        std::sync::mpsc::sync_channel::<TappedMessage>(MESSAGE_TAP_CAPACITY);
    // Two forwarders merge the taps into the writer's one queue (std channels cannot select).
    let forward_frames = {
        let tx = item_tx.clone();
        std::thread::Builder::new()
            .name("record-frames".into())
            .spawn(move || {
                for (device, frame) in frame_rx {
                    if tx.send(Item::Frame(device, frame)).is_err() {
                        return;
                    }
                }
            })
            .context("starting the frame forwarder")?
    };
    let forward_messages = {
        let tx = item_tx;
        std::thread::Builder::new()
            .name("record-messages".into())
            .spawn(move || {
                for m in message_rx {
                    if tx.send(Item::Message(Box::new(m))).is_err() {
                        return;
                    }
                }
            })
            .context("starting the message forwarder")?
    };
    let out = args.out.clone();
    let writer_thread = std::thread::Builder::new()
        .name("mcap-writer".into())
        .spawn(move || -> anyhow::Result<(u64, u64)> {
            let mut frames = 0;
            let mut channels = MessageChannels::new();
            for item in item_rx {
                match item {
                    Item::Frame(device, frame) => {
                        writer
                            .write(device, &frame)
                            .with_context(|| format!("writing a frame to {}", out.display()))?;
                        frames += 1;
                    }
                    Item::Message(m) => channels
                        .write(writer.mcap_writer(), &m)
                        .with_context(|| format!("writing a message to {}", out.display()))?,
                }
            }
            writer
                .finish()
                .with_context(|| format!("finishing {}", out.display()))?;
            Ok((frames, channels.written))
        })
        .context("starting the MCAP writer thread")?;
    let outcome = run_scenario(
        &scenario,
        RunOptions {
            frame_tap: Some(frame_tx),
            message_tap: Some(message_tx),
            ..RunOptions::default()
        },
    )
    .with_context(|| format!("running scenario {}", args.scenario.display()));
    // The taps are dropped with the run's options: the forwarders and the writer drain.
    let joined = forward_frames.join().is_ok() & forward_messages.join().is_ok();
    let written = writer_thread
        .join()
        .map_err(|_| anyhow::anyhow!("the MCAP writer thread panicked"))?;
    anyhow::ensure!(joined, "a tap forwarder thread panicked");
    let outcome = outcome?;
    let (frames, messages) = written?;
    if let Some(path) = &args.report {
        let json = serde_json::to_string_pretty(&outcome.report).context("encoding the report")?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(RecordSummary {
        frames,
        messages,
        frames_dropped: outcome.frames_tap_dropped,
        frames_skipped_render: outcome.report.frames_skipped_render,
        messages_dropped: outcome.messages_tap_dropped,
    })
}
