"""The Python package against the CLI on the sample logs: descriptors bit-identical to
the database `camal index` writes, search equal to `camal match`, the metrics equal to
summary.json, every image message type decoded, bad input raising CamalError with the
CLI's messages.

Run from the repository root after `cargo build --release` (the CLI is
target/release/camal, or $CAMAL_BIN): `pytest python/tests`."""

import base64
import csv
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import camal

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
CLI = os.environ.get("CAMAL_BIN", str(REPO / "target" / "release" / "camal"))
PIPELINE = REPO / "pipelines" / "sample.toml"


def cli(*args):
    out = subprocess.run([CLI, *map(str, args)], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return out


def frames(log, schema_kinds=("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")):
    """(schema, channel, message) of every image message of a log, in log-time order."""
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if schema is not None and schema.name in schema_kinds:
                yield schema, channel, message


def decode_all(log):
    return [camal.decode_image(s.name, c.message_encoding, m.data, s.encoding) for s, c, m in frames(log)]


@pytest.fixture(scope="module")
def indexed(tmp_path_factory):
    """The sample map built by the CLI, and the pipeline loaded on the same output."""
    out = tmp_path_factory.mktemp("sample")
    cli("index", PIPELINE, "--output", out)
    return out, camal.Pipeline.load(PIPELINE, output=out)


def test_descriptors_are_bit_identical_to_the_cli_database(indexed):
    out, pipeline = indexed
    db = camal.Database.open(out / "reference.camaldb")
    images = decode_all(REPO / "sample_logs" / "reference.mcap")
    encoder = pipeline.encoder()
    got = encoder.encode(np.stack(images))
    assert got.dtype == np.float32 and got.shape == (len(db), db.dim) == (200, encoder.dim)
    # The database stores f16: the encoder's f32 rounded to f16 must equal it exactly.
    assert np.array_equal(got.astype(np.float16).astype(np.float32), db.descriptors())
    # A list of images (any sizes) gives the same rows as the batch.
    assert np.array_equal(encoder.encode(images[:3]), got[:3])


def test_search_equals_camal_match(indexed, tmp_path):
    out, pipeline = indexed
    match_out = tmp_path / "match"
    match_out.mkdir()
    for name in ["codebook.safetensors", "reference.camaldb"]:
        (match_out / name).write_bytes((out / name).read_bytes())
    # The index ground truth (the sample pipeline's own is by distance, from the GNSS).
    cli("match", PIPELINE, "--output", match_out, "--database", match_out / "reference.camaldb",
        "--no-sequence", "--no-mcap", "--no-rerun", "--ground-truth", REPO / "sample_logs" / "ground_truth.csv")
    with open(match_out / "matches.csv") as f:
        rows = list(csv.DictReader(f))
    db = camal.Database.open(match_out / "reference.camaldb")
    queries = pipeline.encoder().encode(np.stack(decode_all(REPO / "sample_logs" / "query.mcap")))
    indices, scores = db.search(queries, k=10)
    assert indices.shape == (len(rows), 10)
    for i, r in enumerate(rows):
        assert [int(x) for x in r["top_references"].split(";")] == indices[i].tolist(), i
        assert np.allclose([float(x) for x in r["top_scores"].split(";")], scores[i], atol=5e-7), i

    # The metrics of those answers equal the CLI's summary.
    summary = json.loads((match_out / "summary.json").read_text())
    with open(REPO / "sample_logs" / "ground_truth.csv") as f:
        truth = [[int(x) for x in r["reference_indices"].split(";")] for r in csv.DictReader(f)]
    m = camal.evaluate(indices.tolist(), scores[:, 0].astype(float).tolist(), len(db), truth=truth)
    assert abs(m["recall_at"][1] - summary["recall_at"]["1"]) < 1e-9
    assert abs(m["auc_pr"] - summary["auc_pr"]) < 1e-9


def test_a_database_built_in_python_round_trips(tmp_path, indexed):
    out, _ = indexed
    db = camal.Database.open(out / "reference.camaldb")
    d = db.descriptors()
    built = camal.Database.build(d, stamps_ns=db.stamps_ns, names=db.names)
    built.save(tmp_path / "copy.camaldb")
    again = camal.Database.open(tmp_path / "copy.camaldb")
    assert len(again) == len(db) and again.stamps_ns == db.stamps_ns and again.names == db.names
    assert np.array_equal(again.descriptors(), d)
    assert np.array_equal(again.search(d[:5], k=3)[0], db.search(d[:5], k=3)[0])


def test_decode_image_reads_every_image_message_of_the_shared_logs():
    logs = sorted((SHARED / "data" / "mcap").rglob("*.mcap")) if SHARED.is_dir() else []
    if not logs:
        pytest.skip("../shared/data/mcap is missing beside the repository")
    from mcap_ros2.decoder import DecoderFactory

    decoder = DecoderFactory()
    seen = set()
    for log in logs:
        try:
            messages = list(frames(log))
        except Exception:  # noqa: BLE001  (conformance files the Python reader refuses)
            continue
        for schema, channel, message in messages:
            img = camal.decode_image(schema.name, channel.message_encoding, message.data, schema.encoding)
            msg = decoder.decoder_for(channel.message_encoding, schema)(message.data)
            seen.add(schema.name)
            if schema.name.endswith("/Image"):
                assert img.shape == (msg.height, msg.width, 3)
                raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, : msg.width * 3]
                want = raw.reshape(msg.height, msg.width, 3)
                if msg.encoding == "bgr8":
                    want = want[:, :, ::-1]
                assert msg.encoding in ("rgb8", "bgr8"), msg.encoding
                assert np.array_equal(img, want), log
            else:
                assert img.ndim == 3 and img.shape[2] == 3 and img.size > 0, log
    assert seen == {"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"}, seen


