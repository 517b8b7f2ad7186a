//! Host settings and zones: 3D volumes in the site frame (danger zones, yards, no-go areas).
//!
//! Both sections are optional in `site.toml`: every host setting has a documented default,
//! and a site without `[[zones]]` simply raises no zone events.

use serde::Deserialize;
use std::path::PathBuf;

/// Settings of the host service (`[host]`). Every field defaults (see [`HostSettings::default`]).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HostSettings {
    /// Reports of different boxes whose (aligned) capture times differ by at most this much
    /// are fused together, milliseconds. Default 40 ms (one frame at 25 fps).
    pub match_window_ms: u64,
    /// Site classes that are people (ground fix from the box bottom, danger-zone alerts).
    pub worker_classes: Vec<String>,
    /// Site classes that are machines (ground fix, operating state, CO2 machine time).
    pub machine_classes: Vec<String>,
    /// Site classes that are static equipment (inventory, S2 Algorithm 3.1).
    pub equipment_classes: Vec<String>,
    /// Track is confirmed after this many associated updates. Default 3.
    pub confirm_hits: u32,
    /// Online refinement of the masts' surveyed rotations from what several cameras see at
    /// once (`host/HOST.md` "Surveyed poses, refined online"): `full` (default), `bearing`
    /// (yaw and roll from the boxes' horizontal centres only, pitch stays the survey's) or
    /// `off`.
    pub refine_extrinsics: RefineExtrinsics,
    /// An established track is dropped when not updated for this long, seconds: it coasts
    /// through occlusions (a worker behind a truck) so the object keeps its id. Default 5 s.
    pub track_timeout_s: f64,
    /// A track not updated for this long is reported `lost` (kept, not claimed as seen),
    /// seconds. Default 1 s.
    pub track_lost_after_s: f64,
    /// Mahalanobis gate (squared, 3 dof) for track–measurement association. Default 16.
    pub gate_chi2: f64,
    /// Intersection angles below this are rejected for triangulation (S2 §4.4), degrees.
    /// Default 2°.
    pub min_intersection_angle_deg: f64,
    /// Two rays of different cameras farther apart than this are never the same object,
    /// metres. Default 0.6 m.
    pub max_ray_distance_m: f64,
    /// Heat sources hotter than this raise an over-temperature alert, °C. Default 80 °C.
    pub over_temperature_c: f64,
    /// Heat sources closer than this are the same source, metres. Default 1 m.
    pub heat_merge_radius_m: f64,
    /// A machine moving faster than this is operating, m/s. Default 0.3 m/s.
    pub machine_moving_m_per_s: f64,
    /// A heat spot within this horizontal distance of a machine makes its engine hot, metres.
    /// Default 3 m.
    pub engine_heat_radius_m: f64,
    /// Track positions are written to SQLite at most once per this period, seconds. Default 1 s.
    pub history_period_s: f64,
    /// A dwell event is raised each time a track has stayed this long in a zone, seconds.
    /// Default 60 s.
    pub dwell_event_s: f64,
    /// A clock offset step larger than this is reported as a clock jump, milliseconds.
    /// Default 200 ms.
    pub clock_jump_ms: f64,
    /// A connected device without any message for this long is reported silent, seconds.
    /// Default 5 s.
    pub silent_after_s: f64,
    /// Capacity of the bounded queue from all connections into fusion; when it is full the
    /// connections wait (backpressure onto the links), nothing is dropped. Default 4096 reports.
    pub fusion_queue: usize,
    /// A session that has received nothing authentic for this long is ended (a dead box or a
    /// half-open connection; boxes send Health every second). Default 5 s.
    pub link_timeout_s: f64,
    /// Reports are kept in the host's delivery journal this long after receipt, hours.
    /// Default 168 (7 days).
    pub journal_retention_h: f64,
    /// Inventory altitude bounds in the site frame (S2 §3.8), metres. Default [-1, 30].
    pub inventory_z_bounds_m: [f64; 2],
    /// Inventory z-score threshold (S2 Eq. 3.3). Default 2.0.
    pub inventory_z_score: f64,
    /// An inventory item no camera has fixed for this long, while the cameras kept fixing the
    /// rest of its class, is marked removed (a later fix brings it back), seconds. Default
    /// 86 400 (a day).
    pub inventory_removed_after_s: f64,
    /// How the dashboard and API are served off loopback (`[host.dashboard]`).
    pub dashboard: DashboardSettings,
    /// How long the host keeps what identifies where people were (`[host.retention]`).
    pub retention: RetentionSettings,
}

