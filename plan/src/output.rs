//! What the planner writes: the `[[boxes]]` layout file of a hil-sim scenario, the
//! `[[devices]]` part of a site file (a file of its own, loadable by the `site` crate: id,
//! name, link, intrinsics, `position_m`, yaw / pitch / roll), and an SVG coverage map by hand (two panels: views per unit and best
//! intersection angle, with the masts, their pan and field of view, keep-out areas and the
//! feasible region), readable without a legend lookup.

use std::fmt::Write as _;

use geometry::transform::ypr_deg_from_site_from_camera;
use geometry::{Camera, Iso3};
use serde::Deserialize;

use crate::config::Link;
use crate::eval::{CellView, Mast, Problem, Score};
use crate::PlanError;

fn camera_table(out: &mut String, table: &str, cam: &Camera, pose: &Iso3) {
    let (yaw, pitch, roll) = ypr_deg_from_site_from_camera(pose);
    let t = pose.translation.vector;
    let d = cam.dist;
    let _ = writeln!(out, "[{table}]");
    let _ = writeln!(out, "width = {}\nheight = {}", cam.width, cam.height);
    let _ = writeln!(
        out,
        "fx = {:.4}\nfy = {:.4}\ncx = {:.4}\ncy = {:.4}",
        cam.k.fx, cam.k.fy, cam.k.cx, cam.k.cy
    );
    let _ = writeln!(
        out,
        "k1 = {:?}\nk2 = {:?}\np1 = {:?}\np2 = {:?}\nk3 = {:?}",
        d.k1, d.k2, d.p1, d.p2, d.k3
    );
    let _ = writeln!(out, "position_m = [{:.3}, {:.3}, {:.3}]", t.x, t.y, t.z);
    let _ = writeln!(
        out,
        "yaw_deg = {yaw:.3}\npitch_deg = {pitch:.3}\nroll_deg = {roll:.3}"
    );
}

fn header_lines(out: &mut String, problem: &Problem, score: &Score, header: &str) {
    for line in header.lines() {
        let _ = writeln!(out, "# {line}");
    }
    let _ = writeln!(
        out,
        "# Eq. 1 coverage {:.3}, stereo (>= 2 views at >= {:.0} deg) {:.3}, expected recall {:.3}, IR {}\n",
        score.coverage,
        problem.config.objective.min_angle_deg,
        score.stereo,
        score.recall,
        score.ir.map_or("-".to_string(), |v| format!("{v:.3}")),
    );
}

/// The planned layout for hil-sim (`layout = "file"`): a header with the scores and one
/// `[[boxes]]` entry per mast (`id`, `position_m`, `look_at_m`). Nothing else, so that the
/// site-file part ([`devices_toml`]) is a file of its own.
pub fn layout_toml(problem: &Problem, masts: &[Mast], score: &Score, header: &str) -> String {
    let mut out = String::new();
    header_lines(&mut out, problem, score, header);
    let z = problem.config.site.ground_z_m;
    for (k, m) in masts.iter().enumerate() {
        let p = m.position_m;
        let l = m.look_at_m(z);
        let _ = writeln!(
            out,
            "[[boxes]]\nid = {}\nposition_m = [{:.3}, {:.3}, {:.3}]\nlook_at_m = [{:.3}, {:.3}, {:.3}]\n# pan {:.1} deg, tilt {:.1} deg, mast {:.2} m\n",
            k + 1, p[0], p[1], p[2], l[0], l[1], l[2], m.pan_deg, m.tilt_deg, p[2] - z
        );
    }
    out
}

fn link_line(link: &Link) -> String {
    match (&link.tcp, &link.serial) {
        (Some(addr), _) => format!("link = {{ tcp = {addr:?} }}"),
        (None, Some(path)) => match link.baud {
            Some(b) => format!("link = {{ serial = {path:?}, baud = {b} }}"),
            None => format!("link = {{ serial = {path:?} }}"),
        },
        // `PlanConfig::check` refuses a link with neither.
        (None, None) => "link = {}".to_string(),
    }
}

