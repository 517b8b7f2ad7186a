//! Ingest bench: 32 boxes × 25 reports/s × 20 detections over loopback TCP into one host
//! running on a single-threaded tokio runtime (one core). The detections are projections of
//! 20 walking workers through 32 cameras on a ring around a 40 × 30 m site, so fusion does its
//! real work (association over 32 views, triangulation, tracking). Prints reports/s and the
//! p50/p95/p99 report-to-track latency measured by the host (receive → fused into tracks).
//!
//! `cargo bench -p host --bench ingest` (env: BENCH_SECONDS, default 10; BENCH_WINDOW_MS,
//! default 40 = the site default match window; BENCH_BOXES, default 32).

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use protocol::link::Link;
use protocol::session::edge_handshake;
use protocol::time::{SharedClock, SystemClock};
use protocol::{
    CameraCalibration, CameraKind, Detection, FrameReport, Hello, MaskStats, Message, Pose, QBox,
};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct Cam {
    eye: Vector3<f64>,
    rot: UnitQuaternion<f64>,
}

const W: u32 = 1920;
const H: u32 = 1080;
const F: f64 = 1000.0;

impl Cam {
    fn new(eye: Vector3<f64>, target: Vector3<f64>) -> Self {
        let z = (target - eye).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
            Matrix3::from_columns(&[x, y, z]),
        ));
        Self { eye, rot }
    }

    fn calibration(&self) -> CameraCalibration {
        let q = self.rot.quaternion();
        CameraCalibration {
            width: W,
            height: H,
            fx: F,
            fy: F,
            cx: (W as f64 - 1.0) / 2.0,
            cy: (H as f64 - 1.0) / 2.0,
            distortion: [0.0; 5],
            site_from_camera: Some(Pose {
                translation_m: [self.eye.x, self.eye.y, self.eye.z],
                rotation_wxyz: [q.w, q.i, q.j, q.k],
            }),
        }
    }

    fn project(&self, p: &Vector3<f64>) -> Option<(f64, f64)> {
        let c = self.rot.inverse() * (p - self.eye);
        (c.z > 0.1).then(|| {
            (
                F * c.x / c.z + (W as f64 - 1.0) / 2.0,
                F * c.y / c.z + (H as f64 - 1.0) / 2.0,
            )
        })
    }

    fn detect(&self, ground: Vector3<f64>) -> Option<Detection> {
        let (ub, vb) = self.project(&ground)?;
        let (_ut, vt) = self.project(&(ground + Vector3::new(0.0, 0.0, 1.8)))?;
        let half_w = (vb - vt).abs() * 0.15;
        let q =
            |u: f64, w: u32| ((u + 0.5) / w as f64 * 65535.0).round().clamp(0.0, 65535.0) as u16;
        if ub < 0.0 || ub > W as f64 || vt < 0.0 || vb > H as f64 {
            return None;
        }
        Some(Detection {
            class: 0,
            score: 200,
            bbox: QBox([q(ub - half_w, W), q(vt, H), q(ub + half_w, W), q(vb, H)]),
        })
    }
}

fn worker(i: usize, t_s: f64) -> Vector3<f64> {
    let a = i as f64 * 0.7 + t_s * 0.05 * (1.0 + (i % 3) as f64);
    let r = 3.0 + (i % 5) as f64 * 2.0;
    Vector3::new(20.0 + r * a.cos(), 15.0 + 0.7 * r * a.sin(), 0.0)
}

