//! Framing: `0x00 ‖ COBS(payload ‖ CRC-32(payload) as 4 LE bytes) ‖ 0x00`, and a sans-IO
//! streaming [`FrameDecoder`].
//!
//! COBS (consistent overhead byte stuffing) removes every 0x00 from the frame, so 0x00 is an
//! unambiguous delimiter: after line noise or a lost byte the decoder resynchronises at the
//! next 0x00. A delimiter is written before *and* after each frame, so garbage that arrives
//! while the link is idle costs only itself, never the next frame. Empty frames (two
//! delimiters in a row) are idle filler and ignored without counting.
//!
//! ```text
//! 0x00 | COBS-encoded ( payload ... | crc32 LE 4 B ) | 0x00
//!        overhead: 1 byte + 1 per 254 bytes
//! ```
//!
//! CRC is CRC-32/ISO-HDLC (the Ethernet/zlib CRC) over the payload.

use crc::{Crc, CRC_32_ISO_HDLC};

/// Largest COBS-encoded frame (between the delimiters) the decoder accepts, bytes. Anything
/// longer is dropped and counted as oversize; the decoder never buffers more than this.
pub const MAX_FRAME_LEN: usize = 8192;

/// Largest payload [`encode_frame`] accepts, bytes: its encoding with CRC always fits
/// [`MAX_FRAME_LEN`].
pub const MAX_PAYLOAD_LEN: usize = MAX_FRAME_LEN - CRC_LEN - (MAX_FRAME_LEN / 254) - 2;

/// Length of the CRC trailer, bytes.
pub const CRC_LEN: usize = 4;

const CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);

/// Errors encoding a frame.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum FrameError {
    /// The payload is larger than [`MAX_PAYLOAD_LEN`].
    #[error("payload of {len} bytes exceeds the maximum of {max}")]
    PayloadTooLarge {
        /// Payload length, bytes.
        len: usize,
        /// [`MAX_PAYLOAD_LEN`].
        max: usize,
    },
}

/// CRC-32 of `bytes` as used in the frame trailer.
pub fn crc32(bytes: &[u8]) -> u32 {
    CRC32.checksum(bytes)
}

/// Upper bound of the COBS encoding length of `len` input bytes.
pub const fn cobs_max_encoded_len(len: usize) -> usize {
    len + len / 254 + 1
}

/// Appends the COBS encoding of `input` to `out` (no delimiter).
pub fn cobs_encode(input: &[u8], out: &mut Vec<u8>) {
    out.reserve(cobs_max_encoded_len(input.len()));
    let mut code_index = out.len();
    out.push(0); // placeholder for the first code byte
    let mut code: u8 = 1;
    for &byte in input {
        if byte == 0 {
            out[code_index] = code;
            code_index = out.len();
            out.push(0);
            code = 1;
        } else {
            out.push(byte);
            code += 1;
            if code == 0xFF {
                out[code_index] = code;
                code_index = out.len();
                out.push(0);
                code = 1;
            }
        }
    }
    out[code_index] = code;
}

/// Decodes COBS in place (the output is never longer than the input); returns the decoded
/// length, or `None` if the input is not valid COBS (a 0x00 inside, or a code byte pointing
/// past the end).
pub fn cobs_decode_in_place(buf: &mut [u8]) -> Option<usize> {
    let mut read = 0;
    let mut write = 0;
    while read < buf.len() {
        let code = buf[read] as usize;
        if code == 0 {
            return None;
        }
        read += 1;
        let end = read + code - 1;
        if end > buf.len() {
            return None;
        }
        while read < end {
            let byte = buf[read];
            if byte == 0 {
                return None;
            }
            buf[write] = byte;
            write += 1;
            read += 1;
        }
        if code != 0xFF && read < buf.len() {
            buf[write] = 0;
            write += 1;
        }
    }
    Some(write)
}

/// Appends one complete frame for `payload` to `out`: delimiter, COBS(payload ‖ CRC),
/// delimiter.
pub fn encode_frame(payload: &[u8], out: &mut Vec<u8>) -> Result<(), FrameError> {
    if payload.len() > MAX_PAYLOAD_LEN {
        return Err(FrameError::PayloadTooLarge {
            len: payload.len(),
            max: MAX_PAYLOAD_LEN,
        });
    }
    let mut raw = Vec::with_capacity(payload.len() + CRC_LEN);
    raw.extend_from_slice(payload);
    raw.extend_from_slice(&crc32(payload).to_le_bytes());
    out.push(0);
    cobs_encode(&raw, out);
    out.push(0);
    Ok(())
}

