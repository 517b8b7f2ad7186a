//! The evolution rule in practice: a "newer" peer appends fields at the end of message
//! bodies (and announces a higher version); this build still reads every field it knows,
//! through the plain and the authenticated paths, and skips kinds it does not know.

mod common;

use protocol::auth::{AuthError, Opener, Sealer};
use protocol::envelope::{decode_plain, EnvelopeError, Header, MessageKind};
use protocol::framing::encode_frame;
use protocol::*;
use serde::Serialize;

/// FrameReport as a hypothetical version 2 writes it: the same fields, then new ones.
#[derive(Serialize)]
struct FrameReportV2 {
    seq: u64,
    camera: CameraKind,
    capture_time_us: u64,
    detections: Vec<Detection>,
    heat_spots: Vec<HeatSpot>,
    mask: MaskStats,
    site_from_rig: Option<PoseF32>,
    // --- appended in "v2" ---
    /// A parallel Vec extending each Detection (elements themselves are frozen).
    detection_track_hint: Vec<u16>,
    exposure_us: u32,
    firmware_note: String,
}

/// Hello as a newer peer writes it, with an appended field.
#[derive(Serialize)]
struct HelloV2 {
    device: DeviceId,
    protocol_version: u8,
    software_version: String,
    rgb: CameraCalibration,
    ir: CameraCalibration,
    classes: Vec<String>,
    time_us: u64,
    // --- appended ---
    serial_number: String,
}

fn v2_payload<T: Serialize>(
    kind: MessageKind,
    device: DeviceId,
    counter: u64,
    time_us: u64,
    body: &T,
) -> Vec<u8> {
    let header = Header {
        version: PROTOCOL_VERSION + 1,
        kind: kind as u8,
        device,
        counter,
        time_us,
    };
    let mut payload = postcard::to_allocvec(&header).unwrap();
    payload.extend(postcard::to_allocvec(body).unwrap());
    payload
}

/// Seals the body as the newer peer's sealer would (same rule: ChaCha20-Poly1305 with the
/// header's counter as nonce and the header as associated data).
fn tag_with(key: [u8; 32], payload: &mut Vec<u8>) {
    use chacha20poly1305::aead::{AeadInOut, KeyInit};
    let (header, _) = Header::decode(payload).unwrap();
    let header_len = postcard::to_allocvec(&header).unwrap().len();
    let mut nonce = [0u8; 12];
    nonce[4..].copy_from_slice(&header.counter.to_le_bytes());
    let cipher = chacha20poly1305::ChaCha20Poly1305::new(&key.into());
    let (head, body) = payload.split_at_mut(header_len);
    let tag = cipher
        .encrypt_inout_detached(&nonce.into(), head, body.into())
        .unwrap();
    payload.extend_from_slice(tag.as_slice());
}

#[test]
fn newer_report_with_appended_fields_decodes_on_this_reader() {
    let current = common::report(41, 3, 2);
    let newer = FrameReportV2 {
        seq: current.seq,
        camera: current.camera,
        capture_time_us: current.capture_time_us,
        detections: current.detections.clone(),
        heat_spots: current.heat_spots.clone(),
        mask: current.mask,
        site_from_rig: current.site_from_rig,
        detection_track_hint: vec![7, 8, 9],
        exposure_us: 12_500,
        firmware_note: "v2 writer".into(),
    };
    let key = [3u8; 32];
    let mut payload = v2_payload(
        MessageKind::FrameReport,
        9,
        1,
        current.capture_time_us,
        &newer,
    );
    tag_with(key, &mut payload);
    // Through the whole receive path: framing, tag, counter, body.
    let mut wire = Vec::new();
    encode_frame(&payload, &mut wire).unwrap();
    let mut decoder = FrameDecoder::new();
    let payloads = decoder.push_collect(&wire);
    let (header, message) = Opener::new(key, 9).open(&payloads[0]).unwrap();
    assert_eq!(header.version, PROTOCOL_VERSION + 1);
    assert_eq!(message, Message::FrameReport(current));
}

/// FrameReport as protocol version 1 declared it (seq u32), to show that a version-1 reader
/// still reads this build's u64 seqs below 2^32 (postcard varints do not depend on the width).
#[derive(serde::Deserialize, Debug, PartialEq)]
struct FrameReportV1 {
    seq: u32,
    camera: CameraKind,
    capture_time_us: u64,
    detections: Vec<Detection>,
    heat_spots: Vec<HeatSpot>,
    mask: MaskStats,
    site_from_rig: Option<PoseF32>,
}

#[test]
fn version_1_reader_reads_u64_seqs_below_2_pow_32() {
    for seq in [0u64, 1, 127, 128, 1 << 20, u64::from(u32::MAX)] {
        let report = common::report(seq, 2, 1);
        let bytes = postcard::to_stdvec(&report).unwrap();
        let old: FrameReportV1 = postcard::from_bytes(&bytes).unwrap();
        assert_eq!(u64::from(old.seq), seq);
        assert_eq!(old.detections, report.detections);
    }
    // Above 2^32 a version-1 reader rejects the body (counted as a rejected frame).
    let bytes = postcard::to_stdvec(&common::report(1 << 33, 0, 0)).unwrap();
    assert!(postcard::from_bytes::<FrameReportV1>(&bytes).is_err());
}

#[test]
fn newer_hello_decodes_and_binds_the_same_bytes() {
    let current = common::hello(5);
    let newer = HelloV2 {
        device: current.device,
        protocol_version: current.protocol_version + 1,
        software_version: current.software_version.clone(),
        rgb: current.rgb.clone(),
        ir: current.ir.clone(),
        classes: current.classes.clone(),
        time_us: current.time_us,
        serial_number: "SN-0042".into(),
    };
    let payload = v2_payload(MessageKind::Hello, 5, 0, current.time_us, &newer);
    let (_, message) = decode_plain(&payload).unwrap();
    let Message::Hello(hello) = message else {
        panic!("not a Hello")
    };
    assert_eq!(hello.classes, current.classes);
    assert_eq!(hello.rgb, current.rgb);
    assert_eq!(hello.protocol_version, current.protocol_version + 1);
}

#[test]
fn unknown_kind_from_a_newer_peer_is_skipped_and_advances_the_counter() {
    let key = [4u8; 32];
    let mut payload = v2_payload_kind(200, 9, 1);
    tag_with(key, &mut payload);
    let mut opener = Opener::new(key, 9);
    assert_eq!(
        opener.open(&payload),
        Err(AuthError::Envelope(EnvelopeError::UnknownKind {
            kind: 200
        }))
    );
    assert_eq!(opener.last_counter(), 1);
    // The next known message from the same peer decodes.
    let mut sealer = Sealer::starting_at(key, 9, 2);
    let ack = Message::Ack(Ack {
        seq: 1,
        host_time_us: 2,
    });
    assert_eq!(opener.open(&sealer.seal(&ack).unwrap()).unwrap().1, ack);
}

fn v2_payload_kind(kind: u8, device: DeviceId, counter: u64) -> Vec<u8> {
    let header = Header {
        version: PROTOCOL_VERSION + 1,
        kind,
        device,
        counter,
        time_us: 0,
    };
    let mut payload = postcard::to_allocvec(&header).unwrap();
    payload.extend_from_slice(b"a body this build cannot know");
    payload
}
