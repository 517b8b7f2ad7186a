//! Ingest over real links: in-test edges (the protocol crate's edge handshake) talk to a real
//! host over 127.0.0.1 and over a pseudo-terminal pair. Dedup and cumulative acks, a silent
//! or misbehaving device that does not stall the others, resume after reconnect (also across
//! a host restart on the same SQLite file), acks that wait for a gap to be resent or declared
//! gone, a silent session ended by the link timeout, and a wrong key refused and reported.

mod common;

use common::*;
use host::{Host, HostHandle, HostOptions};
use protocol::link::Link;
use protocol::session::{edge_handshake, EdgeSession};
use protocol::time::{SharedClock, SystemClock};
use protocol::{Ack, CameraKind, FrameReport, MaskStats, Message};
use std::sync::Arc;
use std::time::Duration;

fn clock() -> SharedClock {
    Arc::new(SystemClock)
}

async fn start_host(n: u16, db: Option<std::path::PathBuf>) -> (Host, HostHandle, String) {
    start_host_with(n, db, "").await
}

async fn start_host_with(
    n: u16,
    db: Option<std::path::PathBuf>,
    extra_toml: &str,
) -> (Host, HostHandle, String) {
    let site = site_config(n, extra_toml);
    let opts = HostOptions {
        db_path: db,
        store_period_ms: 50,
        ..host_options(clock())
    };
    let (host, handle) = Host::new(site, opts).expect("host starts");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind 127.0.0.1:0");
    let addr = listener.local_addr().expect("local addr").to_string();
    tokio::spawn(host.clone().serve_tcp(listener));
    (host, handle, addr)
}

async fn connect(
    addr: &str,
    device: u16,
    key_of: u16,
) -> Result<EdgeSession, protocol::session::SessionError> {
    let cams = corner_cameras();
    let link = Link::connect_tcp(addr.to_string()).await?;
    let mut session = edge_handshake(
        link,
        &key(key_of),
        &hello(device, &cams[(device as usize - 1) % 4], None, &["worker"]),
        &clock(),
    )
    .await?;
    // As a box does first: where its seqs start (nothing below 1 will come).
    declare_start(&mut session).await?;
    Ok(session)
}

async fn declare_start(session: &mut EdgeSession) -> Result<(), protocol::session::SessionError> {
    let delivery = protocol::Delivery {
        time_us: clock().now_us(),
        lowest_pending: 1,
        next_seq: 1,
        ..Default::default()
    };
    session.tx.send(&Message::Delivery(delivery)).await
}

fn report(seq: u64) -> FrameReport {
    FrameReport {
        seq,
        camera: CameraKind::Rgb,
        capture_time_us: SystemClock.now_us_helper(),
        detections: vec![],
        heat_spots: vec![],
        mask: MaskStats::default(),
        site_from_rig: None,
        appearance: Vec::new(),
    }
}

trait NowHelper {
    fn now_us_helper(&self) -> u64;
}

impl NowHelper for SystemClock {
    fn now_us_helper(&self) -> u64 {
        protocol::time::Clock::now_us(self)
    }
}

/// Sends reports `seqs` and returns the ack seq received after each.
async fn send_and_ack(session: &mut EdgeSession, seqs: impl IntoIterator<Item = u64>) -> Vec<u64> {
    let mut acks = Vec::new();
    for seq in seqs {
        session
            .tx
            .send(&Message::FrameReport(report(seq)))
            .await
            .expect("send report");
        loop {
            let msg = tokio::time::timeout(Duration::from_secs(5), session.rx.recv())
                .await
                .expect("ack within 5 s")
                .expect("recv");
            if let Message::Ack(Ack { seq, .. }) = msg {
                acks.push(seq);
                break;
            }
        }
    }
    acks
}

