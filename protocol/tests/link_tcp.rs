//! Sessions over TCP on 127.0.0.1: full handshake and a report stream both ways, a wrong key
//! refused, and a man-in-the-middle that replays, tampers and injects frames.

mod common;

use std::collections::HashMap;
use std::time::Duration;

use protocol::auth::AuthError;
use protocol::link::{Link, LinkListener};
use protocol::session::{edge_handshake, host_handshake, SessionError};
use protocol::*;

fn keystore() -> HashMap<DeviceId, DeviceKey> {
    HashMap::from([(7, common::key(7)), (8, common::key(8))])
}

#[tokio::test]
async fn handshake_then_reports_and_acks_flow() {
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let host = tokio::spawn(async move {
        let link = listener.accept().await.unwrap();
        let (hello, mut session) = host_handshake(
            link,
            &keystore(),
            |device| Some(u64::from(device) * 10),
            &common::clock(),
        )
        .await
        .unwrap();
        assert_eq!(hello, common::hello(7));
        let mut seqs = Vec::new();
        loop {
            match session.rx.recv().await.unwrap() {
                Message::FrameReport(r) => {
                    assert_eq!(r, common::report(r.seq, 20, 5));
                    seqs.push(r.seq);
                    session
                        .tx
                        .send(&Message::Ack(Ack {
                            seq: r.seq,
                            host_time_us: 1,
                        }))
                        .await
                        .unwrap();
                }
                Message::Bye(_) => break,
                other => panic!("unexpected {other:?}"),
            }
        }
        (seqs, session.rx.stats())
    });
    let link = Link::connect_tcp(addr).await.unwrap();
    let session = edge_handshake(link, &common::key(7), &common::hello(7), &common::clock())
        .await
        .unwrap();
    assert_eq!(session.last_acked_seq, Some(70));
    let (mut tx, mut rx) = (session.tx, session.rx);
    for seq in 71..171 {
        tx.send(&Message::FrameReport(common::report(seq, 20, 5)))
            .await
            .unwrap();
    }
    let mut acked = 0;
    while acked < 170 {
        match rx.recv().await.unwrap() {
            Message::Ack(a) => acked = a.seq,
            other => panic!("unexpected {other:?}"),
        }
    }
    tx.close("test done").await.unwrap();
    let (seqs, stats) = host.await.unwrap();
    assert_eq!(seqs, (71..171).collect::<Vec<_>>());
    assert_eq!(stats.messages_in, 101);
    assert_eq!(stats.decoder.bytes_dropped, 0);
}

