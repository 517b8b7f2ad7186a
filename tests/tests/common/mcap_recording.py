#!/usr/bin/env python3
"""Reads a `hil-sim record` MCAP file with the independent `mcap` package from PyPI and prints a
JSON summary: per topic the schema name and encodings and the message count; JSON messages are
decoded with the json module (FrameReports summarised per box), frame messages
(`sitevision-frame`, layout in edge/src/sources/mcap_frames.rs) are parsed from their bytes:
version byte, postcard header (varints), and the pixel byte count the header implies.

scripts/readers/mcap_summary.py cannot be used for these files: it exits on the custom frame
encoding it has no decoder for. Exit code 2 when the file or a message cannot be read,
3 when the reader is missing."""
import json
import struct
import sys

try:
    from mcap.reader import make_reader
except ImportError as e:  # pragma: no cover
    print(f"missing reader ({e}); run: eval \"$(scripts/setup)\" and set PYTHONPATH=$SITE_VISION_PY_READERS", file=sys.stderr)
    sys.exit(3)

BYTES_PER_PIXEL = [3, 1, 2, 4]  # Rgb8, Gray8, Gray16Le, ThermalF32Le


def varint(data, i):
    value, shift = 0, 0
    while True:
        if i >= len(data):
            raise ValueError("truncated varint")
        b = data[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7
        if shift > 70:
            raise ValueError("varint too long")


def parse_frame(data):
    if not data or data[0] != 1:
        raise ValueError(f"frame layout version {data[0] if data else None}, expected 1")
    i = 1
    camera, i = varint(data, i)
    capture_time_us, i = varint(data, i)
    frame_index, i = varint(data, i)
    has_pose = data[i]
    i += 1
    if has_pose == 1:
        struct.unpack_from("<3d4f", data, i)
        i += 3 * 8 + 4 * 4
    elif has_pose != 0:
        raise ValueError(f"bad Option tag {has_pose}")
    width, i = varint(data, i)
    height, i = varint(data, i)
    pixels, i = varint(data, i)
    if pixels >= len(BYTES_PER_PIXEL):
        raise ValueError(f"unknown pixel format {pixels}")
    want = width * height * BYTES_PER_PIXEL[pixels]
    if len(data) - i != want:
        raise ValueError(f"{width}x{height} format {pixels} needs {want} bytes, has {len(data) - i}")
    return {"camera": camera, "capture_time_us": capture_time_us, "frame_index": frame_index,
            "width": width, "height": height, "pixels": pixels}


def main(path):
    topics = {}
    reports = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        if reader.get_summary() is None:
            print("no summary section (file not finished?)", file=sys.stderr)
            sys.exit(2)
        for schema, channel, message in reader.iter_messages():
            t = topics.setdefault(channel.topic, {
                "schema": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "message_encoding": channel.message_encoding,
                "metadata": dict(channel.metadata),
                "count": 0,
                "first": None,
            })
            t["count"] += 1
            try:
                if channel.message_encoding == "json":
                    doc = json.loads(message.data)
                    if "report" in doc:
                        r = reports.setdefault(str(doc["device"]), {"reports": 0, "seqs": set(), "detections": 0, "heat_spots": 0})
                        r["reports"] += 1
                        r["seqs"].add(doc["report"]["seq"])
                        r["detections"] += len(doc["report"]["detections"])
                        r["heat_spots"] += len(doc["report"]["heat_spots"])
                elif channel.message_encoding == "sitevision-frame":
                    doc = parse_frame(message.data)
                else:
                    print(f"unexpected encoding {channel.message_encoding} on {channel.topic}", file=sys.stderr)
                    sys.exit(2)
            except (ValueError, KeyError, struct.error) as e:
                print(f"{channel.topic}: cannot decode a message: {e}", file=sys.stderr)
                sys.exit(2)
            if t["first"] is None:
                t["first"] = {"log_time_ns": message.log_time, "doc": doc if channel.topic != "/hil-sim/scenario" else {"name": doc.get("name")}}
    for r in reports.values():
        r["distinct_seqs"] = len(r.pop("seqs"))
    print(json.dumps({"topics": topics, "reports": reports}))


if __name__ == "__main__":
    main(sys.argv[1])
