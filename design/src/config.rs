//! The `[design]` section of the site file, as serde types (`site` reads it with these):
//! the IFC path, how the model frame maps to the site frame, plain TOML elements for sites
//! without BIM, and the rules that map elements to catalogue items.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `[design]`.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DesignConfig {
    /// IFC model, relative to the site file (the `site` crate makes it absolute).
    #[serde(default)]
    pub ifc: Option<PathBuf>,
    /// Explicit model -> site transform; overrides anything in the IFC.
    #[serde(default)]
    pub model_to_site: Option<ModelToSite>,
    /// The site origin in the projected CRS of the IFC's `IfcMapConversion`.
    #[serde(default)]
    pub crs_origin: Option<CrsOrigin>,
    /// Elements written by hand (`[[design.elements]]`).
    #[serde(default)]
    pub elements: Vec<PlainElement>,
    /// Element -> catalogue item rules (`[[design.map]]`), first match wins.
    #[serde(default)]
    pub map: Vec<MapRule>,
}

/// `p_site = Rz(yaw) * p_model + translation` (model coordinates in metres).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ModelToSite {
    /// Translation, metres (x east, y north, z up).
    #[serde(default)]
    pub translation_m: [f64; 3],
    /// Rotation about +z, degrees, counter-clockwise seen from above (model x towards north).
    #[serde(default)]
    pub yaw_deg: f64,
}

/// The site origin in the projected CRS the IFC's `IfcMapConversion` targets, metres.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CrsOrigin {
    /// Easting of the site origin.
    pub easting_m: f64,
    /// Northing of the site origin.
    pub northing_m: f64,
    /// Height of the site origin.
    #[serde(default)]
    pub height_m: f64,
}

/// One hand-written element (`[[design.elements]]`): a box or a vertical prism.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlainElement {
    /// The key (plays the GlobalId role).
    pub id: String,
    /// IFC class name; default `IfcBuildingElementProxy`.
    #[serde(default, rename = "type")]
    pub ifc_type: Option<String>,
    /// Human name.
    #[serde(default)]
    pub name: Option<String>,
    /// Catalogue item (validated by the caller).
    pub item: String,
    /// Design quantity in `unit`.
    pub quantity: f64,
    /// Unit of `quantity`, spelled as the co2 catalogue spells units (`m3`, `t`, …).
    pub unit: String,
    /// Box minimum corner in the site frame, metres.
    #[serde(default)]
    pub min_in_site_m: Option<[f64; 3]>,
    /// Box maximum corner in the site frame, metres.
    #[serde(default)]
    pub max_in_site_m: Option<[f64; 3]>,
    /// Footprint polygon (x, y) in the site frame, metres (with `z_min_m`, `z_max_m`).
    #[serde(default)]
    pub footprint_m: Option<Vec<[f64; 2]>>,
    /// Prism bottom, metres.
    #[serde(default)]
    pub z_min_m: Option<f64>,
    /// Prism top, metres.
    #[serde(default)]
    pub z_max_m: Option<f64>,
    /// Storey or area label.
    #[serde(default)]
    pub storey: Option<String>,
}

/// Which quantity of an element a mapping rule takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QuantityChoice {
    /// Volume (m3): NetVolume, then GrossVolume, then the mesh volume.
    Volume,
    /// Area (m2): NetArea, GrossArea, NetSideArea, GrossSideArea, NetFootprintArea, …
    Area,
    /// Length (m): Length.
    Length,
    /// Weight (t): NetWeight, then GrossWeight.
    Weight,
    /// One piece per element.
    Count,
}

/// One `[[design.map]]` rule; omitted patterns match everything.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MapRule {
    /// IFC class, case-insensitive glob. `IfcWall` also matches `IfcWallStandardCase` and
    /// `IfcWallElementedCase`; other subtypes need a glob (`IfcFlow*`).
    #[serde(default)]
    pub ifc_type: Option<String>,
    /// Glob matched against each material name of the element (case-insensitive).
    #[serde(default)]
    pub material: Option<String>,
    /// Glob matched against the element name (case-insensitive).
    #[serde(default)]
    pub name: Option<String>,
    /// Catalogue item (ignored, and may be omitted, with `skip = true`).
    #[serde(default)]
    pub item: String,
    /// Which quantity (required unless `skip = true`).
    #[serde(default)]
    pub quantity: Option<QuantityChoice>,
    /// Leave the matched elements out of the design CO2 on purpose (furniture, terrain,
    /// annotations, temporary works); counted in the summary as skipped.
    #[serde(default)]
    pub skip: bool,
}
