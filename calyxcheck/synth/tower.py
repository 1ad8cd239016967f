"""A scope video as an endoscopy tower records it: the picture inside a larger black frame.

Labs record the scope through the tower's video output, usually 1920x1080, with the scope's
picture inside a field of view of some shape (a fibre scope's circle, often cut by the frame
edge; a digital scope's octagon or rounded square) and the tower's text overlays outside it (a
static patient line and a running timestamp). :func:`towerize` turns one of the generator's
videos into such a recording, with the true field of view as a mask, so that the ``frames``
stage can be measured on it.

Pixel coordinates follow OpenCV: pixel ``(0, 0)``'s centre is at ``(0.0, 0.0)``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

__all__ = ["SHAPES", "field_coverage", "towerize", "write_mask"]

SHAPES = ("circle", "clipped_circle", "octagon", "rounded_square")


def field_coverage(shape: str, width: int, height: int, cx: float, cy: float, r: float,
                   ss: int = 4) -> np.ndarray:
    """The share of each pixel inside a field of view, by ``ss x ss`` supersampling.

    Parameters
    ----------
    shape : one of :data:`SHAPES`
        ``circle`` and ``clipped_circle`` (the same disc; ``r`` decides whether the frame cuts
        it), ``octagon`` (circumradius ``r``, flat top and bottom), ``rounded_square`` (half
        side ``r``, corner radius ``r / 4``).
    width, height : int
        Frame size, px.
    cx, cy, r : float
        Centre and size, px.

    Returns
    -------
    (height, width) float32 in [0, 1]
    """
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {', '.join(SHAPES)}, got {shape!r}")
    off = (np.arange(ss) + 0.5) / ss - 0.5
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    cov = np.zeros((height, width), np.float32)
    for dy in off:
        for dx in off:
            x, y = xx + dx - cx, yy + dy - cy
            if shape in ("circle", "clipped_circle"):
                inside = x * x + y * y <= r * r
            elif shape == "octagon":
                apothem = r * math.cos(math.pi / 8)
                inside = np.all([x * math.cos(a) + y * math.sin(a) <= apothem
                                 for a in np.arange(8) * math.pi / 4], axis=0)
            else:
                c = r / 4
                ex, ey = np.maximum(np.abs(x) - (r - c), 0), np.maximum(np.abs(y) - (r - c), 0)
                inside = ex * ex + ey * ey <= c * c
            cov += inside
    return cov / ss**2


def towerize(video: str | os.PathLike, out: str | os.PathLike, shape: str = "octagon",
             size: tuple[int, int] = (1920, 1080), field_px: int | None = None,
             overlay: bool = True, max_frames: int | None = None) -> dict:
    """Write ``video`` as a tower recording: scaled into a black ``size`` frame, seen through a
    field of view of ``shape``, with a tower's text overlays outside it.

    Parameters
    ----------
    video, out : path-like
        Source video (any size, square picture expected) and the recording to write (mp4v).
    shape : one of :data:`SHAPES`
        The field of view. ``clipped_circle`` is a circle larger than the frame is tall, so
        that the frame edge cuts it top and bottom.
    size : (width, height)
        Frame size of the recording, px.
    field_px : int, optional
        Side of the scaled scope picture, px (default: 0.9 of the frame height; 1.15 of it for
        ``clipped_circle``).
    overlay : bool
        A static patient line at the top right and a timestamp that changes every second at the
        bottom right, both outside the field (the picture sits left of centre).
    max_frames : int, optional
        Stop after this many frames.

    Returns
    -------
    dict
        ``shape``, ``cx``, ``cy``, ``r`` (the field in the recording's px), ``scale`` (recording
        px per source px), ``x0``, ``y0`` (where the source picture's pixel (0, 0) centre lands
        minus half a recording pixel, so that ``x_rec = x0 + (x_src + 0.5) * scale - 0.5``),
        ``n_frames``, ``coverage`` ((h, w) float32, the true field) and ``overlay`` ((h, w)
        bool, every pixel an overlay covered in some frame).
    """
    width, height = size
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise ValueError(f"{video}: cannot open the video")
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or 30.0
    src_w, src_h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    side = field_px or int(round(height * (1.15 if shape == "clipped_circle" else 0.9)))
    scale = side / max(src_w, src_h)
    pw, ph = int(round(src_w * scale)), int(round(src_h * scale))
    x0, y0 = (width - pw) // 2 - width // 10, (height - ph) // 2    # left of centre, as towers do
    cx, cy = x0 + pw / 2 - 0.5, y0 + ph / 2 - 0.5
    # inside the source picture's own field stop (the generator's is a disc of 0.47 of its
    # side): a disc of radius 0.45 of the side holds each shape
    inner = 0.45 * side
    r = {"circle": inner, "clipped_circle": inner, "octagon": inner,
         "rounded_square": inner / (0.75 * math.sqrt(2) + 0.25)}[shape]
    cov = field_coverage(shape, width, height, cx, cy, r)
    overlay_px = np.zeros((height, width), bool)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise ValueError(f"{out}: cannot write the video")
    n = 0
    canvas = np.zeros((height, width, 3), np.uint8)
    ys, xs = slice(max(y0, 0), min(y0 + ph, height)), slice(max(x0, 0), min(x0 + pw, width))
    try:
        while max_frames is None or n < max_frames:
            ok, frame = cap.read()
            if not ok:
                break
            big = cv2.resize(frame, (pw, ph), interpolation=cv2.INTER_CUBIC)
            canvas[:] = 0
            canvas[ys, xs] = big[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0]
            img = (canvas * cov[..., None]).astype(np.uint8)
            if overlay:
                text = np.zeros((height, width), np.uint8)
                fs = height / 1080                        # text sized as on a 1080p tower
                cv2.putText(text, "PAT 000042  LAB 2", (width - int(420 * fs), int(60 * fs)),
                            cv2.FONT_HERSHEY_SIMPLEX, 1.0 * fs, 235, max(1, round(2 * fs)),
                            cv2.LINE_AA)
                t = int(n / fps)
                cv2.putText(text, f"{t // 3600:02d}:{t // 60 % 60:02d}:{t % 60:02d}",
                            (width - int(260 * fs), height - int(40 * fs)),
                            cv2.FONT_HERSHEY_SIMPLEX, 1.5 * fs, 235, max(1, round(3 * fs)),
                            cv2.LINE_AA)
                drawn = text > 0
                img[drawn] = text[drawn, None]
                overlay_px |= drawn
            writer.write(img)
            n += 1
    finally:
        cap.release()
        writer.release()
    return {"shape": shape, "cx": cx, "cy": cy, "r": r, "scale": scale, "x0": float(x0),
            "y0": float(y0), "n_frames": n, "coverage": cov, "overlay": overlay_px}


def write_mask(coverage: np.ndarray, path: str | os.PathLike) -> Path:
    """The true field as a PNG (255 where at least half of a pixel is inside)."""
    path = Path(path)
    cv2.imwrite(str(path), np.where(coverage >= 0.5, 255, 0).astype(np.uint8))
    return path


def tower_camera(camera, truth: dict, size: tuple[int, int] = (1920, 1080)):
    """The calibration of a :func:`towerize` recording: ``camera`` (a
    :class:`calyxcheck.camera.Camera` of the source video) carried through the recording's
    scale and placement (``truth``), at ``size`` px. It is what calibrating ChArUco images
    recorded the same way would give."""
    s = float(truth["scale"])
    return camera.cropped(-truth["x0"] / s, -truth["y0"] / s, s, size[0], size[1])


def images_to_video(files: list, out: str | os.PathLike, fps: float = 10.0,
                    fourcc: str = "mp4v") -> Path:
    """Write image files (one frame each, all of one size) as a video, so that a folder of
    frames (a public data set's) goes through the ``frames`` stage as a recording would.
    ``fourcc``: ``mp4v`` (.mp4) or ``MJPG`` (.avi, near-lossless at quality 95)."""
    out = Path(out)
    first = cv2.imread(str(files[0]))
    if first is None:
        raise ValueError(f"{files[0]}: cannot read the image")
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*fourcc), float(fps),
                             (first.shape[1], first.shape[0]))
    if not writer.isOpened():
        raise ValueError(f"{out}: cannot write the video ({fourcc})")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
    try:
        for f in files:
            img = cv2.imread(str(f))
            if img is None or img.shape != first.shape:
                raise ValueError(f"{f}: unreadable, or not the size of {files[0]}")
            writer.write(img)
    finally:
        writer.release()
    return out
