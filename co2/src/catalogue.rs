//! Emission-factor catalogue: every row of S0 Table 1, shipped as `data/s0_table1.csv` and
//! unit-checked on load, plus the site's additions and overrides.
//!
//! A factor is stored as written (value and unit such as `kgCO2e/t`) and also as tCO2e per
//! base unit of its dimension (see [`crate::units`]), which is what the equations use.

use crate::units::{Dimension, Quantity, Unit, UnitContext, UnitError};

/// S0 Table 1 as shipped in the repository (`category,item,factor,unit,transport_t`).
pub const S0_TABLE1_CSV: &str = include_str!("../data/s0_table1.csv");

/// Number of data rows of S0 Table 1 (both pages).
pub const S0_TABLE1_ROWS: usize = 39;

/// Errors of catalogue parsing and look-up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CatalogueError {
    /// A row of the catalogue CSV could not be read.
    #[error("catalogue line {line}: {message}")]
    Row {
        /// 1-based line in the CSV (the header is line 1).
        line: u64,
        /// What was wrong.
        message: String,
    },
    /// A factor unit is not of the form `<kg|t>CO2[e|eq]/<unit>`.
    #[error("factor unit `{unit}` of `{item}` is not <kg|t>CO2[e|eq]/<unit>")]
    FactorUnit {
        /// The item the factor belongs to.
        item: String,
        /// The unit as written.
        unit: String,
    },
    /// The denominator of a factor unit is not a known unit.
    #[error("factor unit `{unit}` of `{item}`: {source}")]
    Denominator {
        /// The item the factor belongs to.
        item: String,
        /// The unit as written.
        unit: String,
        /// The unit error.
        source: UnitError,
    },
    /// No factor has that item name.
    #[error("no emission factor for item `{item}` (neither S0 Table 1 nor [[co2.factors]])")]
    UnknownItem {
        /// The item as asked for.
        item: String,
    },
    /// Several factors share the item name; the category must be given.
    #[error("item `{item}` is ambiguous: write one of {candidates:?}")]
    Ambiguous {
        /// The item as asked for.
        item: String,
        /// Qualified names (`category/item`) that match.
        candidates: Vec<String>,
    },
}

/// One emission factor.
#[derive(Debug, Clone, PartialEq)]
pub struct Factor {
    /// Item category (S0 Table 1 first column, or the site's own).
    pub category: String,
    /// Item name as written in the table.
    pub item: String,
    /// Factor value as written (e.g. 2380).
    pub value: f64,
    /// Factor unit as written (e.g. `kgCO2e/t`).
    pub unit: String,
    /// Dimension of the denominator (what the factor is per).
    pub per: Dimension,
    /// tCO2e per base unit of `per` (e.g. 0.00238 t per kg for 2380 kgCO2e/t).
    pub t_per_base: f64,
    /// Transport emissions of this item to site as a given total, tCO2e (S0 Table 1 last
    /// column; `None` where the table has `-`).
    pub transport_t: Option<f64>,
    /// Density for converting a volume into a mass (or back), kg/m³, if known (diesel's
    /// 0.835 kg/L comes from the config).
    pub density_kg_per_m3: Option<f64>,
}

impl Factor {
    /// Builds a factor from its written value and unit, checking the unit.
    pub fn new(
        category: &str,
        item: &str,
        value: f64,
        unit: &str,
        transport_t: Option<f64>,
    ) -> Result<Factor, CatalogueError> {
        let (per, t_per_base) = parse_factor_unit(item, value, unit)?;
        Ok(Factor {
            category: category.trim().to_string(),
            item: item.trim().to_string(),
            value,
            unit: unit.trim().to_string(),
            per,
            t_per_base,
            transport_t,
            density_kg_per_m3: None,
        })
    }

    /// `category/item`, the unambiguous name.
    pub fn qualified_name(&self) -> String {
        format!("{}/{}", self.category, self.item)
    }

    /// tCO2e for a quantity of this item, converting volume↔mass through the density when
    /// the factor needs the other one. Any other mismatch is an error.
    pub fn emission_t(&self, quantity: Quantity, symbol: &str) -> Result<f64, UnitError> {
        match (quantity.dimension, self.per, self.density_kg_per_m3) {
            (d, p, _) if d == p => Ok(quantity.base_value * self.t_per_base),
            (Dimension::Volume, Dimension::Mass, Some(rho)) => {
                Ok(quantity.base_value * rho * self.t_per_base)
            }
            (Dimension::Mass, Dimension::Volume, Some(rho)) if rho > 0.0 => {
                Ok(quantity.base_value / rho * self.t_per_base)
            }
            _ => Err(UnitError::Mismatch {
                symbol: symbol.to_string(),
                found: quantity.dimension,
                expected: self.per,
            }),
        }
    }

