//! The scoring report of one run (`hil-sim run --report out.json`). Field definitions are in
//! `hil-sim/SCENARIOS.md` ("Report"); a metric that could not be measured is `null`.

use std::collections::BTreeMap;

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
    /// Horizontal RMSE over every matched (eligible worker, track) pair, metres.
    pub worker_position_rmse_m: Option<f64>,
    /// The same over pairs whose worker was seen by ≥ 2 cameras (the former definition).
    pub worker_position_rmse_2views_m: Option<f64>,
    /// Eligible worker samples split by how many cameras' detectors boxed the worker in the
    /// half second before the sample ([0] none, [1] one, [2] two or more): the evidence the
    /// edges produced, delivered in time or not (a link outage, a host restart). Recall and
    /// RMSE per group below; with a ground-truth detector only (zeros and nulls for ONNX
    /// runs, whose detections carry no truth id).
    #[serde(default)]
    pub worker_samples_by_detected_views: [u64; 3],
    #[serde(default)]
    pub worker_recall_by_detected_views: [Option<f64>; 3],
    #[serde(default)]
    pub worker_position_rmse_by_detected_views_m: [Option<f64>; 3],
    /// Horizontal RMSE over every matched (eligible machine, track) pair, metres.
    pub machine_position_rmse_m: Option<f64>,
    /// Eligible (object, sample) pairs with no track of its class within the gate ÷ all.
    pub gross_miss_rate: Option<f64>,
    /// The same for workers only and for machines only.
    pub worker_gross_miss_rate: Option<f64>,
    pub machine_gross_miss_rate: Option<f64>,
    /// `gross_miss_rate` over the samples at which a host process was serving (a
    /// `host_restart`'s down time left out; the samples just after it, while the host takes
    /// its tracks up again, stay in). Beside `gross_miss_rate`, never instead of it.
    #[serde(default)]
    pub gross_miss_rate_host_up: Option<f64>,
    /// Every true worker inside the site, seen by a camera or not (after warm-up), that a
    /// one-to-one gated assignment gave a confirmed worker track ÷ all of them: the recall
    /// that does not excuse blind spots (the other figures keep their eligible-only meaning).
    #[serde(default)]
    pub worker_site_recall: Option<f64>,
    /// The (true worker on site, sample) pairs behind `worker_site_recall`.
    #[serde(default)]
    pub worker_site_samples: u64,
    /// Worst 3D distance between a true heat source and the nearest host heat source, m.
    pub heat_source_error_m: Option<f64>,
    /// How far the host's RGB rays miss the site points they look at (RMS over boxes and a
    /// 2 m grid at 0.9 m above the ground), metres, with the surveyed poses.
    #[serde(default)]
    pub ray_miss_survey_m: Option<f64>,
    /// The same after the host's online refinement of the masts' rotations.
    #[serde(default)]
    pub ray_miss_refined_m: Option<f64>,
    /// Reported heat sources with a true hot sphere within 0.5 m ÷ reported, all samples.
    pub heat_source_precision: Option<f64>,
    /// Longest time a reported heat source id stayed ≥ 0.5 m from every true sphere, s.
    pub heat_ghost_max_s: f64,
    /// Distinct over-temperature alerts the host raised.
    pub overtemp_alerts: usize,
    /// Over-temperature alerts farther than 0.5 m from every true over-threshold sphere.
    pub overtemp_alerts_false: usize,
    /// Worst time from a true over-threshold sphere's first instant in view of ≥ 2 running
    /// IR cameras (their box had taken its first IR frame) to its first alert, s; `null` if one was never alerted (or none was seen).
    pub overtemp_alert_delay_s: Option<f64>,
    /// Worst time from the scenario's start to a sphere's first alert (the delay plus the
    /// boxes' start-up), s; `null` as above.
    #[serde(default)]
    pub overtemp_alert_after_start_s: Option<f64>,
    /// Over-threshold spheres seen by ≥ 2 IR cameras that no alert matched.
    pub overtemp_spheres_unalerted: usize,
    /// CLEAR-MOT identity switches, all classes.
    pub id_switches: u64,
    /// CLEAR-MOT accuracy `1 − (fn + fp + idsw) ÷ num_gt`, all classes summed.
    pub mota: Option<f64>,
    /// ID F1 (global id assignment per class), all classes summed.
    pub idf1: Option<f64>,
    /// Mean horizontal distance of matched pairs, metres.
    pub motp_m: Option<f64>,
    /// MOT counts per class.
    pub mot_by_class: BTreeMap<String, MotClassReport>,
    /// Matched (object, sample) pairs ÷ eligible (object, sample) pairs.
    pub track_recall: Option<f64>,
    /// `track_recall` over the samples at which a host process was serving (a
    /// `host_restart`'s down time left out, the samples while it takes its tracks up again
    /// kept), as `gross_miss_rate_host_up`. Beside `track_recall`, never instead of it.
    #[serde(default)]
    pub track_recall_host_up: Option<f64>,
    /// Matched (track, sample) pairs ÷ scored (track, sample) pairs.
    pub track_precision: Option<f64>,
    /// CO2 of the host's live activity (labour + machinery), tCO2e.
    pub co2_total_t: Option<f64>,
    /// CO2 of the true activity over the same span with the same factors, tCO2e.
    pub co2_truth_t: Option<f64>,
    /// `|total − truth| ÷ truth × 100`.
    pub co2_error_pct: Option<f64>,
    /// The host's p99 receive-to-track latency, wall-clock milliseconds.
    pub host_p99_latency_ms: Option<f64>,
    /// Host worker-seconds and true worker-seconds on site over the host's span.
    pub worker_seconds_host: f64,
    pub worker_seconds_truth: f64,
    /// `|host − truth| ÷ truth × 100` of worker-seconds.
    pub worker_seconds_error_pct: Option<f64>,
    /// Host machine operating seconds and true engine-on seconds, all kinds.
    pub machine_seconds_host: f64,
    pub machine_seconds_truth: f64,
    /// `|host − truth| ÷ truth × 100` of machine seconds.
    pub machine_seconds_error_pct: Option<f64>,
    /// Snapshots scored and matched samples behind the RMSEs.
    pub snapshots_scored: usize,
    pub worker_samples: usize,
    pub worker_samples_2views: usize,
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
    /// Per delivery fault and affected box: time from the fault's end until the host durably
    /// held every report the box had made by then (`hil-sim/src/recovery.rs`).
    #[serde(default)]
    pub fault_recovery: Vec<FaultRecovery>,
    /// The host's inventory at the end against the scenario's static equipment
    /// (`hil-sim/src/inventory_score.rs`); `null` without equipment.
    #[serde(default)]
    pub inventory: Option<crate::inventory_score::InventoryScore>,
    /// Construction progress from the cameras against the build schedule
    /// (`hil-sim/src/progress_score.rs`); `null` without a design model.
    #[serde(default)]
    pub progress: Option<crate::progress_score::ProgressScore>,
}

