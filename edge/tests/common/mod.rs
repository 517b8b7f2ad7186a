//! Helpers shared by the edge's integration tests.

use std::process::Command;

/// The `edge` binary as a command. In a cross test run (scripts/test-aarch64: the tests run
/// under qemu-aarch64, named by `CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER`) the test
/// process cannot exec an aarch64 binary itself (no binfmt handler), so the binary goes through
/// the same runner; everywhere else it is executed directly.
pub fn edge_command() -> Command {
    let bin = env!("CARGO_BIN_EXE_edge");
    if cfg!(target_arch = "aarch64") {
        if let Ok(runner) = std::env::var("CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER") {
            let mut parts = runner.split_whitespace();
            if let Some(program) = parts.next() {
                let mut cmd = Command::new(program);
                cmd.args(parts).arg(bin);
                return cmd;
            }
        }
    }
    Command::new(bin)
}
