//! Period reports (the shape of S0 Table 2 and Fig. 11): Eq. 26 — the activity-based account,
//! its total and five parts — and Eq. 32 — the progress-based estimate from design
//! emissions — as two separate objects, per period and in total, each with its EN 15978
//! grouping, against the design baseline. The two are never summed: Eq. 32's design
//! emissions already contain what Eq. 27–31 count.
//!
//! JSON: `{"periods":[{"start","end","eq26":{"materials_t","transport_t","labour_t",
//! "machinery_t","energy_t","total_t"},"eq26_cumulative_t","eq32":{"cumulative_t",
//! "increment_t"}}],"eq26":{"equation","total_t",…five parts…,"cumulative_t":[…],
//! "en15978":[{"module","name","t"}],"labour_unit","labour_kg_per_unit","labour_unit_note",
//! "diesel_source"},"eq32":{"equation","note","total_t","design_total_t","elements":[{"id",
//! "item","name","design_t","x_m","x_d","unit","fraction","co2_m_t","progress_source",
//! "progress_time","sigma","removed_fraction","accounted","en15978"}],"unaccounted":[{"id",
//! "design_t"}],"unaccounted_design_t","cumulative_t":[…],"en15978":[…]},"baseline_t",
//! "transport_reference":[{"item","booked_t","s0_table1_total_t"}]}`.
//! Periods are half-open `[start, end)` in UTC; Eq. 32 per period is the state at its end.

use std::io::Write;

use serde::Serialize;

use std::collections::{BTreeMap, HashMap};

use crate::activity::{format_time_us, Emission, EvalError};
use crate::config::{Co2Config, ConfigError, Resolved};
use crate::design::{self, DesignError, DesignLine, Progress, ProgressSource, ResolvedLine};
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
    /// A design line is unusable.
    #[error("design: {0}")]
    DesignLine(DesignError),
    /// A progress entry does not fit the design.
    #[error("ledger entry {id}: {error}")]
    Design {
        /// Entry id (0 for a design line error).
        id: i64,
        /// Why.
        error: Box<DesignError>,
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

/// Eq. 32 at one period's end.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct PeriodEq32 {
    /// CO2_md at the period's end (latest progress per element), tCO2e — cumulative.
    pub cumulative_t: f64,
    /// Change over the period (this end minus the previous end; negative if progress was
    /// corrected down).
    pub increment_t: f64,
}

/// One period's row: Eq. 26 from the period's activity, and the Eq. 32 estimate at its
/// end, side by side (never summed).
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
    /// Eq. 26 of the period: the five parts and their total.
    pub eq26: Breakdown,
    /// Eq. 26 total from the first period's start to this period's end.
    pub eq26_cumulative_t: f64,
    /// Eq. 32 at the period's end.
    pub eq32: PeriodEq32,
}

/// One EN 15978 life-cycle module.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModuleRow {
    /// `A1-A3`, `A4`, `A5` (or `A1-A5` for an undivided design figure).
    pub module: &'static str,
    /// What it covers.
    pub name: &'static str,
    /// tCO2e.
    pub t: f64,
}

/// What S0 leaves open about the labour factor, stated in every report.
pub const LABOUR_UNIT_NOTE: &str =
    "S0 gives 0.95 kgCO2 per unit without defining it; worker-day of 8 h is this site's reading";

/// Eq. 26, the activity-based account: its total and five parts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Eq26Report {
    /// What this is.
    pub equation: &'static str,
    /// C_js and its parts C_jc (materials, Eq. 27), C_ys (transport, Eq. 28), C_x (labour,
    /// Eq. 29), C_m (machinery, Eq. 30), C_jn (energy, Eq. 31).
    #[serde(flatten)]
    pub total: Breakdown,
    /// Cumulative C_js at the end of each period (S0 Fig. 11B).
    pub cumulative_t: Vec<f64>,
    /// The total by EN 15978 module (A1–A3 materials, A4 transport, A5 construction).
    pub en15978: Vec<ModuleRow>,
    /// Unit the labour factor is per (configured).
    pub labour_unit: String,
    /// Labour factor, kgCO2e per `labour_unit`.
    pub labour_kg_per_unit: f64,
    /// That the unit is this site's reading of S0.
    pub labour_unit_note: String,
    /// Which record books diesel (`machinery` = Eq. 30, `energy` = Eq. 31).
    pub diesel_source: &'static str,
}

