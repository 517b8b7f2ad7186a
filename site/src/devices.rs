//! Camera boxes: id, key, link and the calibration and pose of their two cameras.

use serde::Deserialize;

/// One camera box as the site knows it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceConfig {
    /// Numeric id used on the wire.
    pub id: protocol::DeviceId,
    /// Human name, e.g. `box-north`.
    #[serde(default)]
    pub name: String,
}
