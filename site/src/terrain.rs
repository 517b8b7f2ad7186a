//! The `[terrain]` table: the ground of the site as a base plane, plus either a regular
//! height grid or surveyed points turned into one, validated into
//! [`geometry::terrain::Terrain`]. Absent, the ground is flat at z = 0.

use std::path::Path;

use geometry::terrain::{HeightGrid, Plane, Terrain, TerrainError};
use serde::Deserialize;

use crate::SiteError;

/// `[terrain]` as written.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct TerrainSpec {
    /// Base plane (default: flat at 0, or the least-squares plane of `points_m` if given).
    #[serde(default)]
    pub plane: Option<PlaneSpec>,
    /// Heights added to the plane on a regular grid.
    #[serde(default)]
    pub grid: Option<GridSpec>,
    /// Surveyed ground points `[[x, y, z], …]`, metres in the site frame (absolute z).
    #[serde(default)]
    pub points_m: Option<Vec<[f64; 3]>>,
    /// Node spacing of the grid made from `points_m`, metres (default 0.5).
    #[serde(default)]
    pub points_cell_m: Option<f64>,
}

/// `plane = { z0_m, slope_x, slope_y }`: `z = z0_m + slope_x·x + slope_y·y`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlaneSpec {
    /// Height at the site origin, metres.
    pub z0_m: f64,
    /// dz/dx (east), metres per metre (default 0).
    #[serde(default)]
    pub slope_x: f64,
    /// dz/dy (north), metres per metre (default 0).
    #[serde(default)]
    pub slope_y: f64,
}

/// `grid = { origin_m, cell_m, nx, ny, heights_m }`: heights added to the plane.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    /// Position `[x, y]` of node (0, 0), metres.
    pub origin_m: [f64; 2],
    /// Node spacing, metres (> 0).
    pub cell_m: f64,
    /// Nodes along x (≥ 2).
    pub nx: usize,
    /// Nodes along y (≥ 2).
    pub ny: usize,
    /// `nx × ny` heights, metres, row-major: `heights_m[iy·nx + ix]` is at
    /// `origin + (ix·cell, iy·cell)`.
    pub heights_m: Vec<f64>,
}

/// Default node spacing of a grid made from surveyed points, metres.
pub const DEFAULT_POINTS_CELL_M: f64 = 0.5;

impl TerrainSpec {
    /// The terrain this table describes; errors name `file` and the field.
    pub fn resolve(&self, file: &Path) -> Result<Terrain, SiteError> {
        let invalid = |field: &str, message: String| SiteError::Invalid {
            path: file.to_path_buf(),
            field: format!("terrain.{field}"),
            message,
        };
        // Maps a geometry error onto the field it is about.
        let field_of = |e: &TerrainError, table: &str| -> String {
            match e {
                TerrainError::Cell { .. } => format!("{table}.cell_m"),
                TerrainError::TooSmall { .. } => format!("{table}.nx"),
                TerrainError::Count { .. } => format!("{table}.heights_m"),
                TerrainError::NonFinite { what } if what.starts_with("plane.") => what.clone(),
                TerrainError::NonFinite { what } if table == "grid" => format!("grid.{what}"),
                TerrainError::NonFinite { what } => what.clone(),
                TerrainError::Points { .. } => "points_m".into(),
            }
        };
        if self.grid.is_some() && self.points_m.is_some() {
            return Err(invalid(
                "points_m",
                "give either `grid` or `points_m`, not both".into(),
            ));
        }
        if self.points_cell_m.is_some() && self.points_m.is_none() {
            return Err(invalid("points_cell_m", "only used with `points_m`".into()));
        }
        let plane = match (&self.plane, &self.points_m) {
            (Some(p), _) => Plane {
                z0_m: p.z0_m,
                slope_x: p.slope_x,
                slope_y: p.slope_y,
            },
            (None, Some(points)) => {
                Plane::fit(points).map_err(|e| invalid("points_m", e.to_string()))?
            }
            (None, None) => Plane::flat(0.0),
        };
        let grid = match (&self.grid, &self.points_m) {
            (Some(g), _) => Some(
                HeightGrid::new(g.origin_m, g.cell_m, g.nx, g.ny, g.heights_m.clone()).map_err(
                    |e| {
                        invalid(
                            &field_of(&e, "grid"),
                            format!("{e}; expected {}", GRID_HELP),
                        )
                    },
                )?,
            ),
            (None, Some(points)) => {
                let cell_m = self.points_cell_m.unwrap_or(DEFAULT_POINTS_CELL_M);
                if !(cell_m > 0.0 && cell_m.is_finite()) {
                    return Err(invalid(
                        "points_cell_m",
                        format!("expected a node spacing > 0 m, got {cell_m}"),
                    ));
                }
                Some(
                    HeightGrid::from_points(points, &plane, cell_m)
                        .map_err(|e| invalid("points_m", e.to_string()))?,
                )
            }
            (None, None) => None,
        };
        Terrain::new(plane, grid).map_err(|e| invalid(&field_of(&e, "plane"), e.to_string()))
    }
}

