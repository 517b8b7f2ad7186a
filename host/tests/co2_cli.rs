//! `host co2 …` end to end: the 20-period example site's report (shape of S0 Table 2), CSV and
//! chart outputs, idempotent ingest into a ledger file, trace and correction.

use std::path::{Path, PathBuf};
use std::process::Command;

fn host() -> Command {
    Command::new(env!("CARGO_BIN_EXE_host"))
}

fn example(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../co2/examples/chengbei")
        .join(file)
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("host-co2-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run host");
    assert!(
        out.status.success(),
        "host failed: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn report_json(extra: &[&str]) -> serde_json::Value {
    let mut cmd = host();
    cmd.args(["co2", "report", "--site"])
        .arg(example("site.toml"))
        .arg("--activity")
        .arg(example("activity.csv"))
        .args(["--period-days", "14", "--json"])
        .args(extra);
    serde_json::from_str(&run_ok(&mut cmd)).expect("report is JSON")
}

const SIX: [&str; 6] = [
    "materials_t",
    "transport_t",
    "labour_t",
    "machinery_t",
    "energy_t",
    "total_t",
];

#[test]
fn example_report_has_twenty_periods_and_the_table2_keys() {
    let r = report_json(&[]);
    let periods = r["periods"].as_array().unwrap();
    assert_eq!(periods.len(), 20);
    for p in periods {
        for k in ["start", "end"].iter().chain(SIX.iter()) {
            assert!(p.get(*k).is_some(), "period lacks {k}: {p}");
        }
        let parts: f64 = SIX[..5].iter().map(|k| p[*k].as_f64().unwrap()).sum();
        assert!(
            (parts - p["total_t"].as_f64().unwrap()).abs() < 1e-9,
            "Eq. 26 per period"
        );
    }
    assert_eq!(periods[0]["start"], "2026-03-02T00:00:00Z");
    assert_eq!(periods[19]["end"], "2026-12-07T00:00:00Z");
    for k in SIX {
        let sum: f64 = periods.iter().map(|p| p[k].as_f64().unwrap()).sum();
        assert!((sum - r["total"][k].as_f64().unwrap()).abs() < 1e-9, "{k}");
    }
    assert_eq!(r["baseline_t"].as_f64(), Some(225.0));
    let cumulative = r["cumulative_t"].as_array().unwrap();
    assert_eq!(cumulative.len(), 20);
    let last = cumulative[19].as_f64().unwrap();
    assert!((last - r["total"]["total_t"].as_f64().unwrap()).abs() < 1e-9);
    assert!(
        last > 100.0 && last < 225.0,
        "the example stays under its baseline: {last}"
    );
    // Labour is a few worker-days per period, as in S0 Table 2 (0.01–0.02 t).
    for p in periods {
        let labour = p["labour_t"].as_f64().unwrap();
        assert!((0.005..0.025).contains(&labour), "{labour}");
    }
    let modules: Vec<&str> = r["en15978"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["module"].as_str().unwrap())
        .collect();
    assert_eq!(modules, ["A1-A3", "A4", "A5"]);
}

#[test]
fn csv_and_charts_are_written() {
    let dir = scratch("outputs");
    let csv = dir.join("report.csv");
    let svg = dir.join("chart.svg");
    let png = dir.join("chart.png");
    for (flag, path) in [("--csv", &csv), ("--chart", &svg), ("--chart", &png)] {
        let mut cmd = host();
        cmd.args(["co2", "report", "--site"])
            .arg(example("site.toml"))
            .arg("--activity")
            .arg(example("activity.csv"))
            .args(["--period-days", "14", flag])
            .arg(path);
        let stdout = run_ok(&mut cmd);
        assert!(stdout.is_empty(), "no JSON unless --json: {stdout}");
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 1 + 20 + 1);
    assert!(text.starts_with(
        "period,start,end,materials_t,transport_t,labour_t,machinery_t,energy_t,total_t"
    ));
    let svg_text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        svg_text.contains("baseline 225 t"),
        "the chart shows the baseline"
    );
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn ledger_ingest_is_idempotent_and_traceable_and_correctable() {
    let dir = scratch("ledger");
    let db = dir.join("ledger.db");
    let ingest = |db: &Path| {
        let mut cmd = host();
        cmd.args(["co2", "ingest", "--site"])
            .arg(example("site.toml"))
            .arg("--activity")
            .arg(example("activity.csv"))
            .arg("--ledger")
            .arg(db);
        run_ok(&mut cmd)
    };
    let first = ingest(&db);
    let second = ingest(&db);
    assert_eq!(first, second, "same entry count after a second ingest");
    let once = report_json(&[]);
    let db_str = db.to_str().unwrap();
    let from_ledger = report_json(&["--ledger", db_str]);
    assert_eq!(
        once["total"], from_ledger["total"],
        "re-ingesting counts once"
    );

    // The entries behind T1's machinery total add up to it.
    let mut cmd = host();
    cmd.args(["co2", "trace", "--site"])
        .arg(example("site.toml"))
        .args([
            "--ledger",
            db_str,
            "--period-days",
            "14",
            "--period",
            "1",
            "--category",
            "machinery",
        ]);
    let trace = run_ok(&mut cmd);
    let rows: Vec<&str> = trace.lines().skip(1).collect();
    assert!(!rows.is_empty());
    let sum: f64 = rows
        .iter()
        .map(|r| r.split(',').nth(13).unwrap().parse::<f64>().unwrap())
        .sum();
    let t1 = once["periods"][0]["machinery_t"].as_f64().unwrap();
    assert!((sum - t1).abs() < 1e-5, "{sum} vs {t1}");

    // Void the first machinery entry: T1's machinery drops by its contribution.
    let first_row: Vec<&str> = rows[0].split(',').collect();
    let (entry, contribution) = (first_row[1], first_row[13].parse::<f64>().unwrap());
    let mut cmd = host();
    cmd.args(["co2", "correct", "--site"])
        .arg(example("site.toml"))
        .args(["--ledger", db_str, "--entry", entry, "--quantity", "0"]);
    run_ok(&mut cmd);
    let corrected = report_json(&["--ledger", db_str]);
    let t1_after = corrected["periods"][0]["machinery_t"].as_f64().unwrap();
    assert!(
        (t1 - contribution - t1_after).abs() < 1e-5,
        "{t1} - {contribution} vs {t1_after}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_unit_is_an_error_naming_file_and_line() {
    let dir = scratch("bad");
    let csv = dir.join("bad.csv");
    std::fs::write(
        &csv,
        "time,kind,item,quantity,unit,distance_km,segment\n2026-03-02T09:00:00Z,material,Gravel,3,t,,\n2026-03-02T09:00:00Z,material,Gravel,3,tons,,\n",
    )
    .unwrap();
    let out = host()
        .args(["co2", "report", "--site"])
        .arg(example("site.toml"))
        .arg("--activity")
        .arg(&csv)
        .args(["--period-days", "14", "--json"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("bad.csv") && stderr.contains("line 3") && stderr.contains("tons"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
