//! Activity records — what a site supervisor reports and what the host measures — and how each
//! one becomes tCO2e through S0 Eq. 27–32.
//!
//! CSV header, exactly: `time,kind,item,quantity,unit,distance_km,segment`.
//! - `time`: ISO 8601 with a zone (`2026-03-01T08:00:00Z`, `2026-03-01T08:00Z`, `+08:00`
//!   offsets) or a bare date (`2026-03-01`, taken as 00:00 UTC). A time without a zone is an
//!   error (never a guessed zone).
//! - `kind`: `material` (Eq. 27), `transport` (Eq. 28), `labour` (Eq. 29), `machinery`
//!   (Eq. 30), `energy` (Eq. 31), `progress` (Eq. 32).
//! - `item`: a catalogue item, case-insensitive (`category/item` where the name is shared);
//!   `worker` for labour; a machine kind from `[[co2.machinery]]` for machinery; optional for
//!   progress.
//! - `quantity`, `unit`: e.g. `10,t`, `1000,L`, `8,h`, `100,worker-day`. For `transport`, an
//!   empty quantity, unit and distance take the item's given total from S0 Table 1; with a
//!   mass (or a volume and a density) and `distance_km` it is M × D × e with
//!   `co2.transport_kg_per_t_km`.
//! - `segment`: a `[[co2.segments]]` id for `progress`; the quantity is the amount *placed*
//!   by that record (increments, not a running status).
//!
//! Diesel reported as a quantity is energy (C_jn); machinery in hours goes through the kind's
//! fuel rate.

use std::fmt;

use chrono::{DateTime, NaiveDate, NaiveDateTime, Utc};
use serde::Serialize;

use crate::config::Resolved;
use crate::equations::{self, Category};
use crate::units::{Dimension, Quantity, UnitError};

/// The CSV header, exactly.
pub const CSV_HEADER: [&str; 7] = [
    "time",
    "kind",
    "item",
    "quantity",
    "unit",
    "distance_km",
    "segment",
];

/// The `kind` column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ActivityKind {
    /// Building material consumed (Eq. 27).
    Material,
    /// Material transported to site (Eq. 28).
    Transport,
    /// Worker-time on site (Eq. 29).
    Labour,
    /// Machine operating time (Eq. 30).
    Machinery,
    /// Energy consumed: electricity, diesel as fuel (Eq. 31).
    Energy,
    /// Quantity placed in a design segment (Eq. 32).
    Progress,
}

impl ActivityKind {
    /// The CSV/ledger name.
    pub fn name(self) -> &'static str {
        match self {
            ActivityKind::Material => "material",
            ActivityKind::Transport => "transport",
            ActivityKind::Labour => "labour",
            ActivityKind::Machinery => "machinery",
            ActivityKind::Energy => "energy",
            ActivityKind::Progress => "progress",
        }
    }

    /// Parses a CSV/ledger name (case-insensitive; `labor` accepted).
    pub fn parse(name: &str) -> Option<ActivityKind> {
        let name = name.trim();
        const NAMES: [(&str, ActivityKind); 7] = [
            ("material", ActivityKind::Material),
            ("transport", ActivityKind::Transport),
            ("labour", ActivityKind::Labour),
            ("labor", ActivityKind::Labour),
            ("machinery", ActivityKind::Machinery),
            ("energy", ActivityKind::Energy),
            ("progress", ActivityKind::Progress),
        ];
        NAMES
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(name))
            .map(|(_, k)| *k)
    }
}

impl fmt::Display for ActivityKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One activity record (one CSV row, one live measurement, one ledger entry's content).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Activity {
    /// When, UTC microseconds since the Unix epoch.
    pub time_us: i64,
    /// What kind of activity.
    pub kind: ActivityKind,
    /// Catalogue item, `worker`, machine kind, or empty.
    pub item: String,
    /// Quantity in `unit`; `None` where the field was empty.
    pub quantity: Option<f64>,
    /// Unit symbol as written; empty where the field was empty.
    pub unit: String,
    /// Transport distance, km.
    pub distance_km: Option<f64>,
    /// Design segment id for progress.
    pub segment: Option<String>,
}

