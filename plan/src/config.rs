//! The planning problem as a file (`plan.toml`): the site outline, weighted areas, keep-out
//! buildings, hot equipment, the feasible mast region and heights (S0 Eq. 2), pan/tilt limits
//! (Eq. 3), the two camera models, the detector curve's path and how many boxes to place.
//! Every field is checked on load; errors name the file and the field.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::PlanError;

/// A polygon `[[x, y], …]` in the site frame, metres (either winding, not closed).
pub type Polygon = Vec<[f64; 2]>;

/// The whole planning problem.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanConfig {
    pub site: SiteArea,
    /// Weighted monitoring areas (zones, design elements); cells outside all of them weigh
    /// `site.base_weight`.
    #[serde(default)]
    pub areas: Vec<Area>,
    /// Buildings and other no-mast, no-cover areas; their prisms occlude views.
    #[serde(default)]
    pub keepout: Vec<KeepOut>,
    /// Hot equipment the IR cameras must resolve.
    #[serde(default)]
    pub hot: Vec<HotSpot>,
    pub masts: Masts,
    pub cameras: Cameras,
    pub detector: Detector,
    #[serde(default)]
    pub objective: Objective,
    #[serde(default)]
    pub optimiser: OptimiserConfig,
    #[serde(default)]
    pub output: Output,
}

/// What the written `[[devices]]` need that the plan does not decide.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Output {
    /// The link every planned box gets (the site file's `link`; edit per box after).
    #[serde(default = "default_link")]
    pub link: Link,
    /// Device names are `{name_prefix}{id}`.
    #[serde(default = "default_name_prefix")]
    pub name_prefix: String,
}

/// A box's link as the site file writes it: `{ tcp = "host:port" }` or
/// `{ serial = "/dev/ttyUSB0", baud = 115200 }`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Link {
    #[serde(default)]
    pub tcp: Option<String>,
    #[serde(default)]
    pub serial: Option<String>,
    #[serde(default)]
    pub baud: Option<u32>,
}

/// The host on the same machine at the host's default port (what `hil-sim --site-out`
/// writes too); a real site names its host.
fn default_link() -> Link {
    Link {
        tcp: Some("127.0.0.1:7700".into()),
        serial: None,
        baud: None,
    }
}
fn default_name_prefix() -> String {
    "box-".into()
}

impl Default for Output {
    fn default() -> Self {
        Self {
            link: default_link(),
            name_prefix: default_name_prefix(),
        }
    }
}

/// The site: outline, ground cells and the worker the cameras must see.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteArea {
    /// Site outline (the ground to cover).
    pub outline_m: Polygon,
    /// Side of one ground unit (S0's "unit"), metres.
    #[serde(default = "default_cell")]
    pub cell_m: f64,
    /// Importance of ground in no `[[areas]]` entry.
    #[serde(default = "one")]
    pub base_weight: f64,
    /// Height of the flat ground, metres.
    #[serde(default)]
    pub ground_z_m: f64,
    /// Height of the worker the detector must find, metres.
    #[serde(default = "default_worker_height")]
    pub worker_height_m: f64,
}

fn default_cell() -> f64 {
    1.0
}
fn one() -> f64 {
    1.0
}
fn default_worker_height() -> f64 {
    1.75
}

/// A weighted area (S0's `IV_i`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Area {
    #[serde(default)]
    pub name: String,
    pub polygon_m: Polygon,
    /// Importance; where areas overlap the largest counts.
    pub weight: f64,
}

/// A keep-out area: no mast, no ground to cover; a prism `height_m` tall that blocks views.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeepOut {
    #[serde(default)]
    pub name: String,
    pub polygon_m: Polygon,
    /// Height above the ground, metres (0: a no-mast area that blocks nothing).
    #[serde(default)]
    pub height_m: f64,
}

/// A hot spot the IR camera must resolve with `min_px_per_m`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HotSpot {
    #[serde(default)]
    pub name: String,
    pub position_m: [f64; 3],
    #[serde(default = "one")]
    pub weight: f64,
    /// IR pixels per metre at the spot that count as fully resolved.
    #[serde(default = "default_ir_ppm")]
    pub min_px_per_m: f64,
}

