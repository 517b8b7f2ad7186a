//! The detector's measured recall against person height in model-input pixels, read from the
//! CSV `edge/examples/detector_curve.rs` writes (`hil-sim/data/DETECTOR.md`); linear between
//! bin centres, flat beyond the ends.

use std::path::Path;

use crate::PlanError;

/// Recall by height: `(bin centre px, recall)`, ascending.
#[derive(Debug, Clone, PartialEq)]
pub struct RecallCurve {
    points: Vec<(f64, f64)>,
}

impl RecallCurve {
    /// Reads the curve file.
    pub fn load(path: &Path) -> Result<Self, PlanError> {
        let text = std::fs::read_to_string(path).map_err(|source| PlanError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses CSV text with a header naming `height_lo`, `height_hi` and `recall`; lines
    /// starting with `#` are comments. `origin` names the text in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, PlanError> {
        let bad = |line: usize, message: String| PlanError::Curve {
            origin: origin.to_string(),
            line,
            message,
        };
        let mut cols: Option<[usize; 3]> = None;
        let mut points = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            let Some([lo, hi, rc]) = cols else {
                let find = |name: &str| {
                    cells
                        .iter()
                        .position(|c| *c == name)
                        .ok_or_else(|| bad(i + 1, format!("header has no column {name:?}")))
                };
                cols = Some([find("height_lo")?, find("height_hi")?, find("recall")?]);
                continue;
            };
            let num = |k: usize| -> Result<f64, PlanError> {
                cells
                    .get(k)
                    .and_then(|c| c.parse::<f64>().ok())
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| bad(i + 1, format!("column {} is not a number", k + 1)))
            };
            let (l, h, r) = (num(lo)?, num(hi)?, num(rc)?);
            if !(h > l && (0.0..=1.0).contains(&r)) {
                return Err(bad(
                    i + 1,
                    "needs height_hi > height_lo, 0 ≤ recall ≤ 1".into(),
                ));
            }
            let c = 0.5 * (l + h);
            if points.last().is_some_and(|&(p, _)| p >= c) {
                return Err(bad(i + 1, "bins must ascend".into()));
            }
            points.push((c, r));
        }
        if points.is_empty() {
            return Err(bad(0, "no bins".into()));
        }
        Ok(Self { points })
    }

    /// Expected recall of one view of a person `height_px` tall in the model input.
    pub fn recall(&self, height_px: f64) -> f64 {
        let p = &self.points;
        // NaN heights fall to the first bin too.
        if height_px.is_nan() || height_px <= p[0].0 {
            return p[0].1;
        }
        match p.iter().position(|&(c, _)| c >= height_px) {
            None => p[p.len() - 1].1,
            Some(k) => {
                let (c0, r0) = p[k - 1];
                let (c1, r1) = p[k];
                r0 + (r1 - r0) * (height_px - c0) / (c1 - c0)
            }
        }
    }

    /// Smallest height (model px) with recall ≥ `r`, if any (for the map's legend).
    pub fn height_for(&self, r: f64) -> Option<f64> {
        let p = &self.points;
        if p[0].1 >= r {
            return Some(p[0].0);
        }
        p.windows(2).find_map(|w| {
            let ((c0, r0), (c1, r1)) = (w[0], w[1]);
            (r1 >= r && r1 > r0).then(|| c0 + (c1 - c0) * (r - r0) / (r1 - r0))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CSV: &str =
        "# c\nheight_lo,height_hi,samples,recall\n0,10,5,0.0\n10,20,5,0.5\n20,40,5,1.0\n";

    #[test]
    fn interpolates_between_bin_centres_and_is_flat_outside() {
        let c = RecallCurve::parse(CSV, "t").unwrap();
        assert_eq!(c.recall(0.0), 0.0);
        assert_eq!(c.recall(5.0), 0.0);
        assert!((c.recall(10.0) - 0.25).abs() < 1e-12);
        assert!((c.recall(22.5) - 0.75).abs() < 1e-12);
        assert_eq!(c.recall(100.0), 1.0);
        assert!((c.height_for(0.5).unwrap() - 15.0).abs() < 1e-12);
    }

    #[test]
    fn the_measured_curve_loads() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../hil-sim/data/detector_yolox_nano_416.csv");
        let c = RecallCurve::load(&path).unwrap();
        assert!(c.recall(10.0) < 0.01 && c.recall(80.0) > 0.95);
    }

    #[test]
    fn a_bad_cell_names_its_line() {
        let e = RecallCurve::parse("height_lo,height_hi,recall\n0,x,0.1\n", "f.csv").unwrap_err();
        assert!(
            e.to_string().contains("f.csv") && e.to_string().contains("line 2"),
            "{e}"
        );
    }
}