/// TLS and credentials of the dashboard/API (`[host.dashboard]`). A loopback bind needs none
/// of them; a bind beyond loopback is refused unless `tls_cert`, `tls_key` and `tokens_file`
/// are all set. Relative paths are joined to the site file's folder by the host.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DashboardSettings {
    /// Certificate chain (PEM), leaf first. Default none.
    pub tls_cert: Option<PathBuf>,
    /// Private key of the certificate (PEM: PKCS#8, PKCS#1 or SEC1). Default none.
    pub tls_key: Option<PathBuf>,
    /// Access tokens (one per line: id, role, name, argon2id hash), written by
    /// `host tokens add`. Default none.
    pub tokens_file: Option<PathBuf>,
    /// A browser session (cookie after `/login`) ends this long after login, hours.
    /// Default 12 h (one shift).
    pub session_ttl_h: f64,
    /// Failed logins/tokens from one source address allowed per minute before it is refused
    /// with 429 for the rest of the minute. Default 10.
    pub max_failed_auth_per_min: u32,
}

impl Default for DashboardSettings {
    fn default() -> Self {
        Self {
            tls_cert: None,
            tls_key: None,
            tokens_file: None,
            session_ttl_h: 12.0,
            max_failed_auth_per_min: 10,
        }
    }
}

/// Retention limits of the host's own records (`[host.retention]`); the delivery journal's is
/// `journal_retention_h`. A periodic task deletes what is older, by the row's time or the
/// recording file's end time.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetentionSettings {
    /// Track history rows (positions of workers and machines) are kept this long, hours.
    /// Default 168 (7 days).
    pub track_history_h: f64,
    /// Alert rows are kept this long, hours. Default 720 (30 days: incident reviews).
    pub alerts_h: f64,
    /// MCAP recordings under `host run --record-dir` are kept this long after their end,
    /// hours. Default 72 (3 days).
    pub recordings_h: f64,
    /// A new recording file is started this often under `--record-dir`, minutes (so old
    /// hours can be deleted while the host runs). Default 60.
    pub record_rotate_min: f64,
    /// Retention runs this often, minutes (and once at start). Default 10.
    pub check_period_min: f64,
}

impl Default for RetentionSettings {
    fn default() -> Self {
        Self {
            track_history_h: 168.0,
            alerts_h: 720.0,
            recordings_h: 72.0,
            record_rotate_min: 60.0,
            check_period_min: 10.0,
        }
    }
}

/// What the host refines of the surveyed camera poses (`[host] refine_extrinsics`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefineExtrinsics {
    /// Nothing: the site file's poses as they are.
    Off,
    /// Yaw and roll from horizontal box centres; pitch stays the survey's (for a detector
    /// whose vertical box centre has an offset every camera shares).
    Bearing,
    /// All three axes of each mast's rotation.
    Full,
}

impl Default for HostSettings {
    fn default() -> Self {
        let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        Self {
            match_window_ms: 40,
            worker_classes: names(&["worker", "person"]),
            machine_classes: names(&[
                "machine",
                "excavator",
                "truck",
                "crane",
                "loader",
                "dozer",
                "roller",
                "generator",
                "forklift",
            ]),
            equipment_classes: names(&[
                "equipment",
                "transformer",
                "breaker",
                "insulator",
                "disconnector",
                "pole",
                "tower",
                "cabinet",
            ]),
            confirm_hits: 3,
            refine_extrinsics: RefineExtrinsics::Full,
            track_timeout_s: 5.0,
            track_lost_after_s: 1.0,
            gate_chi2: 16.0,
            min_intersection_angle_deg: 2.0,
            max_ray_distance_m: 0.6,
            over_temperature_c: 80.0,
            heat_merge_radius_m: 1.0,
            machine_moving_m_per_s: 0.3,
            engine_heat_radius_m: 3.0,
            history_period_s: 1.0,
            dwell_event_s: 60.0,
            clock_jump_ms: 200.0,
            silent_after_s: 5.0,
            fusion_queue: 4096,
            link_timeout_s: 5.0,
            journal_retention_h: 168.0,
            inventory_z_bounds_m: [-1.0, 30.0],
            inventory_z_score: 2.0,
            inventory_removed_after_s: 86_400.0,
            dashboard: DashboardSettings::default(),
            retention: RetentionSettings::default(),
        }
    }
}

/// What a zone is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ZoneKind {
    /// Around live equipment: a worker entering raises an alert.
    Danger,
    /// A material or machine yard: entry, exit and dwell events only.
    Yard,
    /// Nobody may enter: any track of a listed class raises an alert.
    NoGo,
}

/// The volume of a zone in the site frame (ENU metres, z up).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ZoneShape {
    /// Axis-aligned box between two corners.
    Box {
        /// Minimum corner `[x, y, z]`, metres.
        min_m: [f64; 3],
        /// Maximum corner `[x, y, z]`, metres.
        max_m: [f64; 3],
    },
    /// Vertical prism: a polygon in the ground plane extruded between two heights.
    Prism {
        /// Polygon vertices `[x, y]`, metres, in order (closing edge implied).
        polygon_m: Vec<[f64; 2]>,
        /// Lower height, metres.
        z_min_m: f64,
        /// Upper height, metres.
        z_max_m: f64,
    },
}

