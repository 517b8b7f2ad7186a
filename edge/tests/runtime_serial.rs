//! The box over a serial link: `LinkTarget::Serial` opens the slave side of a real
//! pseudo-terminal pair (the serialport code path of /dev/ttyUSB*), the in-test host serves
//! the master side; reports flow and are acked.

use std::collections::BTreeSet;
use std::fs::File;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use edge::frame::{Frame, FrameData};
use edge::runtime::{run_box, BoxSpec, LinkTarget, NullProcessor, RuntimeOptions};
use edge::sources::channel::frame_channel;
use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
use protocol::link::Link;
use protocol::session::host_handshake;
use protocol::time::{SharedClock, SystemClock};
use protocol::{Ack, CameraKind, Message};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[cfg_attr(
    target_arch = "aarch64",
    ignore = "qemu-user does not emulate the serial ioctls serialport sets a pty up with (ENOSYS: Function not implemented); on aarch64 hardware run with --include-ignored"
)]
async fn reports_flow_over_a_pty_serial_link() {
    let pty = nix::pty::openpty(None, None)
        .expect("openpty failed: this test needs /dev/ptmx (a Linux pty)");
    let mut termios = tcgetattr(&pty.slave).unwrap();
    cfmakeraw(&mut termios);
    tcsetattr(&pty.slave, SetArg::TCSANOW, &termios).unwrap();
    let slave_path = nix::unistd::ttyname(&pty.slave)
        .unwrap()
        .to_string_lossy()
        .into_owned();
    let key = site::keys::derived_box_keys(21, 4);
    let clock: SharedClock = Arc::new(SystemClock);
    let seqs: Arc<Mutex<BTreeSet<u64>>> = Arc::default();
    {
        let (seqs, key, clock) = (seqs.clone(), key.clone(), clock.clone());
        let master = File::from(pty.master);
        let writer = master.try_clone().unwrap();
        tokio::spawn(async move {
            let link = Link::from_blocking(master, writer, "pty-master");
            let keys = site::keys::derived_host_keys(21, [4]);
            drop(key);
            let (_hello, session) = host_handshake(link, &keys, |_| None, &clock).await.unwrap();
            let (mut tx, mut rx) = (session.tx, session.rx);
            while let Ok(msg) = rx.recv().await {
                if let Message::FrameReport(r) = msg {
                    seqs.lock().unwrap().insert(r.seq);
                    let _ = tx
                        .send(&Message::Ack(Ack {
                            seq: r.seq,
                            host_time_us: clock.now_us(),
                        }))
                        .await;
                }
            }
        });
    }
    let (frames, source) = frame_channel(CameraKind::Ir, 32);
    let spec = BoxSpec {
        device: 4,
        key,
        link: LinkTarget::Serial {
            path: slave_path,
            baud: 115_200,
        },
        rgb_calibration: None,
        ir_calibration: None,
        classes: vec![],
        sources: vec![Box::new(source)],
        processor: Box::new(NullProcessor),
        clock: clock.clone(),
        options: RuntimeOptions {
            queue_capacity: 32,
            ..RuntimeOptions::default()
        },
        health_out: None,
    };
    let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let running = tokio::spawn(run_box(spec, async {
        let _ = stop_rx.await;
    }));
    for i in 0..20 {
        frames.push(Frame::new(
            CameraKind::Ir,
            clock.now_us(),
            i,
            FrameData::Gray8(image::GrayImage::new(4, 4)),
        ));
    }
    let start = Instant::now();
    while seqs.lock().unwrap().len() < 20 {
        assert!(
            start.elapsed() < Duration::from_secs(15),
            "only {:?} arrived",
            seqs.lock().unwrap()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let seqs = seqs.lock().unwrap().clone();
    let first = *seqs.first().expect("reports arrived");
    assert_eq!(seqs, (first..first + 20).collect(), "20 consecutive seqs");
    tokio::time::sleep(Duration::from_millis(200)).await;
    let _ = stop.send(());
    let stats = tokio::time::timeout(Duration::from_secs(10), running)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(stats.reports_made, 20);
    assert_eq!(stats.last_acked_seq, 20);
    drop(pty.slave);
}
