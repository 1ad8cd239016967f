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

from calyxcheck.io import atomic_write_image, atomic_write_parquet

__all__ = [
    "VideoError",
    "FieldStop",
    "default_conf",
    "detect_field_stop",
    "extract_frames",
    "frames_metadata",
    "main",
]

logger = logging.getLogger(__name__)

default_conf = {
    "stride": 2,           # keep source frames 0, stride, 2*stride, ...
    "image_format": "jpg",  # jpg | png
    "jpeg_quality": 95,    # 0-100, jpg only
    "mask_erode_px": 3,    # shrink the field-stop circle by this many pixels for the mask
}

# Below this spread (grey levels, 1st to 99th percentile of the per-pixel maximum) there is no
# bright disc to find: an all-black or flat video.
_MIN_CONTRAST = 20.0
# First threshold, as a fraction of the way from the background to the 99th percentile. Low, so
# that a vignetted (darker) rim still counts as inside; the refinement then finds the true edge.
_COARSE_LEVEL = 0.25
# The fitted circle must explain the bright region this well (intersection over union).
_MIN_IOU = 0.85
# A field stop smaller than this fraction of the shorter image side is not a field stop.
_MIN_RADIUS_FRACTION = 0.1

_FRAME_NAME = re.compile(r"^[0-9]{6,}\.(jpg|png)$")