fn default_ir_ppm() -> f64 {
    20.0
}

/// Masts: how many, where (Eq. 2) and how they may point (Eq. 3).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Masts {
    /// Number of boxes.
    pub count: usize,
    /// Feasible mast region: union of polygons (minus keep-out areas).
    pub region_m: Vec<Polygon>,
    /// `[H_min, H_max]` of the RGB camera above the ground, metres.
    pub height_m: [f64; 2],
    /// Allowed pan (compass of the optical axis, degrees counter-clockwise from +x), `[lo, hi]`
    /// with `0 ≤ lo ≤ hi ≤ 360`.
    #[serde(default = "default_pan")]
    pub pan_deg: [f64; 2],
    /// Allowed tilt below the horizon, degrees, `0 ≤ lo ≤ hi < 90`.
    pub tilt_deg: [f64; 2],
}

fn default_pan() -> [f64; 2] {
    [0.0, 360.0]
}

/// The two camera models of every box.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cameras {
    pub rgb: CameraModel,
    pub ir: CameraModel,
    /// IR camera centre in the RGB camera frame (x right, y down, z forward), metres.
    #[serde(default = "default_ir_offset")]
    pub ir_offset_m: [f64; 3],
}

fn default_ir_offset() -> [f64; 3] {
    [0.06, 0.0, 0.0]
}

/// One camera model (intrinsics from `fx` or a horizontal field of view).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    #[serde(default)]
    pub hfov_deg: Option<f64>,
    #[serde(default)]
    pub fx: Option<f64>,
    #[serde(default)]
    pub fy: Option<f64>,
    #[serde(default)]
    pub cx: Option<f64>,
    #[serde(default)]
    pub cy: Option<f64>,
    /// Brown–Conrady `[k1, k2, p1, p2, k3]`.
    #[serde(default)]
    pub distortion: [f64; 5],
}

/// The detector: its measured recall curve and the image → model-input scale.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Detector {
    /// CSV with `height_lo`, `height_hi`, `recall` columns (model-input px), relative to the
    /// plan file (e.g. `hil-sim/data/detector_yolox_nano_416.csv`).
    pub curve: PathBuf,
    /// Model-input pixels per image pixel (letterbox or tile scale, e.g. 0.844 for 3 × 2
    /// tiles of a 1280 × 720 frame into a 416 model).
    pub model_px_per_image_px: f64,
    /// Expected recall at which a ground unit counts as covered (Eq. 1) and as a view.
    #[serde(default = "default_min_recall")]
    pub min_recall: f64,
    /// The tiled inference `model_px_per_image_px` assumes, written to every planned device
    /// as `[devices.edge.tiling]` so the site runs the tiling the plan scored (absent: the
    /// devices get none, i.e. one full-frame pass). Not checked against the scale, and the
    /// scale ignores tile seams (an object taller than the overlap band fits in no tile).
    #[serde(default)]
    pub tiling: Option<Tiling>,
}

/// Tiled inference as the site file's `[devices.edge.tiling]` writes it (`site::edge`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tiling {
    pub cols: u32,
    pub rows: u32,
    pub overlap: f64,
    pub full_frame: bool,
}

fn default_min_recall() -> f64 {
    0.5
}

/// Weights of the objective's terms (all terms are shares in `[0, 1]`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Objective {
    #[serde(default = "one")]
    pub coverage: f64,
    #[serde(default = "one")]
    pub stereo: f64,
    #[serde(default = "default_ir_weight")]
    pub ir: f64,
    #[serde(default = "one")]
    pub recall: f64,
    /// Weight of the two-detection term: the expected probability that two or more cameras
    /// detect a worker in the same frame (what keeps a turning worker's track on it).
    #[serde(default)]
    pub two_views: f64,
    /// Weight of the localisation-precision term.
    #[serde(default = "one")]
    pub precision: f64,
    /// Ground error per pixel of the best view that counts as fully precise, metres.
    #[serde(default = "default_precision_ref")]
    pub precision_ref_m: f64,
    /// Smallest intersection angle of a good view pair, degrees.
    #[serde(default = "default_min_angle")]
    pub min_angle_deg: f64,
}