/// Why an activity cannot be turned into tCO2e.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// A unit is unknown or of the wrong dimension.
    #[error("{kind} `{item}`: {source}")]
    Unit {
        /// Activity kind.
        kind: ActivityKind,
        /// Item.
        item: String,
        /// The unit error.
        source: UnitError,
    },
    /// The item is not in the catalogue (or ambiguous).
    #[error("{kind}: {message}")]
    Item {
        /// Activity kind.
        kind: ActivityKind,
        /// The catalogue's message.
        message: String,
    },
    /// A field the kind needs is empty.
    #[error("{kind} `{item}`: `{field}` is required")]
    Missing {
        /// Activity kind.
        kind: ActivityKind,
        /// Item.
        item: String,
        /// The empty field.
        field: &'static str,
    },
    /// A machine kind is not in `[[co2.machinery]]`.
    #[error("machinery: unknown machine kind `{kind}` (add it to [[co2.machinery]])")]
    UnknownMachine {
        /// The kind as written.
        kind: String,
    },
    /// A segment id is not in `[[co2.segments]]`.
    #[error("progress: unknown segment `{segment}` (add it to [[co2.segments]])")]
    UnknownSegment {
        /// The id as written.
        segment: String,
    },
    /// A transport row with a distance but no freight factor configured.
    #[error("transport `{item}`: distance given but co2.transport_kg_per_t_km is not set")]
    NoFreightFactor {
        /// Item.
        item: String,
    },
    /// A transport given total is asked for an item whose Table 1 transport column is `-`.
    #[error("transport `{item}`: no given transport total in the catalogue; give quantity, unit and distance_km")]
    NoGivenTransport {
        /// Item.
        item: String,
    },
    /// Labour must name `worker`.
    #[error("labour: item must be `worker`, found `{item}`")]
    LabourItem {
        /// The item as written.
        item: String,
    },
}

/// What one activity contributes, and the factor behind it (for traceability).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Emission {
    /// Part of Eq. 26.
    pub category: Category,
    /// tCO2e.
    pub t: f64,
    /// Equation and factor used, e.g. `Eq.27 Building material/Concrete C30 175 kgCO2e/m3`.
    pub basis: String,
}

impl Activity {
    fn unit_err(&self, source: UnitError) -> EvalError {
        EvalError::Unit {
            kind: self.kind,
            item: self.item.clone(),
            source,
        }
    }

    /// Turns the activity into tCO2e with the resolved config (S0 Eq. 27–32).
    pub fn evaluate(&self, cfg: &Resolved) -> Result<Emission, EvalError> {
        self.evaluate_with(cfg, true)
    }

    /// Like [`Activity::evaluate`] without formatting the basis text (report hot path).
    pub fn evaluate_t(&self, cfg: &Resolved) -> Result<(Category, f64), EvalError> {
        self.evaluate_with(cfg, false).map(|e| (e.category, e.t))
    }

