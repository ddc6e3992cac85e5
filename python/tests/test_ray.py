"""camal.ray on a local Ray cluster (2 encoding actors): descriptors equal to the
encoder's, a map in two shards equal to `camal index --shards 2`, the outputs of two
query logs matched against it equal to `camal match` (sequence stage on), an image
folder as a log, and a worker killed mid-run (Ray restarts it; the results are still
complete and identical)."""

import csv
import json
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
SAMPLE = REPO / "sample_logs"
LOGS = [SAMPLE / "query.mcap", SAMPLE / "reference.mcap"]
# summary.json's figures that are measured, not computed: they differ run to run.
MEASURED = {"timing_ms", "frames_per_second"}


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
    """The sample map in two shards, by the CLI."""
    out = tmp_path_factory.mktemp("map")
    cli("index", PIPELINE, "--output", out, "--shards", "2")
    shards = sorted(out.glob("reference-*-of-02.camaldb"))
    assert len(shards) == 2, list(out.iterdir())
    return out, shards


@pytest.fixture(scope="module")
def ray_map(cluster, sharded):
    """The same map in two shards, by camal.ray.index (the codebook: the CLI's, cached
    in its output directory)."""
    out, _ = sharded
    written = cray.index(SAMPLE / "reference.mcap", PIPELINE, out / "ray" / "reference.camaldb", shards=2,
                         actors=2, output=out)
    return [Path(p) for p in written]


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_encoded_logs_equal_the_encoder(cluster, sharded):
    out, _ = sharded
    got = cray.collect(cray.encode_logs(LOGS, PIPELINE, actors=2, output=out))
    assert sorted(got) == sorted(str(p) for p in LOGS)
    encoder = camal.Pipeline.load(PIPELINE, output=out).encoder()
    from mcap.reader import make_reader

    for log in LOGS:
        with open(log, "rb") as f:
            # The camera's messages: the logs also carry GNSS (and odometry).
            msgs = [m for m in make_reader(f).iter_messages(log_time_order=True) if m[0].name in camal.IMAGE_SCHEMAS]
        e = got[str(log)]
        assert e.log_times.tolist() == [m.log_time for _, _, m in msgs]
        assert e.topics == [c.topic for _, c, _ in msgs]
        assert e.stage_times.shape == (len(msgs), 3) and (e.stage_times > 0).all()
        images = [camal.decode_image(s.name, c.message_encoding, m.data, s.encoding) for s, c, m in msgs]
        assert np.array_equal(e.descriptors, encoder.encode(images)), log


def test_index_equals_camal_index(sharded, ray_map):
    _, shards = sharded
    assert [p.name for p in ray_map] == [p.name for p in shards]
    for ours, theirs in zip(ray_map, shards):
        a, b = camal.Database.open(ours), camal.Database.open(theirs)
        assert np.array_equal(a.descriptors(), b.descriptors()), ours
        assert a.stamps_ns == b.stamps_ns and a.names == b.names and a.frame_indices == b.frame_indices


@pytest.mark.parametrize("split", ["frames", "logs"])
def test_matches_of_two_logs_on_two_shards_equal_camal_match(cluster, sharded, ray_map, tmp_path, split):
    out, shards = sharded
    # A worker dies during this run: Ray restarts it and retries its batch.
    cluster.write_text("crash")
    summaries = cray.match_logs(LOGS, ray_map, PIPELINE, tmp_path / "ray", actors=2, split=split, output=out)
    assert not cluster.exists(), "the fault was injected"
    assert sorted(summaries) == sorted(str(p) for p in LOGS)
    for log in LOGS:
        mine = tmp_path / "ray" / log.stem
        theirs = tmp_path / "cli" / log.stem
        # `camal match` writes into its output directory: run it on a copy of the map's.
        theirs.mkdir(parents=True)
        for f in out.iterdir():
            if f.is_file() and not f.name.startswith("."):
                (theirs / f.name).write_bytes(f.read_bytes())
        cli("match", PIPELINE, "--query", log, "--output", theirs, "--no-rerun",
            *[a for s in shards for a in ("--database", theirs / s.name)])
        assert (mine / "matches.csv").read_bytes() == (theirs / "matches.csv").read_bytes(), log
        assert len(rows(mine / "matches.csv")) == 200
        a = json.loads((mine / "summary.json").read_text())
        b = json.loads((theirs / "summary.json").read_text())
        assert a == summaries[str(log)]
        assert "sequence" in a and a["recall_at"]
        for key in set(a) | set(b):
            if key not in MEASURED | {"pipeline"}:
                assert a.get(key) == b.get(key), (log, key)
        assert matches_in(mine / "results.mcap") == matches_in(theirs / "results.mcap"), log


