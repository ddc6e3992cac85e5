#!/usr/bin/env python3
"""Peer benchmark: camal's stages beside the best Python tools, on this machine, in one run.

What it measures. The same networks with the same weights as camal (the embedded
EfficientNet-Lite0 cut at b10.dw, and the HybridNet architecture with the seeded random
weights `camal bench` times) are translated into ONNX graphs and run with onnxruntime and
with OpenCV DNN. The region, VLAD and matching stages are run in numpy and scikit-image the
way the reference code did (METHOD.md 1.3-1.6), plus a vectorised version of the regions
(one skimage labelling call for all channels, the rest numpy). `camal bench --json --quick
--no-stream` runs as a subprocess of this script on the same frames, so every row of the
tables puts a peer's time beside camal's, measured in the same run on the same machine.
The HybridNet weights come from `camal model export-bench`, which the script runs itself
(writing target/peer/hybridnet-bench.safetensors).

Setup and run (from the repository root):

    python3 -m venv target/peer-venv && target/peer-venv/bin/pip install -r tools/peer-requirements.txt
    cargo build --release
    target/peer-venv/bin/python tools/peer_bench.py [--frames 40] [--json out.json] [--camal target/release/camal]

After the peers, `camal bench` runs a second time, and the report gives camal's CNN
before and after beside onnxruntime's (the tables use the first run): this machine's speed
drifts by the minute, and the bracket shows by how much during the run. Then come
`--rounds` - 1 more rounds (5 in all by default) of the CNN peers alone, each followed by
camal bench again: the report's alternated figures set the median of the peers' rounds
against the median of camal's runs, so that a slow or a fast stretch of the machine falls
on both sides alike, and give each round's ratio against the camal runs before and after.
camal bench also measures where the host has the two cores (a cache line's round trip
between them, before and after its CNN figures: about 75 ns where they share a cache,
350-450 ns where the host put them apart, which makes every 2-thread pass, camal's and
onnxruntime's, about a third slower; about 30 ns where they are two hardware threads of
one core, and a 2-thread pass then gains almost nothing), and the script asks `camal bench
--core-round-trip` the same before and after each peer round; the report names each
run's and round's placement ("moved" where before and after disagree) and also sets the
rounds of each placement against the camal runs of the same one.

Options: --frames N frames timed per stage (after 3 warm-up frames; camal's bench gets the
same N), --reference-frames M frames for the slow scikit-image reference regions (default 3),
--json FILE writes every figure and check, --markdown also prints the tables as Markdown
(for the README), --camal PATH the camal binary, --rounds R rounds of the CNN comparison.

Fairness rules. Each peer gets at most 2 threads (cv2.setNumThreads(2); onnxruntime
intra_op_num_threads=2, inter_op_num_threads=1), OpenBLAS keeps its default (one thread per
core), and nothing runs concurrently: camal first, then the peers one after another. The CNN
rows time only the network forward on input tensors prepared beforehand, one frame after
another, for the peers and for camal alike (camal bench's `forward`). The preparation has
its own row, and the row "CNN with its input" sets camal's M_f (resize, normalisation,
forward pass and copying out of the two layers, timed inside the encoder between the
other stages, as t_e sums it) beside the fastest peer's forward plus the resize. Frames are camal bench's: every third JPEG of sample_logs/query/
(192x144 RGB), the first N of them. The machine may be shared: run it when nothing else
does, and compare figures from one run only.

Checks printed before the tables (and stored in the JSON):
  * the ONNX graphs pass onnx.checker; every layer's shape equals `camal model inspect`'s;
  * the two CNN peers agree (max |a - b| / max |a| < 1e-3 over all frames and both layers);
  * on the default model both peers match tests/fixtures/cnn_reference.json, the float64
    upstream forward pass camal's own tests compare against, at camal's tolerance;
  * the skimage reference regions and the vectorised regions reproduce the golden vectors
    in ../shared/golden/ (regions_small, regions_edge, regions_layer) and each other on real
    features, and the numpy VLAD reproduces golden/vlad.json (skipped when ../shared/ is
    missing);
  * the mean region count per layer on the same frames, beside camal bench's: an indirect
    check that the peers' features are camal's (JPEG decoding and resize differ slightly).
"""

import argparse
import json
import os
import platform
import struct
import subprocess
import sys
import time

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import skimage
import skimage.measure
from onnx import TensorProto, helper, numpy_helper

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(ROOT), "shared")
THREADS = 2
WARM = 3
N_REGIONS = 300
WORDS = 128
REFERENCES = 1622  # the paper's R, as camal bench uses
AGREE_TOL = 1e-3
NEAR_NS = 150  # a cache line's round trip below this: the two cores share a cache
ONE_CORE_NS = 50  # and below this: they are two hardware threads of one core

# The two configurations camal bench times, with the pipeline settings camal uses for them
# (pipelines/camal.toml, pipelines/camal-hybridnet.toml).
NETWORKS = [
    {"key": "default", "title": "EfficientNet-Lite0 (camal default model), b9.dw + b10.dw",
     "path": "models/efficientnet-lite0-b10.safetensors", "layers": ["b9.dw", "b10.dw"], "scale": 30.0},
    {"key": "hybridnet", "title": "HybridNet architecture (camal bench's random weights), conv3 + conv4",
     "path": "target/peer/hybridnet-bench.safetensors", "layers": ["conv3", "conv4"], "scale": 1.0},
]


# ----------------------------------------------------------------------------- model files

def load_camal_model(path):
    """A camal model file: safetensors (u64 header length, JSON header, raw little-endian
    data) whose metadata `camal.network` holds the network spec (src/cnn/spec.rs)."""
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    meta = header.pop("__metadata__", {})
    data = memoryview(raw)[8 + n:]
    tensors = {}
    for name, t in header.items():
        if t["dtype"] != "F32":
            raise ValueError(f"{path}: tensor {name} is {t['dtype']}, only F32 is expected")
        a, b = t["data_offsets"]
        tensors[name] = np.frombuffer(data[a:b], dtype="<f4").reshape(t["shape"])
    return json.loads(meta["camal.network"]), tensors


