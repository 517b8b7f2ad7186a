//! S0 Eq. 32 inputs and arithmetic: design lines (what the design says each element is made
//! of), progress observations (how much of an element is built) and the progress-based
//! estimate CO2_m = CO2_d × X_m / X_d.
//!
//! Eq. 32 is a whole-project ESTIMATE from design emissions, which already contain what
//! Eq. 27–31 count from activity records. It is therefore reported beside Eq. 26, never added
//! to it ([`crate::report::Report`] keeps the two in separate objects).
//!
//! A line's design emission CO2_d is either given (`design_t`, an undivided figure of the
//! design office, EN 15978 `A1-A5`), or computed as Eq. 27 of the design quantity with the
//! item's catalogue factor (`A1-A3`), plus — only when the line gives a transport distance
//! and mode — Eq. 28 of the design quantity's mass (via the item's density for a volume) over
//! that distance with the mode's freight factor (`A4`).
//!
//! Which observation counts per element is [`ElementEq32`]'s rule: the cameras (σ within a
//! bound), else the supervisor's entry, never a silent 0 for an element no source reports
//! (it is unaccounted); emission never goes down.

use std::collections::HashMap;

use serde::Serialize;

use crate::config::Resolved;
use crate::equations;
use crate::units::{Dimension, Quantity, UnitError};

/// One design element as Eq. 32 needs it: from `[[co2.segments]]` today, from the IFC design
/// model later (the host builds these and passes them to [`crate::Report::build`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DesignLine {
    /// Element id: an IFC GlobalId or the segment id; progress rows name it.
    pub id: String,
    /// Catalogue item (may be empty when `design_t` is given).
    pub item: String,
    /// Design quantity X_d, in `unit`.
    pub quantity: f64,
    /// Unit of the design quantity (`m3`, `t`, …).
    pub unit: String,
    /// Readable name or IFC type, if any.
    pub name: Option<String>,
    /// Design emission CO2_d given as one figure, tCO2e (else computed from item + quantity).
    pub design_t: Option<f64>,
    /// Transport distance of the design quantity, km (Eq. 28 added to CO2_d with `item`).
    pub transport_distance_km: Option<f64>,
    /// Transport mode for the distance.
    pub transport_mode: Option<String>,
}

/// Who observed a progress value. `activity` is the supervisor's: a `progress` row of the
/// site's activity CSV.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ProgressSource {
    /// A `progress` row of an activity CSV (a supervisor's report).
    Activity,
    /// The cameras (3D model against the design; next issue).
    Cameras,
}

impl ProgressSource {
    /// `activity` or `cameras`.
    pub fn name(self) -> &'static str {
        match self {
            ProgressSource::Activity => "activity",
            ProgressSource::Cameras => "cameras",
        }
    }

    /// Parses `activity` (also `supervisor`) / `cameras`.
    pub fn parse(text: &str) -> Option<ProgressSource> {
        match text.trim().to_ascii_lowercase().as_str() {
            "activity" | "supervisor" => Some(ProgressSource::Activity),
            "cameras" | "camera" => Some(ProgressSource::Cameras),
            _ => None,
        }
    }
}

/// How much of an element is built at `time_us`: a state (cumulative), not an increment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Progress {
    /// Design line id.
    pub element: String,
    /// The observed value.
    pub value: ProgressValue,
    /// When, UTC µs.
    pub time_us: i64,
    /// Who observed it.
    pub source: ProgressSource,
    /// One standard deviation of the fraction, when the source gives one (the cameras do; a
    /// supervisor's figure carries none).
    pub sigma: Option<f64>,
}

/// X_m as observed: a built quantity in a unit of the design quantity's dimension, or a
/// fraction of the design quantity.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProgressValue {
    /// Built quantity X_m, `value` `unit` (cumulative).
    Built {
        /// Value.
        value: f64,
        /// Unit symbol.
        unit: String,
    },
    /// X_m / X_d directly (0..=1; above 1 = more than designed).
    Fraction(f64),
}

