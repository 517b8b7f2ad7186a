//! Chessboard inner-corner detection: saddle-point candidates, grid growing, OpenCV's corner
//! order, then OpenCV-compatible sub-pixel refinement (`cornerSubPix`).
//!
//! Order convention (checked against OpenCV 5.1 on the shared photographs): corners are
//! row-major, `row * cols + col`, rows run along the longer (`cols`) side, the image-space cross
//! product of the row direction and the column direction is positive (x right, y down), and the
//! square between corners 0 and `cols + 1` is dark.

use nalgebra::{Matrix2, Point2, Vector2};
use thiserror::Error;

/// A borrowed 8-bit greyscale image, row-major without padding.
#[derive(Debug, Clone, Copy)]
pub struct GrayView<'a> {
    pub width: usize,
    pub height: usize,
    pub pixels: &'a [u8],
}

impl<'a> GrayView<'a> {
    /// Wraps a pixel buffer; fails when its length is not `width * height`.
    pub fn new(width: usize, height: usize, pixels: &'a [u8]) -> Result<Self, CornerError> {
        if pixels.len() != width * height || width < 8 || height < 8 {
            return Err(CornerError::BadImage {
                width,
                height,
                len: pixels.len(),
            });
        }
        Ok(Self {
            width,
            height,
            pixels,
        })
    }

    /// Pixel value with replicated border.
    fn at(&self, x: isize, y: isize) -> f64 {
        let xc = x.clamp(0, self.width as isize - 1) as usize;
        let yc = y.clamp(0, self.height as isize - 1) as usize;
        f64::from(self.pixels[yc * self.width + xc])
    }

    /// Bilinear sample with replicated border (as OpenCV's `getRectSubPix`).
    fn bilinear(&self, x: f64, y: f64) -> f64 {
        let x0 = x.floor();
        let y0 = y.floor();
        let (ax, ay) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let p00 = self.at(xi, yi);
        let p10 = self.at(xi + 1, yi);
        let p01 = self.at(xi, yi + 1);
        let p11 = self.at(xi + 1, yi + 1);
        (1.0 - ay) * ((1.0 - ax) * p00 + ax * p10) + ay * ((1.0 - ax) * p01 + ax * p11)
    }
}

/// Inner-corner counts of a chessboard: `cols` corners per row, `rows` rows (OpenCV's
/// `patternSize = (cols, rows)`, e.g. 9x6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Pattern {
    pub cols: usize,
    pub rows: usize,
}

impl Pattern {
    /// Parses `"9x6"` (cols x rows).
    pub fn parse(text: &str) -> Result<Self, CornerError> {
        let bad = || CornerError::BadPattern {
            text: text.to_string(),
        };
        let (a, b) = text.split_once(['x', 'X']).ok_or_else(bad)?;
        let cols: usize = a.trim().parse().map_err(|_| bad())?;
        let rows: usize = b.trim().parse().map_err(|_| bad())?;
        if cols < 3 || rows < 3 {
            return Err(bad());
        }
        Ok(Self { cols, rows })
    }

    /// Number of inner corners.
    pub fn count(&self) -> usize {
        self.cols * self.rows
    }

    /// Board points `(col, row) * square` in OpenCV's order (z = 0 implied).
    pub fn object_points(&self, square: f64) -> Vec<Point2<f64>> {
        (0..self.rows)
            .flat_map(|r| {
                (0..self.cols).map(move |c| Point2::new(c as f64 * square, r as f64 * square))
            })
            .collect()
    }
}

/// Why an image gave no chessboard.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CornerError {
    /// The pixel buffer does not match the stated size (or the image is tiny).
    #[error("image buffer of {len} bytes does not match {width}x{height}")]
    BadImage {
        width: usize,
        height: usize,
        len: usize,
    },
    /// The pattern text is not `<cols>x<rows>` with both at least 3.
    #[error("pattern {text:?} is not <cols>x<rows> (e.g. 9x6)")]
    BadPattern { text: String },
    /// Too few saddle points: no chessboard, or a blurred / low-contrast one.
    #[error("only {found} saddle-point candidates, need {needed}")]
    TooFewCandidates { found: usize, needed: usize },
    /// Candidates exist but no seed grows into a complete grid of the pattern's size.
    #[error("no complete {cols}x{rows} grid found (best grid: {best_cols}x{best_rows} with {best_count} corners)")]
    GridNotFound {
        cols: usize,
        rows: usize,
        best_cols: usize,
        best_rows: usize,
        best_count: usize,
    },
    /// A corner lies too close to the image border to be refined reliably.
    #[error("corner {index} at ({x:.1}, {y:.1}) is within {margin} px of the border")]
    NearBorder {
        index: usize,
        x: f64,
        y: f64,
        margin: f64,
    },
}

