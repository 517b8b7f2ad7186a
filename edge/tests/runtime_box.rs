//! The run loop end to end over 127.0.0.1: a box (`edge::runtime::run_box`) streams to a
//! minimal in-test host built on the protocol crate's host-side handshake.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use edge::frame::{Frame, FrameData};
use edge::runtime::{
    run_box, BoxSpec, BoxStats, FrameProcessor, LinkTarget, NullProcessor, ProcessError,
    ReportContent, RuntimeOptions,
};
use edge::sources::channel::{frame_channel, FrameSender};
use edge::sources::{FrameSource, SourceError, SourceStats};
use protocol::link::LinkListener;
use protocol::session::host_handshake;
use protocol::time::{SharedClock, SystemClock};
use protocol::{Ack, CameraKind, DeviceId, Health, Message, SourceState};
use tokio::sync::{oneshot, watch};

const DEVICE: DeviceId = 5;

fn key() -> protocol::session::BoxKeys {
    site::keys::derived_box_keys(0x5a, DEVICE)
}

fn clock() -> SharedClock {
    Arc::new(SystemClock)
}

/// What the in-test host does with connections.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// Handshake, store reports, ack cumulatively.
    Up,
    /// Store reports but never ack.
    NoAck,
    /// Accept and drop at once (an outage).
    Down,
    /// Like `Up`, but the first report with seq 3 is lost (as to a CRC error on the line).
    LoseThird,
}

/// A minimal host: accepts one box at a time, stores report seqs, acks the highest seq up to
/// which every seq is stored or declared gone by the box (`Delivery`), keeps the last health.
struct MiniHost {
    addr: String,
    seqs: Arc<Mutex<Held>>,
    received: Arc<AtomicU64>,
    healths: Arc<Mutex<Vec<Health>>>,
    mode: watch::Sender<Mode>,
}

impl MiniHost {
    async fn start(mode: Mode) -> Self {
        let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let seqs = Arc::new(Mutex::new(Held::default()));
        let received = Arc::new(AtomicU64::new(0));
        let healths = Arc::new(Mutex::new(Vec::new()));
        let (mode_tx, mode_rx) = watch::channel(mode);
        {
            let (seqs, received, healths) = (seqs.clone(), received.clone(), healths.clone());
            tokio::spawn(async move {
                let keys = site::keys::derived_host_keys(0x5a, [DEVICE]);
                let lost_once = AtomicBool::new(false);
                loop {
                    let Ok(link) = listener.accept().await else {
                        return;
                    };
                    if *mode_rx.borrow() == Mode::Down {
                        drop(link);
                        continue;
                    }
                    let last = seqs.lock().unwrap().contiguous();
                    let Ok((_hello, session)) =
                        host_handshake(link, &keys, |_| (last > 0).then_some(last), &clock()).await
                    else {
                        continue;
                    };
                    let (mut tx, mut rx) = (session.tx, session.rx);
                    let mut mode_rx = mode_rx.clone();
                    loop {
                        let msg = tokio::select! {
                            m = rx.recv() => m,
                            _ = mode_rx.wait_for(|m| *m == Mode::Down) => break,
                        };
                        match msg {
                            Ok(Message::FrameReport(r)) => {
                                received.fetch_add(1, Ordering::SeqCst);
                                if *mode_rx.borrow() == Mode::LoseThird
                                    && r.seq == 3
                                    && !lost_once.swap(true, Ordering::SeqCst)
                                {
                                    continue;
                                }
                                let ack = {
                                    let mut s = seqs.lock().unwrap();
                                    s.seqs.insert(r.seq);
                                    s.contiguous()
                                };
                                if matches!(*mode_rx.borrow(), Mode::Up | Mode::LoseThird) {
                                    let ack = Ack {
                                        seq: ack,
                                        host_time_us: clock_now(),
                                    };
                                    if tx.send(&Message::Ack(ack)).await.is_err() {
                                        break;
                                    }
                                }
                            }
                            Ok(Message::Health(h)) => {
                                healths.lock().unwrap().push(h);
                                // The heartbeat answer, as the real host gives it.
                                if matches!(*mode_rx.borrow(), Mode::Up | Mode::LoseThird) {
                                    let ack = Ack {
                                        seq: seqs.lock().unwrap().contiguous(),
                                        host_time_us: clock_now(),
                                    };
                                    if tx.send(&Message::Ack(ack)).await.is_err() {
                                        break;
                                    }
                                }
                            }
                            Ok(Message::Delivery(d)) => {
                                let mut s = seqs.lock().unwrap();
                                s.declared = s.declared.max(d.lowest_pending.saturating_sub(1));
                            }
                            Ok(Message::Bye(_)) => break,
                            Ok(_) => {}
                            Err(e) if e.is_frame_rejection() => {}
                            Err(_) => break,
                        }
                    }
                }
            });
        }
        Self {
            addr,
            seqs,
            received,
            healths,
            mode: mode_tx,
        }
    }

