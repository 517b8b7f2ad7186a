//! Scenario files: the TOML that describes a simulated site (area, cameras, actors, detector
//! emulation, links and faults). The format is documented field by field in
//! `hil-sim/SCENARIOS.md`; every struct denies unknown fields so a typo is an error.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors while loading or validating a scenario.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The TOML did not parse or a field had the wrong type or name.
    #[error("scenario {path}: {message}")]
    Parse { path: PathBuf, message: String },
    /// The values parsed but do not make a runnable scenario.
    #[error("scenario {path}: field `{field}`: {message}")]
    Invalid {
        path: PathBuf,
        field: String,
        message: String,
    },
}

/// A whole scenario.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Short name, used in logs and in the report.
    pub name: String,
    /// Seed of every random choice (paths, noise, detector errors): same seed, same run.
    pub seed: u64,
    /// Simulated duration, seconds.
    pub duration_s: f64,
    /// Simulated seconds per wall-clock second in `run` (`live` always uses 1.0).
    #[serde(default = "default_speed")]
    pub speed: f64,
    /// Simulation start, UTC microseconds (default 2026-06-01T08:00:00Z).
    #[serde(default = "default_start_us")]
    pub start_time_us: u64,
    pub site: SiteSpec,
    pub cameras: CameraSpec,
    /// Per-box settings; boxes not listed get the layout's defaults.
    #[serde(default)]
    pub boxes: Vec<BoxSpec>,
    #[serde(default)]
    pub workers: Vec<WorkerSpec>,
    #[serde(default)]
    pub machines: Vec<MachineSpec>,
    /// How workers and machines are dressed (default: a seeded random palette).
    #[serde(default)]
    pub appearance: AppearanceSpec,
    #[serde(default)]
    pub equipment: Vec<EquipmentSpec>,
    #[serde(default)]
    pub detector: DetectorSpec,
    #[serde(default)]
    pub faults: Vec<FaultSpec>,
    #[serde(default)]
    pub scoring: ScoringSpec,
    /// How far the surveyed camera poses (the site file) are from the true ones.
    #[serde(default)]
    pub survey: SurveySpec,
    /// The ground: base plane, concrete pads, trenches (default: flat at z = 0).
    #[serde(default)]
    pub terrain: TerrainSpec,
    /// The design model (`[design]`: an IFC file relative to the scenario, or plain
    /// `[[design.elements]]`), given to the host's site file as it is.
    #[serde(default)]
    pub design: Option<design::DesignConfig>,
    /// When each design element is built and how it grows (`[[build]]`).
    #[serde(default)]
    pub build: Vec<crate::construction::BuildSpec>,
    /// The supervisor's progress records (`[[supervisor]]`, the activity CSV's `progress`
    /// rows), each entered at its time: the ledger's other source for Eq. 32 where no camera
    /// sees an element (`crate::progress_score::SupervisorEntry`).
    #[serde(default)]
    pub supervisor: Vec<crate::progress_score::SupervisorEntry>,
    /// Time quantum of the built state, seconds (frames and truth show the same state).
    #[serde(default = "default_build_step")]
    pub build_step_s: f64,
    /// Period of the boxes' evidence pass over the design elements, seconds.
    #[serde(default = "default_evidence_period")]
    pub evidence_period_s: f64,
    /// Evidence passes that learn each camera's background (nothing may be built before
    /// they are done: schedule the first element after them).
    #[serde(default = "default_commissioning")]
    pub commissioning_passes: usize,
    /// Host progress is sampled for scoring from this simulated second (after
    /// commissioning: before it the host cannot have evidence by design).
    #[serde(default)]
    pub progress_scoring_from_s: f64,
    /// Site-wide changes of light (`[[lighting]]`: a cloud, dusk): every RGB camera's frame
    /// scaled alike. None unless a scenario asks.
    #[serde(default)]
    pub lighting: Vec<LightingSpec>,
}

/// A site-wide change of light: from `at_s` the illumination ramps over `ramp_s` to `gain`
/// (×, every channel of every RGB camera's frame), holds for `duration_s` (for good when
/// absent), then ramps back over `ramp_s`. Overlapping changes multiply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightingSpec {
    pub at_s: f64,
    pub gain: f64,
    #[serde(default)]
    pub ramp_s: f64,
    #[serde(default)]
    pub duration_s: Option<f64>,
}

impl LightingSpec {
    /// This change's factor at `t_s` (1 outside it).
    pub fn factor_at(&self, t_s: f64) -> f64 {
        let ramp = |dt: f64| {
            if self.ramp_s <= 0.0 {
                f64::from(u8::from(dt >= 0.0))
            } else {
                (dt / self.ramp_s).clamp(0.0, 1.0)
            }
        };
        let mut k = ramp(t_s - self.at_s);
        if let Some(d) = self.duration_s {
            k = k.min(1.0 - ramp(t_s - (self.at_s + self.ramp_s.max(0.0) + d)));
        }
        1.0 + (self.gain - 1.0) * k.clamp(0.0, 1.0)
    }

    /// The product of every change's factor at `t_s`.
    pub fn gain_at(lighting: &[LightingSpec], t_s: f64) -> f64 {
        lighting.iter().map(|l| l.factor_at(t_s)).product()
    }
}

fn default_commissioning() -> usize {
    3
}

fn default_evidence_period() -> f64 {
    2.0
}

fn default_build_step() -> f64 {
    1.0
}

fn default_speed() -> f64 {
    1.0
}
fn default_start_us() -> u64 {
    1_780_300_800_000_000
}

