//! The on-disk report buffer: push rate, and write amplification (bytes written to storage
//! per report) at a box's report rate with the group fsync at 200 ms and at 1 s.
//!
//! `cargo bench -p edge --bench buffer`. Environment: `BUF_RATE_HZ` (reports per second,
//! default 30: RGB and IR together), `BUF_SECONDS` (per configuration, default 10),
//! `BUF_DIR` (default the system temp dir; point it at the SD card to measure that).
//!
//! Prints, per configuration (link up: every report acked right away; link down: nothing
//! acked): the buffer's own `bytes_written` per report (records + floor files), fsyncs per
//! report, and `/proc/self/io` `write_bytes` per report (bytes the process caused to be
//! sent to the block layer, counted a page at a time when a page is dirtied: this is what
//! re-dirtying the same page after every fsync costs; 0 where the kernel has no task I/O
//! accounting). Journal and metadata blocks are not in either figure.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use criterion::{black_box, Criterion};
use edge::runtime::buffer::{BufferOptions, ReportBuffer};
use protocol::{CameraKind, Detection, FrameReport, MaskStats, QBox};

fn env_or(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A report of four detections (payload 40–60 B, like a busy RGB frame).
fn report(seq: u64) -> FrameReport {
    FrameReport {
        seq,
        camera: CameraKind::Rgb,
        capture_time_us: 1_700_000_000_000_000 + seq * 33_333,
        detections: (0..4u16)
            .map(|i| Detection {
                class: (i % 3) as u8,
                score: 180 + i as u8,
                bbox: QBox([
                    1000 * i + seq as u16 % 97,
                    2000 + i,
                    9000 + 7 * i,
                    12_000 + i,
                ]),
            })
            .collect(),
        heat_spots: vec![],
        mask: MaskStats::default(),
        site_from_rig: None,
        appearance: Vec::new(),
    }
}

fn base_dir() -> PathBuf {
    std::env::var_os("BUF_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(std::env::temp_dir)
}

fn fresh(name: &str) -> PathBuf {
    let dir = base_dir().join(format!("edge-buffer-bench-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn proc_write_bytes() -> Option<u64> {
    let io = std::fs::read_to_string("/proc/self/io").ok()?;
    io.lines()
        .find_map(|l| l.strip_prefix("write_bytes: "))
        .and_then(|v| v.trim().parse().ok())
}

fn push_rate(c: &mut Criterion) {
    let dir = fresh("rate");
    let mut b = ReportBuffer::open(&dir, 20_000).expect("open");
    c.bench_function("push_with (disk, acked every 16)", |bench| {
        bench.iter(|| {
            let seq = b.push_with(report).expect("push");
            if seq.is_multiple_of(16) {
                b.ack(seq).expect("ack");
            }
            black_box(seq)
        })
    });
    let mut m = ReportBuffer::in_memory(20_000);
    c.bench_function("push_with (memory, acked every 16)", |bench| {
        bench.iter(|| {
            let seq = m.push_with(report).expect("push");
            if seq.is_multiple_of(16) {
                m.ack(seq).expect("ack");
            }
            black_box(seq)
        })
    });
    drop(b);
    let _ = std::fs::remove_dir_all(&dir);
}

fn write_amplification(
    dir: &Path,
    sync_interval: Duration,
    acked: bool,
    rate_hz: f64,
    seconds: f64,
) {
    let options = BufferOptions {
        sync_interval,
        ..BufferOptions::new(20_000)
    };
    let mut b = ReportBuffer::open_with(dir, options).expect("open");
    let payload = postcard::to_stdvec(&report(1)).expect("encode").len();
    let (bytes0, fsyncs0) = (b.bytes_written(), b.fsyncs());
    let io0 = proc_write_bytes();
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let n = (rate_hz * seconds).round() as u64;
    let start = Instant::now();
    for i in 0..n {
        let seq = b.push_with(report).expect("push");
        if acked {
            b.ack(seq).expect("ack");
        }
        let due = start + period * (i as u32 + 1);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    // Let the last group fsync happen (as it would on a running box), not an extra one.
    std::thread::sleep(sync_interval + Duration::from_millis(50));
    let bytes = b.bytes_written() - bytes0;
    let fsyncs = b.fsyncs() - fsyncs0;
    let io = match (io0, proc_write_bytes()) {
        (Some(a), Some(z)) => format!("{:.0}", (z - a) as f64 / n as f64),
        _ => "n/a".into(),
    };
    println!(
        "sync {:>5} ms, link {:<4}: {n} reports ({payload} B payload + 20 B header), \
         buffer bytes_written {:.1} B/report, {:.3} fsyncs/report, /proc/self/io write_bytes {io} B/report",
        sync_interval.as_millis(),
        if acked { "up" } else { "down" },
        bytes as f64 / n as f64,
        fsyncs as f64 / n as f64,
    );
    drop(b);
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    push_rate(&mut c);
    c.final_summary();
    let rate_hz = env_or("BUF_RATE_HZ", 30.0);
    let seconds = env_or("BUF_SECONDS", 10.0);
    println!(
        "write amplification at {rate_hz} reports/s for {seconds} s each, in {:?}",
        base_dir()
    );
    for interval_ms in [200, 1000] {
        for acked in [true, false] {
            let dir = fresh("wa");
            write_amplification(
                &dir,
                Duration::from_millis(interval_ms),
                acked,
                rate_hz,
                seconds,
            );
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
}
