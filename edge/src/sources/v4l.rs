//! A V4L2 camera (feature `v4l`): MJPG/YUYV/RGB3 for the RGB camera, Y16/GREY for the IR
//! camera.
//!
//! Watchdog: `v4l` can block forever in a dequeue on an unplugged or wedged camera, so the
//! device is owned by a capture worker thread that hands frames over a bounded channel
//! (2 frames; a full channel drops the frame and counts it). [`FrameSource::next_frame`]
//! waits at most `watchdog` for a frame; on expiry the worker is abandoned (it exits when its
//! ioctl returns, if ever), a fresh worker reopens the device on the next call, and the
//! timeout is returned so the runtime reports the camera `Failed` and backs off. The stream
//! also gets a poll timeout of `watchdog`, so a worker that is merely slow exits on its own.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use protocol::time::SharedClock;
use protocol::CameraKind;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;

use super::{FrameSource, SourceError, SourceStats, StatsTracker};
use crate::frame::{Frame, FrameData, Gray16Image};

/// How to open the device.
#[derive(Debug, Clone)]
pub struct V4lOptions {
    /// Device node.
    pub device: PathBuf,
    /// Requested width.
    pub width: u32,
    /// Requested height.
    pub height: u32,
    /// Requested FourCC (empty: MJPG for RGB, `Y16 ` for IR).
    pub fourcc: String,
    /// Longest wait for one frame before the device is reopened.
    pub watchdog: Duration,
}

type Delivery = Result<FrameData, SourceError>;

struct Worker {
    rx: Receiver<Delivery>,
    abandon: Arc<AtomicBool>,
}

/// A V4L2 capture device behind a watchdog.
pub struct V4lSource {
    options: V4lOptions,
    camera: CameraKind,
    clock: SharedClock,
    worker: Option<Worker>,
    frame_index: u64,
    tracker: StatsTracker,
    dropped: Arc<AtomicU64>,
    label: String,
}

impl V4lSource {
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
            tracker: StatsTracker::default(),
            dropped: Arc::new(AtomicU64::new(0)),
            label,
        })
    }

    fn spawn_worker(&mut self) -> Result<(), SourceError> {
        let (tx, rx) = sync_channel::<Delivery>(2);
        let abandon = Arc::new(AtomicBool::new(false));
        let options = self.options.clone();
        let camera = self.camera;
        let flag = abandon.clone();
        let dropped = self.dropped.clone();
        std::thread::Builder::new()
            .name(format!("v4l-{}", options.device.display()))
            .spawn(move || capture_worker(options, camera, tx, flag, dropped))
            .map_err(|e| SourceError::Device {
                device: self.label.clone(),
                reason: format!("thread: {e}"),
            })?;
        self.worker = Some(Worker { rx, abandon });
        Ok(())
    }

    fn abandon_worker(&mut self) {
        if let Some(w) = self.worker.take() {
            w.abandon.store(true, Ordering::Relaxed);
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

fn capture_worker(
    options: V4lOptions,
    camera: CameraKind,
    tx: SyncSender<Delivery>,
    abandon: Arc<AtomicBool>,
    dropped: Arc<AtomicU64>,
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
        let mut stream =
            v4l::io::mmap::Stream::with_buffers(&dev, v4l::buffer::Type::VideoCapture, 4)
                .map_err(|e| fail(format!("buffers: {e}")))?;
        stream.set_timeout(options.watchdog);
        Ok((dev, fmt, stream))
    })();
    let (_dev, fmt, mut stream) = match opened {
        Ok(v) => v,
        Err(e) => {
            let _ = tx.send(Err(e));
            return;
        }
    };
    tracing::info!(device = %device, width = fmt.width, height = fmt.height, fourcc = %fmt.fourcc, "camera opened");
    while !abandon.load(Ordering::Relaxed) {
        let delivery = match stream.next() {
            Ok((bytes, meta)) => {
                let used = (meta.bytesused as usize).min(bytes.len());
                decode(
                    &bytes[..used],
                    fmt.width,
                    fmt.height,
                    &fmt.fourcc.repr,
                    camera,
                )
                .map_err(|reason| SourceError::Decode {
                    path: options.device.clone(),
                    reason,
                })
            }
            Err(e) => {
                let _ = tx.send(Err(fail(format!("capture: {e}"))));
                return;
            }
        };
        match tx.try_send(delivery) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                dropped.fetch_add(1, Ordering::Relaxed);
            }
            Err(TrySendError::Disconnected(_)) => return,
        }
    }
}

