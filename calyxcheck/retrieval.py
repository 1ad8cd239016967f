"""Weight-free global retrieval: VLAD over local descriptors, vocabulary trained per phantom.

NetVLAD (the paper's retrieval) needs weights that no package here ships; VLAD with a
vocabulary trained on the phantom's own reference frames needs none, and on one phantom's walls
it is what retrieval has to tell apart anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.spatial.distance import cdist


@dataclass
class Vocabulary:
    """k cluster centres (k, d) of L2-normalised local descriptors."""

    centers: np.ndarray

    @classmethod
    def train(cls, descriptors: list[np.ndarray], k: int = 64, max_samples: int = 40_000,
              seed: int = 0) -> "Vocabulary":
        """k-means over a random sample of the given per-image descriptor arrays.

        The sample is drawn from the descriptors as if concatenated, without concatenating
        them (2100 keyframes of ~1000 SIFT descriptors are ~1 GB), and seeded with k-means++
        (:func:`kmeans_pp`, SciPy's ``kmeans2(minit="++")`` pick for pick), then 10 Lloyd
        iterations."""
        rng = np.random.default_rng(seed)
        parts = [d for d in descriptors if len(d)]
        offsets = np.cumsum([0] + [len(d) for d in parts])
        n = int(offsets[-1])
        if n < k:
            raise ValueError(f"only {n} descriptors to train a {k}-word vocabulary")
        rows = rng.choice(n, min(max_samples, n), replace=False)
        part = np.searchsorted(offsets, rows, side="right") - 1
        sample = np.stack([parts[i][r] for i, r in zip(part, rows - offsets[part])]).astype(np.float64)
        init = kmeans_pp(sample, k, int(rng.integers(2**31)))
        centers, _ = kmeans2(sample, init, minit="matrix", iter=10)
        return cls(centers.astype(np.float32))

    def vlad(self, desc: np.ndarray) -> np.ndarray:
        """(n, d) descriptors -> (k*d,) VLAD: residual sums, intra- and power-normalised, L2 = 1."""
        k, d = self.centers.shape
        if len(desc) == 0:
            return np.zeros(k * d, np.float32)
        # nearest word (|x|^2 is the same for every word); the residual sums as one product
        # with the one-hot assignment, ~2.5x faster than np.add.at on ~1000 descriptors
        assign = np.argmin((self.centers ** 2).sum(1)[None] - 2 * desc @ self.centers.T, axis=1)
        onehot = np.zeros((k, len(desc)), np.float32)
        onehot[assign, np.arange(len(desc))] = 1.0
        v = onehot @ desc.astype(np.float32) - onehot.sum(1)[:, None] * self.centers
        v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-12   # intra-normalisation
        v = v.ravel()
        v = np.sign(v) * np.sqrt(np.abs(v))                      # power normalisation
        return v / (np.linalg.norm(v) + 1e-12)


def kmeans_pp(data: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k-means++ seeds (k, d) of ``data`` (n, d) float64: the picks of SciPy's
    ``kmeans2(data, k, minit="++", seed=seed)`` (a legacy ``RandomState(seed)``, the same
    draws), with each point's squared distance to the nearest seed kept and updated by the
    newest seed instead of recomputed to all seeds: O(k n d), not O(k^2 n d) (19 s -> 0.3 s
    for 64 words on 40 000 SIFT descriptors here)."""
    rng = np.random.RandomState(seed)
    init = np.empty((int(k), data.shape[1]))
    init[0] = data[rng.randint(data.shape[0])]
    d2 = np.full(len(data), np.inf)
    for i in range(1, int(k)):
        np.minimum(d2, cdist(init[i - 1:i], data, metric="sqeuclidean")[0], out=d2)
        cum = (d2 / d2.sum()).cumsum()
        init[i] = data[int(np.searchsorted(cum, rng.uniform()))]
    return init


def top_k(query: np.ndarray, database: np.ndarray, k: int, exclude: np.ndarray | None = None) -> np.ndarray:
    """Indices (nq, k) of the most similar database rows by cosine similarity.

    query : (nq, D), database : (nd, D) L2-normalised; exclude : (nq, nd) bool, True = ranked
    last: where fewer than k rows are left, the row is padded with excluded indices, so a
    caller that must never see them checks ``exclude`` itself.
    """
    sim = query @ database.T
    if exclude is not None:
        sim = np.where(exclude, -np.inf, sim)
    k = min(k, database.shape[0])
    idx = np.argpartition(-sim, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(sim, idx, axis=1), axis=1)
    return np.take_along_axis(idx, order, axis=1)
