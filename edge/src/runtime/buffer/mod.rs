//! The bounded store-and-forward buffer of reports not yet acked by the host, kept on disk so
//! that a link outage, `kill -9`, a power loss, a full disk or bit rot loses as little as
//! possible, and never reuses a seq.
//!
//! On disk (a directory per device):
//! - `seg-<first seq, 20 digits>.log`: append-only segments of records
//!   `[magic "SVR1"][payload len u32][seq u64][CRC-32C u32][postcard FrameReport]`
//!   (see [`format`]); a new segment starts every `segment_records` reports;
//! - `floor`: `[magic][floor u64][seq mark u64][CRC-32C]`: every report with `seq <= floor`
//!   is gone (acked or dropped); `seq mark` is the first seq the last opening process could
//!   use. Written lazily (at most once per `floor_interval`, default 1 s, and on `sync` /
//!   `close`) by tmp file, fsync, rename and directory fsync.
//!
//! Durability: a report is *made* when [`ReportBuffer::push_with`] returns Ok — its record
//! is in the OS (`write(2)` returned), so `kill -9` loses nothing. The storage thread
//! fsyncs every `sync_interval` (default 200 ms) or on [`ReportBuffer::sync`]; reports are
//! sent before their fsync (latency), so a power loss can lose at most one sync interval of
//! records. Their seqs are never reused: every open skips [`SKIP`] seqs past the highest
//! seq seen (records, floor, seq mark), and the host learns from
//! [`ReportBuffer::lowest_pending`] that the gap is deliberate.
//!
//! Recovery at open: a bad record (bit rot) is skipped by scanning forward to the next valid
//! one and counted ([`ReportBuffer::corrupt_records`]); only a torn tail of the newest
//! segment (a crash mid-append) is cut. Bytes of an old format are unreadable: counted as
//! corrupt, never a crash.
//!
//! Failures while running: an append that fails is cut back (`set_len`; if that fails the
//! segment is closed and a new one started); the report stays in memory, is sent, and is
//! retried at the next push or sync (counted in [`ReportBuffer::storage_errors`]). On a
//! full disk the oldest closed segments are deleted (their unacked reports dropped and
//! counted in [`ReportBuffer::disk_full_dropped`]); with nothing left to free, reports are
//! kept in memory only.
//!
//! Threads: `push_with` (the processing thread) may `write(2)`; `ack`, `next_after`,
//! `lowest_pending`, `len` and the counters (the uplink's tokio tasks) do no file I/O:
//! deletions and floor persistence go to the storage thread, a `std::thread` owned by the
//! buffer and joined on drop or [`ReportBuffer::close`].

mod format;
pub mod fs;
mod storage;
#[cfg(test)]
mod tests;

