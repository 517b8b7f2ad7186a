//! Camera boxes (`[[devices]]`): id, name, the link the box connects over, its edge
//! pipeline settings, and the calibration and pose of its two cameras.
//!
//! Each camera takes its eleven intrinsics (`width, height, fx, fy, cx, cy, k1, k2, p1, p2,
//! k3`) inline or from `calibration_file` (an `[intrinsics]` table, as written by `edge
//! calibrate intrinsics --out`), and a pose: `position_m = [x, y, z]` with `yaw_deg`,
//! `pitch_deg`, `roll_deg` in the site frame (geometry::transform's convention: yaw = compass
//! heading, pitch up positive), or `pose = "moving"` for a unit whose rig pose arrives with
//! every frame — then position and angles (default 0) place the camera in the rig frame.

use std::path::{Path, PathBuf};

use geometry::transform::site_from_camera_ypr;
use geometry::{Camera, Distortion, Intrinsics, Iso3};
use protocol::{CameraCalibration, DeviceId, Pose};
use serde::Deserialize;

use crate::SiteError;

/// Default serial baud rate.
pub const DEFAULT_BAUD: u32 = 115_200;

/// One camera box as the site knows it.
#[derive(Debug, Clone)]
pub struct DeviceConfig {
    /// Numeric id used on the wire.
    pub id: DeviceId,
    /// Human name, e.g. `box-north` (unique).
    pub name: String,
    /// How the box reaches the host.
    pub link: LinkConfig,
    /// The visible-light camera.
    pub rgb: CameraConfig,
    /// The infrared camera.
    pub ir: CameraConfig,
    /// The box's pipeline settings (`[devices.edge]`).
    pub edge: crate::edge::EdgeSettings,
}

/// The address a box connects to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkConfig {
    /// `{ tcp = "host:port" }`.
    Tcp {
        /// `host:port` of the host's listener.
        addr: String,
    },
    /// `{ serial = "/dev/ttyUSB0", baud = 115200 }`.
    Serial {
        /// Serial device path on the box.
        path: String,
        /// Baud rate (default [`DEFAULT_BAUD`]).
        baud: u32,
    },
}

impl LinkConfig {
    /// Opens this link from the box side (TCP connect, or opening the serial port).
    pub async fn connect(&self) -> Result<protocol::link::Link, protocol::link::LinkError> {
        match self {
            Self::Tcp { addr } => protocol::link::Link::connect_tcp(addr.as_str()).await,
            Self::Serial { path, baud } => protocol::link::Link::open_serial(path, *baud),
        }
    }
}

/// One camera: model and mounting.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// Image size, intrinsics and distortion.
    pub camera: Camera,
    /// The calibration file it came from (resolved path), if any.
    pub calibration_file: Option<PathBuf>,
    /// Position, metres: in the site frame for a fixed box, in the rig frame for a moving one.
    pub position_m: [f64; 3],
    /// Compass heading of the optical axis, degrees (see `geometry::transform`).
    pub yaw_deg: f64,
    /// Elevation of the optical axis, degrees, positive up.
    pub pitch_deg: f64,
    /// Roll about the optical axis, degrees, positive clockwise seen from behind.
    pub roll_deg: f64,
    /// The box moves: its rig pose arrives with every frame.
    pub moving: bool,
}

impl CameraConfig {
    /// The pose given by position and angles: `site_from_camera` for a fixed box,
    /// `rig_from_camera` for a moving one.
    pub fn parent_from_camera(&self) -> Iso3 {
        let [x, y, z] = self.position_m;
        site_from_camera_ypr(
            geometry::nalgebra::Vector3::new(x, y, z),
            self.yaw_deg,
            self.pitch_deg,
            self.roll_deg,
        )
    }

    /// Pose of the camera in the site frame; `None` for a moving box (use the per-frame rig
    /// pose with [`CameraConfig::parent_from_camera`] as `rig_from_camera`).
    pub fn site_from_camera(&self) -> Option<Iso3> {
        (!self.moving).then(|| self.parent_from_camera())
    }

    /// The calibration as carried in `Hello` (pose only for a fixed box).
    pub fn to_calibration(&self) -> CameraCalibration {
        let c = &self.camera;
        CameraCalibration {
            width: c.width,
            height: c.height,
            fx: c.k.fx,
            fy: c.k.fy,
            cx: c.k.cx,
            cy: c.k.cy,
            distortion: c.dist.to_array(),
            site_from_camera: self.site_from_camera().map(|iso| pose_from_iso(&iso)),
        }
    }
}

/// A wire pose from an isometry (translation in metres, quaternion `[w, x, y, z]`).
pub fn pose_from_iso(iso: &Iso3) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    Pose {
        translation_m: [t.x, t.y, t.z],
        rotation_wxyz: [q.w, q.i, q.j, q.k],
    }
}

