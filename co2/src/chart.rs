//! Charts of a [`crate::report::Report`]: per-period bars stacked by Eq. 26 part, the
//! cumulative line and the design baseline (S0 Fig. 11 A and B on one axis), as hand-written
//! SVG or as a PNG drawn pixel by pixel with the `image` crate. The PNG has no text (no font
//! dependency): the SVG is the labelled one.

use std::fmt::Write as _;
use std::path::Path;

use image::{Rgb, RgbImage};

use crate::equations::Category;
use crate::report::Report;

/// Errors of writing a chart.
#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    /// The file extension is neither `.svg` nor `.png`.
    #[error("chart file `{path}` must end in .svg or .png")]
    Extension {
        /// The path as given.
        path: String,
    },
    /// Writing the SVG failed.
    #[error("writing chart `{path}`: {source}")]
    Io {
        /// The path.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Encoding the PNG failed.
    #[error("writing chart `{path}`: {source}")]
    Png {
        /// The path.
        path: String,
        /// The image error.
        source: image::ImageError,
    },
}

const WIDTH: u32 = 960;
const HEIGHT: u32 = 540;
const LEFT: f64 = 80.0;
const RIGHT: f64 = 150.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 60.0;

/// Colours per category (materials, transport, labour, machinery, energy).
const COLOURS: [(u8, u8, u8); 5] = [
    (76, 114, 176),
    (221, 132, 82),
    (85, 168, 104),
    (196, 78, 82),
    (129, 114, 179),
];
const CUMULATIVE: (u8, u8, u8) = (31, 31, 31);
const BASELINE: (u8, u8, u8) = (255, 127, 14);

/// Plot geometry shared by SVG and PNG.
struct Plot {
    n: usize,
    y_max: f64,
}

impl Plot {
    fn new(report: &Report) -> Plot {
        let mut y_max = report.baseline_t.unwrap_or(0.0);
        for (p, c) in report.periods.iter().zip(&report.cumulative_t) {
            y_max = y_max.max(p.breakdown.total_t).max(*c);
        }
        let y_max = if y_max > 0.0 {
            nice_ceiling(y_max * 1.05)
        } else {
            1.0
        };
        Plot {
            n: report.periods.len().max(1),
            y_max,
        }
    }
    fn plot_w(&self) -> f64 {
        f64::from(WIDTH) - LEFT - RIGHT
    }
    fn plot_h(&self) -> f64 {
        f64::from(HEIGHT) - TOP - BOTTOM
    }
    fn slot(&self) -> f64 {
        self.plot_w() / self.n as f64
    }
    fn x_centre(&self, i: usize) -> f64 {
        LEFT + self.slot() * (i as f64 + 0.5)
    }
    /// Pixel y of a value (clamped to the plot; negative parts draw at the axis).
    fn y(&self, t: f64) -> f64 {
        TOP + self.plot_h() * (1.0 - (t / self.y_max).clamp(0.0, 1.0))
    }
}

/// The smallest 1/2/2.5/5 × 10^k at or above `v`.
fn nice_ceiling(v: f64) -> f64 {
    let mag = 10f64.powf(v.log10().floor());
    for m in [1.0, 2.0, 2.5, 5.0, 10.0] {
        if m * mag >= v {
            return m * mag;
        }
    }
    10.0 * mag
}

/// Stacked bar segments `(category index, bottom t, top t)` of one period (negative parts,
/// such as laminated wood's, are left out of the stack).
fn stack(report: &Report, i: usize) -> Vec<(usize, f64, f64)> {
    let mut bottom = 0.0;
    let mut out = Vec::new();
    for (ci, c) in Category::ALL.iter().enumerate() {
        let v = report.periods[i].breakdown.get(*c);
        if v > 0.0 {
            out.push((ci, bottom, bottom + v));
            bottom += v;
        }
    }
    out
}

