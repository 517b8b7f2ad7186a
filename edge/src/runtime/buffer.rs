//! The bounded buffer of reports not yet acked by the host, kept on disk so that a link
//! outage or a box reboot loses nothing while the buffer lasts.
//!
//! On disk (a buffer directory per device):
//! - `seg-<first seq, 10 digits>.log`: append-only segment files of records
//!   `[payload length u32 LE][CRC-32C of payload u32 LE][payload = postcard FrameReport]`;
//!   a new segment starts every `segment_records` reports;
//! - `floor`: `[seq u32 LE][CRC-32C of those 4 bytes u32 LE]`: every report with
//!   `seq <= floor` is gone (acked, or dropped on overflow), written by rename.
//!
//! Opening a directory reads every segment, skips records at or below the floor, and stops
//! a segment at its first torn or corrupt record (a crash mid-write), truncating it there.
//! A segment whose last record is at or below the floor is deleted. Sequence numbers start
//! at 1 and continue after the highest one seen (so a reboot never reuses a seq). Records are
//! written through to the OS at once (a process crash loses nothing) and fsynced by
//! [`ReportBuffer::sync`], which the runtime calls every health period (a power loss loses at
//! most that period).
//!
//! In memory the buffer also keeps the decoded reports, bounded by the same capacity.

use std::collections::VecDeque;
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use protocol::FrameReport;

const CASTAGNOLI: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);
/// Largest record payload accepted when reading a segment back (a report is a few hundred
/// bytes; anything bigger is corruption).
const MAX_RECORD_BYTES: usize = 1 << 20;

/// Errors of the on-disk buffer.
#[derive(Debug, thiserror::Error)]
pub enum BufferError {
    /// A buffer file or directory could not be read or written.
    #[error("report buffer {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A report could not be encoded.
    #[error("cannot encode report seq {seq}: {reason}")]
    Encode {
        /// The report's seq.
        seq: u64,
        /// What postcard said.
        reason: String,
    },
}

#[derive(Debug)]
struct Segment {
    path: PathBuf,
    last_seq: u64,
    records: usize,
}

/// Reports waiting for an ack, in seq order.
#[derive(Debug)]
pub struct ReportBuffer {
    dir: Option<PathBuf>,
    capacity: usize,
    segment_records: usize,
    reports: VecDeque<FrameReport>,
    /// Every report with `seq <= floor` is gone.
    floor: u64,
    floor_written: u64,
    next_seq: u64,
    overflowed: u64,
    /// Closed segments (oldest first) and the open one (last).
    segments: Vec<Segment>,
    writer: Option<File>,
    recovered_torn: u64,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> BufferError + '_ {
    move |source| BufferError::Io {
        path: path.into(),
        source,
    }
}

impl ReportBuffer {
    /// A buffer kept in memory only (lost on restart).
    pub fn in_memory(capacity: usize) -> Self {
        Self {
            dir: None,
            capacity: capacity.max(1),
            segment_records: 0,
            reports: VecDeque::new(),
            floor: 0,
            floor_written: 0,
            next_seq: 1,
            overflowed: 0,
            segments: Vec::new(),
            writer: None,
            recovered_torn: 0,
        }
    }

    /// Opens (or creates) the buffer in `dir`, recovering what a previous run left.
    pub fn open(dir: &Path, capacity: usize) -> Result<Self, BufferError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let mut buffer = Self::in_memory(capacity);
        buffer.dir = Some(dir.to_path_buf());
        buffer.segment_records = (buffer.capacity / 16).clamp(16, 4096);
        buffer.floor = read_floor(&dir.join("floor"))?;
        buffer.floor_written = buffer.floor;
        let mut max_seq = buffer.floor;

