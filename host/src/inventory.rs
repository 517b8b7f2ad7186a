//! Static equipment inventory: fixes per object collected over time, a robust position per
//! object by S2 Algorithm 3.1 (altitude bounds, then an iterative z-score filter, Eq. 3.3),
//! export as CSV in the site frame and as GeoJSON in WGS84.

use crate::snapshot::InventoryItem;
use nalgebra::Vector3;

/// Fixes kept per object (oldest dropped first).
const MAX_FIXES: usize = 512;

/// One object being inventoried.
#[derive(Debug, Clone)]
struct Entry {
    id: u64,
    class: String,
    fixes: Vec<Vector3<f64>>,
    heights: Vec<f64>,
    fixes_total: u32,
    robust: Vector3<f64>,
    kept: u32,
    spread_m: f64,
    first_seen_us: u64,
    last_seen_us: u64,
}

/// Errors of the inventory exports.
#[derive(Debug, thiserror::Error)]
pub enum InventoryError {
    /// Writing the export failed.
    #[error("writing the inventory export: {source}")]
    Write {
        #[source]
        source: std::io::Error,
    },
}

/// The inventory.
#[derive(Debug, Clone)]
pub struct Inventory {
    entries: Vec<Entry>,
    next_id: u64,
    /// Fixes closer than this to an object's robust position belong to it, metres.
    pub merge_radius_m: f64,
    pub z_bounds_m: [f64; 2],
    pub z_score: f64,
    /// WGS84 origin of the site frame: lat, lon (degrees), altitude (m).
    pub origin: [f64; 3],
}

/// Robust mean of points by S2 Algorithm 3.1: drop points outside the altitude bounds, then
/// repeatedly drop points whose distance to the mean has a z-score above `z_max` (Eq. 3.3)
/// until none is dropped. Returns (mean, kept count, horizontal spread).
pub fn robust_position(
    points: &[Vector3<f64>],
    z_bounds_m: [f64; 2],
    z_max: f64,
) -> Option<(Vector3<f64>, usize, f64)> {
    let mut kept: Vec<Vector3<f64>> = points
        .iter()
        .copied()
        .filter(|p| p.z >= z_bounds_m[0] && p.z <= z_bounds_m[1])
        .collect();
    loop {
        if kept.is_empty() {
            return None;
        }
        let mean = kept.iter().sum::<Vector3<f64>>() / kept.len() as f64;
        let dists: Vec<f64> = kept.iter().map(|p| (p - mean).norm()).collect();
        let mu = dists.iter().sum::<f64>() / dists.len() as f64;
        let sd = (dists.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / dists.len() as f64).sqrt();
        let before = kept.len();
        if sd > 1e-9 && kept.len() > 3 {
            let mut i = 0;
            kept.retain(|_| {
                let z = (dists[i] - mu) / sd;
                i += 1;
                z <= z_max
            });
        }
        if kept.len() == before || kept.is_empty() {
            let mean = if kept.is_empty() {
                mean
            } else {
                kept.iter().sum::<Vector3<f64>>() / kept.len() as f64
            };
            let spread = (kept
                .iter()
                .map(|p| (p.xy() - mean.xy()).norm_squared())
                .sum::<f64>()
                / kept.len().max(1) as f64)
                .sqrt();
            return Some((mean, kept.len(), spread));
        }
    }
}

/// WGS84 geodetic (lat°, lon°, alt m) of an ENU point relative to a geodetic origin
/// (lat°, lon°, alt m), through the one geodesy of `geometry::geo`.
pub fn wgs84_from_enu(origin: [f64; 3], enu_m: [f64; 3]) -> [f64; 3] {
    let frame = geometry::geo::EnuFrame::new(geometry::geo::Wgs84 {
        lat_deg: origin[0],
        lon_deg: origin[1],
        alt_m: origin[2],
    });
    let p = frame.wgs84_from_enu(&Vector3::from(enu_m));
    [p.lat_deg, p.lon_deg, p.alt_m]
}

