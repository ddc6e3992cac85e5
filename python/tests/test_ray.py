"""camal.ray on a local Ray cluster of 2 CPUs: descriptors equal to the encoder's,
matches of two logs against a map in two shards equal to `camal match`, and a worker
killed mid-run (Ray restarts it; the results are still complete and identical)."""

import csv
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason='camal.ray needs Ray Data: pip install "ray[data]"')

import camal  # noqa: E402
import camal.ray as cray  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CLI = os.environ.get("CAMAL_BIN", str(REPO / "target" / "release" / "camal"))
PIPELINE = REPO / "pipelines" / "sample.toml"
LOGS = [REPO / "sample_logs" / "query.mcap", REPO / "sample_logs" / "reference.mcap"]


def cli(*args):
    out = subprocess.run([CLI, *map(str, args)], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return out


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    crash = tmp_path_factory.mktemp("crash") / "crash-once"
    os.environ["CAMAL_RAY_CRASH_ONCE"] = str(crash)
    # Two encoding actors (one per core); the logical CPUs beyond them run the reads.
    ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield crash
    ray.shutdown()
    os.environ.pop("CAMAL_RAY_CRASH_ONCE", None)


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    out = tmp_path_factory.mktemp("map")
    cli("index", PIPELINE, "--output", out, "--shards", "2")
    shards = sorted(out.glob("reference-*-of-02.camaldb"))
    assert len(shards) == 2, list(out.iterdir())
    return out, shards


def test_encoded_logs_equal_the_encoder(cluster, sharded):
    out, _ = sharded
    got = cray.collect(cray.encode_logs(LOGS, PIPELINE, actors=2, output=out))
    assert sorted(got) == sorted(str(p) for p in LOGS)
    encoder = camal.Pipeline.load(PIPELINE, output=out).encoder()
    from mcap.reader import make_reader

    for log in LOGS:
        with open(log, "rb") as f:
            msgs = list(make_reader(f).iter_messages(log_time_order=True))
        times, desc = got[str(log)]
        assert times.tolist() == [m.log_time for _, _, m in msgs]
        images = [camal.decode_image(s.name, c.message_encoding, m.data, s.encoding) for s, c, m in msgs]
        assert np.array_equal(desc, encoder.encode(images)), log


def test_matches_of_two_logs_on_two_shards_equal_camal_match(cluster, sharded, tmp_path):
    out, shards = sharded
    # A worker dies during this run: Ray restarts it and retries its batch.
    cluster.write_text("crash")
    got = cray.match_logs(LOGS, shards, PIPELINE, k=10, actors=2, output=out)
    assert not cluster.exists(), "the fault was injected"
    for i, log in enumerate(LOGS):
        d = tmp_path / f"m{i}"
        d.mkdir()
        for f in out.iterdir():
            if f.suffix in (".safetensors",) or f.name.startswith("reference-"):
                (d / f.name).write_bytes(f.read_bytes())
        args = ["match", PIPELINE, "--query", log, "--output", d, "--no-sequence", "--no-mcap", "--no-rerun"]
        for s in shards:
            args += ["--database", d / s.name]
        cli(*args)
        with open(d / "matches.csv") as f:
            rows = list(csv.DictReader(f))
        indices, scores = got[str(log)]
        assert indices.shape == (len(rows), 10)
        for q, r in enumerate(rows):
            assert [int(x) for x in r["top_references"].split(";")] == indices[q].tolist(), (log, q)
            assert np.allclose([float(x) for x in r["top_scores"].split(";")], scores[q], atol=5e-7), (log, q)


def test_shard_merge_equals_one_database(sharded):
    out, shards = sharded
    parts = [camal.Database.open(s) for s in shards]
    whole = camal.Database.build(np.concatenate([p.descriptors() for p in parts]))
    q = parts[1].descriptors()[:7]
    a = cray.search_shards(parts, q, k=9)
    b = whole.search(q, k=9)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
