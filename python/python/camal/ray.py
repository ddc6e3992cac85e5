"""Ray Data integration: camal's encoder over a cluster, on logs that Ray reads.

Ray does the distribution; camal does the work.

- `encode_logs` reads MCAP logs with `ray.data.read_mcap` (topic pushdown) and image
  folders with `ray.data.read_binary_files`, and encodes every image in a `map_batches`
  actor pool: one pipeline (model, codebook) per actor, one frame per core.
- `index` writes the encoded reference logs as a map, one database or shards, as
  `camal index --shards N` does.
- `match_logs` matches each encoded query log against a map (one database or its
  shards), in a task per log: exact scores over every shard merged into each query's
  top K, the sequence stage in frame order, and the log's `matches.csv`,
  `results.mcap` and `summary.json`, as `camal match --query LOG` writes them.

Folders are read as bytes and decoded by camal (`decode_image_file`), not by
`ray.data.read_images`: Pillow's JPEG decoder does not give the CLI's pixels, and the
descriptors must be the CLI's.

Needs Ray Data and the MCAP reader: install the package as `pip install "./python[ray]"`. Paths may be object-store URIs (`s3://...`,
`gs://...`): logs are read in place, maps and results go through a local copy
(`pyarrow.fs`). On a cluster, the pipeline file, its model and its codebook must be
readable on every node (a shared file system, or a pipeline that names its codebook
file): the codebook is trained once, on the driver, before any actor starts.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from typing import Dict, Iterable, List, NamedTuple, Optional, Sequence, Union

import numpy as np

import camal

PathLike = Union[str, "os.PathLike[str]"]

#: The image message types camal decodes (schema names as MCAP logs give them), from
#: the Rust library.
IMAGE_SCHEMAS = frozenset(camal.IMAGE_SCHEMAS)

#: The file types of an image folder (as the CLI lists them), from the Rust library.
IMAGE_EXTENSIONS = list(camal.IMAGE_EXTENSIONS)

# A folder's rows carry this schema name, so the actors tell them from messages.
_FILE = "camal/image-file"


def _ray():
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError('camal.ray needs Ray Data: install camal as pip install "camal[ray]" (from the repository: "./python[ray]")') from e
    return ray


def _is_uri(p: str) -> bool:
    return "://" in p


def _norm(p: PathLike) -> str:
    """A log's key: an absolute local path (as Ray's readers name it) or the URI."""
    p = os.fspath(p)
    return p if _is_uri(p) else os.path.abspath(p)


def _listify(paths) -> List[str]:
    return [_norm(p) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]


def _is_log(p: str) -> bool:
    return p.lower().endswith(".mcap") or (not _is_uri(p) and os.path.isfile(p))


class EncodedLog(NamedTuple):
    """One log's frames as the CLI streams them: in log-time order (folders: file-name
    order). `log_times` are ns (a folder's frames: their index, as the CLI stamps
    them); `stage_times` are the encoder's ms per frame (cnn, regions, vlad);
    `attention` each frame's heatmap (JPEG bytes) as results.mcap carries it."""

    log_times: np.ndarray
    descriptors: np.ndarray
    topics: List[str]
    stage_times: np.ndarray
    attention: List[bytes]


def _fault_injection():
    """For the tests: the first actor to find the file `CAMAL_RAY_CRASH_ONCE` names
    removes it and dies mid-batch, as a killed worker would."""
    crash = os.environ.get("CAMAL_RAY_CRASH_ONCE")
    if crash:
        try:
            os.remove(crash)
        except FileNotFoundError:
            pass
        else:
            os._exit(1)


class _Encode:
    """A `map_batches` actor: one pipeline, loaded once, encoding one frame at a time on
    one core (the pool gives the parallelism)."""

    def __init__(self, pipeline: str, overrides: dict):
        self.encoder = camal.Pipeline.load(pipeline, **overrides).encoder(threads=1)

    def __call__(self, batch: dict) -> dict:
        _fault_injection()
        keep = [i for i, s in enumerate(batch["schema_name"]) if s in IMAGE_SCHEMAS or s == _FILE]
        images = []
        for i in keep:
            data = batch["data"][i]
            if batch["schema_name"][i] == _FILE:
                images.append(camal.decode_image_file(data, str(batch["topic"][i])))
            else:
                images.append(
                    camal.decode_image(
                        batch["schema_name"][i], batch["message_encoding"][i], data, batch["schema_encoding"][i]
                    )
                )
        if images:
            out = self.encoder.encode(images, details=True)
        else:
            out = {"descriptors": np.zeros((0, self.encoder.dim), np.float32), "stage_times": np.zeros((0, 3)),
                   "attention": []}
        return {
            "path": batch["path"][keep],
            "topic": batch["topic"][keep],
            "log_time": batch["log_time"][keep],
            "descriptor": out["descriptors"],
            "stage_times": out["stage_times"],
            "attention": np.array(out["attention"], dtype=object),
        }


