//! V4L2 capture buffers → frames: the pixel formats a camera box meets (YUYV, UYVY, NV12,
//! GREY, Y16, RGB3, BGR3, MJPEG and 8-bit Bayer in all four orders, the usual output of CSI
//! sensors), each read with the driver's row stride (`bytesperline`, which pads rows past
//! `width × bytes per pixel` on many drivers) and bounds-checked: a buffer is untrusted input
//! (fuzz target `fuzz/fuzz_targets/pixfmt.rs`).
//!
//! Kept apart from the `v4l` feature so it is built and tested on every machine, on captured
//! buffers (`edge/tests/pixfmt.rs` compares every format with an independent reference).
//!
//! Colour: YUV is BT.601 limited range (what UVC and most CSI bridges send), integer
//! fixed-point as in the Microsoft/ITU formulation. Bayer is bilinear demosaicing with
//! reflect-101 borders (the sample mirrored about the edge, keeping the colour pattern).

use protocol::CameraKind;

use crate::frame::{FrameData, Gray16Image};

/// The layout the driver negotiated for one buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BufferFormat {
    /// FourCC, e.g. `*b"YUYV"`.
    pub fourcc: [u8; 4],
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes from one row to the next (plane 0; NV12's chroma plane uses the same stride);
    /// 0 means packed rows (drivers report 0 for compressed formats).
    pub bytesperline: u32,
}

/// Why a buffer could not be turned into a frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PixfmtError {
    /// The FourCC is not one this module converts.
    #[error("unsupported pixel format {fourcc:?}")]
    Unsupported { fourcc: String },
    /// The buffer holds fewer bytes than the format, size and stride need.
    #[error("{fourcc} {width}x{height} (stride {stride}): {got} bytes, need {need}")]
    Short {
        fourcc: String,
        width: u32,
        height: u32,
        stride: usize,
        got: usize,
        need: usize,
    },
    /// The stride is shorter than one row of pixels.
    #[error("{fourcc}: bytesperline {stride} is less than the {row} bytes of a {width}-pixel row")]
    Stride {
        fourcc: String,
        width: u32,
        stride: usize,
        row: usize,
    },
    /// The format needs even sizes (4:2:x chroma) or at least 2×2 (Bayer).
    #[error("{fourcc}: {width}x{height} is not a size this format can have ({why})")]
    Size {
        fourcc: String,
        width: u32,
        height: u32,
        why: &'static str,
    },
    /// The size is zero or too large.
    #[error("frame size {width}x{height} out of range")]
    Empty { width: u32, height: u32 },
    /// The JPEG did not decode.
    #[error("MJPEG: {message}")]
    Jpeg { message: String },
    /// The JPEG decoded to another size than the negotiated one.
    #[error("MJPEG frame is {got_w}x{got_h}, the stream was negotiated at {width}x{height}")]
    JpegSize {
        width: u32,
        height: u32,
        got_w: u32,
        got_h: u32,
    },
}

/// Largest side accepted, pixels (as the site settings).
pub const MAX_SIDE: u32 = 16_384;

/// The FourCCs [`decode_buffer`] converts.
pub const FOURCCS: [&[u8; 4]; 13] = [
    b"MJPG", b"JPEG", b"YUYV", b"UYVY", b"NV12", b"GREY", b"Y16 ", b"RGB3", b"BGR3", b"RGGB",
    b"BA81", b"GRBG", b"GBRG",
];

fn name(fourcc: &[u8; 4]) -> String {
    String::from_utf8_lossy(fourcc).into_owned()
}

/// Bytes per pixel of the packed (non-planar, uncompressed) formats.
fn packed_bpp(fourcc: &[u8; 4]) -> Option<usize> {
    match fourcc {
        b"YUYV" | b"UYVY" | b"Y16 " => Some(2),
        b"GREY" | b"RGGB" | b"BA81" | b"GRBG" | b"GBRG" | b"NV12" => Some(1),
        b"RGB3" | b"BGR3" => Some(3),
        _ => None,
    }
}