const GRID_HELP: &str =
    "cell_m > 0, nx ≥ 2, ny ≥ 2 and nx × ny finite heights_m (row-major, metres)";

#[cfg(test)]
mod tests {
    use crate::SiteConfig;

    const SITE: &str = r#"
[site]
id = "t"
origin_lat_deg = 47.0
origin_lon_deg = 8.0
"#;

    fn load(terrain: &str) -> Result<SiteConfig, crate::SiteError> {
        SiteConfig::from_str(&format!("{SITE}{terrain}"), "t/site.toml")
    }

    #[test]
    fn the_commented_example_has_a_pad_on_a_slope() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("site.example.toml");
        let cfg = SiteConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
        let t = &cfg.terrain;
        assert!(!t.is_flat());
        // Pad centre (0, 5): plane 10.9 + 0.004·5 plus the 0.4 m pad.
        assert!((t.height_at(0.0, 5.0) - (10.9 + 0.02 + 0.4)).abs() < 1e-9);
        assert!((t.height_at(30.0, 0.0) - (10.9 + 0.54)).abs() < 1e-9);
        // Highest node: the pad corner (2, 7).
        assert!((t.max_height_m() - (10.9 + 0.4 + 0.036 + 0.028)).abs() < 1e-9);
    }

    #[test]
    fn absent_terrain_is_flat_at_zero() {
        let cfg = load("").unwrap();
        assert!(cfg.terrain.is_flat());
        assert_eq!(cfg.terrain.height_at(12.0, -4.0), 0.0);
    }

    #[test]
    fn plane_and_grid_load() {
        let cfg = load(
            "[terrain]\nplane = { z0_m = 10.9, slope_x = 0.02 }\n\
             grid = { origin_m = [0.0, 0.0], cell_m = 1.0, nx = 2, ny = 2, heights_m = [0.0, 0.0, 0.0, 0.4] }\n",
        )
        .unwrap();
        let t = &cfg.terrain;
        assert!((t.height_at(1.0, 1.0) - (10.9 + 0.02 + 0.4)).abs() < 1e-12);
        assert!((t.height_at(30.0, 0.0) - (10.9 + 0.6)).abs() < 1e-12);
    }

    #[test]
    fn malformed_grid_names_the_file_and_field() {
        let err = load(
            "[terrain]\nplane = { z0_m = 0.0 }\n\
             grid = { origin_m = [0.0, 0.0], cell_m = 1.0, nx = 3, ny = 2, heights_m = [0.0, 0.0, 0.0, 0.4] }\n",
        )
        .unwrap_err();
        assert_eq!(err.field(), Some("terrain.grid.heights_m"));
        let msg = err.to_string();
        assert!(
            msg.contains("t/site.toml") && msg.contains("needs 6 heights, got 4"),
            "{msg}"
        );
        let err = load(
            "[terrain]\ngrid = { origin_m = [0.0, 0.0], cell_m = -1.0, nx = 2, ny = 2, heights_m = [0.0, 0.0, 0.0, 0.4] }\n",
        )
        .unwrap_err();
        assert_eq!(err.field(), Some("terrain.grid.cell_m"));
        let err = load("[terrain]\nplane = { z0_m = 0.0, slope = 0.1 }\n").unwrap_err();
        assert_eq!(err.field(), Some("terrain.plane.slope"), "{err}");
    }

    #[test]
    fn surveyed_points_fit_a_plane_and_make_a_grid() {
        let cfg = load(
            "[terrain]\npoints_m = [[0.0, 0.0, 10.86], [50.0, 0.0, 11.86], [50.0, 40.0, 12.98], [0.0, 40.0, 11.9], [25.0, 20.0, 12.2]]\n\
             points_cell_m = 1.0\n",
        )
        .unwrap();
        assert!((cfg.terrain.height_at(50.0, 40.0) - 12.98).abs() < 1e-9);
        assert!((cfg.terrain.height_at(25.0, 20.0) - 12.2).abs() < 1e-9);
        let err = load("[terrain]\npoints_m = [[0.0, 0.0, 1.0]]\n").unwrap_err();
        assert_eq!(
            err.field(),
            Some("terrain.points_m"),
            "one point fixes no plane: {err}"
        );
        let err = load(
            "[terrain]\nplane = { z0_m = 1.0 }\npoints_m = [[0.0, 0.0, 1.0]]\npoints_cell_m = 0.0\n",
        )
        .unwrap_err();
        assert_eq!(err.field(), Some("terrain.points_cell_m"), "{err}");
        let both = load(
            "[terrain]\npoints_m = [[0.0, 0.0, 1.0]]\n\
             grid = { origin_m = [0.0, 0.0], cell_m = 1.0, nx = 2, ny = 2, heights_m = [0.0, 0.0, 0.0, 0.0] }\n",
        )
        .unwrap_err();
        assert_eq!(both.field(), Some("terrain.points_m"));
    }
}
