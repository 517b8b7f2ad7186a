//! Round-trip property tests: every message, sealed (or plain for handshake kinds), framed,
//! cut into arbitrary chunks, streamed through the decoder and opened again, is unchanged.
//! Seeded (fixed RNG seed) so CI runs are reproducible.

mod common;

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use protocol::auth::{Opener, Sealer};
use protocol::envelope::{decode_plain, encode_plain};
use protocol::framing::encode_frame;
use protocol::*;

use common::arb;

fn config(cases: u32) -> Config {
    Config {
        cases,
        rng_seed: RngSeed::Fixed(0x5173_7e1d),
        failure_persistence: None,
        ..Config::default()
    }
}

/// Feeds `wire` to a fresh decoder in chunks whose sizes cycle through `cuts`.
fn stream(wire: &[u8], cuts: &[usize]) -> (Vec<Vec<u8>>, DecoderStats) {
    let mut decoder = FrameDecoder::new();
    let mut out = Vec::new();
    let mut at = 0;
    let mut i = 0;
    while at < wire.len() {
        let n = cuts[i % cuts.len()].clamp(1, wire.len() - at);
        out.extend(decoder.push_collect(&wire[at..at + n]));
        at += n;
        i += 1;
    }
    (out, decoder.stats())
}

proptest! {
    #![proptest_config(config(400))]

    #[test]
    fn any_message_survives_seal_frame_chunks_open(
        messages in proptest::collection::vec(arb::message(), 1..6),
        cuts in proptest::collection::vec(1usize..64, 1..8),
        device in any::<u16>(),
        key in any::<[u8; 32]>(),
    ) {
        let mut sealer = Sealer::new(key, device);
        let mut wire = Vec::new();
        for m in &messages {
            let payload = if m.kind().is_authenticated() {
                sealer.seal(m).unwrap()
            } else {
                encode_plain(m, device, 0).unwrap()
            };
            encode_frame(&payload, &mut wire).unwrap();
        }
        let (payloads, stats) = stream(&wire, &cuts);
        prop_assert_eq!(payloads.len(), messages.len());
        prop_assert_eq!(stats.bytes_dropped, 0);
        let mut opener = Opener::new(key, device);
        for (payload, m) in payloads.iter().zip(&messages) {
            let (header, back) = if m.kind().is_authenticated() {
                opener.open(payload).unwrap()
            } else {
                decode_plain(payload).unwrap()
            };
            prop_assert_eq!(&back, m);
            prop_assert_eq!(header.device, device);
            prop_assert_eq!(header, protocol::Header::for_message(m, header.device, header.counter));
            prop_assert_eq!(header.version, PROTOCOL_VERSION);
        }
    }

    #[test]
    fn reports_round_trip_through_postcard_and_json(report in arb::report()) {
        let bytes = postcard::to_allocvec(&report).unwrap();
        let back: FrameReport = postcard::from_bytes(&bytes).unwrap();
        prop_assert_eq!(&back, &report);
        // JSON (the example's comparison, and any debug dump) round-trips too.
        let json = serde_json::to_string(&report).unwrap();
        let back: FrameReport = serde_json::from_str(&json).unwrap();
        prop_assert_eq!(&back.detections, &report.detections);
        // Size is fixed per element: no dependence on where boxes are.
        let fixed = 10 * report.detections.len() + 16 * report.heat_spots.len();
        prop_assert!(bytes.len() >= fixed);
    }

    #[test]
    fn raw_payloads_survive_framing(payload in proptest::collection::vec(any::<u8>(), 0..3000),
                                    cuts in proptest::collection::vec(1usize..700, 1..5)) {
        let mut wire = Vec::new();
        encode_frame(&payload, &mut wire).unwrap();
        prop_assert!(wire.len() <= protocol::framing::frame_len_upper_bound(payload.len()));
        prop_assert!(!wire[1..wire.len() - 1].contains(&0));
        let (payloads, _) = stream(&wire, &cuts);
        if payload.is_empty() {
            // An empty payload still carries its CRC, so it is a real frame.
            prop_assert_eq!(payloads, vec![Vec::<u8>::new()]);
        } else {
            prop_assert_eq!(payloads, vec![payload]);
        }
    }
}
