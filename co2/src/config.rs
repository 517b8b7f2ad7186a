//! The `[co2]` section of site.toml: labour unit and factor, machinery kinds with fuel rates,
//! freight factors per transport mode (Eq. 28), which record books diesel, factor
//! additions/overrides, design segments (S0 Eq. 25, 32) and the design baseline.
//!
//! Every field has a default so that an empty `[co2]` (or none) is valid: labour 0.95 kgCO2
//! per worker-day of 8 h (S0 §3 after Jiang et al. 2018 gives 0.95 kg per "unit" without
//! defining the unit; the 8-h worker-day is this project's reading, kept configurable),
//! diesel density 0.835 kg/L (S0 §2), freight factors per mode from [`DEFAULT_TRANSPORT_MODES`]
//! and diesel booked through machine hours ([`DieselSource::Machinery`]).
//! [`Co2Config::resolve`] checks it all against the catalogue once.

use std::collections::{BTreeMap, HashMap};

use serde::Deserialize;

use crate::catalogue::{Catalogue, CatalogueError, Factor};
use crate::units::{Dimension, Quantity, Unit, UnitContext, UnitError};

/// CO2 inputs of the site file (`[co2]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Co2Config {
    /// Unit the labour factor is per: `worker-day` (default) or `worker-hour`.
    pub labour_unit: String,
    /// Labour factor, kgCO2e per labour unit (S0: 0.95 kgCO2 per worker-unit).
    pub labour_kg_per_unit: f64,
    /// Hours in one worker-day (default 8), used for `worker-day` quantities and live
    /// worker-seconds.
    pub worker_day_hours: f64,
    /// Diesel density, kg/L (S0: 0.835), applied to the catalogue's `Diesel` row.
    pub diesel_density_kg_per_l: f64,
    /// Legacy single freight factor, kgCO2e per tonne-kilometre: read as the `road` mode's
    /// factor (an explicit `[[co2.transport_modes]] mode = "road"` wins over it).
    pub transport_kg_per_t_km: Option<f64>,
    /// Freight factors per mode for Eq. 28 (`[[co2.transport_modes]]`), added to or
    /// overriding [`DEFAULT_TRANSPORT_MODES`].
    pub transport_modes: Vec<TransportModeConfig>,
    /// Which record books diesel: machine hours (Eq. 30, default) or energy rows (Eq. 31).
    /// The other one is refused, so diesel is never counted twice.
    pub diesel_source: DieselSource,
    /// Design baseline for the whole construction, tCO2e (S0: 225). Default: the sum of the
    /// segments' `design_t`.
    pub baseline_t: Option<f64>,
    /// Machine kinds and their fuel rates (Eq. 30).
    pub machinery: Vec<MachineKind>,
    /// Added or overriding emission factors (same category+item replaces a Table 1 row).
    pub factors: Vec<FactorConfig>,
    /// Design segments with design CO2 and design quantity (Eq. 32) and their box (Eq. 25).
    pub segments: Vec<SegmentConfig>,
}

impl Default for Co2Config {
    fn default() -> Self {
        Self {
            labour_unit: "worker-day".into(),
            labour_kg_per_unit: 0.95,
            worker_day_hours: 8.0,
            diesel_density_kg_per_l: 0.835,
            transport_kg_per_t_km: None,
            transport_modes: Vec::new(),
            diesel_source: DieselSource::Machinery,
            baseline_t: None,
            machinery: Vec::new(),
            factors: Vec::new(),
            segments: Vec::new(),
        }
    }
}

/// Default freight factors, kgCO2e per tonne-kilometre, per mode: EU 2014 averages by CE Delft
/// and KiM as tabulated in European Transport Research Review 11 (2019), Table 9 (road 90.3,
/// rail 11.3 (80 % electric traction), inland waterways 38.6 g per t·km). S0 gives no freight
/// factor; a site with better figures sets `[[co2.transport_modes]]`.
pub const DEFAULT_TRANSPORT_MODES: [(&str, f64); 3] =
    [("road", 0.0903), ("rail", 0.0113), ("water", 0.0386)];

