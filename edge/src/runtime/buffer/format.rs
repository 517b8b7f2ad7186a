//! The report buffer's on-disk formats: segment records, the floor file, and the scan that
//! reads a segment back, resyncing past bad bytes instead of stopping at them.
//!
//! A record is `[magic "SVR1"][payload length u32 LE][seq u64 LE][CRC-32C u32 LE][payload]`
//! (20 header bytes); the CRC covers length, seq and payload. The magic lets a scan find the
//! next record after a bad one; the seq in the header lets it order records without decoding.

use protocol::FrameReport;

pub(super) const CASTAGNOLI: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

/// Sync word at the start of every record.
pub(super) const RECORD_MAGIC: [u8; 4] = *b"SVR1";
/// Bytes before a record's payload.
pub(super) const RECORD_HEADER_BYTES: usize = 20;
/// Largest payload accepted when reading back (a report is tens to hundreds of bytes;
/// anything bigger is corruption).
pub(super) const MAX_PAYLOAD_BYTES: usize = 1 << 20;

/// Sync word of the floor file.
const FLOOR_MAGIC: [u8; 4] = *b"SVF1";
/// `[magic][floor u64 LE][seq mark u64 LE][CRC-32C of the 20 bytes before u32 LE]`.
pub(super) const FLOOR_FILE_BYTES: usize = 24;

/// One record: header and payload.
pub(super) fn encode_record(seq: u64, payload: &[u8]) -> Vec<u8> {
    let mut record = Vec::with_capacity(RECORD_HEADER_BYTES + payload.len());
    record.extend_from_slice(&RECORD_MAGIC);
    record.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    record.extend_from_slice(&seq.to_le_bytes());
    let mut digest = CASTAGNOLI.digest();
    digest.update(&record[4..16]);
    digest.update(payload);
    record.extend_from_slice(&digest.finalize().to_le_bytes());
    record.extend_from_slice(payload);
    record
}

fn u32_at(bytes: &[u8], at: usize) -> Option<u32> {
    let b = bytes.get(at..at + 4)?;
    Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

fn u64_at(bytes: &[u8], at: usize) -> Option<u64> {
    let b = bytes.get(at..at + 8)?;
    let mut a = [0u8; 8];
    a.copy_from_slice(b);
    Some(u64::from_le_bytes(a))
}

/// The valid record at `pos`, if there is one: its seq, report and end offset.
fn record_at(bytes: &[u8], pos: usize) -> Option<(u64, FrameReport, usize)> {
    if bytes.get(pos..pos + 4)? != RECORD_MAGIC {
        return None;
    }
    let len = u32_at(bytes, pos + 4)? as usize;
    if len > MAX_PAYLOAD_BYTES {
        return None;
    }
    let seq = u64_at(bytes, pos + 8)?;
    let crc = u32_at(bytes, pos + 16)?;
    let start = pos + RECORD_HEADER_BYTES;
    let payload = bytes.get(start..start + len)?;
    let mut digest = CASTAGNOLI.digest();
    digest.update(&bytes[pos + 4..pos + 16]);
    digest.update(payload);
    if digest.finalize() != crc {
        return None;
    }
    // Any protocol version this build reads (records written before an upgrade); bytes
    // after the fields it knows are a newer writer's (a rollback), which the CRC vouches for:
    // the report is kept, as the evolution rule keeps them on the wire.
    let report = match FrameReport::take_from_bytes(payload) {
        Ok((report, _newer_fields)) => report,
        Err(_) => return None,
    };
    Some((seq, report, start + len))
}

/// Whether the bad bytes `tail` look like one record cut short (a crash mid-write): a
/// prefix of the magic, or a header whose declared record runs past the end.
fn looks_torn(tail: &[u8]) -> bool {
    let magic_len = tail.len().min(RECORD_MAGIC.len());
    if tail[..magic_len] != RECORD_MAGIC[..magic_len] {
        return false;
    }
    match u32_at(tail, 4) {
        None => true,
        Some(len) => {
            (len as usize) <= MAX_PAYLOAD_BYTES && tail.len() < RECORD_HEADER_BYTES + len as usize
        }
    }
}

/// What a scan of one segment found.
#[derive(Debug, Default)]
pub(super) struct SegmentScan {
    /// Valid records in file order: seq and report.
    pub records: Vec<(u64, FrameReport)>,
    /// End of the last valid record.
    pub good_len: u64,
    /// Bad stretches followed by a valid record (resynced past).
    pub corrupt_records: u64,
    /// Bytes in those stretches.
    pub corrupt_bytes: u64,
    /// Bad bytes after the last valid record.
    pub tail_bytes: u64,
    /// Whether that tail looks like one record cut short by a crash.
    pub tail_torn: bool,
}

/// Reads every valid record of a segment; a bad stretch is skipped by scanning forward to the
/// next valid record (bit rot in the middle loses only the records it hit).
pub(super) fn scan_segment(bytes: &[u8]) -> SegmentScan {
    let mut scan = SegmentScan::default();
    let mut pos = 0usize;
    while pos < bytes.len() {
        if let Some((seq, report, end)) = record_at(bytes, pos) {
            scan.records.push((seq, report));
            pos = end;
            scan.good_len = end as u64;
            continue;
        }
        match next_valid_record(bytes, pos + 1) {
            Some(next) => {
                scan.corrupt_records += 1;
                scan.corrupt_bytes += (next - pos) as u64;
                pos = next;
            }
            None => {
                scan.tail_bytes = (bytes.len() - pos) as u64;
                scan.tail_torn = looks_torn(&bytes[pos..]);
                break;
            }
        }
    }
    scan
}

/// Offset of the first valid record at or after `from`.
fn next_valid_record(bytes: &[u8], from: usize) -> Option<usize> {
    let mut at = from;
    while at + RECORD_HEADER_BYTES <= bytes.len() {
        let offset = bytes[at..]
            .windows(RECORD_MAGIC.len())
            .position(|w| w == RECORD_MAGIC)?;
        let candidate = at + offset;
        if record_at(bytes, candidate).is_some() {
            return Some(candidate);
        }
        at = candidate + 1;
    }
    None
}

/// The floor file's bytes: `floor` (every seq at or below it is gone) and `seq_mark` (a
/// seq this or an earlier process may already have used; the next open skips past it).
pub(super) fn encode_floor(floor: u64, seq_mark: u64) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(FLOOR_FILE_BYTES);
    bytes.extend_from_slice(&FLOOR_MAGIC);
    bytes.extend_from_slice(&floor.to_le_bytes());
    bytes.extend_from_slice(&seq_mark.to_le_bytes());
    let crc = CASTAGNOLI.checksum(&bytes);
    bytes.extend_from_slice(&crc.to_le_bytes());
    bytes
}

