//! Camera placement for a site (issue 19, S0 Eq. 1–3): where the masts go, how high, and
//! where each box points, so that workers are detected, located by two views at a good
//! intersection angle, and hot equipment is resolved by IR.
//!
//! A plan file ([`config::PlanConfig`]) describes the problem; [`eval::Problem`] scores a
//! layout (S0 Eq. 1 coverage, stereo share, expected recall from the measured detector curve,
//! ground precision of the best view, IR pixels per metre; hard limits from Eq. 2–3 and the keep-out areas); [`opt::optimise`]
//! searches with S0's GA or with simulated annealing + local refinement (the default: ahead
//! on the larger site, level on the smaller, `plan/README.md`); [`output`] writes the
//! `[[boxes]]` layout for hil-sim, the `[[devices]]` part of a site file (a file of its own)
//! and an SVG coverage map. The CLI is `host plan-cameras`.

pub mod config;
pub mod curve;
pub mod eval;
pub mod opt;
pub mod output;
pub mod poly;

use std::path::PathBuf;

pub use config::{Method, PlanConfig};
pub use curve::RecallCurve;
pub use eval::{Mast, Problem, Score};

/// Errors of the planner; each names the file (and field or line) it is about.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: {field}: {message}")]
    Invalid {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{origin}: line {line}: {message}")]
    Curve {
        origin: String,
        line: usize,
        message: String,
    },
    #[error("no feasible layout found in {evaluations} evaluations (is the mast region outside every keep-out area?)")]
    NoFeasibleLayout { evaluations: usize },
}

/// A finished plan.
#[derive(Debug, Clone)]
pub struct Planned {
    pub masts: Vec<Mast>,
    pub outcome: opt::Outcome,
}

/// Optimises `problem` with `method` from `seed` for `evaluations` evaluations.
pub fn plan(
    problem: &Problem,
    method: Method,
    seed: u64,
    evaluations: usize,
) -> Result<Planned, PlanError> {
    let outcome = opt::optimise(problem, method, seed, evaluations);
    match problem.decode(&outcome.genes) {
        Some(masts) if outcome.score.feasible && problem.feasible(&masts) => {
            Ok(Planned { masts, outcome })
        }
        _ => Err(PlanError::NoFeasibleLayout { evaluations }),
    }
}

#[cfg(test)]
mod tests;
