"""The per-video picture: which calyces a video explored, seen on the CT mesh, and when.

What the per-video picture (:func:`video_report`, written by :func:`video_report_main` as
``reports/{video}.png``) shows, top to bottom:

* **Title band** -- the video id, the operator and "k of n calyces visited", and the rule the
  verdicts come from (thresholds of the visitation stage).
* **Outside views of the CT lumen mesh** -- two or three views (default: anterior, lateral and
  superior, along the CT axes) rendered with the project's own ray caster
  (:func:`calyxcheck.meshrender.render_mesh`) from a pinhole camera placed far outside the
  mesh (nearly orthographic) and looking at its centre. From outside one sees the outer surface
  of the lumen -- the "cast" of the collecting system. Calyces are coloured by their verdict:
  **visited** green, **glanced** amber (in view at some time, or scored above the threshold,
  but not visited), **missed** red; pelvis, ureter and unlisted labels grey. Each calyx is
  labelled at the projection of its vertex centroid (greyed when that spot is hidden behind
  another part of the mesh).
* **The localized trajectory** -- the camera centres of the localized frames, projected into
  each view and joined in time order (the line breaks where frames could not be localized);
  frames whose pose the localization interpolated are drawn in a lighter blue, and stretches
  hidden behind another part of the mesh (more than the one wall between the eye and the
  lumen) are drawn faint. A ring marks the start, a filled square the end.
* **Legend.**
* **Timeline strip** -- x is time over the video (s); one row per calyx, filled in the calyx's
  verdict colour in the frames where it was *in view* (``n_seen / n_vertices >=
  min_view_share``, the visitation stage's rule, read from the visitation table's ``conf``
  metadata; default 0.1) and lightly tinted where some of it was seen but less than that; a
  dark underline (the row's bottom quarter) marks the frames with the scope tip inside the
  calyx (visibility ``camera_inside``). The calyx's score and what its visitation rule
  uses besides (``near_score`` in mode ``near``, ``inside_s`` in mode ``inside``, else
  ``dwell_s``) are at the right. A last row shows
  the frames whose pose was
  estimated (dark), interpolated (light) or not localized (empty).

Units: millimetres (CT frame) and seconds; poses are camera-from-CT (``x_cam = R @ x_ct +
t``, :mod:`calyxcheck.camera`). Images are OpenCV BGR ``uint8``; colours are given as RGB.
The named views assume the synthetic phantoms' CT frame (+x lateral, +y anterior, +z
superior); for another convention pass explicit ``(direction, up, caption)`` views.
"""

from __future__ import annotations

# cv2 first: importing it after pycolmap crashed cv2.imwrite of a PNG (see meshrender.py).
import cv2  # isort: skip

import json
import logging
import math
import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from ..camera import Camera, camera_center, look_at
from ..io import atomic_write_image
from ..meshrender import calyx_colors, render_mesh
from ..tables import check_poses, localized_poses, read_parquet, read_poses, require_columns
from ..visibility import MeshIndex
from ..visitation import DEFAULT_CONF as VISITATION_DEFAULTS, frame_interval_s

logger = logging.getLogger(__name__)

# Verdict colours (RGB). Every channel is >= 30 so that a shaded hit never renders black,
# which is how the background (rays that miss) is told apart.
STATE_RGB = {"visited": (46, 160, 67), "glanced": (240, 165, 30), "missed": (214, 45, 45)}
OTHER_RGB = (190, 190, 184)
TRAJ_RGB = (24, 52, 140)          # estimated poses
TRAJ_INTERP_RGB = (110, 150, 225)  # interpolated poses
BG_RGB = (255, 255, 255)
INK_RGB = (30, 30, 30)
MUTED_RGB = (120, 120, 120)

# name -> (viewing direction, image up, caption), CT frame (+x lateral, +y anterior, +z superior)
VIEWS = {
    "front": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0), "anterior view (from +y)"),
    "back": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), "posterior view (from -y)"),
    "side": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0), "lateral view (from +x)"),
    "medial": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), "medial view (from -x)"),
    "top": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0), "superior view (from +z)"),
    "bottom": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), "inferior view (from -z)"),
}

MARGIN_PX = 16      # outer margin of the picture
GAP_PX = 12         # between views
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_FONT_TITLE = cv2.FONT_HERSHEY_DUPLEX


def _bgr(rgb) -> tuple[int, int, int]:
    return int(rgb[2]), int(rgb[1]), int(rgb[0])


def _mix(rgb, other, w: float) -> tuple[int, int, int]:
    """``w * rgb + (1 - w) * other``, RGB."""
    return tuple(round(w * a + (1 - w) * b) for a, b in zip(rgb, other))


