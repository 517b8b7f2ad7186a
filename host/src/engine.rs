//! The fusion engine: a synchronous state machine fed by ingest (Hello, reports, health,
//! link events) and stepped with the host clock. It matches reports of different boxes within
//! the match window, turns detections into rays, associates them across cameras, fixes them
//! in 3D, feeds the tracker, zones, inventory and heat map, and builds [`HostSnapshot`]s.
//! No I/O here except the optional SQLite store, so tests and the simulator can drive it
//! directly and deterministically.

use crate::fusion::associate::{associate, fix_cluster, AssocParams, Observation};
use crate::fusion::geom::{iso_from_wire, Ray, ViewGeom};
use crate::heat::HeatMap;
use crate::inventory::Inventory;
use crate::snapshot::*;
use crate::store::{Store, StoreError};
use crate::timesync::ClockSync;
use crate::tracker::{Measurement, Tracker, TrackerParams};
use crate::zones::ZoneMonitor;
use nalgebra::{Isometry3, Vector3};
use protocol::{CameraCalibration, CameraKind, FrameReport, Health, Hello, SourceState};
use site::zones::HostSettings;
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};

/// Pending reports kept while waiting for the match window (oldest dropped, counted).
const MAX_PENDING: usize = 8192;
/// Alerts and zone events kept for snapshots.
const MAX_RECENT: usize = 256;
/// Latency samples kept for percentiles.
const MAX_LATENCIES: usize = 8192;
/// Assumed box-centre noise, pixels (sets the ray information).
pub const PIXEL_NOISE_PX: f64 = 2.0;
/// Assumed heat-spot centroid noise, pixels.
pub const CENTROID_NOISE_PX: f64 = 0.3;
/// Moving-camera rays kept per (device, class) for triangulation across frames.
const MAX_MOVING_RAYS: usize = 64;
/// Heat spots cooler than this are not an engine (a body is 37 °C at most), °C.
const ENGINE_MIN_C: f64 = 50.0;
/// How long engine heat seen on a machine keeps it `engine_hot`, µs: two IR frames at 2 fps.
const ENGINE_HEAT_HOLD_US: u64 = 1_000_000;

/// A ray of a moving camera kept for triangulation across frames: (ray, σ rad, time µs).
type MovingRay = (Ray, f64, u64);

/// Per-track values read before the per-track update: id, class, position, velocity, confirmed.
/// (id, class, position, velocity, confirmed, first seen µs, lost).
type TrackRow = (u64, String, Vector3<f64>, Vector3<f64>, bool, u64, bool);

/// What ingest tells the engine.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A session was established.
    Connected {
        device: u16,
        transport: String,
        hello: Box<Hello>,
        host_time_us: u64,
    },
    /// A new (not duplicate) report.
    Report {
        device: u16,
        report: Box<FrameReport>,
        recv_time_us: u64,
    },
    /// Box health.
    Health {
        device: u16,
        health: Box<Health>,
        recv_time_us: u64,
    },
    /// The host sent an ack (for the NTP exchange bookkeeping and display).
    AckSent {
        device: u16,
        seq: u32,
        host_time_us: u64,
    },
    /// A session ended.
    Disconnected { device: u16, host_time_us: u64 },
    /// A session was refused (wrong key, unknown device, bad hello).
    Refused {
        device: Option<u16>,
        peer: String,
        reason: String,
        host_time_us: u64,
    },
}

#[derive(Debug, Clone)]
struct DeviceRt {
    name: String,
    hello: Option<Hello>,
    rgb: Option<ViewGeom>,
    ir: Option<ViewGeom>,
    clock: ClockSync,
    link: LinkState,
    transport: String,
    last_seen_us: Option<u64>,
    health: Option<Health>,
    sessions: u64,
    refused: u64,
    last_acked_seq: Option<u32>,
    /// Host time of the last report per camera kind (which cameras are active).
    last_report_us: [Option<u64>; 2],
    /// Capture cadence per camera kind (which frame sets a camera is expected in).
    cadence: [Cadence; 2],
    /// Host time of the last Hello (session start).
    hello_us: Option<u64>,
    reports: u64,
    recent_recv_us: VecDeque<u64>,
    latencies_ms: VecDeque<f64>,
    dead_alerted: bool,
}

/// When a camera captures: its newest capture (host-aligned) and its frame period. An IR
/// camera at 2 fps beside an RGB camera at 4 fps is not in every frame set; without this the
/// sets it skips waited the full FRAME_SET_WAIT_US for it.
#[derive(Debug, Clone, Copy, Default)]
struct Cadence {
    last_capture_us: Option<u64>,
    period_us: Option<f64>,
}

impl Cadence {
    /// Notes a capture at `aligned_us`; out-of-order and repeated captures are ignored.
    fn observe(&mut self, aligned_us: u64) {
        if let Some(last) = self.last_capture_us {
            if aligned_us <= last {
                return;
            }
            let dt = (aligned_us - last) as f64;
            if dt < 2e6 {
                // Follows a faster rate quickly, a dropped frame (a double gap) slowly.
                self.period_us = Some(match self.period_us {
                    None => dt,
                    Some(p) if dt < p => 0.5 * p + 0.5 * dt,
                    Some(p) => 0.95 * p + 0.05 * dt,
                });
            }
        }
        self.last_capture_us = Some(aligned_us);
    }

    /// Whether a frame of this camera is due in the set of capture time `t0_us` (± window).
    /// Unknown cadence: due (the set waits, as before).
    fn due_in(&self, t0_us: u64, window_us: u64) -> bool {
        match (self.last_capture_us, self.period_us) {
            (Some(last), Some(p)) => {
                let next = last as f64 + p;
                next <= (t0_us + window_us) as f64 + 0.25 * p
            }
            _ => true,
        }
    }
}

impl DeviceRt {
    fn new(name: String, jump_us: i64) -> Self {
        Self {
            name,
            hello: None,
            rgb: None,
            ir: None,
            clock: ClockSync::new(jump_us),
            link: LinkState::Never,
            transport: String::new(),
            last_seen_us: None,
            health: None,
            sessions: 0,
            refused: 0,
            last_acked_seq: None,
            last_report_us: [None, None],
            cadence: [Cadence::default(); 2],
            hello_us: None,
            reports: 0,
            recent_recv_us: VecDeque::new(),
            latencies_ms: VecDeque::new(),
            dead_alerted: false,
        }
    }
}

