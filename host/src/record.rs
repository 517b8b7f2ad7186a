//! MCAP recording of everything the host receives and derives, in schemas other tools read:
//! Foxglove's well-known protobuf schemas where one fits — `foxglove.SceneUpdate` for tracks
//! and heat sources (a 3D scene in the `site` frame), `foxglove.ImageAnnotations` for each
//! camera's boxes, `foxglove.LocationFix` for the site origin and every track in WGS84,
//! `foxglove.GeoJSON` for the inventory — and JSON with a JSON Schema for the raw reports,
//! health and alerts (`sitevision.*`, version in the schema name).
//!
//! The summary and index are written at [`Recorder::finish`]; a host that may lose power
//! should rotate files (a new [`Recorder`] per period: [`SharedRecorder::rotate`]).
//!
//! Retention: under a recording folder (`host run --record-dir`) files are named
//! [`recording_file_name`] and deleted by [`delete_old_recordings`] once their end time (the
//! file's modification time: its last write, the summary at finish) is older than the limit;
//! the file being written is never deleted.

use crate::engine::Input;
use crate::snapshot::{HostSnapshot, ObjectKind};
use foxglove::messages::{
    points_annotation, Color, CubePrimitive, GeoJson, ImageAnnotations, LocationFix, Point2,
    PointsAnnotation, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive,
    Timestamp, Vector3,
};
use foxglove::{Channel, Context, McapWriterHandle, PartialMetadata, RawChannel, Schema};
use protocol::{CameraKind, DeviceId, FrameReport, Health};
use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Version of the `sitevision.*` JSON channels; part of their schema names.
pub const RECORDING_VERSION: u32 = 1;

/// Errors of the recorder.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The MCAP file could not be created, written or finished.
    #[error("MCAP recording {path}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What the writer said.
        #[source]
        source: foxglove::FoxgloveError,
    },
    /// The recording folder could not be listed or a file in it removed.
    #[error("recording folder {path}: {source}")]
    Dir {
        /// The folder or file.
        path: PathBuf,
        /// What the OS said.
        #[source]
        source: std::io::Error,
    },
}

/// The name of the recording started at `start_us` (UTC µs) in a recording folder:
/// `host-YYYYMMDDTHHMMSSZ.mcap`, so the folder lists in time order.
pub fn recording_file_name(start_us: u64) -> String {
    let t = chrono::DateTime::from_timestamp_micros(start_us.min(i64::MAX as u64) as i64)
        .unwrap_or_default();
    format!("host-{}.mcap", t.format("%Y%m%dT%H%M%SZ"))
}

/// Whether `name` is one the host gives its recordings ([`recording_file_name`]:
/// `host-YYYYMMDDTHHMMSSZ.mcap`); retention deletes nothing else.
pub fn is_recording_file_name(name: &str) -> bool {
    let Some(stamp) = name
        .strip_prefix("host-")
        .and_then(|r| r.strip_suffix(".mcap"))
    else {
        return false;
    };
    let b = stamp.as_bytes();
    b.len() == 16
        && b[8] == b'T'
        && b[15] == b'Z'
        && b[..8].iter().chain(&b[9..15]).all(u8::is_ascii_digit)
}

/// Deletes the recordings in `dir` (only files named as the host names them,
/// [`is_recording_file_name`]; any other `*.mcap` is someone else's and kept) whose end time
/// (modification time) is before `before`, except `current` (the file being written);
/// returns the deleted paths.
pub fn delete_old_recordings(
    dir: &Path,
    before: std::time::SystemTime,
    current: Option<&Path>,
) -> Result<Vec<PathBuf>, RecordError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| RecordError::Dir { path, source }
    };
    let mut deleted = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        // No folder (unmounted, removed): no recording to delete.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(dir)(e)),
    };
    for entry in entries {
        let entry = entry.map_err(io(dir))?;
        let path = entry.path();
        let ours = entry
            .file_name()
            .to_str()
            .is_some_and(is_recording_file_name);
        if !ours || current.is_some_and(|c| same_file(c, &path)) {
            continue;
        }
        let meta = entry.metadata().map_err(io(&path))?;
        if !meta.is_file() {
            continue;
        }
        let ended = meta.modified().map_err(io(&path))?;
        if ended < before {
            match std::fs::remove_file(&path) {
                Ok(()) => deleted.push(path),
                // Deleted meanwhile by someone else: what we wanted.
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io(&path)(e)),
            }
        }
    }
    deleted.sort();
    Ok(deleted)
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// Writes one MCAP file.
pub struct Recorder {
    path: PathBuf,
    ctx: Arc<Context>,
    writer: Option<McapWriterHandle<BufWriter<File>>>,
    scene: Channel<SceneUpdate>,
    origin: Channel<LocationFix>,
    track_fixes: Channel<LocationFix>,
    inventory: Channel<GeoJson>,
    reports: Arc<RawChannel>,
    health: Arc<RawChannel>,
    alerts: Arc<RawChannel>,
    annotations: BTreeMap<(DeviceId, u8), Channel<ImageAnnotations>>,
    site_origin: (f64, f64, f64),
    enu: geometry::geo::EnuFrame,
    alerts_written: BTreeSet<u64>,
    last_entities: BTreeSet<String>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.path)
            .finish()
    }
}