/// Recovery after one delivery fault on one box.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultRecovery {
    /// The fault's `kind` in the scenario file.
    pub fault: String,
    pub box_id: u16,
    /// Simulated start and end of the fault, s (end = start for instantaneous faults).
    pub at_s: f64,
    pub end_s: f64,
    /// The box's newest made report at the fault's end (`null`: it had made none).
    pub made_seq_at_end: Option<u64>,
    /// Simulated seconds from the end until the host's ack point reached that report, at
    /// 0.1 s resolution; `null` if it did not within the run (the drain not counted).
    pub recovered_after_s: Option<f64>,
}

/// CLEAR-MOT and ID figures of one class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotClassReport {
    /// Eligible (object, sample) pairs.
    pub num_gt: u64,
    /// Scored (track, sample) pairs.
    pub num_hyp: u64,
    pub matches: u64,
    pub fp: u64,
    #[serde(rename = "fn")]
    pub misses: u64,
    pub idsw: u64,
    /// (track, sample) pairs on objects not yet in view long enough: left out.
    pub excused: u64,
    /// Pairs explained by the best global one-to-one id mapping.
    pub idtp: u64,
    pub mota: Option<f64>,
    pub idf1: Option<f64>,
}

impl From<&crate::score::MotCounts> for MotClassReport {
    fn from(c: &crate::score::MotCounts) -> Self {
        Self {
            num_gt: c.num_gt,
            num_hyp: c.num_hyp,
            matches: c.matches,
            fp: c.fp,
            misses: c.misses,
            idsw: c.idsw,
            excused: c.excused,
            idtp: c.idtp,
            mota: c.mota(),
            idf1: c.idf1(),
        }
    }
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
    pub last_acked_seq: u64,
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
    /// Reports the box made that the host's journal holds with the same bytes.
    pub reports_in_host: u64,
    /// Reports the box made that the host does not hold (or holds different bytes under the
    /// seq): made − held + mismatched.
    pub reports_lost: u64,
    /// Made seqs the host holds with other bytes (a reused seq).
    pub reports_mismatched: u64,
    /// Reports in the host's journal the box never made (must be 0).
    pub reports_unknown_in_host: u64,
    /// Clock jumps the scenario injected into this box.
    pub clock_jumps_injected: u64,
    /// Clock jumps the host detected for this box.
    pub clock_jumps_detected: u64,
    /// The host's estimate of this box's clock offset minus the true offset at the end of the
    /// run, ms (`None`: the host has no estimate). A fix's rays are timed by it: 10 ms is 1.5 cm
    /// of a walking worker.
    #[serde(default)]
    pub clock_offset_error_ms: Option<f64>,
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