use std::collections::VecDeque;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{self, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use protocol::FrameReport;

use format::{decode_floor, encode_floor, encode_record, scan_segment};
use fs::{is_disk_full, RealFs, SegmentFile, StorageFs};
use storage::{Command, Counters, Storage};

/// Seqs skipped at every open past the highest seq seen: reports written to the page cache
/// and sent but lost to a power loss before their fsync (at most one sync interval, far fewer
/// than 2^20 reports) must never have their seq reused for a different report.
pub const SKIP: u64 = 1 << 20;

/// Default period of the group fsync.
pub const DEFAULT_SYNC_INTERVAL: Duration = Duration::from_millis(200);

/// Default least time between two floor writes.
pub const DEFAULT_FLOOR_INTERVAL: Duration = Duration::from_secs(1);

/// Errors of the report buffer.
#[derive(Debug, thiserror::Error)]
pub enum BufferError {
    /// A buffer file or directory could not be read or written.
    #[error("report buffer {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// A report could not be encoded (it was not made: its seq is not used).
    #[error("cannot encode report seq {seq}: {reason}")]
    Encode {
        /// The seq it would have had.
        seq: u64,
        /// What postcard said.
        reason: String,
    },
    /// The report `seq` was made and is held in memory (it will be sent), but it is not on
    /// disk yet: the write failed and is retried at the next push or sync.
    #[error("report seq {seq} held in memory only: {path}: {source}")]
    NotStored {
        /// The report's seq.
        seq: u64,
        /// The segment that could not be written.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// The storage thread is gone (it panicked).
    #[error("report buffer storage thread is gone")]
    StorageThread,
}

impl BufferError {
    /// The seq of a report that was made and is held despite this error (it must be sent).
    pub fn held_seq(&self) -> Option<u64> {
        match self {
            BufferError::NotStored { seq, .. } => Some(*seq),
            _ => None,
        }
    }
}

fn io_err(path: &Path) -> impl Fn(io::Error) -> BufferError + '_ {
    move |source| BufferError::Io {
        path: path.into(),
        source,
    }
}

/// How to open an on-disk buffer.
#[derive(Debug, Clone)]
pub struct BufferOptions {
    /// Most reports held (memory and disk); the oldest is dropped beyond it.
    pub capacity: usize,
    /// Period of the group fsync on the storage thread (default 200 ms): a power loss can
    /// lose at most this much of the newest records.
    pub sync_interval: Duration,
    /// Least time between two floor writes (default 1 s; each is a tmp file, an fsync, a
    /// rename and a directory fsync). A floor lost to a power loss only means resending
    /// reports the host already has (it dedups by seq). `sync()` and `close()` always write it.
    pub floor_interval: Duration,
    /// Reports per segment file; 0 (default) = `capacity / 16` within 16..=4096, so a full
    /// disk frees about a sixteenth of the buffer at a time.
    pub segment_records: usize,
    /// The file system written to (default [`RealFs`]; tests inject faults).
    pub fs: Arc<dyn StorageFs>,
}

impl BufferOptions {
    /// Defaults for a buffer of `capacity` reports.
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            sync_interval: DEFAULT_SYNC_INTERVAL,
            floor_interval: DEFAULT_FLOOR_INTERVAL,
            segment_records: 0,
            fs: Arc::new(RealFs),
        }
    }
}

/// A report held until acked. `unwritten` holds its record while it is not on disk.
#[derive(Debug)]
struct Entry {
    seq: u64,
    report: FrameReport,
    unwritten: Option<Vec<u8>>,
}

/// A segment file's place in the seq order.
#[derive(Debug)]
struct Segment {
    path: PathBuf,
    last_seq: u64,
    records: usize,
    /// Bytes of whole records (where a failed append is cut back to).
    len: u64,
}

/// The on-disk side of a buffer.
#[derive(Debug)]
struct Disk {
    dir: PathBuf,
    fs: Arc<dyn StorageFs>,
    segment_records: usize,
    /// Closed segments, oldest first.
    closed: VecDeque<Segment>,
    /// The segment appended to.
    active: Option<(Segment, Arc<dyn SegmentFile>)>,
    tx: Sender<Command>,
    thread: Option<JoinHandle<()>>,
}

impl Disk {
    fn send(&self, command: Command) {
        // A gone storage thread shows in `sync` and `close`.
        let _ = self.tx.send(command);
    }

    /// Sends a command that answers (`Sync`, `Stop`) and waits for its answer.
    fn request(
        &self,
        command: impl FnOnce(mpsc::Sender<std::io::Result<()>>) -> Command,
    ) -> Result<(), BufferError> {
        let (reply_tx, reply_rx) = mpsc::channel();
        self.send(command(reply_tx));
        match reply_rx.recv() {
            Ok(Ok(())) => Ok(()),
            Ok(Err(source)) => Err(BufferError::Io {
                path: self.dir.clone(),
                source,
            }),
            Err(_) => Err(BufferError::StorageThread),
        }
    }

