//! The site config the host reads, generated from a scenario: site origin, one
//! `[[devices]]` entry per box with its link and the calibration and *surveyed* pose
//! of both cameras (the true poses with the scenario's `[survey]` error), the host's class
//! lists, the CO2 machinery kinds and the surveyed terrain. Written as `site.toml` text and
//! parsed by `site::SiteConfig`, so the simulator exercises the real loader.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use geometry::transform::ypr_deg_from_site_from_camera;
use geometry::{Camera, Iso3};
use protocol::SecretKey;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::rig::BoxRig;
use crate::scenario::{LinkKind, Scenario};

/// Errors of site generation.
#[derive(Debug, thiserror::Error)]
pub enum SiteGenError {
    /// The generated text did not load (a bug in the generator or the site crate).
    #[error("generated site config does not load: {source}\n--- site.toml ---\n{text}")]
    Load {
        #[source]
        source: site::SiteError,
        text: String,
    },
}

/// Where each box's link goes, as the site file writes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkAddr {
    /// `host:port` the box connects to.
    Tcp(String),
    /// Serial device path and baud.
    Serial(String, u32),
}

/// The static secret of a box (deterministic in the scenario seed).
pub fn device_key(seed: u64, device: u16) -> SecretKey {
    site::keys::derived_box_secret(seed, device)
}

/// A key the registry does not know (for a box that must be refused).
pub fn wrong_key(seed: u64, device: u16) -> SecretKey {
    site::keys::derived_box_secret(seed ^ 0xBAD0_BAD0, device)
}

/// The host's static secret (deterministic in the scenario seed).
pub fn host_key(seed: u64) -> SecretKey {
    site::keys::derived_host_secret(seed)
}

/// What a box of the scenario holds: its secret (or the unenrolled one) and the host's key.
pub fn box_keys(seed: u64, device: u16, wrong: bool) -> protocol::session::BoxKeys {
    protocol::session::BoxKeys {
        secret: if wrong {
            wrong_key(seed, device)
        } else {
            device_key(seed, device)
        },
        host: host_key(seed).public(),
    }
}

/// The host's registry: every box's key enrolled for its id.
pub fn registry(seed: u64, devices: impl IntoIterator<Item = u16>) -> site::keys::Registry {
    site::keys::derived_registry(seed, devices)
}

/// Site class names in wire order: `worker`, then machine kinds, then equipment kinds.
pub fn site_classes(scenario: &Scenario) -> Vec<String> {
    let mut out = vec!["worker".to_string()];
    for k in scenario
        .machines
        .iter()
        .map(|m| &m.kind)
        .chain(scenario.equipment.iter().map(|e| &e.kind))
    {
        if !out.contains(k) {
            out.push(k.clone());
        }
    }
    out
}

fn list(v: &[String]) -> String {
    let items: Vec<String> = v.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", items.join(", "))
}

fn camera_table(out: &mut String, table: &str, cam: &Camera, pose: &Iso3) {
    let (yaw, pitch, roll) = ypr_deg_from_site_from_camera(pose);
    let t = pose.translation.vector;
    let d = cam.dist;
    let _ = writeln!(out, "[{table}]");
    let _ = writeln!(out, "width = {}\nheight = {}", cam.width, cam.height);
    let _ = writeln!(
        out,
        "fx = {:?}\nfy = {:?}\ncx = {:?}\ncy = {:?}",
        cam.k.fx, cam.k.fy, cam.k.cx, cam.k.cy
    );
    let _ = writeln!(
        out,
        "k1 = {:?}\nk2 = {:?}\np1 = {:?}\np2 = {:?}\nk3 = {:?}",
        d.k1, d.k2, d.p1, d.p2, d.k3
    );
    let _ = writeln!(out, "position_m = [{:?}, {:?}, {:?}]", t.x, t.y, t.z);
    let _ = writeln!(
        out,
        "yaw_deg = {yaw:?}\npitch_deg = {pitch:?}\nroll_deg = {roll:?}"
    );
}