/// Decodes one V4L2 buffer into frame data.
pub fn decode(
    bytes: &[u8],
    width: u32,
    height: u32,
    fourcc: &[u8; 4],
    camera: CameraKind,
) -> Result<FrameData, String> {
    let pixels = width as usize * height as usize;
    let need = |n: usize| {
        if bytes.len() < n {
            Err(format!(
                "{} bytes for a {width}x{height} {} frame, need {n}",
                bytes.len(),
                String::from_utf8_lossy(fourcc)
            ))
        } else {
            Ok(())
        }
    };
    match fourcc {
        b"MJPG" | b"JPEG" => {
            let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Jpeg)
                .map_err(|e| e.to_string())?;
            Ok(match camera {
                CameraKind::Rgb => FrameData::Rgb(img.into_rgb8()),
                CameraKind::Ir => FrameData::Gray8(img.into_luma8()),
            })
        }
        b"YUYV" => {
            need(pixels * 2)?;
            Ok(FrameData::Rgb(rgb_from_yuyv(
                &bytes[..pixels * 2],
                width,
                height,
            )))
        }
        b"RGB3" => {
            need(pixels * 3)?;
            image::RgbImage::from_raw(width, height, bytes[..pixels * 3].to_vec())
                .map(FrameData::Rgb)
                .ok_or_else(|| "RGB3 size".to_string())
        }
        b"GREY" => {
            need(pixels)?;
            image::GrayImage::from_raw(width, height, bytes[..pixels].to_vec())
                .map(FrameData::Gray8)
                .ok_or_else(|| "GREY size".to_string())
        }
        b"Y16 " => {
            need(pixels * 2)?;
            let raw = bytes[..pixels * 2]
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            Gray16Image::from_raw(width, height, raw)
                .map(FrameData::Gray16)
                .ok_or_else(|| "Y16 size".to_string())
        }
        other => Err(format!(
            "unsupported pixel format {}",
            String::from_utf8_lossy(other)
        )),
    }
}

/// YUYV 4:2:2 (BT.601, limited range) → RGB.
pub fn rgb_from_yuyv(yuyv: &[u8], width: u32, height: u32) -> image::RgbImage {
    let mut out = Vec::with_capacity(width as usize * height as usize * 3);
    for quad in yuyv.chunks_exact(4) {
        let (y0, u, y1, v) = (quad[0], quad[1], quad[2], quad[3]);
        for y in [y0, y1] {
            let c = (i32::from(y) - 16) * 298;
            let d = i32::from(u) - 128;
            let e = i32::from(v) - 128;
            let clamp = |x: i32| ((x + 128) >> 8).clamp(0, 255) as u8;
            out.push(clamp(c + 409 * e));
            out.push(clamp(c - 100 * d - 208 * e));
            out.push(clamp(c + 516 * d));
        }
    }
    out.resize(width as usize * height as usize * 3, 0);
    image::RgbImage::from_raw(width, height, out)
        .unwrap_or_else(|| image::RgbImage::new(width, height))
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
        let Some(worker) = self.worker.as_ref() else {
            return Ok(None);
        };
        match worker.rx.recv_timeout(self.options.watchdog) {
            Ok(Ok(data)) => {
                let frame = Frame::new(self.camera, self.clock.now_us(), self.frame_index, data);
                self.tracker.on_frame(self.frame_index);
                self.frame_index += 1;
                Ok(Some(frame))
            }
            Ok(Err(e @ SourceError::Decode { .. })) => Err(e),
            Ok(Err(e)) => {
                self.abandon_worker();
                Err(e)
            }
            Err(RecvTimeoutError::Timeout) => {
                // Hung: abandon the worker (it may never return) and reopen next time.
                self.abandon_worker();
                self.tracker.on_failure();
                Err(SourceError::Timeout {
                    device: self.label.clone(),
                    waited_ms: self.options.watchdog.as_millis() as u64,
                })
            }
            Err(RecvTimeoutError::Disconnected) => {
                self.abandon_worker();
                Err(SourceError::Device {
                    device: self.label.clone(),
                    reason: "capture thread ended".into(),
                })
            }
        }
    }

    fn stats(&self) -> SourceStats {
        let mut s = self.tracker.stats();
        s.dropped += self.dropped.load(Ordering::Relaxed);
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
    fn yuyv_grey_and_y16_decode() {
        // Y=235 (white), U=V=128 → white; Y=16 → black.
        let yuyv = [235, 128, 16, 128];
        let FrameData::Rgb(rgb) = decode(&yuyv, 2, 1, b"YUYV", CameraKind::Rgb).unwrap() else {
            panic!()
        };
        assert_eq!(rgb.get_pixel(0, 0).0, [255, 255, 255]);
        assert_eq!(rgb.get_pixel(1, 0).0, [0, 0, 0]);
        let FrameData::Gray16(g) =
            decode(&[0x34, 0x12, 0xff, 0x00], 2, 1, b"Y16 ", CameraKind::Ir).unwrap()
        else {
            panic!()
        };
        assert_eq!(g.as_raw(), &vec![0x1234, 0x00ff]);
        assert!(decode(&[1, 2, 3], 2, 1, b"Y16 ", CameraKind::Ir).is_err());
        assert!(decode(&[1, 2], 2, 1, b"NV12", CameraKind::Rgb).is_err());
    }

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
