//! Protocol messages in a simulator recording: how `hil-sim record` writes, next to the
//! frames of `edge::sources::mcap_frames`, every message each box's link carried, and how
//! `hil-sim replay` reads them back.
//!
//! Channel format (one MCAP channel per box, direction and message kind):
//! - topic `/box/<id>/messages/<kind>` for box → host (`hello`, `handshake_init`,
//!   `handshake_finish`, `frame_report`, `health`, `delivery`, `bye`) and
//!   `/box/<id>/host_messages/<kind>` for host → box (`handshake_response`, `welcome`, `ack`,
//!   `config`, `denied`, `bye`), see [`message_topic`]; channel metadata `device`,
//!   `direction`, `kind`; sealed frames are read with the session keys the box's key log gave
//!   the relay (the Hello, which travels encrypted inside `handshake_finish`, is recorded as
//!   `hello` from the key log, counter 0);
//! - message encoding `json`, schema encoding `jsonschema`, schema name
//!   `sitevision.<Kind>.v<host::record::RECORDING_VERSION>` — the names the host recorder
//!   uses for the same messages (`sitevision.FrameReport.v1`, `sitevision.Health.v1`);
//! - document `{"device", "direction", "receive_time_us", "counter", "header_time_us",
//!   "<body key>": message}` where the body key is `report` for a FrameReport and `health`
//!   for a Health (as in the host's recording, whose documents are a subset of these) and the
//!   kind's name otherwise; `receive_time_us` is the simulated time the relay read the
//!   frame's last byte from the sender's side — the send time as near as the wire shows it
//!   (the relay reads before it applies delay and bandwidth faults, so the peer gets it
//!   later); log time = that, publish time = the message's own time (capture time of a
//!   report), both in ns.
//! - one more channel, `/hil-sim/scenario` (schema `sitevision.Scenario.v1`), holds the
//!   effective scenario as JSON once, so a replay can rebuild the exact ground-truth
//!   detectors and pipelines without being told the scenario.
//!
//! Why JSON and not the postcard bytes: reports are ~20–60 bytes against 1–3 MB per frame,
//! so size does not matter in these files; JSON is read by every MCAP tool (Foxglove, the
//! PyPI `mcap` reader the tests use) without knowing postcard or our envelope, and the wire
//! types' serde is exact in JSON (integers, quantised boxes as arrays), so replay compares
//! decoded values bit for bit. What is lost is the wire size, which the run report counts.
//! Messages are taken at the relay before any injected corruption, so the file says what
//! the box sent; a resent report appears once per sending.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Seek, Write};
use std::path::{Path, PathBuf};

use protocol::{DeviceId, FrameReport, Message, MessageKind};
use serde_json::{json, Value};

use crate::relay::{Direction, TappedMessage};
use crate::scenario::Scenario;

/// Topic of the recorded effective scenario.
pub const SCENARIO_TOPIC: &str = "/hil-sim/scenario";
/// Message encoding of every channel this module writes.
pub const MESSAGE_ENCODING: &str = "json";
/// Schema encoding of every channel this module writes.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// Largest message record accepted when reading (frames are read by the edge reader).
pub const MAX_RECORD_BYTES: usize = 64 << 20;

/// Errors writing or reading recorded messages.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The MCAP writer refused a schema, channel or message.
    #[error("MCAP write: {reason}")]
    Write {
        /// What the writer said.
        reason: String,
    },
    /// A recording could not be opened.
    #[error("cannot open {path}: {source}")]
    Open {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP reader failed (truncated or malformed file).
    #[error("reading {path}: {reason}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What the reader said.
        reason: String,
    },
    /// A recorded document does not hold what its channel says.
    #[error("{path}: message on {topic}: {reason}")]
    Document {
        /// The file.
        path: PathBuf,
        /// The channel's topic.
        topic: String,
        /// What is wrong.
        reason: String,
    },
}

/// Snake-case name of a message kind, as used in topics.
pub fn kind_name(kind: MessageKind) -> &'static str {
    match kind {
        MessageKind::Hello => "hello",
        MessageKind::Welcome => "welcome",
        MessageKind::HandshakeInit => "handshake_init",
        MessageKind::HandshakeResponse => "handshake_response",
        MessageKind::HandshakeFinish => "handshake_finish",
        MessageKind::Denied => "denied",
        MessageKind::FrameReport => "frame_report",
        MessageKind::Health => "health",
        MessageKind::Ack => "ack",
        MessageKind::Bye => "bye",
        MessageKind::Delivery => "delivery",
        MessageKind::ElementRegions => "element_regions",
        MessageKind::ElementEvidence => "element_evidence",
    }
}

