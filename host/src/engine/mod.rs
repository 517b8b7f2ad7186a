//! The fusion engine: a synchronous state machine fed by ingest (Hello, reports, health,
//! link events) and stepped with the host clock, and the [`HostSnapshot`]s it builds. No I/O
//! here except the optional SQLite store, so tests and the simulator can drive it directly
//! and deterministically.
//!
//! Fusion runs as stages, one module each, in this order for every frame set:
//! 1. [`frame_set`]: pending reports → a frame set (one frame per camera, one frame period);
//! 2. [`rays`]: detections and heat spots → site-frame rays, each at its capture time;
//! 3. [`objects`]: association across views → fixes (rays brought to the set's instant with
//!    the track's velocity) → tracker measurements, inventory fixes;
//!    Good multi-view worker fixes also feed [`extrinsics`], which refines each mast's
//!    surveyed rotation every few seconds (the next sets' rays use it);
//! 4. [`heat_fusion`]: heat rays → engine heat or static heat sources, over-temperature alerts;
//! 5. the tracker update (`crate::tracker`, which also takes out-of-sequence sets), then
//!    [`duplicates`]: one machine tracked twice is found in the set's boxes and dropped;
//! 6. [`per_track`]: operating states, activity, zones, history.

mod duplicates;
mod extrinsics;
mod frame_set;
mod heat_fusion;
mod objects;
mod per_track;
mod rays;

use crate::fusion::associate::AssocParams;
use crate::fusion::geom::{iso_from_wire, Ray, ViewGeom};
use crate::heat::HeatMap;
use crate::inventory::Inventory;
use crate::snapshot::*;
use crate::store::{Store, StoreError};
use crate::timesync::ClockSync;
use crate::tracker::{Tracker, TrackerParams};
use crate::zones::ZoneMonitor;
use frame_set::{Cadence, FrameSet, Pending};
use geometry::undistort::UndistortLens;
use nalgebra::{Isometry3, Vector3};
use protocol::{CameraCalibration, FrameReport, Health, Hello, SourceState};
use site::zones::HostSettings;
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};

