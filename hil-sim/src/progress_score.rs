//! Construction progress scoring (issue 14): the host's per-element progress, sampled during
//! the run, against the true built fraction of [`crate::construction`].
//!
//! Each sample of each element is scored against the truth at the host's own `as_of` time
//! (the capture of the last evidence it used), so link and cadence lag are not counted as
//! measurement error; the age of the host's figures is reported apart (`mean_age_s`,
//! `max_age_s`). Because a claim re-dated to older passes scores better at its `as_of` while
//! telling the user nothing newer (review of prog31, must-fix 4), the same pairs are also
//! scored against the truth at the sampling instant (`*_now`: what a user sees now); both
//! are reported, neither replaces the other.
//! Which elements a camera can see at all is decided here independently of the host: rays
//! through a pixel grid of each true camera pose against the complete solids and the terrain
//! (the host uses its own meshes and surveyed poses).
//!
//! Eq. 32 is the product's figure: each sample's camera progress goes through the host's own
//! ledger feed ([`host::live_co2::LiveCo2::record_camera_progress`]) into an in-memory
//! `co2::Ledger`, with the scenario's supervisor entries (`[[supervisor]]`) recorded once
//! their time has come, and the host figure is that ledger's `co2::Report` Eq. 32 total
//! (precedence, monotone emission, unaccounted elements: `co2::design::ElementEq32`). The
//! truth it is compared with is the true built fraction of every element × its design
//! emission (an element no source reports is a miss, not excused).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::construction::{Built, Construction};
use crate::render::View;

/// True state of an element at an instant.
fn true_state(f: f64) -> &'static str {
    if f <= 0.0 {
        "not_started"
    } else if f >= 1.0 {
        "complete"
    } else {
        "in_progress"
    }
}

/// A supervisor's progress record in a scenario (`[[supervisor]]`): the activity CSV's
/// `progress` row for `element`, entered at `at_s` (simulated seconds), cumulative
/// `quantity` in `unit` (`%`, `fraction` or a unit of the design quantity). On a real site a
/// supervisor records what is buried before it is covered; the entry is what the schedule
/// says was placed, entered when the supervisor would (e.g. the element's end), not the truth
/// at every instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisorEntry {
    pub element: String,
    pub at_s: f64,
    pub quantity: f64,
    pub unit: String,
}

impl SupervisorEntry {
    /// The ledger's progress observation of this entry, with the run starting at `start_us`.
    pub fn progress(&self, start_us: u64) -> co2::Progress {
        let value = match self.unit.trim() {
            "%" => co2::ProgressValue::Fraction(self.quantity / 100.0),
            "fraction" => co2::ProgressValue::Fraction(self.quantity),
            unit => co2::ProgressValue::Built {
                value: self.quantity,
                unit: unit.to_string(),
            },
        };
        co2::Progress {
            element: self.element.clone(),
            value,
            time_us: start_us as i64 + (self.at_s * 1e6).round() as i64,
            source: co2::ProgressSource::Activity,
            sigma: None,
        }
    }
}

/// What Eq. 32 through the ledger needs: the site (its `[co2]`), the design lines and the
/// supervisor's entries.
#[derive(Debug, Clone, Copy)]
pub struct Eq32Inputs<'a> {
    pub site: &'a site::SiteConfig,
    pub lines: &'a [co2::DesignLine],
    pub supervisor: &'a [SupervisorEntry],
}

/// One element's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ElementScore {
    pub id: String,
    pub name: String,
    pub ifc_type: String,
    /// Cameras that truly see some of it (sampled pixels on its complete solid).
    pub cameras_true: usize,
    /// Cameras the host says see it in the design model.
    pub cameras_host: usize,
    /// Mean absolute error over the samples where the host had a figure, percentage points.
    pub mae_pp: Option<f64>,
    /// The same, against the truth at the sampling instant.
    pub mae_now_pp: Option<f64>,
    /// Samples whose state matched the truth / all scored samples.
    pub state_hits: usize,
    /// Samples whose state matched the truth at the sampling instant.
    pub state_hits_now: usize,
    pub state_samples: usize,
    /// At the last sample: the host's fraction and the truth at its as_of time.
    pub final_host: Option<f64>,
    pub final_truth: f64,
    pub final_state: String,
    /// Whose figure Eq. 32 counts for it at the end (`cameras`, `activity` = the
    /// supervisor's), `None`: unaccounted.
    pub co2_source: Option<String>,
}

