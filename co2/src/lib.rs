//! CO2 accounting of S0 §2 (Eq. 26–32) with the factors of S0 Table 1: a factor catalogue,
//! typed quantities, activity records (CSV and live), progress observations, an idempotent
//! SQLite ledger and period reports (JSON, CSV, SVG/PNG charts).
//!
//! Two figures, never summed: Eq. 26 (C_js, the activity-based account of materials,
//! transport, labour, machinery and energy, Eq. 27–31) and Eq. 32 (CO2_md, the progress-based
//! estimate from design emissions, which already contain what Eq. 27–31 count).
//!
//! Modules: [`units`] (typed quantities), [`catalogue`] (S0 Table 1 + site factors),
//! [`config`] (the `[co2]` section of site.toml), [`equations`] (Eq. 26–32), [`activity`]
//! (records, CSV, evaluation), [`design`] (Eq. 32 design lines and progress), [`ledger`]
//! (SQLite), [`report`] (periods, EN 15978, trace), [`chart`] (SVG and PNG via `plotters`).
//!
//! # Live activity API (for the host)
//! ```no_run
//! use co2::{Ledger, LiveActivity, LiveKind, PeriodSpec, Report};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let config = co2::Co2Config::default(); // the site file's `[co2]`
//! let ledger = Ledger::open("ledger.db")?; // or Ledger::open_in_memory()
//! // Once per interval, record what accrued *during* it, under a key unique per interval:
//! // recording the same key again is a no-op (replays count once).
//! ledger.record_live(&LiveActivity {
//!     site_id: "chengbei-110kv",
//!     source: "host",
//!     key: "labour/2026-12-13T10:00:00Z",
//!     time_us: 1_797_156_000_000_000,
//!     kind: LiveKind::Labour { worker_seconds: 6.0 * 60.0 },
//! })?;
//! ledger.record_live(&LiveActivity {
//!     site_id: "chengbei-110kv",
//!     source: "host",
//!     key: "machinery/excavator/2026-12-13T10:00:00Z",
//!     time_us: 1_797_156_000_000_000,
//!     kind: LiveKind::Machinery { kind: "excavator", operating_seconds: 60.0 },
//! })?;
//! let design = config.design_lines(); // or lines from the design model
//! let report = Report::build(&ledger, &config, &design, "chengbei-110kv", PeriodSpec::seconds(10))?;
//! println!("Eq. 26: {} tCO2e, Eq. 32: {} tCO2e", report.eq26.total.total_t, report.eq32.total_t);
//! # Ok(()) }
//! ```
//! Labour is worker-time: worker-seconds are converted to the configured labour unit
//! (`labour_unit`, default `worker-day` of `worker_day_hours` = 8 h) and multiplied by
//! `labour_kg_per_unit` (S0: 0.95 kg). S0 gives 0.95 kgCO2 per "unit" without defining the
//! unit; the 8-h worker-day is this project's reading (every report says so). So one worker present for 8 h = 0.95 kgCO2e, and a
//! 60 s scenario with 6 workers is 360 worker-s = 0.0125 worker-day = 1.19e-5 tCO2e.
//! Machinery is operating seconds × the kind's `fuel_rate_l_per_h` × the fuel's factor
//! (diesel 3.15 tCO2/t at 0.835 kg/L = 2.630 kgCO2e/L). A machine kind missing from
//! `[[co2.machinery]]` is an error at report time naming the entry (never a guessed rate).
//!
//! With `diesel_source = "energy"` machine hours of diesel machines are not booked (diesel
//! comes from energy rows instead).
//!
//! [`estimate_live_t`] computes the same figure without a ledger (the simulator's truth): the
//! live part of Eq. 26 only (labour + machinery), never Eq. 32.

pub mod activity;
pub mod catalogue;
pub mod chart;
pub mod config;
pub mod design;
pub mod equations;
pub mod ledger;
pub mod report;
pub mod units;

use std::borrow::Borrow;

pub use activity::{Activity, ActivityKind, CsvError, EvalError};
pub use catalogue::{Catalogue, CatalogueError, Factor};
pub use config::{
    Co2Config, ConfigError, DieselSource, FactorConfig, MachineKind, SegmentConfig,
    TransportModeConfig,
};
pub use design::{DesignError, DesignLine, Progress, ProgressSource, ProgressValue};
pub use equations::{Breakdown, Category};
pub use ledger::{Entry, IngestSummary, Ledger, LedgerError, LiveActivity, LiveKind};
pub use report::{trace, Eq26Report, Eq32Report, PeriodSpec, Report, ReportError};

