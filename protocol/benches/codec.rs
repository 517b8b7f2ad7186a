//! Throughput of the wire path for the budget report (20 detections + 5 heat spots): seal +
//! frame on the sending side, stream-decode + open on the receiving side, and the decoder
//! alone on garbage, and the Noise XK handshake (bytes per message, time per handshake on
//! each side). Prints figures; no assertions (the machine is shared and noisy).
//!
//! `cargo bench -p protocol --bench codec`

use std::hint::black_box;
use std::time::Instant;

use protocol::auth::{Opener, Sealer};
use protocol::framing::encode_frame;
use protocol::*;

fn report(seq: u64) -> FrameReport {
    FrameReport {
        seq,
        camera: CameraKind::Rgb,
        capture_time_us: 1_765_000_000_000_000 + seq * 40_000,
        detections: vec![
            Detection {
                class: 1,
                score: 200,
                bbox: QBox([12_000, 30_000, 65_000, 65_535])
            };
            20
        ],
        heat_spots: vec![
            HeatSpot {
                bbox: QBox([40_000, 41_000, 50_000, 52_000]),
                centroid: QPoint([45_000, 46_500]),
                peak_centi_c: 8_512,
                mean_centi_c: 6_025,
            };
            5
        ],
        mask: MaskStats {
            gvi_e4: 1_234,
            soi_e4: 4_321,
        },
        site_from_rig: None,
        appearance: Vec::new(),
    }
}

fn main() {
    const N: u32 = 50_000;
    let key = [9u8; 32];
    let messages: Vec<Message> = (0..N)
        .map(|s| Message::FrameReport(report(u64::from(s))))
        .collect();

    let mut sealer = Sealer::new(key, 1);
    let start = Instant::now();
    let mut wire = Vec::with_capacity(N as usize * 360);
    for m in &messages {
        let payload = sealer.seal(m).expect("encodes");
        encode_frame(&payload, &mut wire).expect("fits");
    }
    let send_s = start.elapsed().as_secs_f64();

    let mut decoder = FrameDecoder::new();
    let mut opener = Opener::new(key, 1);
    let mut opened = 0u32;
    let start = Instant::now();
    for chunk in wire.chunks(1024) {
        decoder.push(chunk, |payload| {
            if let Ok((_, m)) = opener.open(payload) {
                black_box(&m);
                opened += 1;
            }
        });
    }
    let recv_s = start.elapsed().as_secs_f64();
    assert_eq!(opened, N, "every frame must open");

    let garbage: Vec<u8> = (0..wire.len() as u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 11) as u8)
        .collect();
    let mut decoder = FrameDecoder::new();
    let start = Instant::now();
    for chunk in garbage.chunks(1024) {
        decoder.push(chunk, |p| {
            black_box(p);
        });
    }
    let garbage_s = start.elapsed().as_secs_f64();

    let mb = wire.len() as f64 / 1e6;
    println!(
        "budget report: {} bytes on the wire, {N} reports, {mb:.1} MB",
        wire.len() / N as usize
    );
    println!(
        "seal + frame:          {:>9.0} reports/s  {:>7.1} MB/s",
        N as f64 / send_s,
        mb / send_s
    );
    println!(
        "decode + verify + open:{:>9.0} reports/s  {:>7.1} MB/s",
        N as f64 / recv_s,
        mb / recv_s
    );
    println!(
        "decoder on garbage:    {:>9.1} MB/s  ({:?})",
        mb / garbage_s,
        decoder.stats()
    );

    handshakes();
}

/// Times whole handshakes, box side and host side apart, as the runtime runs them.
fn handshakes() {
    use protocol::noise::{Initiator, Responder};
    const H: u32 = 500;
    let host = SecretKey::from_bytes([0x11; 32]);
    let boxk = SecretKey::from_bytes([0x22; 32]);
    let host_public = host.public();
    let hello = vec![0x5a; 180]; // a Hello body is about 180 bytes
    let (mut box_s, mut host_s) = (0.0f64, 0.0f64);
    let mut sizes = (0, 0, 0);
    for _ in 0..H {
        let t = Instant::now();
        let (mut init, m1) = Initiator::start(&boxk, &host_public).expect("start");
        box_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (mut resp, m2) = Responder::start(&host, &m1).expect("init");
        host_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        init.read_response(&m2).expect("response");
        let (m3, k) = init.finish(&hello).expect("finish");
        box_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let done = resp.finish(&m3).expect("finish");
        host_s += t.elapsed().as_secs_f64();
        black_box((&k, &done));
        sizes = (m1.len(), m2.len(), m3.len());
    }
    println!(
        "noise XK handshake:    messages {} + {} + {} bytes (Hello of {} bytes inside the third; \
         + envelope and framing ~8 bytes each)",
        sizes.0,
        sizes.1,
        sizes.2,
        hello.len()
    );
    println!(
        "  CPU per handshake:   box {:.0} µs, host {:.0} µs ({H} handshakes)",
        box_s / f64::from(H) * 1e6,
        host_s / f64::from(H) * 1e6
    );
}
