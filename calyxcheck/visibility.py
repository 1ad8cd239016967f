"""Stage 'visibility': localized camera poses -> the CT-mesh vertices each frame saw.

For every localized frame of a query video, a grid of viewing rays inside the endoscope's field
stop is cast from the camera pose into the phantom's CT lumen mesh (Embree, through embreex
directly: its hit record carries the triangle, barycentric coordinates and distance). A ray's
first hit on the inside of the wall, no farther than ``max_view_depth_mm`` along the ray (the
light's useful depth), marks wall vertices as seen: the three corners of the hit triangle
(``mark="triangle"``, default) or only its corner nearest the hit (``mark="nearest"``); either
way a vertex counts only if it is itself in front of the camera, within the depth, and projects
inside the field-stop mask. Seen vertices are grouped by the calyx they belong to
(``vertex_labels.parquet``); vertices of the pelvis/ureter and of labels that
``calyces.parquet`` does not list are ignored, as in the paper.

Units: millimetres (CT frame of ``ct_mesh.ply``) and seconds. Poses are camera-from-CT
(``x_cam = R @ x_ct + t``); pixels follow OpenCV (see :mod:`calyxcheck.camera`).

Inputs
------
poses parquet (stage 'localize')
    One row per frame: ``frame`` (int64), ``t_s`` (float64), ``localized`` (bool), ``reason``
    (string, null when localized), ``qw, qx, qy, qz, tx, ty, tz`` (float64, camera-from-CT, mm;
    null/NaN when not localized), ``n_inliers`` (int32), ``interpolated`` (bool).
mesh files (stage 'mesh', :mod:`calyxcheck.segmentation`)
    ``ct_mesh.ply``, ``vertex_labels.parquet``, ``calyces.parquet``.
intrinsics JSON (stage 'calibrate') and the field-stop ``mask.png`` (stage 'frames')
    The camera is rescaled to the mask's size when they differ (same lens, another resolution).

Output ``visibility/{video}.parquet``
------------------------------------
One row per localized frame and calyx with at least one seen vertex (see
:data:`VISIBILITY_SCHEMA`): ``frame`` (int64), ``t_s`` (float64), ``calyx_id`` (int32),
``n_seen`` (int32), ``vertices`` (list<int32>, the calyx's seen vertex ids, ascending),
``interpolated`` (bool), ``camera_inside`` (bool): the scope tip is *inside* this calyx, i.e.
of ``surround_rays`` rays cast from the camera centre in all directions, more first hit this
calyx's wall than any other calyx's, and more than ``min_surround_share`` of them
(:meth:`MeshIndex.enclosing_calyx`); ``near_vertices`` (list<int32>): those of ``vertices``
no farther than ``near_mm`` from the camera centre, the part of the calyx seen at close range
(visitation mode ``near``). A frame whose camera is inside a calyx it saw nothing of
still gets that calyx's row (``n_seen`` 0). A localized frame that saw no calyx and is in none
has no row; the poses table says which frames were localized. Schema metadata (JSON values):
``conf``, ``camera``, ``n_frames``, ``n_localized``, ``n_outside`` (localized poses whose camera centre is outside the
lumen), ``poses`` (file name), ``mesh`` (file name), ``n_mesh_vertices``.

Scores computed from this table depend somewhat on the ray density: on the synthetic phantom a
visited calyx scored 0.96 / 0.94 / 0.91 and a glanced one 0.55 / 0.53 / 0.43 at grid steps of
2 / 4 / 8 px (256 px images), so a threshold calibrated at one setting belongs to it; the
setting is in the metadata.

Example
-------
>>> index = MeshIndex("ct_mesh.ply", "vertex_labels.parquet", "calyces.parquet")  # doctest: +SKIP
>>> seen = seen_vertices(index, camera, R, t, mask)                                 # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from .camera import Camera, camera_center
from .io import atomic_write_parquet, merge_conf
from .tables import (
    POSES_COLUMNS,
    VISIBILITY_SCHEMA,
    check_poses,
    localized_poses,
    read_parquet,
    read_poses,
    require_columns,
)

__all__ = [
    "DEFAULT_CONF",
    "POSES_COLUMNS",
    "VISIBILITY_SCHEMA",
    "MeshIndex",
    "add_arguments",
    "check_poses",
    "grid_pixels",
    "load_camera_and_mask",
    "localized_poses",
    "visibility_main",
    "read_poses",
    "run",
    "seen_vertices",
    "visibility_table",
]

logger = logging.getLogger(__name__)

DEFAULT_CONF = {
    "grid_step_px": 4,          # one ray every this many pixels in x and y, inside the mask
    "max_view_depth_mm": 30.0,  # hits farther along the ray than this are not seen (light reach)
    "mark": "triangle",         # "triangle": the hit triangle's corners; "nearest": its nearest corner
    # camera_inside: rays from the camera centre in all directions (a Fibonacci sphere); the
    # camera is inside the calyx whose wall most of them, and more than this share, hit first
    "surround_rays": 64,
    "min_surround_share": 0.4,
    # near_vertices: seen vertices within this distance of the camera centre, mm. A scope that
    # explores a calyx sees most of its wall from closer than this; one that glances in from
    # the mouth sees the far wall from 10-25 mm (docs/tuning.md)
    "near_mm": 10.0,
}

# Fixed, non-axis-aligned directions of the inside test (a marching-cubes mesh has many faces
# parallel to the axes, where a ray could graze an edge).
_INSIDE_DIRS = np.array([[0.5773, 0.5774, 0.5773], [-0.6312, 0.2931, 0.7181],
                         [0.1838, -0.8660, -0.4650]])
_INSIDE_DIRS = _INSIDE_DIRS / np.linalg.norm(_INSIDE_DIRS, axis=1, keepdims=True)


# ----------------------------------------------------------------------------- the mesh
class MeshIndex:
    """The labelled CT lumen mesh with an Embree scene for ray casting, built once.

    Parameters
    ----------
    ply_path, vertex_labels_path, calyces_path : path-like
        ``ct_mesh.ply``, ``vertex_labels.parquet``, ``calyces.parquet`` of the mesh stage.

    Attributes
    ----------
    vertices : (n, 3) float64
        Vertex positions, mm, CT frame.
    faces : (m, 3) int64
        Triangles; normals point out of the lumen.
    face_normals : (m, 3) float64
        Unit outward normals.
    vertex_normals : (n, 3) float64
        Unit outward normals (area-weighted).
    vertex_labels : (n,) int32
        CT label of each vertex (pelvis or calyx).
    calyx_ids : (k,) int32
        The calyces listed in ``calyces.parquet``, in its order.
    calyx_names : list of str
    calyx_n_vertices : (k,) int64
    """

    def __init__(self, ply_path: str | os.PathLike, vertex_labels_path: str | os.PathLike,
                 calyces_path: str | os.PathLike):
        import trimesh

        self.ply_path = Path(ply_path)
        self.vertex_labels_path = Path(vertex_labels_path)
        self.calyces_path = Path(calyces_path)
        if not self.ply_path.is_file():
            raise FileNotFoundError(f"{self.ply_path}: CT mesh not found")
        try:
            mesh = trimesh.load(self.ply_path, process=False)
        except Exception as e:
            raise ValueError(f"{self.ply_path}: cannot read the CT mesh: {e}") from e
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"{self.ply_path}: not a triangle mesh (no faces)")
        labels = read_parquet(self.vertex_labels_path, "vertex label table")
        require_columns(labels, ["vertex", "calyx_id"], self.vertex_labels_path)
        calyces = read_parquet(self.calyces_path, "calyx table")
        require_columns(calyces, ["calyx_id", "name", "n_vertices"], self.calyces_path)
        vertex = labels["vertex"].to_numpy()
        n = len(mesh.vertices)
        if len(vertex) != n or not np.array_equal(vertex, np.arange(n)):
            raise ValueError(f"{self.vertex_labels_path}: {len(vertex)} rows whose 'vertex' is not "
                             f"0..{n - 1}, but {self.ply_path} has {n} vertices: the files come "
                             "from different meshes (or the PLY was loaded with processing)")
        self._setup(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                    labels["calyx_id"].to_numpy().astype(np.int32),
                    calyces["calyx_id"].to_numpy().astype(np.int32),
                    [str(s) for s in calyces["name"].to_pylist()],
                    calyces["n_vertices"].to_numpy().astype(np.int64))

    @classmethod
    def from_arrays(cls, vertices: np.ndarray, faces: np.ndarray, vertex_labels: np.ndarray,
                    calyx_ids, calyx_names=None, name: str = "mesh") -> MeshIndex:
        """An index of an in-memory mesh (e.g. a :class:`~calyxcheck.segmentation.CTMesh`).

        ``vertices`` (n, 3) mm, ``faces`` (m, 3), ``vertex_labels`` (n,), ``calyx_ids`` (k,);
        ``calyx_names`` defaults to ``label_<id>``; the vertex counts are counted here.
        """
        self = cls.__new__(cls)
        self.ply_path = self.vertex_labels_path = self.calyces_path = Path(name)
        vertex_labels = np.asarray(vertex_labels, np.int32)
        ids = np.asarray(calyx_ids, np.int32)
        names = list(calyx_names) if calyx_names is not None else [f"label_{i}" for i in ids]
        counts = np.array([(vertex_labels == i).sum() for i in ids], np.int64)
        self._setup(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                    vertex_labels, ids, names, counts)
        return self

    def _setup(self, vertices, faces, vertex_labels, calyx_ids, calyx_names, calyx_n_vertices):
        import trimesh
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        if len(vertex_labels) != len(vertices):
            raise ValueError(f"{self.vertex_labels_path}: {len(vertex_labels)} labels for "
                             f"{len(vertices)} vertices")
        self.vertices, self.faces, self.vertex_labels = vertices, faces, vertex_labels
        self.calyx_ids = calyx_ids
        self.calyx_names = calyx_names
        self.calyx_n_vertices = calyx_n_vertices
        if len(np.unique(calyx_ids)) != len(calyx_ids):
            raise ValueError(f"{self.calyces_path}: repeated calyx_id")
        for cid, count in zip(calyx_ids, calyx_n_vertices):
            have = int((vertex_labels == cid).sum())
            if have != count:
                raise ValueError(
                    f"{self.calyces_path}: calyx {cid} has n_vertices {count}, but "
                    f"{self.vertex_labels_path} labels {have} vertices with it: the files come "
                    "from different meshes")
        tm = trimesh.Trimesh(vertices, faces, process=False)
        self.face_normals = np.asarray(tm.face_normals, np.float64)
        self.vertex_normals = np.asarray(tm.vertex_normals, np.float64)
        self._scene = rtcore_scene.EmbreeScene()
        # keep references: embreex does not copy the buffers it is given
        self._v32 = np.ascontiguousarray(vertices, np.float32)
        self._f32 = np.ascontiguousarray(faces, np.int32)
        TriangleMesh(self._scene, self._v32, self._f32)
        self._rays: dict[tuple, tuple[np.ndarray, np.ndarray, float]] = {}

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    # ------------------------------------------------------------------ ray casting
    def intersect(self, origins: np.ndarray, dirs: np.ndarray):
        """First hits of rays.

        Parameters
        ----------
        origins : (k, 3) or (3,) float
            Ray origins, mm, CT frame (one origin is broadcast to every ray).
        dirs : (k, 3) float
            Unit ray directions, CT frame.

        Returns
        -------
        face : (k,) int64
            Hit triangle, -1 where the ray hits nothing.
        bary : (k, 3) float64
            Barycentric coordinates of the hit w.r.t. the triangle's three corners (0 on a miss).
        dist : (k,) float64
            Distance from the origin along the ray, mm; ``inf`` on a miss.
        """
        dirs = np.ascontiguousarray(dirs, np.float32).reshape(-1, 3)
        origins = np.ascontiguousarray(np.broadcast_to(np.asarray(origins, np.float32),
                                                       dirs.shape))
        if len(dirs) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
        res = self._scene.run(origins, dirs, output=1)
        face = res["primID"].astype(np.int64)
        face[res["geomID"] < 0] = -1
        hit = face >= 0
        u = res["u"].astype(np.float64)
        v = res["v"].astype(np.float64)
        bary = np.where(hit[:, None], np.stack([1.0 - u - v, u, v], axis=1), 0.0)
        dist = np.where(hit, res["tfar"].astype(np.float64), np.inf)
        return face, bary, dist

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Which points lie inside the closed lumen.

        A point is inside when a ray from it leaves the lumen through its first hit, i.e. the
        hit triangle's outward normal points along the ray; three fixed directions vote, so one
        ray grazing an edge or slipping through a crack of a damaged mesh does not decide.

        Parameters
        ----------
        points : (n, 3) float
            Positions, mm, CT frame.

        Returns
        -------
        (n,) bool
        """
        points = np.atleast_2d(np.asarray(points, np.float64))
        n = len(points)
        if n == 0:
            return np.zeros(0, bool)
        origins = np.repeat(points, len(_INSIDE_DIRS), axis=0)
        dirs = np.tile(_INSIDE_DIRS, (n, 1))
        face, _, _ = self.intersect(origins, dirs)
        hit = face >= 0
        leaving = np.zeros(len(face), bool)
        leaving[hit] = np.einsum("ij,ij->i", self.face_normals[face[hit]], dirs[hit]) > 0
        return leaving.reshape(n, len(_INSIDE_DIRS)).sum(axis=1) >= 2

    def enclosing_calyx(self, points: np.ndarray, n_rays: int = 64,
                        min_share: float = 0.4) -> np.ndarray:
        """The calyx each point is inside, as a scope tip would be: of ``n_rays`` rays from the
        point in all directions (a Fibonacci sphere, the same for every point), the calyx
        whose wall most of them hit first (the label of the hit triangle's corner nearest the
        hit), if that is more than ``min_share`` of the rays. Not a strict majority: from
        inside a shallow cup with a wide mouth, many rays leave through the mouth.

        Parameters
        ----------
        points : (n, 3) float
            Positions, mm, CT frame (camera centres).

        Returns
        -------
        (n,) int32
            Calyx id (one of ``calyx_ids``), or -1: in the pelvis, a major calyx, the ureter,
            or at a calyx's mouth, where no calyx holds most of the surrounding wall.
        """
        points = np.atleast_2d(np.asarray(points, np.float64))
        n = len(points)
        out = np.full(n, -1, np.int32)
        if n == 0 or len(self.calyx_ids) == 0:
            return out
        k = np.arange(int(n_rays)) + 0.5
        polar, azimuth = np.arccos(1.0 - 2.0 * k / n_rays), np.pi * (1.0 + 5.0 ** 0.5) * k
        dirs = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar),
                         np.cos(polar)], axis=1)
        face, bary, _ = self.intersect(np.repeat(points, len(dirs), axis=0), np.tile(dirs, (n, 1)))
        labels = np.full(len(face), -1, np.int64)
        hit = face >= 0
        labels[hit] = self.vertex_labels[self.faces[face[hit], np.argmax(bary[hit], axis=1)]]
        labels = labels.reshape(n, len(dirs))
        share = np.stack([(labels == cid).mean(axis=1) for cid in self.calyx_ids], axis=1)
        best = np.argmax(share, axis=1)
        ok = share[np.arange(n), best] > min_share
        out[ok] = np.asarray(self.calyx_ids, np.int32)[best[ok]]
        return out

    def grid_rays(self, camera: Camera, grid_step_px: int, mask: np.ndarray):
        """The pixel rays of a grid inside the mask, cached per camera, grid and mask ->
        (uv (k, 2) px, rays_cam (k, 3) unit camera-frame directions, min_cos: the cosine of the
        widest viewing angle inside the mask)."""
        key = (camera, int(grid_step_px), hashlib.blake2b(np.packbits(mask).tobytes(),
                                                          digest_size=16).digest(), mask.shape)
        if key not in self._rays:
            uv = grid_pixels(mask, grid_step_px)
            rays = camera.rays_from_pixels(uv) if len(uv) else np.zeros((0, 3))
            # the widest viewing angle inside the mask, for the vertices' own field-of-view test
            yy, xx = np.nonzero(mask)
            edge = camera.rays_from_pixels(np.stack([xx, yy], axis=1).astype(np.float64))
            min_cos = float(edge[:, 2].min()) if len(edge) else 1.0
            if len(self._rays) > 8:
                self._rays.clear()
            self._rays[key] = (uv, rays, min_cos)
        return self._rays[key]

    def cast(self, camera: Camera, R: np.ndarray, t: np.ndarray, grid_step_px: int = 4,
             mask: np.ndarray | None = None):
        """First hits of a grid of pixel rays inside the field-stop mask.

        Parameters
        ----------
        camera : Camera
        R : (3, 3) float
            Camera-from-CT rotation.
        t : (3,) float
            Camera-from-CT translation, mm.
        grid_step_px : int
            Spacing of the ray grid in pixels (see :func:`grid_pixels` for the ray order).
        mask : (height, width) bool, optional
            Field-stop mask; default ``camera.field_mask()``.

        Returns
        -------
        hit_face : (k,) int64
            Hit triangle per grid ray, -1 where the ray hits nothing.
        hit_point : (k, 3) float64
            First-hit positions, mm, CT frame; NaN on a miss.
        depth_mm : (k,) float64
            Distance along the ray from the camera centre to the hit, mm; ``inf`` on a miss.
        """
        mask = camera.check_mask(mask)
        _, rays_cam, _ = self.grid_rays(camera, grid_step_px, mask)
        face, _, depth, dirs = self.cast_rays(R, t, rays_cam)
        origin = camera_center(np.asarray(R, float), np.asarray(t, float))
        hit_point = origin + dirs * np.where(np.isfinite(depth), depth, np.nan)[:, None]
        return face, hit_point, depth

    def cast_rays(self, R: np.ndarray, t: np.ndarray, rays_cam: np.ndarray):
        """First hits of camera-frame rays from the pose ``R``, ``t`` (camera from CT, mm) ->
        (face (k,) int, -1 on a miss; bary (k, 3); dist (k,) mm, inf on a miss; dirs (k, 3)
        the rays in the CT frame)."""
        R = np.asarray(R, np.float64)
        dirs = rays_cam @ R  # R^T d per row: camera -> CT directions
        face, bary, dist = self.intersect(camera_center(R, np.asarray(t, np.float64)), dirs)
        return face, bary, dist, dirs


