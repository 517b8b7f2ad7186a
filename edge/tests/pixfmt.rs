//! Every V4L2 pixel format the box converts, on captured-style buffers with padded rows
//! (`tests/data/pixfmt/`, committed; made from a crop of `testdata/photos/astronaut.png`, rows
//! padded to 64-byte strides with a non-zero filler), against an independent reference:
//! numpy (`tests/data/pixfmt_reference.py`) for YUV, Bayer, grey and RGB, the `image` crate
//! for MJPEG. `PIXFMT_REGENERATE=1` rewrites the fixtures first.

use std::path::{Path, PathBuf};
use std::process::Command;

use edge::frame::FrameData;
use edge::sources::pixfmt::{decode_buffer, BufferFormat};
use protocol::CameraKind;

const W: u32 = 62;
const H: u32 = 40;
const FILLER: u8 = 0xa5;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pixfmt")
}

fn stride_for(row: u32) -> u32 {
    row.div_ceil(64) * 64
}

/// BT.601 limited range, the encoder side (any fixed encoding will do: the reference and
/// our decoder both read these bytes).
fn yuv(p: [u8; 3]) -> [u8; 3] {
    let [r, g, b] = p.map(f64::from);
    let y = 16.0 + 0.257 * r + 0.504 * g + 0.098 * b;
    let u = 128.0 - 0.148 * r - 0.291 * g + 0.439 * b;
    let v = 128.0 + 0.439 * r - 0.368 * g - 0.071 * b;
    [y, u, v].map(|c| c.round().clamp(0.0, 255.0) as u8)
}

fn padded(rows: Vec<Vec<u8>>, stride: u32) -> Vec<u8> {
    let mut out = Vec::new();
    for r in rows {
        let n = r.len();
        out.extend(r);
        out.extend(std::iter::repeat_n(FILLER, stride as usize - n));
    }
    out
}

/// Writes the fixtures from a crop of the real photo.
fn regenerate() {
    let photo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../testdata/photos/astronaut.png");
    let img = image::open(&photo).expect("astronaut.png").to_rgb8();
    let crop = image::imageops::crop_imm(&img, 180, 60, W, H).to_image();
    let px = |x: u32, y: u32| crop.get_pixel(x, y).0;
    let dir = fixtures();
    std::fs::create_dir_all(&dir).unwrap();
    let mut entries = Vec::new();
    let mut put =
        |name: &str, fourcc: &str, stride: u32, bytes: Vec<u8>, extra: serde_json::Value| {
            let file = format!("{name}.bin");
            std::fs::write(dir.join(&file), &bytes).unwrap();
            let mut e = serde_json::json!({"name": name, "file": file, "fourcc": fourcc,
            "width": W, "height": H, "bytesperline": stride});
            if let (Some(e), Some(x)) = (e.as_object_mut(), extra.as_object()) {
                e.extend(x.clone());
            }
            entries.push(e);
        };
    let none = serde_json::json!({});
    for (fourcc, order) in [("YUYV", [0usize, 1, 2, 3]), ("UYVY", [1, 0, 3, 2])] {
        let stride = stride_for(W * 2);
        let rows = (0..H)
            .map(|y| {
                let mut r = Vec::new();
                for x in (0..W).step_by(2) {
                    let (a, b) = (yuv(px(x, y)), yuv(px(x + 1, y)));
                    let u = (u16::from(a[1]) + u16::from(b[1])).div_ceil(2) as u8;
                    let v = (u16::from(a[2]) + u16::from(b[2])).div_ceil(2) as u8;
                    let q = [a[0], u, b[0], v]; // Y0 U Y1 V
                    let mut out = [0u8; 4];
                    for (i, &o) in order.iter().enumerate() {
                        out[o] = q[i];
                    }
                    r.extend(out);
                }
                r
            })
            .collect();
        put(
            &fourcc.to_lowercase(),
            fourcc,
            stride,
            padded(rows, stride),
            none.clone(),
        );
    }
    {
        let stride = stride_for(W);
        let mut rows: Vec<Vec<u8>> = (0..H)
            .map(|y| (0..W).map(|x| yuv(px(x, y))[0]).collect())
            .collect();
        for y in (0..H).step_by(2) {
            let mut r = Vec::new();
            for x in (0..W).step_by(2) {
                let s = [px(x, y), px(x + 1, y), px(x, y + 1), px(x + 1, y + 1)].map(yuv);
                let avg =
                    |c: usize| ((s.iter().map(|p| u32::from(p[c])).sum::<u32>() + 2) / 4) as u8;
                r.extend([avg(1), avg(2)]);
            }
            rows.push(r);
        }
        put("nv12", "NV12", stride, padded(rows, stride), none.clone());
    }
    {
        let stride = stride_for(W);
        let rows = (0..H)
            .map(|y| (0..W).map(|x| yuv(px(x, y))[0]).collect())
            .collect();
        put("grey", "GREY", stride, padded(rows, stride), none.clone());
    }
    {
        let stride = stride_for(W * 2);
        let rows = (0..H)
            .map(|y| {
                (0..W)
                    .flat_map(|x| {
                        let p = px(x, y);
                        (u16::from(p[0]) << 8 | u16::from(p[1])).to_le_bytes()
                    })
                    .collect()
            })
            .collect();
        put("y16", "Y16 ", stride, padded(rows, stride), none.clone());
    }
    for (fourcc, bgr) in [("RGB3", false), ("BGR3", true)] {
        let stride = stride_for(W * 3);
        let rows = (0..H)
            .map(|y| {
                (0..W)
                    .flat_map(|x| {
                        let p = px(x, y);
                        if bgr {
                            [p[2], p[1], p[0]]
                        } else {
                            p
                        }
                    })
                    .collect()
            })
            .collect();
        put(
            &fourcc.to_lowercase(),
            fourcc,
            stride,
            padded(rows, stride),
            none.clone(),
        );
    }
    for (fourcc, pattern) in [
        ("RGGB", [[0usize, 1], [1, 2]]),
        ("BA81", [[2, 1], [1, 0]]),
        ("GRBG", [[1, 0], [2, 1]]),
        ("GBRG", [[1, 2], [0, 1]]),
    ] {
        let stride = stride_for(W);
        let rows = (0..H)
            .map(|y| {
                (0..W)
                    .map(|x| px(x, y)[pattern[(y & 1) as usize][(x & 1) as usize]])
                    .collect()
            })
            .collect();
        put(
            &format!("bayer_{}", fourcc.to_lowercase()),
            fourcc,
            stride,
            padded(rows, stride),
            none.clone(),
        );
    }
    {
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85)
            .encode_image(&crop)
            .unwrap();
        let len = jpeg.len();
        // Drivers hand over the buffer's bytesused, which can run past the JPEG's end.
        jpeg.extend(std::iter::repeat_n(0u8, 37));
        put(
            "mjpg",
            "MJPG",
            0,
            jpeg,
            serde_json::json!({"jpeg_len": len}),
        );
    }
    let manifest = serde_json::json!({
        "source": "testdata/photos/astronaut.png, crop x 180..242, y 60..100",
        "filler": FILLER,
        "buffers": entries,
    });
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_string_pretty(&manifest).unwrap(),
    )
    .unwrap();
}

