//! `edge`: the camera-box binary. The CLI parses and calls the library.

use clap::{Parser, Subcommand};

/// Camera box: captures RGB and IR frames, finds objects and heat spots, and streams compact
/// reports to the site host.
#[derive(Parser)]
#[command(name = "edge", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the box: sources → stages → reports → uplink, until Ctrl-C.
    Run,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run => anyhow::bail!("`edge run` is not built yet"),
    }
}