/// `(floor, seq_mark)` from a floor file, `None` when it is not one (wrong size, magic or
/// CRC: an old format or damage; a lost floor only means resending what the host dedups).
pub(super) fn decode_floor(bytes: &[u8]) -> Option<(u64, u64)> {
    if bytes.len() != FLOOR_FILE_BYTES || bytes[..4] != FLOOR_MAGIC {
        return None;
    }
    let crc = u32_at(bytes, 20)?;
    if CASTAGNOLI.checksum(&bytes[..20]) != crc {
        return None;
    }
    Some((u64_at(bytes, 4)?, u64_at(bytes, 12)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use protocol::{CameraKind, MaskStats};

    fn report(seq: u64) -> FrameReport {
        FrameReport {
            seq,
            camera: CameraKind::Ir,
            capture_time_us: seq * 10,
            detections: vec![],
            heat_spots: vec![],
            mask: MaskStats::default(),
            site_from_rig: None,
            appearance: Vec::new(),
        }
    }

    fn record(seq: u64) -> Vec<u8> {
        encode_record(seq, &postcard::to_stdvec(&report(seq)).unwrap())
    }

    #[test]
    fn floor_round_trips_and_rejects_damage() {
        let bytes = encode_floor(7, 1 << 40);
        assert_eq!(decode_floor(&bytes), Some((7, 1 << 40)));
        for i in 0..bytes.len() {
            let mut bad = bytes.clone();
            bad[i] ^= 0x10;
            assert_eq!(decode_floor(&bad), None, "flip at {i}");
        }
        assert_eq!(decode_floor(&bytes[..8]), None);
    }

    #[test]
    fn torn_tail_is_told_from_garbage() {
        let mut bytes = record(1);
        let full = bytes.len();
        bytes.extend_from_slice(&record(2)[..10]);
        let scan = scan_segment(&bytes);
        assert_eq!(scan.records.len(), 1);
        assert_eq!(scan.good_len, full as u64);
        assert!(scan.tail_torn);
        bytes.truncate(full);
        bytes.extend_from_slice(b"old format bytes, no magic");
        let scan = scan_segment(&bytes);
        assert!(!scan.tail_torn);
        assert_eq!(scan.tail_bytes, 26);
    }

    proptest! {
        /// Any garbage inserted between records costs at most the records it touches and is
        /// counted; every untouched record is read back.
        #[test]
        fn scan_resyncs_past_garbage(n in 1usize..8, at in 0usize..8, junk in proptest::collection::vec(any::<u8>(), 1..64)) {
            let at = at % n;
            let mut bytes = Vec::new();
            for seq in 0..n as u64 {
                if seq as usize == at {
                    bytes.extend_from_slice(&junk);
                }
                bytes.extend_from_slice(&record(seq + 1));
            }
            let scan = scan_segment(&bytes);
            let seqs: Vec<u64> = scan.records.iter().map(|r| r.0).collect();
            prop_assert_eq!(seqs, (1..=n as u64).collect::<Vec<_>>());
            prop_assert_eq!(scan.corrupt_records, 1);
            prop_assert_eq!(scan.corrupt_bytes, junk.len() as u64);
        }
    }
}
