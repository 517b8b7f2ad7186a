//! Sessions over a real pseudo-terminal pair: the box opens the pty's slave side through
//! the serial link (the `serialport` code path used for /dev/ttyUSB*), the host serves the
//! master side. Full handshake, a report stream with acks, and line noise injected
//! mid-stream that is counted and skipped while the stream continues.

mod common;

use std::fs::File;
use std::io::Write;
use std::os::fd::OwnedFd;

use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
use protocol::link::Link;
use protocol::session::{edge_handshake, host_handshake, SessionError};
use protocol::*;

/// A raw-mode pty pair: (master, slave, slave path).
fn raw_pty() -> (OwnedFd, OwnedFd, String) {
    let pty = nix::pty::openpty(None, None)
        .expect("openpty failed: this test needs /dev/ptmx (a Linux pty)");
    let mut termios = tcgetattr(&pty.slave).unwrap();
    cfmakeraw(&mut termios);
    tcsetattr(&pty.slave, SetArg::TCSANOW, &termios).unwrap();
    let path = nix::unistd::ttyname(&pty.slave).unwrap();
    (pty.master, pty.slave, path.to_string_lossy().into_owned())
}

fn host_link(master: OwnedFd) -> Link {
    let reader = File::from(master);
    let writer = reader.try_clone().unwrap();
    Link::from_blocking(reader, writer, "pty-master")
}

#[tokio::test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "qemu-user does not emulate the serial ioctls serialport sets a pty up with (ENOSYS: Function not implemented); on aarch64 hardware run with --include-ignored"
)]
async fn serial_session_survives_line_noise() {
    let (master, slave, slave_path) = raw_pty();
    let keys = common::host_keys(1, &[(3, 3)]);
    let host = tokio::spawn(async move {
        let (hello, mut session) =
            host_handshake(host_link(master), &keys, |_| Some(0), &common::clock())
                .await
                .unwrap();
        assert_eq!(hello.device, 3);
        let mut seqs = Vec::new();
        loop {
            match session.rx.recv().await {
                Ok(Message::FrameReport(r)) => {
                    assert_eq!(r, common::report(r.seq, 20, 5));
                    seqs.push(r.seq);
                    session
                        .tx
                        .send(&Message::Ack(Ack {
                            seq: r.seq,
                            host_time_us: 5,
                        }))
                        .await
                        .unwrap();
                }
                Ok(Message::Bye(_)) => break,
                Ok(other) => panic!("unexpected {other:?}"),
                Err(e) => panic!("host: {e}"),
            }
        }
        (seqs, session.rx.stats())
    });

    let link = Link::open_serial(&slave_path, 115_200).unwrap();
    let session = edge_handshake(
        link,
        &common::box_keys(3, 1),
        &common::hello(3),
        &common::clock(),
    )
    .await
    .unwrap();
    assert_eq!(session.last_acked_seq, Some(0));
    let (mut tx, mut rx) = (session.tx, session.rx);
    let mut noise_writer = File::from(slave);
    // Line noise as a serial line produces it: random bytes, some zeros among them.
    let noise: Vec<u8> = (0..97u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let noise_non_delimiters = noise.iter().filter(|&&b| b != 0).count() as u64;
    for seq in 1..=40u64 {
        tx.send(&Message::FrameReport(common::report(seq, 20, 5)))
            .await
            .unwrap();
        // Wait for the ack so the noise lands between frames, not inside one.
        loop {
            match rx.recv().await.unwrap() {
                Message::Ack(a) if a.seq == seq => break,
                Message::Ack(_) => {}
                other => panic!("unexpected {other:?}"),
            }
        }
        if seq == 20 {
            noise_writer.write_all(&noise).unwrap();
        }
    }
    tx.close("done").await.unwrap();
    let (seqs, stats) = host.await.unwrap();
    assert_eq!(seqs, (1..=40).collect::<Vec<_>>());
    assert_eq!(
        stats.decoder.bytes_dropped, noise_non_delimiters,
        "{stats:?}"
    );
    assert!(stats.decoder.frames_dropped() >= 1, "{stats:?}");
}

#[tokio::test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "qemu-user does not emulate the serial ioctls serialport sets a pty up with (ENOSYS: Function not implemented); on aarch64 hardware run with --include-ignored"
)]
async fn serial_wrong_key_is_refused() {
    let (master, _slave, slave_path) = raw_pty();
    // Keep the master open until the box has read the refusal: a pty whose master closes
    // raises POLLHUP on the slave, and serialport then reports BrokenPipe even with the
    // refusal still unread (a real serial line has no hang-up).
    let _master_alive = master.try_clone().unwrap();
    let keys = common::host_keys(1, &[(3, 3)]);
    let host = tokio::spawn(async move {
        host_handshake(host_link(master), &keys, |_| None, &common::clock())
            .await
            .map(|_| ())
    });
    let link = Link::open_serial(&slave_path, 115_200).unwrap();
    let edge = edge_handshake(
        link,
        &common::box_keys(4, 1),
        &common::hello(3),
        &common::clock(),
    )
    .await;
    drop(_master_alive);
    assert!(matches!(edge, Err(SessionError::Denied { .. })), "{edge:?}");
    assert!(matches!(
        host.await.unwrap(),
        Err(SessionError::NotEnrolled { claimed: 3, .. })
    ));
}