/// One design element's Eq. 32 line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Eq32Element {
    /// Element id (segment id or IFC GlobalId).
    pub id: String,
    /// Catalogue item (empty for a given design figure without item).
    pub item: String,
    /// Readable name, if any.
    pub name: Option<String>,
    /// CO2_d, tCO2e.
    pub design_t: f64,
    /// X_m, built so far, in `unit` (0 without progress).
    pub x_m: f64,
    /// X_d, the design quantity, in `unit`.
    pub x_d: f64,
    /// Unit of X_m and X_d.
    pub unit: String,
    /// X_m / X_d.
    pub fraction: f64,
    /// CO2_m = CO2_d × X_m / X_d, tCO2e.
    pub co2_m_t: f64,
    /// Whose figure counts (`activity` = the supervisor's, `cameras`; precedence in
    /// [`design::ElementEq32`]), `None` without progress.
    pub progress_source: Option<ProgressSource>,
    /// When that figure was observed.
    pub progress_time: Option<String>,
    /// σ of the counted camera fraction (`None` for a supervisor's figure).
    pub sigma: Option<f64>,
    /// How far the counted source's latest figure is below `fraction` (a removal: shown
    /// apart, the carbon already emitted is not taken back), X / X_d.
    pub removed_fraction: f64,
    /// Whether any source counts (else the element is in [`Eq32Report::unaccounted`]).
    pub accounted: bool,
    /// EN 15978 module(s) of CO2_d (`A1-A3`, `A1-A4`, or `A1-A5` for an undivided figure).
    pub en15978: &'static str,
}

/// Eq. 32, the progress-based estimate from design emissions (reported beside Eq. 26).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Eq32Report {
    /// What this is.
    pub equation: &'static str,
    /// Why it is not added to Eq. 26.
    pub note: &'static str,
    /// CO2_md = Σ CO2_m at the latest progress, tCO2e.
    pub total_t: f64,
    /// Σ CO2_d over the design lines (the estimate at 100 % progress).
    pub design_total_t: f64,
    /// Per design element.
    pub elements: Vec<Eq32Element>,
    /// CO2_md at the end of each period.
    pub cumulative_t: Vec<f64>,
    /// `total_t` by EN 15978 module.
    pub en15978: Vec<ModuleRow>,
    /// Elements no source reports (no camera sees them, no supervisor's entry): out of
    /// `total_t`, never counted as 0 % silently; with their design emission.
    pub unaccounted: Vec<Unaccounted>,
    /// Σ CO2_d of the unaccounted elements, tCO2e.
    pub unaccounted_design_t: f64,
    /// Progress entries left out because they do not fit the current design.
    pub unmatched: Vec<UnmatchedProgress>,
}

/// A design element Eq. 32 cannot count: no camera measures it and no supervisor's entry
/// names it (and the design model carries no schedule to fall back on).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Unaccounted {
    /// Element id.
    pub id: String,
    /// Its design emission CO2_d, tCO2e, left out of the estimate.
    pub design_t: f64,
}

/// A progress ledger entry that names no current design element or does not fit its unit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnmatchedProgress {
    /// Ledger entry id.
    pub entry: i64,
    /// The element it names.
    pub element: String,
    /// Why it was left out.
    pub reason: String,
}

/// Transport of one item: what Eq. 28 booked, beside S0 Table 1's total (a reference only).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransportReference {
    /// `category/item`.
    pub item: String,
    /// C_ys booked from transport rows (M × D × e), tCO2e.
    pub booked_t: f64,
    /// S0 Table 1's "Transportation (tCO2e)" for the item: S0's project total, never booked.
    pub s0_table1_total_t: Option<f64>,
}

/// A period report: Eq. 26 (activity-based account) and Eq. 32 (progress-based estimate)
/// as two separate objects, per period and in total.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// One row per period.
    pub periods: Vec<PeriodRow>,
    /// Eq. 26 over all periods.
    pub eq26: Eq26Report,
    /// Eq. 32 at the end of the last period.
    pub eq32: Eq32Report,
    /// Design baseline, tCO2e (config `baseline_t`, else the design lines' Σ CO2_d).
    pub baseline_t: Option<f64>,
    /// Transport per item against S0 Table 1's reference column.
    pub transport_reference: Vec<TransportReference>,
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
            Ok(Some(e)) => entries.push((entry, e)),
            Ok(None) => {}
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

