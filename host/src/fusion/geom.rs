//! Ray geometry in the site frame: rays through quantised pixels (through `geometry::Camera`),
//! ray–ray distance and weighted N-view triangulation with a covariance from the ray
//! information (each ray constrains the two directions across it with std `range · σ_angle`).
//! Ground fixes intersect rays with the site's terrain (`geometry::terrain`).

use geometry::Camera;
use nalgebra::{Isometry3, Matrix3, Point2, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A half-line in the site frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Camera centre, site frame, metres.
    pub origin_m: Vector3<f64>,
    /// Unit direction, site frame.
    pub dir: Vector3<f64>,
}

impl Ray {
    /// Point at distance `t_m` along the ray.
    pub fn at(&self, t_m: f64) -> Vector3<f64> {
        self.origin_m + self.dir * t_m
    }

    /// Signed distance along the ray of the foot of the perpendicular from `p`.
    pub fn along(&self, p: &Vector3<f64>) -> f64 {
        (p - self.origin_m).dot(&self.dir)
    }

    /// Perpendicular distance from `p` to the ray's line, metres.
    pub fn distance_to(&self, p: &Vector3<f64>) -> f64 {
        let d = p - self.origin_m;
        (d - self.dir * d.dot(&self.dir)).norm()
    }
}

/// One camera of the site as the host sees it: its model (`geometry::Camera`, the one camera
/// model of the project, distortion included) and its pose in the site frame.
///
/// Pixel convention (matches `protocol::Detection::bbox`): a quantised coordinate `q` in
/// 0..=65535 maps to the image edge position `q / 65535 · width`; OpenCV pixel-centre
/// coordinates are that minus 0.5. Boxes come in the image whose intrinsics the box sent in
/// `Hello` (undistorted images have zero distortion there; a box that reports raw pixels
/// sends its lens, and the rays honour it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewGeom {
    pub camera: Camera,
    pub site_from_camera: Isometry3<f64>,
}

impl ViewGeom {
    /// Pixel-centre coordinates of a quantised normalised point.
    pub fn pixel_from_quantised(&self, qx: f64, qy: f64) -> (f64, f64) {
        (
            qx / 65535.0 * self.camera.width as f64 - 0.5,
            qy / 65535.0 * self.camera.height as f64 - 0.5,
        )
    }

    /// Quantised normalised coordinates of a pixel-centre coordinate (inverse of
    /// [`ViewGeom::pixel_from_quantised`], unclamped).
    pub fn quantised_from_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        (
            (u + 0.5) / self.camera.width as f64 * 65535.0,
            (v + 0.5) / self.camera.height as f64 * 65535.0,
        )
    }

    /// Site-frame ray through a pixel-centre coordinate (through the lens model).
    pub fn ray_through_pixel(&self, u: f64, v: f64) -> Ray {
        let dir_in_camera = self.camera.unproject(&Point2::new(u, v));
        Ray {
            origin_m: self.site_from_camera.translation.vector,
            dir: (self.site_from_camera.rotation * dir_in_camera).normalize(),
        }
    }

    /// Site-frame ray through a quantised normalised point.
    pub fn ray_through_quantised(&self, qx: f64, qy: f64) -> Ray {
        let (u, v) = self.pixel_from_quantised(qx, qy);
        self.ray_through_pixel(u, v)
    }

    /// The bearing of a box `[x0, y0, x1, y1]` (quantised): the ray halving the angle
    /// between the rays through its two side edges on its middle row. The ray through the
    /// middle *column* is not that for a box off the image centre (a pinhole's columns are
    /// not evenly spaced in angle): on a wide object (a 2.6 m transformer 25–40 m from a
    /// tilted corner camera) the two differ by centimetres, always towards the near cameras.
    pub fn box_centre_ray(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Ray {
        let v = (y0 + y1) / 2.0;
        let (l, r) = (
            self.ray_through_quantised(x0, v),
            self.ray_through_quantised(x1, v),
        );
        let sum = l.dir + r.dir;
        Ray {
            origin_m: l.origin_m,
            // Opposite side rays (a 180° box) have no bisector: the middle column then.
            dir: sum
                .try_normalize(1e-12)
                .unwrap_or_else(|| self.ray_through_quantised((x0 + x1) / 2.0, v).dir),
        }
    }

    /// Pixel-centre coordinates of a site point, `None` behind the camera.
    pub fn project(&self, point_in_site: &Vector3<f64>) -> Option<(f64, f64)> {
        let p = self
            .camera
            .project_world(&self.site_from_camera.inverse(), point_in_site)?;
        Some((p.x, p.y))
    }

    /// Angular std of one pixel of noise at the image centre, radians.
    pub fn rad_per_px(&self) -> f64 {
        1.0 / self.camera.k.fx.abs().max(self.camera.k.fy.abs()).max(1e-9)
    }

    /// Horizontal field of view of the pinhole part, degrees.
    pub fn hfov_deg(&self) -> f64 {
        2.0 * (self.camera.width as f64 / (2.0 * self.camera.k.fx.abs().max(1e-9)))
            .atan()
            .to_degrees()
    }
}