def matches_in(path):
    """The messages of a results.mcap (matches, attention heatmaps), not the timing: it
    is measured."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        got = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages() if c.topic != "/camal/timing"]
    # Frames encoded elsewhere bring their heatmaps but not their regions: the
    # annotations' text is compared, not the CLI's region boxes.
    got = [(t, lt, json.dumps({**json.loads(d), "points": []}).encode() if t == "/camal/annotations" else d)
           for t, lt, d in got]
    assert {t for t, _, _ in got} == {"/camal/match", "/camal/attention", "/camal/annotations", "/camal/location"}, path
    return got


def test_a_folder_is_a_log(cluster, sharded, tmp_path):
    out, shards = sharded
    folder = SAMPLE / "query"
    got = cray.collect(cray.encode_logs(folder, PIPELINE, actors=2, output=out))
    e = got[str(folder)]
    names = sorted(p.name for p in folder.iterdir())
    assert e.topics == names and e.log_times.tolist() == list(range(len(names)))
    encoder = camal.Pipeline.load(PIPELINE, output=out).encoder()
    images = [camal.decode_image_file((folder / n).read_bytes(), n) for n in names]
    assert np.array_equal(e.descriptors, encoder.encode(images))
    # The folder's pixels are the CLI's: the same JPEGs as the log's messages.
    log = cray.collect(cray.encode_logs(SAMPLE / "query.mcap", PIPELINE, actors=2, output=out))
    assert np.array_equal(e.descriptors, log[str(SAMPLE / "query.mcap")].descriptors)


def test_shard_merge_equals_one_database(sharded):
    out, shards = sharded
    parts = [camal.Database.open(s) for s in shards]
    whole = camal.Database.build(np.concatenate([p.descriptors() for p in parts]))
    q = parts[1].descriptors()[:7]
    a = cray.search_shards(parts, q, k=9)
    b = whole.search(q, k=9)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_a_log_without_images_is_an_error(cluster, sharded):
    out, shards = sharded
    with pytest.raises(camal.CamalError, match="no image frames"):
        cray.match_logs(SAMPLE / "query.mcap", shards, PIPELINE, out / "none", topics=["/no/such/topic"],
                        actors=1, split="frames", output=out)
    with pytest.raises(Exception, match="/no/such/topic"):
        cray.match_logs(SAMPLE / "query.mcap", shards, PIPELINE, out / "none", topics=["/no/such/topic"],
                        actors=1, split="logs", output=out)
    with pytest.raises(ValueError, match="every: only with split"):
        cray.match_logs(LOGS, shards, PIPELINE, out / "none", actors=2, split="frames", every=2, output=out)


def test_object_store_uris(cluster, sharded, tmp_path):
    """Maps, logs and results as URIs (file:// here; s3:// goes through the same
    pyarrow file systems): the same results as local paths."""
    out, _ = sharded
    store = tmp_path / "store"
    (store / "logs").mkdir(parents=True)
    (store / "logs" / "query.mcap").write_bytes((SAMPLE / "query.mcap").read_bytes())
    uri = store.as_uri()
    shards = cray.index(SAMPLE / "reference.mcap", PIPELINE, f"{uri}/map/reference.camaldb", shards=2, actors=1,
                        output=out)
    assert shards == [f"{uri}/map/reference-0{i}-of-02.camaldb" for i in range(2)]
    assert all((store / "map" / f"reference-0{i}-of-02.camaldb").is_file() for i in range(2))
    got = cray.match_logs([f"{uri}/logs/query.mcap"], shards, PIPELINE, f"{uri}/results", actors=1, split="logs",
                          output=out)
    local = cray.match_logs([SAMPLE / "query.mcap"], [store / "map" / Path(s).name for s in shards], PIPELINE,
                            tmp_path / "local", actors=1, split="logs", output=out)
    assert list(got) == [f"{uri}/logs/query.mcap"]
    assert (store / "results" / "query" / "matches.csv").read_bytes() == \
        (tmp_path / "local" / "query" / "matches.csv").read_bytes()
    assert got[f"{uri}/logs/query.mcap"]["recall_at"] == local[str(SAMPLE / "query.mcap")]["recall_at"]


def test_the_ray_extra_brings_what_camal_ray_needs():
    """`pip install "./python[ray]"` must be enough for camal.ray: Ray Data's MCAP reader
    imports `mcap`, its path resolution `aiohttp` (issue 32, item 17: the extra lacked mcap,
    and camal.ray failed at once in a fresh venv)."""
    import importlib.metadata
    import re

    reqs = importlib.metadata.requires("camal") or []
    ray_extra = {re.split(r"[ \[<>=;!~]", r, maxsplit=1)[0] for r in reqs if re.search(r"extra\s*==\s*.ray.", r)}
    assert {"ray", "aiohttp", "mcap"} <= ray_extra, reqs