/// Mean error by the number of cameras that truly see an element.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ByCameras {
    pub cameras: usize,
    pub elements: usize,
    pub mae_pp: Option<f64>,
}

/// The progress part of the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProgressScore {
    pub elements: usize,
    /// Elements some camera truly sees.
    pub observable: usize,
    /// Host samples taken during the run.
    pub samples: usize,
    /// Mean absolute progress error over all scored (element, sample) pairs, pp.
    pub mean_abs_error_pp: Option<f64>,
    /// Largest single error, pp.
    pub max_abs_error_pp: Option<f64>,
    /// Share of (element, sample) pairs whose state matched; an element no camera sees is
    /// right only when reported unobserved.
    pub state_accuracy: Option<f64>,
    /// (element, sample) pairs reported started (in progress or complete) while the truth at
    /// the host's as_of time had not started.
    pub built_before_start: usize,
    /// Elements no camera truly sees, and how many of them the host reports unobserved at
    /// the end.
    pub unobservable: Vec<String>,
    pub unobservable_reported_unobserved: usize,
    /// Observable elements the host still reports unobserved at the end.
    pub observable_reported_unobserved: Vec<String>,
    /// Mean and largest age of the host's figures at sampling (sample time − `as_of`), s.
    pub mean_age_s: Option<f64>,
    pub max_age_s: Option<f64>,
    /// [`ProgressScore::mean_abs_error_pp`] and [`ProgressScore::state_accuracy`] with each
    /// pair scored against the truth at the sampling instant instead of at the claim's
    /// `as_of` (what a user reading the dashboard then sees), and the early starts so scored.
    pub mean_abs_error_now_pp: Option<f64>,
    pub state_accuracy_now: Option<f64>,
    pub built_before_start_now: usize,
    /// Eq. 32 at the last sample: truth and host, tCO2e, and the error.
    pub co2_truth_t: f64,
    pub co2_host_t: f64,
    pub co2_error_pct_final: Option<f64>,
    /// Worst Eq. 32 error over the samples where the truth is at least 10 % of the design
    /// total, percent.
    pub co2_error_pct_max: Option<f64>,
    /// Design emission of the elements Eq. 32 leaves out at the end (no source), tCO2e.
    pub co2_unaccounted_t: f64,
    pub by_cameras: Vec<ByCameras>,
    pub per_element: Vec<ElementScore>,
    /// Why Eq. 32 was not evaluated, if it was not.
    pub co2_note: Option<String>,
}

/// One host sample: simulated time and the host's report.
pub type Sample = (f64, host::progress::ProgressReport);

/// How many cameras truly see each element (a pixel every `step` px of every view).
pub fn cameras_seeing(construction: &Construction, views: &[View], step: usize) -> Vec<usize> {
    let all: Vec<usize> = (0..construction.len()).collect();
    let whole = vec![Built::Whole; construction.len()];
    let mut out = vec![0; construction.len()];
    for view in views {
        let mut hits = vec![0usize; construction.len()];
        let o = view.origin();
        let (w, h) = (view.camera.width as usize, view.camera.height as usize);
        for v in (step / 2..h).step_by(step.max(1)) {
            for u in (step / 2..w).step_by(step.max(1)) {
                let px = geometry::nalgebra::Point2::new(u as f64, v as f64);
                let d = (view.site_from_camera.rotation * view.camera.unproject(&px)).normalize();
                let ground = view.ground_distance_m(&d).unwrap_or(f64::INFINITY);
                if let Some((i, t, _)) = construction.cast(&o, &d, &whole, &all) {
                    if t < ground {
                        hits[i] += 1;
                    }
                }
            }
        }
        for (i, n) in hits.into_iter().enumerate() {
            if n >= 4 {
                out[i] += 1;
            }
        }
    }
    out
}

