//! `host run --config site.toml [--db host.db] [--listen 127.0.0.1:7700] [--serial PATH]…
//! [--http 127.0.0.1:8080] [--record host.mcap | --record-dir DIR] [--activity records.csv]…`:
//! runs the host until Ctrl-C, printing one compact line of live positions per second,
//! feeding worker and machine time into the live CO2 ledger ([`crate::live_co2`]) every
//! second, serving the dashboard (TLS + tokens from `[host.dashboard]`; refused beyond
//! loopback without them) and recording to MCAP when asked, and deleting what is past its
//! `[host.retention]` limit on schedule ([`crate::retention`]).

use anyhow::Context;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Arguments of `host run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The site file.
    #[arg(long)]
    pub config: PathBuf,
    /// SQLite state (the delivery journal and ack points, track history, inventory, alerts,
    /// CO2 ledger); default in memory — then a host restart forgets what it acked.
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
    /// Serve the dashboard, JSON API and /metrics on this address, e.g. 127.0.0.1:8080.
    #[arg(long)]
    pub http: Option<String>,
    /// Record everything received and derived to this MCAP file (Foxglove schemas); one
    /// file, not rotated nor aged out (see --record-dir).
    #[arg(long, conflicts_with = "record_dir")]
    pub record: Option<PathBuf>,
    /// Record into this folder instead: a new file every `[host.retention] record_rotate_min`,
    /// files deleted `recordings_h` after their end.
    #[arg(long)]
    pub record_dir: Option<PathBuf>,
    /// Supervisor activity CSVs ingested into the live CO2 ledger at start (repeatable).
    #[arg(long)]
    pub activity: Vec<PathBuf>,
    /// Length of one CO2 report period, seconds.
    #[arg(long, default_value_t = 3600)]
    pub co2_period_s: u64,
}

/// How often the tokens file is re-read (an added or removed token applies within this).
const TOKENS_POLL: Duration = Duration::from_secs(5);

/// How often the retention schedule looks at the clock (it acts per `[host.retention]`).
const RETENTION_POLL: Duration = Duration::from_secs(10);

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
        // Colour codes only on a terminal: under systemd the journal would store every line
        // as raw bytes.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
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
    // Settings first: a bad [host.dashboard] or [host.retention] stops the host before it
    // accepts anything.
    let policy =
        crate::retention::RetentionPolicy::from_settings(&site.host.retention, &args.config)?;
    // The dashboard's address is bound and checked before the host starts: a refused
    // (exposed) bind stops it before any box is accepted.
    let dashboard = match &args.http {
        Some(addr) => {
            let security =
                crate::dashboard::security::Security::load(&site.host.dashboard, &args.config)?;
            let http = tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("binding the dashboard on {addr}"))?;
            let local = http
                .local_addr()
                .with_context(|| format!("the dashboard address {addr}"))?;
            security.check_bind(local)?;
            Some((security, http, local))
        }
        None => None,
    };
    let origin = (
        site.site.origin_lat_deg,
        site.site.origin_lon_deg,
        site.site.origin_alt_m,
    );
    let mut record_dir = None;
    let recorder = match (&args.record, &args.record_dir) {
        (Some(path), _) => {
            let rec = crate::record::Recorder::create(path, origin)
                .with_context(|| format!("creating the recording {}", path.display()))?;
            Some(crate::record::SharedRecorder::new(rec))
        }
        (None, Some(dir)) => {
            let rd = crate::retention::RecordingDir::create(dir, origin, clock.now_us())
                .with_context(|| format!("creating the recording folder {}", dir.display()))?;
            let rec = rd.recorder.clone();
            record_dir = Some(rd);
            Some(rec)
        }
        (None, None) => None,
    };
    if args.db.is_none() {
        println!(
            "host: WARNING no --db: the delivery journal is in memory; acked reports are lost \
             if this process stops (boxes have already deleted them)"
        );
    }
    let opts = crate::HostOptions {
        db_path: args.db.clone(),
        recorder: recorder.clone(),
        ..crate::HostOptions::new(clock.clone())
    };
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
        Some(db) => co2::Ledger::open(db.with_extension("co2.db")),
        None => co2::Ledger::open_in_memory(),
    }
    .context("opening the CO2 ledger")?;
    let mut live = crate::live_co2::LiveCo2::new(
        handle.site(),
        ledger,
        co2::PeriodSpec::seconds(args.co2_period_s.max(1)),
    );
    // Eq. 32 lines from the design model ([design]) and any [[co2.segments]].
    live.set_design_lines(crate::design_cmd::design_lines(handle.site())?);
    for csv in &args.activity {
        let summary = live.ingest_csv(csv)?;
        println!("host: activity {}: {summary:?}", csv.display());
    }
    let live = crate::live_co2::SharedLiveCo2::new(live);
    tokio::spawn(live.clone().run(handle.clone(), Duration::from_secs(1)));
    let retention = Arc::new(crate::retention::Retention::new(
        policy,
        args.db.clone(),
        &site_id,
        record_dir,
        clock.clone(),
    ));
    tokio::spawn({
        let handle = handle.clone();
        retention
            .clone()
            .run(RETENTION_POLL, async move { handle.stopped().await })
    });
    if let Some((security, http, local)) = dashboard {
        let mut dash = crate::dashboard::Dashboard::new(handle.clone(), Arc::new(live.clone()))
            .with_retention(retention.clone());
        let access = match &security.access {
            Some(access) => {
                dash = dash.with_access(access.clone());
                if let Some(path) = security.tokens_file.clone() {
                    let handle = handle.clone();
                    tokio::spawn(
                        access
                            .clone()
                            .watch_file(path, TOKENS_POLL, async move { handle.stopped().await }),
                    );
                }
                format!("{} tokens", security.tokens)
            }
            None => "no tokens: open to this machine".into(),
        };
        match security.tls.clone() {
            Some(tls) => {
                println!("host: dashboard on https://{local}/ (TLS, {access})");
                tokio::spawn(async move {
                    if let Err(e) = dash.serve_tls(http, tls).await {
                        tracing::error!(error = %e, "dashboard stopped");
                    }
                });
            }
            None => {
                println!("host: dashboard on http://{local}/ ({access})");
                tokio::spawn(async move {
                    if let Err(e) = dash.serve(http).await {
                        tracing::error!(error = %e, "dashboard stopped");
                    }
                });
            }
        }
    }

    // Under systemd (Type=notify): ready once the listeners are bound; the watchdog is
    // pinged from this loop after a snapshot, so a host whose state is stuck gets restarted.
    let notifier = crate::service::Notifier::from_env();
    let watchdog = crate::service::watchdog_interval();
    notifier.notify_or_log("READY=1");
    let mut ticker =
        tokio::time::interval(Duration::from_secs(1).min(watchdog.unwrap_or(Duration::MAX)));
    // One future for the whole loop: a SIGINT that lands while the loop body runs (a snapshot,
    // a blocked journal write) is still seen at the next select (a fresh `ctrl_c()` per pass
    // would miss it, and systemd would SIGKILL after its stop timeout).
    let mut interrupt = std::pin::pin!(tokio::signal::ctrl_c());
    loop {
        tokio::select! {
            _ = &mut interrupt => break,
            _ = ticker.tick() => {}
        }
        let snap = handle.snapshot();
        println!("{}", status_line(&snap));
        // A tick is at most half the watchdog period, so a ping per tick is always in time.
        if watchdog.is_some() {
            notifier.notify_or_log("WATCHDOG=1");
        }
    }
    notifier.notify_or_log("STOPPING=1");
    println!("host: shutting down");
    let snap = handle.snapshot();
    live.record_now(&handle);
    match crate::dashboard::Co2Source::report(&live) {
        Ok(r) => println!(
            "host: live activity {:.0} worker-s, CO2 (Eq. 26) {:.4} tCO2e",
            snap.activity.worker_seconds, r.eq26.total.total_t
        ),
        Err(e) => println!("host: CO2 report unavailable: {e}"),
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
    if let Some(recorder) = recorder {
        if let Some(path) = recorder.finish().context("finishing the MCAP recording")? {
            println!("host: recording written to {}", path.display());
        }
    }
    Ok(())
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
