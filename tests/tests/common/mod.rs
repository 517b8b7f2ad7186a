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

/// The bars every scenario is held to (the realism issue, #11): position RMSE over every
/// matched pair, gross misses, recall and precision, heat-source error and ghosts,
/// over-temperature alerts (none on an engine or a body, a true one within 2 s of being seen
/// by two IR cameras), worker-seconds and machine-seconds against truth, nothing lost.
/// `heat` = false for a scenario without a hot source.
pub fn assert_accuracy_bars(r: &Report, heat: bool) {
    let failures = accuracy_bar_misses(r, heat);
    assert!(
        failures.is_empty(),
        "scenario {} misses its bars:\n  {}",
        r.scenario,
        failures.join("\n  ")
    );
}

/// Prints the bars `r` misses (the CI tests guard against regressions below the bars and
/// print where they stand; the full bars are asserted by each scenario's ignored test).
pub fn print_bar_misses(r: &Report, heat: bool) {
    let misses = accuracy_bar_misses(r, heat);
    eprintln!(
        "scenario {}: {} bar(s) missed{}{}",
        r.scenario,
        misses.len(),
        if misses.is_empty() { "" } else { ":\n  " },
        misses.join("\n  ")
    );
}

/// Regression guards: each (name, value, limit, at_most). Collects every failure before
/// failing, so one run shows them all.
pub fn assert_guards(scenario: &str, guards: &[(&str, Option<f64>, f64, bool)]) {
    let failed: Vec<String> = guards
        .iter()
        .filter(|(_, v, limit, at_most)| match v {
            Some(v) if *at_most => *v > *limit,
            Some(v) => *v < *limit,
            None => true,
        })
        .map(|(name, v, limit, at_most)| {
            format!(
                "{name} = {v:?} (guard {} {limit})",
                if *at_most { "≤" } else { "≥" }
            )
        })
        .collect();
    assert!(
        failed.is_empty(),
        "scenario {scenario} regressed:\n  {}",
        failed.join("\n  ")
    );
}

/// A scenario's regression guards: what the host reached, with a margin (the bars are in
/// each scenario's ignored test).
pub struct Guards {
    pub worker_rmse_m: f64,
    pub recall: f64,
    pub precision: f64,
    /// `None` for a scenario without a hot source.
    pub heat_m: Option<f64>,
    pub bytes_per_detection: f64,
}

/// The CI check of a scenario run: frames were processed, nothing was lost, the bars it
/// misses are printed, `g` holds, and no false over-temperature alarm or lasting ghost heat
/// source was raised.
pub fn assert_scenario_guards(r: &Report, g: &Guards) {
    assert!(r.frames_processed > 0, "no frame was processed");
    assert_eq!(r.reports_lost, 0, "reports_lost");
    print_bar_misses(r, g.heat_m.is_some());
    let mut guards = vec![
        (
            "worker_position_rmse_m",
            r.worker_position_rmse_m,
            g.worker_rmse_m,
            true,
        ),
        ("track_recall", r.track_recall, g.recall, false),
        ("track_precision", r.track_precision, g.precision, false),
    ];
    if let Some(heat_m) = g.heat_m {
        guards.push(("heat_source_error_m", r.heat_source_error_m, heat_m, true));
    }
    // No margin on these two: a false over-temperature alarm (an engine, a body) and a ghost
    // heat source of more than 5 s are what a site would see first, and the host reached
    // none in every scenario.
    guards.push((
        "overtemp_alerts_false",
        Some(r.overtemp_alerts_false as f64),
        0.0,
        true,
    ));
    guards.push(("heat_ghost_max_s", Some(r.heat_ghost_max_s), 5.0, true));
    guards.push((
        "bytes_per_detection",
        r.bytes_per_detection,
        g.bytes_per_detection,
        true,
    ));
    assert_guards(&r.scenario, &guards);
}

