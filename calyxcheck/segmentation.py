"""Stage 'mesh' (segmentation): the phantom's CT label volume -> labelled triangle mesh in mm.

The CT label volume has 0 for background, one label for the renal pelvis + ureter (default 1)
and one label per annotated calyx. The lumen (every voxel with a label > 0) is turned into a
closed surface: the binary lumen mask is Gaussian-smoothed (removing the voxel staircase),
iso-surfaced at 0.5 by marching cubes and mapped through the volume's voxel-to-world affine;
each vertex then takes the label of the lumen voxel just inside it. The calyx ids downstream
(visibility, visitation, cohort tables) are these labels.

World frame
-----------
Everything is in millimetres in **one** world frame: the NIfTI / RAS frame (+x towards the
patient's Right, +y Anterior, +z Superior), the frame in which nibabel gives a NIfTI's affine.
NRRD files declare their frame in the ``space`` field: ``right-anterior-superior`` is taken as
is, ``left-posterior-superior`` (3D Slicer's and DICOM's usual frame) gets x and y negated, and
``left-anterior-superior`` gets x negated. So the same scan read from a NIfTI or from a NRRD in
LPS gives the same mesh coordinates. Voxel indices ``(i, j, k)`` address voxel *centres*
(NIfTI's affine and NRRD's ``space origin`` both refer to the centre of voxel ``(0, 0, 0)``).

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
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calyxcheck.io import SheetError, atomic_path, atomic_write_parquet, read_sheet_rows

__all__ = [
    "SegmentationError",
    "LabelVolume",
    "CTMesh",
    "default_conf",
    "read_label_volume",
    "read_calyx_table",
    "build_ct_mesh",
    "write_ct_mesh",
    "main",
    "add_arguments",
    "run",
    "cli",
]

logger = logging.getLogger(__name__)

default_conf = {
    "face_budget": 60000,      # decimate (quadric error) to at most this many triangles
    "smooth_sigma_vox": 0.7,   # Gaussian sigma of the lumen mask before marching cubes, voxels
    "pelvis_label": 1,         # CT label of the renal pelvis + ureter (not a calyx); 0 = none
    "surface_voxel_mm": 0.5,   # a surface mesh (STL/PLY/OBJ) is voxelized at this pitch, mm
    "surface_max_hole_mm": 10.0,  # and its holes up to this size across are filled
    "calyx_labels": {},        # overrides of calyxcheck.calyxlabels.default_conf
}
SURFACE_SUFFIXES = (".stl", ".ply", ".obj")
# the frames a surface mesh's coordinates may be in, and the flips to RAS
_MESH_SPACES = {"RAS": (1.0, 1.0, 1.0), "LPS": (-1.0, -1.0, 1.0)}

# World frame = RAS. Sign flips that take each supported NRRD 'space' to RAS.
_NRRD_SPACES = {
    "right-anterior-superior": (1.0, 1.0, 1.0),
    "ras": (1.0, 1.0, 1.0),
    "left-anterior-superior": (-1.0, 1.0, 1.0),
    "las": (-1.0, 1.0, 1.0),
    "left-posterior-superior": (-1.0, -1.0, 1.0),
    "lps": (-1.0, -1.0, 1.0),
}
# Length units of NRRD 'space units' / NIfTI xyz units, in millimetres.
_UNITS_MM = {"mm": 1.0, "millimeter": 1.0, "millimeters": 1.0, "m": 1000.0, "meter": 1000.0,
             "cm": 10.0, "um": 1.0e-3, "micron": 1.0e-3, "\u00b5m": 1.0e-3, "unknown": 1.0, "": 1.0}
_SEGMENT_KEY = re.compile(r"^Segment(\d+)_(\w+)$")
# A vertex is labelled from the voxel this far (in units of the mean voxel size) inside it.
_INWARD_VOX = 0.5


class SegmentationError(ValueError):
    """A CT label volume or calyx table cannot be used; the message names the file and the fault."""


@dataclass
class LabelVolume:
    """A CT label volume and its geometry.

    Attributes
    ----------
    labels : (ni, nj, nk) int32
        Label per voxel: 0 background, > 0 lumen (pelvis/ureter label and calyx labels).
    affine : (4, 4) float64
        Voxel index ``(i, j, k, 1)`` -> world position in mm (RAS frame, see the module
        docstring); index ``(0, 0, 0)`` is the centre of the first voxel.
    segment_names : dict of int -> str
        Label -> segment name, from a 3D Slicer ``.seg.nrrd`` header; empty for other files.
    path : pathlib.Path or None
        The file it was read from (named in error messages).
    """

    labels: np.ndarray
    affine: np.ndarray
    segment_names: dict[int, str] = field(default_factory=dict)
    path: Path | None = None

    @property
    def spacing_mm(self) -> np.ndarray:
        """(3,) float: length in mm of one voxel step along each index axis."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def name(self) -> str:
        return str(self.path) if self.path is not None else "label volume"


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