/// The site: a rectangle `[0, size_x] × [0, size_y]` in the site frame (ENU, z up, metres).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteSpec {
    /// Site id written into the generated site config.
    #[serde(default = "default_site_id")]
    pub id: String,
    /// Extent `[x, y]` in metres.
    pub size_m: [f64; 2],
    /// Ground texture: `gravel`, `grass` or `concrete`.
    #[serde(default)]
    pub ground: Ground,
    /// WGS84 origin of the site frame, degrees and metres.
    #[serde(default = "default_lat")]
    pub origin_lat_deg: f64,
    #[serde(default = "default_lon")]
    pub origin_lon_deg: f64,
    #[serde(default)]
    pub origin_alt_m: f64,
    /// Air temperature, °C.
    #[serde(default = "default_ambient")]
    pub ambient_c: f64,
    /// Ground surface temperature, °C (sun-warmed ground is warmer than the air).
    #[serde(default = "default_ground_c")]
    pub ground_c: f64,
    /// Apparent sky temperature, °C.
    #[serde(default = "default_sky_c")]
    pub sky_c: f64,
}

fn default_site_id() -> String {
    "sim-site".into()
}
fn default_lat() -> f64 {
    30.52
}
fn default_lon() -> f64 {
    114.31
}
fn default_ambient() -> f64 {
    18.0
}
fn default_ground_c() -> f64 {
    22.0
}
fn default_sky_c() -> f64 {
    -15.0
}

/// Ground texture kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ground {
    #[default]
    Gravel,
    Grass,
    Concrete,
}

/// `[terrain]`: the ground of the site — a base plane plus raised pads and sunken trenches,
/// rasterised (`world::terrain_of`) into the height grid that the world, the renderer and
/// the generated site file share. Absent: flat at z = 0.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerrainSpec {
    /// Height of the plane at the site origin, metres.
    #[serde(default)]
    pub z0_m: f64,
    /// Slope of the plane along x (east), percent (1.5 = rises 1.5 cm per metre east).
    #[serde(default)]
    pub slope_x_pct: f64,
    /// Slope of the plane along y (north), percent.
    #[serde(default)]
    pub slope_y_pct: f64,
    /// Node spacing of the rasterised pads and trenches, metres.
    #[serde(default = "default_terrain_cell")]
    pub cell_m: f64,
    /// Standard deviation of the surveyed heights the host gets (per grid node), metres.
    #[serde(default = "default_survey_noise")]
    pub survey_noise_m: f64,
    #[serde(default)]
    pub pads: Vec<PadSpec>,
    #[serde(default)]
    pub trenches: Vec<TrenchSpec>,
}

impl Default for TerrainSpec {
    fn default() -> Self {
        Self {
            z0_m: 0.0,
            slope_x_pct: 0.0,
            slope_y_pct: 0.0,
            cell_m: default_terrain_cell(),
            survey_noise_m: default_survey_noise(),
            pads: Vec::new(),
            trenches: Vec::new(),
        }
    }
}

fn default_terrain_cell() -> f64 {
    0.25
}
fn default_survey_noise() -> f64 {
    0.02
}
fn default_pad_ramp() -> f64 {
    0.3
}
fn default_trench_ramp() -> f64 {
    0.2
}

/// `[[terrain.pads]]`: a raised rectangular concrete pad with a chamfered edge.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PadSpec {
    /// Centre of the pad, metres.
    pub center_m: [f64; 2],
    /// `[length along yaw, width]` of the flat top, metres.
    pub size_m: [f64; 2],
    /// Height of the top above the plane, metres.
    pub height_m: f64,
    /// Rotation about z, degrees (0: length along +x).
    #[serde(default)]
    pub yaw_deg: f64,
    /// Horizontal width of the chamfer from the top down to the plane, metres.
    #[serde(default = "default_pad_ramp")]
    pub ramp_m: f64,
    /// Whether the site survey the host gets has it (default). `false`: a plinth under a
    /// piece of equipment that the world, the renderer and the detector see but the host's
    /// ground does not (real plinths are 0.2–0.5 m and rarely surveyed).
    #[serde(default = "default_surveyed")]
    pub surveyed: bool,
}

fn default_surveyed() -> bool {
    true
}

impl TerrainSpec {
    /// The terrain as the site survey has it: without the pads that are not `surveyed`.
    pub fn surveyed(&self) -> TerrainSpec {
        let mut s = self.clone();
        s.pads.retain(|p| p.surveyed);
        s
    }
}

/// `[[terrain.trenches]]`: a sunken straight strip.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrenchSpec {
    /// Start of the centre line, metres.
    pub from_m: [f64; 2],
    /// End of the centre line, metres.
    pub to_m: [f64; 2],
    /// Width of the flat bottom, metres.
    pub width_m: f64,
    /// Depth of the bottom below the plane, metres.
    pub depth_m: f64,
    /// Horizontal width of each bank, metres.
    #[serde(default = "default_trench_ramp")]
    pub ramp_m: f64,
}

impl TerrainSpec {
    /// Checks the values; `Err((field, message))`.
    fn check(&self) -> Result<(), (String, String)> {
        let finite = |field: &str, v: &[f64]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err((field.to_string(), "must be finite".to_string()))
            }
        };
        finite(
            "terrain",
            &[
                self.z0_m,
                self.slope_x_pct,
                self.slope_y_pct,
                self.survey_noise_m,
            ],
        )?;
        if !(0.05..=5.0).contains(&self.cell_m) {
            return Err((
                "terrain.cell_m".into(),
                format!("must be within 0.05..=5 m, got {}", self.cell_m),
            ));
        }
        if self.survey_noise_m < 0.0 {
            return Err(("terrain.survey_noise_m".into(), "must be ≥ 0".into()));
        }
        for (i, p) in self.pads.iter().enumerate() {
            let f = format!("terrain.pads[{i}]");
            finite(
                &f,
                &[
                    p.center_m[0],
                    p.center_m[1],
                    p.height_m,
                    p.yaw_deg,
                    p.ramp_m,
                ],
            )?;
            if !(p.size_m.iter().all(|s| *s > 0.0 && s.is_finite()) && p.ramp_m >= 0.0) {
                return Err((f, "size_m must be > 0 and ramp_m ≥ 0".into()));
            }
        }
        for (i, t) in self.trenches.iter().enumerate() {
            let f = format!("terrain.trenches[{i}]");
            finite(
                &f,
                &[
                    t.from_m[0],
                    t.from_m[1],
                    t.to_m[0],
                    t.to_m[1],
                    t.depth_m,
                    t.ramp_m,
                ],
            )?;
            if !(t.width_m > 0.0 && t.width_m.is_finite() && t.depth_m > 0.0 && t.ramp_m >= 0.0) {
                return Err((f, "width_m and depth_m must be > 0 and ramp_m ≥ 0".into()));
            }
        }
        Ok(())
    }
}

