#!/usr/bin/env python3
"""OpenCV reference for geometry/benches/remap.rs, run by it in the same session.

Timing mode (one JSON argument, as the Rust bench passes it): with the same K, D and new K
(alpha 0) on a 1920x1080 RGB frame, prints `key value` lines (milliseconds, median of
`repeats`):
  - cv2.remap (INTER_LINEAR, BORDER_CONSTANT 0) with float maps and with fixed-point
    CV_16SC2 maps, at 1 thread and at 2 threads;
  - the pre-processing chain the composed map replaces: cv2.remap (CV_16SC2) of the full
    frame, then cv2.resize(INTER_AREA) to the letterbox size, at 1 thread.

Instruction-count mode (`--count remap|chain N`): builds the same maps, then runs the
operation N times at 1 thread and exits; run it under `valgrind --tool=callgrind` for two
values of N and divide the difference in instructions by the difference in N (start-up and
map building cancel out).

Needs opencv-python-headless and numpy in .cache/py:
  python3 -m pip install --quiet --root-user-action=ignore --target .cache/py opencv-python-headless numpy
"""
import json
import sys
import time

try:
    import cv2
    import numpy as np
except ImportError as e:  # a bench reference, not a product dependency
    sys.exit(f"missing {e.name}: install with python3 -m pip install --target .cache/py "
             "opencv-python-headless numpy, then PYTHONPATH=.cache/py")


def median_ms(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2]


def setup(cfg):
    w, h = cfg["width"], cfg["height"]
    k = np.array(cfg["K"], dtype=np.float64)
    d = np.array(cfg["D"], dtype=np.float64)
    new_k = np.array(cfg["newK"], dtype=np.float64)
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    map_x, map_y = cv2.initUndistortRectifyMap(k, d, None, new_k, (w, h), cv2.CV_32FC1)
    fixed1, fixed2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
    out = np.empty_like(img)
    lw, lh = cfg["letterbox"]
    small = np.empty((lh, lw, 3), dtype=np.uint8)

    def float_maps():
        cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, dst=out,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def fixed_maps():
        cv2.remap(img, fixed1, fixed2, cv2.INTER_LINEAR, dst=out,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def chain():
        fixed_maps()
        cv2.resize(out, (lw, lh), dst=small, interpolation=cv2.INTER_AREA)

    return float_maps, fixed_maps, chain


def main():
    if len(sys.argv) == 5 and sys.argv[2] == "--count":
        cfg = json.loads(sys.argv[1])
        _, fixed_maps, chain = setup(cfg)
        cv2.setNumThreads(1)
        fn = {"remap": fixed_maps, "chain": chain}[sys.argv[3]]
        for _ in range(int(sys.argv[4])):
            fn()
        return
    cfg = json.loads(sys.argv[1])
    repeats = cfg.get("repeats", 30)
    float_maps, fixed_maps, chain = setup(cfg)
    print(f"opencv_version {cv2.__version__}")
    for threads in (1, 2):
        cv2.setNumThreads(threads)
        print(f"opencv_float_maps_threads{threads}_ms {median_ms(float_maps, repeats):.3f}")
        print(f"opencv_fixed_maps_threads{threads}_ms {median_ms(fixed_maps, repeats):.3f}")
    cv2.setNumThreads(1)
    print(f"opencv_chain_threads1_ms {median_ms(chain, repeats):.3f}")


if __name__ == "__main__":
    main()
