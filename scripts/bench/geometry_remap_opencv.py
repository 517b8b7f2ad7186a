#!/usr/bin/env python3
"""OpenCV reference for geometry/benches/remap.rs: cv2.remap (INTER_LINEAR, BORDER_CONSTANT 0)
of a 1920x1080 RGB image with a precomputed undistortion map, same K, D and new K as the
Rust bench (passed as one JSON argument). Prints one `key value` line per figure.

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


def main():
    cfg = json.loads(sys.argv[1])
    w, h = cfg["width"], cfg["height"]
    k = np.array(cfg["K"], dtype=np.float64)
    d = np.array(cfg["D"], dtype=np.float64)
    new_k = np.array(cfg["newK"], dtype=np.float64)
    repeats = cfg.get("repeats", 30)
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    map_x, map_y = cv2.initUndistortRectifyMap(k, d, None, new_k, (w, h), cv2.CV_32FC1)
    fixed1, fixed2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
    out = np.empty_like(img)

    def float_maps():
        cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def fixed_maps():
        cv2.remap(img, fixed1, fixed2, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    print(f"opencv_version {cv2.__version__}")
    for threads in (1, cv2.getNumberOfCPUs()):
        cv2.setNumThreads(threads)
        print(f"opencv_float_maps_threads{threads}_ms {median_ms(float_maps, repeats):.3f}")
        print(f"opencv_fixed_maps_threads{threads}_ms {median_ms(fixed_maps, repeats):.3f}")


if __name__ == "__main__":
    main()