def _as_messages(batch: dict) -> dict:
    """A folder's files as rows shaped like `read_mcap`'s (topic: the file name)."""
    n = len(batch["path"])
    return {
        "path": np.array([os.path.dirname(p) for p in batch["path"]], dtype=object),
        "topic": np.array([os.path.basename(p) for p in batch["path"]], dtype=object),
        # No clock (a log time is never negative): stamped by position, as the CLI does.
        "log_time": np.full(n, -1, np.int64),
        "schema_name": np.array([_FILE] * n, dtype=object),
        "schema_encoding": np.array([""] * n, dtype=object),
        "message_encoding": np.array([""] * n, dtype=object),
        "data": batch["bytes"],
    }


_COLUMNS = ["path", "topic", "log_time", "schema_name", "schema_encoding", "message_encoding", "data"]


def _select(table):
    return table.select(_COLUMNS)


def encode_logs(
    paths: Union[PathLike, Sequence[PathLike]],
    pipeline: PathLike,
    topics: Optional[Iterable[str]] = None,
    *,
    actors: Optional[int] = None,
    batch_size: int = 16,
    **overrides,
):
    """A Ray Dataset of the logs' images, encoded: columns `path` (the log or folder),
    `topic` (a folder's: the file name), `log_time` (ns; a folder's: -1), `descriptor`
    (float32, the pipeline's dimensions), `stage_times` (ms: cnn, regions, vlad) and
    `attention` (the heatmap, JPEG bytes).

    `paths`: MCAP logs and image folders, local or object-store URIs. `topics` selects
    channels (pushed down to the reader; default: every image channel). `actors`: the
    size of the encoding pool (default: one actor per CPU of the cluster). Keyword arguments
    override the pipeline file as `camal.Pipeline.load` does. The rows come in no
    particular order: `collect` sorts them into traverses.
    """
    ray = _ray()
    paths = _listify(paths)
    # Train (or load) the codebook once, here, so the actors only read it.
    camal.Pipeline.load(pipeline, **overrides).encoder(threads=1)
    logs = [p for p in paths if _is_log(p)]
    folders = [p for p in paths if not _is_log(p)]
    parts = []
    # Reading is I/O: a fifth of a CPU per read task, so that reads still run while the
    # encoding actors hold (nearly) every core.
    read_args = {"num_cpus": 0.2}
    if logs:
        ds = ray.data.read_mcap(
            logs, topics=set(topics) if topics else None, include_paths=True, **read_args
        )
        # The columns the actors read (a map of its own would need a whole CPU: this
        # one takes the read's share and is fused into the read tasks).
        parts.append(ds.map_batches(_select, batch_format="pyarrow", **read_args))
    if folders:
        ds = ray.data.read_binary_files(
            folders, include_paths=True, file_extensions=IMAGE_EXTENSIONS, **read_args
        )
        parts.append(ds.map_batches(_as_messages, batch_format="numpy", **read_args))
    if not parts:
        raise ValueError("no logs or folders given")
    ds = parts[0] if len(parts) == 1 else parts[0].union(*parts[1:])
    cpus = ray.cluster_resources().get("CPU", 1)
    if actors is None:
        # One actor per CPU: each encodes one frame at a time on one core.
        actors = max(1, int(cpus))
    # The actors are started first and hold their CPUs for the whole run; Ray Data's
    # file listing needs a whole CPU of its own and the reads a fifth each. The actors
    # ask for what is left (logical CPUs: each still keeps a core busy), or the
    # listing would wait for them forever.
    per_actor = min(0.9, max(0.05, (cpus - 1.2) / actors))
    return ds.map_batches(
        _Encode,
        fn_constructor_kwargs={"pipeline": os.fspath(pipeline), "overrides": overrides},
        batch_size=batch_size,
        batch_format="numpy",
        concurrency=actors,
        num_cpus=per_actor,
        # An actor that dies (a node lost, a worker killed) is restarted and its batch
        # retried: the dataset still comes out complete.
        max_restarts=-1,
        max_task_retries=-1,
    )


