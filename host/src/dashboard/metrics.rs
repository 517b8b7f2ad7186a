//! Prometheus text exposition of the host's ingest figures, per host and per device.

use crate::snapshot::{HostSnapshot, LinkState};
use std::fmt::Write;

/// Renders `/metrics` (text format 0.0.4).
pub fn render(snap: &HostSnapshot) -> String {
    let m = &snap.ingest;
    let mut out = String::new();
    let mut gauge = |name: &str, help: &str, kind: &str, value: f64| {
        let _ = writeln!(
            out,
            "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}"
        );
    };
    gauge(
        "sitevision_reports_total",
        "Frame reports accepted (after dedup).",
        "counter",
        m.reports_total as f64,
    );
    gauge(
        "sitevision_reports_per_second",
        "Ingest rate over the last seconds.",
        "gauge",
        m.reports_per_s,
    );
    gauge(
        "sitevision_detections_total",
        "Detections carried by accepted reports.",
        "counter",
        m.detections_total as f64,
    );
    gauge(
        "sitevision_duplicates_total",
        "Reports dropped as duplicates (device, seq).",
        "counter",
        m.duplicates as f64,
    );
    gauge(
        "sitevision_fusion_dropped_total",
        "Reports dropped because fusion lagged.",
        "counter",
        m.dropped_fusion_lag as f64,
    );
    gauge(
        "sitevision_sessions_refused_total",
        "Sessions refused (wrong key, bad hello).",
        "counter",
        m.sessions_refused as f64,
    );
    gauge(
        "sitevision_tracks",
        "Confirmed tracks.",
        "gauge",
        snap.tracks.iter().filter(|t| t.confirmed).count() as f64,
    );
    gauge(
        "sitevision_alerts",
        "Alerts raised in this run.",
        "gauge",
        snap.alerts.len() as f64,
    );
    let _ = writeln!(out, "# HELP sitevision_latency_ms Receive-to-track latency percentiles.\n# TYPE sitevision_latency_ms gauge");
    for (q, v) in [
        ("0.5", m.latency_p50_ms),
        ("0.95", m.latency_p95_ms),
        ("0.99", m.latency_p99_ms),
    ] {
        let _ = writeln!(out, "sitevision_latency_ms{{quantile=\"{q}\"}} {v}");
    }
    let per_device: [(&str, &str, &str); 5] = [
        (
            "sitevision_device_reports_total",
            "counter",
            "Reports accepted from the device.",
        ),
        (
            "sitevision_device_reports_per_second",
            "gauge",
            "Ingest rate of the device.",
        ),
        (
            "sitevision_device_duplicates_total",
            "counter",
            "Duplicate reports from the device.",
        ),
        (
            "sitevision_device_stored_total",
            "counter",
            "Distinct reports of the device stored in the delivery journal.",
        ),
        (
            "sitevision_device_latency_p99_ms",
            "gauge",
            "p99 receive-to-track latency of the device.",
        ),
    ];
    for (name, kind, help) in per_device {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for d in &m.per_device {
            let v = match name {
                "sitevision_device_reports_total" => d.reports as f64,
                "sitevision_device_reports_per_second" => d.reports_per_s,
                "sitevision_device_duplicates_total" => d.duplicates as f64,
                "sitevision_device_stored_total" => d.stored as f64,
                _ => d.latency_p99_ms,
            };
            let _ = writeln!(out, "{name}{{device=\"{}\"}} {v}", d.device);
        }
    }
    let _ = writeln!(out, "# HELP sitevision_device_up 1 when the device's link is connected.\n# TYPE sitevision_device_up gauge");
    for d in &snap.devices {
        let up = if d.link == LinkState::Connected { 1 } else { 0 };
        let _ = writeln!(
            out,
            "sitevision_device_up{{device=\"{}\",name=\"{}\"}} {up}",
            d.device,
            d.name.replace('"', "'")
        );
    }
    type Field = fn(&crate::snapshot::DeviceStatus) -> u64;
    let per_device: [(&str, &str, &str, Field); 5] = [
        (
            "sitevision_device_buffer_overflowed_total",
            "counter",
            "Reports lost from the box's full buffer.",
            |d| d.buffer_overflowed,
        ),
        (
            "sitevision_device_buffer_disk_full_dropped_total",
            "counter",
            "Reports the box dropped to free its full disk.",
            |d| d.buffer_disk_full_dropped,
        ),
        (
            "sitevision_device_buffer_corrupt_records_total",
            "counter",
            "Corrupt records the box skipped when opening its store.",
            |d| d.buffer_corrupt_records,
        ),
        (
            "sitevision_device_buffer_storage_errors_total",
            "counter",
            "Failed writes to the box's store (retried).",
            |d| d.buffer_storage_errors,
        ),
        (
            "sitevision_device_reports_awaiting_gap",
            "gauge",
            "Reports the host holds above a gap, waiting for a resend.",
            |d| d.reports_awaiting_gap as u64,
        ),
    ];
    for (name, kind, help, field) in per_device {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for d in &snap.devices {
            let _ = writeln!(out, "{name}{{device=\"{}\"}} {}", d.device, field(d));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::snapshot::{DeviceIngest, DeviceStatus, IngestMetrics};

    #[test]
    fn every_sample_line_parses_as_name_labels_value() {
        let snap = HostSnapshot {
            ingest: IngestMetrics {
                reports_total: 12,
                per_device: vec![DeviceIngest {
                    device: 3,
                    reports: 12,
                    ..Default::default()
                }],
                ..Default::default()
            },
            devices: vec![DeviceStatus {
                device: 3,
                name: "box-\"3\"".into(),
                link: LinkState::Connected,
                ..Default::default()
            }],
            ..Default::default()
        };
        let text = render(&snap);
        assert!(text.contains("sitevision_reports_total 12"));
        assert!(text.contains("sitevision_device_reports_total{device=\"3\"} 12"));
        assert!(text.contains("sitevision_device_up{device=\"3\",name=\"box-'3'\"} 1"));
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let (series, value) = line.rsplit_once(' ').expect("sample line has a value");
            assert!(value.parse::<f64>().is_ok(), "value of `{line}`");
            assert!(
                series
                    .chars()
                    .next()
                    .is_some_and(|c| c.is_ascii_alphabetic()),
                "name of `{line}`"
            );
        }
    }
}
