//! The scoring report of one run (`hil-sim run --report out.json`). Field definitions are in
//! `hil-sim/SCENARIOS.md` ("Report"); a metric that could not be measured is `null`.

use serde::{Deserialize, Serialize};

/// What one run measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Scenario name.
    pub scenario: String,
    /// Simulated seconds run.
    pub duration_s: f64,
    /// Wall-clock seconds the run took (set-up and drain included).
    pub wall_s: f64,
    /// Simulated seconds per wall second the scenario asked for.
    pub speed: f64,
    /// Frames the boxes' pipelines processed (reports made plus failed frames).
    pub frames_processed: u64,
    /// Frames rendered and handed to the boxes.
    pub frames_rendered: u64,
    /// Frames the renderer skipped because it fell behind the clock.
    pub frames_skipped_render: u64,
    /// Frames the boxes' bounded queues dropped.
    pub frames_dropped_queue: u64,
    /// FrameReport messages the boxes sent (resends after a reconnect included).
    pub reports_sent: u64,
    /// Distinct reports the host acknowledged (cumulative acks seen on the wire).
    pub reports_acked: u64,
    /// Reports made but never acknowledged by the end of the run (after the drain).
    pub reports_lost: u64,
    /// Bytes on all links, both directions, faults included.
    pub bytes_on_wire: u64,
    /// Detections carried by RGB FrameReports on the wire (resends included).
    pub detections_sent: u64,
    /// RGB FrameReport wire bytes (header, body, tag, CRC, COBS, delimiter) ÷ detections.
    pub bytes_per_detection: Option<f64>,
    /// Horizontal RMSE of worker tracks, workers seen by ≥ 2 cameras, metres.
    pub worker_position_rmse_m: Option<f64>,
    /// Horizontal RMSE of machine tracks, metres.
    pub machine_position_rmse_m: Option<f64>,
    /// Worst 3D distance between a true heat source and the nearest host heat source, m.
    pub heat_source_error_m: Option<f64>,
    /// Changes of the track id matched to the same true object.
    pub id_switches: u64,
    /// Matched (object, snapshot) pairs ÷ pairs with the object in view ≥ `min_in_view_s`.
    pub track_recall: Option<f64>,
    /// Matched confirmed tracks ÷ confirmed tracks (of worker and machine classes).
    pub track_precision: Option<f64>,
    /// CO2 of the host's live activity (labour + machinery), tCO2e.
    pub co2_total_t: Option<f64>,
    /// CO2 of the true activity over the same span with the same factors, tCO2e.
    pub co2_truth_t: Option<f64>,
    /// `|total − truth| ÷ truth × 100`.
    pub co2_error_pct: Option<f64>,
    /// The host's p99 receive-to-track latency, wall-clock milliseconds.
    pub host_p99_latency_ms: Option<f64>,
    /// Host worker-seconds and true worker-seconds (the CO2 inputs).
    pub worker_seconds_host: f64,
    pub worker_seconds_truth: f64,
    /// Host and true machine operating seconds, all kinds.
    pub machine_seconds_host: f64,
    pub machine_seconds_truth: f64,
    /// Snapshots scored and matched samples behind the RMSEs.
    pub snapshots_scored: usize,
    pub worker_samples: usize,
    pub machine_samples: usize,
    /// Per box.
    pub boxes: Vec<BoxReport>,
    /// Cameras the scenario killed, as `box/camera`.
    pub dead_cameras: Vec<String>,
    /// Cameras the host reports stalled or failed at the end, as `box/camera`.
    pub dead_cameras_reported: Vec<String>,
    /// Clock jumps the host detected, all boxes.
    pub clock_jumps_detected: u64,
    /// True heat sources (site frame, m) and the host's at the end (position, IR views).
    pub heat_sources_truth: Vec<[f64; 3]>,
    pub heat_sources_host: Vec<([f64; 3], u32)>,
    /// Sessions the host refused (wrong key), all boxes.
    pub sessions_refused: u64,
}

/// One box's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxReport {
    pub id: u16,
    /// `tcp` or `serial`.
    pub link: String,
    pub reports_made: u64,
    pub reports_sent: u64,
    pub reports_acked: u64,
    pub last_acked_seq: u32,
    pub buffer_overflowed: u64,
    pub queue_dropped: u64,
    pub connects: u64,
    pub link_errors: u64,
    /// Times the box process was started (1 + reboots).
    pub lifetimes: u32,
    pub bytes_up: u64,
    pub bytes_down: u64,
    pub corrupted_bytes: u64,
    /// The host refused the box (wrong key).
    pub refused: bool,
    pub frames_untagged: u64,
}

/// `|a − b| / b × 100`, `None` when `b` is 0.
pub fn error_pct(measured: f64, truth: f64) -> Option<f64> {
    (truth.abs() > 0.0).then(|| (measured - truth).abs() / truth.abs() * 100.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_pct_is_relative_and_undefined_for_zero_truth() {
        assert_eq!(
            error_pct(1.02, 1.0).map(|e| (e * 1e6).round() / 1e6),
            Some(2.0)
        );
        assert_eq!(
            error_pct(0.98, 1.0).map(|e| (e * 1e6).round() / 1e6),
            Some(2.0)
        );
        assert_eq!(error_pct(1.0, 0.0), None);
    }
}