/// Why a design line or a progress value cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DesignError {
    /// Neither `design_t` nor a catalogue item.
    #[error("design line `{id}`: give design_t or a catalogue item")]
    NoEmission {
        /// Line id.
        id: String,
    },
    /// The item is not in the catalogue or the unit does not fit its factor.
    #[error("design line `{id}`: {message}")]
    Item {
        /// Line id.
        id: String,
        /// Why.
        message: String,
    },
    /// The design quantity or design_t is out of range.
    #[error("design line `{id}`: {field} = {value}: {reason}")]
    Range {
        /// Line id.
        id: String,
        /// Field.
        field: &'static str,
        /// Value.
        value: f64,
        /// What it must be.
        reason: &'static str,
    },
    /// Two lines share an id.
    #[error("design line `{id}` appears twice")]
    Duplicate {
        /// Line id.
        id: String,
    },
    /// A transport mode is not configured, or distance without mode.
    #[error("design line `{id}`: {message}")]
    Transport {
        /// Line id.
        id: String,
        /// Why.
        message: String,
    },
    /// Progress names an element no design line has.
    #[error("progress for unknown design element `{element}` (not in [[co2.segments]] nor the design model)")]
    UnknownElement {
        /// Element id.
        element: String,
    },
    /// The progress unit does not fit the element's design unit.
    #[error("progress of `{element}`: {source}")]
    ProgressUnit {
        /// Element id.
        element: String,
        /// The unit error.
        source: UnitError,
    },
    /// A negative or non-finite progress value.
    #[error("progress of `{element}`: {value} is not a finite, non-negative amount")]
    ProgressValue {
        /// Element id.
        element: String,
        /// Value.
        value: f64,
    },
}

/// A design line with its design emission resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedLine {
    /// The input.
    pub line: DesignLine,
    /// Dimension of the design quantity.
    pub dimension: Dimension,
    /// X_d in base units.
    pub design_base: f64,
    /// CO2_d, tCO2e.
    pub design_t: f64,
    /// Part of CO2_d that is materials (Eq. 27, A1-A3); `None` for a given design_t.
    pub materials_t: Option<f64>,
    /// Part of CO2_d that is transport (Eq. 28, A4); `None` for a given design_t.
    pub transport_t: Option<f64>,
}

impl ResolvedLine {
    /// EN 15978 module of the line's CO2_d: `A1-A3`, `A1-A4` (with transport) or `A1-A5`
    /// (a given figure whose split is unknown).
    pub fn en15978_module(&self) -> &'static str {
        match (self.materials_t, self.transport_t) {
            (Some(_), Some(t)) if t > 0.0 => "A1-A4",
            (Some(_), _) => "A1-A3",
            _ => "A1-A5",
        }
    }
}

/// Resolves every line (CO2_d per line); errors name the line.
pub fn resolve_lines(
    lines: &[DesignLine],
    cfg: &Resolved,
) -> Result<Vec<ResolvedLine>, DesignError> {
    let mut ids = std::collections::HashSet::new();
    let mut out = Vec::with_capacity(lines.len());
    for line in lines {
        if !ids.insert(line.id.as_str()) {
            return Err(DesignError::Duplicate {
                id: line.id.clone(),
            });
        }
        out.push(resolve_line(line, cfg)?);
    }
    Ok(out)
}

