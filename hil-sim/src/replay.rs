//! Replay of a `hil-sim record` file: every recorded frame goes through a real
//! `edge::pipeline::Pipeline` again (one per box, on its own thread) and, when the file holds
//! the boxes' FrameReports, what the pipeline finds is compared with what the box reported
//! for the same box, camera and capture time.
//!
//! What is compared, and why it can be exact:
//! - heat spots, always: IR frames are recorded as the °C field the box was given and the
//!   heat stage is pure image processing with default parameters (the simulator's boxes
//!   never apply a host `Config`), then the spots' geometry is mapped through the IR lens
//!   model of the scenario (without a scenario the replay cannot know the lens and compares
//!   raw-frame spots, which match only a distortion-free IR lens);
//! - mask statistics and detections, when the pipeline can be rebuilt as the simulator
//!   built it: from the scenario recorded in the file (or `--scenario`, with the recorded
//!   duration, which shapes the world's routes), [`crate::sim::build_box_pipeline`] gives the
//!   same undistortion and the same ground-truth detector, whose box noise and misses are
//!   seeded by (scenario seed, box, frame index read from the frame's tag) — no state but
//!   the tag unwrapping, so frames the box's queue dropped do not shift anything;
//! - with `--model` the detector is an ONNX model instead, so detections are counted, not
//!   compared (the recording's came from the scenario's detector).
//!
//! Frames without a report (dropped by the box's bounded queue, or still in flight when the
//! run stopped) and reports without a frame (the recorder's bounded tap dropped it) are
//! counted, not differences.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use edge::frame::Frame;
use edge::pipeline::{Pipeline, PipelineConfig};
use protocol::{CameraKind, DeviceId, FrameReport};

use crate::recording::{read_messages, RecordingError};
use crate::rig::build_rigs;
use crate::scenario::Scenario;
use crate::sitegen::site_classes;
use crate::world::World;

/// Errors of a replay.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recorded messages could not be read.
    #[error(transparent)]
    Messages(#[from] RecordingError),
    /// The frames could not be read.
    #[error("frames of {path}: {source}")]
    Frames {
        /// The file.
        path: PathBuf,
        /// The edge reader's error.
        #[source]
        source: edge::sources::SourceError,
    },
    /// `--scenario` did not load.
    #[error(transparent)]
    Scenario(#[from] crate::scenario::ScenarioError),
    /// A box's pipeline could not be rebuilt (ONNX runtime or model missing).
    #[error("pipeline of box {device}: {source}")]
    Pipeline {
        /// The box.
        device: DeviceId,
        /// Why.
        #[source]
        source: Box<crate::sim::SimError>,
    },
    /// The ONNX detector of `--model` could not be built.
    #[error("model {path}: {source}")]
    Model {
        /// The model file.
        path: PathBuf,
        /// Why.
        #[source]
        source: edge::detect::DetectError,
    },
    /// The recording names a box the scenario does not have.
    #[error("the recording has frames of box {device}, which the scenario does not have")]
    UnknownBox {
        /// The box.
        device: DeviceId,
    },
    /// A replay worker thread could not start or panicked.
    #[error("replay worker for box {device}: {reason}")]
    Worker {
        /// The box.
        device: DeviceId,
        /// What happened.
        reason: String,
    },
    /// The file holds no frames.
    #[error("{path} holds no frames")]
    NoFrames {
        /// The file.
        path: PathBuf,
    },
}

/// How to replay.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Scenario to rebuild the boxes' pipelines from, instead of the one in the file; its
    /// duration is replaced by the recorded one.
    pub scenario: Option<PathBuf>,
    /// ONNX model to detect with instead of the scenario's detector.
    pub model: Option<PathBuf>,
}

/// What one box's replay found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BoxReplay {
    /// RGB frames replayed.
    pub rgb_frames: u64,
    /// IR frames replayed.
    pub ir_frames: u64,
    /// Detections the replay found.
    pub detections: u64,
    /// Heat spots the replay found.
    pub heat_spots: u64,
    /// Frames the replay pipeline failed on.
    pub failures: u64,
    /// Frames with a recorded report whose compared fields are all equal.
    pub matched: u64,
    /// Frames with a recorded report that differs in a compared field.
    pub differing: u64,
    /// ... of which the heat spots differ.
    pub heat_differ: u64,
    /// ... of which the detections differ.
    pub detections_differ: u64,
    /// ... of which the mask statistics differ.
    pub mask_differ: u64,
    /// Frames the box made no (recorded) report of.
    pub frames_without_report: u64,
    /// Recorded reports whose frame is not in the file.
    pub reports_without_frame: u64,
    /// The first few differences, described.
    pub examples: Vec<String>,
}

