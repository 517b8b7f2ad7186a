//! Typed quantities: mass, volume, area, power, energy, time, distance and worker-time.
//!
//! Every quantity is parsed from a value and a unit symbol into one SI-like base per dimension
//! (kg, m³, m², W, MWh, s, km, worker-seconds). A symbol that is not in the table is an error,
//! never a guess; so is a quantity of the wrong dimension where another is expected.

use std::fmt;

/// Seconds in one hour.
pub const SECONDS_PER_HOUR: f64 = 3600.0;

/// What a quantity measures; each has one base unit (named in [`Dimension::base_symbol`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dimension {
    /// Mass, base kg.
    Mass,
    /// Volume, base m³.
    Volume,
    /// Area, base m².
    Area,
    /// Power (installed capacity, e.g. photovoltaic W), base W.
    Power,
    /// Energy, base MWh.
    Energy,
    /// Duration, base s.
    Time,
    /// Distance, base km.
    Distance,
    /// Worker-time (people × time on site), base worker-seconds.
    WorkerTime,
}

impl Dimension {
    /// Symbol of the base unit that [`Quantity::base_value`] is expressed in.
    pub fn base_symbol(self) -> &'static str {
        match self {
            Dimension::Mass => "kg",
            Dimension::Volume => "m3",
            Dimension::Area => "m2",
            Dimension::Power => "W",
            Dimension::Energy => "MWh",
            Dimension::Time => "s",
            Dimension::Distance => "km",
            Dimension::WorkerTime => "worker-s",
        }
    }
}

impl fmt::Display for Dimension {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            Dimension::Mass => "mass",
            Dimension::Volume => "volume",
            Dimension::Area => "area",
            Dimension::Power => "power",
            Dimension::Energy => "energy",
            Dimension::Time => "time",
            Dimension::Distance => "distance",
            Dimension::WorkerTime => "worker-time",
        };
        f.write_str(name)
    }
}

/// Errors of unit parsing and dimension checks.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UnitError {
    /// The symbol is not in the unit table.
    #[error("unknown unit `{symbol}`")]
    Unknown {
        /// The symbol as written.
        symbol: String,
    },
    /// A quantity of one dimension was given where another is needed.
    #[error("unit `{symbol}` is {found}, expected {expected}")]
    Mismatch {
        /// The symbol as written.
        symbol: String,
        /// Dimension of the symbol.
        found: Dimension,
        /// Dimension the context needs.
        expected: Dimension,
    },
    /// The value is NaN or infinite.
    #[error("value {value} in `{symbol}` is not finite")]
    NotFinite {
        /// The offending value.
        value: f64,
        /// The unit it came with.
        symbol: String,
    },
}

/// A unit: its dimension and how many base units one of it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unit {
    /// What it measures.
    pub dimension: Dimension,
    /// Base units per one of this unit (e.g. 1000 for `t` in kg).
    pub base_per_unit: f64,
}

/// Context a few units need: how long one worker-day is (configured, S0 leaves it open).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitContext {
    /// Hours in one worker-day (default 8 h).
    pub worker_day_hours: f64,
}

impl Default for UnitContext {
    fn default() -> Self {
        Self {
            worker_day_hours: 8.0,
        }
    }
}

impl Unit {
    /// Looks a unit symbol up (case-sensitive where case matters: `t` vs `T` is not accepted,
    /// `L`/`l` both mean litre, `m³`/`m3`, `m²`/`m2`).
    pub fn parse(symbol: &str, ctx: &UnitContext) -> Result<Unit, UnitError> {
        use Dimension::*;
        let s = symbol.trim();
        let (dimension, base_per_unit) = match s {
            "kg" => (Mass, 1.0),
            "g" => (Mass, 1e-3),
            "t" | "tonne" => (Mass, 1000.0),
            "m3" | "m³" => (Volume, 1.0),
            "L" | "l" => (Volume, 1e-3),
            "m2" | "m²" => (Area, 1.0),
            "W" => (Power, 1.0),
            "kW" => (Power, 1e3),
            "MW" => (Power, 1e6),
            "Wp" => (Power, 1.0),
            "kWp" => (Power, 1e3),
            "kWh" => (Energy, 1e-3),
            "MWh" => (Energy, 1.0),
            "GWh" => (Energy, 1e3),
            "s" => (Time, 1.0),
            "min" => (Time, 60.0),
            "h" => (Time, SECONDS_PER_HOUR),
            "km" => (Distance, 1.0),
            "worker-s" | "worker-second" => (WorkerTime, 1.0),
            "worker-h" | "worker-hour" => (WorkerTime, SECONDS_PER_HOUR),
            "worker-day" => (WorkerTime, ctx.worker_day_hours * SECONDS_PER_HOUR),
            _ => {
                return Err(UnitError::Unknown {
                    symbol: symbol.to_string(),
                })
            }
        };
        Ok(Unit {
            dimension,
            base_per_unit,
        })
    }
}