class VideoError(ValueError):
    """A video cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class FieldStop:
    """The endoscope's circular field stop in image coordinates.

    Attributes
    ----------
    cx, cy : float
        Centre in pixels (OpenCV convention: pixel ``(0, 0)``'s centre is at ``(0.0, 0.0)``).
    r : float
        Radius in pixels, to the half-way crossing of the rim's brightness edge.
    """

    cx: float
    cy: float
    r: float

    def mask(self, width: int, height: int, erode_px: float = 0.0) -> np.ndarray:
        """Mask of the pixels whose centre lies inside the circle shrunk by ``erode_px``.

        Returns
        -------
        (height, width) uint8
            255 inside, 0 outside.
        """
        y, x = np.mgrid[0:height, 0:width]
        r = max(self.r - erode_px, 0.0)
        inside = (x - self.cx) ** 2 + (y - self.cy) ** 2 <= r * r
        return np.where(inside, np.uint8(255), np.uint8(0))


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
    """First pass: count frames, read fps and size, and take the per-pixel maximum.

    Returns
    -------
    n_frames : int
    fps : float
    peak : (height, width) uint8
        Per-pixel maximum over the sampled frames of the grey image, each frame median-filtered
        (3x3) first so that single noisy pixels do not light up the black surround.
    """
    cap = _open(video_path, threads)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        peak = None
        n = 0
        for n, frame in _strided_frames(cap, video_path, stride, start=1):
            if frame is None:
                continue
            grey = cv2.medianBlur(_grey(frame), 3)
            if peak is None:
                peak = grey.copy()
            elif grey.shape != peak.shape:
                raise VideoError(f"{video_path}: frame {n - 1} is {grey.shape[1]}x{grey.shape[0]} "
                                 f"px, earlier frames {peak.shape[1]}x{peak.shape[0]} px")
            else:
                np.maximum(peak, grey, out=peak)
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
    return n, fps, peak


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


def detect_field_stop(peak: np.ndarray, name: str | os.PathLike = "image") -> FieldStop:
    """Find the endoscope's circular field stop in a per-pixel maximum (or any bright) image.

    Parameters
    ----------
    peak : (height, width) uint8 or float
        Grey image that is bright inside the field stop and dark outside, e.g. the per-pixel
        maximum over a video's frames.
    name : str or path-like
        Named in error messages (the video file).

    Returns
    -------
    FieldStop
        Centre and radius in pixels. Where the image border cuts the disc, only the visible
        part of the rim is fitted.

    Raises
    ------
    VideoError
        No field stop found: the image is dark or flat, the bright region reaches the image
        border all round (no rim visible), or it is not a disc.
    """
    peak = np.asarray(peak)
    h, w = peak.shape
    lo, hi = (float(v) for v in np.percentile(peak, [1.0, 99.0]))
    if hi - lo < _MIN_CONTRAST:
        raise VideoError(f"{name}: no field stop found: the frames are dark or flat (grey levels "
                         f"{lo:.0f}-{hi:.0f} between the 1st and 99th percentile of the per-pixel "
                         "maximum)")
    binary = (peak > lo + _COARSE_LEVEL * (hi - lo)).astype(np.uint8)
    binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    if n_labels < 2:
        raise VideoError(f"{name}: no field stop found: no bright region")
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    component = (labels == k).astype(np.uint8)
    contours, _ = cv2.findContours(component, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    on_border = (pts[:, 0] <= 0) | (pts[:, 0] >= w - 1) | (pts[:, 1] <= 0) | (pts[:, 1] >= h - 1)
    pts = pts[~on_border]
    if len(pts) < 16:
        raise VideoError(f"{name}: no field stop found: the bright region fills the frame up to "
                         "its border, so no circular rim is visible")
    cx, cy, r, _ = _robust_circle(pts[:, 0], pts[:, 1])
    if not (math.isfinite(r) and r >= _MIN_RADIUS_FRACTION * min(h, w)):
        raise VideoError(f"{name}: no field stop found: the bright region is not a disc "
                         f"(fitted radius {r:.1f} px in a {w}x{h} px frame)")

    # Contour points are the centres of the outermost bright pixels at a low threshold; refine
    # to the half-way crossing of the edge, which is where a symmetric blur leaves the true rim.
    ex, ey = _refine_edge(peak, cx, cy, r)
    if len(ex) >= 16:
        cx2, cy2, r2, keep = _robust_circle(ex, ey)
        if keep.sum() >= 16 and math.isfinite(r2) and abs(r2 - r) < max(3.0, 0.2 * r):
            cx, cy, r = cx2, cy2, r2

    disc = FieldStop(cx, cy, r).mask(w, h) > 0
    blob = component > 0
    iou = float((disc & blob).sum()) / float(max((disc | blob).sum(), 1))
    if iou < _MIN_IOU:
        raise VideoError(f"{name}: no field stop found: the bright region is not a disc (a circle "
                         f"fits it with intersection-over-union {iou:.2f} < {_MIN_IOU})")
    return FieldStop(cx, cy, r)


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


def _clear_old_frames(out_dir: Path) -> None:
    # A rerun with another stride must not leave frames the new table does not list.
    for p in out_dir.iterdir():
        if p.is_file() and _FRAME_NAME.match(p.name):
            p.unlink()


def extract_frames(video_path: str | os.PathLike, out_dir: str | os.PathLike, stride: int = 2,
                   image_format: str = "jpg", jpeg_quality: int = 95, mask_erode_px: int = 3,
                   *, mask_path: str | os.PathLike | None = None, threads: int = 1) -> pa.Table:
    """Sample every ``stride``-th frame of a video, find its field stop and score each frame.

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
        The mask is the field-stop circle shrunk by this many pixels, so that the blurred rim
        yields no image features.
    mask_path : path-like, optional
        Where to write the mask (PNG, 255 inside, 0 outside). Not written when ``None``; the
        circle is in the table's metadata either way. Keep it outside ``out_dir``.
    threads : int
        Decoder threads.

    Returns
    -------
    pyarrow.Table
        One row per kept frame:

        ``frame`` (int64)
            Index in the source video (0-based, in decoding order).
        ``t_s`` (float64)
            Time in seconds, ``frame / fps``.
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
        ``stride``, ``n_source_frames``, ``width``, ``height`` (px), ``mask_cx``, ``mask_cy``,
        ``mask_r`` (the field-stop circle in px, before erosion), ``mask_erode_px``,
        ``image_format``, ``video`` (the source file name).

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
    stride = int(stride)

    n_frames, fps, peak = _scan(video_path, stride, threads)
    height, width = peak.shape
    stop = detect_field_stop(peak, name=video_path)
    logger.info("%s: %d frames at %.3f fps, %dx%d px; field stop centre (%.2f, %.2f) px, "
                "radius %.2f px", video_path, n_frames, fps, width, height, stop.cx, stop.cy, stop.r)
    mask = stop.mask(width, height, mask_erode_px)
    # One pixel more for the statistics: the 3x3 Laplacian must not reach the rim.
    inner = stop.mask(width, height, mask_erode_px + 1) > 0
    if not inner.any():
        raise VideoError(f"{video_path}: the field stop (radius {stop.r:.1f} px) leaves no pixels "
                         f"after eroding by {mask_erode_px} px")
    if mask_path is not None:
        atomic_write_image(mask_path, mask)

    out_dir.mkdir(parents=True, exist_ok=True)
    _clear_old_frames(out_dir)
    params = ([cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpg"
              else [cv2.IMWRITE_PNG_COMPRESSION, 3])
    frames, times, files, sharpness, brightness = [], [], [], [], []
    report_every = max(n_frames // 10, 1)
    cap = _open(video_path, threads)
    try:
        i = 0
        for i, frame in _strided_frames(cap, video_path, stride, start=1):
            if frame is not None:
                index = i - 1
                name = f"{index:06d}.{image_format}"
                if not cv2.imwrite(str(out_dir / name), frame, params):
                    raise OSError(f"{out_dir / name}: OpenCV could not write the frame image")
                s, b = _quality(_grey(frame), inner)
                frames.append(index)
                times.append(index / fps)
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

    meta = {"fps": fps, "stride": stride, "n_source_frames": n_frames, "width": width,
            "height": height, "mask_cx": stop.cx, "mask_cy": stop.cy, "mask_r": stop.r,
            "mask_erode_px": int(mask_erode_px), "image_format": image_format,
            "video": video_path.name}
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
        written by :func:`main`, ``image_dir`` and ``mask_file`` (relative to the table's folder).
    """
    if isinstance(table_or_path, pa.Table):
        schema = table_or_path.schema
    else:
        import pyarrow.parquet as pq

        schema = pq.read_schema(table_or_path)
    return {k.decode(): json.loads(v) for k, v in (schema.metadata or {}).items()
            if not k.startswith(b"ARROW:") and not k.startswith(b"pandas")}


def main(video_path: str | os.PathLike, image_dir: str | os.PathLike,
         table_path: str | os.PathLike, mask_path: str | os.PathLike, conf: dict | None = None,
         threads: int = 1) -> Path:
    """Run the stage: frames into ``image_dir``, the mask to ``mask_path``, the table to ``table_path``.

    Parameters
    ----------
    conf : dict, optional
        Overrides of :data:`default_conf` (the workflow passes config ``frames``).

    Returns
    -------
    pathlib.Path
        ``table_path``, written atomically, with ``image_dir`` and ``mask_file`` (paths
        relative to the table's folder) added to its metadata.
    """
    conf = {**default_conf, **(conf or {})}
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise ValueError(f"unknown frames option(s): {', '.join(sorted(unknown))}")
    table_path = Path(table_path)
    table = extract_frames(video_path, image_dir, mask_path=mask_path, threads=threads, **conf)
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
    p.add_argument("--stride", type=int, default=default_conf["stride"])
    p.add_argument("--image-format", choices=("jpg", "png"), default=default_conf["image_format"])
    p.add_argument("--jpeg-quality", type=int, default=default_conf["jpeg_quality"])
    p.add_argument("--mask-erode-px", type=int, default=default_conf["mask_erode_px"])
    p.add_argument("--threads", type=int, default=1)
    return p.parse_args(argv)


def cli(argv=None) -> int:
    """Command-line entry (``python -m calyxcheck.frames VIDEO --out DIR``); the workflow's layout."""
    args = _parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    conf = {"stride": args.stride, "image_format": args.image_format,
            "jpeg_quality": args.jpeg_quality, "mask_erode_px": args.mask_erode_px}
    try:
        main(args.video, args.out / "images", args.out / "frames.parquet", args.out / "mask.png",
             conf, threads=args.threads)
    except VideoError as e:
        logger.error("%s", e)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
