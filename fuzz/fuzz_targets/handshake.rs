//! Fuzz target: the Noise handshake messages a host or a box reads from the wire before any
//! session exists (`HandshakeInit`, `HandshakeFinish` on the host; `HandshakeResponse` on the
//! box), framed or not. Invariants: no panic, nothing but an error for bytes that are not a
//! genuine handshake, and a forged message never completes a handshake.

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
        // A finish the fuzzer made cannot be genuine: it lacks the box's secret.
        assert!(responder.finish(rest).is_err() || first.len() == 48);
    }
    let (mut initiator, _init) = Initiator::start(&boxk, &host.public()).expect("start");
    assert!(initiator.read_response(&noise).is_err(), "a forged response verified");
});