def _conf(table: pa.Table) -> dict:
    """The ``conf`` JSON of a table's schema metadata merged over the visitation defaults."""
    meta = table.schema.metadata or {}
    conf = dict(VISITATION_DEFAULTS)
    raw = meta.get(b"conf")
    if raw:
        try:
            conf.update(json.loads(raw))
        except (ValueError, TypeError):
            logger.warning("visitation table: unreadable 'conf' metadata; using the defaults")
    return conf


# ----------------------------------------------------------------------------- verdicts
def calyx_states(visitation: pa.Table) -> dict[int, str]:
    """The verdict of every calyx of a visitation table.

    Parameters
    ----------
    visitation : pyarrow.Table
        ``visitation/{video}.parquet`` (:data:`calyxcheck.tables.VISITATION_SCHEMA`):
        columns ``calyx_id``, ``score`` (0..1), ``n_frames_in_view`` and ``visited`` are used;
        the score threshold ``vs_thd`` is read from the schema metadata ``conf`` (default
        :data:`calyxcheck.visitation.DEFAULT_CONF`).

    Returns
    -------
    dict of int -> str
        ``calyx_id`` -> ``"visited"`` (the stage's verdict), ``"glanced"`` (not visited, but in
        view in at least one frame -- ``n_frames_in_view > 0`` -- or ``score > vs_thd``, e.g.
        seen well but too briefly for the dwell rule) or ``"missed"`` (neither), in the
        table's row order.
    """
    require_columns(visitation, ["calyx_id", "score", "n_frames_in_view", "visited"],
                     "visitation table")
    vs_thd = float(_conf(visitation)["vs_thd"])
    ids = visitation["calyx_id"].to_pylist()
    score = visitation["score"].to_pylist()
    n_in_view = visitation["n_frames_in_view"].to_pylist()
    visited = visitation["visited"].to_pylist()
    out: dict[int, str] = {}
    for cid, s, n, v in zip(ids, score, n_in_view, visited):
        s = 0.0 if s is None or not math.isfinite(s) else float(s)
        if v:
            out[int(cid)] = "visited"
        elif (n or 0) > 0 or s > vs_thd:
            out[int(cid)] = "glanced"
        else:
            out[int(cid)] = "missed"
    return out


# ----------------------------------------------------------------------------- views
class _Pinhole(Camera):
    """A :class:`Camera` whose zero distortion skips the fixed-point undistortion (which
    dominated the render time of the views: 30 iterations over every pixel ray)."""

    def undistort_normalized(self, xyd: np.ndarray, iterations: int = 30) -> np.ndarray:
        if any(self.dist):
            return super().undistort_normalized(xyd, iterations)
        return np.array(xyd, dtype=np.float64, copy=True)

    def scaled(self, width: int, height: int | None = None) -> _Pinhole:
        c = super().scaled(width, height)
        return _Pinhole(c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.dist, c.mask_radius)


def _view_spec(view) -> tuple[np.ndarray, np.ndarray, str]:
    if isinstance(view, str):
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r} (known: {', '.join(VIEWS)}; or pass "
                             "(direction, up, caption))")
        d, up, caption = VIEWS[view]
    else:
        d, up, *rest = view
        caption = rest[0] if rest else f"view along {tuple(np.round(d, 2))}"
    d = np.asarray(d, np.float64)
    if np.linalg.norm(d) < 1e-9:
        raise ValueError(f"view {view!r}: zero viewing direction")
    return d / np.linalg.norm(d), np.asarray(up, np.float64), str(caption)


def view_camera(vertices: np.ndarray, direction, up, view_px: int, *,
                distance_factor: float = 8.0, margin: float = 0.07,
                extra_points: np.ndarray | None = None):
    """A pinhole camera outside the mesh, looking at its centre, framing it in a square image.

    The camera sits ``distance_factor`` bounding radii from the centre of the vertices'
    bounding box (nearly orthographic); its focal length and principal point are chosen so that
    the projected vertices (and ``extra_points``) fill the image up to a relative ``margin``.

    Parameters
    ----------
    vertices : (n, 3) float
        Mesh vertices, mm, CT frame.
    direction : (3,) float
        Viewing direction (from the eye towards the centre), CT frame.
    up : (3,) float
        Direction that should point up in the image.
    view_px : int
        Image width and height, px.
    distance_factor : float
        Eye distance from the centre in bounding radii.
    margin : float
        Free border on each side, as a share of ``view_px``.
    extra_points : (k, 3) float, optional
        Further points to keep in the frame (e.g. the trajectory), mm.

    Returns
    -------
    camera : Camera
        ``view_px`` x ``view_px``, no distortion, no field stop.
    R : (3, 3) float64
        Camera-from-CT rotation.
    t : (3,) float64
        Camera-from-CT translation, mm.
    eye : (3,) float64
        Camera centre, mm, CT frame.
    """
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = max(float(np.linalg.norm(v - centre, axis=1).max()), 1e-6)
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    eye = centre - d * distance_factor * radius
    R, t = look_at(eye, d, up)
    pts = v if extra_points is None or len(extra_points) == 0 else np.concatenate(
        [v, np.asarray(extra_points, np.float64).reshape(-1, 3)])
    p = pts @ R.T + t
    xy = p[:, :2] / p[:, 2:3]
    xlo, ylo = xy.min(axis=0)
    xhi, yhi = xy.max(axis=0)
    span = max(xhi - xlo, yhi - ylo, 1e-9)
    f = view_px * (1.0 - 2.0 * margin) / span
    c = (view_px - 1) / 2.0
    camera = _Pinhole(width=int(view_px), height=int(view_px), fx=f, fy=f,
                    cx=c - f * 0.5 * (xlo + xhi), cy=c - f * 0.5 * (ylo + yhi))
    return camera, R, t, eye


