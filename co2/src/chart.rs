//! Charts of a [`crate::report::Report`] drawn with `plotters`: periods on a time axis, each
//! period's Eq. 26 stacked by its five parts, the cumulative Eq. 26 line against the design
//! baseline, and the Eq. 32 cumulative estimate as a separate line (never stacked onto Eq. 26);
//! labelled axes in tCO2e and a legend. SVG, or PNG (drawn into a buffer and encoded with
//! `image`). Text uses DejaVu Sans shipped in `co2/data/` (licence beside it), so no system
//! font is needed. Negative parts (e.g. laminated wood's negative factor) are left out of the
//! stack; the lines use the true totals.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::activity::format_time_us;
use crate::equations::Category;
use crate::report::Report;

/// DejaVu Sans (Bitstream Vera licence, `co2/data/DejaVuSans.LICENSE`).
const FONT: &[u8] = include_bytes!("../data/DejaVuSans.ttf");
/// The family name the font is registered under.
const FAMILY: &str = "sans-serif";

/// Chart size in pixels.
pub const WIDTH: u32 = 1100;
/// Chart height in pixels.
pub const HEIGHT: u32 = 600;

/// Errors of writing a chart.
#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    /// The file extension is neither `.svg` nor `.png`.
    #[error("chart file `{path}` must end in .svg or .png")]
    Extension {
        /// The path as given.
        path: String,
    },
    /// The embedded font could not be registered.
    #[error("the embedded chart font is not a valid TTF")]
    Font,
    /// Drawing failed (backend error, including file writes of the SVG).
    #[error("drawing chart `{path}`: {message}")]
    Draw {
        /// The path (or `<memory>`).
        path: String,
        /// What failed.
        message: String,
    },
    /// Encoding or writing the PNG failed.
    #[error("writing chart `{path}`: {source}")]
    Png {
        /// The path.
        path: String,
        /// The image error.
        source: image::ImageError,
    },
}

/// Colours per Eq. 26 part (materials, transport, labour, machinery, energy).
const COLOURS: [RGBColor; 5] = [
    RGBColor(76, 114, 176),
    RGBColor(221, 132, 82),
    RGBColor(85, 168, 104),
    RGBColor(196, 78, 82),
    RGBColor(129, 114, 179),
];
const EQ26_LINE: RGBColor = RGBColor(20, 20, 20);
const EQ32_LINE: RGBColor = RGBColor(0, 150, 160);
const BASELINE: RGBColor = RGBColor(230, 120, 0);

/// Legend label of each part.
fn part_label(c: Category) -> &'static str {
    match c {
        Category::Materials => "materials C_jc (Eq. 27)",
        Category::Transport => "transport C_ys (Eq. 28)",
        Category::Labour => "labour C_x (Eq. 29)",
        Category::Machinery => "machinery C_m (Eq. 30)",
        Category::Energy => "energy C_jn (Eq. 31)",
    }
}

fn register_font() -> Result<(), ChartError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED
        .get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err(ChartError::Font)
    }
}

/// Writes the chart to `path` (`.svg` or `.png`).
pub fn write(report: &Report, title: &str, path: &Path) -> Result<(), ChartError> {
    let name = path.display().to_string();
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("svg") => {
            let svg = svg_string(report, title)?;
            std::fs::write(path, svg).map_err(|e| ChartError::Draw {
                path: name,
                message: e.to_string(),
            })
        }
        Some("png") => {
            let pixels = rgb_pixels(report, title)?;
            let img = image::RgbImage::from_raw(WIDTH, HEIGHT, pixels).ok_or_else(|| {
                ChartError::Draw {
                    path: name.clone(),
                    message: "pixel buffer has the wrong size".into(),
                }
            })?;
            img.save_with_format(path, image::ImageFormat::Png)
                .map_err(|source| ChartError::Png { path: name, source })
        }
        _ => Err(ChartError::Extension { path: name }),
    }
}

/// The chart as an SVG document.
pub fn svg_string(report: &Report, title: &str) -> Result<String, ChartError> {
    register_font()?;
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (WIDTH, HEIGHT)).into_drawing_area();
        draw(&root, report, title)?;
    }
    Ok(out)
}