    /// Mass of a quantity of this item in kg (for transport, Eq. 28), via the density for a
    /// volume.
    pub fn mass_kg(&self, quantity: Quantity, symbol: &str) -> Result<f64, UnitError> {
        match (quantity.dimension, self.density_kg_per_m3) {
            (Dimension::Mass, _) => Ok(quantity.base_value),
            (Dimension::Volume, Some(rho)) => Ok(quantity.base_value * rho),
            _ => Err(UnitError::Mismatch {
                symbol: symbol.to_string(),
                found: quantity.dimension,
                expected: Dimension::Mass,
            }),
        }
    }
}

/// Parses `<kg|t>CO2[e|eq]/<unit>` and returns the denominator's dimension and the factor in
/// tCO2e per base unit.
fn parse_factor_unit(
    item: &str,
    value: f64,
    unit: &str,
) -> Result<(Dimension, f64), CatalogueError> {
    let bad = || CatalogueError::FactorUnit {
        item: item.to_string(),
        unit: unit.to_string(),
    };
    let compact: String = unit.chars().filter(|c| !c.is_whitespace()).collect();
    let (numerator, denominator) = compact.split_once('/').ok_or_else(bad)?;
    let t_per_numerator = if let Some(rest) = numerator.strip_prefix("kg") {
        check_co2(rest).ok_or_else(bad)?;
        1e-3
    } else if let Some(rest) = numerator.strip_prefix('t') {
        check_co2(rest).ok_or_else(bad)?;
        1.0
    } else {
        return Err(bad());
    };
    // Worker-day in the denominator is not a catalogue unit (labour has its own config).
    let per = Unit::parse(denominator, &UnitContext::default()).map_err(|source| {
        CatalogueError::Denominator {
            item: item.to_string(),
            unit: unit.to_string(),
            source,
        }
    })?;
    if !value.is_finite() {
        return Err(bad());
    }
    Ok((per.dimension, value * t_per_numerator / per.base_per_unit))
}

/// Accepts `CO2`, `CO2e`, `CO2eq`, `CO₂…`.
fn check_co2(rest: &str) -> Option<()> {
    let rest = rest.replace('₂', "2");
    matches!(rest.as_str(), "CO2" | "CO2e" | "CO2eq" | "CO2-eq").then_some(())
}

/// The factors in force: S0 Table 1 plus the site's additions and overrides.
#[derive(Debug, Clone, PartialEq)]
pub struct Catalogue {
    /// All factors, Table 1 order first, additions after.
    pub factors: Vec<Factor>,
}

impl Catalogue {
    /// S0 Table 1 exactly as shipped.
    pub fn s0_table1() -> Result<Catalogue, CatalogueError> {
        Self::from_csv(S0_TABLE1_CSV)
    }

    /// Parses a catalogue CSV with header `category,item,factor,unit,transport_t`
    /// (`transport_t` may be `-` or empty for none).
    pub fn from_csv(text: &str) -> Result<Catalogue, CatalogueError> {
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .from_reader(text.as_bytes());
        let header_ok = reader
            .headers()
            .map(|h| {
                h.iter().collect::<Vec<_>>()
                    == ["category", "item", "factor", "unit", "transport_t"]
            })
            .unwrap_or(false);
        if !header_ok {
            return Err(CatalogueError::Row {
                line: 1,
                message: "header must be category,item,factor,unit,transport_t".into(),
            });
        }
        let mut factors = Vec::new();
        for (index, record) in reader.records().enumerate() {
            let line = index as u64 + 2;
            let row_err = |message: String| CatalogueError::Row { line, message };
            let record = record.map_err(|e| row_err(e.to_string()))?;
            if record.len() != 5 {
                return Err(row_err(format!("{} fields, expected 5", record.len())));
            }
            let value: f64 = record[2]
                .trim()
                .parse()
                .map_err(|_| row_err(format!("factor `{}` is not a number", &record[2])))?;
            let transport = match record[4].trim() {
                "" | "-" => None,
                t => Some(
                    t.parse::<f64>()
                        .map_err(|_| row_err(format!("transport `{t}` is not a number")))?,
                ),
            };
            let factor = Factor::new(&record[0], &record[1], value, &record[3], transport)
                .map_err(|e| row_err(e.to_string()))?;
            factors.push(factor);
        }
        Ok(Catalogue { factors })
    }

    /// Adds a factor, replacing one with the same category and item (case-insensitive).
    pub fn upsert(&mut self, factor: Factor) {
        let same = |f: &Factor| {
            f.category.eq_ignore_ascii_case(&factor.category)
                && f.item.eq_ignore_ascii_case(&factor.item)
        };
        match self.factors.iter_mut().find(|f| same(f)) {
            Some(slot) => *slot = factor,
            None => self.factors.push(factor),
        }
    }