/// Tuning of the detector; defaults match OpenCV's sample settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectOptions {
    /// Half-size of the `cornerSubPix` window (OpenCV `winSize`, 11 gives 23x23 px).
    pub subpix_half_window: usize,
    /// `cornerSubPix` iteration cap (OpenCV's samples use 30).
    pub subpix_max_iters: usize,
    /// `cornerSubPix` step tolerance in px (OpenCV's samples use 0.001).
    pub subpix_eps_px: f64,
}

impl Default for DetectOptions {
    fn default() -> Self {
        Self {
            subpix_half_window: 11,
            subpix_max_iters: 30,
            subpix_eps_px: 0.001,
        }
    }
}

/// Detected inner corners in OpenCV's order, in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Corners {
    pub pattern: Pattern,
    pub points: Vec<Point2<f64>>,
}

/// Finds the pattern's inner corners and refines them to sub-pixel accuracy.
pub fn detect_chessboard(
    image: &GrayView<'_>,
    pattern: Pattern,
    options: &DetectOptions,
) -> Result<Corners, CornerError> {
    let mut last_err = None;
    for sigma in [1.5, 2.5, 1.0] {
        match detect_at_scale(image, pattern, sigma) {
            Ok(raw) => {
                let points: Vec<Point2<f64>> = raw
                    .iter()
                    .map(|p| corner_subpix(image, *p, options))
                    .collect();
                return Ok(Corners { pattern, points });
            }
            Err(e) => last_err = Some(e),
        }
    }
    Err(last_err.unwrap_or(CornerError::TooFewCandidates {
        found: 0,
        needed: pattern.count(),
    }))
}

/// One saddle-point candidate.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    point: Point2<f64>,
    response: f64,
}

/// Gaussian blur of the image (separable, kernel radius 3 sigma, replicated border). Rows are
/// padded once, then both passes are plain multiply-adds over slices (auto-vectorised).
fn blur(image: &GrayView<'_>, sigma: f64) -> Vec<f64> {
    let radius = (3.0 * sigma).ceil() as usize;
    let kernel: Vec<f32> = (0..=2 * radius)
        .map(|i| {
            let d = i as f64 - radius as f64;
            (-(d * d) / (2.0 * sigma * sigma)).exp()
        })
        .map(|k| k as f32)
        .collect();
    let sum: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|k| k / sum).collect();
    let (w, h) = (image.width, image.height);
    let mut tmp = vec![0f32; w * h];
    let mut padded = vec![0f32; w + 2 * radius];
    for y in 0..h {
        let row = &image.pixels[y * w..(y + 1) * w];
        for (i, p) in padded.iter_mut().enumerate() {
            let x = i.saturating_sub(radius).min(w - 1);
            *p = f32::from(row[x]);
        }
        let out = &mut tmp[y * w..(y + 1) * w];
        for (k, kv) in kernel.iter().enumerate() {
            for (o, p) in out.iter_mut().zip(&padded[k..k + w]) {
                *o += kv * p;
            }
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let dst = &mut out[y * w..(y + 1) * w];
        for (k, kv) in kernel.iter().enumerate() {
            let yy = (y + k).saturating_sub(radius).min(h - 1);
            for (o, p) in dst.iter_mut().zip(&tmp[yy * w..(yy + 1) * w]) {
                *o += kv * p;
            }
        }
    }
    out.into_iter().map(f64::from).collect()
}