def same_padding(n, k, s):
    """TensorFlow SAME for one dimension, as camal resolves it: the odd pixel goes after."""
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return total // 2, total - total // 2


def pooled(n, k, s, ceil):
    """Unpadded pooled length; `ceil` is Caffe's rounding (a partial last window counts)."""
    return -(-(n - k) // s) + 1 if ceil else (n - k) // s + 1


def spec_to_onnx(spec, tensors, outputs):
    """Translates a camal network spec into an ONNX model computing `outputs`.

    Batch norm is folded into the convolution in float64 (camal folds it at load time), so
    both peers run the same plain convolutions. Each layer's final tensor carries the
    layer's own name, so graph outputs, OpenCV's forward() names and camal's layer names
    coincide. Returns the model and every layer's (C, H, W) as camal computes it."""
    inp = spec["input"]
    shapes = {"input": (3, inp["height"], inp["width"])}
    nodes, inits = [], []
    consts = {}

    def const(name, value):
        if name not in consts:
            consts[name] = numpy_helper.from_array(np.asarray(value, np.float32), name)
            inits.append(consts[name])
        return name

    def activation(act, src, dst):
        if act == "relu":
            nodes.append(helper.make_node("Relu", [src], [dst], name=dst))
        elif act == "relu6":
            nodes.append(helper.make_node("Clip", [src, const("zero", 0.0), const("six", 6.0)], [dst], name=dst))
        elif act in (None, "none"):
            nodes.append(helper.make_node("Identity", [src], [dst], name=dst))
        else:
            raise ValueError(f"unknown activation {act!r}")

    for layer in spec["layers"]:
        name, op, ins = layer["name"], layer["op"], layer["inputs"]
        c, h, w = shapes[ins[0]]
        if op == "conv":
            oc, (kh, kw) = layer["out_channels"], layer["kernel"]
            sh, sw = layer.get("stride", [1, 1])
            groups = layer.get("groups", 1)
            pad = layer.get("padding", [0, 0, 0, 0])
            if pad == "same":
                (t, b), (l, r) = same_padding(h, kh, sh), same_padding(w, kw, sw)
                pad = [t, l, b, r]
            t, l, b, r = pad
            weight = tensors[f"{name}.weight"].astype(np.float64)
            bias = (tensors[f"{name}.bias"].astype(np.float64) if layer.get("bias")
                    else np.zeros(oc))
            if layer.get("batch_norm"):
                eps = layer["batch_norm"]["eps"]
                g, beta, mean, var = (tensors[f"{name}.bn.{part}"].astype(np.float64)
                                      for part in ("weight", "bias", "running_mean", "running_var"))
                fold = g / np.sqrt(var + eps)  # bn(Wx + b) = fold * (Wx + b - mean) + beta
                weight = weight * fold[:, None, None, None]
                bias = (bias - mean) * fold + beta
            act = layer.get("activation", "none")
            conv_out = name if act in (None, "none") else f"{name}/conv"
            nodes.append(helper.make_node(
                "Conv", [ins[0], const(f"{name}.weight", weight), const(f"{name}.bias", bias)], [conv_out],
                name=conv_out, kernel_shape=[kh, kw], strides=[sh, sw], pads=[t, l, b, r], group=groups))
            if conv_out != name:
                activation(act, conv_out, name)
            shapes[name] = (oc, (h + t + b - kh) // sh + 1, (w + l + r - kw) // sw + 1)
        elif op in ("max_pool", "avg_pool"):
            (kh, kw), (sh, sw) = layer["kernel"], layer["stride"]
            ph, pw = layer.get("padding", [0, 0])
            ceil = layer.get("ceil_mode", True)
            # Unpadded, ONNX's ceil_mode rounds as Caffe does. Padded, Caffe drops a last
            # window starting in the padding and averages over padding: rules not
            # translated here (neither network pads its pools), so refuse rather than
            # time a different network.
            if ph or pw:
                raise ValueError(f"{name}: padded pooling is not translated to ONNX here")
            attrs = dict(kernel_shape=[kh, kw], strides=[sh, sw], ceil_mode=int(ceil))
            nodes.append(helper.make_node("MaxPool" if op == "max_pool" else "AveragePool", [ins[0]], [name],
                                          name=name, **attrs))
            shapes[name] = (c, pooled(h, kh, sh, ceil), pooled(w, kw, sw, ceil))
        elif op == "lrn":
            # ONNX LRN divides alpha by size and sums over [c - (n-1)/2, c + n/2]: Caffe's
            # across-channel LRN, which camal implements.
            nodes.append(helper.make_node("LRN", [ins[0]], [name], name=name, size=layer["local_size"],
                                          alpha=layer["alpha"], beta=layer["beta"], bias=layer.get("k", 1.0)))
            shapes[name] = (c, h, w)
        elif op == "activation":
            activation(layer["activation"], ins[0], name)
            shapes[name] = (c, h, w)
        elif op == "add":
            acc = ins[0]
            for i, other in enumerate(ins[1:]):
                dst = name if i == len(ins) - 2 else f"{name}/add{i}"
                nodes.append(helper.make_node("Add", [acc, other], [dst], name=dst))
                acc = dst
            shapes[name] = (c, h, w)
        elif op == "concat":
            nodes.append(helper.make_node("Concat", ins, [name], name=name, axis=1))
            shapes[name] = (sum(shapes[i][0] for i in ins), h, w)
        else:
            raise ValueError(f"layer {name}: op {op!r} has no ONNX translation here")

    graph = helper.make_graph(
        nodes, spec["name"],
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, inp["height"], inp["width"]])],
        [helper.make_tensor_value_info(o, TensorProto.FLOAT, [1, *shapes[o]]) for o in outputs],
        initializer=inits)
    # Opset 17 / IR 8: old enough for every OpenCV and onnxruntime release in use.
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="camal peer_bench")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model, shapes


def preprocess(rgb, spec_input):
    """Frame -> NCHW input: bilinear resize of the whole frame (pixel-centre sampling, as
    camal's src/cnn/preprocess.rs; done in float so it is not OpenCV's fixed-point path),
    channel order, (x - mean) / std."""
    h, w = spec_input["height"], spec_input["width"]
    x = cv2.resize(rgb.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    if spec_input["channel_order"] == "bgr":
        x = x[:, :, ::-1]
    x = (x - np.float32(spec_input["mean"])) / np.float32(spec_input["std"])
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None], dtype=np.float32)


