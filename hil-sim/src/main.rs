//! `hil-sim`: plays a whole simulated site through the real edge and host code.

use clap::{Parser, Subcommand};

/// Hardware-in-the-loop simulator: renders a site's cameras, runs real edge pipelines on the
/// frames, streams to a real host over real links, injects faults, scores against truth.
#[derive(Parser)]
#[command(name = "hil-sim", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario to its end (faster than real time) and write the scoring report JSON.
    Run(hil_sim::run_cmd::Args),
    /// Run a scenario in real time until Ctrl-C, printing positions and CO2, with the dashboard.
    Live(hil_sim::live_cmd::Args),
    /// Run a scenario and write its rendered frames to MCAP.
    Record(hil_sim::record_cmd::Args),
    /// Feed the frames of a recording back into edge pipelines.
    Replay(hil_sim::replay_cmd::Args),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => hil_sim::run_cmd::run(args),
        Command::Live(args) => hil_sim::live_cmd::run(args),
        Command::Record(args) => hil_sim::record_cmd::run(args),
        Command::Replay(args) => hil_sim::replay_cmd::run(args),
    }
}
