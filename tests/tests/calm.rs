//! The calm scenario (4 boxes, 6 workers, 2 machines, 1 hot transformer) through the real
//! edge pipelines, real links and the real host, scored against ground truth.

mod common;

#[test]
fn calm_site_meets_the_accuracy_bars() {
    let scenario = common::load("calm");
    common::py_readers(); // before the run: fail fast when the MOT scorer is missing
    let mot = common::mot_dir("calm");
    let r = common::run_with(&scenario, Some(&mot));
    assert!(r.frames_processed > 0, "no frame was processed");
    // The independent ruler first, so it is checked whatever the bars below say.
    common::assert_mot_agrees(&r, &mot);
    let _ = std::fs::remove_dir_all(&mot);
    assert_eq!(
        r.id_switches, 0,
        "identity switches in calm (two workers pass 0.8 m apart)"
    );
    // The transformer's hot sphere is seen by all four IR cameras from 20–35 m at 70–110°
    // apart (640×512, 56° HFOV ⇒ ~3.3 cm per pixel at 28 m): 0.02 m needs ~0.6 px.
    common::assert_accuracy_bars(&r, Some(0.02));
}
