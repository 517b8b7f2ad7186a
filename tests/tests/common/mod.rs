//! Shared helpers of the end-to-end tests: run a scenario through the real edge and host
//! code, check a report against a bar with a message that says what was measured, and check
//! our tracking scores against an independent scorer (PyPI `motmetrics`).

#![allow(dead_code)] // Each test binary uses a different subset.

use std::path::{Path, PathBuf};
use std::process::Command;

use hil_sim::report::Report;
use hil_sim::scenario::Scenario;
use hil_sim::sim::{run_scenario, RunOptions};

/// Path of a shipped scenario.
pub fn scenario_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../hil-sim/scenarios")
        .join(format!("{name}.toml"))
}

/// Loads a shipped scenario.
pub fn load(name: &str) -> Scenario {
    let path = scenario_path(name);
    Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"))
}

/// Runs a scenario and prints its report (kept in the test log for the figures).
pub fn run(scenario: &Scenario) -> Report {
    run_with(scenario, None)
}

/// Like [`run`], also writing the scored truth and host tracks as MOTChallenge files into
/// `mot_out` (see `hil_sim::score::Scorer::write_mot`) for [`assert_mot_agrees`].
pub fn run_with(scenario: &Scenario, mot_out: Option<&Path>) -> Report {
    let opts = RunOptions {
        mot_out: mot_out.map(Path::to_path_buf),
        ..RunOptions::default()
    };
    let outcome = run_scenario(scenario, opts)
        .unwrap_or_else(|e| panic!("scenario {} failed to run: {e}", scenario.name));
    let json = serde_json::to_string_pretty(&outcome.report).unwrap_or_default();
    println!("report of {}:\n{json}", scenario.name);
    if let Ok(dir) = std::env::var("HIL_SIM_REPORT_DIR") {
        let _ = std::fs::create_dir_all(&dir);
        let _ = std::fs::write(
            PathBuf::from(dir).join(format!("{}.json", scenario.name)),
            &json,
        );
    }
    outcome.report
}

/// A fresh temporary folder for one test's MOT files.
pub fn mot_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("e2e-mot-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Where the Python readers are (scripts/setup installs `motmetrics` there), or a failure
/// saying what to do.
pub fn py_readers() -> String {
    std::env::var("SITE_VISION_PY_READERS").unwrap_or_else(|_| {
        panic!(
            "SITE_VISION_PY_READERS is not set: the independent MOT scorer (PyPI `motmetrics`) \
             is needed; run `eval \"$(scripts/setup)\"` first"
        )
    })
}

/// Scores the MOT files in `dir` with tests/tests/common/mot_score.py (PyPI `motmetrics`)
/// and checks that it agrees with our report: the same ID switches and |MOTA − ours| ≤ 0.01.
pub fn assert_mot_agrees(report: &Report, dir: &Path) {
    let readers = py_readers();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/common/mot_score.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(dir)
        .env("PYTHONPATH", &readers)
        .output()
        .unwrap_or_else(|e| panic!("cannot run python3 (install python3): {e}"));
    assert!(
        out.status.success(),
        "{} failed ({}): {}\n(if motmetrics is missing: eval \"$(scripts/setup)\")",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let theirs: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("mot_score.py output is not JSON: {e}"));
    println!("motmetrics on {}: {theirs}", dir.display());
    let their_idsw = theirs["idsw"].as_u64();
    assert_eq!(
        their_idsw,
        Some(report.id_switches),
        "ID switches: motmetrics {their_idsw:?}, ours {}",
        report.id_switches
    );
    let their_mota = theirs["mota"].as_f64();
    match (their_mota, report.mota) {
        (Some(a), Some(b)) => assert!(
            (a - b).abs() <= 0.01,
            "MOTA: motmetrics {a:.4}, ours {b:.4} (differ by more than 0.01)"
        ),
        (a, b) => panic!("MOTA: motmetrics {a:?}, ours {b:?} (one is not measured)"),
    }
}

/// `value` must be present and ≤ `bar`.
pub fn at_most(name: &str, value: Option<f64>, bar: f64) {
    match value {
        Some(v) => assert!(v <= bar, "{name} = {v:.4}, bar ≤ {bar}"),
        None => panic!("{name} was not measured (null in the report); bar ≤ {bar}"),
    }
}

/// `value` must be present and ≥ `bar`.
pub fn at_least(name: &str, value: Option<f64>, bar: f64) {
    match value {
        Some(v) => assert!(v >= bar, "{name} = {v:.4}, bar ≥ {bar}"),
        None => panic!("{name} was not measured (null in the report); bar ≥ {bar}"),
    }
}

/// The accuracy bars of the host issue, the wire budget and the CO2 bar.
pub fn assert_accuracy_bars(r: &Report, heat_bar_m: Option<f64>) {
    let mut failures = Vec::new();
    let mut check = |f: &dyn Fn()| {
        if let Err(e) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
            let msg = e
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()));
            failures.push(msg.unwrap_or_default());
        }
    };
    check(&|| {
        at_most(
            "worker_position_rmse_m (workers seen by ≥ 2 cameras)",
            r.worker_position_rmse_m,
            0.15,
        )
    });
    check(&|| at_most("bytes_per_detection", r.bytes_per_detection, 16.0));
    check(&|| at_most("co2_error_pct", r.co2_error_pct, 2.0));
    check(&|| at_least("track_recall", r.track_recall, 0.98));
    check(&|| at_least("track_precision", r.track_precision, 0.98));
    if let Some(bar) = heat_bar_m {
        check(&|| at_most("heat_source_error_m", r.heat_source_error_m, bar));
    }
    check(&|| assert_eq!(r.reports_lost, 0, "reports_lost"));
    assert!(
        failures.is_empty(),
        "scenario {} misses its bars:\n  {}",
        r.scenario,
        failures.join("\n  ")
    );
}
