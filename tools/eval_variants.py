"""Runs camal on the drive variants that `cargo run --release --example drive_variants`
wrote, and prints single-image and sequence R@1, R@5 and AUC-PR per variant, and the
share of detour frames (no true match) reported as confident matches.

    cargo run --release --example drive_variants -- \\
        ../shared/data/nordland-dev/summer ../shared/data/nordland-dev/winter /tmp/variants 1
    python3 tools/eval_variants.py /tmp/variants [--lag 10] [--radius 25] [--odometry] [-- extra camal options]

With --mcap it runs on the MCAP pairs `tools/variant_logs.py` wrote beside each variant
(positions from their /gnss, odometry from /odom), as on a real drive pair.

With --radius M the ground truth comes from the variants' position CSVs (a query is
right when its answer lies within M metres), and the table adds the median error in
metres; detour frames are still those without a true match in ground_truth.csv.

Standard library only; run from the repository root after `cargo build --release`.
"""

import argparse
import csv
import json
import os
import subprocess
import sys


def halves(d, out, radius):
    """Sequence R@1 over the queries that show original frames 0-499, and 500 on (from
    route.csv), with the run's own correctness: within radius metres, or in the ground
    truth's rows."""
    place = {int(r["frame"]): int(r["place"]) for r in csv.DictReader(open(os.path.join(d, "route.csv")))
             if r["traverse"] == "query"}
    gt = {int(r["query_index"]): {int(x) for x in r["reference_indices"].split(";") if x}
          for r in csv.DictReader(open(os.path.join(d, "ground_truth.csv")))}
    hits = [[0, 0], [0, 0]]
    for r in csv.DictReader(open(os.path.join(out, "matches.csv"))):
        q = int(r["query_index"])
        if radius:
            if r["error_m"] == "":
                continue
            ok = float(r["error_m"]) <= float(radius)
        else:
            ok = int(r["reference_index"]) in gt.get(q, ())
        h = hits[place[q] >= 500]
        h[0] += ok
        h[1] += 1
    return " / ".join(f"{h[0] / h[1]:.3f}" if h[1] else "-" for h in hits)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("variants")
    ap.add_argument("--lag", default=None)
    ap.add_argument("--pipeline", default="pipelines/camal.toml")
    ap.add_argument("--camal", default="target/release/camal")
    ap.add_argument("--radius", default=None, help="ground truth from positions, within this many metres")
    ap.add_argument("--odometry", action="store_true", help="the sequence stage uses the variants' odometry")
    ap.add_argument("--mcap", action="store_true",
                    help="run on the MCAP pairs tools/variant_logs.py wrote (positions from /gnss, odometry from /odom)")
    ap.add_argument("--halves", action="store_true",
                    help="also the sequence R@1 of the queries showing each half of the route (original frames "
                         "below 500 and from 500: settings chosen on one half are judged on the other)")
    ap.add_argument("extra", nargs="*")
    a = ap.parse_args()
    metres = " single median error (m) | sequence median error (m) |" if a.radius else ""
    metres += " sequence R@1, frames 0-499 / 500- |" if a.halves else ""
    print("| variant | queries | single R@1 | single R@5 | single AUC-PR | sequence R@1 | sequence R@5 | sequence AUC-PR | detour frames confident |" + metres)
    print("|---|---|---|---|---|---|---|---|---|" + ("---|---|" if a.radius else "") + ("---|" if a.halves else ""))
    for name in sorted(os.listdir(a.variants)):
        d = os.path.join(a.variants, name)
        if not os.path.isfile(os.path.join(d, "ground_truth.csv")):
            continue
        ref = os.path.join(d, "reference")
        if not os.path.isdir(ref):
            ref = None
        out = os.path.join(d, "out")
        cmd = [a.camal, "run", a.pipeline, "--output", out, "--no-rerun", "--no-mcap"]
        if a.mcap:
            cmd += ["--reference", os.path.join(d, "reference.mcap"), "--query", os.path.join(d, "query.mcap"),
                    "--poses", "/gnss"]
            cmd += ["--radius", a.radius] if a.radius else ["--ground-truth", os.path.join(d, "ground_truth.csv")]
            if a.odometry:
                cmd += ["--odometry", "/odom"]
        else:
            cmd += ["--query", os.path.join(d, "query")]
            if ref:
                cmd += ["--reference", ref]
            poses = ["--reference-poses", os.path.join(d, "reference_positions.csv"),
                     "--query-poses", os.path.join(d, "query_positions.csv")]
            if a.radius:
                cmd += poses + ["--radius", a.radius]
            else:
                cmd += ["--ground-truth", os.path.join(d, "ground_truth.csv")]
            if a.odometry:
                cmd += ["--odometry", os.path.join(d, "query_odometry.csv")] + ([] if a.radius else poses)
        if a.lag is not None:
            cmd += ["--lag", a.lag]
        cmd += a.extra
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            print(f"| {name} | failed: {r.stderr.strip()[-200:]} |")
            continue
        s = json.load(open(os.path.join(out, "summary.json")))
        gt = {int(row["query_index"]): row["reference_indices"] for row in csv.DictReader(open(os.path.join(d, "ground_truth.csv")))}
        lost = confident = 0
        for row in csv.DictReader(open(os.path.join(out, "matches.csv"))):
            if gt.get(int(row["query_index"]), "").strip() == "":
                lost += 1
                confident += float(row["score"]) >= 0.5
        im = s.get("single_image") or {"recall_at": s["recall_at"], "auc_pr": s["auc_pr"]}
        det = f"{confident}/{lost} = {100 * confident / lost:.1f}%" if lost else "-"
        extra = ""
        if a.radius:
            ie = (s.get("single_image") or s).get("error_m") or {}
            extra = f" {ie.get('median', float('nan')):.1f} | {(s.get('error_m') or {}).get('median', float('nan')):.1f} |"
        if a.halves:
            extra += " " + halves(d, out, a.radius) + " |"
        print(f"| {name} | {s['queries']} | {im['recall_at']['1']:.3f} | {im['recall_at']['5']:.3f} | {im['auc_pr']:.3f} | "
              f"{s['recall_at']['1']:.3f} | {s['recall_at']['5']:.3f} | {s['auc_pr']:.3f} | {det} |" + extra)
        sys.stdout.flush()


if __name__ == "__main__":
    main()
