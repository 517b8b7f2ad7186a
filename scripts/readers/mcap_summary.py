#!/usr/bin/env python3
"""Reads an MCAP file with the independent `mcap` package from PyPI and prints a JSON summary:
per topic the schema name and encodings, the message count, and every message decoded
(protobuf through mcap-protobuf-support, JSON with the json module). Exit code 2 when the
file cannot be read or a message cannot be decoded."""
import json
import sys

try:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from google.protobuf.json_format import MessageToDict
except ImportError as e:  # pragma: no cover
    print(f"missing reader ({e}); run: eval \"$(scripts/setup)\" and set PYTHONPATH=$SITE_VISION_PY_READERS", file=sys.stderr)
    sys.exit(3)


def main(path):
    topics = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        factory = DecoderFactory()
        decoders = {}
        summary = reader.get_summary()
        if summary is None:
            print("no summary section (file not finished?)", file=sys.stderr)
            sys.exit(2)
        for schema, channel, message in reader.iter_messages():
            t = topics.setdefault(channel.topic, {
                "schema": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "message_encoding": channel.message_encoding,
                "count": 0,
                "messages": [],
            })
            t["count"] += 1
            if channel.message_encoding == "json":
                doc = json.loads(message.data)
            else:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                    if decoders[channel.id] is None:
                        print(f"no decoder for {channel.topic} ({channel.message_encoding})", file=sys.stderr)
                        sys.exit(2)
                doc = MessageToDict(decoders[channel.id](message.data))
            if len(t["messages"]) < 50:
                t["messages"].append({"log_time_ns": message.log_time, "doc": doc})
    print(json.dumps({"topics": topics}))


if __name__ == "__main__":
    main(sys.argv[1])
