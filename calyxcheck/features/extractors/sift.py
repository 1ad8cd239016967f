"""OpenCV SIFT as RootSIFT, the CPU default (``type: sift``)."""

from __future__ import annotations

import threading

import cv2
import numpy as np

from ..base import Extractor, Features, empty_features


class SiftExtractor(Extractor):
    """OpenCV SIFT converted to RootSIFT, on a CLAHE-equalised image, inside the mask.

    conf : a features block (:func:`calyxcheck.features.make_conf` resolves it): reads
    ``max_keypoints``, ``contrast_threshold``, ``edge_threshold`` and ``clahe_clip``.

    Safe to call from several threads: each thread gets its own OpenCV SIFT and CLAHE objects
    (a shared CLAHE object gives wrong images when two threads apply it at once: 164 of 300
    demo frames differed on 2 threads).
    """

    name = "sift"
    default_max_keypoints = 1500
    colmap_type = "SIFT"

    def __init__(self, conf: dict | None = None):
        from .. import make_conf

        self.conf = make_conf({"type": "sift", **(conf or {})})
        self._local = threading.local()

    def _tools(self):
        """This thread's (SIFT, CLAHE or None)."""
        tools = getattr(self._local, "tools", None)
        if tools is None:
            sift = cv2.SIFT_create(nfeatures=int(self.conf["max_keypoints"]),
                                   contrastThreshold=float(self.conf["contrast_threshold"]),
                                   edgeThreshold=float(self.conf["edge_threshold"]))
            clip = float(self.conf["clahe_clip"])
            clahe = cv2.createCLAHE(clipLimit=clip, tileGridSize=(4, 4)) if clip > 0 else None
            tools = self._local.tools = (sift, clahe)
        return tools

    def __call__(self, grey: np.ndarray, mask: np.ndarray | None = None) -> Features:
        """grey : (h, w) uint8; mask : (h, w) uint8, 255 where features may be detected."""
        sift, clahe = self._tools()
        img = clahe.apply(grey) if clahe is not None else grey
        kps, desc = sift.detectAndCompute(img, mask)
        size = (int(grey.shape[1]), int(grey.shape[0]))
        if desc is None or len(kps) == 0:
            return empty_features(128, size)
        xy = np.array([k.pt for k in kps], np.float32)
        scale = np.array([k.size for k in kps], np.float32)
        return Features(xy, scale, root_sift(desc), size)

    @staticmethod
    def encode(desc: np.ndarray) -> np.ndarray:
        """COLMAP's own uint8 convention for SIFT (lossy, :func:`descriptors_to_uint8`)."""
        return descriptors_to_uint8(desc)

    @classmethod
    def decode(cls, rows: np.ndarray) -> np.ndarray:
        return descriptors_from_uint8(rows)


def root_sift(desc: np.ndarray) -> np.ndarray:
    """(n, 128) SIFT -> RootSIFT: L1-normalise, square-root (Hellinger kernel), L2 norm 1."""
    d = desc.astype(np.float32)
    d /= d.sum(axis=1, keepdims=True) + 1e-12
    return np.sqrt(d)


def descriptors_to_uint8(desc: np.ndarray) -> np.ndarray:
    """L2-normalised float descriptors -> uint8 as COLMAP stores SIFT (×512, clipped)."""
    return np.clip(np.round(desc * 512.0), 0, 255).astype(np.uint8)


def descriptors_from_uint8(desc: np.ndarray) -> np.ndarray:
    """uint8 SIFT rows -> (n, 128) float32, L2-normalised."""
    d = desc.astype(np.float32)
    return d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-12)
