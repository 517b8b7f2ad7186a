//! Period reports (the shape of S0 Table 2 and Fig. 11): per period and in total the five parts
//! of Eq. 26 in tCO2e, the cumulative series, the design baseline and the EN 15978 grouping.
//!
//! JSON keys: `{"periods":[{"start","end","materials_t","transport_t","labour_t","machinery_t",
//! "energy_t","total_t"}],"total":{…six keys…},"baseline_t":…,"cumulative_t":[…],
//! "en15978":[{"module","name","t"}…]}`. Periods are half-open `[start, end)` in UTC.

use std::io::Write;

use serde::Serialize;

use crate::activity::{format_time_us, Emission, EvalError};
use crate::config::{Co2Config, ConfigError, Resolved};
use crate::equations::{Breakdown, Category};
use crate::ledger::{Entry, Ledger, LedgerError};

/// Microseconds in one second.
const US_PER_S: i64 = 1_000_000;
/// Seconds in one day.
const S_PER_DAY: u64 = 86_400;

/// Errors of building a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The config does not resolve.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The ledger failed.
    #[error(transparent)]
    Ledger(#[from] LedgerError),
    /// A stored entry cannot be evaluated with this config.
    #[error("ledger entry {id} (source `{source_name}`, key `{key}`): {error}")]
    Eval {
        /// Entry id.
        id: i64,
        /// Entry source.
        source_name: String,
        /// Entry key.
        key: String,
        /// Why.
        error: Box<EvalError>,
    },
    /// The period length is zero.
    #[error("period length must be > 0 s")]
    ZeroPeriod,
    /// An entry falls outside the requested periods.
    #[error("ledger entry {id} at {time} is outside the report's periods [{start}, {end})")]
    OutOfRange {
        /// Entry id.
        id: i64,
        /// Its time.
        time: String,
        /// Report start.
        start: String,
        /// Report end.
        end: String,
    },
    /// Writing the CSV failed.
    #[error("writing report CSV: {source}")]
    Io {
        /// The I/O error.
        source: std::io::Error,
    },
}

/// How to cut time into periods.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PeriodSpec {
    /// Length of one period, seconds.
    pub length_s: u64,
    /// Start of the first period, UTC µs. Default: the earliest entry, floored to UTC
    /// midnight for whole-day periods, else to the whole second.
    pub start_us: Option<i64>,
    /// Number of periods. Default: as many as reach the latest entry.
    pub count: Option<u32>,
}

impl PeriodSpec {
    /// Periods of `n` days.
    pub fn days(n: u32) -> PeriodSpec {
        PeriodSpec {
            length_s: u64::from(n) * S_PER_DAY,
            start_us: None,
            count: None,
        }
    }

    /// Periods of `n` seconds (live scenarios last about a minute).
    pub fn seconds(n: u64) -> PeriodSpec {
        PeriodSpec {
            length_s: n,
            start_us: None,
            count: None,
        }
    }
}

/// One period's row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PeriodRow {
    /// Start, ISO 8601 UTC.
    pub start: String,
    /// End (exclusive), ISO 8601 UTC.
    pub end: String,
    /// Start, UTC µs.
    #[serde(skip)]
    pub start_us: i64,
    /// End, UTC µs.
    #[serde(skip)]
    pub end_us: i64,
    /// The five parts and the total.
    #[serde(flatten)]
    pub breakdown: Breakdown,
}

/// One EN 15978 life-cycle module.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModuleRow {
    /// `A1-A3`, `A4` or `A5`.
    pub module: &'static str,
    /// What it covers.
    pub name: &'static str,
    /// tCO2e.
    pub t: f64,
}

