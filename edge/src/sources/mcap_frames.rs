//! Frames in MCAP: the one place that defines how this system records camera frames, with
//! the writer (used by `hil-sim record`) and the reader/replay source.
//!
//! Channel format:
//! - topic `/box/<device id>/<rgb|ir>` (see [`frame_topic`]); channel metadata `device` and
//!   `camera`;
//! - schema name [`FRAME_SCHEMA_NAME`] (`sitevision.Frame`), schema encoding
//!   [`FRAME_SCHEMA_ENCODING`], schema data a text description of the layout;
//! - message encoding [`FRAME_MESSAGE_ENCODING`] (`sitevision-frame`); log and publish time
//!   are the capture time in nanoseconds.
//!
//! Message layout (version 1):
//! ```text
//! [version u8 = 1][postcard FrameHeaderV1][pixel bytes to the end of the message]
//! FrameHeaderV1 = { camera, capture_time_us, frame_index, site_from_rig: Option<PoseF32>,
//!                   width u32, height u32, pixels: PixelFormat }
//! pixels: Rgb8 (3 B/px, row-major RGB), Gray8 (1 B/px), Gray16Le (2 B/px little-endian
//!         counts), ThermalF32Le (4 B/px little-endian °C)
//! ```
//! A reader refuses versions it does not know; a new layout gets a new version byte.

use std::collections::BTreeMap;
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Seek, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use protocol::time::SharedClock;
use protocol::{CameraKind, DeviceId, PoseF32, SourceState};
use serde::{Deserialize, Serialize};

use super::{FrameSource, SourceError, SourceStats, StatsTracker};
use crate::frame::{Frame, FrameData, Gray16Image, ThermalImage};

/// Schema name of recorded frames.
pub const FRAME_SCHEMA_NAME: &str = "sitevision.Frame";
/// Schema encoding of recorded frames (a custom, versioned binary layout).
pub const FRAME_SCHEMA_ENCODING: &str = "sitevision-frame-v1";
/// Message encoding of recorded frames.
pub const FRAME_MESSAGE_ENCODING: &str = "sitevision-frame";
/// Version byte of the message layout this build writes.
pub const FRAME_LAYOUT_VERSION: u8 = 1;
/// Largest frame message accepted when reading (a 4K RGB frame is 25 MB).
pub const MAX_FRAME_MESSAGE_BYTES: usize = 64 << 20;

const SCHEMA_TEXT: &str = "sitevision.Frame v1: [version u8=1][postcard {camera u8-enum, capture_time_us varint, \
frame_index varint, site_from_rig Option<{[f64;3],[f32;4]}>, width varint, height varint, pixels u8-enum \
Rgb8|Gray8|Gray16Le|ThermalF32Le}][row-major pixel bytes]";

/// Pixel layout of a recorded frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PixelFormat {
    /// 3 bytes per pixel, R G B.
    Rgb8,
    /// 1 byte per pixel.
    Gray8,
    /// 2 bytes per pixel, little-endian raw counts.
    Gray16Le,
    /// 4 bytes per pixel, little-endian f32 °C.
    ThermalF32Le,
}

impl PixelFormat {
    fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 => 3,
            PixelFormat::Gray8 => 1,
            PixelFormat::Gray16Le => 2,
            PixelFormat::ThermalF32Le => 4,
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct FrameHeaderV1 {
    camera: CameraKind,
    capture_time_us: u64,
    frame_index: u64,
    site_from_rig: Option<PoseF32>,
    width: u32,
    height: u32,
    pixels: PixelFormat,
}

/// The topic of a device's camera: `/box/<id>/rgb` or `/box/<id>/ir`.
pub fn frame_topic(device: DeviceId, camera: CameraKind) -> String {
    format!("/box/{device}/{}", camera_name(camera))
}

fn camera_name(camera: CameraKind) -> &'static str {
    match camera {
        CameraKind::Rgb => "rgb",
        CameraKind::Ir => "ir",
    }
}

