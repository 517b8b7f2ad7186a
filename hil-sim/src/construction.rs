//! The design model being built over a run: each element's true built fraction X_m/X_d as a
//! pure function of time (the scenario's `[[build]]` schedule), and the built part of each
//! element as a ray-castable solid for the renderer (issue 14's ruler).
//!
//! Elements are rendered as convex solids (their mesh's face planes; a non-convex element is
//! a scenario error), clipped by one plane while they grow: a slab poured by area along its
//! longest horizontal axis, a wall rising by height; columns erected one by one and equipment
//! set in place appear whole. Time is quantised to `step_s` so that a frame and the truth it
//! is scored against show the same state; for a prism the clipped volume share is exactly the
//! fraction (checked in the tests).

use std::collections::HashMap;

use geometry::nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// How an element grows between `start_s` and `end_s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Growth {
    /// Poured by area: the built part advances along the longest horizontal axis.
    Area,
    /// Rising by height: the built part is everything below a rising level.
    Height,
    /// The listed elements appear whole one after another, the k-th (0-based) of n at
    /// `start_s + (k + 1) / n × (end_s − start_s)` (columns erected one by one).
    OneByOne,
    /// Set in place whole at `end_s` (a transformer lifted onto its plinth).
    Set,
}

/// One `[[build]]` entry of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BuildSpec {
    /// Element ids (IFC GlobalId or plain element id).
    pub elements: Vec<String>,
    /// When building starts, simulated seconds.
    pub start_s: f64,
    /// When it is complete, simulated seconds.
    pub end_s: f64,
    /// How it grows.
    pub growth: Growth,
}

/// The state of one element: nothing yet, wholly built, or built up to a clip plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Built {
    /// Not started.
    Nothing,
    /// Complete.
    Whole,
    /// Built where `normal · p <= offset` (normal in the site frame, unit).
    Clipped { normal: Vector3<f64>, offset: f64 },
}

/// One design element as the renderer sees it.
#[derive(Debug, Clone)]
pub struct Solid {
    /// Element id.
    pub id: String,
    /// IFC class (picks the material).
    pub ifc_type: String,
    /// Face planes `(outward unit normal, offset)`: inside where `n · p <= offset` for all.
    pub planes: Vec<(Vector3<f64>, f64)>,
    /// Mesh vertices (for screen bounds).
    pub corners: Vec<Vector3<f64>>,
    /// Material colour (RGB before shading).
    pub colour: [f32; 3],
    /// Surface temperature offset from the ground temperature, °C.
    pub ir_offset_c: f32,
}

/// Which way an element grows, where, and when.
#[derive(Debug, Clone, Copy)]
struct Schedule {
    start_s: f64,
    end_s: f64,
    growth: Growth,
    rank: usize,
    count: usize,
    /// Growth axis (unit) with the element's extent along it.
    axis: Vector3<f64>,
    lo: f64,
    hi: f64,
}

/// The design model's elements with their schedules.
#[derive(Debug, Clone)]
pub struct Construction {
    /// Every element of the model that has geometry, in model order.
    pub solids: Vec<Solid>,
    schedules: Vec<Option<Schedule>>,
    /// Time quantum of the built state, seconds.
    pub step_s: f64,
}

/// Why the design or the schedule does not make a construction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConstructionError {
    /// A `[[build]]` entry names an element the model does not have.
    #[error("build entry {entry}: element `{id}` is not in the design model")]
    UnknownElement { entry: usize, id: String },
    /// An element is scheduled twice.
    #[error("element `{id}` appears in two build entries")]
    Twice { id: String },
    /// Times out of order or not finite.
    #[error("build entry {entry}: need 0 <= start_s <= end_s, got {start_s}..{end_s}")]
    Times {
        entry: usize,
        start_s: f64,
        end_s: f64,
    },
    /// The design model did not load.
    #[error("design model: {0}")]
    Design(String),
    /// An element the renderer cannot draw.
    #[error("element `{id}`: {reason}")]
    Geometry { id: String, reason: String },
}