    /// Appends one record, opening a segment if needed; a failed append is cut back.
    fn append(
        &mut self,
        seq: u64,
        record: &[u8],
        floor: u64,
        counters: &Counters,
    ) -> Result<(), (PathBuf, io::Error)> {
        if self
            .active
            .as_ref()
            .is_some_and(|(s, _)| s.records >= self.segment_records)
        {
            self.close_active(floor);
        }
        if self.active.is_none() {
            let path = self.dir.join(format!("seg-{seq:020}.log"));
            let file = self.fs.open_append(&path).map_err(|e| (path.clone(), e))?;
            let len = file.size().map_err(|e| (path.clone(), e))?;
            self.send(Command::Track(path.clone(), file.clone()));
            self.active = Some((
                Segment {
                    path,
                    last_seq: 0,
                    records: 0,
                    len,
                },
                file,
            ));
        }
        let Some((segment, file)) = self.active.as_mut() else {
            return Ok(());
        };
        let mut written = 0usize;
        let mut failure = None;
        while written < record.len() {
            match file.append(&record[written..]) {
                Ok(0) => {
                    failure = Some(io::Error::from(io::ErrorKind::WriteZero));
                    break;
                }
                Ok(n) => {
                    written += n;
                    Counters::add(&counters.bytes_written, n as u64);
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => {
                    failure = Some(e);
                    break;
                }
            }
        }
        let Some(e) = failure else {
            segment.len += written as u64;
            segment.records += 1;
            segment.last_seq = segment.last_seq.max(seq);
            counters
                .appended
                .fetch_add(written as u64, Ordering::Release);
            return Ok(());
        };
        let path = segment.path.clone();
        if written > 0 && file.set_len(segment.len).is_err() {
            // A torn record stays in this file: close it (the scan at open skips the torn
            // bytes) and start a new segment at the next append.
            Counters::add(&counters.storage_errors, 1);
            self.close_active(floor);
        }
        Err((path, e))
    }

    /// Closes the active segment: kept while it holds unacked reports, else deleted.
    fn close_active(&mut self, floor: u64) {
        let Some((segment, file)) = self.active.take() else {
            return;
        };
        if segment.records == 0 {
            // Nothing of ours in it (a failed first append): delete it now, so that a
            // retry of the same seq cannot append to it and then see it deleted.
            drop(file);
            if self.fs.remove(&segment.path).is_ok() {
                self.send(Command::Forget(segment.path));
            }
        } else if segment.last_seq <= floor {
            self.send(Command::Delete(segment.path));
        } else {
            self.closed.push_back(segment);
        }
    }

    /// Hands every closed segment at or below `floor` to the storage thread for deletion.
    fn trim(&mut self, floor: u64) {
        while self.closed.front().is_some_and(|s| s.last_seq <= floor) {
            if let Some(segment) = self.closed.pop_front() {
                self.send(Command::Delete(segment.path));
            }
        }
    }

    /// Deletes the oldest closed segment now (the disk is full); `None` if there is none
    /// or it cannot be deleted.
    fn free_oldest(&mut self, counters: &Counters) -> Option<Segment> {
        let segment = self.closed.pop_front()?;
        match self.fs.remove(&segment.path) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(_) => {
                Counters::add(&counters.storage_errors, 1);
                self.closed.push_front(segment);
                return None;
            }
        }
        self.send(Command::Forget(segment.path.clone()));
        Some(segment)
    }

    fn segment_count(&self) -> usize {
        self.closed.len() + usize::from(self.active.is_some())
    }
}

/// Reports waiting for an ack, in seq order, in memory and (unless [`in_memory`]) on disk.
///
/// [`in_memory`]: ReportBuffer::in_memory
#[derive(Debug)]
pub struct ReportBuffer {
    capacity: usize,
    entries: VecDeque<Entry>,
    /// Entries at the back whose record is not on disk (always a suffix: records are
    /// written in seq order and a failure stops the writing).
    unwritten: usize,
    /// Every report with `seq <= floor` is gone.
    floor: u64,
    next_seq: u64,
    /// The first seq this process could issue (`next_seq` right after opening).
    first_seq_of_open: u64,
    overflowed: u64,
    disk_full_dropped: u64,
    corrupt_records: u64,
    corrupt_bytes: u64,
    recovered_torn: u64,
    counters: Arc<Counters>,
    disk: Option<Disk>,
}

/// Puts the buffer's seq into the report.
fn stamp(report: &mut FrameReport, seq: u64) {
    report.seq = seq;
}

