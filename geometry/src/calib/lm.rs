//! Dense Levenberg–Marquardt (Marquardt's diagonal scaling) and central-difference Jacobians,
//! sized for calibration problems (up to a few hundred parameters).

use nalgebra::{DMatrix, DVector};

/// Stopping rules of [`minimize`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmOptions {
    /// Iteration cap (accepted or rejected steps).
    pub max_iters: usize,
    /// Stop when a step lowers the cost by less than this fraction.
    pub cost_rel_tol: f64,
    /// Stop when the step is smaller than this relative to the parameters.
    pub step_rel_tol: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        Self {
            max_iters: 100,
            cost_rel_tol: 1e-12,
            step_rel_tol: 1e-12,
        }
    }
}

/// What [`minimize`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmReport {
    /// Iterations run.
    pub iterations: usize,
    /// Sum of squared residuals at the start.
    pub initial_cost: f64,
    /// Sum of squared residuals at the end.
    pub final_cost: f64,
}

/// Minimises `|residuals(x)|^2` from `x` in place. `residuals` returns `None` where the model
/// is undefined (e.g. a point behind a camera); such steps are rejected like uphill ones.
pub fn minimize<R, J>(
    x: &mut DVector<f64>,
    residuals: R,
    jacobian: J,
    options: &LmOptions,
) -> LmReport
where
    R: Fn(&DVector<f64>) -> Option<DVector<f64>>,
    J: Fn(&DVector<f64>) -> Option<DMatrix<f64>>,
{
    let Some(mut r) = residuals(x) else {
        return LmReport {
            iterations: 0,
            initial_cost: f64::INFINITY,
            final_cost: f64::INFINITY,
        };
    };
    let mut cost = r.norm_squared();
    let initial_cost = cost;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut need_jacobian = true;
    let mut jtj = DMatrix::zeros(x.len(), x.len());
    let mut jtr = DVector::zeros(x.len());
    while iterations < options.max_iters {
        iterations += 1;
        if need_jacobian {
            let Some(j) = jacobian(x) else { break };
            jtj = j.transpose() * &j;
            jtr = j.transpose() * &r;
            need_jacobian = false;
        }
        let mut a = jtj.clone();
        for i in 0..a.nrows() {
            let d = jtj[(i, i)].max(1e-12);
            a[(i, i)] += lambda * d;
        }
        let Some(chol) = a.cholesky() else {
            lambda *= 10.0;
            continue;
        };
        let step = -chol.solve(&jtr);
        let candidate = &*x + &step;
        match residuals(&candidate) {
            Some(rc) if rc.norm_squared() < cost => {
                let new_cost = rc.norm_squared();
                let small_step =
                    step.norm() <= options.step_rel_tol * (x.norm() + options.step_rel_tol);
                let small_gain = cost - new_cost <= options.cost_rel_tol * cost;
                *x = candidate;
                r = rc;
                cost = new_cost;
                lambda = (lambda / 10.0).max(1e-12);
                need_jacobian = true;
                if small_step || small_gain {
                    break;
                }
            }
            _ => {
                lambda *= 10.0;
                if lambda > 1e12 {
                    break;
                }
            }
        }
    }
    LmReport {
        iterations,
        initial_cost,
        final_cost: cost,
    }
}

/// Central-difference Jacobian of `f` at `x` (`m` residuals); `None` if `f` is undefined there.
pub fn numeric_jacobian<F>(f: &F, x: &DVector<f64>, m: usize) -> Option<DMatrix<f64>>
where
    F: Fn(&DVector<f64>) -> Option<DVector<f64>>,
{
    let mut j = DMatrix::zeros(m, x.len());
    let mut xp = x.clone();
    for k in 0..x.len() {
        let h = 1e-6 * x[k].abs().max(1e-2);
        xp[k] = x[k] + h;
        let fp = f(&xp)?;
        xp[k] = x[k] - h;
        let fm = f(&xp)?;
        xp[k] = x[k];
        j.set_column(k, &((fp - fm) / (2.0 * h)));
    }
    Some(j)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_an_exponential() {
        let ts: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
        let ys: Vec<f64> = ts.iter().map(|t| 2.5 * (-1.3 * t).exp() + 0.5).collect();
        let f = |x: &DVector<f64>| {
            Some(DVector::from_iterator(
                ts.len(),
                ts.iter()
                    .zip(&ys)
                    .map(|(t, y)| x[0] * (x[1] * t).exp() + x[2] - y),
            ))
        };
        let mut x = DVector::from_vec(vec![1.0, -0.5, 0.0]);
        let report = minimize(
            &mut x,
            f,
            |x| numeric_jacobian(&f, x, ts.len()),
            &LmOptions::default(),
        );
        assert!(report.final_cost < 1e-16, "{report:?}");
        assert!(
            (x[0] - 2.5).abs() < 1e-6 && (x[1] + 1.3).abs() < 1e-6 && (x[2] - 0.5).abs() < 1e-6
        );
    }
}
