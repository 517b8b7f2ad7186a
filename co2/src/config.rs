//! The `[co2]` section of site.toml: labour unit and factor, machinery kinds with fuel rates,
//! factor additions/overrides, design segments (S0 Eq. 25, 32) and the design baseline.
//!
//! Every field has a default taken from S0 so that an empty `[co2]` (or none) is valid:
//! labour 0.95 kgCO2 per worker-day of 8 h (S0 §3, Jiang et al. 2018), diesel density
//! 0.835 kg/L (S0 §2). [`Co2Config::resolve`] checks it all against the catalogue once.

use std::collections::HashMap;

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
    /// Freight factor for Eq. 28 (C_ys = M·D·e), kgCO2e per tonne-kilometre. No default:
    /// S0 gives only per-item transport totals; a transport row with a distance needs it.
    pub transport_kg_per_t_km: Option<f64>,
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
            baseline_t: None,
            machinery: Vec::new(),
            factors: Vec::new(),
            segments: Vec::new(),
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

/// A design segment (`[[co2.segments]]`): S0 Eq. 32 CO2_m = CO2_d × X_m / X_d.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentConfig {
    /// Segment id, referenced by `progress` activity rows.
    pub id: String,
    /// Design emissions of the whole segment, tCO2e (CO2_d).
    pub design_t: f64,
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
}

/// A segment ready for Eq. 32.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedSegment {
    /// The config it came from.
    pub config: SegmentConfig,
    /// Dimension of the design quantity.
    pub dimension: Dimension,
    /// X_d in base units.
    pub design_base: f64,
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
    /// Freight factor, tCO2e per kg·km (Eq. 28), if configured.
    pub transport_t_per_kg_km: Option<f64>,
    /// Machine kinds by lower-case name.
    pub machines: HashMap<String, ResolvedMachine>,
    /// Segments by id (case-sensitive).
    pub segments: HashMap<String, ResolvedSegment>,
    /// Baseline, tCO2e: configured, else the sum of segment design CO2, else `None`.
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

        let transport_t_per_kg_km = match self.transport_kg_per_t_km {
            Some(v) if !v.is_finite() || v < 0.0 => {
                return Err(ConfigError::Range {
                    field: "transport_kg_per_t_km".into(),
                    value: v,
                    reason: "must be finite and >= 0",
                })
            }
            Some(v) => Some(v * 1e-3 / 1000.0),
            None => None,
        };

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
            };
            if machines.insert(m.kind.to_lowercase(), resolved).is_some() {
                return Err(ConfigError::Duplicate {
                    section: "machinery",
                    name: m.kind.clone(),
                });
            }
        }

        let mut segments = HashMap::new();
        for s in &self.segments {
            positive(
                &format!("segments `{}` design_quantity", s.id),
                s.design_quantity,
            )?;
            if !s.design_t.is_finite() {
                return Err(ConfigError::Range {
                    field: format!("segments `{}` design_t", s.id),
                    value: s.design_t,
                    reason: "must be finite",
                });
            }
            let q =
                Quantity::parse(s.design_quantity, &s.design_unit, &units).map_err(|source| {
                    ConfigError::SegmentUnit {
                        id: s.id.clone(),
                        source,
                    }
                })?;
            let resolved = ResolvedSegment {
                config: s.clone(),
                dimension: q.dimension,
                design_base: q.base_value,
            };
            if segments.insert(s.id.clone(), resolved).is_some() {
                return Err(ConfigError::Duplicate {
                    section: "segments",
                    name: s.id.clone(),
                });
            }
        }
        let design_sum: f64 = self.segments.iter().map(|s| s.design_t).sum();
        let baseline_t = self
            .baseline_t
            .or((!self.segments.is_empty()).then_some(design_sum));

        Ok(Resolved {
            catalogue,
            units,
            labour_t_per_worker_s,
            transport_t_per_kg_km,
            machines,
            segments,
            baseline_t,
        })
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