impl ZoneShape {
    /// Whether a site-frame point lies inside the volume (boundary counts as inside).
    pub fn contains(&self, point_in_site: [f64; 3]) -> bool {
        let [x, y, z] = point_in_site;
        match self {
            ZoneShape::Box { min_m, max_m } => (0..3).all(|i| {
                point_in_site[i] >= min_m[i].min(max_m[i])
                    && point_in_site[i] <= min_m[i].max(max_m[i])
            }),
            ZoneShape::Prism {
                polygon_m,
                z_min_m,
                z_max_m,
            } => {
                if z < z_min_m.min(*z_max_m) || z > z_min_m.max(*z_max_m) || polygon_m.len() < 3 {
                    return false;
                }
                // Even–odd ray casting along +x.
                let mut inside = false;
                let n = polygon_m.len();
                let mut j = n - 1;
                for i in 0..n {
                    let [xi, yi] = polygon_m[i];
                    let [xj, yj] = polygon_m[j];
                    if (yi > y) != (yj > y) {
                        let x_cross = xi + (y - yi) / (yj - yi) * (xj - xi);
                        if x < x_cross {
                            inside = !inside;
                        }
                    }
                    j = i;
                }
                inside
            }
        }
    }
}

/// A 3D volume in the site frame (`[[zones]]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Zone {
    /// Unique name, shown in events and alerts.
    pub name: String,
    /// What the zone is for.
    pub kind: ZoneKind,
    /// Site classes that produce events here; empty means every class.
    #[serde(default)]
    pub classes: Vec<String>,
    /// The volume.
    pub shape: ZoneShape,
}

impl Zone {
    /// Whether tracks of `class` produce events in this zone.
    pub fn applies_to(&self, class: &str) -> bool {
        self.classes.is_empty() || self.classes.iter().any(|c| c == class)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Deserialize)]
    struct Doc {
        #[serde(default)]
        host: HostSettings,
        zones: Vec<Zone>,
    }

    #[test]
    fn parses_box_and_prism_and_defaults() {
        let doc: Doc = toml::from_str(
            r#"
            [host]
            match_window_ms = 25
            [[zones]]
            name = "transformer T1"
            kind = "danger"
            classes = ["worker"]
            shape = { type = "box", min_m = [0, 0, 0], max_m = [2, 3, 4] }
            [[zones]]
            name = "yard"
            kind = "yard"
            shape = { type = "prism", polygon_m = [[0, 0], [10, 0], [5, 8]], z_min_m = 0, z_max_m = 5 }
            "#,
        )
        .unwrap();
        assert_eq!(doc.host.match_window_ms, 25);
        assert_eq!(doc.host.confirm_hits, HostSettings::default().confirm_hits);
        assert!(doc.zones[0].shape.contains([1.0, 1.0, 1.0]));
        assert!(!doc.zones[0].shape.contains([1.0, 3.5, 1.0]));
        assert!(doc.zones[1].shape.contains([5.0, 2.0, 1.0]));
        assert!(!doc.zones[1].shape.contains([9.0, 6.0, 1.0]));
        assert!(!doc.zones[1].shape.contains([5.0, 2.0, 6.0]));
        assert!(doc.zones[0].applies_to("worker") && !doc.zones[0].applies_to("truck"));
        assert!(doc.zones[1].applies_to("truck"));
    }

    #[test]
    fn parses_dashboard_and_retention_tables() {
        let host: HostSettings = toml::from_str(
            r#"
            [dashboard]
            tls_cert = "tls/cert.pem"
            tls_key = "tls/key.pem"
            tokens_file = "tokens"
            [retention]
            track_history_h = 24
            "#,
        )
        .unwrap();
        let d = &host.dashboard;
        let path = |p: &str| Some(PathBuf::from(p));
        assert_eq!(d.tls_cert, path("tls/cert.pem"));
        assert_eq!(d.tokens_file, path("tokens"));
        assert_eq!(d.session_ttl_h, 12.0);
        assert_eq!(host.retention.track_history_h, 24.0);
        assert_eq!(host.retention.alerts_h, 720.0);
        assert!(toml::from_str::<HostSettings>("[dashboard]\ntls_crt = 'x'").is_err());
        assert!(toml::from_str::<HostSettings>("[retention]\ntracks_h = 1").is_err());
    }

    #[test]
    fn rejects_unknown_fields() {
        let bad = toml::from_str::<HostSettings>("match_windw_ms = 3");
        assert!(bad.is_err());
        let bad = toml::from_str::<Zone>(
            "name='a'\nkind='yard'\nshape={type='box', min_m=[0,0,0], max_m=[1,1,1], extra=1}",
        );
        assert!(bad.is_err());
    }
}