/// Cameras of every box: layout and the two camera models.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// How boxes are placed when `[[boxes]]` gives no position.
    #[serde(default)]
    pub layout: Layout,
    /// `layout = "file"`: a planned layout (`host plan-cameras --out`), relative to the
    /// scenario; its `[[boxes]]` give every box's `position_m` and `look_at_m`.
    #[serde(default)]
    pub layout_file: Option<PathBuf>,
    /// Number of boxes.
    pub count: usize,
    /// Mounting height of each box, metres.
    #[serde(default = "default_mount_height")]
    pub height_m: f64,
    /// Corner layout: how far inside the site corners the masts stand, metres; ring layout:
    /// how far outside the site rectangle's inscribed ellipse.
    #[serde(default = "default_inset")]
    pub inset_m: f64,
    /// Point every generated box looks at (default: the site centre on the ground).
    #[serde(default)]
    pub look_at_m: Option<[f64; 3]>,
    pub rgb: CameraModelSpec,
    pub ir: CameraModelSpec,
    /// Position of the IR camera in the RGB camera's frame (x right, y down, z forward), m.
    #[serde(default = "default_ir_offset")]
    pub ir_offset_m: [f64; 3],
    /// RGB frames per simulated second.
    #[serde(default = "default_rgb_fps")]
    pub rgb_fps: f64,
    /// IR frames per simulated second.
    #[serde(default = "default_ir_fps")]
    pub ir_fps: f64,
    /// Start of each camera's frame train: `random` (free-running: a seeded phase uniform in
    /// one frame period, per camera) or `aligned` (every camera captures at `k / fps`).
    #[serde(default)]
    pub phase: PhaseMode,
    /// σ of each frame's capture instant about its camera's regular schedule, milliseconds.
    #[serde(default = "default_frame_jitter_ms")]
    pub frame_jitter_ms: f64,
    /// σ of each camera's frame-rate error (its true period is nominal × (1 + e), e drawn
    /// once per camera), parts per million.
    #[serde(default = "default_rate_error_ppm")]
    pub rate_error_ppm: f64,
    /// σ of each box clock's drift (box clock = true time + offset + drift · t, drift drawn
    /// once per box), parts per million.
    #[serde(default = "default_clock_drift_ppm")]
    pub clock_drift_ppm: f64,
}

fn default_mount_height() -> f64 {
    6.0
}
fn default_inset() -> f64 {
    -2.0
}
fn default_ir_offset() -> [f64; 3] {
    [0.06, 0.0, 0.0]
}
fn default_rgb_fps() -> f64 {
    5.0
}
fn default_ir_fps() -> f64 {
    5.0
}
fn default_frame_jitter_ms() -> f64 {
    3.0
}
fn default_rate_error_ppm() -> f64 {
    300.0
}
fn default_clock_drift_ppm() -> f64 {
    20.0
}

/// Where each camera's frame train starts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseMode {
    /// Free-running cameras: a seeded phase uniform in one frame period, per camera.
    #[default]
    Random,
    /// Every camera of every box captures frame `k` at `k / fps` (no phase).
    Aligned,
}

/// Survey error of the camera poses written into the site file (the renderer and the truth
/// keep the true poses). Each box's mast pose is perturbed once (both cameras move with it),
/// then the IR camera gets a small independent perturbation relative to RGB (the residual
/// of the S1 registration that gives IR-from-RGB). All σ are per axis; zero turns it off.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurveySpec {
    /// σ of the mast rotation error about each of its axes, degrees.
    #[serde(default = "default_survey_rot_deg")]
    pub rotation_sigma_deg: f64,
    /// σ of the mast position error along each site axis, metres.
    #[serde(default = "default_survey_trans_m")]
    pub translation_sigma_m: f64,
    /// σ of the IR camera's rotation error relative to RGB about each of its axes, degrees.
    #[serde(default = "default_survey_ir_rot_deg")]
    pub ir_rotation_sigma_deg: f64,
    /// σ of the IR camera's position error relative to RGB along each axis, metres.
    #[serde(default = "default_survey_ir_trans_m")]
    pub ir_translation_sigma_m: f64,
}

impl Default for SurveySpec {
    fn default() -> Self {
        Self {
            rotation_sigma_deg: default_survey_rot_deg(),
            translation_sigma_m: default_survey_trans_m(),
            ir_rotation_sigma_deg: default_survey_ir_rot_deg(),
            ir_translation_sigma_m: default_survey_ir_trans_m(),
        }
    }
}

fn default_survey_rot_deg() -> f64 {
    0.05
}
fn default_survey_trans_m() -> f64 {
    0.01
}
fn default_survey_ir_rot_deg() -> f64 {
    0.02
}
fn default_survey_ir_trans_m() -> f64 {
    0.002
}

