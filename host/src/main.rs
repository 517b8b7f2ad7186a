//! `host`: the site-office service. The CLI parses and calls the library.

use clap::{Parser, Subcommand};

/// Site office: accepts camera boxes over TCP and serial, fuses their views into 3D tracks,
/// keeps the inventory and the CO2 ledger, and serves the dashboard.
#[derive(Parser)]
#[command(name = "host", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the host service for a site until Ctrl-C.
    Run,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run => anyhow::bail!("`host run` is not built yet"),
    }
}
