//! `host plan-cameras`: where the masts go (issue 19). Reads a plan file (`plan` crate:
//! outline, weighted areas, keep-out buildings, hot equipment, the feasible mast region,
//! heights and angle limits, the camera models and the detector curve), optimises the layout
//! with a seeded GA or simulated annealing, and writes the `[[boxes]]` layout (hil-sim's
//! `layout = "file"`), the `[[devices]]` part of a site file (loadable by the `site` crate:
//! tested below) and an SVG coverage map. With `--evaluate` it scores given layouts instead (a
//! site file's `[[devices]]`, e.g. `hil-sim run --site-out`, or a planned file's `[[boxes]]`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;

use plan::{Method, PlanConfig, Problem, RecallCurve};

/// `host plan-cameras` arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The planning problem (TOML, `plan/README.md`).
    #[arg(long)]
    plan: PathBuf,
    /// Write the planned `[[boxes]]` (hil-sim's `layout_file`) here (stdout when absent).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the planned `[[devices]]` (a site file's part: link, calibrations, poses) here.
    #[arg(long)]
    devices_out: Option<PathBuf>,
    /// Write the SVG coverage map here.
    #[arg(long)]
    map: Option<PathBuf>,
    /// Optimiser (`ga` or `sa`; default: the plan file's, else `sa`).
    #[arg(long)]
    method: Option<Method>,
    /// Seed (default: the plan file's).
    #[arg(long)]
    seed: Option<u64>,
    /// Objective evaluations (default: the plan file's).
    #[arg(long)]
    evaluations: Option<usize>,
    /// Score these layout files instead of planning (one line each; `--map` draws the first).
    #[arg(long, num_args = 1..)]
    evaluate: Vec<PathBuf>,
}

fn profile() -> &'static str {
    if cfg!(debug_assertions) {
        "dev"
    } else {
        "release"
    }
}