/// Bytes one frame of a `payload_len`-byte payload occupies on the wire, with both
/// delimiters (exact only for payloads without long zero-free runs; an upper bound always).
pub const fn frame_len_upper_bound(payload_len: usize) -> usize {
    cobs_max_encoded_len(payload_len + CRC_LEN) + 2
}

/// What the decoder has seen, cumulative.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Bytes fed in.
    pub bytes_in: u64,
    /// Frames that passed COBS and CRC and were yielded.
    pub frames_ok: u64,
    /// Bytes discarded (garbage, broken frames, oversize frames), delimiters excluded.
    pub bytes_dropped: u64,
    /// Frames that decoded as COBS but failed the CRC (or were shorter than the CRC).
    pub crc_errors: u64,
    /// Frames that were not valid COBS.
    pub cobs_errors: u64,
    /// Frames longer than [`MAX_FRAME_LEN`] (dropped without buffering beyond the limit).
    pub oversize_frames: u64,
}

impl DecoderStats {
    /// All frames that were dropped for any reason.
    pub fn frames_dropped(&self) -> u64 {
        self.crc_errors + self.cobs_errors + self.oversize_frames
    }
}

/// Sans-IO streaming frame decoder: feed byte chunks of any size with [`FrameDecoder::push`],
/// get whole CRC-checked payloads. Holds at most [`MAX_FRAME_LEN`] bytes.
#[derive(Debug)]
pub struct FrameDecoder {
    buf: Vec<u8>,
    /// The current frame has exceeded the limit; drop bytes until the next delimiter.
    overflowing: bool,
    stats: DecoderStats,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// An empty decoder (waits for the first delimiter-terminated frame).
    pub fn new() -> Self {
        Self {
            buf: Vec::new(),
            overflowing: false,
            stats: DecoderStats::default(),
        }
    }

    /// Cumulative counters.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes of the current, unfinished frame held in the buffer.
    pub fn buffered_len(&self) -> usize {
        self.buf.len()
    }

    /// Feeds `chunk`; calls `on_payload` with every complete, CRC-checked payload (CRC
    /// removed), in order. The slice is only valid during the call.
    pub fn push(&mut self, chunk: &[u8], mut on_payload: impl FnMut(&[u8])) {
        self.stats.bytes_in += chunk.len() as u64;
        let mut rest = chunk;
        while !rest.is_empty() {
            match rest.iter().position(|&b| b == 0) {
                None => {
                    self.absorb(rest);
                    rest = &[];
                }
                Some(at) => {
                    self.absorb(&rest[..at]);
                    self.finish_frame(&mut on_payload);
                    rest = &rest[at + 1..];
                }
            }
        }
    }

    /// Feeds `chunk` and collects the payloads (convenience for tests and tools).
    pub fn push_collect(&mut self, chunk: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        self.push(chunk, |payload| out.push(payload.to_vec()));
        out
    }

    fn absorb(&mut self, bytes: &[u8]) {
        if self.overflowing {
            self.stats.bytes_dropped += bytes.len() as u64;
            return;
        }
        if self.buf.len() + bytes.len() > MAX_FRAME_LEN {
            self.stats.bytes_dropped += (self.buf.len() + bytes.len()) as u64;
            self.stats.oversize_frames += 1;
            self.buf.clear();
            self.overflowing = true;
            return;
        }
        if self.buf.capacity() == 0 {
            self.buf.reserve_exact(MAX_FRAME_LEN);
        }
        self.buf.extend_from_slice(bytes);
    }