/// Converts one buffer (`bytes`: the `bytesused` part) into frame data: RGB for colour
/// formats, 8-bit grey for GREY (and MJPEG on the IR camera), 16-bit grey for Y16.
pub fn decode_buffer(
    bytes: &[u8],
    fmt: &BufferFormat,
    camera: CameraKind,
) -> Result<FrameData, PixfmtError> {
    let (w, h) = (fmt.width, fmt.height);
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(PixfmtError::Empty {
            width: w,
            height: h,
        });
    }
    let fourcc = &fmt.fourcc;
    if matches!(fourcc, b"MJPG" | b"JPEG") {
        return decode_jpeg(bytes, w, h, camera);
    }
    let bpp = packed_bpp(fourcc).ok_or_else(|| PixfmtError::Unsupported {
        fourcc: name(fourcc),
    })?;
    let row = w as usize * bpp;
    let stride = if fmt.bytesperline == 0 {
        row
    } else {
        fmt.bytesperline as usize
    };
    if stride < row {
        return Err(PixfmtError::Stride {
            fourcc: name(fourcc),
            width: w,
            stride,
            row,
        });
    }
    let size_err = |why| PixfmtError::Size {
        fourcc: name(fourcc),
        width: w,
        height: h,
        why,
    };
    // Rows needed: NV12 has h/2 chroma rows after the h luma rows. The last row needs no
    // padding after it.
    let rows = match fourcc {
        b"NV12" => {
            if w % 2 != 0 || h % 2 != 0 {
                return Err(size_err("4:2:0 needs even width and height"));
            }
            h as usize + h as usize / 2
        }
        b"YUYV" | b"UYVY" => {
            if w % 2 != 0 {
                return Err(size_err("4:2:2 needs an even width"));
            }
            h as usize
        }
        b"RGGB" | b"BA81" | b"GRBG" | b"GBRG" => {
            if w < 2 || h < 2 {
                return Err(size_err("Bayer needs at least 2x2"));
            }
            h as usize
        }
        _ => h as usize,
    };
    let need = stride * (rows - 1) + row;
    if bytes.len() < need {
        return Err(PixfmtError::Short {
            fourcc: name(fourcc),
            width: w,
            height: h,
            stride,
            got: bytes.len(),
            need,
        });
    }
    let rows_of = |start_row: usize, n: usize| {
        (0..n).map(move |r| {
            let o = (start_row + r) * stride;
            &bytes[o..o + row]
        })
    };
    let (wu, hu) = (w as usize, h as usize);
    let rgb = |out: Vec<u8>| {
        image::RgbImage::from_raw(w, h, out)
            .map(FrameData::Rgb)
            .ok_or_else(|| size_err("internal size"))
    };
    match fourcc {
        b"GREY" => {
            let mut out = Vec::with_capacity(wu * hu);
            rows_of(0, hu).for_each(|r| out.extend_from_slice(r));
            image::GrayImage::from_raw(w, h, out)
                .map(FrameData::Gray8)
                .ok_or_else(|| size_err("internal size"))
        }
        b"Y16 " => {
            let mut out = Vec::with_capacity(wu * hu);
            for r in rows_of(0, hu) {
                out.extend(r.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])));
            }
            Gray16Image::from_raw(w, h, out)
                .map(FrameData::Gray16)
                .ok_or_else(|| size_err("internal size"))
        }
        b"RGB3" => {
            let mut out = Vec::with_capacity(wu * hu * 3);
            rows_of(0, hu).for_each(|r| out.extend_from_slice(r));
            rgb(out)
        }
        b"BGR3" => {
            let mut out = Vec::with_capacity(wu * hu * 3);
            for r in rows_of(0, hu) {
                for p in r.chunks_exact(3) {
                    out.extend_from_slice(&[p[2], p[1], p[0]]);
                }
            }
            rgb(out)
        }
        b"YUYV" | b"UYVY" => {
            // Byte positions of Y0, U, Y1, V in each 4-byte pair of pixels.
            let [y0, u, y1, v] = if fourcc == b"YUYV" {
                [0, 1, 2, 3]
            } else {
                [1, 0, 3, 2]
            };
            let mut out = Vec::with_capacity(wu * hu * 3);
            for r in rows_of(0, hu) {
                for q in r.chunks_exact(4) {
                    out.extend_from_slice(&rgb_from_yuv(q[y0], q[u], q[v]));
                    out.extend_from_slice(&rgb_from_yuv(q[y1], q[u], q[v]));
                }
            }
            rgb(out)
        }
        b"NV12" => {
            let mut out = Vec::with_capacity(wu * hu * 3);
            for (y, luma) in rows_of(0, hu).enumerate() {
                let chroma = &bytes[(hu + y / 2) * stride..(hu + y / 2) * stride + row];
                for (x, &l) in luma.iter().enumerate() {
                    let c = x & !1;
                    out.extend_from_slice(&rgb_from_yuv(l, chroma[c], chroma[c + 1]));
                }
            }
            rgb(out)
        }
        b"RGGB" | b"BA81" | b"GRBG" | b"GBRG" => {
            let raw: Vec<&[u8]> = rows_of(0, hu).collect();
            rgb(demosaic_bilinear(&raw, wu, bayer_pattern(fourcc)))
        }
        other => Err(PixfmtError::Unsupported {
            fourcc: name(other),
        }),
    }
}

