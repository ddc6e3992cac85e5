"""Cross-validated choice of the projection's settings (issue 30): single-image recall of
PCA-whitened VLAD descriptors against the full descriptor, with the settings judged on a
half of the route they were not chosen on.

    camal index pipelines/camal.toml --database /tmp/pj/s.camaldb -o /tmp/pj/s
    camal index WINTER.toml --database /tmp/pj/w.camaldb   # winter, the summer codebook
    python3 tools/projection_cv.py /tmp/pj/s.camaldb /tmp/pj/w.camaldb

For each half H of the route (frames 0-499, 500-998) and each setting (dimensions,
whitening exponent, eigenvalue shrink), two figures, R@1 within 2 frames:
- own: the projection learned on H's reference frames, queries and map both of H (as
  camal learns it on the map's own reference);
- other: learned on the other half's reference frames, applied to H (a projection that
  meets places it never saw: a map grown by appends, a shipped projection file).
The computation is camal's (tools/projection_sweep.py): the Gram trick over the
reference frames, centred, eigenvalues regularised by `shrink` of their mean, each
component divided by its regularised eigenvalue to the power `whitening`.

Needs numpy.
"""

import argparse
import sys

import numpy as np

sys.path.insert(0, __import__("os").path.dirname(__import__("os").path.abspath(__file__)))
from projection_sweep import load  # noqa: E402


def r_at_1(q, r, tol, qi, ri):
    s = q @ r.T
    best = ri[np.argmax(s, 1)]
    return float((np.abs(best - qi) <= tol).mean())


def learn(x):
    mu = x.mean(0)
    xc = x - mu
    lam, u = np.linalg.eigh(xc @ xc.T)
    order = np.argsort(-lam)
    lam, u = np.maximum(lam[order], 1e-12), u[:, order]
    return mu, xc, lam, u


def projector(model, k, whitening, shrink):
    mu, xc, lam, u = model
    k = min(k, len(lam) - 1)
    v = (xc.T @ u[:, :k]) / np.sqrt(lam[:k])
    reg = (lam[:k] + shrink * lam[:k].mean()) ** whitening

    def project(x):
        y = (x - mu) @ v / reg
        return y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-30)

    return project


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reference")
    ap.add_argument("query")
    ap.add_argument("--tolerance", type=int, default=2)
    ap.add_argument("--split", type=int, default=500)
    ap.add_argument("--dims", default="64,128,256,384,499")
    ap.add_argument("--whitening", default="0,0.125,0.25,0.5")
    ap.add_argument("--shrink", default="0.01,0.1,1")
    a = ap.parse_args()
    ref, qry = load(a.reference), load(a.query)
    n = min(len(ref), len(qry))
    halves = [np.arange(0, a.split), np.arange(a.split, n)]
    models = [learn(ref[h]) for h in halves]
    print("| setting | " + " | ".join(f"half {h[0]}-{h[-1]}: own / other" for h in halves) + " |")
    print("|---|" + "---|" * len(halves))
    print("| full descriptor | " + " | ".join(
        f"{r_at_1(qry[h], ref[h], a.tolerance, h, h):.3f}" for h in halves) + " |", flush=True)
    for k in map(int, a.dims.split(",")):
        for w in map(float, a.whitening.split(",")):
            for s in map(float, a.shrink.split(",")):
                cells = []
                for i, h in enumerate(halves):
                    figs = []
                    for m in (models[i], models[1 - i]):
                        p = projector(m, k, w, s)
                        figs.append(r_at_1(p(qry[h]), p(ref[h]), a.tolerance, h, h))
                    cells.append(f"{figs[0]:.3f} / {figs[1]:.3f}")
                print(f"| dims {k}, whitening {w}, shrink {s} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
