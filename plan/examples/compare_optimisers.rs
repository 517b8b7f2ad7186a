//! Compares the optimisers on the same problems: best objective after a share of the budget,
//! the final Eq. 1 coverage and wall time, over a few seeds. Usage:
//! `cargo run -p plan --release --example compare_optimisers -- plan/sites/calm.toml plan/sites/yard60.toml`
//! (options: `--seeds 1,2,3`, `--evaluations 6000`).

use std::path::PathBuf;
use std::time::Instant;

use plan::{Method, PlanConfig, Problem, RecallCurve};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut files = Vec::new();
    let mut seeds = vec![1u64, 2, 3];
    let mut evaluations = 6000usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seeds" => {
                seeds = args
                    .next()
                    .ok_or("--seeds needs a list")?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?
            }
            "--evaluations" => evaluations = args.next().ok_or("--evaluations needs n")?.parse()?,
            f => files.push(PathBuf::from(f)),
        }
    }
    if files.is_empty() {
        return Err("give plan files (e.g. plan/sites/calm.toml)".into());
    }
    let marks = [
        evaluations / 10,
        evaluations / 4,
        evaluations / 2,
        evaluations,
    ];
    println!(
        "| plan | method | seed | best @{} | @{} | @{} | @{} | Eq. 1 | stereo | recall | wall s |",
        marks[0], marks[1], marks[2], marks[3]
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for file in &files {
        let cfg = PlanConfig::load(file)?;
        let curve = RecallCurve::load(&cfg.detector.curve)?;
        let problem = Problem::new(cfg, curve);
        for method in [Method::Ga, Method::Sa] {
            let mut sum = [0.0; 4];
            let mut wall_sum = 0.0;
            for &seed in &seeds {
                let t = Instant::now();
                let p = plan::plan(&problem, method, seed, evaluations)?;
                let wall = t.elapsed().as_secs_f64();
                wall_sum += wall;
                let b: Vec<f64> = marks.iter().map(|&m| p.outcome.best_at(m)).collect();
                for (s, v) in sum.iter_mut().zip(&b) {
                    *s += v;
                }
                let s = p.outcome.score;
                println!(
                    "| {} | {method:?} | {seed} | {:.4} | {:.4} | {:.4} | {:.4} | {:.3} | {:.3} | {:.3} | {wall:.1} |",
                    file.display(), b[0], b[1], b[2], b[3], s.coverage, s.stereo, s.recall
                );
            }
            let n = seeds.len() as f64;
            println!(
                "| {} | {method:?} | mean | {:.4} | {:.4} | {:.4} | {:.4} | | | | {:.1} |",
                file.display(),
                sum[0] / n,
                sum[1] / n,
                sum[2] / n,
                sum[3] / n,
                wall_sum / n
            );
        }
    }
    Ok(())
}