def grid_pixels(mask: np.ndarray, grid_step_px: int) -> np.ndarray:
    """Pixel centres of a regular grid that lie inside a mask.

    Parameters
    ----------
    mask : (height, width) bool
    grid_step_px : int
        Grid spacing, px (>= 1); the grid starts at ``grid_step_px // 2`` in x and y.

    Returns
    -------
    (k, 2) float64
        ``(u, v)`` pixel coordinates (OpenCV convention), row by row.
    """
    step = int(grid_step_px)
    if step < 1:
        raise ValueError(f"grid_step_px must be >= 1, got {grid_step_px}")
    h, w = mask.shape
    vv, uu = np.meshgrid(np.arange(step // 2, h, step), np.arange(step // 2, w, step),
                         indexing="ij")
    keep = mask[vv, uu].astype(bool)
    return np.stack([uu[keep], vv[keep]], axis=1).astype(np.float64)


def seen_vertices(index: MeshIndex, camera: Camera, R: np.ndarray, t: np.ndarray,
                  mask: np.ndarray | None = None, grid_step_px: int = 4,
                  max_view_depth_mm: float = 30.0, mark: str = "triangle") -> np.ndarray:
    """The mesh vertices one camera pose sees.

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
    grid_step_px : int
        One ray every ``grid_step_px`` pixels in x and y inside the mask.
    max_view_depth_mm : float
        Hits farther than this along the ray (mm) are not seen.
    mark : {"triangle", "nearest"}
        Mark the hit triangle's three corners, or only the corner nearest the hit.

    Returns
    -------
    (s,) int64
        Seen vertex ids, ascending, unique. A vertex counts only if the ray hit the lumen side
        of the wall, and the vertex itself is in front of the camera, within
        ``max_view_depth_mm`` of the camera centre and projects inside the mask.
    """
    if mark not in ("triangle", "nearest"):
        raise ValueError(f"mark must be 'triangle' or 'nearest', got {mark!r}")
    mask = camera.check_mask(mask)
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    _, rays_cam, min_cos = index.grid_rays(camera, grid_step_px, mask)
    face, bary, dist, dirs = index.cast_rays(R, t, rays_cam)
    ok = (face >= 0) & (dist <= max_view_depth_mm)
    # the lumen side of the wall faces the camera: the outward normal (pointing out of the
    # lumen, away from a camera inside it) points along the ray
    ok[ok] = np.einsum("ij,ij->i", index.face_normals[face[ok]], dirs[ok]) > 0
    if not ok.any():
        return np.zeros(0, np.int64)
    corners = index.faces[face[ok]]                                  # (h, 3)
    if mark == "nearest":
        cand = corners[np.arange(len(corners)), np.argmax(bary[ok], axis=1)]
    else:
        cand = corners.ravel()
    cand = np.unique(cand)
    p_cam = index.vertices[cand] @ R.T + t
    rng = np.linalg.norm(p_cam, axis=1)
    keep = (p_cam[:, 2] > 1e-6) & (rng <= max_view_depth_mm)
    # inside the widest viewing angle of the mask, where the distortion model is monotonic
    keep &= p_cam[:, 2] >= (min_cos - 1e-9) * rng
    uv = np.full((len(cand), 2), np.nan)
    if keep.any():
        uv[keep] = camera.project(p_cam[keep])
    keep &= camera.on_image(uv, mask)
    return cand[keep].astype(np.int64)


# ----------------------------------------------------------------------------- the stage
def visibility_table(index: MeshIndex, camera: Camera, mask: np.ndarray | None,
                     poses: pa.Table, conf: dict | None = None) -> pa.Table:
    """Per localized frame and calyx, the vertices seen (see the module docstring).

    Parameters
    ----------
    index : MeshIndex
    camera : Camera
        Intrinsics at the mask's resolution.
    mask : (height, width) bool or None
        Field-stop mask (None: ``camera.field_mask()``).
    poses : pyarrow.Table
        Poses table of the 'localize' contract (checked here).
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF`.

    Returns
    -------
    pyarrow.Table
        :data:`VISIBILITY_SCHEMA`, rows ordered by frame then calyx_id, with metadata.
    """
    conf = merge_conf(DEFAULT_CONF, conf, "visibility")
    poses = check_poses(poses)
    mask = camera.check_mask(mask)
    frame, t_s, R, t, interp = localized_poses(poses)
    n = len(frame)
    if n == 0:
        logger.warning("none of the %d frames was localized: nothing is seen, and every calyx "
                       "will count as missed", poses.num_rows)
    is_calyx = np.zeros(int(max(index.vertex_labels.max(), index.calyx_ids.max(initial=0))) + 1,
                        bool)
    is_calyx[index.calyx_ids] = True
    centres = camera_center(R, t)                      # (n, 3); (0, 3) when none localized
    n_outside = int((~index.inside(centres)).sum())
    enclosing = index.enclosing_calyx(centres, int(conf["surround_rays"]),
                                      float(conf["min_surround_share"]))
    if n_outside:
        logger.warning("%d of %d localized poses have their camera centre outside the CT lumen "
                       "(localization should have rejected them)", n_outside, n)
    cols: dict[str, list] = {k: [] for k in VISIBILITY_SCHEMA.names}
    step = max(1, n // 10)
    near_mm = float(conf["near_mm"])
    for i in range(n):
        seen = seen_vertices(index, camera, R[i], t[i], mask, int(conf["grid_step_px"]),
                             float(conf["max_view_depth_mm"]), conf["mark"])
        lab = index.vertex_labels[seen]
        keep = is_calyx[lab]
        seen, lab = seen[keep], lab[keep]
        near = np.linalg.norm(index.vertices[seen] - centres[i], axis=1) <= near_mm
        parts: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        if len(seen):
            order = np.argsort(lab, kind="stable")           # seen is ascending: stays so
            seen, lab, near = seen[order], lab[order], near[order]
            ids, starts = np.unique(lab, return_index=True)
            parts = {int(cid): (part, part[close]) for cid, part, close in
                     zip(ids, np.split(seen, starts[1:]), np.split(near, starts[1:]))}
        if enclosing[i] >= 0 and int(enclosing[i]) not in parts:
            parts[int(enclosing[i])] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        for cid in sorted(parts):
            cols["frame"].append(int(frame[i]))
            cols["t_s"].append(float(t_s[i]))
            cols["calyx_id"].append(cid)
            cols["n_seen"].append(len(parts[cid][0]))
            cols["vertices"].append(parts[cid][0].astype(np.int32))
            cols["interpolated"].append(bool(interp[i]))
            cols["camera_inside"].append(cid == int(enclosing[i]))
            cols["near_vertices"].append(parts[cid][1].astype(np.int32))
        if (i + 1) % step == 0 or i + 1 == n:
            logger.info("visibility: %d/%d localized frames (%.0f %%)", i + 1, n,
                        100.0 * (i + 1) / n)
    meta = {"conf": conf, "camera": camera.to_dict(), "n_frames": int(poses.num_rows),
            "n_localized": int(n), "n_outside": n_outside,
            "mesh": index.ply_path.name, "n_mesh_vertices": int(index.n_vertices)}
    arrays = [pa.array(cols["frame"], pa.int64()), pa.array(cols["t_s"], pa.float64()),
              pa.array(cols["calyx_id"], pa.int32()), pa.array(cols["n_seen"], pa.int32()),
              _list_array(cols["vertices"]), pa.array(cols["interpolated"], pa.bool_()),
              pa.array(cols["camera_inside"], pa.bool_()), _list_array(cols["near_vertices"])]
    schema = VISIBILITY_SCHEMA.with_metadata({k: json.dumps(v) for k, v in meta.items()})
    return pa.Table.from_arrays(arrays, schema=schema)


def _list_array(lists: list[np.ndarray]) -> pa.ListArray:
    """A list<int32> column from int32 arrays, one per row."""
    return pa.ListArray.from_arrays(
        pa.array(np.cumsum([0] + [len(v) for v in lists]), pa.int32()),
        pa.array(np.concatenate(lists) if lists else np.zeros(0, np.int32), pa.int32()))


def load_camera_and_mask(intrinsics_json: str | os.PathLike,
                         mask_png: str | os.PathLike | None,
                         frames_table: str | os.PathLike | None = None) -> tuple[Camera, np.ndarray]:
    """The camera at the mask's resolution and the mask (True inside).

    With the video's ``frames_table`` (``frames/{video}/frames.parquet``), the camera is the
    calibration carried over to the working frames (:func:`calyxcheck.camera.working_camera`:
    rescaled to the video, then the frames stage's crop and scale). Without it, a calibration at
    another resolution of the same aspect ratio is rescaled to the mask (:meth:`Camera.scaled`).
    Without a mask, the camera's own field stop is used.
    """
    import cv2

    from .camera import working_camera
    from .frames import frames_metadata

    intrinsics_json = Path(intrinsics_json)
    if not intrinsics_json.is_file():
        raise FileNotFoundError(f"{intrinsics_json}: intrinsics not found")
    try:
        camera = Camera.load(intrinsics_json)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{intrinsics_json}: not a camera / intrinsics JSON: {e!r}") from e
    if mask_png is None:
        if frames_table is not None:
            camera = working_camera(camera, frames_metadata(frames_table), str(intrinsics_json))
        return camera, camera.field_mask()
    mask_png = Path(mask_png)
    img = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"{mask_png}: cannot read the mask image")
    mask = img > 127
    if not mask.any():
        raise ValueError(f"{mask_png}: the mask is empty (no pixel > 127)")
    h, w = mask.shape
    if frames_table is not None:
        camera = working_camera(camera, frames_metadata(frames_table), str(intrinsics_json),
                                size=(w, h))
        if (w, h) != (camera.width, camera.height):
            raise ValueError(f"{mask_png}: mask size {w}x{h} is not the size of the frames in "
                             f"{frames_table} ({camera.width}x{camera.height})")
    if (w, h) != (camera.width, camera.height):
        if abs(w / h - camera.width / camera.height) > 1e-3:
            raise ValueError(f"{mask_png}: mask size {w}x{h} has another aspect ratio than the "
                             f"calibration {camera.width}x{camera.height} in {intrinsics_json}")
        logger.info("rescaling the camera of %s from %dx%d to the mask's %dx%d", intrinsics_json,
                    camera.width, camera.height, w, h)
        camera = camera.scaled(w, h)
    return camera, mask


def visibility_main(poses_parquet: str | os.PathLike, ply_path: str | os.PathLike,
                    vertex_labels_path: str | os.PathLike, calyces_path: str | os.PathLike,
                    intrinsics_json: str | os.PathLike, mask_png: str | os.PathLike | None,
                    out_parquet: str | os.PathLike, conf: dict | None = None,
                    frames_table: str | os.PathLike | None = None) -> pa.Table:
    """Run the stage for one video: read poses, mesh, camera and mask; write the table.

    Parameters
    ----------
    poses_parquet : path-like
        ``poses/{video}.parquet`` (stage 'localize').
    ply_path, vertex_labels_path, calyces_path : path-like
        The phantom's mesh files (stage 'mesh').
    intrinsics_json : path-like
        ``calibration/{scope}/intrinsics.json``.
    mask_png : path-like or None
        ``frames/{video}/mask.png``; None for the camera's own field stop.
    out_parquet : path-like
        ``visibility/{video}.parquet``, written atomically.
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF` (the workflow passes config ``visibility``).
    frames_table : path-like, optional
        ``frames/{video}/frames.parquet``: the working frames' crop and scale, which the camera
        follows (see :func:`load_camera_and_mask`).

    Returns
    -------
    pyarrow.Table
        What was written.
    """
    conf = merge_conf(DEFAULT_CONF, conf, "visibility")
    poses = read_poses(poses_parquet)
    index = MeshIndex(ply_path, vertex_labels_path, calyces_path)
    camera, mask = load_camera_and_mask(intrinsics_json, mask_png, frames_table)
    table = visibility_table(index, camera, mask, poses, conf)
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    meta["poses"] = json.dumps(Path(poses_parquet).name)
    table = table.replace_schema_metadata(meta)
    atomic_write_parquet(table, out_parquet)
    logger.info("wrote %s: %d rows (frame x calyx) from %s localized frames", out_parquet,
                table.num_rows, meta["n_localized"])
    return table


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``calyxcheck visibility``."""
    p.add_argument("poses", type=Path, help="poses parquet of the video (stage localize)")
    p.add_argument("--mesh-dir", type=Path, required=True,
                   help="folder with ct_mesh.ply, vertex_labels.parquet, calyces.parquet")
    p.add_argument("--intrinsics", type=Path, required=True, help="intrinsics.json")
    p.add_argument("--mask", type=Path, default=None, help="mask.png of the video's frames")
    p.add_argument("--out", type=Path, required=True, help="output visibility parquet")
    p.add_argument("--grid-step-px", type=int, default=DEFAULT_CONF["grid_step_px"])
    p.add_argument("--max-view-depth-mm", type=float, default=DEFAULT_CONF["max_view_depth_mm"])
    p.add_argument("--mark", choices=["triangle", "nearest"], default=DEFAULT_CONF["mark"])
    p.add_argument("--surround-rays", type=int, default=DEFAULT_CONF["surround_rays"])
    p.add_argument("--min-surround-share", type=float, default=DEFAULT_CONF["min_surround_share"])
    p.add_argument("--near-mm", type=float, default=DEFAULT_CONF["near_mm"],
                   help="seen vertices within this distance of the camera count as seen close up")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``calyxcheck visibility`` from parsed :func:`add_arguments` arguments."""
    conf = {"grid_step_px": args.grid_step_px, "max_view_depth_mm": args.max_view_depth_mm,
            "mark": args.mark, "surround_rays": args.surround_rays,
            "min_surround_share": args.min_surround_share, "near_mm": args.near_mm}
    d = Path(args.mesh_dir)
    table = visibility_main(args.poses, d / "ct_mesh.ply", d / "vertex_labels.parquet",
                            d / "calyces.parquet", args.intrinsics, args.mask, args.out, conf)
    print(f"{table.num_rows} (frame, calyx) rows -> {args.out}")
    return 0
