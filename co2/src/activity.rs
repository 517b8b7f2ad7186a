//! Activity records — what a site supervisor reports and what the host measures — and how each
//! one becomes tCO2e through S0 Eq. 27–31, or a progress observation for Eq. 32.
//!
//! CSV header, exactly `time,kind,item,quantity,unit,distance_km,mode,segment` (the older
//! header without `mode` is still read; its transport rows are then refused for lack of a
//! mode).
//! - `time`: ISO 8601 with a zone (`2026-03-01T08:00:00Z`, `2026-03-01T08:00Z`, `+08:00`
//!   offsets) or a bare date (`2026-03-01`, taken as 00:00 UTC). A time without a zone is an
//!   error (never a guessed zone).
//! - `kind`: `material` (Eq. 27), `transport` (Eq. 28), `labour` (Eq. 29), `machinery`
//!   (Eq. 30), `energy` (Eq. 31), `progress` (Eq. 32 input, not an emission).
//! - `item`: a catalogue item, case-insensitive (`category/item` where the name is shared);
//!   `worker` for labour; a machine kind from `[[co2.machinery]]` for machinery; optional for
//!   progress.
//! - `quantity`, `unit`: e.g. `10,t`, `1000,L`, `8,h`, `100,worker-day`.
//! - `transport` rows: Eq. 28 as written, C_ys = M × D × e: the mass (a mass unit, or a
//!   volume converted through the item's density), `distance_km` and `mode` (a
//!   `[[co2.transport_modes]]` name, e.g. `road`) are all required. S0 Table 1's transport
//!   column is S0's project total per item, a reference figure, never booked: a row with an
//!   empty quantity, unit and distance (the old "given total" form) is refused.
//! - `progress` rows: `segment` names the design element (a `[[co2.segments]]` id or an IFC
//!   GlobalId); `quantity` + `unit` is the built quantity X_m *so far* (cumulative: progress
//!   is a state, the latest observation per element wins), or a share with unit `fraction`
//!   (0–1) or `%`.
//!
//! Diesel is booked once: by default through machine hours (Eq. 30), and an `energy` row of
//! Diesel is refused; with `[co2] diesel_source = "energy"` it is the other way round.

use std::fmt;

use chrono::{DateTime, NaiveDate, NaiveDateTime, Utc};
use serde::Serialize;

use crate::config::{DieselSource, Resolved};
use crate::design::{Progress, ProgressSource, ProgressValue};
use crate::equations::{self, Category};
use crate::units::{Dimension, Quantity, UnitError};

/// The CSV header, exactly.
pub const CSV_HEADER: [&str; 8] = [
    "time",
    "kind",
    "item",
    "quantity",
    "unit",
    "distance_km",
    "mode",
    "segment",
];