/// Material colour and IR offset by IFC class: concrete light grey, walls block red, steel
/// blue, equipment green (each far from the gravel ground's brown-grey).
fn material(ifc_type: &str) -> ([f32; 3], f32) {
    let t = ifc_type.to_ascii_lowercase();
    if t.starts_with("ifcslab") || t.starts_with("ifcfooting") || t.starts_with("ifcpile") {
        ([206.0, 206.0, 210.0], 1.5)
    } else if t.starts_with("ifcwall") {
        ([176.0, 96.0, 74.0], 1.0)
    } else if t.starts_with("ifccolumn") || t.starts_with("ifcbeam") || t.starts_with("ifcmember") {
        ([60.0, 92.0, 160.0], -1.0)
    } else {
        ([92.0, 126.0, 96.0], 0.5)
    }
}

impl Solid {
    /// The convex solid of `element`'s mesh, or why it cannot be one.
    fn of(element: &design::Element) -> Result<Solid, ConstructionError> {
        let bad = |reason: String| ConstructionError::Geometry {
            id: element.global_id.clone(),
            reason,
        };
        let mesh = &element.mesh;
        if mesh.triangles.is_empty() {
            return Err(bad("no geometry".into()));
        }
        let corners: Vec<Vector3<f64>> = mesh
            .positions
            .iter()
            .map(|p| Vector3::new(p[0], p[1], p[2]))
            .collect();
        let mut planes: Vec<(Vector3<f64>, f64)> = Vec::new();
        for tri in &mesh.triangles {
            let [a, b, c] = tri.map(|i| corners[i as usize]);
            let n = (b - a).cross(&(c - a));
            if n.norm() < 1e-12 {
                continue;
            }
            let n = n.normalize();
            let d = n.dot(&a);
            if !planes
                .iter()
                .any(|(m, e)| (m - n).norm() < 1e-6 && (e - d).abs() < 1e-6)
            {
                planes.push((n, d));
            }
        }
        let scale = corners.iter().map(|p| p.norm()).fold(1.0_f64, f64::max);
        for (n, d) in &planes {
            if corners.iter().any(|p| n.dot(p) > d + 1e-6 * scale) {
                return Err(bad(
                    "not convex (hil-sim renders convex elements only; split it)".into(),
                ));
            }
        }
        let (colour, ir_offset_c) = material(&element.ifc_type);
        Ok(Solid {
            id: element.global_id.clone(),
            ifc_type: element.ifc_type.clone(),
            planes,
            corners,
            colour,
            ir_offset_c,
        })
    }

    /// Nearest entry of the ray `o + t d` (t > 0) into this solid as built, with the
    /// surface normal there (Cyrus–Beck over the face planes and the clip plane).
    pub fn intersect(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        built: Built,
    ) -> Option<(f64, Vector3<f64>)> {
        let clip = match built {
            Built::Nothing => return None,
            Built::Whole => None,
            Built::Clipped { normal, offset } => Some((normal, offset)),
        };
        let mut t_in = f64::NEG_INFINITY;
        let mut t_out = f64::INFINITY;
        let mut n_in = Vector3::z();
        for (n, off) in self.planes.iter().chain(clip.iter()) {
            let denom = n.dot(d);
            let dist = off - n.dot(o);
            if denom.abs() < 1e-12 {
                if dist < 0.0 {
                    return None;
                }
                continue;
            }
            let t = dist / denom;
            if denom < 0.0 {
                if t > t_in {
                    t_in = t;
                    n_in = *n;
                }
            } else {
                t_out = t_out.min(t);
            }
            if t_in > t_out {
                return None;
            }
        }
        (t_in > 1e-6 && t_in <= t_out).then_some((t_in, n_in))
    }
}