/// The host's live ledger for Eq. 32 over the run, fed as the host feeds it.
struct LedgerEq32<'a> {
    live: host::live_co2::LiveCo2,
    supervisor: &'a [SupervisorEntry],
    recorded: Vec<bool>,
    start_us: u64,
}

impl<'a> LedgerEq32<'a> {
    fn new(inputs: &Eq32Inputs<'a>, start_us: u64) -> Result<Self, String> {
        let ledger = co2::Ledger::open_in_memory().map_err(|e| e.to_string())?;
        let period = co2::PeriodSpec::seconds(3600);
        let mut live = host::live_co2::LiveCo2::new(inputs.site, ledger, period);
        live.set_design_lines(inputs.lines.to_vec());
        Ok(Self {
            live,
            supervisor: inputs.supervisor,
            recorded: vec![false; inputs.supervisor.len()],
            start_us,
        })
    }

    /// Records the supervisor's entries due by `t_s` and the cameras' progress of `report`,
    /// then the ledger's Eq. 32 report.
    fn sample(
        &mut self,
        t_s: f64,
        report: &host::progress::ProgressReport,
    ) -> Result<co2::Report, String> {
        for (i, e) in self.supervisor.iter().enumerate() {
            if !self.recorded[i] && e.at_s <= t_s {
                let key = format!("supervisor/{}/{}", e.element, e.at_s);
                self.live
                    .record_progress(&key, &e.progress(self.start_us))
                    .map_err(|e| e.to_string())?;
                self.recorded[i] = true;
            }
        }
        self.live
            .record_camera_progress(report)
            .map_err(|e| e.to_string())?;
        self.live.report().map_err(|e| e.to_string())
    }
}

