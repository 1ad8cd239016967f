"""Phantoms inside a lab's own anatomy: ``calyxcheck synth --anatomy PATH``.

A label volume (NIfTI, NRRD, 3D Slicer ``.seg.nrrd``) or a closed surface mesh (STL, PLY, OBJ)
of a collecting system becomes a phantom the generator can explore and render, so a lab can
see, before it records, what the pipeline does in its phantom:

* **lumen** — every voxel > 0 (a mesh is voxelized at 0.5 mm, :func:`read_surface_mesh`); the
  signed distance to its wall is the Euclidean distance transform on the volume's own grid,
  interpolated trilinearly (so the scope's clearance is measured against the segmentation);
* **calyx labels** — from the file with a calyx table (``calyces=TSV``), or issue 8's automatic
  labels (``calyces="auto"``, and the default for a one-label volume or a mesh);
* **where the scope goes** — the lumen's centreline tree (:func:`calyxcheck.calyxlabels.label_calyces`
  traces it for either source of labels), cut at its junctions into branches: the ureter up to
  the first junction, a pelvis there, internal stretches as major calyces, and every terminal
  branch as a minor calyx whose cup is the widest lumen along its distal half. The planner of
  :mod:`calyxcheck.synth.trajectory` then explores them as it does a generated anatomy;
* **what is written** — the CT as the labelled volume on the file's grid (cropped to the lumen,
  real affine), its calyx table, and the wall mesh the frames are rendered from: marching cubes
  of the signed distance, which is what a cast of that segmentation would be.

Units: millimetres, the volume's RAS world frame (:mod:`calyxcheck.ctio`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..calyxlabels import PELVIS, label_calyces
from ..ctio import LabelVolume, SegmentationError, is_surface_mesh, read_calyx_table
from ..ctio import read_label_volume, read_surface_mesh
from .anatomy import Anatomy, Branch, Cup
from .phantom import Phantom, _make_stones

log = logging.getLogger(__name__)

MARGIN_VOXELS = 4
SMOOTH_VERTICES = 2.0     # Gaussian sigma (tree vertices) that takes the voxel steps out of paths


@dataclass
class AnatomySource:
    """One ``--anatomy`` of ``calyxcheck synth``: the file, where its calyx labels come from
    (None: the file's own when a table is given, else automatic; ``"auto"``; or a calyx table's
    path) and the frame of a mesh's coordinates (``LPS`` | ``RAS`` | None: LPS)."""

    path: Path
    calyces: str | None = None
    space: str | None = None