def test_decode_image_reads_foxglove_json_raw_images():
    pixels = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "cam", "width": 3, "height": 2,
           "encoding": "rgb8", "step": 9, "data": base64.b64encode(pixels.tobytes()).decode()}
    img = camal.decode_image("foxglove.RawImage", "json", json.dumps(msg).encode())
    assert np.array_equal(img, pixels)


def test_bad_input_raises_camal_errors_with_the_cli_messages(tmp_path):
    with pytest.raises(camal.CamalError, match="missing.toml"):
        camal.Pipeline.load(tmp_path / "missing.toml")
    with pytest.raises(TypeError, match="unknown override"):
        camal.Pipeline.load(PIPELINE, referenc="x")
    with pytest.raises(camal.CamalError, match="not an image message"):
        camal.decode_image("std_msgs/msg/String", "cdr", b"\x00\x01\x00\x00")
    schema, channel, message = next(frames(REPO / "sample_logs" / "query.mcap"))
    with pytest.raises(camal.CamalError, match="CompressedImage"):
        camal.decode_image(schema.name, channel.message_encoding, message.data[:40], schema.encoding)
    bad = tmp_path / "bad.camaldb"
    bad.write_bytes(b"not a database")
    with pytest.raises(camal.CamalError, match="bad.camaldb"):
        camal.Database.open(bad)
    with pytest.raises(ValueError, match="norm"):
        camal.Database.build(np.full((2, 4), 3.0, np.float32))


def test_bad_images_raise(indexed):
    _, pipeline = indexed
    encoder = pipeline.encoder()
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        encoder.encode([np.zeros((4, 4, 1), np.uint8)])
    with pytest.raises(TypeError, match=r"\(H, W, 3\)"):
        encoder.encode([np.zeros((4, 4), np.uint8)])
    with pytest.raises(TypeError):
        encoder.encode("not images")


def test_match_encoded_writes_what_camal_match_writes(indexed, tmp_path):
    """`camal index` and `camal match` on frames encoded in Python (no Ray): the same
    map and the same matches.csv, with the sequence stage on."""
    out, pipeline = indexed
    ref = list(frames(REPO / "sample_logs" / "reference.mcap"))
    encoder = pipeline.encoder()
    enc = encoder.encode([camal.decode_image(s.name, c.message_encoding, m.data, s.encoding) for s, c, m in ref])
    written = pipeline.write_map(tmp_path / "map" / "reference.camaldb", enc, [m.log_time for _, _, m in ref],
                                 names=[c.topic for _, c, _ in ref])
    theirs = camal.Database.open(out / "reference.camaldb")
    ours = camal.Database.open(written[0])
    assert np.array_equal(ours.descriptors(), theirs.descriptors()) and ours.names == theirs.names

    qry = list(frames(REPO / "sample_logs" / "query.mcap"))
    got = encoder.encode([camal.decode_image(s.name, c.message_encoding, m.data, s.encoding) for s, c, m in qry],
                         details=True)
    assert got["stage_times"].shape == (200, 3) and len(got["attention"]) == 200
    assert got["attention"][0][:2] == b"\xff\xd8", "a JPEG"
    summary = pipeline.match_encoded(REPO / "sample_logs" / "query.mcap", got["descriptors"],
                                     [m.log_time for _, _, m in qry], tmp_path / "ours", databases=written,
                                     names=[c.topic for _, c, _ in qry], times=got["stage_times"],
                                     attention=got["attention"])
    assert summary["queries"] == 200 and "sequence" in summary
    cli_out = tmp_path / "cli"
    cli_out.mkdir()
    for name in ["codebook.safetensors", "reference.camaldb"]:
        (cli_out / name).write_bytes((out / name).read_bytes())
    cli("match", PIPELINE, "--output", cli_out, "--no-rerun")
    assert (tmp_path / "ours" / "matches.csv").read_bytes() == (cli_out / "matches.csv").read_bytes()
    assert summary["recall_at"] == json.loads((cli_out / "summary.json").read_text())["recall_at"]

    # Wrong shapes are refused before anything is written.
    with pytest.raises(camal.CamalError, match="the map takes 86016 per frame"):
        pipeline.match_encoded(REPO / "sample_logs" / "query.mcap", got["descriptors"][:, :7], [0] * 200,
                               tmp_path / "bad")
    with pytest.raises(ValueError, match="stamps_ns has 3 entries for 200"):
        pipeline.write_map(tmp_path / "bad.camaldb", enc, [0, 1, 2])


def test_decode_image_file_reads_a_folder_as_the_cli(indexed):
    folder = REPO / "sample_logs" / "query"
    first = sorted(folder.iterdir())[0]
    img = camal.decode_image_file(first.read_bytes(), first.name)
    schema, channel, message = next(frames(REPO / "sample_logs" / "query.mcap"))
    # The folder holds the log's JPEG bytes: the same pixels either way.
    assert np.array_equal(img, camal.decode_image(schema.name, channel.message_encoding, message.data, schema.encoding))
    with pytest.raises(camal.CamalError, match="broken.jpg"):
        camal.decode_image_file(first.read_bytes()[:30], "broken.jpg")
