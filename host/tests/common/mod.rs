//! Shared helpers of the host integration tests: a synthetic site (cameras on the corners of
//! a 40 × 30 m site), projection of known 3D objects into quantised detection boxes, and a
//! site config parsed from TOML.

#![allow(dead_code)] // each test binary uses a different subset

use nalgebra::Vector3;
use protocol::{CameraCalibration, Detection, Hello, Pose, QBox};
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// A camera for the synthetic site: `geometry::Camera` (the project's one camera model, lens
/// distortion included) at a pose.
#[derive(Debug, Clone)]
pub struct SynthCamera {
    pub width: u32,
    pub height: u32,
    pub camera: geometry::Camera,
    pub site_from_camera: geometry::Iso3,
}

impl SynthCamera {
    /// Looking from `eye` at `target` (OpenCV camera: x right, y down, z forward), pinhole.
    pub fn look_at(
        eye: Vector3<f64>,
        target: Vector3<f64>,
        width: u32,
        height: u32,
        f_px: f64,
    ) -> Self {
        Self::with_lens(eye, target, width, height, f_px, [0.0; 5])
    }

    /// Like [`SynthCamera::look_at`] with Brown–Conrady distortion `[k1, k2, p1, p2, k3]`:
    /// detections are then in raw (distorted) pixels and Hello carries the lens.
    pub fn with_lens(
        eye: Vector3<f64>,
        target: Vector3<f64>,
        width: u32,
        height: u32,
        f_px: f64,
        distortion: [f64; 5],
    ) -> Self {
        let site_from_camera =
            geometry::transform::look_at(eye, target).expect("eye and target differ");
        let camera = geometry::Camera::new(
            width,
            height,
            geometry::Intrinsics {
                fx: f_px,
                fy: f_px,
                cx: (width as f64 - 1.0) / 2.0,
                cy: (height as f64 - 1.0) / 2.0,
            },
            geometry::Distortion::from_array(distortion),
        );
        Self {
            width,
            height,
            camera,
            site_from_camera,
        }
    }

    pub fn calibration(&self) -> CameraCalibration {
        let q = self.site_from_camera.rotation.quaternion();
        let t = self.site_from_camera.translation.vector;
        let k = self.camera.k;
        CameraCalibration {
            width: self.width,
            height: self.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            distortion: self.camera.dist.to_array(),
            site_from_camera: Some(Pose {
                translation_m: [t.x, t.y, t.z],
                rotation_wxyz: [q.w, q.i, q.j, q.k],
            }),
        }
    }

    /// Pixel-centre coordinates (raw image, through the lens) of a site point, None behind
    /// or outside the image.
    pub fn project(&self, p: &Vector3<f64>) -> Option<(f64, f64)> {
        let c = self.site_from_camera.inverse_transform_point(&(*p).into());
        if c.z <= 0.1 {
            return None;
        }
        let px = self.camera.project(&c.coords)?;
        let (u, v) = (px.x, px.y);
        (u > -0.5 && v > -0.5 && u < self.width as f64 - 0.5 && v < self.height as f64 - 0.5)
            .then_some((u, v))
    }

    fn q(&self, u: f64, v: f64) -> (u16, u16) {
        let qx = ((u + 0.5) / self.width as f64 * 65535.0)
            .round()
            .clamp(0.0, 65535.0) as u16;
        let qy = ((v + 0.5) / self.height as f64 * 65535.0)
            .round()
            .clamp(0.0, 65535.0) as u16;
        (qx, qy)
    }

