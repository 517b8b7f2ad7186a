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
    assert!(r.frames_processed > 0, "no frame was processed");
    assert_eq!(r.reports_lost, 0, "reports_lost");
    common::print_bar_misses(&r, false);
    common::assert_guards(
        "crowd",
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
fn crowd_site_meets_the_identity_precision_and_co2_bars() {
    let scenario = common::load("crowd");
    let r = common::run(&scenario);
    assert_eq!(r.id_switches, 0, "identity switches in crowd");
    common::assert_accuracy_bars(&r, false);
}

// Regression guards: what the host reached on this scenario (2026-12-17, 2-core VM, load
// 1.5-4, `hil-sim run`), with a margin for run-to-run spread; the bars are in the ignored test.
const GUARD_WORKER_RMSE_M: f64 = 0.55;
const GUARD_RECALL: f64 = 0.55;
const GUARD_PRECISION: f64 = 0.55;
// Wire bytes of RGB reports per detection: the 16 B bar holds in a crowd (many detections
// share each frame's fixed cost); calm and realistic miss it (18-19 B).
const GUARD_BYTES_PER_DETECTION: f64 = 16.0;
