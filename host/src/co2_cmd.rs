//! `host co2 …`: ingest activity CSVs into the CO2 ledger, print period reports against the
//! design baseline (JSON, CSV, SVG/PNG chart) with Eq. 26 (activity-based) and Eq. 32
//! (progress-based estimate over the design model's elements and any `[[co2.segments]]`) side by side, list the
//! entries behind a total, and append corrections. The accounting lives in the `co2` crate.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

use co2::activity::{format_time_us, parse_time_us, read_csv};
use co2::{Category, Ledger, PeriodSpec, Report};

/// Arguments of `host co2`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: Co2Command,
}

#[derive(Debug, clap::Subcommand)]
enum Co2Command {
    /// Report per period: Eq. 26 (materials, transport, labour, machinery, energy, total,
    /// tCO2e) and, beside it, the Eq. 32 estimate; cumulative and baseline.
    Report(ReportArgs),
    /// Ingest activity CSVs into a ledger file (idempotent: the same rows twice count once).
    Ingest(IngestArgs),
    /// List the ledger entries behind a total, with what each contributed.
    Trace(TraceArgs),
    /// Append a correction that supersedes a ledger entry (the original stays in the trail).
    Correct(CorrectArgs),
}

/// Where the entries come from.
#[derive(Debug, clap::Args)]
struct Source {
    /// Site file (site.toml) with the `[co2]` section.
    #[arg(long)]
    site: PathBuf,
    /// Activity CSV(s): `time,kind,item,quantity,unit,distance_km,mode,segment`.
    #[arg(long, num_args = 1..)]
    activity: Vec<PathBuf>,
    /// Ledger file (SQLite); the CSVs are ingested into it first. Default: in memory.
    #[arg(long)]
    ledger: Option<PathBuf>,
}

/// How time is cut into periods.
#[derive(Debug, clap::Args)]
struct Periods {
    /// Period length in days.
    #[arg(
        long,
        conflicts_with = "period_seconds",
        required_unless_present = "period_seconds"
    )]
    period_days: Option<u32>,
    /// Period length in seconds (live runs).
    #[arg(long)]
    period_seconds: Option<u64>,
    /// Start of the first period (ISO 8601 with zone, or a date). Default: earliest entry.
    #[arg(long)]
    start: Option<String>,
    /// Number of periods. Default: up to the latest entry.
    #[arg(long)]
    periods: Option<u32>,
}

#[derive(Debug, clap::Args)]
struct ReportArgs {
    #[command(flatten)]
    source: Source,
    #[command(flatten)]
    periods: Periods,
    /// Print the report as JSON on stdout (the default when no other output is asked for).
    #[arg(long)]
    json: bool,
    /// Write the report as CSV to this file (`-` for stdout).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Draw the chart to this file (`.svg` or `.png`).
    #[arg(long)]
    chart: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct IngestArgs {
    /// Site file (site.toml) with the `[co2]` section.
    #[arg(long)]
    site: PathBuf,
    /// Activity CSV(s).
    #[arg(long, num_args = 1.., required = true)]
    activity: Vec<PathBuf>,
    /// Ledger file (SQLite), created if missing.
    #[arg(long)]
    ledger: PathBuf,
}

#[derive(Debug, clap::Args)]
struct TraceArgs {
    #[command(flatten)]
    source: Source,
    #[command(flatten)]
    periods: Periods,
    /// Period number, 1-based as in the report (`T3` → 3). Default: all.
    #[arg(long)]
    period: Option<usize>,
    /// Category: materials, transport, labour, machinery, energy. Default: all.
    #[arg(long)]
    category: Option<String>,
}

#[derive(Debug, clap::Args)]
struct CorrectArgs {
    /// Site file (site.toml) with the `[co2]` section.
    #[arg(long)]
    site: PathBuf,
    /// Ledger file (SQLite).
    #[arg(long)]
    ledger: PathBuf,
    /// Id of the entry to supersede (see `host co2 trace`).
    #[arg(long)]
    entry: i64,
    /// Corrected quantity (0 voids the entry).
    #[arg(long)]
    quantity: f64,
    /// Corrected unit. Default: the entry's.
    #[arg(long)]
    unit: Option<String>,
}

/// Runs `host co2 …`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        Co2Command::Report(a) => report(a),
        Co2Command::Ingest(a) => ingest(a),
        Co2Command::Trace(a) => trace(a),
        Co2Command::Correct(a) => correct(a),
    }
}

fn load_site(path: &Path) -> anyhow::Result<site::SiteConfig> {
    site::SiteConfig::load(path).with_context(|| format!("loading site file {}", path.display()))
}

fn open_ledger(path: Option<&Path>) -> anyhow::Result<Ledger> {
    match path {
        Some(p) => Ledger::open(p).with_context(|| format!("opening ledger {}", p.display())),
        None => Ledger::open_in_memory().context("opening in-memory ledger"),
    }
}

/// Reads and checks every CSV, then ingests them; returns the ledger.
fn load(
    site: &site::SiteConfig,
    files: &[PathBuf],
    ledger: Option<&Path>,
) -> anyhow::Result<Ledger> {
    let resolved = site
        .co2
        .resolve()
        .with_context(|| format!("[co2] of {}", site.source.display()))?;
    let mut ledger = open_ledger(ledger)?;
    for file in files {
        let reader = File::open(file)
            .with_context(|| format!("opening activity file {}", file.display()))?;
        let rows = read_csv(BufReader::new(reader), &resolved)
            .with_context(|| format!("activity file {}", file.display()))?;
        let summary = ledger
            .ingest_csv_rows(&site.site.id, &rows)
            .with_context(|| format!("ingesting {}", file.display()))?;
        eprintln!(
            "{}: {} rows, {} new, {} already in the ledger",
            file.display(),
            rows.len(),
            summary.inserted,
            summary.duplicates
        );
    }
    Ok(ledger)
}