/// Pending reports kept while waiting for the match window (oldest dropped, counted).
const MAX_PENDING: usize = 8192;
/// Alerts and zone events kept for snapshots.
const MAX_RECENT: usize = 256;
/// Capture times at or beyond this are garbage (2^62 µs ≈ year 146 000), µs.
const MAX_PLAUSIBLE_TIME_US: u64 = 1 << 62;
/// Longest a snapshot predicts a track past its state, µs.
const MAX_DISPLAY_PREDICTION_US: u64 = 1_000_000;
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
    /// The state of the box's report store (gaps, drops), after each handshake and Health.
    Delivery {
        device: u16,
        delivery: protocol::Delivery,
        recv_time_us: u64,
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
    /// Raw frame ↔ the image the reports are in, per camera kind: which boxes the frame
    /// edge cut ([`border_lens`]).
    lenses: [UndistortLens; 2],
    clock: ClockSync,
    link: LinkState,
    transport: String,
    last_seen_us: Option<u64>,
    health: Option<Health>,
    sessions: u64,
    refused: u64,
    /// The box's last store state.
    delivery: Option<protocol::Delivery>,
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

impl DeviceRt {
    fn new(name: String, jump_us: i64) -> Self {
        Self {
            name,
            hello: None,
            rgb: None,
            ir: None,
            lenses: [UndistortLens::identity(1, 1); 2],
            clock: ClockSync::new(jump_us),
            link: LinkState::Never,
            transport: String::new(),
            last_seen_us: None,
            health: None,
            sessions: 0,
            refused: 0,
            delivery: None,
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

/// A restarted host resumes stored tracks only if the newest stored row is at most this far
/// ahead of its clock, µs (see [`Engine::resume_tracks`]).
const RESUME_CLOCK_SKEW_US: u64 = 1_000_000;
/// Track ids are reserved in the store this many at a time, so a crash before the next write
/// reuses none that were given (see [`Store::write_tracker_state`]).
const TRACK_ID_BLOCK: u64 = 1_000;

/// Counters the delivery journal keeps and the engine shows.
pub type IngestCounters = BTreeMap<u16, crate::journal::DeviceDelivery>;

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
    if cal.distortion.iter().any(|d| !d.is_finite()) {
        return None;
    }
    Some(ViewGeom {
        camera: camera_of(cal),
        site_from_camera,
    })
}

/// The camera model a calibration describes (unchecked: callers validate what they need).
pub(crate) fn camera_of(cal: &CameraCalibration) -> geometry::Camera {
    geometry::Camera::new(
        cal.width,
        cal.height,
        geometry::Intrinsics {
            fx: cal.fx,
            fy: cal.fy,
            cx: cal.cx,
            cy: cal.cy,
        },
        geometry::Distortion::from_array(cal.distortion),
    )
}

/// How a camera's reported image relates to its raw frame, for telling boxes the frame edge
/// cut: the site file's raw calibration undistorted to the announced intrinsics when the box
/// announces an undistorted image of the same size; otherwise the reported image is the raw
/// frame (its own border is the frame edge).
pub fn border_lens(
    announced: &CameraCalibration,
    site: Option<&CameraCalibration>,
) -> UndistortLens {
    let identity = |c: &CameraCalibration| UndistortLens::identity(c.width.max(1), c.height.max(1));
    let Some(site) = site else {
        return identity(announced);
    };
    if announced.width == 0 {
        // No camera model in Hello: the reports are in the site file's raw frame.
        return identity(site);
    }
    let undistorted = announced.distortion.iter().all(|d| *d == 0.0);
    let raw_lens = site.distortion.iter().any(|d| *d != 0.0);
    let usable = site.width == announced.width
        && site.height == announced.height
        && site.fx.abs() > 1e-9
        && site.fy.abs() > 1e-9
        && site
            .distortion
            .iter()
            .chain(&[site.fx, site.fy, site.cx, site.cy])
            .all(|v| v.is_finite())
        && announced.fx.abs() > 1e-9
        && announced.fy.abs() > 1e-9;
    if !(undistorted && raw_lens && usable) {
        return identity(announced);
    }
    let raw = camera_of(site);
    // The box undistorts with its own copy of the calibration: only when Hello's intrinsics
    // are what this one gives (OpenCV alpha 0 or 1, as the edge uses, or the camera's own
    // matrix, as OpenCV's plain `undistort`) is it the same lens.
    let announced_k = camera_of(announced).k;
    let candidates = [0.0, 1.0].map(|alpha| {
        geometry::undistort::new_camera_matrix(&raw, alpha, (raw.width, raw.height)).0
    });
    let same = candidates.iter().chain([&raw.k]).any(|nk| {
        [
            nk.fx - announced_k.fx,
            nk.fy - announced_k.fy,
            nk.cx - announced_k.cx,
            nk.cy - announced_k.cy,
        ]
        .iter()
        .all(|d| d.abs() <= 0.5)
    });
    if !same {
        let k0 = candidates[0];
        tracing::warn!(
            "camera {}x{}: Hello's intrinsics (f {:.2} {:.2}, c {:.2} {:.2}) are not the site \
             file's calibration undistorted (alpha 0: f {:.2} {:.2}, c {:.2} {:.2}; a \
             recalibrated or swapped camera?): boxes cut by its raw frame edge are not told",
            announced.width,
            announced.height,
            announced_k.fx,
            announced_k.fy,
            announced_k.cx,
            announced_k.cy,
            k0.fx,
            k0.fy,
            k0.cx,
            k0.cy
        );
        return identity(announced);
    }
    UndistortLens::new(raw, announced_k)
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
    /// Re-identification by appearance and height (`crate::reid`).
    reid: crate::reid::Reid,
    /// Online refinement of the masts' surveyed rotations ([`extrinsics`]).
    extrinsics: extrinsics::ExtrinsicRefiner,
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
    /// Recent (time, ground position) of each machine track, for its displacement speed.
    recent_positions: HashMap<u64, VecDeque<(u64, nalgebra::Vector2<f64>)>>,
    /// Last time engine heat was seen on each machine track, host µs.
    engine_heat_us: HashMap<u64, u64>,
    /// Heat fixes (or mono heat rays) of the last frame set hot enough to be an engine
    /// (≥ ENGINE_MIN_C), for engine-hot checks.
    recent_heat: Vec<(Ray, Option<Vector3<f64>>)>,
    moving_rays: HashMap<(u16, String), VecDeque<MovingRay>>,
    activity: Activity,
    last_group_us: Option<u64>,
    history_due_us: HashMap<u64, u64>,
    /// Per track, the instant up to which its activity is booked, host µs.
    credited_until_us: HashMap<u64, u64>,
    /// Per machine track, operating seconds covered only by the engine-heat hold, booked
    /// once evidence comes back (see `operating_credit_s`).
    pending_operating_s: HashMap<u64, f64>,
    store: Option<Store>,
    store_errors: u64,
    unsaved_history: Vec<TrackView>,
    /// Highest track id the store has reserved (see [`TRACK_ID_BLOCK`]).
    track_ids_reserved_through: u64,
    unsaved_alerts: Vec<Alert>,
    reports_total: u64,
    reports_fused: u64,
    detections_total: u64,
    sessions_refused: u64,
    ingest: IngestCounters,
    started_us: u64,
    /// Per pair of machine tracks (lower id first), the consecutive frame sets in which one
    /// box explained both (`duplicates`).
    shadowed_sets: HashMap<(u64, u64), u32>,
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
            terrain: std::sync::Arc::new(site.terrain.clone()),
            max_range_m: 150.0,
        };
        let tracker = Tracker::new(TrackerParams {
            confirm_hits: s.confirm_hits.max(1),
            timeout_s: s.track_timeout_s,
            gate_chi2: s.gate_chi2,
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
            reid: crate::reid::Reid::from_env(),
            extrinsics: extrinsics::ExtrinsicRefiner::from_settings(site.host.refine_extrinsics),
            history_due_us: HashMap::new(),
            credited_until_us: HashMap::new(),
            pending_operating_s: HashMap::new(),
            store,
            store_errors: 0,
            unsaved_history: Vec::new(),
            track_ids_reserved_through: 0,
            unsaved_alerts: Vec::new(),
            reports_total: 0,
            reports_fused: 0,
            detections_total: 0,
            sessions_refused: 0,
            ingest: IngestCounters::default(),
            started_us: now_us,
            shadowed_sets: HashMap::new(),
            recent_positions: HashMap::new(),
            site_cals: site
                .devices
                .iter()
                .map(|d| (d.id, (d.rgb.to_calibration(), d.ir.to_calibration())))
                .collect(),
            settings: s,
        };
        engine.inventory.removed_after_us =
            (engine.settings.inventory_removed_after_s.max(0.0) * 1e6) as u64;
        // A restart continues the stored inventory: same ids for the same objects.
        let stored = engine
            .store
            .as_ref()
            .map(|st| st.inventory().and_then(|i| Ok((i, st.max_inventory_id()?))));
        match stored {
            Some(Ok((items, highest))) => engine.inventory.restore(&items, highest),
            Some(Err(e)) => {
                tracing::warn!(error = %e, "the stored inventory could not be read; ids start afresh")
            }
            None => {}
        }
        engine.resume_tracks(now_us);
        engine
    }

    /// A restart at `now_us` resumes the tracks that were live at the last store write and
    /// last seen within a track timeout of the newest history row, under their ids, if that
    /// row is at most a track timeout old and not in the future (a process restart: after a
    /// longer outage, or with the host clock stepped back behind the database, a resumed
    /// track would be a guess that takes another worker's fix, or freeze the tracker), and
    /// never gives a stored or reserved id to a new track: a restarted host numbered from 1
    /// again, so "worker 3"'s stored history and dwell became two people's, and every
    /// worker was re-confirmed from scratch. The boxes' buffered reports of the outage are
    /// fused after the restart, so a resumed track is followed through it.
    fn resume_tracks(&mut self, now_us: u64) {
        let Some(store) = self.store.as_ref() else {
            return;
        };
        let timeout_us = (self.tracker.params.timeout_s.max(0.0) * 1e6) as u64;
        let stored = store.max_track_id().and_then(|highest| {
            let newest = store.newest_history_us()?;
            let tracks = match newest {
                Some(t)
                    if t <= now_us.saturating_add(RESUME_CLOCK_SKEW_US)
                        && now_us <= t.saturating_add(timeout_us) =>
                {
                    store.tracks_seen_since(t.saturating_sub(timeout_us))?
                }
                Some(t) => {
                    tracing::info!(
                        newest_row_age_s = (now_us as f64 - t as f64) / 1e6,
                        "stored tracks are not resumed: the last write is older than a track \
                         timeout, or the clock is behind it"
                    );
                    Vec::new()
                }
                None => Vec::new(),
            };
            Ok((highest, tracks))
        });
        match stored {
            Ok((highest, tracks)) => {
                self.tracker.reserve_ids_through(highest);
                // A block is reserved at once: a process that crashes before its first write
                // gave ids too.
                let reserve = highest.saturating_add(TRACK_ID_BLOCK);
                let ids: Vec<u64> = tracks.iter().map(|t| t.id).collect();
                match self
                    .store
                    .as_mut()
                    .map(|st| st.write_tracker_state(reserve, &ids))
                {
                    Some(Ok(())) => self.track_ids_reserved_through = reserve,
                    Some(Err(e)) => tracing::warn!(error = %e, "track ids could not be reserved"),
                    None => {}
                }
                for t in &tracks {
                    let kind = self.kind_of(&t.class);
                    let group = self.group_of(&t.class);
                    let mut t = t.clone();
                    t.last_seen_us = t.last_seen_us.min(now_us);
                    t.first_seen_us = t.first_seen_us.min(t.last_seen_us);
                    self.tracker
                        .resume(&t, group, Self::footprint_radius_m(kind), now_us);
                }
                if !tracks.is_empty() {
                    tracing::info!(
                        tracks = tracks.len(),
                        highest_id = highest,
                        "tracks resumed from the store"
                    );
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "the stored tracks could not be read; track ids may repeat")
            }
        }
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

    /// Clears the alert key of every heat source whose alert ended (cooled, or forgotten),
    /// so it may alert again and the key set does not grow with every source ever alerted.
    fn end_heat_alerts(&mut self) {
        for id in self.heat.take_ended_alerts() {
            self.clear_alert(&format!("heat:{id}"));
        }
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
                // The intrinsics are the box's own (its reports are in the image Hello
                // describes: undistorted, new K); the pose is Hello's, else the site file's
                // survey. Only a Hello without a camera model takes the site file's whole.
                let view = |announced: &CameraCalibration, site: Option<&CameraCalibration>| {
                    let mut c = announced.clone();
                    if c.site_from_camera.is_none() {
                        c.site_from_camera = site.and_then(|s| s.site_from_camera);
                    }
                    view_from_calibration(&c, None).or_else(|| {
                        (announced.width == 0)
                            .then(|| site.and_then(|s| view_from_calibration(s, None)))
                            .flatten()
                    })
                };
                let (old_rgb, old_ir) = (rt.rgb, rt.ir);
                rt.rgb = view(&hello.rgb, site_cal.as_ref().map(|c| &c.0));
                rt.ir = view(&hello.ir, site_cal.as_ref().map(|c| &c.1));
                let resurveyed = old_rgb.is_some_and(|o| Some(o) != rt.rgb)
                    || old_ir.is_some_and(|o| Some(o) != rt.ir);
                rt.lenses = [
                    border_lens(&hello.rgb, site_cal.as_ref().map(|c| &c.0)),
                    border_lens(&hello.ir, site_cal.as_ref().map(|c| &c.1)),
                ];
                let jump = rt.clock.on_one_way(hello.time_us, host_time_us);
                rt.hello_us = Some(host_time_us);
                rt.hello = Some(*hello);
                rt.dead_alerted = false;
                if resurveyed {
                    self.extrinsics.forget(device);
                }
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
                if report.capture_time_us >= MAX_PLAUSIBLE_TIME_US {
                    // Beyond any clock (year > 100 000): garbage from the box, not a time to
                    // align (its i64 arithmetic would overflow). Counted, not fused.
                    self.pending_dropped += 1;
                    return;
                }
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
                // A report may come from the box's store long after capture (resent after an
                // outage): its time bounds a forward clock step only, never the offset.
                let jump = rt
                    .clock
                    .on_report_time(report.capture_time_us, recv_time_us);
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
            Input::Delivery {
                device,
                delivery,
                recv_time_us,
            } => {
                let rt = self.device(device);
                rt.last_seen_us = Some(recv_time_us);
                rt.delivery = Some(delivery);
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
        tracing::warn!(
            device,
            time_us,
            from_us,
            to_us,
            jumps,
            "clock jump detected"
        );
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

    /// Processes every frame set that has closed by `now_us` (host clock).
    pub fn step(&mut self, now_us: u64) {
        while let Some(set) = self.take_frame_set(now_us) {
            self.process_set(set, now_us);
        }
        self.periodic(now_us);
    }

    /// Runs the fusion stages on one frame set (see the module docs for the order).
    fn process_set(&mut self, set: FrameSet, now_us: u64) {
        let t_us = set.instant_us;
        if self.debug_fixes {
            if let Some(last) = self.last_group_us.filter(|&l| t_us + 20_000 < l) {
                eprintln!(
                    "LATE set t={t_us} {:.0} ms behind, {} reports",
                    (last - t_us) as f64 / 1e3,
                    set.size
                );
            }
        }
        let rays = self.rays_of(&set);
        let measurements = self.fix_objects(&rays, t_us);
        self.refine_extrinsics(t_us);
        self.fuse_heat(&rays, &measurements, t_us);
        if self.debug_fixes {
            for m in &measurements {
                eprintln!(
                    "FIX t={} {} [{:.2},{:.2}] views={} setsize={} hint={:?} sigma={:.2}",
                    t_us,
                    m.class,
                    m.point_m.x,
                    m.point_m.y,
                    m.views,
                    set.size,
                    m.track_hint,
                    crate::tracker::horizontal_sigma_m(&m.cov_m2)
                );
            }
        }
        self.update_tracks(t_us, &measurements);
        if self.debug_fixes {
            for t in &self.tracker.tracks {
                let (p, v) = (t.position(), t.velocity());
                eprintln!(
                    "TRK t={t_us} track {} {} state_t={} seen_t={} [{:.2},{:.2}] v=[{:.2},{:.2}] hits={}",
                    t.id, t.class, t.time_us, t.last_seen_us, p.x, p.y, v.x, v.y, t.hits
                );
            }
        }
        for t in self.drop_shadowed_machines(&rays, t_us) {
            self.forget_track(&t, t_us);
        }
        self.last_group_us = Some(t_us.max(self.last_group_us.unwrap_or(0)));
        self.update_per_track(t_us);
        self.record_fused(&set, now_us);
    }

    /// Stage 5: the tracker update, and the bookkeeping of tracks that died.
    fn update_tracks(&mut self, t_us: u64, measurements: &[crate::tracker::Measurement]) {
        let outcome = self.tracker.update(t_us, measurements);
        // reid hook: track looks, lost tracks, re-acquisition (may rename a new track).
        self.reid
            .after_update(&mut self.tracker, measurements, &outcome, t_us);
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
            self.forget_track(t, t_us);
        }
    }

    /// Everything the engine keeps per track, for a track that died.
    fn forget_track(&mut self, t: &crate::tracker::Track, t_us: u64) {
        let events = self.zones.forget(t_us, t.id, &t.class);
        self.push_events(events);
        self.operating.remove(&t.id);
        self.recent_positions.remove(&t.id);
        self.engine_heat_us.remove(&t.id);
        self.history_due_us.remove(&t.id);
        self.credited_until_us.remove(&t.id);
        self.pending_operating_s.remove(&t.id);
    }

    /// Counts the set as fused and records each report's receive → fused latency.
    fn record_fused(&mut self, set: &FrameSet, now_us: u64) {
        self.reports_fused += set.reports.len() as u64;
        for p in &set.reports {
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
                    self.forget_track(&t, now_us);
                }
            }
        }
        self.heat.expire(now_us);
        self.end_heat_alerts();
        // Only while the cameras report: a host whose boxes are all away removes nothing.
        if self
            .last_group_us
            .is_some_and(|t| now_us.saturating_sub(t) < 60_000_000)
        {
            self.inventory.mark_removed(now_us);
        }
    }

    /// Writes history, inventory and new alerts to the store (if any).
    pub fn flush_store(&mut self) -> Result<(), StoreError> {
        let Some(store) = self.store.as_mut() else {
            self.unsaved_history.clear();
            self.unsaved_alerts.clear();
            return Ok(());
        };
        let inventory = self.inventory.items();
        let merged = self.inventory.take_merged();
        // Ids are reserved a block ahead of the tracker, and the live tracks written, so a
        // restart reuses no id and resumes only tracks that were alive.
        let next_id = self.tracker.next_id();
        let reserve = if next_id + TRACK_ID_BLOCK / 2 > self.track_ids_reserved_through {
            next_id + TRACK_ID_BLOCK
        } else {
            self.track_ids_reserved_through
        };
        let live: Vec<u64> = self
            .tracker
            .tracks
            .iter()
            .filter(|t| t.confirmed)
            .map(|t| t.id)
            .collect();
        let result = store
            .write_batch(&self.unsaved_history, &inventory, &self.unsaved_alerts)
            .and_then(|()| store.mark_inventory_merged(&merged))
            .and_then(|()| store.write_tracker_state(reserve, &live));
        if result.is_ok() {
            self.track_ids_reserved_through = reserve;
        }
        if result.is_err() {
            self.inventory.keep_merged(merged);
        }
        match result {
            Ok(()) => {
                self.unsaved_history.clear();
                self.unsaved_alerts.clear();
            }
            Err(_) => {
                // Kept for the next write (a busy database, a full disk), within a bound.
                self.store_errors += 1;
                let excess = self.unsaved_history.len().saturating_sub(100_000);
                self.unsaved_history.drain(..excess);
                let excess = self.unsaved_alerts.len().saturating_sub(10_000);
                self.unsaved_alerts.drain(..excess);
            }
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

    /// A track as the snapshot shows it. With `at_us`, a track that is not lost is shown
    /// where it is predicted to be at that instant (at most `MAX_DISPLAY_PREDICTION_US` past
    /// its state): a report reaches the host a frame period or more after capture, and a
    /// map that shows where a worker was then is wrong by that latency times their speed.
    fn track_view(&self, id: u64, at_us: Option<u64>) -> Option<TrackView> {
        let t = self.tracker.tracks.iter().find(|t| t.id == id)?;
        let kind = self.kind_of(&t.class);
        let lost = self
            .last_group_us
            .is_some_and(|now| self.is_lost(t.last_seen_us, now));
        let p = match at_us {
            Some(at) if !lost && at > t.time_us => self
                .tracker
                .predicted_position(t, at.min(t.time_us + MAX_DISPLAY_PREDICTION_US)),
            _ => t.position(),
        };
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
            lost,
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
                    last_acked_seq: self.ingest.get(d).and_then(|i| i.acked),
                    reports_awaiting_gap: self.ingest.get(d).map_or(0, |i| i.held_above),
                    buffer_disk_full_dropped: rt.delivery.map_or(0, |v| v.disk_full_dropped),
                    buffer_corrupt_records: rt.delivery.map_or(0, |v| v.corrupt_records),
                    buffer_storage_errors: rt.delivery.map_or(0, |v| v.storage_errors),
                    sessions: rt.sessions,
                    refused: rt.refused,
                    mast_correction_deg: self.extrinsics.correction_deg(*d),
                    mast_correction_sigma_deg: self.extrinsics.correction_sigma_deg(*d),
                    mast_pose_blamed: self.extrinsics.pose_check(*d).map(|c| c.blamed),
                }
            })
            .collect();
        let tracks = self
            .tracker
            .tracks
            .iter()
            .filter_map(|t| self.track_view(t.id, Some(now_us)))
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
                duplicates: self.ingest.get(d).map_or(0, |i| i.duplicates),
                stored: self.ingest.get(d).map_or(0, |i| i.stored),
                latency_p99_ms: pct(&rt.latencies_ms, 0.99),
            })
            .collect::<Vec<_>>();
        let ingest = IngestMetrics {
            reports_total: self.reports_total,
            reports_per_s: per_device.iter().map(|d| d.reports_per_s).sum(),
            detections_total: self.detections_total,
            duplicates: self.ingest.values().map(|i| i.duplicates).sum(),
            dropped_fusion_lag: self.pending_dropped,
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