#[derive(Debug, Clone)]
struct Pending {
    device: u16,
    report: FrameReport,
    aligned_us: u64,
    recv_us: u64,
}

/// Counters the ingest side keeps and the engine shows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct IngestCounters {
    pub duplicates: BTreeMap<u16, u64>,
    pub dropped: BTreeMap<u16, u64>,
    pub last_acked: BTreeMap<u16, u32>,
}

/// Geometry of one view from a calibration and an optional per-frame rig pose.
pub fn view_from_calibration(
    cal: &CameraCalibration,
    site_from_rig: Option<Isometry3<f64>>,
) -> Option<ViewGeom> {
    let site_from_camera = match (
        cal.site_from_camera
            .and_then(|p| iso_from_wire(p.translation_m, p.rotation_wxyz)),
        site_from_rig,
    ) {
        // Moving unit: the calibration pose (if any) is the camera in the rig frame.
        (Some(rig_from_camera), Some(rig)) => rig * rig_from_camera,
        (None, Some(rig)) => rig,
        (Some(fixed), None) => fixed,
        (None, None) => return None,
    };
    if cal.width == 0
        || cal.height == 0
        || cal.fx.abs() <= 1e-9
        || cal.fy.abs() <= 1e-9
        || !cal.fx.is_finite()
        || !cal.fy.is_finite()
    {
        return None;
    }
    Some(ViewGeom {
        width: cal.width,
        height: cal.height,
        fx: cal.fx,
        fy: cal.fy,
        cx: cal.cx,
        cy: cal.cy,
        site_from_camera,
    })
}

/// For this long after its Hello a box's cameras are expected in frame sets before their
/// first report, µs.
const STARTUP_WAIT_US: u64 = 2_000_000;

/// Longest a frame set waits, from its first report's arrival, for the other active
/// cameras' reports of the same instant, µs.
const FRAME_SET_WAIT_US: u64 = 400_000;

/// The fusion engine.
#[derive(Debug)]
pub struct Engine {
    site_id: String,
    /// Tracks not updated for longer than this are reported lost, µs.
    lost_after_us: u64,
    /// `HOST_DEBUG_FIXES` was set at start: print fixes, late sets, deaths, operating states.
    debug_fixes: bool,
    settings: HostSettings,
    params: AssocParams,
    devices: BTreeMap<u16, DeviceRt>,
    pending: VecDeque<Pending>,
    pending_dropped: u64,
    tracker: Tracker,
    zones: ZoneMonitor,
    inventory: Inventory,
    heat: HeatMap,
    alerts: VecDeque<Alert>,
    active_alert_keys: HashSet<String>,
    next_alert_id: u64,
    zone_events: VecDeque<ZoneEvent>,
    latencies_ms: VecDeque<f64>,
    operating: HashMap<u64, OperatingState>,
    /// Last time engine heat was seen on each machine track, host µs.
    engine_heat_us: HashMap<u64, u64>,
    /// Heat fixes (or mono heat rays) of the last frame set hot enough to be an engine
    /// (≥ ENGINE_MIN_C), for engine-hot checks.
    recent_heat: Vec<(Ray, Option<Vector3<f64>>)>,
    moving_rays: HashMap<(u16, String), VecDeque<MovingRay>>,
    activity: Activity,
    last_group_us: Option<u64>,
    history_due_us: HashMap<u64, u64>,
    /// Confirmed tracks whose tentative span (first seen → confirmed) is in the activity.
    activity_credited: HashSet<u64>,
    store: Option<Store>,
    store_errors: u64,
    unsaved_history: Vec<TrackView>,
    unsaved_alerts: Vec<Alert>,
    reports_total: u64,
    reports_fused: u64,
    detections_total: u64,
    sessions_refused: u64,
    ingest: IngestCounters,
    started_us: u64,
    /// Calibrations from the site file per device (rgb, ir), used when Hello has no pose.
    site_cals: BTreeMap<u16, (CameraCalibration, CameraCalibration)>,
}

impl Engine {
    /// An engine for a site; `store` keeps state across restarts when given.
    pub fn new(site: &site::SiteConfig, store: Option<Store>, now_us: u64) -> Self {
        let s = site.host.clone();
        let params = AssocParams {
            max_ray_distance_m: s.max_ray_distance_m,
            min_angle_deg: s.min_intersection_angle_deg,
            ground_z_m: 0.0,
            max_range_m: 150.0,
        };
        let tracker = Tracker::new(TrackerParams {
            confirm_hits: s.confirm_hits.max(1),
            timeout_s: s.track_timeout_s,
            gate_chi2: s.gate_chi2,
            accel_psd: 1.0,
            tentative_timeout_s: (s.track_timeout_s / 4.0).clamp(0.2, 0.5),
            ..TrackerParams::default()
        });
        let jump_us = (s.clock_jump_ms * 1000.0) as i64;
        let mut devices = BTreeMap::new();
        for d in &site.devices {
            devices.insert(d.id, DeviceRt::new(d.name.clone(), jump_us));
        }
        let mut engine = Self {
            site_id: site.site.id.clone(),
            params,
            devices,
            pending: VecDeque::new(),
            pending_dropped: 0,
            tracker,
            zones: ZoneMonitor::new(site.zones.clone(), s.dwell_event_s),
            inventory: Inventory::new(
                [
                    site.site.origin_lat_deg,
                    site.site.origin_lon_deg,
                    site.site.origin_alt_m,
                ],
                s.inventory_z_bounds_m,
                s.inventory_z_score,
            ),
            heat: HeatMap::new(s.heat_merge_radius_m, s.over_temperature_c),
            alerts: VecDeque::new(),
            active_alert_keys: HashSet::new(),
            next_alert_id: 1,
            zone_events: VecDeque::new(),
            latencies_ms: VecDeque::new(),
            operating: HashMap::new(),
            engine_heat_us: HashMap::new(),
            recent_heat: Vec::new(),
            moving_rays: HashMap::new(),
            activity: Activity {
                since_us: now_us,
                ..Default::default()
            },
            last_group_us: None,
            lost_after_us: (s.track_lost_after_s.max(0.0) * 1e6) as u64,
            debug_fixes: std::env::var_os("HOST_DEBUG_FIXES").is_some(),
            history_due_us: HashMap::new(),
            activity_credited: HashSet::new(),
            store,
            store_errors: 0,
            unsaved_history: Vec::new(),
            unsaved_alerts: Vec::new(),
            reports_total: 0,
            reports_fused: 0,
            detections_total: 0,
            sessions_refused: 0,
            ingest: IngestCounters::default(),
            started_us: now_us,
            site_cals: site
                .devices
                .iter()
                .map(|d| (d.id, (d.rgb.to_calibration(), d.ir.to_calibration())))
                .collect(),
            settings: s,
        };
        if let Some(store) = &engine.store {
            if let Ok(acks) = store.last_acked() {
                for (d, seq) in acks {
                    let jump = (engine.settings.clock_jump_ms * 1000.0) as i64;
                    engine
                        .devices
                        .entry(d)
                        .or_insert_with(|| DeviceRt::new(String::new(), jump))
                        .last_acked_seq = Some(seq);
                }
            }
        }
        engine
    }