/// Where generated boxes stand.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// At the site corners (up to 4, then edge midpoints), looking at the centre.
    #[default]
    Corners,
    /// Evenly on an ellipse around the site, looking at the centre.
    Ring,
    /// Evenly spaced along the fence line (the site rectangle moved out by `-inset_m`), the
    /// first half a spacing along the south side from the south-west corner: a ring that
    /// stands where a planner may put masts (`ring`'s ellipse leaves the fence band on a
    /// long site).
    Perimeter,
    /// Positions and targets of every box from `layout_file` (a planned layout).
    File,
}

/// The part of a planned layout file a scenario reads (other tables, e.g. `[[devices]]`,
/// are the site file's).
#[derive(Debug, Deserialize)]
struct LayoutFile {
    boxes: Vec<PlannedBox>,
}

/// One planned box.
#[derive(Debug, Deserialize)]
struct PlannedBox {
    id: u16,
    position_m: [f64; 3],
    look_at_m: [f64; 3],
}

/// One camera model: resolution, intrinsics (explicit or from a field of view), distortion.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraModelSpec {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, degrees (used when `fx` is not given; square pixels).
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

/// Per-box overrides.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSpec {
    /// Device id on the wire (boxes from the layout are numbered 1, 2, …).
    pub id: u16,
    #[serde(default)]
    pub name: Option<String>,
    /// Explicit mast position (RGB camera centre), metres in the site frame.
    #[serde(default)]
    pub position_m: Option<[f64; 3]>,
    #[serde(default)]
    pub look_at_m: Option<[f64; 3]>,
    /// `tcp` (default) or `serial` (a real pseudo-terminal pair).
    #[serde(default)]
    pub link: LinkKind,
    /// Link bandwidth, bytes per second (serial default 11 520 = 115 200 baud 8N1).
    #[serde(default)]
    pub bandwidth_bytes_s: Option<u64>,
    /// The box uses a key the site does not know (it must be refused).
    #[serde(default)]
    pub wrong_key: bool,
    /// The box clock's constant error, milliseconds.
    #[serde(default)]
    pub clock_offset_ms: i64,
    /// This box clock's drift, parts per million (default: drawn with σ
    /// `cameras.clock_drift_ppm`).
    #[serde(default)]
    pub clock_drift_ppm: Option<f64>,
}

/// Physical link of a box.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LinkKind {
    #[default]
    Tcp,
    Serial,
}

/// A worker or a group of workers.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkerSpec {
    /// How many workers this entry makes (each gets its own random walk).
    #[serde(default = "one_usize")]
    pub count: usize,
    /// Walking speed, m/s.
    #[serde(default = "default_walk_speed")]
    pub speed_m_s: f64,
    /// Fixed route `[[x, y], …]` walked back and forth (count must be 1).
    #[serde(default)]
    pub waypoints: Option<Vec<[f64; 2]>>,
    /// Random walk inside a rectangle `[x0, y0, x1, y1]` (default: the site inset by 4 m).
    #[serde(default)]
    pub area_m: Option<[f64; 4]>,
    /// Pause at each random-walk waypoint, seconds.
    #[serde(default)]
    pub pause_s: f64,
    /// Height, metres (default: drawn from 1.55–1.95 m when `[appearance] dress = "random"`,
    /// 1.75 m when `"uniform"`).
    #[serde(default)]
    pub height_m: Option<f64>,
    /// Intervals `[[from_s, to_s], …]` of simulated time the worker stands still (its walk
    /// resumes where it stopped).
    #[serde(default)]
    pub stand_s: Vec<[f64; 2]>,
    /// Vest colour `[r, g, b]` of every worker of this entry (default: the palette's draw).
    #[serde(default)]
    pub vest: Option<[u8; 3]>,
    /// Helmet colour (default: the palette's draw).
    #[serde(default)]
    pub helmet: Option<[u8; 3]>,
    /// Trousers colour (default: the palette's draw).
    #[serde(default)]
    pub trousers: Option<[u8; 3]>,
}

/// How workers and machines are dressed (`[appearance]`, SCENARIOS.md "Appearance").
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AppearanceSpec {
    /// `random` (default): vest, helmet, trousers, height and machine livery drawn from a
    /// seeded palette; `uniform`: the old look (four vest colours in turn, white helmet, navy
    /// trousers, 1.75 m, yellow machines), for comparisons with runs made before it.
    #[serde(default)]
    pub dress: DressMode,
    /// Seed of the palette draw (default: the scenario seed).
    #[serde(default)]
    pub seed: Option<u64>,
}

/// See [`AppearanceSpec::dress`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DressMode {
    #[default]
    Random,
    Uniform,
}

fn one_usize() -> usize {
    1
}
fn default_walk_speed() -> f64 {
    1.2
}

/// A machine driving a route; it moves only while its engine runs.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MachineSpec {
    /// Site class, e.g. `excavator`, `truck`, `crane`.
    pub kind: String,
    /// How many machines this entry makes (random routes in `area_m` when count > 1).
    #[serde(default = "one_usize")]
    pub count: usize,
    /// `[length, width, height]`, metres.
    pub size_m: [f64; 3],
    /// Route `[[x, y], …]`, driven back and forth.
    #[serde(default)]
    pub waypoints: Option<Vec<[f64; 2]>>,
    #[serde(default)]
    pub area_m: Option<[f64; 4]>,
    /// Driving speed, m/s.
    #[serde(default = "default_drive_speed")]
    pub speed_m_s: f64,
    /// Intervals `[[from_s, to_s], …]` with the engine running (default: the whole run).
    #[serde(default)]
    pub engine_on_s: Option<Vec<[f64; 2]>>,
    /// Engine-bay surface temperature when running, °C.
    #[serde(default = "default_engine_c")]
    pub engine_c: f64,
    /// Fuel rate used for the truth CO2 when the host config has no kind of this name, L/h.
    #[serde(default = "default_fuel_rate")]
    pub fuel_rate_l_per_h: f64,
    /// Livery colour `[r, g, b]` (default: the palette's draw).
    #[serde(default)]
    pub livery: Option<[u8; 3]>,
}

