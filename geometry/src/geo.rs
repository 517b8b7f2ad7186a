//! Site ENU ↔ WGS84 around a configured origin, exact through ECEF on the WGS84 ellipsoid
//! (no flat-earth approximation): x east, y north, z up, metres; altitude is ellipsoidal
//! height in metres.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis, metres.
pub const WGS84_A_M: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;

/// A geodetic position on WGS84.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Wgs84 {
    /// Latitude, degrees north.
    pub lat_deg: f64,
    /// Longitude, degrees east.
    pub lon_deg: f64,
    /// Height above the ellipsoid, metres.
    pub alt_m: f64,
}

fn e2() -> f64 {
    WGS84_F * (2.0 - WGS84_F)
}

/// Earth-centred earth-fixed coordinates (metres) of a geodetic position.
pub fn ecef_from_wgs84(p: &Wgs84) -> Vector3<f64> {
    let (sin_lat, cos_lat) = p.lat_deg.to_radians().sin_cos();
    let (sin_lon, cos_lon) = p.lon_deg.to_radians().sin_cos();
    let n = WGS84_A_M / (1.0 - e2() * sin_lat * sin_lat).sqrt();
    Vector3::new(
        (n + p.alt_m) * cos_lat * cos_lon,
        (n + p.alt_m) * cos_lat * sin_lon,
        (n * (1.0 - e2()) + p.alt_m) * sin_lat,
    )
}

/// Geodetic position of ECEF coordinates (metres), by fixed-point iteration on the
/// latitude (converges to well below a millimetre in a few steps away from the poles;
/// near the poles the height is taken from the polar form).
pub fn wgs84_from_ecef(ecef_m: &Vector3<f64>) -> Wgs84 {
    let (x, y, z) = (ecef_m.x, ecef_m.y, ecef_m.z);
    let lon = y.atan2(x);
    let p = x.hypot(y);
    let e2 = e2();
    let mut lat = z.atan2(p * (1.0 - e2));
    let mut alt = 0.0;
    for _ in 0..20 {
        let sin_lat = lat.sin();
        let n = WGS84_A_M / (1.0 - e2 * sin_lat * sin_lat).sqrt();
        alt = if lat.cos().abs() > 1e-3 {
            p / lat.cos() - n
        } else {
            z / sin_lat - n * (1.0 - e2)
        };
        let next = z.atan2(p * (1.0 - e2 * n / (n + alt)));
        let done = (next - lat).abs() < 1e-15;
        lat = next;
        if done {
            break;
        }
    }
    Wgs84 {
        lat_deg: lat.to_degrees(),
        lon_deg: lon.to_degrees(),
        alt_m: alt,
    }
}

/// A local ENU frame (the site frame) anchored at a WGS84 origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnuFrame {
    origin: Wgs84,
    origin_ecef_m: Vector3<f64>,
    enu_from_ecef_rotation: Matrix3<f64>,
}

impl EnuFrame {
    /// The ENU frame whose origin (0, 0, 0) is `origin`.
    pub fn new(origin: Wgs84) -> Self {
        let (sl, cl) = origin.lat_deg.to_radians().sin_cos();
        let (so, co) = origin.lon_deg.to_radians().sin_cos();
        let enu_from_ecef_rotation =
            Matrix3::new(-so, co, 0.0, -sl * co, -sl * so, cl, cl * co, cl * so, sl);
        Self {
            origin,
            origin_ecef_m: ecef_from_wgs84(&origin),
            enu_from_ecef_rotation,
        }
    }

    /// The WGS84 origin of this frame.
    pub fn origin(&self) -> Wgs84 {
        self.origin
    }

    /// Site ENU coordinates (metres) of a WGS84 position.
    pub fn enu_from_wgs84(&self, p: &Wgs84) -> Vector3<f64> {
        self.enu_from_ecef_rotation * (ecef_from_wgs84(p) - self.origin_ecef_m)
    }

    /// WGS84 position of site ENU coordinates (metres).
    pub fn wgs84_from_enu(&self, point_in_site: &Vector3<f64>) -> Wgs84 {
        wgs84_from_ecef(
            &(self.enu_from_ecef_rotation.transpose() * point_in_site + self.origin_ecef_m),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn origin_maps_to_zero_and_axes_point_right() {
        let frame = EnuFrame::new(Wgs84 {
            lat_deg: 48.85,
            lon_deg: 2.35,
            alt_m: 35.0,
        });
        assert!(frame.enu_from_wgs84(&frame.origin()).norm() < 1e-6);
        let north = frame.enu_from_wgs84(&Wgs84 {
            lat_deg: 48.851,
            lon_deg: 2.35,
            alt_m: 35.0,
        });
        // 0.001° of latitude ≈ 111.2 m at 48.85°N.
        assert!(
            (north.y - 111.2).abs() < 0.3 && north.x.abs() < 1e-6,
            "{north:?}"
        );
        let east = frame.enu_from_wgs84(&Wgs84 {
            lat_deg: 48.85,
            lon_deg: 2.351,
            alt_m: 35.0,
        });
        assert!(
            (east.x - 73.3).abs() < 0.3 && east.y.abs() < 0.01,
            "{east:?}"
        );
        let up = frame.enu_from_wgs84(&Wgs84 {
            lat_deg: 48.85,
            lon_deg: 2.35,
            alt_m: 45.0,
        });
        assert!((up - Vector3::new(0.0, 0.0, 10.0)).norm() < 1e-6);
    }

    #[test]
    fn known_ecef() {
        // Equator / prime meridian and the north pole.
        let e = ecef_from_wgs84(&Wgs84 {
            lat_deg: 0.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        });
        assert!((e - Vector3::new(WGS84_A_M, 0.0, 0.0)).norm() < 1e-9);
        let pole = ecef_from_wgs84(&Wgs84 {
            lat_deg: 90.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        });
        assert!((pole.z - 6_356_752.314_245).abs() < 1e-5, "{pole:?}");
        let back = wgs84_from_ecef(&pole);
        assert!(
            (back.lat_deg - 90.0).abs() < 1e-12 && back.alt_m.abs() < 1e-6,
            "{back:?}"
        );
    }

    proptest! {
        #[test]
        fn round_trip_within_a_millimetre_over_10_km(
            lat in -80.0f64..80.0, lon in -180.0f64..180.0, alt in -100.0f64..3000.0,
            e in -10_000.0f64..10_000.0, n in -10_000.0f64..10_000.0, u in -200.0f64..500.0,
        ) {
            let frame = EnuFrame::new(Wgs84 { lat_deg: lat, lon_deg: lon, alt_m: alt });
            let point = Vector3::new(e, n, u);
            let geo = frame.wgs84_from_enu(&point);
            let back = frame.enu_from_wgs84(&geo);
            prop_assert!((back - point).norm() <= 1e-3, "{point:?} -> {geo:?} -> {back:?}");
        }
    }
}