        let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(io_err(dir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("seg-") && n.ends_with(".log"))
            })
            .collect();
        names.sort();
        for path in names {
            let (reports, good_len, torn) = read_segment(&path)?;
            if torn {
                buffer.recovered_torn += 1;
                let file = OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(io_err(&path))?;
                file.set_len(good_len).map_err(io_err(&path))?;
            }
            let last_seq = reports.last().map(|r| r.seq).unwrap_or(0);
            max_seq = max_seq.max(last_seq);
            if last_seq <= buffer.floor {
                std::fs::remove_file(&path).map_err(io_err(&path))?;
                continue;
            }
            let records = reports.len();
            for report in reports {
                if report.seq > buffer.floor
                    && buffer.reports.back().is_none_or(|b| report.seq > b.seq)
                {
                    buffer.reports.push_back(report);
                }
            }
            buffer.segments.push(Segment {
                path,
                last_seq,
                records,
            });
        }
        buffer.next_seq = max_seq.saturating_add(1);
        while buffer.reports.len() > buffer.capacity {
            buffer.drop_oldest();
        }
        buffer.trim_segments()?;
        Ok(buffer)
    }

    /// Stores a new report: `make` gets the report's seq and builds it. When full, the
    /// oldest report is dropped (counted in [`overflowed`](Self::overflowed)).
    pub fn push_with(&mut self, make: impl FnOnce(u64) -> FrameReport) -> Result<u64, BufferError> {
        let seq = self.next_seq;
        let mut report = make(seq);
        report.seq = seq;
        if self.dir.is_some() {
            self.append_to_disk(&report)?;
        }
        self.next_seq = seq.saturating_add(1);
        self.reports.push_back(report);
        if self.reports.len() > self.capacity {
            self.drop_oldest();
            self.trim_segments()?;
        }
        Ok(seq)
    }

    fn drop_oldest(&mut self) {
        if let Some(old) = self.reports.pop_front() {
            self.overflowed += 1;
            self.floor = self.floor.max(old.seq);
        }
    }

    fn append_to_disk(&mut self, report: &FrameReport) -> Result<(), BufferError> {
        let Some(dir) = self.dir.clone() else {
            return Ok(());
        };
        let payload = postcard::to_stdvec(report).map_err(|e| BufferError::Encode {
            seq: report.seq,
            reason: e.to_string(),
        })?;
        let needs_new = match self.segments.last() {
            None => true,
            Some(seg) => self.writer.is_none() || seg.records >= self.segment_records,
        };
        if needs_new {
            let path = dir.join(format!("seg-{:010}.log", report.seq));
            let file = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(io_err(&path))?;
            if let Some(old) = self.writer.take() {
                // The finished segment is made durable before moving on.
                let _ = old.sync_data();
            }
            self.writer = Some(file);
            self.segments.push(Segment {
                path,
                last_seq: 0,
                records: 0,
            });
        }
        let mut record = Vec::with_capacity(8 + payload.len());
        record.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        record.extend_from_slice(&CASTAGNOLI.checksum(&payload).to_le_bytes());
        record.extend_from_slice(&payload);
        let (Some(file), Some(seg)) = (self.writer.as_mut(), self.segments.last_mut()) else {
            return Ok(());
        };
        file.write_all(&record).map_err(io_err(&seg.path))?;
        seg.last_seq = report.seq;
        seg.records += 1;
        Ok(())
    }

    /// The host has everything up to and including `seq`: drop those reports.
    pub fn ack(&mut self, seq: u64) -> Result<(), BufferError> {
        if seq <= self.floor {
            return Ok(());
        }
        self.floor = seq;
        while self.reports.front().is_some_and(|r| r.seq <= seq) {
            self.reports.pop_front();
        }
        if self.next_seq <= seq {
            // The host knows seqs we never made (our buffer was wiped): continue above them,
            // or the host would drop our new reports as duplicates.
            self.next_seq = seq.saturating_add(1);
        }
        self.trim_segments()
    }

    fn trim_segments(&mut self) -> Result<(), BufferError> {
        let floor = self.floor;
        let open_index = self.segments.len().checked_sub(1);
        let mut removed_open = false;
        let mut kept = Vec::with_capacity(self.segments.len());
        for (i, seg) in self.segments.drain(..).enumerate() {
            let is_open = Some(i) == open_index;
            if seg.records > 0 && seg.last_seq <= floor {
                std::fs::remove_file(&seg.path).map_err(io_err(&seg.path))?;
                removed_open |= is_open;
            } else {
                kept.push(seg);
            }
        }
        self.segments = kept;
        if removed_open {
            self.writer = None;
        }
        if self.dir.is_some() && self.floor != self.floor_written {
            self.write_floor()?;
        }
        Ok(())
    }

    fn write_floor(&mut self) -> Result<(), BufferError> {
        let Some(dir) = &self.dir else { return Ok(()) };
        let tmp = dir.join("floor.tmp");
        let mut bytes = self.floor.to_le_bytes().to_vec();
        bytes.extend_from_slice(&CASTAGNOLI.checksum(&self.floor.to_le_bytes()).to_le_bytes());
        std::fs::write(&tmp, &bytes).map_err(io_err(&tmp))?;
        let path = dir.join("floor");
        std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
        self.floor_written = self.floor;
        Ok(())
    }

    /// Makes everything written so far durable (fsync of the open segment).
    pub fn sync(&mut self) -> Result<(), BufferError> {
        if let (Some(file), Some(seg)) = (self.writer.as_ref(), self.segments.last()) {
            file.sync_data().map_err(io_err(&seg.path))?;
        }
        Ok(())
    }

    /// The first report with a seq above `seq` (the next one to send after `seq`).
    pub fn next_after(&self, seq: u64) -> Option<&FrameReport> {
        let index = self.reports.partition_point(|r| r.seq <= seq);
        self.reports.get(index)
    }

    /// Reports waiting for an ack.
    pub fn len(&self) -> usize {
        self.reports.len()
    }

    /// Whether every report is acked.
    pub fn is_empty(&self) -> bool {
        self.reports.is_empty()
    }

    /// Most reports held.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Reports dropped because the buffer was full (since this process opened it).
    pub fn overflowed(&self) -> u64 {
        self.overflowed
    }

    /// Highest seq acked or dropped.
    pub fn floor(&self) -> u64 {
        self.floor
    }

    /// Every seq below this that the host does not hold will never be sent.
    pub fn lowest_pending(&self) -> u64 {
        self.reports.front().map_or(self.next_seq, |r| r.seq)
    }

    /// The seq the next report gets.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Segments found torn (crash mid-write) and truncated when opening.
    pub fn recovered_torn(&self) -> u64 {
        self.recovered_torn
    }

    /// Segment files on disk now.
    pub fn segment_count(&self) -> usize {
        self.segments.len()
    }
}