fn default_drive_speed() -> f64 {
    2.0
}
fn default_engine_c() -> f64 {
    85.0
}
fn default_fuel_rate() -> f64 {
    18.0
}

/// Static equipment with an optional hot spot (e.g. a transformer bushing).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EquipmentSpec {
    /// Site class, e.g. `transformer`.
    pub kind: String,
    /// Centre of the footprint on the ground, metres.
    pub position_m: [f64; 2],
    /// `[length, width, height]`, metres.
    pub size_m: [f64; 3],
    /// Rotation about z, degrees.
    #[serde(default)]
    pub yaw_deg: f64,
    /// Surface temperature of the body, °C.
    #[serde(default = "default_equipment_c")]
    pub temperature_c: f64,
    /// A small hot sphere (the heat source to localise).
    #[serde(default)]
    pub hot_spot: Option<HotSpotSpec>,
}

fn default_equipment_c() -> f64 {
    35.0
}

/// A hot spot on equipment: a sphere, position relative to the footprint centre.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HotSpotSpec {
    /// Centre relative to the equipment's footprint centre (x, y in its frame, z up), m.
    pub offset_m: [f64; 3],
    pub radius_m: f64,
    pub temperature_c: f64,
}

/// Emulation of the object detector.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorSpec {
    /// `truth` (projects ground truth with errors) or `onnx` (the real model).
    #[serde(default)]
    pub kind: DetectorKind,
    /// ONNX model path (relative to the workspace root), for `kind = "onnx"`.
    #[serde(default)]
    pub model: Option<PathBuf>,
    /// Measured curve of the real detector (recall, box-edge σ and score by object height in
    /// model-input pixels) the truth detector follows (default `yolox_nano_416`).
    #[serde(default)]
    pub model_curve: ModelCurve,
    /// Model input side, pixels: image px × `input_size_px / max(width, height)` = model px
    /// without tiling, `input_size_px / max(tile width, tile height)` with it (416).
    #[serde(default = "default_input_size_px")]
    pub input_size_px: u32,
    /// σ of every box edge in pixels of the detector's image, overriding the curve's
    /// size-dependent σ (default: unset, the curve).
    #[serde(default)]
    pub box_noise_px: Option<f64>,
    /// Probability that a visible object is not detected in a frame, on top of the curve's
    /// misses (0).
    #[serde(default)]
    pub miss_rate: f64,
    /// Expected false detections per RGB frame (Poisson, 0.1).
    #[serde(default = "default_false_positives")]
    pub false_positives_per_frame: f64,
    /// Probability that a machine detection takes another of the site's machine classes
    /// (0.03).
    #[serde(default = "default_class_confusion")]
    pub class_confusion: f64,
    /// Share of an object's surface samples that must be unoccluded and in the image for it
    /// to be detected (0.3).
    #[serde(default = "default_min_visible")]
    pub min_visible: f64,
    /// Tiled inference on every box, `{ cols, rows, overlap, full_frame }` (default: none,
    /// one full-frame letterbox). Written into the site file's `[devices.edge]`, so the
    /// edge (ONNX path) and the truth detector read the same spec; the truth detector reads
    /// the curve at `edge::tiling::effective_input_scale`.
    #[serde(default)]
    pub tiling: Option<site::edge::TilingSettings>,
}

impl Default for DetectorSpec {
    fn default() -> Self {
        Self {
            kind: DetectorKind::Truth,
            model: None,
            model_curve: ModelCurve::default(),
            input_size_px: default_input_size_px(),
            box_noise_px: None,
            miss_rate: 0.0,
            false_positives_per_frame: default_false_positives(),
            class_confusion: default_class_confusion(),
            min_visible: default_min_visible(),
            tiling: None,
        }
    }
}

fn default_input_size_px() -> u32 {
    416
}
fn default_false_positives() -> f64 {
    0.1
}
fn default_class_confusion() -> f64 {
    0.03
}
fn default_min_visible() -> f64 {
    0.3
}

/// A measured detector curve built into the simulator (`hil-sim/data/`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum ModelCurve {
    /// YOLOX-nano at 416 px (`hil-sim/data/detector_yolox_nano_416.csv`).
    #[default]
    #[serde(rename = "yolox_nano_416")]
    YoloxNano416,
}

/// Which detector the boxes run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DetectorKind {
    #[default]
    Truth,
    Onnx,
}

/// Camera of a box named in a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraName {
    Rgb,
    Ir,
}

