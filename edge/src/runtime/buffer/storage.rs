//! The storage thread: group fsync of the segments every sync interval (or on demand), lazy
//! floor persistence, segment deletions and directory fsyncs — all off the threads that
//! push, send and ack reports.

use std::io;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::format::{encode_floor, FLOOR_FILE_BYTES};
use super::fs::{SegmentFile, StorageFs};

/// Counters shared by the buffer and its storage thread.
#[derive(Debug, Default)]
pub(super) struct Counters {
    /// Failed storage operations (appends, fsyncs, floor writes, deletions).
    pub storage_errors: AtomicU64,
    /// Bytes written to storage: records (partial ones too) and floor files.
    pub bytes_written: AtomicU64,
    /// fsync/fdatasync calls (files and directory).
    pub fsyncs: AtomicU64,
    /// Record bytes appended to segments (the storage thread fsyncs when this moved).
    pub appended: AtomicU64,
}

impl Counters {
    pub fn add(counter: &AtomicU64, n: u64) {
        counter.fetch_add(n, Ordering::Relaxed);
    }
}

/// What the buffer asks of the storage thread.
pub(super) enum Command {
    /// A new segment: fsync it from now on.
    Track(PathBuf, Arc<dyn SegmentFile>),
    /// A fully acked segment to delete.
    Delete(PathBuf),
    /// A segment the buffer already deleted (disk full): drop the handle, fsync the dir.
    Forget(PathBuf),
    /// Persist this floor (lazily: at the next group sync).
    Floor(u64),
    /// Group sync now and answer.
    Sync(Sender<io::Result<()>>),
    /// Group sync, answer and end.
    Stop(Sender<io::Result<()>>),
}

/// The storage thread's state.
pub(super) struct Storage {
    pub dir: PathBuf,
    pub fs: Arc<dyn StorageFs>,
    pub interval: Duration,
    /// Least time between two floor writes from the periodic sync.
    pub floor_interval: Duration,
    last_floor_write: Instant,
    pub counters: Arc<Counters>,
    /// Written into every floor file (see `format::encode_floor`).
    pub seq_mark: u64,
    pub floor: u64,
    pub floor_written: u64,
    files: Vec<(PathBuf, Arc<dyn SegmentFile>)>,
    synced_appended: u64,
    deletes: Vec<PathBuf>,
    dir_dirty: bool,
}

impl Storage {
    pub fn new(
        dir: PathBuf,
        fs: Arc<dyn StorageFs>,
        interval: Duration,
        floor_interval: Duration,
        counters: Arc<Counters>,
        seq_mark: u64,
        floor: u64,
    ) -> Self {
        Self {
            dir,
            fs,
            interval,
            floor_interval,
            last_floor_write: Instant::now(),
            counters,
            seq_mark,
            floor,
            floor_written: floor,
            files: Vec::new(),
            synced_appended: 0,
            deletes: Vec::new(),
            dir_dirty: false,
        }
    }

    /// The thread's loop: commands as they come, a group sync every interval.
    pub fn run(mut self, rx: Receiver<Command>) {
        let mut next_tick = Instant::now() + self.interval;
        loop {
            let now = Instant::now();
            if now >= next_tick {
                let _ = self.flush(false);
                next_tick = Instant::now() + self.interval;
                continue;
            }
            match rx.recv_timeout(next_tick - now) {
                Ok(Command::Track(path, file)) => {
                    self.files.push((path, file));
                    self.dir_dirty = true;
                }
                Ok(Command::Delete(path)) => self.deletes.push(path),
                Ok(Command::Forget(path)) => {
                    self.files.retain(|(p, _)| *p != path);
                    self.dir_dirty = true;
                }
                Ok(Command::Floor(floor)) => self.floor = self.floor.max(floor),
                Ok(Command::Sync(reply)) => {
                    let _ = reply.send(self.flush(true));
                }
                Ok(Command::Stop(reply)) => {
                    let _ = reply.send(self.flush(true));
                    return;
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    let _ = self.flush(true);
                    return;
                }
            }
        }
    }

    fn error(&self, e: io::Error, first: &mut Option<io::Error>) {
        Counters::add(&self.counters.storage_errors, 1);
        if first.is_none() {
            *first = Some(e);
        }
    }

    fn sync_dir(&mut self, first: &mut Option<io::Error>) {
        Counters::add(&self.counters.fsyncs, 1);
        match self.fs.sync_dir(&self.dir) {
            Ok(()) => self.dir_dirty = false,
            Err(e) => self.error(e, first),
        }
    }

    /// One group sync: segment data, then the floor (tmp, fsync, rename, dir fsync; from
    /// the periodic sync at most once per `floor_interval`, always when `force`d), then
    /// deletions and their dir fsync.
    fn flush(&mut self, force: bool) -> io::Result<()> {
        let mut first = None;
        let appended = self.counters.appended.load(Ordering::Acquire);
        if appended != self.synced_appended {
            let mut all_synced = true;
            for (_, file) in &self.files {
                Counters::add(&self.counters.fsyncs, 1);
                if let Err(e) = file.sync_data() {
                    all_synced = false;
                    Counters::add(&self.counters.storage_errors, 1);
                    first.get_or_insert(e);
                }
            }
            if all_synced {
                self.synced_appended = appended;
                // Segments the buffer closed are durable now: let their fds go.
                self.files.retain(|(_, f)| Arc::strong_count(f) > 1);
            }
        }
        let floor_due = force || self.last_floor_write.elapsed() >= self.floor_interval;
        if self.floor != self.floor_written && floor_due {
            self.last_floor_write = Instant::now();
            let tmp = self.dir.join("floor.tmp");
            let floor = self.floor;
            Counters::add(&self.counters.fsyncs, 1);
            let written = self
                .fs
                .write_synced(&tmp, &encode_floor(floor, self.seq_mark))
                .and_then(|()| self.fs.rename(&tmp, &self.dir.join("floor")));
            Counters::add(&self.counters.bytes_written, FLOOR_FILE_BYTES as u64);
            match written {
                Ok(()) => {
                    self.floor_written = floor;
                    self.dir_dirty = true;
                }
                Err(e) => self.error(e, &mut first),
            }
        }
        if !self.deletes.is_empty() {
            if self.dir_dirty {
                self.sync_dir(&mut first);
            }
            for path in std::mem::take(&mut self.deletes) {
                self.files.retain(|(p, _)| *p != path);
                match self.fs.remove(&path) {
                    Ok(()) => self.dir_dirty = true,
                    Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                    Err(e) => self.error(e, &mut first),
                }
            }
        }
        if self.dir_dirty {
            self.sync_dir(&mut first);
        }
        match first {
            None => Ok(()),
            Some(e) => Err(e),
        }
    }
}
