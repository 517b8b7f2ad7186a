//! The site model: one TOML file (`site.toml`) that the host reads and that gives each edge
//! its part — site origin, devices with their links and cameras (no secrets: [`keys`] names
//! the host's key file and the device registry), zones, edge settings
//! and the CO2 inputs (design segments, machinery kinds, factor overrides), and the design
//! model (`[design]`: IFC path, model -> site frame, plain elements, item mapping; the types
//! come from the `design` crate, the IFC path is resolved relative to the site file).
//!
//! Sections live in their own modules: [`devices`] (boxes, keys, cameras), [`edge`]
//! (per-box pipeline settings), [`zones`] (host settings and 3D volumes), [`terrain`] (the
//! ground: plane, height grid or surveyed points), and `co2` (from the `co2` crate).
//! `site/site.example.toml` is the commented reference file.
//!
//! Load with [`SiteConfig::load`] (or [`SiteConfig::from_str`]); every error names the
//! file, the field path (`devices[1].rgb.fx`) and what was expected.

pub mod devices;
pub mod edge;
pub mod keys;
pub mod terrain;
pub mod zones;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

pub use devices::{CameraConfig, DeviceConfig, LinkConfig};

/// Errors loading a site file.
#[derive(Debug, thiserror::Error)]
pub enum SiteError {
    /// The file could not be read.
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The TOML is malformed or a field has the wrong type, is unknown or missing.
    #[error("{}: field `{field}`: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// Field path, e.g. `devices[1].rgb.fx` (`.` for the document itself).
        field: String,
        /// What was wrong and what was expected (with line and column).
        message: String,
    },
    /// A value parsed but is not acceptable (duplicate id, focal length ≤ 0, …).
    #[error("{}: field `{field}`: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Field path, e.g. `devices[1].id`.
        field: String,
        /// What was wrong and what was expected.
        message: String,
    },
}

impl SiteError {
    /// The field path the error is about.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::Read { .. } => None,
            Self::Parse { field, .. } | Self::Invalid { field, .. } => Some(field),
        }
    }
}

/// Deserializes TOML text, reporting errors with the field path.
pub(crate) fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    path: &Path,
) -> Result<T, SiteError> {
    let parse_error = |field: String, e: &toml::de::Error| SiteError::Parse {
        path: path.to_path_buf(),
        field,
        message: e.to_string().trim_end().replace('\n', "\n  "),
    };
    let deserializer = toml::Deserializer::parse(text).map_err(|e| parse_error(".".into(), &e))?;
    serde_path_to_error::deserialize(deserializer).map_err(|e| {
        let field = e.path().to_string();
        parse_error(field, e.inner())
    })
}

/// The whole site file, with devices resolved (keys parsed, calibration files read).
#[derive(Debug, Clone)]
pub struct SiteConfig {
    /// Identity and origin.
    pub site: SiteInfo,
    /// Host settings (`[host]`).
    pub host: zones::HostSettings,
    /// Camera boxes (`[[devices]]`).
    pub devices: Vec<DeviceConfig>,
    /// Zones (`[[zones]]`).
    pub zones: Vec<zones::Zone>,
    /// CO2 inputs (`[co2]`).
    pub co2: co2::Co2Config,
    /// The ground (`[terrain]`; flat at z = 0 when absent).
    pub terrain: geometry::terrain::Terrain,
    /// The design model inputs (`[design]`), with `ifc` made relative to the working
    /// directory (joined to the site file's folder); `None` when the section is absent.
    pub design: Option<design::DesignConfig>,
    /// Where the host's key file and the device registry are (`[keys]`).
    pub keys: keys::KeysConfig,
    /// The file this was loaded from (for messages), or the name given to `from_str`.
    pub source: PathBuf,
}

/// The file as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSite {
    site: SiteInfo,
    #[serde(default)]
    host: zones::HostSettings,
    #[serde(default)]
    devices: Vec<devices::RawDevice>,
    #[serde(default)]
    zones: Vec<zones::Zone>,
    #[serde(default)]
    co2: co2::Co2Config,
    #[serde(default)]
    terrain: terrain::TerrainSpec,
    #[serde(default)]
    design: Option<design::DesignConfig>,
    #[serde(default)]
    keys: keys::RawKeys,
}

/// Identity and geodetic origin of the site frame (ENU, metres, z up).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteInfo {
    /// Globally unique site id, part of every record's idempotent key.
    pub id: String,
    /// Human name.
    #[serde(default)]
    pub name: String,
    /// WGS84 latitude of the site origin, degrees.
    pub origin_lat_deg: f64,
    /// WGS84 longitude of the site origin, degrees.
    pub origin_lon_deg: f64,
    /// Ellipsoidal altitude of the site origin, metres.
    #[serde(default)]
    pub origin_alt_m: f64,
}

