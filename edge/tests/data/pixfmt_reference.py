"""Independent reference for the edge's V4L2 pixel-format conversion (edge/tests/pixfmt.rs):
reads each captured buffer of tests/data/pixfmt/manifest.json with numpy, honouring its row
stride, and writes the image it holds as raw bytes (RGB8, GREY8 or little-endian u16) to
OUT_DIR/<name>.ref.

Usage: python3 pixfmt_reference.py FIXTURE_DIR OUT_DIR

YUV: BT.601 limited range in floating point (R = 1.164 (Y-16) + 1.596 (V-128), ...), rounded
to nearest: the Rust side is integer fixed point, so the test allows 1 level. Bayer: bilinear
demosaicing written with numpy slices over a reflect-padded mosaic (numpy's "reflect" is
reflect-101: the edge sample is not repeated).
"""
import json
import sys

import numpy as np


def planes(buf, stride, rows, row_bytes, offset_rows=0):
    a = np.frombuffer(buf, dtype=np.uint8)
    need = (offset_rows + rows) * stride
    if len(a) < need:
        a = np.concatenate([a, np.zeros(need - len(a), np.uint8)])
    return a[offset_rows * stride:need].reshape(rows, stride)[:, :row_bytes]


def yuv_to_rgb(y, u, v):
    y = y.astype(np.float64) - 16.0
    u = u.astype(np.float64) - 128.0
    v = v.astype(np.float64) - 128.0
    r = 1.164 * y + 1.596 * v
    g = 1.164 * y - 0.392 * u - 0.813 * v
    b = 1.164 * y + 2.017 * u
    rgb = np.stack([r, g, b], axis=-1)
    return np.clip(np.floor(rgb + 0.5), 0, 255).astype(np.uint8)


PATTERNS = {  # channel at [row parity][column parity]
    "RGGB": [[0, 1], [1, 2]],
    "BA81": [[2, 1], [1, 0]],
    "GRBG": [[1, 0], [2, 1]],
    "GBRG": [[1, 2], [0, 1]],
}


def demosaic(m, pattern):
    h, w = m.shape
    p = np.pad(m.astype(np.int64), 1, mode="reflect")
    c = p[1:-1, 1:-1]
    left, right = p[1:-1, :-2], p[1:-1, 2:]
    up, down = p[:-2, 1:-1], p[2:, 1:-1]
    corners = p[:-2, :-2] + p[:-2, 2:] + p[2:, :-2] + p[2:, 2:]
    edge4 = (left + right + up + down + 2) // 4
    diag4 = (corners + 2) // 4
    horiz = (left + right + 1) // 2
    vert = (up + down + 1) // 2
    out = np.zeros((h, w, 3), np.int64)
    ys, xs = np.mgrid[0:h, 0:w]
    for py in (0, 1):
        for px in (0, 1):
            sel = (ys % 2 == py) & (xs % 2 == px)
            ch = pattern[py][px]
            out[..., ch][sel] = c[sel]
            if ch == 1:
                hc = pattern[py][1 - px]
                vc = pattern[1 - py][px]
                out[..., hc][sel] = horiz[sel]
                out[..., vc][sel] = vert[sel]
            else:
                out[..., 1][sel] = edge4[sel]
                out[..., 2 - ch][sel] = diag4[sel]
    return out.astype(np.uint8)


def convert(e, buf):
    f, w, h, s = e["fourcc"], e["width"], e["height"], e["bytesperline"]
    if f in ("YUYV", "UYVY"):
        rows = planes(buf, s, h, w * 2).reshape(h, w // 2, 4)
        if f == "YUYV":
            y0, u, y1, v = rows[..., 0], rows[..., 1], rows[..., 2], rows[..., 3]
        else:
            u, y0, v, y1 = rows[..., 0], rows[..., 1], rows[..., 2], rows[..., 3]
        y = np.stack([y0, y1], axis=-1).reshape(h, w)
        return yuv_to_rgb(y, np.repeat(u, 2, axis=1), np.repeat(v, 2, axis=1))
    if f == "NV12":
        y = planes(buf, s, h, w)
        uv = planes(buf, s, h // 2, w, offset_rows=h).reshape(h // 2, w // 2, 2)
        u = np.repeat(np.repeat(uv[..., 0], 2, axis=0), 2, axis=1)
        v = np.repeat(np.repeat(uv[..., 1], 2, axis=0), 2, axis=1)
        return yuv_to_rgb(y, u, v)
    if f == "GREY":
        return planes(buf, s, h, w)
    if f == "Y16 ":
        return planes(buf, s, h, w * 2).copy().view("<u2")
    if f == "RGB3":
        return planes(buf, s, h, w * 3).reshape(h, w, 3)
    if f == "BGR3":
        return planes(buf, s, h, w * 3).reshape(h, w, 3)[..., ::-1]
    if f in PATTERNS:
        return demosaic(planes(buf, s, h, w), PATTERNS[f])
    raise SystemExit(f"no reference for {f!r}")


def main():
    fixtures, out = sys.argv[1], sys.argv[2]
    with open(f"{fixtures}/manifest.json") as fh:
        manifest = json.load(fh)
    for e in manifest["buffers"]:
        if e["fourcc"] in ("MJPG", "JPEG"):
            continue  # the reference for MJPEG is the `image` crate, in the Rust test
        with open(f"{fixtures}/{e['file']}", "rb") as fh:
            buf = fh.read()
        img = np.ascontiguousarray(convert(e, buf))
        with open(f"{out}/{e['name']}.ref", "wb") as fh:
            fh.write(img.astype(img.dtype.newbyteorder("<")).tobytes())


if __name__ == "__main__":
    main()
