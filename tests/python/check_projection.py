"""Independent check of camal's projection: PCA with whitening computed here by an SVD
of the centred reference descriptors (numpy), compared with the projected database
camal wrote. Components have arbitrary signs, so the comparison is of the projected
descriptors' Gram matrices, which do not depend on them.

usage: check_projection.py FULL.camaldb PROJECTED.camaldb WHITENING [TRAIN_FRAMES]

With TRAIN_FRAMES the projection is learned, as `[descriptor] train_frames` asks, from
that many evenly spaced references (frame i of n when ceil(i f / n) steps up), and the
comparison covers every reference, those it did not learn from included.
"""
import json
import struct
import sys

import numpy as np


def load(path):
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    h = json.loads(b[8 : 8 + n])
    t = h["descriptors"]
    s, e = t["data_offsets"]
    return np.frombuffer(b[8 + n + s : 8 + n + e], dtype=np.float16).reshape(t["shape"]).astype(np.float64)


full, proj = load(sys.argv[1]), load(sys.argv[2])
n, k = proj.shape
assert full.shape[0] == n, (full.shape, proj.shape)
f = int(sys.argv[4]) if len(sys.argv) > 4 else n
i = np.arange(n)
kept = full[(n <= f) | (-(-(i * f) // n) != -(-((i + 1) * f) // n))]
assert len(kept) == min(n, f), len(kept)
mu = kept.mean(0)
_, s, vt = np.linalg.svd(kept - mu, full_matrices=False)
lam = s[:k] ** 2
w = float(sys.argv[3])
xc = full - mu
y = (xc @ vt[:k].T) / (lam + 0.01 * lam.mean()) ** w
y /= np.linalg.norm(y, axis=1, keepdims=True)
want = y @ y.T
got = proj @ proj.T
err = np.abs(want - got).max()
print(f"{n} references ({len(kept)} learned from), {k} dims: max |Gram difference| {err:.4f}")
assert err < 0.03, err
