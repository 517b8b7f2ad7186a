//! Accuracy of localisation and tracking on synthetic detections: known 3D objects projected
//! through the site cameras, quantised like the wire, with pixel noise; the engine is driven
//! directly (no sockets) so the figures are deterministic. Cameras are free-running: each
//! captures at its own phase with jitter, and tracks are scored at the snapshot instant
//! against the truth of that instant (latency counts).

mod common;

use common::*;
use host::engine::{Engine, Input};
use nalgebra::Vector3;
use protocol::{CameraKind, FrameReport, HeatSpot, MaskStats, QBox, QPoint};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const CLASSES: [&str; 3] = ["worker", "excavator", "transformer"];
const FRAME_US: u64 = 40_000;

fn engine_with(cams: &[SynthCamera]) -> Engine {
    engine_with_site(cams, "")
}

/// An engine for `cams` on a site whose file adds `site_extra` (e.g. a `[terrain]` table).
fn engine_with_site(cams: &[SynthCamera], site_extra: &str) -> Engine {
    let site = site_config(cams.len() as u16, site_extra);
    let mut e = Engine::new(&site, None, 0);
    for (i, c) in cams.iter().enumerate() {
        let d = i as u16 + 1;
        e.handle(Input::Connected {
            device: d,
            transport: "test".into(),
            hello: Box::new(hello(d, c, None, &CLASSES)),
            host_time_us: 0,
        });
    }
    e
}

fn report(
    seq: u64,
    t_us: u64,
    camera: CameraKind,
    detections: Vec<protocol::Detection>,
    heat_spots: Vec<HeatSpot>,
) -> FrameReport {
    FrameReport {
        seq,
        camera,
        capture_time_us: t_us,
        detections,
        heat_spots,
        mask: MaskStats::default(),
        site_from_rig: None,
        appearance: Vec::new(),
    }
}

/// Capture time of frame `k` of camera `i`: free-running cameras at one nominal rate, each
/// with its own phase (spread over the frame period) and ±2 ms jitter.
fn capture_us(k: u64, i: usize, rng: &mut ChaCha8Rng) -> u64 {
    let phase = (i as u64 * FRAME_US * 3 / 8) % FRAME_US;
    let jitter_us: i64 = rng.random_range(-2_000..=2_000);
    ((k * FRAME_US + phase + 2_000) as i64 + jitter_us) as u64
}

/// Feeds frame `k` of every camera, each at its own capture time with the detections `dets`
/// gives for that instant, in arrival order, stepping the engine as reports arrive. Returns
/// the newest capture time.
fn feed(
    e: &mut Engine,
    k: u64,
    n_cams: usize,
    rng: &mut ChaCha8Rng,
    mut dets: impl FnMut(usize, u64) -> Vec<protocol::Detection>,
) -> u64 {
    let times: Vec<u64> = (0..n_cams).map(|i| capture_us(k, i, rng)).collect();
    let mut order: Vec<usize> = (0..n_cams).collect();
    order.sort_by_key(|&i| times[i]);
    for i in order {
        let t = times[i];
        let d = dets(i, t);
        e.handle(Input::Report {
            device: i as u16 + 1,
            report: Box::new(report(k, t, CameraKind::Rgb, d, vec![])),
            recv_time_us: t + 5_000,
        });
        e.step(t + 5_000);
    }
    times.into_iter().max().unwrap_or(0)
}

fn worker_path(t_us: u64, start: (f64, f64), vel: (f64, f64)) -> Vector3<f64> {
    let t = t_us as f64 / 1e6;
    Vector3::new(start.0 + vel.0 * t, start.1 + vel.1 * t, 0.0)
}

#[test]
fn multi_view_rmse_within_15_cm() {
    let rmse = multi_view_rmse("", |_, _| 0.0);
    println!("multi-view worker RMSE {rmse:.3} m (flat ground)");
    assert!(rmse <= 0.15, "RMSE {rmse:.3} m > 0.15 m");
}

