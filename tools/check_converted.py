#!/usr/bin/env python3
"""Check a converted camal .safetensors model against tests/fixtures/cnn_reference.json.

Why: tools/convert_model.py writes the network as JSON metadata plus unfolded tensors,
and the Rust loader interprets exactly that. This script is a second, numpy-only
interpreter of the same file, written the way the Rust side works (own safetensors
parser, batch norm folded into the conv weights at load time, float32 arithmetic,
padding "same" resolved for the actual input size or an explicit [top, left, bottom,
right] list), and compares every layer recorded in the fixture (produced from the
original .pth by the independent tools/reference_forward.py). It needs no weights
download, only the converted file.

Rerun:
    python3 tools/check_converted.py models/efficientnet-lite0-b10.safetensors
    python3 tools/check_converted.py /tmp/models/mobilenet-v2-b10.safetensors
Exit status 1 if any recorded layer differs by more than --tol (max abs error relative
to the layer's max abs value).
"""

import argparse
import json
import os
import struct
import sys

import numpy as np


def load(path):
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        body = f.read()
    meta = header.pop("__metadata__")
    tensors = {}
    end = 0
    for name, info in header.items():
        assert info["dtype"] == "F32", name
        b, e = info["data_offsets"]
        end = max(end, e)
        tensors[name] = np.frombuffer(body, dtype="<f4", count=(e - b) // 4, offset=b).reshape(info["shape"])
    assert end == len(body), "trailing bytes after the last tensor"
    return meta, tensors


def same_pad(n, k, s):
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return total // 2, total - total // 2


def conv(x, w, b, stride, pad, groups):
    """x [C,H,W] f32; w [O, C/groups, kh, kw] (BN folded); explicit pad (t, l, b, r)."""
    c, h, wd = x.shape
    o, cg, kh, kw = w.shape
    t, l, bo, r = pad
    xp = np.pad(x, ((0, 0), (t, bo), (l, r)))
    sh, sw = stride
    ho, wo = (h + t + bo - kh) // sh + 1, (wd + l + r - kw) // sw + 1
    out = np.zeros((o, ho, wo), dtype=np.float32)
    og = o // groups
    for i in range(kh):
        for j in range(kw):
            tap = xp[:, i:i + sh * (ho - 1) + 1:sh, j:j + sw * (wo - 1) + 1:sw]
            if groups == 1:
                out += np.einsum("oc,chw->ohw", w[:, :, i, j], tap, dtype=np.float32)
            elif groups == c and cg == 1 and og == 1:
                out += w[:, 0, i, j][:, None, None] * tap
            else:
                for g in range(groups):
                    out[g * og:(g + 1) * og] += np.einsum(
                        "oc,chw->ohw", w[g * og:(g + 1) * og, :, i, j], tap[g * cg:(g + 1) * cg])
    return out + b[:, None, None]


def run(meta, tensors, pixels):
    net = json.loads(meta["camal.network"])
    inp = net["input"]
    assert inp["channel_order"] == "rgb"
    x = (pixels.astype(np.float32) - np.array(inp["mean"], np.float32)) / np.array(inp["std"], np.float32)
    acts = {"input": np.ascontiguousarray(x.transpose(2, 0, 1))}
    for layer in net["layers"]:
        name = layer["name"]
        if layer["op"] == "add":
            a, b = (acts[i] for i in layer["inputs"])
            acts[name] = a + b
            continue
        assert layer["op"] == "conv", layer["op"]
        (src,) = layer["inputs"]
        x = acts[src]
        w = tensors[name + ".weight"]
        kh, kw = layer["kernel"]
        assert w.shape == (layer["out_channels"], x.shape[0] // layer["groups"], kh, kw), (name, w.shape)
        bias = tensors.get(name + ".bias", np.zeros(w.shape[0], np.float32)) if layer["bias"] else np.zeros(w.shape[0], np.float32)
        if layer.get("batch_norm"):
            eps = np.float32(layer["batch_norm"]["eps"])
            scale = tensors[name + ".bn.weight"] / np.sqrt(tensors[name + ".bn.running_var"] + eps)
            w = w * scale[:, None, None, None]
            bias = (bias - tensors[name + ".bn.running_mean"]) * scale + tensors[name + ".bn.bias"]
        if layer["padding"] == "same":
            t, bo = same_pad(x.shape[1], kh, layer["stride"][0])
            l, r = same_pad(x.shape[2], kw, layer["stride"][1])
            pad = (t, l, bo, r)
        else:
            pad = tuple(layer["padding"])
        y = conv(x, w.astype(np.float32), bias.astype(np.float32), layer["stride"], pad, layer["groups"])
        act = layer["activation"]
        if act == "relu":
            y = np.maximum(y, 0)
        elif act == "relu6":
            y = np.clip(y, 0, 6)
        else:
            assert act == "none", act
        acts[name] = y
    return net, acts


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="converted .safetensors")
    ap.add_argument("--fixture", default=os.path.join(here, "..", "tests", "fixtures", "cnn_reference.json"))
    ap.add_argument("--tol", type=float, default=1e-4)
    args = ap.parse_args()

    meta, tensors = load(args.model)
    h = np.arange(224).reshape(224, 1, 1)
    w = np.arange(224).reshape(1, 224, 1)
    c = np.arange(3).reshape(1, 1, 3)
    pixels = ((h * 7 + w * 13 + c * 31 + (h * w) % 17) % 256).astype(np.uint8)
    net, acts = run(meta, tensors, pixels)
    ref = json.load(open(args.fixture))["models"][net["name"]]["layers"]
    ok = True
    for lname, rec in ref.items():
        if lname not in acts:
            print(f"{lname}: not in the converted model (cut earlier)")
            continue
        a = acts[lname].astype(np.float64)
        n = rec["stored_channels"]
        assert list(a.shape) == rec["shape"], (lname, a.shape, rec["shape"])
        want = np.array(rec["channels"]).reshape([n] + rec["shape"][1:])
        got = a[:n]
        err = np.abs(got - want).max() / max(np.abs(want).max(), 1e-12)
        merr = np.abs(a.mean(axis=(1, 2)) - np.array(rec["channel_mean"])).max()
        good = err <= args.tol and merr <= args.tol * max(np.abs(rec["channel_mean"]).max(), 1)
        ok &= good
        print(f"{net['name']} {lname:7s} {str(rec['shape']):15s} rel max err {err:.2e}  "
              f"channel-mean max abs err {merr:.2e}  {'ok' if good else 'FAIL'}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