    /// Looks an item up case-insensitively, by `item` or `category/item`. Several matches on
    /// a bare item name is an error listing the qualified names.
    pub fn find(&self, name: &str) -> Result<&Factor, CatalogueError> {
        let name = name.trim();
        let exact: Vec<&Factor> = self
            .factors
            .iter()
            .filter(|f| f.item.eq_ignore_ascii_case(name))
            .collect();
        match exact.as_slice() {
            [one] => return Ok(one),
            [] => {}
            many => {
                return Err(CatalogueError::Ambiguous {
                    item: name.to_string(),
                    candidates: many.iter().map(|f| f.qualified_name()).collect(),
                })
            }
        }
        if let Some((category, item)) = name.split_once('/') {
            if let Some(f) = self.factors.iter().find(|f| {
                f.category.eq_ignore_ascii_case(category.trim())
                    && f.item.eq_ignore_ascii_case(item.trim())
            }) {
                return Ok(f);
            }
        }
        Err(CatalogueError::UnknownItem {
            item: name.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table1_is_complete_and_unit_checked() {
        let cat = Catalogue::s0_table1().unwrap();
        assert_eq!(cat.factors.len(), S0_TABLE1_ROWS);
        let categories: std::collections::BTreeSet<_> =
            cat.factors.iter().map(|f| f.category.as_str()).collect();
        assert_eq!(categories.len(), 7, "{categories:?}");
        // Every unit of the issue appears.
        for unit in [
            "kgCO2e/t",
            "kgCO2e/m3",
            "tCO2eq/t",
            "kgCO2e/kg",
            "kgCO2e/W",
            "kgCO2eq/m2",
            "tCO2/MWh",
            "tCO2/t",
        ] {
            assert!(cat.factors.iter().any(|f| f.unit == unit), "{unit} missing");
        }
        let electricity = cat.find("electricity").unwrap();
        assert_eq!(electricity.transport_t, None);
        assert_eq!(electricity.per, Dimension::Energy);
    }

    #[test]
    fn factor_units_convert_to_tonnes_per_base_unit() {
        let cat = Catalogue::s0_table1().unwrap();
        let beam = cat.find("Hot rolled carbon steel beam").unwrap();
        assert!((beam.t_per_base - 0.00238).abs() < 1e-12);
        assert_eq!(beam.transport_t, Some(0.79));
        let sheet = cat.find("Aluminum ceiling sheet").unwrap();
        assert!((sheet.t_per_base - 0.00795).abs() < 1e-12);
        let pv = cat.find("BPIV photovoltaic").unwrap();
        assert_eq!(pv.per, Dimension::Power);
        assert!((pv.t_per_base - 0.00206).abs() < 1e-12);
        let wood = cat.find("laminated wood").unwrap();
        assert!(
            wood.t_per_base < 0.0,
            "S0 gives laminated wood a negative factor"
        );
    }

    #[test]
    fn duplicate_names_need_the_category() {
        let cat = Catalogue::s0_table1().unwrap();
        let err = cat.find("Copper").unwrap_err();
        assert!(
            matches!(err, CatalogueError::Ambiguous { ref candidates, .. } if candidates.len() == 2),
            "{err}"
        );
        let svg = cat.find("10 kV SVG/Copper").unwrap();
        assert_eq!(svg.transport_t, Some(0.11));
        assert!(matches!(
            cat.find("Unobtainium"),
            Err(CatalogueError::UnknownItem { .. })
        ));
    }

    #[test]
    fn bad_rows_name_their_line() {
        let csv =
            "category,item,factor,unit,transport_t\nA,Ok,1,kgCO2e/t,0\nA,Bad,1,kgCO2e/furlong,0\n";
        let err = Catalogue::from_csv(csv).unwrap_err();
        assert!(err.to_string().contains("line 3"), "{err}");
        assert!(err.to_string().contains("furlong"), "{err}");
        let csv = "category,item,factor,unit,transport_t\nA,Bad,1,lbCO2/t,0\n";
        assert!(Catalogue::from_csv(csv)
            .unwrap_err()
            .to_string()
            .contains("line 2"));
    }

    #[test]
    fn volume_to_mass_needs_a_density() {
        let ctx = UnitContext::default();
        let mut diesel = Catalogue::s0_table1()
            .unwrap()
            .find("Diesel")
            .unwrap()
            .clone();
        let litres = Quantity::parse(1000.0, "L", &ctx).unwrap();
        assert!(diesel.emission_t(litres, "L").is_err());
        diesel.density_kg_per_m3 = Some(835.0);
        let t = diesel.emission_t(litres, "L").unwrap();
        assert!((t - 2.630_25).abs() < 1e-9, "{t}");
    }
}