fn env(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let seconds = env("BENCH_SECONDS", 10);
    let window_ms = env("BENCH_WINDOW_MS", 40);
    let boxes = env("BENCH_BOXES", 32) as u16;
    let mut toml = format!(
        "[site]\nid = \"bench\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n[host]\nmatch_window_ms = {window_ms}\n"
    );
    let cam_toml = "width = 1920\nheight = 1080\nfx = 1000.0\nfy = 1000.0\ncx = 959.5\ncy = 539.5\nk1 = 0.0\nk2 = 0.0\np1 = 0.0\np2 = 0.0\nk3 = 0.0\nposition_m = [0.0, 0.0, 6.0]\nyaw_deg = 0.0\npitch_deg = -10.0\nroll_deg = 0.0\n";
    for d in 1..=boxes {
        toml.push_str(&format!(
            "\n[[devices]]\nid = {d}\nname = \"box-{d}\"\nlink = {{ tcp = \"127.0.0.1:7700\" }}\n[devices.rgb]\n{cam_toml}[devices.ir]\n{cam_toml}"
        ));
    }
    let site: site::SiteConfig = match toml.parse() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("bench site config does not parse: {e}");
            std::process::exit(1);
        }
    };
    let clock: SharedClock = Arc::new(SystemClock);

    // The host: one thread, current-thread runtime.
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let host_clock = clock.clone();
    let host_thread = std::thread::Builder::new()
        .name("host".into())
        .spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("host runtime");
            rt.block_on(async move {
                // The journal on a real SQLite file (synchronous=FULL), as `host run --db`;
                // INGEST_DB=memory for the in-memory database.
                let db_path = (std::env::var("INGEST_DB").as_deref() != Ok("memory")).then(|| {
                    let dir =
                        std::env::temp_dir().join(format!("ingest-bench-{}", std::process::id()));
                    let _ = std::fs::remove_dir_all(&dir);
                    std::fs::create_dir_all(&dir).expect("bench temp dir");
                    dir.join("host.db")
                });
                println!(
                    "journal: {}",
                    db_path
                        .as_ref()
                        .map_or("in memory".into(), |p| p.display().to_string())
                );
                let opts = host::HostOptions {
                    db_path,
                    host_secret: Some(site::keys::derived_host_secret(0)),
                    registry: Some(site::keys::derived_registry(0, 1..=boxes)),
                    ..host::HostOptions::new(host_clock)
                };
                let (host, handle) = host::Host::new(site, opts).expect("host");
                let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                    .await
                    .expect("bind");
                addr_tx
                    .send((
                        listener.local_addr().expect("addr").to_string(),
                        handle.clone(),
                    ))
                    .expect("send addr");
                tokio::spawn(host.serve_tcp(listener));
                handle.stopped().await;
            });
        })
        .expect("host thread");
    let (addr, handle) = addr_rx.recv().expect("host address");

    // The boxes: another runtime on the other core.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("edge runtime");
    let started = Instant::now();
    let sent = rt.block_on(async {
        let mut tasks = Vec::new();
        for d in 1..=boxes {
            let a = d as f64 / boxes as f64 * std::f64::consts::TAU;
            let cam = Cam::new(
                Vector3::new(20.0 + 30.0 * a.cos(), 15.0 + 25.0 * a.sin(), 6.0),
                Vector3::new(20.0, 15.0, 0.0),
            );
            let addr = addr.clone();
            let clock = clock.clone();
            let key = site::keys::derived_box_keys(0, d);
            tasks.push(tokio::spawn(async move {
                let hello = Hello {
                    device: d,
                    protocol_version: protocol::PROTOCOL_VERSION,
                    software_version: "bench".into(),
                    rgb: cam.calibration(),
                    ir: cam.calibration(),
                    classes: vec!["worker".into()],
                    time_us: clock.now_us(),
                };
                let link = Link::connect_tcp(addr).await.expect("connect");
                let session = edge_handshake(link, &key, &hello, &clock)
                    .await
                    .expect("handshake");
                let (mut tx, mut rx) = (session.tx, session.rx);
                tokio::spawn(async move { while rx.recv().await.is_ok() {} });
                // As a box does first: its seqs start at 1.
                let delivery = protocol::Delivery {
                    lowest_pending: 1,
                    next_seq: 1,
                    ..Default::default()
                };
                tx.send(&Message::Delivery(delivery))
                    .await
                    .expect("delivery");
                // Unsynchronised boxes: each starts at its own phase within a frame.
                tokio::time::sleep(Duration::from_micros(d as u64 * 40_000 / boxes as u64)).await;
                let mut tick = tokio::time::interval(Duration::from_millis(40));
                let mut seq = 0u32;
                let end = Instant::now() + Duration::from_secs(seconds);
                while Instant::now() < end {
                    tick.tick().await;
                    seq += 1;
                    let now = clock.now_us();
                    let t_s = now as f64 / 1e6 % 1000.0;
                    let mut detections: Vec<Detection> =
                        (0..20).filter_map(|i| cam.detect(worker(i, t_s))).collect();
                    detections.truncate(20);
                    let report = FrameReport {
                        seq: seq.into(),
                        camera: CameraKind::Rgb,
                        capture_time_us: now,
                        detections,
                        heat_spots: vec![],
                        mask: MaskStats::default(),
                        site_from_rig: None,
                        appearance: Vec::new(),
                    };
                    if tx.send(&Message::FrameReport(report)).await.is_err() {
                        break;
                    }
                }
                seq as u64
            }));
        }
        let mut sent = 0;
        for t in tasks {
            sent += t.await.unwrap_or(0);
        }
        sent
    });
    std::thread::sleep(Duration::from_millis(300));
    let elapsed = started.elapsed().as_secs_f64();
    let snap = handle.snapshot();
    handle.shutdown();
    let _ = host_thread.join();
    let m = &snap.ingest;
    println!("ingest bench: {boxes} boxes x 25 reports/s x 20 detections, {seconds} s, match window {window_ms} ms, host on 1 thread");
    println!("  reports sent      {sent}");
    println!(
        "  reports received  {} ({:.0}/s), fused {}",
        m.reports_total,
        m.reports_total as f64 / elapsed,
        m.reports_fused
    );
    println!("  detections        {}", m.detections_total);
    println!("  dropped (fusion)  {}", m.dropped_fusion_lag);
    println!(
        "  latency receive->track  p50 {:.1} ms  p95 {:.1} ms  p99 {:.1} ms",
        m.latency_p50_ms, m.latency_p95_ms, m.latency_p99_ms
    );
    println!(
        "  confirmed tracks  {}",
        snap.tracks.iter().filter(|t| t.confirmed).count()
    );
    let stored: u64 = m.per_device.iter().map(|d| d.stored).sum();
    let acked = snap
        .devices
        .iter()
        .filter(|d| d.last_acked_seq.is_some())
        .count();
    println!("  journal: {stored} reports stored, {acked} of {boxes} boxes with an ack point");
}
