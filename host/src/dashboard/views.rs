//! The JSON views the dashboard page draws: the site outline, one row per camera, and the
//! live snapshot (tracks, alerts, inventory, heat sources and the CO2 report together).

use crate::snapshot::{
    Alert, CameraView, HeatSourceView, HostSnapshot, InventoryItem, LinkState, TrackView,
};
use serde::Serialize;

/// A zone as the plan draws it: its ground outline.
#[derive(Debug, Clone, Serialize)]
pub struct ZoneOutline {
    pub name: String,
    /// `danger`, `yard` or `no_go`.
    pub kind: String,
    /// Ground polygon `[x, y]` in the site frame, metres.
    pub polygon_m: Vec<[f64; 2]>,
}

/// A design element as the plan draws it: the convex hull of its geometry on the ground.
#[derive(Debug, Clone, Serialize)]
pub struct DesignOutline {
    /// GlobalId (or plain element id): the key of `eq32.elements` in `/api/co2`.
    pub id: String,
    pub name: String,
    pub ifc_type: String,
    /// Ground polygon `[x, y]` in the site frame, metres (counter-clockwise).
    pub outline_m: Vec<[f64; 2]>,
}

/// The site: identity, geodetic origin, zones and design elements (`GET /api/site`).
#[derive(Debug, Clone, Serialize)]
pub struct SiteView {
    pub id: String,
    pub name: String,
    pub origin_lat_deg: f64,
    pub origin_lon_deg: f64,
    pub origin_alt_m: f64,
    pub zones: Vec<ZoneOutline>,
    /// Design elements with geometry (`[design]`), empty without a model.
    pub design: Vec<DesignOutline>,
    /// Why the design model could not be read, if it could not (the plan then has none).
    pub design_error: Option<String>,
}

