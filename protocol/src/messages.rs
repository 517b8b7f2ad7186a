//! Message types: plain data, quantised for the wire (boxes as u16 normalised coordinates,
//! scores as u8, temperatures as centi-°C).
//!
//! Every frame's payload is an envelope header followed by one message body; see the crate
//! docs for the byte layout and the rule for adding fields.

use serde::{Deserialize, Serialize};

/// Numeric device id as provisioned in the site config (compact on the wire).
pub type DeviceId = u16;

/// Which camera of a box a report or calibration belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum CameraKind {
    /// The visible-light camera.
    Rgb = 0,
    /// The infrared (thermal) camera.
    Ir = 1,
}

/// Camera calibration as carried in `Hello` (OpenCV conventions: pixel centres at integer
/// coordinates, distortion k1 k2 p1 p2 k3). Frozen (nested in Hello).
///
/// Layout: `width` varint ‖ `height` varint ‖ fx fy cx cy 4×f64 LE ‖ distortion 5×f64 LE ‖
/// `site_from_camera` (0x00 | 0x01 ‖ [`Pose`]) — 82 or 139 bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCalibration {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Brown–Conrady coefficients `[k1, k2, p1, p2, k3]`.
    pub distortion: [f64; 5],
    /// Pose of the camera in the site frame, if the box is fixed and surveyed.
    pub site_from_camera: Option<Pose>,
}

/// A rigid transform `a_from_b`: translation in metres and a unit quaternion `[w, x, y, z]`.
///
/// Layout: 3×f64 LE ‖ 4×f64 LE — 56 bytes. Frozen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub translation_m: [f64; 3],
    pub rotation_wxyz: [f64; 4],
}

/// One object detection. 10 bytes on the wire: fixed-width box so the size never depends
/// on where the object is. Frozen (Vec element).
///
/// ```text
/// | class u8 | score u8 | x0 u16 LE | y0 u16 LE | x1 u16 LE | y1 u16 LE |   = 10 B
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Detection {
    /// Index into the model class list sent in `Hello` (after the edge's class map).
    pub class: u8,
    /// Confidence, 0–255 for 0.0–1.0.
    pub score: u8,
    /// `[x0, y0, x1, y1]` in undistorted image coordinates, normalised: 0 = left/top edge,
    /// 65535 = right/bottom edge.
    pub bbox: QBox,
}

/// A heat spot found in the IR image (S1 §2.4.1). 16 bytes on the wire. Frozen (Vec element).
///
/// ```text
/// | bbox 4×u16 LE (8 B) | centroid 2×u16 LE (4 B) | peak i16 LE | mean i16 LE |   = 16 B
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct HeatSpot {
    /// Bounding box, normalised like [`Detection::bbox`], in IR image coordinates.
    pub bbox: QBox,
    /// Sub-pixel centroid `[x, y]`, normalised to 0..=65535.
    pub centroid: QPoint,
    /// Peak temperature in centi-°C, or [`NO_TEMPERATURE_CENTI_C`] when the camera gives
    /// no temperatures (a palette image: the spot is only relatively hot).
    #[serde(with = "postcard::fixint::le")]
    pub peak_centi_c: i16,
    /// Mean temperature in centi-°C, or [`NO_TEMPERATURE_CENTI_C`].
    #[serde(with = "postcard::fixint::le")]
    pub mean_centi_c: i16,
}

/// A heat spot's temperature fields when its camera gives no temperatures: −327.68 °C, below
/// absolute zero, so it is never a reading; readers map it to "unknown".
pub const NO_TEMPERATURE_CENTI_C: i16 = i16::MIN;

impl HeatSpot {
    /// Peak and mean in °C, `None` when the camera gives no temperatures.
    pub fn temperatures_c(&self) -> Option<(f64, f64)> {
        (self.peak_centi_c != NO_TEMPERATURE_CENTI_C && self.mean_centi_c != NO_TEMPERATURE_CENTI_C)
            .then(|| {
                (
                    f64::from(self.peak_centi_c) / 100.0,
                    f64::from(self.mean_centi_c) / 100.0,
                )
            })
    }
}

