"""A fleet on one machine: several drive logs made from the sample logs (repeated, cut
and shifted in time), matched on a local Ray cluster against a map in two shards, and
the same logs through `camal match`, for the distribution's overhead.

    pip install "./python[ray]"
    cargo build --release
    python examples/ray_fleet.py [--logs 12 --repeat 3] [--actors 2] [--split logs|frames]

It prints both runs' frames per second (in all and per actor) and whether every log's
matches.csv is the same.

On a real cluster, start Ray there (KubeRay, or `ray up cluster.yaml`), pass the logs'
URIs (s3://bucket/drive-*.mcap: read_mcap reads them in place) and a pipeline, model
and codebook every node can read, and drop the local `camal match` comparison.
"""

import argparse
import random
import subprocess
import tempfile
import time
from pathlib import Path

import ray
from mcap.reader import make_reader
from mcap.writer import Writer

import camal.ray

REPO = Path(__file__).resolve().parents[1]
CLI = REPO / "target" / "release" / "camal"
PIPELINE = REPO / "pipelines" / "sample.toml"


def make_logs(out: Path, n: int, repeat: int = 2, seed: int = 7) -> list:
    """`n` logs of the sample query drive: each a random stretch of it (cut), repeated
    `repeat` times, shifted to its own start time."""
    with open(REPO / "sample_logs" / "query.mcap", "rb") as f:
        # The camera's messages (the sample log also carries GNSS and odometry).
        msgs = [m for m in make_reader(f).iter_messages(log_time_order=True) if m[1].topic == "/camera/image/compressed"]
    rng = random.Random(seed)
    logs = []
    for i in range(n):
        a = rng.randrange(0, len(msgs) // 3)
        b = rng.randrange(2 * len(msgs) // 3, len(msgs))
        stretch = msgs[a:b] * repeat
        shift = rng.randrange(1, 10**6) * 10**9
        path = out / f"drive-{i:02}.mcap"
        with open(path, "wb") as f:
            w = Writer(f)
            w.start()
            s = stretch[0][0]
            sid = w.register_schema(s.name, s.encoding, s.data)
            cid = w.register_channel(stretch[0][1].topic, stretch[0][1].message_encoding, sid)
            step = 100_000_000
            for k, (_, _, m) in enumerate(stretch):
                t = shift + k * step
                w.add_message(cid, log_time=t, data=m.data, publish_time=t, sequence=k)
            w.finish()
        logs.append(path)
    return logs


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=2, help="times each log repeats its stretch of the drive")
    ap.add_argument("--actors", type=int, default=None, help="encoding actors (default: one per CPU)")
    ap.add_argument("--cpus", type=int, default=None, help="logical CPUs of the local cluster")
    ap.add_argument("--split", choices=["logs", "frames"], default=None,
                    help="how camal.ray spreads the work (default: its own choice)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="camal-fleet-"))
    logs = make_logs(work, args.logs, repeat=args.repeat)
    frames = 0
    for p in logs:
        with open(p, "rb") as f:
            frames += sum(1 for _ in make_reader(f).iter_messages())
    # The map, by camal index into its own directory (the codebook is cached there).
    subprocess.run([CLI, "index", PIPELINE, "--output", work / "map", "--shards", "2"], check=True,
                   capture_output=True)
    shards = sorted((work / "map").glob("reference-*-of-02.camaldb"))

    # camal match, one log after the other, every output written (no Rerun recording).
    t = time.perf_counter()
    for p in logs:
        d = work / "cli" / p.stem
        d.mkdir(parents=True)
        for f in (work / "map").glob("codebook.safetensors"):
            (d / f.name).write_bytes(f.read_bytes())
        subprocess.run([CLI, "match", PIPELINE, "--query", p, "--output", d, "--no-rerun",
                        *sum((["--database", s] for s in shards), [])], check=True, capture_output=True)
    cli_s = time.perf_counter() - t

    ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
    actors = args.actors or max(1, int(ray.cluster_resources()["CPU"]))  # camal.ray's default
    t = time.perf_counter()
    summaries = camal.ray.match_logs(logs, shards, PIPELINE, work / "ray", actors=actors, split=args.split,
                                     output=work / "map")
    ray_s = time.perf_counter() - t
    assert sum(s["queries"] for s in summaries.values()) == frames
    same = all((work / "ray" / p.stem / "matches.csv").read_bytes() == (work / "cli" / p.stem / "matches.csv").read_bytes()
               for p in logs)
    print(f"{len(logs)} logs, {frames} frames, map of {sum(len(camal.Database.open(s)) for s in shards)} references "
          f"in 2 shards; outputs in {work}")
    print(f"camal match, one log after the other: {frames / cli_s:7.1f} frames/s ({cli_s:.1f} s)")
    print(f"camal.ray, {actors} actors, split {args.split or 'default'}: {frames / ray_s:7.1f} frames/s ({ray_s:.1f} s), "
          f"{frames / ray_s / actors:.1f} per actor")
    print(f"ray / cli throughput: {cli_s / ray_s:.2f}; every matches.csv equal: {same}")


if __name__ == "__main__":
    main()
