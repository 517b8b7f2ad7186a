//! The centre of a wide item from its views' side edges without a shape model: each clear
//! side edge of a box is a plane through its camera tangent to the object, the planes bound
//! the object's footprint (its visual hull in plan), and the centre is the point about which
//! that hull is most nearly symmetric (most equipment — a cuboid tank, a cylinder, a column
//! on a square frame — is centrally symmetric in plan). The box-centre ray of a wide object
//! is not its axis: the middle of two pixel columns is not the middle of their angle, a
//! column's plane of a camera looking down is not vertical (its ground trace depends on the
//! height the silhouette touches it at), and the silhouette's two extreme corners are at
//! different depths (calm's transformer: 6.5 cm off from noise-free boxes).

use super::{median, CameraEdges, MAX_HIDDEN_SHARE, MIN_EDGE_SAMPLES};
use nalgebra::{Vector2, Vector3};

/// Cameras with both side edges clear the estimate needs: with two, the hull is a
/// quadrilateral whose far corners are unbounded in depth along the views.
pub(super) const MIN_HULL_CAMERAS: usize = 3;

/// A half-plane `m · p ≥ c` in plan (`m` a unit inward normal).
type HalfPlane = (Vector2<f64>, f64);

/// The plan half-plane a side edge bounds the footprint by: the camera's plane through the
/// image column `u` (`left`: the object to its right), cut at the base and at the top; of
/// the two parallel traces the inner one binds, since the object fills its footprint from
/// its base to its top (a camera looking down sees the top corners splay outward, so it is
/// the top one at both sides; looking up, the base). `None` for a plane seen edge-on in plan.
fn side_half_plane(
    cam: &CameraEdges,
    u: f64,
    left: bool,
    base_z_m: f64,
    top_z_m: f64,
) -> Option<HalfPlane> {
    // In camera coordinates the column is `x − u·z = 0`; points right of it have `x − u·z > 0`.
    let s = if left { 1.0 } else { -1.0 };
    let n: Vector3<f64> = cam.camera_from_site.transpose() * Vector3::new(s, 0.0, -s * u);
    let nxy = Vector2::new(n.x, n.y);
    let k = nxy.norm();
    if k < 1e-9 {
        return None;
    }
    let o = cam.origin_m;
    // n · (w − o) ≥ 0 at height z: nxy · p ≥ nxy · o_xy − n_z (z − o_z).
    let trace = |z: f64| (nxy.dot(&o.xy()) - n.z * (z - o.z)) / k;
    Some((nxy / k, trace(base_z_m).max(trace(top_z_m))))
}

/// Clips a convex polygon to the half-plane `m · p ≥ c`.
fn clip(poly: &[Vector2<f64>], (m, c): &HalfPlane) -> Vec<Vector2<f64>> {
    let mut out = Vec::with_capacity(poly.len() + 1);
    for (i, a) in poly.iter().enumerate() {
        let b = poly[(i + 1) % poly.len()];
        let (fa, fb) = (m.dot(a) - c, m.dot(&b) - c);
        if fa >= 0.0 {
            out.push(*a);
        }
        if (fa < 0.0) != (fb < 0.0) {
            out.push(a + (b - a) * (fa / (fa - fb)));
        }
    }
    out
}

/// Area and centroid of a simple polygon (counter-clockwise: positive area).
fn area_centroid(poly: &[Vector2<f64>]) -> (f64, Vector2<f64>) {
    let (mut a, mut c) = (0.0, Vector2::zeros());
    for (i, p) in poly.iter().enumerate() {
        let q = poly[(i + 1) % poly.len()];
        let cross = p.x * q.y - q.x * p.y;
        a += cross;
        c += (p + q) * cross;
    }
    if a.abs() < 1e-12 {
        return (0.0, Vector2::zeros());
    }
    (a / 2.0, c / (3.0 * a))
}

/// The clear side edges of `cams` as plan half-planes, of the cameras that had both sides
/// clear, and how many those were. A camera with one side clear gives nothing: its one line
/// bounds the hull on one side only, and the symmetric centre leans towards it (calm
/// held-out: 3 cm off with both of a camera's sides, 15 cm once its right side was covered
/// in more than a quarter of its frames and its left line stayed). An edge is clear when at least [`MIN_EDGE_SAMPLES`] of its kept samples had nothing over
/// it and at most [`MAX_HIDDEN_SHARE`] had something (a static neighbour in front covers an
/// edge in every frame its box is detected: the frames where the edge looks clear are those
/// where the neighbour was missed, and it still cut the box); its median is used.
fn side_half_planes(cams: &[CameraEdges], base_z_m: f64, top_z_m: f64) -> (Vec<HalfPlane>, usize) {
    let mut planes = Vec::new();
    let mut both = 0;
    for cam in cams {
        let mut lines = Vec::new();
        for k in 0..2 {
            let samples = &cam.samples[k];
            let clear: Vec<f64> = samples
                .iter()
                .filter(|(_, cover)| cover.is_none())
                .map(|(v, _)| *v)
                .collect();
            let hidden = samples.len() - clear.len();
            if clear.len() < MIN_EDGE_SAMPLES
                || hidden as f64 > MAX_HIDDEN_SHARE * samples.len() as f64
            {
                continue;
            }
            let Some(u) = median(&clear) else { continue };
            if let Some(h) = side_half_plane(cam, u, k == 0, base_z_m, top_z_m) {
                if super::debug_fits() {
                    eprintln!(
                        "EQHULLSIDE camera={} side={k} u={u:.5} clear={} hidden={hidden} line=[{:.4},{:.4},{:.3}]",
                        cam.camera, clear.len(), h.0.x, h.0.y, h.1
                    );
                }
                lines.push(h);
            }
        }
        if lines.len() == 2 {
            planes.extend(lines);
            both += 1;
        }
    }
    (planes, both)
}

