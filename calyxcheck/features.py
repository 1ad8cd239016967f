"""Local features and matching behind one interface (the seam for learned features).

A backend turns a grey image and its field-stop mask into keypoints and descriptors; a matcher
turns two descriptor sets into index pairs. The reference and localization stages only see
:class:`Features` and :func:`match`, so ALIKED + LightGlue can be added next to SIFT without
touching them.

Coordinates are OpenCV pixels (centre of the top-left pixel at (0, 0)); COLMAP's database
wants them +0.5, which :mod:`calyxcheck.reconstruction` adds when writing.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .io import merge_conf

DEFAULT_CONF = {
    "type": "sift",
    "max_keypoints": 1500,          # strongest responses kept per image
    "contrast_threshold": 0.01,     # OpenCV's default 0.04 finds ~40 features on realistic walls
    "edge_threshold": 10.0,
    "clahe_clip": 2.0,              # local contrast equalisation before detection (0: off)
    "ratio": 0.85,                  # Lowe's ratio test
    "mutual": True,                 # keep only mutual nearest neighbours
}


@dataclass
class Features:
    """Keypoints and descriptors of one image.

    keypoints : (n, 2) float32 pixel coordinates (OpenCV convention)
    scales : (n,) float32 keypoint size in pixels
    descriptors : (n, d) float32, L2-normalised rows (RootSIFT for SIFT)
    """

    keypoints: np.ndarray
    scales: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.keypoints)


def make_conf(conf: dict | None) -> dict:
    """DEFAULT_CONF updated with ``conf``; unknown keys and feature types are an error."""
    out = merge_conf(DEFAULT_CONF, conf, "feature")
    if out["type"] != "sift":
        raise ValueError(f"feature type {out['type']!r} is not available (only 'sift' so far)")
    return out


class SiftExtractor:
    """OpenCV SIFT converted to RootSIFT, on a CLAHE-equalised image, inside the mask."""

    def __init__(self, conf: dict | None = None):
        self.conf = make_conf(conf)
        self._sift = cv2.SIFT_create(nfeatures=int(self.conf["max_keypoints"]),
                                     contrastThreshold=float(self.conf["contrast_threshold"]),
                                     edgeThreshold=float(self.conf["edge_threshold"]))
        clip = float(self.conf["clahe_clip"])
        self._clahe = cv2.createCLAHE(clipLimit=clip, tileGridSize=(4, 4)) if clip > 0 else None

    def __call__(self, grey: np.ndarray, mask: np.ndarray | None = None) -> Features:
        """grey : (h, w) uint8; mask : (h, w) uint8, 255 where features may be detected."""
        img = self._clahe.apply(grey) if self._clahe is not None else grey
        kps, desc = self._sift.detectAndCompute(img, mask)
        if desc is None or len(kps) == 0:
            return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                            np.zeros((0, 128), np.float32))
        xy = np.array([k.pt for k in kps], np.float32)
        size = np.array([k.size for k in kps], np.float32)
        return Features(xy, size, root_sift(desc))


def root_sift(desc: np.ndarray) -> np.ndarray:
    """(n, 128) SIFT -> RootSIFT: L1-normalise, square-root (Hellinger kernel), L2 norm 1."""
    d = desc.astype(np.float32)
    d /= d.sum(axis=1, keepdims=True) + 1e-12
    return np.sqrt(d)


def descriptors_to_uint8(desc: np.ndarray) -> np.ndarray:
    """L2-normalised float descriptors -> uint8 as COLMAP stores SIFT (×512, clipped)."""
    return np.clip(np.round(desc * 512.0), 0, 255).astype(np.uint8)


def descriptors_from_uint8(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    return d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-12)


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


def make_extractor(conf: dict | None):
    """The extractor named by ``conf['type']``."""
    return SiftExtractor(conf)


def verify_pair(kp1: np.ndarray, kp2: np.ndarray, matches: np.ndarray, camera,
                threshold_px: float = 1.0, confidence: float = 0.999,
                normalized: tuple[np.ndarray, np.ndarray] | None = None, pose: bool = True,
                method: int = cv2.USAC_MAGSAC):
    """Essential-matrix RANSAC (OpenCV USAC-MAGSAC) of one image pair of the same camera.

    kp1, kp2 : (n, 2), (m, 2) pixel keypoints; matches : (k, 2) indices; camera : the
    :class:`~calyxcheck.camera.Camera` (its distortion is removed first, so the threshold holds
    across the whole wide-angle field). Returns ``(inlier_mask (k,) bool, E (3, 3) or None,
    R (3, 3), t (3,))`` with ``x2 ~ R x1 + t`` (camera 2 from camera 1, unit-length t).
    ``normalized``, optional: :func:`normalized_keypoints` of ``kp1`` and ``kp2``, for callers
    that verify one image against many (the undistortion is then done once per image).
    ``pose=False`` skips ``recoverPose`` (R and t are then identity and zero) for callers that
    only need the inliers; ``method`` is the OpenCV robust estimator.
    """
    k = len(matches)
    none = (np.zeros(k, bool), None, np.eye(3), np.zeros(3))
    if k < 8:
        return none
    if normalized is None:
        n1 = normalized_keypoints(camera, kp1[matches[:, 0]])
        n2 = normalized_keypoints(camera, kp2[matches[:, 1]])
    else:
        n1, n2 = normalized[0][matches[:, 0]], normalized[1][matches[:, 1]]
    thr = threshold_px / float(np.sqrt(camera.fx * camera.fy))
    E, inl = cv2.findEssentialMat(n1, n2, np.eye(3), method, confidence, thr)
    if E is None or inl is None or E.shape != (3, 3):
        return none
    inl = inl.ravel().astype(bool)
    if not pose:
        return inl, E, np.eye(3), np.zeros(3)
    # recoverPose's cheirality test is not used to prune inliers: on the rotation-dominated
    # motion of a deflecting scope tip it rejects most correct matches (tiny baseline)
    _, R, t, _ = cv2.recoverPose(E, n1, n2, np.eye(3), mask=inl.astype(np.uint8).copy())
    return inl, E, R, t.ravel()


def normalized_keypoints(camera, uv: np.ndarray) -> np.ndarray:
    """(n, 2) pixels -> (n, 2) undistorted normalized image coordinates (float64)."""
    xyd = np.stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy], axis=1)
    return camera.undistort_normalized(xyd.astype(np.float64))
