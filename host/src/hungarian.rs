//! Rectangular assignment on float costs (Hungarian / Kuhn–Munkres, O(n³) shortest
//! augmenting paths). Pairs whose cost is above a gate are left unassigned, so callers get
//! "no match" instead of a forced bad match.

/// Minimum-cost assignment of rows to columns for a `rows × cols` cost matrix (row-major).
/// Returns for each row the assigned column, or `None` when the row is unmatched or its
/// cost exceeds `gate`. Works for any shape (more rows than columns included); non-finite
/// costs count as "forbidden".
pub fn assign(costs: &[f64], rows: usize, cols: usize, gate: f64) -> Vec<Option<usize>> {
    if rows == 0 {
        return Vec::new();
    }
    if cols == 0 || costs.len() != rows * cols {
        return vec![None; rows];
    }
    // Square matrix padded with a large finite cost; forbidden pairs get the same big cost.
    let n = rows.max(cols);
    let finite_max = costs
        .iter()
        .copied()
        .filter(|c| c.is_finite())
        .fold(0.0f64, |a, c| a.max(c.abs()));
    let big = (finite_max + 1.0) * (n as f64 + 1.0) * 10.0;
    let cost = |r: usize, c: usize| -> f64 {
        if r < rows && c < cols {
            let v = costs[r * cols + c];
            if v.is_finite() {
                v
            } else {
                big
            }
        } else {
            big
        }
    };
    // Potentials u (rows), v (cols); p[col] = row matched to col (1-based, 0 = none).
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; n + 1];
    let mut p = vec![0usize; n + 1];
    let mut way = vec![0usize; n + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![f64::INFINITY; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=n {
                if !used[j] {
                    let cur = cost(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; rows];
    for j in 1..=n {
        let i = p[j];
        if i >= 1 && i <= rows && j <= cols {
            let c = costs[(i - 1) * cols + (j - 1)];
            if c.is_finite() && c <= gate {
                out[i - 1] = Some(j - 1);
            }
        }
    }
    out
}

/// Assignment where leaving a row or a column unmatched costs `miss_cost / 2` each, so a
/// pair is only made when it beats not matching (one good pair wins over two mediocre ones).
/// Pairs with non-finite cost or cost ≥ `miss_cost` are never made.
pub fn assign_with_miss(
    costs: &[f64],
    rows: usize,
    cols: usize,
    miss_cost: f64,
) -> Vec<Option<usize>> {
    if rows == 0 || cols == 0 || costs.len() != rows * cols {
        return vec![None; rows];
    }
    let n = rows + cols;
    let half = miss_cost / 2.0;
    let mut m = vec![f64::INFINITY; n * n];
    for i in 0..n {
        for j in 0..n {
            m[i * n + j] = match (i < rows, j < cols) {
                (true, true) => {
                    let c = costs[i * cols + j];
                    if c.is_finite() && c < miss_cost {
                        c
                    } else {
                        f64::INFINITY
                    }
                }
                (true, false) if j - cols == i => half,
                (false, true) if i - rows == j => half,
                (false, false) => 0.0,
                _ => f64::INFINITY,
            };
        }
    }
    let full = assign(&m, n, n, f64::MAX);
    (0..rows)
        .map(|i| full[i].filter(|&j| j < cols && m[i * n + j].is_finite()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn brute(costs: &[f64], rows: usize, cols: usize) -> f64 {
        // Best total over all injective maps of the smaller side (small sizes only).
        fn rec(r: usize, skips: usize, cols: usize, used: &mut Vec<bool>, costs: &[f64]) -> f64 {
            if r * cols >= costs.len() {
                return 0.0;
            }
            let mut best = if skips > 0 {
                rec(r + 1, skips - 1, cols, used, costs)
            } else {
                f64::INFINITY
            };
            for c in 0..cols {
                if !used[c] {
                    used[c] = true;
                    best = best.min(costs[r * cols + c] + rec(r + 1, skips, cols, used, costs));
                    used[c] = false;
                }
            }
            best
        }
        rec(
            0,
            rows.saturating_sub(cols),
            cols,
            &mut vec![false; cols],
            costs,
        )
    }

    #[test]
    fn one_good_pair_beats_two_mediocre_ones() {
        // Rows A1 A2, cols B1 B2: A1-B1 is good; the crossing pairs are mediocre.
        let costs = [0.1, 0.5, 0.5, f64::INFINITY];
        assert_eq!(assign_with_miss(&costs, 2, 2, 0.6), vec![Some(0), None]);
        assert_eq!(assign_with_miss(&costs, 2, 2, 2.0), vec![Some(1), Some(0)]);
        assert_eq!(assign_with_miss(&[0.7], 1, 1, 0.6), vec![None]);
    }

    #[test]
    fn picks_the_cheaper_crossing() {
        let costs = [1.0, 0.1, 0.2, 1.0];
        assert_eq!(assign(&costs, 2, 2, 10.0), vec![Some(1), Some(0)]);
    }

    #[test]
    fn gate_leaves_rows_unmatched_and_handles_tall_matrices() {
        let costs = [0.5, 9.0, 0.4];
        assert_eq!(assign(&costs, 3, 1, 1.0), vec![None, None, Some(0)]);
        assert_eq!(assign(&[5.0], 1, 1, 1.0), vec![None]);
        assert_eq!(assign(&[], 2, 0, 1.0), vec![None, None]);
    }

    proptest! {
        #[test]
        fn optimal_like_brute_force(rows in 1usize..5, cols in 1usize..5, seed in proptest::collection::vec(0.0f64..10.0, 16)) {
            let costs: Vec<f64> = (0..rows * cols).map(|i| seed[i % seed.len()] + (i as f64) * 0.013).collect();
            let a = assign(&costs, rows, cols, f64::INFINITY);
            let total: f64 = a.iter().enumerate().filter_map(|(r, c)| c.map(|c| costs[r * cols + c])).sum();
            let matched = a.iter().filter(|c| c.is_some()).count();
            prop_assert_eq!(matched, rows.min(cols));
            let mut seen = std::collections::HashSet::new();
            for c in a.iter().flatten() { prop_assert!(seen.insert(*c)); }
            prop_assert!((total - brute(&costs, rows, cols)).abs() < 1e-9);
        }
    }
}