    fn finish_frame(&mut self, on_payload: &mut impl FnMut(&[u8])) {
        if self.overflowing {
            self.overflowing = false;
            return;
        }
        if self.buf.is_empty() {
            return;
        }
        let encoded_len = self.buf.len() as u64;
        match cobs_decode_in_place(&mut self.buf) {
            None => {
                self.stats.cobs_errors += 1;
                self.stats.bytes_dropped += encoded_len;
            }
            Some(len) if len < CRC_LEN => {
                self.stats.crc_errors += 1;
                self.stats.bytes_dropped += encoded_len;
            }
            Some(len) => {
                let (payload, trailer) = self.buf[..len].split_at(len - CRC_LEN);
                let expected = u32::from_le_bytes([trailer[0], trailer[1], trailer[2], trailer[3]]);
                if crc32(payload) == expected {
                    self.stats.frames_ok += 1;
                    on_payload(payload);
                } else {
                    self.stats.crc_errors += 1;
                    self.stats.bytes_dropped += encoded_len;
                }
            }
        }
        self.buf.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(payload: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        encode_frame(payload, &mut out).unwrap();
        out
    }

    #[test]
    fn cobs_known_vectors() {
        // Vectors from the COBS paper / Wikipedia examples.
        let cases: &[(&[u8], &[u8])] = &[
            (&[0x00], &[0x01, 0x01]),
            (&[0x00, 0x00], &[0x01, 0x01, 0x01]),
            (&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]),
            (&[0x11, 0x22, 0x33, 0x44], &[0x05, 0x11, 0x22, 0x33, 0x44]),
            (&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]),
        ];
        for (raw, encoded) in cases {
            let mut out = Vec::new();
            cobs_encode(raw, &mut out);
            assert_eq!(&out, encoded, "encoding {raw:02x?}");
            let mut buf = out.clone();
            let n = cobs_decode_in_place(&mut buf).unwrap();
            assert_eq!(&buf[..n], *raw);
        }
    }

    #[test]
    fn cobs_254_run_boundaries() {
        for len in [253usize, 254, 255, 508, 509, 1000] {
            let raw: Vec<u8> = (0..len).map(|i| (i % 255 + 1) as u8).collect();
            let mut out = Vec::new();
            cobs_encode(&raw, &mut out);
            assert!(!out.contains(&0));
            assert!(out.len() <= cobs_max_encoded_len(len));
            let n = cobs_decode_in_place(&mut out).unwrap();
            assert_eq!(&out[..n], &raw[..]);
        }
    }

    #[test]
    fn decoder_yields_frames_byte_by_byte() {
        let mut wire = frame(b"hello");
        wire.extend(frame(&[0, 0, 1, 0]));
        let mut dec = FrameDecoder::new();
        let mut got = Vec::new();
        for b in &wire {
            got.extend(dec.push_collect(std::slice::from_ref(b)));
        }
        assert_eq!(got, vec![b"hello".to_vec(), vec![0, 0, 1, 0]]);
        assert_eq!(dec.stats().frames_ok, 2);
        assert_eq!(dec.stats().bytes_dropped, 0);
    }

    #[test]
    fn garbage_is_counted_and_next_frame_survives() {
        let mut wire = b"\x13\x37garbage".to_vec();
        wire.extend(frame(b"after"));
        let mut dec = FrameDecoder::new();
        assert_eq!(dec.push_collect(&wire), vec![b"after".to_vec()]);
        assert_eq!(dec.stats().bytes_dropped, 9);
        assert_eq!(dec.stats().crc_errors + dec.stats().cobs_errors, 1);
    }

    #[test]
    fn flipped_bit_fails_crc() {
        let mut wire = frame(b"payload bytes");
        wire[5] ^= 0x04;
        let mut dec = FrameDecoder::new();
        assert!(dec.push_collect(&wire).is_empty());
        assert_eq!(dec.stats().frames_dropped(), 1);
    }

    #[test]
    fn oversize_is_dropped_without_growing() {
        let mut dec = FrameDecoder::new();
        let big = vec![0x55u8; MAX_FRAME_LEN * 3];
        for chunk in big.chunks(1000) {
            assert!(dec.push_collect(chunk).is_empty());
            assert!(dec.buffered_len() <= MAX_FRAME_LEN);
        }
        let mut tail = vec![];
        tail.extend(frame(b"ok"));
        assert_eq!(dec.push_collect(&tail), vec![b"ok".to_vec()]);
        assert_eq!(dec.stats().oversize_frames, 1);
        assert_eq!(dec.stats().bytes_dropped, big.len() as u64);
    }

    #[test]
    fn largest_payload_fits_and_larger_is_refused() {
        let payload = vec![7u8; MAX_PAYLOAD_LEN];
        let wire = frame(&payload);
        assert!(wire.len() - 2 <= MAX_FRAME_LEN);
        let mut dec = FrameDecoder::new();
        assert_eq!(dec.push_collect(&wire), vec![payload]);
        let mut out = Vec::new();
        assert!(matches!(
            encode_frame(&vec![0u8; MAX_PAYLOAD_LEN + 1], &mut out),
            Err(FrameError::PayloadTooLarge { .. })
        ));
    }
}