/// What a replay found.
#[derive(Debug, Clone, Default)]
pub struct ReplaySummary {
    /// Per box.
    pub boxes: BTreeMap<DeviceId, BoxReplay>,
    /// Distinct FrameReports in the file (resends counted once).
    pub recorded_reports: u64,
    /// Whether detections were compared.
    pub compared_detections: bool,
    /// Whether mask statistics were compared.
    pub compared_masks: bool,
    /// Where the pipelines came from (for the printout).
    pub pipeline_source: String,
}

impl ReplaySummary {
    /// Frames compared equal, all boxes.
    pub fn matched(&self) -> u64 {
        self.boxes.values().map(|b| b.matched).sum()
    }

    /// Frames compared different, all boxes.
    pub fn differing(&self) -> u64 {
        self.boxes.values().map(|b| b.differing).sum()
    }
}

/// Recorded reports of one box by (camera, capture time).
type ReportsByFrame = HashMap<(CameraKind, u64), FrameReport>;

/// Most examples of differences kept per box.
const MAX_EXAMPLES: usize = 3;
/// Frames queued per box worker (the reader waits; a replay drops nothing).
const WORKER_QUEUE: usize = 2;

struct Rebuild {
    scenario: Scenario,
    world: Arc<World>,
    rigs: Vec<crate::rig::BoxRig>,
    classes: Vec<String>,
}

fn pipeline_for(
    device: DeviceId,
    rebuild: Option<&Rebuild>,
    opts: &ReplayOptions,
) -> Result<Pipeline, ReplayError> {
    let mut pipeline = match rebuild {
        Some(r) => {
            let rig = r
                .rigs
                .iter()
                .find(|g| g.id == device)
                .ok_or(ReplayError::UnknownBox { device })?;
            crate::sim::build_box_pipeline(&r.scenario, &r.world, rig, &r.classes, None)
                .map_err(|e| ReplayError::Pipeline {
                    device,
                    source: Box::new(e),
                })?
                .pipeline
        }
        None => Pipeline::new(PipelineConfig::default()),
    };
    if let Some(model) = &opts.model {
        let det =
            edge::detect::OrtDetector::new(&edge::detect::OrtDetectorConfig::new(model.clone()))
                .map_err(|source| ReplayError::Model {
                    path: model.clone(),
                    source,
                })?;
        pipeline = pipeline.with_detector(Box::new(det));
    }
    Ok(pipeline)
}

/// Which fields a replay compares.
#[derive(Debug, Clone, Copy)]
struct Compare {
    detections: bool,
    masks: bool,
}

fn describe(camera: CameraKind, time_us: u64, what: &str, got: String, want: String) -> String {
    format!("{camera:?} frame at {time_us} µs: {what} replayed {got}, recorded {want}")
}

/// One box's worker: processes its frames in order and compares.
fn replay_box(
    mut pipeline: Pipeline,
    mut reports: ReportsByFrame,
    frames: std::sync::mpsc::Receiver<Frame>,
    compare: Compare,
) -> BoxReplay {
    let mut out = BoxReplay::default();
    for frame in frames {
        match frame.camera {
            CameraKind::Rgb => out.rgb_frames += 1,
            CameraKind::Ir => out.ir_frames += 1,
        }
        let recorded = reports.remove(&(frame.camera, frame.capture_time_us));
        let content = match pipeline.process(&frame) {
            Ok(c) => c,
            Err(e) => {
                out.failures += 1;
                if recorded.is_some() {
                    out.differing += 1;
                    if out.examples.len() < MAX_EXAMPLES {
                        out.examples.push(format!(
                            "{:?} frame at {} µs: replay failed ({e}), the box reported",
                            frame.camera, frame.capture_time_us
                        ));
                    }
                }
                continue;
            }
        };
        out.detections += content.detections.len() as u64;
        out.heat_spots += content.heat_spots.len() as u64;
        let Some(want) = recorded else {
            out.frames_without_report += 1;
            continue;
        };
        let (cam, t) = (frame.camera, frame.capture_time_us);
        let mut diffs = Vec::new();
        if content.heat_spots != want.heat_spots {
            out.heat_differ += 1;
            diffs.push(describe(
                cam,
                t,
                "heat spots",
                format!("{:?}", content.heat_spots),
                format!("{:?}", want.heat_spots),
            ));
        }
        if compare.detections && content.detections != want.detections {
            out.detections_differ += 1;
            diffs.push(describe(
                cam,
                t,
                "detections",
                format!("{:?}", content.detections),
                format!("{:?}", want.detections),
            ));
        }
        if compare.masks && content.mask != want.mask {
            out.mask_differ += 1;
            diffs.push(describe(
                cam,
                t,
                "mask",
                format!("{:?}", content.mask),
                format!("{:?}", want.mask),
            ));
        }
        if diffs.is_empty() {
            out.matched += 1;
        } else {
            out.differing += 1;
            let room = MAX_EXAMPLES.saturating_sub(out.examples.len());
            out.examples.extend(diffs.into_iter().take(room));
        }
    }
    out.reports_without_frame = reports.len() as u64;
    out
}

