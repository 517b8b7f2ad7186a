//! Image files as a camera: one file or a directory of files (sorted by name), delivered at
//! a fixed rate, looping or ending after the last.
//!
//! Decoding by camera kind: for RGB every image becomes 8-bit RGB; for IR a 16-bit grey
//! image (PNG/TIFF) stays raw values ([`FrameData::Gray16`], read as °C by the pipeline's
//! configured Y16 semantics), an 8-bit grey image stays [`FrameData::Gray8`], a colour image
//! gives its R channel as [`FrameData::Gray8`] (S1: the R channel is proportional to
//! temperature; both are relative levels, never °C), and a radiometric FLIR JPEG is decoded
//! to °C ([`FrameData::Thermal`]) by [`crate::thermal`]'s FLIR decoder; its failure is an
//! error, never a fallback to the palette picture. A DJI R-JPEG (DJI's own encoding) is
//! refused ([`crate::thermal::ThermalError::DjiRJpeg`]).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use protocol::time::SharedClock;
use protocol::{CameraKind, SourceState};

use super::{FrameSource, SourceError, SourceStats, StatsTracker};
use crate::frame::{Frame, FrameData};

/// File extensions read from a directory (lower case).
const IMAGE_EXTENSIONS: [&str; 5] = ["jpg", "jpeg", "png", "tif", "tiff"];

/// One image file or a directory of them, as a camera.
#[derive(Debug)]
pub struct ImageFileSource {
    camera: CameraKind,
    label: String,
    files: Vec<PathBuf>,
    next_file: usize,
    looping: bool,
    period: Duration,
    next_due: Option<Instant>,
    frame_index: u64,
    clock: SharedClock,
    tracker: StatsTracker,
    /// With a single file, the decoded frame is kept instead of decoding it again.
    cached: Option<FrameData>,
}

impl ImageFileSource {
    /// Opens `path` (a file, or a directory whose image files are read in name order),
    /// delivering `fps` frames per second (≤ 0: as fast as asked).
    pub fn open(
        path: &Path,
        camera: CameraKind,
        fps: f64,
        looping: bool,
        clock: SharedClock,
    ) -> Result<Self, SourceError> {
        let files = list_images(path)?;
        let period = if fps > 0.0 && fps.is_finite() {
            Duration::from_secs_f64(1.0 / fps)
        } else {
            Duration::ZERO
        };
        Ok(Self {
            camera,
            label: format!("images:{}", path.display()),
            files,
            next_file: 0,
            looping,
            period,
            next_due: None,
            frame_index: 0,
            clock,
            tracker: StatsTracker::default(),
            cached: None,
        })
    }

    /// The files this source plays, in order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    fn pace(&mut self) {
        let now = Instant::now();
        if let Some(due) = self.next_due {
            if due > now {
                std::thread::sleep(due - now);
            }
            // Keep a steady rate, but don't try to catch up after a long pause.
            let next = due + self.period;
            self.next_due = Some(if next < Instant::now() {
                Instant::now() + self.period
            } else {
                next
            });
        } else {
            self.next_due = Some(now + self.period);
        }
    }
}

impl FrameSource for ImageFileSource {
    fn camera(&self) -> CameraKind {
        self.camera
    }

    fn name(&self) -> String {
        self.label.clone()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.next_file >= self.files.len() {
            if !self.looping || self.files.is_empty() {
                self.tracker.set_state(SourceState::Stalled);
                return Ok(None);
            }
            self.next_file = 0;
        }
        self.pace();
        let path = self.files[self.next_file].clone();
        self.next_file += 1;
        let data = match (&self.cached, self.files.len()) {
            (Some(data), 1) => data.clone(),
            _ => {
                let data = decode_image_file(&path, self.camera)?;
                if self.files.len() == 1 {
                    self.cached = Some(data.clone());
                }
                data
            }
        };
        let frame = Frame::new(self.camera, self.clock.now_us(), self.frame_index, data);
        self.tracker.on_frame(self.frame_index);
        self.frame_index += 1;
        Ok(Some(frame))
    }

    fn stats(&self) -> SourceStats {
        self.tracker.stats()
    }
}