impl SiteConfig {
    /// Reads and validates a site file; calibration files are relative to its folder.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, SiteError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| SiteError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_str_in(&text, path, path.parent().unwrap_or(Path::new(".")))
    }

    /// Parses site TOML; `path_for_messages` names it in errors and its folder anchors
    /// relative calibration files.
    #[allow(clippy::should_implement_trait)]
    pub fn from_str(text: &str, path_for_messages: impl AsRef<Path>) -> Result<Self, SiteError> {
        let path = path_for_messages.as_ref();
        Self::from_str_in(text, path, path.parent().unwrap_or(Path::new(".")))
    }

    /// Like [`SiteConfig::from_str`] with an explicit folder for calibration files.
    pub fn from_str_in(
        text: &str,
        path_for_messages: &Path,
        base_dir: &Path,
    ) -> Result<Self, SiteError> {
        let file = path_for_messages;
        let raw: RawSite = parse_toml(text, file)?;
        let invalid = |field: String, message: String| SiteError::Invalid {
            path: file.to_path_buf(),
            field,
            message,
        };
        let mut ids: HashMap<protocol::DeviceId, usize> = HashMap::new();
        let mut names: HashMap<String, usize> = HashMap::new();
        for (i, d) in raw.devices.iter().enumerate() {
            if let Some(first) = ids.insert(d.id(), i) {
                return Err(invalid(
                    format!("devices[{i}].id"),
                    format!(
                        "duplicate device id {} (also devices[{first}]); expected unique ids",
                        d.id()
                    ),
                ));
            }
            if let Some(first) = names.insert(d.name().to_string(), i) {
                return Err(invalid(
                    format!("devices[{i}].name"),
                    format!(
                        "duplicate device name {:?} (also devices[{first}]); expected unique names",
                        d.name()
                    ),
                ));
            }
        }
        if !(-90.0..=90.0).contains(&raw.site.origin_lat_deg) {
            return Err(invalid(
                "site.origin_lat_deg".into(),
                "expected a latitude in [-90, 90] degrees".into(),
            ));
        }
        if !(-180.0..=180.0).contains(&raw.site.origin_lon_deg) {
            return Err(invalid(
                "site.origin_lon_deg".into(),
                "expected a longitude in [-180, 180] degrees".into(),
            ));
        }
        let devices = raw
            .devices
            .into_iter()
            .enumerate()
            .map(|(i, d)| d.resolve(&format!("devices[{i}]"), base_dir, file))
            .collect::<Result<Vec<_>, _>>()?;
        let terrain = raw.terrain.resolve(file)?;
        let design = raw
            .design
            .map(|d| resolve_design(d, base_dir, file))
            .transpose()?;
        Ok(Self {
            site: raw.site,
            host: raw.host,
            devices,
            zones: raw.zones,
            co2: raw.co2,
            terrain,
            design,
            keys: raw.keys.resolve(base_dir),
            source: file.to_path_buf(),
        })
    }

    /// The device with `id`.
    pub fn device(&self, id: protocol::DeviceId) -> Option<&DeviceConfig> {
        self.devices.iter().find(|d| d.id == id)
    }

    /// The device named `name`.
    pub fn device_by_name(&self, name: &str) -> Option<&DeviceConfig> {
        self.devices.iter().find(|d| d.name == name)
    }
}

/// Makes `[design] ifc` relative to the site file's folder. Whether the file exists is
/// checked where the model is read (the host), not here: an edge box loads the same site
/// file and must start without a copy of a model that may be hundreds of MB.
fn resolve_design(
    mut d: design::DesignConfig,
    base_dir: &Path,
    file: &Path,
) -> Result<design::DesignConfig, SiteError> {
    if let Some(ifc) = &d.ifc {
        let path = base_dir.join(ifc);
        // Absolute, so that `design::Model::load` gives the same file whatever folder it is
        // handed (joining an absolute path keeps it).
        d.ifc = Some(std::path::absolute(&path).unwrap_or(path));
    }
    if d.model_to_site.is_none()
        && d.crs_origin.is_none()
        && d.ifc.is_none()
        && d.elements.is_empty()
    {
        return Err(SiteError::Invalid {
            path: file.to_path_buf(),
            field: "design".into(),
            message: "empty [design] section; expected `ifc` or `[[design.elements]]`".into(),
        });
    }
    Ok(d)
}

impl std::str::FromStr for SiteConfig {
    type Err = SiteError;

    /// Parses with `site.toml` as the name in messages and the working directory as base.
    fn from_str(text: &str) -> Result<Self, SiteError> {
        Self::from_str_in(text, Path::new("site.toml"), Path::new("."))
    }
}

