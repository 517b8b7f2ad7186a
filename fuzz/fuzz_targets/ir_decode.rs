//! Fuzz target: IR image files as the edge reads them (`edge::thermal::decode_ir_bytes`):
//! FLIR JPEG segments, the FFF container in either byte order, PNG/TIFF/raw-word raw images,
//! DJI R-JPEG recognition, 16-bit images through a Y16 semantics. Invariants: no panic, and a
//! °C result is the image's size with no NaN (`check_celsius` refuses those).

#![no_main]

use edge::thermal::{decode_ir_bytes, is_dji_rjpeg, IrField, Y16Semantics};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = is_dji_rjpeg(data);
    if let Ok(field) = decode_ir_bytes(data, Some(&Y16Semantics::CentiKelvin)) {
        let (w, h) = field.dimensions();
        assert_eq!(field.values().len(), w as usize * h as usize);
        if let IrField::Celsius(t) = &field {
            assert!(t.celsius.iter().all(|c| !c.is_nan()));
        }
    }
});