# ----------------------------------------------------------------------------- reading volumes
def _as_labels(data: np.ndarray, name) -> np.ndarray:
    """Check that ``data`` holds non-negative integer labels; return it as int32."""
    data = np.asarray(data)
    if data.dtype == bool:
        return data.astype(np.int32)
    if np.issubdtype(data.dtype, np.floating):
        if not np.isfinite(data).all():
            raise SegmentationError(f"{name}: the volume holds NaN or infinite values; not a "
                                    "label volume")
        frac = data != np.round(data)
        if frac.any():
            example = float(data[frac].flat[0])
            raise SegmentationError(
                f"{name}: the volume holds non-integer values (e.g. {example:g}) in "
                f"{int(frac.sum())} voxels; expected a label volume (0 = background, one "
                "integer label per structure), not an intensity CT")
    elif not np.issubdtype(data.dtype, np.integer):
        raise SegmentationError(f"{name}: voxel type {data.dtype} is not a label type")
    if data.size and data.min() < 0:
        raise SegmentationError(f"{name}: the volume holds negative labels (min {data.min()})")
    if data.size and data.max() > np.iinfo(np.int32).max:
        raise SegmentationError(f"{name}: labels up to {data.max()} do not fit in int32")
    return data.astype(np.int32)


def _check_affine(affine: np.ndarray, name) -> np.ndarray:
    affine = np.asarray(affine, dtype=np.float64)
    if affine.shape != (4, 4) or not np.isfinite(affine).all():
        raise SegmentationError(f"{name}: the voxel-to-world affine is missing or not finite")
    if abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise SegmentationError(f"{name}: the voxel-to-world affine is singular (a zero voxel "
                                f"size or parallel axes):\n{affine[:3, :3]}")
    return affine


def _read_nifti(path: Path) -> LabelVolume:
    import nibabel as nib

    try:
        img = nib.load(str(path))
        data = np.asanyarray(img.dataobj)
    except Exception as e:  # nibabel raises many types for damaged files (gzip, EOF, header)
        raise SegmentationError(f"{path}: cannot read the NIfTI file: {e}") from e
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise SegmentationError(f"{path}: the NIfTI volume has shape {data.shape}; a 3-D label "
                                "volume is expected")
    affine = np.array(img.affine, dtype=np.float64)
    if int(img.header["sform_code"]) == 0 and int(img.header["qform_code"]) == 0:
        logger.warning("%s: the NIfTI header has neither an sform nor a qform; using nibabel's "
                       "fallback affine (voxel sizes only, origin at the volume's centre)", path)
    unit = (img.header.get_xyzt_units()[0] or "unknown").lower()
    if unit not in _UNITS_MM:
        raise SegmentationError(f"{path}: unsupported NIfTI spatial unit {unit!r}")
    if _UNITS_MM[unit] != 1.0:
        logger.info("%s: spatial unit is %s; converting to mm", path, unit)
        affine[:3, :] *= _UNITS_MM[unit]
    return LabelVolume(_as_labels(data, path), _check_affine(affine, path), {}, path)


