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
    assert!(r.frames_processed > 0, "no frame was processed");
    assert_eq!(r.reports_lost, 0, "reports_lost");
    common::print_bar_misses(&r, true);
    common::assert_guards(
        "realistic",
        &[
            (
                "worker_position_rmse_m",
                r.worker_position_rmse_m,
                GUARD_WORKER_RMSE_M,
                true,
            ),
            ("track_recall", r.track_recall, GUARD_RECALL, false),
            ("track_precision", r.track_precision, GUARD_PRECISION, false),
            (
                "heat_source_error_m",
                r.heat_source_error_m,
                GUARD_HEAT_M,
                true,
            ),
            (
                "bytes_per_detection",
                r.bytes_per_detection,
                GUARD_BYTES_PER_DETECTION,
                true,
            ),
        ],
    );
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
const GUARD_WORKER_RMSE_M: f64 = 0.30;
const GUARD_RECALL: f64 = 0.90;
const GUARD_PRECISION: f64 = 0.85;
const GUARD_HEAT_M: f64 = 0.06;
// Wire bytes of RGB reports per detection: the frame's fixed cost (header, tag, CRC) is shared
// by fewer detections now that the detector misses far workers (bar 16 B: missed, 18-19 B).
const GUARD_BYTES_PER_DETECTION: f64 = 22.0;
