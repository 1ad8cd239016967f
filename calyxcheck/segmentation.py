"""Stage 'mesh' (segmentation): the phantom's CT label volume -> labelled triangle mesh in mm.

The CT label volume has 0 for background, one label for the renal pelvis + ureter (default 1)
and one label per annotated calyx. The lumen (every voxel with a label > 0) is turned into a
closed surface: the binary lumen mask is Gaussian-smoothed (removing the voxel staircase),
iso-surfaced at 0.5 by marching cubes and mapped through the volume's voxel-to-world affine;
each vertex then takes the label of the lumen voxel just inside it. The calyx ids downstream
(visibility, visitation, cohort tables) are these labels.

World frame
-----------
Millimetres in the NIfTI / RAS frame, whatever the file's own (:mod:`calyxcheck.ctio`, which
reads the volumes, surfaces and calyx tables).

Files written by :func:`write_ct_mesh`
--------------------------------------
``ct_mesh.ply``
    Binary PLY (trimesh): vertices (float32, mm, world frame above), triangles wound so that
    normals point out of the lumen (the mesh has positive volume). Load it with
    ``trimesh.load(path, process=False)`` (or open3d) so that the vertex order -- which the
    label table indexes -- is kept.
``vertex_labels.parquet``
    One row per vertex: ``vertex`` (int64, index into the PLY's vertices) and ``calyx_id``
    (int32, the raw CT label of the vertex: the pelvis label (default 1) for pelvis/ureter
    vertices, the calyx label otherwise; never 0, since every vertex lies on the lumen).
    Which ids are calyces is what ``calyces.parquet`` lists.
``calyces.parquet``
    One row per calyx: ``calyx_id`` (int32, = CT label), ``name``, ``n_vertices`` (int64),
    ``centroid_x_mm``, ``centroid_y_mm``, ``centroid_z_mm`` (area-weighted centroid of the
    calyx's surface), ``area_mm2`` (surface area of the calyx: each vertex owns a third of the
    area of its triangles).

Both tables carry JSON metadata: ``pelvis_label``, ``n_vertices``, ``n_faces``, ``watertight``,
``ct`` (the volume's file name) and the meshing parameters.

Example
-------
>>> vol = read_label_volume("ct/P01.nii.gz")                                  # doctest: +SKIP
>>> mesh = build_ct_mesh(vol, read_calyx_table("ct/P01_calyces.tsv"))        # doctest: +SKIP
>>> write_ct_mesh(mesh, "ct_mesh.ply", "vertex_labels.parquet", "calyces.parquet")  # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .ctio import (  # re-exported: the readers were part of this module
    SURFACE_SUFFIXES,
    LabelVolume,
    SegmentationError,
    check_space,
    is_surface_mesh,
    read_calyx_table,
    read_label_volume,
    read_surface_mesh,
)
from .io import atomic_path, atomic_write_parquet, merge_conf

__all__ = [
    "SegmentationError",
    "LabelVolume",
    "CTMesh",
    "DEFAULT_CONF",
    "read_label_volume",
    "read_calyx_table",
    "build_ct_mesh",
    "write_ct_mesh",
    "mesh_main",
    "add_arguments",
    "run",
    "cli",
]

logger = logging.getLogger(__name__)

DEFAULT_CONF = {
    "face_budget": 60000,      # decimate (quadric error) to at most this many triangles
    "smooth_sigma_vox": 0.7,   # Gaussian sigma of the lumen mask before marching cubes, voxels
    "pelvis_label": 1,         # CT label of the renal pelvis + ureter (not a calyx); 0 = none
    "surface_voxel_mm": 0.5,   # a surface mesh (STL/PLY/OBJ) is voxelized at this pitch, mm
    "surface_max_hole_mm": 10.0,  # and its holes up to this size across are filled
    "calyx_labels": {},        # overrides of calyxcheck.calyxlabels.DEFAULT_CONF
}
# A vertex is labelled from the voxel this far (in units of the mean voxel size) inside it.
_INWARD_VOX = 0.5


@dataclass
class CTMesh:
    """The lumen wall of a phantom as a labelled triangle mesh.

    Attributes
    ----------
    vertices : (n, 3) float64
        Vertex positions, mm, world (RAS) frame; float32-exact values, as the PLY stores them.
    faces : (m, 3) int64
        Triangles, indices into ``vertices``, wound so that normals point out of the lumen.
    vertex_labels : (n,) int32
        Raw CT label of each vertex (pelvis label or calyx label; never 0).
    calyces : list of dict
        One per calyx, in label order: ``calyx_id`` (int, = CT label), ``name``,
        ``n_vertices``, ``centroid_x_mm``, ``centroid_y_mm``, ``centroid_z_mm`` (area-weighted
        centroid of the calyx's surface, mm), ``area_mm2``.
    watertight : bool
        Every edge is shared by exactly two consistently wound triangles.
    pelvis_label : int
        The label that is not a calyx (0 when the volume has none).
    meta : dict
        Provenance (source file, parameters), written into the tables' metadata.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_labels: np.ndarray
    calyces: list[dict]
    watertight: bool
    pelvis_label: int = 1
    meta: dict = field(default_factory=dict)

    def to_trimesh(self):
        """The mesh as a :class:`trimesh.Trimesh` (vertex order kept)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


# ----------------------------------------------------------------------------- calyx names
def _calyx_names(vol: LabelVolume, calyx_table: dict[int, str] | None, pelvis_label: int,
                 calyx_table_path) -> dict[int, str]:
    """Decide which labels are calyces and what they are called (see :func:`build_ct_mesh`)."""
    present = {int(v) for v in np.unique(vol.labels)} - {0}
    where = f"calyx table {calyx_table_path}" if calyx_table_path else "the calyx table"
    if pelvis_label and pelvis_label not in present:
        logger.warning("%s: the pelvis/ureter label %d does not occur in the volume", vol.name,
                       pelvis_label)
    if calyx_table is None:
        names = {lab: nm for lab, nm in vol.segment_names.items() if lab != pelvis_label}
        if names:
            absent = sorted(set(names) - present)
            if absent:
                raise SegmentationError(
                    f"{vol.name}: segment(s) {', '.join(f'{a} ({names[a]!r})' for a in absent)} "
                    "are declared in the header but have no voxels")
        else:
            logger.info("%s: no calyx table: every label except the pelvis label %d is a calyx "
                        "named label_<n>", vol.name, pelvis_label)
        table = {}
        for lab in sorted(present - {pelvis_label}):
            if names and lab not in names:
                logger.warning("%s: label %d has no segment name; calling it label_%d", vol.name,
                               lab, lab)
            table[lab] = names.get(lab, f"label_{lab}")
    else:
        table = {int(k): str(v) for k, v in calyx_table.items()}
        if pelvis_label in table:
            logger.warning("%s lists label %d (%r), which is the pelvis/ureter label "
                           "(mesh.pelvis_label); it is not treated as a calyx", where,
                           pelvis_label, table[pelvis_label])
            del table[pelvis_label]
        absent = sorted(set(table) - present)
        if absent:
            raise SegmentationError(
                f"{where} lists calyx label(s) {', '.join(f'{a} ({table[a]!r})' for a in absent)} "
                f"that do not occur in the CT label volume {vol.name} (labels present: "
                f"{sorted(present)})")
        for lab in sorted(present - set(table) - {pelvis_label}):
            nm = vol.segment_names.get(lab, f"label_{lab}")
            logger.warning("%s: label %d is not in %s; treating it as calyx %r", vol.name, lab,
                           where, nm)
            table[lab] = nm
        for lab, nm in table.items():
            seg = vol.segment_names.get(lab)
            if seg is not None and seg != nm:
                logger.info("%s: label %d is segment %r in the volume and %r in %s; using the "
                            "table's name", vol.name, lab, seg, nm, where)
        table = dict(sorted(table.items()))
    if not table:
        raise SegmentationError(
            f"{vol.name}: no calyx labels: the volume holds only label(s) {sorted(present)} "
            f"(background 0 and the pelvis/ureter label {pelvis_label}); every calyx needs its "
            "own label")
    return table


# ----------------------------------------------------------------------------- meshing
def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed triangle mesh, mm^3; negative when it is wound inwards."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _vertex_normals_and_areas(vertices: np.ndarray, faces: np.ndarray):
    """Area-weighted unit vertex normals (n, 3) and per-vertex area (n,) mm^2 (a third of
    each adjacent triangle)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)                      # length = 2 * triangle area
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], cross)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    face_area = 0.5 * np.linalg.norm(cross, axis=1)
    areas = np.zeros(len(vertices))
    for i in range(3):
        np.add.at(areas, faces[:, i], face_area / 3.0)
    return normals, areas


