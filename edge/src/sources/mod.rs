//! Frame sources: where a box's RGB and IR frames come from.
//!
//! A [`FrameSource`] is a small *blocking* trait: [`FrameSource::next_frame`] waits for the
//! next frame (pacing itself, e.g. to the configured fps of an image directory) and returns
//! `Ok(None)` when the source has ended for good. The runtime runs each source on its own
//! named thread, so a source that blocks never blocks processing or the link; the runtime
//! also watches the time since the last frame and reports a silent source as `Stalled`.
//!
//! Implementations:
//! - [`images::ImageFileSource`]: one image file or a directory (JPEG, PNG 8/16-bit, TIFF,
//!   radiometric FLIR JPEG through [`crate::thermal`]), looping or ending.
//! - [`mcap_frames::McapFrameSource`]: replay of frames recorded by this system; the frame
//!   channel format and its writer ([`mcap_frames::McapFrameWriter`]) live there too.
//! - [`channel::ChannelSource`]: frames pushed in by the simulator through a bounded queue.
//! - [`mlx90640`]: an MLX90640 thermal array driven through any `embedded_hal::i2c::I2c`
//!   bus (with feature `i2c`, a Linux `/dev/i2c-N` bus through linux-embedded-hal).
//! - `v4l` (feature `v4l`): a V4L2 camera, with a watchdog that reopens a hung device.
//!
//! Counting rule: `stats().failures` counts failures a source recovered from internally
//! (e.g. a watchdog reopen); errors it *returns* are counted by the runtime. `dropped`
//! counts frames the source knows it lost (sequence gaps, full channel).

pub mod capture;
pub mod channel;
pub mod images;
pub mod mcap_frames;
pub mod mlx90640;
pub mod pixfmt;
#[cfg(feature = "v4l")]
pub mod v4l;

use std::path::PathBuf;
use std::time::Instant;

use protocol::time::SharedClock;
use protocol::{CameraKind, SourceState};
use site::edge::SourceSettings;

use crate::frame::Frame;

/// A camera (or anything that produces frames for one camera kind).
pub trait FrameSource: Send {
    /// Which camera of the box this source feeds.
    fn camera(&self) -> CameraKind;

    /// A short human name for logs, e.g. `/dev/video0` or `images:testdata/thermal`.
    fn name(&self) -> String;

    /// Blocks until the next frame; `Ok(None)` once the source has ended for good.
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError>;

    /// The source's own counters (see the module docs for the counting rule).
    fn stats(&self) -> SourceStats;

    /// Called by the runtime after a returned error, before the next `next_frame`, so a
    /// device can be closed and opened again. The default does nothing.
    fn reopen(&mut self) -> Result<(), SourceError> {
        Ok(())
    }
}

/// Counters every source keeps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourceStats {
    /// What the source believes its state is.
    pub state: SourceState,
    /// Frames delivered.
    pub frames: u64,
    /// Frames lost before delivery (gaps, full channel).
    pub dropped: u64,
    /// Failures recovered internally.
    pub failures: u64,
    /// Recent frame rate, frames per second (exponential average over intervals).
    pub fps: f32,
}

impl Default for SourceStats {
    fn default() -> Self {
        Self {
            state: SourceState::Running,
            frames: 0,
            dropped: 0,
            failures: 0,
            fps: 0.0,
        }
    }
}

/// Keeps [`SourceStats`] up to date from frame arrivals (shared by the implementations).
#[derive(Debug, Clone, Default)]
pub struct StatsTracker {
    stats: SourceStats,
    last_frame_at: Option<Instant>,
    last_index: Option<u64>,
}

impl StatsTracker {
    /// Records a delivered frame; a jump in `frame_index` counts the gap as dropped.
    pub fn on_frame(&mut self, frame_index: u64) {
        let now = Instant::now();
        if let Some(prev) = self.last_frame_at {
            let dt_s = now.duration_since(prev).as_secs_f32();
            if dt_s > 0.0 {
                let inst = 1.0 / dt_s;
                self.stats.fps = if self.stats.fps == 0.0 {
                    inst
                } else {
                    0.8 * self.stats.fps + 0.2 * inst
                };
            }
        }
        if let Some(last) = self.last_index {
            if frame_index > last + 1 {
                self.stats.dropped += frame_index - last - 1;
            }
        }
        self.last_index = Some(frame_index);
        self.last_frame_at = Some(now);
        self.stats.frames += 1;
        self.stats.state = SourceState::Running;
    }

    /// Counts frames lost before delivery.
    pub fn on_dropped(&mut self, n: u64) {
        self.stats.dropped += n;
    }

    /// Counts a failure the source recovered from itself.
    pub fn on_failure(&mut self) {
        self.stats.failures += 1;
    }

    /// Sets the state the source reports.
    pub fn set_state(&mut self, state: SourceState) {
        self.stats.state = state;
    }

    /// The current counters.
    pub fn stats(&self) -> SourceStats {
        self.stats
    }
}

/// Why a source could not deliver a frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// A file or directory could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An image file could not be decoded.
    #[error("cannot decode image {path}: {reason}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// What the decoder said.
        reason: String,
    },
    /// A directory holds no image files.
    #[error("no image files (jpg, jpeg, png, tif, tiff) in {path}")]
    NoImages {
        /// The directory.
        path: PathBuf,
    },
    /// An MCAP recording could not be read or holds no matching frames.
    #[error("MCAP {path}: {reason}")]
    Mcap {
        /// The recording.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// A recorded frame could not be decoded.
    #[error("bad recorded frame: {reason}")]
    FrameCodec {
        /// What is wrong with it.
        reason: String,
    },
    /// A capture device failed (open, configure, read).
    #[error("device {device}: {reason}")]
    Device {
        /// The device node or bus.
        device: String,
        /// What went wrong.
        reason: String,
    },
    /// A device produced no frame within its watchdog time.
    #[error("device {device}: no frame for {waited_ms} ms")]
    Timeout {
        /// The device node.
        device: String,
        /// How long the watchdog waited.
        waited_ms: u64,
    },
    /// This kind of source needs a feature this build does not have, or is fed by the
    /// simulator only.
    #[error("source kind `{kind}` unavailable: {reason}")]
    Unavailable {
        /// The configured kind.
        kind: &'static str,
        /// Why, and what to do.
        reason: &'static str,
    },
}

