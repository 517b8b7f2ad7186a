#!/usr/bin/env python3
"""Independent ruler for hil-sim's tracking scores.

Reads a folder written by `hil-sim run --mot-out DIR` (per class `gt_<class>.txt` and
`hyp_<class>.txt` in the MOTChallenge text format `frame,id,x,y,w,h,conf,-1,-1,-1` with
ground-plane x, y in metres, and `gate.txt` with the match gate in metres), scores every
class with the PyPI `motmetrics` package (CLEAR-MOT accumulator on the Euclidean distance,
pairs farther than the gate forbidden: `norm2squared_matrix(gt, hyp, max_d2=gate**2)`),
sums the counts over classes and prints one JSON object:
{"idsw", "mota", "idf1", "num_gt", "num_hyp", "fp", "fn", "matches", "idtp", "classes": {...}}.

Usage: PYTHONPATH=<readers> python3 mot_score.py DIR   (scripts/setup installs motmetrics)
"""

import glob
import json
import os
import sys
import warnings

warnings.simplefilter("ignore")  # pandas deprecation chatter from motmetrics 1.4

import numpy as np  # noqa: E402
import motmetrics as mm  # noqa: E402

METRICS = [
    "num_objects",
    "num_predictions",
    "num_detections",
    "num_false_positives",
    "num_misses",
    "num_switches",
    "idtp",
]


def read_rows(path):
    """{frame: [(id, x, y), ...]} read with motmetrics' MOTChallenge loader."""
    rows = {}
    if os.path.getsize(path) == 0:
        return rows
    df = mm.io.loadtxt(path, fmt="mot15-2D")
    for (frame, oid), r in df.iterrows():
        # The loader shifts x, y by -1 (MATLAB pixels); both files get the same shift.
        rows.setdefault(int(frame), []).append((int(oid), float(r["X"]), float(r["Y"])))
    return rows


def score_class(gt_path, hyp_path, gate_m):
    gt = read_rows(gt_path)
    hyp = read_rows(hyp_path)
    acc = mm.MOTAccumulator(auto_id=False)
    for frame in sorted(set(gt) | set(hyp)):
        objs = sorted(gt.get(frame, []))
        hyps = sorted(hyp.get(frame, []))
        if objs and hyps:
            dists = mm.distances.norm2squared_matrix(
                np.array([[x, y] for _, x, y in objs]),
                np.array([[x, y] for _, x, y in hyps]),
                max_d2=gate_m**2,
            )
        else:
            dists = np.empty((len(objs), len(hyps)))
        acc.update([o for o, _, _ in objs], [h for h, _, _ in hyps], dists, frameid=frame)
    summary = mm.metrics.create().compute(acc, metrics=METRICS, name="c")
    return {m: int(summary[m].iloc[0]) for m in METRICS}


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: mot_score.py DIR")
    folder = sys.argv[1]
    with open(os.path.join(folder, "gate.txt")) as f:
        gate_m = float(f.read().strip())
    classes = {}
    for gt_path in sorted(glob.glob(os.path.join(folder, "gt_*.txt"))):
        cls = os.path.basename(gt_path)[len("gt_") : -len(".txt")]
        hyp_path = os.path.join(folder, f"hyp_{cls}.txt")
        if not os.path.exists(hyp_path):
            sys.exit(f"{hyp_path} is missing")
        if os.path.getsize(gt_path) == 0 and os.path.getsize(hyp_path) == 0:
            continue
        classes[cls] = score_class(gt_path, hyp_path, gate_m)
    tot = {m: sum(c[m] for c in classes.values()) for m in METRICS}
    num_gt, num_hyp = tot["num_objects"], tot["num_predictions"]
    errors = tot["num_misses"] + tot["num_false_positives"] + tot["num_switches"]
    out = {
        "idsw": tot["num_switches"],
        "mota": (1.0 - errors / num_gt) if num_gt else None,
        "idf1": (2.0 * tot["idtp"] / (num_gt + num_hyp)) if num_gt + num_hyp else None,
        "num_gt": num_gt,
        "num_hyp": num_hyp,
        "fp": tot["num_false_positives"],
        "fn": tot["num_misses"],
        "matches": tot["num_detections"],  # matches + switches, like ours
        "idtp": tot["idtp"],
        "gate_m": gate_m,
        "classes": classes,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
