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
    /// Run a scenario in real time until Ctrl-C, with the host's dashboard.
    Live,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Live => anyhow::bail!("`hil-sim live` is not built yet"),
    }
}
