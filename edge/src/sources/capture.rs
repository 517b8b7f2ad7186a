//! What a live camera source needs besides the device itself, kept free of the `v4l`
//! feature so it is tested everywhere:
//!
//! - [`MonoToUtc`]: driver timestamps (CLOCK_MONOTONIC, taken when the sensor finished the
//!   frame) → UTC microseconds through a sampled monotonic/realtime offset, re-sampled so an
//!   NTP step of the wall clock is followed within [`MonoToUtc::RESAMPLE_US`];
//! - [`DropOldest`]: the hand-over between the capture thread and the consumer, bounded, that
//!   drops the *oldest* undecoded buffer when full (counted), so the consumer always gets the
//!   freshest frames and never spends time decoding one that will be thrown away;
//! - [`check_negotiated_size`]: the size the driver agreed to against the one asked for (the
//!   calibration's), checked when the stream starts.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::Duration;

/// Maps a monotonic clock to UTC by an offset sampled from both clocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MonoToUtc {
    /// UTC µs − monotonic µs at the last sample.
    offset_us: i64,
    /// Monotonic µs of the last sample.
    sampled_mono_us: i64,
    /// Half the time the sample took (how far off the offset can be), µs.
    uncertainty_us: i64,
}

impl MonoToUtc {
    /// The offset is sampled again when it is older than this (1 s).
    pub const RESAMPLE_US: i64 = 1_000_000;
    /// A driver timestamp further than this from now (10 s) is taken for broken, and the
    /// dequeue time used instead.
    pub const MAX_AGE_US: i64 = 10_000_000;

    /// Samples the offset: monotonic before and after one UTC reading, the UTC reading taken
    /// as made at the midpoint. `mono_us` and `utc_us` read the clocks.
    pub fn sample(mono_us: &mut impl FnMut() -> i64, utc_us: &mut impl FnMut() -> u64) -> Self {
        let before = mono_us();
        let utc = utc_us() as i64;
        let after = mono_us();
        let mid = before + (after - before) / 2;
        Self {
            offset_us: utc - mid,
            sampled_mono_us: mid,
            uncertainty_us: (after - before).max(0) / 2,
        }
    }

    /// UTC µs of a monotonic instant.
    pub fn utc_us(&self, mono_us: i64) -> u64 {
        (mono_us + self.offset_us).max(0) as u64
    }

    /// How far off the offset can be, µs.
    pub fn uncertainty_us(&self) -> i64 {
        self.uncertainty_us
    }

    /// Whether the sample is older than [`Self::RESAMPLE_US`] at `now_mono_us`.
    pub fn stale(&self, now_mono_us: i64) -> bool {
        now_mono_us - self.sampled_mono_us > Self::RESAMPLE_US
    }

    /// The capture time of a buffer: its driver timestamp `buffer_mono_us` when the driver
    /// says it is monotonic and it lies within [`Self::MAX_AGE_US`] before `now_mono_us`,
    /// else the dequeue time `now_mono_us` (`false` in the second value).
    pub fn capture_utc_us(&self, buffer_mono_us: Option<i64>, now_mono_us: i64) -> (u64, bool) {
        match buffer_mono_us {
            Some(t) if t <= now_mono_us && now_mono_us - t <= Self::MAX_AGE_US && t > 0 => {
                (self.utc_us(t), true)
            }
            _ => (self.utc_us(now_mono_us), false),
        }
    }
}

/// A bounded hand-over that drops the oldest item when full.
#[derive(Debug)]
pub struct DropOldest<T> {
    state: Mutex<State<T>>,
    ready: Condvar,
    capacity: usize,
}

#[derive(Debug)]
struct State<T> {
    items: VecDeque<T>,
    dropped: u64,
    closed: bool,
}

/// What [`DropOldest::pop_timeout`] found.
#[derive(Debug, PartialEq, Eq)]
pub enum Popped<T> {
    /// The oldest item still held.
    Item(T),
    /// Nothing came within the timeout.
    Timeout,
    /// The producer closed the hand-over and nothing is left.
    Closed,
}