/// A box `[x0, y0, x1, y1]` quantised to u16 per coordinate, encoded fixed-width (8 bytes,
/// little-endian u16s) on the wire and as a plain array of 4 numbers in JSON.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QBox(pub [u16; 4]);

/// A point `[x, y]` quantised to u16 per coordinate, encoded fixed-width (4 bytes,
/// little-endian u16s) on the wire and as a plain array of 2 numbers in JSON.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QPoint(pub [u16; 2]);

/// Fixed-width serde for `[u16; N]`: raw little-endian bytes for binary formats (postcard
/// would otherwise varint-encode each u16 and the size would depend on the position).
macro_rules! fixed_u16_array {
    ($ty:ident, $n:literal, $bytes:literal) => {
        impl Serialize for $ty {
            fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
                if serializer.is_human_readable() {
                    return self.0.serialize(serializer);
                }
                let mut bytes = [0u8; $bytes];
                for (chunk, value) in bytes.chunks_exact_mut(2).zip(self.0.iter()) {
                    chunk.copy_from_slice(&value.to_le_bytes());
                }
                bytes.serialize(serializer)
            }
        }

        impl<'de> Deserialize<'de> for $ty {
            fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
                if deserializer.is_human_readable() {
                    return <[u16; $n]>::deserialize(deserializer).map($ty);
                }
                let bytes = <[u8; $bytes]>::deserialize(deserializer)?;
                let mut values = [0u16; $n];
                for (value, chunk) in values.iter_mut().zip(bytes.chunks_exact(2)) {
                    *value = u16::from_le_bytes([chunk[0], chunk[1]]);
                }
                Ok($ty(values))
            }
        }
    };
}

fixed_u16_array!(QBox, 4, 8);
fixed_u16_array!(QPoint, 2, 4);

/// Background statistics of S0 Eq. 9–11, each as a fraction ×10000.
///
/// Layout: `gvi_e4` varint ‖ `soi_e4` varint — 2–6 bytes. Frozen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct MaskStats {
    /// Green view index (share of vegetation pixels).
    pub gvi_e4: u16,
    /// Sky openness index (share of sky pixels).
    pub soi_e4: u16,
}

/// Appearance descriptor of one detection (protocol 4): 20 bits, computed on the box from
/// the undistorted box crop; in [`FrameReport::appearance`] two descriptors take 5 bytes.
///
/// ```text
/// bits 19..12  upper band (vest):     r' (4 bits) ‖ g' (4 bits), r' = round(15 · r / (r + g + b))
/// bits 11..6   head band (helmet):    r' (3 bits) ‖ g' (3 bits), r' = round(7 · r / (r + g + b))
/// bits  5..0   lower band (trousers): r' (3 bits) ‖ g' (3 bits)
/// ```
/// Chromaticity is independent of the box's size and of a global change of light. The
/// head band is the top 12 % of the box, upper 22–50 %, lower 58–90 %.
/// [`Appearance::NONE`] (all 20 bits set: r' + g' > 1, no colour has it) means "not computed".
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Appearance(pub u32);

impl Default for Appearance {
    fn default() -> Self {
        Self::NONE
    }
}

/// Chromaticities `[r', g']` of an [`Appearance`]'s three bands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AppearanceBands {
    pub upper: [f32; 2],
    pub head: [f32; 2],
    pub lower: [f32; 2],
}

impl Appearance {
    /// Bits a descriptor takes.
    pub const BITS: u32 = 20;
    /// No descriptor (a camera that cannot compute one, a box too small to sample).
    pub const NONE: Appearance = Appearance((1 << Self::BITS) - 1);

    /// Whether this is a computed descriptor (not [`Appearance::NONE`]).
    pub fn is_some(&self) -> bool {
        *self != Self::NONE
    }

    /// Quantises three bands' chromaticities (each `[r', g']` in 0..=1).
    pub fn encode(bands: &AppearanceBands) -> Self {
        let q = |v: f32, levels: f32| (v.clamp(0.0, 1.0) * levels).round() as u32;
        let upper = (q(bands.upper[0], 15.0) << 4) | q(bands.upper[1], 15.0);
        let head = (q(bands.head[0], 7.0) << 3) | q(bands.head[1], 7.0);
        let lower = (q(bands.lower[0], 7.0) << 3) | q(bands.lower[1], 7.0);
        Self((upper << 12) | (head << 6) | lower)
    }

