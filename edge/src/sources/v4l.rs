//! A V4L2 camera (feature `v4l`): any format of [`super::pixfmt`] (MJPG, YUYV, UYVY, NV12,
//! RGB3, BGR3, Bayer for the RGB camera; Y16/GREY for the IR camera), rows read with the
//! driver's `bytesperline`.
//!
//! Capture time: the driver's buffer timestamp (CLOCK_MONOTONIC, when the sensor finished
//! the frame) mapped to UTC by a sampled monotonic/realtime offset ([`MonoToUtc`], re-sampled
//! every second); a buffer without a monotonic timestamp gets its dequeue time, counted in
//! the log. Never the time after decoding or after waiting in the hand-over.
//!
//! Hand-over: the device is owned by a capture worker thread that copies each buffer out of
//! the driver's ring into a [`DropOldest`] of 2 buffers: when the consumer is behind, the
//! *oldest* waiting buffer is dropped (counted) and nothing is decoded until the consumer
//! takes a buffer in [`FrameSource::next_frame`], so no time goes into decoding a frame that
//! is thrown away.
//!
//! Size: the size the driver negotiated must be the one asked for (the calibration's); a
//! camera that cannot deliver it fails at stream start instead of streaming frames the
//! calibration does not describe.
//!
//! Watchdog: `v4l` can block forever in a dequeue on an unplugged or wedged camera, so
//! [`FrameSource::next_frame`] waits at most `watchdog` for a buffer; on expiry the worker is
//! abandoned (it exits when its ioctl returns, if ever), a fresh worker reopens the device on
//! the next call, and the timeout is returned so the runtime reports the camera `Failed` and
//! backs off. The stream also gets a poll timeout of `watchdog`, so a worker that is merely
//! slow exits on its own.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use protocol::time::SharedClock;
use protocol::CameraKind;
use v4l::buffer::Flags;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;

use super::capture::{check_negotiated_size, DropOldest, MonoToUtc, Popped};
use super::pixfmt::{decode_buffer, BufferFormat, FOURCCS};
use super::{FrameSource, SourceError, SourceStats, StatsTracker};
use crate::frame::Frame;

/// How to open the device.
#[derive(Debug, Clone)]
pub struct V4lOptions {
    /// Device node.
    pub device: PathBuf,
    /// Requested width (the calibration's; the negotiated one must equal it).
    pub width: u32,
    /// Requested height.
    pub height: u32,
    /// Requested FourCC (empty: MJPG for RGB, `Y16 ` for IR).
    pub fourcc: String,
    /// Longest wait for one frame before the device is reopened.
    pub watchdog: Duration,
}

/// One buffer copied out of the driver's ring, not yet decoded.
#[derive(Debug)]
struct RawBuffer {
    bytes: Vec<u8>,
    format: BufferFormat,
    capture_time_us: u64,
    /// The driver's frame counter (gaps are frames the driver dropped).
    sequence: u32,
}

type Delivery = Result<RawBuffer, SourceError>;

struct Worker {
    handover: Arc<DropOldest<Delivery>>,
    abandon: Arc<AtomicBool>,
}

/// A V4L2 capture device behind a watchdog.
pub struct V4lSource {
    options: V4lOptions,
    camera: CameraKind,
    clock: SharedClock,
    worker: Option<Worker>,
    frame_index: u64,
    /// Driver sequence of the last delivered buffer (per worker).
    last_sequence: Option<u32>,
    /// Buffers that did not decode (dropped, counted).
    undecodable: u64,
    tracker: StatsTracker,
    /// Buffers dropped by abandoned workers' hand-overs.
    dropped_before: u64,
    label: String,
}

impl V4lSource {
    /// What a hand-over result other than a buffer means for the source.
    fn failed(
        &mut self,
        popped: Popped<Result<RawBuffer, SourceError>>,
    ) -> Result<Option<Frame>, SourceError> {
        match popped {
            Popped::Item(Ok(_)) => unreachable!("handled by next_frame"),
            Popped::Item(Err(e)) => {
                self.abandon_worker();
                Err(e)
            }
            Popped::Timeout => {
                // Hung: abandon the worker (it may never return) and reopen next time.
                self.abandon_worker();
                self.tracker.on_failure();
                Err(SourceError::Timeout {
                    device: self.label.clone(),
                    waited_ms: self.options.watchdog.as_millis() as u64,
                })
            }
            Popped::Closed => {
                self.abandon_worker();
                Err(SourceError::Device {
                    device: self.label.clone(),
                    reason: "capture thread ended".into(),
                })
            }
        }
    }