    fn set_mode(&self, mode: Mode) {
        self.mode.send_replace(mode);
    }

    fn seqs(&self) -> BTreeSet<u64> {
        self.seqs.lock().unwrap().seqs.clone()
    }

    fn last_health(&self) -> Option<Health> {
        self.healths.lock().unwrap().last().cloned()
    }
}

fn clock_now() -> u64 {
    clock().now_us()
}

/// What the mini host holds: the seqs received and the box's declared floor.
#[derive(Debug, Default)]
struct Held {
    seqs: BTreeSet<u64>,
    /// Every seq up to this one that is missing will never come (from `Delivery`).
    declared: u64,
}

impl Held {
    /// Highest seq n such that every seq up to n is stored or declared gone.
    fn contiguous(&self) -> u64 {
        let mut n = self.declared;
        for &s in self.seqs.range(n + 1..) {
            if s != n + 1 {
                break;
            }
            n = s;
        }
        n
    }
}

/// Lengths of the runs of consecutive seqs (a box restart may skip seqs on purpose).
fn runs(seqs: &BTreeSet<u64>) -> Vec<usize> {
    let mut out: Vec<usize> = Vec::new();
    let mut prev: Option<u64> = None;
    for &s in seqs {
        match (prev, out.last_mut()) {
            (Some(p), Some(n)) if s == p + 1 => *n += 1,
            _ => out.push(1),
        }
        prev = Some(s);
    }
    out
}

fn frame(camera: CameraKind, i: u64) -> Frame {
    Frame::new(
        camera,
        clock_now(),
        i,
        FrameData::Gray8(image::GrayImage::new(8, 6)),
    )
}

fn options() -> RuntimeOptions {
    RuntimeOptions {
        queue_capacity: 64,
        health_period: Duration::from_millis(100),
        stall_timeout: Duration::from_millis(300),
        min_backoff: Duration::from_millis(20),
        max_backoff: Duration::from_millis(200),
        connect_timeout: Duration::from_secs(2),
        ..RuntimeOptions::default()
    }
}

fn spec(
    addr: &str,
    sources: Vec<Box<dyn FrameSource>>,
    processor: Box<dyn FrameProcessor>,
    options: RuntimeOptions,
) -> (BoxSpec, watch::Receiver<Health>) {
    let (health_tx, health_rx) = watch::channel(empty_health());
    let spec = BoxSpec {
        device: DEVICE,
        key: key(),
        link: LinkTarget::Tcp(addr.to_string()),
        rgb_calibration: None,
        ir_calibration: None,
        classes: vec!["worker".into()],
        sources,
        processor,
        clock: clock(),
        options,
        health_out: Some(health_tx),
    };
    (spec, health_rx)
}

fn empty_health() -> Health {
    Health {
        time_us: 0,
        uptime_s: 0,
        sources: vec![],
        stage_fps_centi: vec![],
        queue_depth: 0,
        queue_dropped: 0,
        buffer_len: 0,
        buffer_capacity: 0,
        buffer_overflowed: 0,
        board_temp_centi_c: None,
        last_ack_times_us: None,
    }
}

/// A running box and the means to stop it.
struct Running {
    stop: oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<BoxStats, edge::runtime::RuntimeError>>,
}

fn start(spec: BoxSpec) -> Running {
    let (stop, stop_rx) = oneshot::channel::<()>();
    let task = tokio::spawn(run_box(spec, async {
        let _ = stop_rx.await;
    }));
    Running { stop, task }
}

impl Running {
    async fn stop(self) -> BoxStats {
        let _ = self.stop.send(());
        tokio::time::timeout(Duration::from_secs(10), self.task)
            .await
            .expect("box stops within 10 s")
            .expect("box task")
            .expect("box ran")
    }
}

