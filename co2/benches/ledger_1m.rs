//! Bench: 1 M activity records parsed from CSV, ingested into a SQLite ledger file and
//! reported in 20 periods (target ≤ 5 s in total). Prints each stage's wall time.
//!
//! Run: `cargo bench -p co2 --bench ledger_1m` (`CO2_BENCH_RECORDS=N` to change the count).

use std::time::Instant;

use co2::activity::{for_each_csv_row, CSV_HEADER};
use co2::{Co2Config, Ledger, MachineKind, PeriodSpec, Report, SegmentConfig};

fn config() -> Co2Config {
    Co2Config {
        baseline_t: Some(225.0),
        transport_kg_per_t_km: Some(0.1),
        machinery: vec![MachineKind {
            kind: "excavator".into(),
            fuel_rate_l_per_h: 18.0,
            fuel: "Diesel".into(),
        }],
        segments: vec![SegmentConfig {
            id: "foundation".into(),
            design_t: Some(40.0),
            design_quantity: 200.0,
            design_unit: "m3".into(),
            ..SegmentConfig::default()
        }],
        ..Co2Config::default()
    }
}

/// A deterministic CSV of `n` records spread over 280 days, all six kinds (diesel through
/// machine hours only: an energy row of diesel is refused by default; transport by road;
/// progress rows are states, X_m growing with the row index).
fn make_csv(n: usize) -> String {
    let rows = [
        (
            "material",
            "Hot rolled carbon steel beam",
            "0.5",
            "t",
            "",
            "",
        ),
        ("material", "Concrete C30", "2", "m3", "", ""),
        ("transport", "Portland cement", "1", "t", "35", "road"),
        ("labour", "worker", "8", "worker-h", "", ""),
        ("machinery", "excavator", "0.5", "h", "", ""),
        ("energy", "Electricity", "12", "kWh", "", ""),
        ("energy", "Electricity", "20", "kWh", "", ""),
        ("progress", "", "", "m3", "", "foundation"),
    ];
    let start = 1_772_323_200i64; // 2026-03-01T00:00:00Z
    let span_s = 280 * 86_400i64;
    let mut out = String::with_capacity(n * 64);
    out.push_str(&CSV_HEADER.join(","));
    out.push('\n');
    for i in 0..n {
        let t = start + (i as i64 * span_s) / n as i64;
        let time = chrono::DateTime::from_timestamp(t, 0)
            .map(|d| d.format("%Y-%m-%dT%H:%M:%SZ").to_string())
            .unwrap_or_default();
        let (kind, item, q, unit, d, mode) = rows[i % rows.len()];
        if kind == "progress" {
            let built = 200.0 * i as f64 / n as f64;
            out.push_str(&format!("{time},{kind},,{built},{unit},,,{mode}\n"));
        } else {
            out.push_str(&format!("{time},{kind},{item},{q},{unit},{d},{mode},\n"));
        }
    }
    out
}

/// This process's user + system CPU time in seconds (Linux `/proc/self/stat`, ticks of
/// 1/100 s), or `None` elsewhere: on a shared machine CPU time is steadier than wall time.
fn cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the `(comm)`: state is field 3, utime 14, stime 15.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: usize = std::env::var("CO2_BENCH_RECORDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000);
    let cfg = config();
    let resolved = cfg.resolve()?;
    let csv = make_csv(n);
    let dir = std::env::temp_dir().join(format!("co2-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("ledger.db");

    let cpu0 = cpu_s();
    let t0 = Instant::now();
    let mut activities = Vec::with_capacity(n);
    for_each_csv_row(csv.as_bytes(), |row| {
        row.activity
            .evaluate(&resolved)
            .map_err(|source| co2::CsvError::Eval {
                line: row.line,
                content: row.content.clone(),
                source,
            })?;
        activities.push(row.activity);
        Ok(())
    })?;
    let t_parse = t0.elapsed();

    let t1 = Instant::now();
    let in_memory = std::env::var_os("CO2_BENCH_IN_MEMORY").is_some();
    let mut ledger = if in_memory {
        Ledger::open_in_memory()?
    } else {
        Ledger::open(&path)?
    };
    let summary = ledger.ingest_activities("bench-site", "csv", &activities)?;
    let t_ingest = t1.elapsed();

    let cpu_ingest = cpu_s();
    let t2 = Instant::now();
    let again = ledger.ingest_activities("bench-site", "csv", &activities)?;
    let t_reingest = t2.elapsed();

    let t_scan0 = Instant::now();
    let mut scanned = 0u64;
    ledger.for_each_effective_activity("bench-site", |_, _| {
        scanned += 1;
        Ok(())
    })?;
    let t_scan = t_scan0.elapsed();

    let cpu_scan = cpu_s();
    let t3 = Instant::now();
    let lines = cfg.design_lines();
    let report = Report::build(&ledger, &cfg, &lines, "bench-site", PeriodSpec::days(14))?;
    let t_report = t3.elapsed();
    let cpu_report = cpu_s();

    let total = t_parse + t_ingest + t_report;
    println!(
        "ledger: {}",
        if in_memory { "in memory" } else { "file (WAL)" }
    );
    println!(
        "records: {n} (inserted {}, re-ingest duplicates {})",
        summary.inserted, again.duplicates
    );
    println!("parse+check CSV : {:>8.3} s", t_parse.as_secs_f64());
    println!("ingest (SQLite) : {:>8.3} s", t_ingest.as_secs_f64());
    println!("re-ingest (dups): {:>8.3} s", t_reingest.as_secs_f64());
    println!(
        "scan only       : {:>8.3} s ({scanned} rows; part of the report)",
        t_scan.as_secs_f64()
    );
    println!(
        "report 14-day   : {:>8.3} s ({} periods, Eq. 26 {:.3} tCO2e, Eq. 32 {:.3} tCO2e)",
        t_report.as_secs_f64(),
        report.periods.len(),
        report.eq26.total.total_t,
        report.eq32.total_t
    );
    println!(
        "parse+ingest+report: {:.3} s (target <= 5 s)",
        total.as_secs_f64()
    );
    match (cpu0, cpu_ingest, cpu_scan, cpu_report) {
        (Some(a), Some(b), Some(c), Some(d)) => println!(
            "CPU time of parse+ingest+report: {:.2} s (all threads; wall above includes waiting for the shared cores)",
            (b - a) + (d - c)
        ),
        _ => println!("CPU time: unavailable (no /proc/self/stat)"),
    }
    drop(ledger);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