/// The centre of an item's footprint from its kept side edges (module doc): the visual hull
/// in plan of its clear side edges (traces at `base_z_m` and `top_z_m`, the item's flat top),
/// then the point `c` that maximises the area of the hull ∩ its mirror through `c` (pattern
/// search from the hull's centroid, to 1 mm), and the number of cameras it used. `None` with
/// fewer than [`MIN_HULL_CAMERAS`] cameras with both sides clear, or when the hull does not
/// close within `reach_m` of `guess_m` (the edges do not bound one object there).
pub(super) fn hull_centre(
    cams: &[CameraEdges],
    base_z_m: f64,
    top_z_m: f64,
    guess_m: Vector2<f64>,
    reach_m: f64,
) -> Option<(Vector2<f64>, usize)> {
    let (planes, both) = side_half_planes(cams, base_z_m, top_z_m);
    if both < MIN_HULL_CAMERAS {
        return None;
    }
    let r = reach_m.max(0.5);
    let square: Vec<Vector2<f64>> = [(-r, -r), (r, -r), (r, r), (-r, r)]
        .iter()
        .map(|&(x, y)| guess_m + Vector2::new(x, y))
        .collect();
    let mut hull = square;
    for h in &planes {
        hull = clip(&hull, h);
        if hull.len() < 3 {
            return None;
        }
    }
    // A vertex on the starting square: the edges leave the hull open there.
    let inside = 0.999 * r;
    if hull.iter().any(|p| (p - guess_m).abs().max() >= inside) {
        return None;
    }
    let (area, mut c) = area_centroid(&hull);
    if area <= 1e-6 {
        return None;
    }
    // The mirror of the hull through c is bounded by the mirrored half-planes
    // −m · p ≥ c_k − 2 m · c.
    let overlap = |c: &Vector2<f64>| {
        let mut q = hull.clone();
        for (m, ck) in &planes {
            q = clip(&q, &(-m, ck - 2.0 * m.dot(c)));
            if q.len() < 3 {
                return 0.0;
            }
        }
        area_centroid(&q).0
    };
    let mut best = overlap(&c);
    let mut step = 0.05;
    let dirs = [
        Vector2::new(1.0, 0.0),
        Vector2::new(-1.0, 0.0),
        Vector2::new(0.0, 1.0),
        Vector2::new(0.0, -1.0),
    ];
    let mut evaluations = 0;
    while step > 0.001 && evaluations < 400 {
        let mut moved = false;
        for d in &dirs {
            let cand = c + d * step;
            let a = overlap(&cand);
            evaluations += 1;
            if a > best + 1e-12 {
                (best, c, moved) = (a, cand, true);
            }
        }
        if !moved {
            step /= 2.0;
        }
    }
    Some((c, both))
}

#[cfg(test)]
mod tests {
    use super::super::add_boxes;
    use super::super::tests::{
        centre_ray_axis, corner_boxes, cuboid_points, cylinder_points, mid_angle_axis,
    };
    use super::*;

    /// An item's points, its centre and its top.
    type Case = (Vec<Vector3<f64>>, (f64, f64), f64);

    /// The hull centre of `points` seen noise-free by the four corner cameras.
    fn centre_of(points: &[Vector3<f64>], top: f64, guess: (f64, f64)) -> Option<Vector2<f64>> {
        let frames = corner_boxes(points, 1, |_, _, _| 0.0);
        let mut cams = Vec::new();
        for _ in 0..MIN_EDGE_SAMPLES {
            add_boxes(&mut cams, &frames[0]);
        }
        hull_centre(&cams, 0.0, top, Vector2::new(guess.0, guess.1), 3.0).map(|(c, _)| c)
    }

