//! The ground of a site: a base plane `z = z0 + slope_x·x + slope_y·y` (site frame ENU,
//! metres) plus an optional regular grid of heights added to the plane, interpolated
//! bilinearly (the plane alone outside the grid). One model for the simulator's world,
//! renderer and truth and for the host's foot rays and height gates.
//!
//! A grid can also be made from surveyed points (`[x, y, z]`, absolute heights):
//! [`HeightGrid::from_points`] interpolates the points' residuals to the plane at the grid
//! nodes by inverse-distance weighting (power 2) of the 8 nearest points — exact at a node
//! that coincides with a point, a weighted mean of the neighbourhood elsewhere, no overshoot
//! beyond the surveyed heights. [`Plane::fit`] gives the least-squares plane of the points.
//!
//! Rays ([`Terrain::intersect_ray`]) are exact: on the plane the crossing is solved in closed
//! form; inside the grid the ray is walked cell by cell (Amanatides–Woo) within the span where
//! its height lies inside the grid's height band, and on each cell the bilinear surface along
//! the ray is a quadratic in the distance, whose first root is solved directly.

use nalgebra::Vector3;

/// Errors building a terrain.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TerrainError {
    /// The grid's cell size is not a positive finite number.
    #[error("grid cell size must be > 0 and finite, got {cell_m} m")]
    Cell {
        /// The cell size given, metres.
        cell_m: f64,
    },
    /// The grid has fewer than 2 nodes along an axis.
    #[error("grid needs at least 2 × 2 nodes, got nx = {nx}, ny = {ny}")]
    TooSmall {
        /// Nodes along x.
        nx: usize,
        /// Nodes along y.
        ny: usize,
    },
    /// The number of heights is not `nx × ny`.
    #[error("grid of {nx} × {ny} nodes needs {expected} heights, got {got}")]
    Count {
        /// Nodes along x.
        nx: usize,
        /// Nodes along y.
        ny: usize,
        /// `nx × ny`.
        expected: usize,
        /// Heights given.
        got: usize,
    },
    /// A value is NaN or infinite.
    #[error("{what} is not finite")]
    NonFinite {
        /// Which value (`heights_m[12]`, `plane.slope_x`, `points_m[3]`, `origin_m`).
        what: String,
    },
    /// Too few surveyed points, or points that do not fix a plane.
    #[error("surveyed points: {message}")]
    Points {
        /// What was wrong.
        message: String,
    },
}

/// The base plane `z = z0_m + slope_x·x + slope_y·y` (slopes in metres per metre).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Plane {
    /// Height at the site origin, metres.
    pub z0_m: f64,
    /// dz/dx (east), m/m (0.02 = a 2 % rise towards the east).
    pub slope_x: f64,
    /// dz/dy (north), m/m.
    pub slope_y: f64,
}

impl Plane {
    /// The horizontal plane `z = z_m`.
    pub fn flat(z_m: f64) -> Self {
        Self {
            z0_m: z_m,
            slope_x: 0.0,
            slope_y: 0.0,
        }
    }

    /// Height of the plane at `(x_m, y_m)`, metres.
    pub fn height_at(&self, x_m: f64, y_m: f64) -> f64 {
        self.z0_m + self.slope_x * x_m + self.slope_y * y_m
    }

    /// Least-squares plane through surveyed points `[x, y, z]` (at least 3, not collinear).
    pub fn fit(points_m: &[[f64; 3]]) -> Result<Self, TerrainError> {
        check_points(points_m)?;
        if points_m.len() < 3 {
            return Err(TerrainError::Points {
                message: format!("a plane needs at least 3 points, got {}", points_m.len()),
            });
        }
        // Centre the coordinates for conditioning, then solve the 3×3 normal equations.
        let n = points_m.len() as f64;
        let (mx, my) = points_m
            .iter()
            .fold((0.0, 0.0), |(a, b), p| (a + p[0] / n, b + p[1] / n));
        let mut ata = nalgebra::Matrix3::<f64>::zeros();
        let mut atb = Vector3::<f64>::zeros();
        for p in points_m {
            let row = Vector3::new(p[0] - mx, p[1] - my, 1.0);
            ata += row * row.transpose();
            atb += row * p[2];
        }
        let scale = ata.amax().max(1e-300);
        let sol = (ata / scale)
            .lu()
            .solve(&(atb / scale))
            .filter(|s| s.iter().all(|v| v.is_finite()))
            .ok_or_else(|| TerrainError::Points {
                message: "the points are collinear and do not fix a plane".into(),
            })?;
        // Collinear points give a numerically singular but solvable system: check the rank.
        let sv = ata.singular_values();
        if sv.min() <= 1e-9 * sv.max() {
            return Err(TerrainError::Points {
                message: "the points are collinear and do not fix a plane".into(),
            });
        }
        Ok(Self {
            z0_m: sol[2] - sol[0] * mx - sol[1] * my,
            slope_x: sol[0],
            slope_y: sol[1],
        })
    }