/// Site pose from the wire representation (translation, quaternion w x y z, normalised).
pub fn iso_from_wire(translation_m: [f64; 3], rotation_wxyz: [f64; 4]) -> Option<Isometry3<f64>> {
    let [w, x, y, z] = rotation_wxyz;
    let q = Quaternion::new(w, x, y, z);
    if q.norm().is_nan() || q.norm() <= 1e-9 || translation_m.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::from(Vector3::from(translation_m)),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// Closest approach of two rays' lines: (distance, midpoint, t_a, t_b).
pub fn ray_ray(a: &Ray, b: &Ray) -> (f64, Vector3<f64>, f64, f64) {
    let w0 = a.origin_m - b.origin_m;
    let bb = a.dir.dot(&b.dir);
    let d = a.dir.dot(&w0);
    let e = b.dir.dot(&w0);
    let denom = 1.0 - bb * bb;
    let (ta, tb) = if denom.abs() < 1e-12 {
        (0.0, e)
    } else {
        ((bb * e - d) / denom, (e - bb * d) / denom)
    };
    let pa = a.at(ta);
    let pb = b.at(tb);
    ((pa - pb).norm(), (pa + pb) * 0.5, ta, tb)
}

/// Angle between two ray directions, degrees.
pub fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.dot(b).clamp(-1.0, 1.0).acos().to_degrees()
}

/// A triangulated point with its quality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangulated {
    pub point_m: Vector3<f64>,
    /// Covariance of the point, m² (from the rays' information).
    pub cov_m2: Matrix3<f64>,
    /// Largest pairwise intersection angle, degrees.
    pub max_angle_deg: f64,
    /// RMS perpendicular distance of the point to the rays, metres.
    pub rms_residual_m: f64,
}

/// Information matrix of one ray at range `range_m` with angular std `sigma_rad`.
pub fn ray_information(ray: &Ray, range_m: f64, sigma_rad: f64) -> Matrix3<f64> {
    let s = (range_m.max(0.1) * sigma_rad).max(1e-6);
    (Matrix3::identity() - ray.dir * ray.dir.transpose()) / (s * s)
}

