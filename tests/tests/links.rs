//! Links end to end: two boxes over TCP and one over a real pseudo-terminal serial link
//! stream to one host; a box with a wrong key is refused.

mod common;

use hil_sim::scenario::Scenario;
use std::path::Path;

const SCENARIO: &str = r#"
name = "links"
seed = 5
duration_s = 8.0
speed = 1.0
[site]
size_m = [20.0, 16.0]
[cameras]
count = 4
rgb = { width = 480, height = 270, hfov_deg = 80.0 }
ir = { width = 160, height = 128, hfov_deg = 60.0 }
rgb_fps = 4.0
ir_fps = 2.0
[[boxes]]
id = 3
link = "serial"
[[boxes]]
id = 4
wrong_key = true
[[workers]]
count = 2
area_m = [5.0, 5.0, 15.0, 11.0]
"#;

#[test]
fn tcp_and_serial_boxes_stream_to_one_host_and_a_wrong_key_is_refused() {
    let scenario = Scenario::from_toml(SCENARIO, Path::new("links.toml")).unwrap();
    let r = common::run(&scenario);
    for id in [1u16, 2, 3] {
        let b = r.boxes.iter().find(|b| b.id == id).unwrap();
        assert!(!b.refused, "box {id} was refused");
        assert!(
            b.reports_acked >= 10,
            "box {id} ({}) got only {} reports acked",
            b.link,
            b.reports_acked
        );
        assert_eq!(b.reports_made, b.reports_acked, "box {id} lost reports");
    }
    assert_eq!(r.boxes.iter().find(|b| b.id == 3).unwrap().link, "serial");
    let bad = r.boxes.iter().find(|b| b.id == 4).unwrap();
    assert!(bad.refused, "the wrong-key box was not refused: {bad:?}");
    assert_eq!(bad.reports_acked, 0, "the wrong-key box had reports acked");
    assert!(
        r.sessions_refused >= 1,
        "the host counted no refused session"
    );
}