    /// The bands back (each coordinate to the centre of its step); `None` for
    /// [`Appearance::NONE`].
    pub fn bands(&self) -> Option<AppearanceBands> {
        if !self.is_some() {
            return None;
        }
        let v = self.0;
        let d = |bits: u32, levels: f32| bits as f32 / levels;
        Some(AppearanceBands {
            upper: [d((v >> 16) & 15, 15.0), d((v >> 12) & 15, 15.0)],
            head: [d((v >> 9) & 7, 7.0), d((v >> 6) & 7, 7.0)],
            lower: [d((v >> 3) & 7, 7.0), d(v & 7, 7.0)],
        })
    }
}

/// Wire form of `Vec<Appearance>`: a byte string (length varint ‖ bytes) of the descriptors'
/// 20 bits each, most significant first, packed back to back (2 descriptors = 5 bytes; the
/// last byte zero-padded). The count is `bytes · 8 / 20` rounded down.
mod packed_appearance {
    use super::Appearance;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[Appearance], serializer: S) -> Result<S::Ok, S::Error> {
        if serializer.is_human_readable() {
            return v.serialize(serializer);
        }
        let bits = Appearance::BITS as usize;
        let mut out = vec![0u8; (v.len() * bits).div_ceil(8)];
        for (i, a) in v.iter().enumerate() {
            for b in 0..bits {
                if (a.0 >> (bits - 1 - b)) & 1 == 1 {
                    let pos = i * bits + b;
                    out[pos / 8] |= 0x80 >> (pos % 8);
                }
            }
        }
        serializer.serialize_bytes(&out)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(
        deserializer: D,
    ) -> Result<Vec<Appearance>, D::Error> {
        if deserializer.is_human_readable() {
            return Vec::<Appearance>::deserialize(deserializer);
        }
        struct Bytes;
        impl<'de> serde::de::Visitor<'de> for Bytes {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("packed appearance bytes")
            }
            fn visit_bytes<E: serde::de::Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<Vec<u8>, A::Error> {
                let mut out = Vec::new();
                while let Some(b) = a.next_element::<u8>()? {
                    out.push(b);
                }
                Ok(out)
            }
        }
        let bytes = deserializer.deserialize_bytes(Bytes)?;
        let bits = Appearance::BITS as usize;
        let n = bytes.len() * 8 / bits;
        Ok((0..n)
            .map(|i| {
                let mut v = 0u32;
                for b in 0..bits {
                    let pos = i * bits + b;
                    v = (v << 1) | u32::from((bytes[pos / 8] >> (7 - pos % 8)) & 1);
                }
                Appearance(v)
            })
            .collect())
    }
}

/// What one camera saw in one frame (edge → host, kind 16).
///
/// ```text
/// | seq varint u64 | camera u8 | capture_time_us varint u64 |
/// | n_det varint | n_det × Detection (10 B) | n_heat varint | n_heat × HeatSpot (16 B) |
/// | mask: gvi varint, soi varint | site_from_rig: 0x00 | 0x01 ‖ PoseF32 (40 B) |
/// | appearance: len varint ‖ 20 bits per detection, packed (2.5 B each) |   (protocol 4) ← append here
/// ```
///
/// A protocol-3 reader ignores the appended appearance (trailing bytes); this build reads
/// a protocol-3 body (which ends after `site_from_rig`) with an empty `appearance`
/// ([`FrameReport::take_from_bytes`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameReport {
    /// Per-device report sequence number (dedup key with the device id); strictly increasing,
    /// with deliberate gaps the box declares in [`Delivery`]. A varint: a value below 2^32
    /// has the bytes the u32 of protocol version 1 had, so older readers read it.
    pub seq: u64,
    pub camera: CameraKind,
    /// Capture time, UTC microseconds on the box's clock.
    pub capture_time_us: u64,
    pub detections: Vec<Detection>,
    pub heat_spots: Vec<HeatSpot>,
    pub mask: MaskStats,
    /// Pose of the rig in the site frame at capture, for a moving unit (S2 §3.6).
    pub site_from_rig: Option<PoseF32>,
    /// One descriptor per detection, in the same order (protocol 4); empty when the box
    /// computes none (an IR report, an older box). A length other than `detections.len()`
    /// means "no descriptors" to the host.
    #[serde(default, with = "packed_appearance")]
    pub appearance: Vec<Appearance>,
}

