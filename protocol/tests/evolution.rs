//! The evolution rule in practice: a "newer" peer appends fields at the end of message
//! bodies (and announces a higher version); this build still reads every field it knows,
//! through the plain and the authenticated paths, and skips kinds it does not know.

mod common;

use protocol::auth::{AuthError, Opener, Sealer};
use protocol::envelope::{decode_plain, EnvelopeError, Header, MessageKind};
use protocol::framing::encode_frame;
use protocol::*;
use serde::Serialize;

/// FrameReport as a hypothetical newer version writes it: the same fields, then new ones.
#[derive(Serialize)]
struct FrameReportV2 {
    seq: u64,
    camera: CameraKind,
    capture_time_us: u64,
    detections: Vec<Detection>,
    heat_spots: Vec<HeatSpot>,
    mask: MaskStats,
    site_from_rig: Option<PoseF32>,
    appearance: Vec<Appearance>,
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
        appearance: current.appearance.clone(),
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

/// FrameReport as protocol 3 wrote and read it (no appearance), the frozen layout of that
/// version.
#[derive(Serialize, serde::Deserialize, Debug, PartialEq)]
struct FrameReportV3 {
    seq: u64,
    camera: CameraKind,
    capture_time_us: u64,
    detections: Vec<Detection>,
    heat_spots: Vec<HeatSpot>,
    mask: MaskStats,
    site_from_rig: Option<PoseF32>,
}

fn with_descriptors(mut report: FrameReport) -> FrameReport {
    report.appearance = (0..report.detections.len())
        .map(|i| Appearance(0x8_4c9a + i as u32))
        .collect();
    report
}

#[test]
fn protocol_3_report_decodes_on_this_reader_without_descriptors() {
    let current = common::report(77, 4, 1);
    let old = FrameReportV3 {
        seq: current.seq,
        camera: current.camera,
        capture_time_us: current.capture_time_us,
        detections: current.detections.clone(),
        heat_spots: current.heat_spots.clone(),
        mask: current.mask,
        site_from_rig: current.site_from_rig,
    };
    let body = postcard::to_allocvec(&old).unwrap();
    let (report, rest) = FrameReport::take_from_bytes(&body).unwrap();
    assert!(rest.is_empty());
    assert!(report.appearance.is_empty());
    assert_eq!(report.appearance_of(0), None);
    assert_eq!(report, current);
    // Through the envelope, as a protocol-3 box sends it.
    let mut header = Header::for_message(&Message::FrameReport(current.clone()), 9, 1);
    header.version = 3;
    let mut payload = postcard::to_allocvec(&header).unwrap();
    payload.extend(&body);
    let (h, message) = decode_plain(&payload).unwrap();
    assert_eq!(h.version, 3);
    assert_eq!(message, Message::FrameReport(current));
}

#[test]
fn protocol_3_reader_reads_this_builds_report_and_ignores_the_descriptors() {
    let current = with_descriptors(common::report(78, 5, 2));
    assert_eq!(current.appearance.len(), 5);
    let body = postcard::to_allocvec(&current).unwrap();
    let (old, rest) = postcard::take_from_bytes::<FrameReportV3>(&body).unwrap();
    assert_eq!(old.detections, current.detections);
    assert_eq!(old.heat_spots, current.heat_spots);
    assert_eq!(old.site_from_rig, current.site_from_rig);
    // The rest is exactly the appended descriptors: a 1-byte length and 20 bits each.
    assert_eq!(rest.len(), 1 + (5 * 20usize).div_ceil(8));
}

#[test]
fn a_report_with_damaged_descriptors_is_an_error_not_a_protocol_3_body() {
    let current = with_descriptors(common::report(79, 3, 0));
    let body = postcard::to_allocvec(&current).unwrap();
    // Cut inside the descriptors: neither a whole protocol-4 body nor a protocol-3 one.
    assert!(FrameReport::take_from_bytes(&body[..body.len() - 2]).is_err());
    // A length that says more bytes than there are is an error too.
    let mut bad = body.clone();
    let len_at = bad.len() - 1 - (3 * 20usize).div_ceil(8);
    bad[len_at] += 3;
    assert!(FrameReport::take_from_bytes(&bad).is_err());
    let (back, _) = FrameReport::take_from_bytes(&body).unwrap();
    assert_eq!(back, current);
    assert_eq!(back.appearance_of(1), Some(current.appearance[1]));
}

#[test]
fn descriptors_of_another_length_mean_none() {
    let mut report = with_descriptors(common::report(80, 3, 0));
    report.appearance.pop();
    assert_eq!(report.appearance_of(0), None);
    let mut report = with_descriptors(common::report(81, 2, 0));
    report.appearance[1] = Appearance::NONE;
    assert!(report.appearance_of(0).is_some());
    assert_eq!(report.appearance_of(1), None);
}

/// The fuzz target `fuzz/fuzz_targets/frame_report.rs` and its seeds, as a stable test:
/// each seed decodes, and mutations of it never panic and round-trip when they decode.
#[test]
fn frame_report_seeds_decode_and_their_mutations_round_trip() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/seeds/frame_report");
    let mut seeds = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let body = std::fs::read(entry.unwrap().path()).unwrap();
        let (report, rest) = FrameReport::take_from_bytes(&body).unwrap();
        assert!(rest.is_empty());
        assert!(report.appearance.is_empty() || report.appearance.len() == report.detections.len());
        seeds += 1;
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for _ in 0..2000 {
            let mut m = body.clone();
            for _ in 0..3 {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let at = (state % m.len() as u64) as usize;
                match state >> 60 {
                    0..=9 => m[at] = (state >> 32) as u8,
                    10..=12 => m.truncate(at.max(1)),
                    _ => m.insert(at, (state >> 24) as u8),
                }
            }
            if let Ok((r, _)) = FrameReport::take_from_bytes(&m) {
                assert!(r.appearance.iter().all(|a| a.0 < 1 << Appearance::BITS));
                let again = postcard::to_allocvec(&r).unwrap();
                assert_eq!(FrameReport::take_from_bytes(&again).unwrap().0, r);
            }
        }
    }
    assert_eq!(seeds, 3, "seeds in {}", dir.display());
}
