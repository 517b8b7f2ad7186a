//! Frame rendering and ground-truth detection cost per frame on the calm scenario's cameras
//! (prints figures; run with `cargo bench -p hil-sim --bench render`).

use std::path::Path;
use std::time::Instant;

use hil_sim::render::{Renderer, View};
use hil_sim::rig::build_rigs;
use hil_sim::scenario::Scenario;
use hil_sim::world::World;

fn main() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/calm.toml");
    let scenario = match Scenario::load(&path) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(1);
        }
    };
    let world = World::new(&scenario);
    let rig = &build_rigs(&scenario)[0];
    let t0 = Instant::now();
    let rgb = Renderer::new_rgb(View::new(rig.rgb, rig.site_from_rgb), &scenario.site);
    let t1 = Instant::now();
    let ir = Renderer::new_ir(View::new(rig.ir, rig.site_from_ir), &scenario.site);
    let t2 = Instant::now();
    println!(
        "background RGB {}x{}: {:.1} ms",
        rig.rgb.width,
        rig.rgb.height,
        (t1 - t0).as_secs_f64() * 1e3
    );
    println!(
        "background IR  {}x{}: {:.1} ms",
        rig.ir.width,
        rig.ir.height,
        (t2 - t1).as_secs_f64() * 1e3
    );
    let n = 20;
    let t = Instant::now();
    for k in 0..n {
        let actors = world.state_at(k as f64 * 0.2);
        std::hint::black_box(rgb.render_rgb(&actors, k));
    }
    println!(
        "render RGB frame: {:.2} ms",
        t.elapsed().as_secs_f64() * 1e3 / n as f64
    );
    let t = Instant::now();
    for k in 0..n {
        let actors = world.state_at(k as f64 * 0.2);
        std::hint::black_box(ir.render_ir(&actors, k));
    }
    println!(
        "render IR frame: {:.2} ms",
        t.elapsed().as_secs_f64() * 1e3 / n as f64
    );
    let stage = match edge::stages::UndistortStage::new(&rig.rgb, 0.0) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(1);
        }
    };
    let img = rgb.render_rgb(&world.state_at(1.0), 1);
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(stage.apply(&img));
    }
    println!(
        "edge undistort RGB (reference): {:.2} ms",
        t.elapsed().as_secs_f64() * 1e3 / n as f64
    );
}