/// A period report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// One row per period.
    pub periods: Vec<PeriodRow>,
    /// Sum over periods.
    pub total: Breakdown,
    /// Design baseline, tCO2e (config `baseline_t`, else the segments' design sum).
    pub baseline_t: Option<f64>,
    /// Cumulative `total_t` at the end of each period (S0 Fig. 11B).
    pub cumulative_t: Vec<f64>,
    /// The totals by EN 15978 module (A1–A3 materials, A4 transport, A5 construction).
    pub en15978: Vec<ModuleRow>,
    /// Entries counted.
    #[serde(skip)]
    pub entries: u64,
}

/// One entry behind a total, with what it contributed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TracedEntry {
    /// Period index the entry falls in.
    pub period: usize,
    /// The ledger entry.
    pub entry: Entry,
    /// What it contributed.
    pub emission: Emission,
}

fn floor_div(a: i64, b: i64) -> i64 {
    a.div_euclid(b) * b
}

struct Evaluated {
    entries: Vec<(Entry, Emission)>,
}

fn evaluate_all(
    ledger: &Ledger,
    resolved: &Resolved,
    site_id: &str,
) -> Result<Evaluated, ReportError> {
    let mut entries = Vec::new();
    let mut eval_error = None;
    ledger.for_each_effective(site_id, |entry| {
        match entry.activity.evaluate(resolved) {
            Ok(e) => entries.push((entry, e)),
            Err(error) if eval_error.is_none() => {
                eval_error = Some(ReportError::Eval {
                    id: entry.id,
                    source_name: entry.source.clone(),
                    key: entry.key.clone(),
                    error: Box::new(error),
                })
            }
            Err(_) => {}
        }
        Ok(())
    })?;
    match eval_error {
        Some(e) => Err(e),
        None => Ok(Evaluated { entries }),
    }
}

/// Start, period length (µs) and count of the periods covering `times`.
fn layout(
    spec: &PeriodSpec,
    times: impl Iterator<Item = i64> + Clone,
) -> Result<(i64, i64, usize), ReportError> {
    if spec.length_s == 0 {
        return Err(ReportError::ZeroPeriod);
    }
    let length_us = i64::try_from(spec.length_s)
        .unwrap_or(i64::MAX / US_PER_S)
        .saturating_mul(US_PER_S);
    let min = times.clone().min();
    let max = times.max();
    let start_us = match (spec.start_us, min) {
        (Some(s), _) => s,
        (None, Some(min)) if spec.length_s.is_multiple_of(S_PER_DAY) => {
            floor_div(min, S_PER_DAY as i64 * US_PER_S)
        }
        (None, Some(min)) => floor_div(min, US_PER_S),
        (None, None) => 0,
    };
    let count = match (spec.count, max) {
        (Some(n), _) => n as usize,
        (None, Some(max)) if max >= start_us => ((max - start_us) / length_us + 1) as usize,
        (None, _) => 0,
    };
    Ok((start_us, length_us, count))
}

