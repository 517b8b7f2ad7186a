//! Runs a scenario end to end: a real host (`host::Host`) on 127.0.0.1, one real edge
//! runtime (`edge::runtime::run_box`) per box running the real `edge::pipeline::Pipeline`
//! on rendered frames, real links through fault-injecting relays (TCP or pty pairs), box
//! reboots and clock jumps, camera faults, and scoring of the host's snapshots against the
//! world's truth. Time is one `ScaledClock` shared by everything (`speed` × real time); each
//! box reads it through its own drifting [`BoxClock`], and each camera captures on its own
//! free-running [`crate::schedule::CameraSchedule`].

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use edge::frame::{Frame, FrameData};
use edge::pipeline::{Pipeline, PipelineConfig};
use edge::runtime::{run_box, BoxStats, LinkTarget, ProcessError, ReportContent, RuntimeOptions};
use edge::sources::channel::{frame_channel, FrameSender};
use protocol::link::Link;
use protocol::time::{ScaledClock, SharedClock};
use protocol::{CameraCalibration, CameraKind};

use crate::gt_detector::{DetectorImage, GroundTruthDetector};
use crate::relay::{LinkFaults, LinkStats, Relay};
use crate::render::{apply_glare, Renderer, View};
use crate::report::{error_pct, BoxReport, MotClassReport, Report};
use crate::rig::{build_rigs, BoxRig};
use crate::scenario::{CameraName, DetectorKind, FaultSpec, LinkKind, Scenario};
use crate::schedule::BoxClock;
use crate::score::{AlertObs, HeatObs, HostObs, OverTempTruth, Scorer, TrackObs, TruthObs};
use crate::sitegen::{box_keys, host_key, registry, site_classes, site_config, LinkAddr};
use crate::truth::{visible_fraction, TruthDetector};
use crate::world::{ActorKind, World};

