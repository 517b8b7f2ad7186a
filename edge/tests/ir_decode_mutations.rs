//! The IR file decoders on damaged real files (stable-toolchain companion of the libFuzzer
//! target `fuzz/fuzz_targets/ir_decode.rs`): truncations and byte flips of the vendored FLIR
//! JPEGs (big-endian FFF with PNG raw; little-endian FFF with raw words) and of the DJI R-JPEG
//! segments never panic, and whatever decodes to °C has the image's size and at most the
//! allowed share of non-finite (dead) pixels.

use std::path::Path;

use edge::thermal::{decode_ir_bytes, is_dji_rjpeg, IrField, Y16Semantics};
use proptest::prelude::*;

fn file(rel: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    std::fs::read(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

fn check(bytes: &[u8]) {
    let _ = is_dji_rjpeg(bytes);
    if let Ok(field) = decode_ir_bytes(bytes, Some(&Y16Semantics::CentiKelvin)) {
        let (w, h) = field.dimensions();
        assert_eq!(field.values().len(), w as usize * h as usize);
        if let IrField::Celsius(t) = &field {
            // Dead pixels may be non-finite, up to the share a frame is allowed.
            let bad = t.celsius.iter().filter(|c| !c.is_finite()).count();
            assert!(
                bad as f64 <= edge::thermal::MAX_NON_FINITE_SHARE * t.celsius.len() as f64,
                "{bad} non-finite of {}",
                t.celsius.len()
            );
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn damaged_ir_files_never_panic(
        which in 0usize..3,
        cut in 0.0f64..1.0,
        flips in proptest::collection::vec((0.0f64..1.0, any::<u8>()), 0..8),
    ) {
        let mut bytes = file([
            "../testdata/thermal/thermal_flir_ax8.jpg",
            "../testdata/thermal/thermal_dji_xtr.jpg",
            "tests/data/dji_h20t_r_segments.jpg",
        ][which]);
        // Flips land in the metadata (first 64 KiB) where the parsers work.
        let head = bytes.len().min(65536);
        for (at, value) in flips {
            let i = ((at * head as f64) as usize).min(head - 1);
            bytes[i] ^= value;
        }
        let keep = ((cut * bytes.len() as f64) as usize).max(1);
        bytes.truncate(keep);
        check(&bytes);
    }
}
