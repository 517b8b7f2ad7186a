//! The MCAP recording read back by an independent reader (PyPI `mcap` +
//! `mcap-protobuf-support`, installed by `scripts/setup`): Foxglove schemas decode, JSON
//! channels parse, and what was recorded is what comes back.

use host::record::Recorder;
use host::snapshot::{Alert, AlertKind, HeatSourceView, HostSnapshot, ObjectKind, TrackView};
use protocol::{CameraKind, Detection, FrameReport, HeatSpot, MaskStats, QBox, QPoint};
use std::path::PathBuf;
use std::process::Command;

fn readers() -> PathBuf {
    match std::env::var_os("SITE_VISION_PY_READERS") {
        Some(p) => PathBuf::from(p),
        None => panic!("SITE_VISION_PY_READERS is not set: run `eval \"$(scripts/setup)\"` first (it installs the PyPI mcap reader)"),
    }
}

fn track(id: u64, kind: ObjectKind, class: &str, x: f64, y: f64) -> TrackView {
    TrackView {
        id,
        class: class.into(),
        kind,
        position_m: [x, y, 0.0],
        velocity_m_per_s: [0.5, 0.0, 0.0],
        position_cov_m2: [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]],
        first_seen_us: 1_000_000,
        last_seen_us: 2_000_000,
        hits: 10,
        confirmed: true,
        views: 2,
        lost: false,
        operating: None,
    }
}

#[test]
fn recording_reads_back_with_the_pypi_mcap_reader() {
    let dir = std::env::temp_dir().join(format!("sv-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("host.mcap");
    let mut rec = Recorder::create(&path, (31.2, 121.5, 10.0)).unwrap();
    let report = FrameReport {
        seq: 7,
        camera: CameraKind::Rgb,
        capture_time_us: 1_700_000_000_000_000,
        detections: vec![Detection {
            class: 0,
            score: 200,
            bbox: QBox([1000, 2000, 3000, 9000]),
        }],
        heat_spots: vec![HeatSpot {
            bbox: QBox([1, 2, 3, 4]),
            centroid: QPoint([2, 3]),
            peak_centi_c: 8000,
            mean_centi_c: 6000,
        }],
        mask: MaskStats::default(),
        site_from_rig: None,
        appearance: Vec::new(),
    };
    rec.record_report(3, 1_700_000_000_010_000, &report, 1920, 1080);
    for step in 0..3u64 {
        let mut tracks = vec![track(
            1,
            ObjectKind::Worker,
            "worker",
            1.0 + step as f64,
            2.0,
        )];
        if step < 2 {
            tracks.push(track(2, ObjectKind::Machine, "excavator", 10.0, 5.0));
        }
        let snap = HostSnapshot {
            site_id: "test-site".into(),
            time_us: 1_700_000_000_000_000 + step * 500_000,
            tracks,
            heat_sources: vec![HeatSourceView {
                id: 9,
                position_m: [5.0, 6.0, 2.0],
                peak_temperature_c: 95.0,
                mean_temperature_c: 80.0,
                views: 2,
                fixes: 4,
                first_seen_us: 0,
                last_seen_us: 0,
                over_temperature: true,
            }],
            alerts: vec![Alert {
                id: 1,
                time_us: 1_700_000_000_000_000,
                kind: AlertKind::OverTemperature,
                key: "heat/9".into(),
                message: "transformer at 95 °C".into(),
                device: None,
                track_id: None,
                position_m: Some([5.0, 6.0, 2.0]),
                temperature_c: Some(95.0),
            }],
            ..Default::default()
        };
        let geojson = serde_json::json!({"type": "FeatureCollection", "features": []});
        rec.record_snapshot(&snap, &geojson);
    }
    rec.finish().unwrap();

    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scripts/readers/mcap_summary.py"
    );
    let out = Command::new("python3")
        .arg(script)
        .arg(&path)
        .env("PYTHONPATH", readers())
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "reader failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let topics = &summary["topics"];

    let scene = &topics["/site/scene"];
    assert_eq!(scene["schema"], "foxglove.SceneUpdate");
    assert_eq!(scene["message_encoding"], "protobuf");
    assert_eq!(scene["count"], 3);
    let first = &scene["messages"][0]["doc"];
    let ids: Vec<&str> = first["entities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["track/1", "track/2", "heat/9"]);
    assert_eq!(first["entities"][0]["frameId"], "site");
    // The machine disappears in the third update: the reader sees its deletion.
    let third = &scene["messages"][2]["doc"];
    assert_eq!(third["deletions"][0]["id"], "track/2");
    let x = third["entities"][0]["cubes"][0]["pose"]["position"]["x"]
        .as_f64()
        .unwrap();
    assert!((x - 3.0).abs() < 1e-9, "worker x in the last update: {x}");

    assert_eq!(
        topics["/box/3/rgb/annotations"]["schema"],
        "foxglove.ImageAnnotations"
    );
    let pts = &topics["/box/3/rgb/annotations"]["messages"][0]["doc"]["points"];
    assert_eq!(
        pts.as_array().unwrap().len(),
        2,
        "one detection box and one heat-spot box"
    );
    let x0 = pts[0]["points"][0]["x"].as_f64().unwrap();
    assert!((x0 - 1000.0 / 65535.0 * 1920.0).abs() < 1e-6);

    assert_eq!(topics["/site/origin"]["schema"], "foxglove.LocationFix");
    assert!(
        (topics["/site/origin"]["messages"][0]["doc"]["latitude"]
            .as_f64()
            .unwrap()
            - 31.2)
            .abs()
            < 1e-12
    );
    assert_eq!(topics["/site/track_fixes"]["count"], 5);
    assert_eq!(topics["/site/inventory"]["schema"], "foxglove.GeoJSON");

    let reports = &topics["/reports"];
    assert_eq!(reports["schema"], "sitevision.FrameReport.v1");
    assert_eq!(reports["message_encoding"], "json");
    assert_eq!(reports["messages"][0]["doc"]["report"]["seq"], 7);
    assert_eq!(
        topics["/alerts"]["count"], 1,
        "an alert present in three snapshots is recorded once"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