fn frame_bytes(d: FrameData) -> Vec<u8> {
    match d {
        FrameData::Rgb(i) => i.into_raw(),
        FrameData::Gray8(i) => i.into_raw(),
        FrameData::Gray16(i) => i.into_raw().iter().flat_map(|v| v.to_le_bytes()).collect(),
        other => panic!("unexpected frame data {other:?}"),
    }
}

#[test]
fn every_format_with_padded_rows_matches_the_reference() {
    if std::env::var_os("PIXFMT_REGENERATE").is_some() {
        regenerate();
    }
    let readers = std::env::var("SITE_VISION_PY_READERS").unwrap_or_else(|_| {
        panic!("SITE_VISION_PY_READERS is not set: run `eval \"$(scripts/setup)\"` (numpy for the reference)")
    });
    let dir = fixtures();
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("manifest.json"))
            .expect("fixtures: PIXFMT_REGENERATE=1 writes them"),
    )
    .unwrap();
    let out = std::env::temp_dir().join(format!("edge-pixfmt-{}", std::process::id()));
    std::fs::create_dir_all(&out).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pixfmt_reference.py");
    let run = Command::new("python3")
        .arg(&script)
        .arg(&dir)
        .arg(&out)
        .env("PYTHONPATH", &readers)
        .output()
        .expect("python3 must be installed for the reference");
    assert!(
        run.status.success(),
        "{} failed: {}",
        script.display(),
        String::from_utf8_lossy(&run.stderr)
    );
    let mut seen = Vec::new();
    for e in manifest["buffers"].as_array().unwrap() {
        let name = e["name"].as_str().unwrap();
        let fourcc_s = e["fourcc"].as_str().unwrap();
        let fourcc: [u8; 4] = fourcc_s.as_bytes().try_into().unwrap();
        let stride = e["bytesperline"].as_u64().unwrap() as u32;
        let bytes = std::fs::read(dir.join(e["file"].as_str().unwrap())).unwrap();
        let fmt = BufferFormat {
            fourcc,
            width: W,
            height: H,
            bytesperline: stride,
        };
        let ours = frame_bytes(
            decode_buffer(&bytes, &fmt, CameraKind::Rgb).unwrap_or_else(|e| panic!("{name}: {e}")),
        );
        let (reference, tolerance) = if matches!(&fourcc, b"MJPG") {
            let len = e["jpeg_len"].as_u64().unwrap() as usize;
            let img = image::load_from_memory_with_format(&bytes[..len], image::ImageFormat::Jpeg)
                .unwrap()
                .to_rgb8();
            (img.into_raw(), 0)
        } else {
            let tolerance = if matches!(&fourcc, b"YUYV" | b"UYVY" | b"NV12") {
                1
            } else {
                0
            };
            (
                std::fs::read(out.join(format!("{name}.ref"))).unwrap(),
                tolerance,
            )
        };
        assert_eq!(ours.len(), reference.len(), "{name}: size");
        let (mut worst, mut off) = (0i32, 0usize);
        for (a, b) in ours.iter().zip(&reference) {
            let d = (i32::from(*a) - i32::from(*b)).abs();
            worst = worst.max(d);
            off += usize::from(d > 0);
        }
        eprintln!(
            "{fourcc_s}: stride {stride}, largest difference {worst}, {off} of {} values differ",
            ours.len()
        );
        assert!(
            worst <= tolerance,
            "{name}: difference {worst} > {tolerance}"
        );
        // Not every value is the filler or zero: the image is really there.
        assert!(
            ours.iter().filter(|&&v| v != FILLER && v != 0).count() > ours.len() / 2,
            "{name}: empty image"
        );
        seen.push(fourcc_s.to_string());
    }
    for f in [
        "YUYV", "UYVY", "NV12", "GREY", "Y16 ", "RGB3", "BGR3", "MJPG", "RGGB", "BA81", "GRBG",
        "GBRG",
    ] {
        assert!(seen.iter().any(|s| s == f), "no fixture for {f}");
    }
    let _ = std::fs::remove_dir_all(&out);
}