impl Inventory {
    /// An empty inventory for a site with the given WGS84 origin.
    pub fn new(origin: [f64; 3], z_bounds_m: [f64; 2], z_score: f64) -> Self {
        Self {
            entries: Vec::new(),
            next_id: 1,
            merge_radius_m: 2.0,
            z_bounds_m,
            z_score,
            origin,
        }
    }

    /// Adds one fix of an equipment object; returns the object id.
    pub fn add_fix(
        &mut self,
        time_us: u64,
        class: &str,
        point_m: Vector3<f64>,
        height_m: Option<f64>,
    ) -> u64 {
        let best = self
            .entries
            .iter()
            .filter(|e| e.class == class)
            .map(|e| ((e.robust.xy() - point_m.xy()).norm(), e.id))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let radius = self.merge_radius_m;
        let index = match best {
            Some((d, id)) if d <= radius => id,
            _ => {
                let id = self.next_id;
                self.next_id += 1;
                self.entries.push(Entry {
                    id,
                    class: class.into(),
                    fixes: Vec::new(),
                    heights: Vec::new(),
                    fixes_total: 0,
                    robust: point_m,
                    kept: 0,
                    spread_m: 0.0,
                    first_seen_us: time_us,
                    last_seen_us: time_us,
                });
                id
            }
        };
        let Some(entry) = self.entries.iter_mut().find(|e| e.id == index) else {
            return index;
        };
        if entry.fixes.len() >= MAX_FIXES {
            entry.fixes.remove(0);
        }
        entry.fixes.push(point_m);
        if let Some(h) = height_m {
            if entry.heights.len() >= MAX_FIXES {
                entry.heights.remove(0);
            }
            entry.heights.push(h);
        }
        entry.fixes_total += 1;
        entry.last_seen_us = time_us;
        if let Some((p, kept, spread)) =
            robust_position(&entry.fixes, self.z_bounds_m, self.z_score)
        {
            entry.robust = p;
            entry.kept = kept as u32;
            entry.spread_m = spread;
        }
        entry.id
    }

    /// The items.
    pub fn items(&self) -> Vec<InventoryItem> {
        self.entries
            .iter()
            .map(|e| {
                let [lat, lon, alt] =
                    wgs84_from_enu(self.origin, [e.robust.x, e.robust.y, e.robust.z]);
                let height_m = (!e.heights.is_empty()).then(|| {
                    let mut h = e.heights.clone();
                    h.sort_by(f64::total_cmp);
                    h[h.len() / 2]
                });
                InventoryItem {
                    id: e.id,
                    class: e.class.clone(),
                    position_m: [e.robust.x, e.robust.y, e.robust.z],
                    height_m,
                    fixes_kept: e.kept,
                    fixes_total: e.fixes_total,
                    spread_m: e.spread_m,
                    lat_deg: lat,
                    lon_deg: lon,
                    alt_m: alt,
                    first_seen_us: e.first_seen_us,
                    last_seen_us: e.last_seen_us,
                }
            })
            .collect()
    }
}

/// CSV of the inventory in the site frame (header line, one row per item).
pub fn csv_from_items(items: &[InventoryItem]) -> String {
    let mut s = String::from(
        "id,class,x_m,y_m,z_m,height_m,fixes_kept,fixes_total,spread_m,lat_deg,lon_deg,alt_m\n",
    );
    for i in items {
        let class = i.class.replace(['"', ',', '\n'], "_");
        s.push_str(&format!(
            "{},{},{:.3},{:.3},{:.3},{},{},{},{:.3},{:.8},{:.8},{:.3}\n",
            i.id,
            class,
            i.position_m[0],
            i.position_m[1],
            i.position_m[2],
            i.height_m.map(|h| format!("{h:.3}")).unwrap_or_default(),
            i.fixes_kept,
            i.fixes_total,
            i.spread_m,
            i.lat_deg,
            i.lon_deg,
            i.alt_m
        ));
    }
    s
}