    /// Last acked seq per device known at start (from the store).
    pub fn last_acked(&self) -> BTreeMap<u16, u32> {
        self.devices
            .iter()
            .filter_map(|(d, rt)| rt.last_acked_seq.map(|s| (*d, s)))
            .collect()
    }

    /// Kind of a site class from the settings' class lists.
    pub fn kind_of(&self, class: &str) -> ObjectKind {
        let s = &self.settings;
        if s.worker_classes.iter().any(|c| c == class) {
            ObjectKind::Worker
        } else if s.machine_classes.iter().any(|c| c == class) {
            ObjectKind::Machine
        } else if s.equipment_classes.iter().any(|c| c == class) {
            ObjectKind::Equipment
        } else {
            ObjectKind::Other
        }
    }

    /// Updates ingest-side counters shown in snapshots.
    pub fn set_ingest_counters(&mut self, counters: IngestCounters) {
        self.ingest = counters;
    }

    fn device(&mut self, device: u16) -> &mut DeviceRt {
        let jump = (self.settings.clock_jump_ms * 1000.0) as i64;
        self.devices
            .entry(device)
            .or_insert_with(|| DeviceRt::new(String::new(), jump))
    }

    // Each argument is one field of the alert; a builder would only add noise.
    #[allow(clippy::too_many_arguments)]
    fn raise(
        &mut self,
        time_us: u64,
        kind: AlertKind,
        key: String,
        message: String,
        device: Option<u16>,
        track_id: Option<u64>,
        position_m: Option<[f64; 3]>,
        temperature_c: Option<f64>,
    ) {
        if !self.active_alert_keys.insert(key.clone()) {
            return;
        }
        tracing::warn!(?kind, %message, "alert");
        let alert = Alert {
            id: self.next_alert_id,
            time_us,
            kind,
            key,
            message,
            device,
            track_id,
            position_m,
            temperature_c,
        };
        self.next_alert_id += 1;
        self.unsaved_alerts.push(alert.clone());
        self.alerts.push_back(alert);
        while self.alerts.len() > MAX_RECENT {
            self.alerts.pop_front();
        }
    }

    fn clear_alert(&mut self, key: &str) {
        self.active_alert_keys.remove(key);
    }

    /// Feeds one ingest input.
    pub fn handle(&mut self, input: Input) {
        match input {
            Input::Connected {
                device,
                transport,
                hello,
                host_time_us,
            } => {
                let site_cal = self.site_cals.get(&device).cloned();
                let rt = self.device(device);
                rt.link = LinkState::Connected;
                rt.transport = transport;
                rt.last_seen_us = Some(host_time_us);
                rt.sessions += 1;
                // The box's own calibration first; the site file's survey when Hello has no pose.
                rt.rgb = view_from_calibration(&hello.rgb, None).or_else(|| {
                    site_cal
                        .as_ref()
                        .and_then(|c| view_from_calibration(&c.0, None))
                });
                rt.ir = view_from_calibration(&hello.ir, None).or_else(|| {
                    site_cal
                        .as_ref()
                        .and_then(|c| view_from_calibration(&c.1, None))
                });
                let jump = rt.clock.on_one_way(hello.time_us, host_time_us);
                rt.hello_us = Some(host_time_us);
                rt.hello = Some(*hello);
                rt.dead_alerted = false;
                if let Some(j) = jump {
                    self.clock_jump(device, host_time_us, j.from_us, j.to_us);
                }
                self.clear_alert(&format!("silent:{device}"));
            }
            Input::Report {
                device,
                report,
                recv_time_us,
            } => {
                self.reports_total += 1;
                self.detections_total += report.detections.len() as u64;
                let rt = self.device(device);
                rt.last_seen_us = Some(recv_time_us);
                rt.link = LinkState::Connected;
                rt.reports += 1;
                rt.recent_recv_us.push_back(recv_time_us);
                while rt
                    .recent_recv_us
                    .front()
                    .is_some_and(|t| recv_time_us.saturating_sub(*t) > 5_000_000)
                    || rt.recent_recv_us.len() > 4096
                {
                    rt.recent_recv_us.pop_front();
                }
                rt.last_report_us[report.camera as usize] = Some(recv_time_us);
                let jump = rt.clock.on_one_way(report.capture_time_us, recv_time_us);
                let aligned_us = rt.clock.host_time_of(report.capture_time_us);
                rt.cadence[report.camera as usize].observe(aligned_us);
                if let Some(j) = jump {
                    self.clock_jump(device, recv_time_us, j.from_us, j.to_us);
                }
                if self.pending.len() >= MAX_PENDING {
                    self.pending.pop_front();
                    self.pending_dropped += 1;
                }
                // Keep the queue sorted by aligned time (reports mostly arrive in order).
                let pos = self
                    .pending
                    .iter()
                    .rposition(|p| p.aligned_us <= aligned_us)
                    .map_or(0, |i| i + 1);
                self.pending.insert(
                    pos,
                    Pending {
                        device,
                        report: *report,
                        aligned_us,
                        recv_us: recv_time_us,
                    },
                );
            }
            Input::Health {
                device,
                health,
                recv_time_us,
            } => {
                let rt = self.device(device);
                rt.last_seen_us = Some(recv_time_us);
                let mut jump = None;
                if let Some((t1, t2)) = health.last_ack_times_us {
                    if t1 <= recv_time_us && t2 <= health.time_us {
                        jump = rt.clock.on_exchange(t1, t2, health.time_us, recv_time_us);
                    }
                } else {
                    jump = rt.clock.on_one_way(health.time_us, recv_time_us);
                }
                let failed: Vec<String> = health
                    .sources
                    .iter()
                    .filter(|s| matches!(s.state, SourceState::Failed | SourceState::Stalled))
                    .map(|s| format!("{:?}", s.camera).to_lowercase())
                    .collect();
                rt.health = Some(*health);
                if let Some(j) = jump {
                    self.clock_jump(device, recv_time_us, j.from_us, j.to_us);
                }
                for cam in failed {
                    self.raise(
                        recv_time_us,
                        AlertKind::DeviceFault,
                        format!("source:{device}:{cam}"),
                        format!("device {device}: {cam} camera failed or stalled"),
                        Some(device),
                        None,
                        None,
                        None,
                    );
                }
            }
            Input::AckSent { device, seq, .. } => {
                let rt = self.device(device);
                rt.last_acked_seq = Some(rt.last_acked_seq.map_or(seq, |s| s.max(seq)));
            }
            Input::Disconnected {
                device,
                host_time_us,
            } => {
                let rt = self.device(device);
                rt.link = LinkState::Disconnected;
                let _ = host_time_us;
            }
            Input::Refused {
                device,
                peer,
                reason,
                host_time_us,
            } => {
                self.sessions_refused += 1;
                if let Some(d) = device {
                    self.device(d).refused += 1;
                }
                let who = device.map_or_else(|| peer.clone(), |d| format!("device {d}"));
                self.raise(
                    host_time_us,
                    AlertKind::AuthFailure,
                    format!("refused:{who}:{host_time_us}"),
                    format!("{who} refused: {reason}"),
                    device,
                    None,
                    None,
                    None,
                );
            }
        }
    }