    fn check(&self) -> Result<(), TerrainError> {
        for (what, v) in [
            ("plane.z0_m", self.z0_m),
            ("plane.slope_x", self.slope_x),
            ("plane.slope_y", self.slope_y),
        ] {
            if !v.is_finite() {
                return Err(TerrainError::NonFinite { what: what.into() });
            }
        }
        Ok(())
    }
}

fn check_points(points_m: &[[f64; 3]]) -> Result<(), TerrainError> {
    for (i, p) in points_m.iter().enumerate() {
        if p.iter().any(|v| !v.is_finite()) {
            return Err(TerrainError::NonFinite {
                what: format!("points_m[{i}]"),
            });
        }
    }
    Ok(())
}

/// A regular grid of heights (residuals added to the plane). Node `(ix, iy)` is at
/// `origin + (ix·cell, iy·cell)`; heights are row-major: `heights_m[iy·nx + ix]`.
#[derive(Debug, Clone, PartialEq)]
pub struct HeightGrid {
    origin_m: [f64; 2],
    cell_m: f64,
    nx: usize,
    ny: usize,
    heights_m: Vec<f64>,
}

impl HeightGrid {
    /// A validated grid: `cell_m > 0`, `nx, ny ≥ 2`, `nx·ny` finite heights.
    pub fn new(
        origin_m: [f64; 2],
        cell_m: f64,
        nx: usize,
        ny: usize,
        heights_m: Vec<f64>,
    ) -> Result<Self, TerrainError> {
        if !(cell_m > 0.0 && cell_m.is_finite()) {
            return Err(TerrainError::Cell { cell_m });
        }
        if origin_m.iter().any(|v| !v.is_finite()) {
            return Err(TerrainError::NonFinite {
                what: "origin_m".into(),
            });
        }
        if nx < 2 || ny < 2 {
            return Err(TerrainError::TooSmall { nx, ny });
        }
        let expected = nx
            .checked_mul(ny)
            .ok_or(TerrainError::TooSmall { nx, ny })?;
        if heights_m.len() != expected {
            return Err(TerrainError::Count {
                nx,
                ny,
                expected,
                got: heights_m.len(),
            });
        }
        if let Some(i) = heights_m.iter().position(|h| !h.is_finite()) {
            return Err(TerrainError::NonFinite {
                what: format!("heights_m[{i}]"),
            });
        }
        Ok(Self {
            origin_m,
            cell_m,
            nx,
            ny,
            heights_m,
        })
    }

    /// A grid over the bounding box of surveyed points (absolute heights `[x, y, z]`),
    /// holding their residuals to `plane` interpolated at every node by inverse-distance
    /// weighting (power 2) of the 8 nearest points (see the module docs).
    pub fn from_points(
        points_m: &[[f64; 3]],
        plane: &Plane,
        cell_m: f64,
    ) -> Result<Self, TerrainError> {
        check_points(points_m)?;
        if points_m.is_empty() {
            return Err(TerrainError::Points {
                message: "no points".into(),
            });
        }
        if !(cell_m > 0.0 && cell_m.is_finite()) {
            return Err(TerrainError::Cell { cell_m });
        }
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in points_m {
            x0 = x0.min(p[0]);
            y0 = y0.min(p[1]);
            x1 = x1.max(p[0]);
            y1 = y1.max(p[1]);
        }
        let nx = (((x1 - x0) / cell_m).ceil() as usize + 1).max(2);
        let ny = (((y1 - y0) / cell_m).ceil() as usize + 1).max(2);
        if nx.saturating_mul(ny) > 64_000_000 {
            return Err(TerrainError::Points {
                message: format!("a {nx} × {ny} grid is too large; use a larger cell"),
            });
        }
        let residuals: Vec<([f64; 2], f64)> = points_m
            .iter()
            .map(|p| ([p[0], p[1]], p[2] - plane.height_at(p[0], p[1])))
            .collect();
        let k = residuals.len().min(8);
        let mut d2: Vec<(f64, f64)> = Vec::with_capacity(residuals.len());
        let mut heights_m = Vec::with_capacity(nx * ny);
        for iy in 0..ny {
            for ix in 0..nx {
                let (x, y) = (x0 + ix as f64 * cell_m, y0 + iy as f64 * cell_m);
                d2.clear();
                d2.extend(
                    residuals
                        .iter()
                        .map(|(q, r)| ((q[0] - x).powi(2) + (q[1] - y).powi(2), *r)),
                );
                if k < d2.len() {
                    d2.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
                }
                let near = &d2[..k];
                let h = match near.iter().find(|(d, _)| *d < 1e-12) {
                    Some((_, r)) => *r,
                    None => {
                        let (sw, swr) = near
                            .iter()
                            .fold((0.0, 0.0), |(sw, swr), (d, r)| (sw + 1.0 / d, swr + r / d));
                        swr / sw
                    }
                };
                heights_m.push(h);
            }
        }
        Self::new([x0, y0], cell_m, nx, ny, heights_m)
    }

