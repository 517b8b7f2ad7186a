//! The design model: every element of the site's design with its geometry in the SITE frame
//! (metres, x east, y north, z up, relative to the site origin), quantities, materials and
//! storey/group, read from an IFC model (IFC2x3 / IFC4 STEP) or written as plain TOML
//! elements. S0's CO2 by progress (Eq. 32) needs, per element, its design quantity and item;
//! edge boxes and the simulator need its geometry.
//!
//! - [`Model::load`] reads the `[design]` section's IFC and plain elements;
//! - [`Mapping::resolve`] (strict) / [`Mapping::resolve_lenient`] map elements to catalogue
//!   items with a quantity and unit;
//! - [`summary()`] counts by type and item and lists the unmapped;
//! - [`export`]: element table and progress as CSV / JSON, and
//!   [`export::write_progress_pset`] writes progress back into a copy of the IFC.
//!
//! The IFC reader is our own (`step` + `ifc`); why, what it evaluates and what it costs to
//! build are in `design/README.md`.

pub mod config;
pub mod export;
pub mod ifc;
pub mod mapping;
pub mod mesh;
pub mod step;

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use serde::Serialize;

pub use config::{CrsOrigin, DesignConfig, MapRule, ModelToSite, PlainElement, QuantityChoice};
pub use export::{write_progress_pset, ProgressRecord, ProgressSource};
pub use mapping::{Mapping, Resolved, Unmapped};
pub use mesh::{Affine, Bounds, Mesh};

/// Errors loading or using a design model.
#[derive(Debug, thiserror::Error)]
pub enum DesignError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The STEP text is malformed.
    #[error("{}: {source}", path.display())]
    Step {
        /// The file.
        path: PathBuf,
        /// Where and what.
        source: step::StepError,
    },
    /// The IFC content could not be interpreted (units, placements, …).
    #[error("{}: {source}", path.display())]
    Ifc {
        /// The file.
        path: PathBuf,
        /// What.
        source: ifc::IfcError,
    },
    /// The `[design]` section is not acceptable.
    #[error("{}: field `{field}`: {message}", file.display())]
    Config {
        /// The site file.
        file: PathBuf,
        /// Field path, e.g. `design.elements[2].max_in_site_m`.
        field: String,
        /// What was wrong and what was expected.
        message: String,
    },
    /// Elements matched by no rule, or whose rule's quantity is absent (all of them).
    #[error("{} unmapped element(s): {}", .0.len(), .0.iter().map(|u| u.to_string()).collect::<Vec<_>>().join("; "))]
    Unmapped(Vec<Unmapped>),
    /// Progress for a GlobalId the IFC does not contain.
    #[error("{}: no element with GlobalId `{global_id}`", path.display())]
    UnknownGlobalId {
        /// The IFC file.
        path: PathBuf,
        /// The id asked for.
        global_id: String,
    },
    /// A progress record is out of range.
    #[error("progress of `{global_id}`: {message}")]
    Progress {
        /// The element.
        global_id: String,
        /// What was wrong.
        message: String,
    },
}

/// What a quantity measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QuantityKind {
    /// Metres.
    Length,
    /// Square metres.
    Area,
    /// Cubic metres.
    Volume,
    /// Kilograms.
    Weight,
    /// Pieces.
    Count,
    /// Seconds.
    Time,
}

/// One quantity of an `IfcElementQuantity`, converted to SI (m, m2, m3, kg, s).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Quantity {
    /// The quantity set (`Qto_WallBaseQuantities`).
    pub set: String,
    /// The quantity name (`NetVolume`).
    pub name: String,
    /// What it measures.
    pub kind: QuantityKind,
    /// The value in SI.
    pub value: f64,
}

/// Where an element came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ElementSource {
    /// An IFC instance (`#id`).
    Ifc {
        /// STEP instance id.
        entity: u64,
    },
    /// `[[design.elements]]` index.
    Plain {
        /// Index in the list.
        index: usize,
        /// Declared item.
        item: String,
        /// Declared quantity.
        quantity: f64,
        /// Unit of the declared quantity.
        unit: String,
    },
}

