//! Plane-to-plane homographies: normalised DLT (Hartley), optional LM refinement of the
//! transfer error in the destination image.

use super::lm::{minimize, numeric_jacobian, LmOptions};
use super::CalibError;
use nalgebra::{DMatrix, DVector, Matrix3, Point2, Vector3};

/// Similarity that moves points to zero mean and mean distance sqrt(2) (Hartley normalisation).
fn normaliser(points: &[Point2<f64>]) -> Matrix3<f64> {
    let n = points.len() as f64;
    let mean = points
        .iter()
        .fold(nalgebra::Vector2::zeros(), |a, p| a + p.coords)
        / n;
    let spread = points.iter().map(|p| (p.coords - mean).norm()).sum::<f64>() / n;
    let s = if spread > 0.0 {
        std::f64::consts::SQRT_2 / spread
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * mean.x, 0.0, s, -s * mean.y, 0.0, 0.0, 1.0)
}

/// Applies a homography to a point (dehomogenised).
pub fn apply(h: &Matrix3<f64>, p: Point2<f64>) -> Point2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    Point2::new(q.x / q.z, q.y / q.z)
}

/// `dst_from_src` by normalised DLT from at least 4 correspondences, scaled so `h[2][2] = 1`.
pub fn homography_dlt(
    src: &[Point2<f64>],
    dst: &[Point2<f64>],
) -> Result<Matrix3<f64>, CalibError> {
    if src.len() != dst.len() || src.len() < 4 {
        return Err(CalibError::TooFewPoints {
            needed: 4,
            got: src.len().min(dst.len()),
        });
    }
    let ts = normaliser(src);
    let td = normaliser(dst);
    let mut a = DMatrix::zeros(2 * src.len(), 9);
    for (k, (s, d)) in src.iter().zip(dst).enumerate() {
        let s = apply(&ts, *s);
        let d = apply(&td, *d);
        let row = [-s.x, -s.y, -1.0, 0.0, 0.0, 0.0, d.x * s.x, d.x * s.y, d.x];
        let row2 = [0.0, 0.0, 0.0, -s.x, -s.y, -1.0, d.y * s.x, d.y * s.y, d.y];
        for c in 0..9 {
            a[(2 * k, c)] = row[c];
            a[(2 * k + 1, c)] = row2[c];
        }
    }
    // Null vector of A: eigenvector of AᵀA with the smallest eigenvalue.
    let ata = a.transpose() * &a;
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .fold(
            (0, f64::INFINITY),
            |b, (i, &v)| if v < b.1 { (i, v) } else { b },
        );
    let h = eig.eigenvectors.column(imin);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let td_inv = td.try_inverse().ok_or(CalibError::Degenerate {
        what: "destination points coincide",
    })?;
    let hm = td_inv * hn * ts;
    if hm[(2, 2)].abs() < 1e-300 || !hm.iter().all(|v| v.is_finite()) {
        return Err(CalibError::Degenerate {
            what: "homography through the origin",
        });
    }
    Ok(hm / hm[(2, 2)])
}

/// DLT then LM on the transfer error `|dst - H src|` (px); returns H and the RMS in px.
pub fn homography_refined(
    src: &[Point2<f64>],
    dst: &[Point2<f64>],
) -> Result<(Matrix3<f64>, f64), CalibError> {
    let h0 = homography_dlt(src, dst)?;
    let to_h = |x: &DVector<f64>| Matrix3::new(x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], 1.0);
    let f = |x: &DVector<f64>| {
        let h = to_h(x);
        let mut r = DVector::zeros(2 * src.len());
        for (k, (s, d)) in src.iter().zip(dst).enumerate() {
            let p = apply(&h, *s);
            r[2 * k] = p.x - d.x;
            r[2 * k + 1] = p.y - d.y;
        }
        r.iter().all(|v| v.is_finite()).then_some(r)
    };
    // Row-major parameters h00..h21 (h22 fixed to 1).
    let mut x = DVector::from_vec(vec![
        h0[(0, 0)],
        h0[(0, 1)],
        h0[(0, 2)],
        h0[(1, 0)],
        h0[(1, 1)],
        h0[(1, 2)],
        h0[(2, 0)],
        h0[(2, 1)],
    ]);
    let m = 2 * src.len();
    minimize(
        &mut x,
        f,
        |x| numeric_jacobian(&f, x, m),
        &LmOptions {
            max_iters: 50,
            ..Default::default()
        },
    );
    let h = to_h(&x);
    let sum: f64 = src
        .iter()
        .zip(dst)
        .map(|(s, d)| (apply(&h, *s) - d).norm_squared())
        .sum();
    Ok((h, (sum / src.len() as f64).sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn dlt_recovers_a_homography(a in -0.3f64..0.3, b in -0.3f64..0.3, g in -1e-3f64..1e-3, tx in -50.0f64..50.0) {
            let h = Matrix3::new(1.2 + a, b, 100.0 + tx, -b, 0.9 - a, 40.0, g, -g, 1.0);
            let src: Vec<Point2<f64>> = (0..30).map(|i| Point2::new((i % 6) as f64 * 20.0, (i / 6) as f64 * 15.0)).collect();
            let dst: Vec<Point2<f64>> = src.iter().map(|p| apply(&h, *p)).collect();
            let (est, rms) = homography_refined(&src, &dst).unwrap();
            prop_assert!(rms < 1e-6);
            for p in &src {
                prop_assert!((apply(&est, *p) - apply(&h, *p)).norm() < 1e-6);
            }
        }
    }
}