/// Convex hull of points (Andrew's monotone chain), counter-clockwise, no repeated end.
fn convex_hull(mut pts: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(pts.len() + 1);
    for pass in 0..2 {
        let start = hull.len();
        let it: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in it {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// The plan outlines of the site's design model, or why it could not be read.
fn design_outlines(site: &site::SiteConfig) -> (Vec<DesignOutline>, Option<String>) {
    match crate::design_cmd::load_model(site) {
        Ok(None) => (Vec::new(), None),
        Ok(Some(model)) => {
            let outlines = model
                .elements()
                .iter()
                .filter(|e| !e.mesh.positions.is_empty())
                .map(|e| DesignOutline {
                    id: e.global_id.clone(),
                    name: e.name.clone(),
                    ifc_type: e.ifc_type.clone(),
                    outline_m: convex_hull(e.mesh.positions.iter().map(|p| [p[0], p[1]]).collect()),
                })
                .collect();
            (outlines, None)
        }
        Err(e) => {
            tracing::warn!(error = %format!("{e:#}"), "the dashboard's plan has no design elements");
            (Vec::new(), Some(format!("{e:#}")))
        }
    }
}

impl SiteView {
    /// The view of a site file.
    pub fn from_site(site: &site::SiteConfig) -> Self {
        let (design, design_error) = design_outlines(site);
        let zones = site
            .zones
            .iter()
            .map(|z| ZoneOutline {
                name: z.name.clone(),
                kind: match z.kind {
                    site::zones::ZoneKind::Danger => "danger",
                    site::zones::ZoneKind::Yard => "yard",
                    site::zones::ZoneKind::NoGo => "no_go",
                }
                .to_string(),
                polygon_m: match &z.shape {
                    site::zones::ZoneShape::Box { min_m, max_m } => vec![
                        [min_m[0], min_m[1]],
                        [max_m[0], min_m[1]],
                        [max_m[0], max_m[1]],
                        [min_m[0], max_m[1]],
                    ],
                    site::zones::ZoneShape::Prism { polygon_m, .. } => polygon_m.clone(),
                },
            })
            .collect();
        Self {
            id: site.site.id.clone(),
            name: site.site.name.clone(),
            origin_lat_deg: site.site.origin_lat_deg,
            origin_lon_deg: site.site.origin_lon_deg,
            origin_alt_m: site.site.origin_alt_m,
            zones,
            design,
            design_error,
        }
    }
}

/// One camera of one box (`GET /api/cameras`).
#[derive(Debug, Clone, Serialize)]
pub struct CameraRow {
    pub device: u16,
    pub name: String,
    /// `rgb` or `ir`.
    pub camera: String,
    /// Camera position in the site frame (None for a moving unit or before its Hello).
    pub position_m: Option<[f64; 3]>,
    /// Bearing of the optical axis, degrees clockwise from north.
    pub heading_deg: Option<f64>,
    pub hfov_deg: f64,
    /// How far the plan draws the field of view, metres.
    pub range_m: f64,
    /// `tcp …` or `serial …`.
    pub transport: String,
    /// `never`, `connected`, `silent` or `disconnected`.
    pub link_state: LinkState,
    /// `running`, `stalled`, `failed`, `absent`, or `offline` when the box's link is down,
    /// `never` when the box never connected. Anything but `running` is shown as dead.
    pub state: String,
    pub fps: f64,
    pub dropped: u64,
    /// Host time of the box's last message, UTC µs.
    pub last_seen_us: Option<u64>,
}

/// How far the plan draws a field of view.
const FOV_RANGE_M: f64 = 25.0;

/// The cameras of a box as the site file places them (for a box that never said Hello).
fn configured_cameras(site: &site::SiteConfig, device: u16) -> Vec<CameraView> {
    let Some(d) = site.device(device) else {
        return Vec::new();
    };
    let view = |kind: &str, cam: geometry::Camera, pose: Option<geometry::Iso3>| {
        let heading_deg = pose.map(|p| geometry::transform::ypr_deg_from_site_from_camera(&p).0);
        CameraView {
            kind: kind.into(),
            width: cam.width,
            height: cam.height,
            position_m: pose.map(|p| p.translation.vector.into()),
            heading_deg,
            hfov_deg: 2.0
                * (f64::from(cam.width) / (2.0 * cam.k.fx))
                    .atan()
                    .to_degrees(),
        }
    };
    vec![
        view("rgb", d.rgb_camera(), d.site_from_rgb()),
        view("ir", d.ir_camera(), d.site_from_ir()),
    ]
}

/// One row per camera of every configured or seen box.
pub fn camera_rows(snap: &HostSnapshot, site: &site::SiteConfig) -> Vec<CameraRow> {
    let mut rows = Vec::new();
    for d in &snap.devices {
        let cameras = if d.cameras.is_empty() {
            configured_cameras(site, d.device)
        } else {
            d.cameras.clone()
        };
        for cam in &cameras {
            let source = d.sources.iter().find(|s| s.camera == cam.kind);
            let state = match d.link {
                LinkState::Never => "never".to_string(),
                LinkState::Disconnected | LinkState::Silent => "offline".to_string(),
                LinkState::Connected => source
                    .map(|s| s.state.clone())
                    .unwrap_or_else(|| "unknown".into()),
            };
            rows.push(CameraRow {
                device: d.device,
                name: d.name.clone(),
                camera: cam.kind.clone(),
                position_m: cam.position_m,
                heading_deg: cam.heading_deg,
                hfov_deg: cam.hfov_deg,
                range_m: FOV_RANGE_M,
                transport: d.transport.clone(),
                link_state: d.link,
                state,
                fps: source.map(|s| s.fps).unwrap_or(0.0),
                dropped: source.map(|s| s.frames_dropped).unwrap_or(0),
                last_seen_us: d.last_seen_us,
            });
        }
    }
    rows
}

/// Tracks the dashboard and `/api/tracks` show: the confirmed ones.
pub fn confirmed_tracks(snap: &HostSnapshot) -> Vec<TrackView> {
    snap.tracks
        .iter()
        .filter(|t| t.confirmed)
        .cloned()
        .collect()
}

/// Delivery state of one box: what waits on the box, what the host holds, what was lost
/// on the box and why (the dashboard's "Delivery" table).
#[derive(Debug, Clone, Serialize)]
pub struct DeliveryRow {
    pub device: u16,
    pub name: String,
    /// Reports waiting on the box for an ack (from Health).
    pub buffered: u32,
    /// The host's durable ack point.
    pub acked_seq: Option<u64>,
    /// Reports the host holds above a gap, waiting for the box to resend.
    pub awaiting_gap: usize,
    /// Reports the box dropped: its store full (capacity or disk).
    pub lost_store_full: u64,
    pub lost_disk_full: u64,
    /// Corrupt records the box skipped when it opened its store.
    pub corrupt_records: u64,
    /// Failed store writes on the box (retried).
    pub storage_errors: u64,
}

/// The delivery rows of every box the host knows.
pub fn delivery_rows(snap: &HostSnapshot) -> Vec<DeliveryRow> {
    snap.devices
        .iter()
        .map(|d| DeliveryRow {
            device: d.device,
            name: d.name.clone(),
            buffered: d.buffer_len,
            acked_seq: d.last_acked_seq,
            awaiting_gap: d.reports_awaiting_gap,
            lost_store_full: d.buffer_overflowed,
            lost_disk_full: d.buffer_disk_full_dropped,
            corrupt_records: d.buffer_corrupt_records,
            storage_errors: d.buffer_storage_errors,
        })
        .collect()
}

/// Everything the page redraws on each live update (`GET /api/snapshot`, SSE `snapshot`).
#[derive(Debug, Clone, Serialize)]
pub struct DashboardSnapshot {
    /// Host clock, UTC µs.
    pub now_us: u64,
    /// Extent of the plan: cameras and zones, `[x, y]` metres.
    pub bounds_min_m: [f64; 2],
    pub bounds_max_m: [f64; 2],
    pub cameras: Vec<CameraRow>,
    pub delivery: Vec<DeliveryRow>,
    pub tracks: Vec<TrackView>,
    pub alerts: Vec<Alert>,
    pub inventory: Vec<InventoryItem>,
    pub heat_sources: Vec<HeatSourceView>,
    /// The CO2 report, or null with `co2_error` saying why.
    pub co2: Option<co2::Report>,
    pub co2_error: Option<String>,
}

impl DashboardSnapshot {
    /// Assembles the live view.
    pub fn build(
        snap: &HostSnapshot,
        site_config: &site::SiteConfig,
        site: &SiteView,
        co2: Result<co2::Report, String>,
    ) -> Self {
        let cameras = camera_rows(snap, site_config);
        let mut points: Vec<[f64; 2]> = cameras
            .iter()
            .filter_map(|c| c.position_m.map(|p| [p[0], p[1]]))
            .collect();
        points.extend(site.zones.iter().flat_map(|z| z.polygon_m.iter().copied()));
        points.extend(site.design.iter().flat_map(|d| d.outline_m.iter().copied()));
        points.extend(
            snap.tracks
                .iter()
                .map(|t| [t.position_m[0], t.position_m[1]]),
        );
        let (mut min, mut max) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in &points {
            for i in 0..2 {
                min[i] = min[i].min(p[i]);
                max[i] = max[i].max(p[i]);
            }
        }
        if points.is_empty() {
            (min, max) = ([-10.0, -10.0], [10.0, 10.0]);
        }
        let (co2, co2_error) = match co2 {
            Ok(r) => (Some(r), None),
            Err(e) => (None, Some(e)),
        };
        Self {
            now_us: snap.time_us,
            bounds_min_m: min,
            bounds_max_m: max,
            cameras,
            delivery: delivery_rows(snap),
            tracks: confirmed_tracks(snap),
            alerts: snap.alerts.clone(),
            inventory: snap.inventory.clone(),
            heat_sources: snap.heat_sources.clone(),
            co2,
            co2_error,
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_hull_of_a_box_and_its_inner_points_is_the_box() {
        let pts = vec![
            [0.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [0.0, 1.0],
            [1.0, 0.5],
            [2.0, 0.5],
        ];
        let h = super::convex_hull(pts);
        assert_eq!(h, vec![[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]]);
    }
}