    #[test]
    fn each_term_of_the_centre_ray_bias_on_calms_transformer() {
        // Calm's transformer, 2.6 × 1.8 × 2.4 m at (31, 7), noise-free boxes of the four
        // corner cameras: the box-centre axis is 6.5 cm off; through the middle angle of the
        // side columns instead of the middle column, 4.5 cm (the mid-column term is 2 cm);
        // the rest is the tilted column planes and the corners' depths, which the hull
        // centre takes out to within the depth asymmetry no shape-free estimate resolves.
        let at = (31.0, 7.0);
        let truth = Vector2::new(at.0, at.1);
        let points = cuboid_points(at, [2.6, 1.8, 2.4], 0.0);
        let frames = corner_boxes(&points, 1, |_, _, _| 0.0);
        let centre_err = (centre_ray_axis(&frames[0], at) - truth).norm();
        let mid_err = (mid_angle_axis(&frames[0], at) - truth).norm();
        let hull_err = (centre_of(&points, 2.4, (31.1, 6.9)).expect("a hull") - truth).norm();
        assert!(
            (0.06..0.07).contains(&centre_err),
            "centre rays {centre_err}"
        );
        assert!((0.04..0.05).contains(&mid_err), "mid angle {mid_err}");
        assert!(hull_err < 0.05, "hull {hull_err}");
    }

    #[test]
    fn the_hull_centre_holds_turned_moved_and_round_items_better_than_centre_rays() {
        // Turned and moved transformers, a cylinder (a tank) and a disconnector: the hull
        // centre is within 6 cm wherever the box-centre axis is off by up to 16 cm.
        let cases: Vec<Case> = vec![
            (
                cuboid_points((31.0, 7.0), [2.6, 1.8, 2.4], 45f64.to_radians()),
                (31.0, 7.0),
                2.4,
            ),
            (
                cuboid_points((31.0, 7.0), [2.6, 1.8, 2.4], 150f64.to_radians()),
                (31.0, 7.0),
                2.4,
            ),
            (
                cuboid_points((35.0, 25.0), [2.6, 1.8, 2.4], 0.3),
                (35.0, 25.0),
                2.4,
            ),
            (
                cuboid_points((10.0, 8.0), [2.6, 1.8, 2.4], 0.3),
                (10.0, 8.0),
                2.4,
            ),
            (cylinder_points((31.0, 7.0), 1.2, 2.4), (31.0, 7.0), 2.4),
            (
                cuboid_points((14.0, 5.0), [1.2, 0.4, 2.5], 30f64.to_radians()),
                (14.0, 5.0),
                2.5,
            ),
        ];
        let mut worst_axis = 0.0f64;
        for (points, at, top) in &cases {
            let truth = Vector2::new(at.0, at.1);
            let frames = corner_boxes(points, 1, |_, _, _| 0.0);
            let axis_err = (centre_ray_axis(&frames[0], *at) - truth).norm();
            worst_axis = worst_axis.max(axis_err);
            let c = centre_of(points, *top, (at.0 + 0.1, at.1 - 0.1)).expect("a hull");
            let err = (c - truth).norm();
            assert!(err < 0.06, "{at:?}: hull {err}, centre rays {axis_err}");
        }
        assert!(worst_axis > 0.15, "centre rays at worst {worst_axis}");
    }

    #[test]
    fn a_covered_side_or_too_few_cameras_leave_no_hull() {
        let points = cuboid_points((31.0, 7.0), [2.6, 1.8, 2.4], 0.0);
        let frames = corner_boxes(&points, 1, |_, _, _| 0.0);
        // Two cameras' right sides covered by something nearer in every frame: two cameras
        // with both sides clear are too few.
        let mut covered = frames[0].clone();
        for b in covered.iter_mut().take(2) {
            b.cover[1] = Some([f64::NEG_INFINITY, f64::INFINITY]);
        }
        let mut cams = Vec::new();
        for _ in 0..MIN_EDGE_SAMPLES {
            add_boxes(&mut cams, &covered);
        }
        assert!(hull_centre(&cams, 0.0, 2.4, Vector2::new(31.0, 7.0), 2.0).is_none());
        // Covered in a third of the frames: more than the share a clear edge may have.
        let mut cams = Vec::new();
        for k in 0..3 * MIN_EDGE_SAMPLES {
            add_boxes(&mut cams, if k % 3 == 0 { &covered } else { &frames[0] });
        }
        assert!(hull_centre(&cams, 0.0, 2.4, Vector2::new(31.0, 7.0), 2.0).is_none());
        // Covered in one frame of eight: the clear samples' medians hold.
        let mut cams = Vec::new();
        for k in 0..2 * MIN_EDGE_SAMPLES {
            add_boxes(&mut cams, if k % 8 == 0 { &covered } else { &frames[0] });
        }
        let (c, n) = hull_centre(&cams, 0.0, 2.4, Vector2::new(31.0, 7.0), 3.0).expect("a hull");
        assert!(
            (c - Vector2::new(31.0, 7.0)).norm() < 0.05 && n == 4,
            "{c} {n}"
        );
        // One camera's right side covered in a third of its frames: its left line alone
        // would pull the centre; the camera is left out.
        let mut one = frames[0].clone();
        one[0].cover[1] = Some([f64::NEG_INFINITY, f64::INFINITY]);
        let mut cams = Vec::new();
        for k in 0..3 * MIN_EDGE_SAMPLES {
            add_boxes(&mut cams, if k % 3 == 0 { &one } else { &frames[0] });
        }
        let (_, n) = hull_centre(&cams, 0.0, 2.4, Vector2::new(31.0, 7.0), 3.0).expect("a hull");
        assert_eq!(n, 3);
    }
}
