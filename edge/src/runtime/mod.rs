//! The box's run loop: sources → bounded frame queue → processing → on-disk report buffer
//! → uplink, with `Health` every period.
//!
//! ```text
//!  capture thread per source ──push (drop oldest, counted)──► frame queue (bounded)
//!                                                                  │ pop
//!                              processing thread: FrameProcessor::process → FrameReport
//!                                                                  │ seq = next per device
//!                              ReportBuffer (on disk, bounded, survives a restart)
//!                                                                  │ notify
//!  uplink task: connect → edge_handshake → resend seq > Welcome.last_acked → stream;
//!               Acks trim the buffer; any link error → reconnect with back-off
//!  health task: Health every period → uplink (when connected) and a watch channel
//! ```
//!
//! Capture never waits for processing or the link: the queue drops its oldest frame when
//! full (preferring a frame of the same camera) and counts it in `Health.queue_dropped`. A
//! source that fails is retried with back-off and reported `Failed`; a source that delivers
//! nothing for `stall_timeout` (or has ended) is reported `Stalled`; neither stops the box.
//!
//! # Entry point for the simulator and tests
//!
//! [`run_box`] runs one virtual box on the caller's tokio runtime until `shutdown`
//! resolves:
//!
//! ```no_run
//! # async fn demo(key: protocol::session::BoxKeys, clock: protocol::time::SharedClock) -> Result<(), edge::runtime::RuntimeError> {
//! use edge::runtime::{run_box, BoxSpec, LinkTarget, NullProcessor, RuntimeOptions};
//! use edge::sources::channel::frame_channel;
//! use protocol::CameraKind;
//!
//! let (rgb_tx, rgb_source) = frame_channel(CameraKind::Rgb, 4);
//! let spec = BoxSpec {
//!     device: 3,
//!     key,
//!     link: LinkTarget::Tcp("127.0.0.1:7700".into()),
//!     rgb_calibration: None,
//!     ir_calibration: None,
//!     classes: vec!["worker".into()],
//!     sources: vec![Box::new(rgb_source)],
//!     processor: Box::new(NullProcessor), // or Box::new(edge::pipeline::Pipeline::new(..))
//!     clock,
//!     options: RuntimeOptions::default(),
//!     health_out: None,
//! };
//! let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
//! let running = tokio::spawn(run_box(spec, async { let _ = stop_rx.await; }));
//! // ... rgb_tx.push(frame) for every rendered frame ...
//! # drop(rgb_tx);
//! let _ = stop_tx.send(());
//! let stats = running.await.expect("box task")?;
//! println!("{} reports made, last acked {}", stats.reports_made, stats.last_acked_seq);
//! # Ok(()) }
//! ```
//!
//! All timestamps come from `spec.clock` (the simulator passes a scaled or offset clock);
//! periods (health, back-off, stall timeout) are real time.

pub mod buffer;
pub mod queue;
mod uplink;

use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use protocol::link::{Link, LinkError};
use protocol::time::SharedClock;
use protocol::{
    CameraCalibration, CameraKind, DeviceId, FrameReport, Health, HeatSpot, MaskStats,
    SourceHealth, SourceState,
};
use tokio::sync::{watch, Notify};

use crate::frame::Frame;
use crate::sources::{FrameSource, SourceStats};
use buffer::{BufferError, ReportBuffer};
use queue::{DropOldestQueue, Pop};

