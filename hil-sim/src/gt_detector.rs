//! The ground-truth detector plugged into the real edge pipeline through the edge's
//! `ObjectDetector` trait: it reads the frame tag from the image it is given, looks the
//! instant up in the world, projects the true actors into that image and returns their
//! visible boxes with the measured errors of the real detector (see
//! [`crate::truth::TruthDetector`]). Objects under sun glare (saturated pixels at the box
//! centre) are missed, as a real detector would.

use std::sync::Arc;

use edge::detect::{DetectError, ObjectDetector, PixelDetection};
use geometry::Intrinsics;

use crate::render::View;
use crate::schedule::CameraSchedule;
use crate::tag::{unwrap_index, TagReader};
use crate::truth::TruthDetector;
use crate::world::World;

/// Which image the pipeline hands to the detector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DetectorImage {
    /// The raw, distorted frame.
    Raw,
    /// The frame undistorted to the pinhole camera `k_new` (same size).
    Undistorted { k_new: Intrinsics },
}

/// Where the detector tells the simulation what it did: frames whose tag could not be read,
/// and which true objects it detected when (the ruler's "detected by" figures).
pub trait DetectorSink: Send + Sync {
    /// One more untagged frame.
    fn untagged(&self);
    /// The detector boxed true object `truth_id` in a frame that shows the world at `t_s`.
    fn detected(&self, _t_s: f64, _truth_id: u32) {}
}

/// Ground-truth detector of one box's RGB camera.
#[derive(Clone)]
pub struct GroundTruthDetector {
    world: Arc<World>,
    view: View,
    image: DetectorImage,
    reader: TagReader,
    truth: TruthDetector,
    /// Site class names, indexed by `PixelDetection::class`.
    classes: Vec<String>,
    /// When each frame of this camera was captured (the renderer's schedule).
    schedule: CameraSchedule,
    last_index: u64,
    /// Frames without a readable tag (black frames, glare over the tag).
    pub untagged_frames: u64,
    /// Pinhole intrinsics the output boxes are expressed in (default: the image's).
    output_k: Option<Intrinsics>,
    sink: Option<Arc<dyn DetectorSink>>,
}

impl std::fmt::Debug for GroundTruthDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GroundTruthDetector")
            .field("image", &self.image)
            .field("classes", &self.classes)
            .field("untagged_frames", &self.untagged_frames)
            .finish()
    }
}

impl GroundTruthDetector {
    /// A detector for the RGB camera `view` of a box whose frames are rendered on
    /// `schedule` (frame `i` shows the world at `schedule.true_time_s(i)`).
    pub fn new(
        world: Arc<World>,
        view: View,
        image: DetectorImage,
        truth: TruthDetector,
        classes: Vec<String>,
        schedule: CameraSchedule,
    ) -> Self {
        let reader = match &image {
            DetectorImage::Raw => TagReader::distorted(&view.camera),
            DetectorImage::Undistorted { k_new } => TagReader::undistorted(&view.camera, k_new),
        };
        Self {
            world,
            view,
            image,
            reader,
            truth,
            classes,
            schedule,
            last_index: 0,
            untagged_frames: 0,
            output_k: None,
            sink: None,
        }
    }

    /// Expresses output boxes in the undistorted frame of `k` (the host's convention: the
    /// camera's own intrinsics) whatever camera matrix the pipeline's undistortion used.
    pub fn with_output_intrinsics(mut self, k: Intrinsics) -> Self {
        self.output_k = Some(k);
        self
    }

    /// Also reports untagged frames and the true objects it detected to `sink`.
    pub fn with_sink(mut self, sink: Arc<dyn DetectorSink>) -> Self {
        self.sink = Some(sink);
        self
    }

    /// Detections for `img` as `(site class name, score, box)`, without the class index.
    pub fn detect_named(&mut self, img: &image::RgbImage) -> Vec<crate::truth::TruthDetection> {
        let Some(tag) = self.reader.read(img) else {
            self.untagged_frames += 1;
            if let Some(sink) = &self.sink {
                sink.untagged();
            }
            return Vec::new();
        };
        let index = unwrap_index(tag, self.last_index);
        self.last_index = index;
        let t_s = self.schedule.true_time_s(index);
        let actors = self.world.state_at(t_s);
        let (w, h) = img.dimensions();
        let mut dets = match self.image {
            DetectorImage::Undistorted { k_new } => {
                let k = self.output_k.unwrap_or(k_new);
                self.truth.detect(&self.view, &k, w, h, &actors, index)
            }
            DetectorImage::Raw => {
                let view = &self.view;
                self.truth
                    .detect_with(view, |p| view.project(p), w, h, &actors, index)
            }
        };
        dets.retain(|d| {
            // Edge coordinates: the pixel holding the box centre.
            let cx = ((d.bbox[0] + d.bbox[2]) / 2.0).floor() as u32;
            let cy = ((d.bbox[1] + d.bbox[3]) / 2.0).floor() as u32;
            match img.get_pixel_checked(cx, cy) {
                Some(p) => p.0.iter().any(|c| *c < 250),
                None => false,
            }
        });
        if let Some(sink) = &self.sink {
            // What `detect` hands the edge: boxes of a site class only.
            let sent = dets.iter().filter(|d| self.classes.contains(&d.class));
            for id in sent.filter_map(|d| d.truth_id) {
                sink.detected(t_s, id);
            }
        }
        dets
    }
}

