//! `host`: the site-office service. The CLI parses and dispatches to the library's `*_cmd`
//! modules.

use std::path::PathBuf;

use anyhow::Context;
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
    /// Check an installed host without starting it: version and, given, the site file.
    SelfCheck(SelfCheckArgs),
}

/// Arguments of `host self-check`.
#[derive(clap::Args)]
struct SelfCheckArgs {
    /// The site file as the service reads it (the unit's is /etc/site-vision/site.toml).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
}

/// Loads what `host run` refuses to start without (site file, retention and dashboard
/// settings with the token and TLS files they name), binding nothing.
fn self_check(args: SelfCheckArgs) -> anyhow::Result<()> {
    println!(
        "host {} ({}-{})",
        env!("CARGO_PKG_VERSION"),
        std::env::consts::ARCH,
        std::env::consts::OS
    );
    let Some(config) = args.config else {
        println!("site file: not checked (give --config)");
        return Ok(());
    };
    let site = site::SiteConfig::load(&config)
        .with_context(|| format!("loading site file {}", config.display()))?;
    host::retention::RetentionPolicy::from_settings(&site.host.retention, &config)?;
    host::dashboard::security::Security::load(&site.host.dashboard, &config)?;
    println!(
        "site file {}: {} device(s), retention and dashboard settings valid",
        config.display(),
        site.devices.len()
    );
    Ok(())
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
        Command::SelfCheck(args) => self_check(args),
    }
}
