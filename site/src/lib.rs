//! The site model: one TOML file (`site.toml`) that the host reads and that gives each edge
//! its part — site origin, devices with their keys, links and cameras, zones, edge settings
//! and the CO2 inputs (design segments, machinery kinds, factor overrides).
//!
//! Sections live in their own modules: [`devices`] (boxes, keys, cameras), [`edge`]
//! (per-box pipeline settings), [`zones`] (3D volumes), and `co2` (from the `co2` crate).

pub mod devices;
pub mod edge;
pub mod zones;

use serde::Deserialize;

/// The whole site file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteConfig {
    pub site: SiteInfo,
    #[serde(default)]
    pub host: zones::HostSettings,
    #[serde(default)]
    pub devices: Vec<devices::DeviceConfig>,
    #[serde(default)]
    pub zones: Vec<zones::Zone>,
    #[serde(default)]
    pub co2: co2::Co2Config,
}

/// Identity and geodetic origin of the site frame (ENU, metres, z up).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteInfo {
    /// Globally unique site id, part of every record's idempotent key.
    pub id: String,
    #[serde(default)]
    pub name: String,
    /// WGS84 latitude of the site origin, degrees.
    pub origin_lat_deg: f64,
    /// WGS84 longitude of the site origin, degrees.
    pub origin_lon_deg: f64,
    /// Ellipsoidal altitude of the site origin, metres.
    #[serde(default)]
    pub origin_alt_m: f64,
}
