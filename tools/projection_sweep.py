"""Single-image recall against the projection's dimensions and whitening, in numpy:
the computation camal's projection stage makes (PCA with whitening, learned on the
reference alone, eigenvalues regularised by 1% of their mean), on the full
descriptors of two traverses.

    camal index pipelines/camal.toml --database /tmp/s.camaldb
    camal index pipelines/camal.toml --reference ../shared/data/nordland-dev/winter \\
        --database /tmp/w.camaldb --output /tmp/w   # with the summer codebook as a file
    python3 tools/projection_sweep.py /tmp/s.camaldb /tmp/w.camaldb [--tolerance 2]

Needs numpy. Prints R@1 / R@5 / R@10 for the full descriptor and each setting.
"""

import argparse
import json
import struct

import numpy as np


def load(path):
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    t = json.loads(b[8 : 8 + n])["descriptors"]
    s, e = t["data_offsets"]
    return np.frombuffer(b[8 + n + s : 8 + n + e], dtype=np.float16).reshape(t["shape"]).astype(np.float32)


def recall(q, r, tol):
    top = np.argsort(-(q @ r.T), 1)[:, :10]
    ok = np.abs(top - np.arange(len(q))[:, None]) <= tol
    return ok[:, 0].mean(), ok[:, :5].any(1).mean(), ok.any(1).mean()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reference")
    ap.add_argument("query")
    ap.add_argument("--tolerance", type=int, default=2)
    a = ap.parse_args()
    ref, qry = load(a.reference), load(a.query)
    print("full", " ".join(f"{v:.3f}" for v in recall(qry, ref, a.tolerance)))
    mu = ref.mean(0)
    xc = ref - mu
    lam, u = np.linalg.eigh(xc @ xc.T)
    order = np.argsort(-lam)
    lam, u = np.maximum(lam[order], 1e-12), u[:, order]
    for k in [128, 256, 512, 768]:
        k = min(k, len(ref) - 1)
        v = (xc.T @ u[:, :k]) / np.sqrt(lam[:k])
        reg = lam[:k] + 0.01 * lam[:k].mean()
        for w in [0.5, 0.25, 0.0]:
            def project(x):
                y = (x - mu) @ v / reg**w
                return y / np.linalg.norm(y, axis=1, keepdims=True)

            print(f"dims {k} whitening {w}", " ".join(f"{x:.3f}" for x in recall(project(qry), project(ref), a.tolerance)))


if __name__ == "__main__":
    main()