    fn evaluate_with(&self, cfg: &Resolved, with_basis: bool) -> Result<Emission, EvalError> {
        macro_rules! basis {
            ($($arg:tt)*) => {
                if with_basis { format!($($arg)*) } else { String::new() }
            };
        }
        let item_err = |e: crate::catalogue::CatalogueError| EvalError::Item {
            kind: self.kind,
            message: e.to_string(),
        };
        let parse_q = || -> Result<Quantity, EvalError> {
            let missing = |field| EvalError::Missing {
                kind: self.kind,
                item: self.item.clone(),
                field,
            };
            let value = self.quantity.ok_or_else(|| missing("quantity"))?;
            if self.unit.trim().is_empty() {
                return Err(missing("unit"));
            }
            Quantity::parse(value, &self.unit, &cfg.units).map_err(|source| self.unit_err(source))
        };
        match self.kind {
            ActivityKind::Material | ActivityKind::Energy => {
                let factor = cfg.catalogue.find(&self.item).map_err(item_err)?;
                let q = parse_q()?;
                // Eq. 27 (q × e) or Eq. 31 with |U| = 1 (e × Q); volume↔mass via the density.
                let t = factor
                    .emission_t(q, &self.unit)
                    .map_err(|source| self.unit_err(source))?;
                let (category, eq) = if self.kind == ActivityKind::Material {
                    (Category::Materials, "Eq.27")
                } else {
                    (Category::Energy, "Eq.31")
                };
                Ok(Emission {
                    category,
                    t,
                    basis: basis!(
                        "{eq} {} {} {}",
                        factor.qualified_name(),
                        factor.value,
                        factor.unit
                    ),
                })
            }
            ActivityKind::Transport => {
                let factor = cfg.catalogue.find(&self.item).map_err(item_err)?;
                let given = self.quantity.is_none()
                    && self.unit.trim().is_empty()
                    && self.distance_km.is_none();
                if given {
                    let t = factor
                        .transport_t
                        .ok_or_else(|| EvalError::NoGivenTransport {
                            item: self.item.clone(),
                        })?;
                    return Ok(Emission {
                        category: Category::Transport,
                        t,
                        basis: basis!(
                            "Eq.28 given total {} {t} tCO2e (S0 Table 1)",
                            factor.qualified_name()
                        ),
                    });
                }
                let q = parse_q()?;
                let mass_kg = factor
                    .mass_kg(q, &self.unit)
                    .map_err(|source| self.unit_err(source))?;
                let distance_km = self.distance_km.ok_or(EvalError::Missing {
                    kind: self.kind,
                    item: self.item.clone(),
                    field: "distance_km",
                })?;
                let e = cfg
                    .transport_t_per_kg_km
                    .ok_or_else(|| EvalError::NoFreightFactor {
                        item: self.item.clone(),
                    })?;
                Ok(Emission {
                    category: Category::Transport,
                    t: equations::transport_t(mass_kg, distance_km, e),
                    basis: basis!(
                        "Eq.28 M×D×e {} e={} kgCO2e/t·km",
                        factor.qualified_name(),
                        e * 1e6
                    ),
                })
            }
            ActivityKind::Labour => {
                if !self.item.trim().eq_ignore_ascii_case("worker") && !self.item.trim().is_empty()
                {
                    return Err(EvalError::LabourItem {
                        item: self.item.clone(),
                    });
                }
                let q = parse_q()?;
                let worker_s = q
                    .expect(Dimension::WorkerTime, &self.unit)
                    .map_err(|source| self.unit_err(source))?;
                Ok(Emission {
                    category: Category::Labour,
                    t: equations::labour_t(worker_s, cfg.labour_t_per_worker_s),
                    basis: basis!("Eq.29 X×e e={} tCO2e/worker-s", cfg.labour_t_per_worker_s),
                })
            }
            ActivityKind::Machinery => {
                let machine = cfg
                    .machines
                    .get(&self.item.trim().to_lowercase())
                    .ok_or_else(|| EvalError::UnknownMachine {
                        kind: self.item.clone(),
                    })?;
                let q = parse_q()?;
                let operating_s = q
                    .expect(Dimension::Time, &self.unit)
                    .map_err(|source| self.unit_err(source))?;
                Ok(Emission {
                    category: Category::Machinery,
                    t: equations::machinery_t(
                        machine.fuel_rate_l_per_h,
                        machine.fuel_t_per_l,
                        operating_s / crate::units::SECONDS_PER_HOUR,
                    ),
                    basis: basis!(
                        "Eq.30 FC×e×OT {} FC={} L/h e={} tCO2e/L",
                        machine.kind,
                        machine.fuel_rate_l_per_h,
                        machine.fuel_t_per_l
                    ),
                })
            }
            ActivityKind::Progress => {
                let id = self.segment.as_deref().ok_or(EvalError::Missing {
                    kind: self.kind,
                    item: self.item.clone(),
                    field: "segment",
                })?;
                let seg = cfg
                    .segments
                    .get(id)
                    .ok_or_else(|| EvalError::UnknownSegment {
                        segment: id.to_string(),
                    })?;
                let q = parse_q()?;
                let placed = q
                    .expect(seg.dimension, &self.unit)
                    .map_err(|source| self.unit_err(source))?;
                Ok(Emission {
                    category: Category::Materials,
                    t: equations::progress_t(seg.config.design_t, placed, seg.design_base),
                    basis: basis!(
                        "Eq.32 CO2_d×X_m/X_d segment {} CO2_d={} t X_d={} {}",
                        seg.config.id,
                        seg.config.design_t,
                        seg.config.design_quantity,
                        seg.config.design_unit
                    ),
                })
            }
        }
    }
}