# ----------------------------------------------------------------------------- CNN peers

class OrtPeer:
    name = f"onnxruntime {ort.__version__}"

    def __init__(self, model_bytes, outputs):
        so = ort.SessionOptions()
        so.intra_op_num_threads = THREADS
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sess = ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])
        self.outputs = outputs

    def __call__(self, x):
        return [o[0] for o in self.sess.run(self.outputs, {"input": x})]


class OpenCvPeer:
    name = f"OpenCV DNN {cv2.__version__}"

    def __init__(self, model_bytes, outputs):
        self.net = cv2.dnn.readNetFromONNX(np.frombuffer(model_bytes, np.uint8))
        self.outputs = outputs

    def __call__(self, x):
        self.net.setInput(x)
        return [np.array(o[0]) for o in self.net.forward(self.outputs)]


# ----------------------------------------------------------------------------- regions

def quantise(feat, scale):
    """q = trunc(scale * F) in float32 as camal computes it; below 1 is background."""
    s = feat * np.float32(scale)
    # 2147483520 is the largest float32 below 2**31 (camal saturates at i32::MAX).
    return np.where(s >= 1.0, np.trunc(np.minimum(s, 2147483520.0)), 0).astype(np.int32)


def regions_reference(feat, scale, n):
    """METHOD.md 1.3 as the reference code did it: per channel, skimage label (8-connected,
    equal q) and regionprops (bbox, mean of the float activations); pool all channels,
    stable sort by energy, top n, each descriptor the sum over its box of all channels.
    Returns (boxes, energies, channels, rois[n, K], total)."""
    k = feat.shape[0]
    energy, chan, box = [], [], []
    for c in range(k):
        lab = skimage.measure.label(quantise(feat[c], scale), connectivity=2, background=0)
        # float64 intensities: the mean is then exact enough that the order does not
        # depend on float32 summation order (the vectorised version sums in float64 too).
        for p in skimage.measure.regionprops(lab, intensity_image=feat[c].astype(np.float64)):
            energy.append(p.intensity_mean)
            chan.append(c)
            box.append(p.bbox)
    order = np.argsort(-np.asarray(energy), kind="stable")[:n]
    rois = np.zeros((n, k), np.float32)
    for i, j in enumerate(order):
        r0, c0, r1, c1 = box[j]
        rois[i] = feat[:, r0:r1, c0:c1].sum(axis=(1, 2), dtype=np.float64)
    return (np.array([box[j] for j in order], np.int64).reshape(-1, 4), np.array([energy[j] for j in order]),
            np.array([chan[j] for j in order], np.int64), rois, len(energy))


def regions_vectorised(feat, scale, n):
    """The same regions with one labelling call and array reductions.

    All channels are labelled at once as one tall mosaic with a background row between
    channels, so 8-connectivity cannot cross channels and skimage numbers the regions in
    exactly the reference's pre-sort order (channel, then raster order of the first
    pixel). Energies come from bincount; only the top n regions get boxes (from their
    pixels) and descriptors (from a summed-area table). Same return value as the
    reference."""
    k, h, w = feat.shape
    mosaic = np.zeros((k, h + 1, w), np.int32)
    mosaic[:, :h] = quantise(feat, scale)
    lab = skimage.measure.label(mosaic.reshape(k * (h + 1), w), connectivity=2, background=0)
    lab = lab.reshape(k, h + 1, w)[:, :h].ravel()
    idx = np.flatnonzero(lab)
    labels = lab[idx] - 1
    total = int(labels.max()) + 1 if labels.size else 0
    count = np.bincount(labels, minlength=total)
    energy = np.bincount(labels, weights=feat.ravel()[idx].astype(np.float64), minlength=total) / np.maximum(count, 1)
    # Top n by a stable sort on -energy, without sorting every region: all regions at
    # least as strong as the n-th (ties included) are kept, in label order, then sorted.
    if total > n:
        cand = np.flatnonzero(energy >= np.partition(energy, total - n)[total - n])
    else:
        cand = np.arange(total)
    pick = cand[np.argsort(-energy[cand], kind="stable")][:n]
    # Boxes from the picked regions' pixels only (raster order: the first pixel of a
    # region has its channel and top row).
    rank = np.full(total, n, np.int64)
    rank[pick] = np.arange(len(pick))
    mine = rank[labels] < n
    pos, slot = idx[mine], rank[labels[mine]]
    row, col = (pos % (h * w)) // w, pos % w
    r0 = np.full(len(pick), h, np.int64)
    c0 = np.full(len(pick), w, np.int64)
    r1 = np.zeros(len(pick), np.int64)
    c1 = np.zeros(len(pick), np.int64)
    np.minimum.at(r0, slot, row)
    np.minimum.at(c0, slot, col)
    np.maximum.at(r1, slot, row + 1)
    np.maximum.at(c1, slot, col + 1)
    chan = np.zeros(len(pick), np.int64)
    chan[slot] = pos // (h * w)
    boxes = np.stack([r0, c0, r1, c1], axis=1)
    sat = np.zeros((h + 1, w + 1, k))
    sat[1:, 1:] = feat.transpose(1, 2, 0).cumsum(0, dtype=np.float64).cumsum(1)
    rois = np.zeros((n, k), np.float32)
    rois[:len(pick)] = sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]
    return boxes, energy[pick], chan, rois, total


# ----------------------------------------------------------------------------- VLAD, matching

def vlad(x, centers):
    """Hard-assign each row to its nearest centroid, sum residuals per centroid, signed
    square root, global L2 (METHOD.md 1.5). Returns (assignment, descriptor)."""
    # |x - c|^2 = |x|^2 - 2 x.c + |c|^2; |x|^2 does not change the argmin.
    d = (centers * centers).sum(1)[None, :] - 2.0 * (x @ centers.T)
    assign = d.argmin(1)
    # Residual sums as segment sums over the rows sorted by word: several times faster
    # than np.add.at or a one-hot product here.
    count = np.bincount(assign, minlength=len(centers))
    start = np.concatenate(([0], np.cumsum(count)[:-1]))
    used = count > 0
    v = np.zeros_like(centers)
    v[used] = np.add.reduceat(x[np.argsort(assign, kind="stable")], start[used], axis=0)
    v -= count[:, None].astype(centers.dtype) * centers
    v = v.ravel()
    v = np.sign(v) * np.sqrt(np.abs(v))
    norm = np.linalg.norm(v)
    return assign, (v / norm if norm > 0 else v)