/// Something that goes wrong at a given simulated time.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum FaultSpec {
    /// The link carries nothing for `duration_s` (both directions; TCP is torn down).
    Disconnect {
        #[serde(rename = "box")]
        box_id: u16,
        at_s: f64,
        duration_s: f64,
    },
    /// `count` random bytes of the box → host stream are flipped starting at `at_s`.
    Corrupt {
        #[serde(rename = "box")]
        box_id: u16,
        at_s: f64,
        count: u32,
    },
    /// For `duration_s`, every byte box → host is flipped with probability `rate` (a burst
    /// of line noise on a serial cable or a bad radio).
    ByteErrors {
        #[serde(rename = "box")]
        box_id: u16,
        at_s: f64,
        duration_s: f64,
        rate: f64,
    },
    /// TCP: the connection open at `at_s` goes half-open — bytes vanish both ways, no FIN or
    /// RST ever arrives (a peer that lost power, a NAT that forgot the flow). New
    /// connections work.
    HalfOpen {
        #[serde(rename = "box")]
        box_id: u16,
        at_s: f64,
    },
    /// Serial: the host's end of the line restarts (its session state is gone) and opens the
    /// port again after `down_s`; the box is not touched.
    HostSerialRestart {
        #[serde(rename = "box")]
        box_id: u16,
        at_s: f64,
        down_s: f64,
    },
    /// The host process dies at `at_s` (everything in memory gone) and starts again after
    /// `down_s` on the same database. Not tied to a box. By default a clean shutdown (its
    /// last store write made); `crash = true` kills it without that write (kill -9, power).
    HostRestart {
        at_s: f64,
        down_s: f64,
        #[serde(default)]
        crash: bool,
    },
    /// Every chunk is held back `delay_ms` for `duration_s`.
    Delay {
        #[serde(rename = "box")]
        box_id: u16,
        at_s: f64,
        duration_s: f64,
        delay_ms: u64,
    },
    /// The box process stops and starts again after `down_s` (same on-disk buffer).
    Reboot {
        #[serde(rename = "box")]
        box_id: u16,
        at_s: f64,
        down_s: f64,
    },
    /// The box clock jumps by `offset_ms`.
    ClockJump {
        #[serde(rename = "box")]
        box_id: u16,
        at_s: f64,
        offset_ms: i64,
    },
    /// The camera delivers all-black (RGB) or uniform (IR) frames for `duration_s`.
    BlackFrames {
        #[serde(rename = "box")]
        box_id: u16,
        camera: CameraName,
        at_s: f64,
        duration_s: f64,
    },
    /// Sun glare: a saturated blob over part of the RGB image for `duration_s`.
    Glare {
        #[serde(rename = "box")]
        box_id: u16,
        camera: CameraName,
        at_s: f64,
        duration_s: f64,
    },
    /// The camera stops delivering frames for good.
    CameraDead {
        #[serde(rename = "box")]
        box_id: u16,
        camera: CameraName,
        at_s: f64,
    },
}

impl FaultSpec {
    /// Box the fault applies to (0 for a fault of the host).
    pub fn box_id(&self) -> u16 {
        match self {
            FaultSpec::HostRestart { .. } => 0,
            FaultSpec::Disconnect { box_id, .. }
            | FaultSpec::Corrupt { box_id, .. }
            | FaultSpec::ByteErrors { box_id, .. }
            | FaultSpec::HalfOpen { box_id, .. }
            | FaultSpec::HostSerialRestart { box_id, .. }
            | FaultSpec::Delay { box_id, .. }
            | FaultSpec::Reboot { box_id, .. }
            | FaultSpec::ClockJump { box_id, .. }
            | FaultSpec::BlackFrames { box_id, .. }
            | FaultSpec::Glare { box_id, .. }
            | FaultSpec::CameraDead { box_id, .. } => *box_id,
        }
    }

    /// Simulated time the fault starts, seconds.
    pub fn at_s(&self) -> f64 {
        match self {
            FaultSpec::Disconnect { at_s, .. }
            | FaultSpec::Corrupt { at_s, .. }
            | FaultSpec::ByteErrors { at_s, .. }
            | FaultSpec::HalfOpen { at_s, .. }
            | FaultSpec::HostSerialRestart { at_s, .. }
            | FaultSpec::HostRestart { at_s, .. }
            | FaultSpec::Delay { at_s, .. }
            | FaultSpec::Reboot { at_s, .. }
            | FaultSpec::ClockJump { at_s, .. }
            | FaultSpec::BlackFrames { at_s, .. }
            | FaultSpec::Glare { at_s, .. }
            | FaultSpec::CameraDead { at_s, .. } => *at_s,
        }
    }
}

/// Scoring settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoringSpec {
    /// Host snapshots are compared with truth this often, simulated seconds.
    #[serde(default = "default_sample_s")]
    pub sample_period_s: f64,
    /// A track and a true object match when closer than this (horizontal), metres.
    #[serde(default = "default_gate_m")]
    pub match_gate_m: f64,
    /// An object counts for recall once it has been in view this long, seconds.
    #[serde(default = "default_min_in_view")]
    pub min_in_view_s: f64,
    /// Nothing is scored before this time (host start-up, first handshakes), seconds.
    #[serde(default = "default_warmup")]
    pub warmup_s: f64,
}

impl Default for ScoringSpec {
    fn default() -> Self {
        Self {
            sample_period_s: default_sample_s(),
            match_gate_m: default_gate_m(),
            min_in_view_s: default_min_in_view(),
            warmup_s: default_warmup(),
        }
    }
}

