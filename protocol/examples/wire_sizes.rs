//! Prints the wire size of typical messages next to the same message as JSON: one
//! Detection, its Appearance descriptor, one HeatSpot, and FrameReports (the budget case: 20 detections + 5 heat spots)
//! with header, 16-byte tag, CRC, COBS and both delimiters included.
//!
//! `cargo run -p protocol --example wire_sizes`

use protocol::auth::Sealer;
use protocol::framing::encode_frame;
use protocol::*;

fn report(n_det: usize, n_heat: usize, moving: bool) -> FrameReport {
    FrameReport {
        seq: 4_000_000_000,
        camera: CameraKind::Rgb,
        capture_time_us: 1_765_000_000_000_000,
        detections: (0..n_det)
            .map(|i| Detection {
                class: (i % 4) as u8,
                score: 231,
                bbox: QBox([60_000, 61_000, 65_000, 65_535]),
            })
            .collect(),
        heat_spots: (0..n_heat)
            .map(|_| HeatSpot {
                bbox: QBox([40_000, 41_000, 50_000, 52_000]),
                centroid: QPoint([45_000, 46_500]),
                peak_centi_c: 8_512,
                mean_centi_c: 6_025,
            })
            .collect(),
        mask: MaskStats {
            gvi_e4: 10_000,
            soi_e4: 10_000,
        },
        site_from_rig: moving.then_some(PoseF32 {
            translation_m: [12.5, -3.25, 7.0],
            rotation_wxyz: [0.9, 0.1, 0.3, 0.3],
        }),
        // Protocol 4: one 20-bit appearance descriptor per detection (2.5 B).
        appearance: vec![Appearance(0x000b_5a5a); n_det],
    }
}

/// Bytes on the wire for `message` sealed late in a long session (frame counter 10^7, about
/// 4.6 days at 25 reports/s: a 4-byte varint), from the largest device id.
fn on_wire(message: &Message) -> usize {
    let mut sealer = Sealer::starting_at([7; 32], u16::MAX, 10_000_000);
    let payload = sealer.seal(message).expect("in-memory message encodes");
    let mut wire = Vec::new();
    encode_frame(&payload, &mut wire).expect("small payload frames");
    wire.len()
}

fn main() -> anyhow_free::Result {
    let det = report(1, 0, false).detections[0];
    let heat = report(0, 1, false).heat_spots[0];
    println!("{:<48} {:>10} {:>10}", "message", "wire B", "JSON B");
    let row = |name: &str, wire: usize, json: usize| println!("{name:<48} {wire:>10} {json:>10}");
    row(
        "Detection (postcard body)",
        postcard::to_allocvec(&det)?.len(),
        serde_json::to_vec(&det)?.len(),
    );
    let with_app = on_wire(&Message::FrameReport(report(20, 0, false)));
    let without = on_wire(&Message::FrameReport(FrameReport {
        appearance: Vec::new(),
        ..report(20, 0, false)
    }));
    println!(
        "  appearance of 20 detections on the wire: {} B ({:.2} B per detection)",
        with_app - without,
        (with_app - without) as f64 / 20.0
    );
    row(
        "HeatSpot (postcard body)",
        postcard::to_allocvec(&heat)?.len(),
        serde_json::to_vec(&heat)?.len(),
    );
    for (name, r) in [
        ("FrameReport 0 det, 0 heat (frame)", report(0, 0, false)),
        (
            "FrameReport 20 det + 5 heat (frame) [budget 400]",
            report(20, 5, false),
        ),
        (
            "FrameReport 20 det + 5 heat + rig pose (frame)",
            report(20, 5, true),
        ),
        (
            "FrameReport 50 det + 10 heat (frame)",
            report(50, 10, false),
        ),
    ] {
        let json = serde_json::to_vec(&r)?.len();
        row(name, on_wire(&Message::FrameReport(r)), json);
    }
    let ack = Ack {
        seq: 4_000_000_000,
        host_time_us: 1_765_000_000_000_000,
    };
    row(
        "Ack (frame)",
        on_wire(&Message::Ack(ack)),
        serde_json::to_vec(&ack)?.len(),
    );
    // Construction progress (kinds 22/23): one observation, and a pass over 14 elements.
    let obs = ElementObservation {
        element: 300,
        fraction_e4: 10_000,
        confidence: 255,
        pixels: 40_000,
    };
    row(
        "ElementObservation, element 300, 40000 px (body)",
        postcard::to_allocvec(&obs)?.len(),
        serde_json::to_vec(&obs)?.len(),
    );
    let evidence = ElementEvidence {
        time_us: 1_765_000_000_000_000,
        version: 1,
        camera: CameraKind::Rgb,
        observations: vec![obs; 14],
    };
    let json = serde_json::to_vec(&evidence)?.len();
    let ev_wire = on_wire(&Message::ElementEvidence(evidence.clone()));
    row("ElementEvidence, 14 elements (frame)", ev_wire, json);
    let empty = on_wire(&Message::ElementEvidence(ElementEvidence {
        observations: Vec::new(),
        ..evidence
    }));
    println!(
        "  per element on the wire: {:.1} B (frame fixed cost {empty} B)",
        (ev_wire - empty) as f64 / 14.0
    );
    let run = CellRun {
        row: 70,
        col: 100,
        len: 30,
        weight: 200,
        behind: 3,
    };
    row(
        "CellRun (postcard body)",
        postcard::to_allocvec(&run)?.len(),
        serde_json::to_vec(&run)?.len(),
    );
    let budget = on_wire(&Message::FrameReport(report(20, 5, false)));
    let per_s = 115_200.0 / 10.0 / budget as f64;
    println!("\nat 115200 baud (8N1, 11520 B/s): {per_s:.1} budget reports/s fit (need 25)");
    Ok(())
}

/// A tiny boxed-error result so the example needs no extra dependency.
mod anyhow_free {
    pub type Result = std::result::Result<(), Box<dyn std::error::Error>>;
}