async fn wait_until(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(
            start.elapsed() < timeout,
            "timed out after {timeout:?} waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Waits for a health made after this call that satisfies `cond`.
async fn wait_health(what: &str, health: &watch::Receiver<Health>, cond: impl Fn(&Health) -> bool) {
    let since_us = clock_now();
    wait_until(what, Duration::from_secs(10), || {
        let h = health.borrow();
        h.time_us > since_us && cond(&h)
    })
    .await;
}

fn push_frames(tx: &FrameSender, range: std::ops::Range<u64>) {
    for i in range {
        tx.push(frame(tx.camera(), i));
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("edge-rt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reports_flow_and_are_acked() {
    let host = MiniHost::start(Mode::Up).await;
    let (tx, source) = frame_channel(CameraKind::Rgb, 64);
    let (spec, health) = spec(
        &host.addr,
        vec![Box::new(source)],
        Box::new(NullProcessor),
        options(),
    );
    let running = start(spec);
    push_frames(&tx, 0..30);
    wait_until("30 reports at the host", Duration::from_secs(10), || {
        host.seqs().len() == 30
    })
    .await;
    assert_eq!(runs(&host.seqs()), vec![30], "{:?}", host.seqs());
    wait_health("buffer trimmed by acks", &health, |h| {
        h.buffer_len == 0 && h.last_ack_times_us.is_some()
    })
    .await;
    wait_until("health at the host", Duration::from_secs(5), || {
        host.last_health().is_some()
    })
    .await;
    let h = host.last_health().unwrap();
    assert_eq!(h.sources.len(), 2);
    assert_eq!(
        h.sources
            .iter()
            .find(|s| s.camera == CameraKind::Ir)
            .unwrap()
            .state,
        SourceState::Absent
    );
    let stats = running.stop().await;
    assert_eq!(stats.reports_made, 30);
    assert_eq!(stats.last_acked_seq, 30);
    assert_eq!(stats.buffer_len, 0);
    assert_eq!(stats.connects, 1);
    assert_eq!(
        host.received.load(Ordering::SeqCst),
        30,
        "no duplicates on a clean link"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn link_outage_loses_nothing() {
    let host = MiniHost::start(Mode::Up).await;
    let (tx, source) = frame_channel(CameraKind::Ir, 64);
    let (spec, health) = spec(
        &host.addr,
        vec![Box::new(source)],
        Box::new(NullProcessor),
        options(),
    );
    let running = start(spec);
    push_frames(&tx, 0..10);
    wait_until("first 10 reports", Duration::from_secs(10), || {
        host.seqs().len() == 10
    })
    .await;

    host.set_mode(Mode::Down);
    tokio::time::sleep(Duration::from_millis(100)).await;
    for i in 10..40 {
        tx.push(frame(CameraKind::Ir, i));
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    wait_until(
        "reports buffered during the outage",
        Duration::from_secs(5),
        || health.borrow().buffer_len >= 25,
    )
    .await;
    let during = host.seqs().len();
    assert!(
        during < 40,
        "the outage should hold reports back, host has {during}"
    );

    host.set_mode(Mode::Up);
    wait_until(
        "all 40 reports after reconnect",
        Duration::from_secs(15),
        || host.seqs().len() == 40,
    )
    .await;
    assert_eq!(
        runs(&host.seqs()),
        vec![40],
        "every seq arrives exactly once after dedup: {:?}",
        host.seqs()
    );
    wait_health("buffer trimmed", &health, |h| h.buffer_len == 0).await;
    let stats = running.stop().await;
    assert!(
        stats.connects >= 2,
        "reconnected ({} sessions)",
        stats.connects
    );
    assert!(stats.link_errors >= 1);
    assert_eq!(Some(&stats.last_acked_seq), host.seqs().last());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_resends_unacked_from_disk() {
    let dir = temp_dir("restart");
    let host = MiniHost::start(Mode::NoAck).await;
    let opts = RuntimeOptions {
        buffer_dir: Some(dir.clone()),
        ..options()
    };
    {
        let (tx, source) = frame_channel(CameraKind::Rgb, 64);
        let (spec, _health) = spec(
            &host.addr,
            vec![Box::new(source)],
            Box::new(NullProcessor),
            opts.clone(),
        );
        let running = start(spec);
        push_frames(&tx, 0..20);
        wait_until(
            "20 reports sent, none acked",
            Duration::from_secs(10),
            || host.seqs().len() == 20,
        )
        .await;
        let stats = running.stop().await;
        assert_eq!(stats.buffer_len, 20, "nothing acked, everything kept");
        assert!(stats.last_acked_seq < *host.seqs().first().unwrap());
    }
    let first_life = host.seqs();
    // The host lost what it had not stored durably (it never acked): a new host, a new box
    // process on the same buffer directory.
    let host = MiniHost::start(Mode::Up).await;
    let (tx, source) = frame_channel(CameraKind::Rgb, 64);
    let (spec, health) = spec(
        &host.addr,
        vec![Box::new(source)],
        Box::new(NullProcessor),
        opts,
    );
    let running = start(spec);
    push_frames(&tx, 0..5);
    wait_until("old and new reports", Duration::from_secs(10), || {
        host.seqs().len() == 25
    })
    .await;
    // Every open skips SKIP seqs (a power loss may have lost sent reports before their
    // fsync; their seqs must never be reused), so the new reports start at 21 + SKIP.
    let skip = edge::runtime::buffer::SKIP;
    assert_eq!(
        host.seqs(),
        (1..=20).chain(21 + skip..=25 + skip).collect(),
        "old seqs resent, new ones after the skip"
    );
    assert!(
        host.seqs().is_superset(&first_life),
        "the unacked reports were resent"
    );
    // The box declares the skipped seqs gone (Delivery.lowest_pending), so the host's ack
    // passes the gap and every report is trimmed.
    wait_health("buffer trimmed past the skip", &health, |h| {
        h.buffer_len == 0
    })
    .await;
    let stats = running.stop().await;
    assert_eq!(stats.reports_made, 5);
    assert_eq!(stats.last_acked_seq, 25 + skip);
    assert_eq!(stats.buffer_len, 0);
    assert_eq!(stats.buffer_lowest_pending, 26 + skip);
    drop(host);
    let remaining: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".log"))
        .collect();
    assert!(
        remaining.len() <= 1,
        "the acked segments deleted: {remaining:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A camera that fails on every read.
struct BrokenCamera {
    attempts: Arc<AtomicU64>,
}

impl FrameSource for BrokenCamera {
    fn camera(&self) -> CameraKind {
        CameraKind::Ir
    }
    fn name(&self) -> String {
        "broken-ir".into()
    }
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        self.attempts.fetch_add(1, Ordering::SeqCst);
        Err(SourceError::Device {
            device: "broken-ir".into(),
            reason: "unplugged".into(),
        })
    }
    fn stats(&self) -> SourceStats {
        SourceStats::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failed_and_stalled_sources_are_reported_and_the_box_keeps_running() {
    let host = MiniHost::start(Mode::Up).await;
    let attempts = Arc::new(AtomicU64::new(0));
    let (rgb_tx, rgb) = frame_channel(CameraKind::Rgb, 64);
    let broken = BrokenCamera {
        attempts: attempts.clone(),
    };
    let (spec, health) = spec(
        &host.addr,
        vec![Box::new(rgb), Box::new(broken)],
        Box::new(NullProcessor),
        options(),
    );
    let running = start(spec);
    push_frames(&rgb_tx, 0..5);
    wait_until(
        "IR reported Failed while RGB runs",
        Duration::from_secs(5),
        || {
            let h = health.borrow();
            let state = |c| h.sources.iter().find(|s| s.camera == c).map(|s| s.state);
            state(CameraKind::Ir) == Some(SourceState::Failed)
                && state(CameraKind::Rgb) == Some(SourceState::Running)
        },
    )
    .await;
    // RGB goes silent: Stalled after the stall timeout.
    wait_until("RGB reported Stalled", Duration::from_secs(5), || {
        let h = health.borrow();
        h.sources
            .iter()
            .any(|s| s.camera == CameraKind::Rgb && s.state == SourceState::Stalled)
    })
    .await;
    // And comes back.
    push_frames(&rgb_tx, 5..10);
    wait_until("RGB running again", Duration::from_secs(5), || {
        let h = health.borrow();
        h.sources
            .iter()
            .any(|s| s.camera == CameraKind::Rgb && s.state == SourceState::Running)
    })
    .await;
    wait_until("all RGB reports arrive", Duration::from_secs(5), || {
        host.seqs().len() == 10
    })
    .await;
    let failures = health
        .borrow()
        .sources
        .iter()
        .find(|s| s.camera == CameraKind::Ir)
        .unwrap()
        .failures;
    assert!(
        failures >= 2,
        "the broken camera was retried ({failures} failures)"
    );
    let stats = running.stop().await;
    assert_eq!(stats.reports_made, 10);
    assert!(attempts.load(Ordering::SeqCst) >= 2);
    // Back-off: with 20 ms doubling to 200 ms, a few seconds give tens of attempts, not thousands.
    assert!(attempts.load(Ordering::SeqCst) < 200, "retries back off");
}

/// A processor slower than capture.
fn slow_processor() -> Box<dyn FrameProcessor> {
    Box::new(|_: &Frame| -> Result<ReportContent, ProcessError> {
        std::thread::sleep(Duration::from_millis(30));
        Ok(ReportContent::default())
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queue_overflow_is_counted_and_capture_never_blocks() {
    let host = MiniHost::start(Mode::Up).await;
    let (tx, source) = frame_channel(CameraKind::Rgb, 256);
    let opts = RuntimeOptions {
        queue_capacity: 2,
        ..options()
    };
    let (spec, health) = spec(&host.addr, vec![Box::new(source)], slow_processor(), opts);
    let running = start(spec);
    let pushed_at = Instant::now();
    push_frames(&tx, 0..100);
    assert!(
        pushed_at.elapsed() < Duration::from_millis(500),
        "pushing never waits for processing"
    );
    wait_until(
        "every frame reported or dropped",
        Duration::from_secs(10),
        || host.seqs().len() as u64 + health.borrow().queue_dropped == 100,
    )
    .await;
    let stats = running.stop().await;
    assert!(stats.queue_dropped > 50, "{} dropped", stats.queue_dropped);
    assert_eq!(stats.reports_made + stats.queue_dropped, 100);
    assert_eq!(host.seqs().len() as u64, stats.reports_made);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_report_lost_on_the_link_is_resent_from_the_ack() {
    let host = MiniHost::start(Mode::LoseThird).await;
    let (tx, source) = frame_channel(CameraKind::Ir, 64);
    let opts = RuntimeOptions {
        resend_after: Duration::from_millis(300),
        ..options()
    };
    let (spec, health) = spec(
        &host.addr,
        vec![Box::new(source)],
        Box::new(NullProcessor),
        opts,
    );
    let running = start(spec);
    push_frames(&tx, 0..10);
    wait_until(
        "all 10 reports, the lost one resent",
        Duration::from_secs(10),
        || host.seqs().len() == 10,
    )
    .await;
    assert_eq!(runs(&host.seqs()), vec![10], "{:?}", host.seqs());
    wait_health("buffer trimmed", &health, |h| h.buffer_len == 0).await;
    let stats = running.stop().await;
    assert!(stats.go_backs >= 1, "no go-back: {stats:?}");
    assert_eq!(stats.connects, 1, "resent within the session: {stats:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_host_is_left_after_the_link_timeout() {
    // The host takes the connection but never answers (half-open, or a host restarted
    // behind a serial line that waits for a Hello): the box must reconnect on its own.
    let host = MiniHost::start(Mode::NoAck).await;
    let (tx, source) = frame_channel(CameraKind::Ir, 64);
    let opts = RuntimeOptions {
        link_timeout: Duration::from_millis(600),
        health_period: Duration::from_millis(100),
        ..options()
    };
    let (spec, _health) = spec(
        &host.addr,
        vec![Box::new(source)],
        Box::new(NullProcessor),
        opts,
    );
    let started = std::time::Instant::now();
    let running = start(spec);
    push_frames(&tx, 0..3);
    tokio::time::sleep(Duration::from_millis(2_000)).await;
    let stats = running.stop().await;
    println!(
        "{} link timeouts, {} sessions in {:?} (link timeout 600 ms)",
        stats.link_timeouts,
        stats.connects,
        started.elapsed()
    );
    assert!(stats.link_timeouts >= 2, "{stats:?}");
    assert!(stats.connects >= 3, "{stats:?}");
    // The mini host's Welcome says it holds the 3 reports (it stored them), so the box
    // trimmed them on a reconnect: nothing was dropped on the way.
    assert_eq!(host.seqs().len(), 3);
    assert_eq!(stats.buffer_len, 0);
}
