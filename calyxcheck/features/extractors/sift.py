"""OpenCV SIFT as RootSIFT, the CPU default (``type: sift``)."""

from __future__ import annotations

import threading

import cv2
import numpy as np

from ..base import Extractor, Features, empty_features


class SiftExtractor(Extractor):
    """OpenCV SIFT converted to RootSIFT, on a CLAHE-equalised image, inside the mask.

    conf : a features block (:func:`calyxcheck.features.make_conf` resolves it): reads
    ``max_keypoints``, ``contrast_threshold``, ``edge_threshold``, ``clahe_clip`` and
    ``first_octave``.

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
        """grey : (h, w) uint8; mask : (h, w) uint8, 255 where features may be detected.

        ``first_octave`` -1 is OpenCV's own scale space, which starts from the image doubled.
        OpenCV has no setting for 0, so the image is halved by area averaging and OpenCV's
        doubling brings it back to the image's own resolution: the octaves from 0 up, at a
        third of the cost (48 to 14 ms per 320 px frame on one core; ~350 keypoints instead
        of ~1000). On demo frames 84 % of these keypoints lie within 1 px of one of the full
        scale space's keypoints of the same size (median 0.08 px, mean offset < 0.02 px,
        descriptor cosine 0.997). The mask is halved so that a keypoint's whole 2x2 block was
        inside it.
        """
        sift, clahe = self._tools()
        img = clahe.apply(grey) if clahe is not None else grey
        size = (int(grey.shape[1]), int(grey.shape[0]))
        sx = sy = 1.0
        if int(self.conf["first_octave"]) == 0:
            half = (max(size[0] // 2, 1), max(size[1] // 2, 1))
            sx, sy = size[0] / half[0], size[1] / half[1]
            img = cv2.resize(img, half, interpolation=cv2.INTER_AREA)
            if mask is not None:
                mask = np.where(cv2.resize(mask, half, interpolation=cv2.INTER_AREA) >= 255,
                                255, 0).astype(np.uint8)
        kps, desc = sift.detectAndCompute(img, mask)
        if desc is None or len(kps) == 0:
            return empty_features(128, size)
        xy = np.array([k.pt for k in kps], np.float32)
        scale = np.array([k.size for k in kps], np.float32)
        if sx != 1.0 or sy != 1.0:
            # OpenCV reports a keypoint of its doubled image at half its coordinates, 0.25 px
            # off the true position in the image it was given (its resize aligns pixel
            # centres); the reference's keypoints (first octave -1) carry that 0.25 px, so the
            # halved image's keypoints are put back where OpenCV would have put them
            xy = (xy + 0.25) * np.array([sx, sy], np.float32) - 0.25
            scale *= np.float32(0.5 * (sx + sy))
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