    fn clock_jump(&mut self, device: u16, time_us: u64, from_us: i64, to_us: i64) {
        let jumps = self.devices.get(&device).map_or(0, |d| d.clock.jumps());
        self.raise(
            time_us,
            AlertKind::ClockJump,
            format!("clock:{device}:{jumps}"),
            format!(
                "device {device}: clock jumped by {:.3} s",
                (to_us - from_us) as f64 / 1e6
            ),
            Some(device),
            None,
            None,
            None,
        );
    }

    /// Processes every frame set whose match window has closed by `now_us` (host clock).
    pub fn step(&mut self, now_us: u64) {
        let window_us = self.settings.match_window_ms * 1000;
        while let Some(first) = self.pending.front() {
            let t0 = first.aligned_us;
            // Cameras active in the last second: a frame set is complete when each has one.
            let mut active: HashSet<(u16, u8)> = HashSet::new();
            for (d, rt) in &self.devices {
                if rt.link != LinkState::Connected {
                    continue;
                }
                // A box that just said Hello and has not reported yet is expected too: without
                // it the first sets closed with the first box alone, and its single-view fixes
                // of a long machine started duplicate tracks. Once it reports, only the cameras
                // that report count (a dead camera must not hold every set).
                let starting = rt.hello_us.is_some_and(|h| {
                    now_us.saturating_sub(h) < STARTUP_WAIT_US
                        && rt.last_report_us.iter().all(|t| t.is_none_or(|t| t < h))
                });
                for (k, t) in rt.last_report_us.iter().enumerate() {
                    if starting || t.is_some_and(|t| now_us.saturating_sub(t) < 1_000_000) {
                        active.insert((*d, k as u8));
                    }
                }
            }
            let mut in_group: HashSet<(u16, u8)> = HashSet::new();
            let mut end = 0;
            for p in self.pending.iter() {
                if p.aligned_us > t0 + window_us {
                    break;
                }
                in_group.insert((p.device, p.report.camera as u8));
                end += 1;
            }
            // A camera missing from the set has moved on when it already has a later report
            // pending (it dropped or skipped this frame): the set need not wait for it.
            let moved_on = |k: &(u16, u8)| {
                self.pending
                    .iter()
                    .skip(end)
                    .any(|p| (p.device, p.report.camera as u8) == *k)
            };
            // A camera whose next frame falls after this instant is not expected in the set.
            let due = |k: &(u16, u8)| {
                self.devices
                    .get(&k.0)
                    .and_then(|rt| rt.cadence.get(k.1 as usize))
                    .is_none_or(|c| c.due_in(t0, window_us))
            };
            let complete = active
                .iter()
                .all(|k| in_group.contains(k) || moved_on(k) || !due(k));
            // Reports reach the host after capture by the box's processing and link latency,
            // which varies per box: the wait for a set counts from the first report's arrival,
            // never from its capture time (that closed every set with one report).
            let first_recv_us = self
                .pending
                .iter()
                .take(end)
                .map(|p| p.recv_us)
                .min()
                .unwrap_or(now_us);
            let waited_out = now_us >= first_recv_us + (2 * window_us).max(FRAME_SET_WAIT_US);
            if !(complete || waited_out) {
                break;
            }
            let group: Vec<Pending> = self.pending.drain(..end).collect();
            self.process_group(group, now_us);
        }
        self.periodic(now_us);
    }

