//! Time as the protocol speaks it: UTC microseconds, read through a [`Clock`] so that the
//! simulator can run edge and host faster than real time, offset a box's clock, or make it
//! jump.

use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// A source of UTC microseconds.
pub trait Clock: Send + Sync + std::fmt::Debug {
    /// Current time, UTC microseconds since the Unix epoch.
    fn now_us(&self) -> u64;
}

/// Shared handle to a clock.
pub type SharedClock = Arc<dyn Clock>;

/// The machine's wall clock.
#[derive(Debug, Default, Clone, Copy)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now_us(&self) -> u64 {
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_micros() as u64)
            .unwrap_or(0)
    }
}

/// A clock that starts at `start_us` and runs `speed` times faster than real time (the
/// simulator's clock), plus a settable offset to emulate a box whose clock is off or jumps.
#[derive(Debug)]
pub struct ScaledClock {
    start_us: u64,
    origin: Instant,
    speed: f64,
    offset_us: std::sync::atomic::AtomicI64,
}

impl ScaledClock {
    /// A clock reading `start_us` now and advancing `speed` µs per real µs.
    pub fn new(start_us: u64, speed: f64) -> Self {
        Self {
            start_us,
            origin: Instant::now(),
            speed,
            offset_us: 0.into(),
        }
    }

    /// Sets the offset added to every reading (a clock error or jump), microseconds.
    pub fn set_offset_us(&self, offset_us: i64) {
        self.offset_us
            .store(offset_us, std::sync::atomic::Ordering::Relaxed);
    }

    /// How many times faster than real time this clock runs.
    pub fn speed(&self) -> f64 {
        self.speed
    }
}

impl Clock for ScaledClock {
    fn now_us(&self) -> u64 {
        let elapsed = self.origin.elapsed().as_secs_f64() * 1e6 * self.speed;
        let off = self.offset_us.load(std::sync::atomic::Ordering::Relaxed);
        (self.start_us as i64 + elapsed as i64 + off).max(0) as u64
    }
}

/// A clock that reads another clock plus a fixed offset (a box whose clock is wrong).
#[derive(Debug)]
pub struct OffsetClock {
    pub inner: SharedClock,
    pub offset_us: std::sync::atomic::AtomicI64,
}

impl Clock for OffsetClock {
    fn now_us(&self) -> u64 {
        let off = self.offset_us.load(std::sync::atomic::Ordering::Relaxed);
        (self.inner.now_us() as i64 + off).max(0) as u64
    }
}