impl DeviceConfig {
    /// The RGB camera model.
    pub fn rgb_camera(&self) -> Camera {
        self.rgb.camera
    }

    /// The IR camera model.
    pub fn ir_camera(&self) -> Camera {
        self.ir.camera
    }

    /// Pose of the RGB camera in the site frame (`None` for a moving box).
    pub fn site_from_rgb(&self) -> Option<Iso3> {
        self.rgb.site_from_camera()
    }

    /// Pose of the IR camera in the site frame (`None` for a moving box).
    pub fn site_from_ir(&self) -> Option<Iso3> {
        self.ir.site_from_camera()
    }

    /// The `Hello` this box introduces itself with: its id, both calibrations and the site
    /// class list of its edge settings.
    pub fn hello(&self, software_version: &str, time_us: u64) -> protocol::Hello {
        protocol::Hello {
            device: self.id,
            protocol_version: protocol::PROTOCOL_VERSION,
            software_version: software_version.into(),
            rgb: self.rgb.to_calibration(),
            ir: self.ir.to_calibration(),
            classes: self.edge.classes.clone(),
            time_us,
        }
    }

    /// Whether the box moves (either camera has `pose = "moving"`).
    pub fn is_moving(&self) -> bool {
        self.rgb.moving || self.ir.moving
    }
}

/// `[[devices]]` as written in the file (before calibration files are read).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawDevice {
    id: DeviceId,
    name: String,
    /// Protocol 2's shared key: refused with a pointer to `host keys enrol`.
    key_hex: Option<String>,
    link: RawLink,
    rgb: RawCamera,
    ir: RawCamera,
    #[serde(default)]
    edge: crate::edge::EdgeSettings,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLink {
    tcp: Option<String>,
    serial: Option<String>,
    baud: Option<u32>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
enum PoseKind {
    Moving,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCamera {
    width: Option<u32>,
    height: Option<u32>,
    fx: Option<f64>,
    fy: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    k1: Option<f64>,
    k2: Option<f64>,
    p1: Option<f64>,
    p2: Option<f64>,
    k3: Option<f64>,
    calibration_file: Option<PathBuf>,
    position_m: Option<[f64; 3]>,
    yaw_deg: Option<f64>,
    pitch_deg: Option<f64>,
    roll_deg: Option<f64>,
    pose: Option<PoseKind>,
}

/// The `[intrinsics]` table of a calibration file: exactly these eleven keys.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
struct IntrinsicsTable {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    k1: f64,
    k2: f64,
    p1: f64,
    p2: f64,
    k3: f64,
}

/// A calibration file: the `[intrinsics]` table; other tables (quality, …) are ignored.
#[derive(Debug, Clone, Deserialize)]
struct CalibrationFile {
    intrinsics: IntrinsicsTable,
}

impl IntrinsicsTable {
    fn camera(&self) -> Camera {
        Camera::new(
            self.width,
            self.height,
            Intrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            },
            Distortion::from_array([self.k1, self.k2, self.p1, self.p2, self.k3]),
        )
    }
}

impl RawDevice {
    pub(crate) fn id(&self) -> DeviceId {
        self.id
    }

    pub(crate) fn name(&self) -> &str {
        &self.name
    }

    /// Resolves links and cameras; `field` is this device's path (`devices[2]`), `base` the
    /// folder calibration files are relative to, `file` the site file for messages.
    pub(crate) fn resolve(
        self,
        field: &str,
        base: &Path,
        file: &Path,
    ) -> Result<DeviceConfig, SiteError> {
        let invalid = |sub: &str, message: String| SiteError::Invalid {
            path: file.to_path_buf(),
            field: format!("{field}.{sub}"),
            message,
        };
        if self.key_hex.is_some() {
            return Err(invalid(
                "key_hex",
                "shared device keys are gone since protocol 3: delete key_hex and enrol the \
                 box with `host keys enrol` (its secret goes in its own key file, the host \
                 keeps only its public key in the registry named by [keys])"
                    .into(),
            ));
        }
        let link = match (self.link.tcp, self.link.serial, self.link.baud) {
            (Some(addr), None, None) => LinkConfig::Tcp { addr },
            (None, Some(path), baud) => LinkConfig::Serial {
                path,
                baud: baud.unwrap_or(DEFAULT_BAUD),
            },
            (Some(_), None, Some(_)) => {
                return Err(invalid(
                    "link.baud",
                    "baud only applies to a serial link".into(),
                ))
            }
            _ => {
                return Err(invalid(
                    "link",
                    "expected exactly one of `tcp = \"host:port\"` or `serial = \"/dev/…\"`".into(),
                ))
            }
        };
        if self.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty".into()));
        }
        let rgb = resolve_camera(self.rgb, &format!("{field}.rgb"), base, file)?;
        let ir = resolve_camera(self.ir, &format!("{field}.ir"), base, file)?;
        Ok(DeviceConfig {
            id: self.id,
            name: self.name,
            link,
            rgb,
            ir,
            edge: self.edge,
        })
    }
}

