//! `hil-sim live`: runs a scenario in real time until Ctrl-C with a real host, printing live
//! positions and CO2 once per second, with the host's dashboard on `--http`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;

use crate::scenario::Scenario;
use crate::sim::{run_scenario, RunOptions};

/// Arguments of `hil-sim live`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Scenario file (TOML, see hil-sim/SCENARIOS.md).
    #[arg(long)]
    pub scenario: PathBuf,
    /// Address of the host's dashboard.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub http: SocketAddr,
}

/// Runs the command (blocks until Ctrl-C).
pub fn run(args: Args) -> anyhow::Result<()> {
    let scenario = Scenario::load(&args.scenario)?;
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let signal_rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("signal runtime")?;
    std::thread::Builder::new()
        .name("ctrl-c".into())
        .spawn(move || {
            signal_rt.block_on(async {
                let _ = tokio::signal::ctrl_c().await;
            });
            flag.store(true, Ordering::Relaxed);
        })
        .context("starting the Ctrl-C thread")?;
    println!(
        "hil-sim live: scenario {} ({} boxes) in real time; dashboard on http://{}/ ; Ctrl-C to stop",
        scenario.name, scenario.cameras.count, args.http
    );
    let outcome = run_scenario(
        &scenario,
        RunOptions {
            speed: Some(1.0),
            until: Some(stop),
            http: Some(args.http),
            print_live: true,
            ..RunOptions::default()
        },
    )
    .with_context(|| format!("running scenario {}", args.scenario.display()))?;
    let r = &outcome.report;
    println!(
        "stopped after {:.1} s: {} reports sent, {} acked, {} lost; CO2 {:?} t",
        r.duration_s, r.reports_sent, r.reports_acked, r.reports_lost, r.co2_total_t
    );
    Ok(())
}