/// Replays `path` (see the module docs).
pub fn replay(path: &Path, opts: &ReplayOptions) -> Result<ReplaySummary, ReplayError> {
    let recorded = read_messages(path)?;
    let scenario = match (&opts.scenario, recorded.scenario) {
        (Some(file), rec) => {
            let mut s = Scenario::load(file)?;
            if let Some(rec) = rec {
                s.duration_s = rec.duration_s;
            }
            Some((s, format!("scenario {}", file.display())))
        }
        (None, Some(rec)) => Some((rec, "the scenario recorded in the file".to_string())),
        (None, None) => None,
    };
    let rebuild = scenario.map(|(s, from)| {
        let world = Arc::new(World::new(&s));
        let rigs = build_rigs(&s);
        let classes = site_classes(&s);
        (
            Rebuild {
                scenario: s,
                world,
                rigs,
                classes,
            },
            from,
        )
    });
    let (rebuild, pipeline_source) = match rebuild {
        Some((r, from)) => (Some(r), from),
        None => (None, "default pipelines (no scenario)".to_string()),
    };
    let compare = Compare {
        detections: rebuild.is_some() && opts.model.is_none(),
        masks: rebuild.is_some(),
    };
    let mut by_box: BTreeMap<DeviceId, ReportsByFrame> = BTreeMap::new();
    let mut distinct = 0u64;
    for r in recorded.reports {
        let slot = by_box.entry(r.device).or_default();
        let key = (r.report.camera, r.report.capture_time_us);
        if let std::collections::hash_map::Entry::Vacant(v) = slot.entry(key) {
            v.insert(r.report);
            distinct += 1;
        }
    }

    let reader = edge::sources::mcap_frames::McapFrameReader::open(path).map_err(|source| {
        ReplayError::Frames {
            path: path.to_path_buf(),
            source,
        }
    })?;
    let mut summary = ReplaySummary {
        recorded_reports: distinct,
        compared_detections: compare.detections,
        compared_masks: compare.masks,
        pipeline_source,
        ..ReplaySummary::default()
    };
    std::thread::scope(|scope| -> Result<(), ReplayError> {
        let mut workers = BTreeMap::new();
        let mut result = Ok(());
        for item in reader {
            let rec = match item {
                Ok(rec) => rec,
                Err(source) => {
                    result = Err(ReplayError::Frames {
                        path: path.to_path_buf(),
                        source,
                    });
                    break;
                }
            };
            let device = rec.device.unwrap_or(0);
            if let std::collections::btree_map::Entry::Vacant(slot) = workers.entry(device) {
                let pipeline = match pipeline_for(device, rebuild.as_ref(), opts) {
                    Ok(p) => p,
                    Err(e) => {
                        result = Err(e);
                        break;
                    }
                };
                let reports = by_box.remove(&device).unwrap_or_default();
                let (tx, rx) = std::sync::mpsc::sync_channel::<Frame>(WORKER_QUEUE);
                let handle = std::thread::Builder::new()
                    .name(format!("replay-box{device}"))
                    .spawn_scoped(scope, move || replay_box(pipeline, reports, rx, compare))
                    .map_err(|e| ReplayError::Worker {
                        device,
                        reason: e.to_string(),
                    });
                match handle {
                    Ok(h) => {
                        slot.insert((tx, h));
                    }
                    Err(e) => {
                        result = Err(e);
                        break;
                    }
                }
            }
            if let Some((tx, _)) = workers.get(&device) {
                // A worker only hangs up by panicking; its join below reports that.
                let _ = tx.send(rec.frame);
            }
        }
        for (device, (tx, handle)) in workers {
            drop(tx);
            match handle.join() {
                Ok(b) => {
                    summary.boxes.insert(device, b);
                }
                Err(_) => {
                    result = result.and(Err(ReplayError::Worker {
                        device,
                        reason: "panicked".into(),
                    }))
                }
            }
        }
        result
    })?;
    // Boxes that reported but whose frames are all missing.
    for (device, reports) in by_box {
        summary
            .boxes
            .entry(device)
            .or_default()
            .reports_without_frame += reports.len() as u64;
    }
    if summary
        .boxes
        .values()
        .all(|b| b.rgb_frames + b.ir_frames == 0)
    {
        return Err(ReplayError::NoFrames {
            path: path.to_path_buf(),
        });
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::MessageChannels;
    use crate::relay::{Direction, TappedMessage};
    use edge::frame::{FrameData, ThermalImage};
    use protocol::{Header, Message};

    fn hot_frame(time_us: u64, index: u64, x0: u32) -> Frame {
        let (w, h) = (64u32, 48u32);
        let celsius = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if (x0..x0 + 8).contains(&x) && (10..18).contains(&y) {
                    75.0
                } else {
                    20.0
                }
            })
            .collect();
        Frame::new(
            CameraKind::Ir,
            time_us,
            index,
            FrameData::Thermal(ThermalImage {
                width: w,
                height: h,
                celsius,
            }),
        )
    }

    fn tapped(report: FrameReport) -> TappedMessage {
        let message = Message::FrameReport(report);
        TappedMessage {
            box_id: 2,
            direction: Direction::Up,
            relay_time_us: 5_000_000,
            header: Header::for_message(&message, 2, 1),
            message,
        }
    }

    /// Four frames: reported right, reported with the spot elsewhere, not reported, and
    /// reported twice (a resend); plus a report whose frame is missing.
    fn write_fixture(path: &Path) -> Vec<Frame> {
        let frames: Vec<Frame> = (0..4)
            .map(|i| hot_frame(1_000_000 + i * 200_000, i + 1, 5 + 10 * i as u32))
            .collect();
        let mut pipeline = Pipeline::new(PipelineConfig::default());
        let mut w = edge::sources::mcap_frames::McapFrameWriter::create(path).unwrap();
        let mut ch = MessageChannels::new();
        for (i, f) in frames.iter().enumerate() {
            w.write(2, f).unwrap();
            let mut report = pipeline.report(f, i as u64 + 1).unwrap();
            assert_eq!(report.heat_spots.len(), 1, "the fixture has one hot block");
            match i {
                1 => report.heat_spots[0].centroid.0[0] ^= 0x100,
                2 => continue,
                _ => {}
            }
            ch.write(w.mcap_writer(), &tapped(report.clone())).unwrap();
            if i == 3 {
                ch.write(w.mcap_writer(), &tapped(report)).unwrap();
            }
        }
        let orphan = pipeline.report(&hot_frame(9_000_000, 99, 30), 99).unwrap();
        ch.write(w.mcap_writer(), &tapped(orphan)).unwrap();
        w.finish().unwrap();
        frames
    }

    #[test]
    fn replay_matches_counts_and_describes_differences() {
        let path = std::env::temp_dir().join(format!("hil-sim-replay-{}.mcap", std::process::id()));
        write_fixture(&path);
        let s = replay(&path, &ReplayOptions::default()).unwrap();
        let text = crate::replay_cmd::render(&s);
        let strict = crate::replay_cmd::run(crate::replay_cmd::Args {
            file: path.clone(),
            scenario: None,
            model: None,
            strict: true,
        });
        std::fs::remove_file(&path).ok();
        assert!(
            !s.compared_detections && !s.compared_masks,
            "no scenario in the file"
        );
        assert_eq!(s.recorded_reports, 4, "the resend counts once");
        let b = &s.boxes[&2];
        assert_eq!(b.ir_frames, 4);
        assert_eq!(b.heat_spots, 4);
        assert_eq!((b.matched, b.differing, b.heat_differ), (2, 1, 1));
        assert_eq!(b.frames_without_report, 1);
        assert_eq!(b.reports_without_frame, 1);
        assert_eq!(b.examples.len(), 1);
        assert!(b.examples[0].contains("heat spots"), "{}", b.examples[0]);
        assert!(text.contains("total: 2 matched, 1 differing"), "{text}");
        assert!(strict.is_err(), "--strict fails on a difference");
    }

    #[test]
    fn a_file_without_frames_is_an_error_naming_it() {
        let path = std::env::temp_dir().join(format!("hil-sim-empty-{}.mcap", std::process::id()));
        let w = edge::sources::mcap_frames::McapFrameWriter::create(&path).unwrap();
        w.finish().unwrap();
        let e = replay(&path, &ReplayOptions::default()).unwrap_err();
        std::fs::remove_file(&path).ok();
        assert!(matches!(e, ReplayError::NoFrames { .. }), "{e}");
    }
}
