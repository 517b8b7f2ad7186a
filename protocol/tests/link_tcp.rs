//! Sessions over TCP on 127.0.0.1: full handshake and a report stream both ways, a wrong key
//! refused, and a man-in-the-middle that replays, tampers and injects frames.

mod common;

use std::time::Duration;

use protocol::auth::AuthError;
use protocol::link::{Link, LinkListener};
use protocol::session::{edge_handshake, host_handshake, SessionError};
use protocol::*;

/// The host (secret byte 1) with boxes 7 and 8 enrolled.
fn keystore() -> protocol::session::HostKeys {
    common::host_keys(1, &[(7, 7), (8, 8)])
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
    let session = edge_handshake(
        link,
        &common::box_keys(7, 1),
        &common::hello(7),
        &common::clock(),
    )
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
    // Box 99's own (valid, unenrolled) key, claiming to be box 7.
    let edge = edge_handshake(
        link,
        &common::box_keys(99, 1),
        &common::hello(7),
        &common::clock(),
    )
    .await;
    match edge {
        Err(SessionError::Denied { reason }) => {
            assert_eq!(reason, protocol::session::DENIED_REASON)
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert!(matches!(
        host.await.unwrap(),
        Err(SessionError::NotEnrolled { claimed: 7, .. })
    ));
    let log = String::from_utf8(sink.0.lock().unwrap().clone()).unwrap();
    assert!(
        log.contains("WARN") && log.contains("refused box") && log.contains("device=7"),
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
    // Box 7's key claiming an id that does not exist gets the same answer as a wrong key:
    // a refusal does not tell whether an id exists.
    let edge = edge_handshake(
        link,
        &common::box_keys(7, 1),
        &common::hello(500),
        &common::clock(),
    )
    .await;
    match edge {
        Err(SessionError::Denied { reason }) => {
            assert_eq!(reason, protocol::session::DENIED_REASON)
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert!(matches!(
        host.await.unwrap(),
        Err(SessionError::NotEnrolled { claimed: 500, .. })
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
        &common::box_keys(7, 1),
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
        // reports; 0-based frames 0 and 1 are the handshake's init and finish).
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
    let session = edge_handshake(
        link,
        &common::box_keys(7, 1),
        &common::hello(7),
        &common::clock(),
    )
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

/// A TCP proxy that forwards both ways and keeps every byte it saw from the box.
async fn recording_proxy(
    host_addr: std::net::SocketAddr,
) -> (
    std::net::SocketAddr,
    tokio::task::JoinHandle<(Vec<u8>, Vec<u8>)>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let proxy = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = proxy.local_addr().unwrap();
    let task = tokio::spawn(async move {
        let (mut from_edge, _) = proxy.accept().await.unwrap();
        let to_host = tokio::net::TcpStream::connect(host_addr).await.unwrap();
        let (mut host_r, mut host_w) = to_host.into_split();
        let (mut edge_r, mut edge_w) = from_edge.split();
        let back = async {
            let mut seen = Vec::new();
            let mut buf = [0u8; 4096];
            loop {
                let n = host_r.read(&mut buf).await.unwrap_or(0);
                seen.extend_from_slice(&buf[..n]);
                if n == 0 || edge_w.write_all(&buf[..n]).await.is_err() {
                    break;
                }
            }
            seen
        };
        let forth = async {
            let mut seen = Vec::new();
            let mut buf = [0u8; 4096];
            loop {
                let n = edge_r.read(&mut buf).await.unwrap_or(0);
                seen.extend_from_slice(&buf[..n]);
                if n == 0 || host_w.write_all(&buf[..n]).await.is_err() {
                    break;
                }
            }
            let _ = host_w.shutdown().await;
            seen
        };
        let (down, up) = tokio::join!(back, forth);
        (up, down)
    });
    (addr, task)
}

/// A host that serves one session, collecting report seqs until Bye or the link ends.
fn serving_host(listener: LinkListener) -> tokio::task::JoinHandle<Result<Vec<u64>, SessionError>> {
    tokio::spawn(async move {
        let link = listener.accept().await?;
        let (_, mut session) =
            host_handshake(link, &keystore(), |_| None, &common::clock()).await?;
        let mut seqs = Vec::new();
        loop {
            match session.rx.recv().await {
                Ok(Message::FrameReport(r)) => seqs.push(r.seq),
                Ok(_) => {}
                Err(e) if e.is_frame_rejection() => {}
                Err(_) => return Ok(seqs),
            }
        }
    })
}

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

#[tokio::test]
async fn a_passive_capture_holds_none_of_the_plaintext() {
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let host = serving_host(listener);
    let (proxy, capture) = recording_proxy(addr).await;
    let mut hello = common::hello(7);
    hello.classes.push("distinctive-class-name".into());
    let report = common::report(1, 20, 5);
    let detection = postcard::to_allocvec(&report.detections[3]).unwrap();
    let session = edge_handshake(
        Link::connect_tcp(proxy).await.unwrap(),
        &common::box_keys(7, 1),
        &hello,
        &common::clock(),
    )
    .await
    .unwrap();
    let mut tx = session.tx;
    tx.send(&Message::FrameReport(report.clone()))
        .await
        .unwrap();
    tx.close("done").await.unwrap();
    assert_eq!(host.await.unwrap().unwrap(), vec![1]);
    let (up, down) = capture.await.unwrap();
    // The needles are there in the plaintext encoding (the test can fail)...
    let plain = protocol::envelope::encode_plain(&Message::FrameReport(report), 7, 1).unwrap();
    assert!(contains(&plain, &detection));
    // ...and nowhere in what crossed the wire.
    for bytes in [&up, &down] {
        assert!(
            !contains(bytes, &detection),
            "a detection's bytes in the capture"
        );
        assert!(!contains(bytes, b"distinctive-class-name"));
        assert!(!contains(bytes, b"edge 0.1.0"));
    }
    assert!(up.len() > 300, "captured {} bytes", up.len());
}

#[tokio::test]
async fn a_recorded_session_replayed_later_is_refused() {
    use tokio::io::AsyncWriteExt;
    // Record a genuine session.
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let host = serving_host(listener);
    let (proxy, capture) = recording_proxy(addr).await;
    let session = edge_handshake(
        Link::connect_tcp(proxy).await.unwrap(),
        &common::box_keys(7, 1),
        &common::hello(7),
        &common::clock(),
    )
    .await
    .unwrap();
    let mut tx = session.tx;
    for seq in 1..=3 {
        tx.send(&Message::FrameReport(common::report(seq, 2, 0)))
            .await
            .unwrap();
    }
    tx.close("done").await.unwrap();
    assert_eq!(host.await.unwrap().unwrap(), vec![1, 2, 3]);
    let (up, _) = capture.await.unwrap();
    // Replay the box's bytes to a fresh host: its handshake answer uses a fresh ephemeral
    // key, so the recorded finish does not verify and no report gets in.
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let host = tokio::spawn(async move {
        let link = listener.accept().await.unwrap();
        protocol::session::host_handshake_with_timeout(
            link,
            &keystore(),
            |_| None,
            &common::clock(),
            Duration::from_millis(500),
        )
        .await
        .map(|_| ())
    });
    let mut replay = tokio::net::TcpStream::connect(addr).await.unwrap();
    replay.write_all(&up).await.unwrap();
    let result = host.await.unwrap();
    assert!(
        matches!(result, Err(SessionError::Timeout { .. })),
        "{result:?}"
    );
}

#[tokio::test]
async fn a_captured_box_key_cannot_pose_as_the_host() {
    // The attacker holds box 8's key file (its secret and the host's public key) and runs a
    // host with it; box 7 connects to it.
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let impostor = tokio::spawn(async move {
        let link = listener.accept().await.unwrap();
        let stolen = protocol::session::HostKeys {
            secret: common::secret(8),
            registry: std::sync::Arc::new(std::collections::HashMap::from([(
                common::secret(7).public(),
                7u16,
            )])),
        };
        protocol::session::host_handshake_with_timeout(
            link,
            &stolen,
            |_| None,
            &common::clock(),
            Duration::from_millis(400),
        )
        .await
        .map(|_| ())
    });
    let edge = protocol::session::edge_handshake_with_timeout(
        Link::connect_tcp(addr).await.unwrap(),
        &common::box_keys(7, 1),
        &common::hello(7),
        &common::clock(),
        Duration::from_millis(400),
    )
    .await;
    assert!(
        matches!(edge, Err(SessionError::Timeout { .. })),
        "{edge:?}"
    );
    assert!(impostor.await.unwrap().is_err());
}

#[tokio::test]
async fn unsealed_frames_injected_mid_session_change_nothing() {
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let host = tokio::spawn(async move {
        let link = listener.accept().await.unwrap();
        let (_, session) = host_handshake(link, &keystore(), |_| None, &common::clock())
            .await
            .unwrap();
        let (mut tx, mut rx) = (session.tx, session.rx);
        // Host → box injections: a plain protocol-2 style refusal (kind 5) and a plain
        // Denied, unsealed.
        for kind in [5u8, MessageKind::Denied as u8] {
            let mut payload = protocol::envelope::encode_plain(
                &Message::Bye(Bye {
                    reason: "go away".into(),
                }),
                7,
                0,
            )
            .unwrap();
            payload[1] = kind;
            let mut wire = Vec::new();
            protocol::framing::encode_frame(&payload, &mut wire).unwrap();
            tx.send_raw(&wire).await.unwrap();
        }
        tx.send(&Message::Ack(Ack {
            seq: 1,
            host_time_us: 5,
        }))
        .await
        .unwrap();
        let mut seqs = Vec::new();
        let mut handshakes = 0;
        let mut renewal = protocol::session::Renewal::default();
        loop {
            match rx.recv().await {
                Ok(Message::FrameReport(r)) => seqs.push(r.seq),
                Ok(Message::Bye(_)) => break,
                Ok(_) => {}
                Err(SessionError::Handshake { payload, .. }) => {
                    handshakes += 1;
                    // A forged init is answered beside the session; it completes nothing.
                    let r = renewal
                        .feed(
                            &payload,
                            &mut tx,
                            &mut rx,
                            &keystore(),
                            |_| None,
                            &common::clock(),
                        )
                        .await;
                    assert!(!matches!(r, Ok(Some(_))), "{r:?}");
                }
                Err(e) if e.is_frame_rejection() => {}
                Err(e) => panic!("host: {e}"),
            }
        }
        (seqs, handshakes, rx.stats())
    });
    let session = edge_handshake(
        Link::connect_tcp(addr).await.unwrap(),
        &common::box_keys(7, 1),
        &common::hello(7),
        &common::clock(),
    )
    .await
    .unwrap();
    let (mut tx, mut rx) = (session.tx, session.rx);
    tx.send(&Message::FrameReport(common::report(1, 2, 0)))
        .await
        .unwrap();
    // Box → host injections: a plain Hello (a protocol-2 box restart), a forged handshake
    // init (random bytes), a forged finish.
    for message in [
        Message::Hello(common::hello(7)),
        Message::HandshakeInit(NoiseMessage {
            noise: vec![0x5a; 48],
        }),
        Message::HandshakeFinish(NoiseMessage {
            noise: vec![0x33; 120],
        }),
    ] {
        let payload = protocol::envelope::encode_plain(&message, 7, 0).unwrap();
        let mut wire = Vec::new();
        protocol::framing::encode_frame(&payload, &mut wire).unwrap();
        tx.send_raw(&wire).await.unwrap();
    }
    tx.send(&Message::FrameReport(common::report(2, 2, 0)))
        .await
        .unwrap();
    // The box ignored both unsealed refusals and got the genuine ack.
    let mut rejected = 0;
    loop {
        match rx.recv().await {
            Ok(Message::Ack(a)) => {
                assert_eq!(a.seq, 1);
                break;
            }
            Ok(other) => panic!("unexpected {other:?}"),
            Err(e) if e.is_frame_rejection() => rejected += 1,
            Err(e) => panic!("box: {e}"),
        }
    }
    assert_eq!(rejected, 2);
    tx.close("done").await.unwrap();
    let (seqs, handshakes, stats) = host.await.unwrap();
    assert_eq!(seqs, vec![1, 2], "the session went on");
    assert_eq!(
        handshakes, 2,
        "the forged init and finish reached the renewal"
    );
    assert!(stats.other_rejected >= 1, "{stats:?}");
}

#[tokio::test]
async fn an_injected_init_does_not_abort_the_handshake_in_progress() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = LinkListener::bind("127.0.0.1:0").await.unwrap();
    let host_addr = listener.local_addr().unwrap();
    let host = serving_host(listener);
    let proxy = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let proxy_addr = proxy.local_addr().unwrap();
    let mitm = tokio::spawn(async move {
        let (mut from_edge, _) = proxy.accept().await.unwrap();
        let to_host = tokio::net::TcpStream::connect(host_addr).await.unwrap();
        let (mut host_r, mut host_w) = to_host.into_split();
        let (mut edge_r, mut edge_w) = from_edge.split();
        let back = async {
            let mut buf = [0u8; 4096];
            loop {
                let n = host_r.read(&mut buf).await.unwrap_or(0);
                if n == 0 || edge_w.write_all(&buf[..n]).await.is_err() {
                    break;
                }
            }
        };
        let forth = async {
            let mut dec = FrameDecoder::new();
            let mut first = true;
            let mut buf = [0u8; 4096];
            loop {
                let n = edge_r.read(&mut buf).await.unwrap_or(0);
                if n == 0 {
                    break;
                }
                for payload in dec.push_collect(&buf[..n]) {
                    let mut wire = Vec::new();
                    protocol::framing::encode_frame(&payload, &mut wire).unwrap();
                    host_w.write_all(&wire).await.unwrap();
                    if std::mem::take(&mut first) {
                        // A valid init of the attacker's own, right behind the box's.
                        let (_i, init) = protocol::noise::Initiator::start(
                            &common::secret(0x66),
                            &common::secret(1).public(),
                        )
                        .unwrap();
                        let forged = protocol::envelope::encode_plain(
                            &Message::HandshakeInit(NoiseMessage { noise: init }),
                            0,
                            0,
                        )
                        .unwrap();
                        let mut bad = Vec::new();
                        protocol::framing::encode_frame(&forged, &mut bad).unwrap();
                        host_w.write_all(&bad).await.unwrap();
                    }
                }
            }
            let _ = host_w.shutdown().await;
        };
        tokio::join!(back, forth);
    });
    let session = edge_handshake(
        Link::connect_tcp(proxy_addr).await.unwrap(),
        &common::box_keys(7, 1),
        &common::hello(7),
        &common::clock(),
    )
    .await
    .expect("the genuine handshake completes");
    let mut tx = session.tx;
    tx.send(&Message::FrameReport(common::report(1, 1, 0)))
        .await
        .unwrap();
    tx.close("done").await.unwrap();
    assert_eq!(host.await.unwrap().unwrap(), vec![1]);
    mitm.await.unwrap();
}