/// A box restarts on a serial line that stays up: the host sees its new handshake inside the
/// old session, runs it beside the session (a [`Renewal`]) and switches to the new keys when
/// it completes; the box's retry gets through and nothing is lost.
#[tokio::test]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "qemu-user does not emulate the serial ioctls serialport sets a pty up with (ENOSYS: Function not implemented); on aarch64 hardware run with --include-ignored"
)]
async fn box_restart_on_the_same_serial_line_is_rehandshaked() {
    use protocol::session::{edge_handshake_with_timeout, Renewal};
    use std::time::Duration;
    let (master, _slave, slave_path) = raw_pty();
    let keys = common::host_keys(1, &[(3, 3)]);
    let host = tokio::spawn(async move {
        let link = host_link(master);
        let mut seqs = Vec::new();
        let (_, session) = host_handshake(link, &keys, |_| None, &common::clock())
            .await
            .unwrap();
        let mut sessions = 1;
        let (mut tx, mut rx) = (session.tx, session.rx);
        let mut renewal = Renewal::default();
        loop {
            match rx.recv().await {
                Ok(Message::FrameReport(r)) => seqs.push(r.seq),
                Ok(Message::Bye(_)) => return (sessions, seqs),
                Ok(other) => panic!("unexpected {other:?}"),
                Err(SessionError::Handshake { payload, .. }) => {
                    let last = seqs_last(&seqs);
                    match renewal
                        .feed(
                            &payload,
                            &mut tx,
                            &mut rx,
                            &keys,
                            |_| last,
                            &common::clock(),
                        )
                        .await
                    {
                        Ok(Some(renewed)) => {
                            assert_eq!(renewed.hello.device, 3);
                            sessions += 1;
                        }
                        Ok(None) => {}
                        Err(e) => panic!("renewal: {e}"),
                    }
                }
                Err(e) if e.is_frame_rejection() => {}
                Err(e) => panic!("host: {e}"),
            }
        }
    });
    fn seqs_last(seqs: &[u64]) -> Option<u64> {
        seqs.last().copied()
    }

    // First life of the box.
    let link = Link::open_serial(&slave_path, 115_200).unwrap();
    let session = edge_handshake(
        link,
        &common::box_keys(3, 1),
        &common::hello(3),
        &common::clock(),
    )
    .await
    .unwrap();
    let mut tx = session.tx;
    tx.send(&Message::FrameReport(common::report(1, 2, 0)))
        .await
        .unwrap();
    tx.send(&Message::FrameReport(common::report(2, 2, 0)))
        .await
        .unwrap();
    drop((tx, session.rx));
    // Second life: reopen the port (the old threads release it within their poll period) and
    // retry the handshake as the edge runtime does.
    let mut attempt = 0;
    let session = loop {
        attempt += 1;
        assert!(attempt < 20, "no handshake after the restart");
        let link = match Link::open_serial(&slave_path, 115_200) {
            Ok(link) => link,
            Err(_) => {
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let timeout = Duration::from_millis(300);
        match edge_handshake_with_timeout(
            link,
            &common::box_keys(3, 1),
            &common::hello(3),
            &common::clock(),
            timeout,
        )
        .await
        {
            Ok(s) => break s,
            Err(SessionError::Timeout { .. }) => continue,
            Err(e) => panic!("edge: {e}"),
        }
    };
    assert_eq!(session.last_acked_seq, Some(2));
    let mut tx = session.tx;
    tx.send(&Message::FrameReport(common::report(3, 2, 0)))
        .await
        .unwrap();
    tx.close("done").await.unwrap();
    let (sessions, seqs) = host.await.unwrap();
    assert_eq!(sessions, 2);
    assert_eq!(seqs, vec![1, 2, 3]);
}