/// The part of the site one box needs — `[site]` and its own `[[devices]]` entry, with any
/// `calibration_file` written inline — and nothing else: no other box, no host settings, no
/// zones, no key paths. What `host keys enrol` writes and `edge run` reads.
pub fn box_part(site: &SiteConfig, device: protocol::DeviceId) -> Result<String, SiteError> {
    let file = &site.source;
    let text = std::fs::read_to_string(file).map_err(|source| SiteError::Read {
        path: file.clone(),
        source,
    })?;
    let invalid = |field: &str, message: String| SiteError::Invalid {
        path: file.clone(),
        field: field.into(),
        message,
    };
    let table: toml::Table = parse_toml(&text, file)?;
    let resolved = site
        .device(device)
        .ok_or_else(|| invalid("devices", format!("no device {device}")))?;
    let mut entry = table
        .get("devices")
        .and_then(|d| d.as_array())
        .and_then(|a| {
            a.iter()
                .find(|d| d.get("id").and_then(|v| v.as_integer()) == Some(i64::from(device)))
        })
        .and_then(|d| d.as_table())
        .cloned()
        .ok_or_else(|| invalid("devices", format!("no device {device}")))?;
    for (name, cam) in [("rgb", &resolved.rgb), ("ir", &resolved.ir)] {
        let Some(t) = entry.get_mut(name).and_then(|c| c.as_table_mut()) else {
            continue;
        };
        if t.remove("calibration_file").is_some() {
            let c = &cam.camera;
            let d = c.dist.to_array();
            t.insert("width".into(), i64::from(c.width).into());
            t.insert("height".into(), i64::from(c.height).into());
            for (k, v) in [
                ("fx", c.k.fx),
                ("fy", c.k.fy),
                ("cx", c.k.cx),
                ("cy", c.k.cy),
                ("k1", d[0]),
                ("k2", d[1]),
                ("p1", d[2]),
                ("p2", d[3]),
                ("k3", d[4]),
            ] {
                t.insert(k.into(), v.into());
            }
        }
    }
    let mut out = toml::Table::new();
    if let Some(s) = table.get("site") {
        out.insert("site".into(), s.clone());
    }
    out.insert(
        "devices".into(),
        toml::Value::Array(vec![toml::Value::Table(entry)]),
    );
    let body = toml::to_string(&out).map_err(|e| invalid(".", e.to_string()))?;
    Ok(format!(
        "# The part of site {:?} that box {device} needs (written by `host keys enrol`).\n{body}",
        site.site.id
    ))
}

#[cfg(test)]
mod design_section {
    use super::*;

    const BASE: &str = "[site]\nid = \"s\"\norigin_lat_deg = 48.0\norigin_lon_deg = 11.0\n";

    #[test]
    fn ifc_path_is_relative_to_the_site_file() {
        // The design crate's fixture, seen from a site file in design/tests/.
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../design/tests");
        let text = format!(
            "{BASE}[design]\nifc = \"data/substation_ifc4_m.ifc\"\ncrs_origin = {{ easting_m = 500000.0, northing_m = 5400000.0 }}\n[[design.map]]\nitem = \"Concrete C30\"\nquantity = \"volume\"\n"
        );
        let site = SiteConfig::from_str(&text, dir.join("site.toml")).unwrap();
        let d = site.design.unwrap();
        let want = std::path::absolute(dir.join("data/substation_ifc4_m.ifc")).unwrap();
        assert_eq!(d.ifc.as_deref(), Some(want.as_path()));
        // A relative site folder (tests run in site/) gives the same absolute file.
        let rel = SiteConfig::from_str_in(
            &text,
            Path::new("x/site.toml"),
            Path::new("../design/tests"),
        )
        .unwrap();
        assert_eq!(rel.design.unwrap().ifc, Some(want));
        assert_eq!(d.map.len(), 1);
        assert_eq!(d.crs_origin.unwrap().height_m, 0.0);
    }

    #[test]
    fn the_commented_example_has_a_design_section() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("site.example.toml");
        let d = SiteConfig::load(&path).unwrap().design.unwrap();
        assert_eq!(d.elements[0].id, "foundations");
        assert_eq!(d.map[0].quantity, Some(design::QuantityChoice::Volume));
        // The plain element becomes a box of 30 x 20 x 1.5 = 900 m3 in the site frame.
        let model = design::Model::load(&path, &d, path.parent().unwrap()).unwrap();
        let v = model.elements()[0].mesh_volume_m3.unwrap();
        assert!((v - 900.0).abs() < 1e-9, "{v}");
    }

    #[test]
    fn a_missing_ifc_does_not_stop_the_site_loading_but_the_model_names_it() {
        // An edge box loads the site file without the model beside it.
        let text = format!("{BASE}[design]\nifc = \"nope.ifc\"\n");
        let site =
            SiteConfig::from_str_in(&text, Path::new("/tmp/x/site.toml"), Path::new("/tmp/x"))
                .unwrap();
        let d = site.design.unwrap();
        let e = design::Model::load(Path::new("/tmp/x/site.toml"), &d, Path::new("/tmp/x"))
            .unwrap_err();
        assert!(e.to_string().contains("/tmp/x/nope.ifc"), "{e}");
    }
}
