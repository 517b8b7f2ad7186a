#!/usr/bin/env python3
"""OpenCV reference for geometry/benches/calib_intrinsics.rs: times findChessboardCorners +
cornerSubPix (11x11 half-window) + calibrateCamera on the 13 left*.jpg, as OpenCV's samples do.

Run: PYTHONPATH=.cache/py python3 scripts/bench/calib_opencv.py [repeats]
(install: python3 -m pip install --target .cache/py opencv-python-headless numpy)
Prints one JSON line: detect_s, calibrate_s, total_s (best of repeats), rms_px, fx.
"""
import glob, json, os, sys, time

try:
    import cv2
    import numpy as np
except ImportError as e:  # say what to install, never skip silently
    sys.exit(f"missing {e.name}: python3 -m pip install --target .cache/py opencv-python-headless numpy")

cv2.setNumThreads(1)
root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "testdata", "chessboard")
paths = sorted(glob.glob(os.path.join(root, "left*.jpg")))
repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 5
obj = np.zeros((54, 3), np.float32)
obj[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2)
crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
best = None
for _ in range(repeats):
    t0 = time.perf_counter()
    imgs, corners = [], []
    for p in paths:
        im = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
        ok, c = cv2.findChessboardCorners(im, (9, 6), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if ok:
            c = cv2.cornerSubPix(im, c, (11, 11), (-1, -1), crit)
            corners.append(c)
            imgs.append(im)
    t1 = time.perf_counter()
    rms, k, d, _, _ = cv2.calibrateCamera([obj] * len(corners), corners, imgs[0].shape[::-1], None, None)
    t2 = time.perf_counter()
    run = (t1 - t0, t2 - t1, t2 - t0)
    if best is None or run[2] < best[2]:
        best = run
print(json.dumps({"detect_s": best[0], "calibrate_s": best[1], "total_s": best[2], "rms_px": rms, "fx": k[0, 0], "images": len(corners), "opencv": cv2.__version__}))