/// The older header (no `mode` column), still read.
pub const CSV_HEADER_V1: [&str; 7] = [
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
    /// Built quantity of a design element so far (Eq. 32 input).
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
    /// Transport mode (`road`, `rail`, …) for transport.
    pub mode: Option<String>,
    /// Design element id for progress.
    pub segment: Option<String>,
    /// Who observed a progress value (`None` for other kinds; CSV rows are `Activity`).
    pub progress_source: Option<ProgressSource>,
    /// One standard deviation of a camera progress fraction (`None` for other rows and for
    /// a supervisor's figure, which carries none).
    pub sigma: Option<f64>,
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
    /// A transport mode is not configured.
    #[error("transport `{item}`: mode `{mode}` is not configured (known: {known}; add [[co2.transport_modes]])")]
    UnknownMode {
        /// Item.
        item: String,
        /// Mode as written.
        mode: String,
        /// Configured modes.
        known: String,
    },
    /// The old "given total" transport row (no quantity, unit, distance).
    #[error("transport `{item}`: a row without quantity, unit and distance_km would book S0 Table 1's transport column, which is S0's project total for the item, not a factor; give the mass, distance_km and mode (Eq. 28: M × D × e)")]
    GivenTotal {
        /// Item.
        item: String,
    },
    /// Diesel as energy while machine hours book diesel.
    #[error("energy `{item}`: diesel is booked through machine hours (Eq. 30) on this site; an energy row of diesel would count it twice (set [co2] diesel_source = \"energy\" to book diesel from energy rows instead)")]
    DieselAsEnergy {
        /// Item as written.
        item: String,
    },
    /// Machine hours of a diesel machine while energy rows book diesel.
    #[error("machinery `{kind}`: its fuel is diesel and this site books diesel from energy rows ([co2] diesel_source = \"energy\"); machine hours would count it twice")]
    DieselMachinery {
        /// Machine kind as written.
        kind: String,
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

    /// Turns the activity into tCO2e with the resolved config (S0 Eq. 27–31); `None` for a
    /// progress row (checked, but an Eq. 32 input, not an emission).
    pub fn evaluate(&self, cfg: &Resolved) -> Result<Option<Emission>, EvalError> {
        if self.kind == ActivityKind::Progress {
            self.checked_progress(cfg)?;
            return Ok(None);
        }
        self.evaluate_with(cfg, true).map(Some)
    }

    /// Like [`Activity::evaluate`] without formatting the basis text (report hot path).
    pub fn evaluate_t(&self, cfg: &Resolved) -> Result<Option<(Category, f64)>, EvalError> {
        if self.kind == ActivityKind::Progress {
            self.checked_progress(cfg)?;
            return Ok(None);
        }
        self.evaluate_with(cfg, false)
            .map(|e| Some((e.category, e.t)))
    }

    /// The progress value with its unit known (the element's dimension is checked at report
    /// time against its design line).
    fn checked_progress(&self, cfg: &Resolved) -> Result<Option<Progress>, EvalError> {
        let p = self.progress()?;
        if let Some(Progress {
            value: ProgressValue::Built { value, unit },
            ..
        }) = &p
        {
            Quantity::parse(*value, unit, &cfg.units).map_err(|source| self.unit_err(source))?;
        }
        Ok(p)
    }

    /// The progress observation of a `progress` row (`None` for other kinds).
    pub fn progress(&self) -> Result<Option<Progress>, EvalError> {
        if self.kind != ActivityKind::Progress {
            return Ok(None);
        }
        let missing = |field| EvalError::Missing {
            kind: self.kind,
            item: self.item.clone(),
            field,
        };
        let element = self.segment.clone().ok_or_else(|| missing("segment"))?;
        let value = self.quantity.ok_or_else(|| missing("quantity"))?;
        let unit = self.unit.trim();
        let value = match unit {
            "" => return Err(missing("unit")),
            "fraction" => ProgressValue::Fraction(value),
            "%" => ProgressValue::Fraction(value / 100.0),
            _ => ProgressValue::Built {
                value,
                unit: unit.to_string(),
            },
        };
        Ok(Some(Progress {
            element,
            value,
            time_us: self.time_us,
            source: self.progress_source.unwrap_or(ProgressSource::Activity),
            sigma: self.sigma,
        }))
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
                if self.kind == ActivityKind::Energy
                    && factor.item.eq_ignore_ascii_case("diesel")
                    && cfg.diesel_source == DieselSource::Machinery
                {
                    return Err(EvalError::DieselAsEnergy {
                        item: self.item.clone(),
                    });
                }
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
                if self.quantity.is_none()
                    && self.unit.trim().is_empty()
                    && self.distance_km.is_none()
                {
                    return Err(EvalError::GivenTotal {
                        item: self.item.clone(),
                    });
                }
                let q = parse_q()?;
                let mass_kg = factor
                    .mass_kg(q, &self.unit)
                    .map_err(|source| self.unit_err(source))?;
                let missing = |field| EvalError::Missing {
                    kind: self.kind,
                    item: self.item.clone(),
                    field,
                };
                let distance_km = self.distance_km.ok_or_else(|| missing("distance_km"))?;
                let mode = self
                    .mode
                    .as_deref()
                    .map(str::trim)
                    .filter(|m| !m.is_empty())
                    .ok_or_else(|| missing("mode"))?;
                let e = cfg
                    .transport_modes
                    .get(&mode.to_lowercase())
                    .copied()
                    .ok_or_else(|| EvalError::UnknownMode {
                        item: self.item.clone(),
                        mode: mode.to_string(),
                        known: crate::design::known_modes(cfg),
                    })?;
                Ok(Emission {
                    category: Category::Transport,
                    t: equations::transport_t(mass_kg, distance_km, e),
                    basis: basis!(
                        "Eq.28 M×D×e {} M={} t D={distance_km} km {mode} e={} kgCO2e/t·km",
                        factor.qualified_name(),
                        mass_kg / 1000.0,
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
                if machine.diesel && cfg.diesel_source == DieselSource::Energy {
                    return Err(EvalError::DieselMachinery {
                        kind: self.item.clone(),
                    });
                }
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
            ActivityKind::Progress => Err(EvalError::Missing {
                kind: self.kind,
                item: self.item.clone(),
                field: "emission (progress is an Eq. 32 input, not an emission)",
            }),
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
    /// A row parsed but cannot be evaluated (unit, item, machine kind, refused row).
    #[error("line {line} (`{content}`): {source}")]
    Eval {
        /// 1-based line (header is line 1).
        line: u64,
        /// The row as written (fields joined by commas).
        content: String,
        /// Why.
        source: EvalError,
    },
}

/// A parsed row with its line.
#[derive(Debug, Clone, PartialEq)]
pub struct CsvRow {
    /// 1-based line in the file.
    pub line: u64,
    /// The row as written (fields joined by commas), for error messages.
    pub content: String,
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

/// Parses one data record (fields in [`CSV_HEADER`] order, or [`CSV_HEADER_V1`] order when
/// `with_mode` is false) at `line`.
pub fn parse_record(
    record: &csv::StringRecord,
    line: u64,
    with_mode: bool,
) -> Result<Activity, CsvError> {
    let expected = if with_mode {
        CSV_HEADER.len()
    } else {
        CSV_HEADER_V1.len()
    };
    if record.len() != expected {
        return Err(CsvError::Row {
            line,
            message: format!("{} fields, expected {expected}", record.len()),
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
    let (mode, segment) = if with_mode {
        (record[6].trim(), record[7].trim())
    } else {
        ("", record[6].trim())
    };
    Ok(Activity {
        time_us,
        kind,
        item: record[2].trim().to_string(),
        quantity: optional_number(&record[3], "quantity", line)?,
        unit: record[4].trim().to_string(),
        distance_km: optional_number(&record[5], "distance_km", line)?,
        mode: (!mode.is_empty()).then(|| mode.to_string()),
        segment: (!segment.is_empty()).then(|| segment.to_string()),
        progress_source: (kind == ActivityKind::Progress).then_some(ProgressSource::Activity),
        sigma: None,
    })
}

/// Reads an activity CSV and checks every row against the config; the first bad row is an
/// error naming its line and content.
pub fn read_csv<R: std::io::Read>(reader: R, cfg: &Resolved) -> Result<Vec<CsvRow>, CsvError> {
    let mut rows = Vec::new();
    for_each_csv_row(reader, |row| {
        row.activity
            .evaluate(cfg)
            .map_err(|source| CsvError::Eval {
                line: row.line,
                content: row.content.clone(),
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
    let with_mode = if found == CSV_HEADER {
        true
    } else if found == CSV_HEADER_V1 {
        false
    } else {
        return Err(CsvError::Header {
            expected: CSV_HEADER.join(","),
            found: found.join(","),
        });
    };
    let mut record = csv::StringRecord::new();
    loop {
        match reader.read_record(&mut record) {
            Ok(false) => break,
            Ok(true) => {
                let line = record.position().map(|p| p.line()).unwrap_or(0);
                let activity = parse_record(&record, line, with_mode)?;
                let content = record.iter().collect::<Vec<_>>().join(",");
                f(CsvRow {
                    line,
                    content,
                    activity,
                })?;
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
    use crate::config::{Co2Config, MachineKind, TransportModeConfig};

    fn config(diesel_source: DieselSource) -> Resolved {
        Co2Config {
            transport_modes: vec![
                TransportModeConfig {
                    mode: "road".into(),
                    kg_per_t_km: 0.1,
                },
                TransportModeConfig {
                    mode: "barge".into(),
                    kg_per_t_km: 0.03,
                },
            ],
            diesel_source,
            machinery: vec![
                MachineKind {
                    kind: "Excavator".into(),
                    fuel_rate_l_per_h: 18.0,
                    fuel: "Diesel".into(),
                },
                MachineKind {
                    kind: "tower crane".into(),
                    fuel_rate_l_per_h: 5.0,
                    fuel: "Petrol".into(),
                },
            ],
            factors: vec![crate::config::FactorConfig {
                category: "Site".into(),
                item: "Petrol".into(),
                factor: 2.9,
                unit: "tCO2/t".into(),
                transport_t: None,
                density_kg_per_m3: Some(745.0),
            }],
            ..Co2Config::default()
        }
        .resolve()
        .unwrap()
    }

    fn cfg() -> Resolved {
        config(DieselSource::Machinery)
    }

    fn eval_with(csv_row: &str, cfg: &Resolved) -> Result<Option<Emission>, CsvError> {
        let text = format!("{}\n{csv_row}\n", CSV_HEADER.join(","));
        let rows = read_csv(text.as_bytes(), cfg)?;
        Ok(rows[0].activity.evaluate(cfg).unwrap())
    }

    fn eval(csv_row: &str) -> Result<Emission, CsvError> {
        Ok(eval_with(csv_row, &cfg())?.expect("an emission row"))
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() < tol
    }

    #[test]
    fn hand_computed_rows() {
        // Eq. 27: 10 t × 2380 kgCO2e/t = 23.80 t.
        let e = eval("2026-03-01T08:00:00Z,material,Hot rolled carbon steel beam,10,t,,,").unwrap();
        assert_eq!(e.category, Category::Materials);
        assert!(close(e.t, 23.80, 1e-9), "{e:?}");
        // Eq. 31: 10 MWh × 0.581 tCO2/MWh = 5.81 t, in MWh or kWh.
        let e = eval("2026-03-01,energy,electricity,10,MWh,,,").unwrap();
        assert_eq!(e.category, Category::Energy);
        assert!(close(e.t, 5.81, 1e-9), "{e:?}");
        let e = eval("2026-03-01,energy,Electricity,10000,kWh,,,").unwrap();
        assert!(close(e.t, 5.81, 1e-9), "{e:?}");
        // Eq. 29: 100 worker-days × 0.95 kg = 0.095 t.
        let e = eval("2026-03-01,labour,worker,100,worker-day,,,").unwrap();
        assert!(close(e.t, 0.095, 1e-12), "{e:?}");
        // Eq. 30: 18 L/h × 10 h × 0.835 kg/L × 3.15 kg/kg = 0.473445 t.
        let e = eval("2026-03-01,machinery,excavator,10,h,,,").unwrap();
        assert_eq!(e.category, Category::Machinery);
        assert!(close(e.t, 0.473_445, 1e-12), "{e:?}");
    }

    #[test]
    fn transport_is_mass_times_distance_times_the_mode_factor() {
        // Road: 20 t × 35 km × 0.1 kgCO2e/t·km = 70 kg = 0.070 t.
        let e = eval("2026-03-01,transport,Portland cement,20,t,35,road,").unwrap();
        assert_eq!(e.category, Category::Transport);
        assert!(close(e.t, 0.070, 1e-12), "{e:?}");
        // Barge (site mode, case-insensitive): 20 t × 35 km × 0.03 = 21 kg.
        let e = eval("2026-03-01,transport,Portland cement,20,t,35,Barge,").unwrap();
        assert!(close(e.t, 0.021, 1e-12), "{e:?}");
        // Rail keeps its default 0.0113: 20 000 kg × 35 km × 0.0113e-6 t/kg·km = 7.91 kg.
        let e = eval("2026-03-01,transport,Portland cement,20000,kg,35,rail,").unwrap();
        assert!(close(e.t, 0.007_91, 1e-12), "{e:?}");
        // 1000 L of diesel by road over 100 km: 835 kg × 100 km × 0.1e-6 = 8.35 kg.
        let e = eval("2026-03-01,transport,Diesel,1000,L,100,road,").unwrap();
        assert!(close(e.t, 0.008_35, 1e-12), "{e:?}");
    }

    #[test]
    fn given_total_transport_rows_are_refused_with_their_line() {
        let err = eval("2026-03-01,transport,Concrete C30,,,,,")
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("line 2 (`2026-03-01,transport,Concrete C30,,,,,`)"),
            "{err}"
        );
        assert!(err.contains("project total"), "{err}");
        for (row, needle) in [
            ("2026-03-01,transport,Gravel,3,t,,road,", "distance_km"),
            ("2026-03-01,transport,Gravel,3,t,10,,", "mode"),
            ("2026-03-01,transport,Gravel,3,t,10,air,", "air"),
            ("2026-03-01,transport,Gravel,3,m3,10,road,", "volume"),
        ] {
            let err = eval(row).unwrap_err().to_string();
            assert!(err.contains(needle), "{row}: {err}");
        }
    }

    #[test]
    fn diesel_is_booked_by_the_chosen_record_only() {
        // Default (machinery): energy diesel refused, machine hours booked.
        let row = "2026-03-01,energy,Diesel,1000,L,,,";
        let err = eval_with(row, &cfg()).unwrap_err().to_string();
        assert!(err.contains("line 2") && err.contains(row), "{err}");
        assert!(err.contains("diesel_source"), "{err}");
        assert!(eval_with("2026-03-01,machinery,excavator,1,h,,,", &cfg()).is_ok());
        // diesel_source = "energy": 1000 L × 0.835 kg/L × 3.15 = 2.63025 t booked as Eq. 31,
        // diesel machine hours refused, a non-diesel machine still accepted.
        let energy = config(DieselSource::Energy);
        let e = eval_with(row, &energy).unwrap().unwrap();
        assert_eq!(e.category, Category::Energy);
        assert!(close(e.t, 2.630_25, 1e-9), "{e:?}");
        let err = eval_with("2026-03-01,machinery,excavator,1,h,,,", &energy)
            .unwrap_err()
            .to_string();
        assert!(err.contains("excavator") && err.contains("twice"), "{err}");
        assert!(eval_with("2026-03-01,machinery,tower crane,1,h,,,", &energy).is_ok());
    }

    #[test]
    fn progress_rows_are_observations_not_emissions() {
        let text = format!(
            "{}\n2026-03-01,progress,,95,m3,,,foundations\n2026-03-02,progress,,40,%,,,roof\n",
            CSV_HEADER.join(",")
        );
        let rows = read_csv(text.as_bytes(), &cfg()).unwrap();
        assert_eq!(rows[0].activity.evaluate(&cfg()).unwrap(), None);
        let p = rows[0].activity.progress().unwrap().unwrap();
        assert_eq!(p.element, "foundations");
        assert_eq!(p.source, ProgressSource::Activity);
        assert_eq!(
            p.value,
            ProgressValue::Built {
                value: 95.0,
                unit: "m3".into()
            }
        );
        let p = rows[1].activity.progress().unwrap().unwrap();
        assert_eq!(p.value, ProgressValue::Fraction(0.4));
        let err = eval_with("2026-03-01,progress,,3,m3,,,", &cfg()).unwrap_err();
        assert!(err.to_string().contains("segment"), "{err}");
        let err = eval_with("2026-03-01,progress,,3,bricks,,,wall", &cfg()).unwrap_err();
        assert!(err.to_string().contains("bricks"), "{err}");
    }

    #[test]
    fn errors_name_the_line() {
        let text = format!(
            "{}\n2026-03-01,material,Gravel,3,t,,,\n2026-03-01,material,Gravel,3,tons,,,\n",
            CSV_HEADER.join(",")
        );
        let err = read_csv(text.as_bytes(), &cfg()).unwrap_err();
        assert!(err.to_string().starts_with("line 3"), "{err}");
        assert!(err.to_string().contains("tons"), "{err}");
        for (row, needle) in [
            ("2026-03-01,material,Gravel,3,m3,,,", "volume"),
            ("2026-03-01T08:00:00,material,Gravel,3,t,,,", "zone"),
            ("2026-03-01,demolition,Gravel,3,t,,,", "kind"),
            ("2026-03-01,machinery,crane,3,h,,,", "crane"),
            ("2026-03-01,machinery,excavator,3,L,,,", "volume"),
            ("2026-03-01,material,Copper,3,t,,,", "ambiguous"),
            ("2026-03-01,labour,worker,3,h,,,", "worker-time"),
            ("2026-03-01,material,Gravel,,t,,,", "quantity"),
        ] {
            let err = eval(row).unwrap_err().to_string();
            assert!(err.starts_with("line 2"), "{row}: {err}");
            assert!(err.contains(needle), "{row}: {err}");
        }
        let bad_header = "time,kind,item,quantity,unit,distance,segment\n";
        assert!(matches!(
            read_csv(bad_header.as_bytes(), &cfg()),
            Err(CsvError::Header { .. })
        ));
    }

    #[test]
    fn the_header_without_mode_is_still_read() {
        let text = format!(
            "{}\n2026-03-01,material,Gravel,3,t,,\n2026-03-01,transport,Gravel,3,t,10,\n",
            CSV_HEADER_V1.join(",")
        );
        let err = read_csv(text.as_bytes(), &cfg()).unwrap_err().to_string();
        assert!(err.starts_with("line 3") && err.contains("mode"), "{err}");
        let ok = format!(
            "{}\n2026-03-01,material,Gravel,3,t,,\n",
            CSV_HEADER_V1.join(",")
        );
        assert_eq!(read_csv(ok.as_bytes(), &cfg()).unwrap().len(), 1);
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
