//! A small persistent pool for splitting one image's rows over threads: helper threads
//! started once and parked between frames, and work handed out in short row chunks from an
//! atomic counter, so the call ends when the work is done, not when the slowest of a fixed
//! split is (on a shared core a preempted helper's share is taken by the others).
//!
//! Spawning scoped threads per frame cost a thread stack each call (an allocation per frame)
//! and, with one band per thread, made every call wait for whichever thread the scheduler
//! ran last. Here a call allocates nothing; a helper that is not running when the work is
//! posted simply finds no chunk left. Calls from two threads at once do not wait for each
//! other: the second runs on its own thread alone.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard, OnceLock, TryLockError};

/// Helper threads the pool may have: more than any camera box's cores.
const MAX_HELPERS: usize = 15;

/// The work of one call: `chunks` pieces, `run(i)` does piece `i`.
#[derive(Clone, Copy)]
struct Job {
    /// The call's `&(dyn Fn(usize) + Sync)`, its lifetime erased. Sound because helpers only
    /// take it while it is posted, and [`Pool::run`] withdraws it and waits for every helper
    /// that took it before returning.
    run: *const (dyn Fn(usize) + Sync + 'static),
    chunks: usize,
}

// SAFETY: the pointee is `Sync` and outlives every use (see `Job::run`).
unsafe impl Send for Job {}

#[derive(Default)]
struct State {
    /// The posted job, `None` between calls.
    job: Option<Job>,
    /// Incremented per posted job, so a helper joins each job at most once.
    epoch: u64,
    /// Helpers that joined the current job and have not finished it.
    active: usize,
    /// Helpers wanted for the current job (the call's thread count − 1).
    wanted: usize,
}

/// The process-wide pool (started on first use, grown to the largest thread count asked).
struct Pool {
    state: Mutex<State>,
    /// Helpers wait here for a job.
    work: Condvar,
    /// The caller waits here for the helpers that joined to finish.
    done: Condvar,
    /// Next chunk to hand out in the current job.
    next: AtomicUsize,
    /// A helper's chunk panicked in the current job.
    panicked: AtomicBool,
    /// The first such panic's payload, raised again in the caller (its message is the
    /// diagnosis).
    payload: Mutex<Option<Box<dyn std::any::Any + Send>>>,
    /// Serialises callers: one job at a time (a concurrent caller runs alone).
    caller: Mutex<()>,
    /// Helper threads started so far.
    helpers: Mutex<usize>,
}

fn pool() -> &'static Pool {
    static POOL: OnceLock<Pool> = OnceLock::new();
    POOL.get_or_init(|| Pool {
        state: Mutex::new(State::default()),
        work: Condvar::new(),
        done: Condvar::new(),
        next: AtomicUsize::new(0),
        panicked: AtomicBool::new(false),
        payload: Mutex::new(None),
        caller: Mutex::new(()),
        helpers: Mutex::new(0),
    })
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Pool {
    /// Starts helpers up to `n` (fewer if the system refuses threads: the callers then do
    /// more of the work themselves). Returns how many there are.
    fn ensure_helpers(&'static self, n: usize) -> usize {
        let mut started = lock(&self.helpers);
        while *started < n.min(MAX_HELPERS) {
            let spawned = std::thread::Builder::new()
                .name(format!("resample-{}", *started))
                .spawn(move || self.helper());
            if spawned.is_err() {
                break;
            }
            *started += 1;
        }
        *started
    }

    /// A helper's life: join each posted job it is wanted for, take chunks until none is
    /// left, report done.
    fn helper(&self) {
        let mut seen = 0u64;
        loop {
            let job = {
                let mut s = lock(&self.state);
                loop {
                    if let Some(job) = s.job {
                        if s.epoch != seen && s.active < s.wanted {
                            seen = s.epoch;
                            s.active += 1;
                            break job;
                        }
                    }
                    s = self.work.wait(s).unwrap_or_else(|e| e.into_inner());
                }
            };
            // SAFETY: the job stays valid until `active` is back to 0 (see `Job::run`).
            let run = unsafe { &*job.run };
            let result = catch_unwind(AssertUnwindSafe(|| self.take_chunks(run, job.chunks)));
            if let Err(payload) = result {
                self.panicked.store(true, Ordering::Relaxed);
                lock(&self.payload).get_or_insert(payload);
            }
            let mut s = lock(&self.state);
            s.active -= 1;
            if s.active == 0 {
                self.done.notify_all();
            }
        }
    }

    fn take_chunks(&self, run: &(dyn Fn(usize) + Sync), chunks: usize) {
        loop {
            let i = self.next.fetch_add(1, Ordering::Relaxed);
            if i >= chunks {
                return;
            }
            run(i);
        }
    }
}

/// Runs `run(0) … run(chunks − 1)` on the calling thread and up to `threads − 1` pool
/// helpers, each chunk exactly once, and returns when all are done. `run` must be safe to
/// call for different chunks at the same time. A panic in a chunk is raised again here.
pub fn run_chunks(threads: usize, chunks: usize, run: &(dyn Fn(usize) + Sync)) {
    if threads <= 1 || chunks <= 1 {
        (0..chunks).for_each(run);
        return;
    }
    let pool = pool();
    // Another call is using the pool (two pipelines at once): this one runs alone.
    let _caller = match pool.caller.try_lock() {
        Ok(g) => g,
        Err(TryLockError::Poisoned(e)) => e.into_inner(),
        Err(TryLockError::WouldBlock) => {
            (0..chunks).for_each(run);
            return;
        }
    };
    let helpers = pool.ensure_helpers(threads - 1).min(threads - 1);
    if helpers == 0 {
        (0..chunks).for_each(run);
        return;
    }
    // SAFETY (lifetime erasure): see `Job::run`; the job is withdrawn and every helper that
    // took it has finished before this function returns, on every path (panics included:
    // the wait below runs before a caller's panic is resumed).
    let erased: *const (dyn Fn(usize) + Sync + '_) = run;
    let job = Job {
        run: unsafe {
            std::mem::transmute::<
                *const (dyn Fn(usize) + Sync + '_),
                *const (dyn Fn(usize) + Sync + 'static),
            >(erased)
        },
        chunks,
    };
    pool.next.store(0, Ordering::Relaxed);
    pool.panicked.store(false, Ordering::Relaxed);
    // A helper's payload left by a call whose own chunk also panicked (that one was raised).
    lock(&pool.payload).take();
    {
        let mut s = lock(&pool.state);
        s.job = Some(job);
        s.epoch = s.epoch.wrapping_add(1);
        s.wanted = helpers;
    }
    pool.work.notify_all();
    let mine = catch_unwind(AssertUnwindSafe(|| pool.take_chunks(run, chunks)));
    {
        let mut s = lock(&pool.state);
        s.job = None;
        while s.active > 0 {
            s = pool.done.wait(s).unwrap_or_else(|e| e.into_inner());
        }
    }
    if let Err(payload) = mine {
        std::panic::resume_unwind(payload);
    }
    if pool.panicked.load(Ordering::Relaxed) {
        match lock(&pool.payload).take() {
            Some(payload) => std::panic::resume_unwind(payload),
            None => panic!("a resampling chunk panicked on a pool thread"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_chunk_runs_exactly_once_at_any_thread_count() {
        for threads in [1, 2, 3, 8] {
            for chunks in [0, 1, 2, 7, 100] {
                let hits: Vec<AtomicUsize> = (0..chunks).map(|_| AtomicUsize::new(0)).collect();
                run_chunks(threads, chunks, &|i| {
                    hits[i].fetch_add(1, Ordering::Relaxed);
                });
                assert!(
                    hits.iter().all(|h| h.load(Ordering::Relaxed) == 1),
                    "{threads} threads, {chunks} chunks"
                );
            }
        }
    }

    #[test]
    fn helpers_do_take_chunks() {
        // Tests share the process-wide pool, so a call may find it busy and run alone: try
        // a few times; a pool whose helpers never work fails every try.
        let on_helper = (0..50).any(|_| {
            let helped = AtomicBool::new(false);
            run_chunks(2, 16, &|_| {
                std::thread::sleep(std::time::Duration::from_millis(1));
                if std::thread::current()
                    .name()
                    .is_some_and(|n| n.starts_with("resample-"))
                {
                    helped.store(true, Ordering::Relaxed);
                }
            });
            helped.load(Ordering::Relaxed)
        });
        assert!(on_helper, "no chunk ever ran on a pool helper");
    }

    #[test]
    fn calls_from_several_threads_at_once_each_complete() {
        std::thread::scope(|s| {
            for t in 0..4 {
                s.spawn(move || {
                    for round in 0..50 {
                        let sum = AtomicUsize::new(0);
                        run_chunks(2, 40, &|i| {
                            sum.fetch_add(i + t + round, Ordering::Relaxed);
                        });
                        let want = (0..40).map(|i| i + t + round).sum::<usize>();
                        assert_eq!(sum.load(Ordering::Relaxed), want);
                    }
                });
            }
        });
    }

    #[test]
    fn a_helpers_panic_reaches_the_caller_with_its_message() {
        // Only pool helpers panic, so the helper path is the one taken; a call that found
        // the pool busy (another test) runs alone and does not panic: try again.
        let mut raised = None;
        for _ in 0..50 {
            let r = catch_unwind(|| {
                run_chunks(2, 64, &|_| {
                    std::thread::sleep(std::time::Duration::from_micros(200));
                    let name = std::thread::current().name().map(str::to_owned);
                    if name.is_some_and(|n| n.starts_with("resample-")) {
                        panic!("chunk on a helper");
                    }
                })
            });
            if let Err(payload) = r {
                raised = Some(payload);
                break;
            }
        }
        let payload = raised.expect("no helper ever ran a chunk");
        assert_eq!(payload.downcast_ref::<&str>(), Some(&"chunk on a helper"));
        let n = AtomicUsize::new(0);
        run_chunks(2, 64, &|_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 64);
    }

    #[test]
    fn a_panicking_chunk_is_raised_in_the_caller_and_the_pool_still_works() {
        let r = catch_unwind(|| {
            run_chunks(2, 64, &|i| {
                if i == 40 {
                    panic!("chunk 40");
                }
            })
        });
        assert!(r.is_err());
        let n = AtomicUsize::new(0);
        run_chunks(2, 64, &|_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 64);
    }
}