/// A value with its dimension, held in the dimension's base unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quantity {
    /// What it measures.
    pub dimension: Dimension,
    /// The value in [`Dimension::base_symbol`] units.
    pub base_value: f64,
}

impl Quantity {
    /// Parses `value` `symbol` into base units.
    pub fn parse(value: f64, symbol: &str, ctx: &UnitContext) -> Result<Quantity, UnitError> {
        if !value.is_finite() {
            return Err(UnitError::NotFinite {
                value,
                symbol: symbol.to_string(),
            });
        }
        let unit = Unit::parse(symbol, ctx)?;
        Ok(Quantity {
            dimension: unit.dimension,
            base_value: value * unit.base_per_unit,
        })
    }

    /// The value in base units if the dimension is `expected`, else a mismatch naming `symbol`.
    pub fn expect(self, expected: Dimension, symbol: &str) -> Result<f64, UnitError> {
        if self.dimension == expected {
            Ok(self.base_value)
        } else {
            Err(UnitError::Mismatch {
                symbol: symbol.to_string(),
                found: self.dimension,
                expected,
            })
        }
    }
}

/// A mass in kilograms.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Default)]
pub struct Mass {
    /// Kilograms.
    pub kg: f64,
}

impl Mass {
    /// From tonnes.
    pub fn from_t(t: f64) -> Self {
        Self { kg: t * 1000.0 }
    }
    /// In tonnes.
    pub fn t(self) -> f64 {
        self.kg / 1000.0
    }
}

/// A span of time in seconds.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Default)]
pub struct Seconds(pub f64);

impl Seconds {
    /// In hours.
    pub fn hours(self) -> f64 {
        self.0 / SECONDS_PER_HOUR
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn tonne_is_thousand_kg_and_litre_is_milli_cubic_metre() {
        let ctx = UnitContext::default();
        let t = Quantity::parse(2.5, "t", &ctx).unwrap();
        assert_eq!(t.dimension, Dimension::Mass);
        assert!((t.base_value - 2500.0).abs() < 1e-9);
        let l = Quantity::parse(1000.0, "L", &ctx).unwrap();
        assert_eq!(l.dimension, Dimension::Volume);
        assert!((l.base_value - 1.0).abs() < 1e-12);
        let kwh = Quantity::parse(10_000.0, "kWh", &ctx).unwrap();
        assert!((kwh.base_value - 10.0).abs() < 1e-9);
    }

    #[test]
    fn worker_day_follows_configured_hours() {
        let ctx = UnitContext {
            worker_day_hours: 10.0,
        };
        let q = Quantity::parse(1.0, "worker-day", &ctx).unwrap();
        assert_eq!(q.base_value, 36_000.0);
    }

    #[test]
    fn unknown_and_mismatched_units_are_errors() {
        let ctx = UnitContext::default();
        assert_eq!(
            Quantity::parse(1.0, "tons", &ctx),
            Err(UnitError::Unknown {
                symbol: "tons".into()
            })
        );
        let q = Quantity::parse(1.0, "m3", &ctx).unwrap();
        let err = q.expect(Dimension::Mass, "m3").unwrap_err();
        assert!(err.to_string().contains("volume"), "{err}");
        assert!(Quantity::parse(f64::NAN, "t", &ctx).is_err());
    }

    proptest! {
        #[test]
        fn scaling_is_linear(v in -1e9f64..1e9) {
            let ctx = UnitContext::default();
            let kg = Quantity::parse(v, "kg", &ctx).unwrap().base_value;
            let t = Quantity::parse(v / 1000.0, "t", &ctx).unwrap().base_value;
            prop_assert!((kg - t).abs() <= 1e-9 * v.abs().max(1.0));
            let h = Quantity::parse(v, "h", &ctx).unwrap().base_value;
            let min = Quantity::parse(v * 60.0, "min", &ctx).unwrap().base_value;
            prop_assert!((h - min).abs() <= 1e-9 * h.abs().max(1.0));
        }
    }
}