/// Saddle response `Hxy^2 - Hxx Hyy` (positive at X-junctions) with non-maximum suppression.
fn saddle_candidates(image: &GrayView<'_>, sigma: f64) -> Vec<Candidate> {
    let (w, h) = (image.width, image.height);
    let b = blur(image, sigma);
    let mut resp = vec![0.0; w * h];
    let border = 2;
    for y in border..h - border {
        for x in border..w - border {
            let i = y * w + x;
            let hxx = b[i + 1] - 2.0 * b[i] + b[i - 1];
            let hyy = b[i + w] - 2.0 * b[i] + b[i - w];
            let hxy = (b[i + w + 1] - b[i + w - 1] - b[i - w + 1] + b[i - w - 1]) / 4.0;
            resp[i] = (hxy * hxy - hxx * hyy).max(0.0);
        }
    }
    let max = resp.iter().cloned().fold(0.0, f64::max);
    let threshold = 0.02 * max;
    let nms = 4isize;
    let mut out = Vec::new();
    for y in (border + 3)..h - border - 3 {
        for x in (border + 3)..w - border - 3 {
            let r = resp[y * w + x];
            if r <= threshold {
                continue;
            }
            // Cheap 3x3 test first, then the full window (indices stay inside: y, x ≥ 5).
            let i = y * w + x;
            let beats = |o: f64, dy: isize, dx: isize| o > r || (o == r && (dy, dx) < (0, 0));
            if beats(resp[i - 1], 0, -1)
                || beats(resp[i + 1], 0, 1)
                || beats(resp[i - w], -1, 0)
                || beats(resp[i + w], 1, 0)
            {
                continue;
            }
            let mut is_max = true;
            'win: for dy in -nms..=nms {
                let row = ((y as isize + dy) as usize) * w;
                for dx in -nms..=nms {
                    let o = resp[row + (x as isize + dx) as usize];
                    if beats(o, dy, dx) {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if is_max {
                // Quadratic peak interpolation for a better grid-growing start.
                let i = y * w + x;
                let dx = (resp[i + 1] - resp[i - 1]) / 2.0;
                let dy = (resp[i + w] - resp[i - w]) / 2.0;
                let dxx = resp[i + 1] - 2.0 * r + resp[i - 1];
                let dyy = resp[i + w] - 2.0 * r + resp[i - w];
                let ox = if dxx < 0.0 {
                    (-dx / dxx).clamp(-0.5, 0.5)
                } else {
                    0.0
                };
                let oy = if dyy < 0.0 {
                    (-dy / dyy).clamp(-0.5, 0.5)
                } else {
                    0.0
                };
                out.push(Candidate {
                    point: Point2::new(x as f64 + ox, y as f64 + oy),
                    response: r,
                });
            }
        }
    }
    let radius = (3.3 * sigma).max(3.0);
    out.retain(|c| chess_ok(image, c.point, radius));
    out.sort_by(|a, b| b.response.total_cmp(&a.response));
    out.truncate(600);
    out
}

/// ChESS test (Bennett & Lasenby): on a ring of 16 samples an X-junction is two-fold symmetric
/// (`I(θ) ≈ I(θ+π)`) and alternates every quarter turn; edges and blobs fail it.
fn chess_ok(image: &GrayView<'_>, p: Point2<f64>, radius: f64) -> bool {
    let ring: Vec<f64> = (0..16)
        .map(|n| {
            let a = n as f64 * std::f64::consts::PI / 8.0;
            image.bilinear(p.x + radius * a.cos(), p.y + radius * a.sin())
        })
        .collect();
    let sum_response: f64 = (0..4)
        .map(|n| (ring[n] + ring[n + 8] - ring[n + 4] - ring[n + 12]).abs())
        .sum();
    let diff_response: f64 = (0..8).map(|n| (ring[n] - ring[n + 8]).abs()).sum();
    sum_response > 80.0 && sum_response - diff_response > 0.3 * sum_response
}

/// A grid labelling: (i, j) -> candidate index.
type Grid = std::collections::HashMap<(i32, i32), usize>;

fn detect_at_scale(
    image: &GrayView<'_>,
    pattern: Pattern,
    sigma: f64,
) -> Result<Vec<Point2<f64>>, CornerError> {
    let cands = saddle_candidates(image, sigma);
    if cands.len() < pattern.count() {
        return Err(CornerError::TooFewCandidates {
            found: cands.len(),
            needed: pattern.count(),
        });
    }
    let mut best = (0usize, 0usize, 0usize);
    let seeds = cands.len().min(40);
    for seed in 0..seeds {
        let Some(grid) = grow_grid(&cands, seed, pattern) else {
            continue;
        };
        let (ni, nj, count) = grid_extent(&grid);
        if count > best.2 {
            best = (ni, nj, count);
        }
        if let Some(points) = extract_pattern(&grid, &cands, pattern) {
            let ordered = order_like_opencv(image, points, pattern);
            let margin = 1.0;
            for (index, p) in ordered.iter().enumerate() {
                if p.x < margin
                    || p.y < margin
                    || p.x > image.width as f64 - 1.0 - margin
                    || p.y > image.height as f64 - 1.0 - margin
                {
                    return Err(CornerError::NearBorder {
                        index,
                        x: p.x,
                        y: p.y,
                        margin,
                    });
                }
            }
            return Ok(ordered);
        }
    }
    Err(CornerError::GridNotFound {
        cols: pattern.cols,
        rows: pattern.rows,
        best_cols: best.0,
        best_rows: best.1,
        best_count: best.2,
    })
}

/// Index extent (width, height) and fill count of a grid.
fn grid_extent(grid: &Grid) -> (usize, usize, usize) {
    let (mut i0, mut i1, mut j0, mut j1) = (i32::MAX, i32::MIN, i32::MAX, i32::MIN);
    for &(i, j) in grid.keys() {
        i0 = i0.min(i);
        i1 = i1.max(i);
        j0 = j0.min(j);
        j1 = j1.max(j);
    }
    if grid.is_empty() {
        return (0, 0, 0);
    }
    ((i1 - i0 + 1) as usize, (j1 - j0 + 1) as usize, grid.len())
}

/// Nearest unused candidate to `p` within `tol` px.
fn nearest(cands: &[Candidate], used: &[bool], p: Point2<f64>, tol: f64) -> Option<usize> {
    let mut best = None;
    let mut best_d = tol * tol;
    for (k, c) in cands.iter().enumerate() {
        if used[k] {
            continue;
        }
        let d = (c.point - p).norm_squared();
        if d < best_d {
            best_d = d;
            best = Some(k);
        }
    }
    best
}

/// Grows a lattice from a seed candidate by predicting each neighbour from those already placed.
fn grow_grid(cands: &[Candidate], seed: usize, pattern: Pattern) -> Option<Grid> {
    let long = pattern.cols.max(pattern.rows) as i32 + 1;
    let short = pattern.cols.min(pattern.rows) as i32 + 1;
    let s = cands[seed].point;
    // Neighbours by distance.
    let mut near: Vec<(f64, usize)> = cands
        .iter()
        .enumerate()
        .filter(|(k, _)| *k != seed)
        .map(|(k, c)| ((c.point - s).norm(), k))
        .filter(|(d, _)| *d > 5.0)
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0));
    let &(d1, n1) = near.first()?;
    let a = cands[n1].point - s;
    let n2 = near.iter().take(12).find(|(d, k)| {
        let b = cands[*k].point - s;
        let cos = a.dot(&b) / (d1 * d);
        cos.abs() < 0.5 && *d < 2.0 * d1
    })?;
    let mut grid = Grid::new();
    let mut used = vec![false; cands.len()];
    grid.insert((0, 0), seed);
    grid.insert((1, 0), n1);
    grid.insert((0, 1), n2.1);
    used[seed] = true;
    used[n1] = true;
    used[n2.1] = true;
    let dirs = [(1, 0), (-1, 0), (0, 1), (0, -1)];
    let (mut lo, mut hi) = ((0i32, 0i32), (1i32, 1i32));
    loop {
        let mut added = false;
        let keys: Vec<(i32, i32)> = grid.keys().cloned().collect();
        let mut targets: Vec<(i32, i32)> = Vec::new();
        for (i, j) in keys {
            for (di, dj) in dirs {
                let t = (i + di, j + dj);
                if !grid.contains_key(&t) && !targets.contains(&t) {
                    targets.push(t);
                }
            }
        }
        targets.sort();
        for t in targets {
            if grid.contains_key(&t) {
                continue;
            }
            let (nlo, nhi) = (
                (lo.0.min(t.0), lo.1.min(t.1)),
                (hi.0.max(t.0), hi.1.max(t.1)),
            );
            let (ei, ej) = (nhi.0 - nlo.0 + 1, nhi.1 - nlo.1 + 1);
            if ei.max(ej) > long || ei.min(ej) > short {
                continue;
            }
            let Some((pred, spacing)) = predict(&grid, cands, t) else {
                continue;
            };
            if let Some(k) = nearest(cands, &used, pred, 0.25 * spacing) {
                (lo, hi) = (nlo, nhi);
                grid.insert(t, k);
                used[k] = true;
                added = true;
            }
        }
        if !added || grid.len() > 400 {
            break;
        }
    }
    Some(grid)
}

