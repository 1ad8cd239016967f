"""Shaded views of the CT mesh from a camera pose, and the localization QA pictures.

:func:`render_mesh` casts one ray per pixel inside the field stop (Embree, through the
:class:`~calyxcheck.visibility.MeshIndex`'s scene), shades the first hit with a headlight
(Lambert term of the interpolated vertex normal against the ray, a little ambient, and a gentle
fall-off with distance so that depth reads) and colours it per vertex or per face -- by default
pelvis grey and one colour per calyx (:func:`calyx_colors`). It is the paper's "render the view
from the estimated pose within the CT segmentation": :func:`qa_main` puts such renders next to
the real frames, for N localized frames of a video, so that a person can judge at a glance
whether the localization is right (the same structures in the same places).

Units: millimetres and camera-from-CT poses (:mod:`calyxcheck.camera`). Images are OpenCV's
BGR ``uint8``; colour arguments are RGB (as people write them) and converted.
"""

from __future__ import annotations

# cv2 first: importing it after pycolmap crashed cv2.imwrite of a PNG (see DESIGN.md).
import cv2  # isort: skip

import itertools
import logging
import os
from pathlib import Path

import numpy as np

from .camera import Camera
from .io import atomic_write_image
from .tables import localized_poses, read_parquet, read_poses, require_columns
from .visibility import MeshIndex, load_camera_and_mask

__all__ = [
    "CALYX_PALETTE",
    "PELVIS_RGB",
    "calyx_colors",
    "qa_main",
    "qa_pair",
    "render_mesh",
    "sample_frames",
]

logger = logging.getLogger(__name__)

PELVIS_RGB = (170, 170, 165)
# Distinct, colour-blind-friendly hues (Okabe-Ito without black, then Tableau extras).
CALYX_PALETTE = [(230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178),
                 (213, 94, 0), (204, 121, 167), (148, 103, 189), (140, 86, 75), (188, 189, 34),
                 (23, 190, 207), (227, 119, 194)]


def calyx_colors(index: MeshIndex, colors: dict | None = None,
                 other_rgb=PELVIS_RGB) -> np.ndarray:
    """Per-vertex RGB colours by calyx.

    Parameters
    ----------
    index : MeshIndex
    colors : dict of int -> (3,) RGB, optional
        Calyx id -> colour (e.g. green visited / red missed); default: :data:`CALYX_PALETTE`
        in the order of ``calyces.parquet``.
    other_rgb : (3,) RGB
        Colour of every other vertex (pelvis, ureter, unlisted labels).

    Returns
    -------
    (n_vertices, 3) uint8
    """
    if colors is None:
        colors = {int(c): CALYX_PALETTE[i % len(CALYX_PALETTE)]
                  for i, c in enumerate(index.calyx_ids)}
    rgb = np.empty((index.n_vertices, 3), np.uint8)
    rgb[:] = np.asarray(other_rgb, np.uint8)
    for cid, c in colors.items():
        rgb[index.vertex_labels == int(cid)] = np.asarray(c, np.uint8)
    return rgb


def render_mesh(index: MeshIndex, camera: Camera, R: np.ndarray, t: np.ndarray,
                mask: np.ndarray | None = None, vertex_rgb: np.ndarray | None = None,
                face_rgb: np.ndarray | None = None, ambient: float = 0.15,
                falloff_mm: float = 40.0) -> np.ndarray:
    """Shaded view of the mesh from one pose, black outside the mask and where rays miss.

    Parameters
    ----------
    index : MeshIndex
    camera : Camera
    R : (3, 3) float
        Camera-from-CT rotation.
    t : (3,) float
        Camera-from-CT translation, mm.
    mask : (height, width) bool, optional
        Field-stop mask (default ``camera.field_mask()``).
    vertex_rgb : (n_vertices, 3) uint8, optional
        Per-vertex RGB, interpolated across each triangle. Default :func:`calyx_colors`.
    face_rgb : (n_faces, 3) uint8, optional
        Per-face RGB (flat); takes precedence over ``vertex_rgb``.
    ambient : float
        Share of the brightness that does not depend on the incidence angle, 0..1.
    falloff_mm : float
        Brightness is divided by ``1 + (depth / falloff_mm)^2``; ``inf`` for none.

    Returns
    -------
    (height, width, 3) uint8
        BGR image.
    """
    mask = camera.check_mask(mask)
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    uv, rays_cam, _ = index.grid_rays(camera, 1, mask)        # every mask pixel, cached
    xx, yy = uv[:, 0].astype(int), uv[:, 1].astype(int)
    face, bary, dist, dirs = index.cast_rays(R, t, rays_cam)
    hit = face >= 0
    out = np.zeros((camera.height, camera.width, 3), np.uint8)
    if not hit.any():
        return out
    f, b, d = face[hit], bary[hit], dirs[hit]
    corners = index.faces[f]                                           # (h, 3)
    n = np.einsum("hk,hkj->hj", b, index.vertex_normals[corners])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    lambert = np.abs(np.einsum("ij,ij->i", n, d))
    shade = (ambient + (1.0 - ambient) * lambert) / (1.0 + (dist[hit] / falloff_mm) ** 2)
    if face_rgb is not None:
        face_rgb = np.asarray(face_rgb)
        if face_rgb.shape != (len(index.faces), 3):
            raise ValueError(f"face_rgb has shape {face_rgb.shape}, expected "
                             f"({len(index.faces)}, 3)")
        albedo = face_rgb[f].astype(np.float64)
    else:
        vertex_rgb = calyx_colors(index) if vertex_rgb is None else np.asarray(vertex_rgb)
        if vertex_rgb.shape != (index.n_vertices, 3):
            raise ValueError(f"vertex_rgb has shape {vertex_rgb.shape}, expected "
                             f"({index.n_vertices}, 3)")
        albedo = np.einsum("hk,hkj->hj", b, vertex_rgb[corners].astype(np.float64))
    rgb = np.clip(albedo * shade[:, None], 0, 255).round().astype(np.uint8)
    out[yy[hit], xx[hit]] = rgb[:, ::-1]                               # RGB -> BGR
    return out


