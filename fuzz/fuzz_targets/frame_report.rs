//! Fuzz target: FrameReport bodies of protocol 3 (no appearance) and 4 (packed 20-bit
//! appearance descriptors appended), decoded as a reader does after opening a sealed frame.
//! Invariants: no panic; whatever decodes encodes again to a body that decodes and encodes to
//! the same bytes; a decoded report's descriptors are 20-bit values.

#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::{Appearance, FrameReport, Message, MessageKind};

fuzz_target!(|body: &[u8]| {
    if let Ok((report, _rest)) = FrameReport::take_from_bytes(body) {
        assert!(report.appearance.iter().all(|a| a.0 < 1 << Appearance::BITS));
        let message = Message::FrameReport(report);
        let mut again = Vec::new();
        message.encode_body(&mut again).expect("a decoded report encodes");
        let back = Message::decode_body(MessageKind::FrameReport, &again)
            .expect("its own encoding decodes");
        // Bytes, not structs: a pose may decode as NaN, and NaN != NaN.
        let mut twice = Vec::new();
        back.encode_body(&mut twice).expect("it encodes again");
        assert_eq!(twice, again);
    }
});