/// Predicted position of grid cell `t` and the local spacing, from placed neighbours.
fn predict(grid: &Grid, cands: &[Candidate], t: (i32, i32)) -> Option<(Point2<f64>, f64)> {
    let at = |i: i32, j: i32| grid.get(&(i, j)).map(|&k| cands[k].point);
    let mut sum = Vector2::zeros();
    let mut spacing = 0.0;
    let mut n = 0.0;
    for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
        if let (Some(p1), Some(p2)) = (at(t.0 - di, t.1 - dj), at(t.0 - 2 * di, t.1 - 2 * dj)) {
            let p = p1 + (p1 - p2);
            sum += p.coords;
            spacing += (p1 - p2).norm();
            n += 1.0;
        }
    }
    for (di, dj) in [(1, 1), (1, -1), (-1, 1), (-1, -1)] {
        if let (Some(pa), Some(pb), Some(pc)) =
            (at(t.0 - di, t.1), at(t.0, t.1 - dj), at(t.0 - di, t.1 - dj))
        {
            let p = pa + (pb - pc);
            sum += p.coords;
            spacing += 0.5 * ((pa - pc).norm() + (pb - pc).norm());
            n += 1.0;
        }
    }
    if n == 0.0 {
        return None;
    }
    Some((Point2::from(sum / n), spacing / n))
}

