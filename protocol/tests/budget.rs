//! The wire budget: one Detection ≤ 12 bytes and, with its protocol-4 appearance descriptor,
//! ≤ 14 bytes (issue 18); a FrameReport with 20 detections (and their descriptors) and 5 heat
//! spots ≤ 400 bytes on the wire including header, tag, CRC, COBS and delimiters, with
//! worst-case field values (so 25 reports/s fit 115200 baud).

use protocol::auth::Sealer;
use protocol::framing::encode_frame;
use protocol::*;

fn worst_report(n_det: usize, n_heat: usize) -> FrameReport {
    FrameReport {
        // u64::MAX: the longest varint any seq can take (10 bytes; a real box stays far below,
        // its seqs grow by one per report and by 2^20 per restart).
        seq: u64::MAX,
        camera: CameraKind::Ir,
        // Year 2100 in µs: the varint of any realistic time is at most this long.
        capture_time_us: 4_102_444_800_000_000,
        detections: vec![
            Detection {
                class: 255,
                score: 255,
                bbox: QBox([65_535; 4])
            };
            n_det
        ],
        heat_spots: vec![
            HeatSpot {
                bbox: QBox([65_535; 4]),
                centroid: QPoint([65_535; 2]),
                peak_centi_c: i16::MIN,
                mean_centi_c: i16::MAX,
            };
            n_heat
        ],
        mask: MaskStats {
            gvi_e4: u16::MAX,
            soi_e4: u16::MAX,
        },
        site_from_rig: None,
        appearance: vec![Appearance(0x000f_fffe); n_det],
    }
}

fn wire_len(message: &Message, counter: u64) -> usize {
    let mut sealer = Sealer::starting_at([1; 32], u16::MAX, counter);
    let payload = sealer.seal(message).unwrap();
    let mut wire = Vec::new();
    encode_frame(&payload, &mut wire).unwrap();
    wire.len()
}

#[test]
fn one_detection_is_at_most_12_bytes() {
    let d = Detection {
        class: 255,
        score: 255,
        bbox: QBox([65_535; 4]),
    };
    let len = postcard::to_allocvec(&d).unwrap().len();
    assert!(len <= 12, "a Detection takes {len} bytes");
    // Each added detection adds exactly its fixed size (no position-dependent varints) when
    // descriptors are off …
    let bare = |n| {
        let mut r = worst_report(n, 0);
        r.appearance.clear();
        wire_len(&Message::FrameReport(r), 1)
    };
    assert_eq!(bare(2) - bare(1), len);
    // … and its 20-bit descriptor on top (2 detections: 5 bytes more than without).
    let one = wire_len(&Message::FrameReport(worst_report(1, 0)), 1);
    let two = wire_len(&Message::FrameReport(worst_report(2, 0)), 1);
    let three = wire_len(&Message::FrameReport(worst_report(3, 0)), 1);
    assert_eq!(three - one, 2 * len + 5);
    assert!(two - one <= len + 3);
    // 20 detections' descriptors: 50 bytes and a 1-byte length, 2.55 B a detection, so a
    // Detection and its descriptor take at most 12.55 bytes (budget 14).
    let twenty = wire_len(&Message::FrameReport(worst_report(20, 0)), 1);
    assert_eq!(twenty - bare(20), 51);
    assert!(len as f64 + 51.0 / 20.0 <= 14.0);
}

#[test]
fn budget_report_fits_400_bytes_on_the_wire() {
    // Counter 2^35: 34 years at 25 frames/s in one session; a 6-byte varint.
    let len = wire_len(&Message::FrameReport(worst_report(20, 5)), 1 << 35);
    assert!(
        len <= 400,
        "20 detections + 5 heat spots take {len} bytes on the wire"
    );
    // And 25 of them per second fit 115200 baud 8N1 (11520 bytes/s).
    assert!(25 * len < 11_520, "{len}");
}