/// Errors of [`estimate_live_t`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateError {
    /// The config does not resolve.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A machine kind is not configured.
    #[error("unknown machine kind `{kind}` (add it to [[co2.machinery]])")]
    UnknownMachine {
        /// The kind.
        kind: String,
    },
    /// A duration is negative or not finite.
    #[error("{what} = {value} s is not a finite, non-negative duration")]
    BadSeconds {
        /// `worker_seconds` or the machine kind.
        what: String,
        /// The value.
        value: f64,
    },
}

/// tCO2e of live activity — labour (Eq. 29) plus machinery (Eq. 30), the live part of Eq. 26
/// — with the same factors the ledger's reports use: `worker_seconds` summed over workers,
/// and operating seconds per machine kind (any map or list of `(kind, seconds)`, e.g.
/// `&HashMap<String, f64>`). Diesel machines count nothing when the site books diesel from
/// energy rows (`diesel_source = "energy"`), as the live ledger then does not book them.
pub fn estimate_live_t<I, K, V>(
    worker_seconds: f64,
    machine_seconds_by_kind: I,
    config: &Co2Config,
) -> Result<f64, EstimateError>
where
    I: IntoIterator<Item = (K, V)>,
    K: AsRef<str>,
    V: Borrow<f64>,
{
    let resolved = config.resolve()?;
    let check = |what: &str, value: f64| {
        if value.is_finite() && value >= 0.0 {
            Ok(value)
        } else {
            Err(EstimateError::BadSeconds {
                what: what.to_string(),
                value,
            })
        }
    };
    let mut t = equations::labour_t(
        check("worker_seconds", worker_seconds)?,
        resolved.labour_t_per_worker_s,
    );
    for (kind, seconds) in machine_seconds_by_kind {
        let kind = kind.as_ref();
        let seconds = check(kind, *seconds.borrow())?;
        let machine = resolved
            .machines
            .get(&kind.trim().to_lowercase())
            .ok_or_else(|| EstimateError::UnknownMachine {
                kind: kind.to_string(),
            })?;
        if machine.diesel && resolved.diesel_source == DieselSource::Energy {
            continue;
        }
        t += equations::machinery_t(
            machine.fuel_rate_l_per_h,
            machine.fuel_t_per_l,
            seconds / units::SECONDS_PER_HOUR,
        );
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn config() -> Co2Config {
        Co2Config {
            machinery: vec![MachineKind {
                kind: "excavator".into(),
                fuel_rate_l_per_h: 18.0,
                fuel: "Diesel".into(),
            }],
            ..Co2Config::default()
        }
    }

    #[test]
    fn estimate_matches_hand_computation() {
        let mut m = HashMap::new();
        m.insert("excavator".to_string(), 1800.0);
        let t = estimate_live_t(100.0 * 8.0 * 3600.0, &m, &config()).unwrap();
        let expected = 0.095 + 18.0 * 0.5 * 0.835 * 3.15e-3;
        assert!((t - expected).abs() < 1e-12, "{t} vs {expected}");
        let none: [(&str, f64); 0] = [];
        assert_eq!(estimate_live_t(0.0, none, &config()).unwrap(), 0.0);
    }

    #[test]
    fn estimate_refuses_unknown_kinds_and_bad_seconds() {
        assert!(matches!(
            estimate_live_t(0.0, [("crane", 1.0)], &config()),
            Err(EstimateError::UnknownMachine { .. })
        ));
        assert!(estimate_live_t(-1.0, [("excavator", 1.0)], &config()).is_err());
    }

    #[test]
    fn diesel_machines_count_nothing_live_when_diesel_comes_from_energy_rows() {
        let cfg = Co2Config {
            diesel_source: DieselSource::Energy,
            ..config()
        };
        // Only labour: 8 h × 3600 worker-s = 1 worker-day = 0.95 kg.
        let t = estimate_live_t(8.0 * 3600.0, [("excavator", 3600.0)], &cfg).unwrap();
        assert!((t - 0.95e-3).abs() < 1e-15, "{t}");
    }

    #[test]
    fn estimate_equals_ledger_report() {
        let ledger = Ledger::open_in_memory().unwrap();
        ledger
            .record_live(&LiveActivity {
                site_id: "s",
                source: "host",
                key: "labour/0",
                time_us: 0,
                kind: LiveKind::Labour {
                    worker_seconds: 360.0,
                },
            })
            .unwrap();
        ledger
            .record_live(&LiveActivity {
                site_id: "s",
                source: "host",
                key: "machinery/excavator/0",
                time_us: 30_000_000,
                kind: LiveKind::Machinery {
                    kind: "excavator",
                    operating_seconds: 60.0,
                },
            })
            .unwrap();
        let report = Report::build(&ledger, &config(), &[], "s", PeriodSpec::seconds(60)).unwrap();
        let estimate = estimate_live_t(360.0, [("excavator", 60.0)], &config()).unwrap();
        assert!((report.eq26.total.total_t - estimate).abs() < 1e-15);
        assert_eq!(report.periods.len(), 1);
    }
}
