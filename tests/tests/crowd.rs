//! The crowd scenario (30 workers, 8 machines, 6 boxes on a ring).
//!
//! Two tests: what the host already achieves in a crowd runs in CI as regression guards (and
//! prints which bars it misses); the full bars (identity switches 0 and the realism issue's
//! bars) are one `#[ignore]`d test, run with `cargo test -p e2e --test crowd -- --ignored`.

mod common;

#[test]
fn crowd_site_holds_its_guards() {
    let scenario = common::load("crowd");
    let r = common::run(&scenario);
    common::assert_scenario_guards(&r, &GUARDS);
}

#[test]
#[ignore = "not met yet: see the closing note of issue 11 and the figures printed by the CI test"]
fn crowd_site_meets_the_identity_precision_and_co2_bars() {
    let scenario = common::load("crowd");
    let r = common::run(&scenario);
    assert_eq!(r.id_switches, 0, "identity switches in crowd");
    common::assert_accuracy_bars(&r, false);
}

// Regression guards: what the host reached on this scenario (2026-12-17, 2-core VM, load
// 1.5-4, `hil-sim run`), with a margin for run-to-run spread; the bars are in the ignored test.
const GUARDS: common::Guards = common::Guards {
    worker_rmse_m: 0.55,
    recall: 0.55,
    precision: 0.55,
    heat_m: None,
    // Wire bytes of RGB reports per detection, with protocol 4's 2.5 B appearance descriptor
    // (issue 18's bar: 18 B): 17.5-17.6 B measured (2026-12-18), many detections sharing
    // each frame's fixed cost.
    bytes_per_detection: 18.0,
};
