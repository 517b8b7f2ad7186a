//! `edge self-check`: what a technician (and the package check in CI) runs on an installed
//! box before starting the service. It loads ONNX Runtime from the path the unit gives and,
//! with `--config` and `--key`, everything `edge run` loads before it starts (site file, key,
//! detector model, privacy masks), without opening a camera or the link to the host.

use std::path::{Path, PathBuf};

use anyhow::Context;

/// Where the package installs ONNX Runtime; the unit sets `ORT_DYLIB_PATH` to it.
pub const PACKAGED_ORT: &str = "/usr/lib/site-vision/onnxruntime/libonnxruntime.so";

/// Arguments of `edge self-check`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// This box's part of the site, as the service reads it (the unit's is
    /// /etc/site-vision/box.toml).
    #[arg(long, value_name = "FILE", requires = "key")]
    pub config: Option<PathBuf>,
    /// This box's key file (the unit's is /etc/site-vision/box.key).
    #[arg(long, value_name = "FILE", requires = "config")]
    pub key: Option<PathBuf>,
}

/// Runs `edge self-check`: prints one line per check, fails on the first that fails.
pub fn run(args: Args) -> anyhow::Result<()> {
    println!(
        "edge {} ({}-{})",
        env!("CARGO_PKG_VERSION"),
        std::env::consts::ARCH,
        std::env::consts::OS
    );
    // The service gets ORT_DYLIB_PATH from its unit; a technician's shell usually has none.
    if std::env::var_os("ORT_DYLIB_PATH").is_none() && Path::new(PACKAGED_ORT).is_file() {
        std::env::set_var("ORT_DYLIB_PATH", PACKAGED_ORT);
    }
    crate::detect::load_runtime().context("loading ONNX Runtime (the detector needs it)")?;
    let ort = std::env::var_os("ORT_DYLIB_PATH").unwrap_or_default();
    println!("ONNX Runtime: loaded from {}", Path::new(&ort).display());
    let (Some(config), Some(key)) = (args.config, args.key) else {
        println!("box files: not checked (give --config and --key)");
        return Ok(());
    };
    let run_args = crate::run_cmd::Args {
        config,
        key,
        device: None,
        buffer_dir: None,
        host: None,
        duration_s: None,
        made_log: None,
    };
    let (device, spec) = crate::run_cmd::prepare(&run_args)?;
    let model = match &device.edge.model {
        Some(m) => format!("detector {} loaded", m.display()),
        None => "no detector configured".to_string(),
    };
    println!(
        "box {} ({}): site file {}, key {}, {model}, {} camera source(s): ready to run",
        device.id,
        device.name,
        run_args.config.display(),
        run_args.key.display(),
        spec.sources.len()
    );
    Ok(())
}
