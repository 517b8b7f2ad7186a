//! A source fed through a bounded channel: the simulator renders frames and pushes them in
//! with [`FrameSender::push`], which never blocks (a full channel drops its oldest frame and
//! counts it). The source ends once every sender is dropped and the channel is drained.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use protocol::{CameraKind, SourceState};

use super::{FrameSource, SourceError, SourceStats, StatsTracker};
use crate::frame::Frame;
use crate::runtime::queue::{DropOldestQueue, Pop};

#[derive(Debug)]
struct Shared {
    queue: DropOldestQueue<Frame>,
    senders: AtomicUsize,
}

/// A bounded channel of frames: the sender goes to the producer (simulator), the source to
/// [`crate::runtime::run_box`].
pub fn frame_channel(camera: CameraKind, capacity: usize) -> (FrameSender, ChannelSource) {
    let shared = Arc::new(Shared {
        queue: DropOldestQueue::new(capacity),
        senders: 1.into(),
    });
    let sender = FrameSender {
        shared: shared.clone(),
        camera,
    };
    let source = ChannelSource {
        shared,
        camera,
        name: format!("channel:{camera:?}"),
        tracker: Mutex::new(StatsTracker::default()),
    };
    (sender, source)
}

/// Producer side of [`frame_channel`]; cloneable.
#[derive(Debug)]
pub struct FrameSender {
    shared: Arc<Shared>,
    camera: CameraKind,
}

impl FrameSender {
    /// Pushes a frame without blocking; returns `false` if an older frame was dropped to make
    /// room (or the source is gone).
    pub fn push(&self, frame: Frame) -> bool {
        self.shared.queue.push(frame).is_none()
    }

    /// The camera kind this channel carries.
    pub fn camera(&self) -> CameraKind {
        self.camera
    }

    /// Frames dropped because the channel was full.
    pub fn dropped(&self) -> u64 {
        self.shared.queue.dropped()
    }

    /// Frames waiting in the channel.
    pub fn len(&self) -> usize {
        self.shared.queue.len()
    }

    /// Whether no frame is waiting.
    pub fn is_empty(&self) -> bool {
        self.shared.queue.is_empty()
    }
}

impl Clone for FrameSender {
    fn clone(&self) -> Self {
        self.shared.senders.fetch_add(1, Ordering::SeqCst);
        Self {
            shared: self.shared.clone(),
            camera: self.camera,
        }
    }
}

impl Drop for FrameSender {
    fn drop(&mut self) {
        if self.shared.senders.fetch_sub(1, Ordering::SeqCst) == 1 {
            self.shared.queue.close();
        }
    }
}

/// Consumer side of [`frame_channel`].
#[derive(Debug)]
pub struct ChannelSource {
    shared: Arc<Shared>,
    camera: CameraKind,
    name: String,
    tracker: Mutex<StatsTracker>,
}

impl ChannelSource {
    /// Sets the name shown in logs.
    pub fn with_name(mut self, name: impl Into<String>) -> Self {
        self.name = name.into();
        self
    }

    fn tracker(&self) -> std::sync::MutexGuard<'_, StatsTracker> {
        self.tracker.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl FrameSource for ChannelSource {
    fn camera(&self) -> CameraKind {
        self.camera
    }

    fn name(&self) -> String {
        self.name.clone()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        loop {
            match self.shared.queue.pop_timeout(Duration::from_millis(200)) {
                Pop::Item(frame) => {
                    self.tracker().on_frame(frame.frame_index);
                    return Ok(Some(frame));
                }
                Pop::Timeout => continue,
                Pop::Closed => {
                    self.tracker().set_state(SourceState::Stalled);
                    return Ok(None);
                }
            }
        }
    }

    fn stats(&self) -> SourceStats {
        let mut stats = self.tracker().stats();
        // Gaps in frame_index and channel overflow count the same frames; report the larger.
        stats.dropped = stats.dropped.max(self.shared.queue.dropped());
        stats
    }
}

impl Drop for ChannelSource {
    fn drop(&mut self) {
        self.shared.queue.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::FrameData;

    fn frame(i: u64) -> Frame {
        Frame::new(
            CameraKind::Ir,
            i * 1000,
            i,
            FrameData::Gray8(image::GrayImage::new(2, 2)),
        )
    }

    #[test]
    fn frames_flow_then_end_when_senders_drop() {
        let (tx, mut rx) = frame_channel(CameraKind::Ir, 4);
        let tx2 = tx.clone();
        assert!(tx.push(frame(0)));
        assert!(tx2.push(frame(1)));
        drop(tx);
        assert_eq!(rx.next_frame().unwrap().map(|f| f.frame_index), Some(0));
        drop(tx2);
        assert_eq!(rx.next_frame().unwrap().map(|f| f.frame_index), Some(1));
        assert!(rx.next_frame().unwrap().is_none());
        assert_eq!(rx.stats().frames, 2);
    }

    #[test]
    fn full_channel_drops_oldest_and_counts() {
        let (tx, mut rx) = frame_channel(CameraKind::Ir, 2);
        for i in 0..5 {
            tx.push(frame(i));
        }
        assert_eq!(tx.dropped(), 3);
        assert_eq!(rx.next_frame().unwrap().map(|f| f.frame_index), Some(3));
        assert_eq!(rx.stats().dropped, 3);
    }
}
