//! The site-office service as a library, so the `host` binary, the simulator and the tests
//! run the same code.
//!
//! - `ingest`: accepts boxes over TCP and serial (handshake, keys, dedup, acks, health).
//! - `timesync`: per-box clock offsets, jump detection, cross-box matching windows.
//! - `fusion`: rays, cross-camera association, triangulation, ground-plane fixes.
//! - `tracker`: 3D Kalman tracker with stable ids; machine operating state.
//! - `zones`, `inventory`, `heat`: events, static inventory (CSV/GeoJSON), heat sources.
//! - `store`: SQLite state. [`co2_cmd`]: `host co2 …`. `dashboard`, `record`: site-office view.

pub mod co2_cmd;
pub mod run_cmd;