/// Errors that stop [`run_box`] before it starts (everything later is retried, counted and
/// reported in `Health` instead).
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The on-disk report buffer could not be opened.
    #[error(transparent)]
    Buffer(#[from] BufferError),
    /// A runtime thread could not be started.
    #[error("cannot start thread {name}: {source}")]
    Thread {
        /// The thread's name.
        name: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Why a frame gave no report.
#[derive(Debug, thiserror::Error)]
#[error("processing failed: {reason}")]
pub struct ProcessError {
    /// What went wrong.
    pub reason: String,
}

/// What one frame's processing found (the report minus seq, camera and time).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReportContent {
    /// Detections, quantised for the wire.
    pub detections: Vec<protocol::Detection>,
    /// Heat spots, quantised for the wire.
    pub heat_spots: Vec<HeatSpot>,
    /// GVI/SOI mask statistics.
    pub mask: MaskStats,
    /// One appearance descriptor per detection (empty: none computed).
    pub appearance: Vec<protocol::Appearance>,
}

/// Turns frames into report content: the vision pipeline, or a stand-in in tests.
pub trait FrameProcessor: Send {
    /// Processes one frame.
    fn process(&mut self, frame: &Frame) -> Result<ReportContent, ProcessError>;
}

/// A processor that finds nothing (every frame gives an empty report): for tests and for a
/// box without a model that still reports it is alive.
#[derive(Debug, Clone, Copy, Default)]
pub struct NullProcessor;

impl FrameProcessor for NullProcessor {
    fn process(&mut self, _frame: &Frame) -> Result<ReportContent, ProcessError> {
        Ok(ReportContent::default())
    }
}

impl<F> FrameProcessor for F
where
    F: FnMut(&Frame) -> Result<ReportContent, ProcessError> + Send,
{
    fn process(&mut self, frame: &Frame) -> Result<ReportContent, ProcessError> {
        self(frame)
    }
}

/// The vision pipeline as the box's processor: its detections, heat spots and mask
/// statistics go into the report as they are.
impl FrameProcessor for crate::pipeline::Pipeline {
    fn process(&mut self, frame: &Frame) -> Result<ReportContent, ProcessError> {
        let content =
            crate::pipeline::Pipeline::process(self, frame).map_err(|e| ProcessError {
                reason: e.to_string(),
            })?;
        Ok(ReportContent {
            detections: content.detections,
            heat_spots: content.heat_spots,
            mask: content.mask,
            appearance: content.appearance,
        })
    }
}

/// A boxed future that opens a link (see [`LinkTarget::Custom`]).
pub type LinkFuture = Pin<Box<dyn Future<Output = Result<Link, LinkError>> + Send>>;

/// Where the uplink connects.
#[derive(Clone)]
pub enum LinkTarget {
    /// TCP `host:port`.
    Tcp(String),
    /// A serial port (8N1).
    Serial {
        /// Device path, e.g. `/dev/ttyUSB0` or a pty.
        path: String,
        /// Baud rate.
        baud: u32,
    },
    /// Any way of opening a link, called again for each reconnect (a pty pair, a relay).
    Custom(Arc<dyn Fn() -> LinkFuture + Send + Sync>),
}

impl std::fmt::Debug for LinkTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinkTarget::Tcp(addr) => write!(f, "tcp:{addr}"),
            LinkTarget::Serial { path, baud } => write!(f, "serial:{path}@{baud}"),
            LinkTarget::Custom(_) => write!(f, "custom"),
        }
    }
}

/// Sizes and periods of the run loop.
#[derive(Debug, Clone)]
pub struct RuntimeOptions {
    /// Frames waiting between capture and processing (all cameras together).
    pub queue_capacity: usize,
    /// Directory of the on-disk report buffer; `None` keeps reports in memory only.
    pub buffer_dir: Option<PathBuf>,
    /// Reports kept until acked.
    pub buffer_capacity: usize,
    /// Period of `Health`.
    pub health_period: Duration,
    /// A source silent for this long is `Stalled`.
    pub stall_timeout: Duration,
    /// First reconnect (and source retry) back-off; doubles up to `max_backoff`.
    pub min_backoff: Duration,
    /// Largest back-off.
    pub max_backoff: Duration,
    /// Limit for connecting plus the handshake.
    pub connect_timeout: Duration,
    /// A session that has received nothing authentic from the host for this long is dead
    /// (half-open TCP, a restarted host on a serial line): reconnect. The host answers every
    /// Health with an Ack, so this must be a few health periods.
    pub link_timeout: Duration,
    /// When the host's ack has not moved for this long while sent reports wait above it,
    /// resend from the ack (a report lost on the link); doubles while nothing moves.
    pub resend_after: Duration,
    /// Called with every report once its append to the store has returned (the moment it
    /// counts as made): the simulator's and the crash tests' record of what the box made,
    /// kept outside the store.
    pub on_made: Option<MadeHook>,
    /// The box's key file, read again before every handshake (a rotated key is picked up
    /// on the next connection, without a restart); `None` keeps `BoxSpec::key`.
    pub key_file: Option<PathBuf>,
    /// The simulator's key log (its wire tap reads sealed frames); never set by `edge run`.
    pub key_log: Option<protocol::session::KeyLog>,
    /// Privacy masks, applied to every frame as it leaves its source (before the queue and
    /// anything else); a frame the mask cannot be applied to is dropped, never passed on.
    pub privacy: PrivacyMasks,
    /// Counted up by the processing thread on every pass of its loop (a frame or a 100 ms
    /// wait): a service watchdog pings only while it moves, so a processing thread that died
    /// or hangs in the detector gets the box restarted.
    pub heartbeat: Option<Arc<AtomicU64>>,
    /// The evidence pass over the design elements the host sends (`None`: off; the host's
    /// regions are then ignored).
    pub evidence: Option<EvidenceOptions>,
}

