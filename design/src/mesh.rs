//! Triangle meshes and the few geometric operations the IFC reader needs: a rigid/affine
//! transform, polygon triangulation (ear clipping), extrusion of a profile, clipping a
//! closed mesh by a plane (with a cap), bounds and the divergence-theorem volume.

use serde::Serialize;

/// A 3-vector.
pub type V3 = [f64; 3];

pub(crate) fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub(crate) fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub(crate) fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(crate) fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub(crate) fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
pub(crate) fn normalize(a: V3) -> Option<V3> {
    let n = norm(a);
    (n > 1e-12 && n.is_finite()).then(|| scale(a, 1.0 / n))
}

/// An affine map `p -> m * p + t` (3x3 matrix, rows; translation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Affine {
    /// Linear part, row-major.
    pub m: [[f64; 3]; 3],
    /// Translation.
    pub t: V3,
}

impl Affine {
    /// The identity.
    pub const IDENTITY: Affine = Affine {
        m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };

    /// From column axes and an origin: `p -> x*p.x + y*p.y + z*p.z + origin`.
    pub fn from_axes(x: V3, y: V3, z: V3, origin: V3) -> Self {
        Affine {
            m: [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]],
            t: origin,
        }
    }

    /// Uniform scale.
    pub fn scaling(s: f64) -> Self {
        Affine {
            m: [[s, 0.0, 0.0], [0.0, s, 0.0], [0.0, 0.0, s]],
            t: [0.0; 3],
        }
    }

    /// Rotation about +z by `yaw` radians (counter-clockwise seen from above), then `t`.
    pub fn yaw_then_translate(yaw: f64, t: V3) -> Self {
        let (s, c) = yaw.sin_cos();
        Affine {
            m: [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
            t,
        }
    }

    /// Applies to a point.
    pub fn apply(&self, p: V3) -> V3 {
        let m = &self.m;
        [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + self.t[0],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + self.t[1],
            m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + self.t[2],
        ]
    }

    /// Applies the linear part to a direction.
    pub fn apply_dir(&self, d: V3) -> V3 {
        sub(self.apply(d), self.t)
    }

    /// `self ∘ other` (apply `other` first).
    pub fn then_after(&self, other: &Affine) -> Affine {
        let mut m = [[0.0; 3]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, cell) in row.iter_mut().enumerate() {
                *cell = (0..3).map(|k| self.m[i][k] * other.m[k][j]).sum();
            }
        }
        Affine {
            m,
            t: self.apply(other.t),
        }
    }

    /// Determinant of the linear part (negative when it mirrors).
    pub fn det(&self) -> f64 {
        let m = &self.m;
        dot(m[0], cross(m[1], m[2]))
    }
}

/// Axis-aligned bounds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bounds {
    /// Minimum corner.
    pub min: V3,
    /// Maximum corner.
    pub max: V3,
}