    fn process_group(&mut self, group: Vec<Pending>, now_us: u64) {
        let n = group.len() as f64;
        let t_us = (group.iter().map(|p| p.aligned_us as f64).sum::<f64>() / n.max(1.0)) as u64;
        if self.debug_fixes {
            if let Some(last) = self.last_group_us.filter(|&l| t_us + 20_000 < l) {
                eprintln!(
                    "LATE set t={t_us} {:.0} ms behind, {} reports",
                    (last - t_us) as f64 / 1e3,
                    group.len()
                );
            }
        }
        let mut obs: Vec<Observation> = Vec::new();
        let mut heat_obs: Vec<Observation> = Vec::new();
        let mut heat_temps: Vec<(f64, f64)> = Vec::new();
        let mut moving: Vec<(u16, Observation)> = Vec::new();
        let mut seen_views: HashSet<(u16, u8)> = HashSet::new();
        for (vi, p) in group.iter().enumerate() {
            if !seen_views.insert((p.device, p.report.camera as u8)) {
                // Two frames of one camera in one window: keep the first, the next waits.
                continue;
            }
            let Some(rt) = self.devices.get(&p.device) else {
                continue;
            };
            let Some(hello) = &rt.hello else { continue };
            let rig = p.report.site_from_rig.and_then(|r| {
                let q = r.rotation_wxyz;
                iso_from_wire(
                    r.translation_m,
                    [q[0] as f64, q[1] as f64, q[2] as f64, q[3] as f64],
                )
            });
            let cal = match p.report.camera {
                CameraKind::Rgb => &hello.rgb,
                CameraKind::Ir => &hello.ir,
            };
            let view = if rig.is_some() {
                view_from_calibration(cal, rig)
            } else {
                match p.report.camera {
                    CameraKind::Rgb => rt.rgb,
                    CameraKind::Ir => rt.ir,
                }
            };
            let Some(view) = view else { continue };
            for d in &p.report.detections {
                let Some(class) = hello.classes.get(d.class as usize) else {
                    continue;
                };
                let kind = self.kind_of(class);
                let [x0, y0, x1, y1] = d.bbox.0.map(f64::from);
                let cxq = (x0 + x1) / 2.0;
                let o = Observation {
                    view: vi,
                    class: class.clone(),
                    // Everything the detector boxes stands on the ground.
                    on_ground: true,
                    centre: view.ray_through_quantised(cxq, (y0 + y1) / 2.0),
                    foot: view.ray_through_quantised(cxq, y1),
                    top: view.ray_through_quantised(cxq, y0),
                    sigma_rad: PIXEL_NOISE_PX * view.rad_per_px(),
                    footprint_radius_m: match kind {
                        ObjectKind::Worker => 0.2,
                        ObjectKind::Machine => 1.0,
                        ObjectKind::Equipment => 0.5,
                        ObjectKind::Other => 0.3,
                    },
                    score: d.score as f64 / 255.0,
                };
                if rig.is_some() {
                    moving.push((p.device, o.clone()));
                }
                obs.push(o);
            }
            for h in &p.report.heat_spots {
                let [qx, qy] = h.centroid.0.map(f64::from);
                let ray = view.ray_through_quantised(qx, qy);
                heat_obs.push(Observation {
                    view: vi,
                    class: "heat".into(),
                    on_ground: false,
                    centre: ray,
                    foot: ray,
                    top: ray,
                    sigma_rad: CENTROID_NOISE_PX * view.rad_per_px(),
                    footprint_radius_m: 0.0,
                    score: 1.0,
                });
                heat_temps.push((h.peak_centi_c as f64 / 100.0, h.mean_centi_c as f64 / 100.0));
            }
        }

        // Objects: association, fixes, tracker.
        let seeded: Vec<&crate::tracker::Track> =
            self.tracker.tracks.iter().filter(|t| t.confirmed).collect();
        let seeds: Vec<(String, Vector3<f64>)> = seeded
            .iter()
            .map(|t| (t.class.clone(), self.tracker.predicted_position(t, t_us)))
            .collect();
        let seed_ids: Vec<u64> = seeded.iter().map(|t| t.id).collect();
        let clusters = associate(&obs, &self.params, &seeds);
        let mut measurements = Vec::new();
        let mut equipment_fixes = Vec::new();
        for c in &clusters {
            let Some(fix) = fix_cluster(&obs, c, &self.params) else {
                continue;
            };
            if self.kind_of(&fix.class) == ObjectKind::Equipment {
                // Equipment from fixed cameras: triangulated (or ground) fixes go to the inventory;
                // moving-camera single views are triangulated across frames below.
                let moving_only = c
                    .members
                    .iter()
                    .all(|&i| moving.iter().any(|(_, o)| o == &obs[i]));
                if !moving_only || fix.triangulated {
                    let p = fix.centre_m.unwrap_or(fix.point_m);
                    equipment_fixes.push((fix.class.clone(), p, fix.height_m));
                }
            }
            measurements.push(Measurement {
                class: fix.class.clone(),
                point_m: fix.point_m,
                cov_m2: fix.cov_m2,
                views: fix.views,
                extent_m: c
                    .members
                    .first()
                    .map_or(0.0, |&i| obs[i].footprint_radius_m),
                time_us: t_us,
                track_hint: c.seed.map(|k| seed_ids[k]),
            });
        }
        // Triangulation across frames of one moving camera (S2 Fig. 3.12).
        for (device, o) in moving {
            if self.kind_of(&o.class) != ObjectKind::Equipment {
                continue;
            }
            let key = (device, o.class.clone());
            let rays = self.moving_rays.entry(key).or_default();
            let mut best: Option<(f64, Vector3<f64>)> = None;
            for (r, sigma, _) in rays.iter() {
                if crate::fusion::geom::angle_deg(&r.dir, &o.centre.dir) < self.params.min_angle_deg
                {
                    continue;
                }
                if let Some(t) = crate::fusion::triangulate(
                    &[(*r, *sigma), (o.centre, o.sigma_rad)],
                    self.params.min_angle_deg,
                ) {
                    if t.rms_residual_m <= self.params.max_ray_distance_m / 2.0
                        && best.is_none_or(|b| t.rms_residual_m < b.0)
                    {
                        best = Some((t.rms_residual_m, t.point_m));
                    }
                }
            }
            rays.push_back((o.centre, o.sigma_rad, t_us));
            while rays.len() > MAX_MOVING_RAYS {
                rays.pop_front();
            }
            if let Some((_, p)) = best {
                equipment_fixes.push((o.class.clone(), p, None));
            }
        }
        for (class, p, h) in equipment_fixes {
            self.inventory.add_fix(t_us, &class, p, h);
        }

        // Heat sources. A warm spot on a tracked worker or machine is that object's own warmth
        // (a body, a running engine at 85 °C): it feeds the machine's operating state but is
        // not a heat source of the site, which are static by definition (else every path
        // leaves a trail of sources, and a driving machine a trail of over-temperature
        // alerts). Over-temperature alerts are for equipment.
        let bodies: Vec<(Vector3<f64>, f64, f64)> = self
            .tracker
            .tracks
            .iter()
            .filter(|t| t.confirmed)
            .filter_map(|t| {
                let p = self.tracker.predicted_position(t, t_us);
                match self.kind_of(&t.class) {
                    ObjectKind::Worker => Some((p, 0.6, 2.5)),
                    // Half the length of a 7 m truck plus margin: the engine may sit at either end.
                    ObjectKind::Machine => Some((p, 4.0, 5.0)),
                    _ => None,
                }
            })
            .collect();
        let on_body = |q: &Vector3<f64>| {
            bodies
                .iter()
                .any(|(p, r, h)| (q.xy() - p.xy()).norm() <= *r && q.z <= p.z + h)
        };
        let heat_clusters = associate(&heat_obs, &self.params, &[]);
        self.recent_heat.clear();
        for c in &heat_clusters {
            let peak = c
                .members
                .iter()
                .map(|&i| heat_temps[i].0)
                .fold(f64::MIN, f64::max);
            let mean = c.members.iter().map(|&i| heat_temps[i].1).sum::<f64>()
                / c.members.len().max(1) as f64;
            let Some(fix) = fix_cluster(&heat_obs, c, &self.params) else {
                // No 3D point (one view): the rays still tell a machine's engine is hot.
                for &i in &c.members {
                    if heat_temps[i].0 >= ENGINE_MIN_C {
                        self.recent_heat.push((heat_obs[i].centre, None));
                    }
                }
                continue;
            };
            // Below the ground: a ghost of two unrelated rays.
            if fix.point_m.z < self.params.ground_z_m - 0.5 {
                continue;
            }
            if !on_body(&fix.point_m) {
                let weight = 1.0 / fix.cov_m2.trace().max(1e-12);
                let (id, alert) =
                    self.heat
                        .add_fix(t_us, fix.point_m, weight, peak, mean, fix.views);
                if let Some((_, pos, temp)) = alert {
                    self.raise(
                        t_us,
                        AlertKind::OverTemperature,
                        format!("heat:{id}"),
                        format!("heat source #{id} at {:.1} °C", temp),
                        None,
                        None,
                        Some(pos),
                        Some(temp),
                    );
                }
            }
            if peak >= ENGINE_MIN_C {
                self.recent_heat
                    .push((heat_obs[c.members[0]].centre, Some(fix.point_m)));
            }
        }

        if self.debug_fixes {
            for m in &measurements {
                eprintln!(
                    "FIX t={} {} [{:.2},{:.2}] views={} groupsize={}",
                    t_us,
                    m.class,
                    m.point_m.x,
                    m.point_m.y,
                    m.views,
                    group.len()
                );
            }
        }
        let outcome = self.tracker.update(t_us, &measurements);
        for t in &outcome.died {
            if self.debug_fixes {
                eprintln!(
                    "DIED t={t_us} track {} {} hits={} confirmed={} unseen={:.2}s at [{:.2},{:.2}]",
                    t.id,
                    t.class,
                    t.hits,
                    t.confirmed,
                    t_us.saturating_sub(t.last_seen_us) as f64 / 1e6,
                    t.x[0],
                    t.x[1]
                );
            }
            let events = self.zones.forget(t_us, t.id, &t.class);
            self.push_events(events);
            self.operating.remove(&t.id);
            self.engine_heat_us.remove(&t.id);
            self.history_due_us.remove(&t.id);
            self.activity_credited.remove(&t.id);
        }

        // Per-track state: machine operating state, zones, history, activity.
        let dt_s = self
            .last_group_us
            .map_or(0.0, |l| (t_us.saturating_sub(l) as f64 / 1e6).min(1.0));
        self.last_group_us = Some(t_us.max(self.last_group_us.unwrap_or(0)));
        let tracks: Vec<TrackRow> = self
            .tracker
            .tracks
            .iter()
            .map(|t| {
                (
                    t.id,
                    t.class.clone(),
                    t.position(),
                    t.velocity(),
                    t.confirmed,
                    t.first_seen_us,
                    self.is_lost(t.last_seen_us, t_us),
                )
            })
            .collect();
        for (id, class, pos, vel, confirmed, first_seen_us, lost) in tracks {
            let kind = self.kind_of(&class);
            // The object was there while its track was tentative: once confirmed, that span
            // counts too (else every track start loses `confirm_hits` frames of activity).
            let tentative_s = if confirmed && self.activity_credited.insert(id) {
                (t_us.saturating_sub(first_seen_us) as f64 / 1e6 - dt_s).clamp(0.0, 5.0)
            } else {
                0.0
            };
            if kind == ObjectKind::Machine {
                let prev = self.operating.get(&id).copied().unwrap_or_default();
                let r = self.settings.engine_heat_radius_m;
                let engine_heat = self.recent_heat.iter().any(|(ray, fix)| match fix {
                    Some(p) => (p.xy() - pos.xy()).norm() <= r,
                    None => ray.distance_to(&(pos + Vector3::new(0.0, 0.0, 1.0))) <= r,
                });
                if engine_heat {
                    self.engine_heat_us.insert(id, t_us);
                }
                // A running engine is not seen in every frame set (IR runs slower than RGB, a
                // view may miss it): it counts as hot for ENGINE_HEAT_HOLD_US after it was seen.
                let engine_hot = self
                    .engine_heat_us
                    .get(&id)
                    .is_some_and(|&seen| t_us.saturating_sub(seen) <= ENGINE_HEAT_HOLD_US);
                // A lost machine is not observed: its velocity is an extrapolation and the heat
                // near its last fix is not its engine, so it keeps the state it was last seen in.
                let state = if lost {
                    prev
                } else {
                    OperatingState {
                        moving: vel.xy().norm() > self.settings.machine_moving_m_per_s,
                        engine_hot,
                    }
                };
                if self.debug_fixes && state != prev {
                    eprintln!(
                        "OPER t={t_us} track {id} {class} moving={} engine_hot={} lost={lost} speed={:.2} at [{:.2},{:.2}]",
                        state.moving,
                        state.engine_hot,
                        vel.xy().norm(),
                        pos.x,
                        pos.y
                    );
                }
                self.operating.insert(id, state);
                if confirmed && state.operating() {
                    *self
                        .activity
                        .machine_operating_seconds
                        .entry(class.clone())
                        .or_insert(0.0) += dt_s + tentative_s;
                }
            }
            if confirmed && kind == ObjectKind::Worker {
                self.activity.worker_seconds += dt_s + tentative_s;
            }
            if confirmed {
                let (events, alerts) =
                    self.zones
                        .observe(t_us, id, &class, kind, [pos.x, pos.y, pos.z]);
                self.push_events(events);
                for (k, key, msg, track, p) in alerts {
                    self.raise(t_us, k, key, msg, None, Some(track), Some(p), None);
                }
                let due = self.history_due_us.get(&id).copied().unwrap_or(0);
                if t_us >= due {
                    self.history_due_us
                        .insert(id, t_us + (self.settings.history_period_s * 1e6) as u64);
                    if let Some(v) = self.track_view(id) {
                        self.unsaved_history.push(v);
                    }
                }
            }
        }
        // Zone alerts are re-armed once the track has left the zone.
        let inside_keys: Vec<String> = self
            .active_alert_keys
            .iter()
            .filter(|k| k.starts_with("zone:"))
            .cloned()
            .collect();
        for k in inside_keys {
            let still = self
                .zone_events
                .iter()
                .rev()
                .find(|e| k == format!("zone:{}:{}", e.zone, e.track_id))
                .is_none_or(|e| e.kind != ZoneEventKind::Exit);
            if !still {
                self.active_alert_keys.remove(&k);
            }
        }

        self.reports_fused += group.len() as u64;
        for p in &group {
            let ms = now_us.saturating_sub(p.recv_us) as f64 / 1000.0;
            self.latencies_ms.push_back(ms);
            if let Some(rt) = self.devices.get_mut(&p.device) {
                rt.latencies_ms.push_back(ms);
                while rt.latencies_ms.len() > 512 {
                    rt.latencies_ms.pop_front();
                }
            }
        }
        while self.latencies_ms.len() > MAX_LATENCIES {
            self.latencies_ms.pop_front();
        }
    }