/// Picks the pattern-sized fully filled window with the strongest response, transposed so that
/// rows run along `cols`; returns points as `[row][col]` row-major.
fn extract_pattern(grid: &Grid, cands: &[Candidate], pattern: Pattern) -> Option<Vec<Point2<f64>>> {
    let (i0, j0) = grid
        .keys()
        .fold((i32::MAX, i32::MAX), |(a, b), &(i, j)| (a.min(i), b.min(j)));
    let (ni, nj, _) = grid_extent(grid);
    let mut best: Option<(f64, Vec<Point2<f64>>)> = None;
    for transpose in [false, true] {
        // Window size in (i, j) index space.
        let (wi, wj) = if transpose {
            (pattern.rows, pattern.cols)
        } else {
            (pattern.cols, pattern.rows)
        };
        if wi > ni || wj > nj {
            continue;
        }
        for oi in 0..=(ni - wi) {
            for oj in 0..=(nj - wj) {
                let mut pts = Vec::with_capacity(pattern.count());
                let mut score = 0.0;
                let mut full = true;
                'cells: for r in 0..pattern.rows {
                    for c in 0..pattern.cols {
                        let (i, j) = if transpose { (r, c) } else { (c, r) };
                        match grid.get(&(i0 + (oi + i) as i32, j0 + (oj + j) as i32)) {
                            Some(&k) => {
                                pts.push(cands[k].point);
                                score += cands[k].response;
                            }
                            None => {
                                full = false;
                                break 'cells;
                            }
                        }
                    }
                }
                if full && best.as_ref().is_none_or(|(s, _)| score > *s) {
                    best = Some((score, pts));
                }
            }
        }
    }
    // A window strictly inside a bigger lattice is ambiguous only if the lattice extends a full
    // row or column beyond it; accept up to one spurious row/column (background clutter).
    if ni > pattern.cols.max(pattern.rows) + 1 || nj > pattern.cols.max(pattern.rows) + 1 {
        return None;
    }
    best.map(|(_, p)| p)
}

