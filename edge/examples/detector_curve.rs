//! Measures the real detector (the edge's `OrtDetector`, YOLOX-nano through ONNX Runtime) as
//! a function of person height in model-input pixels: recall, box-edge error and score. The
//! simulator's truth detector is modelled on the curve this writes
//! (`hil-sim/data/detector_yolox_nano_416.csv`, see `hil-sim/data/DETECTOR.md`).
//!
//! Method: the model's own `person` detections (score ≥ `--ref-score`) on each photo at full
//! resolution are the reference boxes. For each scale `s` of a log grid (1.0 down to where the
//! tallest reference is `--min-height-px` tall in the model input), the photo is shrunk by
//! area-averaging with a random sub-pixel offset and pasted onto a plain canvas of the
//! photo's size (its mean colour plus light noise), as many non-overlapping copies as fit
//! (each with its own offset), so the letterbox scale stays that of the full photo and small
//! sizes get many independent samples. The real detector runs on each canvas; detections of
//! class `person` are matched to the scaled references (greedy, IoU ≥ 0.5). Unmatched
//! detections that overlap no object the model found at full resolution are false positives
//! (their scores are printed; their rate is not: the canvases are not a site).
//!
//! ```text
//! eval "$(scripts/setup)"
//! cargo run -p edge --release --example detector_curve -- --csv hil-sim/data/detector_yolox_nano_416.csv
//! ```

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Parser;
use edge::detect::{
    iou, Letterbox, LetterboxTransform, ModelDetection, OrtDetector, OrtDetectorConfig,
};
use image::RgbImage;

/// Arguments.
#[derive(Debug, Parser)]
#[command(about = "Recall, box error and score of the real detector against person height")]
struct Args {
    /// The ONNX model (relative paths: to the workspace root).
    #[arg(long, default_value = "testdata/models/yolox_nano.onnx")]
    model: PathBuf,
    /// Vendored photos (relative paths: to the workspace root). Default: the one with a
    /// standing person; `astronaut.png` is a head-and-shoulders portrait (its box height is
    /// not a standing person's) and `darknet_dog.jpg` has no person.
    #[arg(long, num_args = 1.., default_values = ["testdata/photos/darknet_person.jpg"])]
    photos: Vec<PathBuf>,
    /// The construction-site photo (not vendorable); default `$SITE_VISION_SHWD_PHOTO`, else
    /// `shared/data/photos/shwd_image_5.jpg` in the folder above the workspace root (or
    /// above one of its ancestors).
    #[arg(long)]
    shwd: Option<PathBuf>,
    /// Number of scales of the log grid.
    #[arg(long, default_value_t = 40)]
    scales: usize,
    /// Canvases per scale (each with fresh offsets and placements).
    #[arg(long, default_value_t = 4)]
    reps: usize,
    /// Smallest height of the tallest reference person, model-input pixels.
    #[arg(long, default_value_t = 3.5)]
    min_height_px: f64,
    /// Minimum score of a full-resolution detection to be a reference person.
    #[arg(long, default_value_t = 0.5)]
    ref_score: f32,
    /// Cap on reference persons per canvas (copies × persons).
    #[arg(long, default_value_t = 120)]
    max_persons: usize,
    /// Seed of offsets, placements and background noise.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Where to write the curve CSV (printed either way).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Where to write every sample as CSV (for inspection).
    #[arg(long)]
    samples_csv: Option<PathBuf>,
}

/// Bin edges of person height in model-input pixels.
const BINS: [f64; 21] = [
    0.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0, 24.0, 28.0, 32.0, 40.0, 48.0, 64.0,
    96.0, 128.0, 192.0, 288.0, 416.0,
];

/// Boxes `[x0, y0, x1, y1]`, pixels.
type Boxes = Vec<[f32; 4]>;

/// One reference person on one canvas.
#[derive(Debug, Clone)]
struct Sample {
    photo: String,
    scale: f64,
    /// Reference box height, model-input px.
    height_px: f64,
    /// Matched detection: score and the four edge errors (det − ref), model-input px.
    hit: Option<(f32, [f64; 4])>,
}

/// splitmix64: a small deterministic generator (offsets, placements, noise).
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        (self.unit() * n as f64) as usize % n.max(1)
    }
}

