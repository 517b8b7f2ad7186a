//! Peak resident memory and throughput of `edge run` with one 1920×1080 RGB and one
//! 640×512 16-bit IR source, streaming to an in-process minimal host over 127.0.0.1.
//!
//! `cargo bench -p edge --bench runtime_memory` (add `eval "$(scripts/setup)"` first to run
//! the YOLOX-nano detector through ONNX Runtime as well). Environment: `MEM_SECONDS`
//! (default 20), `MEM_RGB_FPS` (default 10), `MEM_IR_FPS` (default 9).
//!
//! Prints the child's VmHWM (read by `edge run` from /proc/self/status at exit), reports
//! received by the host, and reports per second.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use protocol::link::LinkListener;
use protocol::session::host_handshake;
use protocol::time::{SharedClock, SystemClock};
use protocol::{Ack, Message};

fn env_or(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn write_inputs(dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir.join("rgb"))?;
    std::fs::create_dir_all(dir.join("ir"))?;
    let rgb = image::RgbImage::from_fn(1920, 1080, |x, y| {
        image::Rgb([
            (x % 256) as u8,
            (y % 256) as u8,
            ((x / 8 + y / 8) % 256) as u8,
        ])
    });
    rgb.save(dir.join("rgb/frame.png"))?;
    let ir = edge::frame::Gray16Image::from_fn(640, 512, |x, y| {
        let hot = (300..340).contains(&x) && (200..240).contains(&y);
        image::Luma([if hot {
            35_315
        } else {
            29_815 + (x % 50) as u16
        }])
    });
    ir.save(dir.join("ir/frame.png"))?;
    Ok(())
}

fn site_toml(dir: &Path, addr: &str, rgb_fps: f64, ir_fps: f64, model: Option<&Path>) -> String {
    let model_line = model
        .map(|m| format!("model = \"{}\"\n", m.display()))
        .unwrap_or_default();
    format!(
        r#"[site]
id = "bench"
origin_lat_deg = 47.0
origin_lon_deg = 8.0

[[devices]]
id = 1
name = "bench-box"
link = {{ tcp = "{addr}" }}

[devices.rgb]
width = 1920
height = 1080
fx = 1400.0
fy = 1400.0
cx = 959.5
cy = 539.5
k1 = -0.12
k2 = 0.03
p1 = 0.0
p2 = 0.0
k3 = 0.0
position_m = [0.0, 0.0, 6.0]

[devices.ir]
width = 640
height = 512
fx = 620.0
fy = 620.0
cx = 319.5
cy = 255.5
k1 = 0.0
k2 = 0.0
p1 = 0.0
p2 = 0.0
k3 = 0.0
position_m = [0.05, 0.0, 6.0]

[devices.edge]
{model_line}buffer_dir = "{buffer}"

[devices.edge.rgb]
kind = "images"
path = "{rgb}"
fps = {rgb_fps}

[devices.edge.ir]
kind = "images"
path = "{ir}"
fps = {ir_fps}
"#,
        buffer = dir.join("buffer").display(),
        rgb = dir.join("rgb").display(),
        ir = dir.join("ir").display(),
    )
}

fn main() -> anyhow::Result<()> {
    // `cargo bench` passes `--bench`; nothing else to parse.
    let seconds = env_or("MEM_SECONDS", 20.0);
    let rgb_fps = env_or("MEM_RGB_FPS", 10.0);
    let ir_fps = env_or("MEM_IR_FPS", 9.0);
    let dir = std::env::temp_dir().join(format!("edge-runtime-mem-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    write_inputs(&dir)?;
    let model =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../testdata/models/yolox_nano.onnx");
    let with_model = std::env::var_os("ORT_DYLIB_PATH").is_some() && model.exists();

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let received = Arc::new(AtomicU64::new(0));
    let addr = runtime.block_on(async {
        let listener = LinkListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?.to_string();
        let received = received.clone();
        tokio::spawn(async move {
            let keys = site::keys::derived_host_keys(0, [1]);
            let clock: SharedClock = Arc::new(SystemClock);
            while let Ok(link) = listener.accept().await {
                let Ok((_hello, session)) = host_handshake(link, &keys, |_| None, &clock).await
                else {
                    continue;
                };
                let (mut tx, mut rx) = (session.tx, session.rx);
                while let Ok(msg) = rx.recv().await {
                    if let Message::FrameReport(r) = msg {
                        received.fetch_add(1, Ordering::Relaxed);
                        let ack = Ack {
                            seq: r.seq,
                            host_time_us: clock.now_us(),
                        };
                        if tx.send(&Message::Ack(ack)).await.is_err() {
                            break;
                        }
                    }
                }
            }
        });
        anyhow::Ok(addr)
    })?;
    let site = dir.join("site.toml");
    std::fs::write(
        &site,
        site_toml(
            &dir,
            &addr,
            rgb_fps,
            ir_fps,
            with_model.then_some(model.as_path()),
        ),
    )?;

    let key = site.with_extension("key");
    site::keys::write_derived_box_key(0, 1, &key)?;
    let output = Command::new(env!("CARGO_BIN_EXE_edge"))
        .args(["run", "--config"])
        .arg(&site)
        .arg("--key")
        .arg(&key)
        .args(["--device", "1", "--duration-s", &seconds.to_string()])
        .env("RUST_LOG", "warn")
        .output()?;
    let stdout = String::from_utf8_lossy(&output.stdout);
    if !output.status.success() {
        anyhow::bail!(
            "edge run failed: {}\n{}",
            output.status,
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let peak = stdout
        .lines()
        .find_map(|l| l.strip_prefix("peak resident memory (VmHWM): "))
        .unwrap_or("unknown");
    let got = received.load(Ordering::Relaxed);
    println!(
        "edge run, 1920x1080 RGB @ {rgb_fps} fps + 640x512 Y16 IR @ {ir_fps} fps for {seconds} s"
    );
    println!(
        "  detector: {}",
        if with_model {
            "yolox_nano.onnx via ONNX Runtime (1 thread)"
        } else {
            "none (set ORT_DYLIB_PATH: eval \"$(scripts/setup)\")"
        }
    );
    println!("  peak resident memory (VmHWM): {peak}");
    println!(
        "  reports received by the host: {got} ({:.1}/s)",
        got as f64 / seconds
    );
    println!(
        "  {}",
        stdout
            .lines()
            .find(|l| l.starts_with("box 1:"))
            .unwrap_or("")
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
