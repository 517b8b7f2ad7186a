//! Fuzz target: the receive path of a link. The first input byte picks chunk sizes, the
//! rest is fed to the streaming `FrameDecoder` in those chunks; every payload goes through
//! header decoding, plain message decoding and the authenticated opener. Invariants: no
//! panic, the decoder never buffers more than `MAX_FRAME_LEN`, payloads are within it.

#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::auth::Opener;
use protocol::envelope::{decode_plain, Header};
use protocol::framing::{FrameDecoder, MAX_FRAME_LEN};

fuzz_target!(|data: &[u8]| {
    let Some((&chunking, stream)) = data.split_first() else { return };
    let mut decoder = FrameDecoder::new();
    let mut opener = Opener::new([0x5a; 32], 77);
    let mut at = 0;
    let mut step = usize::from(chunking % 64) + 1;
    while at < stream.len() {
        let n = step.min(stream.len() - at);
        decoder.push(&stream[at..at + n], |payload| {
            assert!(payload.len() <= MAX_FRAME_LEN);
            let _ = Header::decode(payload);
            let _ = decode_plain(payload);
            let _ = opener.open(payload);
        });
        assert!(decoder.buffered_len() <= MAX_FRAME_LEN);
        at += n;
        // Vary chunk sizes deterministically from the first byte.
        step = (step * 7 + usize::from(chunking)) % 97 + 1;
    }
});
