//! Tests of the report buffer: crash (kill -9 at every byte), bit rot, full disk, failing
//! appends, no I/O on the ack thread, a model-based property test and garbage directories.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::thread::ThreadId;
use std::time::Duration;

use proptest::prelude::*;
use protocol::{CameraKind, Detection, FrameReport, MaskStats, QBox};

use super::format::{scan_segment, RECORD_MAGIC};
use super::fs::{SegmentFile, StorageFs};
use super::*;

fn report(seq: u64) -> FrameReport {
    let mut r = FrameReport {
        seq: 0,
        camera: CameraKind::Rgb,
        capture_time_us: 1_000_000 + seq,
        detections: vec![Detection {
            class: 1,
            score: 200,
            bbox: QBox([1, 2, 3, seq as u16]),
        }],
        heat_spots: vec![],
        mask: MaskStats::default(),
        site_from_rig: None,
        appearance: Vec::new(),
    };
    stamp(&mut r, seq);
    r
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("edge-buffer-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Segment files, oldest name first.
fn segments(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "log"))
        .collect();
    v.sort();
    v
}

/// Held seqs in order.
fn held(b: &ReportBuffer) -> Vec<u64> {
    let mut out = Vec::new();
    let mut cursor = 0u64;
    while let Some(r) = b.next_after(cursor) {
        let seq = r.seq;
        out.push(seq);
        cursor = seq;
    }
    out
}

fn options(capacity: usize, segment_records: usize) -> BufferOptions {
    BufferOptions {
        segment_records,
        ..BufferOptions::new(capacity)
    }
}

fn copy_dir(from: &Path, to: &Path) {
    let _ = std::fs::remove_dir_all(to);
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
    }
}

// ---------------------------------------------------------------- fault-injecting file system

#[derive(Debug, Default)]
struct FaultState {
    /// Simulated medium size (bytes of segment files); `None` = unlimited.
    disk_bytes: Option<u64>,
    sizes: HashMap<PathBuf, u64>,
    /// Bytes the next appends may still write before one fails with EIO (one shot).
    fail_append_after: Option<u64>,
    /// `set_len` fails.
    fail_set_len: bool,
    /// Every operation and the thread it ran on.
    calls: Vec<(&'static str, ThreadId)>,
}

impl FaultState {
    fn used(&self) -> u64 {
        self.sizes.values().sum()
    }

    fn log(&mut self, op: &'static str) {
        self.calls.push((op, std::thread::current().id()));
    }
}

#[derive(Debug, Clone, Default)]
struct FaultFs(Arc<Mutex<FaultState>>);

#[derive(Debug)]
struct FaultFile {
    path: PathBuf,
    file: File,
    state: Arc<Mutex<FaultState>>,
}

fn enospc() -> io::Error {
    io::Error::from_raw_os_error(28)
}

impl SegmentFile for FaultFile {
    fn append(&self, buf: &[u8]) -> io::Result<usize> {
        let mut s = self.state.lock().unwrap();
        s.log("append");
        let mut n = buf.len() as u64;
        if let Some(left) = s.fail_append_after {
            if left == 0 {
                s.fail_append_after = None;
                return Err(io::Error::other("injected EIO"));
            }
            n = n.min(left);
            s.fail_append_after = Some(left - n);
        }
        if let Some(disk) = s.disk_bytes {
            let free = disk.saturating_sub(s.used());
            if free == 0 {
                return Err(enospc());
            }
            n = n.min(free);
        }
        let written = (&self.file).write(&buf[..n as usize])?;
        *s.sizes.entry(self.path.clone()).or_default() += written as u64;
        Ok(written)
    }

    fn set_len(&self, len: u64) -> io::Result<()> {
        let mut s = self.state.lock().unwrap();
        s.log("set_len");
        if s.fail_set_len {
            return Err(io::Error::other("injected set_len failure"));
        }
        self.file.set_len(len)?;
        s.sizes.insert(self.path.clone(), len);
        Ok(())
    }

    fn sync_data(&self) -> io::Result<()> {
        self.state.lock().unwrap().log("sync_data");
        self.file.sync_data()
    }

