//! Element -> catalogue item mapping (`[[design.map]]`, first matching rule wins). The crate
//! does not know the catalogue; the caller validates item names. Every unmapped element is
//! collected so one run lists them all.

use serde::Serialize;

use crate::config::{MapRule, QuantityChoice};
use crate::{DesignError, Element, ElementSource, Model};

/// The ordered rules.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mapping {
    /// Rules in file order.
    pub rules: Vec<MapRule>,
}

/// One element with its item and design quantity.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Resolved {
    /// GlobalId.
    pub global_id: String,
    /// IFC class.
    pub ifc_type: String,
    /// Name.
    pub name: String,
    /// Catalogue item.
    pub item: String,
    /// Design quantity in `unit`.
    pub quantity: f64,
    /// `m3`, `m2`, `m`, `t`, `piece`, or a plain element's own unit.
    pub unit: String,
    /// Index of the rule used (`None` for plain elements, which declare their item).
    pub rule: Option<usize>,
}

/// An element no rule maps, or whose rule's quantity is absent.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Unmapped {
    /// GlobalId.
    pub global_id: String,
    /// IFC class.
    pub ifc_type: String,
    /// Name.
    pub name: String,
    /// Why.
    pub reason: String,
}

impl std::fmt::Display for Unmapped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} {} {:?}: {}",
            self.global_id, self.ifc_type, self.name, self.reason
        )
    }
}

/// Case-insensitive glob with `*` (any run) and `?` (one character).
pub fn glob_match(pattern: &str, text: &str) -> bool {
    let p: Vec<char> = pattern.to_lowercase().chars().collect();
    let t: Vec<char> = text.to_lowercase().chars().collect();
    let (mut pi, mut ti) = (0, 0);
    let (mut star, mut mark) = (None, 0);
    while ti < t.len() {
        if pi < p.len() && (p[pi] == '?' || p[pi] == t[ti]) {
            pi += 1;
            ti += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some(pi);
            mark = ti;
            pi += 1;
        } else if let Some(s) = star {
            pi = s + 1;
            mark += 1;
            ti = mark;
        } else {
            return false;
        }
    }
    p[pi..].iter().all(|&c| c == '*')
}

fn type_matches(pattern: &str, ifc_type: &str) -> bool {
    glob_match(pattern, ifc_type)
        || ["StandardCase", "ElementedCase"]
            .iter()
            .any(|s| glob_match(&format!("{pattern}{s}"), ifc_type))
}

impl MapRule {
    /// Whether this rule applies to `e`.
    pub fn matches(&self, e: &Element) -> bool {
        self.ifc_type
            .as_deref()
            .is_none_or(|p| type_matches(p, &e.ifc_type))
            && self.name.as_deref().is_none_or(|p| glob_match(p, &e.name))
            && self
                .material
                .as_deref()
                .is_none_or(|p| e.materials.iter().any(|m| glob_match(p, m)))
    }
}

impl Mapping {
    /// From rules in order.
    pub fn new(rules: Vec<MapRule>) -> Self {
        Mapping { rules }
    }

    /// True when the first rule matching `e` is a `skip = true` rule.
    pub fn skips(&self, e: &Element) -> bool {
        matches!(e.source, ElementSource::Ifc { .. })
            && self
                .rules
                .iter()
                .find(|r| r.matches(e))
                .is_some_and(|r| r.skip)
    }

    /// `Ok(None)`: left out on purpose (a skip rule, or an assembly booked by its parts).
    fn one(&self, e: &Element) -> Result<Option<Resolved>, Unmapped> {
        let unmapped = |reason: String| Unmapped {
            global_id: e.global_id.clone(),
            ifc_type: e.ifc_type.clone(),
            name: e.name.clone(),
            reason,
        };
        let mk = |item: &str, quantity: f64, unit: &str, rule| Resolved {
            global_id: e.global_id.clone(),
            ifc_type: e.ifc_type.clone(),
            name: e.name.clone(),
            item: item.to_string(),
            quantity,
            unit: unit.to_string(),
            rule,
        };
        if let ElementSource::Plain {
            item,
            quantity,
            unit,
            ..
        } = &e.source
        {
            return Ok(Some(mk(item, *quantity, unit, None)));
        }
        if e.parts > 0 {
            return Ok(None);
        }
        let Some((i, rule)) = self.rules.iter().enumerate().find(|(_, r)| r.matches(e)) else {
            return Err(unmapped(format!(
                "no [[design.map]] rule matches (materials {:?})",
                e.materials
            )));
        };
        if rule.skip {
            return Ok(None);
        }
        let choice = rule
            .quantity
            .ok_or_else(|| unmapped(format!("rule design.map[{i}] states no `quantity`")))?;
        let (q, unit) = match choice {
            QuantityChoice::Volume => (e.volume_m3(), "m3"),
            QuantityChoice::Area => (e.area_m2(), "m2"),
            QuantityChoice::Length => (e.length_m(), "m"),
            QuantityChoice::Weight => (e.weight_kg().map(|kg| kg / 1000.0), "t"),
            QuantityChoice::Count => (Some(1.0), "piece"),
        };
        match q {
            Some(q) => Ok(Some(mk(&rule.item, q, unit, Some(i)))),
            None => Err(unmapped(format!(
                "rule design.map[{i}] takes {choice:?} but the element has none"
            ))),
        }
    }

    /// Maps every element; all unmapped elements are returned in one error.
    pub fn resolve(&self, model: &Model) -> Result<Vec<Resolved>, DesignError> {
        let (ok, bad) = self.resolve_lenient(model);
        if bad.is_empty() {
            Ok(ok)
        } else {
            Err(DesignError::Unmapped(bad))
        }
    }

    /// Maps what it can and returns the unmapped list beside.
    pub fn resolve_lenient(&self, model: &Model) -> (Vec<Resolved>, Vec<Unmapped>) {
        let mut ok = Vec::new();
        let mut bad = Vec::new();
        for e in model.elements() {
            match self.one(e) {
                Ok(Some(r)) => ok.push(r),
                Ok(None) => {}
                Err(u) => bad.push(u),
            }
        }
        (ok, bad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn globs() {
        assert!(glob_match("*C30*", "Concrete c30/37"));
        assert!(glob_match("ifcflow*", "IfcFlowTerminal"));
        assert!(!glob_match("*C30*", "Concrete C25"));
        assert!(glob_match("a?c", "ABC"));
        assert!(glob_match("*", ""));
        assert!(type_matches("IfcWall", "IfcWallStandardCase"));
        assert!(!type_matches("IfcWall", "IfcWallType"));
    }
}
