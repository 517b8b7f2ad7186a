//! Host settings and zones: 3D volumes in the site frame (danger zones, yards, no-go areas).

use serde::Deserialize;

/// Settings of the host service.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostSettings {}

/// A 3D volume in the site frame.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Zone {
    pub name: String,
}