/// Builds the source a device's settings ask for; `Ok(None)` for `kind = "none"`.
///
/// `kind = "sim"` is refused: simulator frames are pushed through
/// [`channel::frame_channel`] by `hil-sim`, not configured in a file.
pub fn open_source(
    settings: &SourceSettings,
    camera: CameraKind,
    clock: SharedClock,
) -> Result<Option<Box<dyn FrameSource>>, SourceError> {
    match settings {
        SourceSettings::None => Ok(None),
        SourceSettings::Images { path, fps, looping } => Ok(Some(Box::new(
            images::ImageFileSource::open(path, camera, *fps, *looping, clock)?,
        ))),
        SourceSettings::Mcap { path, topic, realtime, looping } => {
            Ok(Some(Box::new(mcap_frames::McapFrameSource::open(
                path,
                camera,
                topic.as_deref(),
                *realtime,
                *looping,
                clock,
            )?)))
        }
        SourceSettings::Sim => Err(SourceError::Unavailable {
            kind: "sim",
            reason: "simulator frames are pushed in by hil-sim through edge::sources::channel",
        }),
        #[cfg(feature = "v4l")]
        SourceSettings::V4l { device, width, height, fourcc, watchdog_ms } => {
            Ok(Some(Box::new(v4l::V4lSource::open(
                v4l::V4lOptions {
                    device: device.clone(),
                    width: *width,
                    height: *height,
                    fourcc: fourcc.clone(),
                    watchdog: std::time::Duration::from_millis(*watchdog_ms),
                },
                camera,
                clock,
            )?)))
        }
        #[cfg(not(feature = "v4l"))]
        SourceSettings::V4l { .. } => Err(SourceError::Unavailable {
            kind: "v4l",
            reason: "this edge binary was built without feature `v4l` (cargo build -p edge --features v4l)",
        }),
        #[cfg(feature = "i2c")]
        SourceSettings::I2c { bus, address, refresh_hz, emissivity } => {
            Ok(Some(Box::new(mlx90640::open_linux(bus, *address, *refresh_hz, *emissivity, clock)?)))
        }
        #[cfg(not(feature = "i2c"))]
        SourceSettings::I2c { .. } => Err(SourceError::Unavailable {
            kind: "i2c",
            reason: "this edge binary was built without feature `i2c` (cargo build -p edge --features i2c)",
        }),
    }
}

/// A configured source that (re)opens itself: a camera that is missing at start-up, or fails
/// later, is opened again on the next [`FrameSource::next_frame`] after the runtime's
/// back-off, so a dead camera is reported `Failed` and retried instead of stopping the box.
pub struct ReopeningSource {
    settings: SourceSettings,
    camera: CameraKind,
    clock: SharedClock,
    inner: Option<Box<dyn FrameSource>>,
    label: String,
    /// Counters of closed instances, so totals survive a reopen.
    carried: SourceStats,
}

impl ReopeningSource {
    /// A source for `settings` (not opened until the first frame is asked for).
    pub fn new(settings: SourceSettings, camera: CameraKind, clock: SharedClock) -> Self {
        let label = format!("{camera:?}:{}", settings_label(&settings)).to_lowercase();
        Self {
            settings,
            camera,
            clock,
            inner: None,
            label,
            carried: SourceStats::default(),
        }
    }

    fn close(&mut self) {
        if let Some(inner) = self.inner.take() {
            let s = inner.stats();
            self.carried.frames += s.frames;
            self.carried.dropped += s.dropped;
            self.carried.failures += s.failures;
        }
    }
}

fn settings_label(settings: &SourceSettings) -> String {
    match settings {
        SourceSettings::None => "none".into(),
        SourceSettings::V4l { device, .. } => format!("v4l:{}", device.display()),
        SourceSettings::Images { path, .. } => format!("images:{}", path.display()),
        SourceSettings::Mcap { path, .. } => format!("mcap:{}", path.display()),
        SourceSettings::Sim => "sim".into(),
        SourceSettings::I2c { bus, address, .. } => format!("i2c:{}@{address:#04x}", bus.display()),
    }
}

impl FrameSource for ReopeningSource {
    fn camera(&self) -> CameraKind {
        self.camera
    }

    fn name(&self) -> String {
        self.label.clone()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.inner.is_none() {
            match open_source(&self.settings, self.camera, self.clock.clone())? {
                Some(source) => self.inner = Some(source),
                None => return Ok(None),
            }
        }
        let Some(inner) = self.inner.as_mut() else {
            return Ok(None);
        };
        match inner.next_frame() {
            // One bad file or recorded frame: skip it, keep the source.
            Err(e @ (SourceError::Decode { .. } | SourceError::FrameCodec { .. })) => Err(e),
            Err(e) => {
                self.close();
                Err(e)
            }
            other => other,
        }
    }

    fn stats(&self) -> SourceStats {
        let mut s = self.inner.as_ref().map(|i| i.stats()).unwrap_or_default();
        s.frames += self.carried.frames;
        s.dropped += self.carried.dropped;
        s.failures += self.carried.failures;
        if self.inner.is_none() && self.carried.frames == 0 {
            s.state = SourceState::Failed;
        }
        s
    }
}