impl ObjectDetector for GroundTruthDetector {
    fn detect(&mut self, image: &image::RgbImage) -> Result<Vec<PixelDetection>, DetectError> {
        let named = self.detect_named(image);
        Ok(named
            .into_iter()
            .filter_map(|d| {
                let class = self.classes.iter().position(|c| *c == d.class)?;
                Some(PixelDetection {
                    class: class as u8,
                    score: d.score,
                    bbox_px: d.bbox,
                })
            })
            .collect())
    }

    fn site_classes(&self) -> Vec<String> {
        self.classes.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::Renderer;
    use crate::rig::build_rigs;
    use crate::scenario::{DetectorSpec, Scenario};
    use std::path::Path;

    fn scenario() -> Scenario {
        Scenario::from_toml(
            r#"
name = "gt"
seed = 5
duration_s = 10.0
[site]
size_m = [20.0, 16.0]
[cameras]
count = 1
rgb = { width = 480, height = 270, hfov_deg = 75.0, distortion = [-0.12, 0.03, 0.0, 0.0, 0.0] }
ir = { width = 160, height = 128, hfov_deg = 50.0 }
[[workers]]
waypoints = [[6.0, 6.0], [14.0, 10.0]]
vest = [250, 120, 20]
"#,
            Path::new("gt.toml"),
        )
        .unwrap()
    }

    #[test]
    fn detects_the_worker_in_the_undistorted_frame_of_the_real_edge_stage() {
        let s = scenario();
        let world = Arc::new(World::new(&s));
        let rig = &build_rigs(&s)[0];
        let view = View::new(rig.rgb, rig.site_from_rgb);
        let renderer = Renderer::new_rgb(view.clone(), &s.site);
        let stage = edge::stages::UndistortStage::new(&rig.rgb, 0.0).unwrap();
        let (k_new, _) = geometry::undistort::new_camera_matrix(&rig.rgb, 0.0, (480, 270));
        let spec = DetectorSpec {
            box_noise_px: Some(0.0),
            false_positives_per_frame: 0.0,
            ..DetectorSpec::default()
        };
        let mut det = GroundTruthDetector::new(
            world.clone(),
            view.clone(),
            DetectorImage::Undistorted { k_new },
            TruthDetector::new(spec, vec!["worker".into()], 1),
            vec!["worker".into()],
            rig.timing.rgb,
        );
        // The worker is detected with the curve's recall: the first frame from 17 on that
        // has it.
        let (t, undistorted, d) = (17..60)
            .find_map(|frame_index: u64| {
                let t = rig.timing.rgb.true_time_s(frame_index);
                let mut img = renderer.render_rgb(&world.state_at(t), 1);
                crate::tag::stamp(&mut img, frame_index);
                let undistorted = stage.apply(&img);
                let d = det.detect(&undistorted).unwrap();
                (!d.is_empty()).then_some((t, undistorted, d))
            })
            .expect("the worker is detected in one of 43 frames");
        assert_eq!(det.untagged_frames, 0, "tag must survive undistortion");
        assert_eq!(d.len(), 1);
        let exact = crate::truth::undistorted_box(&view, &world.state_at(t)[0], &k_new).unwrap();
        // The visible box of an unoccluded worker is its projected box, up to the sampling.
        for (got, want) in d[0].bbox_px.iter().zip(exact) {
            assert!(
                ((got - crate::truth::EDGE_FROM_CENTRE_PX) as f64 - want).abs() < 0.5,
                "{:?} vs {exact:?}",
                d[0].bbox_px
            );
        }
        // The worker's pixels in the undistorted image are where the box says (vest colour,
        // not ground): the rendered image and the truth agree through the real remap.
        let cx = ((exact[0] + exact[2]) / 2.0).round() as u32;
        let cy = (exact[1] + 0.45 * (exact[3] - exact[1])).round() as u32;
        let p = undistorted.get_pixel(cx, cy).0;
        assert!(
            p[0] > p[2] + 60,
            "expected the orange vest at {cx},{cy}, got {p:?}"
        );
        // A black frame: no tag, no detections.
        let black = image::RgbImage::new(480, 270);
        assert!(det.detect(&black).unwrap().is_empty());
        assert_eq!(det.untagged_frames, 1);
    }
}
