//! Cost of tiled inference: the real YOLOX-nano (one ONNX Runtime thread, the box's budget)
//! per 1280×720 frame, full frame vs 2 × 1, 3 × 2 and 3 × 2 + full frame, calls interleaved
//! pass by pass in one run so a burst of load lands on all of them alike.
//!
//! `eval "$(scripts/setup)"; cargo bench -p edge --bench tiling`. Figures go into
//! edge/VISION.md ("Tiled inference").

use std::path::Path;
use std::time::Instant;

use edge::detect::{ObjectDetector, OrtDetector, OrtDetectorConfig};
use edge::tiling::{effective_input_scale, TiledDetector, TilingSettings};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    if std::env::var_os("ORT_DYLIB_PATH").is_none() {
        anyhow::bail!("ONNX Runtime is missing: run `eval \"$(scripts/setup)\"` first");
    }
    let runs: usize = std::env::var("TILING_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let photo = image::open(root.join("testdata/photos/darknet_person.jpg"))?.to_rgb8();
    let frame = image::imageops::resize(&photo, 1280, 720, image::imageops::FilterType::Triangle);
    let model = root.join("testdata/models/yolox_nano.onnx");
    let spec = |cols, rows, full_frame| TilingSettings {
        cols,
        rows,
        overlap: 0.2,
        full_frame,
    };
    let configs = [
        ("full frame", spec(1, 1, false)),
        ("2 × 1", spec(2, 1, false)),
        ("3 × 2", spec(3, 2, false)),
        ("3 × 2 + full frame", spec(3, 2, true)),
    ];
    let mut dets: Vec<TiledDetector<OrtDetector>> = configs
        .iter()
        .map(|(_, s)| {
            Ok(TiledDetector::new(
                OrtDetector::new(&OrtDetectorConfig::new(&model))?,
                *s,
            ))
        })
        .collect::<Result<_, edge::detect::DetectError>>()?;
    for d in &mut dets {
        for _ in 0..3 {
            d.detect(&frame)?;
        }
    }
    let mut ms = vec![Vec::new(); dets.len()];
    let mut found = vec![0usize; dets.len()];
    for _ in 0..runs {
        for (i, d) in dets.iter_mut().enumerate() {
            let t = Instant::now();
            found[i] = d.detect(&frame)?.len();
            ms[i].push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "# tiled inference, 1280×720, yolox_nano 416, one thread; medians of {runs} frames; load {}",
        load.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
    );
    println!(
        "\n| passes | tile px | model px per image px | ms / frame | × full frame | detections |"
    );
    println!("|---|---|---|---|---|---|");
    let full = median(ms[0].clone());
    for (i, (name, s)) in configs.iter().enumerate() {
        let t = edge::tiling::tiles(1280, 720, s)[0];
        let m = median(ms[i].clone());
        println!(
            "| {name} ({}) | {}×{} | {:.3} | {m:.1} | {:.2} | {} |",
            s.passes(),
            t.width,
            t.height,
            effective_input_scale(1280, 720, s, 416),
            m / full,
            found[i]
        );
    }
    Ok(())
}
