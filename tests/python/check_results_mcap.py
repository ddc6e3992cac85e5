"""Reads camal's results.mcap with the official Python readers (mcap, mcap-ros2-support)
and checks what camal promises: every channel decodes, one match per query frame, a
complete summary. Run by tests/mcap.rs when CAMAL_PYTHON names a venv's python."""

import argparse
import base64
import json
import sys

import jsonschema

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("path")
    ap.add_argument("--queries", type=int, required=True)
    args = ap.parse_args()

    with open(args.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None, "no summary section"
        assert summary.statistics is not None, "no statistics"
        assert summary.chunk_indexes, "no chunk indexes"
        topics = {c.topic: c for c in summary.channels.values()}
        for t in ["/camal/match", "/camal/timing", "/camal/attention"]:
            assert t in topics, f"missing channel {t}"
        counts = {}
        matches = []
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.message_encoding == "json":
                obj = json.loads(message.data)
                if channel.topic == "/camal/match":
                    for k in ["query_index", "query_stamp_ns", "source_topic", "reference_index",
                              "reference_stamp_ns", "score", "top", "image_reference_index", "image_score"]:
                        assert k in obj, f"match lacks {k}"
                    if "confidence" in obj:
                        # The sequence stage's answer: its score is the confidence.
                        assert 0.0 <= obj["confidence"] <= 1.0 and obj["score"] == obj["confidence"], obj
                    assert obj["top"][0]["reference_index"] == obj["reference_index"]
                    assert message.log_time == obj["query_stamp_ns"]
                    matches.append(obj)
                elif channel.topic == "/camal/timing":
                    for k in ["decode", "cnn", "regions", "vlad", "match", "sequence", "queued"]:
                        assert isinstance(obj[k], (int, float)), f"timing lacks {k}"
                elif channel.topic == "/camal/attention":
                    assert schema.name == "foxglove.CompressedImage"
                    jpeg = base64.b64decode(obj["data"])
                    assert jpeg[:2] == b"\xff\xd8", "attention is not a JPEG"
                    assert obj["format"] == "jpeg"
                elif channel.topic == "/camal/annotations":
                    # Boxes and the answer's line over the camera image, valid against
                    # the schema the file declares, at the query frame's time.
                    assert schema.name == "foxglove.ImageAnnotations"
                    jsonschema.validate(obj, json.loads(schema.data))
                    assert all(len(p["points"]) == 4 and p["type"] == 2 for p in obj["points"]), obj
                    assert obj["texts"] and "ref " in obj["texts"][0]["text"], obj
                    t = obj["texts"][0]["timestamp"]
                    assert t["sec"] * 10**9 + t["nsec"] == message.log_time
        # ROS 2 messages copied from the input decode with mcap-ros2-support.
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        ros = 0
        for schema, channel, message, msg in reader.iter_decoded_messages(topics=["/camera/image/compressed"]):
            assert msg.format == "jpeg"
            ros += 1
        assert counts.get("/camal/match") == args.queries, counts
        assert counts.get("/camal/timing") == args.queries, counts
        assert counts.get("/camal/attention") == args.queries, counts
        assert counts.get("/camal/annotations") == args.queries, counts
        assert summary.statistics.message_count == sum(counts.values())
        assert ros == counts.get("/camera/image/compressed", 0)
        assert sorted(m["query_index"] for m in matches) == list(range(args.queries))
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
        assert "camal" in meta and "camal.summary" in meta, meta.keys()
        assert "model_identity" in meta["camal"]
        s = json.loads(meta["camal.summary"]["summary"])
        assert s["queries"] == args.queries
    print(f"ok: {counts}")


if __name__ == "__main__":
    sys.exit(main())
