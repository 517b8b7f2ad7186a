//! When each frame is captured, and what each box's clock says: the one place that maps
//! "frame `k` of camera `c` of box `b`" to the true instant it shows, and a true instant to
//! the box's clock reading.
//!
//! Real boxes are free-running: every camera (RGB and IR of every box) has its own
//! [`CameraSchedule`] — a phase uniform in one frame period, a true period that differs from
//! the nominal one by a small rate error, and a per-frame Gaussian jitter of the capture
//! instant — and every box has a [`BoxClock`] that reads true time + offset + drift · t.
//! All of it is drawn from the scenario seed (same seed, same schedule), and the jitter of
//! frame `k` is a pure function of `(seed, k)`, so the ground-truth detector, which only
//! knows the frame index it reads from the tag, finds the same instant the renderer used.

use std::sync::atomic::{AtomicI64, Ordering};

use protocol::time::{Clock, SharedClock};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::scenario::{CameraName, PhaseMode, Scenario};

/// Largest jitter of one frame, as a share of the period (keeps frames in order).
const MAX_JITTER_PERIODS: f64 = 0.45;

/// The capture schedule of one free-running camera, simulated seconds since the start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSchedule {
    /// Offset of the frame train, seconds (0 when aligned; else uniform in one period).
    pub phase_s: f64,
    /// True frame period, seconds: nominal `1 / fps` × (1 + rate error).
    pub period_s: f64,
    /// σ of each frame's capture instant about `phase_s + k · period_s`, seconds.
    pub jitter_sigma_s: f64,
    /// Seed of the per-frame jitter.
    jitter_seed: u64,
}

impl CameraSchedule {
    /// A camera capturing exactly at `k / fps` (no phase, rate error or jitter).
    pub fn aligned(fps: f64) -> Self {
        Self {
            phase_s: 0.0,
            period_s: 1.0 / fps,
            jitter_sigma_s: 0.0,
            jitter_seed: 0,
        }
    }

    /// The schedule of `camera` of box `box_id` in `scenario` (deterministic in its seed).
    pub fn for_camera(scenario: &Scenario, box_id: u16, camera: CameraName) -> Self {
        let c = &scenario.cameras;
        let fps = match camera {
            CameraName::Rgb => c.rgb_fps,
            CameraName::Ir => c.ir_fps,
        };
        let nominal_s = 1.0 / fps;
        let cam_bit = match camera {
            CameraName::Rgb => 0u64,
            CameraName::Ir => 1u64,
        };
        let mut rng = rng_for(
            scenario.seed,
            CAMERA_SCHEDULE,
            ((box_id as u64) << 1) | cam_bit,
        );
        let u: f64 = rng.random_range(0.0..1.0);
        let rate_error = normal(&mut rng) * c.rate_error_ppm * 1e-6;
        let jitter_seed = rng.random::<u64>();
        let period_s = nominal_s * (1.0 + rate_error);
        Self {
            phase_s: match c.phase {
                PhaseMode::Random => u * period_s,
                PhaseMode::Aligned => 0.0,
            },
            period_s,
            jitter_sigma_s: c.frame_jitter_ms * 1e-3,
            jitter_seed,
        }
    }

    /// The true instant frame `k` shows (frames are numbered from 1), simulated seconds.
    pub fn true_time_s(&self, k: u64) -> f64 {
        self.phase_s + k as f64 * self.period_s + self.jitter_s(k)
    }

    /// The jitter of frame `k`, seconds (a pure function of the seed and `k`).
    fn jitter_s(&self, k: u64) -> f64 {
        if self.jitter_sigma_s == 0.0 {
            return 0.0;
        }
        let mut rng = rng_for(self.jitter_seed, FRAME_JITTER, k);
        let limit = MAX_JITTER_PERIODS * self.period_s;
        (normal(&mut rng) * self.jitter_sigma_s).clamp(-limit, limit)
    }
}

/// Both cameras' schedules and the clock drift of one box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxTiming {
    pub rgb: CameraSchedule,
    pub ir: CameraSchedule,
    /// The box clock's drift, parts per million (positive: the box clock runs fast).
    pub clock_drift_ppm: f64,
}