impl Report {
    /// Builds the report of `site_id` from the ledger with the site's `[co2]` config.
    pub fn build(
        ledger: &Ledger,
        config: &Co2Config,
        site_id: &str,
        spec: PeriodSpec,
    ) -> Result<Report, ReportError> {
        let resolved = config.resolve()?;
        // One scan: (id, time, category, t) per effective entry; 24 bytes each.
        let mut evaluated: Vec<(i64, i64, Category, f64)> = Vec::new();
        let mut failed: Option<(i64, EvalError)> = None;
        ledger.for_each_effective_activity(site_id, |id, activity| {
            match activity.evaluate_t(&resolved) {
                Ok((category, t)) => evaluated.push((id, activity.time_us, category, t)),
                Err(error) if failed.is_none() => failed = Some((id, error)),
                Err(_) => {}
            }
            Ok(())
        })?;
        if let Some((id, error)) = failed {
            let entry = ledger.entry(site_id, id)?;
            return Err(ReportError::Eval {
                id,
                source_name: entry.as_ref().map(|e| e.source.clone()).unwrap_or_default(),
                key: entry.map(|e| e.key).unwrap_or_default(),
                error: Box::new(error),
            });
        }
        let (start_us, length_us, count) = layout(&spec, evaluated.iter().map(|e| e.1))?;
        let end_us = start_us.saturating_add(length_us.saturating_mul(count as i64));
        let mut periods: Vec<PeriodRow> = (0..count)
            .map(|i| {
                let s = start_us + length_us * i as i64;
                PeriodRow {
                    start: format_time_us(s),
                    end: format_time_us(s + length_us),
                    start_us: s,
                    end_us: s + length_us,
                    breakdown: Breakdown::default(),
                }
            })
            .collect();
        for &(id, t, category, tco2) in &evaluated {
            if t < start_us || t >= end_us {
                return Err(ReportError::OutOfRange {
                    id,
                    time: format_time_us(t),
                    start: format_time_us(start_us),
                    end: format_time_us(end_us),
                });
            }
            let index = ((t - start_us) / length_us) as usize;
            periods[index].breakdown.add(category, tco2);
        }
        let mut total = Breakdown::default();
        let mut cumulative_t = Vec::with_capacity(periods.len());
        for p in &periods {
            total = total.plus(&p.breakdown);
            cumulative_t.push(total.total_t);
        }
        let en15978 = vec![
            ModuleRow {
                module: "A1-A3",
                name: "Product stage: materials (Eq. 27, 32)",
                t: total.materials_t,
            },
            ModuleRow {
                module: "A4",
                name: "Transport to site (Eq. 28)",
                t: total.transport_t,
            },
            ModuleRow {
                module: "A5",
                name: "Construction process: machinery, site energy, labour (Eq. 29-31)",
                t: total.machinery_t + total.energy_t + total.labour_t,
            },
        ];
        Ok(Report {
            periods,
            total,
            baseline_t: resolved.baseline_t,
            cumulative_t,
            en15978,
            entries: evaluated.len() as u64,
        })
    }

    /// The report as pretty JSON.
    pub fn to_json(&self) -> String {
        // Serialising plain numbers and strings cannot fail; fall back to an error object.
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
    }

    /// Writes the report as CSV: one row per period, then a `total` row; columns
    /// `period,start,end,materials_t,transport_t,labour_t,machinery_t,energy_t,total_t,cumulative_t,baseline_t`.
    pub fn write_csv(&self, mut out: impl Write) -> Result<(), ReportError> {
        let io = |source| ReportError::Io { source };
        let baseline = self.baseline_t.map(|b| format!("{b}")).unwrap_or_default();
        writeln!(
            out,
            "period,start,end,materials_t,transport_t,labour_t,machinery_t,energy_t,total_t,cumulative_t,baseline_t"
        )
        .map_err(io)?;
        let row = |b: &Breakdown| {
            format!(
                "{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
                b.materials_t, b.transport_t, b.labour_t, b.machinery_t, b.energy_t, b.total_t
            )
        };
        for (i, p) in self.periods.iter().enumerate() {
            writeln!(
                out,
                "T{},{},{},{},{:.6},{baseline}",
                i + 1,
                p.start,
                p.end,
                row(&p.breakdown),
                self.cumulative_t[i]
            )
            .map_err(io)?;
        }
        let (start, end) = match (self.periods.first(), self.periods.last()) {
            (Some(f), Some(l)) => (f.start.as_str(), l.end.as_str()),
            _ => ("", ""),
        };
        writeln!(
            out,
            "total,{start},{end},{},{:.6},{baseline}",
            row(&self.total),
            self.total.total_t
        )
        .map_err(io)?;
        Ok(())
    }
}