def qa_pair(frame_bgr: np.ndarray, mesh_render: np.ndarray, label: str | None = None,
            gap_px: int = 4) -> np.ndarray:
    """The video frame and the mesh render side by side.

    Parameters
    ----------
    frame_bgr : (h, w, 3) or (h, w) uint8
    mesh_render : (h2, w2, 3) uint8
        Resized to the frame's height when it differs.
    label : str, optional
        Written in the top-left corner (e.g. frame and time).
    gap_px : int
        Width of the black gap between the two.

    Returns
    -------
    (h, w + gap_px + w', 3) uint8
    """
    frame = np.asarray(frame_bgr)
    if frame.ndim == 2:
        frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    render = np.asarray(mesh_render)
    h = frame.shape[0]
    if render.shape[0] != h:
        w = round(render.shape[1] * h / render.shape[0])
        render = cv2.resize(render, (w, h), interpolation=cv2.INTER_AREA)
    out = np.concatenate([frame, np.zeros((h, gap_px, 3), np.uint8), render], axis=1)
    out = np.ascontiguousarray(out, np.uint8)
    if label:
        scale = max(0.35, h / 640)
        for color, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
            cv2.putText(out, label, (4, round(4 + 28 * scale)),
                        cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)
    return out


def sample_frames(frames: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` frames spread evenly over ``frames``: one at random from each of ``n`` equal runs.

    Parameters
    ----------
    frames : (k,) int
        Candidate frame indices, in time order.
    n : int
    seed : int

    Returns
    -------
    (min(n, k),) int
        Ascending.
    """
    frames = np.asarray(frames)
    k = len(frames)
    if k == 0 or n <= 0:
        return frames[:0]
    if n >= k:
        return frames.copy()
    rng = np.random.default_rng(seed)
    # n runs of k // n or k // n + 1 frames each, n <= k so none is empty
    edges = np.floor(np.linspace(0, k, n + 1)).astype(int)
    picks = [int(rng.integers(a, b)) for a, b in itertools.pairwise(edges)]
    return frames[picks]


def qa_main(poses_parquet: str | os.PathLike, frames_parquet: str | os.PathLike,
            image_dir: str | os.PathLike, ply_path: str | os.PathLike,
            vertex_labels_path: str | os.PathLike, calyces_path: str | os.PathLike,
            intrinsics_json: str | os.PathLike, out_dir: str | os.PathLike,
            mask_png: str | os.PathLike | None = None, n: int = 8, seed: int = 0) -> list[Path]:
    """Write ``out_dir/{frame:06d}.png``: frame | mesh render, for ``n`` localized frames.

    Parameters
    ----------
    poses_parquet : path-like
        ``poses/{video}.parquet``.
    frames_parquet : path-like
        ``frames/{video}/frames.parquet`` (columns ``frame``, ``t_s``, ``file``, ...).
    image_dir : path-like
        ``frames/{video}/images`` (``file`` is relative to it).
    ply_path, vertex_labels_path, calyces_path : path-like
        The phantom's mesh files.
    intrinsics_json : path-like
    out_dir : path-like
        ``qa/{video}``; earlier ``{frame:06d}.png`` files in it are removed.
    mask_png : path-like, optional
        ``frames/{video}/mask.png`` (default: the camera's field stop).
    n : int
        Number of frames, spread evenly over the localized ones (:func:`sample_frames`).
    seed : int

    Returns
    -------
    list of pathlib.Path
        The images written, in frame order.
    """
    poses = read_poses(poses_parquet)
    frames_parquet, image_dir, out_dir = Path(frames_parquet), Path(image_dir), Path(out_dir)
    frames = read_parquet(frames_parquet, "frame table")
    require_columns(frames, ["frame", "file"], frames_parquet)
    files = dict(zip(frames["frame"].to_pylist(), frames["file"].to_pylist()))
    index = MeshIndex(ply_path, vertex_labels_path, calyces_path)
    camera, mask = load_camera_and_mask(intrinsics_json, mask_png, frames_parquet)
    frame, t_s, R, t, interp = localized_poses(poses)
    missing = [int(f) for f in frame if int(f) not in files]
    if missing:
        raise ValueError(f"{poses_parquet}: localized frame(s) {missing[:5]} are not in "
                         f"{frames_parquet}")
    picks = set(sample_frames(frame, n, seed).tolist())
    out_dir.mkdir(parents=True, exist_ok=True)
    for old in out_dir.glob("[0-9][0-9][0-9][0-9][0-9][0-9]*.png"):
        old.unlink()
    colors = calyx_colors(index)
    written = []
    for i in np.nonzero(np.isin(frame, list(picks)))[0]:
        path = image_dir / str(files[int(frame[i])])
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{path}: cannot read the frame image (listed in {frames_parquet})")
        if img.shape[:2] != mask.shape:
            raise ValueError(f"{path}: image size {img.shape[1]}x{img.shape[0]} differs from the "
                             f"mask's {mask.shape[1]}x{mask.shape[0]}")
        render = render_mesh(index, camera, R[i], t[i], mask, vertex_rgb=colors)
        label = f"frame {int(frame[i])}  {t_s[i]:.2f} s" + ("  (interp.)" if interp[i] else "")
        written.append(atomic_write_image(out_dir / f"{int(frame[i]):06d}.png",
                                          qa_pair(img, render, label)))
    logger.info("wrote %d QA images to %s", len(written), out_dir)
    return written
