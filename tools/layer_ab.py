#!/usr/bin/env python3
"""Two (or more) builds of camal's CNN, layer by layer, on a shared, noisy machine.

Each build's `layer_times` example (copied aside after `cargo build --release
--examples`) runs in turn, round after round, so that a disturbance hits every build
alike; per layer the minimum over all rounds of its in-forward median is kept (the
least disturbed figure). Prints each layer, the sums per kind and the fastest whole
forward pass of each build.

    cp target/release/examples/layer_times /tmp/lt_before     # on the old commit
    cargo build --release --examples                          # on the new one
    python3 tools/layer_ab.py /tmp/lt_before target/release/examples/layer_times \
        [--model default|PATH] [--threads 2] [--rounds 4]
"""

import argparse
import json
import os
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("builds", nargs="+",
                    help="layer_times executables, each with its own flags if quoted (\"EXE --portable\")")
    ap.add_argument("--model", default="default")
    ap.add_argument("--threads", default="2")
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args()
    best = [{} for _ in args.builds]
    forward = [float("inf") for _ in args.builds]
    kinds = {}
    for _ in range(args.rounds):
        for i, exe in enumerate(args.builds):
            exe, *flags = exe.split()
            out = subprocess.run([exe, args.model, args.threads, "--json", *flags], cwd=ROOT, check=True,
                                 capture_output=True, text=True).stdout
            d = json.loads(out)
            forward[i] = min(forward[i], d["forward_ms"])
            for layer in d["layers"]:
                name = layer["name"]
                kinds[name] = layer["kind"]
                best[i][name] = min(best[i].get(name, float("inf")), layer["in_forward_ms"])
    names = list(kinds)
    labels = [" ".join([os.path.basename(b.split()[0])] + b.split()[1:]) for b in args.builds]
    print(f"{args.model}, {args.threads} threads, minimum over {args.rounds} rounds (ms)")
    print("\t".join(["layer"] + labels))
    for n in names:
        print("\t".join([n] + [f"{b[n]:.3f}" for b in best]))
    for kind in sorted(set(kinds.values())):
        print("\t".join([f"sum {kind}"] + [f"{sum(b[n] for n in names if kinds[n] == kind):.3f}" for b in best]))
    print("\t".join(["sum"] + [f"{sum(b.values()):.3f}" for b in best]))
    print("\t".join(["forward"] + [f"{f:.2f}" for f in forward]))


if __name__ == "__main__":
    main()