/// Errors that stop a run.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The tokio runtime could not be built.
    #[error("cannot start the async runtime: {source}")]
    Runtime {
        #[source]
        source: std::io::Error,
    },
    /// A socket could not be bound.
    #[error("cannot bind {what}: {source}")]
    Bind {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// A relay could not be started.
    #[error(transparent)]
    Relay(#[from] crate::relay::RelayError),
    /// The generated site config did not load.
    #[error(transparent)]
    Site(#[from] crate::sitegen::SiteGenError),
    /// The design model or its build schedule is not usable.
    #[error(transparent)]
    Construction(#[from] crate::construction::ConstructionError),
    /// The host could not start.
    #[error("host: {source}")]
    Host {
        #[source]
        source: host::HostError,
    },
    /// The ONNX detector could not be built (missing runtime or model).
    #[error("ONNX detector for box {device}: {source}")]
    Detector {
        device: u16,
        #[source]
        source: edge::detect::DetectError,
    },
    /// The RGB undistortion stage could not be built.
    #[error("undistortion stage for box {device}: {message}")]
    Stage { device: u16, message: String },
    /// A scratch directory could not be created.
    #[error("cannot create scratch directory {path}: {source}")]
    Scratch {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The MOTChallenge files could not be written.
    #[error("cannot write the MOT files to {path}: {source}")]
    MotOut {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A thread could not be started.
    #[error("cannot start thread {name}: {source}")]
    Thread {
        name: String,
        #[source]
        source: std::io::Error,
    },
}

/// How to run a scenario.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Overrides the scenario's speed (live uses 1.0).
    pub speed: Option<f64>,
    /// Overrides the scenario's duration, simulated seconds.
    pub duration_s: Option<f64>,
    /// Run until this flag is set instead of until the duration (live mode).
    pub until: Option<Arc<AtomicBool>>,
    /// Serve the host's dashboard on this address.
    pub http: Option<std::net::SocketAddr>,
    /// Print positions and CO2 once per wall second.
    pub print_live: bool,
    /// Every rendered frame is also sent here (record mode), bounded; full = dropped+counted.
    pub frame_tap: Option<std::sync::mpsc::SyncSender<(u16, Frame)>>,
    /// Every message crossing a box's link (both ways, as the relay decodes it) is also
    /// sent here (record mode), bounded; full = dropped and counted in the link stats.
    pub message_tap: Option<crate::relay::MessageTap>,
    /// Scratch directory for on-box buffers (default: a fresh folder under the temp dir).
    pub scratch_dir: Option<PathBuf>,
    /// Write the scored truth and host tracks here as MOTChallenge files, per class
    /// (`gt_<class>.txt`, `hyp_<class>.txt`, see `Scorer::write_mot`).
    pub mot_out: Option<PathBuf>,
}

/// What a run produced.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// The scores.
    pub report: Report,
    /// The host's last snapshot.
    pub final_snapshot: host::HostSnapshot,
    /// The generated site file.
    pub site_toml: String,
    /// Frames the frame tap had no room for (not recorded).
    pub frames_tap_dropped: u64,
    /// Messages handed to the message tap.
    pub messages_tapped: u64,
    /// Messages the message tap had no room for (not recorded).
    pub messages_tap_dropped: u64,
}

/// Shared run state visible to producers and supervisors.
struct Shared {
    clock: SharedClock,
    start_us: u64,
    speed: f64,
    stop_frames: AtomicBool,
    stop_boxes: AtomicBool,
    frames_rendered: AtomicU64,
    frames_skipped: AtomicU64,
    tap_dropped: AtomicU64,
}

impl Shared {
    fn now_s(&self) -> f64 {
        (self.clock.now_us() as f64 - self.start_us as f64) / 1e6
    }
}

/// The host as the simulator runs it; `None` while a `host_restart` fault has it down.
/// Every user takes the current one each time, so a restart (a new host on the same files)
/// is seen by the serial lines, the scorer and the drain alike.
#[derive(Default)]
struct HostSlot {
    current: Mutex<Option<(host::Host, host::HostHandle)>>,
    /// Clock jumps per device detected by hosts that have since died (a restarted host
    /// counts from zero; the report counts every detection).
    jumps_of_dead_hosts: Mutex<BTreeMap<u16, u64>>,
}

impl HostSlot {
    fn get(&self) -> Option<(host::Host, host::HostHandle)> {
        self.current
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    fn set(
        &self,
        h: Option<(host::Host, host::HostHandle)>,
    ) -> Option<(host::Host, host::HostHandle)> {
        std::mem::replace(
            &mut *self.current.lock().unwrap_or_else(|p| p.into_inner()),
            h,
        )
    }

    /// Takes the host down, keeping what it detected that the report counts.
    /// Stops the current host: a clean shutdown, or with `crash` one without its last store
    /// write.
    fn kill(&self, crash: bool) {
        if let Some((_, old)) = self.set(None) {
            let snap = old.snapshot();
            let mut jumps = self
                .jumps_of_dead_hosts
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            for d in &snap.devices {
                *jumps.entry(d.device).or_default() += d.clock_jumps;
            }
            if crash {
                old.crash();
            } else {
                old.shutdown();
            }
        }
    }

    fn jumps_of_dead_hosts(&self, device: u16) -> u64 {
        self.jumps_of_dead_hosts
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&device)
            .copied()
            .unwrap_or(0)
    }

    /// A snapshot of the current host; an empty one (no tracks, no devices) while it is down.
    fn snapshot(&self, clock: &SharedClock) -> host::HostSnapshot {
        self.snapshot_or_down(clock).0
    }

    /// [`HostSlot::snapshot`], and whether no host was serving (read under one lock, so a
    /// host set up in between cannot give a "down" sample with tracks).
    fn snapshot_or_down(&self, clock: &SharedClock) -> (host::HostSnapshot, bool) {
        match self.get() {
            Some((_, handle)) => (handle.snapshot(), false),
            None => (
                host::HostSnapshot {
                    time_us: clock.now_us(),
                    ..Default::default()
                },
                true,
            ),
        }
    }
}

/// Control of one virtual box.
struct BoxCtl {
    rig: BoxRig,
    senders: Mutex<Option<(FrameSender, FrameSender)>>,
    clock: Arc<BoxClock>,
    relay: Relay,
    lifetimes: Mutex<Vec<BoxStats>>,
    untagged: AtomicU64,
    /// Every report the box made (its append to the store returned): seq → digest of its
    /// bytes, across reboots. The ruler for `reports_lost`: made minus held by the host.
    made: Mutex<BTreeMap<u64, u64>>,
    /// True instant (simulated s) of the first IR frame a running box took: before it the
    /// IR camera views nothing the system can see (the box is still starting).
    ir_fed_from_s: Mutex<Option<f64>>,
    /// Every box's detections by truth id (shared): the scorer's "detected views".
    detections: Arc<crate::detection_log::DetectionLog>,
}

/// Digest of a report's wire bytes (tells a resent report from a different one of equal seq).
fn report_digest(report: &protocol::FrameReport) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    postcard::to_stdvec(report).unwrap_or_default().hash(&mut h);
    h.finish()
}

/// Runs `scenario` to its end (or until `opts.until`), blocking; builds its own runtime.
pub fn run_scenario(scenario: &Scenario, opts: RunOptions) -> Result<RunOutcome, SimError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("hil-sim-rt")
        .build()
        .map_err(|source| SimError::Runtime { source })?;
    rt.block_on(run_async(scenario.clone(), opts))
}

fn camera_fault_state(
    faults: &[FaultSpec],
    box_id: u16,
    camera: CameraName,
    t_s: f64,
) -> (bool, bool, bool) {
    let (mut dead, mut black, mut glare) = (false, false, false);
    for f in faults.iter().filter(|f| f.box_id() == box_id) {
        match f {
            FaultSpec::CameraDead {
                camera: c, at_s, ..
            } if *c == camera && t_s >= *at_s => dead = true,
            FaultSpec::BlackFrames {
                camera: c,
                at_s,
                duration_s,
                ..
            } if *c == camera && t_s >= *at_s && t_s < at_s + duration_s => black = true,
            FaultSpec::Glare {
                camera: c,
                at_s,
                duration_s,
                ..
            } if *c == camera && t_s >= *at_s && t_s < at_s + duration_s => glare = true,
            _ => {}
        }
    }
    (dead, black, glare)
}

/// Renders one box's frames on its cameras' schedules (`rig.timing`: free-running phase,
/// rate error, jitter) at the true instant each frame shows, stamps each with the box
/// clock's reading at that instant, and hands them to the box's current sources.
#[allow(clippy::too_many_arguments)] // One thread's whole context, passed once at spawn.
fn produce_frames(
    shared: Arc<Shared>,
    ctl: Arc<BoxCtl>,
    world: Arc<World>,
    mut rgb: Renderer,
    mut ir: Renderer,
    scenario: Arc<Scenario>,
    duration_s: f64,
    tap: Option<std::sync::mpsc::SyncSender<(u16, Frame)>>,
) {
    let timing = ctl.rig.timing;
    let (mut k_rgb, mut k_ir) = (1u64, 1u64);
    let box_id = ctl.rig.id;
    let seed = scenario.seed ^ ((box_id as u64) << 40);
    // A frame more than this late (simulated seconds) is skipped, as a real camera would.
    let lag_limit_s = 0.5;
    loop {
        if shared.stop_frames.load(Ordering::Relaxed) {
            return;
        }
        let (t_rgb, t_ir) = (timing.rgb.true_time_s(k_rgb), timing.ir.true_time_s(k_ir));
        let (camera, t, k) = if t_rgb <= t_ir {
            (CameraKind::Rgb, t_rgb, k_rgb)
        } else {
            (CameraKind::Ir, t_ir, k_ir)
        };
        if t > duration_s {
            return;
        }
        match camera {
            CameraKind::Rgb => k_rgb += 1,
            CameraKind::Ir => k_ir += 1,
        }
        let now = shared.now_s();
        if t > now {
            std::thread::sleep(Duration::from_secs_f64(((t - now) / shared.speed).min(1.0)));
            // Re-check the stop flag and the clock after a long sleep.
            while shared.now_s() < t {
                if shared.stop_frames.load(Ordering::Relaxed) {
                    return;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        } else if now - t > lag_limit_s {
            shared.frames_skipped.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let name = match camera {
            CameraKind::Rgb => CameraName::Rgb,
            CameraKind::Ir => CameraName::Ir,
        };
        let (dead, black, glare) = camera_fault_state(&scenario.faults, box_id, name, t);
        if dead {
            continue;
        }
        let actors = world.state_at(t);
        match camera {
            CameraKind::Rgb => rgb.build_to(t),
            CameraKind::Ir => ir.build_to(t),
        }
        let frame_seed = seed ^ (k << 1) ^ (camera as u64);
        let data = match camera {
            CameraKind::Rgb => {
                let mut img = if black {
                    image::RgbImage::new(rgb.view.camera.width, rgb.view.camera.height)
                } else {
                    let mut img = rgb.render_rgb(&actors, frame_seed);
                    // A site-wide change of light (`[[lighting]]`), before the frame tag
                    // (simulator bookkeeping, not scene).
                    let gain = crate::scenario::LightingSpec::gain_at(&scenario.lighting, t);
                    if gain != 1.0 {
                        crate::render::apply_gain(&mut img, gain as f32);
                    }
                    crate::tag::stamp(&mut img, k);
                    img
                };
                if glare {
                    apply_glare(&mut img);
                }
                FrameData::Rgb(img)
            }
            CameraKind::Ir => {
                let mut field = ir.render_ir(&actors, frame_seed);
                if black {
                    field
                        .celsius
                        .iter_mut()
                        .for_each(|c| *c = scenario.site.ambient_c as f32);
                }
                FrameData::Thermal(field)
            }
        };
        // The box stamps its own clock's reading at the true instant the frame shows.
        let true_us = (shared.start_us as i64 + (t * 1e6).round() as i64).max(0) as u64;
        let capture_time_us = ctl.clock.at_true_us(true_us);
        let frame = Frame {
            camera,
            capture_time_us,
            frame_index: k,
            data,
            site_from_rig: None,
        };
        if let Some(tap) = &tap {
            if tap.try_send((box_id, frame.clone())).is_err() {
                shared.tap_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
        let guard = ctl.senders.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((rgb_tx, ir_tx)) = guard.as_ref() {
            let pushed = match camera {
                CameraKind::Rgb => rgb_tx.push(frame),
                CameraKind::Ir => ir_tx.push(frame),
            };
            if pushed {
                shared.frames_rendered.fetch_add(1, Ordering::Relaxed);
                if camera == CameraKind::Ir {
                    let mut first = ctl.ir_fed_from_s.lock().unwrap_or_else(|p| p.into_inner());
                    first.get_or_insert(t);
                }
            }
        }
    }
}

/// A box's pipeline and the intrinsics its reports are in (what its Hello announces).
pub struct BoxPipeline {
    /// The pipeline.
    pub pipeline: Pipeline,
    /// Pinhole intrinsics of the image the RGB detections are in.
    pub rgb_k: geometry::Intrinsics,
    /// Pinhole intrinsics of the image the heat spots are in.
    pub ir_k: geometry::Intrinsics,
}

impl BoxPipeline {
    /// `calibration` (the site file's, with the lens distortion) as the box announces it
    /// for `camera`: the intrinsics its reports are in, no distortion
    /// (`edge::stages::undistorted_calibration`, as `edge run` does).
    pub fn announced(
        &self,
        camera: CameraKind,
        calibration: &CameraCalibration,
    ) -> CameraCalibration {
        let k = match camera {
            CameraKind::Rgb => &self.rgb_k,
            CameraKind::Ir => &self.ir_k,
        };
        edge::stages::undistorted_calibration(calibration, k)
    }
}

/// The pipeline of one box lifetime as the simulator runs it: undistortion, the scenario's
/// detector (ground truth or ONNX), heat spots mapped to the undistorted IR image, masks,
/// frames checked against the calibrated sizes. Public so `hil-sim replay` rebuilds exactly
/// the pipeline that made a recording's reports.
pub fn build_box_pipeline(
    scenario: &Scenario,
    world: &Arc<World>,
    rig: &BoxRig,
    classes: &[String],
    sink: Option<Arc<dyn crate::gt_detector::DetectorSink>>,
) -> Result<BoxPipeline, SimError> {
    let stage = edge::stages::UndistortStage::new(&rig.rgb, 0.0).map_err(|e| SimError::Stage {
        device: rig.id,
        message: e.to_string(),
    })?;
    let k_image = stage.new_k;
    // Heat spots are found on the raw IR frame, their geometry mapped to the undistorted
    // image (as `edge run` does for a calibrated IR lens).
    let ir_stage = edge::stages::HeatSpotUndistort::new(&rig.ir);
    let ir_k = ir_stage.new_k;
    let pipeline = Pipeline::new(PipelineConfig::default())
        .with_rgb_undistort(stage)
        .with_ir_undistort(ir_stage);
    let (pipeline, rgb_k) = match scenario.detector.kind {
        DetectorKind::Truth => {
            let truth = TruthDetector::new(
                scenario.detector.clone(),
                classes.to_vec(),
                scenario.seed ^ ((rig.id as u64) << 20),
            );
            let view = View::new(rig.rgb, rig.site_from_rgb).on_terrain(world.terrain().clone());
            let mut det = GroundTruthDetector::new(
                world.clone(),
                view,
                DetectorImage::Undistorted { k_new: k_image },
                truth,
                classes.to_vec(),
                rig.timing.rgb,
            )
            .with_output_intrinsics(rig.rgb.k);
            if let Some(sink) = sink {
                det = det.with_sink(sink);
            }
            (pipeline.with_detector(Box::new(det)), rig.rgb.k)
        }
        DetectorKind::Onnx => {
            let model = scenario.detector.model.clone().unwrap_or_default();
            let model = if model.is_relative() {
                workspace_root().join(model)
            } else {
                model
            };
            let mut cfg = edge::detect::OrtDetectorConfig::new(model);
            let mut map: std::collections::BTreeMap<String, String> =
                classes.iter().map(|c| (c.clone(), c.clone())).collect();
            map.insert("person".into(), "worker".into());
            if classes.iter().any(|c| c == "truck") {
                map.insert("truck".into(), "truck".into());
            }
            cfg.class_map = edge::detect::ClassMapConfig {
                site_classes: classes.to_vec(),
                map,
                unmapped_as: None,
            };
            let det =
                edge::detect::OrtDetector::new(&cfg).map_err(|source| SimError::Detector {
                    device: rig.id,
                    source,
                })?;
            // The model sees the undistorted image of the stage's new camera matrix, tiled
            // as the site file's edge settings say (the scenario's `[detector] tiling`).
            let det: Box<dyn edge::detect::ObjectDetector> = match scenario.detector.tiling {
                Some(tiling) => Box::new(edge::tiling::TiledDetector::new(det, tiling)),
                None => Box::new(det),
            };
            (pipeline.with_detector(det), k_image)
        }
    };
    Ok(BoxPipeline {
        pipeline,
        rgb_k,
        ir_k,
    })
}

/// The workspace root (where `testdata/` lives).
pub fn workspace_root() -> PathBuf {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    manifest.parent().map(PathBuf::from).unwrap_or(manifest)
}

impl crate::gt_detector::DetectorSink for BoxCtl {
    fn untagged(&self) {
        self.untagged.fetch_add(1, Ordering::Relaxed);
    }

    fn detected(&self, t_s: f64, truth_id: u32) {
        self.detections.record(self.rig.id, t_s, truth_id);
    }
}

/// The `(at_s, down_s)` of the faults `pick` selects, in time order.
fn down_windows(
    faults: &[FaultSpec],
    pick: impl Fn(&FaultSpec) -> Option<(f64, f64)>,
) -> Vec<(f64, f64)> {
    let mut windows: Vec<(f64, f64)> = faults.iter().filter_map(pick).collect();
    windows.sort_by(|a, b| a.0.total_cmp(&b.0));
    windows
}

/// Keeps one box running across its reboots until the run ends.
#[allow(clippy::too_many_arguments)]
async fn supervise_box(
    shared: Arc<Shared>,
    ctl: Arc<BoxCtl>,
    scenario: Arc<Scenario>,
    world: Arc<World>,
    site: Arc<site::SiteConfig>,
    classes: Vec<String>,
    buffer_dir: PathBuf,
    health_tx: tokio::sync::watch::Sender<protocol::Health>,
) -> Result<(), SimError> {
    let id = ctl.rig.id;
    let spec = scenario.box_spec(id);
    let key = box_keys(scenario.seed, id, spec.wrong_key);
    let device = site.device(id).cloned();
    let reboots = down_windows(&scenario.faults, |f| match f {
        FaultSpec::Reboot {
            box_id,
            at_s,
            down_s,
        } if *box_id == id => Some((*at_s, *down_s)),
        _ => None,
    });
    let mut next_reboot = reboots.into_iter();
    let mut pending = next_reboot.next();
    loop {
        let (rgb_tx, rgb_src) = frame_channel(CameraKind::Rgb, 4);
        let (ir_tx, ir_src) = frame_channel(CameraKind::Ir, 4);
        *ctl.senders.lock().unwrap_or_else(|p| p.into_inner()) = Some((rgb_tx, ir_tx));
        let sink: Arc<dyn crate::gt_detector::DetectorSink> = ctl.clone();
        let built = build_box_pipeline(&scenario, &world, &ctl.rig, &classes, Some(sink))?;
        // Hello says the intrinsics the reports are in (undistorted), the site file's pose.
        let rgb_calibration = device
            .as_ref()
            .map(|d| built.announced(CameraKind::Rgb, &d.rgb.to_calibration()));
        let ir_calibration = device
            .as_ref()
            .map(|d| built.announced(CameraKind::Ir, &d.ir.to_calibration()));
        let mut pipeline = built.pipeline;
        let processor = move |frame: &Frame| {
            pipeline
                .process(frame)
                .map(|c| ReportContent {
                    detections: c.detections,
                    heat_spots: c.heat_spots,
                    mask: c.mask,
                    appearance: c.appearance,
                })
                .map_err(|e| ProcessError {
                    reason: e.to_string(),
                })
        };
        let link = match spec.link {
            LinkKind::Tcp => LinkTarget::Tcp(ctl.relay.box_endpoint.clone()),
            LinkKind::Serial => LinkTarget::Serial {
                path: ctl.relay.box_endpoint.clone(),
                baud: site::devices::DEFAULT_BAUD,
            },
        };
        let options = RuntimeOptions {
            queue_capacity: 8,
            buffer_dir: Some(buffer_dir.clone()),
            buffer_capacity: 20_000,
            health_period: Duration::from_millis(500),
            stall_timeout: Duration::from_secs_f64((2.0 / shared.speed).max(0.5)),
            min_backoff: Duration::from_millis(50),
            max_backoff: Duration::from_millis(500),
            connect_timeout: Duration::from_secs(3),
            on_made: Some(edge::runtime::MadeHook({
                let ctl = ctl.clone();
                Arc::new(move |r: &protocol::FrameReport| {
                    ctl.made
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .insert(r.seq, report_digest(r));
                })
            })),
            key_log: Some(ctl.relay.key_log()),
            // The evidence pass when the scenario has a design model: the raw lens is the
            // site file's (the box's own part of it), the period the scenario's.
            evidence: scenario.design.as_ref().and(device.as_ref()).map(|d| {
                edge::runtime::EvidenceOptions {
                    config: edge::progress::EvidenceConfig {
                        period_us: (scenario.evidence_period_s.max(0.1) * 1e6) as u64,
                        commissioning_passes: scenario.commissioning_passes,
                        ..edge::progress::EvidenceConfig::default()
                    },
                    raw_rgb: d.rgb.to_calibration(),
                }
            }),
            ..RuntimeOptions::default()
        };
        let box_spec = edge::runtime::BoxSpec {
            device: id,
            key: key.clone(),
            link,
            rgb_calibration,
            ir_calibration,
            classes: classes.clone(),
            sources: vec![
                Box::new(rgb_src.with_name(format!("box{id}-rgb"))),
                Box::new(ir_src.with_name(format!("box{id}-ir"))),
            ],
            processor: Box::new(processor),
            clock: ctl.clock.clone(),
            options,
            health_out: Some(health_tx.clone()),
        };
        let reboot_at = pending;
        let sh = shared.clone();
        let stop = async move {
            loop {
                if sh.stop_boxes.load(Ordering::Relaxed) {
                    return;
                }
                if let Some((at, _)) = reboot_at {
                    if sh.now_s() >= at {
                        return;
                    }
                }
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        };
        let stats = run_box(box_spec, stop).await;
        *ctl.senders.lock().unwrap_or_else(|p| p.into_inner()) = None;
        match stats {
            Ok(s) => ctl
                .lifetimes
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(s),
            Err(e) => tracing::warn!(box_id = id, error = %e, "box stopped with an error"),
        }
        if shared.stop_boxes.load(Ordering::Relaxed) {
            return Ok(());
        }
        match pending {
            Some((at, down)) if shared.now_s() >= at => {
                tracing::info!(box_id = id, down_s = down, "box rebooting");
                let until = at + down;
                while shared.now_s() < until && !shared.stop_boxes.load(Ordering::Relaxed) {
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                pending = next_reboot.next();
            }
            _ => return Ok(()),
        }
        if shared.stop_boxes.load(Ordering::Relaxed) {
            return Ok(());
        }
    }
}

/// Per-actor "continuously in view since" bookkeeping for recall.
#[derive(Default)]
struct InView {
    since_s: HashMap<u32, f64>,
}

/// Truth of the movable actors at `t_s` with their view counts.
fn truth_obs(
    world: &World,
    views: &[View],
    t_s: f64,
    min_visible: f64,
    in_view: &mut InView,
    detections: Option<&crate::detection_log::DetectionLog>,
) -> Vec<TruthObs> {
    let actors = world.state_at(t_s);
    let mut out = Vec::new();
    for (i, a) in actors.iter().enumerate() {
        if a.kind == ActorKind::Equipment {
            continue;
        }
        let n = views
            .iter()
            .filter(|v| visible_fraction(v, i, &actors) >= min_visible)
            .count();
        let since = if n > 0 {
            *in_view.since_s.entry(a.id).or_insert(t_s)
        } else {
            in_view.since_s.remove(&a.id);
            t_s
        };
        out.push(TruthObs {
            id: a.id,
            class: a.class.clone(),
            is_worker: a.kind == ActorKind::Worker,
            position_in_site: [
                a.position_in_site.x,
                a.position_in_site.y,
                a.position_in_site.z,
            ],
            views: n,
            in_view_for_s: if n > 0 { t_s - since } else { 0.0 },
            detected_views: detections.map(|d| d.cameras_before(a.id, t_s)),
        });
    }
    out
}

/// Whether `view` sees the hot sphere of actor `index`: its centre projects inside the
/// image and the ray from the camera to it meets that sphere first (nothing in front,
/// not behind the actor's own body).
fn sees_hot_sphere(view: &View, actors: &[crate::world::ActorState], index: usize) -> bool {
    let Some(sphere) = actors[index].hot_spot else {
        return false;
    };
    let c = sphere.center_in_site;
    let Some(px) = view.project(&c) else {
        return false;
    };
    let (w, h) = (view.camera.width as f64, view.camera.height as f64);
    if px.x < 0.0 || px.y < 0.0 || px.x > w - 1.0 || px.y > h - 1.0 {
        return false;
    }
    let o = view.origin();
    let dir = (c - o).normalize();
    crate::render::cast(&o, &dir, actors)
        .is_some_and(|hit| hit.part == crate::render::Part::HotSpot { index })
}

/// The true hot spheres at or above `threshold_c`, each with the first instant (scanned
/// every 0.1 s from the start to `end_s`, and at each camera's first frame) it was seen by ≥ 2 IR cameras that were neither
/// dead nor black then and whose box had taken its first IR frame (`ir_views`' third field:
/// a camera whose box is still starting shows nothing to anyone; the time from the start to
/// the alert is reported apart, as `overtemp_alert_after_start_s`).
fn over_temperature_truth(
    world: &World,
    scenario: &Scenario,
    ir_views: &[(u16, View, Option<f64>)],
    threshold_c: f64,
    end_s: f64,
) -> Vec<OverTempTruth> {
    let actors0 = world.state_at(0.0);
    let hot: Vec<usize> = (0..actors0.len())
        .filter(|&i| {
            actors0[i]
                .hot_spot
                .is_some_and(|h| h.temperature_c >= threshold_c)
        })
        .collect();
    let mut first: Vec<Option<f64>> = vec![None; hot.len()];
    // Every 0.1 s, and each camera's first frame (so a clock bound by a box's start-up
    // starts at that frame, not at the next scan step).
    let step_s = 0.1;
    let mut instants: Vec<f64> = (0..)
        .map(|k| k as f64 * step_s)
        .take_while(|&t| t <= end_s)
        .chain(ir_views.iter().filter_map(|v| v.2).filter(|&t| t <= end_s))
        .collect();
    instants.sort_by(f64::total_cmp);
    for t in instants {
        if first.iter().all(Option::is_some) {
            break;
        }
        let actors = world.state_at(t);
        let live: Vec<&View> = ir_views
            .iter()
            .filter(|(id, _, fed_from_s)| {
                let (dead, black, _) = camera_fault_state(&scenario.faults, *id, CameraName::Ir, t);
                !dead && !black && fed_from_s.is_some_and(|f| f <= t)
            })
            .map(|(_, v, _)| v)
            .collect();
        for (n, &i) in hot.iter().enumerate() {
            if first[n].is_none()
                && live
                    .iter()
                    .filter(|v| sees_hot_sphere(v, &actors, i))
                    .count()
                    >= 2
            {
                first[n] = Some(t);
            }
        }
    }
    hot.iter()
        .zip(first)
        .filter_map(|(&i, t)| {
            actors0[i].hot_spot.map(|h| OverTempTruth {
                position_in_site: [h.center_in_site.x, h.center_in_site.y, h.center_in_site.z],
                first_in_two_ir_views_s: t,
            })
        })
        .collect()
}

/// The host's over-temperature alerts in a snapshot, times in simulated seconds.
fn overtemp_alerts(snap: &host::HostSnapshot, start_us: u64) -> Vec<AlertObs> {
    snap.alerts
        .iter()
        .filter(|a| a.kind == host::snapshot::AlertKind::OverTemperature)
        .map(|a| AlertObs {
            id: a.id,
            time_s: (a.time_us as f64 - start_us as f64) / 1e6,
            position_in_site: a.position_m,
        })
        .collect()
}

/// Centres of the true hot spheres among `actors`, site frame, metres.
fn hot_sphere_centres(actors: &[crate::world::ActorState]) -> Vec<[f64; 3]> {
    actors
        .iter()
        .filter_map(|a| {
            a.hot_spot
                .map(|h| [h.center_in_site.x, h.center_in_site.y, h.center_in_site.z])
        })
        .collect()
}

fn print_live(snap: &host::HostSnapshot, t_s: f64, co2_t: Option<f64>) {
    let confirmed: Vec<&host::snapshot::TrackView> =
        snap.tracks.iter().filter(|t| t.confirmed).collect();
    let mut line = format!("t={t_s:7.1}s tracks={:2}", confirmed.len());
    for t in confirmed.iter().take(12) {
        line.push_str(&format!(
            " {}#{}({:.1},{:.1})",
            t.class, t.id, t.position_m[0], t.position_m[1]
        ));
    }
    match co2_t {
        Some(c) => line.push_str(&format!(" | CO2 {:.6} t", c)),
        None => line.push_str(" | CO2 n/a"),
    }
    println!("{line}");
}

fn host_co2_t(snap: &host::HostSnapshot, site: &site::SiteConfig) -> Option<f64> {
    co2::estimate_live_t(
        snap.activity.worker_seconds,
        &snap.activity.machine_operating_seconds,
        &site.co2,
    )
    .ok()
}

async fn run_async(mut scenario: Scenario, opts: RunOptions) -> Result<RunOutcome, SimError> {
    let wall_start = Instant::now();
    if let Some(s) = opts.speed {
        scenario.speed = s;
    }
    let live = opts.until.is_some();
    let duration_s = if live {
        1e7
    } else {
        opts.duration_s.unwrap_or(scenario.duration_s)
    };
    scenario.duration_s = if live { 24.0 * 3600.0 } else { duration_s };
    let scenario = Arc::new(scenario);
    let world = Arc::new(World::new(&scenario));
    let rigs = build_rigs(&scenario);
    let classes = site_classes(&scenario);
    let construction = crate::construction::Construction::of_scenario(&scenario)?.map(Arc::new);

    // Renderers (background casts) in parallel, one thread per box.
    let renderers: Vec<(Renderer, Renderer)> = std::thread::scope(|s| {
        let handles: Vec<_> = rigs
            .iter()
            .map(|r| {
                let site = &scenario.site;
                let terrain = world.terrain();
                let construction = construction.clone();
                s.spawn(move || {
                    let rgb = Renderer::new_rgb(
                        View::new(r.rgb, r.site_from_rgb).on_terrain(terrain.clone()),
                        site,
                    );
                    let ir = Renderer::new_ir(
                        View::new(r.ir, r.site_from_ir).on_terrain(terrain.clone()),
                        site,
                    );
                    match construction {
                        Some(c) => (rgb.with_construction(c.clone()), ir.with_construction(c)),
                        None => (rgb, ir),
                    }
                })
            })
            .collect();
        handles.into_iter().filter_map(|h| h.join().ok()).collect()
    });

    let host_listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .map_err(|source| SimError::Bind {
            what: "host listener",
            source,
        })?;
    let host_addr = host_listener
        .local_addr()
        .map_err(|source| SimError::Bind {
            what: "host listener",
            source,
        })?;

    // The clock starts now: set-up above is not simulated time.
    let clock_impl = Arc::new(ScaledClock::new(scenario.start_time_us, scenario.speed));
    let clock: SharedClock = clock_impl.clone();
    let shared = Arc::new(Shared {
        clock: clock.clone(),
        start_us: scenario.start_time_us,
        speed: scenario.speed,
        stop_frames: AtomicBool::new(false),
        stop_boxes: AtomicBool::new(false),
        frames_rendered: AtomicU64::new(0),
        frames_skipped: AtomicU64::new(0),
        tap_dropped: AtomicU64::new(0),
    });

    let mut relays = BTreeMap::new();
    let mut links = BTreeMap::new();
    for r in &rigs {
        let spec = scenario.box_spec(r.id);
        let bw = spec.bandwidth_bytes_s.or(match spec.link {
            LinkKind::Serial => Some(11_520),
            LinkKind::Tcp => None,
        });
        let faults = LinkFaults::for_box(&scenario.faults, r.id, bw);
        let relay = match spec.link {
            LinkKind::Tcp => {
                Relay::tcp(
                    r.id,
                    host_addr,
                    faults,
                    clock.clone(),
                    scenario.start_time_us,
                    scenario.speed,
                )
                .await?
            }
            LinkKind::Serial => Relay::serial(
                r.id,
                faults,
                clock.clone(),
                scenario.start_time_us,
                scenario.speed,
            )?,
        };
        links.insert(
            r.id,
            match spec.link {
                LinkKind::Tcp => LinkAddr::Tcp(relay.box_endpoint.clone()),
                LinkKind::Serial => {
                    LinkAddr::Serial(relay.box_endpoint.clone(), site::devices::DEFAULT_BAUD)
                }
            },
        );
        if let Some(tap) = &opts.message_tap {
            relay.set_message_tap(tap.clone());
        }
        relays.insert(r.id, relay);
    }
    let (site_cfg, site_toml) = site_config(&scenario, &rigs, &links)?;
    let site_cfg = Arc::new(site_cfg);
    // Scratch files: the boxes' stores and the host's database (a real SQLite file).
    let scratch = match &opts.scratch_dir {
        Some(d) => d.clone(),
        None => {
            std::env::temp_dir().join(format!("hil-sim-{}-{}", std::process::id(), scenario.name))
        }
    };
    std::fs::create_dir_all(&scratch).map_err(|source| SimError::Scratch {
        path: scratch.clone(),
        source,
    })?;
    let host_db = scratch.join("host.db");
    for suffix in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(scratch.join(format!("host.db{suffix}")));
    }
    let host_opts = host::HostOptions {
        host_secret: Some(host_key(scenario.seed)),
        registry: Some(registry(
            scenario.seed,
            site_cfg.devices.iter().map(|d| d.id),
        )),
        db_path: Some(host_db.clone()),
        ..host::HostOptions::new(clock.clone())
    };
    let (host, handle) = host::Host::new((*site_cfg).clone(), host_opts.clone())
        .map_err(|source| SimError::Host { source })?;
    tokio::spawn(host.clone().serve_tcp(host_listener));
    let slot = Arc::new(HostSlot::default());
    slot.set(Some((host.clone(), handle.clone())));
    for f in &scenario.faults {
        if let FaultSpec::HostRestart {
            at_s,
            down_s,
            crash,
        } = *f
        {
            let (slot, sh, site, opts) = (
                slot.clone(),
                shared.clone(),
                site_cfg.clone(),
                host_opts.clone(),
            );
            tokio::spawn(async move {
                let wait = ((at_s - sh.now_s()) / sh.speed).max(0.0);
                tokio::time::sleep(Duration::from_secs_f64(wait)).await;
                tracing::info!(crash, "host process dies");
                slot.kill(crash);
                tokio::time::sleep(Duration::from_secs_f64(down_s / sh.speed)).await;
                match restart_host(&site, opts, host_addr).await {
                    Ok(h) => {
                        tracing::info!("host process starts again on the same database");
                        slot.set(Some(h));
                    }
                    Err(e) => tracing::error!(error = %e, "host restart failed"),
                }
            });
        }
    }
    for (id, relay) in &relays {
        if let Some(path) = relay.host_endpoint.clone() {
            let slot = slot.clone();
            let sh = shared.clone();
            let id = *id;
            // Restarts of the host's end of this line (sim times): the session is dropped
            // mid-stream and the port opened again `down_s` later.
            let restarts = down_windows(&scenario.faults, |f| match f {
                FaultSpec::HostSerialRestart {
                    box_id,
                    at_s,
                    down_s,
                } if *box_id == id => Some((*at_s, *down_s)),
                _ => None,
            });
            tokio::spawn(async move {
                let path = path.to_string_lossy().into_owned();
                let mut restarts = restarts.into_iter().peekable();
                while !sh.stop_boxes.load(Ordering::Relaxed) {
                    let Some((host, _)) = slot.get() else {
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    };
                    match Link::open_serial(&path, site::devices::DEFAULT_BAUD) {
                        Ok(link) => {
                            let Some(&(at_s, down_s)) = restarts.peek() else {
                                host.clone().serve_link(link).await;
                                continue;
                            };
                            let wait = ((at_s - sh.now_s()) / sh.speed).max(0.0);
                            tokio::select! {
                                _ = host.clone().serve_link(link) => {}
                                _ = tokio::time::sleep(Duration::from_secs_f64(wait)) => {
                                    restarts.next();
                                    tracing::info!(box_id = id, "host end of the serial line restarts");
                                    tokio::time::sleep(Duration::from_secs_f64(down_s / sh.speed)).await;
                                }
                            }
                        }
                        Err(e) => {
                            tracing::warn!(box_id = id, error = %e, "host cannot open its serial end");
                            tokio::time::sleep(Duration::from_millis(200)).await;
                        }
                    }
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
            });
        }
    }
    if let Some(addr) = opts.http {
        match tokio::net::TcpListener::bind(addr).await {
            // The host's live CO2 ledger (in memory, hourly periods) behind /api/co2, the
            // same one `host run --http` serves.
            Ok(listener) => match co2::Ledger::open_in_memory() {
                Ok(ledger) => {
                    let period = co2::PeriodSpec {
                        length_s: 3600,
                        start_us: None,
                        count: None,
                    };
                    let live = host::live_co2::SharedLiveCo2::new(host::live_co2::LiveCo2::new(
                        &site_cfg, ledger, period,
                    ));
                    tokio::spawn(live.clone().run(handle.clone(), Duration::from_secs(1)));
                    let dash = host::dashboard::Dashboard::new(handle.clone(), Arc::new(live));
                    tokio::spawn(async move {
                        if let Err(e) = dash.serve(listener).await {
                            tracing::warn!(error = %e, "dashboard stopped");
                        }
                    });
                    println!("dashboard: http://{addr}/");
                }
                Err(e) => {
                    println!("dashboard: cannot open the live CO2 ledger: {e} (running without it)")
                }
            },
            Err(e) => println!("dashboard: cannot bind {addr}: {e} (running without it)"),
        }
    }

    // Boxes.
    let mut ctls = Vec::new();
    let detections = Arc::new(crate::detection_log::DetectionLog::default());
    let mut supervisors = Vec::new();
    let mut healths = BTreeMap::new();
    for (r, (rgb_r, ir_r)) in rigs.iter().zip(renderers) {
        let spec = scenario.box_spec(r.id);
        let box_clock = Arc::new(BoxClock::new(
            clock.clone(),
            scenario.start_time_us,
            spec.clock_offset_ms * 1000,
            r.timing.clock_drift_ppm,
        ));
        tracing::info!(
            box_id = r.id,
            rgb_phase_ms = r.timing.rgb.phase_s * 1e3,
            ir_phase_ms = r.timing.ir.phase_s * 1e3,
            rgb_period_ms = r.timing.rgb.period_s * 1e3,
            ir_period_ms = r.timing.ir.period_s * 1e3,
            clock_drift_ppm = r.timing.clock_drift_ppm,
            "box timing"
        );
        let Some(relay) = relays.get(&r.id).cloned() else {
            continue;
        };
        let ctl = Arc::new(BoxCtl {
            rig: r.clone(),
            senders: Mutex::new(None),
            clock: box_clock,
            relay,
            lifetimes: Mutex::new(Vec::new()),
            untagged: AtomicU64::new(0),
            made: Mutex::new(BTreeMap::new()),
            ir_fed_from_s: Mutex::new(None),
            detections: detections.clone(),
        });
        let (health_tx, health_rx) = tokio::sync::watch::channel(empty_health());
        healths.insert(r.id, health_rx);
        let buffer_dir = scratch.join(format!("box{}", r.id));
        let _ = std::fs::remove_dir_all(&buffer_dir);
        std::fs::create_dir_all(&buffer_dir).map_err(|source| SimError::Scratch {
            path: buffer_dir.clone(),
            source,
        })?;
        supervisors.push(tokio::spawn(supervise_box(
            shared.clone(),
            ctl.clone(),
            scenario.clone(),
            world.clone(),
            site_cfg.clone(),
            classes.clone(),
            buffer_dir,
            health_tx,
        )));
        let (sh, c, w, sc, tap) = (
            shared.clone(),
            ctl.clone(),
            world.clone(),
            scenario.clone(),
            opts.frame_tap.clone(),
        );
        std::thread::Builder::new()
            .name(format!("render-box{}", r.id))
            .spawn(move || produce_frames(sh, c, w, rgb_r, ir_r, sc, duration_s, tap))
            .map_err(|source| SimError::Thread {
                name: format!("render-box{}", r.id),
                source,
            })?;
        ctls.push(ctl);
    }

    // Clock jumps.
    for f in &scenario.faults {
        if let FaultSpec::ClockJump {
            box_id,
            at_s,
            offset_ms,
        } = f
        {
            if let Some(ctl) = ctls.iter().find(|c| c.rig.id == *box_id).cloned() {
                let (sh, at, off) = (shared.clone(), *at_s, *offset_ms);
                tokio::spawn(async move {
                    while sh.now_s() < at && !sh.stop_boxes.load(Ordering::Relaxed) {
                        tokio::time::sleep(Duration::from_millis(10)).await;
                    }
                    ctl.clock.offset_us.fetch_add(off * 1000, Ordering::Relaxed);
                    tracing::info!(box_id = ctl.rig.id, offset_ms = off, "box clock jumped");
                });
            }
        }
    }

    // Scoring loop: every sample compares the host's snapshot with the truth at the
    // snapshot's instant (host clock → simulated seconds), so latency counts.
    let views: Vec<View> = rigs
        .iter()
        .map(|r| View::new(r.rgb, r.site_from_rgb).on_terrain(world.terrain().clone()))
        .collect();
    let mut scorer = Scorer::new(
        scenario.scoring.match_gate_m,
        scenario.scoring.min_in_view_s,
    )
    .with_site(scenario.site.size_m);
    let mut in_view = InView::default();
    let hot_spots: Vec<[f64; 3]> = hot_sphere_centres(&world.state_at(0.0));
    let scored_classes: Vec<String> = classes
        .iter()
        .filter(|c| !scenario.equipment.iter().any(|e| &e.kind == *c))
        .cloned()
        .collect();
    let host_down_windows = down_windows(&scenario.faults, |f| match f {
        FaultSpec::HostRestart { at_s, down_s, .. } => Some((*at_s, *down_s)),
        _ => None,
    });
    let mut next_sample_s = scenario.scoring.warmup_s;
    let mut last_print = Instant::now();
    // Host progress samples (scored after the run), from when the boxes can have evidence.
    let mut progress_samples: Vec<crate::progress_score::Sample> = Vec::new();
    let mut next_progress_s = scenario.progress_scoring_from_s;
    let box_ids: Vec<u16> = ctls.iter().map(|c| c.rig.id).collect();
    let mut recovery = crate::recovery::RecoveryWatch::new(&scenario.faults, &box_ids);
    loop {
        let now_s = shared.now_s();
        let done = match &opts.until {
            Some(flag) => flag.load(Ordering::Relaxed),
            None => now_s >= duration_s,
        };
        if done {
            break;
        }
        if now_s >= next_sample_s && !live {
            next_sample_s += scenario.scoring.sample_period_s;
            let (snap, slot_empty) = slot.snapshot_or_down(&clock);
            let t_s = (snap.time_us as f64 - shared.start_us as f64) / 1e6;
            // Down only inside a `host_restart`'s scheduled window: the restarted host's own
            // start-up after it, and a restart that failed, are the host's to answer for.
            let host_down = slot_empty
                && host_down_windows
                    .iter()
                    .any(|&(at, down)| t_s >= at && t_s < at + down);
            let truth = truth_obs(
                &world,
                &views,
                t_s,
                scenario.detector.min_visible,
                &mut in_view,
                (scenario.detector.kind == DetectorKind::Truth).then_some(&*detections),
            );
            let host_obs = HostObs {
                time_s: t_s,
                // Lost tracks (kept for re-identification) are not claims of a seen object.
                tracks: snap
                    .tracks
                    .iter()
                    .filter(|t| t.confirmed && !t.lost)
                    .map(|t| TrackObs {
                        id: t.id,
                        class: t.class.clone(),
                        position_in_site: t.position_m,
                    })
                    .collect(),
                heat_sources: snap
                    .heat_sources
                    .iter()
                    .map(|h| HeatObs {
                        id: h.id,
                        position_in_site: h.position_m,
                    })
                    .collect(),
                host_down,
            };
            let spheres_now = hot_sphere_centres(&world.state_at(t_s));
            scorer.add(&truth, &host_obs, &spheres_now, &scored_classes);
            scorer.add_alerts(&overtemp_alerts(&snap, shared.start_us));
            if std::env::var_os("HILSIM_DEBUG").is_some() {
                for t in &truth {
                    let best = host_obs
                        .tracks
                        .iter()
                        .filter(|k| k.class == t.class)
                        .map(|k| {
                            let d = ((t.position_in_site[0] - k.position_in_site[0]).powi(2)
                                + (t.position_in_site[1] - k.position_in_site[1]).powi(2))
                            .sqrt();
                            (d, k)
                        })
                        .min_by(|a, b| a.0.total_cmp(&b.0));
                    eprintln!(
                        "DBG t={t_s:.2} truth {} {} views={} inview={:.1} at [{:.2},{:.2}] -> {:?}",
                        t.id,
                        t.class,
                        t.views,
                        t.in_view_for_s,
                        t.position_in_site[0],
                        t.position_in_site[1],
                        best.map(|(d, k)| (
                            k.id,
                            (d * 1000.0).round() / 1000.0,
                            k.position_in_site[0],
                            k.position_in_site[1],
                        ))
                    );
                }
                eprintln!("DBG t={t_s:.2} tracks {}", host_obs.tracks.len());
            }
        }
        if !live && recovery.due(now_s) {
            let snap = slot.snapshot(&clock);
            recovery.observe(
                now_s,
                |b| {
                    ctls.iter().find(|c| c.rig.id == b).and_then(|c| {
                        let made = c.made.lock().unwrap_or_else(|p| p.into_inner());
                        made.keys().next_back().copied()
                    })
                },
                |b| {
                    snap.devices
                        .iter()
                        .find(|d| d.device == b)
                        .and_then(|d| d.last_acked_seq)
                },
            );
        }
        if construction.is_some() && now_s >= next_progress_s {
            next_progress_s = now_s + PROGRESS_SAMPLE_S;
            if let Some(p) = slot.get().and_then(|(_, h)| h.progress()) {
                progress_samples.push((now_s, p));
            }
        }
        if opts.print_live && last_print.elapsed() >= Duration::from_secs(1) {
            last_print = Instant::now();
            let snap = slot.snapshot(&clock);
            print_live(&snap, now_s, host_co2_t(&snap, &site_cfg));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    // Camera health as the host sees it while frames still flow (after the drain every
    // source is idle and would read as stalled).
    let pre_drain = slot.snapshot(&clock);
    let dead_cameras_reported: Vec<String> = pre_drain
        .devices
        .iter()
        .flat_map(|d| {
            d.sources
                .iter()
                .filter(|s| s.state == "stalled" || s.state == "failed")
                .map(move |s| format!("{}/{}", d.device, s.camera))
        })
        .collect();
    // Drain: no more frames; let every box empty its buffer (bounded wait).
    shared.stop_frames.store(true, Ordering::Relaxed);
    let drain_deadline = Instant::now() + Duration::from_secs(if live { 2 } else { 8 });
    tokio::time::sleep(Duration::from_millis(300)).await;
    while Instant::now() < drain_deadline {
        let all_empty = healths.values().all(|h| h.borrow().buffer_len == 0);
        if all_empty {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let end_s = shared.now_s();
    let final_snapshot = slot.snapshot(&clock);
    // Final heat-source error from the last snapshot.
    let host_heat: Vec<[f64; 3]> = final_snapshot
        .heat_sources
        .iter()
        .map(|h| h.position_m)
        .collect();
    shared.stop_boxes.store(true, Ordering::Relaxed);
    for s in supervisors {
        match tokio::time::timeout(Duration::from_secs(10), s).await {
            Ok(Ok(Err(e))) => tracing::warn!(error = %e, "box supervisor failed"),
            Ok(_) => {}
            Err(_) => tracing::warn!("a box did not stop within 10 s"),
        }
    }
    for r in relays.values() {
        r.stop();
    }
    if let Some((_, handle)) = slot.set(None) {
        handle.shutdown();
    }
    drop(handle);
    // What the host durably holds (every acked report is committed before its ack).
    let held = read_host_journal(&host_db, &site_cfg.site.id);
    let _ = std::fs::remove_dir_all(&scratch);

    scorer.add_alerts(&overtemp_alerts(&final_snapshot, shared.start_us));
    if let Some(dir) = &opts.mot_out {
        scorer.write_mot(dir).map_err(|source| SimError::MotOut {
            path: dir.clone(),
            source,
        })?;
    }
    let scores = scorer.finish();
    let end_s = end_s.min(duration_s);
    let ir_views: Vec<(u16, View, Option<f64>)> = rigs
        .iter()
        .map(|r| {
            let fed_from_s = ctls
                .iter()
                .find(|c| c.rig.id == r.id)
                .and_then(|c| *c.ir_fed_from_s.lock().unwrap_or_else(|p| p.into_inner()));
            (r.id, View::new(r.ir, r.site_from_ir), fed_from_s)
        })
        .collect();
    let overtemp = scorer.overtemp(&over_temperature_truth(
        &world,
        &scenario,
        &ir_views,
        site_cfg.host.over_temperature_c,
        end_s,
    ));
    let mut report = build_report(
        &scenario,
        &world,
        &ctls,
        &shared,
        &final_snapshot,
        &site_cfg,
        &scores,
        &overtemp,
        &host_heat,
        &hot_spots,
        &held,
        &slot,
        end_s,
        wall_start.elapsed().as_secs_f64(),
    );
    report.fault_recovery = recovery.finish();
    (report.ray_miss_survey_m, report.ray_miss_refined_m) = crate::rig::ray_miss_rms_m(
        &rigs,
        &final_snapshot.devices,
        scenario.site.size_m,
        world.terrain(),
    );
    if let Some(c) = &construction {
        let views: Vec<View> = rigs
            .iter()
            .map(|r| View::new(r.rgb, r.site_from_rgb).on_terrain(world.terrain().clone()))
            .collect();
        let seeing = crate::progress_score::cameras_seeing(c, &views, 8);
        let lines = host::design_cmd::design_lines(&site_cfg).map_err(|e| format!("{e:#}"));
        report.progress = Some(crate::progress_score::score(
            c,
            &seeing,
            &progress_samples,
            shared.start_us,
            lines
                .as_deref()
                .map(|lines| crate::progress_score::Eq32Inputs {
                    site: &site_cfg,
                    lines,
                    supervisor: &scenario.supervisor,
                })
                .map_err(Clone::clone),
        ));
    }
    report.dead_cameras_reported = dead_cameras_reported;
    let link_stats: Vec<Arc<LinkStats>> = relays.values().map(|r| r.stats()).collect();
    Ok(RunOutcome {
        report,
        final_snapshot,
        site_toml,
        frames_tap_dropped: shared.tap_dropped.load(Ordering::Relaxed),
        messages_tapped: link_stats
            .iter()
            .map(|s| s.messages_tapped.load(Ordering::Relaxed))
            .sum(),
        messages_tap_dropped: link_stats
            .iter()
            .map(|s| s.messages_tap_dropped.load(Ordering::Relaxed))
            .sum(),
    })
}

/// Simulated seconds between host progress samples.
const PROGRESS_SAMPLE_S: f64 = 1.0;

/// A new host on the same site, options and database, listening on `addr` again (the old
/// listener may take a moment to close).
async fn restart_host(
    site: &site::SiteConfig,
    opts: host::HostOptions,
    addr: std::net::SocketAddr,
) -> Result<(host::Host, host::HostHandle), SimError> {
    let (host, handle) =
        host::Host::new(site.clone(), opts).map_err(|source| SimError::Host { source })?;
    let mut tries = 0;
    let listener = loop {
        match tokio::net::TcpListener::bind(addr).await {
            Ok(l) => break l,
            Err(source) if tries >= 100 => {
                handle.shutdown();
                return Err(SimError::Bind {
                    what: "host listener after a restart",
                    source,
                });
            }
            Err(_) => {
                tries += 1;
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    };
    tokio::spawn(host.clone().serve_tcp(listener));
    Ok((host, handle))
}

/// Per device, seq → digest of every report in the host's delivery journal (empty and
/// logged if it cannot be read: every made report then counts as lost).
fn read_host_journal(path: &std::path::Path, site: &str) -> BTreeMap<u16, BTreeMap<u64, u64>> {
    let mut out: BTreeMap<u16, BTreeMap<u64, u64>> = BTreeMap::new();
    match host::journal::read_reports(path, site) {
        Ok(rows) => {
            for (device, report) in rows {
                out.entry(device)
                    .or_default()
                    .insert(report.seq, report_digest(&report));
            }
        }
        Err(e) => tracing::error!(error = %e, "cannot read the host's journal"),
    }
    out
}

/// A health with nothing in it (before the box's first one).
fn empty_health() -> protocol::Health {
    protocol::Health {
        time_us: 0,
        uptime_s: 0,
        sources: Vec::new(),
        stage_fps_centi: Vec::new(),
        queue_depth: 0,
        queue_dropped: 0,
        buffer_len: 0,
        buffer_capacity: 0,
        buffer_overflowed: 0,
        board_temp_centi_c: None,
        last_ack_times_us: None,
    }
}

#[allow(clippy::too_many_arguments)]
fn build_report(
    scenario: &Scenario,
    world: &World,
    ctls: &[Arc<BoxCtl>],
    shared: &Shared,
    snap: &host::HostSnapshot,
    site: &site::SiteConfig,
    scores: &crate::score::Scores,
    overtemp: &crate::score::OverTempScores,
    host_heat: &[[f64; 3]],
    hot_spots: &[[f64; 3]],
    held: &BTreeMap<u16, BTreeMap<u64, u64>>,
    slot: &HostSlot,
    end_s: f64,
    wall_s: f64,
) -> Report {
    let mut boxes = Vec::new();
    let (
        mut sent,
        mut acked,
        mut lost,
        mut bytes,
        mut dets,
        mut rgb_bytes,
        mut processed,
        mut qdrop,
    ) = (0, 0, 0, 0, 0, 0, 0, 0);
    for c in ctls {
        let stats: Arc<LinkStats> = c.relay.stats();
        let lifetimes = c
            .lifetimes
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        let made = c.made.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let b_made = made.len() as u64;
        let b_sent: u64 = lifetimes.iter().map(|s| s.reports_sent).sum();
        let last_acked = lifetimes
            .iter()
            .map(|s| s.last_acked_seq)
            .max()
            .unwrap_or(0);
        let b_acked = stats.reports_acked();
        let overflowed = lifetimes
            .iter()
            .map(|s| s.buffer_overflowed)
            .max()
            .unwrap_or(0);
        let b_qdrop: u64 = lifetimes.iter().map(|s| s.queue_dropped).sum();
        let refused = stats.refused.load(Ordering::Relaxed);
        sent += b_sent;
        acked += b_acked;
        // The ruler: every report the box made must be in the host's journal with the same
        // bytes (a different report under a made seq is a reused seq: lost too).
        let empty = BTreeMap::new();
        let in_host = held.get(&c.rig.id).unwrap_or(&empty);
        let b_held = made.keys().filter(|s| in_host.contains_key(s)).count() as u64;
        let b_mismatched = made
            .iter()
            .filter(|(s, d)| in_host.get(s).is_some_and(|h| h != *d))
            .count() as u64;
        let b_unknown = in_host.keys().filter(|s| !made.contains_key(s)).count() as u64;
        let b_lost = made.len() as u64 - b_held + b_mismatched;
        if !refused {
            lost += b_lost;
        }
        let jumps_injected = scenario
            .faults
            .iter()
            .filter(|f| matches!(f, FaultSpec::ClockJump { box_id, .. } if *box_id == c.rig.id))
            .count() as u64;
        let jumps_detected = snap
            .devices
            .iter()
            .find(|d| d.device == c.rig.id)
            .map_or(0, |d| d.clock_jumps)
            + slot.jumps_of_dead_hosts(c.rig.id);
        bytes += stats.bytes_up.load(Ordering::Relaxed) + stats.bytes_down.load(Ordering::Relaxed);
        dets += stats.rgb_detections.load(Ordering::Relaxed);
        rgb_bytes += stats.rgb_report_bytes.load(Ordering::Relaxed);
        processed += b_made + lifetimes.iter().map(|s| s.process_failures).sum::<u64>();
        qdrop += b_qdrop;
        boxes.push(BoxReport {
            id: c.rig.id,
            link: match c.rig.spec.link {
                LinkKind::Tcp => "tcp".into(),
                LinkKind::Serial => "serial".into(),
            },
            reports_made: b_made,
            reports_sent: b_sent,
            reports_acked: b_acked,
            last_acked_seq: last_acked,
            buffer_overflowed: overflowed,
            queue_dropped: b_qdrop,
            connects: lifetimes.iter().map(|s| s.connects).sum(),
            link_errors: lifetimes.iter().map(|s| s.link_errors).sum(),
            lifetimes: lifetimes.len() as u32,
            bytes_up: stats.bytes_up.load(Ordering::Relaxed),
            bytes_down: stats.bytes_down.load(Ordering::Relaxed),
            corrupted_bytes: stats.corrupted_bytes.load(Ordering::Relaxed),
            refused,
            frames_untagged: c.untagged.load(Ordering::Relaxed),
            reports_in_host: b_held,
            reports_lost: b_lost,
            reports_mismatched: b_mismatched,
            reports_unknown_in_host: b_unknown,
            clock_jumps_injected: jumps_injected,
            clock_jumps_detected: jumps_detected,
            clock_offset_error_ms: snap
                .devices
                .iter()
                .find(|d| d.device == c.rig.id)
                .and_then(|d| d.clock_offset_us)
                .map(|est| {
                    let truth = c.clock.at_true_us(snap.time_us) as i64 - snap.time_us as i64;
                    (est - truth) as f64 / 1e3
                }),
        });
    }
    // CO2: host activity since it started vs truth over the same span.
    let since_s = (snap.activity.since_us as f64 - shared.start_us as f64) / 1e6;
    let snap_s = (snap.time_us as f64 - shared.start_us as f64) / 1e6;
    let t_end = snap_s.min(end_s.max(0.0));
    let truth_end = world.activity_until(t_end);
    let truth_start = world.activity_until(since_s.max(0.0));
    let worker_s_truth = (truth_end.worker_hours - truth_start.worker_hours) * 3600.0;
    let mut machine_truth: BTreeMap<String, f64> = BTreeMap::new();
    for ((kind, h1, _), (_, h0, _)) in truth_end
        .machine_hours
        .iter()
        .zip(&truth_start.machine_hours)
    {
        *machine_truth.entry(kind.clone()).or_insert(0.0) += (h1 - h0) * 3600.0;
    }
    let machine_seconds_host: f64 = snap.activity.machine_operating_seconds.values().sum();
    let machine_seconds_truth: f64 = machine_truth.values().sum();
    let co2_host = host_co2_t(snap, site);
    let co2_truth = co2::estimate_live_t(worker_s_truth, &machine_truth, &site.co2).ok();
    let co2_error_pct = match (co2_host, co2_truth) {
        (Some(h), Some(t)) => error_pct(h, t),
        _ => None,
    };
    let heat_error = if hot_spots.is_empty() {
        None
    } else {
        crate::score::heat_error(hot_spots, host_heat)
    };
    let dead_cameras = scenario
        .faults
        .iter()
        .filter_map(|f| match f {
            FaultSpec::CameraDead { box_id, camera, .. } => Some(format!(
                "{box_id}/{}",
                if *camera == CameraName::Rgb {
                    "rgb"
                } else {
                    "ir"
                }
            )),
            _ => None,
        })
        .collect();
    let dead_cameras_reported = snap
        .devices
        .iter()
        .flat_map(|d| {
            d.sources
                .iter()
                .filter(|s| s.state == "stalled" || s.state == "failed")
                .map(move |s| format!("{}/{}", d.device, s.camera))
        })
        .collect();
    let jumps_total = boxes.iter().map(|b| b.clock_jumps_detected).sum();
    Report {
        scenario: scenario.name.clone(),
        duration_s: end_s,
        wall_s,
        speed: scenario.speed,
        frames_processed: processed,
        frames_rendered: shared.frames_rendered.load(Ordering::Relaxed),
        frames_skipped_render: shared.frames_skipped.load(Ordering::Relaxed),
        frames_dropped_queue: qdrop,
        reports_sent: sent,
        reports_acked: acked,
        reports_lost: lost,
        bytes_on_wire: bytes,
        detections_sent: dets,
        bytes_per_detection: (dets > 0).then(|| rgb_bytes as f64 / dets as f64),
        worker_position_rmse_m: scores.worker_position_rmse_m,
        worker_position_rmse_2views_m: scores.worker_position_rmse_2views_m,
        worker_samples_by_detected_views: scores.worker_samples_by_detected_views,
        worker_recall_by_detected_views: scores.worker_recall_by_detected_views,
        worker_position_rmse_by_detected_views_m: scores.worker_position_rmse_by_detected_views_m,
        machine_position_rmse_m: scores.machine_position_rmse_m,
        gross_miss_rate: scores.gross_miss_rate,
        worker_gross_miss_rate: scores.worker_gross_miss_rate,
        machine_gross_miss_rate: scores.machine_gross_miss_rate,
        gross_miss_rate_host_up: scores.gross_miss_rate_host_up,
        worker_site_recall: scores.worker_site_recall,
        worker_site_samples: scores.worker_site_samples,
        heat_source_error_m: heat_error,
        // Set by the caller, which has the rigs.
        ray_miss_survey_m: None,
        ray_miss_refined_m: None,
        heat_source_precision: scores.heat_source_precision,
        heat_ghost_max_s: scores.heat_ghost_max_s,
        overtemp_alerts: overtemp.alerts,
        overtemp_alerts_false: overtemp.alerts_false,
        overtemp_alert_delay_s: overtemp.delay_s,
        overtemp_alert_after_start_s: overtemp.after_start_s,
        overtemp_spheres_unalerted: overtemp.spheres_unalerted,
        id_switches: scores.id_switches,
        mota: scores.mota,
        idf1: scores.idf1,
        motp_m: scores.motp_m,
        mot_by_class: scores
            .mot_by_class
            .iter()
            .map(|(c, m)| (c.clone(), MotClassReport::from(m)))
            .collect(),
        track_recall: scores.track_recall,
        track_recall_host_up: scores.track_recall_host_up,
        track_precision: scores.track_precision,
        co2_total_t: co2_host,
        co2_truth_t: co2_truth,
        co2_error_pct,
        host_p99_latency_ms: (snap.ingest.latency_p99_ms > 0.0)
            .then(|| snap.ingest.latency_p99_ms / scenario.speed),
        worker_seconds_host: snap.activity.worker_seconds,
        worker_seconds_truth: worker_s_truth,
        worker_seconds_error_pct: error_pct(snap.activity.worker_seconds, worker_s_truth),
        machine_seconds_host,
        machine_seconds_truth,
        machine_seconds_error_pct: error_pct(machine_seconds_host, machine_seconds_truth),
        snapshots_scored: scores.snapshots,
        worker_samples: scores.worker_samples,
        worker_samples_2views: scores.worker_samples_2views,
        machine_samples: scores.machine_samples,
        boxes,
        dead_cameras,
        dead_cameras_reported,
        clock_jumps_detected: jumps_total,
        heat_sources_truth: hot_spots.to_vec(),
        heat_sources_host: snap
            .heat_sources
            .iter()
            .map(|h| (h.position_m, h.views))
            .collect(),
        sessions_refused: snap.ingest.sessions_refused,
        fault_recovery: Vec::new(),
        inventory: inventory_score(scenario, snap),
        progress: None,
    }
}

/// The host's inventory against the scenario's static equipment (`None` without any).
fn inventory_score(
    scenario: &Scenario,
    snap: &host::HostSnapshot,
) -> Option<crate::inventory_score::InventoryScore> {
    use crate::inventory_score::{score_inventory, HostItem, TruthObject};
    if scenario.equipment.is_empty() {
        return None;
    }
    let truth: Vec<TruthObject> = scenario
        .equipment
        .iter()
        .map(|e| TruthObject {
            class: e.kind.clone(),
            position_m: e.position_m,
            // The highest point: a hot spot (a bushing) may stand above the body.
            // The object's own height, above its base: an unsurveyed plinth under it is not
            // part of it (a host that reads the top above its surveyed ground is off by the
            // plinth, and the score says so; review of the plinth change).
            height_m: e
                .hot_spot
                .as_ref()
                .map_or(e.size_m[2], |h| e.size_m[2].max(h.offset_m[2] + h.radius_m)),
        })
        .collect();
    let items: Vec<HostItem> = snap
        .inventory
        .iter()
        .map(|i| HostItem {
            id: i.id,
            class: i.class.clone(),
            position_m: [i.position_m[0], i.position_m[1]],
            height_m: i.height_m,
        })
        .collect();
    Some(score_inventory(&truth, &items))
}