/// An activity CSV that could not be read; every variant names the line.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CsvError {
    /// The header is not exactly `time,kind,item,quantity,unit,distance_km,segment`.
    #[error("line 1: header must be exactly `{expected}`, found `{found}`")]
    Header {
        /// What the header must be.
        expected: String,
        /// What it is.
        found: String,
    },
    /// A row could not be split or a field could not be parsed.
    #[error("line {line}: {message}")]
    Row {
        /// 1-based line (header is line 1).
        line: u64,
        /// What was wrong.
        message: String,
    },
    /// A row parsed but cannot be evaluated (unit, item, machine kind, segment).
    #[error("line {line}: {source}")]
    Eval {
        /// 1-based line (header is line 1).
        line: u64,
        /// Why.
        source: EvalError,
    },
}

/// A parsed row with its line.
#[derive(Debug, Clone, PartialEq)]
pub struct CsvRow {
    /// 1-based line in the file.
    pub line: u64,
    /// The record.
    pub activity: Activity,
}

/// Parses an ISO 8601 time with a zone, or a bare date (UTC midnight), into UTC µs.
pub fn parse_time_us(text: &str) -> Option<i64> {
    let s = text.trim();
    if let Ok(t) = DateTime::parse_from_rfc3339(s) {
        return Some(t.timestamp_micros());
    }
    for fmt in [
        "%Y-%m-%dT%H:%M%#z",
        "%Y-%m-%d %H:%M:%S%#z",
        "%Y-%m-%d %H:%M%#z",
    ] {
        if let Ok(t) = DateTime::parse_from_str(s, fmt) {
            return Some(t.timestamp_micros());
        }
    }
    if let Some(naive) = s.strip_suffix('Z') {
        for fmt in ["%Y-%m-%dT%H:%M", "%Y-%m-%dT%H"] {
            if let Ok(t) = NaiveDateTime::parse_from_str(naive, fmt) {
                return Some(t.and_utc().timestamp_micros());
            }
        }
    }
    if let Ok(d) = NaiveDate::parse_from_str(s, "%Y-%m-%d") {
        return d
            .and_hms_opt(0, 0, 0)
            .map(|t| t.and_utc().timestamp_micros());
    }
    None
}

/// Formats UTC µs as ISO 8601 (`2026-03-01T00:00:00Z`).
pub fn format_time_us(time_us: i64) -> String {
    DateTime::<Utc>::from_timestamp_micros(time_us)
        .map(|t| t.to_rfc3339_opts(chrono::SecondsFormat::AutoSi, true))
        .unwrap_or_else(|| format!("{time_us}us"))
}

fn optional_number(field: &str, name: &str, line: u64) -> Result<Option<f64>, CsvError> {
    let f = field.trim();
    if f.is_empty() {
        return Ok(None);
    }
    let v: f64 = f.parse().map_err(|_| CsvError::Row {
        line,
        message: format!("{name} `{f}` is not a number"),
    })?;
    if !v.is_finite() {
        return Err(CsvError::Row {
            line,
            message: format!("{name} `{f}` is not finite"),
        });
    }
    Ok(Some(v))
}