/// Scores the host samples. `eq32` carries what Eq. 32 through the ledger needs (`Err`:
/// Eq. 32 not evaluated, with `co2_note` saying why).
pub fn score(
    construction: &Construction,
    cameras_true: &[usize],
    samples: &[Sample],
    start_us: u64,
    eq32: Result<Eq32Inputs<'_>, String>,
) -> ProgressScore {
    let resolved: Result<Vec<co2::design::ResolvedLine>, String> =
        eq32.as_ref().map_err(Clone::clone).and_then(|inputs| {
            let cfg = inputs.site.co2.resolve().map_err(|e| e.to_string())?;
            co2::design::resolve_lines(inputs.lines, &cfg).map_err(|e| e.to_string())
        });
    let mut ledger = match (&eq32, &resolved) {
        (Ok(inputs), Ok(_)) => LedgerEq32::new(inputs, start_us),
        (Err(e), _) | (_, Err(e)) => Err(e.clone()),
    };
    let lines: Result<&[co2::design::ResolvedLine], String> =
        resolved.as_deref().map_err(Clone::clone);
    let mut last_co2: Option<co2::Report> = None;
    let mut co2_error: Option<String> = None;
    let n = construction.len();
    let to_s = |us: u64| (us as f64 - start_us as f64) / 1e6;
    let index: BTreeMap<&str, usize> = construction
        .solids
        .iter()
        .enumerate()
        .map(|(i, s)| (s.id.as_str(), i))
        .collect();
    let mut errs: Vec<Vec<f64>> = vec![Vec::new(); n];
    let mut errs_now: Vec<Vec<f64>> = vec![Vec::new(); n];
    let mut hits = vec![0usize; n];
    let mut hits_now = vec![0usize; n];
    let mut before_now = 0;
    let mut scored = vec![0usize; n];
    let mut before = 0;
    let mut ages = Vec::new();
    let mut co2_max: Option<f64> = None;
    let (mut co2_truth_t, mut co2_host_t, mut co2_final) = (0.0, 0.0, None);
    let design_total: f64 = lines
        .as_ref()
        .map_or(0.0, |l| l.iter().map(|x| x.design_t).sum());
    let mut last: Vec<Option<host::progress::ElementProgress>> = vec![None; n];
    // Every scored sample on stderr, for looking into a miss.
    let trace = std::env::var_os("HIL_SIM_PROGRESS_TRACE").is_some();
    for (t_s, report) in samples {
        let mut truth_t = 0.0;
        for e in &report.elements {
            let Some(&i) = index.get(e.id.as_str()) else {
                continue;
            };
            last[i] = Some(e.clone());
            let observable = cameras_true[i] > 0;
            let at_s = e.as_of_us.map_or(*t_s, to_s);
            let truth = construction.fraction(i, at_s);
            let truth_now = construction.fraction(i, *t_s);
            if trace {
                eprintln!(
                    "progress-trace t={t_s:.1} asof={at_s:.1} {} host={:?} truth={truth:.3} now={truth_now:.3} state={:?} views={}",
                    e.name, e.fraction, e.state, e.views_used
                );
            }
            if let Ok(lines) = &lines {
                if let Some(l) = lines.iter().find(|l| l.line.id == e.id) {
                    truth_t += co2::design::element_t(l, construction.fraction(i, at_s));
                }
            }
            if !observable {
                scored[i] += 1;
                let unobserved = usize::from(e.state == host::progress::State::Unobserved);
                hits[i] += unobserved;
                hits_now[i] += unobserved;
                continue;
            }
            let Some(f) = e.fraction else {
                // Not measured yet: the state is scored (unobserved is wrong), the error not.
                scored[i] += 1;
                continue;
            };
            if let Some(asof) = e.as_of_us {
                ages.push(t_s - to_s(asof));
            }
            errs[i].push((f - truth).abs() * 100.0);
            errs_now[i].push((f - truth_now).abs() * 100.0);
            scored[i] += 1;
            let host_state = match e.state {
                host::progress::State::Unobserved => "unobserved",
                host::progress::State::NotStarted => "not_started",
                host::progress::State::InProgress => "in_progress",
                host::progress::State::Complete => "complete",
            };
            hits[i] += usize::from(host_state == true_state(truth));
            hits_now[i] += usize::from(host_state == true_state(truth_now));
            let started = matches!(host_state, "in_progress" | "complete");
            before += usize::from(truth <= 0.0 && started);
            before_now += usize::from(truth_now <= 0.0 && started);
        }
        let host_t = match ledger
            .as_mut()
            .map_err(|e| e.clone())
            .and_then(|l| l.sample(*t_s, report))
        {
            Ok(r) => {
                let t = r.eq32.total_t;
                last_co2 = Some(r);
                Some(t)
            }
            Err(e) => {
                co2_error.get_or_insert(e);
                None
            }
        };
        if let (Ok(_), Some(host_t)) = (&lines, host_t) {
            if truth_t >= 0.1 * design_total && truth_t > 0.0 {
                let pct = (host_t - truth_t).abs() / truth_t * 100.0;
                co2_max = Some(co2_max.map_or(pct, |m: f64| m.max(pct)));
            }
            co2_truth_t = truth_t;
            co2_host_t = host_t;
            co2_final = (truth_t > 0.0).then(|| (host_t - truth_t).abs() / truth_t * 100.0);
        }
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let all_errs: Vec<f64> = errs.iter().flatten().copied().collect();
    let all_errs_now: Vec<f64> = errs_now.iter().flatten().copied().collect();
    let per_element: Vec<ElementScore> = (0..n)
        .map(|i| {
            let s = &construction.solids[i];
            let l = last[i].as_ref();
            let at_s = l
                .and_then(|e| e.as_of_us)
                .map_or(samples.last().map_or(0.0, |s| s.0), to_s);
            ElementScore {
                id: s.id.clone(),
                name: l.map_or(String::new(), |e| e.name.clone()),
                ifc_type: s.ifc_type.clone(),
                cameras_true: cameras_true[i],
                cameras_host: l.map_or(0, |e| e.visible_in),
                mae_pp: mean(&errs[i]),
                mae_now_pp: mean(&errs_now[i]),
                state_hits: hits[i],
                state_hits_now: hits_now[i],
                state_samples: scored[i],
                final_host: l.and_then(|e| e.fraction),
                final_truth: construction.fraction(i, at_s),
                final_state: l.map_or("none".into(), |e| {
                    serde_json::to_value(e.state)
                        .ok()
                        .and_then(|v| v.as_str().map(String::from))
                        .unwrap_or_default()
                }),
                co2_source: last_co2.as_ref().and_then(|r| {
                    r.eq32
                        .elements
                        .iter()
                        .find(|x| x.id == s.id)
                        .and_then(|x| x.progress_source)
                        .map(|x| x.name().to_string())
                }),
            }
        })
        .collect();
    let mut by: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
    for (i, e) in errs.iter().enumerate() {
        by.entry(cameras_true[i]).or_default().extend(e);
    }
    let by_cameras = by
        .into_iter()
        .map(|(cameras, e)| ByCameras {
            cameras,
            elements: cameras_true.iter().filter(|c| **c == cameras).count(),
            mae_pp: mean(&e),
        })
        .collect();
    let unobservable: Vec<String> = (0..n)
        .filter(|i| cameras_true[*i] == 0)
        .map(|i| construction.solids[i].id.clone())
        .collect();
    let unobserved_at_end = |i: usize| {
        last[i]
            .as_ref()
            .is_none_or(|e| e.state == host::progress::State::Unobserved)
    };
    let total_scored: usize = scored.iter().sum();
    ProgressScore {
        elements: n,
        observable: cameras_true.iter().filter(|c| **c > 0).count(),
        samples: samples.len(),
        mean_abs_error_pp: mean(&all_errs),
        max_abs_error_pp: all_errs.iter().copied().reduce(f64::max),
        state_accuracy: (total_scored > 0)
            .then(|| hits.iter().sum::<usize>() as f64 / total_scored as f64),
        built_before_start: before,
        unobservable_reported_unobserved: (0..n)
            .filter(|i| cameras_true[*i] == 0 && unobserved_at_end(*i))
            .count(),
        unobservable,
        observable_reported_unobserved: (0..n)
            .filter(|i| cameras_true[*i] > 0 && unobserved_at_end(*i))
            .map(|i| construction.solids[i].id.clone())
            .collect(),
        mean_age_s: mean(&ages),
        max_age_s: ages.iter().copied().reduce(f64::max),
        mean_abs_error_now_pp: mean(&all_errs_now),
        state_accuracy_now: (total_scored > 0)
            .then(|| hits_now.iter().sum::<usize>() as f64 / total_scored as f64),
        built_before_start_now: before_now,
        co2_truth_t,
        co2_host_t,
        co2_error_pct_final: co2_final,
        co2_error_pct_max: co2_max,
        co2_unaccounted_t: last_co2
            .as_ref()
            .map_or(0.0, |r| r.eq32.unaccounted_design_t),
        by_cameras,
        per_element,
        co2_note: lines.err().or(co2_error),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_supervisor_entry_is_a_progress_row_at_its_own_time() {
        let e = SupervisorEntry {
            element: "F1".into(),
            at_s: 14.0,
            quantity: 100.0,
            unit: "%".into(),
        };
        let p = e.progress(1_000_000);
        assert_eq!(p.time_us, 15_000_000);
        assert_eq!(p.value, co2::ProgressValue::Fraction(1.0));
        assert_eq!(p.source, co2::ProgressSource::Activity);
        let m3 = SupervisorEntry {
            unit: "m3".into(),
            quantity: 4.0,
            ..e
        };
        assert_eq!(
            m3.progress(0).value,
            co2::ProgressValue::Built {
                value: 4.0,
                unit: "m3".into()
            }
        );
    }
}