/// One BT.601 limited-range YUV sample → RGB (fixed point, ×256).
pub fn rgb_from_yuv(y: u8, u: u8, v: u8) -> [u8; 3] {
    let c = (i32::from(y) - 16) * 298;
    let d = i32::from(u) - 128;
    let e = i32::from(v) - 128;
    let clamp = |x: i32| ((x + 128) >> 8).clamp(0, 255) as u8;
    [
        clamp(c + 409 * e),
        clamp(c - 100 * d - 208 * e),
        clamp(c + 516 * d),
    ]
}

/// Channel (0 R, 1 G, 2 B) at `[row parity][column parity]` of a Bayer FourCC.
fn bayer_pattern(fourcc: &[u8; 4]) -> [[usize; 2]; 2] {
    match fourcc {
        b"RGGB" => [[0, 1], [1, 2]],
        b"BA81" => [[2, 1], [1, 0]], // BGGR
        b"GRBG" => [[1, 0], [2, 1]],
        _ => [[1, 2], [0, 1]], // GBRG
    }
}

/// Reflect-101 index: −1 → 1, n → n − 2 (n ≥ 2), which keeps the Bayer parity.
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    let r = if i < 0 {
        -i
    } else if i >= n {
        2 * n - 2 - i
    } else {
        i
    };
    r as usize
}

/// Bilinear demosaic of 8-bit Bayer rows: at a red or blue sample, green is the mean of the
/// 4 edge neighbours and the other colour the mean of the 4 corners; at a green sample, the
/// colour of its row neighbours is their mean, that of its column neighbours theirs. Means
/// round half up.
fn demosaic_bilinear(raw: &[&[u8]], w: usize, pattern: [[usize; 2]; 2]) -> Vec<u8> {
    let h = raw.len();
    let at = |x: isize, y: isize| u32::from(raw[reflect(y, h)][reflect(x, w)]);
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let (xi, yi) = (x as isize, y as isize);
            let c = pattern[y & 1][x & 1];
            let px = &mut out[(y * w + x) * 3..(y * w + x) * 3 + 3];
            px[c] = raw[y][x];
            if c == 1 {
                let hc = pattern[y & 1][(x + 1) & 1];
                let vc = pattern[(y + 1) & 1][x & 1];
                px[hc] = (at(xi - 1, yi) + at(xi + 1, yi)).div_ceil(2) as u8;
                px[vc] = (at(xi, yi - 1) + at(xi, yi + 1)).div_ceil(2) as u8;
            } else {
                let edge = at(xi - 1, yi) + at(xi + 1, yi) + at(xi, yi - 1) + at(xi, yi + 1);
                let corner = at(xi - 1, yi - 1)
                    + at(xi + 1, yi - 1)
                    + at(xi - 1, yi + 1)
                    + at(xi + 1, yi + 1);
                px[1] = ((edge + 2) / 4) as u8;
                px[2 - c] = ((corner + 2) / 4) as u8;
            }
        }
    }
    out
}