impl Construction {
    /// The elements of `model` with geometry and the schedule of `build` (elements not
    /// listed are never built), time quantised to `step_s`.
    pub fn new(
        model: &design::Model,
        build: &[BuildSpec],
        step_s: f64,
    ) -> Result<Construction, ConstructionError> {
        let mut solids = Vec::new();
        let mut index = HashMap::new();
        for e in model.elements() {
            if e.mesh.triangles.is_empty() {
                continue;
            }
            index.insert(e.global_id.clone(), solids.len());
            solids.push(Solid::of(e)?);
        }
        let mut schedules: Vec<Option<Schedule>> = vec![None; solids.len()];
        for (entry, b) in build.iter().enumerate() {
            if !(b.start_s.is_finite() && b.end_s.is_finite() && 0.0 <= b.start_s)
                || b.end_s < b.start_s
            {
                return Err(ConstructionError::Times {
                    entry,
                    start_s: b.start_s,
                    end_s: b.end_s,
                });
            }
            for (rank, id) in b.elements.iter().enumerate() {
                let &i = index
                    .get(id)
                    .ok_or_else(|| ConstructionError::UnknownElement {
                        entry,
                        id: id.clone(),
                    })?;
                if schedules[i].is_some() {
                    return Err(ConstructionError::Twice { id: id.clone() });
                }
                let s = &solids[i];
                let extent = |axis: Vector3<f64>| {
                    let v = s.corners.iter().map(|p| axis.dot(p));
                    let lo = v.clone().fold(f64::INFINITY, f64::min);
                    (lo, v.fold(f64::NEG_INFINITY, f64::max))
                };
                let axis = match b.growth {
                    Growth::Height => Vector3::z(),
                    _ => {
                        let (x0, x1) = extent(Vector3::x());
                        let (y0, y1) = extent(Vector3::y());
                        if x1 - x0 >= y1 - y0 {
                            Vector3::x()
                        } else {
                            Vector3::y()
                        }
                    }
                };
                let (lo, hi) = extent(axis);
                schedules[i] = Some(Schedule {
                    start_s: b.start_s,
                    end_s: b.end_s,
                    growth: b.growth,
                    rank,
                    count: b.elements.len(),
                    axis,
                    lo,
                    hi,
                });
            }
        }
        Ok(Construction {
            solids,
            schedules,
            step_s: if step_s > 0.0 { step_s } else { 1.0 },
        })
    }

    /// The scenario's design model under its `[[build]]` schedule; `None` without `[design]`.
    pub fn of_scenario(
        scenario: &crate::scenario::Scenario,
    ) -> Result<Option<Construction>, ConstructionError> {
        let Some(cfg) = &scenario.design else {
            return match scenario.build.first() {
                Some(b) => Err(ConstructionError::UnknownElement {
                    entry: 0,
                    id: b.elements.first().cloned().unwrap_or_default(),
                }),
                None => Ok(None),
            };
        };
        let here = std::path::Path::new(".");
        let model = design::Model::load(std::path::Path::new(&scenario.name), cfg, here)
            .map_err(|e| ConstructionError::Design(e.to_string()))?;
        Construction::new(&model, &scenario.build, scenario.build_step_s).map(Some)
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.solids.len()
    }

    /// Whether the model has no element with geometry.
    pub fn is_empty(&self) -> bool {
        self.solids.is_empty()
    }

    /// `t_s` rounded down to the time quantum.
    fn quantised(&self, t_s: f64) -> f64 {
        (t_s / self.step_s).floor() * self.step_s
    }

    /// True X_m / X_d of element `i` at `t_s` (0 when it is not scheduled).
    pub fn fraction(&self, i: usize, t_s: f64) -> f64 {
        let Some(s) = self.schedules.get(i).copied().flatten() else {
            return 0.0;
        };
        let t = self.quantised(t_s);
        let span = s.end_s - s.start_s;
        match s.growth {
            Growth::Area | Growth::Height => {
                if t < s.start_s {
                    0.0
                } else if span <= 0.0 {
                    1.0
                } else {
                    ((t - s.start_s) / span).clamp(0.0, 1.0)
                }
            }
            Growth::OneByOne | Growth::Set => {
                let at = s.start_s + span * (s.rank + 1) as f64 / s.count.max(1) as f64;
                if t >= at {
                    1.0
                } else {
                    0.0
                }
            }
        }
    }

