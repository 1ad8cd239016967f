"""Reading a phantom's CT: label volumes, surface meshes and calyx tables, into one world frame.

- :func:`read_label_volume`: NIfTI (``.nii``, ``.nii.gz``), NRRD and 3D Slicer ``.seg.nrrd``
  (binary-labelmap segments, one layer or several non-overlapping layers, named segments) ->
  :class:`LabelVolume`.
- :func:`read_surface_mesh`: a closed surface of the collecting system (STL, PLY, OBJ; LPS or
  RAS), voxelized -> :class:`LabelVolume` with one label; small holes are filled, an open
  mesh is a clear error, and of several bodies the largest is kept with a warning.
- :func:`read_calyx_table`: the TSV ``label, name``.

Every error is a :class:`SegmentationError` naming the file and what is wrong.

World frame
-----------
Everything is in millimetres in **one** world frame: the NIfTI / RAS frame (+x towards the
patient's Right, +y Anterior, +z Superior), the frame in which nibabel gives a NIfTI's affine.
NRRD files declare their frame in the ``space`` field: ``right-anterior-superior`` is taken as
is, ``left-posterior-superior`` (3D Slicer's and DICOM's usual frame) gets x and y negated, and
``left-anterior-superior`` gets x negated. So the same scan read from a NIfTI or from a NRRD in
LPS gives the same mesh coordinates. Voxel indices ``(i, j, k)`` address voxel *centres*
(NIfTI's affine and NRRD's ``space origin`` both refer to the centre of voxel ``(0, 0, 0)``).
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import SheetError, read_sheet_rows

__all__ = [
    "SURFACE_SUFFIXES",
    "LabelVolume",
    "SegmentationError",
    "check_space",
    "is_surface_mesh",
    "read_calyx_table",
    "read_label_volume",
    "read_surface_mesh",
]

logger = logging.getLogger(__name__)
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
    gx, gy = np.meshgrid(ii[0], ii[1], indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    for k in range(shape[2]):         # one slice at a time: memory stays O(ni * nj)
        pts[:, 2] = ii[2][k]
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