/// The planned layout as the `[[devices]]` part of a site file (`site` crate: `id`, `name`,
/// `link` from the plan's `[output]`, and per camera the calibration — the raw RGB and IR
/// intrinsics with their distortion — and the planned pose: `position_m`, yaw / pitch /
/// roll — and the plan's `[detector] tiling` as `[devices.edge.tiling]`). Appended to a site file's `[site]` table it loads (tested in
/// `host/src/plan_cmd.rs`). The poses are planned, not surveyed: survey the masts once they
/// stand.
pub fn devices_toml(problem: &Problem, masts: &[Mast], score: &Score, header: &str) -> String {
    let mut out = String::new();
    header_lines(&mut out, problem, score, header);
    let _ = writeln!(
        out,
        "# Planned poses (survey the masts once they stand); the link is the plan's [output].\n"
    );
    let o = &problem.config.output;
    let off = problem.config.cameras.ir_offset_m;
    for (k, m) in masts.iter().enumerate() {
        let rgb_pose = m.site_from_rgb();
        let ir_c = rgb_pose.transform_point(&geometry::nalgebra::Point3::from(off));
        let ir_pose = Iso3::from_parts(
            geometry::nalgebra::Translation3::from(ir_c.coords),
            rgb_pose.rotation,
        );
        let _ = writeln!(
            out,
            "[[devices]]\nid = {}\nname = {:?}\n{}",
            k + 1,
            format!("{}{}", o.name_prefix, k + 1),
            link_line(&o.link)
        );
        camera_table(&mut out, "devices.rgb", &problem.rgb, &rgb_pose);
        camera_table(&mut out, "devices.ir", &problem.ir, &ir_pose);
        if let Some(t) = &problem.config.detector.tiling {
            let _ = writeln!(
                out,
                "[devices.edge.tiling]\ncols = {}\nrows = {}\noverlap = {}\nfull_frame = {}",
                t.cols, t.rows, t.overlap, t.full_frame
            );
        }
        out.push('\n');
    }
    out
}

#[derive(Deserialize)]
struct LayoutFile {
    #[serde(default)]
    boxes: Vec<BoxEntry>,
    #[serde(default)]
    devices: Vec<DeviceEntry>,
}

#[derive(Deserialize)]
struct BoxEntry {
    position_m: Option<[f64; 3]>,
    look_at_m: Option<[f64; 3]>,
}

#[derive(Deserialize)]
struct DeviceEntry {
    rgb: PoseEntry,
}

#[derive(Deserialize)]
struct PoseEntry {
    position_m: [f64; 3],
    #[serde(default)]
    yaw_deg: f64,
    #[serde(default)]
    pitch_deg: f64,
    #[serde(default)]
    roll_deg: f64,
}

/// RGB camera poses of a layout file: `[[devices]]` with `rgb` poses (a site file, e.g.
/// `hil-sim run --site-out`) or, without devices, `[[boxes]]` with `position_m` and
/// `look_at_m` (a planned layout).
pub fn poses_from_layout(text: &str, origin: &str) -> Result<Vec<Iso3>, PlanError> {
    let f: LayoutFile = toml::from_str(text).map_err(|e| PlanError::Parse {
        path: origin.into(),
        message: e.to_string(),
    })?;
    if !f.devices.is_empty() {
        return Ok(f
            .devices
            .iter()
            .map(|d| {
                geometry::transform::site_from_camera_ypr(
                    d.rgb.position_m.into(),
                    d.rgb.yaw_deg,
                    d.rgb.pitch_deg,
                    d.rgb.roll_deg,
                )
            })
            .collect());
    }
    f.boxes
        .iter()
        .enumerate()
        .map(|(i, b)| match (b.position_m, b.look_at_m) {
            (Some(p), Some(l)) => {
                geometry::transform::look_at(p.into(), l.into()).map_err(|e| PlanError::Invalid {
                    path: origin.into(),
                    field: format!("boxes[{i}]"),
                    message: e.to_string(),
                })
            }
            _ => Err(PlanError::Invalid {
                path: origin.into(),
                field: format!("boxes[{i}]"),
                message: "needs position_m and look_at_m".into(),
            }),
        })
        .collect()
}

fn views_colour(v: usize) -> &'static str {
    match v {
        0 => "#d9d9d9",
        1 => "#fdd49e",
        2 => "#a1d99b",
        3 => "#41ab5d",
        _ => "#006d2c",
    }
}

fn angle_colour(a: f64, views: usize) -> &'static str {
    if views < 2 {
        "#d9d9d9"
    } else if a < 15.0 {
        "#fcae91"
    } else if a < 30.0 {
        "#fdd49e"
    } else if a < 60.0 {
        "#9ecae1"
    } else {
        "#3182bd"
    }
}