    fn size(&self) -> io::Result<u64> {
        self.state.lock().unwrap().log("len");
        Ok(self.file.metadata()?.len())
    }
}

impl StorageFs for FaultFs {
    fn open_append(&self, path: &Path) -> io::Result<Arc<dyn SegmentFile>> {
        let mut s = self.0.lock().unwrap();
        s.log("open_append");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)?;
        let len = file.metadata()?.len();
        s.sizes.insert(path.to_path_buf(), len);
        Ok(Arc::new(FaultFile {
            path: path.to_path_buf(),
            file,
            state: self.0.clone(),
        }))
    }

    fn remove(&self, path: &Path) -> io::Result<()> {
        let mut s = self.0.lock().unwrap();
        s.log("remove");
        s.sizes.remove(path);
        std::fs::remove_file(path)
    }

    fn write_synced(&self, path: &Path, bytes: &[u8]) -> io::Result<()> {
        self.0.lock().unwrap().log("write_synced");
        RealFs.write_synced(path, bytes)
    }

    fn rename(&self, from: &Path, to: &Path) -> io::Result<()> {
        self.0.lock().unwrap().log("rename");
        std::fs::rename(from, to)
    }

    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        self.0.lock().unwrap().log("sync_dir");
        RealFs.sync_dir(dir)
    }
}

fn fault_options(fs: &FaultFs, capacity: usize, segment_records: usize) -> BufferOptions {
    BufferOptions {
        fs: Arc::new(fs.clone()),
        ..options(capacity, segment_records)
    }
}

// ---------------------------------------------------------------- basics

#[test]
fn seqs_start_at_one_and_ack_trims() {
    let mut b = ReportBuffer::in_memory(10);
    for _ in 0..5 {
        b.push_with(report).unwrap();
    }
    assert_eq!(b.next_after(0u64).map(|r| r.seq), Some(1));
    assert_eq!(b.next_after(3u64).map(|r| r.seq), Some(4));
    b.ack(3u64).unwrap();
    assert_eq!(b.len(), 2);
    assert_eq!(b.lowest_pending(), 4);
    assert_eq!(b.next_after(0u64).map(|r| r.seq), Some(4));
    assert!(b.next_after(5u64).is_none());
    b.ack(5u64).unwrap();
    assert_eq!(b.lowest_pending(), 6, "nothing held: next_seq");
}

#[test]
fn overflow_drops_oldest_and_counts() {
    let mut b = ReportBuffer::in_memory(3);
    for _ in 0..7 {
        b.push_with(report).unwrap();
    }
    assert_eq!(b.len(), 3);
    assert_eq!(b.overflowed(), 4);
    assert_eq!(b.next_after(0u64).map(|r| r.seq), Some(5));
    assert_eq!(b.lowest_pending(), 5);
}

#[test]
fn host_ahead_of_us_moves_next_seq() {
    let mut b = ReportBuffer::in_memory(3);
    b.ack(41u64).unwrap();
    assert_eq!(b.push_with(report).unwrap(), 42);
}

#[test]
fn seqs_are_64_bit_and_never_saturate_below_u64() {
    let mut b = ReportBuffer::in_memory(3);
    b.ack(u64::from(u32::MAX) + 5).unwrap();
    let seq = b.push_with(report).unwrap();
    assert_eq!(seq, u64::from(u32::MAX) + 6);
    assert_eq!(b.push_with(report).unwrap(), seq + 1);
}