fn default_precision_ref() -> f64 {
    0.05
}
fn default_ir_weight() -> f64 {
    0.25
}
fn default_min_angle() -> f64 {
    30.0
}

impl Default for Objective {
    fn default() -> Self {
        Self {
            coverage: 1.0,
            stereo: 1.0,
            ir: default_ir_weight(),
            recall: 1.0,
            two_views: 0.0,
            precision: 1.0,
            precision_ref_m: default_precision_ref(),
            min_angle_deg: default_min_angle(),
        }
    }
}

/// Which optimiser and its budget.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimiserConfig {
    #[serde(default)]
    pub method: Method,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Objective evaluations.
    #[serde(default = "default_evaluations")]
    pub evaluations: usize,
}

fn default_seed() -> u64 {
    1
}
fn default_evaluations() -> usize {
    6000
}

impl Default for OptimiserConfig {
    fn default() -> Self {
        Self {
            method: Method::default(),
            seed: default_seed(),
            evaluations: default_evaluations(),
        }
    }
}

/// Global optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// S0's genetic algorithm: tournament selection, blend crossover, Gaussian mutation,
    /// elitism.
    Ga,
    /// Simulated annealing, then coordinate-wise local refinement.
    #[default]
    Sa,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ga" => Ok(Method::Ga),
            "sa" => Ok(Method::Sa),
            other => Err(format!("unknown method {other:?} (ga or sa)")),
        }
    }
}