/// One design element.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Element {
    /// IFC GlobalId (or the plain element's `id`).
    pub global_id: String,
    /// IFC class in schema spelling (`IfcFooting`).
    pub ifc_type: String,
    /// Name (empty when not given).
    pub name: String,
    /// Body geometry in the site frame, metres.
    #[serde(skip)]
    pub mesh: Mesh,
    /// Axis-aligned bounds in the site frame (`None` without geometry).
    pub bounds: Option<Bounds>,
    /// Volume of the mesh (divergence theorem), m3, `None` without geometry.
    pub mesh_volume_m3: Option<f64>,
    /// Why geometry is missing, when it is (unsupported kind, bad placement).
    pub geometry_note: Option<String>,
    /// Quantities in SI.
    pub quantities: Vec<Quantity>,
    /// Material names (IfcMaterial, layers, list, constituents, profiles).
    pub materials: Vec<String>,
    /// Storey / spatial container name.
    pub storey: Option<String>,
    /// Group name (`IfcRelAssignsToGroup`).
    pub group: Option<String>,
    /// GlobalId of the assembly this element is a part of (`IfcRelAggregates`/`IfcRelNests`).
    pub whole: Option<String>,
    /// How many elements are parts of this one. An assembly with parts is not mapped (its
    /// parts are, so nothing is counted twice).
    pub parts: usize,
    /// Origin.
    pub source: ElementSource,
}

impl Element {
    fn first(&self, kind: QuantityKind, names: &[&str]) -> Option<f64> {
        names.iter().find_map(|n| {
            self.quantities
                .iter()
                .find(|q| q.kind == kind && q.name.eq_ignore_ascii_case(n))
                .map(|q| q.value)
        })
    }
    /// Volume, m3: NetVolume, then GrossVolume, then the mesh volume.
    pub fn volume_m3(&self) -> Option<f64> {
        self.first(QuantityKind::Volume, &["NetVolume", "GrossVolume"])
            .or(self.mesh_volume_m3)
    }
    /// Area, m2: NetArea, GrossArea, NetSideArea, GrossSideArea, NetFootprintArea,
    /// GrossFootprintArea, OuterSurfaceArea, CrossSectionArea.
    pub fn area_m2(&self) -> Option<f64> {
        self.first(
            QuantityKind::Area,
            &[
                "NetArea",
                "GrossArea",
                "NetSideArea",
                "GrossSideArea",
                "NetFootprintArea",
                "GrossFootprintArea",
                "OuterSurfaceArea",
                "CrossSectionArea",
            ],
        )
    }
    /// Length, m: Length.
    pub fn length_m(&self) -> Option<f64> {
        self.first(QuantityKind::Length, &["Length"])
    }
    /// Weight, kg: NetWeight, then GrossWeight.
    pub fn weight_kg(&self) -> Option<f64> {
        self.first(QuantityKind::Weight, &["NetWeight", "GrossWeight"])
    }
}

/// How the model frame was mapped to the site frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameRule {
    /// `[design] model_to_site` (overrides the IFC).
    ModelToSite(ModelToSite),
    /// The IFC's `IfcMapConversion` and `[design] crs_origin`.
    MapConversion {
        /// As read.
        conversion: ifc::MapConversion,
        /// The site origin in the CRS.
        crs_origin: CrsOrigin,
    },
    /// Neither given: the model's world origin is the site origin, axes aligned.
    Identity,
}

impl std::fmt::Display for FrameRule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::ModelToSite(m) => write!(
                f,
                "model_to_site: yaw {}°, translation {:?} m",
                m.yaw_deg, m.translation_m
            ),
            Self::MapConversion { conversion: c, crs_origin: o } => write!(
                f,
                "IfcMapConversion (E {}, N {}, H {}, x axis ({}, {}), scale {}) minus crs_origin ({}, {}, {})",
                c.eastings, c.northings, c.orthogonal_height, c.x_axis_abscissa,
                c.x_axis_ordinate, c.scale, o.easting_m, o.northing_m, o.height_m
            ),
            Self::Identity => write!(f, "identity (model world origin = site origin)"),
        }
    }
}

/// The design: elements from the IFC and the plain list, in that order.
#[derive(Debug, Clone)]
pub struct Model {
    elements: Vec<Element>,
    /// The model -> site rule applied.
    pub frame: FrameRule,
    /// The IFC read, if any.
    pub ifc_path: Option<PathBuf>,
    /// `FILE_SCHEMA` of the IFC (`IFC2X3`, `IFC4`).
    pub schema: Option<String>,
    /// The mapping rules of the section.
    pub mapping: Mapping,
}