/// Whether a JPEG stream carries Huffman tables (a DHT segment before its first scan) and the
/// `AVI1` APP0 tag by which decoders know an MJPEG frame. Walks the marker segments only.
fn jpeg_tables(bytes: &[u8]) -> (bool, bool) {
    let (mut dht, mut avi1) = (false, false);
    let mut i = 2; // after SOI
    while i + 4 <= bytes.len() && bytes[i] == 0xff {
        let marker = bytes[i + 1];
        if marker == 0xda || marker == 0xd9 {
            break; // start of scan / end of image
        }
        let len = usize::from(u16::from_be_bytes([bytes[i + 2], bytes[i + 3]]));
        if marker == 0xc4 {
            dht = true;
        }
        if marker == 0xe0 && bytes.get(i + 4..i + 9) == Some(b"AVI1\0") {
            avi1 = true;
        }
        if len < 2 {
            break;
        }
        i += 2 + len;
    }
    (dht, avi1)
}

/// MJPEG: decoded with the `image` crate, and refused when its size is not the negotiated
/// one. Many UVC cameras leave the Huffman tables out of each frame (MJPEG's fixed tables,
/// JPEG Annex K); the decoder fills them in for frames tagged `AVI1`, so an untagged frame
/// without tables gets the tag (an APP0 segment after SOI) before decoding.
fn decode_jpeg(bytes: &[u8], w: u32, h: u32, camera: CameraKind) -> Result<FrameData, PixfmtError> {
    let tagged;
    let bytes = match jpeg_tables(bytes) {
        (false, false) if bytes.starts_with(&[0xff, 0xd8]) => {
            let mut b = Vec::with_capacity(bytes.len() + 9);
            b.extend_from_slice(&[0xff, 0xd8, 0xff, 0xe0, 0x00, 0x07]);
            b.extend_from_slice(b"AVI1\0");
            b.extend_from_slice(&bytes[2..]);
            tagged = b;
            &tagged[..]
        }
        _ => bytes,
    };
    let img =
        image::load_from_memory_with_format(bytes, image::ImageFormat::Jpeg).map_err(|e| {
            PixfmtError::Jpeg {
                message: e.to_string(),
            }
        })?;
    if (img.width(), img.height()) != (w, h) {
        return Err(PixfmtError::JpegSize {
            width: w,
            height: h,
            got_w: img.width(),
            got_h: img.height(),
        });
    }
    Ok(match camera {
        CameraKind::Rgb => FrameData::Rgb(img.into_rgb8()),
        CameraKind::Ir => FrameData::Gray8(img.into_luma8()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn fmt(fourcc: &[u8; 4], width: u32, height: u32, bytesperline: u32) -> BufferFormat {
        BufferFormat {
            fourcc: *fourcc,
            width,
            height,
            bytesperline,
        }
    }

    #[test]
    fn yuyv_uyvy_grey_y16_with_padding() {
        // Y=235 (white), U=V=128 → white; Y=16 → black. Stride 6: 2 bytes of padding (0xEE).
        let yuyv = [235, 128, 16, 128, 0xee, 0xee, 16, 128, 235, 128];
        let FrameData::Rgb(rgb) =
            decode_buffer(&yuyv, &fmt(b"YUYV", 2, 2, 6), CameraKind::Rgb).unwrap()
        else {
            panic!()
        };
        assert_eq!(rgb.get_pixel(0, 0).0, [255, 255, 255]);
        assert_eq!(rgb.get_pixel(1, 0).0, [0, 0, 0]);
        assert_eq!(rgb.get_pixel(0, 1).0, [0, 0, 0]);
        let uyvy = [128, 235, 128, 16];
        let FrameData::Rgb(rgb) =
            decode_buffer(&uyvy, &fmt(b"UYVY", 2, 1, 0), CameraKind::Rgb).unwrap()
        else {
            panic!()
        };
        assert_eq!(rgb.get_pixel(0, 0).0, [255, 255, 255]);
        let FrameData::Gray16(g) = decode_buffer(
            &[0x34, 0x12, 0xff, 0x00, 9, 9, 1, 0, 2, 0],
            &fmt(b"Y16 ", 2, 2, 6),
            CameraKind::Ir,
        )
        .unwrap() else {
            panic!()
        };
        assert_eq!(g.as_raw(), &vec![0x1234, 0x00ff, 1, 2]);
        let FrameData::Gray8(g) =
            decode_buffer(&[1, 2, 0, 3, 4], &fmt(b"GREY", 2, 2, 3), CameraKind::Ir).unwrap()
        else {
            panic!()
        };
        assert_eq!(g.as_raw(), &vec![1, 2, 3, 4]);
    }

    #[test]
    fn refuses_short_buffers_strides_and_odd_sizes() {
        assert!(matches!(
            decode_buffer(&[1, 2, 3], &fmt(b"Y16 ", 2, 1, 0), CameraKind::Ir),
            Err(PixfmtError::Short { need: 4, .. })
        ));
        assert!(matches!(
            decode_buffer(&[0; 64], &fmt(b"YUYV", 4, 2, 6), CameraKind::Rgb),
            Err(PixfmtError::Stride { row: 8, .. })
        ));
        assert!(matches!(
            decode_buffer(&[0; 64], &fmt(b"NV12", 3, 2, 0), CameraKind::Rgb),
            Err(PixfmtError::Size { .. })
        ));
        assert!(matches!(
            decode_buffer(&[0; 64], &fmt(b"RGGB", 1, 4, 0), CameraKind::Rgb),
            Err(PixfmtError::Size { .. })
        ));
        assert!(matches!(
            decode_buffer(&[0; 64], &fmt(b"H264", 4, 4, 0), CameraKind::Rgb),
            Err(PixfmtError::Unsupported { .. })
        ));
        assert!(matches!(
            decode_buffer(&[0; 64], &fmt(b"GREY", 0, 4, 0), CameraKind::Rgb),
            Err(PixfmtError::Empty { .. })
        ));
        // NV12 needs the chroma rows too: 4x2 at stride 4 is 8 luma + 4 chroma bytes.
        assert!(decode_buffer(&[0; 11], &fmt(b"NV12", 4, 2, 0), CameraKind::Rgb).is_err());
        assert!(decode_buffer(&[0; 12], &fmt(b"NV12", 4, 2, 0), CameraKind::Rgb).is_ok());
    }

    #[test]
    fn jpeg_of_another_size_is_refused() {
        let img = image::RgbImage::from_pixel(16, 8, image::Rgb([10, 200, 30]));
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&img)
            .unwrap();
        assert!(decode_buffer(&jpeg, &fmt(b"MJPG", 16, 8, 0), CameraKind::Rgb).is_ok());
        assert!(matches!(
            decode_buffer(&jpeg, &fmt(b"MJPG", 1920, 1080, 0), CameraKind::Rgb),
            Err(PixfmtError::JpegSize { got_w: 16, .. })
        ));
    }

    #[test]
    fn mjpeg_without_huffman_tables_decodes_as_with_them() {
        // A UVC-style frame: the encoder's standard (Annex K) tables stripped out.
        let img = image::RgbImage::from_fn(32, 16, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 16) as u8, ((x + y) * 5) as u8])
        });
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&img)
            .unwrap();
        let mut stripped = jpeg[..2].to_vec();
        let mut i = 2;
        loop {
            let marker = jpeg[i + 1];
            if marker == 0xda {
                stripped.extend_from_slice(&jpeg[i..]);
                break;
            }
            let len = usize::from(u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]));
            if marker != 0xc4 {
                stripped.extend_from_slice(&jpeg[i..i + 2 + len]);
            }
            i += 2 + len;
        }
        assert_eq!(jpeg_tables(&jpeg), (true, false));
        assert_eq!(jpeg_tables(&stripped), (false, false));
        // The decoder alone cannot read it; with the tag it gives the original's pixels.
        assert!(image::load_from_memory_with_format(&stripped, image::ImageFormat::Jpeg).is_err());
        let want = image::load_from_memory(&jpeg).unwrap().to_rgb8();
        let FrameData::Rgb(got) =
            decode_buffer(&stripped, &fmt(b"MJPG", 32, 16, 0), CameraKind::Rgb).unwrap()
        else {
            panic!()
        };
        assert_eq!(got, want);
    }

    #[test]
    fn bayer_flat_colour_stays_flat() {
        // A uniform scene (R 200, G 100, B 50) sampled through each pattern demosaics back to
        // itself everywhere, borders included.
        for fourcc in [b"RGGB", b"BA81", b"GRBG", b"GBRG"] {
            let p = bayer_pattern(fourcc);
            let (w, h) = (6usize, 4usize);
            let raw: Vec<u8> = (0..h)
                .flat_map(|y| (0..w).map(move |x| [200u8, 100, 50][p[y & 1][x & 1]]))
                .collect();
            let FrameData::Rgb(rgb) =
                decode_buffer(&raw, &fmt(fourcc, w as u32, h as u32, 0), CameraKind::Rgb).unwrap()
            else {
                panic!()
            };
            assert!(
                rgb.pixels().all(|p| p.0 == [200, 100, 50]),
                "{}",
                name(fourcc)
            );
        }
    }

    proptest! {
        #[test]
        fn never_panics_on_any_buffer(
            bytes in proptest::collection::vec(any::<u8>(), 0..256),
            i in 0usize..FOURCCS.len(),
            w in 0u32..12,
            h in 0u32..12,
            stride in 0u32..40,
        ) {
            let _ = decode_buffer(&bytes, &fmt(FOURCCS[i], w, h, stride), CameraKind::Rgb);
        }

        #[test]
        fn padding_bytes_never_reach_the_image(
            seed in any::<u64>(),
            i in 0usize..FOURCCS.len(),
            half_w in 1u32..6,
            half_h in 1u32..5,
            pad in 1u32..9,
        ) {
            let fourcc = FOURCCS[i];
            prop_assume!(!matches!(fourcc, b"MJPG" | b"JPEG"));
            let (w, h) = (half_w * 2, half_h * 2);
            let bpp = packed_bpp(fourcc).unwrap() as u32;
            let stride = w * bpp + pad;
            let rows = if fourcc == b"NV12" { h + h / 2 } else { h };
            let mut rng = seed;
            let mut data: Vec<u8> = (0..stride * rows)
                .map(|_| {
                    rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (rng >> 56) as u8
                })
                .collect();
            let bytes_of = |d: FrameData| match d {
                FrameData::Rgb(i) => i.into_raw(),
                FrameData::Gray8(i) => i.into_raw(),
                FrameData::Gray16(i) => i.into_raw().iter().flat_map(|v| v.to_le_bytes()).collect(),
                other => panic!("unexpected frame data {other:?}"),
            };
            let a = bytes_of(decode_buffer(&data, &fmt(fourcc, w, h, stride), CameraKind::Rgb).unwrap());
            for r in 0..rows {
                for b in (w * bpp)..stride {
                    data[(r * stride + b) as usize] ^= 0xff;
                }
            }
            let b = bytes_of(decode_buffer(&data, &fmt(fourcc, w, h, stride), CameraKind::Rgb).unwrap());
            prop_assert!(a == b, "{}: padding changed the image", name(fourcc));
        }
    }
}