/// Reorders row-major `points` to OpenCV's convention (see the module doc).
fn order_like_opencv(
    image: &GrayView<'_>,
    points: Vec<Point2<f64>>,
    pattern: Pattern,
) -> Vec<Point2<f64>> {
    let (cols, rows) = (pattern.cols, pattern.rows);
    let idx = |r: usize, c: usize| r * cols + c;
    let mut pts = points;
    // Handedness: cross(row dir, col dir) > 0 in image coordinates.
    let row_dir = pts[idx(0, cols - 1)] - pts[idx(0, 0)];
    let col_dir = pts[idx(rows - 1, 0)] - pts[idx(0, 0)];
    if row_dir.x * col_dir.y - row_dir.y * col_dir.x < 0.0 {
        // Mirror the rows (flip row order).
        let mut flipped = Vec::with_capacity(pts.len());
        for r in (0..rows).rev() {
            flipped.extend_from_slice(&pts[idx(r, 0)..idx(r, 0) + cols]);
        }
        pts = flipped;
    }
    // 180 degree ambiguity: the square between corners 0 and cols+1 must be dark.
    let square_mean = |a: Point2<f64>, b: Point2<f64>| {
        let m = Point2::from((a.coords + b.coords) / 2.0);
        let mut acc = 0.0;
        for dy in -1..=1 {
            for dx in -1..=1 {
                acc += image.bilinear(m.x + f64::from(dx), m.y + f64::from(dy));
            }
        }
        acc / 9.0
    };
    let start = square_mean(pts[idx(0, 0)], pts[idx(1, 1)]);
    let end = square_mean(pts[idx(rows - 1, cols - 1)], pts[idx(rows - 2, cols - 2)]);
    let colours_differ = (cols + rows) % 2 == 1;
    let rotate = if colours_differ {
        start > end
    } else {
        // OpenCV's rule for same-colour ends: the last row lies below the first.
        pts[idx(rows - 1, 0)].y - pts[idx(0, 0)].y < 0.0
    };
    if rotate {
        pts.reverse();
    }
    pts
}