impl Model {
    /// Loads the section's IFC (relative to `site_dir`) and plain elements.
    /// `site_file` names the site file in errors about fields.
    pub fn load(
        site_file: &Path,
        cfg: &DesignConfig,
        site_dir: &Path,
    ) -> Result<Model, DesignError> {
        let config_err = |field: &str, message: String| DesignError::Config {
            file: site_file.to_path_buf(),
            field: field.to_string(),
            message,
        };
        let mut elements = Vec::new();
        let mut frame = match &cfg.model_to_site {
            Some(m) => FrameRule::ModelToSite(m.clone()),
            None => FrameRule::Identity,
        };
        let mut schema = None;
        let ifc_path = cfg.ifc.as_ref().map(|p| site_dir.join(p));
        if let Some(path) = &ifc_path {
            let bytes = std::fs::read(path).map_err(|source| DesignError::Io {
                path: path.clone(),
                source,
            })?;
            let file = step::parse(&bytes).map_err(|source| DesignError::Step {
                path: path.clone(),
                source,
            })?;
            let content = ifc::read(&file).map_err(|source| DesignError::Ifc {
                path: path.clone(),
                source,
            })?;
            schema = Some(content.schema.clone());
            let to_site = match (&cfg.model_to_site, &content.map_conversion) {
                (Some(m), _) => Affine::yaw_then_translate(m.yaw_deg.to_radians(), m.translation_m),
                (None, Some(mc)) => {
                    let origin = cfg.crs_origin.clone().ok_or_else(|| {
                        config_err(
                            "design.crs_origin",
                            format!(
                                "{} has an IfcMapConversion; expected `crs_origin = {{ easting_m, northing_m, height_m }}` (the site origin in that CRS) or an explicit `model_to_site`",
                                path.display()
                            ),
                        )
                    })?;
                    frame = FrameRule::MapConversion {
                        conversion: mc.clone(),
                        crs_origin: origin.clone(),
                    };
                    let mut a = mc.to_crs(content.units.length);
                    a.t = mesh::sub(a.t, [origin.easting_m, origin.northing_m, origin.height_m]);
                    a
                }
                (None, None) => Affine::IDENTITY,
            };
            for raw in content.elements {
                let mut m = raw.mesh;
                m.transform(&to_site);
                let det = to_site.det().abs();
                elements.push(Element {
                    global_id: raw.global_id,
                    ifc_type: raw.ifc_type,
                    name: raw.name,
                    bounds: m.bounds(),
                    mesh: m,
                    mesh_volume_m3: raw.mesh_volume_m3.map(|v| v * det),
                    geometry_note: raw.geometry_note,
                    quantities: raw.quantities,
                    materials: raw.materials,
                    storey: raw.storey,
                    group: raw.group,
                    whole: raw.whole,
                    parts: raw.parts,
                    source: ElementSource::Ifc { entity: raw.id },
                });
            }
        }
        for (i, p) in cfg.elements.iter().enumerate() {
            elements.push(
                plain_element(i, p)
                    .map_err(|(f, m)| config_err(&format!("design.elements[{i}].{f}"), m))?,
            );
        }
        let mut seen = HashSet::new();
        for (i, e) in elements.iter().enumerate() {
            if !seen.insert(e.global_id.clone()) {
                return Err(match &e.source {
                    ElementSource::Plain { index, .. } => config_err(
                        &format!("design.elements[{index}].id"),
                        format!(
                            "duplicate id `{}`; expected unique element ids",
                            e.global_id
                        ),
                    ),
                    ElementSource::Ifc { entity } => config_err(
                        "design.ifc",
                        format!(
                            "duplicate GlobalId `{}` (#{entity}, element {i})",
                            e.global_id
                        ),
                    ),
                });
            }
        }
        for (i, rule) in cfg.map.iter().enumerate() {
            if rule.skip {
                continue;
            }
            if rule.item.trim().is_empty() {
                return Err(config_err(
                    &format!("design.map[{i}].item"),
                    "missing (or set `skip = true` to leave the elements out)".into(),
                ));
            }
            if rule.quantity.is_none() {
                return Err(config_err(
                    &format!("design.map[{i}].quantity"),
                    "missing: volume, area, length, weight or count".into(),
                ));
            }
        }
        Ok(Model {
            elements,
            frame,
            ifc_path,
            schema,
            mapping: Mapping::new(cfg.map.clone()),
        })
    }

    /// All elements.
    pub fn elements(&self) -> &[Element] {
        &self.elements
    }

    /// The element with this GlobalId (or plain id).
    pub fn element(&self, global_id: &str) -> Option<&Element> {
        self.elements.iter().find(|e| e.global_id == global_id)
    }
}