fn resolve_line(line: &DesignLine, cfg: &Resolved) -> Result<ResolvedLine, DesignError> {
    let id = || line.id.clone();
    if !line.quantity.is_finite() || line.quantity <= 0.0 {
        return Err(DesignError::Range {
            id: id(),
            field: "quantity",
            value: line.quantity,
            reason: "must be finite and > 0",
        });
    }
    let q =
        Quantity::parse(line.quantity, &line.unit, &cfg.units).map_err(|e| DesignError::Item {
            id: id(),
            message: format!("unit: {e}"),
        })?;
    let item_err = |message: String| DesignError::Item { id: id(), message };
    if let Some(t) = line.design_t {
        if !t.is_finite() {
            return Err(DesignError::Range {
                id: id(),
                field: "design_t",
                value: t,
                reason: "must be finite",
            });
        }
        return Ok(ResolvedLine {
            line: line.clone(),
            dimension: q.dimension,
            design_base: q.base_value,
            design_t: t,
            materials_t: None,
            transport_t: None,
        });
    }
    if line.item.trim().is_empty() {
        return Err(DesignError::NoEmission { id: id() });
    }
    let factor = cfg
        .catalogue
        .find(&line.item)
        .map_err(|e| item_err(e.to_string()))?;
    // Eq. 27 on the design quantity.
    let materials_t = factor
        .emission_t(q, &line.unit)
        .map_err(|e| item_err(e.to_string()))?;
    let transport_t = match (line.transport_distance_km, line.transport_mode.as_deref()) {
        (None, None) => 0.0,
        (Some(d), Some(mode)) => {
            if !d.is_finite() || d < 0.0 {
                return Err(DesignError::Range {
                    id: id(),
                    field: "transport_distance_km",
                    value: d,
                    reason: "must be finite and >= 0",
                });
            }
            let e = cfg
                .transport_modes
                .get(&mode.trim().to_lowercase())
                .ok_or_else(|| DesignError::Transport {
                    id: id(),
                    message: format!(
                        "transport mode `{mode}` is not configured (known: {})",
                        known_modes(cfg)
                    ),
                })?;
            let mass_kg = factor
                .mass_kg(q, &line.unit)
                .map_err(|e| item_err(format!("transport needs a mass: {e}")))?;
            equations::transport_t(mass_kg, d, *e)
        }
        _ => {
            return Err(DesignError::Transport {
                id: id(),
                message: "give both transport_distance_km and transport_mode, or neither".into(),
            })
        }
    };
    Ok(ResolvedLine {
        line: line.clone(),
        dimension: q.dimension,
        design_base: q.base_value,
        design_t: materials_t + transport_t,
        materials_t: Some(materials_t),
        transport_t: Some(transport_t),
    })
}

/// The configured mode names, comma-separated (for error messages).
pub fn known_modes(cfg: &Resolved) -> String {
    cfg.transport_modes
        .keys()
        .map(String::as_str)
        .collect::<Vec<_>>()
        .join(", ")
}

/// X_m / X_d of one observation against its line.
pub fn progress_fraction(
    progress: &Progress,
    line: &ResolvedLine,
    cfg: &Resolved,
) -> Result<f64, DesignError> {
    let bad = |value: f64| DesignError::ProgressValue {
        element: progress.element.clone(),
        value,
    };
    match &progress.value {
        ProgressValue::Fraction(f) => {
            if f.is_finite() && *f >= 0.0 {
                Ok(*f)
            } else {
                Err(bad(*f))
            }
        }
        ProgressValue::Built { value, unit } => {
            if !value.is_finite() || *value < 0.0 {
                return Err(bad(*value));
            }
            let unit_err = |source| DesignError::ProgressUnit {
                element: progress.element.clone(),
                source,
            };
            let built = Quantity::parse(*value, unit, &cfg.units)
                .and_then(|q| q.expect(line.dimension, unit))
                .map_err(unit_err)?;
            Ok(built / line.design_base)
        }
    }
}

/// The latest observation per element (by time; at equal times the later-recorded one), i.e.
/// the state at the end of the observations given. Input in recording order. This is the raw
/// last word per element, whatever its source; what Eq. 32 counts is [`ElementEq32`].
pub fn latest_per_element<'a>(
    observations: impl IntoIterator<Item = &'a Progress>,
) -> HashMap<&'a str, &'a Progress> {
    let mut latest: HashMap<&str, &Progress> = HashMap::new();
    for p in observations {
        match latest.get(p.element.as_str()) {
            Some(old) if old.time_us > p.time_us => {}
            _ => {
                latest.insert(p.element.as_str(), p);
            }
        }
    }
    latest
}