/// The frozen protocol-3 layout of [`FrameReport`], read when a body ends before the
/// appended fields.
#[derive(Deserialize)]
struct FrameReportV3 {
    seq: u64,
    camera: CameraKind,
    capture_time_us: u64,
    detections: Vec<Detection>,
    heat_spots: Vec<HeatSpot>,
    mask: MaskStats,
    site_from_rig: Option<PoseF32>,
}

impl FrameReport {
    /// Decodes a postcard body of any protocol version ≥ 3, returning the unread rest
    /// (fields appended by a newer writer): a body without the protocol-4 appearance gets
    /// an empty one. Used by the envelope and by the box's on-disk store (records written
    /// by an older build).
    pub fn take_from_bytes(bytes: &[u8]) -> Result<(Self, &[u8]), postcard::Error> {
        match postcard::take_from_bytes::<FrameReport>(bytes) {
            Ok(v) => Ok(v),
            Err(full) => match postcard::take_from_bytes::<FrameReportV3>(bytes) {
                // Only a body that ends exactly after the v3 fields is a v3 body; anything
                // else is the error of the full decode.
                Ok((v3, rest)) if rest.is_empty() => Ok((
                    FrameReport {
                        seq: v3.seq,
                        camera: v3.camera,
                        capture_time_us: v3.capture_time_us,
                        detections: v3.detections,
                        heat_spots: v3.heat_spots,
                        mask: v3.mask,
                        site_from_rig: v3.site_from_rig,
                        appearance: Vec::new(),
                    },
                    rest,
                )),
                _ => Err(full),
            },
        }
    }

    /// The descriptor of detection `i`, if the report carries one per detection and it was
    /// computed.
    pub fn appearance_of(&self, i: usize) -> Option<Appearance> {
        (self.appearance.len() == self.detections.len())
            .then(|| self.appearance.get(i).copied())
            .flatten()
            .filter(Appearance::is_some)
    }
}

/// A compact pose for per-frame rig poses: f64 position, f32 quaternion `[w, x, y, z]`.
///
/// Layout: 3×f64 LE ‖ 4×f32 LE — 40 bytes. Frozen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseF32 {
    pub translation_m: [f64; 3],
    pub rotation_wxyz: [f32; 4],
}

/// State of one frame source on the box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SourceState {
    /// Delivering frames.
    Running,
    /// No frame for longer than the watchdog allows; being reopened.
    Stalled,
    /// Failed to open or read; retried with back-off.
    Failed,
    /// Not configured on this box.
    Absent,
}

/// Health of one source. Frozen (Vec element).
///
/// Layout: camera u8 ‖ state u8 ‖ fps_centi varint ‖ frames_total, frames_dropped,
/// failures varints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceHealth {
    pub camera: CameraKind,
    pub state: SourceState,
    /// Frames per second ×100 over the last health period.
    pub fps_centi: u32,
    pub frames_total: u64,
    pub frames_dropped: u64,
    pub failures: u64,
}

/// Sent by the box every second (edge → host, kind 17).
///
/// ```text
/// | time_us varint | uptime_s varint | n varint | n × SourceHealth |
/// | m varint | m × (name: len varint ‖ UTF-8, fps_centi varint) | queue_depth varint |
/// | queue_dropped varint | buffer_len varint | buffer_capacity varint |
/// | buffer_overflowed varint | board_temp: 0x00 | 0x01 ‖ zigzag varint i16 |
/// | last_ack_times_us: 0x00 | 0x01 ‖ varint ‖ varint |                      ← append here
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Health {
    /// Send time, UTC microseconds on the box's clock.
    pub time_us: u64,
    pub uptime_s: u32,
    pub sources: Vec<SourceHealth>,
    /// Per-stage throughput (name, frames/s ×100).
    pub stage_fps_centi: Vec<(String, u32)>,
    /// Frames waiting between capture and processing.
    pub queue_depth: u32,
    /// Frames dropped because processing could not keep up (oldest dropped first).
    pub queue_dropped: u64,
    /// Reports held on disk waiting for an ack.
    pub buffer_len: u32,
    pub buffer_capacity: u32,
    /// Reports that fell out of the full on-disk buffer and are lost.
    pub buffer_overflowed: u64,
    /// Board temperature in centi-°C, if the box has a sensor.
    pub board_temp_centi_c: Option<i16>,
    /// The last ack the box received: (host send time on the host clock, box receive time on
    /// the box clock), so the host can estimate the clock offset NTP-style.
    pub last_ack_times_us: Option<(u64, u64)>,
}