# ----------------------------------------------------------------------------- timing

def stat(ms):
    ms = sorted(ms)
    return {"median": float(np.median(ms)), "min": ms[0], "max": ms[-1], "n": len(ms)}


def time_each(fn, items, warm=WARM):
    """Per-item wall times in ms, after `warm` untimed calls on the first items, and the
    results of the timed calls (so later checks need not recompute them)."""
    for it in items[:warm]:
        fn(it)
    ms, results = [], []
    for it in items:
        t = time.perf_counter()
        r = fn(it)
        ms.append((time.perf_counter() - t) * 1e3)
        results.append(r)
    return ms, results


def time_repeated(fn, calls, samples=15):
    """ms per call for a call too short to time alone: `samples` timings of `calls` calls."""
    fn()
    out = []
    for _ in range(samples):
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        out.append((time.perf_counter() - t) * 1e3 / calls)
    return out


# ----------------------------------------------------------------------------- camal

def run_camal(camal, frames):
    """camal bench's JSON (None when it fails) and the command line, as run."""
    cmd = [camal, "bench", "--json", "--quick", "--no-stream", "--frames", str(frames)]
    rel = os.path.relpath(camal, ROOT)
    shown = " ".join([camal if rel.startswith("..") else rel] + cmd[1:])
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
        return json.loads(p.stdout), shown
    except (OSError, subprocess.CalledProcessError, json.JSONDecodeError) as e:
        detail = getattr(e, "stderr", "") or str(e)
        print(f"warning: `{shown}` failed ({detail.strip()[:300]}); camal columns are empty", file=sys.stderr)
        return None, shown


def core_round_trip(camal):
    """`camal bench --core-round-trip`: a cache line's round trip between two cores in
    ns, which tells where the host has them (None where it cannot say)."""
    try:
        p = subprocess.run([camal, "bench", "--core-round-trip", "--json"], capture_output=True, text=True,
                           check=True, timeout=30)
        return json.loads(p.stdout)["core_round_trip_ns"]
    except (OSError, subprocess.SubprocessError, json.JSONDecodeError, KeyError):
        return None


def placement_of(trips):
    """'one core' (two hardware threads of one core: a 2-thread pass gains little),
    'near' (two cores sharing a cache), 'apart', or None (unknown, or moved meanwhile)."""
    if not trips or any(t is None for t in trips):
        return None
    kinds = {"one core" if t < ONE_CORE_NS else "near" if t < NEAR_NS else "apart" for t in trips}
    return kinds.pop() if len(kinds) == 1 else None


def camal_layer_shapes(camal, model):
    """{layer: (C, H, W)} from `camal model inspect MODEL --json`."""
    p = subprocess.run([camal, "model", "inspect", model, "--json"], cwd=ROOT, capture_output=True, text=True,
                       check=True)
    return {l["name"]: (l["shape"]["c"], l["shape"]["h"], l["shape"]["w"]) for l in json.loads(p.stdout)}


def camal_model_entry(bench, key):
    if not bench:
        return None
    for m in bench["models"]:
        if ("HybridNet" in m["name"]) == (key == "hybridnet"):
            return m
    return None


# ----------------------------------------------------------------------------- checks

def check_golden(log):
    """The regions and VLAD code against ../shared/golden/ (computed with scikit-image and
    scikit-learn as the reference code did)."""
    gdir = os.path.join(SHARED, "golden")
    if not os.path.isdir(gdir):
        log("golden vectors", "skip", f"{gdir} missing: golden-vector validation skipped")
        return
    for case in ("regions_small", "regions_edge", "regions_layer"):
        g = json.load(open(os.path.join(gdir, case + ".json")))
        feat = np.asarray(g["feat_chw"], np.float32)
        for impl, fn in (("reference", regions_reference), ("vectorised", regions_vectorised)):
            boxes, energies, chans, rois, total = fn(feat, 1.0, g["N"])
            ok = (total == g["num_regions_total"]
                  and boxes.tolist() == g["boxes"] and chans.tolist() == g["channels"]
                  and np.allclose(energies, g["energies"], rtol=1e-6, atol=1e-6)
                  and np.allclose(rois, g["rois"], rtol=1e-5, atol=1e-5))
            log(f"golden {case} ({impl} regions)", ok,
                f"{total} regions (golden {g['num_regions_total']}), top {len(boxes)} boxes/channels/energies/rois")
    g = json.load(open(os.path.join(gdir, "vlad.json")))
    assign, v = vlad(np.asarray(g["X"], np.float32), np.asarray(g["centers"], np.float32))
    err = float(np.abs(v - np.asarray(g["vlad"])).max())
    log("golden vlad (numpy)", assign.tolist() == g["assignment"] and err < 1e-5,
        f"assignment equal: {assign.tolist() == g['assignment']}, max |vlad - golden| {err:.2e}")