/// What the evidence pass needs besides the host's regions: its settings and the RGB
/// camera's raw lens (frames are sampled through it; regions are in the announced image).
#[derive(Debug, Clone, PartialEq)]
pub struct EvidenceOptions {
    pub config: crate::progress::EvidenceConfig,
    /// The raw RGB camera (with distortion) the frames come through.
    pub raw_rgb: CameraCalibration,
}

/// The evidence pass's state shared by the uplink (regions in, evidence out) and the
/// processing thread (the passes).
#[derive(Debug, Default)]
struct EvidenceShared {
    /// Regions received and not yet taken by the processing thread.
    pending: Option<protocol::ElementRegions>,
    /// Evidence made and not yet sent (newest kept; older passes dropped first).
    outbox: std::collections::VecDeque<protocol::ElementEvidence>,
    /// Passes made and sent, for the box's stats.
    passes: u64,
}

/// Evidence passes waiting for a connection beyond this are dropped oldest first (each is a
/// state: the newest says everything).
const EVIDENCE_OUTBOX: usize = 4;

/// The privacy mask of each camera (`None`: nothing masked).
#[derive(Debug, Clone, Default)]
pub struct PrivacyMasks {
    /// The RGB camera's mask.
    pub rgb: Option<crate::privacy::PrivacyMask>,
    /// The IR camera's mask.
    pub ir: Option<crate::privacy::PrivacyMask>,
}

impl PrivacyMasks {
    /// The mask of `camera`.
    pub fn of(&self, camera: CameraKind) -> Option<&crate::privacy::PrivacyMask> {
        match camera {
            CameraKind::Rgb => self.rgb.as_ref(),
            CameraKind::Ir => self.ir.as_ref(),
        }
    }
}

/// A callback for every report made (see [`RuntimeOptions::on_made`]).
#[derive(Clone)]
pub struct MadeHook(pub Arc<dyn Fn(&FrameReport) + Send + Sync>);

impl std::fmt::Debug for MadeHook {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("MadeHook")
    }
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        Self {
            queue_capacity: 4,
            buffer_dir: None,
            buffer_capacity: 20_000,
            health_period: Duration::from_secs(1),
            stall_timeout: Duration::from_secs(3),
            min_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(10),
            connect_timeout: Duration::from_secs(5),
            link_timeout: Duration::from_secs(5),
            resend_after: Duration::from_secs(2),
            on_made: None,
            key_file: None,
            key_log: None,
            privacy: PrivacyMasks::default(),
            heartbeat: None,
            evidence: None,
        }
    }
}

impl RuntimeOptions {
    /// The options a site file's `[devices.edge]` table gives.
    pub fn from_settings(settings: &site::edge::EdgeSettings) -> Self {
        Self {
            queue_capacity: settings.queue_capacity,
            buffer_dir: settings.buffer_dir.clone(),
            buffer_capacity: settings.buffer_capacity,
            health_period: Duration::from_millis(settings.health_period_ms.max(10)),
            stall_timeout: Duration::from_millis(settings.stall_timeout_ms.max(10)),
            max_backoff: Duration::from_millis(settings.max_backoff_ms.max(10)),
            ..Self::default()
        }
    }
}