/// GeoJSON FeatureCollection (RFC 7946: WGS84, `[lon, lat, alt]`) of the inventory.
pub fn geojson_from_items(site_id: &str, items: &[InventoryItem]) -> serde_json::Value {
    let features: Vec<serde_json::Value> = items
        .iter()
        .map(|i| {
            serde_json::json!({
                "type": "Feature",
                "id": i.id,
                "geometry": { "type": "Point", "coordinates": [i.lon_deg, i.lat_deg, i.alt_m] },
                "properties": {
                    "site": site_id,
                    "class": i.class,
                    "x_m": i.position_m[0], "y_m": i.position_m[1], "z_m": i.position_m[2],
                    "height_m": i.height_m,
                    "fixes_kept": i.fixes_kept, "fixes_total": i.fixes_total,
                    "spread_m": i.spread_m,
                }
            })
        })
        .collect();
    serde_json::json!({ "type": "FeatureCollection", "features": features })
}

/// Writes both exports next to each other (`<stem>.csv`, `<stem>.geojson`).
pub fn write_exports(
    site_id: &str,
    items: &[InventoryItem],
    stem: &std::path::Path,
) -> Result<(), InventoryError> {
    std::fs::write(stem.with_extension("csv"), csv_from_items(items))
        .map_err(|source| InventoryError::Write { source })?;
    std::fs::write(
        stem.with_extension("geojson"),
        geojson_from_items(site_id, items).to_string(),
    )
    .map_err(|source| InventoryError::Write { source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn z_score_filter_drops_outliers_and_altitude_bounds_apply() {
        let mut pts: Vec<Vector3<f64>> = (0..40)
            .map(|i| Vector3::new(10.0 + 0.01 * (i % 5) as f64, 5.0, 1.0))
            .collect();
        pts.push(Vector3::new(14.0, 5.0, 1.0));
        pts.push(Vector3::new(10.0, 5.0, 90.0));
        let (p, kept, _) = robust_position(&pts, [-1.0, 30.0], 2.0).unwrap();
        assert_eq!(kept, 40);
        assert!((p - Vector3::new(10.02, 5.0, 1.0)).norm() < 1e-9);
    }

    #[test]
    fn enu_origin_maps_to_origin_and_east_is_east() {
        let o = [47.0, 8.0, 400.0];
        let g = wgs84_from_enu(o, [0.0, 0.0, 0.0]);
        assert!(
            (g[0] - 47.0).abs() < 1e-9 && (g[1] - 8.0).abs() < 1e-9 && (g[2] - 400.0).abs() < 1e-4
        );
        let e = wgs84_from_enu(o, [100.0, 0.0, 0.0]);
        // 100 m east at 47° N is 100 / ((N + h) cos φ) radians of longitude (N: prime vertical radius, h: altitude).
        let phi = 47f64.to_radians();
        let n_m = 6_378_137.0 / (1.0 - 0.006_694_38 * phi.sin().powi(2)).sqrt();
        assert!(
            (e[1] - 8.0 - (100.0 / ((n_m + 400.0) * phi.cos())).to_degrees()).abs() < 1e-8,
            "{e:?}"
        );
        assert!((e[0] - 47.0).abs() < 1e-8 && (e[2] - 400.0).abs() < 1e-3);
        let n = wgs84_from_enu(o, [0.0, 100.0, 0.0]);
        assert!((n[0] - 47.0 - 100.0 / 111_200.0).abs() < 2e-5);
    }

    #[test]
    fn fixes_merge_into_one_item_per_object() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        let a = inv.add_fix(1, "transformer", Vector3::new(5.0, 5.0, 1.0), Some(3.0));
        let b = inv.add_fix(2, "transformer", Vector3::new(5.3, 5.1, 1.0), None);
        let c = inv.add_fix(3, "transformer", Vector3::new(15.0, 5.0, 1.0), None);
        assert_eq!(a, b);
        assert_ne!(a, c);
        let items = inv.items();
        assert_eq!(items.len(), 2);
        let gj = geojson_from_items("s", &items);
        assert_eq!(gj["features"].as_array().unwrap().len(), 2);
        assert!(csv_from_items(&items).lines().count() == 3);
    }
}