/// The coverage map as SVG text.
pub fn coverage_svg(problem: &Problem, poses: &[Iso3], cells: &[CellView], title: &str) -> String {
    let cfg = &problem.config;
    let mut all: Vec<&Vec<[f64; 2]>> = vec![&cfg.site.outline_m];
    all.extend(cfg.masts.region_m.iter());
    let [x0, y0, x1, y1] = crate::poly::bounds(all);
    let (x0, y0, x1, y1) = (x0 - 3.0, y0 - 3.0, x1 + 3.0, y1 + 3.0);
    let scale = (560.0 / (x1 - x0)).min(420.0 / (y1 - y0));
    let pw = (x1 - x0) * scale;
    let ph = (y1 - y0) * scale;
    let gap = 30.0;
    let top = 50.0;
    let width = 2.0 * pw + 3.0 * gap;
    let height = top + ph + 120.0;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{width:.0}\" height=\"{height:.0}\" font-family=\"sans-serif\" font-size=\"12\">"
    );
    let _ = writeln!(
        s,
        "<rect width=\"100%\" height=\"100%\" fill=\"white\"/><text x=\"{gap}\" y=\"20\" font-size=\"15\">{}</text>",
        xml(title)
    );
    let cell = cfg.site.cell_m * scale;
    for (panel, label) in [
        (
            0,
            "cameras that detect a worker (expected recall >= min_recall)",
        ),
        (1, "best intersection angle of two such views"),
    ] {
        let ox = gap + panel as f64 * (pw + gap);
        let px = |x: f64| ox + (x - x0) * scale;
        let py = |y: f64| top + (y1 - y) * scale;
        let _ = writeln!(
            s,
            "<text x=\"{ox:.1}\" y=\"{:.1}\">{label}</text>",
            top - 8.0
        );
        for c in cells {
            let fill = if panel == 0 {
                views_colour(c.views)
            } else {
                angle_colour(c.best_angle_deg, c.views)
            };
            let _ = writeln!(
                s,
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.2}\" height=\"{:.2}\" fill=\"{fill}\"/>",
                px(c.cell.x) - cell / 2.0,
                py(c.cell.y) - cell / 2.0,
                cell + 0.3,
                cell + 0.3
            );
        }
        let path = |p: &[[f64; 2]]| -> String {
            p.iter()
                .map(|v| format!("{:.1},{:.1}", px(v[0]), py(v[1])))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let _ = writeln!(
            s,
            "<polygon points=\"{}\" fill=\"none\" stroke=\"black\" stroke-width=\"1.5\"/>",
            path(&cfg.site.outline_m)
        );
        for r in &cfg.masts.region_m {
            let _ = writeln!(
                s,
                "<polygon points=\"{}\" fill=\"none\" stroke=\"#3182bd\" stroke-dasharray=\"4 3\"/>",
                path(r)
            );
        }
        for k in &cfg.keepout {
            let _ = writeln!(
                s,
                "<polygon points=\"{}\" fill=\"#636363\" stroke=\"black\"/>",
                path(&k.polygon_m)
            );
        }
        for h in &cfg.hot {
            let _ = writeln!(
                s,
                "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"4\" fill=\"#e6550d\"/>",
                px(h.position_m[0]),
                py(h.position_m[1])
            );
        }
        let seen = &problem.rgb_seen;
        let half_fov = (seen.width as f64 / 2.0 / seen.k.fx).atan();
        for (i, pose) in poses.iter().enumerate() {
            let c = pose.translation.vector;
            let f = pose.rotation * geometry::nalgebra::Vector3::z();
            let pan = f.y.atan2(f.x);
            let len = 6.0;
            for a in [pan - half_fov, pan + half_fov] {
                let _ = writeln!(
                    s,
                    "<line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"black\" stroke-width=\"0.8\"/>",
                    px(c.x), py(c.y), px(c.x + len * a.cos()), py(c.y + len * a.sin())
                );
            }
            let _ = writeln!(
                s,
                "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"6\" fill=\"white\" stroke=\"black\"/><text x=\"{:.1}\" y=\"{:.1}\" font-size=\"9\" text-anchor=\"middle\">{}</text>",
                px(c.x), py(c.y), px(c.x), py(c.y) + 3.0, i + 1
            );
        }
    }
    let ly = top + ph + 25.0;
    let legend = |s: &mut String, x: f64, y: f64, items: &[(&str, &str)]| {
        for (k, (fill, text)) in items.iter().enumerate() {
            let xx = x + k as f64 * 95.0;
            let _ = writeln!(
                s,
                "<rect x=\"{xx:.1}\" y=\"{y:.1}\" width=\"12\" height=\"12\" fill=\"{fill}\" stroke=\"#888\"/><text x=\"{:.1}\" y=\"{:.1}\">{text}</text>",
                xx + 16.0,
                y + 11.0
            );
        }
    };
    legend(
        &mut s,
        gap,
        ly,
        &[
            ("#d9d9d9", "0 views"),
            ("#fdd49e", "1 view"),
            ("#a1d99b", "2 views"),
            ("#41ab5d", "3 views"),
            ("#006d2c", "4+ views"),
        ],
    );
    legend(
        &mut s,
        gap + pw + gap,
        ly,
        &[
            ("#d9d9d9", "< 2 views"),
            ("#fcae91", "< 15°"),
            ("#fdd49e", "15–30°"),
            ("#9ecae1", "30–60°"),
            ("#3182bd", "60–90°"),
        ],
    );
    let _ = writeln!(
        s,
        "<text x=\"{gap}\" y=\"{:.1}\">masts: numbered circles with the RGB field of view; dashed blue: feasible mast region; dark grey: keep-out; orange: hot equipment; unit {} m; north up.</text>",
        ly + 35.0,
        cfg.site.cell_m
    );
    s.push_str("</svg>\n");
    s
}

fn xml(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}