impl ReportBuffer {
    /// A buffer kept in memory only (lost on restart); seqs start at 1.
    pub fn in_memory(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            entries: VecDeque::new(),
            unwritten: 0,
            floor: 0,
            next_seq: 1,
            first_seq_of_open: 1,
            overflowed: 0,
            disk_full_dropped: 0,
            corrupt_records: 0,
            corrupt_bytes: 0,
            recovered_torn: 0,
            counters: Arc::default(),
            disk: None,
        }
    }

    /// Opens (or creates) the buffer in `dir` with default options.
    pub fn open(dir: &Path, capacity: usize) -> Result<Self, BufferError> {
        Self::open_with(dir, BufferOptions::new(capacity))
    }

    /// Opens (or creates) the buffer in `dir`, recovering what a previous run left: every
    /// valid record above the floor, whatever damage lies between them. Fails only when the
    /// directory cannot be created or listed (or the storage thread cannot start).
    pub fn open_with(dir: &Path, options: BufferOptions) -> Result<Self, BufferError> {
        let fs = options.fs.clone();
        let existed = dir.is_dir();
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        if !existed {
            if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
                // Best effort: the new directory's entry in its parent.
                let _ = fs.sync_dir(parent);
            }
        }
        let mut buffer = Self::in_memory(options.capacity);
        let floor_path = dir.join("floor");
        let floor_file = match std::fs::read(&floor_path) {
            Ok(bytes) => Some(decode_floor(&bytes)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => None,
            Err(_) => {
                Counters::add(&buffer.counters.storage_errors, 1);
                Some(None)
            }
        };
        let (floor, seq_mark) = floor_file.flatten().unwrap_or((0, 0));
        buffer.floor = floor;
        let mut had_trace = floor_file.is_some() || dir.join("floor.tmp").exists();

        let mut paths: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
            .map_err(io_err(dir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter_map(|p| {
                let name = p.file_name()?.to_str()?;
                let digits = name.strip_prefix("seg-")?.strip_suffix(".log")?;
                if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
                    return None;
                }
                Some((digits.parse().unwrap_or(u64::MAX), p))
            })
            .filter(|(_, p)| p.is_file())
            .collect();
        paths.sort();
        had_trace |= !paths.is_empty();

        let mut max_seen = floor.max(seq_mark);
        let mut records: Vec<(u64, FrameReport)> = Vec::new();
        let mut segments: Vec<Segment> = Vec::new();
        let newest = paths.len().checked_sub(1);
        for (index, (_, path)) in paths.into_iter().enumerate() {
            let bytes = match std::fs::read(&path) {
                Ok(b) => b,
                Err(_) => {
                    Counters::add(&buffer.counters.storage_errors, 1);
                    continue;
                }
            };
            let scan = scan_segment(&bytes);
            buffer.corrupt_records += scan.corrupt_records;
            buffer.corrupt_bytes += scan.corrupt_bytes;
            let mut len = bytes.len() as u64;
            if scan.tail_bytes > 0 {
                if Some(index) == newest && scan.tail_torn {
                    buffer.recovered_torn += 1;
                    let cut = std::fs::OpenOptions::new()
                        .write(true)
                        .open(&path)
                        .and_then(|f| f.set_len(scan.good_len));
                    match cut {
                        Ok(()) => len = scan.good_len,
                        Err(_) => Counters::add(&buffer.counters.storage_errors, 1),
                    }
                } else {
                    buffer.corrupt_records += 1;
                    buffer.corrupt_bytes += scan.tail_bytes;
                }
            }
            let last_seq = scan.records.iter().map(|r| r.0).max();
            let Some(last_seq) = last_seq else {
                // Nothing readable in it: it would be counted again at every open.
                if std::fs::remove_file(&path).is_err() {
                    Counters::add(&buffer.counters.storage_errors, 1);
                }
                continue;
            };
            max_seen = max_seen.max(last_seq);
            if last_seq <= floor {
                if std::fs::remove_file(&path).is_err() {
                    Counters::add(&buffer.counters.storage_errors, 1);
                }
                continue;
            }
            segments.push(Segment {
                path,
                last_seq,
                records: scan.records.len(),
                len,
            });
            records.extend(scan.records);
        }
        records.sort_by_key(|r| r.0);
        records.dedup_by_key(|r| r.0);
        for (seq, mut report) in records {
            if seq > floor {
                stamp(&mut report, seq);
                buffer.entries.push_back(Entry {
                    seq,
                    report,
                    unwritten: None,
                });
            }
        }
        // Segments in the order their reports are dropped (oldest last seq first).
        segments.sort_by_key(|s| s.last_seq);
        buffer.next_seq = if had_trace {
            max_seen.saturating_add(1).saturating_add(SKIP)
        } else {
            1
        };

        buffer.first_seq_of_open = buffer.next_seq;
        // The seq mark is made durable before any report: a power loss right after this
        // open, before any record reached the medium, still skips past seqs it may use.
        let tmp = dir.join("floor.tmp");
        let marked = fs
            .write_synced(&tmp, &encode_floor(floor, buffer.next_seq))
            .and_then(|()| fs.rename(&tmp, &floor_path))
            .and_then(|()| fs.sync_dir(dir));
        Counters::add(
            &buffer.counters.bytes_written,
            format::FLOOR_FILE_BYTES as u64,
        );
        Counters::add(&buffer.counters.fsyncs, 2);
        if marked.is_err() {
            Counters::add(&buffer.counters.storage_errors, 1);
        }

        let segment_records = match options.segment_records {
            0 => (buffer.capacity / 16).clamp(16, 4096),
            n => n,
        };
        let (tx, rx) = mpsc::channel();
        let storage = Storage::new(
            dir.to_path_buf(),
            fs.clone(),
            options.sync_interval,
            options.floor_interval,
            buffer.counters.clone(),
            buffer.next_seq,
            floor,
        );
        let thread = std::thread::Builder::new()
            .name("report-buffer-sync".into())
            .spawn(move || storage.run(rx))
            .map_err(io_err(dir))?;
        buffer.disk = Some(Disk {
            dir: dir.to_path_buf(),
            fs,
            segment_records,
            closed: segments.into(),
            active: None,
            tx,
            thread: Some(thread),
        });
        buffer.enforce_capacity();
        Ok(buffer)
    }

    /// Makes a new report: `make` gets the report's seq and builds it. The record is
    /// written to the OS before this returns Ok. When full, the oldest report is dropped
    /// (counted in [`overflowed`](Self::overflowed)). [`BufferError::NotStored`] means the
    /// report is made and held in memory (send it) but not on disk yet.
    pub fn push_with(&mut self, make: impl FnOnce(u64) -> FrameReport) -> Result<u64, BufferError> {
        let seq = self.next_seq;
        let mut report = make(seq);
        stamp(&mut report, seq);
        let unwritten = match &self.disk {
            None => None,
            Some(_) => {
                let payload = postcard::to_stdvec(&report).map_err(|e| BufferError::Encode {
                    seq,
                    reason: e.to_string(),
                })?;
                Some(encode_record(seq, &payload))
            }
        };
        self.next_seq = seq.saturating_add(1);
        if unwritten.is_some() {
            self.unwritten += 1;
        }
        self.entries.push_back(Entry {
            seq,
            report,
            unwritten,
        });
        let stored = self.store_unwritten();
        self.enforce_capacity();
        stored.map(|()| seq)
    }

    /// Writes every held record not yet on disk, oldest first; on a full disk deletes the
    /// oldest closed segments until the write goes through or nothing is left to free.
    fn store_unwritten(&mut self) -> Result<(), BufferError> {
        let Some(mut disk) = self.disk.take() else {
            return Ok(());
        };
        let result = self.store_unwritten_to(&mut disk);
        self.disk = Some(disk);
        result
    }

    fn store_unwritten_to(&mut self, disk: &mut Disk) -> Result<(), BufferError> {
        while self.unwritten > 0 {
            let index = self.entries.len().saturating_sub(self.unwritten);
            let Some(entry) = self.entries.get_mut(index) else {
                self.unwritten = 0;
                break;
            };
            let seq = entry.seq;
            let Some(record) = entry.unwritten.take() else {
                self.unwritten -= 1;
                continue;
            };
            match disk.append(seq, &record, self.floor, &self.counters) {
                Ok(()) => self.unwritten -= 1,
                Err((path, source)) => {
                    Counters::add(&self.counters.storage_errors, 1);
                    if let Some(entry) = self.entries.get_mut(index) {
                        entry.unwritten = Some(record);
                    }
                    if is_disk_full(&source) {
                        if let Some(freed) = disk.free_oldest(&self.counters) {
                            self.drop_through(freed.last_seq);
                            continue;
                        }
                    }
                    let newest = self.entries.back().map_or(seq, |e| e.seq);
                    return Err(BufferError::NotStored {
                        seq: newest,
                        path,
                        source,
                    });
                }
            }
        }
        Ok(())
    }

    /// Drops every held report up to `last_seq` (its segment was deleted: disk full).
    fn drop_through(&mut self, last_seq: u64) {
        while self.entries.front().is_some_and(|e| e.seq <= last_seq) {
            if let Some(e) = self.entries.pop_front() {
                self.disk_full_dropped += 1;
                if e.unwritten.is_some() {
                    self.unwritten = self.unwritten.saturating_sub(1);
                }
            }
        }
        self.raise_floor(last_seq);
    }

    fn enforce_capacity(&mut self) {
        let mut dropped_to = None;
        while self.entries.len() > self.capacity {
            if let Some(old) = self.entries.pop_front() {
                self.overflowed += 1;
                if old.unwritten.is_some() {
                    self.unwritten = self.unwritten.saturating_sub(1);
                }
                dropped_to = Some(old.seq);
            }
        }
        if let Some(seq) = dropped_to {
            self.raise_floor(seq);
        }
    }

    /// Raises the floor (memory now, disk lazily) and trims fully covered segments.
    fn raise_floor(&mut self, seq: u64) {
        if seq <= self.floor {
            return;
        }
        self.floor = seq;
        if let Some(disk) = self.disk.as_mut() {
            disk.send(Command::Floor(seq));
            disk.trim(seq);
        }
    }

    /// The host has everything up to and including `seq`: drop those reports. No file I/O
    /// on the caller: deletions and the floor go to the storage thread.
    pub fn ack(&mut self, seq: u64) -> Result<(), BufferError> {
        if seq > self.floor {
            while self.entries.front().is_some_and(|e| e.seq <= seq) {
                if let Some(e) = self.entries.pop_front() {
                    if e.unwritten.is_some() {
                        self.unwritten = self.unwritten.saturating_sub(1);
                    }
                }
            }
            self.raise_floor(seq);
        }
        if self.next_seq <= seq {
            // The host knows seqs we never made (our buffer was wiped): continue above them,
            // or the host would drop our new reports as duplicates.
            self.next_seq = seq.saturating_add(1);
        }
        Ok(())
    }

    /// The host holds seqs up to `host_ack` although this process has sent it nothing yet:
    /// if that reaches the seqs of this open, the store lost its memory (a wiped or replaced
    /// card, a floor lost to bit rot) and issued seqs the host already has. Acking would
    /// delete reports never sent; instead every report of this open gets a new seq above
    /// `host_ack + SKIP` (appended again) and the old seqs are dropped. Returns how many were
    /// reissued (0 when the store's memory is intact).
    pub fn reissue_above_host(&mut self, host_ack: u64) -> Result<usize, BufferError> {
        if host_ack < self.first_seq_of_open {
            return Ok(0);
        }
        let mut reissue = Vec::new();
        while self
            .entries
            .back()
            .is_some_and(|e| e.seq >= self.first_seq_of_open)
        {
            if let Some(e) = self.entries.pop_back() {
                if e.unwritten.is_some() {
                    self.unwritten = self.unwritten.saturating_sub(1);
                }
                reissue.push(e.report);
            }
        }
        reissue.reverse();
        self.next_seq = host_ack.saturating_add(1).saturating_add(SKIP);
        self.first_seq_of_open = self.next_seq;
        self.ack(host_ack)?;
        let n = reissue.len();
        let mut first_error = None;
        for report in reissue {
            if let Err(e) = self.push_with(|_| report) {
                first_error.get_or_insert(e);
            }
        }
        match first_error {
            Some(e) if e.held_seq().is_none() => Err(e),
            _ => Ok(n),
        }
    }

    /// Writes what is held but not on disk, then waits for a group fsync on the storage
    /// thread. The first error is returned; everything is retried later anyway.
    pub fn sync(&mut self) -> Result<(), BufferError> {
        let stored = self.store_unwritten();
        let Some(disk) = &self.disk else {
            return stored;
        };
        let synced = disk.request(Command::Sync);
        stored.and(synced)
    }

    /// Writes and fsyncs everything, deletes a fully acked active segment, stops the storage
    /// thread. Dropping the buffer does the same, ignoring errors.
    pub fn close(mut self) -> Result<(), BufferError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), BufferError> {
        let stored = self.store_unwritten();
        let floor = self.floor;
        let Some(disk) = self.disk.as_mut() else {
            return stored;
        };
        let Some(thread) = disk.thread.take() else {
            return stored;
        };
        if disk
            .active
            .as_ref()
            .is_some_and(|(s, _)| s.last_seq <= floor)
        {
            disk.close_active(floor);
        }
        let synced = disk.request(Command::Stop);
        let joined = thread.join().map_err(|_| BufferError::StorageThread);
        stored.and(synced).and(joined)
    }

    /// The first report with a seq above `seq` (the next one to send after `seq`).
    pub fn next_after(&self, seq: u64) -> Option<&FrameReport> {
        let index = self.entries.partition_point(|e| e.seq <= seq);
        self.entries.get(index).map(|e| &e.report)
    }

    /// Every seq below this that the host does not hold will never be sent (acked, dropped
    /// on overflow or disk full, lost to corruption, or skipped at open):
    /// `min(oldest held seq, next_seq)`.
    pub fn lowest_pending(&self) -> u64 {
        self.entries
            .front()
            .map_or(self.next_seq, |e| e.seq.min(self.next_seq))
    }

    /// Reports waiting for an ack.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether every report is acked.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Most reports held.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Reports dropped because the buffer was full (since this process opened it).
    pub fn overflowed(&self) -> u64 {
        self.overflowed
    }

    /// Unacked reports dropped because the disk was full (their segment was deleted).
    pub fn disk_full_dropped(&self) -> u64 {
        self.disk_full_dropped
    }

    /// Bad stretches skipped when opening (bit rot, unreadable old-format bytes).
    pub fn corrupt_records(&self) -> u64 {
        self.corrupt_records
    }

    /// Bytes in those stretches.
    pub fn corrupt_bytes(&self) -> u64 {
        self.corrupt_bytes
    }

    /// Failed storage operations (appends, fsyncs, floor writes, deletions) so far.
    pub fn storage_errors(&self) -> u64 {
        self.counters.storage_errors.load(Ordering::Relaxed)
    }

    /// Torn segment tails (crash mid-append) cut when opening.
    pub fn recovered_torn(&self) -> u64 {
        self.recovered_torn
    }

    /// Highest seq acked or dropped: every report at or below it is gone.
    pub fn floor(&self) -> u64 {
        self.floor
    }

    /// The seq the next report gets.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Segment files on disk now (closed and active; deletions handed to the storage
    /// thread are not counted).
    pub fn segment_count(&self) -> usize {
        self.disk.as_ref().map_or(0, Disk::segment_count)
    }

    /// Bytes this process wrote to storage (records, partial ones too, and floor files):
    /// divided by reports made, the write amplification seen by the medium's page cache.
    pub fn bytes_written(&self) -> u64 {
        self.counters.bytes_written.load(Ordering::Relaxed)
    }

    /// fsync/fdatasync calls so far (segment files, floor files, directory).
    pub fn fsyncs(&self) -> u64 {
        self.counters.fsyncs.load(Ordering::Relaxed)
    }
}

impl Drop for ReportBuffer {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}
