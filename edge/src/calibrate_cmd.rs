//! `edge calibrate …`: camera calibration from chessboard photographs (intrinsics, stereo,
//! RGB↔IR registration) and site extrinsics from ground control points. Writes the TOML files
//! the site config reads (`calibration_file = "…"`); `--json` also prints a summary.

use anyhow::{bail, Context, Result};
use geometry::calib::{
    self, DetectOptions, GrayView, Pattern, PlanarView, Registration, RegistrationSizes,
};
use geometry::nalgebra::{Point2, Vector3};
use geometry::{Camera, Distortion, Intrinsics};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Arguments of `edge calibrate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: CalibrateCommand,
}

/// The calibration to run.
#[derive(Debug, clap::Subcommand)]
pub enum CalibrateCommand {
    /// Intrinsics (K + k1 k2 p1 p2 k3) from chessboard photographs of one camera.
    Intrinsics(IntrinsicsArgs),
    /// Extrinsics (R, T) between two calibrated cameras of one box from simultaneous views.
    Stereo(StereoArgs),
    /// RGB↔IR registration (S1 §2.3 scale/offset + homography) from simultaneous views.
    Register(RegisterArgs),
    /// Site extrinsics of a calibrated camera from surveyed ground control points (PnP).
    Extrinsics(ExtrinsicsArgs),
}

/// Board options shared by the image-based subcommands.
#[derive(Debug, clap::Args)]
pub struct BoardArgs {
    /// Inner corners as <cols>x<rows> (OpenCV's patternSize), e.g. 9x6.
    #[arg(long, default_value = "9x6")]
    pub pattern: String,
    /// Square size in board units (the unit of translations; metres in production).
    #[arg(long, default_value_t = 1.0)]
    pub square: f64,
    /// cornerSubPix half-window in px (OpenCV winSize; 11 = OpenCV's samples, 5 is sharper).
    #[arg(long, default_value_t = 11)]
    pub subpix_window: usize,
}

/// `edge calibrate intrinsics`.
#[derive(Debug, clap::Args)]
pub struct IntrinsicsArgs {
    #[command(flatten)]
    pub board: BoardArgs,
    /// Output TOML file (`[intrinsics]` + `[quality]`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// Chessboard photographs (8-bit, any format the `image` crate reads).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
}

/// `edge calibrate stereo`.
#[derive(Debug, clap::Args)]
pub struct StereoArgs {
    #[command(flatten)]
    pub board: BoardArgs,
    /// Intrinsics TOML of camera 1 (written by `edge calibrate intrinsics`).
    #[arg(long)]
    pub cam1: PathBuf,
    /// Intrinsics TOML of camera 2.
    #[arg(long)]
    pub cam2: PathBuf,
    /// Camera 1 photographs, in the same order as `--right`.
    #[arg(long, num_args = 1..)]
    pub left: Vec<PathBuf>,
    /// Camera 2 photographs taken at the same instants.
    #[arg(long, num_args = 1..)]
    pub right: Vec<PathBuf>,
    /// Instead of photographs: a JSON corner file (see `CornerFile`), `first` = camera 1.
    #[arg(long, conflicts_with_all = ["left", "right"])]
    pub corners: Option<PathBuf>,
    /// Output TOML file (`[stereo]`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `edge calibrate register`.
#[derive(Debug, clap::Args)]
pub struct RegisterArgs {
    #[command(flatten)]
    pub board: BoardArgs,
    /// RGB photographs (undistorted, as the edge fuses undistorted frames).
    #[arg(long, num_args = 1..)]
    pub rgb: Vec<PathBuf>,
    /// IR photographs of the same instants (board visible in IR, e.g. heated).
    #[arg(long, num_args = 1..)]
    pub ir: Vec<PathBuf>,
    /// Instead of photographs: a JSON corner file, `first` = RGB, `second` = IR.
    #[arg(long, conflicts_with_all = ["rgb", "ir"])]
    pub corners: Option<PathBuf>,
    /// Output TOML file (`[registration]` + `[quality]`), read by `Registration::load`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `edge calibrate extrinsics`.
#[derive(Debug, clap::Args)]
pub struct ExtrinsicsArgs {
    /// Intrinsics TOML of the camera.
    #[arg(long)]
    pub camera: PathBuf,
    /// Ground control points CSV, header `x_m,y_m,z_m,u_px,v_px` (site ENU metres, pixels).
    #[arg(long)]
    pub gcp: PathBuf,
    /// Output TOML file (`[extrinsics]`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The `[intrinsics]` table, exactly what the site config reads.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsTable {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl IntrinsicsTable {
    fn from_camera(c: &Camera) -> Self {
        let d = c.dist;
        Self {
            width: c.width,
            height: c.height,
            fx: c.k.fx,
            fy: c.k.fy,
            cx: c.k.cx,
            cy: c.k.cy,
            k1: d.k1,
            k2: d.k2,
            p1: d.p1,
            p2: d.p2,
            k3: d.k3,
        }
    }

    /// The camera this table describes.
    pub fn camera(&self) -> Camera {
        Camera {
            width: self.width,
            height: self.height,
            k: Intrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            },
            dist: Distortion {
                k1: self.k1,
                k2: self.k2,
                p1: self.p1,
                p2: self.p2,
                k3: self.k3,
            },
        }
    }
}

/// An image left out of a calibration, with the reason.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Rejected {
    pub image: String,
    pub reason: String,
}

/// `[quality]` of an intrinsics file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IntrinsicsQuality {
    pub rms_px: f64,
    pub per_view_rms_px: Vec<f64>,
    pub images_used: Vec<String>,
    pub images_rejected: Vec<Rejected>,
}

/// Whole intrinsics file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IntrinsicsFile {
    pub intrinsics: IntrinsicsTable,
    pub quality: Option<IntrinsicsQuality>,
}

/// Reads a camera from a file with an `[intrinsics]` table.
pub fn load_camera(path: &Path) -> Result<Camera> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let file: IntrinsicsFile = toml::from_str(&text)
        .with_context(|| format!("{} has no valid [intrinsics] table", path.display()))?;
    Ok(file.intrinsics.camera())
}

/// JSON corner sets for `stereo` / `register` without photographs (e.g. synthetic boards).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CornerFile {
    /// `<cols>x<rows>`.
    pub pattern: String,
    /// Camera 1 (stereo) or RGB (register).
    pub first: CornerSet,
    /// Camera 2 (stereo) or IR (register).
    pub second: CornerSet,
}

/// One camera's corners: image size and per view the pattern's corners in OpenCV order.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CornerSet {
    pub width: u32,
    pub height: u32,
    pub views: Vec<Vec<[f64; 2]>>,
}

/// Runs `edge calibrate …`.
pub fn run(args: Args) -> Result<()> {
    match args.command {
        CalibrateCommand::Intrinsics(a) => run_intrinsics(a),
        CalibrateCommand::Stereo(a) => run_stereo(a),
        CalibrateCommand::Register(a) => run_register(a),
        CalibrateCommand::Extrinsics(a) => run_extrinsics(a),
    }
}

/// One image's detection outcome.
struct Detection {
    name: String,
    size: (u32, u32),
    result: Result<Vec<Point2<f64>>, String>,
}

fn detect_one(path: &Path, pattern: Pattern, options: &DetectOptions) -> Detection {
    let name = path.display().to_string();
    let img = match image::open(path) {
        Ok(i) => i.to_luma8(),
        Err(e) => {
            return Detection {
                name,
                size: (0, 0),
                result: Err(format!("cannot read image: {e}")),
            }
        }
    };
    let size = (img.width(), img.height());
    let (w, h) = (img.width() as usize, img.height() as usize);
    let pixels = img.into_raw();
    let result = GrayView::new(w, h, &pixels)
        .and_then(|v| calib::detect_chessboard(&v, pattern, options))
        .map(|c| c.points)
        .map_err(|e| e.to_string());
    Detection { name, size, result }
}

/// Detects boards in all images on two threads, keeping the input order.
fn detect_all(paths: &[PathBuf], pattern: Pattern, options: &DetectOptions) -> Vec<Detection> {
    let half = paths.len().div_ceil(2).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = paths
            .chunks(half)
            .map(|chunk| {
                s.spawn(move || {
                    chunk
                        .iter()
                        .map(|p| detect_one(p, pattern, options))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        let mut out = Vec::with_capacity(paths.len());
        for (h, chunk) in handles.into_iter().zip(paths.chunks(half)) {
            match h.join() {
                Ok(v) => out.extend(v),
                Err(_) => out.extend(chunk.iter().map(|p| Detection {
                    name: p.display().to_string(),
                    size: (0, 0),
                    result: Err("detector panicked".into()),
                })),
            }
        }
        out
    })
}

fn board_options(board: &BoardArgs) -> Result<(Pattern, DetectOptions)> {
    let pattern = Pattern::parse(&board.pattern).context("--pattern")?;
    if board.square.is_nan() || board.square <= 0.0 {
        bail!("--square must be positive, got {}", board.square);
    }
    Ok((
        pattern,
        DetectOptions {
            subpix_half_window: board.subpix_window.max(1),
            ..Default::default()
        },
    ))
}

fn write_out(out: &Option<PathBuf>, text: &str) -> Result<()> {
    if let Some(path) = out {
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn run_intrinsics(a: IntrinsicsArgs) -> Result<()> {
    let (pattern, options) = board_options(&a.board)?;
    let detections = detect_all(&a.images, pattern, &options);
    let mut views = Vec::new();
    let mut used = Vec::new();
    let mut rejected = Vec::new();
    let mut size = None;
    for d in detections {
        match d.result {
            Ok(points) => {
                let s = *size.get_or_insert(d.size);
                if s != d.size {
                    rejected.push(Rejected {
                        image: d.name,
                        reason: format!(
                            "size {}x{} differs from {}x{}",
                            d.size.0, d.size.1, s.0, s.1
                        ),
                    });
                    continue;
                }
                views.push(PlanarView {
                    object: pattern.object_points(a.board.square),
                    image: points,
                });
                used.push(d.name);
            }
            Err(reason) => rejected.push(Rejected {
                image: d.name,
                reason,
            }),
        }
    }
    for r in &rejected {
        eprintln!("rejected {}: {}", r.image, r.reason);
    }
    let Some((width, height)) = size else {
        bail!("no chessboard found in any of {} images", a.images.len())
    };
    let cal = calib::calibrate_intrinsics(&views, width, height)
        .with_context(|| format!("calibrating from {} images", views.len()))?;
    let table = IntrinsicsTable::from_camera(&cal.camera);
    let quality = IntrinsicsQuality {
        rms_px: cal.rms_px,
        per_view_rms_px: cal.per_view_rms_px.clone(),
        images_used: used.clone(),
        images_rejected: rejected.clone(),
    };
    let file = IntrinsicsFile {
        intrinsics: table.clone(),
        quality: Some(quality),
    };
    write_out(
        &a.out,
        &toml::to_string(&file).context("serialising intrinsics")?,
    )?;
    if a.json {
        let j = serde_json::json!({
            "rms_px": cal.rms_px, "fx": table.fx, "fy": table.fy, "cx": table.cx, "cy": table.cy,
            "k1": table.k1, "k2": table.k2, "p1": table.p1, "p2": table.p2, "k3": table.k3,
            "width": width, "height": height,
            "images_used": used.len(), "images_rejected": rejected.len(),
            "used": used, "rejected": rejected, "per_view_rms_px": cal.per_view_rms_px,
        });
        println!("{j}");
    }
    Ok(())
}

/// Corner views of two cameras, from photographs (pairs where both boards are found) or JSON.
struct PairedViews {
    first: Vec<Vec<Point2<f64>>>,
    second: Vec<Vec<Point2<f64>>>,
    first_size: (u32, u32),
    second_size: (u32, u32),
    rejected: Vec<Rejected>,
    pattern: Pattern,
}

fn paired_views(
    board: &BoardArgs,
    corners: &Option<PathBuf>,
    first: &[PathBuf],
    second: &[PathBuf],
) -> Result<PairedViews> {
    let (pattern, options) = board_options(board)?;
    if let Some(path) = corners {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let file: CornerFile = serde_json::from_str(&text)
            .with_context(|| format!("parsing corner file {}", path.display()))?;
        let pattern = Pattern::parse(&file.pattern).context("corner file pattern")?;
        let to_pts = |set: &CornerSet| -> Result<Vec<Vec<Point2<f64>>>> {
            set.views
                .iter()
                .map(|v| {
                    if v.len() != pattern.count() {
                        bail!(
                            "a view has {} corners, pattern {} needs {}",
                            v.len(),
                            file.pattern,
                            pattern.count()
                        );
                    }
                    Ok(v.iter().map(|p| Point2::new(p[0], p[1])).collect())
                })
                .collect()
        };
        return Ok(PairedViews {
            first: to_pts(&file.first)?,
            second: to_pts(&file.second)?,
            first_size: (file.first.width, file.first.height),
            second_size: (file.second.width, file.second.height),
            rejected: Vec::new(),
            pattern,
        });
    }
    if first.len() != second.len() || first.is_empty() {
        bail!(
            "need the same non-zero number of images for both cameras (got {} and {})",
            first.len(),
            second.len()
        );
    }
    let d1 = detect_all(first, pattern, &options);
    let d2 = detect_all(second, pattern, &options);
    let mut out = PairedViews {
        first: vec![],
        second: vec![],
        first_size: (0, 0),
        second_size: (0, 0),
        rejected: vec![],
        pattern,
    };
    for (a, b) in d1.into_iter().zip(d2) {
        match (a.result, b.result) {
            (Ok(p), Ok(q)) => {
                out.first_size = a.size;
                out.second_size = b.size;
                out.first.push(p);
                out.second.push(q);
            }
            (ra, rb) => {
                let reason = [
                    ra.err().map(|e| format!("{}: {e}", a.name)),
                    rb.err().map(|e| format!("{}: {e}", b.name)),
                ]
                .into_iter()
                .flatten()
                .collect::<Vec<_>>()
                .join("; ");
                eprintln!("rejected pair {} / {}: {reason}", a.name, b.name);
                out.rejected.push(Rejected {
                    image: format!("{} + {}", a.name, b.name),
                    reason,
                });
            }
        }
    }
    if out.first.is_empty() {
        bail!("no image pair shows the board in both cameras");
    }
    Ok(out)
}

/// `[stereo]` table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StereoTable {
    /// OpenCV R as a Rodrigues vector (camera 2 from camera 1).
    pub rvec: [f64; 3],
    /// OpenCV R, row-major.
    pub rotation: [[f64; 3]; 3],
    /// OpenCV T in board units (`X2 = R X1 + T`).
    pub translation: [f64; 3],
    pub rms_px: f64,
    pub rms_cam1_px: f64,
    pub rms_cam2_px: f64,
    pub per_view_rms_px: Vec<f64>,
    pub pairs_used: usize,
    pub pairs_rejected: Vec<Rejected>,
}

fn run_stereo(a: StereoArgs) -> Result<()> {
    let cam1 = load_camera(&a.cam1)?;
    let cam2 = load_camera(&a.cam2)?;
    let pv = paired_views(&a.board, &a.corners, &a.left, &a.right)?;
    let object = pv.pattern.object_points(a.board.square);
    let to_views = |v: &[Vec<Point2<f64>>]| {
        v.iter()
            .map(|img| PlanarView {
                object: object.clone(),
                image: img.clone(),
            })
            .collect::<Vec<_>>()
    };
    let s = calib::calibrate_stereo(&cam1, &cam2, &to_views(&pv.first), &to_views(&pv.second))
        .context("stereo calibration")?;
    let (rvec, t) = calib::rvec_tvec_from_iso(&s.cam2_from_cam1);
    let r = s.cam2_from_cam1.rotation.to_rotation_matrix();
    let m = r.matrix();
    let table = StereoTable {
        rvec: [rvec.x, rvec.y, rvec.z],
        rotation: [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ],
        translation: [t.x, t.y, t.z],
        rms_px: s.rms_px,
        rms_cam1_px: s.rms_cam1_px,
        rms_cam2_px: s.rms_cam2_px,
        per_view_rms_px: s.per_view_rms_px.clone(),
        pairs_used: pv.first.len(),
        pairs_rejected: pv.rejected,
    };
    #[derive(Serialize)]
    struct File<'a> {
        stereo: &'a StereoTable,
    }
    write_out(
        &a.out,
        &toml::to_string(&File { stereo: &table }).context("serialising stereo")?,
    )?;
    if a.json {
        println!("{}", serde_json::to_string(&table).context("json")?);
    }
    Ok(())
}

fn run_register(a: RegisterArgs) -> Result<()> {
    let pv = paired_views(&a.board, &a.corners, &a.rgb, &a.ir)?;
    let sizes = RegistrationSizes {
        rgb_width: pv.first_size.0,
        rgb_height: pv.first_size.1,
        ir_width: pv.second_size.0,
        ir_height: pv.second_size.1,
    };
    let cal = calib::calibrate_registration(&pv.first, &pv.second, pv.pattern, sizes)
        .context("registration")?;
    let max = |v: &[f64]| v.iter().cloned().fold(0.0, f64::max);
    let quality = serde_json::json!({
        "max_homography_px": max(&cal.residuals_homography_px),
        "max_scale_offset_px": max(&cal.residuals_scale_offset_px),
        "pairs_used": pv.first.len(),
        "pairs_rejected": pv.rejected,
    });
    #[derive(Serialize)]
    struct Quality {
        max_homography_px: f64,
        max_scale_offset_px: f64,
        pairs_used: usize,
        pairs_rejected: Vec<Rejected>,
    }
    let q = Quality {
        max_homography_px: max(&cal.residuals_homography_px),
        max_scale_offset_px: max(&cal.residuals_scale_offset_px),
        pairs_used: pv.first.len(),
        pairs_rejected: pv.rejected.clone(),
    };
    #[derive(Serialize)]
    struct QFile<'a> {
        quality: &'a Quality,
    }
    let text = format!(
        "{}\n{}",
        cal.registration.to_toml_string(),
        toml::to_string(&QFile { quality: &q }).context("serialising quality")?
    );
    write_out(&a.out, &text)?;
    if let Some(path) = &a.out {
        // What we wrote must load back through the API the edge uses.
        Registration::load(path).with_context(|| format!("re-reading {}", path.display()))?;
    }
    if a.json {
        let mut j = serde_json::to_value(&cal.registration).context("json")?;
        if let (Some(obj), Some(qo)) = (j.as_object_mut(), quality.as_object()) {
            obj.extend(qo.clone());
        }
        println!("{j}");
    }
    Ok(())
}

/// `[extrinsics]` table: the camera's pose in the site frame.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExtrinsicsTable {
    /// Camera position in the site frame, metres.
    pub site_from_camera_translation_m: [f64; 3],
    /// Rotation site ← camera as a Rodrigues vector.
    pub site_from_camera_rvec: [f64; 3],
    /// Rotation site ← camera, row-major.
    pub site_from_camera_rotation: [[f64; 3]; 3],
    pub rms_px: f64,
    pub residuals_px: Vec<f64>,
}

fn run_extrinsics(a: ExtrinsicsArgs) -> Result<()> {
    let camera = load_camera(&a.camera)?;
    let text =
        std::fs::read_to_string(&a.gcp).with_context(|| format!("reading {}", a.gcp.display()))?;
    let mut world = Vec::new();
    let mut pixels = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with('x') {
            continue;
        }
        let v: Vec<f64> = line
            .split(',')
            .map(|s| s.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("{} line {}: expected 5 numbers", a.gcp.display(), n + 1))?;
        if v.len() != 5 {
            bail!(
                "{} line {}: expected x_m,y_m,z_m,u_px,v_px",
                a.gcp.display(),
                n + 1
            );
        }
        world.push(Vector3::new(v[0], v[1], v[2]));
        pixels.push(Point2::new(v[3], v[4]));
    }
    let sol = calib::solve_pnp(&camera, &world, &pixels).context("PnP")?;
    let t = sol.site_from_camera.translation.vector;
    let r = sol.site_from_camera.rotation.scaled_axis();
    let m = sol
        .site_from_camera
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let table = ExtrinsicsTable {
        site_from_camera_translation_m: [t.x, t.y, t.z],
        site_from_camera_rvec: [r.x, r.y, r.z],
        site_from_camera_rotation: [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ],
        rms_px: sol.rms_px,
        residuals_px: sol.residuals_px,
    };
    #[derive(Serialize)]
    struct File<'a> {
        extrinsics: &'a ExtrinsicsTable,
    }
    write_out(
        &a.out,
        &toml::to_string(&File { extrinsics: &table }).context("serialising extrinsics")?,
    )?;
    if a.json {
        println!("{}", serde_json::to_string(&table).context("json")?);
    }
    Ok(())
}