fn default_sample_s() -> f64 {
    0.5
}
fn default_gate_m() -> f64 {
    1.0
}
fn default_min_in_view() -> f64 {
    1.0
}
fn default_warmup() -> f64 {
    2.0
}

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    /// Parses and validates scenario text; `path` names it in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ScenarioError> {
        let mut scenario: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        scenario.apply_layout_file(path)?;
        if let Some(d) = scenario.design.as_mut() {
            // Absolute, so the host's generated site file finds the same IFC.
            if let (Some(ifc), Some(dir)) = (d.ifc.as_mut(), path.parent()) {
                if ifc.is_relative() {
                    *ifc = dir.join(&*ifc);
                }
            }
        }
        scenario.validate(path)?;
        Ok(scenario)
    }

    /// `layout = "file"`: every box `1..=count` takes `position_m` and `look_at_m` from the
    /// layout file (other `[[boxes]]` settings, e.g. the link, stay the scenario's).
    fn apply_layout_file(&mut self, path: &Path) -> Result<(), ScenarioError> {
        let bad = |message: String| ScenarioError::Invalid {
            path: path.to_path_buf(),
            field: "cameras.layout_file".into(),
            message,
        };
        if self.cameras.layout != Layout::File {
            return match self.cameras.layout_file {
                Some(_) => Err(bad("set only with layout = \"file\"".into())),
                None => Ok(()),
            };
        }
        let rel = self
            .cameras
            .layout_file
            .clone()
            .ok_or_else(|| bad("layout = \"file\" needs layout_file".into()))?;
        let file = path.parent().map_or(rel.clone(), |d| d.join(&rel));
        let text = std::fs::read_to_string(&file)
            .map_err(|e| bad(format!("reading {}: {e}", file.display())))?;
        let planned: LayoutFile =
            toml::from_str(&text).map_err(|e| bad(format!("{}: {e}", file.display())))?;
        for id in 1..=self.cameras.count as u16 {
            let b = planned
                .boxes
                .iter()
                .find(|b| b.id == id)
                .ok_or_else(|| bad(format!("{} has no box {id}", file.display())))?;
            if b.position_m
                .iter()
                .chain(&b.look_at_m)
                .any(|v| !v.is_finite())
            {
                return Err(bad(format!("box {id}: positions must be finite")));
            }
            let mut spec = self.box_spec(id);
            spec.position_m = Some(b.position_m);
            spec.look_at_m = Some(b.look_at_m);
            self.boxes.retain(|x| x.id != id);
            self.boxes.push(spec);
        }
        self.boxes.sort_by_key(|b| b.id);
        Ok(())
    }

    fn validate(&self, path: &Path) -> Result<(), ScenarioError> {
        let bad = |field: &str, message: String| ScenarioError::Invalid {
            path: path.to_path_buf(),
            field: field.to_string(),
            message,
        };
        if !(self.duration_s > 0.0 && self.duration_s.is_finite()) {
            return Err(bad(
                "duration_s",
                format!("must be > 0, got {}", self.duration_s),
            ));
        }
        if !(self.speed > 0.0 && self.speed.is_finite()) {
            return Err(bad("speed", format!("must be > 0, got {}", self.speed)));
        }
        if self.site.size_m.iter().any(|s| *s <= 0.0) {
            return Err(bad("site.size_m", "both extents must be > 0".into()));
        }
        crate::construction::Construction::of_scenario(self)
            .map_err(|e| bad("build", e.to_string()))?;
        if self.cameras.count == 0 || self.cameras.count > 64 {
            return Err(bad(
                "cameras.count",
                format!("must be 1..=64, got {}", self.cameras.count),
            ));
        }
        for (name, m) in [
            ("cameras.rgb", &self.cameras.rgb),
            ("cameras.ir", &self.cameras.ir),
        ] {
            if m.width < 16 || m.height < 16 {
                return Err(bad(name, "width and height must be ≥ 16".into()));
            }
            if m.fx.is_none() && m.hfov_deg.is_none() {
                return Err(bad(name, "give either `fx` or `hfov_deg`".into()));
            }
        }
        if self.cameras.rgb_fps <= 0.0 || self.cameras.ir_fps <= 0.0 {
            return Err(bad("cameras.rgb_fps", "frame rates must be > 0".into()));
        }
        let c = &self.cameras;
        for (field, v, max) in [
            ("cameras.frame_jitter_ms", c.frame_jitter_ms, 1e3),
            ("cameras.rate_error_ppm", c.rate_error_ppm, 1e5),
            ("cameras.clock_drift_ppm", c.clock_drift_ppm, 1e5),
            (
                "survey.rotation_sigma_deg",
                self.survey.rotation_sigma_deg,
                10.0,
            ),
            (
                "survey.translation_sigma_m",
                self.survey.translation_sigma_m,
                10.0,
            ),
            (
                "survey.ir_rotation_sigma_deg",
                self.survey.ir_rotation_sigma_deg,
                10.0,
            ),
            (
                "survey.ir_translation_sigma_m",
                self.survey.ir_translation_sigma_m,
                10.0,
            ),
        ] {
            if !(0.0..=max).contains(&v) {
                return Err(bad(field, format!("must be within 0..={max}, got {v}")));
            }
        }
        for b in &self.boxes {
            if let Some(d) = b.clock_drift_ppm {
                if !(-1e5..=1e5).contains(&d) {
                    return Err(bad(
                        "boxes.clock_drift_ppm",
                        format!("box {}: must be within ±100000, got {d}", b.id),
                    ));
                }
            }
        }
        for b in &self.boxes {
            if b.id == 0 || b.id as usize > self.cameras.count {
                return Err(bad(
                    "boxes.id",
                    format!("box {} is outside 1..={}", b.id, self.cameras.count),
                ));
            }
        }
        for w in &self.workers {
            if w.waypoints.as_ref().is_some_and(|p| p.is_empty()) {
                return Err(bad(
                    "workers.waypoints",
                    "a route needs at least one point".into(),
                ));
            }
            if w.waypoints.is_some() && w.count != 1 {
                return Err(bad(
                    "workers.count",
                    "a fixed route is for one worker".into(),
                ));
            }
        }
        for m in &self.machines {
            if m.waypoints.as_ref().is_some_and(|p| p.is_empty()) {
                return Err(bad(
                    "machines.waypoints",
                    "a route needs at least one point".into(),
                ));
            }
        }
        let d = &self.detector;
        if !(0.0..=1.0).contains(&d.miss_rate) {
            return Err(bad("detector.miss_rate", "must be within 0..=1".into()));
        }
        if !(0.0..=1.0).contains(&d.class_confusion) {
            return Err(bad(
                "detector.class_confusion",
                "must be within 0..=1".into(),
            ));
        }
        if !(d.false_positives_per_frame >= 0.0 && d.false_positives_per_frame.is_finite()) {
            return Err(bad(
                "detector.false_positives_per_frame",
                "must be a finite number >= 0".into(),
            ));
        }
        if d.box_noise_px.is_some_and(|s| !(s >= 0.0 && s.is_finite())) {
            return Err(bad(
                "detector.box_noise_px",
                "must be a finite number >= 0".into(),
            ));
        }
        if d.input_size_px == 0 {
            return Err(bad("detector.input_size_px", "must be > 0".into()));
        }
        if d.kind == DetectorKind::Onnx && d.model.is_none() {
            return Err(bad(
                "detector.model",
                "kind = \"onnx\" needs a model path".into(),
            ));
        }
        if let Err((field, message)) = self.terrain.check() {
            return Err(bad(&field, message));
        }
        for f in &self.faults {
            if matches!(f, FaultSpec::HostRestart { .. }) {
                continue;
            }
            if f.box_id() == 0 || f.box_id() as usize > self.cameras.count {
                return Err(bad(
                    "faults.box",
                    format!("box {} does not exist", f.box_id()),
                ));
            }
        }
        Ok(())
    }

    /// The settings of box `id` (explicit entry or defaults).
    pub fn box_spec(&self, id: u16) -> BoxSpec {
        self.boxes
            .iter()
            .find(|b| b.id == id)
            .cloned()
            .unwrap_or(BoxSpec {
                id,
                name: None,
                position_m: None,
                look_at_m: None,
                link: LinkKind::Tcp,
                bandwidth_bytes_s: None,
                wrong_key: false,
                clock_offset_ms: 0,
                clock_drift_ppm: None,
            })
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn a_lighting_change_ramps_holds_and_returns() {
        let cloud = LightingSpec {
            at_s: 10.0,
            gain: 0.5,
            ramp_s: 2.0,
            duration_s: Some(4.0),
        };
        let g = |t: f64| LightingSpec::gain_at(std::slice::from_ref(&cloud), t);
        assert_eq!(g(9.9), 1.0);
        assert!((g(11.0) - 0.75).abs() < 1e-9, "half-way down the ramp");
        assert_eq!(g(13.0), 0.5);
        assert!((g(17.0) - 0.75).abs() < 1e-9, "half-way back");
        assert_eq!(g(18.5), 1.0);
        assert_eq!(LightingSpec::gain_at(&[], 12.0), 1.0, "off unless asked");
        let night = LightingSpec {
            at_s: 0.0,
            gain: 0.2,
            ramp_s: 0.0,
            duration_s: None,
        };
        assert!((LightingSpec::gain_at(&[cloud, night], 13.0) - 0.1).abs() < 1e-9);
    }
    use super::*;

    const MINIMAL: &str = r#"
name = "t"
seed = 1
duration_s = 5.0
[site]
size_m = [40.0, 30.0]
[cameras]
count = 4
rgb = { width = 640, height = 360, hfov_deg = 70.0 }
ir = { width = 320, height = 256, hfov_deg = 50.0 }
[[faults]]
kind = "disconnect"
box = 2
at_s = 1.0
duration_s = 2.0
"#;

    #[test]
    fn minimal_scenario_parses_with_defaults() {
        let s = Scenario::from_toml(MINIMAL, Path::new("t.toml")).unwrap();
        assert_eq!(s.cameras.count, 4);
        assert_eq!(s.speed, 1.0);
        assert_eq!(s.faults.len(), 1);
        assert_eq!(s.faults[0].box_id(), 2);
    }

    #[test]
    fn unknown_field_is_an_error_naming_it() {
        let text = MINIMAL.replace("seed = 1", "seed = 1\nsped = 3");
        let err = Scenario::from_toml(&text, Path::new("t.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("sped"), "{err}");
    }

    #[test]
    fn unknown_fault_field_is_an_error() {
        let text = MINIMAL.replace("duration_s = 2.0", "duration_s = 2.0\nlength = 4");
        let err = Scenario::from_toml(&text, Path::new("t.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("length"), "{err}");
    }

    #[test]
    fn fault_on_missing_box_is_invalid() {
        let text = MINIMAL.replace("box = 2", "box = 9");
        let err = Scenario::from_toml(&text, Path::new("t.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("faults.box"), "{err}");
    }

    #[test]
    fn a_layout_file_places_every_box_and_keeps_its_link() {
        let dir = std::env::temp_dir().join(format!("hil-sim-layout-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let boxes: String = (1..=4)
            .map(|i| {
                format!("[[boxes]]\nid = {i}\nposition_m = [{i}.0, 2.0, 7.0]\nlook_at_m = [20.0, 15.0, 0.0]\n")
            })
            .collect();
        std::fs::write(dir.join("planned.toml"), boxes).unwrap();
        let text = MINIMAL.replace(
            "count = 4",
            "count = 4\nlayout = \"file\"\nlayout_file = \"planned.toml\"",
        ) + "[[boxes]]\nid = 3\nlink = \"serial\"\n";
        let s = Scenario::from_toml(&text, &dir.join("s.toml")).unwrap();
        assert_eq!(s.box_spec(3).position_m, Some([3.0, 2.0, 7.0]));
        assert_eq!(s.box_spec(3).link, LinkKind::Serial);
        let rigs = crate::rig::build_rigs(&s);
        assert!((rigs[1].site_from_rgb.translation.vector.x - 2.0).abs() < 1e-12);
        // A file short of a box is an error naming the field.
        std::fs::write(
            dir.join("planned.toml"),
            "[[boxes]]\nid = 1\nposition_m = [1.0, 2.0, 7.0]\nlook_at_m = [20.0, 15.0, 0.0]\n",
        )
        .unwrap();
        let err = Scenario::from_toml(&text, &dir.join("s.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("layout_file") && err.contains("box 2"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn shipped_scenarios_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                Scenario::load(&path).unwrap();
                n += 1;
            }
        }
        assert!(
            n >= 3,
            "expected calm, faults and crowd in {}",
            dir.display()
        );
    }
}