    fn push_events(&mut self, events: Vec<ZoneEvent>) {
        for e in events {
            self.zone_events.push_back(e);
        }
        while self.zone_events.len() > MAX_RECENT {
            self.zone_events.pop_front();
        }
    }

    /// Silence detection, track expiry without reports, heat expiry and store writes.
    fn periodic(&mut self, now_us: u64) {
        let silent_us = (self.settings.silent_after_s * 1e6) as u64;
        let mut newly_silent = Vec::new();
        for (d, rt) in self.devices.iter_mut() {
            if rt.link == LinkState::Connected
                && rt
                    .last_seen_us
                    .is_some_and(|t| now_us.saturating_sub(t) > silent_us)
            {
                rt.link = LinkState::Silent;
                newly_silent.push(*d);
            }
        }
        for d in newly_silent {
            self.raise(
                now_us,
                AlertKind::DeviceFault,
                format!("silent:{d}"),
                format!(
                    "device {d} silent for more than {:.0} s",
                    self.settings.silent_after_s
                ),
                Some(d),
                None,
                None,
                None,
            );
        }
        // Tracks of a scene nobody reports any more still die.
        if self.pending.is_empty() {
            let latest = self.last_group_us.unwrap_or(0);
            let grace = (self.settings.track_timeout_s * 1e6) as u64;
            if now_us > latest + grace {
                for t in self.tracker.expire(now_us.saturating_sub(grace / 2)) {
                    let events = self.zones.forget(now_us, t.id, &t.class);
                    self.push_events(events);
                }
            }
        }
        self.heat.expire(now_us);
    }

