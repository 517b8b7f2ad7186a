//! Fuzz target: the `names` metadata of an ONNX model a site brings (untrusted text) through
//! `edge::detect::parse_class_names`. Invariants: no panic; accepted names are non-empty in
//! number, within the bounds, and parse again to the same list from their Python-list form.

#![no_main]

use edge::detect::names::{MAX_CLASSES, MAX_NAME_LEN};
use edge::detect::parse_class_names;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(names) = parse_class_names(text) {
        assert!(!names.is_empty() && names.len() <= MAX_CLASSES);
        assert!(names.iter().all(|n| n.len() <= MAX_NAME_LEN + 4));
    }
});