def _nrrd_affine(header: dict, path: Path, spatial_axes: slice) -> np.ndarray:
    """(4, 4) voxel -> RAS world affine of a NRRD header; ``spatial_axes`` selects the rows of
    'space directions' that belong to the three spatial axes."""
    space = str(header.get("space", "")).strip().lower()
    if "space directions" in header:
        dirs = np.asarray(header["space directions"], dtype=np.float64)[spatial_axes]
        if dirs.shape != (3, 3) or not np.isfinite(dirs).all():
            raise SegmentationError(f"{path}: 'space directions' does not give three spatial axes "
                                    f"in 3-D space: {header['space directions']!r}")
        origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64)
        if origin.shape != (3,) or not np.isfinite(origin).all():
            raise SegmentationError(f"{path}: 'space origin' is not a finite 3-vector: {origin!r}")
    elif "spacings" in header:
        spacings = np.asarray(header["spacings"], dtype=np.float64)[spatial_axes]
        if spacings.shape != (3,) or not np.isfinite(spacings).all():
            raise SegmentationError(f"{path}: 'spacings' does not give three finite voxel sizes")
        logger.warning("%s: no 'space directions' in the NRRD header; using 'spacings' %s with "
                       "axis-aligned axes and the origin at 0", path, spacings.tolist())
        dirs, origin = np.diag(spacings), np.zeros(3)
    else:
        raise SegmentationError(f"{path}: the NRRD header has neither 'space directions' nor "
                                "'spacings': the voxel size in mm is unknown")
    units = header.get("space units")
    if units is not None:
        units = [str(u).strip().lower() for u in units]
        bad = [u for u in units if u not in _UNITS_MM]
        if bad:
            raise SegmentationError(f"{path}: unsupported 'space units' {units}")
        if len({_UNITS_MM[u] for u in units}) != 1:
            raise SegmentationError(f"{path}: mixed 'space units' {units}")
        scale = _UNITS_MM[units[0]]
        dirs, origin = dirs * scale, origin * scale
    affine = np.eye(4)
    affine[:3, :3] = dirs.T          # row a of 'space directions' is index axis a's step
    affine[:3, 3] = origin
    if space:
        if space not in _NRRD_SPACES:
            raise SegmentationError(
                f"{path}: unsupported NRRD space {header['space']!r}; supported: "
                "right-anterior-superior, left-anterior-superior, left-posterior-superior")
        flip = np.diag([*_NRRD_SPACES[space], 1.0])
    else:
        logger.warning("%s: the NRRD header has no 'space' field; taking its coordinates as "
                       "RAS (the NIfTI frame)", path)
        flip = np.eye(4)
    return _check_affine(flip @ affine, path)


def _segments(header: dict, path: Path) -> dict[int, dict]:
    """Parse ``Segment{N}_*`` keys -> ``{N: {"name", "label", "layer"}}``."""
    fields: dict[int, dict[str, str]] = {}
    for key, value in header.items():
        m = _SEGMENT_KEY.match(str(key))
        if m:
            fields.setdefault(int(m.group(1)), {})[m.group(2)] = str(value).strip()
    segments = {}
    for n in sorted(fields):
        f = fields[n]
        name = f.get("Name") or f.get("ID") or f"Segment_{n}"
        try:
            label = int(f["LabelValue"])
            layer = int(f.get("Layer", "0"))
        except KeyError:
            raise SegmentationError(
                f"{path}: segment {n} ({name!r}) has no Segment{n}_LabelValue key; an old-style "
                "segmentation cannot be merged -- re-save it with a current 3D Slicer") from None
        except ValueError:
            raise SegmentationError(f"{path}: segment {n} ({name!r}) has a non-integer label "
                                    f"value or layer ({f.get('LabelValue')!r}, "
                                    f"{f.get('Layer')!r})") from None
        if label <= 0:
            raise SegmentationError(f"{path}: segment {n} ({name!r}) has label value {label}; "
                                    "label values must be >= 1")
        segments[n] = {"name": name, "label": label, "layer": layer}
    return segments


def _merge_layers(data: np.ndarray, segments: dict[int, dict], path: Path) -> np.ndarray:
    """Merge a (n_layers, ni, nj, nk) segmentation into one (ni, nj, nk) label volume.

    Each segment keeps its own label value, so label values must be unique across segments;
    a voxel set in more than one layer belongs to two segments, which one label cannot say.
    """
    n_layers = data.shape[0]
    by_label: dict[int, int] = {}
    for n, s in segments.items():
        if not 0 <= s["layer"] < n_layers:
            raise SegmentationError(f"{path}: segment {n} ({s['name']!r}) is in layer "
                                    f"{s['layer']}, but the file has {n_layers} layer(s)")
        if s["label"] in by_label:
            other = segments[by_label[s["label"]]]
            raise SegmentationError(
                f"{path}: segments {other['name']!r} (layer {other['layer']}) and {s['name']!r} "
                f"(layer {s['layer']}) both have label value {s['label']}; give every segment "
                "its own label value so that the merged label volume can tell them apart")
        by_label[s["label"]] = n
    owner = {(s["layer"], s["label"]): s["name"] for s in segments.values()}
    for layer in range(n_layers):
        values = np.unique(data[layer])
        stray = [int(v) for v in values if v != 0 and (layer, int(v)) not in owner]
        if stray:
            raise SegmentationError(f"{path}: layer {layer} holds value(s) {stray} that no "
                                    "Segment{N}_LabelValue of that layer declares")
    occupied = (data != 0).sum(axis=0)
    if (occupied > 1).any():
        overlap = occupied > 1
        pairs: dict[tuple[str, str], int] = {}
        for a in range(n_layers):
            for b in range(a + 1, n_layers):
                both = overlap & (data[a] != 0) & (data[b] != 0)
                if not both.any():
                    continue
                va, vb = data[a][both], data[b][both]
                for (x, y), count in zip(*np.unique(np.stack([va, vb], axis=1), axis=0,
                                                    return_counts=True)):
                    pairs[(owner[(a, int(x))], owner[(b, int(y))])] = int(count)
        listing = "; ".join(f"{a!r} and {b!r} share {c} voxel(s)" for (a, b), c in
                            sorted(pairs.items(), key=lambda kv: -kv[1]))
        raise SegmentationError(f"{path}: overlapping segments ({int(overlap.sum())} voxel(s) "
                                f"are set in more than one layer): {listing}; every voxel "
                                "must belong to at most one segment")
    merged = data.max(axis=0) if n_layers > 1 else data[0].copy()
    return merged


