"""Ray Data integration: camal's encoder over a cluster, on logs that Ray reads.

Ray does the distribution; camal does the work. `encode_logs` reads MCAP logs with
`ray.data.read_mcap` (topic pushdown) and encodes every image message in a
`map_batches` actor pool, one pipeline (model, codebook) per actor, one frame per core.
`match_logs` matches the encoded query logs against a map given as one database or as
its shards (`camal index --shards N`), merging each query's top K across shards
exactly, so the answers are those of `camal match --no-sequence` on the same log.

Needs Ray Data (`pip install "ray[data]"`). On a cluster, the pipeline file, its model
and its codebook must be readable on every node (a shared file system, or a pipeline
that names its codebook file): the codebook is trained once, on the driver, before any
actor starts.
"""

from __future__ import annotations

import os
from typing import Iterable, Optional, Sequence, Union

import numpy as np

import camal

PathLike = Union[str, "os.PathLike[str]"]

#: The image message types camal decodes (schema names as MCAP logs give them).
IMAGE_SCHEMAS = frozenset(
    {
        "sensor_msgs/msg/Image",
        "sensor_msgs/Image",
        "sensor_msgs/msg/CompressedImage",
        "sensor_msgs/CompressedImage",
        "foxglove.RawImage",
        "foxglove.CompressedImage",
    }
)


def _ray():
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError('camal.ray needs Ray Data: pip install "ray[data]"') from e
    return ray


class _Encode:
    """A `map_batches` actor: one pipeline, loaded once, encoding one frame at a time on
    one core (the pool gives the parallelism)."""

    def __init__(self, pipeline: str, overrides: dict):
        self.encoder = camal.Pipeline.load(pipeline, **overrides).encoder(threads=1)

    def __call__(self, batch: dict) -> dict:
        # Fault injection for the tests: the first actor to find this file removes it
        # and dies mid-batch, as a killed worker would.
        crash = os.environ.get("CAMAL_RAY_CRASH_ONCE")
        if crash:
            try:
                os.remove(crash)
            except FileNotFoundError:
                pass
            else:
                os._exit(1)
        images = [
            camal.decode_image(s, m, bytes(d), e)
            for s, m, d, e in zip(batch["schema_name"], batch["message_encoding"], batch["data"], batch["schema_encoding"])
        ]
        return {
            "path": batch["path"],
            "topic": batch["topic"],
            "log_time": batch["log_time"],
            "descriptor": self.encoder.encode(images),
        }


def encode_logs(
    paths: Union[PathLike, Sequence[PathLike]],
    pipeline: PathLike,
    topics: Optional[Iterable[str]] = None,
    *,
    actors: Optional[int] = None,
    batch_size: int = 16,
    **overrides,
):
    """A Ray Dataset of the logs' image messages, encoded: columns `path`, `topic`,
    `log_time` (ns) and `descriptor` (float32, the pipeline's dimensions).

    `topics` selects channels (pushed down to the reader; default: every image
    channel). `actors`: the size of the encoding pool (default: the cluster's CPUs less
    one).
    Keyword arguments override the pipeline file as `camal.Pipeline.load` does. The
    rows come in no particular order: `collect` sorts them into traverses.
    """
    ray = _ray()
    paths = [str(p) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]
    # Train (or load) the codebook once, here, so the actors only read it.
    camal.Pipeline.load(pipeline, **overrides).encoder(threads=1)
    # Reading is I/O: a fifth of a CPU per read task, so that reads still run while the
    # encoding actors hold (nearly) every core.
    ds = ray.data.read_mcap(
        paths, topics=set(topics) if topics else None, include_paths=True, ray_remote_args={"num_cpus": 0.2}
    )
    ds = ds.filter(lambda row: row["schema_name"] in IMAGE_SCHEMAS)
    if actors is None:
        # A core is left to the reads (Ray Data lists and reads files in tasks of its
        # own, which must find a CPU free while the actors run).
        actors = max(1, int(ray.cluster_resources().get("CPU", 1)) - 1)
    return ds.map_batches(
        _Encode,
        fn_constructor_kwargs={"pipeline": str(pipeline), "overrides": overrides},
        batch_size=batch_size,
        batch_format="numpy",
        concurrency=actors,
        # One frame per core; 0.9 of a CPU each leaves room for the read tasks (with
        # whole CPUs the actors would take every core and the reads never run).
        num_cpus=0.9,
        # An actor that dies (a node lost, a worker killed) is restarted and its batch
        # retried: the dataset still comes out complete.
        max_restarts=-1,
        max_task_retries=-1,
    )


def collect(ds) -> dict:
    """The encoded rows of `encode_logs`, per log (path) in log-time order, as the CLI
    reads a log's frames: `{path: (log_times int64 (N,), descriptors float32 (N, D))}`."""
    by_path: dict = {}
    for batch in ds.iter_batches(batch_format="numpy", batch_size=None):
        for p, t, d in zip(batch["path"], batch["log_time"], batch["descriptor"]):
            by_path.setdefault(str(p), []).append((int(t), d))
    out = {}
    for p, rows in by_path.items():
        rows.sort(key=lambda r: r[0])
        out[p] = (np.array([t for t, _ in rows], np.int64), np.stack([d for _, d in rows]).astype(np.float32))
    return out


def search_shards(shards: Sequence["camal.Database"], queries: np.ndarray, k: int = 10):
    """Each query's `k` best references over the shards of one map, merged exactly:
    the same indices and scores as one database holding every shard's rows (ties go to
    the lower reference index, as in one database)."""
    found = [db.search(queries, k=k) for db in shards]
    idx = np.concatenate([f[0] for f in found], axis=1)
    sc = np.concatenate([f[1] for f in found], axis=1)
    k = min(k, idx.shape[1])
    order = np.lexsort((idx, -sc), axis=1)[:, :k]
    return np.take_along_axis(idx, order, axis=1), np.take_along_axis(sc, order, axis=1)


def match_logs(
    query_paths: Union[PathLike, Sequence[PathLike]],
    databases: Union[PathLike, Sequence[PathLike]],
    pipeline: PathLike,
    k: int = 10,
    topics: Optional[Iterable[str]] = None,
    **kwargs,
) -> dict:
    """Encodes the query logs on the cluster (`encode_logs`) and matches each against
    the map (`databases`: one database file or its shards), merging the shards' top K
    exactly. Returns `{path: (indices (N, k), scores (N, k))}`, queries in log-time
    order: `camal match --no-sequence`'s `top_references` and `top_scores`."""
    shards = [camal.Database.open(p) for p in ([databases] if isinstance(databases, (str, os.PathLike)) else databases)]
    encoded = collect(encode_logs(query_paths, pipeline, topics, **kwargs))
    return {p: search_shards(shards, d, k) for p, (_, d) in encoded.items()}