@dataclass
class VoxelAnatomy(Anatomy):
    """An :class:`Anatomy` whose lumen is a label volume rather than implicit primitives.

    ``labels`` (ni, nj, nk) int32 on the volume's grid (0 outside, 1 pelvis, 2.. calyces),
    ``affine`` (4, 4) voxel -> RAS mm, ``sdf_grid`` (ni, nj, nk) float32 mm (negative inside),
    ``names`` label -> calyx name.
    """

    labels: np.ndarray = field(default=None, repr=False)
    affine: np.ndarray = field(default=None, repr=False)
    sdf_grid: np.ndarray = field(default=None, repr=False)
    names: dict[int, str] = field(default_factory=dict)

    def _index(self, p: np.ndarray) -> np.ndarray:
        inv = np.linalg.inv(self.affine)
        return np.atleast_2d(p) @ inv[:3, :3].T + inv[:3, 3]

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) mm -> (n,) signed distance to the lumen wall, mm (negative inside)."""
        from scipy.ndimage import map_coordinates

        ijk = self._index(np.asarray(p, float))
        return map_coordinates(self.sdf_grid, ijk.T, order=1, mode="nearest")

    def sdf_and_labels(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) -> signed distance (n,) mm and the nearest voxel's label (n,) (0 outside)."""
        p = np.atleast_2d(np.asarray(p, float))
        d = self.sdf(p)
        ijk = np.rint(self._index(p)).astype(np.int64)
        ijk = np.clip(ijk, 0, np.array(self.labels.shape) - 1)
        lab = self.labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]].astype(np.int64)
        lab[d >= 0] = 0
        return d, lab

    def calyx_table(self) -> list[dict]:
        return [{"label": lab, "name": self.names[lab]} for lab in sorted(self.names)]

    def bbox(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        ijk = np.argwhere(self.labels > 0)
        pts = np.array([ijk.min(0), ijk.max(0)], float)
        corners = np.array([[pts[a, 0], pts[b, 1], pts[c, 2]] for a in (0, 1) for b in (0, 1)
                            for c in (0, 1)])
        w = corners @ self.affine[:3, :3].T + self.affine[:3, 3]
        return w.min(0) - margin, w.max(0) + margin


@dataclass
class ExternalPhantom(Phantom):
    """A phantom cast from a lab's segmentation; the CT is written on the file's own grid."""

    affine: np.ndarray = field(default=None, repr=False)

    def nifti_affine(self) -> np.ndarray:
        return self.affine

    def nifti_data(self) -> np.ndarray:
        return np.ascontiguousarray(self.labels)


def read_anatomy(src: AnatomySource) -> tuple[LabelVolume, dict[int, str] | None]:
    """The source's lumen as a label volume, cropped to it, and its calyx table (None: auto)."""
    path = Path(src.path)
    if is_surface_mesh(path):
        vol = read_surface_mesh(path, src.space)
    else:
        if src.space is not None:
            raise SegmentationError(f"{path}: --space applies to surface meshes only; a label "
                                    "volume's header says its frame")
        vol = read_label_volume(path)
    table = None
    if src.calyces not in (None, "auto"):
        table = read_calyx_table(src.calyces)
        present = set(np.unique(vol.labels).tolist())
        missing = sorted(set(table) - present)
        if missing:
            raise SegmentationError(f"{src.calyces}: calyx label(s) {missing} are not in {path} "
                                    f"(it has {sorted(present - {0})})")
    return _crop(vol), table


def _crop(vol: LabelVolume) -> LabelVolume:
    ijk = np.argwhere(vol.labels > 0)
    if not len(ijk):
        raise SegmentationError(f"{vol.name}: the anatomy has no lumen (no voxel > 0)")
    lo = np.maximum(ijk.min(0) - MARGIN_VOXELS, 0)
    hi = np.minimum(ijk.max(0) + MARGIN_VOXELS + 1, vol.labels.shape)
    aff = vol.affine.copy()
    aff[:3, 3] = vol.affine[:3, :3] @ lo + vol.affine[:3, 3]
    return LabelVolume(np.ascontiguousarray(vol.labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]),
                       aff, dict(vol.segment_names), vol.path)