/// Everything one box needs to run.
pub struct BoxSpec {
    /// The box's device id.
    pub device: DeviceId,
    /// Its own key and the host's public key (its key file).
    pub key: protocol::session::BoxKeys,
    /// Where the host is.
    pub link: LinkTarget,
    /// RGB camera calibration sent in `Hello` (`None`: zeros, camera absent).
    pub rgb_calibration: Option<CameraCalibration>,
    /// IR camera calibration sent in `Hello`.
    pub ir_calibration: Option<CameraCalibration>,
    /// Site class names indexed by `Detection::class`.
    pub classes: Vec<String>,
    /// The frame sources (at most one per camera kind is expected).
    pub sources: Vec<Box<dyn FrameSource>>,
    /// Frames → report content.
    pub processor: Box<dyn FrameProcessor>,
    /// The box clock for every timestamp.
    pub clock: SharedClock,
    /// Sizes and periods.
    pub options: RuntimeOptions,
    /// Receives every `Health` the box makes (also while the link is down).
    pub health_out: Option<watch::Sender<Health>>,
}

/// What a box did, returned when it stops.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxStats {
    /// Reports made (assigned a seq).
    pub reports_made: u64,
    /// Report messages sent (resends included).
    pub reports_sent: u64,
    /// Highest seq the host acked or the buffer dropped (0: none).
    pub last_acked_seq: u64,
    /// Reports still waiting for an ack.
    pub buffer_len: usize,
    /// Reports lost to a full buffer.
    pub buffer_overflowed: u64,
    /// Unacked reports lost because the disk was full (oldest segments deleted).
    pub buffer_disk_full_dropped: u64,
    /// Bad records skipped when the buffer was opened (bit rot, old format).
    pub buffer_corrupt_records: u64,
    /// Failed storage operations (appends, fsyncs, floor writes, deletions).
    pub buffer_storage_errors: u64,
    /// Torn segment tails cut when the buffer was opened.
    pub buffer_recovered_torn: u64,
    /// Every seq below this that the host does not hold will never be sent.
    pub buffer_lowest_pending: u64,
    /// Frames dropped by the frame queue.
    pub queue_dropped: u64,
    /// Frames whose processing failed.
    pub process_failures: u64,
    /// Sessions established.
    pub connects: u64,
    /// Connection attempts or sessions that ended in an error.
    pub link_errors: u64,
    /// Sessions ended because the host was silent for `link_timeout`.
    pub link_timeouts: u64,
    /// Times the uplink resent from the host's ack because it had stopped moving.
    pub go_backs: u64,
    /// The last health made.
    pub last_health: Health,
}

/// Per-source bookkeeping shared between its capture thread and the health task.
#[derive(Debug)]
struct SourceMonitor {
    camera: CameraKind,
    name: String,
    source_stats: SourceStats,
    /// Errors the runtime saw from `next_frame`/`reopen`.
    runtime_failures: u64,
    /// Frames dropped because the privacy mask could not be applied (counted as dropped).
    privacy_dropped: u64,
    /// Backing off after an error.
    failing: bool,
    ended: bool,
    last_frame_at: Option<Instant>,
    started_at: Instant,
    frames_at_last_health: u64,
    /// State in the previous health, to log changes once.
    last_state: SourceState,
}

/// State shared by the threads and tasks of one box.
struct Shared {
    device: DeviceId,
    clock: SharedClock,
    options: RuntimeOptions,
    started_us: u64,
    stop: AtomicBool,
    queue: DropOldestQueue<Frame>,
    buffer: Mutex<ReportBuffer>,
    report_ready: Notify,
    sources: Vec<Mutex<SourceMonitor>>,
    processed: AtomicU64,
    process_failures: AtomicU64,
    /// Pushes that did not reach the disk (logged sparsely).
    store_failures: AtomicU64,
    reports_sent: AtomicU64,
    connects: AtomicU64,
    link_errors: AtomicU64,
    /// Sessions ended because the host was silent for `link_timeout`.
    link_timeouts: AtomicU64,
    /// Times the uplink went back to the host's ack to resend a gap.
    go_backs: AtomicU64,
    last_ack_times_us: Mutex<Option<(u64, u64)>>,
    rates: Mutex<RateState>,
    evidence: Mutex<EvidenceShared>,
    /// The announced RGB calibration (the image the host's regions are in).
    rgb_announced: Option<CameraCalibration>,
}