    /// Prepares the source; the device is opened by the first `next_frame` (so a camera
    /// that is missing at start-up is retried like one that fails later).
    pub fn open(
        options: V4lOptions,
        camera: CameraKind,
        clock: SharedClock,
    ) -> Result<Self, SourceError> {
        let label = format!("v4l:{}", options.device.display());
        Ok(Self {
            options,
            camera,
            clock,
            worker: None,
            frame_index: 0,
            last_sequence: None,
            undecodable: 0,
            tracker: StatsTracker::default(),
            dropped_before: 0,
            label,
        })
    }

    fn spawn_worker(&mut self) -> Result<(), SourceError> {
        let handover = Arc::new(DropOldest::new(2));
        let abandon = Arc::new(AtomicBool::new(false));
        let options = self.options.clone();
        let camera = self.camera;
        let clock = self.clock.clone();
        let flag = abandon.clone();
        let out = handover.clone();
        std::thread::Builder::new()
            .name(format!("v4l-{}", options.device.display()))
            .spawn(move || capture_worker(options, camera, clock, out, flag))
            .map_err(|e| SourceError::Device {
                device: self.label.clone(),
                reason: format!("thread: {e}"),
            })?;
        self.worker = Some(Worker { handover, abandon });
        self.last_sequence = None;
        Ok(())
    }

    fn abandon_worker(&mut self) {
        if let Some(w) = self.worker.take() {
            w.abandon.store(true, Ordering::Relaxed);
            self.dropped_before += w.handover.dropped();
        }
    }
}

impl Drop for V4lSource {
    fn drop(&mut self) {
        self.abandon_worker();
    }
}

fn default_fourcc(camera: CameraKind) -> [u8; 4] {
    match camera {
        CameraKind::Rgb => *b"MJPG",
        CameraKind::Ir => *b"Y16 ",
    }
}

/// CLOCK_MONOTONIC now, microseconds (the clock V4L2 stamps buffers with).
// `i64::from`: time_t and c_long are 32 bits on some boards (a no-op on 64-bit ones).
#[allow(clippy::useless_conversion)]
fn monotonic_now_us() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    i64::from(ts.tv_sec) * 1_000_000 + i64::from(ts.tv_nsec) / 1000
}

/// The buffer's driver timestamp in monotonic µs, when the driver says it is monotonic.
// `i64::from`: time_t is 32 bits on some boards (a no-op on 64-bit ones).
#[allow(clippy::useless_conversion)]
fn driver_time_us(meta: &v4l::buffer::Metadata) -> Option<i64> {
    let kind = meta.flags & Flags::TIMESTAMP_MASK;
    (kind == Flags::TIMESTAMP_MONOTONIC)
        .then(|| i64::from(meta.timestamp.sec) * 1_000_000 + i64::from(meta.timestamp.usec))
}