fn read_floor(path: &Path) -> Result<u64, BufferError> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(source) => {
            return Err(BufferError::Io {
                path: path.into(),
                source,
            })
        }
    };
    if bytes.len() != 12 {
        return Ok(0);
    }
    let mut floor = [0u8; 8];
    floor.copy_from_slice(&bytes[..8]);
    let crc = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
    // A corrupt floor only means resending reports the host already has (it dedups by seq).
    Ok(if CASTAGNOLI.checksum(&floor) == crc {
        u64::from_le_bytes(floor)
    } else {
        0
    })
}

/// Reads a segment: the good reports, the byte length they span, and whether a torn or
/// corrupt tail followed them.
fn read_segment(path: &Path) -> Result<(Vec<FrameReport>, u64, bool), BufferError> {
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(io_err(path))?;
    let mut reports = Vec::new();
    let mut pos = 0usize;
    while pos < bytes.len() {
        let Some(head) = bytes.get(pos..pos + 8) else {
            return Ok((reports, pos as u64, true));
        };
        let len = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let crc = u32::from_le_bytes([head[4], head[5], head[6], head[7]]);
        if len > MAX_RECORD_BYTES {
            return Ok((reports, pos as u64, true));
        }
        let Some(payload) = bytes.get(pos + 8..pos + 8 + len) else {
            return Ok((reports, pos as u64, true));
        };
        if CASTAGNOLI.checksum(payload) != crc {
            return Ok((reports, pos as u64, true));
        }
        match postcard::from_bytes::<FrameReport>(payload) {
            Ok(report) => reports.push(report),
            Err(_) => return Ok((reports, pos as u64, true)),
        }
        pos += 8 + len;
    }
    Ok((reports, pos as u64, false))
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{CameraKind, Detection, MaskStats, QBox};

    fn report(seq: u64) -> FrameReport {
        FrameReport {
            seq,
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
        }
    }

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("edge-buffer-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn seqs_start_at_one_and_ack_trims() {
        let mut b = ReportBuffer::in_memory(10);
        for _ in 0..5 {
            b.push_with(report).unwrap();
        }
        assert_eq!(b.next_after(0).map(|r| r.seq), Some(1));
        assert_eq!(b.next_after(3).map(|r| r.seq), Some(4));
        b.ack(3).unwrap();
        assert_eq!(b.len(), 2);
        assert_eq!(b.next_after(0).map(|r| r.seq), Some(4));
        assert!(b.next_after(5).is_none());
    }

    #[test]
    fn overflow_drops_oldest_and_counts() {
        let mut b = ReportBuffer::in_memory(3);
        for _ in 0..7 {
            b.push_with(report).unwrap();
        }
        assert_eq!(b.len(), 3);
        assert_eq!(b.overflowed(), 4);
        assert_eq!(b.next_after(0).map(|r| r.seq), Some(5));
    }

    #[test]
    fn host_ahead_of_us_moves_next_seq() {
        let mut b = ReportBuffer::in_memory(3);
        b.ack(41).unwrap();
        assert_eq!(b.push_with(report).unwrap(), 42);
    }

    #[test]
    fn survives_restart_and_keeps_seqs_increasing() {
        let dir = temp_dir("restart");
        {
            let mut b = ReportBuffer::open(&dir, 1000).unwrap();
            for _ in 0..50 {
                b.push_with(report).unwrap();
            }
            b.ack(20).unwrap();
        }
        let mut b = ReportBuffer::open(&dir, 1000).unwrap();
        assert_eq!(b.len(), 30);
        assert_eq!(b.next_after(0), Some(&report(21)));
        assert_eq!(b.push_with(report).unwrap(), 51);
        b.ack(51).unwrap();
        assert!(b.is_empty());
        assert_eq!(b.segment_count(), 0, "fully acked segments are deleted");
        drop(b);
        let mut b = ReportBuffer::open(&dir, 1000).unwrap();
        assert!(b.is_empty());
        assert_eq!(
            b.push_with(report).unwrap(),
            52,
            "seq continues after a fully acked restart"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn torn_tail_is_cut_and_writing_continues() {
        let dir = temp_dir("torn");
        {
            let mut b = ReportBuffer::open(&dir, 100).unwrap();
            for _ in 0..5 {
                b.push_with(report).unwrap();
            }
        }
        let seg = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|e| e == "log"))
            .unwrap();
        let mut f = OpenOptions::new().append(true).open(&seg).unwrap();
        f.write_all(&[40, 0, 0, 0, 1, 2, 3]).unwrap();
        drop(f);
        let mut b = ReportBuffer::open(&dir, 100).unwrap();
        assert_eq!(b.recovered_torn(), 1);
        assert_eq!(b.len(), 5);
        assert_eq!(b.push_with(report).unwrap(), 6);
        drop(b);
        let b = ReportBuffer::open(&dir, 100).unwrap();
        assert_eq!(b.recovered_torn(), 0);
        assert_eq!(b.len(), 6);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn disk_overflow_deletes_old_segments() {
        let dir = temp_dir("overflow");
        let mut b = ReportBuffer::open(&dir, 32).unwrap();
        for _ in 0..400 {
            b.push_with(report).unwrap();
        }
        assert_eq!(b.len(), 32);
        assert_eq!(b.overflowed(), 368);
        assert!(b.segment_count() <= 3, "{} segments", b.segment_count());
        drop(b);
        let b = ReportBuffer::open(&dir, 32).unwrap();
        assert_eq!(b.len(), 32);
        assert_eq!(b.next_after(0).map(|r| r.seq), Some(369));
        std::fs::remove_dir_all(&dir).ok();
    }
}
