#!/usr/bin/env python3
"""Layer by layer: camal's CNN beside onnxruntime's, on the same graph, in one run.

The networks and their ONNX translation are tools/peer_bench.py's (the same weights,
batch norm folded, each layer's output named as camal names it). onnxruntime runs with
its profiler on (per-node kernel times, after its graph optimisations: fused
activations, NCHWc layouts); camal's figures come from
`target/release/examples/layer_times MODEL THREADS --json`, each layer timed inside
whole forward passes. Both get the same threads, one after the other. Medians over the
runs; onnxruntime's nodes are attributed to the camal layer whose name they start with
(its layout reorders, which have no camal layer, get a row of their own). Where camal
fuses a pointwise expansion into the depthwise layer after it, that layer's time is set
beside onnxruntime's two layers.

    target/peer-venv/bin/pip install -r tools/peer-requirements.txt
    cargo build --release --examples
    target/peer-venv/bin/python tools/layer_compare.py [--runs 30] [--threads 2] [--json out.json]
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import onnxruntime as ort

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import peer_bench as pb  # noqa: E402

REORDERS = "(onnxruntime's layout reorders)"


def camal_layers(model_path, threads):
    exe = os.path.join(pb.ROOT, "target", "release", "examples", "layer_times")
    out = subprocess.run([exe, model_path, str(threads), "--json"], cwd=pb.ROOT, check=True, capture_output=True,
                         text=True)
    return json.loads(out.stdout)


def ort_layers(model_bytes, outputs, x, runs, threads, names):
    """Median per-node kernel time (ms) per camal layer over `runs` profiled runs."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_profiling = True
    so.profile_file_prefix = os.path.join(tempfile.mkdtemp(prefix="camal-ort-"), "profile")
    sess = ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])
    for _ in range(pb.WARM):
        sess.run(outputs, {"input": x})
    for _ in range(runs):
        sess.run(outputs, {"input": x})
    profile = sess.end_profiling()
    with open(profile) as f:
        events = json.load(f)
    shutil.rmtree(os.path.dirname(profile), ignore_errors=True)
    per_node = {}
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_node.setdefault(e["name"][: -len("_kernel_time")], []).append(e["dur"] / 1e3)
    by_layer = {}
    # Longest names first, so that "b1.dw" does not take "b10.dw"'s nodes.
    ordered = sorted(names, key=len, reverse=True)
    for node, durs in per_node.items():
        durs = durs[pb.WARM:] if len(durs) > pb.WARM else durs
        layer = next((n for n in ordered if node == n or node.startswith(n + "/") or node.startswith(n + "_")),
                     REORDERS)
        by_layer[layer] = by_layer.get(layer, 0.0) + float(np.median(durs))
    return by_layer


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=pb.THREADS)
    ap.add_argument("--json", help="write the tables as JSON")
    ap.add_argument("--camal", default=os.path.join(pb.ROOT, "target", "release", "camal"))
    args = ap.parse_args()
    hybrid = os.path.join(pb.ROOT, "target", "peer", "hybridnet-bench.safetensors")
    os.makedirs(os.path.dirname(hybrid), exist_ok=True)
    subprocess.run([args.camal, "model", "export-bench", hybrid], cwd=pb.ROOT, check=True, capture_output=True)
    frame = pb.load_frames(1)[0]
    report = {}
    for net in pb.NETWORKS:
        path = os.path.join(pb.ROOT, net["path"])
        spec, tensors = pb.load_camal_model(path)
        model, _ = pb.spec_to_onnx(spec, tensors, net["layers"])
        x = pb.preprocess(frame, spec["input"])
        camal = camal_layers(path, args.threads)
        names = [row["name"] for row in camal["layers"]]
        ort_ms = ort_layers(model.SerializeToString(), net["layers"], x, args.runs, args.threads, names)
        rows = []
        for row in camal["layers"]:
            o = ort_ms.get(row["name"])
            # Convolutions by the kernel camal runs them on (direct, GEMM, ...), and a
            # residual sum that runs its projection.
            if row["kind"] in ("conv", "add") and row.get("kernel"):
                row = {**row, "kind": f"{row['kind']} ({row['kernel']})"}
            rows.append({**row, "onnxruntime_ms": o})
        if REORDERS in ort_ms:
            rows.append({"name": REORDERS, "kind": "", "shape": "", "in_forward_ms": None,
                         "onnxruntime_ms": ort_ms[REORDERS]})
        report[net["key"]] = {"title": net["title"], "threads": args.threads, "camal_forward_ms": camal["forward_ms"],
                              "layers": rows}
        print(f"\n{net['title']}, {args.threads} threads, medians of {args.runs} runs\n")
        print("| layer | kind | output | camal ms | onnxruntime ms | camal / onnxruntime |")
        print("|---|---|---|---:|---:|---:|")
        # camal fuses an expansion into the depthwise layer after it (its time is in
        # that layer's): the ratio is taken against onnxruntime's two layers.
        fused_ort = {r["fused_into"]: r["onnxruntime_ms"] or 0 for r in rows if r.get("fused_into")}
        for r in rows:
            c, o = r["in_forward_ms"], r["onnxruntime_ms"]
            if r.get("fused_into"):
                print(f"| {r['name']} | {r['kind']} | {r['shape']} | in {r['fused_into']} | "
                      f"{'' if o is None else f'{o:.3f}'} | |")
                continue
            # (onnxruntime fuses a residual sum into its projection: no node of its own.)
            both = (o or 0) + fused_ort[r["name"]] if r["name"] in fused_ort else o
            ratio = f"{c / both:.1f}x" if c and both else ""
            if r["name"] in fused_ort:
                ratio += " (of both)"
            print(f"| {r['name']} | {r['kind']} | {r['shape']} | {'' if c is None else f'{c:.3f}'} | "
                  f"{'' if o is None else f'{o:.3f}'} | {ratio} |")
        tc = sum(r["in_forward_ms"] or 0 for r in rows)
        to = sum(r["onnxruntime_ms"] or 0 for r in rows)
        print(f"| **sum** | | | {tc:.2f} | {to:.2f} | {tc / to:.1f}x |")
        kinds = {}
        fused = set(fused_ort) | {r["name"] for r in rows if r.get("fused_into")}
        for r in rows:
            # A fused pair under the kernel that runs both (expansion + depthwise,
            # projection + residual sum).
            runs = r.get("fused_into") or r["name"]
            pair = next((x.get("kernel") for x in rows if x["name"] == runs), None)
            kind = pair if r["name"] in fused and pair else r["kind"] or "reorder"
            k = kinds.setdefault(kind, [0.0, 0.0])
            k[0] += r["in_forward_ms"] or 0
            k[1] += r["onnxruntime_ms"] or 0
        print("\nBy kind: " + "; ".join(f"{k} {c:.2f} vs {o:.2f} ms" for k, (c, o) in kinds.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