fn resolve_camera(
    raw: RawCamera,
    field: &str,
    base: &Path,
    file: &Path,
) -> Result<CameraConfig, SiteError> {
    let invalid = |sub: &str, message: String| SiteError::Invalid {
        path: file.to_path_buf(),
        field: format!("{field}.{sub}"),
        message,
    };
    let inline = [
        ("width", raw.width.map(f64::from)),
        ("height", raw.height.map(f64::from)),
        ("fx", raw.fx),
        ("fy", raw.fy),
        ("cx", raw.cx),
        ("cy", raw.cy),
        ("k1", raw.k1),
        ("k2", raw.k2),
        ("p1", raw.p1),
        ("p2", raw.p2),
        ("k3", raw.k3),
    ];
    let (camera, calibration_file) = match &raw.calibration_file {
        Some(rel) => {
            if let Some((name, _)) = inline.iter().find(|(_, v)| v.is_some()) {
                return Err(invalid(
                    name,
                    "give the intrinsics inline or `calibration_file`, not both".into(),
                ));
            }
            let resolved = base.join(rel);
            let text = std::fs::read_to_string(&resolved).map_err(|e| {
                invalid(
                    "calibration_file",
                    format!("cannot read {}: {e}", resolved.display()),
                )
            })?;
            let table: CalibrationFile = crate::parse_toml(&text, &resolved)?;
            (table.intrinsics.camera(), Some(resolved))
        }
        None => {
            if let Some((name, _)) = inline.iter().find(|(_, v)| v.is_none()) {
                return Err(invalid(
                    name,
                    "missing: expected the eleven intrinsics width, height, fx, fy, cx, cy, k1, k2, p1, p2, k3 \
                     inline, or `calibration_file = \"path.toml\"`"
                        .into(),
                ));
            }
            let v = |x: Option<f64>| x.unwrap_or_default();
            let table = IntrinsicsTable {
                width: raw.width.unwrap_or_default(),
                height: raw.height.unwrap_or_default(),
                fx: v(raw.fx),
                fy: v(raw.fy),
                cx: v(raw.cx),
                cy: v(raw.cy),
                k1: v(raw.k1),
                k2: v(raw.k2),
                p1: v(raw.p1),
                p2: v(raw.p2),
                k3: v(raw.k3),
            };
            (table.camera(), None)
        }
    };
    let check = |sub: &str, ok: bool, message: &str| -> Result<(), SiteError> {
        if ok {
            return Ok(());
        }
        let mut message = message.to_string();
        if let Some(f) = &calibration_file {
            message.push_str(&format!(" (from {})", f.display()));
        }
        Err(invalid(sub, message))
    };
    check(
        "width",
        camera.width > 0,
        "expected an image width > 0 pixels",
    )?;
    check(
        "height",
        camera.height > 0,
        "expected an image height > 0 pixels",
    )?;
    check(
        "fx",
        camera.k.fx.is_finite() && camera.k.fx > 0.0,
        "expected a focal length > 0 pixels",
    )?;
    check(
        "fy",
        camera.k.fy.is_finite() && camera.k.fy > 0.0,
        "expected a focal length > 0 pixels",
    )?;
    let finite = [camera.k.cx, camera.k.cy]
        .into_iter()
        .chain(camera.dist.to_array())
        .all(f64::is_finite);
    check(
        "cx",
        finite,
        "expected finite principal point and distortion coefficients",
    )?;

    let moving = raw.pose == Some(PoseKind::Moving);
    let position_m = match raw.position_m {
        Some(p) => p,
        None if moving => [0.0; 3],
        None => {
            return Err(invalid(
                "position_m",
                "missing: expected `position_m = [x, y, z]` (metres, site frame) or `pose = \"moving\"`".into(),
            ))
        }
    };
    let angles = [raw.yaw_deg, raw.pitch_deg, raw.roll_deg];
    let all_finite = position_m
        .iter()
        .chain(angles.iter().flatten())
        .all(|v| v.is_finite());
    if !all_finite {
        return Err(invalid(
            "position_m",
            "expected finite position and angles".into(),
        ));
    }
    Ok(CameraConfig {
        camera,
        calibration_file,
        position_m,
        yaw_deg: raw.yaw_deg.unwrap_or(0.0),
        pitch_deg: raw.pitch_deg.unwrap_or(0.0),
        roll_deg: raw.roll_deg.unwrap_or(0.0),
        moving,
    })
}
