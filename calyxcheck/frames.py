"""Stage 'frames': endoscope video -> stride-sampled frames, field-stop mask, per-frame quality.

The endoscope image is a bright disc (the field stop of the scope's optics) on black. The disc
is found from the video itself: the per-pixel maximum over the sampled frames is bright wherever
the scope ever sees anything, a threshold relative to its 99th percentile gives a first circle,
and the circle is refined to the half-way crossing of the rim's edge along rays, to a fraction of
a pixel. Frames are read twice (once to find the disc, once to write and score frames) so that
memory does not grow with the video's length and a video without a field stop fails before
anything is written.

Pixel coordinates follow OpenCV (and :mod:`calyxcheck.camera`): the centre of pixel ``(0, 0)``
is at ``(0.0, 0.0)``, x to the right, y down.

Example
-------
>>> table = extract_frames("v01.mp4", "frames/v01/images", stride=2,
...                        mask_path="frames/v01/mask.png")          # doctest: +SKIP
>>> meta = frames_metadata(table)                                     # doctest: +SKIP
>>> meta["fps"], meta["mask_cx"], meta["mask_r"]                      # doctest: +SKIP
"""

from __future__ import annotations

# cv2 first: importing it after pycolmap crashed cv2.imwrite of a PNG (see DESIGN.md).
import cv2  # isort: skip

import argparse
import json
import logging
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from calyxcheck.io import atomic_write_image, atomic_write_parquet, merge_conf

__all__ = [
    "VideoError",
    "FieldStop",
    "DEFAULT_CONF",
    "detect_field_stop",
    "extract_frames",
    "frames_metadata",
    "frames_main",
]

logger = logging.getLogger(__name__)

DEFAULT_CONF = {
    "stride": 2,           # keep source frames 0, stride, 2*stride, ...
    "image_format": "jpg",  # jpg | png
    "jpeg_quality": 95,    # 0-100, jpg only
    "mask_erode_px": 3,    # shrink the field-stop circle by this many pixels for the mask
    "max_size": 640,       # working resolution: longest side in px (0: the video's own)
}

# Below this spread (grey levels, 1st to 99th percentile of the per-pixel maximum) there is no
# bright disc to find: an all-black or flat video.
_MIN_CONTRAST = 20.0
# First threshold, as a fraction of the way from the background to the 99th percentile. Low, so
# that a vignetted (darker) rim still counts as inside; the refinement then finds the true edge.
_COARSE_LEVEL = 0.25
# The fitted circle must explain the bright region this well (intersection over union).
_MIN_IOU = 0.85
# A field stop smaller than this fraction of the shorter image side is not a field stop (for
# an outline: the radius of the largest disc inside it).
_MIN_RADIUS_FRACTION = 0.1
# A pixel whose per-pixel maximum and minimum over the sampled frames differ by this many grey
# levels or more has changed over the video (the scope's picture; an overlay's text does not).
_STATIC_RANGE = 6
# The bright region is opened by a disc of this fraction of the shorter frame side (radius),
# so that an overlay's thin strokes do not join the field.
_OPEN_FRACTION = 0.005
# Other bright parts join the field's main part when at least this large (share of its area)
# and changing over at least this share of their pixels.
_MIN_PART_SHARE = 0.05
_MIN_CHANGING_SHARE = 0.3
# The rim is a circle when 95 % of its points are within this many px of the fitted circle
# (or 1 % of its radius, whichever is more); a digital scope's octagon deviates by ~3 % of it.
_CIRCLE_MAX_DEV_PX = 1.0
# An outline is a polygon when this many corners or fewer, with straight sides to this many px,
# explain its rim (an octagon: 8).
_POLYGON_MAX_VERTICES = 12
_POLYGON_EPS_PX = 1.5
# Area over convex-hull area of an outline field below this: not a field of view.
_MIN_SOLIDITY = 0.9

_FRAME_NAME = re.compile(r"^[0-9]{6,}\.(jpg|png)$")


class VideoError(ValueError):
    """A video cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class FieldStop:
    """The endoscope's field of view in image coordinates: a circle, or an outline.

    Attributes
    ----------
    cx, cy : float
        Circle centre in pixels (OpenCV convention: pixel ``(0, 0)``'s centre is at
        ``(0.0, 0.0)``); for an outline, its centroid.
    r : float
        Circle radius in pixels, to the half-way crossing of the rim's brightness edge; for an
        outline, the radius of the circle of the same area.
    shape : str
        ``circle`` (the whole rim in the frame), ``clipped_circle`` (the frame edge cuts it),
        ``polygon`` (a convex outline of at most :data:`_POLYGON_MAX_VERTICES` corners: an
        octagonal digital scope), ``outline`` (any other outline: a rounded square, a circle
        with a curved edge) or ``given`` (a mask supplied by the user).
    outline : tuple of (x, y)
        The outline's vertices in pixels, in order (empty for circles).
    """

    cx: float
    cy: float
    r: float
    shape: str = "circle"
    outline: tuple = ()

    @property
    def is_circle(self) -> bool:
        return self.shape in ("circle", "clipped_circle")

    def mask(self, width: int, height: int, erode_px: float = 0.0) -> np.ndarray:
        """Mask of the pixels whose centre lies inside the shape shrunk by ``erode_px``.

        Returns
        -------
        (height, width) uint8
            255 inside, 0 outside.
        """
        if self.is_circle:
            y, x = np.mgrid[0:height, 0:width]
            r = max(self.r - erode_px, 0.0)
            inside = (x - self.cx) ** 2 + (y - self.cy) ** 2 <= r * r
            return np.where(inside, np.uint8(255), np.uint8(0))
        return _outline_mask(np.asarray(self.outline, np.float64), width, height, erode_px)

    def metadata(self) -> dict:
        """The frame table's ``mask_*`` metadata of this shape (JSON-ready)."""
        meta = {"mask_shape": self.shape, "mask_cx": self.cx, "mask_cy": self.cy, "mask_r": self.r}
        if not self.is_circle:
            meta["mask_outline"] = [[round(float(x), 2), round(float(y), 2)] for x, y in self.outline]
        return meta

    def transformed(self, crop_x0: float, crop_y0: float, scale: float) -> FieldStop:
        """The shape in working pixels, ``x_work = (x_src - crop_x0) * scale`` in continuous
        pixel coordinates (see :class:`Crop`)."""
        def f(x, x0):
            return (x + 0.5 - x0) * scale - 0.5
        return FieldStop(f(self.cx, crop_x0), f(self.cy, crop_y0), self.r * scale, self.shape,
                         tuple((f(x, crop_x0), f(y, crop_y0)) for x, y in self.outline))

    def bounds(self, width: int, height: int) -> tuple[float, float, float, float]:
        """``(x_min, y_min, x_max, y_max)`` px of the shape, inside the frame."""
        if self.is_circle:
            box = (self.cx - self.r, self.cy - self.r, self.cx + self.r, self.cy + self.r)
        else:
            o = np.asarray(self.outline, np.float64)
            box = (o[:, 0].min(), o[:, 1].min(), o[:, 0].max(), o[:, 1].max())
        return (max(box[0], 0.0), max(box[1], 0.0), min(box[2], width - 1.0),
                min(box[3], height - 1.0))

    @classmethod
    def from_outline(cls, outline: np.ndarray, shape: str, width: int, height: int) -> FieldStop:
        """An outline shape, (n, 2) float px vertices in order; centroid and equal-area radius
        from its raster."""
        raster = _outline_mask(np.asarray(outline, np.float64), width, height, 0.0)
        m = cv2.moments(raster, binaryImage=True)
        if m["m00"] <= 0:
            raise ValueError("the outline covers no pixel")
        return cls(float(m["m10"] / m["m00"]), float(m["m01"] / m["m00"]),
                   float(math.sqrt(m["m00"] / math.pi)), shape,
                   tuple((float(x), float(y)) for x, y in np.asarray(outline)))


