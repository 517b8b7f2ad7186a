//! `host run --config site.toml [--db host.db] [--listen 127.0.0.1:7700] [--serial PATH]…`:
//! runs the host until Ctrl-C, printing one compact line of live positions per second and
//! feeding worker and machine time into the CO2 ledger (the `co2` crate) every 10 s.

use anyhow::Context;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Arguments of `host run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The site file.
    #[arg(long)]
    pub config: PathBuf,
    /// SQLite state (acks, track history, inventory, alerts, CO2 ledger); default in memory.
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// TCP address boxes connect to.
    #[arg(long, default_value = "127.0.0.1:7700")]
    pub listen: String,
    /// Serial ports boxes are attached to (repeatable), served at `--baud`.
    #[arg(long)]
    pub serial: Vec<String>,
    /// Baud rate of the serial ports.
    #[arg(long, default_value_t = protocol_default_baud())]
    pub baud: u32,
    /// Write the inventory as `<stem>.csv` and `<stem>.geojson` on exit.
    #[arg(long)]
    pub inventory_out: Option<PathBuf>,
}

fn protocol_default_baud() -> u32 {
    site::devices::DEFAULT_BAUD
}

/// Runs the host until Ctrl-C.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .try_init();
    let site = site::SiteConfig::load(&args.config)
        .with_context(|| format!("loading site file {}", args.config.display()))?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    runtime.block_on(run_async(args, site))
}

async fn run_async(args: Args, site: site::SiteConfig) -> anyhow::Result<()> {
    let clock: protocol::time::SharedClock = Arc::new(protocol::time::SystemClock);
    let opts = crate::HostOptions {
        db_path: args.db.clone(),
        ..crate::HostOptions::new(clock.clone())
    };
    let co2_config = site.co2.clone();
    let site_id = site.site.id.clone();
    let (host, handle) = crate::Host::new(site, opts).context("starting the host")?;
    let listener = tokio::net::TcpListener::bind(&args.listen)
        .await
        .with_context(|| format!("binding {}", args.listen))?;
    println!(
        "host: site {site_id}, listening on tcp {}",
        listener
            .local_addr()
            .map(|a| a.to_string())
            .unwrap_or_default()
    );
    tokio::spawn({
        let host = host.clone();
        async move {
            if let Err(e) = host.serve_tcp(listener).await {
                tracing::error!(error = %e, "tcp listener failed");
            }
        }
    });
    for path in &args.serial {
        let link = protocol::link::Link::open_serial(path, args.baud)
            .with_context(|| format!("opening serial port {path}"))?;
        println!("host: serving serial {path} at {} baud", args.baud);
        // One session per open; a box that reconnects on the same line is served again.
        let (host, path, baud) = (host.clone(), path.clone(), args.baud);
        tokio::spawn(async move {
            let mut link = Some(link);
            loop {
                let l = match link.take() {
                    Some(l) => l,
                    None => match protocol::link::Link::open_serial(&path, baud) {
                        Ok(l) => l,
                        Err(e) => {
                            tracing::warn!(%path, error = %e, "reopening serial port");
                            tokio::time::sleep(Duration::from_secs(1)).await;
                            continue;
                        }
                    },
                };
                host.clone().serve_link(l).await;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        });
    }
    let ledger = match &args.db {
        Some(db) => co2::Ledger::open(db.with_extension("co2.db")).map(Some),
        None => co2::Ledger::open_in_memory().map(Some),
    }
    .unwrap_or_else(|e| {
        tracing::warn!(error = %e, "CO2 ledger unavailable; live activity is not recorded");
        None
    });

    let mut ticker = tokio::time::interval(Duration::from_secs(1));
    let mut recorded = crate::snapshot::Activity::default();
    let mut ticks: u64 = 0;
    loop {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => break,
            _ = ticker.tick() => {}
        }
        ticks += 1;
        let snap = handle.snapshot();
        println!("{}", status_line(&snap));
        if ticks.is_multiple_of(10) {
            if let Some(ledger) = &ledger {
                record_activity(ledger, &site_id, &snap, &mut recorded);
            }
        }
    }
    println!("host: shutting down");
    let snap = handle.snapshot();
    if let Some(ledger) = &ledger {
        record_activity(ledger, &site_id, &snap, &mut recorded);
    }
    if let Ok(t) = co2::estimate_live_t(
        snap.activity.worker_seconds,
        &snap.activity.machine_operating_seconds,
        &co2_config,
    ) {
        println!(
            "host: live activity {:.0} worker-s, CO2 estimate {t:.4} t",
            snap.activity.worker_seconds
        );
    }
    if let Some(stem) = &args.inventory_out {
        crate::inventory::write_exports(&site_id, &snap.inventory, stem)
            .with_context(|| format!("writing inventory {}", stem.display()))?;
        println!(
            "host: inventory written to {}.csv / .geojson",
            stem.display()
        );
    }
    handle.shutdown();
    tokio::time::sleep(Duration::from_millis(200)).await;
    Ok(())
}

/// Records activity accrued since the last call as idempotent live increments.
fn record_activity(
    ledger: &co2::Ledger,
    site_id: &str,
    snap: &crate::snapshot::HostSnapshot,
    recorded: &mut crate::snapshot::Activity,
) {
    let time_us = snap.time_us as i64;
    let dw = snap.activity.worker_seconds - recorded.worker_seconds;
    if dw > 0.0 {
        let key = format!("labour/{}/{time_us}", snap.activity.since_us);
        let live = co2::LiveActivity {
            site_id,
            source: "host",
            key: &key,
            time_us,
            kind: co2::LiveKind::Labour { worker_seconds: dw },
        };
        match ledger.record_live(&live) {
            Ok(_) => recorded.worker_seconds = snap.activity.worker_seconds,
            Err(e) => tracing::warn!(error = %e, "recording labour"),
        }
    }
    let mut done: BTreeMap<String, f64> = BTreeMap::new();
    for (kind, secs) in &snap.activity.machine_operating_seconds {
        let d = secs
            - recorded
                .machine_operating_seconds
                .get(kind)
                .copied()
                .unwrap_or(0.0);
        if d > 0.0 {
            let key = format!("machinery/{kind}/{}/{time_us}", snap.activity.since_us);
            let live = co2::LiveActivity {
                site_id,
                source: "host",
                key: &key,
                time_us,
                kind: co2::LiveKind::Machinery {
                    kind,
                    operating_seconds: d,
                },
            };
            match ledger.record_live(&live) {
                Ok(_) => {
                    done.insert(kind.clone(), *secs);
                }
                Err(e) => tracing::warn!(error = %e, kind, "recording machinery"),
            }
        }
    }
    recorded.machine_operating_seconds.extend(done);
}

/// One compact line: devices up, reports/s, p99 latency, and each confirmed track.
pub fn status_line(snap: &crate::snapshot::HostSnapshot) -> String {
    let up = snap
        .devices
        .iter()
        .filter(|d| d.link == crate::snapshot::LinkState::Connected)
        .count();
    let mut s = format!(
        "[{}] dev {up}/{} | {:.0} rep/s p99 {:.0} ms drop {} |",
        snap.time_us / 1_000_000,
        snap.devices.len(),
        snap.ingest.reports_per_s,
        snap.ingest.latency_p99_ms,
        snap.ingest.dropped_fusion_lag
    );
    for t in snap.tracks.iter().filter(|t| t.confirmed) {
        s.push_str(&format!(
            " {}#{}({:.1},{:.1})",
            t.class, t.id, t.position_m[0], t.position_m[1]
        ));
    }
    let alerts = snap.alerts.len();
    if alerts > 0 {
        s.push_str(&format!(" | {alerts} alerts"));
    }
    s
}
