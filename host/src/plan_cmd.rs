//! `host plan-cameras`: where the masts go (issue 19). Reads a plan file (`plan` crate:
//! outline, weighted areas, keep-out buildings, hot equipment, the feasible mast region,
//! heights and angle limits, the camera models and the detector curve), optimises the layout
//! with a seeded GA or simulated annealing, and writes the `[[boxes]]`/`[[devices]]` part of
//! a site plus an SVG coverage map. With `--evaluate` it scores given layouts instead (a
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
    /// Write the planned `[[boxes]]`/`[[devices]]` here (stdout when absent).
    #[arg(long)]
    out: Option<PathBuf>,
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
        "eq1_coverage {:.3}  stereo {:.3}  recall {:.3}  precision {:.3}  ir {}  total {:.4}",
        s.coverage,
        s.stereo,
        s.recall,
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