@dataclass(frozen=True)
class Crop:
    """How working frames come from source frames: cut ``[x0, x0 + w / scale) x [y0, y0 +
    h / scale)`` out of the source and resize it by ``scale`` to ``width x height`` px.

    The mapping is ``x_work = (x_src - x0) * scale`` (likewise y) in continuous pixel
    coordinates, where pixel ``i`` spans ``[i, i + 1)`` (COLMAP's convention; in OpenCV's, where
    pixel centres are integers, ``x_work + 0.5 = (x_src + 0.5 - x0) * scale``).
    :func:`calyxcheck.camera.working_camera` applies the same mapping to the intrinsics.
    """

    x0: int
    y0: int
    scale: float
    width: int
    height: int

    def keeps(self, width: int, height: int) -> bool:
        """Whether a source frame of this size is used as it is (no crop, no resize)."""
        return (self.x0, self.y0, self.scale, self.width, self.height) == (0, 0, 1.0, width, height)

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """A source frame (h, w[, c]) -> the working frame (height, width[, c]), same dtype.

        The source is low-pass filtered (Gaussian, sigma ``0.5 * sqrt(1 / scale**2 - 1)``
        source px, which leaves the result's own pixel blur) before it is resampled bilinearly
        by the exact affine map, so that neither aliasing nor a rounding of the size shifts the
        geometry the calibrated camera describes.
        """
        if self.keeps(frame.shape[1], frame.shape[0]):
            return frame
        s = self.scale
        x1 = min(frame.shape[1], self.x0 + int(math.ceil(self.width / s)) + 2)
        y1 = min(frame.shape[0], self.y0 + int(math.ceil(self.height / s)) + 2)
        sub = frame[self.y0:y1, self.x0:x1]
        if s < 1.0:
            sub = cv2.GaussianBlur(sub, (0, 0), 0.5 * math.sqrt(1.0 / (s * s) - 1.0))
        m = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5]])
        return cv2.warpAffine(sub, m, (self.width, self.height), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def working_crop(stop: FieldStop, width: int, height: int, max_size: int) -> Crop:
    """The crop and scale of the working frames: none when the video's longest side is at most
    ``max_size`` (or ``max_size`` is 0), else the field's bounding box (2 px margin, corners on
    an 8 px grid so that videos of one scope whose detected fields differ by a pixel share
    their crop) scaled so that its longest side is ``max_size`` px."""
    if max_size <= 0 or max(width, height) <= max_size:
        return Crop(0, 0, 1.0, width, height)
    bx0, by0, bx1, by1 = stop.bounds(width, height)
    x0 = max(int(math.floor((bx0 - 2) / 8)) * 8, 0)
    y0 = max(int(math.floor((by0 - 2) / 8)) * 8, 0)
    x1 = min(int(math.ceil((bx1 + 3) / 8)) * 8, width)
    y1 = min(int(math.ceil((by1 + 3) / 8)) * 8, height)
    side = max(x1 - x0, y1 - y0)
    s = min(max_size / side, 1.0)
    return Crop(x0, y0, s, max(int(round((x1 - x0) * s)), 1), max(int(round((y1 - y0) * s)), 1))


def _outline_mask(outline: np.ndarray, width: int, height: int, erode_px: float) -> np.ndarray:
    """(height, width) uint8 mask (255 inside) of a polygon (n, 2) px, eroded by ``erode_px``: a
    pixel stays when its centre is at least ``erode_px`` from the outside."""
    raster = np.zeros((height, width), np.uint8)
    shift = 4                                          # sub-pixel vertices, 1/16 px
    pts = np.round(np.asarray(outline) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(raster, [pts], 255, lineType=cv2.LINE_8, shift=shift)
    if erode_px > 0:
        # distance from each pixel centre to the nearest outside pixel centre; the boundary
        # lies half a pixel before it
        padded = cv2.copyMakeBorder(raster, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=255)
        dist = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
        raster = np.where((raster > 0) & (dist >= erode_px + 0.5), np.uint8(255), np.uint8(0))
    return raster


def read_mask(path: str | os.PathLike, width: int, height: int) -> FieldStop:
    """A field-of-view mask given by the user: a PNG (or any image OpenCV reads), white (> 127)
    inside, at the video's own size. The largest white region counts; its outline is kept.

    Raises
    ------
    VideoError
        The file is missing or unreadable, has another size, or holds no white region.
    """
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
    if img is None:
        raise VideoError(f"{path}: the field-of-view mask cannot be read (a PNG, white inside)")
    if img.shape != (height, width):
        raise VideoError(f"{path}: the mask is {img.shape[1]}x{img.shape[0]} px but the video is "
                         f"{width}x{height} px; give a mask at the video's own size")
    contours, _ = cv2.findContours((img > 127).astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        raise VideoError(f"{path}: the mask has no white (> 127) region")
    c = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    return FieldStop.from_outline(c, "given", width, height)


# --------------------------------------------------------------------------- video reading
def _open(video_path: Path, threads: int) -> cv2.VideoCapture:
    if not video_path.exists():
        raise VideoError(f"{video_path}: video file not found")
    if not video_path.is_file():
        raise VideoError(f"{video_path}: not a file")
    if video_path.stat().st_size == 0:
        raise VideoError(f"{video_path}: cannot open the video: the file is empty (0 bytes)")
    cap = cv2.VideoCapture(str(video_path), cv2.CAP_ANY, [cv2.CAP_PROP_N_THREADS, max(int(threads), 1)])
    if not cap.isOpened():
        raise VideoError(f"{video_path}: cannot open the video (not a video file OpenCV can "
                         "decode, or a damaged one)")
    return cap


def _grey(frame: np.ndarray) -> np.ndarray:
    return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def _strided_frames(cap: cv2.VideoCapture, video_path: Path, stride: int, start: int = 0):
    """Yield ``(count, frame)`` for every source frame: ``count`` runs from ``start``; ``frame``
    is decoded only for every ``stride``-th frame (from the first) and None for the others, so
    callers can count the whole video while decoding a fraction of it."""
    for n, _ in enumerate(iter(cap.grab, False)):
        frame = None
        if n % stride == 0:
            ok, frame = cap.retrieve()
            if not ok or frame is None:
                raise VideoError(f"{video_path}: frame {n} could not be decoded")
        yield n + start, frame


def _scan(video_path: Path, stride: int, threads: int):
    """First pass: count frames, read fps and size, and take the per-pixel maximum and minimum.

    Returns
    -------
    n_frames : int
    fps : float
    peak, floor : (height, width) uint8
        Per-pixel maximum and minimum over the sampled frames of the grey image, each frame
        median-filtered (3x3) first so that single noisy pixels do not light up the black
        surround.
    comb : float
        Median :func:`comb_ratio` over every 5th sampled frame (0 when none is lit).
    """
    cap = _open(video_path, threads)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        peak = floor = None
        n = 0
        combs = []
        for n, frame in _strided_frames(cap, video_path, stride, start=1):
            if frame is None:
                continue
            raw = _grey(frame)
            if ((n - 1) // stride) % 5 == 0:
                combs.append(comb_ratio(raw))
            grey = cv2.medianBlur(raw, 3)
            if peak is None:
                peak, floor = grey.copy(), grey.copy()
            elif grey.shape != peak.shape:
                raise VideoError(f"{video_path}: frame {n - 1} is {grey.shape[1]}x{grey.shape[0]} "
                                 f"px, earlier frames {peak.shape[1]}x{peak.shape[0]} px")
            else:
                np.maximum(peak, grey, out=peak)
                np.minimum(floor, grey, out=floor)
        reported = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    finally:
        cap.release()
    if n == 0:
        raise VideoError(f"{video_path}: the video has no frames that can be decoded")
    if reported > 0 and n < 0.98 * reported:
        # The container promised more frames than could be decoded: a truncated or damaged
        # file. Going on would score the trainee on part of the exploration, silently.
        raise VideoError(f"{video_path}: only {n} of {int(reported)} frames (as the container lists) "
                         f"could be decoded -- the file is truncated or damaged")
    if n < stride:
        raise VideoError(f"{video_path}: the video has {n} frame(s), fewer than the stride "
                         f"{stride}; only frame 0 would be kept -- lower frames.stride")
    if not math.isfinite(fps) or fps <= 0:
        raise VideoError(f"{video_path}: the video has no valid frame rate ({fps!r}); frame times "
                         "cannot be computed")
    lit = [c for c in combs if np.isfinite(c)]
    return n, fps, peak, floor, float(np.median(lit)) if lit else 0.0


# Above this median comb ratio a video is interlaced with motion between its fields: progressive
# video measured 0.57-0.62 (demo renderings, a 1080p tower rendering, real sinus frames), the
# same demo videos woven from two successive frames 2.2-2.9.
COMB_RATIO_INTERLACED = 1.0


def comb_ratio(grey: np.ndarray, lit: float = 30.0) -> float:
    """How much the odd lines of a frame stand out from their even neighbours, against how
    much even lines do from theirs (mean absolute deviation from the average of the lines
    above and below, over lit pixels (> ``lit``): one line apart across fields, two lines apart
    within one). Progressive video: below 1 (closer lines agree better); interlaced video of a
    moving scope: the combing makes it 2 or more. NaN when no pixel is lit."""
    g = grey.astype(np.float32)
    if g.shape[0] < 6:
        return float("nan")
    across = np.abs(g[1:-1:2] - (g[0:-2:2] + g[2::2]) / 2)
    within = np.abs(g[2:-2:2] - (g[0:-4:2] + g[4::2]) / 2)
    a, w = across[g[1:-1:2] > lit], within[g[2:-2:2] > lit]
    if not len(a) or not len(w):
        return float("nan")
    return float(a.mean() / max(w.mean(), 1e-6))


def deinterlace(frame: np.ndarray) -> np.ndarray:
    """Keep the top field (even lines) and fill each odd line with the mean of its neighbours
    (the last odd line copies the one above), so that line positions, and so the calibrated
    camera, are unchanged. (h, w[, c]) uint8 -> same."""
    out = frame.copy()
    even = frame[0::2].astype(np.uint16)
    n_odd = frame[1::2].shape[0]
    below = np.concatenate([even[1:], even[-1:]], axis=0)[:n_odd]
    out[1::2] = ((even[:n_odd] + below + 1) // 2).astype(frame.dtype)
    return out


# ----------------------------------------------------------------------- field stop detection
def _fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) least-squares circle through points; returns ``(cx, cy, r)``."""
    a = np.column_stack([x, y, np.ones_like(x)])
    b = x * x + y * y
    (p, q, c), *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy = p / 2.0, q / 2.0
    return float(cx), float(cy), float(math.sqrt(max(c + cx * cx + cy * cy, 0.0)))


def _robust_circle(x: np.ndarray, y: np.ndarray, rounds: int = 3) -> tuple[float, float, float, np.ndarray]:
    """Circle fit with a few rounds of outlier rejection (residuals beyond 3 MAD, at least 1 px)."""
    keep = np.ones(len(x), dtype=bool)
    cx, cy, r = _fit_circle(x, y)
    for _ in range(rounds):
        res = np.abs(np.hypot(x - cx, y - cy) - r)
        mad = float(np.median(res[keep])) * 1.4826
        new_keep = res <= max(3.0 * mad, 1.0)
        if new_keep.sum() < 8 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
        cx, cy, r = _fit_circle(x[keep], y[keep])
    return cx, cy, r, keep


def _refine_edge(peak: np.ndarray, cx: float, cy: float, r: float):
    """Sub-pixel rim points: along rays from the centre, where brightness crosses half-way.

    Returns ``(x, y)`` arrays of the points found; rays that leave the image, or whose inside is
    not brighter than their outside, give none.
    """
    from scipy.ndimage import map_coordinates

    h, w = peak.shape
    half = max(4.0, 0.1 * r)                        # profile half-length, px
    step = 0.25
    radii = np.arange(r - 2 * half, r + 2 * half + step / 2, step)
    n_rays = int(np.clip(2 * math.pi * r, 64, 720))
    theta = np.linspace(0.0, 2 * math.pi, n_rays, endpoint=False)
    xs = cx + np.cos(theta)[:, None] * radii[None, :]
    ys = cy + np.sin(theta)[:, None] * radii[None, :]
    # A ray whose profile leaves the image is cut by the image border, not the field stop.
    inside_image = ((xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)).all(axis=1)
    if not inside_image.any():
        return np.empty(0), np.empty(0)
    xs, ys, theta = xs[inside_image], ys[inside_image], theta[inside_image]
    prof = map_coordinates(peak.astype(np.float32), [ys.ravel(), xs.ravel()], order=1,
                           mode="nearest").reshape(xs.shape)
    inner = radii <= r - half
    outer = radii >= r + half
    level_in = np.median(prof[:, inner], axis=1)
    level_out = np.median(prof[:, outer], axis=1)
    ok = level_in - level_out >= _MIN_CONTRAST / 2
    mid = 0.5 * (level_in + level_out)
    above = prof > mid[:, None]
    # Outermost sample above half-way, then linear interpolation to the next one.
    last = above.shape[1] - 1 - np.argmax(above[:, ::-1], axis=1)
    ok &= above.any(axis=1) & (last < above.shape[1] - 1)
    rows = np.nonzero(ok)[0]
    i = last[rows]
    v0, v1 = prof[rows, i], prof[rows, i + 1]
    frac = np.clip((v0 - mid[rows]) / np.maximum(v0 - v1, 1e-6), 0.0, 1.0)
    rho = radii[i] + frac * step
    return cx + np.cos(theta[rows]) * rho, cy + np.sin(theta[rows]) * rho


_HOW_TO_GIVE_A_MASK = ("give the field-of-view mask yourself (a PNG at the video's size, white "
                       "inside): calibration.scopes.<scope>.mask in the config, a mask_path "
                       "column in the video sheet, or --mask")


def _filled(component: np.ndarray) -> np.ndarray:
    """(h, w) uint8 0/1: a connected region with its holes filled."""
    contours, _ = cv2.findContours(component.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    filled = np.zeros(component.shape, np.uint8)
    cv2.drawContours(filled, [max(contours, key=len)], -1, 1, thickness=cv2.FILLED)
    return filled


def _field_region(peak: np.ndarray, floor: np.ndarray | None, lo: float, hi: float) -> np.ndarray | None:
    """The field of view as a region, (h, w) uint8 0/1 with its holes filled, or None.

    The bright part of the per-pixel maximum, opened so that thin strokes (an overlay's text)
    fall away from the field, split into connected parts. The field's main part is the one in
    which the picture changes most over the video (where the per-pixel minimum is known: a
    static logo or text block is bright but never changes, a running timestamp changes but is
    small), else the largest. Other parts join it when they are large and change too (a dark
    fold the scope never looked into can cut a real field in two): the region is then the
    convex hull of the parts.
    """
    h, w = peak.shape
    bright = (peak > lo + _COARSE_LEVEL * (hi - lo)).astype(np.uint8)
    k = 2 * max(1, round(_OPEN_FRACTION * min(h, w))) + 1
    bright = cv2.morphologyEx(bright, cv2.MORPH_OPEN,
                              cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    bright = cv2.morphologyEx(bright, cv2.MORPH_CLOSE,
                              cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(bright, connectivity=8)
    if n_labels < 2:
        return None
    area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
    score, changing_share = area, np.ones_like(area)
    if floor is not None:
        moving = (peak.astype(np.int16) - np.asarray(floor, np.int16)) >= _STATIC_RANGE
        changing = np.bincount(labels[moving], minlength=n_labels)[1:].astype(np.float64)
        if changing.max() > 0:
            score, changing_share = changing, changing / area
    main = int(np.argmax(score))
    parts = (area >= _MIN_PART_SHARE * area[main]) & (changing_share >= _MIN_CHANGING_SHARE)
    parts[main] = True
    keep = np.zeros(n_labels, bool)
    keep[1:] = parts
    if parts.sum() == 1:
        return _filled(labels == 1 + main)
    # the parts together, with the gaps between them: their convex hull
    ys, xs = np.nonzero(keep[labels])
    hull = cv2.convexHull(np.column_stack([xs, ys]).astype(np.int32))
    region = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(region, hull, 1)
    return region


def _rim_points(peak: np.ndarray, region: np.ndarray, cx: float, cy: float, r_eq: float):
    """The rim of a star-shaped field along rays from ``(cx, cy)``: where the brightness crosses
    half-way between inside and outside, near the region's outermost pixel on the ray.

    Returns
    -------
    x, y : (n,) float
        Rim points in ray order (rays without a clear edge give none).
    on_border : (n,) bool
        True where the field runs into the frame edge on that ray (the point is on the edge).
    """
    from scipy.ndimage import map_coordinates

    h, w = peak.shape
    n_rays = int(np.clip(2 * math.pi * r_eq, 90, 720))
    theta = np.linspace(0.0, 2 * math.pi, n_rays, endpoint=False)
    c, s = np.cos(theta), np.sin(theta)
    # where each ray leaves the frame ([-0.5, w - 0.5] x [-0.5, h - 0.5])
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (w - 0.5 - cx) / c, np.where(c < 0, (-0.5 - cx) / c, np.inf))
        ty = np.where(s > 0, (h - 0.5 - cy) / s, np.where(s < 0, (-0.5 - cy) / s, np.inf))
    exit_rho = np.minimum(tx, ty)
    step = 0.5
    radii = np.arange(0.0, float(exit_rho.max()) + step, step)
    xs, ys = cx + c[:, None] * radii, cy + s[:, None] * radii
    in_frame = radii[None, :] <= exit_rho[:, None] - 0.5
    xi = np.clip(np.round(xs), 0, w - 1).astype(int)
    yi = np.clip(np.round(ys), 0, h - 1).astype(int)
    inside = (region[yi, xi] > 0) & in_frame
    outermost = radii.size - 1 - np.argmax(inside[:, ::-1], axis=1)
    rho0 = np.where(inside.any(axis=1), radii[outermost], np.nan)
    on_border = rho0 >= exit_rho - 1.5

    half = float(np.clip(0.05 * r_eq, 3.0, 20.0))
    offs = np.arange(-2 * half, 2 * half + step / 2, step)
    rr = rho0[:, None] + offs[None, :]
    prof = map_coordinates(peak.astype(np.float32), [(cy + s[:, None] * rr).ravel(),
                                                     (cx + c[:, None] * rr).ravel()],
                           order=1, mode="nearest").reshape(rr.shape)
    level_in = np.median(prof[:, offs <= -half], axis=1)
    level_out = np.median(prof[:, offs >= half], axis=1)
    mid = 0.5 * (level_in + level_out)
    above = prof > mid[:, None]
    last = above.shape[1] - 1 - np.argmax(above[:, ::-1], axis=1)
    rows = np.arange(n_rays)
    v0 = prof[rows, last]
    v1 = prof[rows, np.minimum(last + 1, above.shape[1] - 1)]
    frac = np.clip((v0 - mid) / np.maximum(v0 - v1, 1e-6), 0.0, 1.0)
    rho = rho0 + offs[last] + frac * step
    ok = np.isfinite(rho0) & (level_in - level_out >= _MIN_CONTRAST / 2) & above.any(axis=1) \
        & (last < above.shape[1] - 1)
    rho = np.where(on_border, exit_rho, rho)
    ok = (ok | on_border) & np.isfinite(rho0)
    rho = np.minimum(rho, exit_rho)
    return cx + c[ok] * rho[ok], cy + s[ok] * rho[ok], on_border[ok]


def _drop_notches(x: np.ndarray, y: np.ndarray, on_border: np.ndarray, r_eq: float):
    """Rim points without the notches of a dark fold that reaches the rim (a real field's edge
    is convex, or bowed inwards by little when undistorted): points more than
    ``max(2 px, 4 % of r_eq)`` inside the convex hull of all of them are dropped."""
    hull = cv2.convexHull(np.column_stack([x, y]).astype(np.float32))
    depth = np.array([cv2.pointPolygonTest(hull, (float(a), float(b)), True) for a, b in zip(x, y)])
    keep = depth <= max(2.0, 0.04 * r_eq)
    return x[keep], y[keep], on_border[keep]


def detect_field_stop(peak: np.ndarray, name: str | os.PathLike = "image",
                      floor: np.ndarray | None = None) -> FieldStop:
    """Find the endoscope's field of view -- a circle, or any outline -- in a video's statistics.

    The field is the bright (and, with ``floor``, changing) region; its rim is located along
    rays from its centroid at the half-way crossing of the brightness edge. When a circle
    explains the rim to :data:`_CIRCLE_MAX_DEV_PX` it is a circle (refined as before), cut by the
    frame edge or not; otherwise the rim itself is the outline (simplified to a polygon of few
    corners when it is one, such as a digital scope's octagon).

    Parameters
    ----------
    peak : (height, width) uint8 or float
        Grey image that is bright inside the field and dark outside, e.g. the per-pixel
        maximum over a video's frames.
    name : str or path-like
        Named in error messages (the video file).
    floor : (height, width) array, optional
        The per-pixel minimum over the same frames: pixels that never change (a tower's text
        overlay, a logo) are then left out of the field.

    Returns
    -------
    FieldStop

    Raises
    ------
    VideoError
        No field found: the image is dark or flat, the bright region reaches the frame edge all
        round (no rim visible), or it is too small or too thin to be a scope's field of view.
        The message says how to give the mask instead.
    """
    peak = np.asarray(peak)
    h, w = peak.shape
    lo, hi = (float(v) for v in np.percentile(peak, [1.0, 99.0]))
    if hi - lo < _MIN_CONTRAST:
        raise VideoError(f"{name}: no field stop found: the frames are dark or flat (grey levels "
                         f"{lo:.0f}-{hi:.0f} between the 1st and 99th percentile of the per-pixel "
                         f"maximum); {_HOW_TO_GIVE_A_MASK}")
    region = _field_region(peak, floor, lo, hi)
    if region is None:
        raise VideoError(f"{name}: no field stop found: no bright region; {_HOW_TO_GIVE_A_MASK}")
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64)
    on_frame_edge = (pts[:, 0] <= 0) | (pts[:, 0] >= w - 1) | (pts[:, 1] <= 0) | (pts[:, 1] >= h - 1)
    if (~on_frame_edge).sum() < 16:
        raise VideoError(f"{name}: no field stop found: the bright region fills the frame up to "
                         f"its border, so no rim is visible; {_HOW_TO_GIVE_A_MASK}")
    # too small or too thin: the largest disc inside the region
    inscribed = float(cv2.distanceTransform(np.pad(region, 1), cv2.DIST_L2, 5).max())
    if inscribed < _MIN_RADIUS_FRACTION * min(h, w):
        raise VideoError(f"{name}: no field stop found: the bright region is too small or thin for "
                         f"a field of view (largest inscribed disc of radius {inscribed:.1f} px in "
                         f"a {w}x{h} px frame); {_HOW_TO_GIVE_A_MASK}")
    m = cv2.moments(region, binaryImage=True)
    gx, gy, r_eq = m["m10"] / m["m00"], m["m01"] / m["m00"], math.sqrt(m["m00"] / math.pi)
    rx, ry, rim_on_edge = _drop_notches(*_rim_points(peak, region, gx, gy, r_eq), r_eq)
    if (~rim_on_edge).sum() >= 16:
        cx, cy, r, _ = _robust_circle(rx[~rim_on_edge], ry[~rim_on_edge])
        dev = np.abs(np.hypot(rx[~rim_on_edge] - cx, ry[~rim_on_edge] - cy) - r)
        if math.isfinite(r) and np.percentile(dev, 95) <= max(_CIRCLE_MAX_DEV_PX, 0.01 * r):
            return _circle(peak, region, pts[~on_frame_edge], name)
    return _outline(rx, ry, region, name, w, h)


def _circle(peak: np.ndarray, region: np.ndarray, pts: np.ndarray, name) -> FieldStop:
    """A circular field stop from the region's rim pixels ``pts`` (n, 2) px, off the frame
    edge: a robust circle fit, refined to the half-way crossing of the edge."""
    h, w = peak.shape
    cx, cy, r, _ = _robust_circle(pts[:, 0], pts[:, 1])
    if not (math.isfinite(r) and r >= _MIN_RADIUS_FRACTION * min(h, w)):
        raise VideoError(f"{name}: no field stop found: the bright region is not a disc "
                         f"(fitted radius {r:.1f} px in a {w}x{h} px frame); {_HOW_TO_GIVE_A_MASK}")

    # Contour points are the centres of the outermost bright pixels at a low threshold; refine
    # to the half-way crossing of the edge, which is where a symmetric blur leaves the true rim.
    ex, ey = _refine_edge(peak, cx, cy, r)
    if len(ex) >= 16:
        cx2, cy2, r2, keep = _robust_circle(ex, ey)
        if keep.sum() >= 16 and math.isfinite(r2) and abs(r2 - r) < max(3.0, 0.2 * r):
            cx, cy, r = cx2, cy2, r2

    disc = FieldStop(cx, cy, r).mask(w, h) > 0
    blob = region > 0
    iou = float((disc & blob).sum()) / float(max((disc | blob).sum(), 1))
    if iou < _MIN_IOU:
        raise VideoError(f"{name}: no field stop found: the bright region is not a disc (a circle "
                         f"fits it with intersection-over-union {iou:.2f} < {_MIN_IOU}); "
                         f"{_HOW_TO_GIVE_A_MASK}")
    clipped = cx - r < -0.5 or cy - r < -0.5 or cx + r > w - 0.5 or cy + r > h - 0.5
    return FieldStop(cx, cy, r, "clipped_circle" if clipped else "circle")


def _outline(rx: np.ndarray, ry: np.ndarray, region: np.ndarray, name, w: int, h: int) -> FieldStop:
    """A field of any outline from its rim points in ray order: a polygon of few corners when
    the rim is one, else the rim itself (lightly simplified)."""
    if len(rx) < 16:
        raise VideoError(f"{name}: no field stop found: too few points of its rim have a clear "
                         f"edge; {_HOW_TO_GIVE_A_MASK}")
    rim = np.column_stack([rx, ry]).astype(np.float32).reshape(-1, 1, 2)
    shape, outline = "outline", cv2.approxPolyDP(rim, 0.5, closed=True).reshape(-1, 2)
    corners = cv2.approxPolyDP(rim, _POLYGON_EPS_PX, closed=True).reshape(-1, 2)
    if len(corners) <= _POLYGON_MAX_VERTICES and cv2.isContourConvex(corners.reshape(-1, 1, 2)):
        # straight sides between corners: the polygon through its corners, if the rim agrees
        err = cv2.pointPolygonTest  # signed distance of each rim point to the polygon
        dev = np.abs([err(corners.reshape(-1, 1, 2), (float(x), float(y)), True) for x, y in rim[:, 0]])
        if np.percentile(dev, 95) <= _POLYGON_EPS_PX:
            shape, outline = "polygon", corners
    stop = FieldStop.from_outline(outline.astype(np.float64), shape, w, h)
    raster = stop.mask(w, h) > 0
    hull = cv2.convexHull(outline.astype(np.float32))
    solidity = float(raster.sum()) / max(cv2.contourArea(hull), 1.0)
    iou = float((raster & (region > 0)).sum()) / float(max((raster | (region > 0)).sum(), 1))
    if solidity < _MIN_SOLIDITY or iou < _MIN_IOU:
        raise VideoError(f"{name}: no field stop found: the bright region is no scope's field of "
                         f"view (solidity {solidity:.2f}, min {_MIN_SOLIDITY}; its outline explains "
                         f"it with intersection-over-union {iou:.2f}, min {_MIN_IOU}); "
                         f"{_HOW_TO_GIVE_A_MASK}")
    return stop


# ------------------------------------------------------------------------------- per frame
def _quality(grey: np.ndarray, inner: np.ndarray) -> tuple[float, float]:
    """Sharpness and mean brightness over the ``inner`` pixels.

    Sharpness is the variance of the Laplacian of the image downsampled 2x (area average):
    at full resolution the Laplacian is dominated by sensor noise, which motion blur does not
    remove (noise is added after the optics), so full-resolution scores barely drop on blurred
    frames; one octave down they drop by half or more.
    """
    h, w = grey.shape
    half = cv2.resize(grey.astype(np.float32), (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    inner_half = cv2.resize(inner.astype(np.uint8), (w // 2, h // 2), interpolation=cv2.INTER_NEAREST)
    inner_half = cv2.erode(inner_half, np.ones((3, 3), np.uint8)) > 0
    lap = cv2.Laplacian(half, cv2.CV_32F, ksize=1)
    return float(lap[inner_half].var(dtype=np.float64)), float(grey[inner].mean(dtype=np.float64))


def _frame_times(frames: np.ndarray, stamps_ms: np.ndarray, fps: float,
                 video_path: Path) -> tuple[np.ndarray, str]:
    """(n,) seconds of the kept frames and where they came from.

    The container's timestamps (OpenCV's ``CAP_PROP_POS_MSEC`` of each decoded frame, relative
    to the first kept frame) when they are finite and strictly increasing: a variable-frame-rate
    recording (tower capture, phone) then keeps its true timing, which ``frame / fps`` (with
    ``fps`` the container's average rate) would stretch or squeeze. Otherwise ``frame / fps``,
    with a warning.
    """
    if len(stamps_ms) and np.all(np.isfinite(stamps_ms)) and (
            len(stamps_ms) == 1 or np.all(np.diff(stamps_ms) > 0)):
        return (stamps_ms - stamps_ms[0]) / 1000.0, "timestamps"
    logger.warning("%s: the frames' timestamps are missing or not increasing; frame times are "
                   "frame / fps (%.3f fps)", video_path, fps)
    return frames / fps, "frame_rate"


def _clear_old_frames(out_dir: Path) -> None:
    # A rerun with another stride must not leave frames the new table does not list.
    for p in out_dir.iterdir():
        if p.is_file() and _FRAME_NAME.match(p.name):
            p.unlink()


def extract_frames(video_path: str | os.PathLike, out_dir: str | os.PathLike, stride: int = 2,
                   image_format: str = "jpg", jpeg_quality: int = 95, mask_erode_px: int = 3,
                   max_size: int = 640, *, mask_path: str | os.PathLike | None = None,
                   given_mask: str | os.PathLike | None = None, threads: int = 1) -> pa.Table:
    """Sample every ``stride``-th frame of a video, find its field of view and score each frame.

    Parameters
    ----------
    video_path : path-like
        The video (mp4 or anything OpenCV's FFmpeg backend reads).
    out_dir : path-like
        Folder for the frame images ``{frame:06d}.{image_format}`` (``frame`` = index in the
        source video). Created if missing; frame images of an earlier run are removed. Only frame
        images are written here, so the folder can be handed to COLMAP as its image folder.
    stride : int
        Keep source frames ``0, stride, 2*stride, ...``; at least 1.
    image_format : {"jpg", "png"}
    jpeg_quality : int
        0-100, for jpg.
    mask_erode_px : int
        The mask is the field of view shrunk by this many (working) pixels, so that the
        blurred rim yields no image features.
    max_size : int
        Working resolution: a video whose longest side is larger is cropped to its field of
        view's bounding box and resized so that the box's longest side is ``max_size`` px
        (:func:`working_crop`); 0 keeps the video's own size. Frames, mask, sharpness and every
        later stage work at that size; :func:`calyxcheck.camera.working_camera` carries the
        calibration over.
    mask_path : path-like, optional
        Where to write the mask (PNG, 255 inside, 0 outside). Not written when ``None``; the
        shape is in the table's metadata either way. Keep it outside ``out_dir``.
    given_mask : path-like, optional
        The field of view as a mask image at the video's size (white inside, see
        :func:`read_mask`), used instead of detecting it; eroded by ``mask_erode_px`` as well.
    threads : int
        Decoder threads.

    Returns
    -------
    pyarrow.Table
        One row per kept frame:

        ``frame`` (int64)
            Index in the source video (0-based, in decoding order).
        ``t_s`` (float64)
            Time in seconds from the first kept frame: the container's timestamp of each frame
            (so variable-frame-rate recordings keep their timing), or ``frame / fps`` where the
            timestamps are missing or not increasing (metadata ``time_source``).
        ``file`` (string)
            Image file name, relative to ``out_dir``.
        ``sharpness`` (float64)
            Variance of the Laplacian (OpenCV 3x3 kernel ``[[0,1,0],[1,-4,1],[0,1,0]]``) of the
            grey image downsampled 2x (area average, which suppresses sensor noise) inside the
            mask shrunk by one more pixel, in grey levels squared.
            Higher is sharper; it also grows with texture and contrast and depends on the
            resolution, so compare frames of one video (or one scope), not across scopes.
        ``brightness`` (float64)
            Mean grey level (0-255) inside the same pixels.

        Schema metadata (UTF-8 JSON values; read them with :func:`frames_metadata`): ``fps``,
        ``stride``, ``n_source_frames``, ``width``, ``height`` (the written frames, px),
        ``source_width``, ``source_height`` (the video's, px), ``mask_shape`` (see
        :class:`FieldStop`), ``mask_cx``, ``mask_cy``, ``mask_r`` (the circle in working px,
        before erosion; for an outline its centroid and equal-area radius), ``mask_outline``
        (outlines only: ``[[x, y], ...]`` working px), ``mask_source`` (``detected`` or the
        given mask's path), ``mask_erode_px``, ``crop_x0``, ``crop_y0``, ``scale`` (the mapping
        from source-video pixels to the written frames' pixels, ``x_work = (x_src - crop_x0) *
        scale``, likewise for y; see :class:`Crop`), ``image_format``, ``video`` (the source
        file name).

    Raises
    ------
    VideoError
        The file is missing, empty or cannot be decoded; it has no frames, or fewer than
        ``stride``; it has no valid frame rate; no field stop is found.
    ValueError
        An invalid parameter.
    OSError
        A frame image cannot be written.
    """
    video_path = Path(video_path)
    out_dir = Path(out_dir)
    if isinstance(stride, float) and stride.is_integer():
        stride = int(stride)              # JSON Schema's "integer" admits 2.0
    if not isinstance(stride, (int, np.integer)) or isinstance(stride, bool) or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
    if image_format not in ("jpg", "png"):
        raise ValueError(f"image_format must be 'jpg' or 'png', got {image_format!r}")
    if not 0 <= int(jpeg_quality) <= 100:
        raise ValueError(f"jpeg_quality must be in 0-100, got {jpeg_quality!r}")
    if mask_erode_px < 0:
        raise ValueError(f"mask_erode_px must be >= 0, got {mask_erode_px!r}")
    if isinstance(max_size, bool) or not isinstance(max_size, (int, np.integer)) or max_size < 0 \
            or 0 < max_size < 64:
        raise ValueError(f"max_size must be 0 (the video's size) or an integer >= 64, got {max_size!r}")
    stride = int(stride)

    n_frames, fps, peak, floor, comb = _scan(video_path, stride, threads)
    interlaced = comb > COMB_RATIO_INTERLACED
    if interlaced:
        logger.warning("%s: interlaced (odd and even lines from different instants: comb ratio "
                       "%.2f > %.1f); every frame is deinterlaced (top field kept, the other "
                       "interpolated)", video_path, comb, COMB_RATIO_INTERLACED)
    src_height, src_width = peak.shape
    if given_mask is not None:
        src_stop = read_mask(given_mask, src_width, src_height)
    else:
        src_stop = detect_field_stop(peak, name=video_path, floor=floor)
    logger.info("%s: %d frames at %.3f fps, %dx%d px; field of view (%s%s) centre (%.2f, %.2f) px, "
                "radius %.2f px", video_path, n_frames, fps, src_width, src_height, src_stop.shape,
                "" if src_stop.is_circle else f", {len(src_stop.outline)} vertices", src_stop.cx,
                src_stop.cy, src_stop.r)
    crop = working_crop(src_stop, src_width, src_height, int(max_size))
    width, height = crop.width, crop.height
    stop = src_stop.transformed(crop.x0, crop.y0, crop.scale)
    if not crop.keeps(src_width, src_height):
        logger.info("%s: working frames %dx%d px: the field's box from (%d, %d) px scaled by %.4f "
                    "(frames.max_size %d)", video_path.name, width, height, crop.x0, crop.y0,
                    crop.scale, max_size)
    mask = stop.mask(width, height, mask_erode_px)
    # One pixel more for the statistics: the 3x3 Laplacian must not reach the rim.
    inner = stop.mask(width, height, mask_erode_px + 1) > 0
    if not inner.any():
        raise VideoError(f"{video_path}: the field of view (radius {stop.r:.1f} px) leaves no "
                         f"pixels after eroding by {mask_erode_px} px")
    if mask_path is not None:
        atomic_write_image(mask_path, mask)

    out_dir.mkdir(parents=True, exist_ok=True)
    _clear_old_frames(out_dir)
    params = ([cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpg"
              else [cv2.IMWRITE_PNG_COMPRESSION, 3])
    frames, stamps_ms, files, sharpness, brightness = [], [], [], [], []
    report_every = max(n_frames // 10, 1)
    cap = _open(video_path, threads)
    try:
        i = 0
        for i, frame in _strided_frames(cap, video_path, stride, start=1):
            if frame is not None:
                frame = crop.apply(deinterlace(frame) if interlaced else frame)
                index = i - 1
                name = f"{index:06d}.{image_format}"
                if not cv2.imwrite(str(out_dir / name), frame, params):
                    raise OSError(f"{out_dir / name}: OpenCV could not write the frame image")
                s, b = _quality(_grey(frame), inner)
                frames.append(index)
                stamps_ms.append(cap.get(cv2.CAP_PROP_POS_MSEC))  # the frame's own timestamp
                files.append(name)
                sharpness.append(s)
                brightness.append(b)
            if i % report_every == 0:
                logger.info("%s: %d/%d source frames (%.0f %%), %d kept", video_path.name, i,
                            n_frames, 100.0 * i / n_frames, len(frames))
    finally:
        cap.release()
    if i != n_frames:
        raise VideoError(f"{video_path}: decoded {i} frames on the second read but {n_frames} on "
                         "the first; the file is not read consistently")

    times, time_source = _frame_times(np.asarray(frames), np.asarray(stamps_ms, float), fps,
                                      video_path)
    meta = {"fps": fps, "stride": stride, "n_source_frames": n_frames, "width": width,
            "height": height, "source_width": src_width, "source_height": src_height,
            **stop.metadata(),
            "mask_source": "detected" if given_mask is None else str(given_mask),
            "mask_erode_px": int(mask_erode_px), "crop_x0": float(crop.x0),
            "crop_y0": float(crop.y0), "scale": float(crop.scale),
            "time_source": time_source, "comb_ratio": round(comb, 3), "interlaced": interlaced,
            "image_format": image_format, "video": video_path.name}
    schema = pa.schema([("frame", pa.int64()), ("t_s", pa.float64()), ("file", pa.string()),
                        ("sharpness", pa.float64()), ("brightness", pa.float64())],
                       metadata={k: json.dumps(v) for k, v in meta.items()})
    table = pa.Table.from_arrays(
        [pa.array(frames, pa.int64()), pa.array(times, pa.float64()), pa.array(files, pa.string()),
         pa.array(sharpness, pa.float64()), pa.array(brightness, pa.float64())], schema=schema)
    logger.info("%s: kept %d of %d frames; median sharpness %.1f, median brightness %.1f",
                video_path.name, len(frames), n_frames, float(np.median(sharpness)),
                float(np.median(brightness)))
    return table


def frames_metadata(table_or_path) -> dict:
    """The metadata of a frame table (a :class:`pyarrow.Table`, or a ``frames.parquet`` path).

    Returns
    -------
    dict
        ``fps``, ``stride``, ``n_source_frames``, ``width``, ``height``, ``mask_cx``,
        ``mask_cy``, ``mask_r``, ``mask_erode_px``, ``image_format``, ``video``, and, for tables
        written by :func:`frames_main`, ``image_dir`` and ``mask_file`` (relative to the table's folder).
    """
    if isinstance(table_or_path, pa.Table):
        schema = table_or_path.schema
    else:
        import pyarrow.parquet as pq

        schema = pq.read_schema(table_or_path)
    return {k.decode(): json.loads(v) for k, v in (schema.metadata or {}).items()
            if not k.startswith(b"ARROW:") and not k.startswith(b"pandas")}


def frames_main(video_path: str | os.PathLike, image_dir: str | os.PathLike,
                table_path: str | os.PathLike, mask_path: str | os.PathLike, conf: dict | None = None,
                threads: int = 1, given_mask: str | os.PathLike | None = None) -> Path:
    """Run the stage: frames into ``image_dir``, the mask to ``mask_path``, the table to ``table_path``.

    Parameters
    ----------
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF` (the workflow passes config ``frames``).
    given_mask : path-like, optional
        The field-of-view mask to use instead of detecting it (see :func:`read_mask`).

    Returns
    -------
    pathlib.Path
        ``table_path``, written atomically, with ``image_dir`` and ``mask_file`` (paths
        relative to the table's folder) added to its metadata.
    """
    conf = merge_conf(DEFAULT_CONF, conf, "frames")
    table_path = Path(table_path)
    table = extract_frames(video_path, image_dir, mask_path=mask_path, given_mask=given_mask,
                           threads=threads, **conf)
    where = table_path.resolve().parent
    extra = {"image_dir": os.path.relpath(Path(image_dir).resolve(), where),
             "mask_file": os.path.relpath(Path(mask_path).resolve(), where)}
    table = table.replace_schema_metadata(
        {**table.schema.metadata, **{k.encode(): json.dumps(v).encode() for k, v in extra.items()}})
    atomic_write_parquet(table, table_path)
    return table_path


def _parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="calyxcheck frames", description=__doc__.split("\n")[0])
    p.add_argument("video", type=Path, help="input video (mp4)")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder: OUT/images/, OUT/mask.png, OUT/frames.parquet")
    p.add_argument("--stride", type=int, default=DEFAULT_CONF["stride"])
    p.add_argument("--image-format", choices=("jpg", "png"), default=DEFAULT_CONF["image_format"])
    p.add_argument("--jpeg-quality", type=int, default=DEFAULT_CONF["jpeg_quality"])
    p.add_argument("--mask-erode-px", type=int, default=DEFAULT_CONF["mask_erode_px"])
    p.add_argument("--max-size", type=int, default=DEFAULT_CONF["max_size"],
                   help="working resolution, longest side in px (0: the video's own size)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--mask", type=Path, default=None,
                   help="field-of-view mask (PNG at the video's size, white inside) instead of "
                        "detecting the field")
    return p.parse_args(argv)


def cli(argv=None) -> int:
    """Command-line entry (``python -m calyxcheck.frames VIDEO --out DIR``); the workflow's layout."""
    args = _parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    conf = {"stride": args.stride, "image_format": args.image_format,
            "jpeg_quality": args.jpeg_quality, "mask_erode_px": args.mask_erode_px,
            "max_size": args.max_size}
    try:
        frames_main(args.video, args.out / "images", args.out / "frames.parquet", args.out / "mask.png",
                    conf, threads=args.threads, given_mask=args.mask)
    except VideoError as e:
        logger.error("%s", e)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
