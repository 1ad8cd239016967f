"""Weight-free global retrieval: VLAD over local descriptors, vocabulary trained per phantom.

NetVLAD (the paper's retrieval) needs weights that no package here ships; VLAD with a
vocabulary trained on the phantom's own reference frames needs none, and on one phantom's walls
it is what retrieval has to tell apart anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import kmeans2


@dataclass
class Vocabulary:
    """k cluster centres (k, d) of L2-normalised local descriptors."""

    centers: np.ndarray

    @classmethod
    def train(cls, descriptors: list[np.ndarray], k: int = 64, max_samples: int = 40_000,
              seed: int = 0) -> "Vocabulary":
        """k-means over a random sample of the given per-image descriptor arrays."""
        rng = np.random.default_rng(seed)
        alld = np.concatenate([d for d in descriptors if len(d)]) if descriptors else np.zeros((0, 1))
        if len(alld) < k:
            raise ValueError(f"only {len(alld)} descriptors to train a {k}-word vocabulary")
        sample = alld[rng.choice(len(alld), min(max_samples, len(alld)), replace=False)]
        centers, _ = kmeans2(sample.astype(np.float64), k, minit="++", seed=int(rng.integers(2**31)),
                             iter=10)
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


def top_k(query: np.ndarray, database: np.ndarray, k: int, exclude: np.ndarray | None = None) -> np.ndarray:
    """Indices (nq, k) of the most similar database rows by cosine similarity.

    query : (nq, D), database : (nd, D) L2-normalised; exclude : (nq, nd) bool, True = never return.
    """
    sim = query @ database.T
    if exclude is not None:
        sim = np.where(exclude, -np.inf, sim)
    k = min(k, database.shape[0])
    idx = np.argpartition(-sim, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(sim, idx, axis=1), axis=1)
    return np.take_along_axis(idx, order, axis=1)