/// Introduces a box (edge → host): since protocol 3 it travels only encrypted, as the
/// payload of the `HandshakeFinish` Noise message (kind 1 is a protocol-2 box's plain Hello).
///
/// ```text
/// | device varint u16 | protocol_version u8 | software_version len ‖ UTF-8 |
/// | rgb CameraCalibration | ir CameraCalibration | n varint | n × (len ‖ UTF-8) |
/// | time_us varint |                                                      ← append here
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub device: DeviceId,
    pub protocol_version: u8,
    pub software_version: String,
    pub rgb: CameraCalibration,
    pub ir: CameraCalibration,
    /// Site class names indexed by [`Detection::class`].
    pub classes: Vec<String>,
    /// Box clock at send, UTC microseconds.
    pub time_us: u64,
}

/// Host → edge (kind 18): the host durably holds every report up to and including `seq`
/// (each one stored, or declared gone by the box in [`Delivery`]): the box may delete them.
/// Contiguous, never "the highest seen": a report lost on the link keeps the ack below it
/// until the box resends it. Also the host's heartbeat: sent in answer to every `Health`.
///
/// Layout: `seq` varint u64 ‖ `host_time_us` varint u64 ‖ (append here).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ack {
    pub seq: u64,
    /// Host clock at send, UTC microseconds.
    pub host_time_us: u64,
}

/// Edge → host (kind 21): the state of the box's report store, sent right after every
/// handshake and with every `Health`. Its key field closes gaps: the host acks contiguously,
/// so it must learn which missing seqs will never come.
///
/// Layout: `time_us` varint ‖ `lowest_pending` varint ‖ `next_seq` varint ‖ `overflowed`
/// varint ‖ `disk_full_dropped` varint ‖ `corrupt_records` varint ‖ `storage_errors` varint ‖
/// (append here).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Delivery {
    /// Send time, UTC microseconds on the box's clock.
    pub time_us: u64,
    /// Every report with a seq below this that the host does not hold is gone for good
    /// (acked earlier, dropped from a full store, lost to corruption, or a seq the box skipped
    /// on restart so that none is ever reused): the host counts those as lost and acks past them.
    pub lowest_pending: u64,
    /// The seq the box's next report will get.
    pub next_seq: u64,
    /// Reports dropped because the store held `capacity` reports (oldest first), since boot.
    pub overflowed: u64,
    /// Reports dropped to free a full disk (oldest first), since boot.
    pub disk_full_dropped: u64,
    /// Records found corrupt (bit rot, torn writes) and skipped when the store was opened.
    pub corrupt_records: u64,
    /// Store writes that failed (retried; the report stays in memory), since boot.
    pub storage_errors: u64,
}

/// Either side ends the session on purpose (kind 20).
///
/// Layout: `reason` len varint ‖ UTF-8 ‖ (append here).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Bye {
    pub reason: String,
}

/// A Noise handshake message (kinds 6, 7, 8: `HandshakeInit` box → host, `HandshakeResponse`
/// host → box, `HandshakeFinish` box → host; see [`crate::noise`]). Travels without a tag: the
/// Noise message authenticates itself.
///
/// Body: `noise` varint length ‖ the Noise message bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct NoiseMessage {
    /// The raw Noise handshake message.
    pub noise: Vec<u8>,
}

/// Host → edge (kind 4), the first sealed frame of a session on success.
///
/// Body: `last_acked_seq` (0x00 = None | 0x01 varint u64) ‖ `host_time_us` varint u64.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Welcome {
    /// The host durably holds every report of this device up to and including this seq (as
    /// [`Ack::seq`]), so the box resends only what came after; `None` if it holds none.
    pub last_acked_seq: Option<u64>,
    /// Host clock at send, UTC microseconds.
    pub host_time_us: u64,
}