impl Shared {
    /// Regions from the host, kept for the processing thread (RGB only, when the pass is on).
    fn regions_received(&self, regions: protocol::ElementRegions) {
        if self.options.evidence.is_some() && regions.camera == CameraKind::Rgb {
            lock(&self.evidence).pending = Some(regions);
        }
    }

    /// Evidence waiting to be sent, oldest first.
    fn take_evidence(&self) -> Vec<protocol::ElementEvidence> {
        lock(&self.evidence).outbox.drain(..).collect()
    }
}

#[derive(Debug, Default)]
struct RateState {
    last_time_us: u64,
    processed: u64,
    sent: u64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panicked thread leaves counters behind, which are still meaningful.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// Sleeps up to `d`, waking early on stop; false if stopped.
    fn sleep_unless_stopped(&self, d: Duration) -> bool {
        let deadline = Instant::now() + d;
        while Instant::now() < deadline {
            if self.stopped() {
                return false;
            }
            std::thread::sleep((deadline - Instant::now()).min(Duration::from_millis(20)));
        }
        !self.stopped()
    }

    fn health(&self) -> Health {
        let now_us = self.clock.now_us();
        let mut rates = lock(&self.rates);
        let dt_s = if rates.last_time_us == 0 {
            now_us.saturating_sub(self.started_us) as f64 / 1e6
        } else {
            now_us.saturating_sub(rates.last_time_us) as f64 / 1e6
        };
        let per_s = |delta: u64| {
            if dt_s > 0.0 {
                ((delta as f64 / dt_s) * 100.0).round() as u32
            } else {
                0
            }
        };
        let mut sources = Vec::new();
        let mut stage_fps_centi = Vec::new();
        for camera in [CameraKind::Rgb, CameraKind::Ir] {
            let mut found = false;
            for m in &self.sources {
                let mut m = lock(m);
                if m.camera != camera {
                    continue;
                }
                found = true;
                let since = m.last_frame_at.unwrap_or(m.started_at).elapsed();
                let state = if m.failing {
                    SourceState::Failed
                } else if m.ended || since > self.options.stall_timeout {
                    SourceState::Stalled
                } else {
                    SourceState::Running
                };
                if state != m.last_state {
                    tracing::warn!(device = self.device, source = %m.name, from = ?m.last_state, to = ?state, "source state changed");
                    m.last_state = state;
                }
                let fps = per_s(
                    m.source_stats
                        .frames
                        .saturating_sub(m.frames_at_last_health),
                );
                m.frames_at_last_health = m.source_stats.frames;
                let stage = match camera {
                    CameraKind::Rgb => "capture_rgb",
                    CameraKind::Ir => "capture_ir",
                };
                stage_fps_centi.push((stage.to_string(), fps));
                sources.push(SourceHealth {
                    camera,
                    state,
                    fps_centi: fps,
                    frames_total: m.source_stats.frames,
                    frames_dropped: m.source_stats.dropped + m.privacy_dropped,
                    failures: m.source_stats.failures + m.runtime_failures,
                });
            }
            if !found {
                sources.push(SourceHealth {
                    camera,
                    state: SourceState::Absent,
                    fps_centi: 0,
                    frames_total: 0,
                    frames_dropped: 0,
                    failures: 0,
                });
            }
        }
        let processed = self.processed.load(Ordering::Relaxed);
        let sent = self.reports_sent.load(Ordering::Relaxed);
        stage_fps_centi.push((
            "process".to_string(),
            per_s(processed.saturating_sub(rates.processed)),
        ));
        stage_fps_centi.push(("uplink".to_string(), per_s(sent.saturating_sub(rates.sent))));
        *rates = RateState {
            last_time_us: now_us,
            processed,
            sent,
        };
        drop(rates);
        let (buffer_len, buffer_capacity, buffer_overflowed) = {
            let b = lock(&self.buffer);
            (b.len() as u32, b.capacity() as u32, b.overflowed())
        };
        Health {
            time_us: now_us,
            uptime_s: (now_us.saturating_sub(self.started_us) / 1_000_000) as u32,
            sources,
            stage_fps_centi,
            queue_depth: self.queue.len() as u32,
            queue_dropped: self.queue.dropped(),
            buffer_len,
            buffer_capacity,
            buffer_overflowed,
            board_temp_centi_c: None,
            last_ack_times_us: *lock(&self.last_ack_times_us),
        }
    }
}