/// A freight factor for one transport mode (`[[co2.transport_modes]]`), Eq. 28's e.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransportModeConfig {
    /// Mode name as activity rows write it (`road`, `rail`, `water`, …; case-insensitive).
    pub mode: String,
    /// kgCO2e per tonne-kilometre.
    pub kg_per_t_km: f64,
}

/// Which record books diesel (so it is booked once).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DieselSource {
    /// Machine operating time × fuel rate (Eq. 30), from tracks or `machinery` rows; an
    /// `energy` row of Diesel is refused.
    #[default]
    Machinery,
    /// Diesel delivered/consumed as `energy` rows (Eq. 31); `machinery` rows of diesel
    /// machines are refused and live machine hours of diesel machines are not booked.
    Energy,
}

impl DieselSource {
    /// `machinery` or `energy`.
    pub fn name(self) -> &'static str {
        match self {
            DieselSource::Machinery => "machinery",
            DieselSource::Energy => "energy",
        }
    }
}

/// A machine kind (`[[co2.machinery]]`): Eq. 30 C_m = FC × e × OT.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MachineKind {
    /// Kind name as the host's tracks and activity rows call it (e.g. `excavator`).
    pub kind: String,
    /// Fuel consumption while operating, litres per hour (FC).
    pub fuel_rate_l_per_h: f64,
    /// Catalogue item of the fuel (default `Diesel`); its factor gives e.
    #[serde(default = "default_fuel")]
    pub fuel: String,
}

fn default_fuel() -> String {
    "Diesel".into()
}

/// An added or overriding factor (`[[co2.factors]]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FactorConfig {
    /// Category; same category+item as a Table 1 row overrides it (default `Site`).
    #[serde(default = "default_category")]
    pub category: String,
    /// Item name.
    pub item: String,
    /// Factor value.
    pub factor: f64,
    /// Factor unit, `<kg|t>CO2[e|eq]/<unit>`.
    pub unit: String,
    /// Transport to site as a given total, tCO2e.
    #[serde(default)]
    pub transport_t: Option<f64>,
    /// Density, kg/m³, to accept volumes for a per-mass factor (or masses for per-volume).
    #[serde(default)]
    pub density_kg_per_m3: Option<f64>,
}

fn default_category() -> String {
    "Site".into()
}

/// A design segment (`[[co2.segments]]`): S0 Eq. 32 CO2_m = CO2_d × X_m / X_d. Turned into a
/// [`crate::design::DesignLine`] (the same input the IFC design model gives) by
/// [`Co2Config::design_lines`].
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentConfig {
    /// Segment id, referenced by `progress` activity rows (`segment` column).
    pub id: String,
    /// Design emissions of the whole segment, tCO2e (CO2_d), if known as one figure; else
    /// computed from `item` and the design quantity (Eq. 27).
    #[serde(default)]
    pub design_t: Option<f64>,
    /// Catalogue item the segment is made of (needed without `design_t`).
    #[serde(default)]
    pub item: Option<String>,
    /// Readable name.
    #[serde(default)]
    pub name: Option<String>,
    /// Transport distance of the design quantity, km (with `transport_mode`: Eq. 28 added to
    /// the design emission; only with `item`).
    #[serde(default)]
    pub transport_distance_km: Option<f64>,
    /// Transport mode for `transport_distance_km`.
    #[serde(default)]
    pub transport_mode: Option<String>,
    /// Design quantity of the segment (X_d), in `design_unit`.
    pub design_quantity: f64,
    /// Unit of the design quantity (e.g. `m3`, `t`).
    pub design_unit: String,
    /// Minimum corner of the segment's box in the site frame, metres (S0 Eq. 25).
    #[serde(default)]
    pub min_in_site_m: Option<[f64; 3]>,
    /// Maximum corner of the segment's box in the site frame, metres (S0 Eq. 25).
    #[serde(default)]
    pub max_in_site_m: Option<[f64; 3]>,
}

