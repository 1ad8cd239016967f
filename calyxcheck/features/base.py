"""What every local-feature backend is: :class:`Features`, and the :class:`Extractor` and
:class:`Matcher` base classes that a backend subclasses (one class in one file, under
``calyxcheck/features/extractors/`` or ``calyxcheck/features/matchers/``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np


@dataclass
class Features:
    """Keypoints and descriptors of one image.

    keypoints : (n, 2) float32 pixel coordinates (OpenCV convention)
    scales : (n,) float32 keypoint size in pixels
    descriptors : (n, d) float32, L2-normalised rows (RootSIFT for SIFT)
    image_size : (width, height) px of the image, for matchers that normalise keypoints
    """

    keypoints: np.ndarray
    scales: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int] | None = None

    def __len__(self) -> int:
        return len(self.keypoints)


def empty_features(dim: int, image_size: tuple[int, int] | None = None) -> Features:
    """Features of an image with no keypoint, ``dim``-D descriptors."""
    return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                    np.zeros((0, dim), np.float32), image_size)


class Extractor:
    """A local-feature backend: ``extractor(grey, mask) -> Features``.

    A subclass in ``calyxcheck/features/extractors/<name>.py`` (``-`` in a name is ``_`` in
    the file name) is found by :func:`calyxcheck.features.make_extractor` from the features
    block's ``type``. ``conf`` is the resolved features block when the extractor was made by
    it (what the localization stage must use again), the backend's own options otherwise.
    """

    name: ClassVar[str]
    default_max_keypoints: ClassVar[int]      # the features block's max_keypoints: null
    #: the ``pycolmap.FeatureExtractorType`` member the database rows are written with
    colmap_type: ClassVar[str] = "UNDEFINED"
    conf: dict

    @classmethod
    def from_conf(cls, conf: dict) -> Extractor:
        """The backend set up from a resolved features block (:func:`~calyxcheck.features.make_conf`)."""
        return cls(conf)

    def __call__(self, grey: np.ndarray, mask: np.ndarray | None = None) -> Features:
        """grey : (h, w) uint8; mask : (h, w) uint8, non-zero where features may lie."""
        raise NotImplementedError

    @staticmethod
    def encode(desc: np.ndarray) -> np.ndarray:
        """(n, d) float32 descriptors -> the (n, cols) uint8 rows of the COLMAP database:
        by default the float32 values byte for byte (lossless, cols = 4 d)."""
        return np.ascontiguousarray(desc, np.float32).view(np.uint8).reshape(len(desc), 4 * desc.shape[1])

    @classmethod
    def decode(cls, rows: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`encode`: (n, cols) uint8 -> (n, d) float32."""
        if rows.shape[1] % 4:
            raise ValueError(f"{rows.shape[1]} bytes per descriptor is not a float32 {cls.name} "
                             "descriptor (the database holds another feature type)")
        return np.ascontiguousarray(rows).view(np.float32).reshape(len(rows), rows.shape[1] // 4)


class Matcher:
    """A matcher backend: ``matcher(f1, f2) -> (k, 2) int32`` index pairs into ``f1``, ``f2``.

    A subclass in ``calyxcheck/features/matchers/<name>.py`` is found by
    :func:`calyxcheck.features.make_matcher` from the features block's ``matcher``.
    """

    name: ClassVar[str]
    #: feature types whose descriptors it can match; empty: any
    feature_types: ClassVar[tuple[str, ...]] = ()
    #: whether pairs may be matched in several threads at once (the reference's match_pairs)
    parallel: bool = False
    #: whether it runs torch on the CPU (match_pairs then gives each thread one torch thread)
    torch_cpu: bool = False

    @classmethod
    def from_conf(cls, conf: dict) -> Matcher:
        """The matcher set up from a resolved features block."""
        return cls(conf)

    def __call__(self, f1: Features, f2: Features) -> np.ndarray:
        raise NotImplementedError
