//! A frame's first-byte time on a slow line: NTP-style exchanges date both directions by
//! their frames' first bytes, so frames of different lengths do not bias the clock offset.

mod common;

use protocol::link::{serial_byte_time_ns, Link};
use protocol::session::{edge_handshake, host_handshake, EdgeSession, HostSession};
use protocol::*;

/// The host's end of a session with box 3.
async fn host_session(link: Link) -> HostSession {
    let keys = common::host_keys(1, &[(3, 3)]);
    let (_, session) = host_handshake(link, &keys, |_| Some(0), &common::clock())
        .await
        .expect("host handshake");
    session
}

/// Box 3's end of a session with the host.
async fn box_session(link: Link) -> EdgeSession {
    box_session_with(link, &common::clock()).await
}

/// [`box_session`] on the box clock `clock`.
async fn box_session_with(link: Link, clock: &time::SharedClock) -> EdgeSession {
    edge_handshake(link, &common::box_keys(3, 1), &common::hello(3), clock)
        .await
        .expect("box handshake")
}

/// A clock that always reads the same instant, µs.
#[derive(Debug)]
struct Stopped(u64);

impl time::Clock for Stopped {
    fn now_us(&self) -> u64 {
        self.0
    }
}

#[tokio::test]
async fn frames_on_a_serial_line_are_dated_by_their_first_bytes_also_when_read_together() {
    let byte_ns = serial_byte_time_ns(9_600);
    assert_eq!(byte_ns, 1_041_666, "8N1: ten bits a byte");
    let (box_link, host_link) = Link::memory_pair(1 << 16, "box", "host");
    let host_link = host_link.with_byte_time_ns(byte_ns);
    let (sent_tx, sent_rx) = tokio::sync::oneshot::channel::<()>();
    let host = tokio::spawn(async move {
        let mut session = host_session(host_link).await;
        // Both frames are in the pipe before the first read: one read holds them.
        sent_rx.await.expect("the box sent");
        let mut starts = Vec::new();
        for _ in 0..2 {
            session.rx.recv().await.expect("a message");
            starts.push(session.rx.frame_start_us(10_000_000));
        }
        starts
    });
    let mut session = box_session(box_link).await;
    // A long message and a short one behind it (as a Delivery follows a Health): their wire
    // lengths, from the sender's byte counter.
    let mut lengths = Vec::new();
    for msg in [
        Message::FrameReport(common::report(7, 20, 5)),
        Message::Ack(Ack {
            seq: 1,
            host_time_us: 2,
        }),
    ] {
        let before = session.tx.counters().snapshot().bytes_out;
        session.tx.send(&msg).await.expect("send");
        lengths.push(session.tx.counters().snapshot().bytes_out - before);
    }
    sent_tx.send(()).expect("host waits");
    let starts = host.await.expect("host task");
    assert!(lengths[0] > 10 * lengths[1], "lengths {lengths:?}");
    // The first frame's first byte came its own and the second frame's bytes before the
    // read ended; the second's, its own.
    let spans = [lengths[0] + lengths[1], lengths[1]];
    for (start, span) in starts.iter().zip(spans) {
        let expected = 10_000_000 - span * byte_ns / 1000;
        // The receiver knows the payloads, not the stuffing: at most a byte per 254 more.
        let slack = (span / 254 + 2) * byte_ns / 1000;
        assert!(
            *start <= expected && expected - start <= slack,
            "first byte at {start} µs, expected {expected} µs (−{slack}) for {span} bytes"
        );
    }
}

#[tokio::test]
async fn a_frame_on_a_network_link_is_dated_as_it_arrives() {
    let (box_link, host_link) = Link::memory_pair(1 << 16, "box", "host");
    let host = tokio::spawn(async move {
        let mut session = host_session(host_link).await;
        session.rx.recv().await.expect("a message");
        session.rx.frame_start_us(10_000_000)
    });
    let mut session = box_session(box_link).await;
    session
        .tx
        .send(&Message::FrameReport(common::report(7, 20, 5)))
        .await
        .expect("send");
    assert_eq!(host.await.expect("host task"), 10_000_000);
}

#[tokio::test]
async fn the_welcome_is_dated_by_its_first_byte_on_a_serial_line() {
    // The Welcome seeds each session's first clock offset, so it is dated like the rest.
    let byte_ns = serial_byte_time_ns(9_600);
    let stopped: time::SharedClock = std::sync::Arc::new(Stopped(50_000_000));
    let mut offsets = Vec::new();
    for byte_time_ns in [0, byte_ns] {
        let (box_link, host_link) = Link::memory_pair(1 << 16, "box", "host");
        let box_link = box_link.with_byte_time_ns(byte_time_ns);
        let host = tokio::spawn(host_session(host_link));
        let session = box_session_with(box_link, &stopped).await;
        host.await.expect("host task");
        offsets.push(50_000_000 - session.welcome_received_us);
    }
    // On a network link it arrives as it is read; on the line its bytes took their time:
    // a sealed Welcome is tens of bytes (header, seq, tag, body).
    assert_eq!(offsets[0], 0);
    let bytes = offsets[1] * 1000 / byte_ns;
    assert!(
        (20..=200).contains(&bytes),
        "Welcome dated {bytes} bytes early"
    );
}
