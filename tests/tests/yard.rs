//! The yard scenario (a 3 × 6 breaker bay 1.5 m apart, rows of disconnectors, post insulators
//! and cabinets, two transformers; four corner boxes, workers and a truck passing) through the
//! real edge pipelines, real links and the real host, scored for the inventory: objects kept,
//! merged, missed, split and extra, position and height error (`hil-sim/src/inventory_score.rs`).
//!
//! The CI test checks that nothing is lost and regression guards at what the host reaches,
//! and prints which of issue 20's bars it misses; the bars themselves are the `#[ignore]`d
//! test (`cargo test -p e2e --test yard -- --ignored`).

mod common;

#[test]
fn a_yard_of_rows_holds_its_inventory_guards() {
    let scenario = common::load("yard");
    let r = common::run(&scenario);
    assert!(r.frames_processed > 0, "no frame was processed");
    assert_eq!(r.reports_lost, 0, "reports_lost");
    common::print_inventory(&r);
    let inv = r.inventory.as_ref().expect("the yard has equipment");
    // What the host reached over seven yards (seeds 20, 33, 41, 57, 71, 88, 99 with bay
    // pitches 1.5-2.0 m and insulator pitches 1.5-2.5 m; 2026-12-17, 2-core VM, load 5-8):
    // kept 34-35 of 35, merged 0-1, false items (split + extra) 0-2, position RMSE 3.3-5.4 cm,
    // height RMSE 1.7-4.8 cm; a clean-clone CI run (the test binaries competing with each
    // other) gave 4 false items and 34 kept on seed 20. After the review fixes of issue 20
    // (feet at other items and their re-test, Mahalanobis ambiguity, footless items, support
    // against the class, shadows of mostly single-view items; 2026-12-18, load 1.5-5): this
    // yard and four variants (seeds 33, 57, 71, 88), one run each: 35 of 35 kept, merged 0,
    // false items 0, position RMSE 3.6-5.8 cm (the transformers' and disconnectors' axes
    // 5-15 cm off: box-centre rays of a wide box seen close), height RMSE 2.0-4.1 cm; the
    // same five yards with the host before those fixes: false items 0-4 (2-4 in four), merged
    // 0-1, kept 33-35. One run each is not the spread under CI load, so the guards keep a
    // margin: false items at most 3 of 35. Before the crossing-rays rules (stop 25) every run
    // had 2-3 false items; the first host kept 12-13 of the 35 (merged 22-23).
    // After the second review's must-fixes (plinth offset per item, hidden items no anchors,
    // persisted counters; 2026-12-18, load 3.5-8.6): this yard 35 of 35, 0 false, position
    // 4.2-4.4 cm, height 1.8-2.0 cm in each of six runs (host before and after, two of them
    // at full speed with 260-270 frames skipped under load 5-7). The guards stay where the
    // last two clean-clone CI runs passed them (kept 0.94, false 9 %, 7 cm, 7 cm): one
    // session's runs are not the spread under CI load (review).
    common::assert_guards(
        &r.scenario,
        &[
            ("inventory kept_ratio", inv.kept_ratio, 0.94, false),
            ("inventory merged", Some(inv.total.merged as f64), 1.0, true),
            (
                "inventory (extra + split) / objects",
                Some((inv.total.extra + inv.total.split) as f64 / inv.total.objects.max(1) as f64),
                0.09,
                true,
            ),
            ("inventory position_rmse_m", inv.position_rmse_m, 0.07, true),
            ("inventory height_rmse_m", inv.height_rmse_m, 0.07, true),
        ],
    );
}

#[test]
#[ignore = "not met reliably yet: see the closing note of issue 20 and the figures the CI test prints"]
fn a_yard_of_rows_meets_the_inventory_bars() {
    let scenario = common::load("yard");
    let r = common::run(&scenario);
    common::print_inventory(&r);
    let misses = common::inventory_bar_misses(&r);
    assert!(misses.is_empty(), "yard misses:\n  {}", misses.join("\n  "));
}