fn plain_element(index: usize, p: &PlainElement) -> Result<Element, (String, String)> {
    let mesh = match (&p.min_in_site_m, &p.max_in_site_m, &p.footprint_m) {
        (Some(min), Some(max), None) => {
            if !(0..3).all(|k| min[k] < max[k]) {
                return Err(("max_in_site_m".into(), "expected every coordinate above min_in_site_m".into()));
            }
            mesh::box_mesh(*min, *max)
        }
        (None, None, Some(fp)) => {
            let (Some(z0), Some(z1)) = (p.z_min_m, p.z_max_m) else {
                return Err(("z_min_m".into(), "a footprint needs z_min_m and z_max_m".into()));
            };
            if fp.len() < 3 || z1 <= z0 {
                return Err(("footprint_m".into(), "expected at least 3 points and z_max_m > z_min_m".into()));
            }
            let mut m = mesh::extrude(fp, [0.0, 0.0, z1 - z0]);
            m.transform(&Affine { t: [0.0, 0.0, z0], ..Affine::IDENTITY });
            m
        }
        (None, None, None) => Mesh::default(),
        _ => {
            return Err((
                "min_in_site_m".into(),
                "expected either min_in_site_m + max_in_site_m (a box) or footprint_m + z_min_m + z_max_m (a prism)".into(),
            ))
        }
    };
    if !(p.quantity.is_finite() && p.quantity >= 0.0) {
        return Err(("quantity".into(), "expected a finite quantity >= 0".into()));
    }
    let volume = (!mesh.triangles.is_empty()).then(|| mesh.signed_volume().abs());
    Ok(Element {
        global_id: p.id.clone(),
        ifc_type: p
            .ifc_type
            .clone()
            .unwrap_or_else(|| "IfcBuildingElementProxy".into()),
        name: p.name.clone().unwrap_or_default(),
        bounds: mesh.bounds(),
        mesh,
        mesh_volume_m3: volume,
        geometry_note: None,
        quantities: Vec::new(),
        materials: Vec::new(),
        storey: p.storey.clone(),
        group: None,
        whole: None,
        parts: 0,
        source: ElementSource::Plain {
            index,
            item: p.item.clone(),
            quantity: p.quantity,
            unit: p.unit.clone(),
        },
    })
}

/// Per item: how many elements and their summed quantity.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ItemTotal {
    /// Elements mapped to it.
    pub elements: usize,
    /// Summed quantity.
    pub quantity: f64,
    /// Its unit.
    pub unit: String,
}

/// What `host design summary` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// The IFC, if any.
    pub ifc: Option<PathBuf>,
    /// Its schema.
    pub schema: Option<String>,
    /// The frame rule applied, in words.
    pub frame: String,
    /// All elements.
    pub elements: usize,
    /// Elements without geometry.
    pub without_geometry: usize,
    /// Count by IFC class.
    pub by_type: BTreeMap<String, usize>,
    /// Mapped totals by item (and unit).
    pub by_item: BTreeMap<String, ItemTotal>,
    /// Elements no rule maps (or whose quantity is absent).
    pub unmapped: Vec<Unmapped>,
    /// Assemblies booked by their parts (not mapped themselves).
    pub assemblies: usize,
    /// Elements a `skip = true` rule leaves out of the design CO2.
    pub skipped: usize,
}

/// Counts by type, by item (after the model's mapping) and the unmapped list.
pub fn summary(model: &Model) -> Summary {
    let (resolved, unmapped) = model.mapping.resolve_lenient(model);
    let mut by_type = BTreeMap::new();
    for e in model.elements() {
        *by_type.entry(e.ifc_type.clone()).or_insert(0) += 1;
    }
    let mut by_item: BTreeMap<String, ItemTotal> = BTreeMap::new();
    for r in &resolved {
        let key = format!("{} [{}]", r.item, r.unit);
        let t = by_item.entry(key).or_insert(ItemTotal {
            elements: 0,
            quantity: 0.0,
            unit: r.unit.clone(),
        });
        t.elements += 1;
        t.quantity += r.quantity;
    }
    Summary {
        ifc: model.ifc_path.clone(),
        schema: model.schema.clone(),
        frame: model.frame.to_string(),
        elements: model.elements().len(),
        without_geometry: model
            .elements()
            .iter()
            .filter(|e| e.bounds.is_none())
            .count(),
        by_type,
        by_item,
        unmapped,
        assemblies: model.elements().iter().filter(|e| e.parts > 0).count(),
        skipped: model
            .elements()
            .iter()
            .filter(|e| e.parts == 0 && model.mapping.skips(e))
            .count(),
    }
}
