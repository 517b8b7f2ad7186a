//! Pinhole camera with Brown–Conrady distortion: projection and iterative unprojection.

use nalgebra::{Point2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Focal lengths and principal point in pixels (OpenCV's camera matrix K).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Brown–Conrady distortion coefficients in OpenCV's order.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// From OpenCV's `[k1, k2, p1, p2, k3]` array.
    pub fn from_array(d: [f64; 5]) -> Self {
        Self { k1: d[0], k2: d[1], p1: d[2], p2: d[3], k3: d[4] }
    }

    /// As OpenCV's `[k1, k2, p1, p2, k3]` array.
    pub fn to_array(self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// Applies the distortion to an ideal normalised image point (x/z, y/z).
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        Vector2::new(xd, yd)
    }

    /// Inverts [`Distortion::distort`] by fixed-point iteration until the step is below
    /// `1e-14` (or 100 iterations), i.e. OpenCV's `undistortPoints` run to convergence.
    pub fn undistort(&self, pd: Vector2<f64>) -> Vector2<f64> {
        let mut p = pd;
        for _ in 0..100 {
            let (x, y) = (p.x, p.y);
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            let next = Vector2::new((pd.x - dx) / radial, (pd.y - dy) / radial);
            let step = (next - p).norm();
            p = next;
            if step < 1e-14 {
                break;
            }
        }
        p
    }
}

/// A calibrated camera: image size, intrinsics and distortion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub k: Intrinsics,
    pub dist: Distortion,
}

impl Camera {
    /// Projects a point in the camera frame (z forward) to distorted pixels; `None` behind
    /// the camera.
    pub fn project(&self, point_in_camera: &Vector3<f64>) -> Option<Point2<f64>> {
        if point_in_camera.z <= 0.0 {
            return None;
        }
        let n = Vector2::new(
            point_in_camera.x / point_in_camera.z,
            point_in_camera.y / point_in_camera.z,
        );
        Some(self.pixel_from_normalized(self.dist.distort(n)))
    }

    /// Unit ray in the camera frame through a distorted pixel.
    pub fn unproject(&self, pixel: &Point2<f64>) -> Vector3<f64> {
        let n = self.undistort_to_normalized(pixel);
        Vector3::new(n.x, n.y, 1.0).normalize()
    }

    /// Ideal normalised coordinates (x/z, y/z) of a distorted pixel.
    pub fn undistort_to_normalized(&self, pixel: &Point2<f64>) -> Vector2<f64> {
        let pd = Vector2::new((pixel.x - self.k.cx) / self.k.fx, (pixel.y - self.k.cy) / self.k.fy);
        self.dist.undistort(pd)
    }

    /// Pixel of a (distorted or ideal) normalised coordinate through K.
    pub fn pixel_from_normalized(&self, n: Vector2<f64>) -> Point2<f64> {
        Point2::new(self.k.fx * n.x + self.k.cx, self.k.fy * n.y + self.k.cy)
    }
}