/// Weighted least-squares intersection of ≥ 2 rays, reweighted once by 1/range² so that it
/// approximates the reprojection-error optimum. Rejects sharp intersections (largest
/// pairwise angle below `min_angle_deg`, S2 §4.4) and points behind any camera.
pub fn triangulate(rays: &[(Ray, f64)], min_angle_deg: f64) -> Option<Triangulated> {
    if rays.len() < 2 {
        return None;
    }
    let mut max_angle = 0.0f64;
    for i in 0..rays.len() {
        for j in i + 1..rays.len() {
            max_angle = max_angle.max(angle_deg(&rays[i].0.dir, &rays[j].0.dir));
        }
    }
    if max_angle < min_angle_deg {
        return None;
    }
    let solve = |ranges: Option<&[f64]>| -> Option<(Vector3<f64>, Matrix3<f64>)> {
        let mut a = Matrix3::zeros();
        let mut b = Vector3::zeros();
        for (i, (ray, sigma)) in rays.iter().enumerate() {
            let range = ranges.map(|r| r[i]).unwrap_or(1.0);
            let info = ray_information(ray, range, *sigma);
            a += info;
            b += info * ray.origin_m;
        }
        let inv = a.try_inverse()?;
        Some((inv * b, inv))
    };
    let (p0, _) = solve(None)?;
    let ranges: Vec<f64> = rays.iter().map(|(r, _)| r.along(&p0).max(0.1)).collect();
    let (p, cov) = solve(Some(&ranges))?;
    if rays.iter().any(|(r, _)| r.along(&p) <= 0.0) || !p.iter().all(|v| v.is_finite()) {
        return None;
    }
    let rms = (rays
        .iter()
        .map(|(r, _)| r.distance_to(&p).powi(2))
        .sum::<f64>()
        / rays.len() as f64)
        .sqrt();
    Some(Triangulated {
        point_m: p,
        cov_m2: cov,
        max_angle_deg: max_angle,
        rms_residual_m: rms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A camera at `eye` looking at `target` (z forward, y down, x right).
    pub fn look_at(
        eye: Vector3<f64>,
        target: Vector3<f64>,
        width: u32,
        height: u32,
        fx: f64,
    ) -> ViewGeom {
        let z = (target - eye).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let rot = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        ViewGeom {
            camera: Camera::new(
                width,
                height,
                geometry::Intrinsics {
                    fx,
                    fy: fx,
                    cx: (width as f64 - 1.0) / 2.0,
                    cy: (height as f64 - 1.0) / 2.0,
                },
                geometry::Distortion::default(),
            ),
            site_from_camera: Isometry3::from_parts(
                Translation3::from(eye),
                UnitQuaternion::from_rotation_matrix(&rot),
            ),
        }
    }

    #[test]
    fn quantised_round_trip_and_ray_hits_point() {
        let cam = look_at(
            Vector3::new(0.0, 0.0, 6.0),
            Vector3::new(20.0, 15.0, 0.0),
            1920,
            1080,
            1000.0,
        );
        let p = Vector3::new(12.0, 7.0, 0.9);
        let (u, v) = cam.project(&p).unwrap();
        let (qx, qy) = cam.quantised_from_pixel(u, v);
        let ray = cam.ray_through_quantised(qx, qy);
        assert!(ray.distance_to(&p) < 1e-9);
    }

    #[test]
    fn a_box_centre_ray_halves_the_angle_of_its_sides() {
        let cam = look_at(
            Vector3::new(0.0, 0.0, 6.0),
            Vector3::new(20.0, 15.0, 0.0),
            1280,
            720,
            760.0,
        );
        let q = |u: f64, v: f64| cam.quantised_from_pixel(u, v);
        // A box towards the image's right edge: its middle column is not its middle angle.
        let ((x0, y0), (x1, y1)) = (q(900.0, 300.0), q(1200.0, 420.0));
        let c = cam.box_centre_ray(x0, y0, x1, y1);
        let v = (y0 + y1) / 2.0;
        let (l, r) = (
            cam.ray_through_quantised(x0, v),
            cam.ray_through_quantised(x1, v),
        );
        assert!((c.dir.angle(&l.dir) - c.dir.angle(&r.dir)).abs() < 1e-12);
        let column = cam.ray_through_quantised((x0 + x1) / 2.0, v);
        assert!(
            c.dir.angle(&column.dir) > 1e-3,
            "the two coincide off-centre"
        );
        // A box centred on the principal point: both are the optical axis.
        let ((x0, y0), (x1, y1)) = (q(539.5, 259.5), q(739.5, 459.5));
        let c = cam.box_centre_ray(x0, y0, x1, y1);
        let column = cam.ray_through_quantised((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        assert!(c.dir.angle(&column.dir) < 1e-9);
    }

    #[test]
    fn sharp_intersections_are_rejected() {
        let a = Ray {
            origin_m: Vector3::zeros(),
            dir: Vector3::x(),
        };
        let b = Ray {
            origin_m: Vector3::new(0.0, 0.01, 0.0),
            dir: Vector3::new(1.0, -0.0001, 0.0).normalize(),
        };
        assert!(triangulate(&[(a, 1e-3), (b, 1e-3)], 2.0).is_none());
    }

    proptest! {
        #[test]
        fn exact_rays_triangulate_exactly(px in -10.0f64..10.0, py in -10.0f64..10.0, pz in 0.0f64..3.0, n in 2usize..5) {
            let p = Vector3::new(px, py, pz);
            let eyes = [Vector3::new(-20.0, -15.0, 6.0), Vector3::new(20.0, -15.0, 6.0), Vector3::new(20.0, 15.0, 6.0), Vector3::new(-20.0, 15.0, 6.0)];
            let rays: Vec<(Ray, f64)> = eyes[..n].iter().map(|e| (Ray { origin_m: *e, dir: (p - e).normalize() }, 1e-3)).collect();
            let t = triangulate(&rays, 2.0).unwrap();
            prop_assert!((t.point_m - p).norm() < 1e-6);
            let (d, mid, _, _) = ray_ray(&rays[0].0, &rays[1].0);
            prop_assert!(d < 1e-6 && (mid - p).norm() < 1e-6);
        }
    }
}