/// Relief the host must know: a 3 % / 1 % slope (0.9 m across the site) and a 0.5 m pad.
#[test]
fn multi_view_rmse_within_15_cm_on_a_slope_and_a_pad() {
    let terrain = "[terrain]\nplane = { z0_m = 0.0, slope_x = 0.03, slope_y = 0.01 }\n[terrain.grid]\norigin_m = [14.0, 10.0]\ncell_m = 2.0\nnx = 5\nny = 5\nheights_m = [0,0,0,0,0, 0,0.5,0.5,0.5,0, 0,0.5,0.5,0.5,0, 0,0.5,0.5,0.5,0, 0,0,0,0,0]\n";
    let site = site_config(1, terrain);
    let ground = |x: f64, y: f64| site.terrain.height_at(x, y);
    let rmse = multi_view_rmse(terrain, ground);
    println!("multi-view worker RMSE {rmse:.3} m (slope and pad)");
    assert!(rmse <= 0.15, "RMSE {rmse:.3} m > 0.15 m");
}

/// Four workers walking across the corner cameras' site on the ground `ground(x, y)`;
/// horizontal RMSE of the confirmed tracks at the snapshot instant.
fn multi_view_rmse(site_extra: &str, ground: impl Fn(f64, f64) -> f64) -> f64 {
    let cams = corner_cameras();
    let mut e = engine_with_site(&cams, site_extra);
    let on_ground = |p: Vector3<f64>| Vector3::new(p.x, p.y, ground(p.x, p.y));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let starts = [
        ((5.0, 5.0), (1.0, 0.5)),
        ((30.0, 25.0), (-1.2, -0.3)),
        ((20.0, 8.0), (0.0, 1.1)),
        ((12.0, 22.0), (0.8, -0.8)),
    ];
    let mut sq = 0.0;
    let mut n = 0usize;
    for k in 0..250u64 {
        let mut det_rng = ChaCha8Rng::seed_from_u64(1000 + k);
        let newest = feed(&mut e, k, cams.len(), &mut rng, |i, t| {
            starts
                .iter()
                .filter_map(|(s, v)| {
                    cams[i].detect_cylinder(
                        0,
                        on_ground(worker_path(t, *s, *v)),
                        0.25,
                        1.8,
                        2.0,
                        &mut det_rng,
                    )
                })
                .collect()
        });
        let t = newest + 5_000;
        let truths: Vec<Vector3<f64>> =
            starts.iter().map(|(s, v)| worker_path(t, *s, *v)).collect();
        let seen: Vec<usize> = truths
            .iter()
            .map(|p| {
                cams.iter()
                    .filter(|c| {
                        c.project(&(on_ground(*p) + Vector3::new(0.0, 0.0, 0.9)))
                            .is_some()
                    })
                    .count()
            })
            .collect();
        if k < 25 {
            continue; // let tracks converge (1 s)
        }
        let snap = e.snapshot(t);
        for (p, views) in truths.iter().zip(&seen) {
            if *views < 2 {
                continue;
            }
            let best = snap
                .tracks
                .iter()
                .filter(|tr| tr.confirmed && tr.class == "worker")
                .map(|tr| {
                    ((tr.position_m[0] - p.x).powi(2) + (tr.position_m[1] - p.y).powi(2)).sqrt()
                })
                .fold(f64::INFINITY, f64::min);
            assert!(best < 1.0, "frame {k}: no track near worker at {p:?}");
            sq += best * best;
            n += 1;
        }
    }
    println!("{n} samples");
    (sq / n as f64).sqrt()
}

