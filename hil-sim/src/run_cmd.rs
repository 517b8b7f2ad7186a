//! `hil-sim run`: runs a scenario to its end, faster than real time where it can, and writes
//! the scoring report JSON (and, with `--mot-out`, the scored tracks as MOTChallenge files).

use std::path::PathBuf;

use anyhow::Context;

use crate::scenario::Scenario;
use crate::sim::{run_scenario, RunOptions};

/// Arguments of `hil-sim run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Scenario file (TOML, see hil-sim/SCENARIOS.md).
    #[arg(long)]
    pub scenario: PathBuf,
    /// Where to write the report JSON (printed to stdout when absent).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Simulated seconds per wall second (default: the scenario's `speed`).
    #[arg(long)]
    pub speed: Option<f64>,
    /// Simulated duration in seconds (default: the scenario's `duration_s`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Also write the generated site.toml here.
    #[arg(long)]
    pub site_out: Option<PathBuf>,
    /// Also write the scored truth and host tracks into this folder as MOTChallenge files
    /// per class (`gt_<class>.txt`, `hyp_<class>.txt`, `gate.txt`), for an independent
    /// scorer such as `tests/tests/common/mot_score.py` (motmetrics).
    #[arg(long)]
    pub mot_out: Option<PathBuf>,
    /// Also write the host's final inventory here as CSV (`host::inventory::csv_from_items`).
    #[arg(long)]
    pub inventory_out: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let scenario = Scenario::load(&args.scenario)?;
    let outcome = run_scenario(
        &scenario,
        RunOptions {
            speed: args.speed,
            duration_s: args.duration,
            mot_out: args.mot_out.clone(),
            ..RunOptions::default()
        },
    )
    .with_context(|| format!("running scenario {}", args.scenario.display()))?;
    let json = serde_json::to_string_pretty(&outcome.report).context("encoding the report")?;
    match &args.report {
        Some(path) => {
            std::fs::write(path, &json)
                .with_context(|| format!("writing report {}", path.display()))?;
            eprintln!("report written to {}", path.display());
        }
        None => println!("{json}"),
    }
    if let Some(path) = &args.inventory_out {
        std::fs::write(
            path,
            host::inventory::csv_from_items(&outcome.final_snapshot.inventory),
        )
        .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.site_out {
        std::fs::write(path, &outcome.site_toml)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
