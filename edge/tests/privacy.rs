//! Privacy masks in the running box: the processor (and so the report, the buffer and the
//! link) only ever sees frames whose masked area is already blank, and a frame the mask does
//! not fit is dropped and counted, never passed on unmasked.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use edge::frame::{Frame, FrameData};
use edge::privacy::PrivacyMask;
use edge::runtime::{
    run_box, BoxSpec, LinkTarget, PrivacyMasks, ProcessError, ReportContent, RuntimeOptions,
};
use edge::sources::channel::frame_channel;
use protocol::time::{SharedClock, SystemClock};
use protocol::CameraKind;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn masked_pixels_never_reach_the_processor() {
    let clock: SharedClock = Arc::new(SystemClock);
    // A neighbour's window in the top-left quarter of a 64 × 48 frame.
    let window = vec![vec![[0.0, 0.0], [32.0, 0.0], [32.0, 24.0], [0.0, 24.0]]];
    let mask = PrivacyMask::new(&window, 64, 48).unwrap();
    let (frames, source) = frame_channel(CameraKind::Rgb, 8);
    let seen: Arc<Mutex<Vec<(u8, u8)>>> = Arc::default();
    let processor = {
        let seen = seen.clone();
        move |frame: &Frame| -> Result<ReportContent, ProcessError> {
            if let FrameData::Rgb(img) = &frame.data {
                // (inside the window, outside it)
                seen.lock()
                    .unwrap()
                    .push((img.get_pixel(5, 5)[0], img.get_pixel(50, 40)[0]));
            }
            Ok(ReportContent::default())
        }
    };
    let spec = BoxSpec {
        device: 3,
        key: site::keys::derived_box_keys(0, 3),
        // Nobody listens: processing does not wait for the link.
        link: LinkTarget::Tcp("127.0.0.1:9".into()),
        rgb_calibration: None,
        ir_calibration: None,
        classes: vec![],
        sources: vec![Box::new(source)],
        processor: Box::new(processor),
        clock: clock.clone(),
        options: RuntimeOptions {
            queue_capacity: 8,
            privacy: PrivacyMasks {
                rgb: mask,
                ir: None,
            },
            ..RuntimeOptions::default()
        },
        health_out: None,
    };
    let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let running = tokio::spawn(run_box(spec, async {
        let _ = stop_rx.await;
    }));
    for i in 0..5 {
        let img = image::RgbImage::from_pixel(64, 48, image::Rgb([250, 240, 230]));
        frames.push(Frame::new(
            CameraKind::Rgb,
            clock.now_us(),
            i,
            FrameData::Rgb(img),
        ));
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    // A frame of another size: the mask does not fit, so it must not get through.
    let odd = image::RgbImage::from_pixel(32, 32, image::Rgb([250, 240, 230]));
    frames.push(Frame::new(
        CameraKind::Rgb,
        clock.now_us(),
        5,
        FrameData::Rgb(odd),
    ));
    let start = Instant::now();
    while seen.lock().unwrap().len() < 5 {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "frames not processed"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let _ = stop.send(());
    let stats = tokio::time::timeout(Duration::from_secs(10), running)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let seen = seen.lock().unwrap().clone();
    assert_eq!(seen.len(), 5, "the odd-sized frame was dropped: {seen:?}");
    assert!(
        seen.iter()
            .all(|&(inside, outside)| inside == 0 && outside == 250),
        "{seen:?}"
    );
    assert_eq!(stats.reports_made, 5);
}