    /// Writes acks, history, inventory and new alerts to the store (if any).
    pub fn flush_store(
        &mut self,
        now_us: u64,
        acks: &BTreeMap<u16, u32>,
    ) -> Result<(), StoreError> {
        let Some(store) = self.store.as_mut() else {
            self.unsaved_history.clear();
            self.unsaved_alerts.clear();
            return Ok(());
        };
        let inventory = self.inventory.items();
        let result = store.write_batch(
            now_us,
            acks,
            &self.unsaved_history,
            &inventory,
            &self.unsaved_alerts,
        );
        self.unsaved_history.clear();
        self.unsaved_alerts.clear();
        if result.is_err() {
            self.store_errors += 1;
        }
        result
    }

    /// The store (for reports and tests).
    pub fn store(&self) -> Option<&Store> {
        self.store.as_ref()
    }

    /// A track last updated at `last_seen_us` is lost at `now_us` (kept, not claimed seen).
    fn is_lost(&self, last_seen_us: u64, now_us: u64) -> bool {
        now_us.saturating_sub(last_seen_us) > self.lost_after_us
    }

    fn track_view(&self, id: u64) -> Option<TrackView> {
        let t = self.tracker.tracks.iter().find(|t| t.id == id)?;
        let kind = self.kind_of(&t.class);
        let p = t.position();
        let v = t.velocity();
        let c = t.position_cov();
        let cov: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| c[(i, j)]));
        Some(TrackView {
            id: t.id,
            class: t.class.clone(),
            kind,
            position_m: [p.x, p.y, p.z],
            velocity_m_per_s: [v.x, v.y, v.z],
            position_cov_m2: cov,
            first_seen_us: t.first_seen_us,
            last_seen_us: t.last_seen_us,
            hits: t.hits,
            confirmed: t.confirmed,
            views: t.views,
            lost: self
                .last_group_us
                .is_some_and(|now| self.is_lost(t.last_seen_us, now)),
            operating: (kind == ObjectKind::Machine)
                .then(|| self.operating.get(&t.id).copied().unwrap_or_default()),
        })
    }

    /// Inventory items.
    pub fn inventory(&self) -> Vec<InventoryItem> {
        self.inventory.items()
    }

    /// The snapshot at `now_us`.
    pub fn snapshot(&self, now_us: u64) -> HostSnapshot {
        let devices = self
            .devices
            .iter()
            .map(|(d, rt)| {
                let cameras = rt
                    .hello
                    .as_ref()
                    .map(|h| {
                        [("rgb", &h.rgb, rt.rgb), ("ir", &h.ir, rt.ir)]
                            .into_iter()
                            .filter(|(_, cal, _)| cal.width > 0)
                            .map(|(kind, cal, view)| {
                                let (position_m, heading_deg) = match view {
                                    Some(v) => {
                                        let t = v.site_from_camera.translation.vector;
                                        let axis = v.site_from_camera.rotation * Vector3::z();
                                        (
                                            Some([t.x, t.y, t.z]),
                                            Some(
                                                axis.x.atan2(axis.y).to_degrees().rem_euclid(360.0),
                                            ),
                                        )
                                    }
                                    None => (None, None),
                                };
                                CameraView {
                                    kind: kind.into(),
                                    width: cal.width,
                                    height: cal.height,
                                    position_m,
                                    heading_deg,
                                    hfov_deg: 2.0
                                        * (cal.width as f64 / (2.0 * cal.fx.abs().max(1e-9)))
                                            .atan()
                                            .to_degrees(),
                                }
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                let h = rt.health.as_ref();
                DeviceStatus {
                    device: *d,
                    name: rt.name.clone(),
                    link: rt.link,
                    transport: rt.transport.clone(),
                    last_seen_us: rt.last_seen_us,
                    clock_offset_us: rt.clock.offset_us(),
                    clock_jumps: rt.clock.jumps(),
                    cameras,
                    sources: h
                        .map(|h| {
                            h.sources
                                .iter()
                                .map(|s| SourceView {
                                    camera: format!("{:?}", s.camera).to_lowercase(),
                                    state: format!("{:?}", s.state).to_lowercase(),
                                    fps: s.fps_centi as f64 / 100.0,
                                    frames_total: s.frames_total,
                                    frames_dropped: s.frames_dropped,
                                })
                                .collect()
                        })
                        .unwrap_or_default(),
                    buffer_len: h.map_or(0, |h| h.buffer_len),
                    buffer_overflowed: h.map_or(0, |h| h.buffer_overflowed),
                    queue_dropped: h.map_or(0, |h| h.queue_dropped),
                    board_temp_c: h
                        .and_then(|h| h.board_temp_centi_c)
                        .map(|t| t as f64 / 100.0),
                    uptime_s: h.map(|h| h.uptime_s),
                    last_acked_seq: self.ingest.last_acked.get(d).copied().or(rt.last_acked_seq),
                    sessions: rt.sessions,
                    refused: rt.refused,
                }
            })
            .collect();
        let tracks = self
            .tracker
            .tracks
            .iter()
            .filter_map(|t| self.track_view(t.id))
            .collect();
        let pct = |v: &VecDeque<f64>, q: f64| -> f64 {
            if v.is_empty() {
                return 0.0;
            }
            let mut s: Vec<f64> = v.iter().copied().collect();
            s.sort_by(f64::total_cmp);
            s[((s.len() - 1) as f64 * q).round() as usize]
        };
        let per_device = self
            .devices
            .iter()
            .map(|(d, rt)| DeviceIngest {
                device: *d,
                reports: rt.reports,
                reports_per_s: rate(&rt.recent_recv_us, now_us),
                duplicates: self.ingest.duplicates.get(d).copied().unwrap_or(0),
                dropped: self.ingest.dropped.get(d).copied().unwrap_or(0),
                latency_p99_ms: pct(&rt.latencies_ms, 0.99),
            })
            .collect::<Vec<_>>();
        let ingest = IngestMetrics {
            reports_total: self.reports_total,
            reports_per_s: per_device.iter().map(|d| d.reports_per_s).sum(),
            detections_total: self.detections_total,
            duplicates: self.ingest.duplicates.values().sum(),
            dropped_fusion_lag: self.ingest.dropped.values().sum::<u64>() + self.pending_dropped,
            sessions_refused: self.sessions_refused,
            latency_p50_ms: pct(&self.latencies_ms, 0.5),
            latency_p95_ms: pct(&self.latencies_ms, 0.95),
            latency_p99_ms: pct(&self.latencies_ms, 0.99),
            reports_fused: self.reports_fused,
            per_device,
        };
        HostSnapshot {
            site_id: self.site_id.clone(),
            time_us: now_us,
            devices,
            tracks,
            zone_events: self.zone_events.iter().cloned().collect(),
            alerts: self.alerts.iter().cloned().collect(),
            inventory: self.inventory.items(),
            heat_sources: self.heat.views(),
            ingest,
            activity: self.activity.clone(),
        }
    }

    /// Host time the engine started, UTC µs.
    pub fn started_us(&self) -> u64 {
        self.started_us
    }
}

/// Messages per second over the samples of the last 5 s.
fn rate(times_us: &VecDeque<u64>, now_us: u64) -> f64 {
    let recent = times_us
        .iter()
        .filter(|t| now_us.saturating_sub(**t) <= 5_000_000)
        .count();
    if recent < 2 {
        return recent as f64 / 5.0;
    }
    let first = times_us
        .iter()
        .copied()
        .find(|t| now_us.saturating_sub(*t) <= 5_000_000)
        .unwrap_or(now_us);
    let span_s = (now_us.saturating_sub(first) as f64 / 1e6).max(1.0);
    recent as f64 / span_s
}

#[cfg(test)]
mod tests {
    use super::Cadence;

    #[test]
    fn a_camera_at_half_the_rate_is_due_only_in_its_own_sets() {
        let mut ir = Cadence::default();
        assert!(ir.due_in(0, 40_000), "unknown cadence must wait");
        for k in 0..4u64 {
            ir.observe(k * 500_000);
        }
        // Last capture at 1.5 s: the RGB set at 1.75 s has no IR frame, the one at 2.0 s has.
        assert!(!ir.due_in(1_750_000, 40_000));
        assert!(ir.due_in(2_000_000, 40_000));
        // A dropped frame does not make the camera look slower at once.
        ir.observe(2_500_000);
        assert!(ir.due_in(3_000_000, 40_000));
    }
}