#[test]
fn single_view_ground_fix_within_30_cm_at_30_m() {
    let cams = corner_cameras();
    let cam = &cams[0];
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let params = host::fusion::associate::AssocParams::default();
    let view = host::engine::view_from_calibration(&cam.calibration(), None).unwrap();
    let mut sq = 0.0;
    let mut n = 0;
    for i in 0..400 {
        // Points within 30 m of the camera, in its view.
        let r = 5.0 + 25.0 * (i as f64 / 400.0);
        let a = 0.2 + 0.6 * ((i * 7919) % 400) as f64 / 400.0 * std::f64::consts::FRAC_PI_2;
        let p = Vector3::new(r * a.cos(), r * a.sin(), 0.0);
        let Some(d) = cam.detect_cylinder(0, p, 0.25, 1.8, 2.0, &mut rng) else {
            continue;
        };
        let [x0, _y0, x1, y1] = d.bbox.0.map(f64::from);
        let foot = view.ray_through_quantised((x0 + x1) / 2.0, y1);
        let o = host::fusion::Observation {
            view: 0,
            time_us: 0,
            class: "worker".into(),
            group: "worker".into(),
            on_ground: true,
            centre: foot,
            foot,
            top: foot,
            sigma_rad: 2e-3,
            footprint_radius_m: 0.2,
            half_width_rad: 0.0,
            score: 1.0,
            cut: Default::default(),
            foot_hidden: false,
            footprint_from_width: false,
        };
        let g = o.ground_point(&params).expect("ray hits the ground");
        let err = ((g.x - p.x).powi(2) + (g.y - p.y).powi(2)).sqrt();
        sq += err * err;
        n += 1;
    }
    assert!(n > 300, "only {n} points in view");
    let rmse = (sq / n as f64).sqrt();
    println!("single-view ground-fix RMSE {rmse:.3} m over {n} points (5-30 m)");
    assert!(rmse <= 0.30, "single-view RMSE {rmse:.3} m > 0.30 m");
}

#[test]
fn heat_source_from_two_ir_views_within_20_mm() {
    heat_source_case([0.0; 5], Vector3::zeros(), false);
}

/// A thermal lens (k1 = −0.25, k2 = 0.08) with the source off the image centre, where the
/// lens moves it by ≈ 13 px (≈ 0.26 m at 10 m for a pinhole reading): spots in raw pixels,
/// the lens in Hello.
#[test]
fn heat_source_through_a_thermal_lens_within_20_mm() {
    heat_source_case(
        [-0.25, 0.08, 0.0, 0.0, 0.0],
        Vector3::new(0.0, 4.0, 2.5),
        false,
    );
}

/// A third IR camera sees the source cut by its frame's left edge (its spot's centroid is
/// the visible part's, 3 px inside): that view says "hot" but must not place the source.
#[test]
fn a_heat_spot_cut_by_the_frame_edge_does_not_move_the_source() {
    heat_source_case(
        [-0.25, 0.08, 0.0, 0.0, 0.0],
        Vector3::new(0.0, 4.0, 2.5),
        true,
    );
}

/// Two 640×512 IR cameras 10 m from the source, 60° apart, looking at `source + look_off`;
/// with `cut_third`, a third whose frame edge cuts the source.
/// Device `d`'s IR report `k` at `t_us` with one heat spot centred at raw pixel `(u, v)`
/// (640 × 512), of peak and mean centi-°C. Device 3's spot is cut by the frame's left edge:
/// the visible part's centroid, a box from x = 0.
fn spot_report(d: u16, k: u64, t_us: u64, (u, v): (f64, f64), peak: i16, mean: i16) -> Input {
    let cut = d == 3;
    let u = if cut { u + 3.0 } else { u };
    let qx = ((u + 0.5) / 640.0 * 65535.0).round() as u16;
    let qy = ((v + 0.5) / 512.0 * 65535.0).round() as u16;
    let spot = HeatSpot {
        bbox: QBox([if cut { 0 } else { qx - 300 }, qy - 300, qx + 300, qy + 300]),
        centroid: QPoint([qx, qy]),
        peak_centi_c: peak,
        mean_centi_c: mean,
    };
    Input::Report {
        device: d,
        report: Box::new(report(k, t_us, CameraKind::Ir, vec![], vec![spot])),
        recv_time_us: t_us + 1000,
    }
}

