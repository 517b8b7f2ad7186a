//! CLI subcommands `detect`, `heat`, `fuse` (placeholder until their owner lands them).

/// The one-shot image commands.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Detect objects in an image with a YOLO ONNX model.
    Detect {},
}

/// Runs the subcommand.
pub fn run(_cmd: Command) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