    /// Position of node (0, 0), metres.
    pub fn origin_m(&self) -> [f64; 2] {
        self.origin_m
    }

    /// Node spacing, metres.
    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }

    /// Nodes along x.
    pub fn nx(&self) -> usize {
        self.nx
    }

    /// Nodes along y.
    pub fn ny(&self) -> usize {
        self.ny
    }

    /// Heights (residuals to the plane), row-major `[iy·nx + ix]`, metres.
    pub fn heights_m(&self) -> &[f64] {
        &self.heights_m
    }

    /// `[x_min, y_min, x_max, y_max]` covered by the grid, metres.
    pub fn extent_m(&self) -> [f64; 4] {
        [
            self.origin_m[0],
            self.origin_m[1],
            self.origin_m[0] + (self.nx - 1) as f64 * self.cell_m,
            self.origin_m[1] + (self.ny - 1) as f64 * self.cell_m,
        ]
    }

    fn node(&self, ix: usize, iy: usize) -> f64 {
        self.heights_m[iy * self.nx + ix]
    }

    /// Cell `(ix, iy)` containing `(x, y)` (clamped to the grid) and the local `(u, v)`.
    fn locate(&self, x: f64, y: f64) -> (usize, usize, f64, f64) {
        let fx = (x - self.origin_m[0]) / self.cell_m;
        let fy = (y - self.origin_m[1]) / self.cell_m;
        let ix = (fx.floor().max(0.0) as usize).min(self.nx - 2);
        let iy = (fy.floor().max(0.0) as usize).min(self.ny - 2);
        (ix, iy, fx - ix as f64, fy - iy as f64)
    }

    fn contains(&self, x: f64, y: f64) -> bool {
        let e = self.extent_m();
        x >= e[0] && x <= e[2] && y >= e[1] && y <= e[3]
    }

    /// Bilinear height in cell `(ix, iy)` at local `(u, v)` (not clamped to [0, 1]).
    fn cell_height(&self, ix: usize, iy: usize, u: f64, v: f64) -> f64 {
        let (h00, h10) = (self.node(ix, iy), self.node(ix + 1, iy));
        let (h01, h11) = (self.node(ix, iy + 1), self.node(ix + 1, iy + 1));
        h00 + (h10 - h00) * u + (h01 - h00) * v + (h00 - h10 - h01 + h11) * u * v
    }

    /// Residual at `(x, y)`, `None` outside the grid.
    fn residual_at(&self, x: f64, y: f64) -> Option<f64> {
        if !self.contains(x, y) {
            return None;
        }
        let (ix, iy, u, v) = self.locate(x, y);
        Some(self.cell_height(ix, iy, u, v))
    }

    /// Gradient of the residual at `(x, y)`, `None` outside the grid.
    fn residual_gradient_at(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        if !self.contains(x, y) {
            return None;
        }
        let (ix, iy, u, v) = self.locate(x, y);
        let (h00, h10) = (self.node(ix, iy), self.node(ix + 1, iy));
        let (h01, h11) = (self.node(ix, iy + 1), self.node(ix + 1, iy + 1));
        let d = h00 - h10 - h01 + h11;
        Some((
            ((h10 - h00) + d * v) / self.cell_m,
            ((h01 - h00) + d * u) / self.cell_m,
        ))
    }
}

/// The ground: a plane plus an optional height grid (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Terrain {
    plane: Plane,
    grid: Option<HeightGrid>,
    /// Smallest and largest grid residual (0, 0 without a grid).
    residual_range_m: (f64, f64),
}

impl Default for Terrain {
    /// Flat ground at z = 0.
    fn default() -> Self {
        Self::flat(0.0)
    }
}

impl Terrain {
    /// Flat ground at `z = z_m`.
    pub fn flat(z_m: f64) -> Self {
        Self {
            plane: Plane::flat(z_m),
            grid: None,
            residual_range_m: (0.0, 0.0),
        }
    }

    /// A plane plus an optional grid of heights added to it.
    pub fn new(plane: Plane, grid: Option<HeightGrid>) -> Result<Self, TerrainError> {
        plane.check()?;
        let residual_range_m = grid.as_ref().map_or((0.0, 0.0), |g| {
            g.heights_m
                .iter()
                .fold((f64::MAX, f64::MIN), |(lo, hi), h| (lo.min(*h), hi.max(*h)))
        });
        Ok(Self {
            plane,
            grid,
            residual_range_m,
        })
    }

