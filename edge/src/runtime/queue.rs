//! A bounded blocking queue that never blocks the producer: when full, the oldest item is
//! dropped (and counted), so capture keeps running however slow the consumer is.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Outcome of [`DropOldestQueue::pop_timeout`].
#[derive(Debug, PartialEq, Eq)]
pub enum Pop<T> {
    /// The oldest waiting item.
    Item(T),
    /// Nothing arrived within the timeout.
    Timeout,
    /// The queue is closed and empty.
    Closed,
}

#[derive(Debug)]
struct Inner<T> {
    items: VecDeque<T>,
    closed: bool,
}

/// Bounded multi-producer multi-consumer queue with drop-oldest overflow.
#[derive(Debug)]
pub struct DropOldestQueue<T> {
    inner: Mutex<Inner<T>>,
    ready: Condvar,
    capacity: usize,
    pushed: AtomicU64,
    dropped: AtomicU64,
}

impl<T> DropOldestQueue<T> {
    /// A queue holding at most `capacity` items (at least 1).
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            inner: Mutex::new(Inner {
                items: VecDeque::with_capacity(capacity),
                closed: false,
            }),
            ready: Condvar::new(),
            capacity,
            pushed: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner<T>> {
        // A panic while holding the lock leaves only a VecDeque behind, which is still valid.
        self.inner
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Appends `item`; when full, drops the oldest item and returns it. Pushing to a closed
    /// queue returns the item itself (nobody will read it).
    pub fn push(&self, item: T) -> Option<T> {
        self.push_replacing(item, |_| true)
    }

    /// Appends `item`; when full, drops the oldest queued item for which `prefer_drop` is
    /// true (or the oldest of all if none is), and returns it. Lets one fast source lose its
    /// own frames instead of a slow source's.
    pub fn push_replacing(&self, item: T, prefer_drop: impl Fn(&T) -> bool) -> Option<T> {
        let mut inner = self.lock();
        if inner.closed {
            return Some(item);
        }
        self.pushed.fetch_add(1, Ordering::Relaxed);
        let mut evicted = None;
        if inner.items.len() >= self.capacity {
            let index = inner.items.iter().position(&prefer_drop).unwrap_or(0);
            evicted = inner.items.remove(index);
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
        inner.items.push_back(item);
        drop(inner);
        self.ready.notify_one();
        evicted
    }

    /// Takes the oldest item, waiting at most `timeout` for one.
    pub fn pop_timeout(&self, timeout: Duration) -> Pop<T> {
        let deadline = Instant::now() + timeout;
        let mut inner = self.lock();
        loop {
            if let Some(item) = inner.items.pop_front() {
                return Pop::Item(item);
            }
            if inner.closed {
                return Pop::Closed;
            }
            let now = Instant::now();
            if now >= deadline {
                return Pop::Timeout;
            }
            inner = match self.ready.wait_timeout(inner, deadline - now) {
                Ok((guard, _)) => guard,
                Err(poisoned) => poisoned.into_inner().0,
            };
        }
    }

    /// Takes the oldest item if one is waiting.
    pub fn try_pop(&self) -> Option<T> {
        self.lock().items.pop_front()
    }

    /// Closes the queue: consumers drain what is left, then get [`Pop::Closed`].
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Whether [`close`](Self::close) was called.
    pub fn is_closed(&self) -> bool {
        self.lock().closed
    }

    /// Items waiting now.
    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    /// Whether nothing is waiting.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Most items held at once.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Items pushed since creation (including those later dropped).
    pub fn pushed(&self) -> u64 {
        self.pushed.load(Ordering::Relaxed)
    }

    /// Items dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn overflow_drops_oldest_and_counts() {
        let q = DropOldestQueue::new(3);
        for i in 0..5 {
            q.push(i);
        }
        assert_eq!(q.dropped(), 2);
        assert_eq!(q.pushed(), 5);
        assert_eq!(q.pop_timeout(Duration::ZERO), Pop::Item(2));
        assert_eq!(q.try_pop(), Some(3));
        assert_eq!(q.try_pop(), Some(4));
        assert_eq!(q.pop_timeout(Duration::from_millis(1)), Pop::Timeout);
    }

    #[test]
    fn prefers_dropping_matching_items() {
        let q = DropOldestQueue::new(3);
        q.push(("ir", 0));
        q.push(("rgb", 1));
        q.push(("rgb", 2));
        let evicted = q.push_replacing(("rgb", 3), |item| item.0 == "rgb");
        assert_eq!(evicted, Some(("rgb", 1)));
        assert_eq!(q.try_pop(), Some(("ir", 0)));
    }

    #[test]
    fn close_wakes_consumer_after_drain() {
        let q = Arc::new(DropOldestQueue::new(2));
        q.push(7);
        let consumer = {
            let q = q.clone();
            std::thread::spawn(move || {
                let first = q.pop_timeout(Duration::from_secs(5));
                let second = q.pop_timeout(Duration::from_secs(5));
                (first, second)
            })
        };
        std::thread::sleep(Duration::from_millis(20));
        q.close();
        let (first, second) = consumer.join().unwrap();
        assert_eq!(first, Pop::Item(7));
        assert_eq!(second, Pop::Closed);
        assert_eq!(q.push(1), Some(1));
    }
}