fn heat_source_case(distortion: [f64; 5], look_off: Vector3<f64>, cut_third: bool) {
    let source = Vector3::new(10.0, 10.0, 1.5);
    let eye_a = source + Vector3::new(-10.0, 0.0, 1.0);
    let eye_b = source + Vector3::new(-5.0, -8.66, 1.0);
    let ir_a = SynthCamera::with_lens(eye_a, source + look_off, 640, 512, 500.0, distortion);
    let ir_b = SynthCamera::with_lens(eye_b, source + look_off, 640, 512, 500.0, distortion);
    let pinhole = SynthCamera::look_at(eye_a, source + look_off, 640, 512, 500.0);
    let (u_lens, v_lens) = ir_a.project(&source).expect("source in view");
    let (u_pin, v_pin) = pinhole.project(&source).expect("source in view");
    let shift_px = ((u_lens - u_pin).powi(2) + (v_lens - v_pin).powi(2)).sqrt();
    println!("lens moves the source by {shift_px:.1} px in the raw image");
    // The third camera's axis turned 32.6° left of the source: the source at its left edge.
    let eye_c = source + Vector3::new(6.0, -8.0, 1.0);
    let to = source - eye_c;
    let (s31, c31) = (32.6f64).to_radians().sin_cos();
    let axis = Vector3::new(c31 * to.x + s31 * to.y, -s31 * to.x + c31 * to.y, to.z);
    let ir_c = SynthCamera::look_at(eye_c, eye_c + axis, 640, 512, 500.0);
    let mut cams = vec![(1u16, &ir_a), (2, &ir_b)];
    if cut_third {
        let (u, _) = ir_c.project(&source).expect("source in the third view");
        assert!(
            (0.0..4.0).contains(&u),
            "third view sees the source at u = {u:.1}"
        );
        cams.push((3, &ir_c));
    }
    let site = site_config(cams.len() as u16, "");
    let mut e = Engine::new(&site, None, 0);
    for &(d, c) in &cams {
        e.handle(Input::Connected {
            device: d,
            transport: "t".into(),
            hello: Box::new(hello(d, c, Some(c), &CLASSES)),
            host_time_us: 0,
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let noise = Normal::new(0.0, 0.3).unwrap();
    let mut worst: f64 = 0.0;
    for k in 0..50u64 {
        let t = k * FRAME_US;
        for &(d, c) in &cams {
            let (u, v) = c.project(&source).unwrap();
            let (u, v) = (u + noise.sample(&mut rng), v + noise.sample(&mut rng));
            e.handle(spot_report(d, k, t, (u, v), 9500, 7000));
        }
        e.step(t + 1000);
        let snap = e.snapshot(t + 1000);
        // A source is reported once it persisted (3 fixes over ≥ 1 s), then exactly one
        // (the frames at the 1 s boundary may go either way with the clock alignment).
        let n = snap.heat_sources.len();
        assert!(n <= 1, "frame {k}: sources {:?}", snap.heat_sources);
        if t < 900_000 {
            assert_eq!(n, 0, "frame {k}: reported before it persisted");
        } else if t > 1_100_000 {
            assert_eq!(n, 1, "frame {k}: the source is not reported");
        }
        if n == 0 {
            continue;
        }
        let p = snap.heat_sources[0].position_m;
        let err = (Vector3::from(p) - source).norm();
        if k >= 1 {
            worst = worst.max(err);
        }
    }
    let snap = e.snapshot(50 * FRAME_US);
    let final_err = (Vector3::from(snap.heat_sources[0].position_m) - source).norm();
    println!(
        "heat source error: final {:.1} mm, worst running mean {:.1} mm",
        final_err * 1e3,
        worst * 1e3
    );
    assert!(
        final_err <= 0.020,
        "heat source error {final_err} m > 20 mm"
    );
    let over: Vec<_> = snap
        .alerts
        .iter()
        .filter(|a| a.kind == host::snapshot::AlertKind::OverTemperature)
        .collect();
    assert_eq!(over.len(), 1, "over-temperature alert exactly once");
    assert_eq!(over[0].temperature_c.map(|t| t.round()), Some(95.0));
    // The source cools to 40 °C for 10 s, then is hot again: a second alert (the heat map's
    // hysteresis re-arms it, and the engine's alert key must be released with it).
    for k in 50..150u64 {
        let t = k * FRAME_US;
        let peak_centi_c = if k < 100 { 4000 } else { 9500 };
        for &(d, c) in &cams {
            let uv = c.project(&source).unwrap();
            e.handle(spot_report(d, k, t, uv, peak_centi_c, 3500));
        }
        e.step(t + 1000);
    }
    let snap = e.snapshot(150 * FRAME_US);
    let over = snap
        .alerts
        .iter()
        .filter(|a| a.kind == host::snapshot::AlertKind::OverTemperature)
        .count();
    assert_eq!(
        over, 2,
        "a source that cooled and heated again alerts again"
    );
}

#[test]
fn two_workers_passing_within_1_m_keep_ids_and_recall_precision_hold() {
    let cams = corner_cameras();
    let mut e = engine_with(&cams);
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    // Walk towards each other on parallel lines 0.8 m apart, pass at the site centre.
    let a = ((10.0, 15.0), (1.2, 0.0));
    let b = ((30.0, 15.8), (-1.2, 0.0));
    let c = ((8.0, 6.0), (0.3, 0.9)); // a third, unrelated worker
    let mut ids: [Option<u64>; 3] = [None; 3];
    let mut switches = 0;
    let (mut tp, mut fp, mut fneg) = (0usize, 0usize, 0usize);
    for k in 0..400u64 {
        let paths = [a, b, c];
        let mut det_rng = ChaCha8Rng::seed_from_u64(5000 + k);
        let newest = feed(&mut e, k, cams.len(), &mut rng, |i, t| {
            paths
                .iter()
                .filter_map(|(s, v)| {
                    cams[i].detect_cylinder(0, worker_path(t, *s, *v), 0.25, 1.8, 2.0, &mut det_rng)
                })
                .collect()
        });
        let t = newest + 5_000;
        let truths = paths.map(|(s, v)| worker_path(t, s, v));
        if k < 25 {
            continue;
        }
        let snap = e.snapshot(t);
        let confirmed: Vec<_> = snap.tracks.iter().filter(|t| t.confirmed).collect();
        let mut matched = vec![false; confirmed.len()];
        for (w, p) in truths.iter().enumerate() {
            let best = confirmed
                .iter()
                .enumerate()
                .filter(|(i, _)| !matched[*i])
                .map(|(i, tr)| {
                    (
                        i,
                        ((tr.position_m[0] - p.x).powi(2) + (tr.position_m[1] - p.y).powi(2))
                            .sqrt(),
                    )
                })
                .filter(|(_, d)| *d < 0.5)
                .min_by(|x, y| x.1.total_cmp(&y.1));
            match best {
                Some((i, _)) => {
                    matched[i] = true;
                    tp += 1;
                    let id = confirmed[i].id;
                    if ids[w].is_some_and(|old| old != id) {
                        switches += 1;
                    }
                    ids[w] = Some(id);
                }
                None => fneg += 1,
            }
        }
        fp += matched.iter().filter(|m| !**m).count();
        if std::env::var("HOST_TEST_DEBUG").is_ok() && matched.iter().any(|m| !*m) {
            eprintln!(
                "frame {k}: truths {:?}",
                truths.iter().map(|p| (p.x, p.y)).collect::<Vec<_>>()
            );
            for t in &confirmed {
                eprintln!(
                    "   track {} at {:?} views {} hits {}",
                    t.id, t.position_m, t.views, t.hits
                );
            }
        }
    }
    let recall = tp as f64 / (tp + fneg) as f64;
    let precision = tp as f64 / (tp + fp) as f64;
    println!("id switches {switches}, recall {recall:.4}, precision {precision:.4}");
    assert_eq!(switches, 0, "identity switches");
    assert!(recall >= 0.98, "recall {recall}");
    assert!(precision >= 0.98, "precision {precision}");
}