/// Errors of checking a [`Co2Config`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The labour unit is not a worker-time unit.
    #[error("co2.labour_unit `{unit}`: {source}")]
    LabourUnit {
        /// The unit as written.
        unit: String,
        /// Why it is not accepted.
        source: UnitError,
    },
    /// A numeric field is out of range.
    #[error("co2.{field} = {value}: {reason}")]
    Range {
        /// Field path.
        field: String,
        /// The value.
        value: f64,
        /// What range it must be in.
        reason: &'static str,
    },
    /// A factor addition/override is malformed.
    #[error("co2.factors: {source}")]
    Factor {
        /// The catalogue error.
        source: CatalogueError,
    },
    /// A machine kind's fuel is not in the catalogue or not per mass/volume.
    #[error("co2.machinery `{kind}`: fuel `{fuel}`: {reason}")]
    Fuel {
        /// Machine kind.
        kind: String,
        /// Fuel item.
        fuel: String,
        /// Why.
        reason: String,
    },
    /// Two machine kinds or segments share a name.
    #[error("co2.{section}: `{name}` appears twice")]
    Duplicate {
        /// `machinery` or `segments`.
        section: &'static str,
        /// The repeated name.
        name: String,
    },
    /// A segment's design unit is unknown.
    #[error("co2.segments `{id}`: design_unit: {source}")]
    SegmentUnit {
        /// Segment id.
        id: String,
        /// The unit error.
        source: UnitError,
    },
}

/// A machine kind ready for Eq. 30: tCO2e per operating hour = FC × e.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedMachine {
    /// Kind name.
    pub kind: String,
    /// FC, litres per hour.
    pub fuel_rate_l_per_h: f64,
    /// e, tCO2e per litre of its fuel.
    pub fuel_t_per_l: f64,
    /// The fuel is the catalogue's Diesel (subject to [`DieselSource`]).
    pub diesel: bool,
}

/// A checked config: the catalogue in force, labour, machines and segments by name.
#[derive(Debug, Clone, PartialEq)]
pub struct Resolved {
    /// Table 1 with the site's additions/overrides and diesel's density.
    pub catalogue: Catalogue,
    /// Unit context (worker-day length).
    pub units: UnitContext,
    /// Labour factor, tCO2e per worker-second (from the labour unit and factor).
    pub labour_t_per_worker_s: f64,
    /// The labour unit as configured (`worker-day`, …).
    pub labour_unit: String,
    /// kgCO2e per labour unit.
    pub labour_kg_per_unit: f64,
    /// Freight factors by lower-case mode, tCO2e per kg·km (Eq. 28).
    pub transport_modes: BTreeMap<String, f64>,
    /// Which record books diesel.
    pub diesel_source: DieselSource,
    /// Machine kinds by lower-case name.
    pub machines: HashMap<String, ResolvedMachine>,
    /// Configured baseline, tCO2e (the report falls back to the design lines' sum).
    pub baseline_t: Option<f64>,
}