impl PlanConfig {
    /// Reads and checks a plan file; the curve path becomes relative to the file's folder.
    pub fn load(path: &Path) -> Result<Self, PlanError> {
        let text = std::fs::read_to_string(path).map_err(|source| PlanError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let mut cfg = Self::from_toml(&text, path)?;
        if cfg.detector.curve.is_relative() {
            if let Some(dir) = path.parent() {
                cfg.detector.curve = dir.join(&cfg.detector.curve);
            }
        }
        Ok(cfg)
    }

    /// Parses and checks plan text; `path` names it in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, PlanError> {
        let cfg: PlanConfig = toml::from_str(text).map_err(|e| PlanError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        cfg.check().map_err(|(field, message)| PlanError::Invalid {
            path: path.to_path_buf(),
            field,
            message,
        })?;
        Ok(cfg)
    }

    fn check(&self) -> Result<(), (String, String)> {
        let poly = |field: &str, p: &Polygon| {
            if p.len() < 3 || p.iter().flatten().any(|v| !v.is_finite()) {
                Err((field.to_string(), "needs ≥ 3 finite vertices".to_string()))
            } else {
                Ok(())
            }
        };
        poly("site.outline_m", &self.site.outline_m)?;
        if !(self.site.cell_m >= 0.1 && self.site.cell_m <= 10.0) {
            return Err(("site.cell_m".into(), "must be within 0.1..=10 m".into()));
        }
        if !(self.site.worker_height_m > 0.0 && self.site.worker_height_m.is_finite()) {
            return Err(("site.worker_height_m".into(), "must be > 0".into()));
        }
        for (i, a) in self.areas.iter().enumerate() {
            poly(&format!("areas[{i}].polygon_m"), &a.polygon_m)?;
            if !(a.weight >= 0.0 && a.weight.is_finite()) {
                return Err((format!("areas[{i}].weight"), "must be ≥ 0".into()));
            }
        }
        for (i, k) in self.keepout.iter().enumerate() {
            poly(&format!("keepout[{i}].polygon_m"), &k.polygon_m)?;
            if !(k.height_m >= 0.0 && k.height_m.is_finite()) {
                return Err((format!("keepout[{i}].height_m"), "must be ≥ 0".into()));
            }
        }
        for (i, h) in self.hot.iter().enumerate() {
            if h.position_m.iter().any(|v| !v.is_finite())
                || !(h.min_px_per_m > 0.0 && h.weight >= 0.0)
            {
                return Err((
                    format!("hot[{i}]"),
                    "position must be finite, min_px_per_m > 0, weight ≥ 0".into(),
                ));
            }
        }
        let m = &self.masts;
        if m.count == 0 || m.count > 64 {
            return Err(("masts.count".into(), "must be within 1..=64".into()));
        }
        if m.region_m.is_empty() {
            return Err(("masts.region_m".into(), "needs at least one polygon".into()));
        }
        for (i, p) in m.region_m.iter().enumerate() {
            poly(&format!("masts.region_m[{i}]"), p)?;
        }
        if !(m.height_m[0] > 0.0 && m.height_m[0] <= m.height_m[1] && m.height_m[1].is_finite()) {
            return Err(("masts.height_m".into(), "needs 0 < H_min ≤ H_max".into()));
        }
        if !(m.pan_deg[0] >= 0.0 && m.pan_deg[0] <= m.pan_deg[1] && m.pan_deg[1] <= 360.0) {
            return Err(("masts.pan_deg".into(), "needs 0 ≤ lo ≤ hi ≤ 360".into()));
        }
        if !(m.tilt_deg[0] >= 0.0 && m.tilt_deg[0] <= m.tilt_deg[1] && m.tilt_deg[1] < 90.0) {
            return Err(("masts.tilt_deg".into(), "needs 0 ≤ lo ≤ hi < 90".into()));
        }
        for (name, c) in [
            ("cameras.rgb", &self.cameras.rgb),
            ("cameras.ir", &self.cameras.ir),
        ] {
            if c.width == 0 || c.height == 0 {
                return Err((name.into(), "width and height must be > 0".into()));
            }
            let fov_ok = c.hfov_deg.is_some_and(|f| f > 1.0 && f < 179.0);
            let fx_ok = c.fx.is_some_and(|f| f > 0.0 && f.is_finite());
            if !(fov_ok || fx_ok) {
                return Err((name.into(), "needs fx > 0 or hfov_deg in (1, 179)".into()));
            }
        }
        let d = &self.detector;
        if !(d.model_px_per_image_px > 0.0 && d.model_px_per_image_px.is_finite()) {
            return Err((
                "detector.model_px_per_image_px".into(),
                "must be > 0".into(),
            ));
        }
        if let Some(t) = &d.tiling {
            if !((1..=16).contains(&t.cols)
                && (1..=16).contains(&t.rows)
                && (0.0..0.9).contains(&t.overlap))
            {
                return Err((
                    "detector.tiling".into(),
                    "needs cols and rows in 1..=16, overlap in 0..0.9".into(),
                ));
            }
        }
        if !(0.0..=1.0).contains(&d.min_recall) {
            return Err(("detector.min_recall".into(), "must be within 0..=1".into()));
        }
        let o = &self.objective;
        if !(o.precision_ref_m > 0.0 && o.precision_ref_m.is_finite()) {
            return Err(("objective.precision_ref_m".into(), "must be > 0".into()));
        }
        if [
            o.coverage,
            o.stereo,
            o.ir,
            o.recall,
            o.two_views,
            o.precision,
        ]
        .iter()
        .any(|w| !(*w >= 0.0 && w.is_finite()))
        {
            return Err(("objective".into(), "weights must be ≥ 0".into()));
        }
        if !(0.0..90.0).contains(&o.min_angle_deg) {
            return Err((
                "objective.min_angle_deg".into(),
                "must be within 0..90".into(),
            ));
        }
        let l = &self.output.link;
        // Written between TOML quotes as they are.
        let plain = |t: &str| {
            !t.is_empty()
                && t.chars()
                    .all(|c| c.is_ascii_graphic() && c != '"' && c != '\\')
        };
        match (&l.tcp, &l.serial) {
            (Some(a), None) if plain(a) && l.baud.is_none() => {}
            (None, Some(p)) if plain(p) => {}
            _ => {
                return Err((
                    "output.link".into(),
                    "needs exactly one of tcp = \"host:port\" or serial = \"/dev/…\" (printable ASCII; baud only with serial)".into(),
                ))
            }
        }
        if !plain(&self.output.name_prefix) {
            return Err((
                "output.name_prefix".into(),
                "must be printable ASCII without quotes or backslashes".into(),
            ));
        }
        if self.optimiser.evaluations < 10 {
            return Err(("optimiser.evaluations".into(), "must be ≥ 10".into()));
        }
        Ok(())
    }
}
