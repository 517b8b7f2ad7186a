//! CO2 accounting of S0 §2 (Eq. 26–32) with the factors of S0 Table 1.

use serde::Deserialize;

/// CO2 inputs of the site file (`[co2]`): labour unit, machinery kinds, factor overrides and
/// design segments.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Co2Config {}