/// Encodes a frame as one MCAP message body (layout in the module docs).
pub fn encode_frame(frame: &Frame) -> Vec<u8> {
    let (width, height) = frame.data.dimensions();
    let pixels = match &frame.data {
        FrameData::Rgb(_) => PixelFormat::Rgb8,
        FrameData::Gray8(_) => PixelFormat::Gray8,
        FrameData::Gray16(_) => PixelFormat::Gray16Le,
        FrameData::Thermal(_) => PixelFormat::ThermalF32Le,
    };
    let header = FrameHeaderV1 {
        camera: frame.camera,
        capture_time_us: frame.capture_time_us,
        frame_index: frame.frame_index,
        site_from_rig: frame.site_from_rig,
        width,
        height,
        pixels,
    };
    let mut out = Vec::with_capacity(64 + frame.data.byte_len());
    out.push(FRAME_LAYOUT_VERSION);
    // Serialising plain integers, enums and options into a Vec cannot fail.
    if let Ok(bytes) = postcard::to_stdvec(&header) {
        out.extend_from_slice(&bytes);
    }
    match &frame.data {
        FrameData::Rgb(img) => out.extend_from_slice(img.as_raw()),
        FrameData::Gray8(img) => out.extend_from_slice(img.as_raw()),
        FrameData::Gray16(img) => img
            .as_raw()
            .iter()
            .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
        FrameData::Thermal(t) => t
            .celsius
            .iter()
            .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
    }
    out
}

/// Decodes one MCAP frame message body.
pub fn decode_frame(bytes: &[u8]) -> Result<Frame, SourceError> {
    let bad = |reason: String| SourceError::FrameCodec { reason };
    let (&version, rest) = bytes
        .split_first()
        .ok_or_else(|| bad("empty message".into()))?;
    if version != FRAME_LAYOUT_VERSION {
        return Err(bad(format!(
            "layout version {version}, this build reads {FRAME_LAYOUT_VERSION}"
        )));
    }
    let (header, pixels): (FrameHeaderV1, &[u8]) =
        postcard::take_from_bytes(rest).map_err(|e| bad(format!("header: {e}")))?;
    let count = (header.width as usize)
        .checked_mul(header.height as usize)
        .ok_or_else(|| bad("size overflow".into()))?;
    let expected = count
        .checked_mul(header.pixels.bytes_per_pixel())
        .ok_or_else(|| bad("size overflow".into()))?;
    if pixels.len() != expected {
        return Err(bad(format!(
            "{}x{} {:?} needs {expected} pixel bytes, message has {}",
            header.width,
            header.height,
            header.pixels,
            pixels.len()
        )));
    }
    let (w, h) = (header.width, header.height);
    let size_err = || bad("pixel buffer size".into());
    let data = match header.pixels {
        PixelFormat::Rgb8 => {
            FrameData::Rgb(image::RgbImage::from_raw(w, h, pixels.to_vec()).ok_or_else(size_err)?)
        }
        PixelFormat::Gray8 => FrameData::Gray8(
            image::GrayImage::from_raw(w, h, pixels.to_vec()).ok_or_else(size_err)?,
        ),
        PixelFormat::Gray16Le => {
            let raw = pixels
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            FrameData::Gray16(Gray16Image::from_raw(w, h, raw).ok_or_else(size_err)?)
        }
        PixelFormat::ThermalF32Le => FrameData::Thermal(ThermalImage {
            width: w,
            height: h,
            celsius: pixels
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        }),
    };
    Ok(Frame {
        camera: header.camera,
        capture_time_us: header.capture_time_us,
        frame_index: header.frame_index,
        data,
        site_from_rig: header.site_from_rig,
    })
}

/// Registers the frame schema (once) and a frame channel for `device`/`camera` on any MCAP
/// writer, so a recording can hold frames next to other messages. Returns the channel id.
pub fn add_frame_channel<W: Write + Seek>(
    writer: &mut mcap::Writer<W>,
    device: DeviceId,
    camera: CameraKind,
) -> mcap::McapResult<u16> {
    let schema_id = writer.add_schema(
        FRAME_SCHEMA_NAME,
        FRAME_SCHEMA_ENCODING,
        SCHEMA_TEXT.as_bytes(),
    )?;
    let metadata = BTreeMap::from([
        ("device".to_string(), device.to_string()),
        ("camera".to_string(), camera_name(camera).to_string()),
    ]);
    writer.add_channel(
        schema_id,
        &frame_topic(device, camera),
        FRAME_MESSAGE_ENCODING,
        &metadata,
    )
}