    /// The base plane.
    pub fn plane(&self) -> &Plane {
        &self.plane
    }

    /// The height grid, if any.
    pub fn grid(&self) -> Option<&HeightGrid> {
        self.grid.as_ref()
    }

    /// Horizontal everywhere (no slope, no grid or an all-zero grid).
    pub fn is_flat(&self) -> bool {
        self.plane.slope_x == 0.0
            && self.plane.slope_y == 0.0
            && self.residual_range_m == (0.0, 0.0)
    }

    /// Ground height at `(x_m, y_m)`, metres.
    pub fn height_at(&self, x_m: f64, y_m: f64) -> f64 {
        let r = self
            .grid
            .as_ref()
            .and_then(|g| g.residual_at(x_m, y_m))
            .unwrap_or(0.0);
        self.plane.height_at(x_m, y_m) + r
    }

    /// Gradient `(dz/dx, dz/dy)` at `(x_m, y_m)` (one-sided on cell edges).
    pub fn gradient_at(&self, x_m: f64, y_m: f64) -> (f64, f64) {
        let (gx, gy) = self
            .grid
            .as_ref()
            .and_then(|g| g.residual_gradient_at(x_m, y_m))
            .unwrap_or((0.0, 0.0));
        (self.plane.slope_x + gx, self.plane.slope_y + gy)
    }

    /// Unit upward surface normal at `(x_m, y_m)`.
    pub fn normal_at(&self, x_m: f64, y_m: f64) -> Vector3<f64> {
        let (gx, gy) = self.gradient_at(x_m, y_m);
        Vector3::new(-gx, -gy, 1.0).normalize()
    }

    /// Lowest ground height over the grid's extent (the plane at the origin without a grid).
    pub fn min_height_m(&self) -> f64 {
        self.height_bounds_m().0
    }

    /// Highest ground height over the grid's extent (the plane at the origin without a grid).
    pub fn max_height_m(&self) -> f64 {
        self.height_bounds_m().1
    }

    /// `(min, max)` of the ground over the grid's extent: plane plus bilinear residual is
    /// bilinear on every cell, so the extremes are at nodes.
    fn height_bounds_m(&self) -> (f64, f64) {
        match &self.grid {
            None => (self.plane.z0_m, self.plane.z0_m),
            Some(g) => {
                let mut lo = f64::MAX;
                let mut hi = f64::MIN;
                for iy in 0..g.ny {
                    for ix in 0..g.nx {
                        let x = g.origin_m[0] + ix as f64 * g.cell_m;
                        let y = g.origin_m[1] + iy as f64 * g.cell_m;
                        let z = self.plane.height_at(x, y) + g.node(ix, iy);
                        lo = lo.min(z);
                        hi = hi.max(z);
                    }
                }
                (lo, hi)
            }
        }
    }

    /// First point where the half-line from `origin_in_site` along `direction_in_site` (any
    /// length) meets the ground within `max_range_m` metres of the origin; the origin itself
    /// if it is on or under the ground; `None` if the ray stays above.
    pub fn intersect_ray(
        &self,
        origin_in_site: &Vector3<f64>,
        direction_in_site: &Vector3<f64>,
        max_range_m: f64,
    ) -> Option<Vector3<f64>> {
        let n = direction_in_site.norm();
        if !(n > 0.0 && n.is_finite()) {
            return None;
        }
        let d = direction_in_site / n;
        self.intersect_ray_distance_m(origin_in_site, &d, max_range_m)
            .map(|t| origin_in_site + d * t)
    }