def _read_nrrd(path: Path) -> LabelVolume:
    import nrrd

    try:
        data, header = nrrd.read(str(path))  # index_order='F': data[i, j, k] as the header counts
    except Exception as e:  # pynrrd raises NRRDError, ValueError, zlib/gzip errors, EOFError
        raise SegmentationError(f"{path}: cannot read the NRRD file: {e}") from e
    segments = _segments(header, path)
    dirs = header.get("space directions")
    leading_list = (data.ndim == 4 and dirs is not None
                    and not np.isfinite(np.asarray(dirs, dtype=np.float64)[0]).any())
    if data.ndim == 4:
        if not leading_list:
            raise SegmentationError(f"{path}: 4-D NRRD ({data.shape}) whose first axis is not a "
                                    "layer axis ('space directions' must start with 'none')")
        spatial = slice(1, 4)
    elif data.ndim == 3:
        spatial = slice(0, 3)
    else:
        raise SegmentationError(f"{path}: the NRRD volume has shape {data.shape}; a 3-D label "
                                "volume (or a 4-D segmentation with a leading layer axis) is "
                                "expected")
    affine = _nrrd_affine(header, path, spatial)
    data = _as_labels(data, path)
    names: dict[int, str] = {}
    if segments:
        layered = data if data.ndim == 4 else data[None]
        data = _merge_layers(layered, segments, path)
        names = {s["label"]: s["name"] for s in segments.values()}
        logger.info("%s: %d segment(s) in %d layer(s): %s", path, len(segments), layered.shape[0],
                    ", ".join(f"{lab}={nm}" for lab, nm in sorted(names.items())))
    elif data.ndim == 4:
        if data.shape[0] != 1:
            raise SegmentationError(f"{path}: {data.shape[0]} layers but no Segment{{N}}_* keys "
                                    "in the header to say what they hold")
        data = data[0]
    return LabelVolume(data, affine, names, path)


def read_label_volume(path: str | os.PathLike) -> LabelVolume:
    """Read a CT label volume (NIfTI, NRRD or 3D Slicer segmentation).

    Parameters
    ----------
    path : path-like
        ``.nii`` / ``.nii.gz`` (nibabel; the affine as nibabel gives it, i.e. the sform, else
        the qform), ``.nrrd`` / ``.nhdr`` (pynrrd; ``space directions`` + ``space origin``,
        converted from the file's ``space`` to RAS) or ``.seg.nrrd`` (a 3D Slicer
        segmentation: ``Segment{N}_Name``, ``Segment{N}_LabelValue``, ``Segment{N}_Layer``;
        several layers are a 4-D array with a leading layer axis and are merged, each segment
        keeping its label value).

    Returns
    -------
    LabelVolume
        ``labels`` (ni, nj, nk) int32, ``affine`` (4, 4) voxel -> RAS mm, ``segment_names``.

    Raises
    ------
    SegmentationError
        Missing, unreadable or damaged file; not a 3-D integer label volume; singular geometry;
        a segmentation whose segments overlap (both segments named) or share a label value.
    """
    path = Path(path)
    if not path.exists():
        raise SegmentationError(f"{path}: CT label volume not found")
    if not path.is_file():
        raise SegmentationError(f"{path}: not a file")
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        vol = _read_nifti(path)
    elif name.endswith((".nrrd", ".nhdr")):
        vol = _read_nrrd(path)
    else:
        raise SegmentationError(f"{path}: unknown CT volume format (expected .nii, .nii.gz, "
                                ".nrrd or .seg.nrrd)")
    logger.info("%s: %s voxels of %s mm, labels %s", path, "x".join(map(str, vol.labels.shape)),
                "x".join(f"{s:.3g}" for s in vol.spacing_mm),
                np.unique(vol.labels).tolist())
    return vol