/// Writes one frame to a channel made by [`add_frame_channel`].
pub fn write_frame<W: Write + Seek>(
    writer: &mut mcap::Writer<W>,
    channel_id: u16,
    sequence: u32,
    frame: &Frame,
) -> mcap::McapResult<()> {
    let time_ns = frame.capture_time_us.saturating_mul(1000);
    let header = mcap::records::MessageHeader {
        channel_id,
        sequence,
        log_time: time_ns,
        publish_time: time_ns,
    };
    writer.write_to_known_channel(&header, &encode_frame(frame))
}

/// Records frames of one or more boxes to an MCAP file.
pub struct McapFrameWriter<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: HashMap<(DeviceId, CameraKind), u16>,
    sequence: u32,
}

impl McapFrameWriter<BufWriter<File>> {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> Result<Self, SourceError> {
        let file = File::create(path).map_err(|source| SourceError::Io {
            path: path.into(),
            source,
        })?;
        Self::new(BufWriter::new(file)).map_err(|e| match e {
            SourceError::Mcap { reason, .. } => SourceError::Mcap {
                path: path.into(),
                reason,
            },
            other => other,
        })
    }
}

impl<W: Write + Seek> McapFrameWriter<W> {
    /// Starts a recording on any seekable writer (zstd-compressed chunks).
    pub fn new(w: W) -> Result<Self, SourceError> {
        let writer = mcap::Writer::new(w).map_err(mcap_err(Path::new("<writer>")))?;
        Ok(Self {
            writer,
            channels: HashMap::new(),
            sequence: 0,
        })
    }

    /// Appends one frame of `device`.
    pub fn write(&mut self, device: DeviceId, frame: &Frame) -> Result<(), SourceError> {
        let channel_id = match self.channels.get(&(device, frame.camera)) {
            Some(id) => *id,
            None => {
                let id = add_frame_channel(&mut self.writer, device, frame.camera)
                    .map_err(mcap_err(Path::new("<writer>")))?;
                self.channels.insert((device, frame.camera), id);
                id
            }
        };
        self.sequence = self.sequence.wrapping_add(1);
        write_frame(&mut self.writer, channel_id, self.sequence, frame)
            .map_err(mcap_err(Path::new("<writer>")))
    }

    /// The underlying MCAP writer, to record other channels into the same file.
    pub fn mcap_writer(&mut self) -> &mut mcap::Writer<W> {
        &mut self.writer
    }

    /// Writes the summary and closes the recording.
    pub fn finish(mut self) -> Result<(), SourceError> {
        self.writer
            .finish()
            .map_err(mcap_err(Path::new("<writer>")))?;
        Ok(())
    }
}

fn mcap_err(path: &Path) -> impl Fn(mcap::McapError) -> SourceError + '_ {
    move |e| SourceError::Mcap {
        path: path.into(),
        reason: e.to_string(),
    }
}

/// One frame read back from a recording.
#[derive(Debug)]
pub struct RecordedFrame {
    /// Channel topic, e.g. `/box/1/rgb`.
    pub topic: String,
    /// Device id from the channel metadata, if present.
    pub device: Option<DeviceId>,
    /// MCAP log time, nanoseconds.
    pub log_time_ns: u64,
    /// The frame as recorded.
    pub frame: Frame,
}

/// Reads every frame of a recording in file order (other channels are skipped), streaming
/// from the file: memory scales with one chunk, not the file.
pub struct McapFrameReader {
    path: PathBuf,
    messages: mcap::io::MessageReader<BufReader<File>>,
}

impl McapFrameReader {
    /// Opens a recording.
    pub fn open(path: &Path) -> Result<Self, SourceError> {
        let file = File::open(path).map_err(|source| SourceError::Io {
            path: path.into(),
            source,
        })?;
        let options = mcap::sans_io::LinearReaderOptions::default()
            .with_record_length_limit(MAX_FRAME_MESSAGE_BYTES);
        Ok(Self {
            path: path.into(),
            messages: mcap::io::MessageReader::new_with_options(BufReader::new(file), options),
        })
    }
}