impl Co2Config {
    /// Checks the config against S0 Table 1 and returns what the equations need.
    pub fn resolve(&self) -> Result<Resolved, ConfigError> {
        let positive = |field: &str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::Range {
                    field: field.to_string(),
                    value,
                    reason: "must be finite and > 0",
                })
            }
        };
        positive("worker_day_hours", self.worker_day_hours)?;
        positive("diesel_density_kg_per_l", self.diesel_density_kg_per_l)?;
        if !self.labour_kg_per_unit.is_finite() || self.labour_kg_per_unit < 0.0 {
            return Err(ConfigError::Range {
                field: "labour_kg_per_unit".into(),
                value: self.labour_kg_per_unit,
                reason: "must be finite and >= 0",
            });
        }
        let units = UnitContext {
            worker_day_hours: self.worker_day_hours,
        };
        let labour_unit =
            Unit::parse(&self.labour_unit, &units).map_err(|source| ConfigError::LabourUnit {
                unit: self.labour_unit.clone(),
                source,
            })?;
        if labour_unit.dimension != Dimension::WorkerTime {
            return Err(ConfigError::LabourUnit {
                unit: self.labour_unit.clone(),
                source: UnitError::Mismatch {
                    symbol: self.labour_unit.clone(),
                    found: labour_unit.dimension,
                    expected: Dimension::WorkerTime,
                },
            });
        }
        let labour_t_per_worker_s = self.labour_kg_per_unit * 1e-3 / labour_unit.base_per_unit;

        let mut catalogue =
            Catalogue::s0_table1().map_err(|source| ConfigError::Factor { source })?;
        for fc in &self.factors {
            let mut f = Factor::new(&fc.category, &fc.item, fc.factor, &fc.unit, fc.transport_t)
                .map_err(|source| ConfigError::Factor { source })?;
            if let Some(rho) = fc.density_kg_per_m3 {
                positive(&format!("factors `{}` density_kg_per_m3", fc.item), rho)?;
            }
            f.density_kg_per_m3 = fc.density_kg_per_m3;
            catalogue.upsert(f);
        }
        let diesel_density_kg_per_m3 = self.diesel_density_kg_per_l * 1000.0;
        for f in &mut catalogue.factors {
            if f.item.eq_ignore_ascii_case("diesel") && f.density_kg_per_m3.is_none() {
                f.density_kg_per_m3 = Some(diesel_density_kg_per_m3);
            }
        }

        let mut transport_modes: BTreeMap<String, f64> = DEFAULT_TRANSPORT_MODES
            .iter()
            .map(|(m, v)| (m.to_string(), v * 1e-6))
            .collect();
        let non_negative = |field: String, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(ConfigError::Range {
                    field,
                    value: v,
                    reason: "must be finite and >= 0",
                })
            }
        };
        if let Some(v) = self.transport_kg_per_t_km {
            non_negative("transport_kg_per_t_km".into(), v)?;
            transport_modes.insert("road".into(), v * 1e-6);
        }
        let mut seen_modes = std::collections::HashSet::new();
        for m in &self.transport_modes {
            let mode = m.mode.trim().to_lowercase();
            non_negative(
                format!("transport_modes `{}` kg_per_t_km", m.mode),
                m.kg_per_t_km,
            )?;
            if mode.is_empty() {
                return Err(ConfigError::Range {
                    field: "transport_modes mode (empty)".into(),
                    value: m.kg_per_t_km,
                    reason: "the mode needs a name",
                });
            }
            if !seen_modes.insert(mode.clone()) {
                return Err(ConfigError::Duplicate {
                    section: "transport_modes",
                    name: m.mode.clone(),
                });
            }
            // kgCO2e per t·km = 1e-3 t per 1000 kg·km = 1e-6 t per kg·km.
            transport_modes.insert(mode, m.kg_per_t_km * 1e-6);
        }

        let mut machines = HashMap::new();
        for m in &self.machinery {
            if !m.fuel_rate_l_per_h.is_finite() || m.fuel_rate_l_per_h < 0.0 {
                return Err(ConfigError::Range {
                    field: format!("machinery `{}` fuel_rate_l_per_h", m.kind),
                    value: m.fuel_rate_l_per_h,
                    reason: "must be finite and >= 0",
                });
            }
            let fuel_err = |reason: String| ConfigError::Fuel {
                kind: m.kind.clone(),
                fuel: m.fuel.clone(),
                reason,
            };
            let fuel = catalogue
                .find(&m.fuel)
                .map_err(|e| fuel_err(e.to_string()))?;
            let one_litre = Quantity {
                dimension: Dimension::Volume,
                base_value: 1e-3,
            };
            let fuel_t_per_l = fuel
                .emission_t(one_litre, "L")
                .map_err(|e| fuel_err(e.to_string()))?;
            let resolved = ResolvedMachine {
                kind: m.kind.clone(),
                fuel_rate_l_per_h: m.fuel_rate_l_per_h,
                fuel_t_per_l,
                diesel: fuel.item.eq_ignore_ascii_case("diesel"),
            };
            if machines.insert(m.kind.to_lowercase(), resolved).is_some() {
                return Err(ConfigError::Duplicate {
                    section: "machinery",
                    name: m.kind.clone(),
                });
            }
        }

        let mut ids = std::collections::HashSet::new();
        for seg in &self.segments {
            if !ids.insert(seg.id.as_str()) {
                return Err(ConfigError::Duplicate {
                    section: "segments",
                    name: seg.id.clone(),
                });
            }
        }

        if let Some(b) = self.baseline_t {
            if !b.is_finite() || b < 0.0 {
                return Err(ConfigError::Range {
                    field: "baseline_t".into(),
                    value: b,
                    reason: "must be finite and >= 0",
                });
            }
        }

        Ok(Resolved {
            catalogue,
            units,
            labour_t_per_worker_s,
            labour_unit: self.labour_unit.clone(),
            labour_kg_per_unit: self.labour_kg_per_unit,
            transport_modes,
            diesel_source: self.diesel_source,
            machines,
            baseline_t: self.baseline_t,
        })
    }

    /// The `[[co2.segments]]` as Eq. 32 design lines (the same input the IFC design model
    /// gives the report).
    pub fn design_lines(&self) -> Vec<crate::design::DesignLine> {
        self.segments
            .iter()
            .map(|s| crate::design::DesignLine {
                id: s.id.clone(),
                item: s.item.clone().unwrap_or_default(),
                quantity: s.design_quantity,
                unit: s.design_unit.clone(),
                name: s.name.clone(),
                design_t: s.design_t,
                transport_distance_km: s.transport_distance_km,
                transport_mode: s.transport_mode.clone(),
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_resolves_with_s0_labour() {
        let r = Co2Config::default().resolve().unwrap();
        // 0.95 kg per 8 h worker-day.
        let per_day = r.labour_t_per_worker_s * 8.0 * 3600.0;
        assert!((per_day - 0.95e-3).abs() < 1e-15);
        assert_eq!(r.baseline_t, None);
    }

    #[test]
    fn toml_section_parses_and_rejects_unknown_fields() {
        let cfg: Co2Config = toml::from_str(
            r#"
            labour_unit = "worker-hour"
            baseline_t = 225.0
            [[machinery]]
            kind = "excavator"
            fuel_rate_l_per_h = 18.0
            [[segments]]
            id = "foundation"
            design_t = 40.0
            design_quantity = 200.0
            design_unit = "m3"
            min_in_site_m = [0.0, 0.0, -2.0]
            max_in_site_m = [20.0, 10.0, 0.0]
            "#,
        )
        .unwrap();
        let r = cfg.resolve().unwrap();
        assert_eq!(r.baseline_t, Some(225.0));
        let ex = &r.machines["excavator"];
        assert!((ex.fuel_t_per_l - 0.835 * 3.15e-3).abs() < 1e-12);
        assert!(toml::from_str::<Co2Config>("labour_kg = 1.0").is_err());
    }

    #[test]
    fn bad_config_is_named() {
        let cfg = Co2Config {
            labour_unit: "h".into(),
            ..Co2Config::default()
        };
        assert!(cfg
            .resolve()
            .unwrap_err()
            .to_string()
            .contains("labour_unit"));
        let cfg = Co2Config {
            machinery: vec![MachineKind {
                kind: "crane".into(),
                fuel_rate_l_per_h: 10.0,
                fuel: "Electricity".into(),
            }],
            ..Co2Config::default()
        };
        assert!(cfg.resolve().unwrap_err().to_string().contains("crane"));
    }

    #[test]
    fn factor_override_replaces_table_row() {
        let cfg = Co2Config {
            factors: vec![FactorConfig {
                category: "Energy".into(),
                item: "electricity".into(),
                factor: 0.5,
                unit: "tCO2/MWh".into(),
                transport_t: None,
                density_kg_per_m3: None,
            }],
            ..Co2Config::default()
        };
        let r = cfg.resolve().unwrap();
        assert_eq!(r.catalogue.factors.len(), crate::catalogue::S0_TABLE1_ROWS);
        assert_eq!(r.catalogue.find("Electricity").unwrap().value, 0.5);
    }
}