fn score_line(s: &plan::Score) -> String {
    format!(
        "eq1_coverage {:.3}  stereo {:.3}  recall {:.3}  two_views {:.3}  precision {:.3}  ir {}  total {:.4}",
        s.coverage,
        s.stereo,
        s.recall,
        s.two_views,
        s.precision,
        s.ir.map_or("-".to_string(), |v| format!("{v:.3}")),
        s.total
    )
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = PlanConfig::load(&args.plan)?;
    let curve = RecallCurve::load(&cfg.detector.curve)
        .with_context(|| format!("the detector curve of {}", args.plan.display()))?;
    let method = args.method.unwrap_or(cfg.optimiser.method);
    let seed = args.seed.unwrap_or(cfg.optimiser.seed);
    let evaluations = args.evaluations.unwrap_or(cfg.optimiser.evaluations);
    let problem = Problem::new(cfg, curve);
    if !args.evaluate.is_empty() {
        for (i, path) in args.evaluate.iter().enumerate() {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let poses = plan::output::poses_from_layout(&text, &path.display().to_string())?;
            println!(
                "{}  {}",
                path.display(),
                score_line(&problem.score_poses(&poses))
            );
            if let (0, Some(map)) = (i, &args.map) {
                let cells = problem.cell_views(&poses);
                let svg = plan::output::coverage_svg(
                    &problem,
                    &poses,
                    &cells,
                    &format!("{} ({} boxes)", path.display(), poses.len()),
                );
                std::fs::write(map, svg).with_context(|| format!("writing {}", map.display()))?;
            }
        }
        return Ok(());
    }
    let started = Instant::now();
    let planned = plan::plan(&problem, method, seed, evaluations)?;
    let wall = started.elapsed().as_secs_f64();
    let score = planned.outcome.score;
    eprintln!(
        "planned {} boxes in {wall:.1} s ({} profile, {:?}, seed {seed}, {} evaluations, {} ground units): {}",
        planned.masts.len(),
        profile(),
        method,
        planned.outcome.evaluations,
        problem.cells.len(),
        score_line(&score)
    );
    let header = format!(
        "Planned by `host plan-cameras --plan {}` ({method:?}, seed {seed}, {evaluations} evaluations).",
        args.plan.display()
    );
    let text = plan::output::layout_toml(&problem, &planned.masts, &score, &header);
    match &args.out {
        Some(path) => {
            std::fs::write(path, &text).with_context(|| format!("writing {}", path.display()))?
        }
        None => print!("{text}"),
    }
    if let Some(path) = &args.devices_out {
        let devices = plan::output::devices_toml(&problem, &planned.masts, &score, &header);
        std::fs::write(path, devices).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(map) = &args.map {
        let poses: Vec<_> = planned
            .masts
            .iter()
            .map(plan::Mast::site_from_rgb)
            .collect();
        let cells = problem.cell_views(&poses);
        let title = format!(
            "Planned layout, {} boxes: Eq. 1 coverage {:.2}, >= 2 views at >= 30 deg {:.2}, expected recall {:.2}",
            poses.len(),
            score.coverage,
            score.stereo,
            score.recall
        );
        let svg = plan::output::coverage_svg(&problem, &poses, &cells, &title);
        std::fs::write(map, svg).with_context(|| format!("writing {}", map.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use geometry::nalgebra::Vector3;
    use plan::{Method, PlanConfig, Problem, RecallCurve};

    /// A 20 × 10 m site, two masts on the south fence, distorted cameras, a serial link.
    fn problem() -> Problem {
        let text = r#"
[site]
outline_m = [[0, 0], [20, 0], [20, 10], [0, 10]]
[masts]
count = 2
region_m = [[[0, -2], [20, -2], [20, 0], [0, 0]]]
height_m = [6.0, 6.0]
tilt_deg = [10.0, 40.0]
[cameras]
rgb = { width = 640, height = 360, hfov_deg = 80.0, distortion = [-0.12, 0.04, 0.0005, -0.0003, 0.0] }
ir = { width = 160, height = 120, hfov_deg = 56.0, distortion = [-0.25, 0.08, 0.0, 0.0, 0.0] }
[detector]
curve = "c.csv"
model_px_per_image_px = 1.0
tiling = { cols = 2, rows = 1, overlap = 0.25, full_frame = false }
[output]
link = { serial = "/dev/ttyUSB0", baud = 57600 }
name_prefix = "mast-"
"#;
        let cfg = PlanConfig::from_toml(text, Path::new("p.toml")).unwrap();
        let curve =
            RecallCurve::parse("height_lo,height_hi,recall\n0,10000,1.0\n", "flat").unwrap();
        Problem::new(cfg, curve)
    }

    #[test]
    fn the_written_devices_load_as_a_site_file_with_the_planned_poses() {
        let p = problem();
        let planned = plan::plan(&p, Method::Sa, 3, 200).unwrap();
        let score = planned.outcome.score;
        let devices = plan::output::devices_toml(&p, &planned.masts, &score, "test");
        let text = format!(
            "[site]\nid = \"plan-test\"\norigin_lat_deg = 52.0\norigin_lon_deg = 4.0\n\n{devices}"
        );
        let site = site::SiteConfig::from_str(&text, "planned-site.toml")
            .unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(site.devices.len(), 2);
        for (k, (d, m)) in site.devices.iter().zip(&planned.masts).enumerate() {
            assert_eq!(d.id, (k + 1) as protocol::DeviceId);
            assert_eq!(d.name, format!("mast-{}", k + 1));
            assert_eq!(
                d.link,
                site::devices::LinkConfig::Serial {
                    path: "/dev/ttyUSB0".into(),
                    baud: 57600
                }
            );
            // The raw calibration (with its distortion), not the detector's undistorted one.
            assert_eq!(d.rgb.camera.dist, p.rgb.dist);
            assert!((d.rgb.camera.k.fx - p.rgb.k.fx).abs() < 1e-3);
            assert!(
                p.rgb_seen.k.fx < p.rgb.k.fx,
                "alpha 0 of a barrel lens: a wider field"
            );
            // The planned pose, to the 3 decimals written.
            let want = m.site_from_rgb();
            let got = d.site_from_rgb().unwrap();
            assert!((got.translation.vector - want.translation.vector).norm() < 2e-3);
            let (a, b) = (got.rotation * Vector3::z(), want.rotation * Vector3::z());
            assert!(a.angle(&b) < 1e-4, "optical axis {a:?} vs {b:?}");
            assert!(
                (m.position_m[2] - 6.0).abs() < 1e-9,
                "mast height fixed at 6 m"
            );
            // The tiling the plan's detector scale assumed, not the default single pass.
            let t = d.edge.tiling.expect("the plan's tiling is written");
            assert_eq!(
                (t.cols, t.rows, t.overlap, t.full_frame),
                (2, 1, 0.25, false)
            );
        }
        // The hil-sim layout is a file of its own: boxes only, and it reads back.
        let layout = plan::output::layout_toml(&p, &planned.masts, &score, "test");
        assert!(!layout.contains("[[devices]]") && layout.contains("[[boxes]]"));
        let poses = plan::output::poses_from_layout(&layout, "layout").unwrap();
        let poses_dev = plan::output::poses_from_layout(&devices, "devices").unwrap();
        for (a, b) in poses.iter().zip(&poses_dev) {
            assert!((a.translation.vector - b.translation.vector).norm() < 2e-3);
        }
    }

    #[test]
    fn the_committed_planned_devices_load_as_site_files() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../plan/sites");
        for (name, n) in [("calm", 4), ("yard60", 6)] {
            let path = dir.join(format!("{name}-planned-devices.toml"));
            let devices = std::fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let text = format!(
                "[site]\nid = \"sim-{name}\"\norigin_lat_deg = 52.0\norigin_lon_deg = 4.0\n{devices}"
            );
            let site = site::SiteConfig::from_str(&text, &path).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(site.devices.len(), n, "{}", path.display());
            for d in &site.devices {
                assert_eq!(
                    d.edge.tiling.map(|t| (t.cols, t.rows)),
                    Some((3, 2)),
                    "{}: the scenario's 3 x 2 tiles",
                    path.display()
                );
            }
        }
    }
}