def _sorted_log(rows: dict) -> EncodedLog:
    """One log's rows in the CLI's frame order: log time (a folder: file name)."""
    topics = [str(t) for t in rows["topic"]]
    order = camal.frame_order([int(t) for t in rows["log_time"]], topics)
    folder = len(order) > 0 and int(np.min(rows["log_time"])) < 0
    times = np.arange(len(order), dtype=np.int64) if folder else np.asarray(rows["log_time"], np.int64)[order]
    return EncodedLog(
        times,
        np.ascontiguousarray(np.asarray(rows["descriptor"], np.float32)[order]),
        [topics[i] for i in order],
        np.asarray(rows["stage_times"], np.float64)[order],
        [bytes(rows["attention"][i]) for i in order],
    )


def collect(ds) -> Dict[str, EncodedLog]:
    """The encoded rows of `encode_logs` on the driver, per log (path) in frame order,
    as the CLI reads a log's frames."""
    keys = ("topic", "log_time", "descriptor", "stage_times", "attention")
    parts: dict = {}
    for batch in ds.iter_batches(batch_format="numpy", batch_size=None):
        paths = batch["path"].astype(str)
        for p in np.unique(paths):
            m = paths == p
            parts.setdefault(str(p), []).append({k: batch[k][m] for k in keys})
    return {p: _sorted_log({k: np.concatenate([c[k] for c in chunks]) for k in keys}) for p, chunks in parts.items()}


def _staged(uri: str):
    """A local directory standing for `uri` (itself when local), and a function that
    uploads what was written there (a no-op when local)."""
    if not _is_uri(uri):
        os.makedirs(uri, exist_ok=True)
        return uri, lambda: None
    import pyarrow.fs as pafs

    local = tempfile.mkdtemp(prefix="camal-")

    def upload():
        fs, root = pafs.FileSystem.from_uri(uri)
        fs.create_dir(root, recursive=True)
        for name in sorted(os.listdir(local)):
            # Not the output directory's lock file: it means nothing elsewhere.
            if name.startswith(".") or not os.path.isfile(os.path.join(local, name)):
                continue
            with open(os.path.join(local, name), "rb") as src, fs.open_output_stream(f"{root}/{name}") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
        shutil.rmtree(local, ignore_errors=True)

    return local, upload


