//! Shared builders for the protocol integration tests: a realistic Hello and FrameReports.

#![allow(dead_code)]

pub mod arb;

use std::sync::Arc;

use protocol::time::{SharedClock, SystemClock};
use protocol::*;

/// A box or host secret made of one repeated byte.
pub fn secret(byte: u8) -> SecretKey {
    SecretKey::from_bytes([byte; 32])
}

/// The host's keys with `boxes` (secret byte, device) enrolled.
pub fn host_keys(host: u8, boxes: &[(u8, DeviceId)]) -> protocol::session::HostKeys {
    let registry: std::collections::HashMap<PublicKey, DeviceId> = boxes
        .iter()
        .map(|&(b, d)| (secret(b).public(), d))
        .collect();
    protocol::session::HostKeys {
        secret: secret(host),
        registry: Arc::new(registry),
    }
}

/// What box `byte` holds, towards host `host`.
pub fn box_keys(byte: u8, host: u8) -> protocol::session::BoxKeys {
    protocol::session::BoxKeys {
        secret: secret(byte),
        host: secret(host).public(),
    }
}

/// The wall clock as a shared clock.
pub fn clock() -> SharedClock {
    Arc::new(SystemClock)
}

/// A calibration like the real boxes send.
pub fn calibration(width: u32, height: u32) -> CameraCalibration {
    CameraCalibration {
        width,
        height,
        fx: 1000.5,
        fy: 1001.25,
        cx: width as f64 / 2.0,
        cy: height as f64 / 2.0,
        distortion: [-0.1, 0.01, 0.0005, -0.0002, 0.0],
        site_from_camera: Some(Pose {
            translation_m: [1.0, 2.0, 3.0],
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
        }),
    }
}

/// A Hello of `device`.
pub fn hello(device: DeviceId) -> Hello {
    Hello {
        device,
        protocol_version: PROTOCOL_VERSION,
        software_version: "edge 0.1.0".into(),
        rgb: calibration(1920, 1080),
        ir: calibration(640, 512),
        classes: vec!["person".into(), "excavator".into(), "transformer".into()],
        time_us: 1_765_000_000_000_000,
    }
}

/// A FrameReport with `n_det` detections and `n_heat` heat spots, worst-case coordinates.
pub fn report(seq: u64, n_det: usize, n_heat: usize) -> FrameReport {
    FrameReport {
        seq,
        camera: CameraKind::Rgb,
        capture_time_us: 1_765_000_000_000_000 + seq * 40_000,
        detections: (0..n_det)
            .map(|i| Detection {
                class: (i % 3) as u8,
                score: 200,
                bbox: QBox([12_000 + i as u16, 30_000, 65_000, 65_535]),
            })
            .collect(),
        heat_spots: (0..n_heat)
            .map(|i| HeatSpot {
                bbox: QBox([40_000, 41_000 + i as u16, 50_000, 52_000]),
                centroid: QPoint([45_000, 46_500]),
                peak_centi_c: 8_512,
                mean_centi_c: 6_025,
            })
            .collect(),
        mask: MaskStats {
            gvi_e4: 1_234,
            soi_e4: 4_321,
        },
        site_from_rig: None,
        appearance: Vec::new(),
    }
}