/// Which of the bars of [`assert_accuracy_bars`] `r` misses, each with its figure.
pub fn accuracy_bar_misses(r: &Report, heat: bool) -> Vec<String> {
    let mut out = Vec::new();
    let mut most = |name: &str, v: Option<f64>, bar: f64| match v {
        Some(v) if v <= bar => {}
        _ => out.push(format!("{name} = {v:?} (bar ≤ {bar})")),
    };
    most("worker_position_rmse_m", r.worker_position_rmse_m, 0.15);
    most("gross_miss_rate", r.gross_miss_rate, 0.02);
    most("worker_seconds_error_pct", r.worker_seconds_error_pct, 3.0);
    most(
        "machine_seconds_error_pct",
        r.machine_seconds_error_pct,
        3.0,
    );
    // Issue 18: 18 B with the 2.5 B appearance descriptor of protocol 4 (was 16 B).
    most("bytes_per_detection", r.bytes_per_detection, 18.0);
    if heat {
        most("heat_source_error_m", r.heat_source_error_m, 0.03);
        most("heat_ghost_max_s", Some(r.heat_ghost_max_s), 5.0);
        most("overtemp_alert_delay_s", r.overtemp_alert_delay_s, 2.0);
    }
    most(
        "overtemp_alerts_false",
        Some(r.overtemp_alerts_false as f64),
        0.0,
    );
    let mut least = |name: &str, v: Option<f64>, bar: f64| match v {
        Some(v) if v >= bar => {}
        _ => out.push(format!("{name} = {v:?} (bar ≥ {bar})")),
    };
    least("track_recall", r.track_recall, 0.97);
    least("track_precision", r.track_precision, 0.97);
    if r.reports_lost != 0 {
        out.push(format!("reports_lost = {} (bar 0)", r.reports_lost));
    }
    out
}

/// The inventory bars of issue 20 that `r` misses, each with its figure: kept ≥ 98 %,
/// merged 0, extra ≤ 1 % (counting split items as extra: a duplicate beside an object is as
/// false as one far from any), position RMSE ≤ 5 cm, height RMSE ≤ 10 cm.
pub fn inventory_bar_misses(r: &Report) -> Vec<String> {
    let Some(inv) = &r.inventory else {
        return vec!["no inventory score (the scenario has no equipment)".into()];
    };
    let mut out = Vec::new();
    let mut check = |name: &str, v: Option<f64>, bar: f64, at_most: bool| match v {
        Some(v) if (at_most && v <= bar) || (!at_most && v >= bar) => {}
        _ => out.push(format!(
            "inventory {name} = {v:?} (bar {} {bar})",
            if at_most { "≤" } else { "≥" }
        )),
    };
    check("kept_ratio", inv.kept_ratio, 0.98, false);
    check("merged", Some(inv.total.merged as f64), 0.0, true);
    // Items that are no object of their own, whether near one (split) or not (extra).
    let false_items = (inv.total.extra + inv.total.split) as f64 / inv.total.objects.max(1) as f64;
    check("(extra + split) / objects", Some(false_items), 0.01, true);
    check("position_rmse_m", inv.position_rmse_m, 0.05, true);
    check("height_rmse_m", inv.height_rmse_m, 0.10, true);
    out
}

/// Prints the inventory figures and the bars they miss.
pub fn print_inventory(r: &Report) {
    if let Some(inv) = &r.inventory {
        println!(
            "{} inventory: objects {}, items {}, kept {}, merged {}, missed {}, split {}, extra {}; \
             position RMSE {:?} m, height RMSE {:?} m (worst {:?} m, {} kept without height)",
            r.scenario,
            inv.total.objects,
            inv.total.items,
            inv.total.kept,
            inv.total.merged,
            inv.total.missed,
            inv.total.split,
            inv.total.extra,
            inv.position_rmse_m,
            inv.height_rmse_m,
            inv.height_worst_m,
            inv.kept_without_height
        );
        for (class, c) in &inv.by_class {
            println!(
                "  {class}: objects {}, items {}, kept {}, merged {}, missed {}, split {}, extra {}",
                c.objects, c.items, c.kept, c.merged, c.missed, c.split, c.extra
            );
        }
    }
    for m in inventory_bar_misses(r) {
        println!("{}: misses {m}", r.scenario);
    }
}