/// The chart as RGB8 pixels, row-major, `WIDTH × HEIGHT × 3` bytes.
pub fn rgb_pixels(report: &Report, title: &str) -> Result<Vec<u8>, ChartError> {
    register_font()?;
    let mut buf = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (WIDTH, HEIGHT)).into_drawing_area();
        draw(&root, report, title)?;
    }
    Ok(buf)
}

/// Time-axis tick label: a date for day-scale reports, a clock time for live (seconds) ones.
fn time_label(start_us: i64, x_s: f64, span_s: f64) -> String {
    let text = format_time_us(start_us + (x_s * 1e6) as i64);
    if span_s >= 2.0 * 86_400.0 {
        text.get(..10).unwrap_or(&text).to_string()
    } else {
        text.get(11..19).unwrap_or(&text).to_string()
    }
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    report: &Report,
    title: &str,
) -> Result<(), ChartError> {
    let err = |e: &dyn std::fmt::Display| ChartError::Draw {
        path: "<chart>".into(),
        message: e.to_string(),
    };
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let start_us = report.periods.first().map_or(0, |p| p.start_us);
    let end_us = report.periods.last().map_or(1_000_000, |p| p.end_us);
    let span_s = ((end_us - start_us) as f64 / 1e6).max(1.0);
    let x_of = |t_us: i64| (t_us - start_us) as f64 / 1e6;
    let mut y_max = report.baseline_t.unwrap_or(0.0);
    for p in &report.periods {
        let positive: f64 = Category::ALL.iter().map(|c| p.eq26.get(*c).max(0.0)).sum();
        y_max = y_max
            .max(positive)
            .max(p.eq26_cumulative_t)
            .max(p.eq32.cumulative_t);
    }
    let y_max = if y_max > 0.0 { y_max * 1.08 } else { 1.0 };
    let x_title = if span_s >= 2.0 * 86_400.0 {
        "period (UTC date)"
    } else {
        "period (UTC time)"
    };

    let mut chart = ChartBuilder::on(root)
        .caption(title, (FAMILY, 20))
        .margin(12)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..span_s, 0.0..y_max)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(x_title)
        .y_desc("tCO2e")
        .x_labels(8)
        .y_labels(8)
        .x_label_formatter(&|x| time_label(start_us, *x, span_s))
        .y_label_formatter(&|y| format!("{y:.1}"))
        .label_style((FAMILY, 13))
        .axis_desc_style((FAMILY, 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;

    // Stacked Eq. 26 parts per period, one series per part (for the legend).
    let mut bottoms = vec![0.0f64; report.periods.len()];
    for (ci, c) in Category::ALL.iter().enumerate() {
        let colour = COLOURS[ci];
        let mut rects = Vec::new();
        for (i, p) in report.periods.iter().enumerate() {
            let v = p.eq26.get(*c);
            if v <= 0.0 {
                continue;
            }
            let gap = (p.end_us - p.start_us) as f64 / 1e6 * 0.1;
            let x0 = x_of(p.start_us) + gap;
            let x1 = x_of(p.end_us) - gap;
            rects.push(Rectangle::new(
                [(x0, bottoms[i]), (x1, bottoms[i] + v)],
                colour.filled(),
            ));
            bottoms[i] += v;
        }
        chart
            .draw_series(rects)
            .map_err(|e| err(&e))?
            .label(format!("{} per period", part_label(*c)))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled()));
    }

    // Cumulative Eq. 26 and Eq. 32 at the period ends (from 0 at the first start).
    let line = |values: &dyn Fn(&crate::report::PeriodRow) -> f64| -> Vec<(f64, f64)> {
        std::iter::once((0.0, 0.0))
            .chain(report.periods.iter().map(|p| (x_of(p.end_us), values(p))))
            .collect()
    };
    let eq26 = line(&|p| p.eq26_cumulative_t);
    chart
        .draw_series(LineSeries::new(eq26.clone(), EQ26_LINE.stroke_width(3)))
        .map_err(|e| err(&e))?
        .label("Eq. 26 cumulative C_js (activity-based)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 14, y)], EQ26_LINE.stroke_width(3)));
    chart
        .draw_series(
            eq26.iter()
                .skip(1)
                .map(|&(x, y)| Circle::new((x, y), 3, EQ26_LINE.filled())),
        )
        .map_err(|e| err(&e))?;
    let eq32 = line(&|p| p.eq32.cumulative_t);
    chart
        .draw_series(DashedLineSeries::new(eq32, 8, 4, EQ32_LINE.stroke_width(3)))
        .map_err(|e| err(&e))?
        .label("Eq. 32 estimate CO2_md (progress x design), not added to Eq. 26")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 14, y)], EQ32_LINE.stroke_width(3)));
    if let Some(b) = report.baseline_t {
        chart
            .draw_series(DashedLineSeries::new(
                [(0.0, b), (span_s, b)],
                4,
                4,
                BASELINE.stroke_width(2),
            ))
            .map_err(|e| err(&e))?
            .label(format!("design baseline {b:.1} tCO2e"))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 14, y)], BASELINE.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .label_font((FAMILY, 12))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::activity::{read_csv, CSV_HEADER};
    use crate::config::{Co2Config, SegmentConfig};
    use crate::ledger::Ledger;
    use crate::report::PeriodSpec;

    fn report() -> Report {
        let cfg = Co2Config {
            baseline_t: Some(60.0),
            segments: vec![SegmentConfig {
                id: "f".into(),
                design_t: Some(40.0),
                design_quantity: 100.0,
                design_unit: "m3".into(),
                ..SegmentConfig::default()
            }],
            ..Co2Config::default()
        };
        let text = format!(
            "{}\n2026-03-01,material,Gravel,1000,t,,,\n2026-03-09,energy,Electricity,10,MWh,,,\n2026-03-09,progress,,50,m3,,,f\n",
            CSV_HEADER.join(",")
        );
        let rows = read_csv(text.as_bytes(), &cfg.resolve().unwrap()).unwrap();
        let mut ledger = Ledger::open_in_memory().unwrap();
        ledger.ingest_csv_rows("s", &rows).unwrap();
        Report::build(&ledger, &cfg, &cfg.design_lines(), "s", PeriodSpec::days(7)).unwrap()
    }

    #[test]
    fn svg_has_labelled_axes_legend_and_both_equations() {
        let svg = svg_string(&report(), "CO2 test").unwrap();
        for needle in [
            "CO2 test",
            "tCO2e",
            "period (UTC date)",
            "materials C_jc (Eq. 27)",
            "Eq. 26 cumulative",
            "Eq. 32 estimate",
            "design baseline 60.0",
            "2026-03-0",
        ] {
            assert!(svg.contains(needle), "{needle} missing");
        }
    }

    #[test]
    fn png_has_text_pixels_and_bars() {
        let r = report();
        let pixels = rgb_pixels(&r, "CO2 test").unwrap();
        assert_eq!(pixels.len(), (WIDTH * HEIGHT * 3) as usize);
        // The materials colour fills the first bar; dark (text/line) pixels exist.
        let has = |c: RGBColor| pixels.chunks_exact(3).any(|p| p == [c.0, c.1, c.2]);
        assert!(has(COLOURS[0]) && has(COLOURS[4]));
        let dark = pixels
            .chunks_exact(3)
            .filter(|p| p.iter().all(|v| *v < 90))
            .count();
        assert!(dark > 500, "{dark} dark pixels");
        let dir = std::env::temp_dir().join(format!("co2-chart-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        write(&r, "t", &dir.join("c.png")).unwrap();
        write(&r, "t", &dir.join("c.svg")).unwrap();
        assert!(matches!(
            write(&r, "t", &dir.join("c.gif")),
            Err(ChartError::Extension { .. })
        ));
        let png = image::open(dir.join("c.png")).unwrap();
        assert_eq!((png.width(), png.height()), (WIDTH, HEIGHT));
        std::fs::remove_dir_all(&dir).ok();
    }
}