/// Largest σ of a camera fraction that Eq. 32 takes over the supervisor's figure (0.15 =
/// ±15 pp). A camera figure above it counts only where no supervisor's figure exists (it is
/// then the only source); a camera figure without σ (ledgers written before σ was kept) is
/// taken as within the bound.
pub const CAMERA_SIGMA_MAX: f64 = 0.15;

/// One progress observation as Eq. 32 folds it: time, ledger entry id, X_m / X_d, source, σ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observed {
    /// When, UTC µs.
    pub time_us: i64,
    /// Ledger entry id (orders observations at equal times).
    pub entry: i64,
    /// X_m / X_d.
    pub fraction: f64,
    /// Who observed it.
    pub source: ProgressSource,
    /// σ of the fraction, if given.
    pub sigma: Option<f64>,
}

/// What Eq. 32 counts for one element after the observations so far (fed in time order).
///
/// Precedence: without a supervisor's figure, the cameras' latest (whatever its σ: the only
/// source). With one, the cameras' latest figure whose σ is at most [`CAMERA_SIGMA_MAX`] once
/// there is one (the element is observed), else the supervisor's latest. Once a confident
/// camera figure counts the element stays with the cameras, so the source does not flip
/// between two series that each move on their own. Emission is monotone in time: the counted fraction is
/// the largest the chosen sources have reported; a later lower figure (a removal) does not
/// take back carbon already emitted and is shown apart as `removed` (a "demolished" figure).
/// A downward *correction* of a wrong row is not a removal: the ledger's corrections take the
/// wrong row out of the observations altogether.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ElementEq32 {
    camera: Option<Observed>,
    uncertain_camera: Option<Observed>,
    supervisor: Option<Observed>,
    /// The counted X_m / X_d (monotone).
    pub emitted: f64,
    /// The observation whose source is used now, `None` while nothing counts (unaccounted).
    pub used: Option<Observed>,
}

impl ElementEq32 {
    /// Folds in one observation (callers feed them in time order).
    pub fn observe(&mut self, o: Observed) {
        match o.source {
            ProgressSource::Cameras => {
                if o.sigma.is_none_or(|s| s <= CAMERA_SIGMA_MAX) {
                    self.camera = Some(o);
                } else {
                    self.uncertain_camera = Some(o);
                }
            }
            ProgressSource::Activity => self.supervisor = Some(o),
        }
        // Without a supervisor's figure the cameras' latest counts whatever its σ (a later
        // uncertain figure must not leave an earlier "not started" standing).
        let latest_camera = match (self.camera, self.uncertain_camera) {
            (Some(a), Some(b)) => Some(if (b.time_us, b.entry) > (a.time_us, a.entry) {
                b
            } else {
                a
            }),
            (a, b) => a.or(b),
        };
        let used = match self.supervisor {
            None => latest_camera,
            Some(s) => Some(self.camera.unwrap_or(s)),
        };
        if let Some(used) = used {
            self.emitted = self.emitted.max(used.fraction);
            self.used = Some(used);
        }
    }

    /// How far the used source's latest figure is below the counted one (a removal the
    /// cameras or the supervisor report), X / X_d; 0 without one.
    pub fn removed(&self) -> f64 {
        self.used
            .map_or(0.0, |u| (self.emitted - u.fraction).max(0.0))
    }

    /// Whether any source counts for the element (else it is unaccounted: out of the total).
    pub fn accounted(&self) -> bool {
        self.used.is_some()
    }
}

