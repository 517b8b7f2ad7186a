//! Seeded robustness test of the receive path: 100 000 inputs — random bytes, and valid
//! frame streams with flipped, inserted, deleted, duplicated and truncated bytes — each cut
//! at random chunk boundaries and fed to the streaming decoder, every yielded payload then
//! through header decoding, plain decoding and the authenticated opener. Nothing may
//! panic, the decoder may never hold more than MAX_FRAME_LEN bytes, and no single
//! allocation may exceed a fixed bound (a counting global allocator checks it).
//!
//! This file holds one test on purpose: the allocator statistics are process-wide.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use proptest::prelude::RngExt;
use proptest::strategy::{Strategy, ValueTree};
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use protocol::auth::{Opener, Sealer};
use protocol::envelope::{decode_plain, encode_plain, Header};
use protocol::framing::{encode_frame, MAX_FRAME_LEN};
use protocol::noise::{Initiator, Responder};
use protocol::*;

/// Largest single allocation seen while the fuzz loop runs.
static LARGEST_ALLOC: AtomicUsize = AtomicUsize::new(0);

struct Counting;

// SAFETY: forwards every call unchanged to the system allocator; only records sizes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST_ALLOC.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST_ALLOC.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

const INPUTS: usize = 100_000;
const KEY: [u8; 32] = [0x5a; 32];
const DEVICE: DeviceId = 77;

/// A bound no single allocation of the receive path may exceed: the decoder's buffer and
/// payloads are ≤ MAX_FRAME_LEN, and postcard pre-allocates a Vec only when the claimed
/// element count fits the remaining bytes (elements here are ≤ 64 bytes).
const ALLOC_BOUND: usize = 64 * MAX_FRAME_LEN;

fn valid_frames(rng: &mut TestRng, runner: &mut TestRunner) -> Vec<u8> {
    let mut sealer = Sealer::new(KEY, DEVICE);
    let mut wire = Vec::new();
    for _ in 0..rng.random_range(1..4) {
        let message = common::arb::message().new_tree(runner).map(|t| t.current());
        let Ok(message) = message else { continue };
        let payload = if message.kind().is_authenticated() {
            sealer.seal(&message).unwrap()
        } else {
            encode_plain(&message, DEVICE, 0).unwrap()
        };
        encode_frame(&payload, &mut wire).unwrap();
    }
    wire
}

fn mutate(rng: &mut TestRng, wire: &mut Vec<u8>) {
    for _ in 0..rng.random_range(0..6) {
        let len = wire.len();
        match rng.random_range(0..6) {
            0 if len > 0 => {
                let at = rng.random_range(0..len);
                wire[at] ^= 1 << rng.random_range(0..8);
            }
            1 => {
                let at = rng.random_range(0..=len);
                let n = rng.random_range(1..20);
                let noise: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                wire.splice(at..at, noise);
            }
            2 if len > 0 => {
                let at = rng.random_range(0..len);
                let end = (at + rng.random_range(1..30)).min(len);
                wire.drain(at..end);
            }
            3 if len > 0 => {
                let at = rng.random_range(0..len);
                let end = (at + rng.random_range(1..200)).min(len);
                let copy = wire[at..end].to_vec();
                wire.extend_from_slice(&copy);
            }
            4 if len > 0 => wire.truncate(rng.random_range(0..len)),
            _ => {
                let at = rng.random_range(0..=len);
                wire.insert(at, 0);
            }
        }
    }
}

#[test]
fn hundred_thousand_arbitrary_and_mutated_inputs_never_panic() {
    let mut rng = TestRng::from_seed(RngAlgorithm::ChaCha, &[0x1d; 32]);
    let mut runner = TestRunner::new_with_rng(
        Config::default(),
        TestRng::from_seed(RngAlgorithm::ChaCha, &[7; 32]),
    );
    let mut decoder = FrameDecoder::new();
    let mut opener = Opener::new(KEY, DEVICE);
    let host = protocol::SecretKey::from_bytes([0x11; 32]);
    let (mut initiator, _) =
        Initiator::start(&protocol::SecretKey::from_bytes([0x22; 32]), &host.public()).unwrap();
    let mut handshake_inputs = 0u64;
    let (mut payloads, mut messages) = (0u64, 0u64);
    let mut intact_ok = 0u64;
    LARGEST_ALLOC.store(0, Ordering::Relaxed);
    for i in 0..INPUTS {
        let mut input = match i % 4 {
            0 => (0..rng.random_range(0..600))
                .map(|_| rng.random())
                .collect(),
            // Long zero-free runs: the oversize path.
            1 if i % 40 == 1 => vec![
                rng.random_range(1..=255u8);
                rng.random_range(MAX_FRAME_LEN - 10..2 * MAX_FRAME_LEN)
            ],
            _ => valid_frames(&mut rng, &mut runner),
        };
        let intact = i % 4 == 3;
        if !intact {
            mutate(&mut rng, &mut input);
        }
        // A fresh decoder now and then; otherwise the stream carries across inputs, as a
        // long-lived link does.
        if i % 16 == 0 {
            decoder = FrameDecoder::new();
            opener = Opener::new(KEY, DEVICE);
        }
        let before = decoder.stats().frames_ok;
        let mut at = 0;
        while at < input.len() {
            let n = rng.random_range(1..=input.len() - at);
            decoder.push(&input[at..at + n], |payload| {
                payloads += 1;
                assert!(payload.len() <= MAX_FRAME_LEN);
                let _ = Header::decode(payload);
                match decode_plain(payload) {
                    // The host's and the box's handshake readers on what arrived.
                    Ok((_, Message::HandshakeInit(m) | Message::HandshakeFinish(m))) => {
                        messages += 1;
                        handshake_inputs += 1;
                        if let Ok((mut r, _)) = Responder::start(&host, &m.noise) {
                            let _ = r.finish(&m.noise);
                        }
                    }
                    Ok((_, Message::HandshakeResponse(m))) => {
                        messages += 1;
                        handshake_inputs += 1;
                        assert!(initiator.read_response(&m.noise).is_err());
                    }
                    Ok(_) => messages += 1,
                    Err(_) => {}
                }
                if opener.open(payload).is_ok() {
                    messages += 1;
                }
            });
            assert!(decoder.buffered_len() <= MAX_FRAME_LEN);
            at += n;
        }
        if intact && decoder.stats().frames_ok > before {
            intact_ok += 1;
        }
    }
    let largest = LARGEST_ALLOC.load(Ordering::Relaxed);
    let stats = decoder.stats();
    eprintln!(
        "{INPUTS} inputs: {payloads} payloads, {messages} messages decoded ({handshake_inputs} handshake messages through the Noise readers), largest allocation {largest} B, last decoder {stats:?}"
    );
    assert!(
        largest <= ALLOC_BOUND,
        "an allocation of {largest} bytes exceeds {ALLOC_BOUND}"
    );
    // The test must exercise the decoding paths, not only the garbage paths.
    assert!(
        intact_ok > (INPUTS / 4) as u64 * 9 / 10,
        "only {intact_ok} intact inputs decoded"
    );
    assert!(
        messages > INPUTS as u64 / 4,
        "only {messages} messages decoded"
    );
}