/// Key of the message body in a document (`report` and `health` as in the host recording).
pub fn body_key(kind: MessageKind) -> &'static str {
    match kind {
        MessageKind::FrameReport => "report",
        other => kind_name(other),
    }
}

/// Schema name of a message kind, e.g. `sitevision.FrameReport.v1`.
pub fn schema_name(kind: MessageKind) -> String {
    format!("sitevision.{kind:?}.v{}", host::record::RECORDING_VERSION)
}

/// Topic of one box's messages of one kind and direction.
pub fn message_topic(device: DeviceId, direction: Direction, kind: MessageKind) -> String {
    let side = match direction {
        Direction::Up => "messages",
        Direction::Down => "host_messages",
    };
    format!("/box/{device}/{side}/{}", kind_name(kind))
}

fn direction_name(direction: Direction) -> &'static str {
    match direction {
        Direction::Up => "up",
        Direction::Down => "down",
    }
}

/// The JSON Schema text of a kind's documents: the envelope fields are spelled out, the
/// body is the wire type's serde form (field names as in `protocol::messages`).
pub fn schema_text(kind: MessageKind) -> String {
    let key = body_key(kind);
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": format!("{kind:?} as it crossed a box's link (hil-sim recording)"),
        "type": "object",
        "required": ["device", "direction", "receive_time_us", "counter", "header_time_us", key],
        "properties": {
            "device": {"type": "integer", "description": "box id"},
            "direction": {"enum": ["up", "down"], "description": "up: box → host"},
            "receive_time_us": {"type": "integer", "description": "simulated UTC µs the relay read it off the sender's side (≈ send time)"},
            "counter": {"type": "integer", "description": "envelope frame counter"},
            "header_time_us": {"type": "integer", "description": "envelope time, UTC µs (0: none)"},
            key: {"type": "object", "description": format!("protocol::{kind:?}")},
        }
    })
    .to_string()
}

fn body_json(message: &Message) -> Value {
    let v = match message {
        Message::Hello(m) => serde_json::to_value(m),
        Message::HandshakeInit(m) | Message::HandshakeResponse(m) | Message::HandshakeFinish(m) => {
            serde_json::to_value(m)
        }
        Message::Welcome(m) => serde_json::to_value(m),
        Message::Denied(m) => serde_json::to_value(m),
        Message::FrameReport(m) => serde_json::to_value(m),
        Message::Health(m) => serde_json::to_value(m),
        Message::Ack(m) => serde_json::to_value(m),
        Message::Bye(m) => serde_json::to_value(m),
        Message::Delivery(m) => serde_json::to_value(m),
        Message::ElementRegions(m) => serde_json::to_value(m),
        Message::ElementEvidence(m) => serde_json::to_value(m),
    };
    // Plain data with string keys: serialising to a JSON value cannot fail.
    v.unwrap_or(Value::Null)
}

/// The JSON document of one tapped message (layout in the module docs).
pub fn document(t: &TappedMessage) -> Value {
    let kind = t.message.kind();
    let mut doc = json!({
        "device": t.box_id,
        "direction": direction_name(t.direction),
        "receive_time_us": t.relay_time_us,
        "counter": t.header.counter,
        "header_time_us": t.header.time_us,
    });
    if let Value::Object(map) = &mut doc {
        map.insert(body_key(kind).to_string(), body_json(&t.message));
    }
    doc
}

/// The message channels of one recording, registered on first use.
#[derive(Debug, Default)]
pub struct MessageChannels {
    channels: HashMap<(DeviceId, Direction, MessageKind), u16>,
    sequence: u32,
    /// Messages written.
    pub written: u64,
}

fn write_err(e: mcap::McapError) -> RecordingError {
    RecordingError::Write {
        reason: e.to_string(),
    }
}

impl MessageChannels {
    /// No channels yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Writes one tapped message to its channel of `writer`.
    pub fn write<W: Write + Seek>(
        &mut self,
        writer: &mut mcap::Writer<W>,
        t: &TappedMessage,
    ) -> Result<(), RecordingError> {
        let kind = t.message.kind();
        let key = (t.box_id, t.direction, kind);
        let channel_id = match self.channels.get(&key) {
            Some(id) => *id,
            None => {
                let schema_id = writer
                    .add_schema(
                        &schema_name(kind),
                        SCHEMA_ENCODING,
                        schema_text(kind).as_bytes(),
                    )
                    .map_err(write_err)?;
                let metadata = BTreeMap::from([
                    ("device".to_string(), t.box_id.to_string()),
                    (
                        "direction".to_string(),
                        direction_name(t.direction).to_string(),
                    ),
                    ("kind".to_string(), kind_name(kind).to_string()),
                ]);
                let id = writer
                    .add_channel(
                        schema_id,
                        &message_topic(t.box_id, t.direction, kind),
                        MESSAGE_ENCODING,
                        &metadata,
                    )
                    .map_err(write_err)?;
                self.channels.insert(key, id);
                id
            }
        };
        let log_ns = t.relay_time_us.saturating_mul(1000);
        let own_us = t.message.time_us().unwrap_or(t.relay_time_us);
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_ns,
            publish_time: own_us.saturating_mul(1000),
        };
        writer
            .write_to_known_channel(&header, document(t).to_string().as_bytes())
            .map_err(write_err)?;
        self.written += 1;
        Ok(())
    }
}