/// OpenCV's `cornerSubPix` (zeroZone off): iteratively moves the corner to where the weighted
/// image gradients in a `(2w+1)^2` window are orthogonal to the offsets; falls back to the
/// start point if it wanders off by more than the half-window.
pub fn corner_subpix(
    image: &GrayView<'_>,
    start: Point2<f64>,
    options: &DetectOptions,
) -> Point2<f64> {
    let win = options.subpix_half_window.max(1) as isize;
    let win_w = (2 * win + 1) as usize;
    let weight = |i: isize| {
        let y = i as f64 / win as f64;
        (-y * y).exp()
    };
    let mask: Vec<f64> = (0..win_w)
        .flat_map(|i| (0..win_w).map(move |j| (i, j)))
        .map(|(i, j)| weight(i as isize - win) * weight(j as isize - win))
        .collect();
    let eps2 = options.subpix_eps_px * options.subpix_eps_px;
    let patch_w = win_w + 2;
    let mut patch = vec![0.0; patch_w * patch_w];
    let mut c = start;
    for _ in 0..options.subpix_max_iters {
        // Patch centred on c, (win_w + 2)^2 samples, bilinear.
        let half = (patch_w as f64 - 1.0) / 2.0;
        for py in 0..patch_w {
            for px in 0..patch_w {
                patch[py * patch_w + px] =
                    image.bilinear(c.x - half + px as f64, c.y - half + py as f64);
            }
        }
        let mut g: Matrix2<f64> = Matrix2::zeros();
        let mut bvec: Vector2<f64> = Vector2::zeros();
        for i in 0..win_w {
            let py = i as f64 - win as f64;
            for j in 0..win_w {
                let px = j as f64 - win as f64;
                let m = mask[i * win_w + j];
                let tgx = patch[(i + 1) * patch_w + j + 2] - patch[(i + 1) * patch_w + j];
                let tgy = patch[(i + 2) * patch_w + j + 1] - patch[i * patch_w + j + 1];
                let gxx = tgx * tgx * m;
                let gxy = tgx * tgy * m;
                let gyy = tgy * tgy * m;
                g[(0, 0)] += gxx;
                g[(0, 1)] += gxy;
                g[(1, 1)] += gyy;
                bvec.x += gxx * px + gxy * py;
                bvec.y += gxy * px + gyy * py;
            }
        }
        let (a, b, cc) = (g[(0, 0)], g[(0, 1)], g[(1, 1)]);
        let det = a * cc - b * b;
        if det.abs() <= f64::EPSILON * f64::EPSILON {
            break;
        }
        let next = Point2::new(
            c.x + (cc * bvec.x - b * bvec.y) / det,
            c.y + (-b * bvec.x + a * bvec.y) / det,
        );
        let err = (next - c).norm_squared();
        c = next;
        if c.x < 0.0 || c.x >= image.width as f64 || c.y < 0.0 || c.y >= image.height as f64 {
            break;
        }
        if err <= eps2 {
            break;
        }
    }
    if (c.x - start.x).abs() > win as f64 || (c.y - start.y).abs() > win as f64 {
        return start;
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Renders an anti-aliased chessboard through an affine map, 16×16 samples per pixel.
    /// Coarser sampling (4×4 and truncation) biased near-axis-aligned edges by up to 0.27 px,
    /// which is the renderer's error, not the detector's; at 16×16 the worst seen is 0.12 px.
    fn render(
        width: usize,
        height: usize,
        origin: Point2<f64>,
        u: Vector2<f64>,
        v: Vector2<f64>,
        squares: (i32, i32),
    ) -> Vec<u8> {
        const SS: usize = 16;
        let m = Matrix2::from_columns(&[u, v]);
        let inv = m.try_inverse().unwrap();
        let mut img = vec![0u8; width * height];
        for y in 0..height {
            for x in 0..width {
                let mut acc = 0.0;
                for sy in 0..SS {
                    for sx in 0..SS {
                        let p = Vector2::new(
                            x as f64 + (sx as f64 + 0.5) / SS as f64 - 0.5,
                            y as f64 + (sy as f64 + 0.5) / SS as f64 - 0.5,
                        );
                        let q = inv * (p - origin.coords);
                        let (i, j) = (q.x.floor() as i32, q.y.floor() as i32);
                        let inside = i >= -1 && j >= -1 && i < squares.0 - 1 && j < squares.1 - 1;
                        let white = !inside || (i + j).rem_euclid(2) == 1;
                        acc += if white { 220.0 } else { 30.0 };
                    }
                }
                img[y * width + x] = (acc / (SS * SS) as f64).round() as u8;
            }
        }
        img
    }

    #[test]
    fn parses_patterns() {
        assert_eq!(Pattern::parse("9x6").unwrap(), Pattern { cols: 9, rows: 6 });
        assert!(Pattern::parse("9-6").is_err());
        assert!(Pattern::parse("2x6").is_err());
    }

    #[test]
    fn finds_synthetic_board_in_opencv_order_with_subpixel_accuracy() {
        let origin = Point2::new(100.3, 80.7);
        let u = Vector2::new(30.0, 4.0);
        let v = Vector2::new(-3.0, 29.0);
        let img = render(480, 360, origin, u, v, (10, 7));
        let view = GrayView::new(480, 360, &img).unwrap();
        let pattern = Pattern { cols: 9, rows: 6 };
        let corners = detect_chessboard(
            &view,
            pattern,
            &DetectOptions {
                subpix_half_window: 5,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(corners.points.len(), 54);
        let mut worst: f64 = 0.0;
        for r in 0..6 {
            for c in 0..9 {
                let expected = origin + u * c as f64 + v * r as f64;
                worst = worst.max((corners.points[r * 9 + c] - expected).norm());
            }
        }
        assert!(worst < 0.1, "worst corner error {worst} px");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(6))]
        /// Any in-plane rotation: same corners, and corner 0 stays at the dark-square corner
        /// (OpenCV's orientation rule), so the order follows the board, not the image.
        #[test]
        fn order_follows_the_board_under_rotation(theta in 0.0f64..std::f64::consts::TAU, s in 26.0f64..32.0) {
            let u = Vector2::new(theta.cos(), theta.sin()) * s;
            let v = Vector2::new(-theta.sin(), theta.cos()) * s;
            let centre = Point2::new(240.0, 240.0);
            let origin = centre - u * 4.0 - v * 2.5;
            let img = render(480, 480, origin, u, v, (10, 7));
            let view = GrayView::new(480, 480, &img).unwrap();
            let options = DetectOptions { subpix_half_window: 5, ..Default::default() };
            let corners = detect_chessboard(&view, Pattern { cols: 9, rows: 6 }, &options).unwrap();
            for r in 0..6 {
                for c in 0..9 {
                    let expected = origin + u * c as f64 + v * r as f64;
                    let err = (corners.points[r * 9 + c] - expected).norm();
                    proptest::prop_assert!(err < 0.15, "corner ({r},{c}) off by {err} px at theta {theta}");
                }
            }
        }
    }

    #[test]
    fn rejects_blank_image() {
        let img = vec![128u8; 200 * 100];
        let view = GrayView::new(200, 100, &img).unwrap();
        assert!(detect_chessboard(
            &view,
            Pattern { cols: 9, rows: 6 },
            &DetectOptions::default()
        )
        .is_err());
    }
}