/// Host → edge (kind 9), sealed with the new session's keys instead of a Welcome: the box's
/// key is not enrolled for the device it claims, or was revoked (one reason for all, so a
/// refusal tells nobody whether a device id exists). Also sent inside a session when the
/// box's key is revoked. Only the holder of the box key can read it; nothing unsealed can
/// refuse a box.
///
/// Body: `reason` varint length ‖ UTF-8 bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Denied {
    /// Human-readable cause, for the box's log.
    pub reason: String,
}

/// One horizontal run of grid cells an element occupies in a camera's image. 5–10 bytes on
/// the wire. Frozen (Vec element).
///
/// Layout: `row` varint ‖ `col` varint ‖ `len` varint ‖ `weight` u8 ‖ `behind` varint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CellRun {
    /// Cell row (0 = top).
    pub row: u16,
    /// First cell column of the run.
    pub col: u16,
    /// Cells in the run (≥ 1).
    pub len: u16,
    /// Surface area one cell of the run covers on the element, relative (1–255; 255 = the
    /// element's largest), so a cell far away or seen at a grazing angle counts more.
    pub weight: u8,
    /// The element seen through these cells while this one is not built: its
    /// [`ElementRegion::element`] + 1, or 0 for the ground or the sky. The box must not
    /// take that element's material for this one.
    pub behind: u16,
}

/// Where one design element is visible in one camera's image: cells whose whole footprint
/// shows the element (design model z-buffered against the other elements and the terrain).
/// Frozen (Vec element).
///
/// Layout: `element` varint ‖ `global_id` len varint ‖ UTF-8 ‖ n varint ‖ n × [`CellRun`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ElementRegion {
    /// The host's number for the element, used by [`ElementObservation::element`].
    pub element: u16,
    /// The element's id in the design model (IFC GlobalId), for the box's log.
    pub global_id: String,
    /// Its cells, by row.
    pub runs: Vec<CellRun>,
}

/// Host → edge (kind 22): the design elements one camera of the box sees and where, for the
/// box's evidence pass. Sent after every handshake (and again when the design changes); the
/// box answers with [`ElementEvidence`] of the same `version`.
///
/// ```text
/// | time_us varint | version varint u32 | camera u8 | cell_px varint u16 |
/// | cols varint u16 | rows varint u16 | n varint | n × ElementRegion |         ← append here
/// ```
/// The grid is `cols × rows` cells of `cell_px` pixels over the camera's image as announced
/// in `Hello` (the undistorted image its reports are in).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ElementRegions {
    /// Host clock at send, UTC microseconds.
    pub time_us: u64,
    /// The host's design/visibility generation; evidence names it so that evidence about an
    /// older set of regions is never read against a newer one.
    pub version: u32,
    pub camera: CameraKind,
    /// Cell size, pixels.
    pub cell_px: u16,
    pub cols: u16,
    pub rows: u16,
    pub elements: Vec<ElementRegion>,
}

/// What one evidence pass measured for one element. 4–11 bytes on the wire (7 for an element
/// number below 128 and fewer than 2^21 pixels, as on a 1280×720 camera). Frozen (Vec
/// element).
///
/// Layout: `element` varint ‖ `fraction_e4` varint ‖ `confidence` u8 ‖ `pixels` varint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ElementObservation {
    /// [`ElementRegion::element`].
    pub element: u16,
    /// Observed share of the element's visible surface that shows built material, ×10000.
    pub fraction_e4: u16,
    /// 0–255: share of the element's region weight that could be measured (not under a
    /// worker or a machine, background known).
    pub confidence: u8,
    /// Image pixels the measurement used.
    pub pixels: u32,
}

/// Edge → host (kind 23): one evidence pass of one camera over the elements it was sent.
///
/// ```text
/// | time_us varint | version varint u32 | camera u8 | n varint | n × ElementObservation | ← append here
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ElementEvidence {
    /// Capture time of the frame measured, UTC microseconds on the box's clock.
    pub time_us: u64,
    /// [`ElementRegions::version`] the pass measured against.
    pub version: u32,
    pub camera: CameraKind,
    pub observations: Vec<ElementObservation>,
}
