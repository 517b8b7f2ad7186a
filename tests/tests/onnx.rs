//! The real detector in the loop: one box runs YOLOX-nano through ONNX Runtime on rendered
//! frames and streams to the host. Needs ONNX Runtime: `eval "$(scripts/setup)"`.

mod common;

#[test]
fn onnx_box_runs_the_real_model_end_to_end() {
    let lib = std::env::var("ORT_DYLIB_PATH").unwrap_or_default();
    assert!(
        !lib.is_empty() && std::path::Path::new(&lib).exists(),
        "ORT_DYLIB_PATH is not set to an existing ONNX Runtime library; run `eval \"$(scripts/setup)\"` first"
    );
    let scenario = common::load("onnx");
    let r = common::run(&scenario);
    let b = &r.boxes[0];
    assert!(
        r.frames_processed >= 8,
        "only {} frames went through the ONNX pipeline",
        r.frames_processed
    );
    assert_eq!(
        b.reports_made, b.reports_acked,
        "reports lost on the ONNX box"
    );
    assert_eq!(r.reports_lost, 0);
}