    /// Like [`Terrain::intersect_ray`] for a *unit* direction, returning the distance along
    /// the ray, metres (for comparing with other hits along the same ray).
    pub fn intersect_ray_distance_m(
        &self,
        origin: &Vector3<f64>,
        unit_dir: &Vector3<f64>,
        max_range_m: f64,
    ) -> Option<f64> {
        if max_range_m.is_nan() || max_range_m < 0.0 || origin.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let (o, d) = (origin, unit_dir);
        // g(t): height of the ray above the plane, linear in t.
        let g0 = o.z - self.plane.height_at(o.x, o.y);
        let g1 = d.z - self.plane.slope_x * d.x - self.plane.slope_y * d.y;
        if g0 - self.residual_at_or_zero(o.x, o.y) <= 0.0 {
            return Some(0.0);
        }
        let plane_root = |lo: f64, hi: f64| -> Option<f64> {
            // g(t) = 0 on [lo, hi] (g(lo) > 0 is known).
            if g1 >= 0.0 {
                return None;
            }
            let t = -g0 / g1;
            (t >= lo && t <= hi).then_some(t.max(lo))
        };
        let Some(grid) = &self.grid else {
            return plane_root(0.0, max_range_m);
        };
        // The span [t_in, t_out] of the ray over the grid's rectangle.
        let e = grid.extent_m();
        let (mut t_in, mut t_out) = (0.0_f64, max_range_m);
        for (k, (lo, hi)) in [(e[0], e[2]), (e[1], e[3])].into_iter().enumerate() {
            let (ok, dk) = (o[k], d[k]);
            if dk.abs() < 1e-15 {
                if ok < lo || ok > hi {
                    t_in = f64::INFINITY;
                }
                continue;
            }
            let (a, b) = ((lo - ok) / dk, (hi - ok) / dk);
            t_in = t_in.max(a.min(b));
            t_out = t_out.min(a.max(b));
        }
        if t_in > t_out {
            return plane_root(0.0, max_range_m);
        }
        // Before the grid: the plane alone.
        if let Some(t) = plane_root(0.0, t_in) {
            if t < t_in {
                return Some(t);
            }
        }
        // Entering the grid under its surface: the ray meets the grid's edge.
        let above = |t: f64| {
            let p = o + d * t;
            g0 + g1 * t - grid.residual_at(p.x, p.y).unwrap_or(0.0)
        };
        if above(t_in) <= 0.0 {
            return Some(t_in);
        }
        // Inside the grid the ray can meet the ground only where rmin ≤ g(t) ≤ rmax.
        let (rmin, rmax) = self.residual_range_m;
        let (mut a, mut b) = (t_in, t_out);
        if g1 < 0.0 {
            a = a.max((rmax - g0) / g1);
            b = b.min((rmin - g0) / g1);
        } else if g1 > 0.0 {
            b = b.min((rmax - g0) / g1);
        } else if g0 > rmax {
            b = f64::NEG_INFINITY;
        }
        if a <= b {
            if let Some(t) = self.march_grid(grid, o, d, g0, g1, a, b) {
                return Some(t);
            }
        }
        if t_out >= max_range_m {
            return None;
        }
        // Leaving the grid under the plane: the ray meets the grid's edge; else the plane.
        if g0 + g1 * t_out <= 0.0 {
            return Some(t_out);
        }
        plane_root(t_out, max_range_m)
    }

    fn residual_at_or_zero(&self, x: f64, y: f64) -> f64 {
        self.grid
            .as_ref()
            .and_then(|g| g.residual_at(x, y))
            .unwrap_or(0.0)
    }

    /// First root of `g(t) − r(t)` on `[t0, t1]`, walking the cells the ray crosses.
    #[allow(clippy::too_many_arguments)]
    fn march_grid(
        &self,
        grid: &HeightGrid,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        g0: f64,
        g1: f64,
        t0: f64,
        t1: f64,
    ) -> Option<f64> {
        let c = grid.cell_m;
        let [ox, oy] = grid.origin_m;
        let p = o + d * t0;
        let (mut ix, mut iy, _, _) = grid.locate(p.x, p.y);
        let axis = |pos: f64, dir: f64, i: usize, origin: f64| -> (f64, f64, isize) {
            if dir > 1e-15 {
                ((origin + (i + 1) as f64 * c - pos) / dir, c / dir, 1)
            } else if dir < -1e-15 {
                ((origin + i as f64 * c - pos) / dir, -c / dir, -1)
            } else {
                (f64::INFINITY, f64::INFINITY, 0)
            }
        };
        let (mut tmx, dtx, sx) = axis(o.x, d.x, ix, ox);
        let (mut tmy, dty, sy) = axis(o.y, d.y, iy, oy);
        let f = |ix: usize, iy: usize, t: f64| -> f64 {
            let x = o.x + d.x * t;
            let y = o.y + d.y * t;
            let u = (x - ox) / c - ix as f64;
            let v = (y - oy) / c - iy as f64;
            g0 + g1 * t - grid.cell_height(ix, iy, u, v)
        };
        let mut t = t0;
        // Bounded: a ray crosses at most nx + ny cells.
        for _ in 0..(grid.nx + grid.ny + 2) {
            let t_next = tmx.min(tmy).min(t1);
            let (f0, fm, f1) = (
                f(ix, iy, t),
                f(ix, iy, 0.5 * (t + t_next)),
                f(ix, iy, t_next),
            );
            if let Some(s) = first_root_quadratic(f0, fm, f1) {
                return Some(t + s * (t_next - t));
            }
            if t_next >= t1 {
                return None;
            }
            if tmx <= tmy {
                let n = ix as isize + sx;
                if n < 0 || n > grid.nx as isize - 2 {
                    return None;
                }
                ix = n as usize;
                tmx += dtx;
            } else {
                let n = iy as isize + sy;
                if n < 0 || n > grid.ny as isize - 2 {
                    return None;
                }
                iy = n as usize;
                tmy += dty;
            }
            t = t_next;
        }
        None
    }
}