/// Collects everything a `tracing_subscriber::fmt` subscriber writes.
#[derive(Clone, Default)]
struct LogSink(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for LogSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[tokio::test]
async fn wrong_key_is_refused_on_both_sides() {
    // The current-thread test runtime runs the spawned host task on this thread, so a
    // thread-local subscriber sees its log.
    let sink = LogSink::default();
    let writer = sink.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_ansi(false)
        .with_writer(move || writer.clone())
        .finish();
    let _log = tracing::subscriber::set_default(subscriber);
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let host = tokio::spawn(async move {
        let link = listener.accept().await.unwrap();
        host_handshake(link, &keystore(), |_| None, &common::clock())
            .await
            .map(|_| ())
    });
    let link = Link::connect_tcp(addr).await.unwrap();
    let edge = edge_handshake(link, &common::key(99), &common::hello(7), &common::clock()).await;
    match edge {
        Err(SessionError::Refused { reason }) => assert!(reason.contains("device 7"), "{reason}"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert!(matches!(
        host.await.unwrap(),
        Err(SessionError::BadProof { device: 7 })
    ));
    let log = String::from_utf8(sink.0.lock().unwrap().clone()).unwrap();
    assert!(
        log.contains("WARN") && log.contains("refused device") && log.contains("device=7"),
        "{log}"
    );
}

#[tokio::test]
async fn unknown_device_is_refused() {
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let host = tokio::spawn(async move {
        let link = listener.accept().await.unwrap();
        host_handshake(link, &keystore(), |_| None, &common::clock())
            .await
            .map(|_| ())
    });
    let link = Link::connect_tcp(addr).await.unwrap();
    let edge = edge_handshake(link, &common::key(7), &common::hello(500), &common::clock()).await;
    assert!(
        matches!(edge, Err(SessionError::Refused { .. })),
        "{edge:?}"
    );
    assert!(matches!(
        host.await.unwrap(),
        Err(SessionError::UnknownDevice { device: 500 })
    ));
}

#[tokio::test]
async fn silent_host_times_out() {
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let _hold = tokio::spawn(async move {
        let _link = listener.accept().await.unwrap();
        tokio::time::sleep(Duration::from_secs(5)).await;
    });
    let link = Link::connect_tcp(addr).await.unwrap();
    let edge = protocol::session::edge_handshake_with_timeout(
        link,
        &common::key(7),
        &common::hello(7),
        &common::clock(),
        Duration::from_millis(200),
    )
    .await;
    assert!(
        matches!(edge, Err(SessionError::Timeout { .. })),
        "{edge:?}"
    );
}

/// A proxy between edge and host that forwards the handshake, then for report frames:
/// forwards the first, replays it, forwards a tampered copy of the second, and finally
/// forwards the rest untouched.
#[tokio::test]
async fn replayed_tampered_and_injected_frames_are_rejected() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let host_listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let host_addr = host_listener.local_addr().unwrap();
    let proxy = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let proxy_addr = proxy.local_addr().unwrap();

    let host = tokio::spawn(async move {
        let link = host_listener.accept().await.unwrap();
        let (_, mut session) = host_handshake(link, &keystore(), |_| None, &common::clock())
            .await
            .unwrap();
        let mut got = Vec::new();
        let mut rejections = Vec::new();
        loop {
            match session.rx.recv().await {
                Ok(Message::FrameReport(r)) => got.push(r.seq),
                Ok(Message::Bye(_)) => break,
                Ok(other) => panic!("unexpected {other:?}"),
                Err(e) if e.is_frame_rejection() => rejections.push(e),
                Err(e) => panic!("{e}"),
            }
        }
        (got, rejections, session.rx.stats())
    });

    let mitm = tokio::spawn(async move {
        let (mut from_edge, _) = proxy.accept().await.unwrap();
        let to_host = tokio::net::TcpStream::connect(host_addr).await.unwrap();
        let (mut host_r, mut host_w) = to_host.into_split();
        let (mut edge_r, mut edge_w) = from_edge.split();
        // Host → edge: forward verbatim.
        let back = async {
            let mut buf = [0u8; 4096];
            loop {
                let n = host_r.read(&mut buf).await.unwrap_or(0);
                if n == 0 || edge_w.write_all(&buf[..n]).await.is_err() {
                    break;
                }
            }
        };
        // Edge → host: split into frames, meddle with frames 3 and 4 (the first two
        // reports; 0-based frames 0 and 1 are Hello and Proof).
        let forth = async {
            let mut dec = FrameDecoder::new();
            let mut index = 0;
            let mut buf = [0u8; 4096];
            loop {
                let n = edge_r.read(&mut buf).await.unwrap_or(0);
                if n == 0 {
                    break;
                }
                for payload in dec.push_collect(&buf[..n]) {
                    let mut wire = Vec::new();
                    protocol::framing::encode_frame(&payload, &mut wire).unwrap();
                    match index {
                        2 => {
                            host_w.write_all(&wire).await.unwrap();
                            // Replay it.
                            host_w.write_all(&wire).await.unwrap();
                        }
                        3 => {
                            // Tamper with the body (valid CRC, broken tag), then inject a
                            // frame sealed with a made-up key.
                            let mut tampered = payload.clone();
                            let at = tampered.len() / 2;
                            tampered[at] ^= 0x40;
                            let mut bad = Vec::new();
                            protocol::framing::encode_frame(&tampered, &mut bad).unwrap();
                            host_w.write_all(&bad).await.unwrap();
                            let mut forger = protocol::auth::Sealer::new([0x42; 32], 7);
                            let forged = forger
                                .seal(&Message::FrameReport(common::report(999, 1, 0)))
                                .unwrap();
                            let mut bad = Vec::new();
                            protocol::framing::encode_frame(&forged, &mut bad).unwrap();
                            host_w.write_all(&bad).await.unwrap();
                        }
                        _ => host_w.write_all(&wire).await.unwrap(),
                    }
                    index += 1;
                }
            }
            let _ = host_w.shutdown().await;
        };
        tokio::join!(back, forth);
    });

    let link = Link::connect_tcp(proxy_addr).await.unwrap();
    let session = edge_handshake(link, &common::key(7), &common::hello(7), &common::clock())
        .await
        .unwrap();
    let mut tx = session.tx;
    for seq in 1..=5 {
        tx.send(&Message::FrameReport(common::report(seq, 3, 1)))
            .await
            .unwrap();
    }
    tx.close("done").await.unwrap();
    let (got, rejections, stats) = host.await.unwrap();
    mitm.await.unwrap();
    // Report 2 was tampered with: lost (the edge resends it after no ack; not this test).
    assert_eq!(got, vec![1, 3, 4, 5]);
    assert_eq!(stats.replayed, 1, "{rejections:?}");
    assert_eq!(stats.bad_tags, 2, "{rejections:?}");
    assert!(matches!(
        rejections[0],
        SessionError::Rejected(AuthError::Replayed {
            counter: 1,
            last: 1
        })
    ));
    assert!(rejections[1..]
        .iter()
        .all(|e| matches!(e, SessionError::Rejected(AuthError::BadTag { .. }))));
}