def _crossings(index: MeshIndex, eye: np.ndarray, points: np.ndarray, max_hits: int = 9):
    """(k,) int: how many mesh surfaces the segment from ``eye`` to each point crosses."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.zeros(len(points), np.int64)
    if len(points) == 0:
        return n
    vec = points - eye
    remaining = np.linalg.norm(vec, axis=1)
    dirs = vec / np.maximum(remaining, 1e-12)[:, None]
    origins = np.broadcast_to(eye, points.shape).copy()
    active = np.ones(len(points), bool)
    eps = 1e-3
    for _ in range(max_hits):
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            break
        face, _, dist = index.intersect(origins[idx], dirs[idx])
        hit = (face >= 0) & (dist < remaining[idx] - eps)
        n[idx[hit]] += 1
        step = np.where(hit, dist + eps, 0.0)
        origins[idx] += dirs[idx] * step[:, None]
        remaining[idx] -= step
        active[idx[~hit]] = False
    return n


def _first_hit_label(index: MeshIndex, eye: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(k,) int: the majority vertex label of the first triangle hit towards each point
    (-1 on a miss)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    dirs = points - eye
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    face, bary, _ = index.intersect(eye, dirs)
    out = np.full(len(points), -1, np.int64)
    hit = face >= 0
    if hit.any():
        corners = index.faces[face[hit]]
        lab = index.vertex_labels[corners]
        out[hit] = lab[np.arange(len(lab)), np.argmax(bary[hit], axis=1)]
    return out


# ----------------------------------------------------------------------------- drawing
def _text_size(s: str, scale: float, thick: int = 1, font=_FONT) -> tuple[int, int, int]:
    (w, h), base = cv2.getTextSize(s, font, scale, thick)
    return w, h, base


def _put(img, s: str, org, scale: float, rgb=INK_RGB, thick: int = 1, font=_FONT,
         halo=None) -> None:
    org = (round(org[0]), round(org[1]))
    if halo is not None:
        cv2.putText(img, s, org, font, scale, _bgr(halo), thick + 3, cv2.LINE_AA)
    cv2.putText(img, s, org, font, scale, _bgr(rgb), thick, cv2.LINE_AA)


def _ascii(s: str) -> str:
    """Hershey fonts have ASCII only."""
    return s.encode("ascii", "replace").decode("ascii")


def _blend_line(img, p0, p1, rgb, thick: int, alpha: float) -> None:
    if alpha >= 1.0:
        cv2.line(img, p0, p1, _bgr(rgb), thick, cv2.LINE_AA)
        return
    x0, x1 = sorted((p0[0], p1[0]))
    y0, y1 = sorted((p0[1], p1[1]))
    pad = thick + 2
    h, w = img.shape[:2]
    xa, xb = max(0, x0 - pad), min(w, x1 + pad + 1)
    ya, yb = max(0, y0 - pad), min(h, y1 + pad + 1)
    if xa >= xb or ya >= yb:
        return
    roi = img[ya:yb, xa:xb]
    layer = roi.copy()
    cv2.line(layer, (p0[0] - xa, p0[1] - ya), (p1[0] - xa, p1[1] - ya), _bgr(rgb), thick,
             cv2.LINE_AA)
    cv2.addWeighted(layer, alpha, roi, 1.0 - alpha, 0.0, dst=roi)


def _render_view(index, vertex_rgb, camera, R, t, supersample: int) -> np.ndarray:
    s = max(1, int(supersample))
    cam = camera if s == 1 else camera.scaled(camera.width * s, camera.height * s)
    mask = np.ones((cam.height, cam.width), bool)
    img = render_mesh(index, cam, R, t, mask, vertex_rgb=vertex_rgb, ambient=0.35,
                      falloff_mm=np.inf)
    hit = img.any(axis=2).astype(np.uint8)
    # a thin dark outline along the silhouette
    edge = cv2.dilate(hit, np.ones((2 * s + 1, 2 * s + 1), np.uint8)) - hit
    img[hit == 0] = _bgr(BG_RGB)
    img[edge > 0] = _bgr((95, 95, 95))
    if s > 1:
        img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return img


def _draw_trajectory(img, uv, segment_id, interp, hidden) -> None:
    """Polyline of projected camera centres: halo, then faint hidden and bright visible parts."""
    w = img.shape[1]
    ok = np.isfinite(uv).all(axis=1)
    pts = np.round(np.where(ok[:, None], uv, 0)).astype(np.int64)
    pts = np.clip(pts, -10 * w, 10 * w)
    pairs = [i for i in range(len(uv) - 1)
             if ok[i] and ok[i + 1] and segment_id[i] == segment_id[i + 1]]
    front = [i for i in pairs if not (hidden[i] or hidden[i + 1])]
    for i in pairs:                                   # hidden stretches: faint, no halo
        if hidden[i] or hidden[i + 1]:
            rgb = TRAJ_INTERP_RGB if (interp[i] or interp[i + 1]) else TRAJ_RGB
            _blend_line(img, tuple(pts[i]), tuple(pts[i + 1]), rgb, 2, 0.3)
    for i in front:                                   # white halo under the visible line
        cv2.line(img, tuple(pts[i]), tuple(pts[i + 1]), _bgr(BG_RGB), 5, cv2.LINE_AA)
    for i in front:
        rgb = TRAJ_INTERP_RGB if (interp[i] or interp[i + 1]) else TRAJ_RGB
        cv2.line(img, tuple(pts[i]), tuple(pts[i + 1]), _bgr(rgb), 2, cv2.LINE_AA)
    idx = np.nonzero(ok)[0]
    if len(idx):
        for i, marker in ((idx[0], "start"), (idx[-1], "end")):
            layer = img.copy()
            p = pts[i]
            if marker == "start":
                cv2.circle(layer, tuple(p), 6, _bgr(BG_RGB), 4, cv2.LINE_AA)
                cv2.circle(layer, tuple(p), 6, _bgr(TRAJ_RGB), 2, cv2.LINE_AA)
            else:
                cv2.rectangle(layer, tuple(p - 5), tuple(p + 5), _bgr(BG_RGB), -1)
                cv2.rectangle(layer, tuple(p - 4), tuple(p + 4), _bgr(TRAJ_RGB), -1)
            alpha = 0.35 if hidden[i] else 1.0
            cv2.addWeighted(layer, alpha, img, 1.0 - alpha, 0.0, dst=img)


def _place_labels(img, items, scale: float) -> None:
    """Names centred just above their anchors, nudged apart when they would overlap."""
    h, w = img.shape[:2]
    boxes: list[tuple[int, int, int, int]] = []
    for (u, v), text, rgb in items:
        tw, th, base = _text_size(text, scale, 1)
        x = int(np.clip(u - tw / 2, 3, w - tw - 3))
        y = int(np.clip(v - 10, th + 3, h - base - 3))          # baseline
        for k in range(12):
            box = (x - 2, y - th - 2, x + tw + 2, y + base + 2)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3]
                       for b in boxes):
                break
            # alternate below / above the anchor, farther each time
            off = (k // 2 + 1) * (th + base + 4) * (1 if k % 2 == 0 else -1)
            y = int(np.clip(v - 10 + off + (th + 14 if off > 0 else 0), th + 3, h - base - 3))
        boxes.append((x - 2, y - th - 2, x + tw + 2, y + base + 2))
        _put(img, text, (x, y), scale, rgb, 1, halo=BG_RGB)


def _nice_step(span: float, max_ticks: int = 12) -> float:
    for step in (0.1, 0.2, 0.5, 1, 2, 5, 10, 15, 20, 30, 60, 120, 300, 600, 1200, 1800, 3600):
        if span / step <= max_ticks:
            return float(step)
    return float(10 ** math.ceil(math.log10(max(span, 1e-9) / max_ticks)))


# ----------------------------------------------------------------------------- the picture
def video_report(index: MeshIndex, poses: pa.Table, visitation: pa.Table, visibility: pa.Table,
                 *, title: str, subtitle: str = "", views=("front", "side", "top"),
                 view_px: int = 460, supersample: int = 2,
                 layout: dict | None = None) -> np.ndarray:
    """The feedback picture of one video (see the module docstring for what it shows).

    Parameters
    ----------
    index : MeshIndex
        The phantom's labelled CT mesh.
    poses : pyarrow.Table
        The video's poses table (stage 'localize'; checked here).
    visitation : pyarrow.Table
        The video's visitation table (one row per calyx of ``index``); its ``conf``
        metadata gives ``min_view_share`` (default 0.1) and the thresholds shown.
    visibility : pyarrow.Table
        The video's visibility table (columns ``frame``, ``calyx_id``, ``n_seen`` are used).
    title : str
        First line (ASCII; other characters become ``?``).
    subtitle : str
        Second line, smaller.
    views : sequence of str or (direction (3,), up (3,), caption)
        Names in :data:`VIEWS` or explicit viewing directions in the CT frame.
    view_px : int
        Width and height of each view, px. The picture is
        ``2 * MARGIN_PX + len(views) * view_px + (len(views) - 1) * GAP_PX`` px wide.
    supersample : int
        Rays per pixel along each axis of the views (anti-aliasing; 1 is fastest).
    layout : dict, optional
        If given, filled with the picture's geometry (for tests and image maps):
        ``"size"`` (width, height); ``"views"``: list of dicts with ``name``, ``camera``,
        ``R``, ``t``, ``eye`` and ``origin`` (x, y of the view's top-left pixel);
        ``"timeline"``: dict with ``x0``, ``x1`` (px of ``t0``, ``t1``), ``t0``, ``t1`` (s),
        ``rows`` (calyx_id -> (y0, y1) px, inclusive-exclusive) and ``localized_row``.

    Returns
    -------
    (height, width, 3) uint8
        BGR image.
    """
    poses = check_poses(poses)
    view_px = int(view_px)
    if view_px < 64:
        raise ValueError(f"view_px must be >= 64, got {view_px}")
    if len(views) == 0:
        raise ValueError("at least one view is needed")
    states = calyx_states(visitation)
    ids = [int(c) for c in index.calyx_ids]
    if set(states) != set(ids):
        raise ValueError(f"the visitation table's calyces {sorted(states)} are not the mesh's "
                         f"{sorted(ids)}: they come from different phantoms")
    require_columns(visibility, ["frame", "calyx_id", "n_seen"], "visibility table")
    conf = _conf(visitation)
    names = dict(zip(ids, index.calyx_names))
    n_vert = dict(zip(ids, (int(n) for n in index.calyx_n_vertices)))

    # ---------------------------------------------------------------- the trajectory
    frame_loc, _, R_loc, t_vec, interp = localized_poses(poses)
    centres = camera_center(R_loc, t_vec) if len(frame_loc) else np.zeros((0, 3))
    all_frames = np.sort(poses["frame"].to_numpy(zero_copy_only=False))
    pos = np.searchsorted(all_frames, frame_loc)
    segment_id = np.concatenate([[0], np.cumsum(np.diff(pos) > 1)]) if len(pos) else pos

    panels, geo = _view_panels(index, states, names, n_vert, views, view_px, supersample,
                               centres, segment_id, interp)

    # ---------------------------------------------------------------- the canvas
    n_views = len(panels)
    width = 2 * MARGIN_PX + n_views * view_px + (n_views - 1) * GAP_PX
    _, th_title, _ = _text_size("Ag", _TITLE_SCALE, 2, _FONT_TITLE)
    _, th_sub, _ = _text_size("Ag", _SUBTITLE_SCALE, 1)
    y_title = MARGIN_PX + th_title
    y_sub = y_title + 12 + th_sub
    views_top = (y_sub if subtitle else y_title) + 16
    caption_h = 22
    legend_top = views_top + view_px + caption_h + 8
    legend, legend_h = _legend_items(states, width)
    tl_top = legend_top + legend_h + 14 + _TL_HEAD
    n_rows = len(ids) + 1
    axis_h = 34
    height = tl_top + n_rows * (_ROW_H + _ROW_GAP) + axis_h + MARGIN_PX
    canvas = np.full((height, width, 3), _bgr(BG_RGB), np.uint8)

    _put(canvas, _ascii(title), (MARGIN_PX, y_title), _TITLE_SCALE, INK_RGB, 2, _FONT_TITLE)
    if subtitle:
        _put(canvas, _ascii(subtitle), (MARGIN_PX, y_sub), _SUBTITLE_SCALE, (70, 70, 70), 1)
    for k, ((img, caption), g) in enumerate(zip(panels, geo)):
        x0 = MARGIN_PX + k * (view_px + GAP_PX)
        canvas[views_top:views_top + view_px, x0:x0 + view_px] = img
        cv2.rectangle(canvas, (x0 - 1, views_top - 1), (x0 + view_px, views_top + view_px),
                      _bgr((215, 215, 215)), 1)
        tw, _, _ = _text_size(caption, _SMALL)
        _put(canvas, _ascii(caption), (x0 + (view_px - tw) / 2, views_top + view_px + 17),
             _SMALL, (80, 80, 80))
        g["origin"] = (x0, views_top)
    _draw_legend(canvas, legend, legend_top)
    timeline = _draw_timeline(canvas, tl_top, poses, visibility, visitation, ids, names, n_vert,
                              states, conf)

    if layout is not None:
        layout.clear()
        layout.update({"size": (width, height), "views": geo, "timeline": timeline})
    return canvas


#: text scales of the picture (OpenCV font scale): title, subtitle, everything else
_TITLE_SCALE, _SUBTITLE_SCALE, _SMALL = 0.85, 0.52, 0.45
#: timeline geometry, px: row height, gap between rows, heading above the rows
_ROW_H, _ROW_GAP, _TL_HEAD = 16, 4, 20


def _view_panels(index: MeshIndex, states: dict[int, str], names: dict[int, str],
                 n_vert: dict[int, int], views, view_px: int, supersample: int,
                 centres: np.ndarray, segment_id: np.ndarray, interp: np.ndarray):
    """The rendered views -> ([(BGR (view_px, view_px, 3) uint8, caption)], [view geometry]):
    the mesh coloured by calyx state, the trajectory (``centres`` (n, 3) mm, cut where
    ``segment_id`` changes, ``interp`` (n,) bool drawn lighter; dimmed behind tissue) and the
    calyx names (muted where another surface is in front)."""
    ids = [int(c) for c in index.calyx_ids]
    rgb = calyx_colors(index, {cid: STATE_RGB[states[cid]] for cid in ids}, OTHER_RGB)
    centroids = {cid: index.vertices[index.vertex_labels == cid].mean(axis=0)
                 for cid in ids if n_vert[cid] > 0}
    panels, geo = [], []
    label_scale = max(0.38, 0.5 * view_px / 460)
    for view in views:
        d, up, caption = _view_spec(view)
        camera, R, t, eye = view_camera(index.vertices, d, up, view_px, extra_points=centres)
        img = _render_view(index, rgb, camera, R, t, supersample)
        if len(centres):
            uv = camera.project(centres @ R.T + t)
            hidden = _crossings(index, eye, centres) > 1
            _draw_trajectory(img, uv, segment_id, interp, hidden)
        items = []
        if centroids:
            cids = list(centroids)
            pts = np.array([centroids[c] for c in cids])
            uv = camera.project(pts @ R.T + t)
            front = _first_hit_label(index, eye, pts)
            for c, p, f in zip(cids, uv, front):
                if np.isfinite(p).all():
                    items.append((p, _ascii(names[c]), INK_RGB if f == c else MUTED_RGB))
        _place_labels(img, items, label_scale)
        panels.append((img, caption))
        geo.append({"name": view if isinstance(view, str) else caption, "camera": camera,
                    "R": R, "t": t, "eye": eye})
    return panels, geo


def _legend_items(states: dict[int, str], width: int) -> tuple[list[tuple], int]:
    """The legend's items laid out in lines across ``width`` px -> ([(kind, x, y, arg,
    label)], its height px); y is relative to the legend's top."""
    counts = {st: sum(1 for v in states.values() if v == st) for st in STATE_RGB}
    items = [("box", STATE_RGB[st], f"{st} ({counts[st]})", 30) for st in STATE_RGB]
    items += [("box", OTHER_RGB, "pelvis / other", 30),
              ("line", (TRAJ_RGB, 1.0), "trajectory", 36),
              ("line", (TRAJ_INTERP_RGB, 1.0), "interpolated", 36),
              ("line", (TRAJ_RGB, 0.3), "behind tissue", 36),
              ("start", None, "start", 18), ("end", None, "end", 16)]
    legend, x, yc, line_h = [], MARGIN_PX, 13, 26
    for kind, arg, label, lead in items:
        w_item = lead + _text_size(label, _SMALL)[0]
        if x > MARGIN_PX and x + w_item > width - MARGIN_PX:
            x, yc = MARGIN_PX, yc + line_h
        legend.append((kind, x, yc, arg, label))
        x += w_item + 22
    return legend, yc + 13


