//! proptest strategies for every message.

use proptest::prelude::*;
use protocol::*;

pub fn qbox() -> impl Strategy<Value = QBox> {
    any::<[u16; 4]>().prop_map(QBox)
}

pub fn detection() -> impl Strategy<Value = Detection> {
    (any::<u8>(), any::<u8>(), qbox()).prop_map(|(class, score, bbox)| Detection {
        class,
        score,
        bbox,
    })
}

pub fn heat_spot() -> impl Strategy<Value = HeatSpot> {
    (qbox(), any::<[u16; 2]>(), any::<i16>(), any::<i16>()).prop_map(|(bbox, c, peak, mean)| {
        HeatSpot {
            bbox,
            centroid: QPoint(c),
            peak_centi_c: peak,
            mean_centi_c: mean,
        }
    })
}

fn finite() -> impl Strategy<Value = f64> {
    -1e7f64..1e7
}

pub fn pose() -> impl Strategy<Value = Pose> {
    (
        [finite(), finite(), finite()],
        [finite(), finite(), finite(), finite()],
    )
        .prop_map(|(t, q)| Pose {
            translation_m: t,
            rotation_wxyz: q,
        })
}

pub fn calibration() -> impl Strategy<Value = CameraCalibration> {
    (
        any::<u32>(),
        any::<u32>(),
        [finite(), finite(), finite(), finite()],
        [finite(), finite(), finite(), finite(), finite()],
        proptest::option::of(pose()),
    )
        .prop_map(
            |(width, height, k, distortion, site_from_camera)| CameraCalibration {
                width,
                height,
                fx: k[0],
                fy: k[1],
                cx: k[2],
                cy: k[3],
                distortion,
                site_from_camera,
            },
        )
}

pub fn camera() -> impl Strategy<Value = CameraKind> {
    prop_oneof![Just(CameraKind::Rgb), Just(CameraKind::Ir)]
}

pub fn report() -> impl Strategy<Value = FrameReport> {
    (
        any::<u64>(),
        camera(),
        any::<u64>(),
        proptest::collection::vec(detection(), 0..40),
        proptest::collection::vec(heat_spot(), 0..10),
        any::<[u16; 2]>(),
        proptest::option::of(([finite(), finite(), finite()], any::<[u8; 4]>())),
        proptest::collection::vec(0u32..(1 << 20), 0..40),
    )
        .prop_map(
            |(seq, camera, capture_time_us, detections, heat_spots, m, rig, app)| FrameReport {
                seq,
                camera,
                capture_time_us,
                detections,
                heat_spots,
                mask: MaskStats {
                    gvi_e4: m[0],
                    soi_e4: m[1],
                },
                site_from_rig: rig.map(|(t, q)| PoseF32 {
                    translation_m: t,
                    rotation_wxyz: q.map(|b| b as f32 / 255.0),
                }),
                appearance: app.into_iter().map(Appearance).collect(),
            },
        )
}

pub fn source_health() -> impl Strategy<Value = SourceHealth> {
    (
        camera(),
        prop_oneof![
            Just(SourceState::Running),
            Just(SourceState::Stalled),
            Just(SourceState::Failed),
            Just(SourceState::Absent)
        ],
        any::<u32>(),
        any::<[u64; 3]>(),
    )
        .prop_map(|(camera, state, fps_centi, n)| SourceHealth {
            camera,
            state,
            fps_centi,
            frames_total: n[0],
            frames_dropped: n[1],
            failures: n[2],
        })
}

pub fn health() -> impl Strategy<Value = Health> {
    (
        any::<u64>(),
        any::<u32>(),
        proptest::collection::vec(source_health(), 0..3),
        proptest::collection::vec(("[a-z]{0,12}", any::<u32>()), 0..5),
        any::<[u32; 3]>(),
        any::<[u64; 2]>(),
        proptest::option::of(any::<i16>()),
        proptest::option::of(any::<(u64, u64)>()),
    )
        .prop_map(
            |(time_us, uptime_s, sources, stage_fps_centi, u, q, board, ack)| Health {
                time_us,
                uptime_s,
                sources,
                stage_fps_centi,
                queue_depth: u[0],
                queue_dropped: q[0],
                buffer_len: u[1],
                buffer_capacity: u[2],
                buffer_overflowed: q[1],
                board_temp_centi_c: board,
                last_ack_times_us: ack,
            },
        )
}

