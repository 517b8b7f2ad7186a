//! Exports: the element table and progress as CSV and JSON keyed by GlobalId, and progress
//! written back into a copy of the IFC as an `IfcPropertySet` "SiteVision_Progress" per
//! element (valid in IFC2x3 and IFC4: the file's IfcOwnerHistory is reused).

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::step::{self, encode_string};
use crate::{DesignError, Model};

/// Where a progress figure came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProgressSource {
    /// From the activity log.
    Activity,
    /// Measured by the cameras.
    Cameras,
}

impl ProgressSource {
    /// The label written (`activity`, `cameras`).
    pub fn label(self) -> &'static str {
        match self {
            Self::Activity => "activity",
            Self::Cameras => "cameras",
        }
    }
}

/// Progress of one element (S0 Eq. 32: X_m / X_d).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProgressRecord {
    /// Built fraction, 0..=1.
    pub progress: f64,
    /// Where it came from.
    pub source: ProgressSource,
    /// When observed (RFC 3339 UTC text).
    pub observed_at: String,
    /// Design quantity X_d (in the mapped unit).
    pub design_quantity: f64,
    /// Built quantity X_m.
    pub built_quantity: f64,
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| x.to_string()).unwrap_or_default()
}

/// Writes the element table as CSV (one row per element; bounds in site metres).
pub fn elements_csv(model: &Model, mut w: impl Write) -> std::io::Result<()> {
    writeln!(
        w,
        "global_id,ifc_type,name,storey,group,materials,volume_m3,area_m2,length_m,weight_kg,mesh_volume_m3,min_x_m,min_y_m,min_z_m,max_x_m,max_y_m,max_z_m"
    )?;
    for e in model.elements() {
        let b = e.bounds;
        let c = |f: fn(&crate::Bounds) -> f64| {
            b.as_ref().map(f).map(|v| v.to_string()).unwrap_or_default()
        };
        writeln!(
            w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            csv_field(&e.global_id),
            csv_field(&e.ifc_type),
            csv_field(&e.name),
            csv_field(e.storey.as_deref().unwrap_or("")),
            csv_field(e.group.as_deref().unwrap_or("")),
            csv_field(&e.materials.join("; ")),
            opt(e.volume_m3()),
            opt(e.area_m2()),
            opt(e.length_m()),
            opt(e.weight_kg()),
            opt(e.mesh_volume_m3),
            c(|b| b.min[0]),
            c(|b| b.min[1]),
            c(|b| b.min[2]),
            c(|b| b.max[0]),
            c(|b| b.max[1]),
            c(|b| b.max[2]),
        )?;
    }
    Ok(())
}

/// The element table as JSON: an object keyed by GlobalId.
pub fn elements_json(model: &Model) -> String {
    let map: serde_json::Map<String, serde_json::Value> = model
        .elements()
        .iter()
        .map(|e| {
            (
                e.global_id.clone(),
                serde_json::to_value(e).unwrap_or_default(),
            )
        })
        .collect();
    serde_json::Value::Object(map).to_string()
}

/// Progress as CSV keyed by GlobalId.
pub fn progress_csv(
    records: &[(String, ProgressRecord)],
    mut w: impl Write,
) -> std::io::Result<()> {
    writeln!(
        w,
        "global_id,progress,source,observed_at,design_quantity,built_quantity"
    )?;
    for (id, r) in records {
        writeln!(
            w,
            "{},{},{},{},{},{}",
            csv_field(id),
            r.progress,
            r.source.label(),
            csv_field(&r.observed_at),
            r.design_quantity,
            r.built_quantity
        )?;
    }
    Ok(())
}

/// Progress as JSON: an object keyed by GlobalId.
pub fn progress_json(records: &[(String, ProgressRecord)]) -> String {
    let map: serde_json::Map<String, serde_json::Value> = records
        .iter()
        .map(|(id, r)| (id.clone(), serde_json::to_value(r).unwrap_or_default()))
        .collect();
    serde_json::Value::Object(map).to_string()
}

const GUID_CHARS: &[u8; 64] = b"0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_$";

