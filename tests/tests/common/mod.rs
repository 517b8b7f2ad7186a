//! Shared helpers of the end-to-end tests: run a scenario through the real edge and host
//! code and check a report against a bar with a message that says what was measured.

#![allow(dead_code)] // Each test binary uses a different subset.

use std::path::PathBuf;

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
    let outcome = run_scenario(scenario, RunOptions::default())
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