impl BoxTiming {
    /// The timing of box `box_id` in `scenario` (deterministic in its seed; a
    /// `[[boxes]] clock_drift_ppm` overrides the drawn drift).
    pub fn for_box(scenario: &Scenario, box_id: u16) -> Self {
        let mut rng = rng_for(scenario.seed, BOX_DRIFT, box_id as u64);
        let drawn = normal(&mut rng) * scenario.cameras.clock_drift_ppm;
        Self {
            rgb: CameraSchedule::for_camera(scenario, box_id, CameraName::Rgb),
            ir: CameraSchedule::for_camera(scenario, box_id, CameraName::Ir),
            clock_drift_ppm: scenario.box_spec(box_id).clock_drift_ppm.unwrap_or(drawn),
        }
    }

    /// The schedule of one camera.
    pub fn camera(&self, camera: CameraName) -> &CameraSchedule {
        match camera {
            CameraName::Rgb => &self.rgb,
            CameraName::Ir => &self.ir,
        }
    }
}

/// A box's clock: the true (simulator) clock + a settable offset (constant error, jumps) +
/// a drift proportional to the time since the run started. Everything on the box reads it
/// (the edge runtime's Hello, health and ack bookkeeping, and the capture stamps).
#[derive(Debug)]
pub struct BoxClock {
    /// The true clock.
    pub inner: SharedClock,
    /// True UTC µs at which the drift is zero (the run's start).
    pub start_us: u64,
    /// Constant error plus every jump so far, µs.
    pub offset_us: AtomicI64,
    /// Drift, parts per million.
    pub drift_ppm: f64,
}

impl BoxClock {
    /// A clock off by `offset_us` and drifting `drift_ppm` from `start_us` on.
    pub fn new(inner: SharedClock, start_us: u64, offset_us: i64, drift_ppm: f64) -> Self {
        Self {
            inner,
            start_us,
            offset_us: AtomicI64::new(offset_us),
            drift_ppm,
        }
    }

    /// What this clock reads at the true instant `true_us` (UTC µs).
    pub fn at_true_us(&self, true_us: u64) -> u64 {
        let since_s = (true_us as f64 - self.start_us as f64) / 1e6;
        let drift_us = (self.drift_ppm * since_s).round() as i64;
        let off = self.offset_us.load(Ordering::Relaxed);
        (true_us as i64 + off + drift_us).max(0) as u64
    }
}

impl Clock for BoxClock {
    fn now_us(&self) -> u64 {
        self.at_true_us(self.inner.now_us())
    }
}

