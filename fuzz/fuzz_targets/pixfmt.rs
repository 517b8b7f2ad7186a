//! Fuzz target: a V4L2 capture buffer (untrusted: a driver or a camera's firmware fills it)
//! through `edge::sources::pixfmt::decode_buffer`. The first 7 bytes pick the FourCC, size
//! and stride; the rest is the buffer. Invariants: no panic, and an accepted buffer gives a
//! frame of exactly the negotiated size.

#![no_main]

use edge::frame::FrameData;
use edge::sources::pixfmt::{decode_buffer, BufferFormat, FOURCCS};
use libfuzzer_sys::fuzz_target;
use protocol::CameraKind;

fuzz_target!(|data: &[u8]| {
    let Some((head, bytes)) = data.split_at_checked(7) else { return };
    let fourcc = *FOURCCS[usize::from(head[0]) % FOURCCS.len()];
    let width = u32::from(u16::from_le_bytes([head[1], head[2]]) % 512);
    let height = u32::from(u16::from_le_bytes([head[3], head[4]]) % 512);
    let bytesperline = u32::from(u16::from_le_bytes([head[5], head[6]]));
    let camera = if head[0] & 0x80 == 0 { CameraKind::Rgb } else { CameraKind::Ir };
    let fmt = BufferFormat { fourcc, width, height, bytesperline };
    if let Ok(frame) = decode_buffer(bytes, &fmt, camera) {
        let size = match &frame {
            FrameData::Rgb(i) => i.dimensions(),
            FrameData::Gray8(i) => i.dimensions(),
            FrameData::Gray16(i) => i.dimensions(),
            _ => (width, height),
        };
        assert_eq!(size, (width, height));
    }
});