def _is_watertight(faces: np.ndarray) -> bool:
    """Every undirected edge is used by exactly two triangles, once in each direction."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    directed, counts = np.unique(edges, axis=0, return_counts=True)
    if (counts != 1).any():
        return False                   # an edge used twice in the same direction (or more)
    undirected = np.sort(directed, axis=1)
    _, counts = np.unique(undirected, axis=0, return_counts=True)
    return bool((counts == 2).all())


def _component_sizes(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Number of triangles in each connected component, largest first."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])),
                       shape=(n_vertices, n_vertices))
    _, comp = connected_components(graph, directed=False)
    return np.sort(np.bincount(comp[faces[:, 0]]))[::-1]


def _decimate(vertices: np.ndarray, faces: np.ndarray, face_budget: int):
    """Quadric-error decimation (open3d) to at most ``face_budget`` triangles, then clean-up."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                     o3d.utility.Vector3iVector(faces.astype(np.int32)))
    mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=int(face_budget))
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_duplicated_vertices()
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)


def build_ct_mesh(vol: LabelVolume, calyx_table: dict[int, str] | None = None,
                  pelvis_label: int = 1, face_budget: int = 60000,
                  smooth_sigma_vox: float = 0.7, *,
                  calyx_table_path: str | os.PathLike | None = None) -> CTMesh:
    """Mesh the lumen of a CT label volume and label every vertex.

    Parameters
    ----------
    vol : LabelVolume
        From :func:`read_label_volume`.
    calyx_table : dict of int -> str, optional
        Calyx label -> name (from :func:`read_calyx_table`). Without one, the segment names of
        a ``.seg.nrrd`` are used; failing those, every label but ``pelvis_label`` is a calyx
        named ``label_<n>``. A label in the volume but not in the table is a calyx too, named
        ``label_<n>`` (or its segment name), with a warning; a table entry equal to
        ``pelvis_label`` is dropped with a warning.
    pelvis_label : int
        Label of the renal pelvis + ureter, part of the lumen but not a calyx; 0 if the
        volume has none.
    face_budget : int
        Most triangles kept; larger meshes are decimated (open3d quadric decimation).
    smooth_sigma_vox : float
        Gaussian sigma applied to the binary lumen mask before marching cubes, in voxels of
        the volume's mean voxel size (cube root of the voxel volume). The blur is isotropic in
        mm, so on anisotropic voxels it is wider, in index units, along the finer axes. 0
        disables it (a staircase surface).
    calyx_table_path : path-like, optional
        Where ``calyx_table`` came from; named in error messages.

    Returns
    -------
    CTMesh
        Vertices (n, 3) mm in the volume's world frame, faces (m, 3) with outward normals,
        per-vertex labels, per-calyx summary, watertightness.

    Raises
    ------
    SegmentationError
        Empty lumen; no calyx label; a table label absent from the volume (labels and both
        files named); a calyx that ends up with no mesh vertex.
    """
    from scipy import ndimage
    from skimage.measure import marching_cubes

    if face_budget < 4:
        raise ValueError(f"face_budget must be >= 4, got {face_budget!r}")
    if not (smooth_sigma_vox >= 0 and math.isfinite(smooth_sigma_vox)):
        raise ValueError(f"smooth_sigma_vox must be >= 0, got {smooth_sigma_vox!r}")
    pelvis_label = int(pelvis_label)
    labels, affine = vol.labels, np.asarray(vol.affine, dtype=np.float64)
    mask = labels > 0
    if not mask.any():
        raise SegmentationError(f"{vol.name}: the label volume is empty (no voxel > 0)")
    names = _calyx_names(vol, calyx_table, pelvis_label, calyx_table_path)

    spacing = vol.spacing_mm
    mean_voxel_mm = float(np.prod(spacing) ** (1.0 / 3.0))
    sigma_idx = smooth_sigma_vox * mean_voxel_mm / spacing       # (3,), index units per axis
    # Work on the lumen's bounding box padded with background: zeros all round close the
    # surface even where the lumen reaches the edge of the scan (a cut ureter gets a cap).
    pad = int(np.ceil(4.0 * sigma_idx.max())) + 2
    nz = np.nonzero(mask)
    lo = np.array([a.min() for a in nz])
    hi = np.array([a.max() for a in nz]) + 1
    if (lo == 0).any() or (hi == np.array(mask.shape)).any():
        logger.warning("%s: the lumen reaches the edge of the volume; the mesh is closed with a "
                       "cap just outside it", vol.name)
    sub = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    field_ = np.pad(sub.astype(np.float32), pad)
    if smooth_sigma_vox > 0:
        field_ = ndimage.gaussian_filter(field_, sigma_idx, mode="constant", cval=0.0)
    if field_.max() <= 0.5:
        raise SegmentationError(f"{vol.name}: the lumen is too thin to survive smoothing with "
                                f"sigma {smooth_sigma_vox} voxels; lower mesh.smooth_sigma_vox")
    verts_idx, faces, _, _ = marching_cubes(field_, 0.5, allow_degenerate=False)
    verts_idx = verts_idx.astype(np.float64) - pad + lo           # index space of the volume
    vertices = verts_idx @ affine[:3, :3].T + affine[:3, 3]
    faces = faces.astype(np.int64)
    # skimage winds triangles by the right-hand rule towards increasing values (into the lumen,
    # in index space); an affine with negative determinant mirrors the winding once more.
    # Rather than track both, orient by the enclosed volume, which must be positive.
    if _signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
    n_mc = len(faces)
    decimated = n_mc > face_budget
    if decimated:
        vertices, faces = _decimate(vertices, faces, face_budget)
        if _signed_volume(vertices, faces) < 0:
            faces = faces[:, ::-1].copy()
    # The PLY stores float32 coordinates (trimesh's writer); keep exactly what is written, so
    # that the mesh in memory and the mesh read back agree to the bit (float32 is ~1e-5 mm
    # at 100 mm from the origin).
    vertices = vertices.astype(np.float32).astype(np.float64)
    watertight = _is_watertight(faces)
    components = _component_sizes(faces, len(vertices))
    volume_mm3 = _signed_volume(vertices, faces)
    logger.info("%s: marching cubes (sigma %.2f voxels = %.3f mm) -> %d triangles%s; %d vertices, "
                "%d triangles, volume %.1f mm^3, %swatertight", vol.name, smooth_sigma_vox,
                smooth_sigma_vox * mean_voxel_mm, n_mc,
                f", decimated to {len(faces)}" if decimated else "", len(vertices), len(faces),
                volume_mm3, "" if watertight else "NOT ")
    if len(components) > 1:
        logger.warning("%s: the mesh has %d disconnected parts (triangles: %s); the lumen "
                       "should be one", vol.name, len(components),
                       ", ".join(map(str, components[:8])))
    if not watertight:
        logger.warning("%s: the mesh is not watertight%s", vol.name,
                       " after decimation; raise mesh.face_budget" if decimated else "")

    # Per-vertex label: the nearest lumen voxel to a point half a voxel inside the wall.
    normals, vertex_area = _vertex_normals_and_areas(vertices, faces)
    inward = vertices - _INWARD_VOX * mean_voxel_mm * normals
    inv = np.linalg.inv(affine)
    idx = np.rint(inward @ inv[:3, :3].T + inv[:3, 3]).astype(np.int64)
    box_lo = np.maximum(lo - 1, 0)
    box_hi = np.minimum(hi + 1, mask.shape)
    box = labels[box_lo[0]:box_hi[0], box_lo[1]:box_hi[1], box_lo[2]:box_hi[2]]
    rel = np.clip(idx - box_lo, 0, np.array(box.shape) - 1)
    nearest = ndimage.distance_transform_edt(box == 0, sampling=spacing, return_distances=False,
                                             return_indices=True)
    near = nearest[:, rel[:, 0], rel[:, 1], rel[:, 2]]
    vertex_labels = box[near[0], near[1], near[2]].astype(np.int32)

    calyces = []
    for lab, nm in names.items():
        on = vertex_labels == lab
        n_on = int(on.sum())
        if n_on == 0:
            raise SegmentationError(f"{vol.name}: calyx label {lab} ({nm!r}) has "
                                    f"{int((labels == lab).sum())} voxel(s) but no vertex on the "
                                    "mesh surface (too small, or enclosed by other labels)")
        w = vertex_area[on]
        c = (vertices[on] * w[:, None]).sum(axis=0) / max(float(w.sum()), 1e-300)
        calyces.append({"calyx_id": int(lab), "name": nm, "n_vertices": n_on,
                        "centroid_x_mm": float(c[0]), "centroid_y_mm": float(c[1]),
                        "centroid_z_mm": float(c[2]), "area_mm2": float(w.sum())})
    logger.info("%s: %d calyces: %s", vol.name, len(calyces),
                ", ".join(f"{c['calyx_id']}={c['name']} ({c['n_vertices']} v, "
                          f"{c['area_mm2']:.0f} mm^2)" for c in calyces))
    meta = {"ct": vol.path.name if vol.path is not None else None,
            "face_budget": int(face_budget), "smooth_sigma_vox": float(smooth_sigma_vox),
            "volume_mm3": volume_mm3}
    return CTMesh(vertices, faces, vertex_labels, calyces, watertight, pelvis_label, meta)


