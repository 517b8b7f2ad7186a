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
fn example_report_has_twenty_periods_with_eq26_and_eq32_apart() {
    let r = report_json(&[]);
    let periods = r["periods"].as_array().unwrap();
    assert_eq!(periods.len(), 20);
    for p in periods {
        for k in SIX {
            assert!(p["eq26"].get(k).is_some(), "period lacks eq26.{k}: {p}");
        }
        let parts: f64 = SIX[..5]
            .iter()
            .map(|k| p["eq26"][*k].as_f64().unwrap())
            .sum();
        assert!(
            (parts - p["eq26"]["total_t"].as_f64().unwrap()).abs() < 1e-9,
            "Eq. 26 per period is its five parts"
        );
        assert!(p["eq32"]["cumulative_t"].is_number() && p["eq32"]["increment_t"].is_number());
    }
    assert_eq!(periods[0]["start"], "2026-03-02T00:00:00Z");
    assert_eq!(periods[19]["end"], "2026-12-07T00:00:00Z");
    for k in SIX {
        let sum: f64 = periods.iter().map(|p| p["eq26"][k].as_f64().unwrap()).sum();
        assert!((sum - r["eq26"][k].as_f64().unwrap()).abs() < 1e-9, "{k}");
    }
    assert_eq!(r["baseline_t"].as_f64(), Some(225.0));
    let cumulative = r["eq26"]["cumulative_t"].as_array().unwrap();
    assert_eq!(cumulative.len(), 20);
    let last = cumulative[19].as_f64().unwrap();
    assert!((last - r["eq26"]["total_t"].as_f64().unwrap()).abs() < 1e-9);
    assert!(
        last > 100.0 && last < 225.0,
        "the example stays under its baseline: {last}"
    );
    // Labour is a few worker-days per period, as in S0 Table 2 (0.01–0.02 t).
    for p in periods {
        let labour = p["eq26"]["labour_t"].as_f64().unwrap();
        assert!((0.005..0.025).contains(&labour), "{labour}");
    }
    assert_eq!(r["eq26"]["labour_unit"], "worker-day");
    assert!(r["eq26"]["labour_unit_note"]
        .as_str()
        .unwrap()
        .contains("this site's reading"));
    let modules: Vec<&str> = r["eq26"]["en15978"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["module"].as_str().unwrap())
        .collect();
    assert_eq!(modules, ["A1-A3", "A4", "A5"]);
    // Eq. 32 at the end, every element fully built:
    //   foundations     given 42 t × 340/340                               = 42 t
    //   steel-structure 19 t × 2380 kg/t = 45.22 t + 19 t × 180 km × 0.0113 kg/t·km
    //                   = 0.038646 t (rail default)                        = 45.258646 t
    //   control-building 75 m³ × 323.6 kg/m³                              = 24.27 t
    //   total                                                             = 111.528646 t
    let eq32 = &r["eq32"];
    assert!(
        (eq32["total_t"].as_f64().unwrap() - 111.528_646).abs() < 1e-6,
        "{eq32}"
    );
    let elements = eq32["elements"].as_array().unwrap();
    assert_eq!(elements.len(), 3);
    for e in elements {
        assert_eq!(e["fraction"].as_f64(), Some(1.0), "{e}");
        assert_eq!(e["progress_source"], "activity");
    }
    assert_eq!(elements[1]["en15978"], "A1-A4");
    assert_eq!(
        eq32["cumulative_t"].as_array().unwrap().last(),
        Some(&eq32["total_t"])
    );
    // Table 1's transport column is a reference only: the booked Eq. 28 for the beam is
    // 19 t × 180 km × 0.0113 kg/t·km = 0.038646 t, beside S0's 0.79 t.
    let beam = r["transport_reference"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["item"].as_str().unwrap().ends_with("steel beam"))
        .unwrap();
    assert!((beam["booked_t"].as_f64().unwrap() - 0.038_646).abs() < 1e-9);
    assert_eq!(beam["s0_table1_total_t"].as_f64(), Some(0.79));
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
        "period,start,end,eq26_materials_t,eq26_transport_t,eq26_labour_t,eq26_machinery_t,eq26_energy_t,eq26_total_t,eq26_cumulative_t,eq32_cumulative_t"
    ));
    let svg_text = std::fs::read_to_string(&svg).unwrap();
    for needle in [
        "design baseline 225.0",
        "tCO2e",
        "Eq. 26 cumulative",
        "Eq. 32 estimate",
    ] {
        assert!(svg_text.contains(needle), "the chart lacks `{needle}`");
    }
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
        once["eq26"], from_ledger["eq26"],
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
        .map(|r| r.split(',').nth(14).unwrap().parse::<f64>().unwrap())
        .sum();
    let t1 = once["periods"][0]["eq26"]["machinery_t"].as_f64().unwrap();
    assert!((sum - t1).abs() < 1e-5, "{sum} vs {t1}");

    // Void the first machinery entry: T1's machinery drops by its contribution.
    let first_row: Vec<&str> = rows[0].split(',').collect();
    let (entry, contribution) = (first_row[1], first_row[14].parse::<f64>().unwrap());
    let mut cmd = host();
    cmd.args(["co2", "correct", "--site"])
        .arg(example("site.toml"))
        .args(["--ledger", db_str, "--entry", entry, "--quantity", "0"]);
    run_ok(&mut cmd);
    let corrected = report_json(&["--ledger", db_str]);
    let t1_after = corrected["periods"][0]["eq26"]["machinery_t"]
        .as_f64()
        .unwrap();
    assert!(
        (t1 - contribution - t1_after).abs() < 1e-5,
        "{t1} - {contribution} vs {t1_after}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn refused_rows_name_the_line_and_content() {
    let dir = scratch("refused");
    for (name, row, needle) in [
        (
            "given.csv",
            "2026-03-02T09:00:00Z,transport,Concrete C30,,,,,",
            "project total",
        ),
        (
            "diesel.csv",
            "2026-03-02T09:00:00Z,energy,Diesel,200,L,,,",
            "diesel_source",
        ),
    ] {
        let csv = dir.join(name);
        std::fs::write(
            &csv,
            format!("time,kind,item,quantity,unit,distance_km,mode,segment\n{row}\n"),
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
            stderr.contains(name) && stderr.contains("line 2") && stderr.contains(row),
            "{stderr}"
        );
        assert!(stderr.contains(needle), "{stderr}");
    }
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