def signed_distance(mask: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """(ni, nj, nk) bool lumen -> float32 signed distance to its wall (mm, negative inside), the
    wall half a voxel out from the boundary voxels' centres."""
    from scipy.ndimage import distance_transform_edt

    half = 0.5 * float(np.min(spacing))
    inside = distance_transform_edt(mask, sampling=spacing)
    outside = distance_transform_edt(~mask, sampling=spacing)
    return np.where(mask, -(inside - half), outside - half).astype(np.float32)


def external_phantom(src: AnatomySource, seed: int, n_stones: tuple[int, int] = (2, 4),
                     label_conf: dict | None = None) -> ExternalPhantom:
    """A phantom inside ``src``'s anatomy (see the module docstring); deterministic per seed.

    Raises SegmentationError naming the file when it cannot be read, has no lumen, its table
    names labels it lacks, or a calyx of the table has no branch of the centreline tree."""
    from skimage.measure import marching_cubes
    import trimesh

    vol, table = read_anatomy(src)
    if table is None and len(_lumen_labels(vol)) > 1 and src.calyces != "auto":
        raise SegmentationError(f"{vol.name}: the volume has several labels; give its calyx "
                                "table (--calyces TSV) or --calyces auto to label it anew")
    mask = vol.labels > 0
    auto = label_calyces(LabelVolume(mask.astype(np.int32), vol.affine, {}, vol.path), label_conf)
    if table is None:
        labels, names = auto.volume.labels, dict(auto.names)
        branch_label = {c["label"]: c["label"] for c in auto.calyces}
    else:
        labels = np.where(np.isin(vol.labels, list(table)), vol.labels, np.where(mask, PELVIS, 0))
        names = dict(table)
        branch_label = _match_branches(auto, labels, vol, table)
    spacing = vol.spacing_mm.astype(np.float64)
    mask = auto.volume.labels > 0        # the largest connected lumen, as labelled
    labels = np.where(mask, labels, 0).astype(np.int32)
    sdf = signed_distance(mask, spacing)
    cups = {}                    # label -> (centroid mm, largest clearance inside, mm)
    for lab in names:
        ijk = np.argwhere(labels == lab)
        cups[lab] = (ijk.mean(0) @ vol.affine[:3, :3].T + vol.affine[:3, 3],
                     float(-sdf[tuple(ijk.T)].min()))
    anat = VoxelAnatomy([], seed, pelvis_type="", labels=labels,
                        affine=vol.affine, sdf_grid=sdf, names=names)
    anat.branches = _branches_from_tree(auto, branch_label, names, cups, anat.sdf)
    v, f, _, _ = marching_cubes(np.pad(sdf, 1, constant_values=float(sdf.max())), 0.0)
    v = (v - 1.0) @ vol.affine[:3, :3].T + vol.affine[:3, 3]
    wall = trimesh.Trimesh(v, f, process=True)
    if wall.volume < 0:
        wall.invert()
    rng = np.random.default_rng([seed, 31337])
    stones, spheres = _make_stones(anat, rng, int(rng.integers(n_stones[0], n_stones[1] + 1)))
    log.info("%s: %d calyces (%s labels), %d branches, wall %d faces", vol.name, len(names),
             "automatic" if table is None else "the file's", len(anat.branches), len(wall.faces))
    return ExternalPhantom(anat, labels, sdf, vol.affine[:3, 3].copy(),
                           float(np.min(spacing)), wall, stones, spheres, affine=vol.affine)


def _lumen_labels(vol: LabelVolume) -> list[int]:
    return [int(x) for x in np.unique(vol.labels) if x > 0]


def _match_branches(auto, labels: np.ndarray, vol: LabelVolume, table: dict[int, str]) -> dict[int, int]:
    """Auto calyx label -> the file's calyx label its branch runs into (the commonest file label
    of its centreline's own vertices). Raises when a file calyx gets no branch."""
    inv = np.linalg.inv(vol.affine)
    tree = auto.tree
    ijk = np.clip(np.rint(tree.vertices @ inv[:3, :3].T + inv[:3, 3]).astype(int), 0,
                  np.array(labels.shape) - 1)
    at = labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    out = {}
    for c in auto.calyces:
        own = at[(tree.labels == c["label"]) & np.isin(at, list(table))]
        if len(own):
            out[c["label"]] = int(np.bincount(own).argmax())
    missing = sorted(set(table) - set(out.values()))
    if missing:
        raise SegmentationError(
            f"{vol.name}: calyx label(s) {missing} ({', '.join(table[m] for m in missing)}) have "
            "no branch of the lumen's centreline tree, so no exploration can be planned into "
            "them; check the segmentation there, or use --calyces auto")
    return out


def _branches_from_tree(auto, branch_label: dict[int, int], names: dict[int, str],
                        cups: dict[int, tuple[np.ndarray, float]], sdf) -> list[Branch]:
    """The centreline tree cut at its junctions into the planner's branches: [pelvis, ureter,
    majors and minors, breadth first]; ``cups``: label -> the calyx's centroid (3,) mm and
    the largest clearance inside it, mm. A branch's radius is the clearance ``-sdf(p)`` at its
    smoothed path's points, what a scope on that path has (the tree's own radii come from a
    blurred mask and run a few tenths of a mm larger)."""
    from scipy.ndimage import gaussian_filter1d

    tree = auto.tree
    n = len(tree.vertices)
    adj = [[] for _ in range(n)]
    for a, b in tree.edges:
        adj[int(a)].append(int(b))
        adj[int(b)].append(int(a))
    parent = -np.ones(n, np.int64)
    order, stack = [], [tree.root]
    parent[tree.root] = tree.root
    while stack:
        u = stack.pop()
        order.append(u)
        for w in adj[u]:
            if parent[w] < 0:
                parent[w] = u
                stack.append(w)
    kids = [[w for w in adj[u] if parent[w] == u] for u in range(n)]

    def run(u: int) -> list[int]:
        """Vertices from ``u`` down to the next junction or tip."""
        path = [u]
        while len(kids[path[-1]]) == 1:
            path.append(kids[path[-1]][0])
        return path

    def smooth(path: list[int]) -> tuple[np.ndarray, np.ndarray]:
        pts = tree.vertices[path].astype(float)
        if len(pts) > 4:
            pts = _recentre(pts, sdf)
            inner = gaussian_filter1d(pts, SMOOTH_VERTICES, axis=0, mode="nearest")
            inner[0], inner[-1] = pts[0], pts[-1]
            pts = inner
        return pts, np.maximum(-sdf(pts), 0.05)

    ureter_path = run(tree.root)
    j0 = ureter_path[-1]
    tips = [c["tip_mm"] for c in auto.calyces]
    up = np.mean(tips, axis=0) - tree.vertices[j0]
    up /= np.linalg.norm(up) + 1e-12
    r0 = float(tree.radius[j0])
    pelvis = Branch("pelvis", "pelvis", PELVIS,
                    np.stack([tree.vertices[j0] - up * 1.0, tree.vertices[j0] + up * 2.0]),
                    np.array([r0, r0]))
    pts, rad = smooth(ureter_path)
    branches = [pelvis, Branch("ureter", "ureter", PELVIS, pts, rad, parent=0)]
    tip_of = {int(np.argmin(np.linalg.norm(tree.vertices - c["tip_mm"], axis=1))): c["label"]
              for c in auto.calyces}
    todo = [(j0, 0)]
    while todo:
        j, host = todo.pop(0)
        for k in kids[j]:
            path = [j] + run(k)
            end = path[-1]
            if not kids[end] and end in tip_of and tip_of[end] in branch_label:
                label = branch_label[tip_of[end]]
                branches.append(_minor(path, smooth, label, names[label], host, *cups[label]))
            elif kids[end]:
                pts, rad = smooth(path)
                branches.append(Branch(f"branch {len(branches)}", "major", PELVIS, pts, rad,
                                       parent=host))
                todo.append((end, len(branches) - 1))
            # a tip that owns no calyx (given back to the pelvis) is not explored
    return branches


def _recentre(pts: np.ndarray, sdf, steps: int = 12, step_mm: float = 0.25) -> np.ndarray:
    """(n, 3) path -> the path moved across itself towards the most clearance (a scope rides
    the middle of the lumen): ``steps`` gradient steps of the clearance, each with the path's
    own direction taken out, so points slide across the lumen, not along it. The ends stay."""
    out = pts.copy()
    tang = np.gradient(pts, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-12
    h = 0.1
    for _ in range(steps):
        g = np.stack([(sdf(out - h * e) - sdf(out + h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        g -= np.einsum("ij,ij->i", g, tang)[:, None] * tang
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1.0)
        out[1:-1] += step_mm * g[1:-1]
    return out


def _minor(path: list[int], smooth, label: int, name: str, host: int, centroid: np.ndarray,
           r_cup: float) -> Branch:
    """A terminal branch as a minor calyx: the scope follows it until the camera, 2 mm ahead,
    would come within the cup's radius of the branch's far end, and sweeps there. The cup is
    the calyx's centroid and its largest clearance (its axis: the branch's last 3 mm)."""
    pts, rad = smooth(path)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    last = pts[-1] - pts[int(np.searchsorted(s, s[-1] - 3.0).clip(0, len(s) - 2))]
    axis = last / (np.linalg.norm(last) + 1e-12)
    keep = s <= max(s[-1] - r_cup - 2.0, s[1])
    keep[:2] = True
    cup = Cup(np.asarray(centroid, float), axis, r_cup, centroid + axis * 1e3, 0.0)   # no papilla
    return Branch(name, "minor", label, pts[keep], rad[keep], parent=host, cup=cup)
