//! `host`: the site-office service. The CLI parses and dispatches to the library's `*_cmd`
//! modules.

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
    Run(host::run_cmd::Args),
    /// CO2 ledger: ingest activity records, print period reports against the baseline.
    Co2(host::co2_cmd::Args),
    /// Design model (IFC / plain elements): summary, element table, progress back to BIM.
    Design(host::design_cmd::Args),
    /// Box keys: init, enrol, list, rotate, revoke.
    Keys(host::keys_cmd::Args),
    /// Plan where the masts go (S0 Eq. 1–3 + stereo angle, IR px/m, detectable height).
    PlanCameras(host::plan_cmd::Args),
    /// Dashboard access tokens (viewer/admin): add (prints the token once), list, remove.
    Tokens(host::access_cmd::TokensArgs),
    /// TLS for the dashboard: a self-signed certificate for a first install.
    Tls(host::access_cmd::TlsArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => host::run_cmd::run(args),
        Command::Co2(args) => host::co2_cmd::run(args),
        Command::Design(args) => host::design_cmd::run(args),
        Command::Keys(args) => host::keys_cmd::run(args),
        Command::PlanCameras(args) => host::plan_cmd::run(args),
        Command::Tokens(args) => host::access_cmd::run_tokens(args),
        Command::Tls(args) => host::access_cmd::run_tls(args),
    }
}