/// Writes the effective scenario (the one whose world, rigs and detectors made the frames)
/// on [`SCENARIO_TOPIC`], logged at `time_us`.
pub fn write_scenario<W: Write + Seek>(
    writer: &mut mcap::Writer<W>,
    scenario: &Scenario,
    time_us: u64,
) -> Result<(), RecordingError> {
    let text = serde_json::to_string(scenario).map_err(|e| RecordingError::Write {
        reason: format!("scenario as JSON: {e}"),
    })?;
    let schema = json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "hil-sim scenario as run (hil-sim/SCENARIOS.md)",
        "type": "object"
    })
    .to_string();
    let schema_id = writer
        .add_schema("sitevision.Scenario.v1", SCHEMA_ENCODING, schema.as_bytes())
        .map_err(write_err)?;
    let channel_id = writer
        .add_channel(
            schema_id,
            SCENARIO_TOPIC,
            MESSAGE_ENCODING,
            &BTreeMap::new(),
        )
        .map_err(write_err)?;
    let ns = time_us.saturating_mul(1000);
    writer
        .write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: 0,
                log_time: ns,
                publish_time: ns,
            },
            text.as_bytes(),
        )
        .map_err(write_err)
}

/// One recorded FrameReport.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedReport {
    /// The box that sent it.
    pub device: DeviceId,
    /// When the relay read it, simulated UTC µs.
    pub receive_time_us: u64,
    /// The report as sent.
    pub report: FrameReport,
}

/// What a recording holds besides frames.
#[derive(Debug, Clone, Default)]
pub struct RecordedMessages {
    /// The effective scenario, if recorded.
    pub scenario: Option<Scenario>,
    /// Every FrameReport box → host, in file order (resends included).
    pub reports: Vec<RecordedReport>,
    /// Messages per topic.
    pub counts: BTreeMap<String, u64>,
}