/// Runs one box until `shutdown` resolves; see the module docs. Only a buffer directory that
/// cannot be opened (or threads that cannot start) is an error: dead cameras and links are
/// retried and reported.
pub async fn run_box(
    spec: BoxSpec,
    shutdown: impl Future<Output = ()>,
) -> Result<BoxStats, RuntimeError> {
    let BoxSpec {
        device,
        key,
        link,
        rgb_calibration,
        ir_calibration,
        classes,
        sources,
        processor,
        clock,
        options,
        health_out,
    } = spec;
    let buffer = match &options.buffer_dir {
        Some(dir) => ReportBuffer::open(dir, options.buffer_capacity)?,
        None => ReportBuffer::in_memory(options.buffer_capacity),
    };
    if buffer.recovered_torn() > 0 {
        tracing::warn!(
            device,
            torn = buffer.recovered_torn(),
            "report buffer had torn records; cut"
        );
    }
    let reports_at_start = buffer.next_seq();
    let started_at = Instant::now();
    let shared = Arc::new(Shared {
        device,
        started_us: clock.now_us(),
        clock: clock.clone(),
        stop: AtomicBool::new(false),
        queue: DropOldestQueue::new(options.queue_capacity),
        buffer: Mutex::new(buffer),
        report_ready: Notify::new(),
        sources: sources
            .iter()
            .map(|s| {
                Mutex::new(SourceMonitor {
                    camera: s.camera(),
                    name: s.name(),
                    source_stats: s.stats(),
                    runtime_failures: 0,
                    privacy_dropped: 0,
                    failing: false,
                    ended: false,
                    last_frame_at: None,
                    started_at,
                    frames_at_last_health: 0,
                    last_state: SourceState::Running,
                })
            })
            .collect(),
        processed: AtomicU64::new(0),
        process_failures: AtomicU64::new(0),
        store_failures: AtomicU64::new(0),
        reports_sent: AtomicU64::new(0),
        connects: AtomicU64::new(0),
        link_errors: AtomicU64::new(0),
        link_timeouts: AtomicU64::new(0),
        go_backs: AtomicU64::new(0),
        last_ack_times_us: Mutex::new(None),
        rates: Mutex::new(RateState::default()),
        evidence: Mutex::new(EvidenceShared::default()),
        rgb_announced: rgb_calibration.clone(),
        options,
    });

    for (index, source) in sources.into_iter().enumerate() {
        let name = format!("capture-{}-{:?}", device, source.camera()).to_lowercase();
        let shared = shared.clone();
        // Capture threads are detached: one blocked in a hung device ends when it returns.
        std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || capture_loop(&shared, index, source))
            .map_err(|source| RuntimeError::Thread { name, source })?;
    }
    let processing = {
        let name = format!("process-{device}");
        let shared = shared.clone();
        std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || process_loop(&shared, processor))
            .map_err(|source| RuntimeError::Thread { name, source })?
    };

    let (stop_tx, stop_rx) = watch::channel(false);
    let (health_tx, health_rx) = watch::channel::<Option<Health>>(None);
    let hello_parts = uplink::HelloParts {
        rgb: rgb_calibration.unwrap_or_else(absent_calibration),
        ir: ir_calibration.unwrap_or_else(absent_calibration),
        classes,
    };
    let uplink_task = tokio::spawn(uplink::run(
        shared.clone(),
        key,
        link,
        hello_parts,
        health_rx,
        stop_rx.clone(),
    ));
    let health_task = {
        let shared = shared.clone();
        let mut stop_rx = stop_rx.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(shared.options.health_period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            tick.tick().await;
            let mut last = shared.health();
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    _ = stop_rx.changed() => break,
                }
                last = shared.health();
                // No buffer sync here: the buffer's storage thread fsyncs every sync interval.
                tracing::debug!(device = shared.device, ?last, "health");
                if let Some(out) = &health_out {
                    out.send_replace(last.clone());
                }
                health_tx.send_replace(Some(last.clone()));
            }
            last
        })
    };

    shutdown.await;
    tracing::info!(device, "box shutting down");
    shared.stop.store(true, Ordering::Relaxed);
    shared.queue.close();
    let _ = stop_tx.send(true);
    let _ = uplink_task.await;
    let last_health = match health_task.await {
        Ok(h) => h,
        Err(_) => shared.health(),
    };
    // The processing thread ends at its next queue poll (the queue is closed).
    let joined = tokio::task::spawn_blocking(move || processing.join()).await;
    if !matches!(joined, Ok(Ok(()))) {
        tracing::error!(device, "processing thread panicked");
    }
    // The last fsync waits on the storage thread: off the async workers.
    let synced = {
        let shared = shared.clone();
        tokio::task::spawn_blocking(move || lock(&shared.buffer).sync()).await
    };
    if let Ok(Err(e)) = synced {
        tracing::warn!(device, error = %e, "report buffer sync failed");
    }
    let b = lock(&shared.buffer);
    Ok(BoxStats {
        reports_made: b.next_seq().saturating_sub(reports_at_start),
        reports_sent: shared.reports_sent.load(Ordering::Relaxed),
        last_acked_seq: b.floor(),
        buffer_len: b.len(),
        buffer_overflowed: b.overflowed(),
        buffer_disk_full_dropped: b.disk_full_dropped(),
        buffer_corrupt_records: b.corrupt_records(),
        buffer_storage_errors: b.storage_errors(),
        buffer_recovered_torn: b.recovered_torn(),
        buffer_lowest_pending: b.lowest_pending(),
        queue_dropped: shared.queue.dropped(),
        process_failures: shared.process_failures.load(Ordering::Relaxed),
        connects: shared.connects.load(Ordering::Relaxed),
        link_errors: shared.link_errors.load(Ordering::Relaxed),
        link_timeouts: shared.link_timeouts.load(Ordering::Relaxed),
        go_backs: shared.go_backs.load(Ordering::Relaxed),
        last_health,
    })
}

