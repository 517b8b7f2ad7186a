//! `hil-sim record` then `hil-sim replay` on 2.5 simulated seconds of the calm site: the MCAP
//! file holds every box's frames and protocol messages, an independent reader (PyPI `mcap`)
//! reads both, and replaying the frames through the rebuilt pipelines gives exactly the
//! heat spots, masks and detections the boxes reported — while a different scenario does not.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use hil_sim::record_cmd::{record, Args};
use hil_sim::replay::{replay, ReplayOptions};
use serde_json::Value;

const DURATION_S: f64 = 2.5;

/// Where the PyPI `mcap` package is (scripts/setup installs it), or a failure saying so.
fn py_readers() -> String {
    std::env::var("SITE_VISION_PY_READERS").unwrap_or_else(|_| {
        panic!(
            "SITE_VISION_PY_READERS is not set: the independent MCAP reader (PyPI `mcap`) is \
             needed; run `eval \"$(scripts/setup)\"` first"
        )
    })
}

/// Reads `file` with tests/tests/common/mcap_recording.py and the PyPI `mcap` package.
fn read_with_python(file: &Path, readers: &str) -> Value {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/common/mcap_recording.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(file)
        .env("PYTHONPATH", readers)
        .output()
        .unwrap_or_else(|e| panic!("cannot run python3 (install python3): {e}"));
    assert!(
        out.status.success(),
        "{} failed ({}): {}\n(if the reader is missing: eval \"$(scripts/setup)\")",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("reader output is not JSON: {e}"))
}

fn count(topics: &Value, topic: &str) -> u64 {
    topics[topic]["count"].as_u64().unwrap_or(0)
}