def check_fixture(peers, spec, log):
    """Both CNN peers against tests/fixtures/cnn_reference.json: the float64 upstream forward
    pass of EfficientNet-Lite0 on a synthetic 224x224 image, which camal's tests/cnn.rs
    compares against at |a - b| <= 1e-4 * max(|expected|, 1)."""
    path = os.path.join(ROOT, "tests/fixtures/cnn_reference.json")
    if not os.path.exists(path):
        log("CNN fixture", "skip", f"{path} missing: skipped")
        return
    fx = json.load(open(path))["models"]["efficientnet-lite0"]["layers"]
    hh, ww, cc = np.meshgrid(np.arange(224), np.arange(224), np.arange(3), indexing="ij")
    img = ((hh * 7 + ww * 13 + cc * 31 + (hh * ww) % 17) % 256).astype(np.float32)
    x = ((img - np.float32(spec["input"]["mean"])) / np.float32(spec["input"]["std"])).transpose(2, 0, 1)[None]
    x = np.ascontiguousarray(x, np.float32)
    for peer in peers:
        outs = dict(zip(peer.outputs, peer(x)))
        for layer, out in outs.items():
            ref = fx.get(layer)
            if ref is None:
                continue
            n = ref["stored_channels"]
            expect = np.asarray(ref["channels"], np.float64)
            got = out[:n].ravel().astype(np.float64)
            tol = 1e-4 * max(np.abs(expect).max(), 1.0)
            worst = float(np.abs(got - expect).max())
            means_ok = np.all(np.abs(out.mean(axis=(1, 2)) - ref["channel_mean"])
                              <= 1e-4 * np.maximum(np.abs(ref["channel_mean"]), 1.0))
            log(f"fixture {layer} ({peer.name})", worst <= tol and bool(means_ok),
                f"max |peer - float64 reference| {worst:.2e} (tolerance {tol:.1e}), channel means within 1e-4: {bool(means_ok)}")


# ----------------------------------------------------------------------------- the benchmark

def load_frames(count):
    """camal bench's frames: every third image of sample_logs/query/, the first `count`."""
    qdir = os.path.join(ROOT, "sample_logs/query")
    names = sorted(f for f in os.listdir(qdir) if f.lower().endswith((".jpg", ".jpeg", ".png")))
    frames = []
    for name in names[::3]:
        bgr = cv2.imread(os.path.join(qdir, name), cv2.IMREAD_COLOR)
        if bgr is not None:
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        if len(frames) == count:
            break
    return frames


def build_peers(net, model_bytes, shapes, first_input, res, log):
    """Both CNN peers for one network; one that cannot load or run it is reported."""
    peers = {}
    for cls in (OpenCvPeer, OrtPeer):
        try:
            peer = cls(model_bytes, net["layers"])
            got = [tuple(o.shape) for o in peer(first_input)]
            want = [shapes[l] for l in net["layers"]]
            if got != want:
                raise RuntimeError(f"output shapes {got}, camal's {want}")
            peers[cls.name] = peer
        except Exception as e:  # any failure inside a peer library: report it, go on
            res["errors"][cls.name] = f"{type(e).__name__}: {str(e).strip().splitlines()[-1][:200]}"
            log(f"{net['key']}: {cls.name} runs the network", False, res["errors"][cls.name])
    return peers


def bench_cnn(net, peers, inputs, res, log, probe):
    """Times each peer's forward pass (with where the cores were before and after, from
    `probe`); returns each peer's per-frame layer outputs."""
    feats = {}
    for name, peer in peers.items():
        before = probe()
        ms, feats[name] = time_each(peer, inputs)
        res["cnn"][name] = stat(ms)
        res["cnn"][name]["core_round_trip_ns"] = [before, probe()]
    if len(feats) == 2:
        a, b = feats.values()
        worst = max(float(np.abs(fa - fb).max() / max(np.abs(fa).max(), 1e-12))
                    for frame_a, frame_b in zip(a, b) for fa, fb in zip(frame_a, frame_b))
        res["peer_agreement"] = worst
        log(f"{net['key']}: OpenCV DNN vs onnxruntime", worst < AGREE_TOL,
            f"max |a - b| / max |a| = {worst:.2e} over {len(inputs)} frames x {len(net['layers'])} layers "
            f"(limit {AGREE_TOL:g})")
    return feats


def bench_regions(net, feat, args, res, log):
    """Times both region implementations per frame (both layers); checks that they agree
    on real features. Returns the vectorised results per frame."""
    scale = net["scale"]

    def per_frame(fn):
        return lambda layers_of_frame: [fn(f, scale, N_REGIONS) for f in layers_of_frame]

    ms, fast = time_each(per_frame(regions_vectorised), feat)
    res["regions_vectorised"] = stat(ms)
    nref = min(args.reference_frames, len(feat))
    ms, slow = time_each(per_frame(regions_reference), feat[:nref], warm=1)
    res["regions_reference"] = stat(ms)
    res["regions_per_layer"] = float(np.mean([r[4] for fr in fast for r in fr]))
    differ = 0
    for frame_a, frame_b in zip(slow, fast):
        for ra, rb in zip(frame_a, frame_b):
            same = (ra[4] == rb[4] and np.array_equal(ra[0], rb[0]) and np.array_equal(ra[2], rb[2])
                    and np.allclose(ra[1], rb[1], rtol=1e-9) and np.allclose(ra[3], rb[3], rtol=1e-4, atol=1e-3))
            differ += not same
    log(f"{net['key']}: reference vs vectorised regions on real features", differ == 0,
        f"{nref} frames x {len(net['layers'])} layers, {differ} differ")
    return fast