/// A triangle mesh (one element may hold several closed solids).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<V3>,
    /// Triangles as indices into `positions`, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Appends another mesh.
    pub fn append(&mut self, other: &Mesh) {
        let base = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
    }

    /// Transforms in place (flips triangles if the map mirrors, so outside stays outside).
    pub fn transform(&mut self, a: &Affine) {
        for p in &mut self.positions {
            *p = a.apply(*p);
        }
        if a.det() < 0.0 {
            for t in &mut self.triangles {
                t.swap(1, 2);
            }
        }
    }

    /// Axis-aligned bounds, `None` when empty.
    pub fn bounds(&self) -> Option<Bounds> {
        let first = *self.positions.first()?;
        let mut b = Bounds {
            min: first,
            max: first,
        };
        for p in &self.positions {
            for (k, &c) in p.iter().enumerate() {
                b.min[k] = b.min[k].min(c);
                b.max[k] = b.max[k].max(c);
            }
        }
        Some(b)
    }

    /// Signed volume by the divergence theorem (positive for outward-facing closed meshes).
    /// First hit of the ray `origin + t dir` (t > `min_t`) with any triangle, either side:
    /// the distance `t` (in units of `dir`) and the unit normal of the triangle hit
    /// (Möller–Trumbore). Used for visibility from cameras (host: which element a pixel sees).
    pub fn ray_hit(&self, origin: V3, dir: V3, min_t: f64) -> Option<(f64, V3)> {
        let mut best: Option<(f64, V3)> = None;
        for tri in &self.triangles {
            let [a, b, c] = tri.map(|i| self.positions[i as usize]);
            let (e1, e2) = (sub(b, a), sub(c, a));
            let p = cross(dir, e2);
            let det = dot(e1, p);
            if det.abs() < 1e-12 {
                continue;
            }
            let inv = 1.0 / det;
            let s = sub(origin, a);
            let u = dot(s, p) * inv;
            if !(0.0..=1.0).contains(&u) {
                continue;
            }
            let q = cross(s, e1);
            let v = dot(dir, q) * inv;
            if v < 0.0 || u + v > 1.0 {
                continue;
            }
            let t = dot(e2, q) * inv;
            if t > min_t && best.is_none_or(|(bt, _)| t < bt) {
                if let Some(n) = normalize(cross(e1, e2)) {
                    best = Some((t, n));
                }
            }
        }
        best
    }

    pub fn signed_volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize]);
                dot(a, cross(b, c)) / 6.0
            })
            .sum()
    }

    /// Keeps the part where `dot(normal, p - point) >= 0` and closes the cut with caps.
    pub fn clip_by_plane(&self, point: V3, normal: V3) -> Mesh {
        let d: Vec<f64> = self
            .positions
            .iter()
            .map(|p| dot(normal, sub(*p, point)))
            .collect();
        let mut out = Mesh::default();
        // Directed cut segments (entry -> exit as seen by the cap).
        let mut segments: Vec<(V3, V3)> = Vec::new();
        let cut = |i: usize, j: usize| -> V3 {
            // Canonical order so both triangles sharing the edge compute the same point.
            let (i, j) = if i < j { (i, j) } else { (j, i) };
            let t = d[i] / (d[i] - d[j]);
            add(
                self.positions[i],
                scale(sub(self.positions[j], self.positions[i]), t),
            )
        };
        for tri in &self.triangles {
            let idx = tri.map(|i| i as usize);
            let mut poly: Vec<V3> = Vec::with_capacity(4);
            let (mut exit, mut entry) = (None, None);
            for k in 0..3 {
                let (i, j) = (idx[k], idx[(k + 1) % 3]);
                let (inside_i, inside_j) = (d[i] >= 0.0, d[j] >= 0.0);
                if inside_i {
                    poly.push(self.positions[i]);
                }
                if inside_i != inside_j {
                    let p = cut(i, j);
                    poly.push(p);
                    if inside_i {
                        exit = Some(p);
                    } else {
                        entry = Some(p);
                    }
                }
            }
            if let (Some(x), Some(e)) = (exit, entry) {
                segments.push((e, x));
            }
            if poly.len() >= 3 {
                let base = out.positions.len() as u32;
                out.positions.extend_from_slice(&poly);
                for k in 1..poly.len() as u32 - 1 {
                    out.triangles.push([base, base + k, base + k + 1]);
                }
            }
        }
        for cap in chain_loops(segments) {
            let base = out.positions.len() as u32;
            for t in triangulate_3d(&cap) {
                out.triangles.push(t.map(|i| base + i as u32));
            }
            out.positions.extend_from_slice(&cap);
        }
        out
    }
}

/// Chains directed segments end-to-start into closed loops (tolerance 1e-9 relative).
fn chain_loops(mut segments: Vec<(V3, V3)>) -> Vec<Vec<V3>> {
    let scale_len = segments
        .iter()
        .map(|(a, b)| norm(sub(*a, *b)))
        .fold(0.0, f64::max)
        .max(1e-9);
    let tol = scale_len * 1e-7;
    let mut loops = Vec::new();
    while let Some((start, mut end)) = segments.pop() {
        let mut poly = vec![start];
        while norm(sub(end, start)) > tol {
            let Some(k) = segments.iter().position(|(a, _)| norm(sub(*a, end)) <= tol) else {
                break;
            };
            let (a, b) = segments.swap_remove(k);
            poly.push(a);
            end = b;
        }
        if poly.len() >= 3 {
            loops.push(poly);
        }
    }
    loops
}

