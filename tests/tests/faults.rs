//! The faults scenario: a link dropped for 10 s, corrupted bytes on a serial link, a box
//! rebooted, a clock jump, glare, black frames and an IR camera that dies.

mod common;

#[test]
fn faults_lose_no_report_and_are_all_seen() {
    let scenario = common::load("faults");
    let r = common::run(&scenario);
    assert_eq!(
        r.reports_lost, 0,
        "reports lost although the on-box buffers did not overflow"
    );
    assert!(
        r.boxes.iter().all(|b| b.buffer_overflowed == 0),
        "a buffer overflowed: {:?}",
        r.boxes
    );
    let serial = r.boxes.iter().find(|b| b.id == 3).expect("box 3");
    assert_eq!(serial.link, "serial");
    assert!(
        serial.corrupted_bytes > 0,
        "the serial relay corrupted nothing"
    );
    assert!(
        serial.reports_acked > 0,
        "nothing acked over the corrupted serial link"
    );
    assert_eq!(
        serial.reports_in_host, serial.reports_made,
        "the frames the corrupted bytes destroyed were not resent"
    );
    let dropped = r.boxes.iter().find(|b| b.id == 2).expect("box 2");
    assert!(
        dropped.connects >= 2,
        "box 2 did not reconnect after its outage: {dropped:?}"
    );
    let rebooted = r.boxes.iter().find(|b| b.id == 4).expect("box 4");
    assert_eq!(rebooted.lifetimes, 2, "box 4 did not reboot: {rebooted:?}");
    assert!(r.dead_cameras.contains(&"4/ir".to_string()));
    assert!(
        r.dead_cameras_reported.contains(&"4/ir".to_string()),
        "the host does not report box 4's dead IR camera: reported {:?}",
        r.dead_cameras_reported
    );
    for b in &r.boxes {
        println!(
            "box {} ({}): made {}, in host {}, lost {}, mismatched {}, unknown {}, clock jumps injected {} detected {}",
            b.id,
            b.link,
            b.reports_made,
            b.reports_in_host,
            b.reports_lost,
            b.reports_mismatched,
            b.reports_unknown_in_host,
            b.clock_jumps_injected,
            b.clock_jumps_detected
        );
        assert_eq!(b.reports_lost, 0, "box {} lost reports: {b:?}", b.id);
        assert_eq!(b.reports_unknown_in_host, 0, "box {}: {b:?}", b.id);
        assert_eq!(
            b.clock_jumps_detected, b.clock_jumps_injected,
            "box {}: clock jumps detected ≠ injected",
            b.id
        );
    }
    for f in &r.fault_recovery {
        println!(
            "recovery: {} on box {} ({:.1}–{:.1} s): host held box's seq {:?} {} after the fault's end",
            f.fault,
            f.box_id,
            f.at_s,
            f.end_s,
            f.made_seq_at_end,
            f.recovered_after_s
                .map_or("never".to_string(), |s| format!("{s:.1} s")),
        );
    }
    assert!(
        !r.fault_recovery.is_empty(),
        "the scenario's delivery faults were not watched"
    );
    let unrecovered: Vec<_> = r
        .fault_recovery
        .iter()
        .filter(|f| f.recovered_after_s.is_none())
        .collect();
    assert!(
        unrecovered.is_empty(),
        "the host never caught up after these faults: {unrecovered:?}"
    );
    common::assert_scenario_guards(&r, &GUARDS);
}

// Regression guards: what the host reached on this scenario (2026-12-18, 2-core VM, load 2-4,
// `hil-sim run`: RMSE 0.20-0.25 m, recall 0.87-0.93, precision 0.94-0.97, heat 0.022 m) with a
// margin for run-to-run spread under CI load; the bars are in the ignored test. The 2 s the
// host is down (`host_restart`) are scored as misses of every worker, 5.8 % of the samples.
const GUARDS: common::Guards = common::Guards {
    worker_rmse_m: 0.35,
    recall: 0.80,
    precision: 0.85,
    heat_m: Some(0.04),
    // Reports resent after the outages share fewer detections per byte: 21 B reached before
    // the 2.5 B appearance descriptor (issue 18), 23.9 B with it.
    bytes_per_detection: 27.0,
};

#[test]
#[ignore = "not met yet: see the closing note of issue 11 and the figures printed by the CI test"]
fn faults_site_meets_the_accuracy_bars() {
    let scenario = common::load("faults");
    let r = common::run(&scenario);
    common::assert_accuracy_bars(&r, true);
}