impl<T> DropOldest<T> {
    /// A hand-over holding at most `capacity` (≥ 1) items.
    pub fn new(capacity: usize) -> Self {
        Self {
            state: Mutex::new(State {
                items: VecDeque::with_capacity(capacity.max(1)),
                dropped: 0,
                closed: false,
            }),
            ready: Condvar::new(),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State<T>> {
        // A panic while holding the lock leaves plain data: keep going with it.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Adds an item; when full, the oldest is dropped (and counted) first. Returns whether
    /// one was dropped.
    pub fn push(&self, item: T) -> bool {
        let mut s = self.lock();
        let dropped = if s.items.len() >= self.capacity {
            s.items.pop_front();
            s.dropped += 1;
            true
        } else {
            false
        };
        s.items.push_back(item);
        drop(s);
        self.ready.notify_one();
        dropped
    }

    /// Marks the producer gone; the consumer gets what is left, then [`Popped::Closed`].
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Takes the oldest item held, waiting at most `timeout` for one.
    pub fn pop_timeout(&self, timeout: Duration) -> Popped<T> {
        let s = self.lock();
        let (mut s, _) = self
            .ready
            .wait_timeout_while(s, timeout, |s| s.items.is_empty() && !s.closed)
            .unwrap_or_else(|p| p.into_inner());
        match s.items.pop_front() {
            Some(item) => Popped::Item(item),
            None if s.closed => Popped::Closed,
            None => Popped::Timeout,
        }
    }

    /// Items dropped so far.
    pub fn dropped(&self) -> u64 {
        self.lock().dropped
    }
}

/// The negotiated size against the requested one: a camera that cannot deliver the size its
/// calibration was made at must not stream (its pixels would be read with the wrong
/// intrinsics).
pub fn check_negotiated_size(requested: (u32, u32), negotiated: (u32, u32)) -> Result<(), String> {
    if requested == negotiated {
        Ok(())
    } else {
        Err(format!(
            "the camera negotiated {}x{}, the settings and calibration ask for {}x{}; \
             choose a size the camera supports and calibrate at it",
            negotiated.0, negotiated.1, requested.0, requested.1
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn driver_timestamps_map_to_utc_through_the_offset() {
        // Monotonic reads 1000 then 1010 around a UTC reading of 5_000_000.
        let mut reads = [1000i64, 1010].into_iter();
        let map = MonoToUtc::sample(&mut || reads.next().unwrap(), &mut || 5_000_000);
        assert_eq!(map.uncertainty_us(), 5);
        // UTC of monotonic 1005 is 5_000_000; a frame captured 30 ms before it is 30 ms
        // earlier in UTC, however late it is dequeued.
        assert_eq!(map.utc_us(1005), 5_000_000);
        assert_eq!(map.capture_utc_us(Some(1005), 40_000), (5_000_000, true));
        // No driver timestamp, one in the future, or one far in the past: the dequeue time.
        assert_eq!(map.capture_utc_us(None, 2005), (5_001_000, false));
        assert_eq!(map.capture_utc_us(Some(3000), 2005), (5_001_000, false));
        assert!(
            !map.capture_utc_us(Some(1005), 1005 + MonoToUtc::MAX_AGE_US + 1)
                .1
        );
        assert!(!map.stale(1005 + MonoToUtc::RESAMPLE_US));
        assert!(map.stale(1006 + MonoToUtc::RESAMPLE_US));
    }

    #[test]
    fn drop_oldest_keeps_the_newest_and_counts() {
        let q = DropOldest::new(2);
        assert!(!q.push(1));
        assert!(!q.push(2));
        assert!(q.push(3)); // 1 dropped
        assert_eq!(q.dropped(), 1);
        assert_eq!(q.pop_timeout(Duration::ZERO), Popped::Item(2));
        assert_eq!(q.pop_timeout(Duration::ZERO), Popped::Item(3));
        assert_eq!(q.pop_timeout(Duration::from_millis(5)), Popped::Timeout);
        q.push(4);
        q.close();
        assert_eq!(q.pop_timeout(Duration::ZERO), Popped::Item(4));
        assert_eq!(q.pop_timeout(Duration::from_secs(5)), Popped::Closed);
    }

    #[test]
    fn a_waiting_consumer_is_woken_by_a_push() {
        let q = Arc::new(DropOldest::new(2));
        let p = q.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            p.push(7u32);
        });
        assert_eq!(q.pop_timeout(Duration::from_secs(5)), Popped::Item(7));
        t.join().unwrap();
    }

    #[test]
    fn a_size_the_camera_changed_is_refused() {
        assert!(check_negotiated_size((1920, 1080), (1920, 1080)).is_ok());
        let err = check_negotiated_size((1920, 1080), (1280, 720)).unwrap_err();
        assert!(
            err.contains("1280x720") && err.contains("1920x1080"),
            "{err}"
        );
    }
}