/// Reads the scenario and every recorded message of `path` (frame channels are skipped).
pub fn read_messages(path: &Path) -> Result<RecordedMessages, RecordingError> {
    let file = File::open(path).map_err(|source| RecordingError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let options =
        mcap::sans_io::LinearReaderOptions::default().with_record_length_limit(MAX_RECORD_BYTES);
    let reader = mcap::io::MessageReader::new_with_options(BufReader::new(file), options);
    let mut out = RecordedMessages::default();
    let doc_err = |topic: &str, reason: String| RecordingError::Document {
        path: path.to_path_buf(),
        topic: topic.to_string(),
        reason,
    };
    for item in reader {
        let m = item.map_err(|e| RecordingError::Read {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        if m.channel.message_encoding != MESSAGE_ENCODING {
            continue;
        }
        let topic = m.channel.topic.as_str();
        *out.counts.entry(topic.to_string()).or_default() += 1;
        if topic == SCENARIO_TOPIC {
            let s: Scenario = serde_json::from_slice(&m.data)
                .map_err(|e| doc_err(topic, format!("scenario: {e}")))?;
            out.scenario = Some(s);
            continue;
        }
        let is_report = m.channel.metadata.get("kind").map(String::as_str)
            == Some(kind_name(MessageKind::FrameReport))
            && m.channel.metadata.get("direction").map(String::as_str) == Some("up");
        if !is_report {
            continue;
        }
        let doc: Value =
            serde_json::from_slice(&m.data).map_err(|e| doc_err(topic, e.to_string()))?;
        let device = doc
            .get("device")
            .and_then(Value::as_u64)
            .and_then(|d| DeviceId::try_from(d).ok())
            .ok_or_else(|| doc_err(topic, "no device id".into()))?;
        let receive_time_us = doc
            .get("receive_time_us")
            .and_then(Value::as_u64)
            .ok_or_else(|| doc_err(topic, "no receive_time_us".into()))?;
        let body = doc
            .get(body_key(MessageKind::FrameReport))
            .cloned()
            .ok_or_else(|| doc_err(topic, "no report".into()))?;
        let report: FrameReport =
            serde_json::from_value(body).map_err(|e| doc_err(topic, format!("report: {e}")))?;
        out.reports.push(RecordedReport {
            device,
            receive_time_us,
            report,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{CameraKind, Detection, Header, HeatSpot, MaskStats, QBox, QPoint};

    fn report(seq: u32) -> FrameReport {
        FrameReport {
            seq: seq.into(),
            camera: CameraKind::Ir,
            capture_time_us: 1_765_000_000_123_456,
            detections: vec![Detection {
                class: 1,
                score: 200,
                bbox: QBox([1, 2, 65535, 40000]),
            }],
            heat_spots: vec![HeatSpot {
                bbox: QBox([10, 20, 30, 40]),
                centroid: QPoint([15, 25]),
                peak_centi_c: 9600,
                mean_centi_c: -1250,
            }],
            mask: MaskStats {
                gvi_e4: 1234,
                soi_e4: 9999,
            },
            site_from_rig: None,
            appearance: Vec::new(),
        }
    }

    fn tapped(message: Message, direction: Direction) -> TappedMessage {
        TappedMessage {
            box_id: 3,
            direction,
            relay_time_us: 1_765_000_000_200_000,
            header: Header::for_message(&message, 3, 9),
            message,
        }
    }

    #[test]
    fn names_follow_the_host_recorder() {
        assert_eq!(
            schema_name(MessageKind::FrameReport),
            "sitevision.FrameReport.v1"
        );
        assert_eq!(schema_name(MessageKind::Health), "sitevision.Health.v1");
        assert_eq!(
            message_topic(3, Direction::Up, MessageKind::FrameReport),
            "/box/3/messages/frame_report"
        );
        assert_eq!(
            message_topic(3, Direction::Down, MessageKind::Ack),
            "/box/3/host_messages/ack"
        );
        let schema: Value = serde_json::from_str(&schema_text(MessageKind::FrameReport)).unwrap();
        assert_eq!(schema["required"][5], "report");
    }

    #[test]
    fn reports_round_trip_through_an_mcap_file_exactly() {
        let path =
            std::env::temp_dir().join(format!("hil-sim-recording-{}.mcap", std::process::id()));
        let ack = Message::Ack(protocol::Ack {
            seq: 4,
            host_time_us: 5,
        });
        {
            let file = std::io::BufWriter::new(File::create(&path).unwrap());
            let mut w = mcap::Writer::new(file).unwrap();
            let mut ch = MessageChannels::new();
            for seq in 1..=3 {
                ch.write(
                    &mut w,
                    &tapped(Message::FrameReport(report(seq)), Direction::Up),
                )
                .unwrap();
            }
            ch.write(&mut w, &tapped(ack, Direction::Down)).unwrap();
            assert_eq!(ch.written, 4);
            w.finish().unwrap();
        }
        let back = read_messages(&path).unwrap();
        std::fs::remove_file(&path).ok();
        assert_eq!(back.reports.len(), 3);
        for (i, r) in back.reports.iter().enumerate() {
            assert_eq!(r.report, report(i as u32 + 1));
            assert_eq!(r.device, 3);
            assert_eq!(r.receive_time_us, 1_765_000_000_200_000);
        }
        assert_eq!(back.counts["/box/3/messages/frame_report"], 3);
        assert_eq!(back.counts["/box/3/host_messages/ack"], 1);
        assert!(back.scenario.is_none());
    }

    #[test]
    fn the_scenario_round_trips_as_json() {
        let calm =
            Scenario::load(&crate::sim::workspace_root().join("hil-sim/scenarios/calm.toml"))
                .unwrap();
        let path = std::env::temp_dir().join(format!("hil-sim-scn-{}.mcap", std::process::id()));
        {
            let file = std::io::BufWriter::new(File::create(&path).unwrap());
            let mut w = mcap::Writer::new(file).unwrap();
            write_scenario(&mut w, &calm, 1).unwrap();
            w.finish().unwrap();
        }
        let back = read_messages(&path).unwrap();
        std::fs::remove_file(&path).ok();
        let s = back.scenario.expect("scenario recorded");
        assert_eq!(
            serde_json::to_value(&s).unwrap(),
            serde_json::to_value(&calm).unwrap()
        );
        assert_eq!(back.counts[SCENARIO_TOPIC], 1);
    }

    #[test]
    fn a_document_carries_the_envelope_and_the_body_under_its_key() {
        let t = tapped(Message::FrameReport(report(7)), Direction::Up);
        let doc = document(&t);
        assert_eq!(doc["device"], 3);
        assert_eq!(doc["direction"], "up");
        assert_eq!(doc["counter"], 9);
        // A report's capture time is in its body only (the header says 0).
        assert_eq!(doc["header_time_us"], 0);
        assert_eq!(doc["report"]["seq"], 7);
        assert_eq!(doc["report"]["heat_spots"][0]["bbox"][3], 40);
    }
}