    /// When element `i` starts being built, seconds (`None`: never).
    pub fn start_s(&self, i: usize) -> Option<f64> {
        let s = self.schedules.get(i).copied().flatten()?;
        Some(match s.growth {
            Growth::Area | Growth::Height => s.start_s,
            Growth::OneByOne | Growth::Set => {
                s.start_s + (s.end_s - s.start_s) * (s.rank + 1) as f64 / s.count.max(1) as f64
            }
        })
    }

    /// The built part of element `i` at `t_s`.
    pub fn built(&self, i: usize, t_s: f64) -> Built {
        let f = self.fraction(i, t_s);
        if f <= 0.0 {
            return Built::Nothing;
        }
        if f >= 1.0 {
            return Built::Whole;
        }
        match self.schedules.get(i).copied().flatten() {
            Some(s) => Built::Clipped {
                normal: s.axis,
                offset: s.lo + f * (s.hi - s.lo),
            },
            None => Built::Nothing,
        }
    }

    /// The built state of every element at `t_s`.
    pub fn built_at(&self, t_s: f64) -> Vec<Built> {
        (0..self.len()).map(|i| self.built(i, t_s)).collect()
    }

    /// Nearest built element along a ray: (element index, distance, normal).
    pub fn cast(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        built: &[Built],
        candidates: &[usize],
    ) -> Option<(usize, f64, Vector3<f64>)> {
        let mut best: Option<(usize, f64, Vector3<f64>)> = None;
        for &i in candidates {
            if let Some((t, n)) = self.solids[i].intersect(o, d, built[i]) {
                if best.is_none_or(|b| t < b.1) {
                    best = Some((i, t, n));
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn model(extra: &str) -> design::Model {
        let text = format!(
            r#"
[[elements]]
id = "slab"
type = "IfcSlab"
item = "concrete"
quantity = 12.0
unit = "m3"
min_in_site_m = [0.0, 0.0, 0.0]
max_in_site_m = [10.0, 4.0, 0.3]

[[elements]]
id = "wall"
type = "IfcWall"
item = "concrete"
quantity = 3.0
unit = "m3"
min_in_site_m = [0.0, 5.0, 0.0]
max_in_site_m = [5.0, 5.2, 3.0]
{extra}
"#
        );
        let cfg: design::DesignConfig = toml::from_str(&text).unwrap();
        design::Model::load(Path::new("test.toml"), &cfg, Path::new(".")).unwrap()
    }

    fn spec(id: &str, start: f64, end: f64, growth: Growth) -> BuildSpec {
        BuildSpec {
            elements: vec![id.into()],
            start_s: start,
            end_s: end,
            growth,
        }
    }

    /// Share of points of a fine grid over the element's box that lie in the built part.
    fn built_share(c: &Construction, i: usize, t: f64) -> f64 {
        let s = &c.solids[i];
        let lo = s
            .corners
            .iter()
            .fold(Vector3::repeat(f64::INFINITY), |a, p| a.inf(p));
        let hi = s
            .corners
            .iter()
            .fold(Vector3::repeat(f64::NEG_INFINITY), |a, p| a.sup(p));
        let built = c.built(i, t);
        let (mut inside, mut all) = (0usize, 0usize);
        let n = 40;
        for a in 0..n {
            for b in 0..n {
                for k in 0..n {
                    let f = |j: usize| (j as f64 + 0.5) / n as f64;
                    let p = lo + (hi - lo).component_mul(&Vector3::new(f(a), f(b), f(k)));
                    all += 1;
                    let ok = match built {
                        Built::Nothing => false,
                        Built::Whole => true,
                        Built::Clipped { normal, offset } => normal.dot(&p) <= offset,
                    };
                    inside += ok as usize;
                }
            }
        }
        inside as f64 / all as f64
    }

    #[test]
    fn fractions_follow_the_schedule_and_the_clip_is_that_share_of_the_volume() {
        let m = model("");
        let c = Construction::new(
            &m,
            &[
                spec("slab", 10.0, 20.0, Growth::Area),
                spec("wall", 5.0, 9.0, Growth::Height),
            ],
            0.5,
        )
        .unwrap();
        assert_eq!(c.fraction(0, 9.9), 0.0);
        assert!(
            (c.fraction(0, 15.2) - 0.5).abs() < 1e-12,
            "quantised to 15.0"
        );
        assert_eq!(c.fraction(0, 25.0), 1.0);
        assert_eq!(c.built(0, 5.0), Built::Nothing);
        assert_eq!(c.built(0, 30.0), Built::Whole);
        for t in [12.0, 15.0, 18.5] {
            let share = built_share(&c, 0, t);
            assert!((share - c.fraction(0, t)).abs() < 0.03, "{t}: {share}");
        }
        assert!((built_share(&c, 1, 6.0) - 0.25).abs() < 0.03);
        // The slab grows along x (its longest horizontal axis), the wall in z.
        let Built::Clipped { normal, .. } = c.built(0, 12.0) else {
            panic!("slab in progress")
        };
        assert_eq!(normal, Vector3::x());
        assert_eq!(c.start_s(0), Some(10.0));
    }

    #[test]
    fn one_by_one_elements_appear_whole_in_turn() {
        let m = model("");
        let c = Construction::new(
            &m,
            &[BuildSpec {
                elements: vec!["slab".into(), "wall".into()],
                start_s: 0.0,
                end_s: 10.0,
                growth: Growth::OneByOne,
            }],
            1.0,
        )
        .unwrap();
        assert_eq!((c.fraction(0, 4.9), c.fraction(1, 4.9)), (0.0, 0.0));
        assert_eq!((c.fraction(0, 5.0), c.fraction(1, 9.0)), (1.0, 0.0));
        assert_eq!(c.fraction(1, 10.0), 1.0);
        assert_eq!(c.start_s(1), Some(10.0));
    }

    #[test]
    fn rays_hit_only_the_built_part_and_the_nearest_element() {
        let m = model("");
        let c = Construction::new(&m, &[spec("slab", 0.0, 10.0, Growth::Area)], 1.0).unwrap();
        let down = Vector3::new(0.0, 0.0, -1.0);
        let built = c.built_at(5.0); // slab built for x <= 5
        let hit = |x: f64| c.cast(&Vector3::new(x, 2.0, 10.0), &down, &built, &[0, 1]);
        let (i, t, n) = hit(2.0).expect("built part");
        assert_eq!(i, 0);
        assert!((t - 9.7).abs() < 1e-9 && n == Vector3::z());
        assert!(hit(7.0).is_none(), "not yet poured");
        // A horizontal ray into the clipped end face sees the cut (normal +x).
        let (_, t, n) = c
            .cast(&Vector3::new(9.0, 2.0, 0.1), &-Vector3::x(), &built, &[0])
            .unwrap();
        assert!((t - 4.0).abs() < 1e-9 && n == Vector3::x());
        // The wall is not scheduled: never drawn.
        assert!(c
            .cast(&Vector3::new(2.0, 10.0, 1.0), &-Vector3::y(), &built, &[1])
            .is_none());
    }

    #[test]
    fn a_schedule_naming_a_missing_element_or_twice_is_an_error() {
        let m = model("");
        let e = Construction::new(&m, &[spec("nope", 0.0, 1.0, Growth::Set)], 1.0).unwrap_err();
        assert!(e.to_string().contains("nope"));
        let e = Construction::new(
            &m,
            &[
                spec("slab", 0.0, 1.0, Growth::Set),
                spec("slab", 2.0, 3.0, Growth::Set),
            ],
            1.0,
        )
        .unwrap_err();
        assert_eq!(e, ConstructionError::Twice { id: "slab".into() });
        let e = Construction::new(&m, &[spec("slab", 3.0, 1.0, Growth::Set)], 1.0).unwrap_err();
        assert!(matches!(e, ConstructionError::Times { .. }));
    }
}
