#!/usr/bin/env python3
"""Reference detection path in Python: PIL decode-free letterbox (PIL bilinear resize),
onnxruntime inference, numpy YOLOX grid decode and class-aware NMS -- the same steps as
edge::detect::OrtDetector, timed per image on one intra-op thread.

Set-up (project-local, nothing global):
    python3 -m pip install --quiet --root-user-action=ignore --target .cache/py onnxruntime numpy pillow
    PYTHONPATH=.cache/py python3 scripts/bench/detect_python.py --model testdata/models/yolox_nano.onnx \
        --runs 20 --json testdata/photos/darknet_dog.jpg ...

Prints per-image median milliseconds for pre-processing, inference, post-processing and the
whole path (images are decoded once, outside the timing, as the Rust bench does).
"""

import argparse
import json
import statistics
import sys
import time

import numpy as np
import onnxruntime as ort
from PIL import Image


def letterbox_yolox(img, size):
    """BGR float32 NCHW, top-left paste, pad 114, r = min(size/h, size/w)."""
    w, h = img.size
    r = min(size / h, size / w)
    resized = img.resize((int(w * r), int(h * r)), Image.BILINEAR)
    canvas = np.full((size, size, 3), 114, dtype=np.uint8)
    arr = np.asarray(resized)
    canvas[: arr.shape[0], : arr.shape[1]] = arr
    tensor = canvas[:, :, ::-1].transpose(2, 0, 1)[None].astype(np.float32)
    return np.ascontiguousarray(tensor), r


def grids(size):
    """Grid cell offsets and strides for strides 8, 16, 32 (YOLOX row order)."""
    xs, ss = [], []
    for s in (8, 16, 32):
        g = size // s
        yv, xv = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
        xs.append(np.stack((xv, yv), 2).reshape(-1, 2))
        ss.append(np.full((g * g, 1), s))
    return np.concatenate(xs).astype(np.float32), np.concatenate(ss).astype(np.float32)


def nms(boxes, scores, iou):
    order = scores.argsort()[::-1]
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        xx1 = np.maximum(boxes[i, 0], boxes[order[1:], 0])
        yy1 = np.maximum(boxes[i, 1], boxes[order[1:], 1])
        xx2 = np.minimum(boxes[i, 2], boxes[order[1:], 2])
        yy2 = np.minimum(boxes[i, 3], boxes[order[1:], 3])
        inter = np.maximum(0, xx2 - xx1) * np.maximum(0, yy2 - yy1)
        a = (boxes[i, 2] - boxes[i, 0]) * (boxes[i, 3] - boxes[i, 1])
        b = (boxes[order[1:], 2] - boxes[order[1:], 0]) * (boxes[order[1:], 3] - boxes[order[1:], 1])
        ovr = inter / (a + b - inter + 1e-9)
        order = order[1:][ovr <= iou]
    return keep


def postprocess(out, r, grid, stride, score_thr=0.3, iou=0.45):
    p = out[0]
    xy = (p[:, :2] + grid) * stride
    wh = np.exp(p[:, 2:4]) * stride
    boxes = np.concatenate((xy - wh / 2, xy + wh / 2), 1) / r
    cls = p[:, 5:].argmax(1)
    score = p[:, 4] * p[np.arange(len(p)), 5 + cls]
    m = score > score_thr
    boxes, score, cls = boxes[m], score[m], cls[m]
    result = []
    for c in np.unique(cls):
        idx = np.where(cls == c)[0]
        for k in nms(boxes[idx], score[idx], iou):
            result.append((int(c), float(score[idx][k]), boxes[idx][k].tolist()))
    return result


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("images", nargs="+")
    a = ap.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    size = sess.get_inputs()[0].shape[2]
    grid, stride = grids(size)
    report = {"onnxruntime": ort.__version__, "runs": a.runs, "images": {}}
    for path in a.images:
        img = Image.open(path).convert("RGB")
        pre, inf, post, total, ndet = [], [], [], [], 0
        for _ in range(a.runs + 2):  # two warm-up runs
            t0 = time.perf_counter()
            tensor, r = letterbox_yolox(img, size)
            t1 = time.perf_counter()
            out = sess.run(None, {name: tensor})[0]
            t2 = time.perf_counter()
            dets = postprocess(out, r, grid, stride)
            t3 = time.perf_counter()
            pre.append((t1 - t0) * 1e3)
            inf.append((t2 - t1) * 1e3)
            post.append((t3 - t2) * 1e3)
            total.append((t3 - t0) * 1e3)
            ndet = len(dets)
        med = lambda v: statistics.median(v[2:])
        report["images"][path] = {
            "width": img.size[0],
            "height": img.size[1],
            "detections": ndet,
            "preprocess_ms": med(pre),
            "inference_ms": med(inf),
            "postprocess_ms": med(post),
            "total_ms": med(total),
        }
    if a.json:
        json.dump(report, sys.stdout)
        print()
    else:
        for path, v in report["images"].items():
            print(f"{path}: pre {v['preprocess_ms']:.2f} inf {v['inference_ms']:.2f} post {v['postprocess_ms']:.2f} total {v['total_ms']:.2f} ms")


if __name__ == "__main__":
    main()