fn json_schema(name: &str, title: &str) -> Schema {
    // A permissive JSON Schema: readers learn the field names from the documents; the
    // version is in the schema name.
    let text = format!(
        r#"{{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"{title}","type":"object"}}"#
    );
    Schema::new(name, "jsonschema", text.into_bytes())
}

fn stamp(time_us: u64) -> Timestamp {
    Timestamp::new(
        (time_us / 1_000_000) as u32,
        ((time_us % 1_000_000) * 1000) as u32,
    )
}

fn meta(time_us: u64) -> PartialMetadata {
    PartialMetadata {
        log_time: Some(time_us.saturating_mul(1000)),
    }
}

fn v3(p: [f64; 3]) -> Vector3 {
    Vector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

impl Recorder {
    /// Creates `path` and the channels; `origin` is the site origin (lat, lon deg; alt m).
    pub fn create(path: &Path, origin: (f64, f64, f64)) -> Result<Self, RecordError> {
        let err = |source| RecordError::Mcap {
            path: path.to_path_buf(),
            source,
        };
        let ctx = Context::new();
        let writer = ctx
            .mcap_writer()
            .create_new_buffered_file(path)
            .map_err(err)?;
        let raw = |topic: &str, name: &str, title: &str| {
            ctx.channel_builder(topic)
                .message_encoding("json")
                .schema(json_schema(name, title))
                .build_raw()
                .map_err(err)
        };
        let reports = raw(
            "/reports",
            &format!("sitevision.FrameReport.v{RECORDING_VERSION}"),
            "FrameReport as received",
        )?;
        let health = raw(
            "/health",
            &format!("sitevision.Health.v{RECORDING_VERSION}"),
            "Health as received",
        )?;
        let alerts = raw(
            "/alerts",
            &format!("sitevision.Alert.v{RECORDING_VERSION}"),
            "Alert raised by the host",
        )?;
        Ok(Self {
            path: path.to_path_buf(),
            scene: ctx.channel_builder("/site/scene").build(),
            origin: ctx.channel_builder("/site/origin").build(),
            track_fixes: ctx.channel_builder("/site/track_fixes").build(),
            inventory: ctx.channel_builder("/site/inventory").build(),
            ctx,
            writer: Some(writer),
            reports,
            health,
            alerts,
            annotations: BTreeMap::new(),
            site_origin: origin,
            enu: geometry::geo::EnuFrame::new(geometry::geo::Wgs84 {
                lat_deg: origin.0,
                lon_deg: origin.1,
                alt_m: origin.2,
            }),
            alerts_written: BTreeSet::new(),
            last_entities: BTreeSet::new(),
        })
    }

    /// Records a report as received (JSON) and its boxes as image annotations on
    /// `/box/<device>/<rgb|ir>/annotations` in the undistorted image of `width`×`height`.
    pub fn record_report(
        &mut self,
        device: DeviceId,
        receive_time_us: u64,
        report: &FrameReport,
        width: u32,
        height: u32,
    ) {
        let doc = serde_json::json!({ "device": device, "receive_time_us": receive_time_us, "report": report });
        self.reports
            .log_with_meta(doc.to_string().as_bytes(), meta(receive_time_us));
        let cam = match report.camera {
            CameraKind::Rgb => 0u8,
            CameraKind::Ir => 1u8,
        };
        let ctx = self.ctx.clone();
        let channel = self.annotations.entry((device, cam)).or_insert_with(|| {
            let name = if cam == 0 { "rgb" } else { "ir" };
            ctx.channel_builder(format!("/box/{device}/{name}/annotations"))
                .build()
        });
        let sx = f64::from(width) / 65535.0;
        let sy = f64::from(height) / 65535.0;
        let boxes = report
            .detections
            .iter()
            .map(|d| d.bbox)
            .chain(report.heat_spots.iter().map(|h| h.bbox));
        let points = boxes
            .map(|b| {
                let [x0, y0, x1, y1] = b.0.map(f64::from);
                PointsAnnotation {
                    timestamp: Some(stamp(report.capture_time_us)),
                    r#type: points_annotation::Type::LineLoop as i32,
                    points: vec![
                        Point2 {
                            x: x0 * sx,
                            y: y0 * sy,
                        },
                        Point2 {
                            x: x1 * sx,
                            y: y0 * sy,
                        },
                        Point2 {
                            x: x1 * sx,
                            y: y1 * sy,
                        },
                        Point2 {
                            x: x0 * sx,
                            y: y1 * sy,
                        },
                    ],
                    outline_color: Some(color(1.0, 0.6, 0.0, 1.0)),
                    thickness: 2.0,
                    ..Default::default()
                }
            })
            .collect();
        channel.log_with_meta(
            &ImageAnnotations {
                timestamp: Some(stamp(report.capture_time_us)),
                points,
                ..Default::default()
            },
            meta(receive_time_us),
        );
    }

    /// Records a Health message as received (JSON).
    pub fn record_health(&mut self, device: DeviceId, receive_time_us: u64, health: &Health) {
        let doc = serde_json::json!({ "device": device, "receive_time_us": receive_time_us, "health": health });
        self.health
            .log_with_meta(doc.to_string().as_bytes(), meta(receive_time_us));
    }

    /// Records what the host derived: the 3D scene (tracks as cubes/spheres with labels,
    /// heat sources as red spheres), WGS84 fixes per track, new alerts, and the inventory.
    pub fn record_snapshot(&mut self, snap: &HostSnapshot, inventory_geojson: &serde_json::Value) {
        let t = snap.time_us;
        let (lat, lon, alt) = self.site_origin;
        self.origin.log_with_meta(
            &LocationFix {
                timestamp: Some(stamp(t)),
                frame_id: "site".into(),
                latitude: lat,
                longitude: lon,
                altitude: alt,
                ..Default::default()
            },
            meta(t),
        );
        let mut entities = Vec::new();
        let mut ids = BTreeSet::new();
        for tr in snap.tracks.iter().filter(|tr| tr.confirmed) {
            let id = format!("track/{}", tr.id);
            ids.insert(id.clone());
            let (size, c) = match tr.kind {
                ObjectKind::Worker => ([0.5, 0.5, 1.8], color(0.15, 0.39, 0.92, 0.9)),
                ObjectKind::Machine => ([3.0, 2.0, 2.5], color(0.85, 0.47, 0.02, 0.9)),
                _ => ([1.0, 1.0, 1.0], color(0.4, 0.4, 0.4, 0.9)),
            };
            let centre = [
                tr.position_m[0],
                tr.position_m[1],
                tr.position_m[2] + size[2] / 2.0,
            ];
            let pose = Some(Pose {
                position: Some(v3(centre)),
                orientation: Some(Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
            });
            entities.push(SceneEntity {
                timestamp: Some(stamp(t)),
                frame_id: "site".into(),
                id,
                cubes: vec![CubePrimitive {
                    pose,
                    size: Some(v3(size)),
                    color: Some(c),
                }],
                texts: vec![TextPrimitive {
                    pose: Some(Pose {
                        position: Some(v3([centre[0], centre[1], centre[2] + size[2]])),
                        orientation: None,
                    }),
                    billboard: true,
                    font_size: 14.0,
                    scale_invariant: true,
                    color: Some(color(0.0, 0.0, 0.0, 1.0)),
                    text: format!("{} #{}", tr.class, tr.id),
                }],
                ..Default::default()
            });
            let fix = self
                .enu
                .wgs84_from_enu(&nalgebra::Vector3::from(tr.position_m));
            self.track_fixes.log_with_meta(
                &LocationFix {
                    timestamp: Some(stamp(t)),
                    frame_id: format!("track/{}", tr.id),
                    latitude: fix.lat_deg,
                    longitude: fix.lon_deg,
                    altitude: fix.alt_m,
                    ..Default::default()
                },
                meta(t),
            );
        }
        for h in &snap.heat_sources {
            let id = format!("heat/{}", h.id);
            ids.insert(id.clone());
            let red = if h.over_temperature { 1.0 } else { 0.6 };
            entities.push(SceneEntity {
                timestamp: Some(stamp(t)),
                frame_id: "site".into(),
                id,
                spheres: vec![SpherePrimitive {
                    pose: Some(Pose {
                        position: Some(v3(h.position_m)),
                        orientation: None,
                    }),
                    size: Some(v3([0.6, 0.6, 0.6])),
                    color: Some(color(red, 0.1, 0.1, 0.9)),
                }],
                ..Default::default()
            });
        }
        let deletions = self
            .last_entities
            .difference(&ids)
            .map(|id| foxglove::messages::SceneEntityDeletion {
                timestamp: Some(stamp(t)),
                r#type: foxglove::messages::scene_entity_deletion::Type::MatchingId as i32,
                id: id.clone(),
            })
            .collect();
        self.last_entities = ids;
        self.scene.log_with_meta(
            &SceneUpdate {
                deletions,
                entities,
            },
            meta(t),
        );
        for a in &snap.alerts {
            if self.alerts_written.insert(a.id) {
                if let Ok(doc) = serde_json::to_string(a) {
                    self.alerts.log_with_meta(doc.as_bytes(), meta(a.time_us));
                }
            }
        }
        self.inventory.log_with_meta(
            &GeoJson {
                geojson: inventory_geojson.to_string(),
            },
            meta(t),
        );
    }

    /// Writes the summary and index and closes the file.
    pub fn finish(mut self) -> Result<PathBuf, RecordError> {
        if let Some(w) = self.writer.take() {
            w.close().map_err(|source| RecordError::Mcap {
                path: self.path.clone(),
                source,
            })?;
        }
        Ok(self.path.clone())
    }
}

/// Image size `(width, height)` per (device, camera: 0 RGB, 1 IR), from each box's Hello.
type ImageSizes = BTreeMap<(DeviceId, u8), (u32, u32)>;

/// A recorder shared between the host's fusion task (which feeds it every input and
/// snapshot) and its owner (which finishes it).
#[derive(Debug, Clone)]
pub struct SharedRecorder {
    inner: Arc<Mutex<Option<Recorder>>>,
    image_sizes: Arc<Mutex<ImageSizes>>,
}

impl SharedRecorder {
    /// Shares `recorder`.
    pub fn new(recorder: Recorder) -> Self {
        Self {
            inner: Arc::new(Mutex::new(Some(recorder))),
            image_sizes: Arc::default(),
        }
    }

    fn with(&self, f: impl FnOnce(&mut Recorder)) {
        let mut guard = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(r) = guard.as_mut() {
            f(r);
        }
    }

    /// Records one input of the fusion engine (reports and health as received; the image
    /// sizes of each box's cameras come from its Hello).
    pub fn observe(&self, input: &Input) {
        let mut sizes = self.image_sizes.lock().unwrap_or_else(|e| e.into_inner());
        match input {
            Input::Connected { device, hello, .. } => {
                sizes.insert((*device, 0), (hello.rgb.width, hello.rgb.height));
                sizes.insert((*device, 1), (hello.ir.width, hello.ir.height));
            }
            Input::Report {
                device,
                report,
                recv_time_us,
            } => {
                let cam = if report.camera == CameraKind::Rgb {
                    0
                } else {
                    1
                };
                let (w, h) = sizes
                    .get(&(*device, cam))
                    .copied()
                    .unwrap_or((65535, 65535));
                self.with(|r| r.record_report(*device, *recv_time_us, report, w, h));
            }
            Input::Health {
                device,
                health,
                recv_time_us,
            } => {
                self.with(|r| r.record_health(*device, *recv_time_us, health));
            }
            _ => {}
        }
    }

    /// Records what the host derived at one instant.
    pub fn snapshot(&self, snap: &HostSnapshot, inventory_geojson: &serde_json::Value) {
        self.with(|r| r.record_snapshot(snap, inventory_geojson));
    }

    /// The file being written, if any.
    pub fn path(&self) -> Option<PathBuf> {
        let guard = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        guard.as_ref().map(|r| r.path.clone())
    }

    /// Continues in `next` and finishes the file written so far; returns the finished path.
    /// Nothing recorded is lost: the swap happens under the lock the fusion task writes with.
    pub fn rotate(&self, next: Recorder) -> Result<Option<PathBuf>, RecordError> {
        let old = self
            .inner
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .replace(next);
        old.map(Recorder::finish).transpose()
    }

    /// Finishes the file (later calls record nothing); returns its path.
    pub fn finish(&self) -> Result<Option<PathBuf>, RecordError> {
        let taken = self.inner.lock().unwrap_or_else(|e| e.into_inner()).take();
        taken.map(Recorder::finish).transpose()
    }
}