impl Iterator for McapFrameReader {
    type Item = Result<RecordedFrame, SourceError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let message = match self.messages.next()? {
                Ok(m) => m,
                Err(e) => {
                    return Some(Err(SourceError::Mcap {
                        path: self.path.clone(),
                        reason: e.to_string(),
                    }))
                }
            };
            let is_frame = message
                .channel
                .schema
                .as_ref()
                .is_some_and(|s| s.name == FRAME_SCHEMA_NAME);
            if !is_frame {
                continue;
            }
            let device = message
                .channel
                .metadata
                .get("device")
                .and_then(|d| d.parse().ok());
            return Some(decode_frame(&message.data).map(|frame| RecordedFrame {
                topic: message.channel.topic.clone(),
                device,
                log_time_ns: message.log_time,
                frame,
            }));
        }
    }
}

/// Replays one camera's recorded frames as a live source: frames are re-stamped with the
/// box clock (so a replay looks live to the host), paced by their recorded log times when
/// `realtime`.
pub struct McapFrameSource {
    path: PathBuf,
    camera: CameraKind,
    topic: Option<String>,
    realtime: bool,
    looping: bool,
    clock: SharedClock,
    reader: Option<McapFrameReader>,
    /// (recorded log time, wall instant) of the first frame of the current pass.
    pace_origin: Option<(u64, Instant)>,
    frame_index: u64,
    delivered_this_pass: u64,
    tracker: StatsTracker,
}

impl McapFrameSource {
    /// Opens `path`; frames of `camera` on `topic` (default: any frame channel carrying this
    /// camera kind).
    pub fn open(
        path: &Path,
        camera: CameraKind,
        topic: Option<&str>,
        realtime: bool,
        looping: bool,
        clock: SharedClock,
    ) -> Result<Self, SourceError> {
        let reader = McapFrameReader::open(path)?;
        Ok(Self {
            path: path.into(),
            camera,
            topic: topic.map(str::to_string),
            realtime,
            looping,
            clock,
            reader: Some(reader),
            pace_origin: None,
            frame_index: 0,
            delivered_this_pass: 0,
            tracker: StatsTracker::default(),
        })
    }

    fn wanted(&self, rec: &RecordedFrame) -> bool {
        match &self.topic {
            Some(topic) => &rec.topic == topic,
            None => rec.frame.camera == self.camera,
        }
    }
}

impl FrameSource for McapFrameSource {
    fn camera(&self) -> CameraKind {
        self.camera
    }

    fn name(&self) -> String {
        format!("mcap:{}", self.path.display())
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        loop {
            let Some(reader) = self.reader.as_mut() else {
                self.tracker.set_state(SourceState::Stalled);
                return Ok(None);
            };
            let Some(next) = reader.next() else {
                if self.looping && self.delivered_this_pass > 0 {
                    self.reader = Some(McapFrameReader::open(&self.path)?);
                    self.pace_origin = None;
                    self.delivered_this_pass = 0;
                    continue;
                }
                if self.delivered_this_pass == 0 && self.frame_index == 0 {
                    self.reader = None;
                    return Err(SourceError::Mcap {
                        path: self.path.clone(),
                        reason: format!("no {:?} frames (topic {:?})", self.camera, self.topic),
                    });
                }
                self.reader = None;
                continue;
            };
            let rec = next?;
            if !self.wanted(&rec) {
                continue;
            }
            if self.realtime {
                match self.pace_origin {
                    None => self.pace_origin = Some((rec.log_time_ns, Instant::now())),
                    Some((t0_ns, wall0)) => {
                        let due =
                            wall0 + Duration::from_nanos(rec.log_time_ns.saturating_sub(t0_ns));
                        let now = Instant::now();
                        if due > now {
                            std::thread::sleep(due - now);
                        }
                    }
                }
            }
            let mut frame = rec.frame;
            frame.capture_time_us = self.clock.now_us();
            frame.frame_index = self.frame_index;
            frame.camera = self.camera;
            self.tracker.on_frame(self.frame_index);
            self.frame_index += 1;
            self.delivered_this_pass += 1;
            return Ok(Some(frame));
        }
    }