#[test]
fn survives_restart_skips_ahead_and_keeps_seqs_increasing() {
    let dir = temp_dir("restart");
    {
        let mut b = ReportBuffer::open_with(&dir, options(1000, 16)).unwrap();
        assert_eq!(b.next_seq(), 1, "a fresh directory starts at 1");
        for _ in 0..50 {
            b.push_with(report).unwrap();
        }
        b.ack(20u64).unwrap();
    }
    let mut b = ReportBuffer::open_with(&dir, options(1000, 16)).unwrap();
    assert_eq!(b.len(), 30);
    assert_eq!(b.next_after(0u64), Some(&report(21)));
    assert_eq!(
        b.next_seq(),
        51 + SKIP,
        "skip-ahead past the highest seq seen"
    );
    assert_eq!(b.lowest_pending(), 21);
    let seq = b.push_with(report).unwrap();
    assert_eq!(seq, 51 + SKIP);
    b.ack(seq).unwrap();
    assert!(b.is_empty());
    assert_eq!(b.lowest_pending(), seq + 1);
    b.close().unwrap();
    assert!(segments(&dir).is_empty(), "fully acked segments deleted");
    let b = ReportBuffer::open(&dir, 1000).unwrap();
    assert!(b.is_empty());
    assert_eq!(
        b.next_seq(),
        seq + 1 + SKIP,
        "the floor alone still skips ahead"
    );
    drop(b);
    // An open with no report made still moves the mark: a power loss after this open
    // cannot make the next open reuse seqs the previous one could have used.
    let b = ReportBuffer::open(&dir, 1000).unwrap();
    assert_eq!(
        b.next_seq(),
        seq + 2 + 2 * SKIP,
        "mark = seq + 1 + SKIP was maybe used"
    );
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn capacity_overflow_deletes_old_segments() {
    let dir = temp_dir("overflow");
    let mut b = ReportBuffer::open(&dir, 32).unwrap();
    for _ in 0..400 {
        b.push_with(report).unwrap();
    }
    assert_eq!(b.len(), 32);
    assert_eq!(b.overflowed(), 368);
    b.sync().unwrap();
    assert!(b.segment_count() <= 3, "{} segments", b.segment_count());
    assert!(segments(&dir).len() <= 3, "{:?}", segments(&dir));
    drop(b);
    let b = ReportBuffer::open(&dir, 32).unwrap();
    assert_eq!(b.len(), 32);
    assert_eq!(b.next_after(0u64).map(|r| r.seq), Some(369));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn group_fsync_runs_without_sync_calls() {
    let dir = temp_dir("groupsync");
    let fs = FaultFs::default();
    let mut b = ReportBuffer::open_with(
        &dir,
        BufferOptions {
            sync_interval: Duration::from_millis(20),
            ..fault_options(&fs, 100, 0)
        },
    )
    .unwrap();
    b.push_with(report).unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while !fs
        .0
        .lock()
        .unwrap()
        .calls
        .iter()
        .any(|c| c.0 == "sync_data")
    {
        assert!(std::time::Instant::now() < deadline, "no group fsync");
        std::thread::sleep(Duration::from_millis(5));
    }
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------- kill -9 and bit rot

#[test]
fn kill_9_at_every_byte_of_the_last_record() {
    const N: u64 = 10;
    let dir = temp_dir("kill9");
    {
        let mut b = ReportBuffer::open(&dir, 100).unwrap();
        for _ in 0..N {
            b.push_with(report).unwrap();
        }
        // No close: the buffer is dropped as a killed process leaves its files.
    }
    let seg = segments(&dir).pop().unwrap();
    let full = std::fs::read(&seg).unwrap();
    let last_start = full
        .windows(4)
        .rposition(|w| w == RECORD_MAGIC)
        .expect("a record");
    let work = temp_dir("kill9-work");
    for cut in last_start..full.len() {
        copy_dir(&dir, &work);
        let seg = work.join(seg.file_name().unwrap());
        std::fs::OpenOptions::new()
            .write(true)
            .open(&seg)
            .unwrap()
            .set_len(cut as u64)
            .unwrap();
        let mut b = ReportBuffer::open(&work, 100).unwrap();
        assert_eq!(held(&b), (1..N).collect::<Vec<_>>(), "cut at {cut}");
        assert_eq!(
            b.recovered_torn(),
            u64::from(cut > last_start),
            "cut at {cut}"
        );
        assert_eq!(b.corrupt_records(), 0, "cut at {cut}");
        assert_eq!(std::fs::metadata(&seg).unwrap().len(), last_start as u64);
        assert!(b.next_seq() > N, "the torn seq {N} must not be reused");
        let new = b.push_with(report).unwrap();
        drop(b);
        let b = ReportBuffer::open(&work, 100).unwrap();
        let mut expected: Vec<u64> = (1..N).collect();
        expected.push(new);
        assert_eq!(held(&b), expected, "cut at {cut}");
        assert_eq!((b.recovered_torn(), b.corrupt_records()), (0, 0));
        assert!(b.next_seq() > new);
    }
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&work).ok();
}

#[test]
fn bit_rot_in_the_middle_is_skipped_and_counted() {
    let dir = temp_dir("bitrot");
    {
        let mut b = ReportBuffer::open(&dir, 100).unwrap();
        for _ in 0..9 {
            b.push_with(report).unwrap();
        }
    }
    let seg = segments(&dir).pop().unwrap();
    let clean = std::fs::read(&seg).unwrap();
    let starts: Vec<usize> = clean
        .windows(4)
        .enumerate()
        .filter(|(_, w)| *w == RECORD_MAGIC)
        .map(|(i, _)| i)
        .collect();
    assert_eq!(starts.len(), 9);
    // A flip in the middle record's payload, then one in its magic (the sync word).
    for at in [starts[4] + 24, starts[4] + 1] {
        let mut bytes = clean.clone();
        bytes[at] ^= 0x40;
        std::fs::write(&seg, &bytes).unwrap();
        let mut b = ReportBuffer::open(&dir, 100).unwrap();
        assert_eq!(held(&b), vec![1, 2, 3, 4, 6, 7, 8, 9], "flip at {at}");
        assert_eq!(b.corrupt_records(), 1);
        assert_eq!(b.corrupt_bytes(), (starts[5] - starts[4]) as u64);
        assert_eq!(b.recovered_torn(), 0);
        assert_eq!(
            std::fs::metadata(&seg).unwrap().len(),
            clean.len() as u64,
            "nothing truncated"
        );
        let new = b.push_with(report).unwrap();
        b.close().unwrap();
        let b = ReportBuffer::open(&dir, 100).unwrap();
        assert_eq!(held(&b).last(), Some(&new));
        assert_eq!(b.len(), 9);
        drop(b);
        // Back to the clean 9 for the next flip.
        for p in segments(&dir) {
            if p != seg {
                std::fs::remove_file(p).unwrap();
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn old_format_directory_opens_counts_and_writes() {
    let dir = temp_dir("oldformat");
    std::fs::create_dir_all(&dir).unwrap();
    // The previous format: [len u32][crc u32][postcard], floor of 8 bytes.
    let payload = postcard::to_stdvec(&report(1)).unwrap();
    let mut old = (payload.len() as u32).to_le_bytes().to_vec();
    old.extend_from_slice(&format::CASTAGNOLI.checksum(&payload).to_le_bytes());
    old.extend_from_slice(&payload);
    std::fs::write(dir.join("seg-0000000001.log"), &old).unwrap();
    std::fs::write(dir.join("floor"), [0u8; 8]).unwrap();
    let mut b = ReportBuffer::open(&dir, 100).unwrap();
    assert_eq!(b.len(), 0);
    assert_eq!(b.corrupt_records(), 1);
    assert_eq!(b.corrupt_bytes(), old.len() as u64);
    assert!(b.next_seq() > 1, "an old directory is a trace: skip ahead");
    let seq = b.push_with(report).unwrap();
    drop(b);
    let b = ReportBuffer::open(&dir, 100).unwrap();
    assert_eq!(held(&b), vec![seq]);
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------- disk full and failing appends

#[test]
fn disk_full_drops_oldest_segments_and_leaves_no_torn_record() {
    let dir = temp_dir("diskfull");
    let fs = FaultFs::default();
    let record_bytes = {
        let payload = postcard::to_stdvec(&report(1)).unwrap();
        (format::RECORD_HEADER_BYTES + payload.len()) as u64
    };
    // Room for 14.5 records: segments of 4 fill it after three and a half segments.
    fs.0.lock().unwrap().disk_bytes = Some(record_bytes * 29 / 2);
    let mut b = ReportBuffer::open_with(&dir, fault_options(&fs, 1000, 4)).unwrap();
    let pushes = 40u64;
    let mut last = 0;
    for _ in 0..pushes {
        last = b.push_with(report).unwrap();
    }
    assert!(b.disk_full_dropped() > 0, "the disk filled");
    assert_eq!(b.len() as u64 + b.disk_full_dropped(), pushes);
    assert_eq!(b.overflowed(), 0);
    assert!(b.storage_errors() > 0);
    let kept = held(&b);
    assert_eq!(kept.last(), Some(&last), "the newest report is kept");
    assert!(kept.windows(2).all(|w| w[1] == w[0] + 1), "{kept:?}");
    assert_eq!(b.lowest_pending(), kept[0]);
    assert!(b.floor() >= b.disk_full_dropped());
    drop(b);
    for p in segments(&dir) {
        let bytes = std::fs::read(&p).unwrap();
        let scan = scan_segment(&bytes);
        assert_eq!(scan.tail_bytes + scan.corrupt_bytes, 0, "{p:?} not clean");
    }
    let b = ReportBuffer::open(&dir, 1000).unwrap();
    assert_eq!(held(&b), kept, "reopen reads back exactly what was held");
    assert_eq!((b.corrupt_records(), b.recovered_torn()), (0, 0));
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn nothing_to_free_keeps_reports_in_memory_and_retries() {
    let dir = temp_dir("memonly");
    let fs = FaultFs::default();
    fs.0.lock().unwrap().disk_bytes = Some(0);
    let mut b = ReportBuffer::open_with(&dir, fault_options(&fs, 1000, 4)).unwrap();
    for expected in 1..=5u64 {
        let e = b.push_with(report).unwrap_err();
        assert_eq!(e.held_seq(), Some(expected), "{e}");
    }
    assert_eq!(held(&b), vec![1, 2, 3, 4, 5], "held and sendable");
    assert_eq!(b.disk_full_dropped(), 0);
    assert!(b.storage_errors() >= 5);
    fs.0.lock().unwrap().disk_bytes = None;
    assert_eq!(b.push_with(report).unwrap(), 6);
    drop(b);
    let b = ReportBuffer::open(&dir, 1000).unwrap();
    assert_eq!(
        held(&b),
        (1..=6).collect::<Vec<_>>(),
        "the retries reached the disk"
    );
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn append_failing_mid_record_is_cut_back() {
    let dir = temp_dir("midrecord");
    let fs = FaultFs::default();
    let mut b = ReportBuffer::open_with(&dir, fault_options(&fs, 1000, 100)).unwrap();
    for _ in 0..3 {
        b.push_with(report).unwrap();
    }
    let seg = segments(&dir).pop().unwrap();
    let good = std::fs::metadata(&seg).unwrap().len();
    fs.0.lock().unwrap().fail_append_after = Some(12);
    let e = b.push_with(report).unwrap_err();
    assert_eq!(e.held_seq(), Some(4));
    assert_eq!(std::fs::metadata(&seg).unwrap().len(), good, "cut back");
    assert_eq!(b.len(), 4, "kept in memory");
    assert_eq!(b.push_with(report).unwrap(), 5, "the retry of 4 went first");
    drop(b);
    let b = ReportBuffer::open(&dir, 1000).unwrap();
    assert_eq!(held(&b), vec![1, 2, 3, 4, 5]);
    assert_eq!((b.corrupt_records(), b.recovered_torn()), (0, 0));
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn failed_cut_back_closes_the_segment_and_starts_a_new_one() {
    let dir = temp_dir("cutfails");
    let fs = FaultFs::default();
    let mut b = ReportBuffer::open_with(&dir, fault_options(&fs, 1000, 100)).unwrap();
    for _ in 0..3 {
        b.push_with(report).unwrap();
    }
    {
        let mut s = fs.0.lock().unwrap();
        s.fail_append_after = Some(12);
        s.fail_set_len = true;
    }
    assert!(b.push_with(report).is_err());
    fs.0.lock().unwrap().fail_set_len = false;
    assert_eq!(b.push_with(report).unwrap(), 5);
    assert_eq!(segments(&dir).len(), 2, "a new segment after the torn one");
    drop(b);
    let b = ReportBuffer::open(&dir, 1000).unwrap();
    assert_eq!(held(&b), vec![1, 2, 3, 4, 5]);
    assert_eq!(
        b.corrupt_records(),
        1,
        "the torn bytes inside the older segment"
    );
    assert_eq!(b.recovered_torn(), 0);
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn ack_does_no_io_on_the_caller() {
    let dir = temp_dir("ackio");
    let fs = FaultFs::default();
    let mut b = ReportBuffer::open_with(&dir, fault_options(&fs, 1000, 4)).unwrap();
    for _ in 0..40 {
        b.push_with(report).unwrap();
    }
    b.sync().unwrap();
    let before = segments(&dir).len();
    fs.0.lock().unwrap().calls.clear();
    for seq in 1..=40u64 {
        b.ack(seq).unwrap();
        let _ = (
            b.next_after(0u64),
            b.lowest_pending(),
            b.len(),
            b.storage_errors(),
        );
    }
    let me = std::thread::current().id();
    let on_caller: Vec<_> =
        fs.0.lock()
            .unwrap()
            .calls
            .iter()
            .filter(|c| c.1 == me)
            .map(|c| c.0)
            .collect();
    assert!(on_caller.is_empty(), "I/O on the ack thread: {on_caller:?}");
    b.sync().unwrap();
    let calls = fs.0.lock().unwrap().calls.clone();
    assert!(
        calls.iter().any(|c| c.0 == "remove"),
        "deletions happened: {calls:?}"
    );
    assert!(
        calls.iter().any(|c| c.0 == "rename"),
        "the floor was written"
    );
    assert!(
        calls.iter().all(|c| c.1 != me),
        "on the storage thread only"
    );
    assert!(segments(&dir).len() < before);
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------- model-based property test

#[derive(Debug, Clone)]
enum Op {
    Push(u8),
    /// Ack the pushed seq at this fraction (per 256) of the held ones.
    Ack(u8),
    Reopen,
    /// Close, cut this many bytes (modulo the last record's size, at least 1) off the newest
    /// segment's last record, reopen.
    Tear(u8),
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        4 => (1u8..6).prop_map(Op::Push),
        2 => any::<u8>().prop_map(Op::Ack),
        1 => Just(Op::Reopen),
        1 => any::<u8>().prop_map(Op::Tear),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Every pushed, not acked report is recovered after any reopen (except a torn last
    /// one), and seqs strictly increase across reopens.
    #[test]
    fn pushed_not_acked_survives_reopen_and_tear(ops in proptest::collection::vec(op(), 1..40)) {
        let dir = temp_dir("model");
        let open = || ReportBuffer::open_with(&dir, options(10_000, 3)).unwrap();
        let mut b = open();
        let mut model: BTreeMap<u64, FrameReport> = BTreeMap::new();
        let mut highest = 0u64;
        for op in ops {
            match op {
                Op::Push(n) => {
                    for _ in 0..n {
                        let seq = b.push_with(report).unwrap();
                        prop_assert!(seq > highest, "seq {} after {}", seq, highest);
                        highest = seq;
                        model.insert(seq, report(seq));
                    }
                }
                Op::Ack(at) => {
                    let keys: Vec<u64> = model.keys().copied().collect();
                    if let Some(&seq) = keys.get(keys.len() * at as usize / 256) {
                        b.ack(seq).unwrap();
                        model.retain(|&s, _| s > seq);
                    }
                }
                Op::Reopen => {
                    drop(b);
                    b = open();
                }
                Op::Tear(k) => {
                    b.close().unwrap();
                    if let Some(seg) = segments(&dir).pop() {
                        let bytes = std::fs::read(&seg).unwrap();
                        let scan = scan_segment(&bytes);
                        if let Some(&(seq, _)) = scan.records.last() {
                            let last_start = bytes.windows(4).rposition(|w| w == RECORD_MAGIC).unwrap();
                            let last_len = bytes.len() - last_start;
                            let cut = 1 + k as usize % last_len;
                            File::options().write(true).open(&seg).unwrap()
                                .set_len((bytes.len() - cut) as u64).unwrap();
                            model.remove(&seq);
                        }
                    }
                    b = open();
                }
            }
            let got: Vec<u64> = held(&b);
            let want: Vec<u64> = model.keys().copied().collect();
            prop_assert_eq!(&got, &want);
            for seq in &got {
                prop_assert_eq!(b.next_after(*seq - 1), model.get(seq));
            }
            prop_assert!(b.next_seq() > highest);
            prop_assert_eq!(b.corrupt_records(), 0);
        }
        drop(b);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// `open` on a directory of random files never panics, never fails, and can write.
    #[test]
    fn open_on_garbage_never_panics(files in proptest::collection::vec(
        (0usize..8, proptest::collection::vec(any::<u8>(), 0..300), any::<bool>()), 0..6)) {
        let names = [
            "seg-0000000001.log",
            "seg-00000000000000000005.log",
            "seg-99999999999999999999999.log",
            "seg-.log",
            "floor",
            "floor.tmp",
            "junk",
            "seg-00000000000000000009.log",
        ];
        let dir = temp_dir("garbage");
        std::fs::create_dir_all(&dir).unwrap();
        for (name, mut bytes, with_record) in files {
            if with_record {
                // A valid record spliced into the garbage.
                let payload = postcard::to_stdvec(&report(3)).unwrap();
                let at = bytes.len() / 2;
                let record = format::encode_record(3, &payload);
                bytes.splice(at..at, record);
            }
            std::fs::write(dir.join(names[name]), &bytes).unwrap();
        }
        std::fs::create_dir_all(dir.join("seg-00000000000000000007.log")).unwrap();
        let mut b = ReportBuffer::open(&dir, 100).unwrap();
        let seq = b.push_with(report).unwrap();
        prop_assert!(held(&b).contains(&seq));
        drop(b);
        let b = ReportBuffer::open(&dir, 100).unwrap();
        prop_assert!(held(&b).contains(&seq));
        prop_assert!(b.next_seq() > seq);
        drop(b);
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[test]
fn floor_is_written_lazily_but_on_sync() {
    let dir = temp_dir("lazyfloor");
    let fs = FaultFs::default();
    let mut b = ReportBuffer::open_with(
        &dir,
        BufferOptions {
            sync_interval: Duration::from_millis(10),
            floor_interval: Duration::from_secs(60),
            ..fault_options(&fs, 100, 0)
        },
    )
    .unwrap();
    for _ in 0..5 {
        b.push_with(report).unwrap();
    }
    fs.0.lock().unwrap().calls.clear();
    for seq in 1..=5u64 {
        b.ack(seq).unwrap();
    }
    std::thread::sleep(Duration::from_millis(150));
    let renames = |fs: &FaultFs| {
        fs.0.lock()
            .unwrap()
            .calls
            .iter()
            .filter(|c| c.0 == "rename")
            .count()
    };
    assert_eq!(renames(&fs), 0, "no floor write within floor_interval");
    b.sync().unwrap();
    assert_eq!(renames(&fs), 1, "sync writes the floor");
    drop(b);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_store_that_lost_its_memory_reissues_instead_of_deleting() {
    let dir = temp_dir("reissue");
    // A box whose floor and segments were lost starts at 1 again...
    let mut b = ReportBuffer::open(&dir, 100).unwrap();
    for _ in 0..3 {
        b.push_with(report).unwrap();
    }
    assert_eq!(b.next_after(0).map(|r| r.seq), Some(1));
    // ...while the host already holds up to 5_000_000 from its earlier life.
    assert_eq!(b.reissue_above_host(5_000_000).unwrap(), 3);
    let seqs: Vec<u64> = std::iter::successors(b.next_after(0), |r| b.next_after(r.seq))
        .map(|r| r.seq)
        .collect();
    let first = 5_000_000 + 1 + SKIP;
    assert_eq!(
        seqs,
        vec![first, first + 1, first + 2],
        "kept, with new seqs"
    );
    assert_eq!(b.lowest_pending(), first);
    // An intact store (host behind this open's seqs) is left alone.
    assert_eq!(b.reissue_above_host(10).unwrap(), 0);
    drop(b);
    // The reissued records are on disk: a reopen has them.
    let b = ReportBuffer::open(&dir, 100).unwrap();
    assert_eq!(b.len(), 3);
    assert_eq!(b.next_after(5_000_000).map(|r| r.seq), Some(first));
    std::fs::remove_dir_all(&dir).ok();
}
