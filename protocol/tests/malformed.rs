//! Hand-written malformed inputs, each with the exact typed error or counter it must give.

mod common;

use protocol::auth::{AuthError, Opener, Sealer, TAG_LEN};
use protocol::envelope::{decode_plain, encode_plain, EnvelopeError, Header, MessageKind};
use protocol::framing::{cobs_encode, crc32, encode_frame, MAX_FRAME_LEN};
use protocol::*;

fn frame(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    encode_frame(payload, &mut out).unwrap();
    out
}

fn sealed(message: &Message) -> Vec<u8> {
    Sealer::new([1; 32], 2).seal(message).unwrap()
}

#[test]
fn empty_and_delimiter_only_streams_yield_nothing_and_drop_nothing() {
    let mut d = FrameDecoder::new();
    assert!(d.push_collect(&[]).is_empty());
    assert!(d.push_collect(&[0; 100]).is_empty());
    assert_eq!(d.stats().bytes_dropped, 0);
    assert_eq!(d.stats().frames_dropped(), 0);
}

#[test]
fn frame_shorter_than_its_crc_is_a_crc_error() {
    let mut enc = Vec::new();
    cobs_encode(&[1, 2, 3], &mut enc);
    enc.push(0);
    let mut d = FrameDecoder::new();
    assert!(d.push_collect(&enc).is_empty());
    assert_eq!(d.stats().crc_errors, 1);
}

#[test]
fn cobs_code_pointing_past_the_end_is_a_cobs_error() {
    let mut d = FrameDecoder::new();
    assert!(d.push_collect(&[0x09, 1, 2, 0]).is_empty());
    assert_eq!(d.stats().cobs_errors, 1);
    assert_eq!(d.stats().bytes_dropped, 3);
}

#[test]
fn unterminated_frame_is_held_until_its_delimiter() {
    let wire = frame(b"abc");
    let mut d = FrameDecoder::new();
    assert!(d.push_collect(&wire[..wire.len() - 1]).is_empty());
    assert_eq!(d.push_collect(&[0]), vec![b"abc".to_vec()]);
}

#[test]
fn oversize_frame_just_over_the_limit_is_dropped() {
    let mut d = FrameDecoder::new();
    let mut wire = vec![0u8];
    wire.extend(std::iter::repeat_n(0x11, MAX_FRAME_LEN + 1));
    wire.push(0);
    wire.extend(frame(b"next"));
    assert_eq!(d.push_collect(&wire), vec![b"next".to_vec()]);
    assert_eq!(d.stats().oversize_frames, 1);
}

#[test]
fn valid_crc_but_garbage_payload_is_a_header_or_body_error() {
    // 0xFF… is not a terminated varint: the header cannot decode.
    let payload = [1u8, 16, 0xff, 0xff, 0xff, 0xff];
    assert!(matches!(
        decode_plain(&payload),
        Err(EnvelopeError::BadHeader { .. })
    ));
    // A FrameReport header with a body cut short.
    let full = encode_plain(&Message::FrameReport(common::report(1, 3, 1)), 2, 0).unwrap();
    let cut = &full[..full.len() - 5];
    assert!(matches!(
        decode_plain(cut),
        Err(EnvelopeError::BadBody {
            kind: MessageKind::FrameReport,
            ..
        })
    ));
    // A Vec length claiming far more elements than bytes follow: an error, no huge allocation.
    let header = Header {
        version: PROTOCOL_VERSION,
        kind: MessageKind::FrameReport as u8,
        device: 2,
        counter: 0,
        time_us: 0,
    };
    let mut bad = postcard::to_allocvec(&header).unwrap();
    bad.extend_from_slice(&[1, 0, 1, 0xff, 0xff, 0xff, 0xff, 0x0f]);
    assert!(matches!(
        decode_plain(&bad),
        Err(EnvelopeError::BadBody { .. })
    ));
    // An enum discriminant out of range (camera = 9).
    let mut bad = postcard::to_allocvec(&header).unwrap();
    bad.extend_from_slice(&[1, 9]);
    assert!(matches!(
        decode_plain(&bad),
        Err(EnvelopeError::BadBody { .. })
    ));
}

#[test]
fn authenticated_kinds_without_a_tag_or_with_a_short_one_are_rejected() {
    let plain = encode_plain(
        &Message::Ack(Ack {
            seq: 1,
            host_time_us: 1,
        }),
        2,
        1,
    )
    .unwrap();
    let mut opener = Opener::new([1; 32], 2);
    // Without a tag the last 16 bytes of header+body are taken as the tag: it fails.
    assert!(matches!(
        opener.open(&plain),
        Err(AuthError::BadTag { .. }) | Err(AuthError::TooShort { .. })
    ));
    let header_only = postcard::to_allocvec(&Header {
        version: PROTOCOL_VERSION,
        kind: MessageKind::Ack as u8,
        device: 2,
        counter: 1,
        time_us: 0,
    })
    .unwrap();
    assert!(matches!(
        opener.open(&header_only),
        Err(AuthError::TooShort { .. })
    ));
    assert_eq!(opener.last_counter(), 0);
}

#[test]
fn handshake_kinds_inside_a_session_are_rejected() {
    let hello = encode_plain(&Message::Hello(common::hello(2)), 2, 0).unwrap();
    let mut opener = Opener::new([1; 32], 2);
    assert_eq!(
        opener.open(&hello),
        Err(AuthError::NotAuthenticated {
            kind: MessageKind::Hello as u8
        })
    );
}

#[test]
fn truncated_tag_bytes_and_a_foreign_device_are_rejected() {
    let mut opener = Opener::new([1; 32], 2);
    let p = sealed(&Message::Bye(Bye { reason: "x".into() }));
    let mut bad_tag = p.clone();
    let last = bad_tag.len() - 1;
    bad_tag[last] ^= 0x80;
    assert!(matches!(
        opener.open(&bad_tag),
        Err(AuthError::BadTag { counter: 1 })
    ));
    assert!(matches!(
        opener.open(&p[..p.len() - TAG_LEN]),
        Err(AuthError::BadTag { .. }) | Err(AuthError::TooShort { .. })
    ));
    // Same key, another device id in the header (a key shared by mistake).
    let other = Sealer::new([1; 32], 3)
        .seal(&Message::Bye(Bye { reason: "x".into() }))
        .unwrap();
    assert_eq!(
        opener.open(&other),
        Err(AuthError::WrongDevice {
            expected: 2,
            got: 3
        })
    );
    assert_eq!(opener.open(&p).map(|(h, _)| h.counter), Ok(1));
}

#[test]
fn frame_with_correct_cobs_but_wrong_crc_is_counted() {
    let payload = sealed(&Message::Ack(Ack {
        seq: 9,
        host_time_us: 9,
    }));
    let mut raw = payload.clone();
    raw.extend_from_slice(&(crc32(&payload) ^ 1).to_le_bytes());
    let mut wire = vec![0];
    cobs_encode(&raw, &mut wire);
    wire.push(0);
    let mut d = FrameDecoder::new();
    assert!(d.push_collect(&wire).is_empty());
    assert_eq!(d.stats().crc_errors, 1);
}
