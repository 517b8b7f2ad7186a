//! Which cameras' detectors boxed which true object, and when: the evidence the edges
//! produced. A host cannot place a worker that no detector found, so the report splits its
//! worker figures by how many cameras detected the worker just before each sample
//! (`Scorer`'s "detected views"). What the edges produced is not what reached the host: a
//! link outage, a box's buffer resent late, a host restart all leave detections here that
//! the host did not have in time, so a miss in the "two or more" group is not by itself
//! the host's.

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

/// Detections are looked back over this window before a sample, seconds: about two frame
/// periods at 4–5 fps, so a camera that missed the worker in its last two frames does not
/// count (with 1 s, one that had missed for 0.8 s still did).
pub const DETECTED_WINDOW_S: f64 = 0.5;
/// Entries older than this before the newest are dropped, seconds.
const KEEP_S: f64 = 5.0;

/// Shared by every box's ground-truth detector (writers) and the scoring loop (reader).
#[derive(Debug, Default)]
pub struct DetectionLog {
    /// Truth id → (frame instant, simulated s; camera id), in arrival order.
    by_object: Mutex<HashMap<u32, VecDeque<(f64, u16)>>>,
}

impl DetectionLog {
    /// Camera `camera` detected object `truth_id` in its frame of instant `t_s`.
    pub fn record(&self, camera: u16, t_s: f64, truth_id: u32) {
        let mut map = self.by_object.lock().unwrap_or_else(|e| e.into_inner());
        let q = map.entry(truth_id).or_default();
        q.push_back((t_s, camera));
        let newest = q.iter().map(|e| e.0).fold(f64::NEG_INFINITY, f64::max);
        while q.front().is_some_and(|e| e.0 < newest - KEEP_S) {
            q.pop_front();
        }
    }

    /// Distinct cameras that detected `truth_id` in a frame of instant in
    /// `(t_s − DETECTED_WINDOW_S, t_s]` (frames still being processed at the call are not in).
    pub fn cameras_before(&self, truth_id: u32, t_s: f64) -> usize {
        let map = self.by_object.lock().unwrap_or_else(|e| e.into_inner());
        let Some(q) = map.get(&truth_id) else {
            return 0;
        };
        let mut cams: Vec<u16> = q
            .iter()
            .filter(|(t, _)| *t <= t_s && *t > t_s - DETECTED_WINDOW_S)
            .map(|(_, c)| *c)
            .collect();
        cams.sort_unstable();
        cams.dedup();
        cams.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_distinct_cameras_inside_the_window_only() {
        let log = DetectionLog::default();
        log.record(1, 9.6, 7);
        log.record(1, 9.8, 7);
        log.record(2, 9.9, 7);
        log.record(3, 9.4, 7);
        log.record(4, 10.2, 7);
        log.record(5, 9.9, 8); // another object
                               // (9.5, 10.0]: cameras 1 and 2; camera 3's 9.4 is out, camera 4's 10.2 ahead.
        assert_eq!(log.cameras_before(7, 10.0), 2);
        // (9.0, 9.5]: camera 3 alone; (9.75, 10.25]: cameras 1, 2 and 4.
        assert_eq!(log.cameras_before(7, 9.5), 1);
        assert_eq!(log.cameras_before(7, 10.25), 3);
        // (10.2, 10.7]: camera 4's frame at 10.2 itself is out.
        assert_eq!(log.cameras_before(7, 10.7), 0);
        assert_eq!(log.cameras_before(8, 10.0), 1);
        assert_eq!(log.cameras_before(9, 10.0), 0);
    }

    #[test]
    fn forgets_what_is_long_past() {
        let log = DetectionLog::default();
        log.record(1, 0.0, 7);
        log.record(2, 20.0, 7);
        let map = log.by_object.lock().unwrap();
        assert_eq!(map[&7].len(), 1);
    }
}