async fn wait_for(
    handle: &HostHandle,
    what: &str,
    cond: impl Fn(&host::HostSnapshot) -> bool,
) -> host::HostSnapshot {
    for _ in 0..200 {
        let s = handle.snapshot();
        if cond(&s) {
            return s;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("timed out waiting for: {what}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reports_are_deduped_and_acked_cumulatively() {
    let (_host, handle, addr) = start_host(3, None).await;
    let mut tasks = Vec::new();
    for d in 1..=3u16 {
        let addr = addr.clone();
        tasks.push(tokio::spawn(async move {
            let mut s = connect(&addr, d, d).await.expect("handshake");
            let acks = send_and_ack(&mut s, 1..=20).await;
            assert_eq!(acks, (1..=20).collect::<Vec<_>>());
            // A resend after a lost ack: duplicates are acked again with the cumulative seq.
            let acks = send_and_ack(&mut s, 15..=20).await;
            assert_eq!(acks, vec![20; 6]);
        }));
    }
    for t in tasks {
        t.await.expect("edge task");
    }
    // Duplicates are acked at once (they are already held); the journal counts them when
    // it gets to them.
    let snap = wait_for(&handle, "60 reports fused, 18 duplicates counted", |s| {
        s.ingest.reports_total == 60 && s.ingest.duplicates == 18
    })
    .await;
    assert_eq!(snap.ingest.reports_total, 60);
    for d in 1..=3u16 {
        let dev = snap
            .devices
            .iter()
            .find(|x| x.device == d)
            .expect("device listed");
        assert_eq!(dev.sessions, 1);
        assert_eq!(dev.last_acked_seq, Some(20));
        assert!(
            dev.transport.starts_with("tcp"),
            "transport {}",
            dev.transport
        );
    }
    handle.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_and_misbehaving_devices_do_not_stall_others() {
    let (_host, handle, addr) = start_host(2, None).await;
    // Device 1 handshakes and then says nothing; a raw TCP peer never even says Hello.
    let _silent = connect(&addr, 1, 1).await.expect("handshake");
    let _mute = tokio::net::TcpStream::connect(&addr)
        .await
        .expect("connect");
    let mut s = connect(&addr, 2, 2).await.expect("handshake");
    let started = std::time::Instant::now();
    let acks = send_and_ack(&mut s, 1..=100).await;
    assert_eq!(acks.last(), Some(&100));
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "100 acked reports took {:?}",
        started.elapsed()
    );
    let snap = wait_for(&handle, "device 2 reports", |s| {
        s.ingest.reports_total >= 100
    })
    .await;
    assert_eq!(
        snap.devices.iter().find(|d| d.device == 1).map(|d| d.link),
        Some(host::snapshot::LinkState::Connected)
    );
    handle.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconnect_resumes_after_last_acked_also_across_host_restart() {
    let dir = std::env::temp_dir().join(format!("host-ingest-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let db = dir.join("host.db");
    let _ = std::fs::remove_file(&db);
    {
        let (_host, handle, addr) = start_host(1, Some(db.clone())).await;
        let mut s = connect(&addr, 1, 1).await.expect("handshake");
        assert_eq!(s.last_acked_seq, None);
        send_and_ack(&mut s, 1..=10).await;
        drop(s);
        let s = connect(&addr, 1, 1).await.expect("reconnect");
        assert_eq!(s.last_acked_seq, Some(10), "resume point after reconnect");
        wait_for(&handle, "disconnect seen", |_| true).await;
        handle.shutdown();
        tokio::time::sleep(Duration::from_millis(200)).await; // final store write
    }
    let (_host, handle, addr) = start_host(1, Some(db.clone())).await;
    let mut s = connect(&addr, 1, 1).await.expect("handshake after restart");
    assert_eq!(
        s.last_acked_seq,
        Some(10),
        "resume point persisted in SQLite"
    );
    assert_eq!(send_and_ack(&mut s, [10, 11]).await, vec![10, 11]);
    handle.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_key_is_refused_and_reported_with_the_device_id() {
    let (_host, handle, addr) = start_host(2, None).await;
    let refused = connect(&addr, 2, 1).await;
    assert!(refused.is_err(), "wrong key must be refused");
    let snap = wait_for(&handle, "refusal recorded", |s| {
        s.ingest.sessions_refused == 1
    })
    .await;
    let alert = snap
        .alerts
        .iter()
        .find(|a| a.kind == host::snapshot::AlertKind::AuthFailure)
        .expect("auth alert");
    assert_eq!(alert.device, Some(2));
    // The right key still works.
    assert!(connect(&addr, 2, 2).await.is_ok());
    handle.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serial_link_over_a_pty_pair() {
    use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
    let pty = nix::pty::openpty(None, None)
        .expect("openpty failed: this test needs /dev/ptmx (a Linux pty)");
    let mut termios = tcgetattr(&pty.slave).expect("tcgetattr");
    cfmakeraw(&mut termios);
    tcsetattr(&pty.slave, SetArg::TCSANOW, &termios).expect("tcsetattr");
    let slave_path = nix::unistd::ttyname(&pty.slave)
        .expect("ttyname")
        .to_string_lossy()
        .into_owned();
    let (host, handle, _addr) = start_host(1, None).await;
    let reader = std::fs::File::from(pty.master);
    let writer = reader.try_clone().expect("clone pty master");
    tokio::spawn(host.serve_link(Link::from_blocking(
        reader,
        writer,
        format!("serial:{slave_path}"),
    )));
    let link = Link::open_serial(&slave_path, 115_200).expect("open pty slave as serial");
    let cams = corner_cameras();
    let mut s = edge_handshake(
        link,
        &key(1),
        &hello(1, &cams[0], None, &["worker"]),
        &clock(),
    )
    .await
    .expect("serial handshake");
    declare_start(&mut s).await.expect("send delivery");
    assert_eq!(send_and_ack(&mut s, 1..=30).await.last(), Some(&30));
    let snap = wait_for(&handle, "serial reports", |s| s.ingest.reports_total == 30).await;
    assert!(
        snap.devices[0].transport.starts_with("serial"),
        "transport {}",
        snap.devices[0].transport
    );
    drop(pty.slave);
    handle.shutdown();
}

fn health(time_us: u64) -> protocol::Health {
    protocol::Health {
        time_us,
        uptime_s: 1,
        sources: vec![],
        stage_fps_centi: vec![],
        queue_depth: 0,
        queue_dropped: 0,
        buffer_len: 0,
        buffer_capacity: 100,
        buffer_overflowed: 0,
        board_temp_centi_c: None,
        last_ack_times_us: None,
    }
}

/// The next Ack from the host (skipping anything else), within 5 s.
async fn next_ack(session: &mut EdgeSession) -> u64 {
    loop {
        let msg = tokio::time::timeout(Duration::from_secs(5), session.rx.recv())
            .await
            .expect("ack within 5 s")
            .expect("recv");
        if let Message::Ack(Ack { seq, .. }) = msg {
            return seq;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_report_holds_the_ack_until_resent_and_a_declared_gap_is_passed() {
    let dir = std::env::temp_dir().join(format!("host-ingest-gap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let db = dir.join("host.db");
    let _ = std::fs::remove_file(&db);
    let (_host, handle, addr) = start_host(1, Some(db.clone())).await;
    let mut s = connect(&addr, 1, 1).await.expect("handshake");
    let declare = |lowest_pending| {
        Message::Delivery(protocol::Delivery {
            time_us: clock().now_us(),
            lowest_pending,
            next_seq: lowest_pending,
            ..Default::default()
        })
    };
    s.tx.send(&declare(1)).await.expect("send delivery");
    assert_eq!(send_and_ack(&mut s, 1..=2).await, vec![1, 2]);
    // Report 3 is lost on the link: 4 and 5 are stored but the ack stays at 2 (the heartbeat
    // answer to a Health says where it stands).
    for seq in [4, 5] {
        s.tx.send(&Message::FrameReport(report(seq)))
            .await
            .expect("send");
    }
    s.tx.send(&Message::Health(health(clock().now_us())))
        .await
        .expect("send health");
    assert_eq!(next_ack(&mut s).await, 2, "the ack must not pass the gap");
    // The box resends from the ack: 3 fills the gap, 4 and 5 are duplicates.
    assert_eq!(send_and_ack(&mut s, [3]).await, vec![5]);
    assert_eq!(send_and_ack(&mut s, [4, 5]).await, vec![5, 5]);
    // The box restarted and skipped seqs 6..=99 on purpose: once it says so, the ack passes.
    s.tx.send(&declare(100)).await.expect("send delivery");
    assert_eq!(next_ack(&mut s).await, 99);
    assert_eq!(send_and_ack(&mut s, [100]).await, vec![100]);
    let snap = wait_for(&handle, "duplicates counted", |s| s.ingest.duplicates == 2).await;
    let dev = snap.devices.iter().find(|d| d.device == 1).expect("device");
    assert_eq!(dev.last_acked_seq, Some(100));
    assert_eq!(dev.reports_awaiting_gap, 0);
    handle.shutdown();
    // Exactly once in the journal.
    let rows = host::journal::read_reports(&db, "test-site").expect("read journal");
    let seqs: Vec<u64> = rows.iter().map(|(_, r)| r.seq).collect();
    assert_eq!(seqs, vec![1, 2, 3, 4, 5, 100]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_session_is_ended_by_the_link_timeout() {
    let (_host, handle, addr) = start_host_with(1, None, "[host]\nlink_timeout_s = 1.0\n").await;
    let mut s = connect(&addr, 1, 1).await.expect("handshake");
    let started = std::time::Instant::now();
    // Say nothing: the host must end the session (a dead box or a half-open connection).
    let ended = loop {
        match tokio::time::timeout(Duration::from_secs(10), s.rx.recv()).await {
            Err(_) => panic!("the host kept a silent session open for 10 s"),
            Ok(Ok(_)) => continue,
            Ok(Err(e)) if e.is_frame_rejection() => continue,
            Ok(Err(e)) => break e,
        }
    };
    let waited = started.elapsed();
    println!("silent session ended after {waited:?} (link timeout 1 s): {ended}");
    assert!(
        waited >= Duration::from_millis(900),
        "ended before the timeout: {waited:?}"
    );
    let snap = wait_for(&handle, "device disconnected", |s| {
        s.devices
            .iter()
            .any(|d| d.device == 1 && d.link == host::snapshot::LinkState::Disconnected)
    })
    .await;
    assert_eq!(snap.devices.len(), 1);
    handle.shutdown();
}