def is_surface_mesh(path: str | os.PathLike) -> bool:
    """True for the surface-mesh formats the stage takes (STL, PLY, OBJ)."""
    return Path(path).name.lower().endswith(SURFACE_SUFFIXES)


def check_space(space: str | None, path) -> str | None:
    """``space`` upper-cased (``LPS`` | ``RAS``), None when empty; an unknown one is an error."""
    if space is None or str(space).strip() == "":
        return None
    s = str(space).strip().upper()
    if s not in _MESH_SPACES:
        raise SegmentationError(f"{path}: unknown space {space!r}: a surface mesh's coordinates "
                                f"are {' or '.join(_MESH_SPACES)} (3D Slicer exports STL in LPS "
                                "by default)")
    return s


def _fill_holes(mesh, max_hole_mm: float):
    """``mesh`` with its holes up to ``max_hole_mm`` across filled (open3d's hole filling,
    VTK's filter; trimesh's own filled a box's missing face with the wrong diagonal), windings
    made consistent and normals outward (trimesh)."""
    import open3d as o3d
    import trimesh

    t = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(np.asarray(mesh.vertices, np.float64)),
                                    o3d.core.Tensor(np.asarray(mesh.faces, np.int32)))
    filled = t.fill_holes(hole_size=float(max_hole_mm) / 2)     # VTK: the hole's radius
    out = trimesh.Trimesh(filled.vertex.positions.numpy(), filled.triangle.indices.numpy(),
                          process=True)
    trimesh.repair.fix_winding(out)
    return out


def read_surface_mesh(path: str | os.PathLike, space: str | None = None,
                      voxel_mm: float = 0.5, max_hole_mm: float = 10.0) -> LabelVolume:
    """Read a closed surface of the collecting system and voxelize it into a one-label volume.

    Parameters
    ----------
    path : path-like
        STL, PLY or OBJ, coordinates in mm.
    space : ``"LPS"`` | ``"RAS"`` | None
        The frame of the file's coordinates; None: LPS, as 3D Slicer exports by default. LPS
        coordinates get x and y negated, so the volume is in the RAS frame of label volumes.
    voxel_mm : float
        Grid pitch, mm (isotropic).
    max_hole_mm : float
        Holes up to this size across (mm) are filled (a cut ureter, a segmentation's pinhole);
        a larger opening is an error.

    Returns
    -------
    LabelVolume
        ``labels`` (ni, nj, nk) int32, 1 inside the surface; ``affine`` voxel -> RAS mm.

    Raises
    ------
    SegmentationError
        Unreadable file, no triangles, an unknown ``space``, or a surface that is still open
        after the repairs (holes up to ``max_hole_mm`` filled, windings made consistent).
    """
    import trimesh

    path = Path(path)
    space = check_space(space, path) or "LPS"
    if not path.is_file():
        raise SegmentationError(f"{path}: surface mesh not found")
    if not voxel_mm > 0:
        raise ValueError(f"surface_voxel_mm must be > 0, got {voxel_mm!r}")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as e:  # trimesh raises many types for damaged files
        raise SegmentationError(f"{path}: cannot read the surface mesh: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SegmentationError(f"{path}: no triangles in the file")
    mesh.vertices = np.asarray(mesh.vertices, np.float64) * np.array(_MESH_SPACES[space])
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        sizes = [abs(float(p.volume)) if p.is_watertight else float(np.prod(p.extents))
                 for p in parts]
        order = np.argsort(sizes)[::-1]
        logger.warning("%s: %d disconnected bodies; keeping the largest (%.2f mL) and dropping "
                       "%s", path, len(parts), sizes[order[0]] / 1000,
                       ", ".join(f"{sizes[i] / 1000:.3f} mL" for i in order[1:9]))
        mesh = parts[int(order[0])]
    if not mesh.is_watertight:
        n_open = int(len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)))
        mesh = _fill_holes(mesh, max_hole_mm)
        if not (mesh.is_watertight and mesh.is_winding_consistent):
            raise SegmentationError(
                f"{path}: the surface is not closed ({n_open} open or non-manifold edges, still "
                f"open after filling holes up to {max_hole_mm:g} mm across): the lumen needs a "
                "closed surface; close it (e.g. in 3D Slicer's Segment Editor, or give the "
                "segmentation itself as .seg.nrrd)")
        logger.warning("%s: the surface had %d open edges; its holes (up to %g mm) were filled",
                       path, n_open, max_hole_mm)
    trimesh.repair.fix_normals(mesh)
    from .visibility import MeshIndex

    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    lo = v.min(axis=0) - 2 * voxel_mm
    shape = np.ceil((v.max(axis=0) + 2 * voxel_mm - lo) / voxel_mm).astype(int) + 1
    index = MeshIndex.from_arrays(v, f, np.zeros(len(v), np.int32), [], name=str(path))
    ii = [lo[a] + voxel_mm * np.arange(shape[a]) for a in range(3)]
    inside = np.zeros(tuple(shape), bool)
    for k in range(shape[2]):         # one slice at a time: memory stays O(ni * nj)
        gx, gy = np.meshgrid(ii[0], ii[1], indexing="ij")
        pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, ii[2][k])], axis=1)
        inside[:, :, k] = index.inside(pts).reshape(gx.shape)
    affine = np.diag([voxel_mm, voxel_mm, voxel_mm, 1.0])
    affine[:3, 3] = lo
    logger.info("%s: %d triangles in %s, %.2f mL, voxelized at %.2f mm into %s voxels", path,
                len(f), space, abs(float(mesh.volume)) / 1000, voxel_mm, "x".join(map(str, shape)))
    if not inside.any():
        raise SegmentationError(f"{path}: no voxel lies inside the surface (is it a thin sheet?)")
    return LabelVolume(inside.astype(np.int32), affine, {}, path)