/// The `[terrain]` table: the scenario's true terrain as a survey gives it — the plane exact,
/// every grid node with Gaussian noise of `terrain.survey_noise_m` (deterministic in the
/// seed). Nothing for flat ground at z = 0. Pads not `surveyed` (plinths) are not in it.
fn terrain_table(out: &mut String, scenario: &Scenario) {
    let terrain = match crate::world::terrain_of(&scenario.terrain.surveyed()) {
        Ok(t) => t,
        Err(e) => {
            // Unreachable for a validated scenario; the host then sees flat ground.
            let _ = writeln!(out, "# terrain does not rasterise: {e}\n");
            return;
        }
    };
    let p = terrain.plane();
    if terrain.is_flat() && p.z0_m == 0.0 {
        return;
    }
    let _ = writeln!(
        out,
        "[terrain]\nplane = {{ z0_m = {:?}, slope_x = {:?}, slope_y = {:?} }}",
        p.z0_m, p.slope_x, p.slope_y
    );
    let Some(g) = terrain.grid() else {
        let _ = writeln!(out);
        return;
    };
    let sigma = scenario.terrain.survey_noise_m;
    let mut rng = ChaCha8Rng::seed_from_u64(scenario.seed ^ 0x7465_7272_6169_6e00);
    let mut gauss = || {
        // Box–Muller on two uniforms in (0, 1].
        let u1 = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let u2 = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        (-2.0 * (1.0 - u1).ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    };
    let [x0, y0] = g.origin_m();
    let _ = writeln!(
        out,
        "[terrain.grid]\norigin_m = [{x0:?}, {y0:?}]\ncell_m = {:?}\nnx = {}\nny = {}\nheights_m = [",
        g.cell_m(),
        g.nx(),
        g.ny()
    );
    for row in g.heights_m().chunks(g.nx()) {
        let mut line = String::with_capacity(row.len() * 8);
        for h in row {
            let surveyed = h + if sigma > 0.0 { sigma * gauss() } else { 0.0 };
            let _ = write!(line, "{surveyed:.4},");
        }
        let _ = writeln!(out, "{line}");
    }
    let _ = writeln!(out, "]\n");
}

/// The site file text for `scenario` with boxes `rigs` reaching the host at `links`.
pub fn site_toml(scenario: &Scenario, rigs: &[BoxRig], links: &BTreeMap<u16, LinkAddr>) -> String {
    let s = &scenario.site;
    let classes = site_classes(scenario);
    let machines: Vec<String> = classes
        .iter()
        .filter(|c| scenario.machines.iter().any(|m| &m.kind == *c))
        .cloned()
        .collect();
    let equipment: Vec<String> = classes
        .iter()
        .filter(|c| scenario.equipment.iter().any(|e| &e.kind == *c))
        .cloned()
        .collect();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Generated by hil-sim from scenario {:?}.",
        scenario.name
    );
    let _ = writeln!(
        out,
        "[site]\nid = {:?}\nname = {:?}",
        s.id,
        format!("hil-sim {}", scenario.name)
    );
    let _ = writeln!(
        out,
        "origin_lat_deg = {:?}\norigin_lon_deg = {:?}\norigin_alt_m = {:?}\n",
        s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m
    );
    let _ = writeln!(out, "[host]\nworker_classes = [\"worker\"]");
    let _ = writeln!(
        out,
        "machine_classes = {}\nequipment_classes = {}\n",
        list(&machines),
        list(&equipment)
    );
    terrain_table(&mut out, scenario);
    for rig in rigs {
        let _ = writeln!(out, "[[devices]]\nid = {}\nname = {:?}", rig.id, rig.name);
        match links.get(&rig.id) {
            Some(LinkAddr::Serial(path, baud)) => {
                let _ = writeln!(out, "link = {{ serial = {path:?}, baud = {baud} }}");
            }
            Some(LinkAddr::Tcp(addr)) => {
                let _ = writeln!(out, "link = {{ tcp = {addr:?} }}");
            }
            None => {
                let _ = writeln!(out, "link = {{ tcp = \"127.0.0.1:7700\" }}");
            }
        }
        // The surveyed poses, not the true ones the renderer uses (`[survey]` error).
        camera_table(
            &mut out,
            "devices.rgb",
            &rig.rgb,
            &rig.surveyed_site_from_rgb,
        );
        camera_table(&mut out, "devices.ir", &rig.ir, &rig.surveyed_site_from_ir);
        let _ = writeln!(out, "[devices.edge]\nclasses = {}", list(&classes));
        // The scenario's tiling: the edge's detector and the truth detector read this spec.
        if let Some(t) = &scenario.detector.tiling {
            let _ = writeln!(
                out,
                "tiling = {{ cols = {}, rows = {}, overlap = {:?}, full_frame = {} }}",
                t.cols, t.rows, t.overlap, t.full_frame
            );
        }
        let _ = writeln!(
            out,
            "[devices.edge.rgb]\nkind = \"sim\"\n[devices.edge.ir]\nkind = \"sim\"\n"
        );
    }
    if !scenario.machines.is_empty() {
        let mut seen = Vec::new();
        for m in &scenario.machines {
            if seen.contains(&m.kind) {
                continue;
            }
            seen.push(m.kind.clone());
            let _ = writeln!(
                out,
                "[[co2.machinery]]\nkind = {:?}\nfuel_rate_l_per_h = {:?}",
                m.kind, m.fuel_rate_l_per_h
            );
        }
    }
    if let Some(design) = &scenario.design {
        // The design model as the scenario gives it (IFC path made absolute on load).
        #[derive(serde::Serialize)]
        struct Section<'a> {
            design: &'a design::DesignConfig,
        }
        match toml::to_string(&Section { design }) {
            Ok(text) => out.push_str(&text),
            Err(e) => {
                let _ = writeln!(out, "# design section not written: {e}");
            }
        }
    }
    out
}