    fn stats(&self) -> SourceStats {
        self.tracker.stats()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use protocol::time::SystemClock;
    use std::sync::Arc;

    fn sample_frames() -> Vec<Frame> {
        let rgb = image::RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let g16 = Gray16Image::from_fn(5, 4, |x, y| image::Luma([(x * 1000 + y) as u16]));
        let thermal = ThermalImage {
            width: 2,
            height: 2,
            celsius: vec![20.5, -3.25, 100.0, 36.6],
        };
        let mut with_pose = Frame::new(CameraKind::Rgb, 2_000_000, 1, FrameData::Rgb(rgb.clone()));
        with_pose.site_from_rig = Some(PoseF32 {
            translation_m: [1.0, 2.0, 3.0],
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        vec![
            Frame::new(CameraKind::Rgb, 1_000_000, 0, FrameData::Rgb(rgb)),
            Frame::new(CameraKind::Ir, 1_000_100, 0, FrameData::Gray16(g16)),
            Frame::new(CameraKind::Ir, 1_000_200, 1, FrameData::Thermal(thermal)),
            Frame::new(
                CameraKind::Ir,
                1_000_300,
                2,
                FrameData::Gray8(image::GrayImage::new(3, 3)),
            ),
            with_pose,
        ]
    }

    fn same(a: &Frame, b: &Frame) {
        assert_eq!(a.camera, b.camera);
        assert_eq!(a.capture_time_us, b.capture_time_us);
        assert_eq!(a.frame_index, b.frame_index);
        assert_eq!(a.site_from_rig, b.site_from_rig);
        assert_eq!(encode_frame(a), encode_frame(b));
    }

    #[test]
    fn codec_round_trips_every_pixel_format() {
        for f in sample_frames() {
            same(&decode_frame(&encode_frame(&f)).unwrap(), &f);
        }
    }

    #[test]
    fn codec_refuses_wrong_version_and_truncation() {
        let mut bytes = encode_frame(&sample_frames()[0]);
        bytes.pop();
        assert!(decode_frame(&bytes).is_err());
        bytes[0] = 9;
        assert!(decode_frame(&bytes)
            .unwrap_err()
            .to_string()
            .contains("version 9"));
        assert!(decode_frame(&[]).is_err());
    }

    proptest! {
        #[test]
        fn decoding_arbitrary_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
            let _ = decode_frame(&bytes);
        }

        #[test]
        fn gray16_round_trips(w in 1u32..20, h in 1u32..20, seed in any::<u16>(), t in any::<u64>()) {
            let img = Gray16Image::from_fn(w, h, |x, y| image::Luma([seed.wrapping_mul(x as u16 + 1).wrapping_add(y as u16)]));
            let f = Frame::new(CameraKind::Ir, t, 3, FrameData::Gray16(img.clone()));
            match decode_frame(&encode_frame(&f)).unwrap().data {
                FrameData::Gray16(back) => prop_assert_eq!(back, img),
                _ => prop_assert!(false, "wrong pixel format"),
            }
        }
    }

    #[test]
    fn file_round_trip_and_replay_source() {
        let path = std::env::temp_dir().join(format!("edge-frames-{}.mcap", std::process::id()));
        let frames = sample_frames();
        {
            let mut w = McapFrameWriter::create(&path).unwrap();
            for f in &frames {
                w.write(7, f).unwrap();
            }
            w.finish().unwrap();
        }
        let back: Vec<RecordedFrame> = McapFrameReader::open(&path)
            .unwrap()
            .map(|r| r.unwrap())
            .collect();
        assert_eq!(back.len(), frames.len());
        for (rec, f) in back.iter().zip(&frames) {
            same(&rec.frame, f);
            assert_eq!(rec.device, Some(7));
            assert_eq!(rec.topic, frame_topic(7, f.camera));
        }

        let clock: SharedClock = Arc::new(SystemClock);
        let mut src =
            McapFrameSource::open(&path, CameraKind::Ir, None, false, false, clock.clone())
                .unwrap();
        let mut n = 0;
        while let Some(frame) = src.next_frame().unwrap() {
            assert_eq!(frame.camera, CameraKind::Ir);
            assert_eq!(frame.frame_index, n);
            n += 1;
        }
        assert_eq!(n, 3);

        let mut looping = McapFrameSource::open(
            &path,
            CameraKind::Rgb,
            Some("/box/7/rgb"),
            false,
            true,
            clock.clone(),
        )
        .unwrap();
        for i in 0..5 {
            assert_eq!(looping.next_frame().unwrap().unwrap().frame_index, i);
        }

        let mut none = McapFrameSource::open(
            &path,
            CameraKind::Rgb,
            Some("/box/8/rgb"),
            false,
            true,
            clock,
        )
        .unwrap();
        assert!(none.next_frame().is_err());
        std::fs::remove_file(&path).ok();
    }
}
