//! Keys on a running host, over real TCP on 127.0.0.1, with the registry and the host key in
//! real files as `host keys` writes them: a revoked box is cut off within a second, a
//! rotation loses no report (old key accepted during the grace, new key afterwards, old key
//! cut off when the grace ends), a source that keeps failing handshakes is made to wait, and
//! the `host keys` CLI enrols, rotates, lists and revokes.

mod common;

use common::*;
use host::{Host, HostHandle, HostOptions};
use protocol::link::Link;
use protocol::session::{edge_handshake, BoxKeys, EdgeSession, SessionError};
use protocol::time::{SharedClock, SystemClock};
use protocol::{Ack, CameraKind, FrameReport, MaskStats, Message, SecretKey};
use site::keys::{Enrolment, HostKeyFile, Registry};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn clock() -> SharedClock {
    Arc::new(SystemClock)
}

fn now_s() -> u64 {
    protocol::time::Clock::now_us(&SystemClock) / 1_000_000
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("host-keys-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes the host key and `registry` into `dir` and starts a host that reads them from the
/// site's `[keys]` (no overrides: the file path a real host runs).
async fn start_host(dir: &Path, registry: &Registry) -> (Host, HostHandle, String, PathBuf) {
    let host_key = dir.join("host.key");
    let reg = dir.join("registry.toml");
    site::keys::write_private(
        &host_key,
        &HostKeyFile {
            secret: site::keys::derived_host_secret(0),
        }
        .to_toml(),
    )
    .unwrap();
    registry.save(&reg).unwrap();
    let mut site = site_config(
        2,
        &format!(
            "[keys]\nhost_key_file = {:?}\nregistry_file = {:?}\n",
            host_key.display().to_string(),
            reg.display().to_string()
        ),
    );
    site.source = dir.join("site.toml");
    let opts = HostOptions {
        store_period_ms: 50,
        ..HostOptions::new(clock())
    };
    let (host, handle) = Host::new(site, opts).expect("host starts");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    tokio::spawn(host.clone().serve_tcp(listener));
    (host, handle, addr, reg)
}

fn enrolment(device: u16, secret: &SecretKey) -> Enrolment {
    Enrolment {
        device,
        public_key: secret.public(),
        previous_key: None,
        previous_until_unix_s: None,
        enrolled_unix_s: now_s(),
        revoked: false,
    }
}

fn box_keys(secret: &SecretKey) -> BoxKeys {
    BoxKeys {
        secret: secret.clone(),
        host: site::keys::derived_host_secret(0).public(),
    }
}

async fn connect(addr: &str, device: u16, keys: &BoxKeys) -> Result<EdgeSession, SessionError> {
    let cams = corner_cameras();
    let link = Link::connect_tcp(addr.to_string()).await?;
    let mut s = edge_handshake(
        link,
        keys,
        &hello(device, &cams[0], None, &["worker"]),
        &clock(),
    )
    .await?;
    let delivery = protocol::Delivery {
        time_us: clock().now_us(),
        lowest_pending: 1,
        next_seq: 1,
        ..Default::default()
    };
    s.tx.send(&Message::Delivery(delivery)).await?;
    Ok(s)
}

fn report(seq: u64) -> FrameReport {
    FrameReport {
        seq,
        camera: CameraKind::Rgb,
        capture_time_us: protocol::time::Clock::now_us(&SystemClock),
        detections: vec![],
        heat_spots: vec![],
        mask: MaskStats::default(),
        site_from_rig: None,
        appearance: Vec::new(),
    }
}

/// Sends `seqs` and waits until the host acks the last one.
async fn stream(s: &mut EdgeSession, seqs: std::ops::RangeInclusive<u64>) {
    let last = *seqs.end();
    for seq in seqs {
        s.tx.send(&Message::FrameReport(report(seq))).await.unwrap();
    }
    loop {
        let msg = tokio::time::timeout(Duration::from_secs(5), s.rx.recv())
            .await
            .expect("an ack within 5 s")
            .expect("recv");
        if let Message::Ack(Ack { seq, .. }) = msg {
            if seq >= last {
                return;
            }
        }
    }
}

/// Waits until the session ends; returns how long it took and whether a Denied came.
async fn until_cut_off(s: &mut EdgeSession, limit: Duration) -> (Duration, bool) {
    let start = Instant::now();
    loop {
        match tokio::time::timeout(limit, s.rx.recv()).await {
            Err(_) => panic!("the session was not cut off within {limit:?}"),
            Ok(Ok(Message::Denied(_))) => return (start.elapsed(), true),
            Ok(Ok(_)) => {}
            Ok(Err(e)) if e.is_frame_rejection() => {}
            Ok(Err(_)) => return (start.elapsed(), false),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_box_is_cut_off_within_a_second() {
    let dir = scratch("revoke");
    let secret = site::keys::derived_box_secret(0, 1);
    let mut registry = Registry {
        boxes: vec![enrolment(1, &secret)],
    };
    let (_host, handle, addr, reg) = start_host(&dir, &registry).await;
    let mut s = connect(&addr, 1, &box_keys(&secret)).await.unwrap();
    stream(&mut s, 1..=5).await;
    // Health keeps the link alive while we wait for the cut-off.
    registry.boxes[0].revoked = true;
    registry.save(&reg).unwrap();
    let (took, denied) = until_cut_off(&mut s, Duration::from_secs(3)).await;
    println!(
        "revoked box cut off after {:.0} ms",
        took.as_secs_f64() * 1e3
    );
    assert!(denied, "the host said why (sealed Denied)");
    assert!(took < Duration::from_secs(1), "cut off after {took:?}");
    // And it cannot come back.
    let again = connect(&addr, 1, &box_keys(&secret)).await;
    assert!(
        matches!(again, Err(SessionError::Denied { .. })),
        "{again:?}"
    );
    assert!(handle.snapshot().devices.iter().any(|d| d.device == 1));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rotation_loses_no_report() {
    let dir = scratch("rotate");
    let old = site::keys::derived_box_secret(0, 2);
    let new = SecretKey::from_bytes([0x77; 32]);
    let mut registry = Registry {
        boxes: vec![enrolment(2, &old)],
    };
    let (_host, handle, addr, reg) = start_host(&dir, &registry).await;
    let mut s = connect(&addr, 2, &box_keys(&old)).await.unwrap();
    stream(&mut s, 1..=40).await;
    // The operator rotates: new key current, old key accepted for a grace period.
    registry.boxes[0].previous_key = Some(old.public());
    registry.boxes[0].previous_until_unix_s = Some(now_s() + 3);
    registry.boxes[0].public_key = new.public();
    registry.save(&reg).unwrap();
    tokio::time::sleep(Duration::from_millis(600)).await;
    // The old session goes on during the grace...
    stream(&mut s, 41..=80).await;
    // ...the box installs its new key file and reconnects; the host resumes after 80.
    let mut s2 = connect(&addr, 2, &box_keys(&new)).await.unwrap();
    stream(&mut s2, 81..=120).await;
    let snap = handle.snapshot();
    let dev = snap.devices.iter().find(|d| d.device == 2).unwrap();
    assert_eq!(dev.last_acked_seq, Some(120), "every report held");
    // When the grace ends, a session still on the old key is cut off.
    let (took, _) = until_cut_off(&mut s, Duration::from_secs(6)).await;
    println!(
        "old-key session cut off {:.1} s after the rotation's last check",
        took.as_secs_f64()
    );
    let late = connect(&addr, 2, &box_keys(&old)).await;
    assert!(matches!(late, Err(SessionError::Denied { .. })), "{late:?}");
    stream(&mut s2, 121..=125).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_source_that_keeps_failing_is_made_to_wait() {
    let dir = scratch("limit");
    let registry = Registry {
        boxes: vec![enrolment(1, &site::keys::derived_box_secret(0, 1))],
    };
    let (_host, _handle, addr, _) = start_host(&dir, &registry).await;
    let stranger = box_keys(&SecretKey::from_bytes([0x99; 32]));
    for _ in 0..host::keyring::MAX_FAILURES {
        let r = connect(&addr, 1, &stranger).await;
        assert!(matches!(r, Err(SessionError::Denied { .. })), "{r:?}");
    }
    // The host counts a failure just after it sent the Denied.
    tokio::time::sleep(Duration::from_millis(100)).await;
    let start = Instant::now();
    let r = connect(&addr, 1, &stranger).await;
    assert!(matches!(r, Err(SessionError::Denied { .. })), "{r:?}");
    assert!(
        start.elapsed() >= Duration::from_millis(900),
        "answered after {:?}",
        start.elapsed()
    );
}

#[test]
fn host_keys_cli_enrols_rotates_lists_and_revokes() {
    let dir = scratch("cli");
    let site = dir.join("site.toml");
    let cal = "width = 640\nheight = 480\nfx = 500.0\nfy = 500.0\ncx = 319.5\ncy = 239.5\nk1 = 0.0\nk2 = 0.0\np1 = 0.0\np2 = 0.0\nk3 = 0.0\nposition_m = [0.0, 0.0, 5.0]\n";
    std::fs::write(
        &site,
        format!(
            "[site]\nid = \"cli\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n\
             [keys]\nhost_key_file = \"keys/host.key\"\nregistry_file = \"keys/registry.toml\"\n\
             [[devices]]\nid = 1\nname = \"a\"\nlink = {{ tcp = \"127.0.0.1:1\" }}\n[devices.rgb]\n{cal}[devices.ir]\n{cal}\
             [[devices]]\nid = 2\nname = \"b\"\nlink = {{ tcp = \"127.0.0.1:1\" }}\n[devices.rgb]\n{cal}[devices.ir]\n{cal}"
        ),
    )
    .unwrap();
    let host = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_host"))
            .args(args)
            .arg("--config")
            .arg(&site)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).to_string()
                + &String::from_utf8_lossy(&out.stderr),
        )
    };
    let out = dir.join("boxes");
    let out_s = out.to_str().unwrap();
    assert!(host(&["keys", "init"]).0);
    let (ok, text) = host(&["keys", "init"]);
    assert!(!ok && text.contains("refusing to replace"), "{text}");
    assert!(host(&["keys", "enrol", "--device", "a", "--out", out_s]).0);
    assert!(host(&["keys", "enrol", "--device", "2", "--out", out_s]).0);
    let (ok, text) = host(&["keys", "enrol", "--device", "1", "--out", out_s]);
    assert!(!ok && text.contains("rotate"), "{text}");
    // The box's files: a private key file and its part of the site, alone.
    let key1 = site::keys::BoxKeyFile::load(&out.join("box-1.key")).unwrap();
    let part = site::SiteConfig::load(out.join("box-1.toml")).unwrap();
    assert_eq!(part.devices.len(), 1);
    assert_eq!(part.devices[0].id, 1);
    assert!(
        part.keys.registry_file.is_none(),
        "no key paths in a box part"
    );
    let reg = Registry::load(&dir.join("keys/registry.toml")).unwrap();
    assert_eq!(reg.accepted(&key1.secret.public(), now_s()), Some(1));
    assert!(
        host(&[
            "keys",
            "rotate",
            "--device",
            "1",
            "--out",
            out_s,
            "--grace-s",
            "60"
        ])
        .0
    );
    let key1b = site::keys::BoxKeyFile::load(&out.join("box-1.key")).unwrap();
    let reg = Registry::load(&dir.join("keys/registry.toml")).unwrap();
    assert_eq!(reg.accepted(&key1b.secret.public(), now_s()), Some(1));
    assert_eq!(
        reg.accepted(&key1.secret.public(), now_s()),
        Some(1),
        "grace"
    );
    assert_eq!(reg.accepted(&key1.secret.public(), now_s() + 61), None);
    assert!(host(&["keys", "revoke", "--device", "b"]).0);
    // Re-keying a revoked box: the revoked key gets no grace period.
    let revoked = site::keys::BoxKeyFile::load(&out.join("box-2.key")).unwrap();
    assert!(host(&["keys", "rotate", "--device", "2", "--out", out_s]).0);
    let reg = Registry::load(&dir.join("keys/registry.toml")).unwrap();
    assert_eq!(reg.accepted(&revoked.secret.public(), now_s()), None);
    let replaced = site::keys::BoxKeyFile::load(&out.join("box-2.key")).unwrap();
    assert_eq!(reg.accepted(&replaced.secret.public(), now_s()), Some(2));
    assert!(host(&["keys", "revoke", "--device", "b"]).0);
    let (ok, text) = host(&["keys", "list"]);
    assert!(ok, "{text}");
    assert!(
        text.contains("rotating") && text.contains("revoked"),
        "{text}"
    );
    let reg = Registry::load(&dir.join("keys/registry.toml")).unwrap();
    let key2 = site::keys::BoxKeyFile::load(&out.join("box-2.key")).unwrap();
    assert_eq!(reg.accepted(&key2.secret.public(), now_s()), None);
}