#[test]
fn recorded_frames_and_messages_replay_to_the_same_reports() {
    let readers = py_readers(); // before the run: fail fast when the reader is missing
    let dir = std::env::temp_dir().join(format!("e2e-record-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("calm.mcap");
    let args = Args {
        scenario: common::scenario_path("calm"),
        out: file.clone(),
        duration: DURATION_S,
        // Half real time: the renderer of 4 × 1280×720 keeps up on a loaded 2-core machine.
        speed: Some(0.5),
        report: None,
    };
    let summary = record(&args).unwrap_or_else(|e| panic!("record failed: {e:#}"));
    println!("recorded: {summary:?}");

    // The independent reader: frames and messages, per box.
    let doc = read_with_python(&file, &readers);
    let topics = &doc["topics"];
    let scenario = common::load("calm");
    let boxes = scenario.cameras.count as u16;
    let frames_per_camera = (DURATION_S * scenario.cameras.rgb_fps).floor() as u64; // 12
    let (mut frames, mut messages) = (0, 0);
    for (topic, t) in topics.as_object().unwrap() {
        match t["message_encoding"].as_str() {
            Some("sitevision-frame") => frames += t["count"].as_u64().unwrap(),
            Some("json") if topic != "/hil-sim/scenario" => {
                messages += t["count"].as_u64().unwrap()
            }
            _ => {}
        }
    }
    assert_eq!(frames, summary.frames, "frames the reader found vs wrote");
    assert_eq!(
        messages, summary.messages,
        "messages the reader found vs wrote"
    );
    assert_eq!(count(topics, "/hil-sim/scenario"), 1);
    // Every frame the renderer owed is either in the file or counted as skipped or dropped
    // (the last few may be cut by the end of the run).
    let owed = 2 * u64::from(boxes) * frames_per_camera;
    let accounted = summary.frames + summary.frames_skipped_render + summary.frames_dropped;
    assert!(
        accounted <= owed && accounted + u64::from(boxes) * 2 >= owed,
        "{accounted} frames accounted for, {owed} owed"
    );
    assert!(
        summary.frames * 2 >= owed,
        "only {} of {owed} frames recorded",
        summary.frames
    );
    assert_eq!(summary.messages_dropped, 0);
    for id in 1..=boxes {
        for cam in ["rgb", "ir"] {
            let topic = format!("/box/{id}/{cam}");
            let n = count(topics, &topic);
            // Renderer lag may skip a few frames on a loaded 2-core machine, never most.
            assert!(
                n >= 1 && n <= frames_per_camera,
                "{topic}: {n} frames in {DURATION_S} s at 5 fps"
            );
            assert_eq!(topics[&topic]["schema"], "sitevision.Frame");
        }
        let report_topic = format!("/box/{id}/messages/frame_report");
        assert_eq!(topics[&report_topic]["schema"], "sitevision.FrameReport.v1");
        assert_eq!(topics[&report_topic]["schema_encoding"], "jsonschema");
        let reports = count(topics, &report_topic);
        assert!(
            reports >= 1 && reports <= 2 * frames_per_camera,
            "{report_topic}: {reports} reports from ≤ {} frames",
            2 * frames_per_camera
        );
        assert_eq!(count(topics, &format!("/box/{id}/messages/hello")), 1);
        assert!(count(topics, &format!("/box/{id}/messages/health")) >= 1);
        assert!(count(topics, &format!("/box/{id}/host_messages/ack")) >= 1);
        assert_eq!(
            topics[&format!("/box/{id}/messages/health")]["schema"],
            "sitevision.Health.v1"
        );
        let hello = &topics[&format!("/box/{id}/messages/hello")]["first"]["doc"];
        assert_eq!(hello["device"], id);
        assert_eq!(hello["hello"]["rgb"]["width"], 1280);
        let first_report = &topics[&report_topic]["first"]["doc"]["report"];
        assert!(first_report["capture_time_us"].as_u64().unwrap_or(0) > 0);
    }

    // Replay with the recorded scenario: every compared frame is identical.
    let same = replay(&file, &ReplayOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    print!("{}", hil_sim::replay_cmd::render(&same));
    assert!(same.compared_detections && same.compared_masks);
    assert_eq!(
        same.differing(),
        0,
        "replayed frames differ from the reports"
    );
    let per_box: BTreeMap<u16, u64> = same.boxes.iter().map(|(id, b)| (*id, b.matched)).collect();
    assert_eq!(
        per_box.len(),
        boxes as usize,
        "every box replayed: {per_box:?}"
    );
    assert!(
        per_box.values().all(|m| *m >= 1),
        "a box has no frame matched to its reports: {per_box:?}"
    );
    let detections: u64 = same.boxes.values().map(|b| b.detections).sum();
    let heat_spots: u64 = same.boxes.values().map(|b| b.heat_spots).sum();
    assert!(
        detections > 0 && heat_spots > 0,
        "nothing to compare: {detections} detections, {heat_spots} heat spots"
    );
    assert!(same.matched() as f64 >= 0.6 * same.recorded_reports as f64);

    // The comparison can fail: another seed moves the detector's noise (and the random
    // walkers), while the heat spots, masks come from the same recorded pixels.
    let other_path = dir.join("other-seed.toml");
    std::fs::write(&other_path, calm_with_seed(scenario.seed ^ 0xDEAD)).unwrap();
    let differ = replay(
        &file,
        &ReplayOptions {
            scenario: Some(other_path),
            model: None,
        },
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let det_differ: u64 = differ.boxes.values().map(|b| b.detections_differ).sum();
    let heat_differ: u64 = differ.boxes.values().map(|b| b.heat_differ).sum();
    assert!(det_differ > 0, "a different seed must change detections");
    assert_eq!(heat_differ, 0, "heat spots depend on the pixels only");
    std::fs::remove_dir_all(&dir).ok();
}

/// The calm scenario's text with another seed.
fn calm_with_seed(seed: u64) -> String {
    let text = std::fs::read_to_string(common::scenario_path("calm")).unwrap();
    let mut out = String::new();
    let mut replaced = false;
    for line in text.lines() {
        if line.starts_with("seed = ") {
            out.push_str(&format!("seed = {seed}\n"));
            replaced = true;
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    assert!(replaced, "calm.toml has no `seed = ` line");
    out
}