/// A deterministic IFC GlobalId (22 characters of IFC base64) from a seed text, so that
/// writing the same progress twice gives the same ids.
pub fn guid_from(seed: &str) -> String {
    let fnv = |basis: u64| {
        seed.bytes()
            .fold(basis, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
    };
    let v: u128 = ((fnv(0xcbf2_9ce4_8422_2325) as u128) << 64) | fnv(0x8422_2325_cbf2_9ce4) as u128;
    let mut out = String::with_capacity(22);
    out.push(GUID_CHARS[(v >> 126) as usize] as char);
    for k in (0..21).rev() {
        out.push(GUID_CHARS[((v >> (6 * k)) & 63) as usize] as char);
    }
    out
}

/// An ISO 10303-21 REAL: always a decimal point in the mantissa (`1.E-7`, `3.`), which
/// strict STEP parsers require.
fn step_real(v: f64) -> String {
    let s = format!("{v:?}");
    let (mantissa, exponent) = match s.find(['e', 'E']) {
        Some(i) => (&s[..i], Some(&s[i + 1..])),
        None => (s.as_str(), None),
    };
    let mantissa = if mantissa.contains('.') {
        mantissa.to_string()
    } else {
        format!("{mantissa}.")
    };
    match exponent {
        Some(e) => format!("{mantissa}E{e}"),
        None => mantissa,
    }
}

/// Copies `ifc_in` to `ifc_out`, appending per element an `IfcPropertySet`
/// "SiteVision_Progress" (Progress, Source, ObservedAt, DesignQuantity, BuiltQuantity) and
/// its `IfcRelDefinesByProperties`, with ids above the file's maximum.
pub fn write_progress_pset(
    ifc_in: &Path,
    ifc_out: &Path,
    records: &[(String, ProgressRecord)],
) -> Result<(), DesignError> {
    let bytes = std::fs::read(ifc_in).map_err(|source| DesignError::Io {
        path: ifc_in.to_path_buf(),
        source,
    })?;
    let f = step::parse(&bytes).map_err(|source| DesignError::Step {
        path: ifc_in.to_path_buf(),
        source,
    })?;
    let mut by_gid = std::collections::HashMap::new();
    let mut owner_history = None;
    let mut ids: Vec<&u64> = f.entities.keys().collect();
    ids.sort_unstable();
    for id in ids {
        let e = &f.entities[id];
        if e.type_name == "IFCOWNERHISTORY" && owner_history.is_none() {
            owner_history = Some(*id);
        }
        if let Some(g) = e.arg(0).as_str() {
            if g.len() == 22 && e.type_name != "IFCOWNERHISTORY" {
                by_gid.entry(g.to_string()).or_insert(*id);
            }
        }
    }
    let ifc2x3 = f.schema.iter().any(|s| s.starts_with("IFC2X"));
    if ifc2x3 && owner_history.is_none() {
        return Err(DesignError::Ifc {
            path: ifc_in.to_path_buf(),
            source: crate::ifc::IfcError::Bad {
                id: 0,
                type_name: "IFCOWNERHISTORY".into(),
                message: "IFC2x3 needs an IfcOwnerHistory for new property sets; the file has none"
                    .into(),
            },
        });
    }
    let oh = owner_history
        .map(|i| format!("#{i}"))
        .unwrap_or_else(|| "$".into());
    let mut next = f.max_id + 1;
    let mut text = String::new();
    let mut line = |s: String, next: &mut u64| -> u64 {
        let id = *next;
        text.push_str(&format!("#{id}={s};\n"));
        *next += 1;
        id
    };
    for (gid, r) in records {
        let &elem = by_gid
            .get(gid)
            .ok_or_else(|| DesignError::UnknownGlobalId {
                path: ifc_in.to_path_buf(),
                global_id: gid.clone(),
            })?;
        // Above 1 is built beyond the design (Eq. 32 allows it; IfcRatioMeasure is unbounded).
        if !(r.progress.is_finite() && r.progress >= 0.0) {
            return Err(DesignError::Progress {
                global_id: gid.clone(),
                message: format!("progress {} is not a finite ratio ≥ 0", r.progress),
            });
        }
        if !(r.design_quantity.is_finite() && r.built_quantity.is_finite()) {
            return Err(DesignError::Progress {
                global_id: gid.clone(),
                message: "quantities must be finite".into(),
            });
        }
        let real = step_real;
        let prop = |name: &str,
                    value: String,
                    next: &mut u64,
                    line: &mut dyn FnMut(String, &mut u64) -> u64| {
            line(
                format!("IFCPROPERTYSINGLEVALUE('{name}',$,{value},$)"),
                next,
            )
        };
        let mut props = Vec::new();
        props.push(prop(
            "Progress",
            format!("IFCRATIOMEASURE({})", real(r.progress)),
            &mut next,
            &mut line,
        ));
        props.push(prop(
            "Source",
            format!("IFCLABEL({})", encode_string(r.source.label())),
            &mut next,
            &mut line,
        ));
        props.push(prop(
            "ObservedAt",
            format!("IFCLABEL({})", encode_string(&r.observed_at)),
            &mut next,
            &mut line,
        ));
        props.push(prop(
            "DesignQuantity",
            format!("IFCREAL({})", real(r.design_quantity)),
            &mut next,
            &mut line,
        ));
        props.push(prop(
            "BuiltQuantity",
            format!("IFCREAL({})", real(r.built_quantity)),
            &mut next,
            &mut line,
        ));
        let list = props
            .iter()
            .map(|p| format!("#{p}"))
            .collect::<Vec<_>>()
            .join(",");
        let pset = line(
            format!(
                "IFCPROPERTYSET('{}',{oh},'SiteVision_Progress',$,({list}))",
                guid_from(&format!("pset/{gid}"))
            ),
            &mut next,
        );
        line(
            format!(
                "IFCRELDEFINESBYPROPERTIES('{}',{oh},$,$,(#{elem}),#{pset})",
                guid_from(&format!("rel/{gid}"))
            ),
            &mut next,
        );
    }
    let mut out = Vec::with_capacity(bytes.len() + text.len());
    out.extend_from_slice(&bytes[..f.data_end]);
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&bytes[f.data_end..]);
    std::fs::write(ifc_out, out).map_err(|source| DesignError::Io {
        path: ifc_out.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guid_shape() {
        let g = guid_from("abc");
        assert_eq!(g.len(), 22);
        assert!(matches!(g.as_bytes()[0], b'0'..=b'3'));
        assert_eq!(g, guid_from("abc"));
        assert_ne!(g, guid_from("abd"));
    }

    #[test]
    fn step_reals_always_have_a_decimal_point() {
        assert_eq!(super::step_real(1e-7), "1.E-7");
        assert_eq!(super::step_real(3.0), "3.0");
        assert_eq!(super::step_real(1.5e300), "1.5E300");
        assert_eq!(super::step_real(0.25), "0.25");
    }
}