/// Calibration of a camera the box does not have (all zeros).
fn absent_calibration() -> CameraCalibration {
    CameraCalibration {
        width: 0,
        height: 0,
        fx: 0.0,
        fy: 0.0,
        cx: 0.0,
        cy: 0.0,
        distortion: [0.0; 5],
        site_from_camera: None,
    }
}

fn capture_loop(shared: &Shared, index: usize, mut source: Box<dyn FrameSource>) {
    let camera = source.camera();
    let name = source.name();
    let mut backoff = shared.options.min_backoff;
    while !shared.stopped() {
        let result = source.next_frame();
        let stats = source.stats();
        {
            let mut m = lock(&shared.sources[index]);
            m.source_stats = stats;
            match &result {
                Ok(Some(_)) => {
                    m.failing = false;
                    m.last_frame_at = Some(Instant::now());
                }
                Ok(None) => m.ended = true,
                Err(_) => {
                    m.failing = true;
                    m.runtime_failures += 1;
                }
            }
        }
        match result {
            Ok(Some(mut frame)) => {
                backoff = shared.options.min_backoff;
                if let Some(mask) = shared.options.privacy.of(camera) {
                    if let Err(e) = mask.apply(&mut frame.data) {
                        // Never pass on a frame whose private area could not be blanked.
                        tracing::warn!(device = shared.device, source = %name, error = %e, "privacy mask not applicable: frame dropped");
                        lock(&shared.sources[index]).privacy_dropped += 1;
                        continue;
                    }
                }
                // Capture never blocks: a full queue drops its oldest frame of this camera.
                shared.queue.push_replacing(frame, |f| f.camera == camera);
            }
            Ok(None) => {
                tracing::warn!(device = shared.device, source = %name, "source ended");
                return;
            }
            Err(e) => {
                tracing::warn!(device = shared.device, source = %name, error = %e, retry_in = ?backoff, "source failed");
                if !shared.sleep_unless_stopped(backoff) {
                    return;
                }
                backoff = (backoff * 2).min(shared.options.max_backoff);
                if let Err(e) = source.reopen() {
                    lock(&shared.sources[index]).runtime_failures += 1;
                    tracing::warn!(device = shared.device, source = %name, error = %e, "reopen failed");
                }
            }
        }
    }
}