/// First `s ∈ [0, 1]` where the quadratic through `(0, f0)`, `(½, fm)`, `(1, f1)` is ≤ 0.
fn first_root_quadratic(f0: f64, fm: f64, f1: f64) -> Option<f64> {
    if f0 <= 0.0 {
        return Some(0.0);
    }
    let a = 2.0 * (f1 + f0 - 2.0 * fm);
    let b = f1 - f0 - a;
    let c = f0;
    // f(s) = a s² + b s + c, c > 0.
    if a.abs() < 1e-12 * (b.abs() + c.abs()) {
        if f1 > 0.0 {
            return None;
        }
        return Some((-c / b).clamp(0.0, 1.0));
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    // Numerically stable pair of roots.
    let q = -0.5 * (b + b.signum() * sq);
    let mut roots = [q / a, if q != 0.0 { c / q } else { f64::INFINITY }];
    roots.sort_by(f64::total_cmp);
    match roots.into_iter().find(|s| (0.0..=1.0).contains(s)) {
        Some(s) => Some(s),
        // A root just past the end by rounding.
        None if f1 <= 0.0 => Some(1.0),
        None => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn bumpy() -> Terrain {
        // A 2 % slope east, a 0.4 m pad-like bump and a 0.5 m trench-like dip.
        let (nx, ny, c) = (41, 31, 0.5);
        let mut h = Vec::with_capacity(nx * ny);
        for iy in 0..ny {
            for ix in 0..nx {
                let (x, y) = (2.0 + ix as f64 * c, -3.0 + iy as f64 * c);
                let pad = if (8.0..12.0).contains(&x) && (2.0..6.0).contains(&y) {
                    0.4
                } else {
                    0.0
                };
                let trench = if (14.0..15.0).contains(&x) { -0.5 } else { 0.0 };
                // Zero on the border: the grid meets the plane without a step.
                let border = ix == 0 || iy == 0 || ix == nx - 1 || iy == ny - 1;
                let bump = pad + trench + 0.05 * (x * 1.3).sin() * (y * 0.7).cos();
                h.push(if border { 0.0 } else { bump });
            }
        }
        let grid = HeightGrid::new([2.0, -3.0], c, nx, ny, h).unwrap();
        Terrain::new(
            Plane {
                z0_m: 0.3,
                slope_x: 0.02,
                slope_y: -0.01,
            },
            Some(grid),
        )
        .unwrap()
    }

    #[test]
    fn flat_and_default_are_flat() {
        assert!(Terrain::default().is_flat());
        assert_eq!(Terrain::default().height_at(3.0, -7.0), 0.0);
        let t = Terrain::flat(11.2);
        assert!(t.is_flat());
        assert_eq!(t.height_at(100.0, 5.0), 11.2);
        assert_eq!((t.min_height_m(), t.max_height_m()), (11.2, 11.2));
        assert!(!bumpy().is_flat());
    }

    #[test]
    fn bilinear_grid_reproduces_its_nodes_and_the_plane_outside() {
        let t = bumpy();
        let g = t.grid().unwrap();
        for iy in 0..g.ny() {
            for ix in 0..g.nx() {
                let (x, y) = (2.0 + ix as f64 * 0.5, -3.0 + iy as f64 * 0.5);
                let want = t.plane().height_at(x, y) + g.heights_m()[iy * g.nx() + ix];
                assert!((t.height_at(x, y) - want).abs() < 1e-12, "node {ix},{iy}");
            }
        }
        // Midpoint of a cell: the mean of its four nodes (plus the plane).
        let (x, y) = (2.25, -2.75);
        let h = g.heights_m();
        let mean = (h[0] + h[1] + h[41] + h[42]) / 4.0;
        assert!((t.height_at(x, y) - (t.plane().height_at(x, y) + mean)).abs() < 1e-12);
        assert_eq!(t.height_at(-5.0, 0.0), t.plane().height_at(-5.0, 0.0));
        assert_eq!(t.gradient_at(50.0, 50.0), (0.02, -0.01));
        // Bounds: the extremes over a fine sampling of the grid's extent, reached at nodes.
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for k in 0..=400 {
            for j in 0..=300 {
                let z = t.height_at(2.0 + k as f64 * 0.05, -3.0 + j as f64 * 0.05);
                lo = lo.min(z);
                hi = hi.max(z);
            }
        }
        assert!(
            (t.min_height_m() - lo).abs() < 1e-12,
            "{} {lo}",
            t.min_height_m()
        );
        assert!(
            (t.max_height_m() - hi).abs() < 1e-12,
            "{} {hi}",
            t.max_height_m()
        );
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let t = bumpy();
        for (x, y) in [(3.1, -2.2), (9.7, 3.3), (14.4, 0.1), (17.9, 10.6)] {
            let e = 1e-6;
            let fd = (
                (t.height_at(x + e, y) - t.height_at(x - e, y)) / (2.0 * e),
                (t.height_at(x, y + e) - t.height_at(x, y - e)) / (2.0 * e),
            );
            let g = t.gradient_at(x, y);
            assert!(
                (g.0 - fd.0).abs() < 1e-5 && (g.1 - fd.1).abs() < 1e-5,
                "{g:?} {fd:?}"
            );
            let n = t.normal_at(x, y);
            assert!((n.norm() - 1.0).abs() < 1e-12 && n.z > 0.0);
        }
    }

    #[test]
    fn invalid_grids_are_refused() {
        assert_eq!(
            HeightGrid::new([0.0, 0.0], 0.0, 2, 2, vec![0.0; 4]),
            Err(TerrainError::Cell { cell_m: 0.0 })
        );
        assert_eq!(
            HeightGrid::new([0.0, 0.0], 1.0, 1, 5, vec![0.0; 5]),
            Err(TerrainError::TooSmall { nx: 1, ny: 5 })
        );
        assert!(matches!(
            HeightGrid::new([0.0, 0.0], 1.0, 3, 2, vec![0.0; 5]),
            Err(TerrainError::Count {
                expected: 6,
                got: 5,
                ..
            })
        ));
        let err = HeightGrid::new([0.0, 0.0], 1.0, 2, 2, vec![0.0, f64::NAN, 0.0, 0.0]);
        assert_eq!(
            err,
            Err(TerrainError::NonFinite {
                what: "heights_m[1]".into()
            })
        );
        assert!(Terrain::new(
            Plane {
                z0_m: f64::INFINITY,
                ..Plane::default()
            },
            None
        )
        .is_err());
    }

    #[test]
    fn plane_fit_recovers_the_plane_and_refuses_a_line() {
        let truth = Plane {
            z0_m: 10.9,
            slope_x: 0.018,
            slope_y: -0.006,
        };
        let pts: Vec<[f64; 3]> = [
            [0.0, 0.0],
            [50.0, 0.0],
            [50.0, 40.0],
            [0.0, 40.0],
            [20.0, 7.0],
        ]
        .iter()
        .map(|p| [p[0], p[1], truth.height_at(p[0], p[1])])
        .collect();
        let fit = Plane::fit(&pts).unwrap();
        assert!((fit.z0_m - truth.z0_m).abs() < 1e-9);
        assert!((fit.slope_x - truth.slope_x).abs() < 1e-12);
        assert!((fit.slope_y - truth.slope_y).abs() < 1e-12);
        let line = [[0.0, 0.0, 1.0], [1.0, 1.0, 2.0], [2.0, 2.0, 3.0]];
        assert!(matches!(
            Plane::fit(&line),
            Err(TerrainError::Points { .. })
        ));
    }

    #[test]
    fn surveyed_points_make_a_grid_exact_at_the_points() {
        let plane = Plane::flat(11.0);
        let mut pts = Vec::new();
        for iy in 0..5 {
            for ix in 0..6 {
                let (x, y) = (ix as f64 * 2.0, iy as f64 * 2.0);
                pts.push([
                    x,
                    y,
                    11.0 + 0.1 * x - 0.05 * y + if ix == 3 { 0.3 } else { 0.0 },
                ]);
            }
        }
        let grid = HeightGrid::from_points(&pts, &plane, 0.5).unwrap();
        assert_eq!((grid.nx(), grid.ny()), (21, 17));
        let t = Terrain::new(plane, Some(grid)).unwrap();
        for p in &pts {
            assert!((t.height_at(p[0], p[1]) - p[2]).abs() < 1e-9, "{p:?}");
        }
        // Between points: within the range of the surveyed heights.
        let z = t.height_at(5.3, 3.1);
        assert!((11.0 - 0.2..=11.0 + 1.0 + 0.3).contains(&z), "{z}");
        assert!(matches!(
            HeightGrid::from_points(&[], &plane, 0.5),
            Err(TerrainError::Points { .. })
        ));
    }

    #[test]
    fn plane_ray_equals_the_analytic_intersection() {
        let t = Terrain::new(
            Plane {
                z0_m: 1.0,
                slope_x: 0.03,
                slope_y: 0.01,
            },
            None,
        )
        .unwrap();
        let o = Vector3::new(0.0, 0.0, 8.0);
        let d = Vector3::new(20.0, 10.0, -8.0);
        let p = t.intersect_ray(&o, &d, 100.0).unwrap();
        // o + s d on z = 1 + 0.03 x + 0.01 y: 8 − 8 s = 1 + 0.6 s + 0.1 s.
        let s = 7.0 / 8.7;
        assert!((p - (o + d * s)).norm() < 1e-12, "{p}");
        assert!(t.intersect_ray(&o, &d, 5.0).is_none(), "beyond the range");
        assert!(
            t.intersect_ray(&o, &Vector3::z(), 100.0).is_none(),
            "upwards"
        );
        let under = Vector3::new(0.0, 0.0, 0.5);
        assert_eq!(t.intersect_ray(&under, &d, 100.0), Some(under));
    }

    #[test]
    fn a_grazing_ray_stops_at_the_pad_edge() {
        let t = bumpy();
        // Level ray at 0.35 m above the plane around x = 8 … 12: it meets the pad's rise.
        let y = 4.0;
        let z = t.plane().height_at(7.0, y) + 0.3;
        let o = Vector3::new(4.0, y, z + 0.06);
        let d = Vector3::new(1.0, 0.0, 0.02 - 0.0001);
        let p = t.intersect_ray(&o, &d, 30.0).unwrap();
        assert!((7.4..8.1).contains(&p.x), "{p}");
        assert!((p.z - t.height_at(p.x, p.y)).abs() < 1e-6);
    }

    #[test]
    fn a_step_at_the_grid_border_is_a_wall() {
        // A grid raised 1 m everywhere: its border is a vertical step up from the plane.
        let grid = HeightGrid::new([10.0, -5.0], 1.0, 3, 11, vec![1.0; 33]).unwrap();
        let t = Terrain::new(Plane::flat(0.0), Some(grid)).unwrap();
        let o = Vector3::new(0.0, 0.0, 0.5);
        let p = t.intersect_ray(&o, &Vector3::x(), 50.0).unwrap();
        assert!((p - Vector3::new(10.0, 0.0, 0.5)).norm() < 1e-12, "{p}");
        // Over the top it lands on the raised grid.
        let p = t.intersect_ray(
            &Vector3::new(0.0, 0.0, 3.0),
            &Vector3::new(11.0, 0.0, -2.0),
            50.0,
        );
        assert!((p.unwrap() - Vector3::new(11.0, 0.0, 1.0)).norm() < 1e-9);
    }

    fn ray_strategy() -> impl Strategy<Value = (Vector3<f64>, Vector3<f64>)> {
        (
            -5.0..30.0f64,
            -10.0..20.0f64,
            0.05..10.0f64,
            0.0..std::f64::consts::TAU,
            -1.4..0.2f64,
        )
            .prop_map(|(x, y, h, az, el)| {
                (
                    Vector3::new(x, y, h),
                    Vector3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin()),
                )
            })
    }

    proptest! {
        #[test]
        fn ray_hit_is_on_the_surface_and_the_first((o, d) in ray_strategy()) {
            let t = bumpy();
            let o = Vector3::new(o.x, o.y, t.height_at(o.x, o.y) + o.z);
            let max_range = 80.0;
            match t.intersect_ray_distance_m(&o, &d, max_range) {
                Some(s) => {
                    let p = o + d * s;
                    prop_assert!(s >= 0.0 && s <= max_range);
                    let err = p.z - t.height_at(p.x, p.y);
                    prop_assert!(err.abs() < 1e-3, "off the surface by {err} m at {p}");
                    // No sample before the hit is under the ground.
                    for k in 0..2000 {
                        let q = o + d * (s * k as f64 / 2000.0);
                        prop_assert!(q.z - t.height_at(q.x, q.y) > -1e-6, "under at {q}, hit {p}");
                    }
                    let via_point = t.intersect_ray(&o, &(d * 3.0), max_range).unwrap();
                    prop_assert!((via_point - p).norm() < 1e-9);
                }
                None => {
                    for k in 0..=4000 {
                        let q = o + d * (max_range * k as f64 / 4000.0);
                        prop_assert!(q.z - t.height_at(q.x, q.y) > -1e-6, "missed a hit at {q}");
                    }
                }
            }
        }

        #[test]
        fn plane_only_ray_is_the_analytic_one(
            (o, d) in ray_strategy(),
            z0 in -20.0..20.0f64,
            sx in -0.1..0.1f64,
            sy in -0.1..0.1f64,
        ) {
            let plane = Plane { z0_m: z0, slope_x: sx, slope_y: sy };
            let t = Terrain::new(plane, None).unwrap();
            let o = Vector3::new(o.x, o.y, plane.height_at(o.x, o.y) + o.z);
            let denom = d.z - sx * d.x - sy * d.y;
            let s = -(o.z - plane.height_at(o.x, o.y)) / denom;
            match t.intersect_ray_distance_m(&o, &d, 1e4) {
                Some(hit) => prop_assert!((hit - s).abs() < 1e-9 * s.max(1.0), "{hit} vs {s}"),
                None => prop_assert!(!(s > 0.0 && s <= 1e4), "missed analytic hit at {s}"),
            }
        }
    }
}
