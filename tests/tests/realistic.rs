//! The realistic scenario (50 × 40 m on a slope with a pad and a trench, 5 boxes of mixed
//! heights, free-running cameras, thermal lenses, surveyed poses, the measured detector
//! model with false positives and class confusion) through the real edge pipelines, links and
//! host, scored against ground truth.
//!
//! Two tests, as for the other scenarios: what the host achieves runs in CI as regression
//! guards (and prints which bars it misses); the full bars of the realism issue are one
//! `#[ignore]`d test with its reason (`cargo test -p e2e --test realistic -- --ignored`).

mod common;

#[test]
fn realistic_site_holds_its_guards() {
    let scenario = common::load("realistic");
    let r = common::run(&scenario);
    common::assert_scenario_guards(&r, &GUARDS);
}

#[test]
#[ignore = "not met yet: see the closing note of issue 11 and the figures printed by the CI test"]
fn realistic_site_meets_the_accuracy_bars() {
    let scenario = common::load("realistic");
    let r = common::run(&scenario);
    common::assert_accuracy_bars(&r, true);
}

// Regression guards: what the host reached on this scenario (2026-12-17, 2-core VM, load
// 1.5-4, `hil-sim run`), with a margin for run-to-run spread; the bars are in the ignored test.
// Reached (this VM, 2026-12-18, load 2-4): RMSE 0.16-0.18 m, recall 0.98-0.99, precision
// 0.98-0.99, heat 0.035 m (0.018 m with the survey error off: the masts' 0.05 deg).
// With the host's online refinement of the masts' rotations as configured (2026-12-18, two runs,
// load 2-3): heat 0.018-0.021 m (0.0354 m in all three runs with it off). The guard stays above
// the unrefined figure: under CI's load fewer fixes may reach the refinement's step gate in 40 s.
const GUARDS: common::Guards = common::Guards {
    worker_rmse_m: 0.28,
    recall: 0.93,
    precision: 0.92,
    heat_m: Some(0.04),
    // Wire bytes of RGB reports per detection: the frame's fixed cost (header, tag, CRC) is shared
    // by fewer detections now that the detector misses far workers (bar 16 B: missed, 18-19 B
    // before the 2.5 B appearance descriptor of issue 18, 20.8-21.3 B with it).
    bytes_per_detection: 24.0,
};