# ----------------------------------------------------------------------------- calyx table
def read_calyx_table(path: str | os.PathLike) -> dict[int, str]:
    """Read a phantom's calyx table: a TSV with columns ``label`` and ``name`` (others ignored).

    Returns
    -------
    dict of int -> str
        CT label -> calyx name, in file order.

    Raises
    ------
    SegmentationError
        Missing or empty file, missing column, empty name, a label that is not an integer >= 1,
        or a label listed twice (the line numbers are given).
    """
    path = Path(path)
    try:
        rows = read_sheet_rows(path)
    except SheetError as e:
        raise SegmentationError(str(e).replace("sample sheet", "calyx table")) from None
    if not rows:
        raise SegmentationError(f"{path}: the calyx table lists no calyces")
    missing = [c for c in ("label", "name") if c not in rows[0][1]]
    if missing:
        raise SegmentationError(f"{path}: calyx table without column(s) {', '.join(missing)} "
                                f"(has: {', '.join(rows[0][1])})")
    table: dict[int, str] = {}
    seen_on: dict[int, int] = {}
    for line, row in rows:
        text, name = row["label"], row["name"]
        try:
            label = int(text)
        except ValueError:
            raise SegmentationError(f"{path}: line {line}: label {text!r} is not an "
                                    "integer") from None
        if label < 1:
            raise SegmentationError(f"{path}: line {line}: label {label} must be >= 1 "
                                    "(0 is the background)")
        if not name:
            raise SegmentationError(f"{path}: line {line}: empty calyx name for label {label}")
        if label in table:
            raise SegmentationError(f"{path}: line {line}: label {label} is listed twice (also "
                                    f"on line {seen_on[label]})")
        table[label] = name
        seen_on[label] = line
    return table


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


def main(ct_path: str | os.PathLike, calyx_table_path: str | os.PathLike | None,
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
        Overrides of :data:`default_conf` (the workflow passes config ``mesh``).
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

    conf = {**default_conf, **(conf or {})}
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise ValueError(f"unknown mesh option(s): {', '.join(sorted(unknown))}")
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
    p.add_argument("--face-budget", type=int, default=default_conf["face_budget"])
    p.add_argument("--smooth-sigma-vox", type=float, default=default_conf["smooth_sigma_vox"])
    p.add_argument("--pelvis-label", type=int, default=default_conf["pelvis_label"])
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``calyxcheck mesh`` from parsed :func:`add_arguments` arguments; errors propagate."""
    conf = {"face_budget": args.face_budget, "smooth_sigma_vox": args.smooth_sigma_vox,
            "pelvis_label": args.pelvis_label}
    out = Path(args.out)
    mesh = main(args.ct, args.calyces, out / "ct_mesh.ply", out / "vertex_labels.parquet",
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