def _fetched(paths: Sequence[str]) -> List[str]:
    """Local copies of the object-store files among `paths` (local ones as they are),
    downloaded once per version (URI, size, modification time) on each node."""
    import hashlib

    out = []
    for p in paths:
        if not _is_uri(p):
            out.append(p)
            continue
        import pyarrow.fs as pafs

        fs, path = pafs.FileSystem.from_uri(p)
        info = fs.get_file_info(path)
        if info.type != pafs.FileType.File:
            raise camal.CamalError(f"{p}: no such map file")
        key = hashlib.sha256(f"{p}|{info.size}|{info.mtime_ns}".encode()).hexdigest()[:16]
        local = os.path.join(tempfile.gettempdir(), "camal-maps", key, os.path.basename(path))
        if not os.path.exists(local):
            os.makedirs(os.path.dirname(local), exist_ok=True)
            part = f"{local}.{os.getpid()}.part"
            with fs.open_input_stream(path) as src, open(part, "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
            # The index beside it, when there is one (a map with [index]); each file is
            # renamed into place whole, so concurrent workers never read half of one.
            ipath = path.rsplit(".", 1)[0] + ".camalidx"
            if fs.get_file_info(ipath).type == pafs.FileType.File:
                ilocal = local.rsplit(".", 1)[0] + ".camalidx"
                ipart = f"{ilocal}.{os.getpid()}.part"
                with fs.open_input_stream(ipath) as src, open(ipart, "wb") as dst:
                    shutil.copyfileobj(src, dst, 1 << 20)
                os.replace(ipart, ilocal)
            os.replace(part, local)
        out.append(local)
    return out


def index(
    paths: Union[PathLike, Sequence[PathLike]],
    pipeline: PathLike,
    map_path: PathLike,
    shards: int = 1,
    topics: Optional[Iterable[str]] = None,
    **kwargs,
) -> List[str]:
    """Encodes reference logs on the cluster and writes them as a map at `map_path`
    (a `.camaldb` path, local or an object-store URI): one database, or `shards` files
    beside it (`NAME-00-of-04.camaldb`, ...) with their indexes when the pipeline has
    `[index]`; what `camal index --shards N` writes for the same log. Several logs make
    one map, in the order given, as `camal index --append` would. Returns the files."""
    overrides = {k: v for k, v in kwargs.items() if k not in ("actors", "batch_size")}
    logs = _listify(paths)
    encoded = collect(encode_logs(logs, pipeline, topics, **kwargs))
    missing = [p for p in logs if p not in encoded]
    if missing:
        raise camal.CamalError(f"{missing[0]}: no image frames (topics {sorted(topics) if topics else 'all'})")
    desc, stamps, names, indices, offset = [], [], [], [], 0
    for p in logs:
        e = encoded[p]
        desc.append(e.descriptors)
        stamps.extend(e.log_times.tolist())
        names.extend(e.topics)
        indices.extend(range(offset, offset + len(e.topics)))
        offset += len(e.topics)
    target = os.fspath(map_path)
    if _is_uri(target):
        parent, name = target.rsplit("/", 1)
    else:
        parent, name = os.path.dirname(os.path.abspath(target)), os.path.basename(target)
    local_dir, upload = _staged(parent)
    written = camal.Pipeline.load(pipeline, **overrides).write_map(
        os.path.join(local_dir, name),
        np.concatenate(desc),
        stamps,
        names=names,
        frame_indices=indices,
        shards=shards,
    )
    upload()
    return [f"{parent}/{os.path.basename(w)}" if _is_uri(target) else os.fspath(w) for w in written]


def search_shards(shards: Sequence["camal.Database"], queries: np.ndarray, k: int = 10):
    """Each query's `k` best references over the shards of one map, merged exactly:
    the same indices and scores as one database holding every shard's rows (ties go to
    the lower reference index, as in one database). `camal.search_shards`."""
    return camal.search_shards(list(shards), np.ascontiguousarray(queries, np.float32), k)


def _results_dirs(logs: Sequence[str], output: str) -> Dict[str, str]:
    """`results/NAME` per log (NAME: the file or folder name less `.mcap`; `NAME-2`, ...
    when two logs share one)."""
    seen: Dict[str, int] = {}
    out = {}
    for p in logs:
        name = os.path.basename(p.rstrip("/"))
        name = name[: -len(".mcap")] if name.lower().endswith(".mcap") else name
        seen[name] = seen.get(name, 0) + 1
        out[p] = f"{output.rstrip('/')}/{name}" + (f"-{seen[name]}" if seen[name] > 1 else "")
    return out


def _match_log(group: dict, pipeline: str, overrides: dict, databases: List[str], results: Dict[str, str]) -> dict:
    """A `map_groups` task: one query log's frames, matched and written."""
    log = _sorted_log(group)
    path = str(group["path"][0])
    local, upload = _staged(results[path])
    summary = camal.Pipeline.load(pipeline, **overrides).match_encoded(
        path,
        log.descriptors,
        log.log_times.tolist(),
        local,
        databases=_fetched(databases),
        names=log.topics,
        times=log.stage_times,
        attention=log.attention,
    )
    upload()
    import json

    return {"path": np.array([path], dtype=object), "summary": np.array([json.dumps(summary)], dtype=object)}


def _local_log(p: str) -> str:
    """A local path of a log (an object-store log downloaded into a temporary file)."""
    if not _is_uri(p):
        return p
    import pyarrow.fs as pafs

    fs, path = pafs.FileSystem.from_uri(p)
    local = os.path.join(tempfile.mkdtemp(prefix="camal-log-"), os.path.basename(path))
    if fs.get_file_info(path).type == pafs.FileType.Directory:
        pafs.copy_files(p, local)
    else:
        with fs.open_input_stream(path) as src, open(local, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
    return local


class _MatchLogs:
    """A `map_batches` actor for whole logs: each row a log, run through the CLI's own
    streaming pipeline (`Pipeline.match_log`) on one core."""

    def __init__(self, pipeline: str, overrides: dict, databases: List[str], results: Dict[str, str]):
        self.pipeline = camal.Pipeline.load(pipeline, **overrides)
        self.databases = _fetched(databases)
        self.results = results

    def __call__(self, batch: dict) -> dict:
        _fault_injection()
        import json

        out = []
        for path in batch["path"]:
            path = str(path)
            local, upload = _staged(self.results[path])
            log = _local_log(path)
            summary = self.pipeline.match_log(log, local, databases=self.databases, cores=1)
            upload()
            if log != path:
                shutil.rmtree(os.path.dirname(log), ignore_errors=True)
            out.append(json.dumps(summary))
        return {"path": batch["path"], "summary": np.array(out, dtype=object)}


def _size(p: str) -> int:
    if _is_uri(p):
        return 0
    if os.path.isdir(p):
        return sum(e.stat().st_size for e in os.scandir(p) if e.is_file())
    return os.path.getsize(p)


def match_logs(
    query_paths: Union[PathLike, Sequence[PathLike]],
    databases: Union[PathLike, Sequence[PathLike]],
    pipeline: PathLike,
    results: PathLike,
    topics: Optional[Iterable[str]] = None,
    *,
    split: Optional[str] = None,
    actors: Optional[int] = None,
    batch_size: int = 16,
    **overrides,
) -> Dict[str, dict]:
    """Matches query logs (MCAP logs or image folders, local or URIs) against a map
    (`databases`: one database file or its shards, local or URIs) on the cluster, and
    writes each log's `matches.csv`, `results.mcap` and `summary.json` to
    `results/NAME/` (NAME: the log's file name less `.mcap`): what
    `camal match --query LOG` writes, its timing figures aside. Returns each log's
    summary (summary.json's contents).

    `split` says how the work is spread:

    - `"logs"`: a log per task, in a pool of actors, each running camal's own streaming
      pipeline on one core. No frame leaves its actor: the least overhead, when there
      are at least as many logs as actors.
    - `"frames"`: every log's frames spread over the actors (`encode_logs`, batches
      of `batch_size`), then a task per log (grouped by log) matches its frames in order:
      exact scores on every shard merged into each query's top K, the sequence stage,
      the outputs. For a few long logs on many cores.

    The default is `"logs"` when there are at least as many logs as actors, else
    `"frames"`. `actors`: the pool's size (default: one per CPU). Other keyword
    arguments override the pipeline file. With `topics`, only those channels are read."""
    import json

    logs = _listify(query_paths)
    dbs = _listify(databases)
    dirs = _results_dirs(logs, _norm(results))
    ray = _ray()
    cpus = ray.cluster_resources().get("CPU", 1)
    if actors is None:
        actors = max(1, int(cpus))
    if split is None:
        split = "logs" if len(logs) >= actors else "frames"
    if split == "logs":
        if topics:
            overrides = {**overrides, "topics": list(topics)}
        # Train (or load) the codebook once, here, so the actors only read it.
        camal.Pipeline.load(pipeline, **overrides).encoder(threads=1)
        # The longest logs first, so that the last one to finish is a short one.
        order = sorted(logs, key=_size, reverse=True)
        done = ray.data.from_items([{"path": p} for p in order], override_num_blocks=len(order)).map_batches(
            _MatchLogs,
            fn_constructor_kwargs={"pipeline": os.fspath(pipeline), "overrides": overrides, "databases": dbs,
                                   "results": dirs},
            batch_size=1,
            batch_format="numpy",
            concurrency=min(actors, len(logs)),
            num_cpus=min(0.9, max(0.05, (cpus - 1.2) / actors)),
            max_restarts=-1,
            max_task_retries=-1,
        )
        return _summaries(done, logs, topics)
    if split != "frames":
        raise ValueError(f'split must be "logs" or "frames", not {split!r}')
    selecting = sorted(k for k in ("every", "start", "end", "stamp") if k in overrides)
    if selecting:
        # Ray's reader gives every message by log time; the CLI's selections are its own.
        raise ValueError(f"{', '.join(selecting)}: only with split=\"logs\" (the CLI's reader selects the frames)")
    ds = encode_logs(logs, pipeline, topics, actors=actors, batch_size=batch_size, **overrides)
    done = ds.groupby("path", num_partitions=len(logs)).map_groups(
        _match_log,
        batch_format="numpy",
        fn_kwargs={"pipeline": os.fspath(pipeline), "overrides": overrides, "databases": dbs, "results": dirs},
        num_cpus=1,
    )
    return _summaries(done, logs, topics)


def _summaries(done, logs: Sequence[str], topics) -> Dict[str, dict]:
    import json

    out = {str(row["path"]): json.loads(row["summary"]) for row in done.take_all()}
    for p in logs:
        if p not in out:
            raise camal.CamalError(f"{p}: no image frames (topics {sorted(topics) if topics else 'all'})")
    return out