# ----------------------------------------------------------------------------- writing
def write_ct_mesh(mesh: CTMesh, ply_path: str | os.PathLike,
                  labels_parquet_path: str | os.PathLike,
                  calyces_path: str | os.PathLike) -> tuple[Path, Path, Path]:
    """Write the mesh (binary PLY), the per-vertex labels and the calyx table, each atomically.

    See the module docstring for the three files' contents.

    Returns
    -------
    tuple of pathlib.Path
        ``(ply_path, labels_parquet_path, calyces_path)``.
    """
    import pyarrow as pa
    import trimesh

    ply_path, labels_parquet_path, calyces_path = (Path(p) for p in
                                                   (ply_path, labels_parquet_path, calyces_path))
    meta = {**mesh.meta, "pelvis_label": int(mesh.pelvis_label),
            "n_vertices": int(len(mesh.vertices)), "n_faces": int(len(mesh.faces)),
            "watertight": bool(mesh.watertight)}
    meta_bytes = {k.encode(): json.dumps(v).encode() for k, v in meta.items()}

    # Everything is built before anything is written, so that a bad mesh leaves no file at all.
    tm = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                         process=False)
    ply_bytes = trimesh.exchange.ply.export_ply(tm, encoding="binary")
    n = len(mesh.vertices)
    vertex_labels = np.asarray(mesh.vertex_labels, np.int32)
    if vertex_labels.shape != (n,):
        raise ValueError(f"vertex_labels has shape {vertex_labels.shape}, expected ({n},)")
    labels = pa.table({"vertex": pa.array(np.arange(n, dtype=np.int64)),
                       "calyx_id": pa.array(vertex_labels)}).replace_schema_metadata(meta_bytes)
    cols = ["calyx_id", "name", "n_vertices", "centroid_x_mm", "centroid_y_mm", "centroid_z_mm",
            "area_mm2"]
    types = [pa.int32(), pa.string(), pa.int64(), pa.float64(), pa.float64(), pa.float64(),
             pa.float64()]
    schema = pa.schema(list(zip(cols, types)), metadata=meta_bytes)
    calyces = pa.Table.from_arrays([pa.array([c[k] for c in mesh.calyces], t)
                                    for k, t in zip(cols, types)], schema=schema)

    with atomic_path(ply_path) as tmp:
        tmp.write_bytes(ply_bytes)
    atomic_write_parquet(labels, labels_parquet_path)
    atomic_write_parquet(calyces, calyces_path)
    logger.info("wrote %s (%d vertices, %d triangles), %s, %s", ply_path, n, len(mesh.faces),
                labels_parquet_path, calyces_path)
    return ply_path, labels_parquet_path, calyces_path


