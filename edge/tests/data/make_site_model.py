"""Writes tiny YOLOv8-shaped ONNX models with Ultralytics-style `names` metadata, for the
edge's tests of "a model a site brings" (edge/tests/site_model.rs).

Usage: python3 make_site_model.py OUT_DIR

Needs PyPI `onnx` (scripts/setup installs it into .cache/py-readers). Writes:
  site_yolov8.onnx            input `images` [1,3,64,64], output `output0` [1, 4+4, 16]:
                              names {0: 'hardhat_worker', 1: 'excavator', 2: 'car', 3: 'truck'}
  site_yolov8_bad_count.onnx  the same graph, but `names` lists 3 classes for 4 scored
  site_yolov8.json            the candidates written into the graph (input pixels, scores)

The output is the candidate table below plus 0 x mean(images) (so the output depends on the
input in the graph, as a real detector's does); the test checks what our decoder, class map
and NMS make of it, against the numbers in the JSON, not against our own code.
"""
import json
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper

NAMES = {0: "hardhat_worker", 1: "excavator", 2: "car", 3: "truck"}
# cx, cy, w, h (input pixels of the 64x64 input), class, score. One vehicle is seen as both
# car (0.8) and truck (0.7), IoU ~0.9; a second excavator box overlaps the first (NMS).
CANDIDATES = [
    (16.0, 20.0, 8.0, 16.0, 0, 0.90),
    (44.0, 40.0, 20.0, 16.0, 1, 0.85),
    (44.5, 40.5, 20.0, 16.0, 1, 0.60),
    (40.0, 14.0, 16.0, 10.0, 2, 0.80),
    (40.5, 14.5, 16.0, 10.0, 3, 0.70),
    (8.0, 50.0, 6.0, 6.0, 2, 0.05),
    (30.0, 30.0, 4.0, 4.0, 0, 0.10),
    (50.0, 56.0, 8.0, 8.0, 3, 0.02),
] + [(32.0, 32.0, 2.0, 2.0, 0, 0.0)] * 8  # 16 candidates: more than the 8 class rows



def table():
    nc = len(NAMES)
    out = np.zeros((1, 4 + nc, len(CANDIDATES)), dtype=np.float32)
    for i, (cx, cy, w, h, c, s) in enumerate(CANDIDATES):
        out[0, 0:4, i] = (cx, cy, w, h)
        out[0, 4 + c, i] = s
        # A weaker second class, as real heads score every class.
        out[0, 4 + (c + 1) % nc, i] = s * 0.1
    return out


def model(names_text):
    t = table()
    const = helper.make_node(
        "Constant", [], ["table"],
        value=helper.make_tensor("table_v", TensorProto.FLOAT, t.shape, t.flatten().tolist()),
    )
    zero = helper.make_node(
        "Constant", [], ["zero"], value=helper.make_tensor("zero_v", TensorProto.FLOAT, [], [0.0])
    )
    # All axes, keepdims=0: a scalar, so the sum keeps the table's [1, 4+nc, N] shape.
    mean = helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0)
    mul = helper.make_node("Mul", ["m", "zero"], ["z"])
    add = helper.make_node("Add", ["table", "z"], ["output0"])
    graph = helper.make_graph(
        [const, zero, mean, mul, add],
        "site_yolov8",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 64, 64])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(t.shape))],
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    m.ir_version = 8
    helper.set_model_props(m, {"names": names_text, "task": "detect", "stride": "32"})
    onnx.checker.check_model(m)
    return m


def main():
    out_dir = sys.argv[1]
    # Python's repr of the dict: what Ultralytics writes.
    onnx.save(model(repr(NAMES)), f"{out_dir}/site_yolov8.onnx")
    three = {k: v for k, v in NAMES.items() if k < 3}
    onnx.save(model(repr(three)), f"{out_dir}/site_yolov8_bad_count.onnx")
    with open(f"{out_dir}/site_yolov8.json", "w") as f:
        json.dump(
            {
                "input": [64, 64],
                "names": [NAMES[i] for i in range(len(NAMES))],
                "candidates": [
                    {"cxcywh": [cx, cy, w, h], "class": NAMES[c], "score": s}
                    for cx, cy, w, h, c, s in CANDIDATES
                ],
            },
            f,
            indent=1,
        )


if __name__ == "__main__":
    main()