/// The site config for `scenario`, loaded through `site::SiteConfig`.
pub fn site_config(
    scenario: &Scenario,
    rigs: &[BoxRig],
    links: &BTreeMap<u16, LinkAddr>,
) -> Result<(site::SiteConfig, String), SiteGenError> {
    let text = site_toml(scenario, rigs, links);
    match site::SiteConfig::from_str(&text, "hil-sim-site.toml") {
        Ok(cfg) => Ok((cfg, text)),
        Err(source) => Err(SiteGenError::Load { source, text }),
    }
}

/// The link kind of each box as the site file should write it, with defaults.
pub fn default_links(scenario: &Scenario, rigs: &[BoxRig]) -> BTreeMap<u16, LinkAddr> {
    rigs.iter()
        .map(|r| {
            let addr = match scenario.box_spec(r.id).link {
                LinkKind::Tcp => LinkAddr::Tcp("127.0.0.1:7700".into()),
                LinkKind::Serial => {
                    LinkAddr::Serial(format!("/dev/pts/sim{}", r.id), site::devices::DEFAULT_BAUD)
                }
            };
            (r.id, addr)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::build_rigs;
    use std::path::Path;

    #[test]
    fn the_site_file_carries_the_surveyed_terrain() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/realistic.toml");
        let mut s = Scenario::load(&path).unwrap();
        let truth = crate::world::terrain_of(&s.terrain).unwrap();
        let rigs = build_rigs(&s);
        let (cfg, _) = site_config(&s, &rigs, &default_links(&s, &rigs)).unwrap();
        let (mut n, mut sum2, mut worst) = (0, 0.0, 0.0_f64);
        for k in 0..2000 {
            let (x, y) = ((k % 50) as f64 + 0.37, (k / 50) as f64 + 0.21);
            let e = cfg.terrain.height_at(x, y) - truth.height_at(x, y);
            sum2 += e * e;
            worst = worst.max(e.abs());
            n += 1;
        }
        let rms = (sum2 / n as f64).sqrt();
        // Off the grid the plane is exact; on it, 2 cm per node, averaged by the bilinear.
        assert!(
            rms > 0.002 && rms < 0.02 && worst < 0.1,
            "rms {rms} worst {worst}"
        );
        // Without survey noise the host gets the truth to the written precision.
        s.terrain.survey_noise_m = 0.0;
        let (cfg, _) = site_config(&s, &rigs, &default_links(&s, &rigs)).unwrap();
        for (x, y) in [(36.0, 12.0), (33.1, 9.6), (16.0, 30.0), (3.0, 3.0)] {
            let e = cfg.terrain.height_at(x, y) - truth.height_at(x, y);
            assert!(e.abs() < 1e-4, "{x},{y}: {e}");
        }
        // Flat scenarios write no terrain.
        let calm =
            Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/calm.toml"))
                .unwrap();
        assert!(!site_toml(&calm, &rigs, &default_links(&calm, &rigs)).contains("[terrain]"));
    }

    #[test]
    fn plinths_stand_in_the_world_but_not_in_the_survey() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/yard_plinth.toml");
        let s = Scenario::load(&path).unwrap();
        let truth = crate::world::terrain_of(&s.terrain).unwrap();
        let rigs = build_rigs(&s);
        // The world has the breaker's 0.3 m plinth; the host's site file has flat ground.
        assert!((truth.height_at(12.0, 10.0) - 0.3).abs() < 1e-6);
        assert!(!site_toml(&s, &rigs, &default_links(&s, &rigs)).contains("[terrain]"));
    }

    #[test]
    fn calm_site_loads_with_the_surveyed_poses_and_keys() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/calm.toml");
        let s = Scenario::load(&path).unwrap();
        let rigs = build_rigs(&s);
        let (cfg, _text) = site_config(&s, &rigs, &default_links(&s, &rigs)).unwrap();
        assert_eq!(cfg.devices.len(), 4);
        for (d, r) in cfg.devices.iter().zip(&rigs) {
            assert_eq!(d.id, r.id);
            for (pose, surveyed, truth) in [
                (
                    d.site_from_rgb().unwrap(),
                    r.surveyed_site_from_rgb,
                    r.site_from_rgb,
                ),
                (
                    d.site_from_ir().unwrap(),
                    r.surveyed_site_from_ir,
                    r.site_from_ir,
                ),
            ] {
                let dt = (pose.translation.vector - surveyed.translation.vector).norm();
                let dr = pose.rotation.angle_to(&surveyed.rotation);
                assert!(dt < 1e-9 && dr < 1e-9, "pose round trip: {dt} m, {dr} rad");
                // The site file is the survey, not the truth.
                let dt = (pose.translation.vector - truth.translation.vector).norm();
                assert!(dt > 1e-4, "site file pose equals the true pose");
            }
            assert_eq!(d.rgb_camera(), r.rgb);
        }
        assert_eq!(
            cfg.host.machine_classes,
            vec!["excavator".to_string(), "truck".to_string()]
        );
        assert!(co2::estimate_live_t(3600.0, [("excavator", 3600.0)], &cfg.co2).unwrap() > 0.0);
    }

    #[test]
    fn the_scenario_tiling_reaches_every_box_edge_settings() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/calm.toml");
        let mut s = Scenario::load(&path).unwrap();
        let tiling = site::edge::TilingSettings {
            cols: 4,
            rows: 3,
            overlap: 0.25,
            full_frame: false,
        };
        s.detector.tiling = Some(tiling);
        let rigs = build_rigs(&s);
        let (cfg, _) = site_config(&s, &rigs, &default_links(&s, &rigs)).unwrap();
        assert!(cfg.devices.iter().all(|d| d.edge.tiling == Some(tiling)));
        s.detector.tiling = None;
        let (cfg, _) = site_config(&s, &rigs, &default_links(&s, &rigs)).unwrap();
        assert!(cfg.devices.iter().all(|d| d.edge.tiling.is_none()));
    }
}