/// Eq. 32 for one element: CO2_m = CO2_d × X_m / X_d.
pub fn element_t(line: &ResolvedLine, fraction: f64) -> f64 {
    // progress_t(CO2_d, X_m, X_d) with X_m / X_d = fraction.
    equations::progress_t(line.design_t, fraction, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Co2Config;

    fn cfg() -> Resolved {
        Co2Config::default().resolve().unwrap()
    }

    fn line(id: &str, item: &str, quantity: f64, unit: &str) -> DesignLine {
        DesignLine {
            id: id.into(),
            item: item.into(),
            quantity,
            unit: unit.into(),
            name: None,
            design_t: None,
            transport_distance_km: None,
            transport_mode: None,
        }
    }

    #[test]
    fn design_emission_is_eq27_of_the_design_quantity_plus_eq28_when_given() {
        // 340 m³ of C30 at 175 kgCO2e/m³: 340 × 0.175 = 59.5 t (A1-A3).
        let r = resolve_lines(&[line("f", "Concrete C30", 340.0, "m3")], &cfg()).unwrap();
        assert!((r[0].design_t - 59.5).abs() < 1e-9);
        assert_eq!(r[0].en15978_module(), "A1-A3");
        // 19 t of steel beam at 2380 kg/t = 45.22 t, plus 19 t × 120 km by rail at the
        // default 0.0113 kg/t·km = 25.764 kg = 0.025764 t; CO2_d = 45.245764 t (A1-A4).
        let mut steel = line("s", "Hot rolled carbon steel beam", 19.0, "t");
        steel.transport_distance_km = Some(120.0);
        steel.transport_mode = Some("Rail".into());
        let r = resolve_lines(&[steel.clone()], &cfg()).unwrap();
        assert!((r[0].materials_t.unwrap() - 45.22).abs() < 1e-9);
        assert!((r[0].transport_t.unwrap() - 0.025_764).abs() < 1e-12);
        assert!((r[0].design_t - 45.245_764).abs() < 1e-9);
        assert_eq!(r[0].en15978_module(), "A1-A4");
        steel.transport_mode = Some("air".into());
        let err = resolve_lines(&[steel], &cfg()).unwrap_err().to_string();
        assert!(err.contains("`s`") && err.contains("air"), "{err}");
    }

    #[test]
    fn given_design_t_wins_and_bad_lines_are_named() {
        let mut l = line("wall", "", 75.0, "m3");
        l.design_t = Some(12.0);
        let r = resolve_lines(std::slice::from_ref(&l), &cfg()).unwrap();
        assert_eq!(r[0].design_t, 12.0);
        assert_eq!(r[0].en15978_module(), "A1-A5");
        let err = resolve_lines(&[line("x", "", 1.0, "m3")], &cfg()).unwrap_err();
        assert!(matches!(err, DesignError::NoEmission { .. }));
        let err = resolve_lines(&[l.clone(), l], &cfg()).unwrap_err();
        assert!(matches!(err, DesignError::Duplicate { .. }));
        let err = resolve_lines(&[line("g", "Gravel", 3.0, "m3")], &cfg()).unwrap_err();
        assert!(err.to_string().contains("`g`"), "{err}");
    }

    #[test]
    fn eq32_per_element_with_fraction_and_built_quantity() {
        let mut l = line("f", "", 340.0, "m3");
        l.design_t = Some(42.0);
        let r = &resolve_lines(&[l], &cfg()).unwrap()[0];
        // 95 m³ of 340 m³ built: 42 × 95 / 340 = 11.735294… t.
        let p = Progress {
            element: "f".into(),
            value: ProgressValue::Built {
                value: 95.0,
                unit: "m3".into(),
            },
            time_us: 0,
            source: ProgressSource::Cameras,
            sigma: None,
        };
        let f = progress_fraction(&p, r, &cfg()).unwrap();
        assert!((element_t(r, f) - 42.0 * 95.0 / 340.0).abs() < 1e-12);
        // 95 000 L is the same volume.
        let litres = Progress {
            value: ProgressValue::Built {
                value: 95_000.0,
                unit: "L".into(),
            },
            ..p.clone()
        };
        assert!((progress_fraction(&litres, r, &cfg()).unwrap() - f).abs() < 1e-12);
        let half = Progress {
            value: ProgressValue::Fraction(0.5),
            ..p.clone()
        };
        assert_eq!(
            element_t(r, progress_fraction(&half, r, &cfg()).unwrap()),
            21.0
        );
        let tonnes = Progress {
            value: ProgressValue::Built {
                value: 3.0,
                unit: "t".into(),
            },
            ..p
        };
        assert!(progress_fraction(&tonnes, r, &cfg()).is_err());
    }

    #[test]
    fn latest_observation_wins_not_the_sum() {
        let obs = |t: i64, v: f64| Progress {
            element: "f".into(),
            value: ProgressValue::Fraction(v),
            time_us: t,
            source: ProgressSource::Activity,
            sigma: None,
        };
        let all = [obs(10, 0.2), obs(30, 0.5), obs(20, 0.4)];
        let latest = latest_per_element(all.iter());
        assert_eq!(latest["f"].value, ProgressValue::Fraction(0.5));
    }

    fn seen(t: i64, f: f64, source: ProgressSource, sigma: Option<f64>) -> Observed {
        Observed {
            time_us: t,
            entry: t,
            fraction: f,
            source,
            sigma,
        }
    }

    #[test]
    fn cameras_take_precedence_once_they_count_and_the_source_does_not_flip() {
        use ProgressSource::{Activity, Cameras};
        let mut alone = ElementEq32::default();
        assert!(!alone.accounted(), "nothing observed: unaccounted, not 0 %");
        // An uncertain camera figure counts when it is the only source.
        alone.observe(seen(1, 0.3, Cameras, Some(CAMERA_SIGMA_MAX * 2.0)));
        assert_eq!((alone.emitted, alone.used.unwrap().source), (0.3, Cameras));
        let mut e = ElementEq32::default();
        // The supervisor's entry counts while the cameras have nothing.
        e.observe(seen(1, 0.4, Activity, None));
        assert_eq!((e.emitted, e.used.unwrap().source), (0.4, Activity));
        // A camera figure too uncertain does not take over from the supervisor.
        e.observe(seen(2, 0.6, Cameras, Some(CAMERA_SIGMA_MAX * 2.0)));
        assert_eq!(e.used.unwrap().source, Activity);
        // A confident one does, and a later supervisor entry does not take it back.
        e.observe(seen(3, 0.5, Cameras, Some(0.03)));
        assert_eq!((e.emitted, e.used.unwrap().source), (0.5, Cameras));
        e.observe(seen(4, 0.9, Activity, None));
        assert_eq!((e.emitted, e.used.unwrap().source), (0.5, Cameras));
        assert_eq!(e.used.unwrap().time_us, 3);
        e.observe(seen(5, 0.7, Cameras, Some(0.02)));
        assert_eq!(e.emitted, 0.7);
        // Without a supervisor, a later uncertain camera figure is not ignored (a transformer
        // just set, read 0 by a confident early pass, then 1.0 by views that disagree).
        let mut set = ElementEq32::default();
        set.observe(seen(1, 0.0, Cameras, Some(0.03)));
        set.observe(seen(2, 1.0, Cameras, Some(CAMERA_SIGMA_MAX * 2.0)));
        assert_eq!(set.emitted, 1.0);
    }

    #[test]
    fn emission_is_monotone_and_a_removal_is_shown_apart() {
        use ProgressSource::Cameras;
        let mut e = ElementEq32::default();
        e.observe(seen(1, 0.8, Cameras, Some(0.02)));
        e.observe(seen(2, 0.3, Cameras, Some(0.02)));
        assert_eq!(e.emitted, 0.8, "carbon already emitted is not taken back");
        assert!((e.removed() - 0.5).abs() < 1e-12);
        e.observe(seen(3, 0.9, Cameras, Some(0.02)));
        assert_eq!((e.emitted, e.removed()), (0.9, 0.0));
    }
}