/// Area-averaging taps of one axis: output pixel `i` covers source `[offset + i/scale,
/// offset + (i+1)/scale)`; returns per output pixel the first source index and the weights.
fn area_taps(src_len: usize, scale: f64, offset: f64) -> Vec<(usize, Vec<f32>)> {
    let inv = 1.0 / scale;
    let out_len = ((src_len as f64 - offset) * scale).floor().max(1.0) as usize;
    (0..out_len)
        .map(|i| {
            let a = offset + i as f64 * inv;
            let b = (a + inv).min(src_len as f64);
            let first = (a.floor() as usize).min(src_len - 1);
            let last = (b.ceil() as usize).clamp(first + 1, src_len);
            let span = (b - a).max(1e-9);
            let w = (first..last)
                .map(|j| ((b.min(j as f64 + 1.0) - a.max(j as f64)).max(0.0) / span) as f32)
                .collect();
            (first, w)
        })
        .collect()
}

/// Shrinks `src` by `scale` with area averaging, starting at source offset `(ox, oy)` px.
fn shrink(src: &RgbImage, scale: f64, ox: f64, oy: f64) -> RgbImage {
    let (w, h) = (src.width() as usize, src.height() as usize);
    let tx = area_taps(w, scale, ox);
    let ty = area_taps(h, scale, oy);
    let (ow, oh) = (tx.len(), ty.len());
    let raw = src.as_raw();
    // Horizontal pass on every source row.
    let mut mid = vec![0f32; h * ow * 3];
    for y in 0..h {
        let row = &raw[y * w * 3..(y + 1) * w * 3];
        for (x, (first, ws)) in tx.iter().enumerate() {
            let mut acc = [0f32; 3];
            for (k, wt) in ws.iter().enumerate() {
                let p = &row[(first + k) * 3..(first + k) * 3 + 3];
                for c in 0..3 {
                    acc[c] += wt * p[c] as f32;
                }
            }
            mid[(y * ow + x) * 3..(y * ow + x) * 3 + 3].copy_from_slice(&acc);
        }
    }
    let mut out = RgbImage::new(ow as u32, oh as u32);
    for (y, (first, ws)) in ty.iter().enumerate() {
        for x in 0..ow {
            let mut acc = [0f32; 3];
            for (k, wt) in ws.iter().enumerate() {
                let i = ((first + k) * ow + x) * 3;
                for c in 0..3 {
                    acc[c] += wt * mid[i + c];
                }
            }
            let px = acc.map(|v| v.round().clamp(0.0, 255.0) as u8);
            out.put_pixel(x as u32, y as u32, image::Rgb(px));
        }
    }
    out
}

fn mean_colour(img: &RgbImage) -> [f64; 3] {
    let mut s = [0f64; 3];
    for p in img.pixels() {
        for (acc, v) in s.iter_mut().zip(p.0) {
            *acc += v as f64;
        }
    }
    let n = (img.width() * img.height()).max(1) as f64;
    s.map(|v| v / n)
}