/// Triangulates a planar 3D polygon (Newell normal, projection, ear clipping); keeps winding.
pub fn triangulate_3d(poly: &[V3]) -> Vec<[usize; 3]> {
    let mut n = [0.0; 3];
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        n[0] += (a[1] - b[1]) * (a[2] + b[2]);
        n[1] += (a[2] - b[2]) * (a[0] + b[0]);
        n[2] += (a[0] - b[0]) * (a[1] + b[1]);
    }
    let axis = (0..3)
        .max_by(|&i, &j| n[i].abs().total_cmp(&n[j].abs()))
        .unwrap_or(2);
    let (u, v) = match axis {
        0 => (1, 2),
        1 => (2, 0),
        _ => (0, 1),
    };
    let pts: Vec<[f64; 2]> = poly.iter().map(|p| [p[u], p[v]]).collect();
    triangulate_2d(&pts)
}

fn area2(p: &[[f64; 2]]) -> f64 {
    (0..p.len())
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % p.len()]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum()
}

/// Ear-clipping triangulation of a simple polygon; triangles keep the input winding.
pub fn triangulate_2d(p: &[[f64; 2]]) -> Vec<[usize; 3]> {
    let n = p.len();
    if n < 3 {
        return Vec::new();
    }
    let ccw = area2(p) >= 0.0;
    // Work on a CCW index ring.
    let mut ring: Vec<usize> = if ccw {
        (0..n).collect()
    } else {
        (0..n).rev().collect()
    };
    let cross2 = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    };
    let mut tris = Vec::with_capacity(n - 2);
    let mut guard = 0;
    while ring.len() > 3 && guard < 10 * n * n {
        guard += 1;
        let m = ring.len();
        let mut clipped = false;
        for k in 0..m {
            let (ia, ib, ic) = (ring[(k + m - 1) % m], ring[k], ring[(k + 1) % m]);
            let (a, b, c) = (p[ia], p[ib], p[ic]);
            if cross2(a, b, c) <= 0.0 {
                continue; // reflex or degenerate
            }
            let contains = ring.iter().any(|&j| {
                j != ia
                    && j != ib
                    && j != ic
                    && cross2(a, b, p[j]) >= 0.0
                    && cross2(b, c, p[j]) >= 0.0
                    && cross2(c, a, p[j]) >= 0.0
            });
            if contains {
                continue;
            }
            tris.push([ia, ib, ic]);
            ring.remove(k);
            clipped = true;
            break;
        }
        if !clipped {
            // Degenerate rest (collinear points): drop the flattest vertex and go on.
            let k = (0..m)
                .min_by(|&x, &y| {
                    let f = |k: usize| {
                        cross2(p[ring[(k + m - 1) % m]], p[ring[k]], p[ring[(k + 1) % m]]).abs()
                    };
                    f(x).total_cmp(&f(y))
                })
                .unwrap_or(0);
            ring.remove(k);
        }
    }
    if ring.len() == 3 {
        tris.push([ring[0], ring[1], ring[2]]);
    }
    if !ccw {
        for t in &mut tris {
            t.swap(1, 2);
        }
    }
    tris
}

/// Extrudes a closed 2D profile (in the xy plane of the local frame) along `dir`.
pub fn extrude(profile: &[[f64; 2]], dir: V3) -> Mesh {
    let n = profile.len();
    let mut mesh = Mesh::default();
    if n < 3 {
        return mesh;
    }
    // Orient the profile CCW and the sweep so the solid's outside faces outward.
    let mut prof: Vec<[f64; 2]> = profile.to_vec();
    if area2(&prof) < 0.0 {
        prof.reverse();
    }
    let up = dir[2] >= 0.0;
    for q in &prof {
        mesh.positions.push([q[0], q[1], 0.0]);
    }
    for q in &prof {
        mesh.positions.push(add([q[0], q[1], 0.0], dir));
    }
    let caps = triangulate_2d(&prof);
    let n32 = n as u32;
    for t in &caps {
        let [a, b, c] = t.map(|i| i as u32);
        if up {
            mesh.triangles.push([a, c, b]); // bottom faces down
            mesh.triangles.push([a + n32, b + n32, c + n32]);
        } else {
            mesh.triangles.push([a, b, c]);
            mesh.triangles.push([a + n32, c + n32, b + n32]);
        }
    }
    for i in 0..n32 {
        let j = (i + 1) % n32;
        if up {
            mesh.triangles.push([i, j, j + n32]);
            mesh.triangles.push([i, j + n32, i + n32]);
        } else {
            mesh.triangles.push([i, j + n32, j]);
            mesh.triangles.push([i, i + n32, j + n32]);
        }
    }
    mesh
}