/// The chart as an SVG document.
pub fn svg(report: &Report, title: &str) -> String {
    let plot = Plot::new(report);
    let mut s = String::new();
    let rgb = |c: (u8, u8, u8)| format!("rgb({},{},{})", c.0, c.1, c.2);
    // Writing to a String cannot fail.
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="24" text-anchor="middle" font-size="16">{}</text>"#,
        LEFT + plot.plot_w() / 2.0,
        escape(title)
    );
    // Y grid and ticks.
    for k in 0..=5 {
        let t = plot.y_max * f64::from(k) / 5.0;
        let y = plot.y(t);
        let _ = writeln!(
            s,
            r##"<line x1="{LEFT}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#ddd"/><text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
            LEFT + plot.plot_w(),
            LEFT - 6.0,
            y + 4.0,
            trim_number(t)
        );
    }
    // Bars.
    let bar_w = plot.slot() * 0.7;
    for i in 0..report.periods.len() {
        for (ci, lo, hi) in stack(report, i) {
            let (y_hi, y_lo) = (plot.y(hi), plot.y(lo));
            let _ = writeln!(
                s,
                r#"<rect x="{:.1}" y="{y_hi:.1}" width="{bar_w:.1}" height="{:.1}" fill="{}"/>"#,
                plot.x_centre(i) - bar_w / 2.0,
                (y_lo - y_hi).max(0.0),
                rgb(COLOURS[ci])
            );
        }
        let label_every = report.periods.len().div_ceil(20);
        if i % label_every == 0 {
            let _ = writeln!(
                s,
                r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">T{}</text>"#,
                plot.x_centre(i),
                TOP + plot.plot_h() + 16.0,
                i + 1
            );
        }
    }
    // Cumulative line with points.
    if !report.cumulative_t.is_empty() {
        let points: Vec<String> = report
            .cumulative_t
            .iter()
            .enumerate()
            .map(|(i, c)| format!("{:.1},{:.1}", plot.x_centre(i), plot.y(*c)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="2"/>"#,
            points.join(" "),
            rgb(CUMULATIVE)
        );
        for p in &points {
            let (x, y) = p.split_once(',').unwrap_or(("0", "0"));
            let _ = writeln!(
                s,
                r#"<circle cx="{x}" cy="{y}" r="3" fill="{}"/>"#,
                rgb(CUMULATIVE)
            );
        }
    }
    // Baseline.
    if let Some(b) = report.baseline_t {
        let y = plot.y(b);
        let _ = writeln!(
            s,
            r#"<line x1="{LEFT}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{}" stroke-width="2" stroke-dasharray="8 5"/>"#,
            LEFT + plot.plot_w(),
            rgb(BASELINE)
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.1}" y="{:.1}" fill="{}">baseline {} t</text>"#,
            LEFT + 4.0,
            y - 6.0,
            rgb(BASELINE),
            trim_number(b)
        );
    }
    // Axes and labels.
    let _ = writeln!(
        s,
        r#"<line x1="{LEFT}" y1="{TOP}" x2="{LEFT}" y2="{:.1}" stroke="black"/><line x1="{LEFT}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="black"/>"#,
        TOP + plot.plot_h(),
        TOP + plot.plot_h(),
        LEFT + plot.plot_w(),
        TOP + plot.plot_h()
    );
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{}" text-anchor="middle">period</text>"#,
        LEFT + plot.plot_w() / 2.0,
        HEIGHT - 16
    );
    let _ = writeln!(
        s,
        r#"<text x="20" y="{:.1}" text-anchor="middle" transform="rotate(-90 20 {:.1})">tCO2e</text>"#,
        TOP + plot.plot_h() / 2.0,
        TOP + plot.plot_h() / 2.0
    );
    // Legend.
    let lx = LEFT + plot.plot_w() + 16.0;
    for (ci, c) in Category::ALL.iter().enumerate() {
        let y = TOP + 10.0 + 20.0 * ci as f64;
        let _ = writeln!(
            s,
            r#"<rect x="{lx:.1}" y="{:.1}" width="12" height="12" fill="{}"/><text x="{:.1}" y="{:.1}">{}</text>"#,
            y - 10.0,
            rgb(COLOURS[ci]),
            lx + 18.0,
            y,
            c.name()
        );
    }
    let y = TOP + 10.0 + 20.0 * 5.0;
    let _ = writeln!(
        s,
        r#"<line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="2"/><text x="{:.1}" y="{y:.1}">cumulative</text>"#,
        y - 4.0,
        lx + 12.0,
        y - 4.0,
        rgb(CUMULATIVE),
        lx + 18.0
    );
    let y = y + 20.0;
    let _ = writeln!(
        s,
        r#"<line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="2" stroke-dasharray="4 3"/><text x="{:.1}" y="{y:.1}">baseline</text>"#,
        y - 4.0,
        lx + 12.0,
        y - 4.0,
        rgb(BASELINE),
        lx + 18.0
    );
    s.push_str("</svg>\n");
    s
}

