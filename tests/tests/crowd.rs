//! The crowd scenario (30 workers, 8 machines, 6 boxes on a ring).

mod common;

#[test]
fn crowd_site_meets_the_accuracy_bars() {
    let scenario = common::load("crowd");
    let r = common::run(&scenario);
    assert_eq!(r.id_switches, 0, "identity switches in crowd");
    common::assert_accuracy_bars(&r, None);
}
