//! Fuzz target: the bodies of the construction-progress messages (kinds 22 ElementRegions,
//! host → box, and 23 ElementEvidence, box → host), decoded as a reader does after opening a
//! sealed frame. The first byte picks the kind. Invariant: no panic, and whatever decodes
//! encodes again to a body that decodes to the same message.

#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::{Message, MessageKind};

fuzz_target!(|data: &[u8]| {
    let Some((&pick, body)) = data.split_first() else { return };
    let kind = if pick & 1 == 0 {
        MessageKind::ElementRegions
    } else {
        MessageKind::ElementEvidence
    };
    if let Ok(message) = Message::decode_body(kind, body) {
        let mut again = Vec::new();
        message.encode_body(&mut again).expect("a decoded message encodes");
        let back = Message::decode_body(kind, &again).expect("its own encoding decodes");
        assert_eq!(back, message);
    }
});