/// EN 15978 rows of an Eq. 26 breakdown.
fn eq26_modules(total: &Breakdown) -> Vec<ModuleRow> {
    vec![
        ModuleRow {
            module: "A1-A3",
            name: "Product stage: materials (Eq. 27)",
            t: total.materials_t,
        },
        ModuleRow {
            module: "A4",
            name: "Transport to site (Eq. 28)",
            t: total.transport_t,
        },
        ModuleRow {
            module: "A5",
            name: "Construction process: labour, machinery, site energy (Eq. 29-31)",
            t: total.machinery_t + total.energy_t + total.labour_t,
        },
    ]
}

/// Per element: the resolved line and what Eq. 32 counts of it so far
/// ([`design::ElementEq32`]: precedence of sources, monotone emission).
struct ElementState<'a> {
    line: &'a ResolvedLine,
    eq32: design::ElementEq32,
}

impl ElementState<'_> {
    fn co2_m_t(&self) -> f64 {
        design::element_t(self.line, self.eq32.emitted)
    }
}

impl Report {
    /// Builds the report of `site_id` from the ledger with the site's `[co2]` config and the
    /// design lines of Eq. 32 (from `[[co2.segments]]` via [`Co2Config::design_lines`], or
    /// from the design model).
    pub fn build(
        ledger: &Ledger,
        config: &Co2Config,
        design_lines: &[DesignLine],
        site_id: &str,
        spec: PeriodSpec,
    ) -> Result<Report, ReportError> {
        let resolved = config.resolve()?;
        let lines =
            design::resolve_lines(design_lines, &resolved).map_err(ReportError::DesignLine)?;
        // One scan: (id, time, category, t) per effective emission entry; progress apart.
        let mut evaluated: Vec<(i64, i64, Category, f64)> = Vec::new();
        let mut progress: Vec<(i64, Progress)> = Vec::new();
        let mut transport_by_item: BTreeMap<String, f64> = BTreeMap::new();
        let mut failed: Option<(i64, EvalError)> = None;
        ledger.for_each_effective_activity(site_id, |id, activity| {
            match activity.evaluate_t(&resolved) {
                Ok(Some((category, t))) => {
                    if category == Category::Transport {
                        *transport_by_item
                            .entry(activity.item.trim().to_lowercase())
                            .or_default() += t;
                    }
                    evaluated.push((id, activity.time_us, category, t));
                }
                Ok(None) => match activity.progress() {
                    Ok(Some(p)) => progress.push((id, p)),
                    Ok(None) => {}
                    Err(error) if failed.is_none() => failed = Some((id, error)),
                    Err(_) => {}
                },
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
        // Each observation as (time, id, element index, fraction, source), in time order.
        let index: HashMap<&str, usize> = lines
            .iter()
            .enumerate()
            .map(|(i, l)| (l.line.id.as_str(), i))
            .collect();
        let mut observations = Vec::with_capacity(progress.len());
        // A progress entry that no longer fits the design (the element was deleted or
        // re-GUIDed in a design revision, or its unit changed) is listed, not fatal: one
        // revision must not stop every report.
        let mut unmatched = Vec::new();
        for (id, p) in &progress {
            let Some(&i) = index.get(p.element.as_str()) else {
                unmatched.push(UnmatchedProgress {
                    entry: *id,
                    element: p.element.clone(),
                    reason: DesignError::UnknownElement {
                        element: p.element.clone(),
                    }
                    .to_string(),
                });
                continue;
            };
            match design::progress_fraction(p, &lines[i], &resolved) {
                Ok(fraction) => observations.push((
                    i,
                    design::Observed {
                        time_us: p.time_us,
                        entry: *id,
                        fraction,
                        source: p.source,
                        sigma: p.sigma,
                    },
                )),
                Err(e) => unmatched.push(UnmatchedProgress {
                    entry: *id,
                    element: p.element.clone(),
                    reason: e.to_string(),
                }),
            }
        }
        observations.sort_by_key(|o| (o.1.time_us, o.1.entry));

        let times = evaluated
            .iter()
            .map(|e| e.1)
            .chain(observations.iter().map(|o| o.1.time_us));
        let (start_us, length_us, count) = layout(&spec, times)?;
        let end_us = start_us.saturating_add(length_us.saturating_mul(count as i64));
        let mut periods: Vec<PeriodRow> = (0..count)
            .map(|i| {
                let s = start_us + length_us * i as i64;
                PeriodRow {
                    start: format_time_us(s),
                    end: format_time_us(s + length_us),
                    start_us: s,
                    end_us: s + length_us,
                    eq26: Breakdown::default(),
                    eq26_cumulative_t: 0.0,
                    eq32: PeriodEq32::default(),
                }
            })
            .collect();
        let out_of_range = |id: i64, t: i64| ReportError::OutOfRange {
            id,
            time: format_time_us(t),
            start: format_time_us(start_us),
            end: format_time_us(end_us),
        };
        for &(id, t, category, tco2) in &evaluated {
            if t < start_us || t >= end_us {
                return Err(out_of_range(id, t));
            }
            let index = ((t - start_us) / length_us) as usize;
            periods[index].eq26.add(category, tco2);
        }
        if let Some((_, o)) = observations
            .iter()
            .find(|o| o.1.time_us < start_us || o.1.time_us >= end_us)
        {
            return Err(out_of_range(o.entry, o.time_us));
        }

        // Eq. 26: sums of flows. Eq. 32: the state at each period end (latest per element).
        let mut states: Vec<ElementState> = lines
            .iter()
            .map(|line| ElementState {
                line,
                eq32: design::ElementEq32::default(),
            })
            .collect();
        let mut next = 0;
        let mut total = Breakdown::default();
        let mut eq26_cumulative = Vec::with_capacity(periods.len());
        let mut eq32_cumulative = Vec::with_capacity(periods.len());
        let mut previous_eq32 = 0.0;
        for p in &mut periods {
            total = total.plus(&p.eq26);
            p.eq26_cumulative_t = total.total_t;
            eq26_cumulative.push(total.total_t);
            while next < observations.len() && observations[next].1.time_us < p.end_us {
                let (i, o) = observations[next];
                states[i].eq32.observe(o);
                next += 1;
            }
            let eq32: f64 = states.iter().map(ElementState::co2_m_t).sum();
            p.eq32 = PeriodEq32 {
                cumulative_t: eq32,
                increment_t: eq32 - previous_eq32,
            };
            previous_eq32 = eq32;
            eq32_cumulative.push(eq32);
        }

        let elements: Vec<Eq32Element> = states
            .iter()
            .map(|st| {
                let l = st.line;
                let fraction = st.eq32.emitted;
                let used = st.eq32.used;
                Eq32Element {
                    id: l.line.id.clone(),
                    item: l.line.item.clone(),
                    name: l.line.name.clone(),
                    design_t: l.design_t,
                    x_m: fraction * l.line.quantity,
                    x_d: l.line.quantity,
                    unit: l.line.unit.clone(),
                    fraction,
                    co2_m_t: st.co2_m_t(),
                    progress_source: used.map(|x| x.source),
                    progress_time: used.map(|x| format_time_us(x.time_us)),
                    sigma: used.and_then(|x| x.sigma),
                    removed_fraction: st.eq32.removed(),
                    accounted: st.eq32.accounted(),
                    en15978: l.en15978_module(),
                }
            })
            .collect();
        let mut a13 = 0.0;
        let mut a4 = 0.0;
        let mut a15 = 0.0;
        for st in &states {
            let f = st.eq32.emitted;
            match (st.line.materials_t, st.line.transport_t) {
                (Some(m), Some(t)) => {
                    a13 += m * f;
                    a4 += t * f;
                }
                _ => a15 += st.co2_m_t(),
            }
        }
        let eq32_total: f64 = elements.iter().map(|e| e.co2_m_t).sum();
        let unaccounted: Vec<Unaccounted> = elements
            .iter()
            .filter(|e| !e.accounted)
            .map(|e| Unaccounted {
                id: e.id.clone(),
                design_t: e.design_t,
            })
            .collect();
        let unaccounted_design_t = unaccounted.iter().map(|u| u.design_t).sum();
        let design_total_t: f64 = lines.iter().map(|l| l.design_t).sum();
        let eq32 = Eq32Report {
            equation: "Eq. 32: CO2_md = sum of CO2_d x X_m / X_d over design elements (progress-based estimate)",
            note: "Estimate from design emissions, which already include what Eq. 27-31 count: reported beside Eq. 26, never added to it",
            total_t: eq32_total,
            design_total_t,
            elements,
            unaccounted,
            unaccounted_design_t,
            unmatched,
            cumulative_t: eq32_cumulative,
            en15978: vec![
                ModuleRow {
                    module: "A1-A3",
                    name: "Design materials (Eq. 27 of the design quantities) x progress",
                    t: a13,
                },
                ModuleRow {
                    module: "A4",
                    name: "Design transport (Eq. 28 where the design line gives it) x progress",
                    t: a4,
                },
                ModuleRow {
                    module: "A1-A5",
                    name: "Given design figures (split by module unknown) x progress",
                    t: a15,
                },
            ],
        };
        let eq26 = Eq26Report {
            equation: "Eq. 26: C_js = (C_jc + C_ys + C_jn) + C_x + C_m (activity-based account)",
            en15978: eq26_modules(&total),
            total,
            cumulative_t: eq26_cumulative,
            labour_unit: resolved.labour_unit.clone(),
            labour_kg_per_unit: resolved.labour_kg_per_unit,
            labour_unit_note: LABOUR_UNIT_NOTE.to_string(),
            diesel_source: resolved.diesel_source.name(),
        };
        let transport_reference = transport_by_item
            .into_iter()
            .map(|(item, booked_t)| match resolved.catalogue.find(&item) {
                Ok(f) => TransportReference {
                    item: f.qualified_name(),
                    booked_t,
                    s0_table1_total_t: f.transport_t,
                },
                Err(_) => TransportReference {
                    item,
                    booked_t,
                    s0_table1_total_t: None,
                },
            })
            .collect();
        let baseline_t = resolved
            .baseline_t
            .or((!lines.is_empty()).then_some(design_total_t));
        Ok(Report {
            periods,
            eq26,
            eq32,
            baseline_t,
            transport_reference,
            entries: (evaluated.len() + observations.len()) as u64,
        })
    }

    /// The report as pretty JSON.
    pub fn to_json(&self) -> String {
        // Serialising plain numbers and strings cannot fail; fall back to an error object.
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
    }

    /// Writes the report as CSV: one row per period, then a `total` row; columns
    /// `period,start,end,eq26_materials_t,eq26_transport_t,eq26_labour_t,eq26_machinery_t,eq26_energy_t,eq26_total_t,eq26_cumulative_t,eq32_cumulative_t,eq32_increment_t,baseline_t`
    /// (Eq. 32 is the estimate at the period's end, beside Eq. 26, not part of it).
    pub fn write_csv(&self, mut out: impl Write) -> Result<(), ReportError> {
        let io = |source| ReportError::Io { source };
        let baseline = self.baseline_t.map(|b| format!("{b}")).unwrap_or_default();
        writeln!(
            out,
            "period,start,end,eq26_materials_t,eq26_transport_t,eq26_labour_t,eq26_machinery_t,eq26_energy_t,eq26_total_t,eq26_cumulative_t,eq32_cumulative_t,eq32_increment_t,baseline_t"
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
                "T{},{},{},{},{:.6},{:.6},{:.6},{baseline}",
                i + 1,
                p.start,
                p.end,
                row(&p.eq26),
                p.eq26_cumulative_t,
                p.eq32.cumulative_t,
                p.eq32.increment_t
            )
            .map_err(io)?;
        }
        let (start, end) = match (self.periods.first(), self.periods.last()) {
            (Some(f), Some(l)) => (f.start.as_str(), l.end.as_str()),
            _ => ("", ""),
        };
        writeln!(
            out,
            "total,{start},{end},{},{:.6},{:.6},{:.6},{baseline}",
            row(&self.eq26.total),
            self.eq26.total.total_t,
            self.eq32.total_t,
            self.eq32.total_t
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
    use crate::config::{MachineKind, SegmentConfig, TransportModeConfig};
    use crate::ledger::{LiveActivity, LiveKind};

    fn config() -> Co2Config {
        Co2Config {
            baseline_t: Some(225.0),
            transport_modes: vec![TransportModeConfig {
                mode: "road".into(),
                kg_per_t_km: 0.1,
            }],
            machinery: vec![MachineKind {
                kind: "excavator".into(),
                fuel_rate_l_per_h: 18.0,
                fuel: "Diesel".into(),
            }],
            segments: vec![
                SegmentConfig {
                    id: "foundation".into(),
                    design_t: Some(40.0),
                    design_quantity: 200.0,
                    design_unit: "m3".into(),
                    ..SegmentConfig::default()
                },
                SegmentConfig {
                    id: "frame".into(),
                    item: Some("Hot rolled carbon steel beam".into()),
                    design_quantity: 20.0,
                    design_unit: "t".into(),
                    ..SegmentConfig::default()
                },
            ],
            ..Co2Config::default()
        }
    }

    const ROWS: &str = "2026-03-01T08:00:00Z,material,Hot rolled carbon steel beam,10,t,,,
2026-03-02T08:00:00Z,machinery,excavator,10,h,,,
2026-03-09T08:00:00Z,energy,Electricity,10,MWh,,,
2026-03-10T08:00:00Z,labour,worker,100,worker-day,,,
2026-03-16T08:00:00Z,transport,Hot rolled carbon steel beam,10,t,790,road,
";

    /// Progress rows: cumulative X_m per element (a state).
    const PROGRESS: &str = "2026-03-03T08:00:00Z,progress,,50,m3,,,foundation
2026-03-05T08:00:00Z,progress,,80,m3,,,foundation
2026-03-12T08:00:00Z,progress,,25,%,,,frame
2026-03-13T08:00:00Z,progress,,120,m3,,,foundation
";

    fn ledger_with(text: &str) -> Ledger {
        let mut ledger = Ledger::open_in_memory().unwrap();
        let text = format!("{}\n{text}", CSV_HEADER.join(","));
        let rows = read_csv(text.as_bytes(), &config().resolve().unwrap()).unwrap();
        ledger.ingest_csv_rows("s", &rows).unwrap();
        ledger
    }

    fn build(ledger: &Ledger) -> Report {
        let cfg = config();
        Report::build(ledger, &cfg, &cfg.design_lines(), "s", PeriodSpec::days(7)).unwrap()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn weekly_report_has_table2_shape() {
        let r = build(&ledger_with(ROWS));
        assert_eq!(r.periods.len(), 3);
        assert_eq!(r.periods[0].start, "2026-03-01T00:00:00Z");
        assert_eq!(r.periods[0].end, "2026-03-08T00:00:00Z");
        // Eq. 27: 10 t × 2.38 = 23.80 t. Eq. 30: 18 L/h × 10 h × 0.835 kg/L × 3.15 = 0.473445 t.
        assert!(close(r.periods[0].eq26.materials_t, 23.80));
        assert!(close(r.periods[0].eq26.machinery_t, 0.473_445));
        // Eq. 31: 10 MWh × 0.581 = 5.81 t. Eq. 29: 100 × 0.95 kg = 0.095 t.
        assert!(close(r.periods[1].eq26.energy_t, 5.81));
        assert!(close(r.periods[1].eq26.labour_t, 0.095));
        // Eq. 28: 10 t × 790 km × 0.1 kg/t·km = 790 kg = 0.79 t.
        assert!(close(r.periods[2].eq26.transport_t, 0.79));
        let expected_total = 23.80 + 0.473_445 + 5.81 + 0.095 + 0.79;
        assert!(close(r.eq26.total.total_t, expected_total));
        assert!(close(r.eq26.cumulative_t[2], expected_total));
        assert!(close(r.periods[2].eq26_cumulative_t, expected_total));
        assert_eq!(r.baseline_t, Some(225.0));
        let a5: f64 = r
            .eq26
            .en15978
            .iter()
            .filter(|m| m.module == "A5")
            .map(|m| m.t)
            .sum();
        assert!(close(a5, 0.473_445 + 5.81 + 0.095));
        // S0 Table 1's 0.79 t for the beam stays a reference beside the booked Eq. 28.
        assert_eq!(r.transport_reference.len(), 1);
        assert_eq!(r.transport_reference[0].s0_table1_total_t, Some(0.79));
        assert!(close(r.transport_reference[0].booked_t, 0.79));
        let json: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
        for k in [
            "materials_t",
            "transport_t",
            "labour_t",
            "machinery_t",
            "energy_t",
            "total_t",
        ] {
            assert!(json["eq26"][k].is_number(), "eq26.{k}");
            assert!(
                json["periods"][0]["eq26"][k].is_number(),
                "periods[0].eq26.{k}"
            );
        }
        assert_eq!(json["eq26"]["labour_unit"], "worker-day");
        assert_eq!(json["eq26"]["labour_unit_note"], LABOUR_UNIT_NOTE);
        assert_eq!(json["eq26"]["diesel_source"], "machinery");
        assert!(json["eq32"]["total_t"].is_number());
        assert!(json["periods"][0]["eq32"]["cumulative_t"].is_number());
        assert_eq!(json["eq26"]["cumulative_t"].as_array().unwrap().len(), 3);
    }

    #[test]
    fn eq26_is_the_five_parts_and_progress_rows_do_not_change_it() {
        let without = build(&ledger_with(ROWS));
        let with = build(&ledger_with(&format!("{ROWS}{PROGRESS}")));
        let b = &with.eq26.total;
        // C_js = (C_jc + C_ys + C_jn) + C_x + C_m and nothing else.
        assert!(close(b.total_t, b.eq26_total_t()));
        assert!(close(
            b.total_t,
            b.materials_t + b.transport_t + b.energy_t + b.labour_t + b.machinery_t
        ));
        assert_eq!(with.eq26.total, without.eq26.total);
        for (a, b) in with.periods.iter().zip(&without.periods) {
            assert_eq!(a.eq26, b.eq26);
        }
        assert!(with.eq32.total_t > 0.0 && without.eq32.total_t == 0.0);
    }

    #[test]
    fn elements_no_source_reports_are_unaccounted_not_zero() {
        let none = build(&ledger_with(ROWS));
        assert_eq!(none.eq32.unaccounted.len(), 2);
        assert!(close(none.eq32.unaccounted_design_t, 87.6));
        assert!(none.eq32.elements.iter().all(|e| !e.accounted));
        // The supervisor's rows name the frame and the foundation: nothing left out.
        let both = build(&ledger_with(&format!("{ROWS}{PROGRESS}")));
        assert!(both.eq32.unaccounted.is_empty());
        assert_eq!(both.eq32.unaccounted_design_t, 0.0);
        let json: serde_json::Value = serde_json::from_str(&none.to_json()).unwrap();
        assert_eq!(json["eq32"]["unaccounted"][0]["id"], "foundation");
    }

    #[test]
    fn eq32_per_element_is_the_latest_state_with_its_source() {
        let r = build(&ledger_with(&format!("{ROWS}{PROGRESS}")));
        let foundation = &r.eq32.elements[0];
        let frame = &r.eq32.elements[1];
        // Foundation: given CO2_d = 40 t, X_d = 200 m³. The latest X_m is 120 m³ (not
        // 50 + 80 + 120): 40 × 120 / 200 = 24 t.
        assert_eq!(foundation.id, "foundation");
        assert!(close(foundation.x_m, 120.0) && close(foundation.fraction, 0.6));
        assert!(close(foundation.co2_m_t, 24.0));
        assert_eq!(foundation.progress_source, Some(ProgressSource::Activity));
        assert_eq!(
            foundation.progress_time.as_deref(),
            Some("2026-03-13T08:00:00Z")
        );
        assert_eq!(foundation.en15978, "A1-A5");
        // Frame: CO2_d = Eq. 27 of 20 t beam = 20 × 2.38 = 47.6 t; 25 % built: 11.9 t, A1-A3.
        assert!(close(frame.design_t, 47.6));
        assert!(close(frame.x_m, 5.0));
        assert!(close(frame.co2_m_t, 11.9));
        assert_eq!(frame.en15978, "A1-A3");
        assert!(close(r.eq32.total_t, 35.9));
        assert!(close(r.eq32.design_total_t, 87.6));
        // Per period (weeks from 2026-03-01): end of week 1, foundation at 80 m³ → 16 t;
        // week 2 adds frame 11.9 t and foundation 120 m³ → 24 + 11.9 = 35.9 t; week 3 the same.
        let cumulative: Vec<f64> = r.periods.iter().map(|p| p.eq32.cumulative_t).collect();
        let increments: Vec<f64> = r.periods.iter().map(|p| p.eq32.increment_t).collect();
        for (got, want) in cumulative.iter().zip([16.0, 35.9, 35.9]) {
            assert!(close(*got, want), "{cumulative:?}");
        }
        for (got, want) in increments.iter().zip([16.0, 19.9, 0.0]) {
            assert!(close(*got, want), "{increments:?}");
        }
        let a15 = r.eq32.en15978.iter().find(|m| m.module == "A1-A5").unwrap();
        let a13 = r.eq32.en15978.iter().find(|m| m.module == "A1-A3").unwrap();
        assert!(close(a15.t, 24.0) && close(a13.t, 11.9));
    }

    #[test]
    fn camera_progress_is_stored_and_reported_with_its_source() {
        let ledger = ledger_with(ROWS);
        let p = Progress {
            element: "foundation".into(),
            value: design::ProgressValue::Fraction(0.75),
            time_us: crate::activity::parse_time_us("2026-03-17T00:00:00Z").unwrap(),
            source: ProgressSource::Cameras,
            sigma: Some(0.04),
        };
        assert!(ledger
            .record_progress("s", "host", "progress/foundation/1", &p)
            .unwrap());
        let r = build(&ledger);
        // 40 × 0.75 = 30 t, observed by the cameras (they take precedence over the
        // supervisor's 120 m³ = 0.6), with the camera σ kept.
        assert!(close(r.eq32.elements[0].co2_m_t, 30.0));
        assert_eq!(
            r.eq32.elements[0].progress_source,
            Some(ProgressSource::Cameras)
        );
        assert_eq!(r.eq32.elements[0].sigma, Some(0.04));
        // A later, lower camera figure is a removal: shown apart, the 30 t stay emitted.
        let lower = Progress {
            value: design::ProgressValue::Fraction(0.5),
            time_us: crate::activity::parse_time_us("2026-03-18T00:00:00Z").unwrap(),
            ..p.clone()
        };
        ledger
            .record_progress("s", "host", "progress/foundation/2", &lower)
            .unwrap();
        let r = build(&ledger);
        assert!(close(r.eq32.elements[0].co2_m_t, 30.0));
        assert!(close(r.eq32.elements[0].removed_fraction, 0.25));
        // An element no design line has is listed as unmatched, naming it (not fatal).
        let bad = Progress {
            element: "roof".into(),
            ..p
        };
        ledger
            .record_progress("s", "host", "progress/roof/1", &bad)
            .unwrap();
        let r = build(&ledger);
        assert_eq!(r.eq32.unmatched.len(), 1);
        assert!(
            r.eq32.unmatched[0].reason.contains("roof"),
            "{:?}",
            r.eq32.unmatched
        );
    }

    #[test]
    fn ingesting_twice_gives_the_same_totals() {
        let mut ledger = ledger_with(ROWS);
        let before = build(&ledger);
        let text = format!("{}\n{ROWS}", CSV_HEADER.join(","));
        let rows = read_csv(text.as_bytes(), &config().resolve().unwrap()).unwrap();
        let summary = ledger.ingest_csv_rows("s", &rows).unwrap();
        assert_eq!(summary.inserted, 0);
        assert_eq!(before, build(&ledger));
    }

    #[test]
    fn corrections_change_the_total_and_trace_lists_the_entries() {
        let ledger = ledger_with(ROWS);
        let entries = ledger.entries("s").unwrap();
        let beam = entries
            .iter()
            .find(|e| e.activity.item.contains("beam") && e.activity.mode.is_none())
            .unwrap();
        let mut fixed = beam.activity.clone();
        fixed.quantity = Some(5.0);
        ledger
            .correct("s", beam.id, "supervisor", "fix-1", &fixed)
            .unwrap();
        let r = build(&ledger);
        assert!(close(r.periods[0].eq26.materials_t, 11.90));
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
        assert!((sum - r.periods[0].eq26.materials_t).abs() < 1e-12);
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
        let cfg = config();
        let r = Report::build(&ledger, &cfg, &[], "s", PeriodSpec::seconds(20)).unwrap();
        assert_eq!(r.periods.len(), 2);
        let per_hour = 18.0 * 0.835 * 3.15e-3;
        assert!((r.periods[0].eq26.machinery_t - 2.0 * per_hour).abs() < 1e-12);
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
        let err = Report::build(&ledger, &cfg, &[], "s", PeriodSpec::seconds(20)).unwrap_err();
        assert!(
            err.to_string().contains("crane") && err.to_string().contains("m/3"),
            "{err}"
        );
    }

    #[test]
    fn csv_has_a_row_per_period_and_a_total() {
        let r = build(&ledger_with(&format!("{ROWS}{PROGRESS}")));
        let mut out = Vec::new();
        r.write_csv(&mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 1 + 3 + 1);
        assert!(lines[0].contains("eq26_total_t") && lines[0].contains("eq32_cumulative_t"));
        assert!(lines[1].starts_with("T1,2026-03-01T00:00:00Z,"));
        assert!(
            lines[1].contains(",16.000000,16.000000,225"),
            "{}",
            lines[1]
        );
        assert!(lines[4].starts_with("total,"));
        assert!(lines[4].ends_with(",225"));
    }

    #[test]
    fn progress_of_an_element_gone_from_the_design_is_listed_not_fatal() {
        // A design revision deleted `old-pier`: its progress row is reported as unmatched and
        // the rest of Eq. 32 stands (foundation 80 of its design quantity as in PROGRESS).
        let ledger = ledger_with(
            "2026-03-05T08:00:00Z,progress,,80,m3,,,foundation\n2026-03-06T08:00:00Z,progress,,3,m3,,,old-pier\n",
        );
        let r = build(&ledger);
        assert_eq!(r.eq32.unmatched.len(), 1, "{:?}", r.eq32.unmatched);
        assert_eq!(r.eq32.unmatched[0].element, "old-pier");
        let foundation = r
            .eq32
            .elements
            .iter()
            .find(|e| e.id == "foundation")
            .unwrap();
        assert!(foundation.x_m > 0.0 && foundation.co2_m_t > 0.0);
    }
}