    /// Detection box of a vertical cylinder (radius, height) standing at `ground`, with
    /// Gaussian noise of `noise_px` on the box centre (and independent on its size).
    pub fn detect_cylinder(
        &self,
        class: u8,
        ground: Vector3<f64>,
        radius_m: f64,
        height_m: f64,
        noise_px: f64,
        rng: &mut impl Rng,
    ) -> Option<Detection> {
        let mut us = Vec::new();
        let mut vs = Vec::new();
        for k in 0..24 {
            let a = k as f64 / 24.0 * std::f64::consts::TAU;
            for z in [0.0, height_m] {
                let p = ground + Vector3::new(radius_m * a.cos(), radius_m * a.sin(), z);
                let (u, v) = self.project(&p)?;
                us.push(u);
                vs.push(v);
            }
        }
        let (u0, u1) = (
            us.iter().cloned().fold(f64::MAX, f64::min),
            us.iter().cloned().fold(f64::MIN, f64::max),
        );
        let (v0, v1) = (
            vs.iter().cloned().fold(f64::MAX, f64::min),
            vs.iter().cloned().fold(f64::MIN, f64::max),
        );
        let n = Normal::new(0.0, noise_px.max(1e-9)).ok()?;
        let (du, dv) = (n.sample(rng), n.sample(rng));
        let (a, b) = self.q(u0 + du, v0 + dv);
        let (c, d) = self.q(u1 + du, v1 + dv);
        Some(Detection {
            class,
            score: 230,
            bbox: QBox([a, b, c, d]),
        })
    }
}

/// The four corner cameras (6 m masts) of a 40 × 30 m site, looking at its centre.
pub fn corner_cameras() -> Vec<SynthCamera> {
    let target = Vector3::new(20.0, 15.0, 0.0);
    [(0.0, 0.0), (40.0, 0.0), (40.0, 30.0), (0.0, 30.0)]
        .iter()
        .map(|&(x, y)| SynthCamera::look_at(Vector3::new(x, y, 6.0), target, 1920, 1080, 1000.0))
        .collect()
}

/// A Hello for a box whose RGB camera is `rgb` (and IR `ir`, or a copy of RGB).
pub fn hello(device: u16, rgb: &SynthCamera, ir: Option<&SynthCamera>, classes: &[&str]) -> Hello {
    Hello {
        device,
        protocol_version: protocol::PROTOCOL_VERSION,
        software_version: "test".into(),
        rgb: rgb.calibration(),
        ir: ir.unwrap_or(rgb).calibration(),
        classes: classes.iter().map(|s| s.to_string()).collect(),
        time_us: 0,
    }
}

/// What box `d` holds (its derived test key and the host's public key).
pub fn key(d: u16) -> protocol::session::BoxKeys {
    site::keys::derived_box_keys(0, d)
}

/// Host options on `clock` with the derived test keys: boxes 1..=64 enrolled.
pub fn host_options(clock: protocol::time::SharedClock) -> host::HostOptions {
    host::HostOptions {
        host_secret: Some(site::keys::derived_host_secret(0)),
        registry: Some(site::keys::derived_registry(0, 1..=64)),
        ..host::HostOptions::new(clock)
    }
}

/// A site config with `n` devices numbered 1..=n (keys [`key`]; placeholder cameras: the
/// tests send real calibrations and poses in Hello, which the host prefers).
pub fn site_config(n: u16, extra: &str) -> site::SiteConfig {
    let mut s =
        String::from("[site]\nid = \"test-site\"\norigin_lat_deg = 47.0\norigin_lon_deg = 8.0\n");
    s.push_str(extra);
    let cam = "width = 1920\nheight = 1080\nfx = 1000.0\nfy = 1000.0\ncx = 959.5\ncy = 539.5\nk1 = 0.0\nk2 = 0.0\np1 = 0.0\np2 = 0.0\nk3 = 0.0\nposition_m = [0.0, 0.0, 6.0]\nyaw_deg = 45.0\npitch_deg = -10.0\nroll_deg = 0.0\n";
    for d in 1..=n {
        s.push_str(&format!(
            "\n[[devices]]\nid = {d}\nname = \"box-{d}\"\nlink = {{ tcp = \"127.0.0.1:7700\" }}\n[devices.rgb]\n{cam}[devices.ir]\n{cam}"
        ));
    }
    s.parse()
        .unwrap_or_else(|e| panic!("test site config does not parse: {e}\n{s}"))
}