# ----------------------------------------------------------------------------- entry points
def wants_auto_labels(vol: LabelVolume, calyx_table_path) -> bool:
    """Whether the calyces are to be labelled automatically: the calyx table says ``auto``, or
    there is none and the volume holds a single non-background label."""
    if calyx_table_path is not None and str(calyx_table_path).strip().lower() == "auto":
        return True
    if calyx_table_path:
        return False
    present = np.unique(vol.labels)
    return len(present[present > 0]) == 1


def mesh_main(ct_path: str | os.PathLike, calyx_table_path: str | os.PathLike | None,
              out_ply: str | os.PathLike, out_labels: str | os.PathLike,
              out_calyces: str | os.PathLike, conf: dict | None = None, *,
              space: str | None = None, out_segmentation: str | os.PathLike | None = None,
              out_calyx_tsv: str | os.PathLike | None = None,
              out_qa: str | os.PathLike | None = None) -> CTMesh:
    """Run the stage: read the segmentation (and calyx table), label the calyces automatically
    where it has no per-calyx labels, mesh it, write the outputs.

    Parameters
    ----------
    ct_path : path-like
        CT label volume (see :func:`read_label_volume`) or a closed surface mesh of the
        collecting system (STL, PLY, OBJ; see :func:`read_surface_mesh`).
    calyx_table_path : path-like, ``"auto"`` or None
        Calyx table TSV; ``"auto"`` for automatic labels (:mod:`calyxcheck.calyxlabels`); None
        (or "") to take names from a ``.seg.nrrd``'s segments, or automatic labels when the
        volume holds one label only (a surface mesh always gets automatic labels).
    out_ply, out_labels, out_calyces : path-like
        ``ct_mesh.ply``, ``vertex_labels.parquet``, ``calyces.parquet``.
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF` (the workflow passes config ``mesh``).
    space : ``"LPS"`` | ``"RAS"`` | None
        The frame of a surface mesh's coordinates (None: LPS, 3D Slicer's default). A label
        volume's frame is its header's; a ``space`` given for one is ignored with a warning.
    out_segmentation, out_calyx_tsv, out_qa : path-like, optional
        For review: the labelled volume as a 3D Slicer ``.seg.nrrd`` (one segment per calyx;
        edit it and give it back as ``ct_path``), the calyx table TSV (label, name, centroid,
        volume, n_vertices) and the QA picture (PNG; with the centreline tree when the labels
        are automatic).

    Returns
    -------
    CTMesh
    """
    from . import calyxlabels

    conf = merge_conf(DEFAULT_CONF, conf, "mesh")
    surface = is_surface_mesh(ct_path)
    if surface:
        vol = read_surface_mesh(ct_path, space, float(conf["surface_voxel_mm"]),
                                float(conf["surface_max_hole_mm"]))
        if calyx_table_path and str(calyx_table_path).strip().lower() != "auto":
            raise SegmentationError(f"{ct_path}: a surface mesh carries no labels, so calyx "
                                    f"table {calyx_table_path} cannot name them; give "
                                    "calyx_table 'auto' (or none)")
    else:
        if check_space(space, ct_path) is not None:
            logger.warning("%s: space %s ignored: a label volume's frame is the one its header "
                           "declares", ct_path, space)
        vol = read_label_volume(ct_path)
    labelling = None
    if surface or wants_auto_labels(vol, calyx_table_path):
        labelling = calyxlabels.label_calyces(vol, conf["calyx_labels"])
        vol, table, pelvis = labelling.volume, labelling.names, calyxlabels.PELVIS
        table_path = None
    else:
        table = read_calyx_table(calyx_table_path) if calyx_table_path else None
        pelvis, table_path = int(conf["pelvis_label"]), calyx_table_path or None
    mesh = build_ct_mesh(vol, table, pelvis_label=pelvis, face_budget=int(conf["face_budget"]),
                         smooth_sigma_vox=float(conf["smooth_sigma_vox"]),
                         calyx_table_path=table_path)
    if labelling is not None:
        mesh.meta["calyx_labels"] = "auto"
        mesh.meta["calyx_labelling"] = labelling.meta
    if out_segmentation or out_calyx_tsv or out_qa:
        review = labelling or calyxlabels.from_labels(vol, mesh)
        n_vertices = {c["calyx_id"]: c["n_vertices"] for c in mesh.calyces}
        if out_segmentation:
            calyxlabels.write_seg_nrrd(review, out_segmentation)
        if out_calyx_tsv:
            calyxlabels.write_calyx_tsv(review, out_calyx_tsv, n_vertices)
        if out_qa:
            calyxlabels.qa_picture(review, mesh.vertices, mesh.faces, mesh.vertex_labels, out_qa)
    write_ct_mesh(mesh, out_ply, out_labels, out_calyces)
    return mesh


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``mesh`` subcommand's arguments to ``p`` (for ``calyxcheck mesh``)."""
    p.add_argument("ct", type=Path, help="CT label volume (.nii, .nii.gz, .nrrd, .seg.nrrd) or "
                                         "a closed surface mesh of the collecting system (.stl, "
                                         ".ply, .obj)")
    p.add_argument("--calyces", default=None,
                   help="calyx table TSV (label, name), or 'auto' to label the calyces from the "
                        "lumen's centreline; default: the .seg.nrrd segment names, automatic "
                        "labels for a volume with one label or a surface mesh, else label_<n>")
    p.add_argument("--space", default=None, choices=["LPS", "RAS", "lps", "ras"],
                   help="frame of a surface mesh's coordinates (default LPS, as 3D Slicer "
                        "exports STL); a label volume's is its header's")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder: OUT/ct_mesh.ply, OUT/vertex_labels.parquet, "
                        "OUT/calyces.parquet, and for review OUT/calyx_labels.seg.nrrd, "
                        "OUT/calyx_table.tsv, OUT/calyx_labels_qa.png")
    p.add_argument("--face-budget", type=int, default=DEFAULT_CONF["face_budget"])
    p.add_argument("--smooth-sigma-vox", type=float, default=DEFAULT_CONF["smooth_sigma_vox"])
    p.add_argument("--pelvis-label", type=int, default=DEFAULT_CONF["pelvis_label"])
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``calyxcheck mesh`` from parsed :func:`add_arguments` arguments; errors propagate."""
    conf = {"face_budget": args.face_budget, "smooth_sigma_vox": args.smooth_sigma_vox,
            "pelvis_label": args.pelvis_label}
    out = Path(args.out)
    mesh = mesh_main(args.ct, args.calyces, out / "ct_mesh.ply", out / "vertex_labels.parquet",
                     out / "calyces.parquet", conf, space=args.space,
                     out_segmentation=out / "calyx_labels.seg.nrrd",
                     out_calyx_tsv=out / "calyx_table.tsv", out_qa=out / "calyx_labels_qa.png")
    print(f"{len(mesh.vertices)} vertices, {len(mesh.faces)} triangles, "
          f"{'' if mesh.watertight else 'not '}watertight, {len(mesh.calyces)} calyces -> {out}")
    return 0


def cli(argv=None) -> int:
    """Command-line entry (``python -m calyxcheck.segmentation CT --calyces TSV --out DIR``)."""
    p = argparse.ArgumentParser(prog="calyxcheck mesh", description=__doc__.split("\n")[0])
    args = add_arguments(p).parse_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run(args)
    except SegmentationError as e:
        logger.error("%s", e)
        return 2


if __name__ == "__main__":
    raise SystemExit(cli())