/// An axis-aligned box as a closed mesh.
pub fn box_mesh(min: V3, max: V3) -> Mesh {
    let prof = [
        [min[0], min[1]],
        [max[0], min[1]],
        [max[0], max[1]],
        [min[0], max[1]],
    ];
    let mut m = extrude(&prof, [0.0, 0.0, max[2] - min[2]]);
    m.transform(&Affine {
        t: [0.0, 0.0, min[2]],
        ..Affine::IDENTITY
    });
    m
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_ray_hits_the_nearest_face_of_a_box_and_misses_beside_it() {
        let m = box_mesh([0.0, 0.0, 0.0], [2.0, 1.0, 1.0]);
        let (t, n) = m.ray_hit([1.0, 0.5, 5.0], [0.0, 0.0, -1.0], 0.0).unwrap();
        assert!((t - 4.0).abs() < 1e-12);
        assert!((n[2].abs() - 1.0).abs() < 1e-12);
        assert!(m.ray_hit([3.0, 0.5, 5.0], [0.0, 0.0, -1.0], 0.0).is_none());
        // From inside, the far face (min_t excludes the start).
        let (t, _) = m.ray_hit([0.5, 0.5, 0.5], [1.0, 0.0, 0.0], 1e-9).unwrap();
        assert!((t - 1.5).abs() < 1e-12);
    }

    use super::*;

    #[test]
    fn box_volume_and_bounds() {
        // 2 x 3 x 4 = 24 m3.
        let m = box_mesh([1.0, 1.0, -1.0], [3.0, 4.0, 3.0]);
        assert!((m.signed_volume() - 24.0).abs() < 1e-12);
        let b = m.bounds().unwrap();
        assert_eq!(b.min, [1.0, 1.0, -1.0]);
        assert_eq!(b.max, [3.0, 4.0, 3.0]);
    }

    #[test]
    fn l_profile_extrusion_volume() {
        // L shape: 2x2 square minus the 1x1 upper-right corner = 3 m2, height 2 -> 6 m3.
        let prof = [
            [0.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [1.0, 1.0],
            [1.0, 2.0],
            [0.0, 2.0],
        ];
        let m = extrude(&prof, [0.0, 0.0, 2.0]);
        assert!((m.signed_volume() - 6.0).abs() < 1e-12);
        let mut r: Vec<_> = prof.to_vec();
        r.reverse();
        let m = extrude(&r, [0.0, 0.0, -2.0]);
        assert!((m.signed_volume() - 6.0).abs() < 1e-12);
    }

    #[test]
    fn clip_cube_diagonally() {
        // Unit cube cut by the plane x + z = 1 keeping x + z <= 1: a prism with triangle
        // cross-section (legs 1, 1) of area 1/2 and depth 1 -> volume 1/2.
        let m = box_mesh([0.0; 3], [1.0; 3]);
        let c = m.clip_by_plane([1.0, 0.0, 0.0], [-1.0, 0.0, -1.0]);
        assert!(
            (c.signed_volume() - 0.5).abs() < 1e-12,
            "{}",
            c.signed_volume()
        );
        // Horizontal cut at z = 0.25 keeping below: 0.25.
        let c = m.clip_by_plane([0.0, 0.0, 0.25], [0.0, 0.0, -1.0]);
        assert!((c.signed_volume() - 0.25).abs() < 1e-12);
    }

    #[test]
    fn mirror_keeps_volume_positive() {
        let mut m = box_mesh([0.0; 3], [1.0, 2.0, 3.0]);
        let mut a = Affine::IDENTITY;
        a.m[0][0] = -1.0;
        m.transform(&a);
        assert!((m.signed_volume() - 6.0).abs() < 1e-12);
    }
}