/// Greedy matching of references to detections by IoU (highest first), IoU ≥ 0.5.
fn match_boxes(refs: &[[f32; 4]], dets: &[&ModelDetection]) -> Vec<Option<usize>> {
    let mut pairs = Vec::new();
    for (i, r) in refs.iter().enumerate() {
        for (j, d) in dets.iter().enumerate() {
            let v = iou(r, &d.bbox_px);
            if v >= 0.5 {
                pairs.push((v, i, j));
            }
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut out = vec![None; refs.len()];
    let mut taken = vec![false; dets.len()];
    for (_, i, j) in pairs {
        if out[i].is_none() && !taken[j] {
            out[i] = Some(j);
            taken[j] = true;
        }
    }
    out
}

/// Share of `b`'s area inside `a`.
fn covered(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let ix = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let iy = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let area = ((b[2] - b[0]) * (b[3] - b[1])).max(1e-6);
    ix * iy / area
}

/// Robust σ: 1.4826 × median absolute deviation from the median.
fn robust_sigma(v: &[f64]) -> Option<f64> {
    if v.len() < 5 {
        return None;
    }
    let med = quantile(v, 0.5);
    let dev: Vec<f64> = v.iter().map(|x| (x - med).abs()).collect();
    Some(1.4826 * quantile(&dev, 0.5))
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = q * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or(String::new(), |x| format!("{x:.digits$}"))
}

struct Photo {
    name: String,
    image: RgbImage,
    /// Reference persons, image px.
    refs: Vec<[f32; 4]>,
    /// Every full-resolution detection (any class, score ≥ the edge threshold), image px.
    known: Vec<[f32; 4]>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .context("edge crate has no parent directory")?
        .to_path_buf();
    let at_root = |p: &Path| {
        if p.is_relative() {
            root.join(p)
        } else {
            p.to_path_buf()
        }
    };
    let shwd = match (&args.shwd, std::env::var_os("SITE_VISION_SHWD_PHOTO")) {
        (Some(p), _) => at_root(p),
        (None, Some(p)) => PathBuf::from(p),
        // `../shared/data/photos/` beside the workspace (or beside a folder above it, for
        // a worktree).
        (None, None) => root
            .ancestors()
            .skip(1)
            .map(|a| a.join("shared/data/photos/shwd_image_5.jpg"))
            .find(|p| p.is_file())
            .unwrap_or_else(|| root.join("../shared/data/photos/shwd_image_5.jpg")),
    };
    if !shwd.is_file() {
        bail!(
            "the construction-site photo {} is missing (it is not vendorable): pass --shwd <path> \
             or set SITE_VISION_SHWD_PHOTO",
            shwd.display()
        );
    }
    let mut paths: Vec<PathBuf> = args.photos.iter().map(|p| at_root(p)).collect();
    paths.push(shwd);

    let model = at_root(&args.model);
    let mut detector = OrtDetector::new(&OrtDetectorConfig::new(&model))
        .with_context(|| format!("loading {} (eval \"$(scripts/setup)\")", model.display()))?;
    let [input_w, input_h] = detector.input_size();
    let person = detector
        .class_map()
        .model_classes()
        .iter()
        .position(|c| c == "person")
        .context("the model has no `person` class")? as u16;
    println!(
        "model {} input {input_w}x{input_h}, score threshold of the edge default",
        model.display()
    );

    let mut photos = Vec::new();
    for p in &paths {
        let image = image::open(p)
            .with_context(|| format!("reading {}", p.display()))?
            .to_rgb8();
        let dets = detector.detect_model_classes(&image)?;
        let refs: Vec<[f32; 4]> = dets
            .iter()
            .filter(|d| d.model_class == person && d.score >= args.ref_score)
            .map(|d| d.bbox_px)
            .collect();
        let known = dets.iter().map(|d| d.bbox_px).collect();
        let name = p
            .file_name()
            .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into());
        println!(
            "{name}: {}x{}, {} reference persons (heights {:?} px)",
            image.width(),
            image.height(),
            refs.len(),
            refs.iter()
                .map(|b| (b[3] - b[1]).round() as i32)
                .collect::<Vec<_>>()
        );
        if refs.is_empty() {
            println!("  (no reference person: skipped)");
            continue;
        }
        photos.push(Photo {
            name,
            image,
            refs,
            known,
        });
    }

    let mut rng = Rng(args.seed);
    let mut samples: Vec<Sample> = Vec::new();
    let mut fp_scores: Vec<(f64, f64, bool)> = Vec::new(); // (score, height px, person?)
    let mut canvases = 0usize;
    let t0 = Instant::now();
    for photo in &photos {
        let (w, h) = photo.image.dimensions();
        let lb = LetterboxTransform::new(w, h, input_w, input_h, Letterbox::YoloxTopLeftBgr);
        let to_input = lb.scale as f64;
        let tallest = photo
            .refs
            .iter()
            .map(|b| (b[3] - b[1]) as f64)
            .fold(0.0, f64::max);
        let s_min = (args.min_height_px / (tallest * to_input)).min(1.0);
        let bg = mean_colour(&photo.image);
        for k in 0..args.scales {
            let t = k as f64 / (args.scales.max(2) - 1) as f64;
            let s = s_min.powf(t);
            for _ in 0..args.reps {
                // Plain site-like canvas: the photo's mean colour with light noise.
                let mut canvas = RgbImage::from_fn(w, h, |_, _| {
                    let n = (rng.unit() - 0.5) * 16.0;
                    image::Rgb(bg.map(|c| (c + n).round().clamp(0.0, 255.0) as u8))
                });
                // Copy layout: a grid of cells, each holding one shrunk copy.
                let (cw, ch) = ((w as f64 * s).ceil(), (h as f64 * s).ceil());
                let gap = (0.15 * cw.min(ch)).max(4.0);
                let nx = ((w as f64) / (cw + gap)).floor().max(1.0) as usize;
                let ny = ((h as f64) / (ch + gap)).floor().max(1.0) as usize;
                let mut cells: Vec<(usize, usize)> =
                    (0..ny).flat_map(|y| (0..nx).map(move |x| (x, y))).collect();
                for i in (1..cells.len()).rev() {
                    cells.swap(i, rng.below(i + 1));
                }
                let copies = cells
                    .len()
                    .min((args.max_persons / photo.refs.len()).max(1));
                // Per copy: its reference persons and every known object, canvas px.
                let mut placed: Vec<(Boxes, Boxes)> = Vec::new();
                for &(cx, cy) in cells.iter().take(copies) {
                    let (ox, oy) = (rng.unit() / s, rng.unit() / s);
                    let small = shrink(
                        &photo.image,
                        s,
                        ox.min(w as f64 - 1.0),
                        oy.min(h as f64 - 1.0),
                    );
                    let slack_x = (w as f64 / nx as f64 - small.width() as f64).max(0.0);
                    let slack_y = (h as f64 / ny as f64 - small.height() as f64).max(0.0);
                    let px = (cx as f64 * w as f64 / nx as f64 + rng.unit() * slack_x).floor();
                    let py = (cy as f64 * h as f64 / ny as f64 + rng.unit() * slack_y).floor();
                    image::imageops::replace(&mut canvas, &small, px as i64, py as i64);
                    let map = |b: &[f32; 4]| {
                        let sx = |u: f32| ((u as f64 - ox) * s + px) as f32;
                        let sy = |v: f32| ((v as f64 - oy) * s + py) as f32;
                        let clip_x =
                            |v: f32| v.clamp(px as f32, (px + small.width() as f64) as f32);
                        let clip_y =
                            |v: f32| v.clamp(py as f32, (py + small.height() as f64) as f32);
                        [
                            clip_x(sx(b[0])),
                            clip_y(sy(b[1])),
                            clip_x(sx(b[2])),
                            clip_y(sy(b[3])),
                        ]
                    };
                    placed.push((
                        photo.refs.iter().map(map).collect(),
                        photo.known.iter().map(map).collect(),
                    ));
                }
                let dets = detector.detect_model_classes(&canvas)?;
                canvases += 1;
                let persons: Vec<&ModelDetection> =
                    dets.iter().filter(|d| d.model_class == person).collect();
                let refs: Vec<[f32; 4]> = placed.iter().flat_map(|p| p.0.clone()).collect();
                let matched = match_boxes(&refs, &persons);
                let mut used = vec![false; persons.len()];
                for (r, m) in refs.iter().zip(&matched) {
                    let height_px = (r[3] - r[1]) as f64 * to_input;
                    let hit = m.map(|j| {
                        used[j] = true;
                        let d = persons[j];
                        let e = [0, 1, 2, 3].map(|i| (d.bbox_px[i] - r[i]) as f64 * to_input);
                        (d.score, e)
                    });
                    samples.push(Sample {
                        photo: photo.name.clone(),
                        scale: s,
                        height_px,
                        hit,
                    });
                }
                let known: Vec<[f32; 4]> = placed.iter().flat_map(|p| p.1.clone()).collect();
                for d in &dets {
                    let matched_person = d.model_class == person
                        && persons
                            .iter()
                            .position(|p| std::ptr::eq(*p, d))
                            .is_some_and(|j| used[j]);
                    if matched_person || known.iter().any(|k| covered(k, &d.bbox_px) > 0.3) {
                        continue;
                    }
                    fp_scores.push((
                        d.score as f64,
                        (d.bbox_px[3] - d.bbox_px[1]) as f64 * to_input,
                        d.model_class == person,
                    ));
                }
            }
        }
    }
    let elapsed = t0.elapsed().as_secs_f64();
    println!(
        "{canvases} canvases, {} samples, {:.1} s ({:.0} ms per canvas)",
        samples.len(),
        elapsed,
        1e3 * elapsed / canvases.max(1) as f64
    );
    for photo in &photos {
        let n = samples.iter().filter(|s| s.photo == photo.name).count();
        println!("  {}: {n} samples", photo.name);
    }

    // The curve.
    let mut csv = String::new();
    csv.push_str("# YOLOX-nano (testdata/models/yolox_nano.onnx) at 416 px through edge::detect::OrtDetector, score >= 0.3;\n");
    csv.push_str("# person height and edge errors in model-input px; produced by edge/examples/detector_curve.rs, see DETECTOR.md\n");
    csv.push_str("height_lo,height_hi,samples,detected,recall,sigma_x_px,sigma_y_px,sigma_top_px,sigma_bottom_px,score_p10,score_median,score_p90\n");
    println!(
        "\n{:>5} {:>5} {:>7} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6} {:>6} {:>8}",
        "lo",
        "hi",
        "samples",
        "hits",
        "recall",
        "sig_x",
        "sig_y",
        "sig_top",
        "sig_bot",
        "sc10",
        "sc50",
        "sc90",
        "dh_med"
    );
    for win in BINS.windows(2) {
        let (lo, hi) = (win[0], win[1]);
        let in_bin: Vec<&Sample> = samples
            .iter()
            .filter(|s| s.height_px >= lo && s.height_px < hi)
            .collect();
        if in_bin.is_empty() {
            continue;
        }
        let hits: Vec<&(f32, [f64; 4])> = in_bin.iter().filter_map(|s| s.hit.as_ref()).collect();
        let recall = hits.len() as f64 / in_bin.len() as f64;
        let edge = |i: usize| hits.iter().map(|h| h.1[i]).collect::<Vec<f64>>();
        let sig = |i: usize| robust_sigma(&edge(i));
        let pair = |a: Option<f64>, b: Option<f64>| Some((a? + b?) / 2.0);
        let sigma_x = pair(sig(0), sig(2));
        let sigma_y = pair(sig(1), sig(3));
        let scores: Vec<f64> = hits.iter().map(|h| h.0 as f64).collect();
        let q = |p: f64| (scores.len() >= 5).then(|| quantile(&scores, p));
        let dh: Vec<f64> = hits.iter().map(|h| h.1[3] - h.1[1]).collect();
        let dh_med = (dh.len() >= 5).then(|| quantile(&dh, 0.5));
        let _ = writeln!(
            csv,
            "{lo},{hi},{},{},{recall:.3},{},{},{},{},{},{},{}",
            in_bin.len(),
            hits.len(),
            fmt_opt(sigma_x, 2),
            fmt_opt(sigma_y, 2),
            fmt_opt(sig(1), 2),
            fmt_opt(sig(3), 2),
            fmt_opt(q(0.1), 3),
            fmt_opt(q(0.5), 3),
            fmt_opt(q(0.9), 3),
        );
        println!(
            "{lo:>5} {hi:>5} {:>7} {:>6} {recall:>7.3} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6} {:>6} {:>8}",
            in_bin.len(),
            hits.len(),
            fmt_opt(sigma_x, 2),
            fmt_opt(sigma_y, 2),
            fmt_opt(sig(1), 2),
            fmt_opt(sig(3), 2),
            fmt_opt(q(0.1), 2),
            fmt_opt(q(0.5), 2),
            fmt_opt(q(0.9), 2),
            fmt_opt(dh_med, 2),
        );
    }
    if let Some(path) = &args.csv {
        let path = at_root(path);
        std::fs::write(&path, &csv).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }

    // False positives on the canvases (scores only: the canvases are not a site).
    let fp: Vec<f64> = fp_scores.iter().map(|f| f.0).collect();
    if fp.len() >= 5 {
        let persons = fp_scores.iter().filter(|f| f.2).count();
        let hts: Vec<f64> = fp_scores.iter().map(|f| f.1).collect();
        println!(
            "\nfalse positives: {} on {canvases} canvases ({persons} person), score p10 {:.2} p50 {:.2} p90 {:.2}, height p10 {:.1} p50 {:.1} p90 {:.1} input px",
            fp.len(),
            quantile(&fp, 0.1),
            quantile(&fp, 0.5),
            quantile(&fp, 0.9),
            quantile(&hts, 0.1),
            quantile(&hts, 0.5),
            quantile(&hts, 0.9),
        );
    } else {
        println!("\nfalse positives: {} on {canvases} canvases", fp.len());
    }
    if let Some(path) = &args.samples_csv {
        let mut out = String::from("photo,scale,height_px,detected,score,e_x0,e_y0,e_x1,e_y1\n");
        for s in &samples {
            match &s.hit {
                Some((score, e)) => {
                    let _ = writeln!(
                        out,
                        "{},{:.5},{:.2},1,{score:.3},{:.2},{:.2},{:.2},{:.2}",
                        s.photo, s.scale, s.height_px, e[0], e[1], e[2], e[3]
                    );
                }
                None => {
                    let _ = writeln!(out, "{},{:.5},{:.2},0,,,,,", s.photo, s.scale, s.height_px);
                }
            }
        }
        std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