/// Parses one data record (fields in header order) at `line`.
pub fn parse_record(record: &csv::StringRecord, line: u64) -> Result<Activity, CsvError> {
    if record.len() != CSV_HEADER.len() {
        return Err(CsvError::Row {
            line,
            message: format!("{} fields, expected {}", record.len(), CSV_HEADER.len()),
        });
    }
    let time_us = parse_time_us(&record[0]).ok_or_else(|| CsvError::Row {
        line,
        message: format!(
            "time `{}` is not ISO 8601 with a zone (e.g. 2026-03-01T08:00:00Z)",
            &record[0]
        ),
    })?;
    let kind = ActivityKind::parse(&record[1]).ok_or_else(|| CsvError::Row {
        line,
        message: format!(
            "kind `{}` is not one of material, transport, labour, machinery, energy, progress",
            &record[1]
        ),
    })?;
    let segment = record[6].trim();
    Ok(Activity {
        time_us,
        kind,
        item: record[2].trim().to_string(),
        quantity: optional_number(&record[3], "quantity", line)?,
        unit: record[4].trim().to_string(),
        distance_km: optional_number(&record[5], "distance_km", line)?,
        segment: (!segment.is_empty()).then(|| segment.to_string()),
    })
}

/// Reads an activity CSV and checks every row against the config; the first bad row is an
/// error naming its line.
pub fn read_csv<R: std::io::Read>(reader: R, cfg: &Resolved) -> Result<Vec<CsvRow>, CsvError> {
    let mut rows = Vec::new();
    for_each_csv_row(reader, |row| {
        row.activity
            .evaluate(cfg)
            .map_err(|source| CsvError::Eval {
                line: row.line,
                source,
            })?;
        rows.push(row);
        Ok(())
    })?;
    Ok(rows)
}