fn trim_number(v: f64) -> String {
    let s = format!("{v:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The chart as an RGB image (same layout as the SVG, without text).
pub fn png_image(report: &Report) -> RgbImage {
    let plot = Plot::new(report);
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let px = |c: (u8, u8, u8)| Rgb([c.0, c.1, c.2]);
    for k in 0..=5 {
        let y = plot.y(plot.y_max * f64::from(k) / 5.0);
        fill_rect(
            &mut img,
            LEFT,
            y,
            LEFT + plot.plot_w(),
            y + 1.0,
            Rgb([221, 221, 221]),
        );
    }
    let bar_w = plot.slot() * 0.7;
    for i in 0..report.periods.len() {
        let x0 = plot.x_centre(i) - bar_w / 2.0;
        for (ci, lo, hi) in stack(report, i) {
            fill_rect(
                &mut img,
                x0,
                plot.y(hi),
                x0 + bar_w,
                plot.y(lo),
                px(COLOURS[ci]),
            );
        }
    }
    if let Some(b) = report.baseline_t {
        let y = plot.y(b);
        let mut x = LEFT;
        while x < LEFT + plot.plot_w() {
            fill_rect(
                &mut img,
                x,
                y - 1.0,
                (x + 8.0).min(LEFT + plot.plot_w()),
                y + 1.0,
                px(BASELINE),
            );
            x += 13.0;
        }
    }
    for w in report.cumulative_t.windows(2).enumerate() {
        let (i, pair) = w;
        let (x0, y0) = (plot.x_centre(i), plot.y(pair[0]));
        let (x1, y1) = (plot.x_centre(i + 1), plot.y(pair[1]));
        draw_line(&mut img, x0, y0, x1, y1, px(CUMULATIVE));
    }
    for (i, c) in report.cumulative_t.iter().enumerate() {
        let (x, y) = (plot.x_centre(i), plot.y(*c));
        fill_rect(&mut img, x - 3.0, y - 3.0, x + 3.0, y + 3.0, px(CUMULATIVE));
    }
    let black = Rgb([0, 0, 0]);
    fill_rect(&mut img, LEFT - 1.0, TOP, LEFT, TOP + plot.plot_h(), black);
    fill_rect(
        &mut img,
        LEFT,
        TOP + plot.plot_h(),
        LEFT + plot.plot_w(),
        TOP + plot.plot_h() + 1.0,
        black,
    );
    let lx = LEFT + plot.plot_w() + 16.0;
    for (ci, _) in Category::ALL.iter().enumerate() {
        let y = TOP + 20.0 * ci as f64;
        fill_rect(&mut img, lx, y, lx + 12.0, y + 12.0, px(COLOURS[ci]));
    }
    img
}

fn fill_rect(img: &mut RgbImage, x0: f64, y0: f64, x1: f64, y1: f64, colour: Rgb<u8>) {
    let clamp_x = |v: f64| v.round().clamp(0.0, f64::from(img.width())) as u32;
    let clamp_y = |v: f64| v.round().clamp(0.0, f64::from(img.height())) as u32;
    let (xa, xb) = (clamp_x(x0.min(x1)), clamp_x(x0.max(x1)));
    let (ya, yb) = (clamp_y(y0.min(y1)), clamp_y(y0.max(y1)));
    for y in ya..yb {
        for x in xa..xb {
            img.put_pixel(x, y, colour);
        }
    }
}

/// A 3-pixel-wide line by sampling along its length.
fn draw_line(img: &mut RgbImage, x0: f64, y0: f64, x1: f64, y1: f64, colour: Rgb<u8>) {
    let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for k in 0..=steps {
        let f = k as f64 / steps as f64;
        let (x, y) = (x0 + (x1 - x0) * f, y0 + (y1 - y0) * f);
        fill_rect(img, x - 1.0, y - 1.0, x + 2.0, y + 2.0, colour);
    }
}

/// Writes the chart to `path`, SVG or PNG by extension.
pub fn write(report: &Report, title: &str, path: &Path) -> Result<(), ChartError> {
    let shown = path.display().to_string();
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("svg") => std::fs::write(path, svg(report, title)).map_err(|source| ChartError::Io {
            path: shown,
            source,
        }),
        Some("png") => png_image(report)
            .save_with_format(path, image::ImageFormat::Png)
            .map_err(|source| ChartError::Png {
                path: shown,
                source,
            }),
        _ => Err(ChartError::Extension { path: shown }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Co2Config;
    use crate::ledger::{Ledger, LiveActivity, LiveKind};
    use crate::report::PeriodSpec;

    fn report() -> Report {
        let ledger = Ledger::open_in_memory().unwrap();
        for i in 0..4 {
            let key = format!("labour/{i}");
            ledger
                .record_live(&LiveActivity {
                    site_id: "s",
                    source: "host",
                    key: &key,
                    time_us: i * 1_000_000,
                    kind: LiveKind::Labour {
                        worker_seconds: 8.0 * 3600.0 * 1000.0,
                    },
                })
                .unwrap();
        }
        let cfg = Co2Config {
            baseline_t: Some(5.0),
            ..Co2Config::default()
        };
        Report::build(&ledger, &cfg, "s", PeriodSpec::seconds(1)).unwrap()
    }

    #[test]
    fn svg_has_bars_cumulative_and_baseline() {
        let s = svg(&report(), "test & chart");
        assert!(s.starts_with("<svg"));
        assert_eq!(s.matches("<polyline").count(), 1);
        assert!(s.contains("stroke-dasharray=\"8 5\""), "baseline line");
        assert!(s.contains("baseline 5 t"));
        assert!(s.contains("tCO2e") && s.contains("period"));
        assert!(s.contains("test &amp; chart"));
        // Four labour bars (0.95 t each).
        assert_eq!(s.matches("fill=\"rgb(85,168,104)\"").count(), 4 + 1);
    }

    #[test]
    fn png_draws_baseline_colour_and_bars() {
        let img = png_image(&report());
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        let count = |c: (u8, u8, u8)| img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count();
        assert!(count(BASELINE) > 500, "baseline drawn");
        assert!(count(COLOURS[2]) > 1000, "labour bars drawn");
        assert!(count(CUMULATIVE) > 100, "cumulative drawn");
    }

    #[test]
    fn unknown_extension_is_an_error() {
        let err = write(&report(), "t", Path::new("chart.pdf")).unwrap_err();
        assert!(err.to_string().contains("chart.pdf"));
    }
}