/// The evidence pass of the processing thread: takes new regions, measures a due RGB frame
/// with its detections, queues the evidence for the uplink.
fn evidence_step(
    shared: &Shared,
    state: &mut Option<crate::progress::CameraEvidence>,
    frame: &Frame,
    detections: &[protocol::Detection],
) {
    let Some(opts) = &shared.options.evidence else {
        return;
    };
    let pending = lock(&shared.evidence).pending.take();
    // The host sends the regions after every handshake: the same regions again (a link drop,
    // a host restart) keep the background learnt at commissioning — relearning it now would
    // take everything built since for background.
    let same = |r: &protocol::ElementRegions| {
        state.as_ref().is_some_and(|s| {
            let (mut a, mut b) = (s.regions().clone(), r.clone());
            a.time_us = 0;
            b.time_us = 0;
            a == b
        })
    };
    if let Some(regions) = pending.filter(|r| !same(r)) {
        let announced = shared.rgb_announced.as_ref().unwrap_or(&opts.raw_rgb);
        match crate::progress::CameraEvidence::new(
            regions,
            announced,
            &opts.raw_rgb,
            opts.config.clone(),
        ) {
            Ok(s) => {
                tracing::info!(
                    device = shared.device,
                    elements = s.regions().elements.len(),
                    cells = s.cell_count(),
                    "element regions from the host: evidence pass on"
                );
                *state = Some(s);
            }
            Err(e) => {
                tracing::warn!(device = shared.device, error = %e, "element regions not usable")
            }
        }
    }
    let (Some(s), crate::frame::FrameData::Rgb(img)) = (state.as_mut(), &frame.data) else {
        return;
    };
    if frame.camera != CameraKind::Rgb || !s.due(frame.capture_time_us) {
        return;
    }
    if let Some(ev) = s.pass(img, detections, frame.capture_time_us) {
        let mut e = lock(&shared.evidence);
        e.outbox.push_back(ev);
        while e.outbox.len() > EVIDENCE_OUTBOX {
            e.outbox.pop_front();
        }
        e.passes += 1;
        drop(e);
        shared.report_ready.notify_one();
    }
}

fn process_loop(shared: &Shared, mut processor: Box<dyn FrameProcessor>) {
    let mut evidence: Option<crate::progress::CameraEvidence> = None;
    loop {
        if let Some(beat) = &shared.options.heartbeat {
            beat.fetch_add(1, Ordering::Relaxed);
        }
        let frame = match shared.queue.pop_timeout(Duration::from_millis(100)) {
            Pop::Item(frame) => frame,
            Pop::Timeout => continue,
            Pop::Closed => return,
        };
        match processor.process(&frame) {
            Ok(content) => {
                shared.processed.fetch_add(1, Ordering::Relaxed);
                evidence_step(shared, &mut evidence, &frame, &content.detections);
                let hook = shared.options.on_made.as_ref();
                let mut made_report = None;
                let made = lock(&shared.buffer).push_with(|seq| {
                    let report = FrameReport {
                        seq,
                        camera: frame.camera,
                        capture_time_us: frame.capture_time_us,
                        detections: content.detections,
                        heat_spots: content.heat_spots,
                        mask: content.mask,
                        site_from_rig: frame.site_from_rig,
                        appearance: content.appearance,
                    };
                    if hook.is_some() {
                        made_report = Some(report.clone());
                    }
                    report
                });
                match made {
                    Ok(_) => {
                        if let (Some(MadeHook(f)), Some(r)) = (hook, &made_report) {
                            f(r);
                        }
                        shared.report_ready.notify_one()
                    }
                    Err(e) => {
                        // A report held in memory only (disk failed or full) is still sent.
                        if e.held_seq().is_some() {
                            shared.report_ready.notify_one();
                        }
                        let n = shared.store_failures.fetch_add(1, Ordering::Relaxed);
                        if n < 10 || n.is_power_of_two() {
                            tracing::error!(device = shared.device, error = %e, failures = n + 1, "cannot store report on disk");
                        }
                    }
                }
            }
            Err(e) => {
                let n = shared.process_failures.fetch_add(1, Ordering::Relaxed);
                if n < 10 || n.is_power_of_two() {
                    tracing::warn!(device = shared.device, error = %e, failures = n + 1, "frame not processed");
                }
            }
        }
    }
}