/// The image files at `path`: the file itself, or a directory's image files sorted by name.
pub fn list_images(path: &Path) -> Result<Vec<PathBuf>, SourceError> {
    let meta = std::fs::metadata(path).map_err(|source| SourceError::Io {
        path: path.into(),
        source,
    })?;
    if !meta.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let entries = std::fs::read_dir(path).map_err(|source| SourceError::Io {
        path: path.into(),
        source,
    })?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| SourceError::Io {
            path: path.into(),
            source,
        })?;
        let file = entry.path();
        let is_image = file
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()));
        if is_image && file.is_file() {
            files.push(file);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(SourceError::NoImages { path: path.into() });
    }
    Ok(files)
}

/// Whether a JPEG carries FLIR radiometric data (an APP1 segment starting with `FLIR\0`).
pub fn is_flir_jpeg(bytes: &[u8]) -> bool {
    if bytes.len() < 4 || bytes[0] != 0xFF || bytes[1] != 0xD8 {
        return false;
    }
    let mut pos = 2;
    while pos + 4 <= bytes.len() {
        if bytes[pos] != 0xFF {
            return false;
        }
        let marker = bytes[pos + 1];
        // Start of scan: no more metadata segments.
        if marker == 0xDA {
            return false;
        }
        let len = u16::from_be_bytes([bytes[pos + 2], bytes[pos + 3]]) as usize;
        let body = pos + 4;
        if marker == 0xE1 && bytes.get(body..body + 5) == Some(b"FLIR\0".as_slice()) {
            return true;
        }
        pos += 2 + len;
    }
    false
}

/// Decodes one image file into the frame data a camera of kind `camera` delivers (see the
/// module docs).
pub fn decode_image_file(path: &Path, camera: CameraKind) -> Result<FrameData, SourceError> {
    let bytes = std::fs::read(path).map_err(|source| SourceError::Io {
        path: path.into(),
        source,
    })?;
    decode_image_bytes(&bytes, camera).map_err(|reason| SourceError::Decode {
        path: path.into(),
        reason,
    })
}

/// [`decode_image_file`] on bytes in memory; the error is the decoder's message.
pub fn decode_image_bytes(bytes: &[u8], camera: CameraKind) -> Result<FrameData, String> {
    if camera == CameraKind::Ir && is_flir_jpeg(bytes) {
        if let Some(thermal) = decode_flir(bytes)? {
            return Ok(FrameData::Thermal(thermal));
        }
    }
    if camera == CameraKind::Ir && crate::thermal::is_dji_rjpeg(bytes) {
        return Err(crate::thermal::ThermalError::DjiRJpeg.to_string());
    }
    let image = image::load_from_memory(bytes).map_err(|e| e.to_string())?;
    Ok(match camera {
        CameraKind::Rgb => FrameData::Rgb(image.into_rgb8()),
        CameraKind::Ir => match image {
            image::DynamicImage::ImageLuma16(gray) => FrameData::Gray16(gray),
            image::DynamicImage::ImageLuma8(gray) => FrameData::Gray8(gray),
            image::DynamicImage::ImageLumaA16(_) => FrameData::Gray16(image.into_luma16()),
            image::DynamicImage::ImageLumaA8(_) => FrameData::Gray8(image.into_luma8()),
            other => {
                let rgb = other.into_rgb8();
                let (w, h) = rgb.dimensions();
                let red: Vec<u8> = rgb.pixels().map(|p| p.0[0]).collect();
                FrameData::Gray8(
                    image::GrayImage::from_raw(w, h, red).ok_or("R channel size mismatch")?,
                )
            }
        },
    })
}

