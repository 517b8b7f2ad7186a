//! The construction-progress messages (kinds 22 and 23): round trips, the stated sizes, and
//! the stable companion of the `progress_messages` fuzz target (random and mutated bodies
//! never panic; whatever decodes re-encodes to itself). Seeded for reproducible CI runs.

mod common;

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use protocol::*;

use common::arb;

fn config(cases: u32) -> Config {
    Config {
        cases,
        rng_seed: RngSeed::Fixed(0x14_14_14),
        failure_persistence: None,
        ..Config::default()
    }
}

fn body(m: &Message) -> Vec<u8> {
    let mut out = Vec::new();
    m.encode_body(&mut out).unwrap();
    out
}

fn decodes_to_itself(kind: MessageKind, bytes: &[u8]) {
    if let Ok(m) = Message::decode_body(kind, bytes) {
        let again = body(&m);
        assert_eq!(Message::decode_body(kind, &again).unwrap(), m);
    }
}

proptest! {
    #![proptest_config(config(300))]

    #[test]
    fn regions_and_evidence_round_trip(r in arb::element_regions(), e in arb::element_evidence()) {
        for m in [Message::ElementRegions(r), Message::ElementEvidence(e)] {
            let b = body(&m);
            prop_assert_eq!(Message::decode_body(m.kind(), &b).unwrap(), m);
        }
    }

    #[test]
    fn an_observation_is_4_to_11_bytes(e in arb::element_evidence()) {
        for o in &e.observations {
            let n = postcard::to_allocvec(o).unwrap().len();
            prop_assert!((4..=11).contains(&n), "{n} B");
        }
    }

    #[test]
    fn random_and_mutated_bodies_never_panic(
        r in arb::element_regions(),
        e in arb::element_evidence(),
        junk in proptest::collection::vec(any::<u8>(), 0..200),
        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        cut in any::<usize>(),
    ) {
        for kind in [MessageKind::ElementRegions, MessageKind::ElementEvidence] {
            decodes_to_itself(kind, &junk);
        }
        for m in [Message::ElementRegions(r), Message::ElementEvidence(e)] {
            let mut b = body(&m);
            for (at, x) in &flips {
                if !b.is_empty() {
                    let i = at % b.len();
                    b[i] ^= x;
                }
            }
            decodes_to_itself(m.kind(), &b);
            b.truncate(cut % (b.len() + 1));
            decodes_to_itself(m.kind(), &b);
        }
    }
}

#[test]
fn newer_fields_appended_to_evidence_are_ignored() {
    let e = ElementEvidence {
        time_us: 5,
        version: 2,
        camera: CameraKind::Rgb,
        observations: vec![ElementObservation {
            element: 1,
            fraction_e4: 5000,
            confidence: 200,
            pixels: 640,
        }],
    };
    let mut b = body(&Message::ElementEvidence(e.clone()));
    b.extend_from_slice(&[0x07, 0x01, 0x02]);
    assert_eq!(
        Message::decode_body(MessageKind::ElementEvidence, &b).unwrap(),
        Message::ElementEvidence(e)
    );
    assert_eq!(MessageKind::from_u8(22), Some(MessageKind::ElementRegions));
    assert_eq!(MessageKind::from_u8(23), Some(MessageKind::ElementEvidence));
    assert!(MessageKind::ElementRegions.is_authenticated());
}
