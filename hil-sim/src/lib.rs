//! The simulator as a library: scenarios, ground truth, rendering, virtual boxes, scoring.
//!
//! - [`scenario`]: the scenario file format (documented in `hil-sim/SCENARIOS.md`).
//! - [`world`]: actors and their ground truth as a pure function of time.
//! - [`rig`]: camera boxes, their calibrated cameras, true and surveyed poses.
//! - [`schedule`]: free-running cameras (when frame `k` was captured) and drifting box clocks.
//! - [`construction`]: the design model built over the run (`[[build]]`): true X_m/X_d, built solids.
//! - [`render`]: RGB and radiometric IR frames through the shared camera model.
//! - [`tag`]: frame tags burnt into RGB frames so the truth detector knows the instant.
//! - [`truth`], [`gt_detector`]: visibility, true boxes, the ground-truth detector.
//! - [`relay`]: fault-injecting TCP and pty relays that also count what crossed the wire.
//! - [`recording`]: protocol messages (and the scenario) in a `hil-sim record` MCAP file.
//! - [`replay`]: a recording's frames through the boxes' pipelines again, compared with
//!   the recorded reports.
//! - [`sitegen`]: the host's `site.toml` generated from a scenario.
//! - [`score`]: RMSE, identity switches, recall/precision, heat-source error.
//! - [`progress_score`]: per-element progress, states, unobserved elements, Eq. 32 against the truth.
//! - [`report`]: the report JSON. [`sim`]: runs a scenario end to end through edge and host.
//! - `*_cmd`: the CLI subcommands ([`run_cmd`], [`live_cmd`], [`record_cmd`], [`replay_cmd`]); main.rs only dispatches.

pub mod construction;
pub mod detection_log;
pub mod gt_detector;
pub mod inventory_score;
pub mod live_cmd;
pub mod progress_score;
pub mod record_cmd;
pub mod recording;
pub mod recovery;
pub mod relay;
pub mod render;
pub mod replay;
pub mod replay_cmd;
pub mod report;
pub mod rig;
pub mod run_cmd;
pub mod scenario;
pub mod schedule;
pub mod score;
pub mod sim;
pub mod sitegen;
pub mod tag;
pub mod truth;
pub mod world;
