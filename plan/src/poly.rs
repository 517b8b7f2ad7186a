//! Plane polygons: point inside, nearest boundary point, and the parts of a segment inside
//! (for prisms that block a view).

use crate::config::Polygon;

/// Even-odd rule.
pub fn contains(poly: &[[f64; 2]], p: [f64; 2]) -> bool {
    let mut inside = false;
    let n = poly.len();
    for i in 0..n {
        let a = poly[i];
        let b = poly[(i + 1) % n];
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
            if p[0] < x {
                inside = !inside;
            }
        }
    }
    inside
}

/// Nearest point of the segment `a`–`b` to `p`.
fn nearest_on_segment(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> [f64; 2] {
    let d = [b[0] - a[0], b[1] - a[1]];
    let l2 = d[0] * d[0] + d[1] * d[1];
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    [a[0] + t * d[0], a[1] + t * d[1]]
}

/// Nearest point of the polygon's boundary to `p`.
pub fn nearest_on_boundary(poly: &[[f64; 2]], p: [f64; 2]) -> [f64; 2] {
    let n = poly.len();
    let mut best = poly[0];
    let mut best_d = f64::INFINITY;
    for i in 0..n {
        let q = nearest_on_segment(poly[i], poly[(i + 1) % n], p);
        let d = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
        if d < best_d {
            best_d = d;
            best = q;
        }
    }
    best
}

/// Axis-aligned bounds `[x0, y0, x1, y1]` of polygons.
pub fn bounds<'a>(polys: impl IntoIterator<Item = &'a Polygon>) -> [f64; 4] {
    let mut b = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for p in polys {
        for v in p {
            b[0] = b[0].min(v[0]);
            b[1] = b[1].min(v[1]);
            b[2] = b[2].max(v[0]);
            b[3] = b[3].max(v[1]);
        }
    }
    b
}

/// Parameter intervals `[t0, t1]` ⊂ [0, 1] where the segment `a + t (b − a)` lies inside
/// the polygon.
pub fn segment_inside(poly: &[[f64; 2]], a: [f64; 2], b: [f64; 2]) -> Vec<[f64; 2]> {
    let mut ts = vec![0.0, 1.0];
    let d = [b[0] - a[0], b[1] - a[1]];
    let n = poly.len();
    for i in 0..n {
        let p = poly[i];
        let q = poly[(i + 1) % n];
        let e = [q[0] - p[0], q[1] - p[1]];
        let den = d[0] * e[1] - d[1] * e[0];
        if den.abs() < 1e-15 {
            continue;
        }
        let w = [p[0] - a[0], p[1] - a[1]];
        let t = (w[0] * e[1] - w[1] * e[0]) / den;
        let s = (w[0] * d[1] - w[1] * d[0]) / den;
        if (0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&s) {
            ts.push(t);
        }
    }
    ts.sort_by(f64::total_cmp);
    ts.windows(2)
        .filter(|w| w[1] > w[0])
        .filter(|w| {
            let m = 0.5 * (w[0] + w[1]);
            contains(poly, [a[0] + m * d[0], a[1] + m * d[1]])
        })
        .map(|w| [w[0], w[1]])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn square() -> Vec<[f64; 2]> {
        vec![[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]
    }

    #[test]
    fn inside_and_nearest() {
        assert!(contains(&square(), [1.0, 1.0]));
        assert!(!contains(&square(), [3.0, 1.0]));
        assert_eq!(nearest_on_boundary(&square(), [3.0, 1.0]), [2.0, 1.0]);
    }

    #[test]
    fn a_segment_through_the_square_is_inside_for_its_middle_half() {
        let iv = segment_inside(&square(), [-2.0, 1.0], [6.0, 1.0]);
        assert_eq!(iv.len(), 1);
        assert!((iv[0][0] - 0.25).abs() < 1e-12 && (iv[0][1] - 0.5).abs() < 1e-12);
        assert!(segment_inside(&square(), [-2.0, 3.0], [6.0, 3.0]).is_empty());
    }

    proptest! {
        #[test]
        fn nearest_boundary_point_is_no_farther_than_any_vertex(x in -5.0..5.0f64, y in -5.0..5.0f64) {
            let q = nearest_on_boundary(&square(), [x, y]);
            let d = (q[0] - x).hypot(q[1] - y);
            for v in square() {
                prop_assert!(d <= (v[0] - x).hypot(v[1] - y) + 1e-12);
            }
        }

        #[test]
        fn inside_intervals_have_inside_midpoints(ax in -3.0..5.0f64, ay in -3.0..5.0f64, bx in -3.0..5.0f64, by in -3.0..5.0f64) {
            for [t0, t1] in segment_inside(&square(), [ax, ay], [bx, by]) {
                let m = 0.5 * (t0 + t1);
                let p = [ax + m * (bx - ax), ay + m * (by - ay)];
                prop_assert!(p[0] >= -1e-9 && p[0] <= 2.0 + 1e-9 && p[1] >= -1e-9 && p[1] <= 2.0 + 1e-9);
            }
        }
    }
}
