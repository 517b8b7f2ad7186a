//! The two global optimisers over genes in `[0, 1]`, both seeded (same seed, same layout)
//! and both spending exactly the same number of objective evaluations:
//!
//! - [`Method::Ga`]: S0's genetic algorithm — a population of random layouts, tournament
//!   selection (3), crossover that takes each mast's whole block of genes from either parent
//!   and then blends the genes (BLX-0.25), Gaussian mutation, two elites kept per generation;
//! - [`Method::Sa`]: simulated annealing (one mast perturbed per step, step size shrinking
//!   with the temperature, Metropolis acceptance, geometric cooling) from the best of a few
//!   random layouts, then a coordinate-wise pattern search (±step per gene, step halved when
//!   a pass finds nothing) with the last 20 % of the budget.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::Method;
use crate::eval::{Problem, Score, GENES_PER_MAST};

/// What an optimiser found.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub genes: Vec<f64>,
    pub score: Score,
    /// `(evaluations so far, best total so far)` at each improvement.
    pub history: Vec<(usize, f64)>,
    pub evaluations: usize,
}

impl Outcome {
    /// Best total after `evals` evaluations (−1 before the first feasible one).
    pub fn best_at(&self, evals: usize) -> f64 {
        self.history
            .iter()
            .take_while(|(e, _)| *e <= evals)
            .last()
            .map_or(-1.0, |(_, b)| *b)
    }
}

/// Counts evaluations and keeps the best.
struct Tracker<'a> {
    problem: &'a Problem,
    budget: usize,
    evals: usize,
    best: Option<(Vec<f64>, Score)>,
    history: Vec<(usize, f64)>,
}

impl<'a> Tracker<'a> {
    fn new(problem: &'a Problem, budget: usize) -> Self {
        Self {
            problem,
            budget,
            evals: 0,
            best: None,
            history: Vec::new(),
        }
    }

    fn left(&self) -> usize {
        self.budget - self.evals
    }

    fn eval(&mut self, genes: &[f64]) -> f64 {
        self.evals += 1;
        let s = self.problem.score_genes(genes);
        if self.best.as_ref().is_none_or(|(_, b)| s.total > b.total) {
            self.best = Some((genes.to_vec(), s));
            self.history.push((self.evals, s.total));
        }
        s.total
    }

    fn finish(self) -> Outcome {
        let (genes, score) = self.best.unwrap_or_default();
        Outcome {
            genes,
            score,
            history: self.history,
            evaluations: self.evals,
        }
    }
}

fn random_genes(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.random::<f64>()).collect()
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * (1.0 - u1).ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Runs `method` with `evaluations` objective evaluations from `seed`.
pub fn optimise(problem: &Problem, method: Method, seed: u64, evaluations: usize) -> Outcome {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut t = Tracker::new(problem, evaluations.max(2));
    match method {
        Method::Ga => ga(&mut t, &mut rng),
        Method::Sa => sa(&mut t, &mut rng),
    }
    t.finish()
}

fn ga(t: &mut Tracker, rng: &mut ChaCha8Rng) {
    let n = t.problem.genes();
    let pop_size = (t.budget / 40).clamp(8, 60);
    let elites = 2.min(pop_size - 1);
    let p_mut = 2.0 / n as f64;
    let mut pop: Vec<(Vec<f64>, f64)> = Vec::with_capacity(pop_size);
    while pop.len() < pop_size && t.left() > 0 {
        let g = random_genes(rng, n);
        let f = t.eval(&g);
        pop.push((g, f));
    }
    while t.left() > 0 {
        pop.sort_by(|a, b| b.1.total_cmp(&a.1));
        let mut next: Vec<(Vec<f64>, f64)> = pop[..elites].to_vec();
        let pick = |rng: &mut ChaCha8Rng, pop: &[(Vec<f64>, f64)]| -> usize {
            (0..3)
                .map(|_| rng.random_range(0..pop.len()))
                .max_by(|&a, &b| pop[a].1.total_cmp(&pop[b].1))
                .unwrap_or(0)
        };
        while next.len() < pop_size && t.left() > 0 {
            let a = &pop[pick(rng, &pop)].0;
            let b = &pop[pick(rng, &pop)].0;
            let mut child = Vec::with_capacity(n);
            for (ma, mb) in a
                .chunks_exact(GENES_PER_MAST)
                .zip(b.chunks_exact(GENES_PER_MAST))
            {
                let (p, q) = if rng.random::<bool>() {
                    (ma, mb)
                } else {
                    (mb, ma)
                };
                for (x, y) in p.iter().zip(q) {
                    let v = if rng.random::<f64>() < 0.3 {
                        let u = -0.25 + 1.5 * rng.random::<f64>();
                        x + u * (y - x)
                    } else {
                        *x
                    };
                    child.push(v);
                }
            }
            for g in child.iter_mut() {
                if rng.random::<f64>() < p_mut {
                    *g += 0.1 * gauss(rng);
                }
                *g = g.clamp(0.0, 1.0);
            }
            let f = t.eval(&child);
            next.push((child, f));
        }
        pop = next;
    }
}

fn sa(t: &mut Tracker, rng: &mut ChaCha8Rng) {
    let n = t.problem.genes();
    let budget = t.budget;
    let starts = (budget / 50).clamp(1, 20);
    let mut cur = random_genes(rng, n);
    let mut cur_f = t.eval(&cur);
    for _ in 1..starts {
        let g = random_genes(rng, n);
        let f = t.eval(&g);
        if f > cur_f {
            cur = g;
            cur_f = f;
        }
    }
    let anneal = (budget * 4 / 5).saturating_sub(t.evals);
    let (t0, t1) = (0.03_f64, 1e-4_f64);
    for k in 0..anneal {
        if t.left() == 0 {
            break;
        }
        let frac = k as f64 / anneal.max(1) as f64;
        let temp = t0 * (t1 / t0).powf(frac);
        let sigma = 0.25 * (1.0 - frac) + 0.01;
        let mast = rng.random_range(0..n / GENES_PER_MAST);
        let mut cand = cur.clone();
        for g in &mut cand[mast * GENES_PER_MAST..(mast + 1) * GENES_PER_MAST] {
            *g = (*g + sigma * gauss(rng)).clamp(0.0, 1.0);
        }
        let f = t.eval(&cand);
        if f >= cur_f || rng.random::<f64>() < ((f - cur_f) / temp).exp() {
            cur = cand;
            cur_f = f;
        }
    }
    // Local refinement from the best point seen.
    let (mut x, mut fx) = match &t.best {
        Some((g, s)) => (g.clone(), s.total),
        None => (cur, cur_f),
    };
    let mut step = 0.03;
    while t.left() > 0 && step > 1e-3 {
        let mut improved = false;
        for i in 0..n {
            for dir in [1.0, -1.0] {
                if t.left() == 0 {
                    return;
                }
                let mut c = x.clone();
                c[i] = (c[i] + dir * step).clamp(0.0, 1.0);
                if c[i] == x[i] {
                    continue;
                }
                let f = t.eval(&c);
                if f > fx {
                    x = c;
                    fx = f;
                    improved = true;
                    break;
                }
            }
        }
        if !improved {
            step *= 0.5;
        }
    }
}
