//! Fuzz target: the Noise handshake messages a host or a box reads from the wire before any
//! session exists (`HandshakeInit`, `HandshakeFinish` on the host; `HandshakeResponse` on the
//! box), framed or not. Invariants: no panic; a response the fuzzer made never verifies on a
//! box (it would need the host's secret). A finish can be valid from any static key, so for
//! the host side only "no panic" is checked (the registry decides who gets in).

#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::envelope::decode_plain;
use protocol::noise::{Initiator, Responder};
use protocol::{Message, SecretKey};

fuzz_target!(|data: &[u8]| {
    let host = SecretKey::from_bytes([0x11; 32]);
    let boxk = SecretKey::from_bytes([0x22; 32]);
    // As a whole envelope payload, then as bare Noise bytes.
    let noise = match decode_plain(data) {
        Ok((_, Message::HandshakeInit(m)))
        | Ok((_, Message::HandshakeResponse(m)))
        | Ok((_, Message::HandshakeFinish(m))) => m.noise,
        _ => data.to_vec(),
    };
    let (first, rest) = noise.split_at(noise.len().min(48));
    if let Ok((mut responder, _response)) = Responder::start(&host, first) {
        let _ = responder.finish(rest);
    }
    let (mut initiator, _init) = Initiator::start(&boxk, &host.public()).expect("start");
    assert!(initiator.read_response(&noise).is_err(), "a forged response verified");
});