/// Lists the entries behind a total: those of `period` (index, or all) and `category` (or
/// all), with what each contributed — the sum of their `emission.t` is the report's figure.
pub fn trace(
    ledger: &Ledger,
    config: &Co2Config,
    site_id: &str,
    spec: PeriodSpec,
    period: Option<usize>,
    category: Option<Category>,
) -> Result<Vec<TracedEntry>, ReportError> {
    let resolved = config.resolve()?;
    let evaluated = evaluate_all(ledger, &resolved, site_id)?;
    let (start_us, length_us, _) = layout(
        &spec,
        evaluated.entries.iter().map(|(e, _)| e.activity.time_us),
    )?;
    Ok(evaluated
        .entries
        .into_iter()
        .filter_map(|(entry, emission)| {
            let index = (entry.activity.time_us - start_us).div_euclid(length_us);
            let index = usize::try_from(index).ok()?;
            let period_ok = period.is_none_or(|p| p == index);
            let category_ok = category.is_none_or(|c| c == emission.category);
            (period_ok && category_ok).then_some(TracedEntry {
                period: index,
                entry,
                emission,
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::activity::{read_csv, CSV_HEADER};
    use crate::config::MachineKind;
    use crate::ledger::{LiveActivity, LiveKind};

    fn config() -> Co2Config {
        Co2Config {
            baseline_t: Some(225.0),
            machinery: vec![MachineKind {
                kind: "excavator".into(),
                fuel_rate_l_per_h: 18.0,
                fuel: "Diesel".into(),
            }],
            ..Co2Config::default()
        }
    }

    const ROWS: &str = "2026-03-01T08:00:00Z,material,Hot rolled carbon steel beam,10,t,,
2026-03-02T08:00:00Z,energy,Diesel,1000,L,,
2026-03-09T08:00:00Z,energy,Electricity,10,MWh,,
2026-03-10T08:00:00Z,labour,worker,100,worker-day,,
2026-03-16T08:00:00Z,transport,Hot rolled carbon steel beam,,,,
";

    fn ledger_with_rows() -> Ledger {
        let mut ledger = Ledger::open_in_memory().unwrap();
        let text = format!("{}\n{ROWS}", CSV_HEADER.join(","));
        let rows = read_csv(text.as_bytes(), &config().resolve().unwrap()).unwrap();
        ledger.ingest_csv_rows("s", &rows).unwrap();
        ledger
    }

    #[test]
    fn weekly_report_has_table2_shape() {
        let ledger = ledger_with_rows();
        let r = Report::build(&ledger, &config(), "s", PeriodSpec::days(7)).unwrap();
        assert_eq!(r.periods.len(), 3);
        assert_eq!(r.periods[0].start, "2026-03-01T00:00:00Z");
        assert_eq!(r.periods[0].end, "2026-03-08T00:00:00Z");
        assert!((r.periods[0].breakdown.materials_t - 23.80).abs() < 1e-9);
        assert!((r.periods[0].breakdown.energy_t - 2.630_25).abs() < 1e-9);
        assert!((r.periods[1].breakdown.energy_t - 5.81).abs() < 1e-9);
        assert!((r.periods[1].breakdown.labour_t - 0.095).abs() < 1e-12);
        assert!((r.periods[2].breakdown.transport_t - 0.79).abs() < 1e-12);
        let expected_total = 23.80 + 2.630_25 + 5.81 + 0.095 + 0.79;
        assert!((r.total.total_t - expected_total).abs() < 1e-9);
        assert!((r.total.eq26_total_t() - r.total.total_t).abs() < 1e-9);
        assert!((r.cumulative_t[2] - expected_total).abs() < 1e-9);
        assert_eq!(r.baseline_t, Some(225.0));
        let a5: f64 = r
            .en15978
            .iter()
            .filter(|m| m.module == "A5")
            .map(|m| m.t)
            .sum();
        assert!((a5 - (2.630_25 + 5.81 + 0.095)).abs() < 1e-9);
        let json: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
        let keys: Vec<&str> = json["periods"][0]
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        for k in [
            "start",
            "end",
            "materials_t",
            "transport_t",
            "labour_t",
            "machinery_t",
            "energy_t",
            "total_t",
        ] {
            assert!(keys.contains(&k), "{k} missing from {keys:?}");
        }
        assert_eq!(json["total"].as_object().unwrap().len(), 6);
        assert_eq!(json["cumulative_t"].as_array().unwrap().len(), 3);
    }

    #[test]
    fn ingesting_twice_gives_the_same_totals() {
        let mut ledger = ledger_with_rows();
        let before = Report::build(&ledger, &config(), "s", PeriodSpec::days(7)).unwrap();
        let text = format!("{}\n{ROWS}", CSV_HEADER.join(","));
        let rows = read_csv(text.as_bytes(), &config().resolve().unwrap()).unwrap();
        let summary = ledger.ingest_csv_rows("s", &rows).unwrap();
        assert_eq!(summary.inserted, 0);
        let after = Report::build(&ledger, &config(), "s", PeriodSpec::days(7)).unwrap();
        assert_eq!(before, after);
    }

    #[test]
    fn corrections_change_the_total_and_trace_lists_the_entries() {
        let ledger = ledger_with_rows();
        let entries = ledger.entries("s").unwrap();
        let beam = entries
            .iter()
            .find(|e| e.activity.item.contains("beam"))
            .unwrap();
        let mut fixed = beam.activity.clone();
        fixed.quantity = Some(5.0);
        ledger
            .correct("s", beam.id, "supervisor", "fix-1", &fixed)
            .unwrap();
        let r = Report::build(&ledger, &config(), "s", PeriodSpec::days(7)).unwrap();
        assert!((r.periods[0].breakdown.materials_t - 11.90).abs() < 1e-9);
        let traced = trace(
            &ledger,
            &config(),
            "s",
            PeriodSpec::days(7),
            Some(0),
            Some(Category::Materials),
        )
        .unwrap();
        assert_eq!(traced.len(), 1);
        assert_eq!(traced[0].entry.corrects, Some(beam.id));
        let sum: f64 = traced.iter().map(|t| t.emission.t).sum();
        assert!((sum - r.periods[0].breakdown.materials_t).abs() < 1e-12);
    }

    #[test]
    fn live_seconds_periods_and_unknown_machine_is_named() {
        let ledger = Ledger::open_in_memory().unwrap();
        for (i, key) in ["m/0", "m/1", "m/2"].iter().enumerate() {
            ledger
                .record_live(&LiveActivity {
                    site_id: "s",
                    source: "host",
                    key,
                    time_us: 1_000_000 * (10 * i as i64 + 5),
                    kind: LiveKind::Machinery {
                        kind: "excavator",
                        operating_seconds: 3600.0,
                    },
                })
                .unwrap();
        }
        let r = Report::build(&ledger, &config(), "s", PeriodSpec::seconds(20)).unwrap();
        assert_eq!(r.periods.len(), 2);
        let per_hour = 18.0 * 0.835 * 3.15e-3;
        assert!((r.periods[0].breakdown.machinery_t - 2.0 * per_hour).abs() < 1e-12);
        ledger
            .record_live(&LiveActivity {
                site_id: "s",
                source: "host",
                key: "m/3",
                time_us: 0,
                kind: LiveKind::Machinery {
                    kind: "crane",
                    operating_seconds: 1.0,
                },
            })
            .unwrap();
        let err = Report::build(&ledger, &config(), "s", PeriodSpec::seconds(20)).unwrap_err();
        assert!(
            err.to_string().contains("crane") && err.to_string().contains("m/3"),
            "{err}"
        );
    }

    #[test]
    fn csv_has_a_row_per_period_and_a_total() {
        let ledger = ledger_with_rows();
        let r = Report::build(&ledger, &config(), "s", PeriodSpec::days(7)).unwrap();
        let mut out = Vec::new();
        r.write_csv(&mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 1 + 3 + 1);
        assert!(lines[1].starts_with("T1,2026-03-01T00:00:00Z,"));
        assert!(lines[4].starts_with("total,"));
        assert!(lines[4].ends_with(",225"));
    }
}
