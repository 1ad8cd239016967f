"""Mutual nearest neighbours with Lowe's ratio test (``matcher: nn-ratio``), for any
L2-normalised descriptors."""

from __future__ import annotations

import numpy as np

from ..base import Features, Matcher


class NNRatioMatcher(Matcher):
    """Mutual nearest neighbours with Lowe's ratio test on the descriptors (:func:`match`)."""

    name = "nn-ratio"
    parallel = True          # NumPy's product releases the GIL

    def __init__(self, ratio: float = 0.85, mutual: bool = True):
        self.ratio, self.mutual = float(ratio), bool(mutual)

    @classmethod
    def from_conf(cls, conf: dict) -> NNRatioMatcher:
        return cls(conf["ratio"], conf["mutual"])

    def __call__(self, f1: Features, f2: Features) -> np.ndarray:
        """(k, 2) int32 index pairs into ``f1`` and ``f2``."""
        return match(f1.descriptors, f2.descriptors, self.ratio, self.mutual)


def match(d1: np.ndarray, d2: np.ndarray, ratio: float = 0.85, mutual: bool = True) -> np.ndarray:
    """Nearest-neighbour matching with Lowe's ratio test (and optionally a mutual check).

    d1 : (n, d), d2 : (m, d) float32 L2-normalised descriptors. Returns (k, 2) int32 index
    pairs into d1, d2. One BLAS product gives all squared distances (2 - 2 cos), several times
    faster than OpenCV's brute-force matcher run in both directions.
    """
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.int32)
    sim = d1 @ d2.T
    rows = np.arange(len(d1))
    best = np.argmax(sim, axis=1)
    col_best = np.argmax(sim, axis=0) if mutual else None
    s_best = sim[rows, best]
    sim[rows, best] = -np.inf          # the second-best similarity is the row max without it
    s_second = sim.max(axis=1)
    keep = np.sqrt(np.maximum(2 - 2 * s_best, 0)) < ratio * np.sqrt(np.maximum(2 - 2 * s_second, 0))
    if mutual:
        keep &= col_best[best] == rows
    idx = np.nonzero(keep)[0]
    return np.stack([idx, best[idx]], axis=1).astype(np.int32)
