//! `edge`: the camera-box binary. The CLI parses and dispatches to the library's `*_cmd`
//! modules.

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
    Run(edge::run_cmd::Args),
    /// Calibrate cameras from chessboard photographs (intrinsics, stereo, IR registration).
    Calibrate(edge::calibrate_cmd::Args),
    /// Detect objects, heat spots, or fuse IR onto RGB, on image files.
    #[command(flatten)]
    Detect(edge::detect_cmd::Command),
    /// Check an installed box without starting it: ONNX Runtime and, given, the box's files.
    SelfCheck(edge::self_check_cmd::Args),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => edge::run_cmd::run(args),
        Command::Calibrate(args) => edge::calibrate_cmd::run(args),
        Command::Detect(cmd) => edge::detect_cmd::run(cmd),
        Command::SelfCheck(args) => edge::self_check_cmd::run(args),
    }
}