fn spec(p: &Periods) -> anyhow::Result<PeriodSpec> {
    let mut spec = match (p.period_days, p.period_seconds) {
        (Some(0), _) | (_, Some(0)) => bail!("the period length must be > 0"),
        (Some(d), None) => PeriodSpec::days(d),
        (None, Some(s)) => PeriodSpec::seconds(s),
        _ => bail!("give exactly one of --period-days, --period-seconds"),
    };
    if let Some(start) = &p.start {
        spec.start_us = Some(parse_time_us(start).with_context(|| {
            format!("--start `{start}` is not ISO 8601 with a zone (e.g. 2026-03-01T00:00:00Z)")
        })?);
    }
    spec.count = p.periods;
    Ok(spec)
}

fn report(a: ReportArgs) -> anyhow::Result<()> {
    let site = load_site(&a.source.site)?;
    let ledger = load(&site, &a.source.activity, a.source.ledger.as_deref())?;
    let spec = spec(&a.periods)?;
    // Eq. 32 design lines: the design model's elements and any [[co2.segments]].
    let design = crate::design_cmd::design_lines(&site)?;
    let report = Report::build(&ledger, &site.co2, &design, &site.site.id, spec)
        .with_context(|| format!("building the CO2 report of {}", site.source.display()))?;
    let mut wrote = false;
    if let Some(path) = &a.csv {
        if path.as_os_str() == "-" {
            report
                .write_csv(std::io::stdout().lock())
                .context("writing CSV to stdout")?;
        } else {
            let file =
                File::create(path).with_context(|| format!("creating {}", path.display()))?;
            report
                .write_csv(std::io::BufWriter::new(file))
                .with_context(|| format!("writing {}", path.display()))?;
        }
        wrote = true;
    }
    if let Some(path) = &a.chart {
        let title = format!(
            "CO2 of {}: Eq. 26 per period and cumulative, Eq. 32 estimate, baseline (tCO2e)",
            if site.site.name.is_empty() {
                &site.site.id
            } else {
                &site.site.name
            }
        );
        co2::chart::write(&report, &title, path).context("drawing the chart")?;
        wrote = true;
    }
    if a.json || !wrote {
        println!("{}", report.to_json());
    }
    Ok(())
}

fn ingest(a: IngestArgs) -> anyhow::Result<()> {
    let site = load_site(&a.site)?;
    let ledger = load(&site, &a.activity, Some(&a.ledger))?;
    let n = ledger
        .count(&site.site.id)
        .context("counting ledger entries")?;
    println!(
        "{}: {n} entries for site {}",
        a.ledger.display(),
        site.site.id
    );
    Ok(())
}

fn trace(a: TraceArgs) -> anyhow::Result<()> {
    let site = load_site(&a.source.site)?;
    let ledger = load(&site, &a.source.activity, a.source.ledger.as_deref())?;
    let spec = spec(&a.periods)?;
    let category = match &a.category {
        Some(c) => Some(Category::from_name(c).with_context(|| {
            format!(
                "--category `{c}` is not one of materials, transport, labour, machinery, energy"
            )
        })?),
        None => None,
    };
    let period = match a.period {
        Some(0) => bail!("--period is 1-based (T1 is 1)"),
        p => p.map(|p| p - 1),
    };
    let traced = co2::trace(&ledger, &site.co2, &site.site.id, spec, period, category)
        .context("tracing the CO2 report")?;
    println!("period,entry,source,key,time,kind,item,quantity,unit,distance_km,mode,segment,corrects,category,t,basis");
    let mut sum = 0.0;
    for t in &traced {
        let e = &t.entry;
        let a = &e.activity;
        sum += t.emission.t;
        let opt = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
        println!(
            "T{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.6},\"{}\"",
            t.period + 1,
            e.id,
            e.source,
            e.key,
            format_time_us(a.time_us),
            a.kind,
            a.item,
            opt(a.quantity),
            a.unit,
            opt(a.distance_km),
            a.mode.as_deref().unwrap_or(""),
            a.segment.as_deref().unwrap_or(""),
            e.corrects.map(|c| c.to_string()).unwrap_or_default(),
            t.emission.category.name(),
            t.emission.t,
            t.emission.basis.replace('"', "'")
        );
    }
    eprintln!("{} entries, {sum:.6} tCO2e", traced.len());
    Ok(())
}

fn correct(a: CorrectArgs) -> anyhow::Result<()> {
    let site = load_site(&a.site)?;
    let resolved = site
        .co2
        .resolve()
        .with_context(|| format!("[co2] of {}", site.source.display()))?;
    let ledger = open_ledger(Some(&a.ledger))?;
    let original = ledger
        .entries(&site.site.id)
        .context("reading ledger entries")?
        .into_iter()
        .find(|e| e.id == a.entry)
        .with_context(|| {
            format!(
                "no entry {} for site {} in {}",
                a.entry,
                site.site.id,
                a.ledger.display()
            )
        })?;
    let mut fixed = original.activity.clone();
    fixed.quantity = Some(a.quantity);
    if let Some(unit) = a.unit {
        fixed.unit = unit;
    }
    fixed.evaluate(&resolved).context("the corrected entry")?;
    let key = format!(
        "correct/{}/{}",
        a.entry,
        co2::ledger::content_key(&fixed, 0)
    );
    match ledger
        .correct(&site.site.id, a.entry, "cli", &key, &fixed)
        .context("appending the correction")?
    {
        Some(id) => println!("entry {id} supersedes entry {}", a.entry),
        None => println!(
            "this correction of entry {} is already in the ledger",
            a.entry
        ),
    }
    Ok(())
}