/// Radiometric FLIR JPEG → °C through [`crate::thermal::decode_flir_jpeg`]; `Ok(None)` (a
/// FLIR JPEG without radiometric data) lets the caller fall back to the visible image.
fn decode_flir(bytes: &[u8]) -> Result<Option<crate::frame::ThermalImage>, String> {
    match crate::thermal::decode_flir_jpeg(bytes) {
        Ok(flir) => flir
            .to_thermal()
            .map(Some)
            .map_err(|e| format!("FLIR radiometric data: {e}")),
        Err(crate::thermal::ThermalError::MissingRecord { record }) => {
            tracing::debug!(
                record,
                "FLIR JPEG without radiometric data; using its visible image"
            );
            Ok(None)
        }
        Err(e) => Err(format!("FLIR radiometric data: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::time::SystemClock;
    use std::sync::Arc;

    fn testdata(rel: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../testdata")
            .join(rel)
    }

    #[test]
    fn sixteen_bit_png_stays_raw_counts() {
        let dir = std::env::temp_dir().join(format!("edge-img-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ir16.png");
        let img = crate::frame::Gray16Image::from_fn(4, 3, |x, y| {
            image::Luma([(x * 1000 + y) as u16 + 30000])
        });
        img.save(&path).unwrap();
        match decode_image_file(&path, CameraKind::Ir).unwrap() {
            FrameData::Gray16(back) => assert_eq!(back, img),
            other => panic!("decoded as {:?}", other.dimensions()),
        }
        match decode_image_file(&path, CameraKind::Rgb).unwrap() {
            FrameData::Rgb(rgb) => assert_eq!(rgb.dimensions(), (4, 3)),
            other => panic!("decoded as {:?}", other.dimensions()),
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn colour_ir_gives_red_channel() {
        let rgb = image::RgbImage::from_fn(3, 2, |x, y| image::Rgb([(x * 10 + y) as u8, 200, 100]));
        let mut png = Vec::new();
        rgb.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        match decode_image_bytes(&png, CameraKind::Ir).unwrap() {
            FrameData::Gray8(g) => assert_eq!(g.get_pixel(2, 1).0[0], 21),
            other => panic!("decoded as {:?}", other.dimensions()),
        }
    }

    #[test]
    fn directory_plays_in_order_then_ends() {
        let dir = testdata("thermal");
        let mut src =
            ImageFileSource::open(&dir, CameraKind::Ir, 0.0, false, Arc::new(SystemClock)).unwrap();
        let n = src.files().len();
        assert!(n >= 2, "testdata/thermal should hold several images");
        let mut seen = 0;
        while let Some(frame) = src.next_frame().unwrap() {
            assert_eq!(frame.frame_index, seen as u64);
            seen += 1;
        }
        assert_eq!(seen, n);
        assert_eq!(src.stats().frames, n as u64);
        assert_eq!(src.stats().state, SourceState::Stalled);
    }

    #[test]
    fn flir_jpegs_are_recognised() {
        let flir = std::fs::read(testdata("thermal/thermal_flirone_mug.jpg"));
        let bytes =
            flir.expect("testdata/thermal/thermal_flirone_mug.jpg is vendored with the repo");
        assert!(is_flir_jpeg(&bytes));
        let photo = std::fs::read(testdata("photos/darknet_dog.jpg"))
            .expect("testdata/photos/darknet_dog.jpg");
        assert!(!is_flir_jpeg(&photo));
    }

    #[test]
    fn flir_jpeg_decodes_to_celsius() {
        let path = testdata("thermal/thermal_flirone_mug.jpg");
        match decode_image_file(&path, CameraKind::Ir).unwrap() {
            FrameData::Thermal(t) => {
                let max = t.celsius.iter().cloned().fold(f32::MIN, f32::max);
                let min = t.celsius.iter().cloned().fold(f32::MAX, f32::min);
                assert!(
                    min > -40.0 && max < 150.0 && max > min + 5.0,
                    "{min}..{max} °C"
                );
            }
            other => panic!("FLIR JPEG decoded as {:?} non-thermal", other.dimensions()),
        }
        // The RGB camera sees the embedded visible JPEG.
        assert!(matches!(
            decode_image_file(&path, CameraKind::Rgb).unwrap(),
            FrameData::Rgb(_)
        ));
    }

    #[test]
    fn missing_path_names_the_file() {
        let err = ImageFileSource::open(
            Path::new("/nonexistent/frames"),
            CameraKind::Rgb,
            1.0,
            true,
            Arc::new(SystemClock),
        )
        .unwrap_err();
        assert!(err.to_string().contains("/nonexistent/frames"), "{err}");
    }
}
