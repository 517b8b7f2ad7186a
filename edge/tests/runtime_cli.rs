//! `edge run` as a process: a site file with an image-directory IR camera and a dead RGB
//! camera streams to an in-test host; the dead camera is reported `Failed`, not fatal.

mod common;

use std::sync::{Arc, Mutex};

use protocol::link::LinkListener;
use protocol::session::host_handshake;
use protocol::time::{SharedClock, SystemClock};
use protocol::{Ack, CameraKind, FrameReport, Health, Message, SourceState};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn edge_run_streams_and_survives_a_dead_camera() {
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let reports: Arc<Mutex<Vec<FrameReport>>> = Arc::default();
    let healths: Arc<Mutex<Vec<Health>>> = Arc::default();
    {
        let (reports, healths) = (reports.clone(), healths.clone());
        tokio::spawn(async move {
            let keys = site::keys::derived_host_keys(0, [9]);
            let clock: SharedClock = Arc::new(SystemClock);
            while let Ok(link) = listener.accept().await {
                let Ok((hello, session)) = host_handshake(link, &keys, |_| None, &clock).await
                else {
                    continue;
                };
                assert_eq!(hello.device, 9);
                let (mut tx, mut rx) = (session.tx, session.rx);
                while let Ok(msg) = rx.recv().await {
                    match msg {
                        Message::FrameReport(r) => {
                            let ack = Ack {
                                seq: r.seq,
                                host_time_us: clock.now_us(),
                            };
                            reports.lock().unwrap().push(r);
                            if tx.send(&Message::Ack(ack)).await.is_err() {
                                break;
                            }
                        }
                        Message::Health(h) => healths.lock().unwrap().push(h),
                        _ => {}
                    }
                }
            }
        });
    }
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = std::env::temp_dir().join(format!("edge-run-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let site = format!(
        r#"[site]
id = "cli-test"
origin_lat_deg = 47.0
origin_lon_deg = 8.0

[[devices]]
id = 9
name = "box-cli"
link = {{ tcp = "{addr}" }}

[devices.rgb]
width = 640
height = 480
fx = 500.0
fy = 500.0
cx = 319.5
cy = 239.5
k1 = 0.0
k2 = 0.0
p1 = 0.0
p2 = 0.0
k3 = 0.0
position_m = [0.0, 0.0, 5.0]

[devices.ir]
width = 240
height = 320
fx = 300.0
fy = 300.0
cx = 119.5
cy = 159.5
k1 = 0.0
k2 = 0.0
p1 = 0.0
p2 = 0.0
k3 = 0.0
position_m = [0.0, 0.0, 5.0]

[devices.edge]
health_period_ms = 200
stall_timeout_ms = 1000

[devices.edge.rgb]
kind = "images"
path = "{dead}"

[devices.edge.ir]
kind = "images"
path = "{ir}"
fps = 20.0
"#,
        dead = dir.join("unplugged-camera").display(),
        ir = root.join("testdata/thermal").display(),
    );
    let site_path = dir.join("site.toml");
    std::fs::write(&site_path, site).unwrap();
    let key_path = dir.join("box-9.key");
    site::keys::write_derived_box_key(0, 9, &key_path).unwrap();
    // Under qemu-aarch64 (scripts/test-aarch64) the box runs many times slower than native,
    // more so on a busy CI machine (9 reports in 2.5 s once): the same bar, more time.
    let duration_s = if cfg!(target_arch = "aarch64") {
        "6"
    } else {
        "2.5"
    };
    let output = tokio::task::spawn_blocking(move || {
        common::edge_command()
            .args(["run", "--config"])
            .arg(&site_path)
            .arg("--key")
            .arg(&key_path)
            .args([
                "--device",
                "box-cli",
                "--duration-s",
                duration_s,
                "--buffer-dir",
            ])
            .arg(dir.join("buffer"))
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "edge run failed: {}\n{}",
        stdout,
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("reports made"), "{stdout}");

    let reports = reports.lock().unwrap().clone();
    assert!(
        reports.len() >= 10,
        "only {} reports arrived",
        reports.len()
    );
    assert!(reports.iter().all(|r| r.camera == CameraKind::Ir));
    let seqs: Vec<u64> = reports.iter().map(|r| r.seq).collect();
    assert!(
        seqs.windows(2).all(|w| w[1] == w[0] + 1),
        "seqs strictly increasing by one: {seqs:?}"
    );
    // The mug frame of testdata/thermal is radiometric and holds one heat spot.
    assert!(
        reports.iter().any(|r| !r.heat_spots.is_empty()),
        "no heat spot in any IR report"
    );
    let healths = healths.lock().unwrap().clone();
    let last = healths.last().expect("health messages arrive");
    let rgb = last
        .sources
        .iter()
        .find(|s| s.camera == CameraKind::Rgb)
        .unwrap();
    assert_eq!(rgb.state, SourceState::Failed, "{last:?}");
    assert!(rgb.failures >= 2, "the dead camera is retried: {rgb:?}");
    let ir = last
        .sources
        .iter()
        .find(|s| s.camera == CameraKind::Ir)
        .unwrap();
    assert_eq!(ir.state, SourceState::Running);
}