def _draw_legend(canvas: np.ndarray, legend: list[tuple], top: int) -> None:
    """Draw :func:`_legend_items` at ``top`` px."""
    small = _SMALL
    for kind, x, yc, arg, label in legend:
        yc += top
        if kind == "box":
            cv2.rectangle(canvas, (x, yc - 8), (x + 24, yc + 8), _bgr(arg), -1)
            _put(canvas, label, (x + 30, yc + 5), small)
        elif kind == "line":
            rgb_, alpha = arg
            _blend_line(canvas, (x, yc), (x + 30, yc), rgb_, 2, alpha)
            _put(canvas, label, (x + 36, yc + 5), small)
        elif kind == "start":
            cv2.circle(canvas, (x + 6, yc), 6, _bgr(TRAJ_RGB), 2, cv2.LINE_AA)
            _put(canvas, label, (x + 18, yc + 5), small)
        else:
            cv2.rectangle(canvas, (x + 2, yc - 4), (x + 10, yc + 4), _bgr(TRAJ_RGB), -1)
            _put(canvas, label, (x + 16, yc + 5), small)


def _draw_timeline(canvas: np.ndarray, tl_top: int, poses: pa.Table, visibility: pa.Table,
                   visitation: pa.Table, ids: list[int], names: dict[int, str],
                   n_vert: dict[int, int], states: dict[int, str], conf: dict) -> dict:
    """The timeline under the views, its rows from ``tl_top`` px: one row per calyx (in view,
    partly seen, scope inside; its score and time), the localized frames, the time axis.
    Returns its geometry (``layout["timeline"]`` of :func:`video_report`)."""
    small = _SMALL
    row_h, row_gap = _ROW_H, _ROW_GAP
    width = canvas.shape[1]
    share_thd = float(conf["min_view_share"])
    vis_rows = {int(r["calyx_id"]): r for r in visitation.to_pylist()}
    t_all = np.sort(poses["t_s"].to_numpy(zero_copy_only=False).astype(np.float64))
    dt = frame_interval_s(poses) or 1.0 / 30.0
    t0 = 0.0 if len(t_all) == 0 else min(0.0, float(t_all[0]))
    t1 = t0 + dt if len(t_all) == 0 else float(t_all[-1]) + dt
    name_w = max([_text_size(_ascii(names[c]), small)[0] for c in ids] + [
        _text_size("localized", small)[0]]) + 14
    stats_w = max(_text_size(t, small)[0] for t in ("VS 0.00  000.0 s", "VS 0.00  near 0.00")) + 14
    tx0, tx1 = MARGIN_PX + name_w, width - MARGIN_PX - stats_w

    def xt(tt):
        return tx0 + (np.asarray(tt, np.float64) - t0) / (t1 - t0) * (tx1 - tx0)

    has_inside = "camera_inside" in visibility.column_names
    head = (f"timeline: calyx in view (>= {share_thd:.0%} of its surface seen in the frame); "
            f"light tint: partly seen" + ("; dark underline: scope inside it" if has_inside else ""))
    if _text_size(head, small)[0] > width - 2 * MARGIN_PX:
        head = f"in view: >= {share_thd:.0%} seen; tint: partly" + ("; underline: inside" if has_inside else "")
    _put(canvas, head, (MARGIN_PX, tl_top - 8), small, (70, 70, 70))
    frames_sorted = np.sort(poses["frame"].to_numpy(zero_copy_only=False))
    t_of_frame = dict(zip(poses["frame"].to_pylist(), poses["t_s"].to_pylist()))
    ts = np.array([t_of_frame[int(f)] for f in frames_sorted], np.float64)
    t_next = np.append(ts[1:], ts[-1] + dt) if len(ts) else ts
    cell_x0 = np.floor(xt(ts)).astype(int)
    cell_x1 = np.maximum(np.floor(xt(t_next)).astype(int), cell_x0 + 1)
    frame_pos = {int(f): i for i, f in enumerate(frames_sorted)}
    vis_frame = visibility["frame"].to_numpy(zero_copy_only=False)
    vis_cid = visibility["calyx_id"].to_numpy(zero_copy_only=False)
    vis_n = visibility["n_seen"].to_numpy(zero_copy_only=False)
    vis_inside = (visibility["camera_inside"].fill_null(False).to_numpy(zero_copy_only=False)
                  if has_inside else np.zeros(len(vis_n), bool))
    strip_h = max(2, row_h // 4)         # the inside underline: the bottom quarter of the row
    show_inside = conf.get("mode") == "inside"
    show_near = conf.get("mode") == "near"
    rows_geo = {}
    for r, cid in enumerate(ids):
        y0 = tl_top + r * (row_h + row_gap)
        y1 = y0 + row_h
        rows_geo[cid] = (y0, y1)
        state = states[cid]
        full = STATE_RGB[state]
        tint = _mix(full, BG_RGB, 0.3)
        cv2.rectangle(canvas, (tx0, y0), (tx1 - 1, y1 - 1), _bgr((244, 244, 244)), -1)
        sel = vis_cid == cid
        nv = max(n_vert[cid], 1)
        dark = _bgr(_mix(full, INK_RGB, 0.6))
        for f, ns, inside in zip(vis_frame[sel], vis_n[sel], vis_inside[sel]):
            i = frame_pos.get(int(f))
            if i is None:
                continue
            if ns > 0:
                color = full if ns / nv >= share_thd else tint
                canvas[y0:y1, cell_x0[i]:cell_x1[i]] = _bgr(color)
            if inside:
                canvas[y1 - strip_h:y1, cell_x0[i]:cell_x1[i]] = dark
        tw = _text_size(_ascii(names[cid]), small)[0]
        _put(canvas, _ascii(names[cid]), (tx0 - 8 - tw, y1 - 3), small, INK_RGB)
        row = vis_rows[cid]
        score = row.get("score") or 0.0
        # what the visitation rule uses besides the score: the share seen close up (mode
        # near), the time inside the calyx (mode inside), else the time in view
        if show_near:
            stats = f"VS {score:.2f}  near {row.get('near_score') or 0.0:.2f}"
        else:
            secs = (row.get("inside_s") if show_inside else row.get("dwell_s")) or 0.0
            stats = f"VS {score:.2f}  {secs:5.1f} s"
        _put(canvas, stats, (tx1 + 8, y1 - 3), small, _mix(full, INK_RGB, 0.55))
    y0 = tl_top + len(ids) * (row_h + row_gap)
    y1 = y0 + row_h
    cv2.rectangle(canvas, (tx0, y0), (tx1 - 1, y1 - 1), _bgr((244, 244, 244)), -1)
    loc_all = poses["localized"].fill_null(False).to_numpy(zero_copy_only=False)
    int_all = poses["interpolated"].fill_null(False).to_numpy(zero_copy_only=False)
    by_frame = dict(zip(poses["frame"].to_pylist(), zip(loc_all, int_all)))
    for i, f in enumerate(frames_sorted):
        loc, ip = by_frame[int(f)]
        if loc:
            color = (150, 165, 190) if ip else (60, 72, 92)
            canvas[y0:y1, cell_x0[i]:cell_x1[i]] = _bgr(color)
    tw = _text_size("localized", small)[0]
    _put(canvas, "localized", (tx0 - 8 - tw, y1 - 3), small, INK_RGB)
    n_loc = int(loc_all.sum())
    _put(canvas, f"{n_loc}/{len(loc_all)} fr.", (tx1 + 8, y1 - 3), small, (80, 80, 80))
    # time axis
    ya = y1 + 6
    cv2.line(canvas, (tx0, ya), (tx1 - 1, ya), _bgr((110, 110, 110)), 1)
    step = _nice_step(t1 - t0)
    tick = math.ceil(t0 / step) * step
    while tick <= t1 + 1e-9:
        x = round(float(xt(tick)))
        cv2.line(canvas, (x, ya), (x, ya + 5), _bgr((110, 110, 110)), 1)
        lab = f"{tick:g}"
        tw = _text_size(lab, 0.4)[0]
        _put(canvas, lab, (x - tw / 2, ya + 19), 0.4, (80, 80, 80))
        tick += step
    _put(canvas, "t (s)", (tx1 + 8, ya + 19), 0.4, (80, 80, 80))
    return {"x0": tx0, "x1": tx1, "t0": t0, "t1": t1, "rows": rows_geo, "localized_row": (y0, y1)}


def video_report_main(poses_parquet: str | os.PathLike, visitation_parquet: str | os.PathLike,
                      visibility_parquet: str | os.PathLike, ply_path: str | os.PathLike,
                      labels_parquet: str | os.PathLike, calyces_parquet: str | os.PathLike,
                      out_png: str | os.PathLike, *, video_id: str, operator: str = "",
                      view_px: int = 460) -> Path:
    """Read one video's tables and its phantom's mesh, and write ``reports/{video}.png``.

    Parameters
    ----------
    poses_parquet, visitation_parquet, visibility_parquet : path-like
        ``poses/``, ``visitation/``, ``visibility/{video}.parquet``.
    ply_path, labels_parquet, calyces_parquet : path-like
        The phantom's ``ct_mesh.ply``, ``vertex_labels.parquet``, ``calyces.parquet``.
    out_png : path-like
        Destination, written atomically.
    video_id : str
    operator : str
        Shown in the title when given.
    view_px : int
        Size of each rendered view, px (config ``report.view_px``).

    Returns
    -------
    pathlib.Path
        ``out_png``.
    """
    poses = read_poses(poses_parquet)
    visitation = read_parquet(Path(visitation_parquet), "visitation table")
    visibility = read_parquet(Path(visibility_parquet), "visibility table")
    index = MeshIndex(ply_path, labels_parquet, calyces_parquet)
    states = calyx_states(visitation)
    k = sum(1 for s in states.values() if s == "visited")
    n = len(states)
    conf = _conf(visitation)
    title = f"{video_id}" + (f"  |  operator {operator}" if operator else "") + \
        f"  |  {k} of {n} calyces visited"
    loc = poses["localized"].fill_null(False).to_numpy(zero_copy_only=False)
    interp = poses["interpolated"].fill_null(False).to_numpy(zero_copy_only=False) & loc
    rule = f"score > {float(conf['vs_thd']):g}"
    if conf.get("mode") == "dwell":
        rule += f" and in view >= {float(conf['min_dwell_s']):g} s"
    elif conf.get("mode") == "inside":
        rule += f" and scope inside >= {float(conf['min_inside_s']):g} s"
    elif conf.get("mode") == "near":
        rule += f" and seen close up >= {float(conf['min_near_score']):g}"
    subtitle = (f"visited: {rule}   |   {int(loc.sum())} of {len(loc)} frames localized "
                f"({int(interp.sum())} interpolated)")
    image = video_report(index, poses, visitation, visibility, title=title, subtitle=subtitle,
                         view_px=view_px)
    out = atomic_write_image(out_png, image)
    logger.info("wrote %s: %s, %d of %d calyces visited (%s)", out, video_id, k, n,
                ", ".join(f"{nm}={states[int(c)]}" for c, nm in
                          zip(index.calyx_ids, index.calyx_names)))
    return Path(out)