/// Streams an activity CSV row by row (header checked first), without evaluation.
pub fn for_each_csv_row<R: std::io::Read>(
    reader: R,
    mut f: impl FnMut(CsvRow) -> Result<(), CsvError>,
) -> Result<(), CsvError> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .flexible(true)
        .trim(csv::Trim::None)
        .from_reader(reader);
    let header = reader.headers().map_err(|e| CsvError::Row {
        line: 1,
        message: e.to_string(),
    })?;
    let found: Vec<&str> = header.iter().collect();
    if found != CSV_HEADER {
        return Err(CsvError::Header {
            expected: CSV_HEADER.join(","),
            found: found.join(","),
        });
    }
    let mut record = csv::StringRecord::new();
    loop {
        match reader.read_record(&mut record) {
            Ok(false) => break,
            Ok(true) => {
                let line = record.position().map(|p| p.line()).unwrap_or(0);
                let activity = parse_record(&record, line)?;
                f(CsvRow { line, activity })?;
            }
            Err(e) => {
                let line = e.position().map(|p| p.line()).unwrap_or(0);
                return Err(CsvError::Row {
                    line,
                    message: e.to_string(),
                });
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Co2Config, MachineKind, SegmentConfig};

    fn cfg() -> Resolved {
        Co2Config {
            transport_kg_per_t_km: Some(0.1),
            machinery: vec![MachineKind {
                kind: "Excavator".into(),
                fuel_rate_l_per_h: 18.0,
                fuel: "Diesel".into(),
            }],
            segments: vec![SegmentConfig {
                id: "foundation".into(),
                design_t: 40.0,
                design_quantity: 200.0,
                design_unit: "m3".into(),
                min_in_site_m: None,
                max_in_site_m: None,
            }],
            ..Co2Config::default()
        }
        .resolve()
        .unwrap()
    }

    fn eval(csv_row: &str) -> Result<Emission, CsvError> {
        let text = format!("{}\n{csv_row}\n", CSV_HEADER.join(","));
        let rows = read_csv(text.as_bytes(), &cfg())?;
        Ok(rows[0].activity.evaluate(&cfg()).unwrap())
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() < tol
    }

    #[test]
    fn hand_computed_rows() {
        let e = eval("2026-03-01T08:00:00Z,material,Hot rolled carbon steel beam,10,t,,").unwrap();
        assert_eq!(e.category, Category::Materials);
        assert!(close(e.t, 23.80, 1e-9), "{e:?}");
        let e = eval("2026-03-01,energy,Diesel,1000,L,,").unwrap();
        assert_eq!(e.category, Category::Energy);
        assert!(close(e.t, 2.630, 5e-4), "{e:?}");
        let e = eval("2026-03-01,energy,electricity,10,MWh,,").unwrap();
        assert!(close(e.t, 5.81, 1e-9), "{e:?}");
        let e = eval("2026-03-01,energy,Electricity,10000,kWh,,").unwrap();
        assert!(close(e.t, 5.81, 1e-9), "{e:?}");
        let e = eval("2026-03-01,labour,worker,100,worker-day,,").unwrap();
        assert!(close(e.t, 0.095, 1e-12), "{e:?}");
        let e = eval("2026-03-01,machinery,excavator,10,h,,").unwrap();
        assert_eq!(e.category, Category::Machinery);
        assert!(close(e.t, 18.0 * 10.0 * 0.835 * 3.15e-3, 1e-12), "{e:?}");
        let e = eval("2026-03-01,transport,Concrete C30,,,,").unwrap();
        assert!(close(e.t, 1.32, 1e-12), "{e:?}");
        let e = eval("2026-03-01,transport,Portland cement,20,t,35,").unwrap();
        assert!(close(e.t, 0.070, 1e-12), "{e:?}");
        let e = eval("2026-03-01,progress,,50,m3,,foundation").unwrap();
        assert!(close(e.t, 10.0, 1e-12), "{e:?}");
    }

    #[test]
    fn errors_name_the_line() {
        let text = format!(
            "{}\n2026-03-01,material,Gravel,3,t,,\n2026-03-01,material,Gravel,3,tons,,\n",
            CSV_HEADER.join(",")
        );
        let err = read_csv(text.as_bytes(), &cfg()).unwrap_err();
        assert!(err.to_string().starts_with("line 3:"), "{err}");
        assert!(err.to_string().contains("tons"), "{err}");
        for (row, needle) in [
            ("2026-03-01,material,Gravel,3,m3,,", "volume"),
            ("2026-03-01T08:00:00,material,Gravel,3,t,,", "zone"),
            ("2026-03-01,demolition,Gravel,3,t,,", "kind"),
            ("2026-03-01,machinery,crane,3,h,,", "crane"),
            ("2026-03-01,machinery,excavator,3,L,,", "volume"),
            ("2026-03-01,progress,,3,m3,,roof", "roof"),
            ("2026-03-01,transport,Electricity,,,,", "given"),
            ("2026-03-01,material,Copper,3,t,,", "ambiguous"),
            ("2026-03-01,labour,worker,3,h,,", "worker-time"),
            ("2026-03-01,material,Gravel,,t,,", "quantity"),
        ] {
            let err = eval(row).unwrap_err().to_string();
            assert!(err.starts_with("line 2:"), "{row}: {err}");
            assert!(err.contains(needle), "{row}: {err}");
        }
        let bad_header = "time,kind,item,quantity,unit,distance,segment\n";
        assert!(matches!(
            read_csv(bad_header.as_bytes(), &cfg()),
            Err(CsvError::Header { .. })
        ));
    }

    #[test]
    fn times_parse_with_zone_only() {
        assert_eq!(parse_time_us("1970-01-01T00:00:01Z"), Some(1_000_000));
        assert_eq!(parse_time_us("1970-01-01T01:00:00+01:00"), Some(0));
        assert_eq!(parse_time_us("1970-01-01T00:01Z"), Some(60_000_000));
        assert_eq!(parse_time_us("1970-01-02"), Some(86_400_000_000));
        assert_eq!(parse_time_us("1970-01-01T00:00:00"), None);
        assert_eq!(format_time_us(86_400_000_000), "1970-01-02T00:00:00Z");
    }
}