def bench_vlad_match(regions, res):
    """VLAD of each frame's 2N stacked rows, and matching at the resulting descriptor size."""
    # 128 words drawn, like camal bench does, from the non-zero regional descriptors of
    # the last 8 frames (k-means quality does not change the cost of encoding).
    rows = [np.concatenate([r[3] for r in fr]) for fr in regions]
    pool = np.concatenate([r[np.any(r != 0, axis=1)] for r in rows[::-1][:8]])
    step = len(pool) // WORDS
    centers = np.ascontiguousarray(pool[: step * WORDS: step], np.float32)
    res["vlad"] = stat(time_each(lambda x: vlad(x, centers), rows)[0])
    dim = res["descriptor_floats"] = centers.size

    # Random unit descriptors of the real size, float32 (camal's database holds f16).
    rng = np.random.default_rng(7)
    db = rng.standard_normal((REFERENCES, dim), dtype=np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    q, other = db[0].copy(), db[1].copy()
    res["match_pair"] = stat(time_repeated(lambda: float(np.dot(q, other)), calls=2000))
    res["match_matvec_per_reference"] = stat([t / REFERENCES for t in time_repeated(lambda: db @ q, calls=3)])


def bench_network(net, frames, args, log, again):
    """Every peer figure and check for one network; `again[key]` keeps what a later
    round of the CNN alone needs (the graph, its shapes, the prepared inputs)."""
    path = os.path.join(ROOT, net["path"])
    spec, tensors = load_camal_model(path)
    model, shapes = spec_to_onnx(spec, tensors, net["layers"])
    res = {"title": net["title"], "model": net["path"], "layers": net["layers"], "scale": net["scale"],
           "cnn": {}, "errors": {}}
    try:
        theirs = camal_layer_shapes(args.camal, path)
        bad = [(l, shapes.get(l), s) for l, s in theirs.items() if shapes.get(l) != s]
        outs = ", ".join(f"{l} {'x'.join(map(str, shapes[l]))}" for l in net["layers"])
        log(f"{net['key']}: layer shapes vs camal model inspect", not bad and bool(theirs),
            f"{len(theirs)} layers compared; {outs}" + (f"; differ: {bad}" if bad else ""))
    except (OSError, subprocess.CalledProcessError) as e:
        log(f"{net['key']}: layer shapes vs camal model inspect", "skip", f"camal model inspect failed: {e}")

    # Timed apart from the forward pass, which is what the CNN rows compare (camal's CNN
    # figure includes its own resize and normalisation).
    ms, inputs = time_each(lambda f: preprocess(f, spec["input"]), frames)
    res["preprocess"] = stat(ms)
    model_bytes = model.SerializeToString()
    again[net["key"]] = (model_bytes, shapes, inputs)
    peers = build_peers(net, model_bytes, shapes, inputs[0], res, log)
    if net["key"] == "default":
        check_fixture(list(peers.values()), spec, log)
    feats = bench_cnn(net, peers, inputs, res, log, lambda: core_round_trip(args.camal))
    # Free the sessions so no idle runtime thread pool shares the cores with what follows.
    del peers
    if feats:
        # The later stages run on onnxruntime's features (OpenCV's if onnxruntime failed).
        feat = feats.get(OrtPeer.name) or next(iter(feats.values()))
        bench_vlad_match(bench_regions(net, feat, args, res, log), res)
    return res


def cnn_round(net, kept, log, probe):
    """One more timing of each CNN peer's forward pass on the same inputs (new sessions,
    freed after), for the alternated rounds."""
    model_bytes, shapes, inputs = kept
    res = {"cnn": {}, "errors": {}}
    peers = build_peers(net, model_bytes, shapes, inputs[0], res, log)
    for name, peer in peers.items():
        before = probe()
        res["cnn"][name] = stat(time_each(peer, inputs)[0])
        res["cnn"][name]["core_round_trip_ns"] = [before, probe()]
    del peers
    return res["cnn"]


def alternation(net, camal_runs, peer_rounds):
    """The CNN rows over every round: camal's runs and the peers' rounds alternate (camal,
    peers, camal, ..., camal), so a drift of the machine's speed reaches both sides alike.
    Per round, the peer's median against the camal runs before and after it; overall, the
    median of the peer's round medians against the median of camal's run medians."""
    camal = [camal_cnn(m)["median"] for m in (camal_model_entry(b, net["key"]) for b in camal_runs) if m]
    if len(camal) != len(camal_runs):
        return None
    # Where the host had the two cores: sharing a cache (a line's round trip about 75 ns)
    # or apart (350-450 ns on this project's machine, and a 2-thread pass about a third
    # slower, camal's and onnxruntime's alike), when the round trips before and after a
    # measurement agree. The host moves them every few seconds to minutes, so each
    # placement's runs and rounds are also compared on their own.
    places = [placement_of((camal_model_entry(b, net["key"]) or {}).get("core_round_trip_ns")) for b in camal_runs]
    out = {"camal_runs_ms": camal, "camal_median_ms": float(np.median(camal)), "placements": places, "peers": {}}
    for name in peer_rounds[0]:
        per = [r[name]["median"] for r in peer_rounds if name in r]
        if len(per) != len(peer_rounds):
            continue
        out["peers"][name] = {
            "rounds_ms": per,
            "median_ms": float(np.median(per)),
            "ratio_per_round": [[p / camal[i], p / camal[i + 1]] for i, p in enumerate(per)],
            "ratio": float(np.median(per)) / float(np.median(camal)),
            "placements": [placement_of(r[name].get("core_round_trip_ns")) for r in peer_rounds],
            "by_placement": {},
        }
        for kind in ("one core", "near", "apart"):
            cs = [c for c, p in zip(camal, places) if p == kind]
            ps = [v for v, p in zip(per, out["peers"][name]["placements"]) if p == kind]
            if cs and ps:
                out["peers"][name]["by_placement"][kind] = {
                    "camal_runs_ms": cs, "peer_rounds_ms": ps,
                    "ratio": float(np.median(ps)) / float(np.median(cs)),
                }
    return out


def sgemm_gflops(n=2048, runs=7):
    rng = np.random.default_rng(1)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    a @ b
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        a @ b
        ts.append(time.perf_counter() - t)
    flop = 2.0 * n ** 3
    return {"best": flop / min(ts) / 1e9, "median": flop / float(np.median(ts)) / 1e9, "n": n, "runs": runs}


# ----------------------------------------------------------------------------- report

def fmt(v):
    if v is None:
        return "n/a"
    if v >= 100:
        return f"{v:.0f}"
    if v >= 10:
        return f"{v:.1f}"
    if v >= 1:
        return f"{v:.2f}"
    return f"{v:.3g}"


def fmt_ratio(r):
    return "n/a" if r is None else f"{r:.2f}" if r < 10 else f"{r:.0f}"


def fmt_stat(s):
    return "n/a" if s is None else f"{fmt(s['median'])} ({fmt(s['min'])}-{fmt(s['max'])})"


def camal_cnn(cm):
    """camal's figure for the CNN rows: its forward pass alone on prepared inputs, as
    the peers are timed (M_f, which also holds the resize, the normalisation and the
    copying out, from a camal without that figure)."""
    if not cm:
        return None
    return cm.get("forward") or cm["m_f"]


def table_rows(res, cm, sgemm, camal_bench):
    """[stage, peer, peer figure, camal figure, peer/camal] for one network."""
    def c(key):
        return cm[key] if cm else None

    def row(stage, peer, s, cs):
        ratio = s["median"] / cs["median"] if s and cs and cs["median"] else None
        return [stage, peer, fmt_stat(s), fmt_stat(cs), fmt_ratio(ratio)]

    layers = " + ".join(res["layers"])
    rows = []
    for peer in (OpenCvPeer.name, OrtPeer.name):
        if peer in res["cnn"]:
            rows.append(row(f"CNN to {layers}", peer, res["cnn"][peer], camal_cnn(cm)))
        else:
            rows.append([f"CNN to {layers}", peer, "could not run: " + res["errors"].get(peer, "?"),
                         fmt_stat(camal_cnn(cm)), "n/a"])
    rows.append(["input resize + normalise", "OpenCV resize + numpy", fmt_stat(res["preprocess"]),
                 "inside camal's M_f", "n/a"])
    if res["cnn"]:
        best_cnn = min(res["cnn"].values(), key=lambda s: s["median"])
        prep = best_cnn["median"] + res["preprocess"]["median"]
        cmf = c("m_f")
        rows.append(["CNN with its input (M_f)", "fastest peer + resize", fmt(prep), fmt_stat(cmf),
                     fmt_ratio(prep / cmf["median"] if cmf else None)])
    if "vlad" in res:
        nref = res["regions_reference"]["n"]
        rows.append(row("regions, 2 layers, N=300", f"skimage {skimage.__version__} reference ({nref} frames)",
                        res["regions_reference"], c("m_e")))
        rows.append(row("regions, 2 layers, N=300", "numpy vectorised", res["regions_vectorised"], c("m_e")))
        rows.append(row(f"VLAD, 600 rows, V={WORDS}", f"numpy {np.__version__}", res["vlad"], c("m_v")))
        best_cnn = min(res["cnn"].values(), key=lambda s: s["median"])
        te = sum(s["median"] for s in (best_cnn, res["regions_vectorised"], res["vlad"]))
        cte = c("t_e")
        rows.append(["encode t_e (sum of medians)", "fastest peers", fmt(te), fmt_stat(cte),
                     fmt_ratio(te / cte["median"] if cte else None)])
        rows.append(row(f"match one pair ({res['descriptor_floats']} floats)", "numpy dot, float32, in cache",
                        res["match_pair"], c("m_m_single")))
        rows.append(row(f"match per reference, R={REFERENCES}", "numpy mat-vec, float32",
                        res["match_matvec_per_reference"], c("m_m_single")))
    cg = camal_bench["sgemm_gflops"] if camal_bench else None
    rows.append(["SGEMM 2048, GFLOP/s", "numpy/OpenBLAS, best of 7", f"{fmt(sgemm['best'])} (median {fmt(sgemm['median'])})", fmt(cg),
                 fmt_ratio(sgemm["best"] / cg if cg else None)])
    return rows


def render(tables, markdown):
    cols = ["stage", "peer", "peer ms, median (min-max)", "camal ms, median (min-max)", "peer/camal"]
    out = []
    for title, rows in tables:
        if markdown:
            out.append(f"**{title}**\n")
            out.append("| " + " | ".join(cols) + " |")
            out.append("|" + "|".join(["---"] * 2 + ["---:"] * 3) + "|")
            out += ["| " + " | ".join(r) + " |" for r in rows]
        else:
            width = [max(len(str(r[i])) for r in rows + [cols]) for i in range(len(cols))]
            out.append(title)
            for r in [cols] + rows:
                out.append("  ".join(str(v).ljust(width[i]) if i < 2 else str(v).rjust(width[i]) for i, v in enumerate(r)))
        out.append("")
    return "\n".join(out)


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def cores():
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def blas_version():
    try:
        cfg = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        return f"{cfg['name']} {cfg['version']}"
    except Exception:
        return "unknown BLAS"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40, help="frames timed per stage (camal bench gets the same)")
    ap.add_argument("--reference-frames", type=int, default=3, help="frames for the slow skimage reference regions")
    ap.add_argument("--json", metavar="FILE", help="write every figure and check as JSON")
    ap.add_argument("--markdown", action="store_true", help="also print the tables as Markdown")
    ap.add_argument("--camal", default=os.path.join(ROOT, "target/release/camal"), help="the camal binary")
    ap.add_argument("--rounds", type=int, default=5,
                    help="rounds of the CNN peers, each followed by a camal bench run (the first with every stage)")
    args = ap.parse_args()
    args.rounds = max(args.rounds, 1)
    args.frames = max(args.frames, WARM + 1)
    cv2.setNumThreads(THREADS)

    checks = []

    def log(name, ok, detail):
        checks.append({"check": name, "ok": ok, "detail": detail})
        # ok: True / False for a check, "skip" when its inputs are missing, "info" for a figure
        print(f"[{ {True: 'ok', False: 'FAIL'}.get(ok, ok) }] {name}: {detail}", flush=True)

    versions = {"python": platform.python_version(), "numpy": np.__version__, "blas": blas_version(),
                "opencv-python-headless": cv2.__version__, "onnxruntime": ort.__version__,
                "onnx": onnx.__version__, "scikit-image": skimage.__version__}
    try:
        out = subprocess.run([args.camal, "--version"], capture_output=True, text=True).stdout.split()
        versions["camal"] = out[-1] if out else "unknown"
    except OSError:
        versions["camal"] = "not found"
    header = (f"CPU {cpu_model()}, {cores()} cores; peers at {THREADS} threads; "
              + ", ".join(f"{k} {v}" for k, v in versions.items()))
    print(header, flush=True)

    # The HybridNet file holds the exact random weights camal bench generates; a file from
    # an earlier run serves when this binary cannot write it.
    hybrid = os.path.join(ROOT, NETWORKS[1]["path"])
    os.makedirs(os.path.dirname(hybrid), exist_ok=True)
    try:
        subprocess.run([args.camal, "model", "export-bench", hybrid], cwd=ROOT, check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as e:
        print(f"warning: `camal model export-bench` failed ({e})", file=sys.stderr)
    networks = [n for n in NETWORKS if os.path.exists(os.path.join(ROOT, n["path"]))]
    for n in NETWORKS:
        if n not in networks:
            print(f"warning: {n['path']} missing: {n['title']} skipped", file=sys.stderr)

    print(f"running camal bench on {args.frames} frames ...", flush=True)
    camal_bench, camal_cmd = run_camal(args.camal, args.frames)
    frames = load_frames(args.frames)
    print(f"{len(frames)} frames from sample_logs/query/ ({frames[0].shape[1]}x{frames[0].shape[0]})", flush=True)

    check_golden(log)
    results, again = {}, {}
    for net in networks:
        print(f"peers on {net['title']} ...", flush=True)
        results[net["key"]] = bench_network(net, frames, args, log, again)
        cm = camal_model_entry(camal_bench, net["key"])
        if cm and "regions_per_layer" in results[net["key"]]:
            log(f"{net['key']}: regions per layer, peers' features vs camal's", "info",
                f"{results[net['key']]['regions_per_layer']:.1f} vs {cm['regions_per_layer']:.1f} "
                "(informative: decoding and resize differ slightly)")
    sgemm = sgemm_gflops()
    print(f"numpy SGEMM 2048: best {sgemm['best']:.1f} GFLOP/s, median {sgemm['median']:.1f}", flush=True)
    # camal again after the peers: on a shared machine whose speed drifts by the minute,
    # the two camal runs bracket the peers' and show how far the machine moved meanwhile.
    print(f"running camal bench again on {args.frames} frames (after the peers) ...", flush=True)
    camal_after, _ = run_camal(args.camal, args.frames)
    camal_runs = [camal_bench, camal_after]
    peer_rounds = {n["key"]: [results[n["key"]]["cnn"]] for n in networks}
    for r in range(2, args.rounds + 1):
        print(f"round {r} of {args.rounds}: the CNN peers, then camal bench ...", flush=True)
        for net in networks:
            peer_rounds[net["key"]].append(cnn_round(net, again[net["key"]], log,
                                                     lambda: core_round_trip(args.camal)))
        camal_runs.append(run_camal(args.camal, args.frames)[0])
    alternated = {}
    for net in networks:
        if all(camal_runs):
            alternated[net["key"]] = alternation(net, camal_runs, peer_rounds[net["key"]])
    drift = []
    for net in networks:
        a, b = camal_model_entry(camal_bench, net["key"]), camal_model_entry(camal_after, net["key"])
        ort_cnn = results[net["key"]]["cnn"].get(OrtPeer.name)
        if a and b:
            ca, cb = camal_cnn(a)["median"], camal_cnn(b)["median"]
            line = f"{net['title']}: camal CNN before the peers {fmt(ca)} ms, after {fmt(cb)} ms"
            if ort_cnn:
                line += (f"; {OrtPeer.name} {fmt(ort_cnn['median'])} ms in between "
                         f"(peer/camal {fmt_ratio(ort_cnn['median'] / ca)} and {fmt_ratio(ort_cnn['median'] / cb)})")
            drift.append(line)

    tables = []
    for net in networks:
        res = results[net["key"]]
        tables.append((res["title"], table_rows(res, camal_model_entry(camal_bench, net["key"]), sgemm, camal_bench)))
    note = (f"{len(frames)} frames after {WARM} warm-up, medians with (min-max). camal: `{camal_cmd}` in the "
            "same run. Times in ms, except SGEMM in GFLOP/s (camal's: best of 9), where peer/camal > 1 means "
            "the peer is faster; for times > 1 means camal is faster. camal's figure in both matching rows is "
            f"its per-reference time of one query against R={REFERENCES} (its database holds f16).")
    print()
    print(header)
    print(note + "\n")
    print(render(tables, markdown=False))
    if drift:
        print("camal run twice, before and after the peers (the tables use the first):")
        for line in drift:
            print("  " + line)
        print()
    if any(alternated.values()):
        print(f"CNN alternated over {args.rounds} round(s) (camal bench, peers, camal bench, ...; medians in ms; "
              "peer/camal > 1: camal is faster):")
        for net in networks:
            a = alternated.get(net["key"])
            if not a:
                continue
            print(f"  {net['title']}: camal runs " + ", ".join(fmt(v) for v in a["camal_runs_ms"])
                  + f" (median {fmt(a['camal_median_ms'])}); cores " + ", ".join(p or "moved" for p in a["placements"]))
            for name, p in a["peers"].items():
                brackets = ", ".join(f"{fmt_ratio(lo)}-{fmt_ratio(hi)}" if lo <= hi else f"{fmt_ratio(hi)}-{fmt_ratio(lo)}"
                                     for lo, hi in p["ratio_per_round"])
                print(f"    {name}: rounds " + ", ".join(fmt(v) for v in p["rounds_ms"])
                      + f" (median {fmt(p['median_ms'])}); cores " + ", ".join(q or "moved" for q in p["placements"])
                      + f"; peer/camal {fmt_ratio(p['ratio'])} over all rounds, "
                      f"per round against the camal runs around it {brackets}")
                for kind, g in p["by_placement"].items():
                    print(f"      cores {kind}: {len(g['peer_rounds_ms'])} round(s), median "
                          f"{fmt(float(np.median(g['peer_rounds_ms'])))}, against {len(g['camal_runs_ms'])} camal "
                          f"run(s), median {fmt(float(np.median(g['camal_runs_ms'])))}: "
                          f"peer/camal {fmt_ratio(g['ratio'])}")
        print()
    if args.markdown:
        print(header + "\n")
        print(note + "\n")
        print(render(tables, markdown=True))

    if args.json:
        with open(args.json, "w") as f:
            json.dump({"header": header, "versions": versions, "cpu": cpu_model(), "cores": cores(),
                       "threads": THREADS, "frames": len(frames), "checks": checks, "peers": results,
                       "numpy_sgemm": sgemm, "camal_command": camal_cmd, "camal": camal_bench,
                       "camal_after_peers": camal_after, "drift": drift,
                       "camal_runs": camal_runs, "cnn_rounds": peer_rounds, "cnn_alternated": alternated,
                       "tables": {t: r for t, r in tables}}, f, indent=2)
        print(f"wrote {args.json}")
    failed = [c for c in checks if c["ok"] is False]
    if failed:
        print(f"{len(failed)} check(s) failed: " + "; ".join(c["check"] for c in failed), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