/// A generator for one (seed, purpose, item) triple: the three words make the 256-bit key,
/// so no two triples share a stream (XOR-mixing small ids into the seed would).
pub fn rng_for(seed: u64, purpose: u64, item: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&purpose.to_le_bytes());
    key[16..24].copy_from_slice(&item.to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

/// Purpose words of [`rng_for`].
const CAMERA_SCHEDULE: u64 = 0x7363_6865_6400_0001;
const BOX_DRIFT: u64 = 0x6472_6966_7400_0002;
const FRAME_JITTER: u64 = 0x6a69_7474_6572_0003;

/// One standard normal draw (Box–Muller).
pub fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(1e-12..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;
    use std::sync::Arc;

    fn scenario(extra: &str) -> Scenario {
        Scenario::from_toml(
            &format!(
                r#"
name = "sched"
seed = 42
duration_s = 10.0
[site]
size_m = [20.0, 16.0]
[cameras]
count = 8
rgb = {{ width = 64, height = 48, hfov_deg = 75.0 }}
ir = {{ width = 32, height = 24, hfov_deg = 50.0 }}
rgb_fps = 5.0
ir_fps = 4.0
{extra}
"#
            ),
            Path::new("sched.toml"),
        )
        .unwrap()
    }

    #[test]
    fn defaults_are_free_running_and_deterministic() {
        let s = scenario("");
        let a: Vec<BoxTiming> = (1..=8).map(|b| BoxTiming::for_box(&s, b)).collect();
        let b: Vec<BoxTiming> = (1..=8).map(|b| BoxTiming::for_box(&s, b)).collect();
        assert_eq!(a, b, "same seed, same schedule");
        for t in &a {
            for (c, fps) in [(&t.rgb, 5.0), (&t.ir, 4.0)] {
                let nominal = 1.0 / fps;
                assert!((0.0..c.period_s).contains(&c.phase_s));
                assert!(((c.period_s - nominal) / nominal).abs() < 5.0 * 300e-6);
                assert_eq!(c.jitter_sigma_s, 3e-3);
                // Frames stay in order and near their regular slots.
                for k in 1..200u64 {
                    let (t0, t1) = (c.true_time_s(k), c.true_time_s(k + 1));
                    assert!(t1 > t0);
                    assert!((t0 - c.phase_s - k as f64 * c.period_s).abs() < 0.02);
                }
                assert_eq!(c.true_time_s(17), c.true_time_s(17), "pure in k");
            }
            assert!(t.clock_drift_ppm.abs() < 100.0);
        }
        // Phases differ between cameras (free-running), and the seed moves them.
        let phases: Vec<f64> = a.iter().map(|t| t.rgb.phase_s).collect();
        assert!(phases.windows(2).any(|w| (w[0] - w[1]).abs() > 1e-3));
        let mut other = s.clone();
        other.seed ^= 1;
        assert_ne!(BoxTiming::for_box(&other, 1), a[0]);
    }

    #[test]
    fn jitter_and_rate_error_have_the_configured_spread() {
        let s = scenario("frame_jitter_ms = 4.0\nrate_error_ppm = 500.0\nclock_drift_ppm = 30.0");
        let mut jitters = Vec::new();
        let mut rates = Vec::new();
        let mut drifts = Vec::new();
        for seed in 0..40u64 {
            let mut s = s.clone();
            s.seed = seed;
            for b in 1..=8 {
                let t = BoxTiming::for_box(&s, b);
                drifts.push(t.clock_drift_ppm);
                for (c, fps) in [(&t.rgb, 5.0), (&t.ir, 4.0)] {
                    rates.push((c.period_s * fps - 1.0) * 1e6);
                    for k in 1..20u64 {
                        jitters.push((c.true_time_s(k) - c.phase_s - k as f64 * c.period_s) * 1e3);
                    }
                }
            }
        }
        let sd = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        assert!(
            (sd(&jitters) - 4.0).abs() < 0.2,
            "jitter σ {}",
            sd(&jitters)
        );
        assert!((sd(&rates) - 500.0).abs() < 50.0, "rate σ {}", sd(&rates));
        assert!((sd(&drifts) - 30.0).abs() < 5.0, "drift σ {}", sd(&drifts));
    }

    #[test]
    fn aligned_without_errors_is_the_old_schedule() {
        let s = scenario(
            "phase = \"aligned\"\nframe_jitter_ms = 0.0\nrate_error_ppm = 0.0\nclock_drift_ppm = 0.0",
        );
        let t = BoxTiming::for_box(&s, 3);
        for (got, want) in [
            (t.rgb, CameraSchedule::aligned(5.0)),
            (t.ir, CameraSchedule::aligned(4.0)),
        ] {
            assert_eq!(
                (got.phase_s, got.period_s, got.jitter_sigma_s),
                (want.phase_s, want.period_s, want.jitter_sigma_s)
            );
        }
        assert_eq!(t.clock_drift_ppm, 0.0);
        assert_eq!(t.rgb.true_time_s(10), 2.0);
    }

    #[test]
    fn box_override_sets_the_drift() {
        let s = scenario("[[boxes]]\nid = 2\nclock_drift_ppm = -45.0");
        assert_eq!(BoxTiming::for_box(&s, 2).clock_drift_ppm, -45.0);
    }

    #[test]
    fn box_clock_adds_offset_and_drift() {
        #[derive(Debug)]
        struct Fixed(u64);
        impl Clock for Fixed {
            fn now_us(&self) -> u64 {
                self.0
            }
        }
        let start = 1_000_000_000u64;
        let now = start + 100_000_000; // 100 s in
        let clock = BoxClock::new(Arc::new(Fixed(now)), start, -2_000, 20.0);
        // 20 ppm over 100 s = 2 ms fast, offset 2 ms slow.
        assert_eq!(clock.now_us(), now);
        assert_eq!(clock.at_true_us(start), start - 2_000);
        clock.offset_us.fetch_add(500_000, Ordering::Relaxed);
        assert_eq!(clock.now_us(), now + 500_000);
    }
}