fn capture_worker(
    options: V4lOptions,
    camera: CameraKind,
    clock: SharedClock,
    out: Arc<DropOldest<Delivery>>,
    abandon: Arc<AtomicBool>,
) {
    let device = options.device.display().to_string();
    let fail = |reason: String| SourceError::Device {
        device: device.clone(),
        reason,
    };
    let opened = (|| -> Result<_, SourceError> {
        let dev =
            v4l::Device::with_path(&options.device).map_err(|e| fail(format!("open: {e}")))?;
        let mut fmt = dev.format().map_err(|e| fail(format!("get format: {e}")))?;
        fmt.width = options.width;
        fmt.height = options.height;
        let wanted = match options.fourcc.as_bytes() {
            [a, b, c, d] => [*a, *b, *c, *d],
            _ => default_fourcc(camera),
        };
        fmt.fourcc = v4l::FourCC::new(&wanted);
        let fmt = dev
            .set_format(&fmt)
            .map_err(|e| fail(format!("set format: {e}")))?;
        check_negotiated_size((options.width, options.height), (fmt.width, fmt.height))
            .map_err(fail)?;
        if fmt.fourcc.repr != wanted || !FOURCCS.contains(&&fmt.fourcc.repr) {
            return Err(fail(format!(
                "the camera negotiated pixel format {}, asked for {}",
                fmt.fourcc,
                String::from_utf8_lossy(&wanted)
            )));
        }
        let mut stream =
            v4l::io::mmap::Stream::with_buffers(&dev, v4l::buffer::Type::VideoCapture, 4)
                .map_err(|e| fail(format!("buffers: {e}")))?;
        stream.set_timeout(options.watchdog);
        Ok((dev, fmt, stream))
    })();
    let (_dev, fmt, mut stream) = match opened {
        Ok(v) => v,
        Err(e) => {
            out.push(Err(e));
            out.close();
            return;
        }
    };
    let format = BufferFormat {
        fourcc: fmt.fourcc.repr,
        width: fmt.width,
        height: fmt.height,
        bytesperline: fmt.stride,
    };
    tracing::info!(device = %device, width = fmt.width, height = fmt.height, stride = fmt.stride, fourcc = %fmt.fourcc, "camera opened");
    let sample = || MonoToUtc::sample(&mut monotonic_now_us, &mut || clock.now_us());
    let mut to_utc = sample();
    let mut untimed = 0u64;
    let mut errored = 0u64;
    while !abandon.load(Ordering::Relaxed) {
        match stream.next() {
            Ok((_, meta)) if meta.flags.contains(v4l::buffer::Flags::ERROR) => {
                // The driver says the buffer is damaged (an incomplete UVC frame): drop it,
                // it is not a camera failure.
                errored += 1;
                if errored.is_power_of_two() {
                    tracing::warn!(device = %device, buffers = errored, "buffers the driver flagged as damaged: dropped");
                }
            }
            Ok((bytes, meta)) => {
                let now = monotonic_now_us();
                if to_utc.stale(now) {
                    to_utc = sample();
                }
                let (capture_time_us, from_driver) =
                    to_utc.capture_utc_us(driver_time_us(meta), now);
                if !from_driver {
                    untimed += 1;
                    if untimed.is_power_of_two() {
                        tracing::warn!(device = %device, buffers = untimed, "buffers without a monotonic driver timestamp: using the dequeue time");
                    }
                }
                let used = (meta.bytesused as usize).min(bytes.len());
                out.push(Ok(RawBuffer {
                    bytes: bytes[..used].to_vec(),
                    format,
                    capture_time_us,
                    sequence: meta.sequence,
                }));
            }
            Err(e) => {
                out.push(Err(fail(format!("capture: {e}"))));
                out.close();
                return;
            }
        }
    }
    out.close();
}

impl FrameSource for V4lSource {
    fn camera(&self) -> CameraKind {
        self.camera
    }

    fn name(&self) -> String {
        self.label.clone()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.worker.is_none() {
            self.spawn_worker()?;
        }
        loop {
            let Some(worker) = self.worker.as_ref() else {
                return Ok(None);
            };
            let raw = match worker.handover.pop_timeout(self.options.watchdog) {
                Popped::Item(Ok(raw)) => raw,
                other => return self.failed(other),
            };
            // Frames the driver itself dropped show as sequence gaps.
            if let Some(last) = self.last_sequence {
                let gap = raw.sequence.wrapping_sub(last).saturating_sub(1);
                if gap > 0 && gap < 1 << 16 {
                    self.tracker.on_dropped(u64::from(gap));
                }
            }
            self.last_sequence = Some(raw.sequence);
            // Decoded only now: a buffer dropped in the hand-over never was. A buffer that
            // does not decode (a corrupt MJPEG frame) is dropped and counted; the next one is
            // taken at once (no back-off: the camera is fine).
            let data = match decode_buffer(&raw.bytes, &raw.format, self.camera) {
                Ok(data) => data,
                Err(e) => {
                    self.tracker.on_dropped(1);
                    self.undecodable += 1;
                    if self.undecodable.is_power_of_two() {
                        tracing::warn!(device = %self.label, buffers = self.undecodable, error = %e, "buffers that do not decode: dropped");
                    }
                    continue;
                }
            };
            let frame = Frame::new(self.camera, raw.capture_time_us, self.frame_index, data);
            self.tracker.on_frame(self.frame_index);
            self.frame_index += 1;
            return Ok(Some(frame));
        }
    }

    fn stats(&self) -> SourceStats {
        let mut s = self.tracker.stats();
        s.dropped += self.dropped_before + self.worker.as_ref().map_or(0, |w| w.handover.dropped());
        s
    }

    fn reopen(&mut self) -> Result<(), SourceError> {
        self.abandon_worker();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::time::SystemClock;

    #[test]
    fn a_missing_camera_fails_without_hanging() {
        let options = V4lOptions {
            device: PathBuf::from("/dev/video-does-not-exist"),
            width: 640,
            height: 480,
            fourcc: String::new(),
            watchdog: Duration::from_millis(500),
        };
        let mut src = V4lSource::open(options, CameraKind::Rgb, Arc::new(SystemClock)).unwrap();
        let err = src.next_frame().unwrap_err();
        assert!(err.to_string().contains("video-does-not-exist"), "{err}");
        // Retried on the next call (a new worker), again an error, not a hang.
        assert!(src.next_frame().is_err());
    }
}