pub fn hello() -> impl Strategy<Value = Hello> {
    (
        any::<u16>(),
        any::<u8>(),
        ".{0,20}",
        calibration(),
        calibration(),
        proptest::collection::vec(".{0,10}", 0..6),
        any::<u64>(),
    )
        .prop_map(
            |(device, protocol_version, software_version, rgb, ir, classes, time_us)| Hello {
                device,
                protocol_version,
                software_version,
                rgb,
                ir,
                classes,
                time_us,
            },
        )
}

pub fn element_regions() -> impl Strategy<Value = ElementRegions> {
    let run = (
        any::<u16>(),
        any::<u16>(),
        1u16..200,
        1u8..=255,
        any::<u16>(),
    )
        .prop_map(|(row, col, len, weight, behind)| CellRun {
            row,
            col,
            len,
            weight,
            behind,
        });
    let region = (
        any::<u16>(),
        "[0-9A-Za-z_$]{22}",
        proptest::collection::vec(run, 0..12),
    )
        .prop_map(|(element, global_id, runs)| ElementRegion {
            element,
            global_id,
            runs,
        });
    (
        any::<u64>(),
        any::<u32>(),
        camera(),
        any::<[u16; 3]>(),
        proptest::collection::vec(region, 0..6),
    )
        .prop_map(|(time_us, version, camera, g, elements)| ElementRegions {
            time_us,
            version,
            camera,
            cell_px: g[0],
            cols: g[1],
            rows: g[2],
            elements,
        })
}

pub fn element_evidence() -> impl Strategy<Value = ElementEvidence> {
    let obs = (any::<u16>(), 0u16..=10_000, any::<u8>(), any::<u32>()).prop_map(
        |(element, fraction_e4, confidence, pixels)| ElementObservation {
            element,
            fraction_e4,
            confidence,
            pixels,
        },
    );
    (
        any::<u64>(),
        any::<u32>(),
        camera(),
        proptest::collection::vec(obs, 0..30),
    )
        .prop_map(|(time_us, version, camera, observations)| ElementEvidence {
            time_us,
            version,
            camera,
            observations,
        })
}

/// Any message of any kind.
pub fn message() -> impl Strategy<Value = Message> {
    prop_oneof![
        hello().prop_map(Message::Hello),
        proptest::collection::vec(any::<u8>(), 0..120)
            .prop_map(|noise| Message::HandshakeInit(NoiseMessage { noise })),
        proptest::collection::vec(any::<u8>(), 0..120)
            .prop_map(|noise| Message::HandshakeResponse(NoiseMessage { noise })),
        proptest::collection::vec(any::<u8>(), 0..200)
            .prop_map(|noise| Message::HandshakeFinish(NoiseMessage { noise })),
        (proptest::option::of(any::<u64>()), any::<u64>()).prop_map(
            |(last_acked_seq, host_time_us)| Message::Welcome(Welcome {
                last_acked_seq,
                host_time_us
            })
        ),
        ".{0,40}".prop_map(|reason| Message::Denied(Denied { reason })),
        report().prop_map(Message::FrameReport),
        health().prop_map(Message::Health),
        (any::<u64>(), any::<u64>())
            .prop_map(|(seq, host_time_us)| Message::Ack(Ack { seq, host_time_us })),
        any::<[u64; 7]>().prop_map(|v| Message::Delivery(Delivery {
            time_us: v[0],
            lowest_pending: v[1],
            next_seq: v[2],
            overflowed: v[3],
            disk_full_dropped: v[4],
            corrupt_records: v[5],
            storage_errors: v[6],
        })),
        ".{0,40}".prop_map(|reason| Message::Bye(Bye { reason })),
        element_regions().prop_map(Message::ElementRegions),
        element_evidence().prop_map(Message::ElementEvidence),
    ]
}
