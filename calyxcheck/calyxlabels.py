"""Automatic calyx labels for a collecting system segmented as one piece.

A lab's CT of a phantom usually holds one "collecting system" segment, not one label per
calyx. This module labels it: the lumen's centreline tree is built by TEASAR
(`kimimaro <https://github.com/seung-lab/kimimaro>`_, the default) or by scikit-image's 3-D
thinning (``skeletonize``, Lee et al. 1994, made a tree by a minimum spanning tree), rooted at
the ureter and pruned of the stubs a wide lumen grows; every terminal branch beyond the pelvis is a minor calyx (cup plus
infundibulum up to where it leaves its parent's lumen); the pelvis, the ureter and the major
infundibula keep the pelvis label (1), as the paper leaves them unscored. Every lumen voxel then
takes the label of its nearest centreline vertex *along the lumen* (a geodesic distance over the
voxel grid, less that vertex's lumen radius, so a wide pelvis reaches its own wall and a label
never leaks through a thin wall between two calyces). Calyces are named by pole (upper / middle
/ lower, thirds of their span along the kidney's long axis) and face (anterior / posterior) and
numbered superior first.

Units: millimetres, the volume's RAS world frame (:mod:`calyxcheck.segmentation`); voxel
indices as in :class:`~calyxcheck.segmentation.LabelVolume`.

Outputs (:func:`write_seg_nrrd`, :func:`write_calyx_tsv`, :func:`qa_picture`): a 3D Slicer
``.seg.nrrd`` with one named segment per calyx and one for the pelvis (edited in Slicer and fed
back in, it is used as given), the calyx table (``label, name, centroid, volume, n_vertices``)
and a QA picture (the mesh from three sides, calyces coloured and named, the centreline drawn).
"""

from __future__ import annotations

import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .ctio import LabelVolume, SegmentationError
from .io import merge_conf

__all__ = ["DEFAULT_CONF", "CenterlineTree", "CalyxLabelling", "label_calyces", "from_labels",
           "compare_labels",
           "write_seg_nrrd", "write_calyx_tsv", "qa_picture", "AUTO"]

log = logging.getLogger(__name__)

AUTO = "auto"      # the calyx-table value (sheet column / --calyces) that asks for these labels
PELVIS = 1         # the label of the pelvis, ureter and major infundibula

DEFAULT_CONF = {
    # how the centreline is traced: 'teasar' (kimimaro's TEASAR, GPL-3.0: shortest paths from
    # the root to the farthest lumen voxel left, again and again) or 'thinning' (scikit-image's
    # 3-D thinning, BSD). On the real, dilated phantom segmentation of ../shared/data/pcnl,
    # thinning found 5 calyces and TEASAR 10-12; on generated anatomies they came out alike
    "skeleton": "teasar",
    # the lumen mask is blurred by a Gaussian of this sigma (mm) and cut at 0.5 before the
    # centreline is traced, so a hand segmentation's voxel steps and bumps grow no branches
    "smooth_mm": 1.0,
    # TEASAR: after each path to a new terminal, voxels within scale * radius + const (mm) of
    # the path are no targets any more, so one lumen gives one branch however wide it is. The
    # radius is the distance to the nearest wall, which in a flat, dilated lumen is half its
    # thickness, not its width: const keeps such a lumen from growing parallel branches (on the
    # real segmentation above: 77 terminal branches with const 2 mm, 17 with 6 mm, and 10-12
    # calyces for any const of 5-8 mm; the generated anatomies came out the same for 2-6 mm)
    "teasar_scale": 1.5,
    "teasar_const_mm": 6.0,
    # a terminal branch is a calyx when its far wall (tip vertex plus its radius) lies this far
    # (mm) beyond the wall of the lumen it opens from (the radius at its junction); shorter ones
    # are the stubs a wide lumen grows and are pruned
    "min_branch_mm": 5.0,
    # a calyx must own at least this much lumen (mL) once every voxel has taken its nearest
    # branch along the lumen; a branch that runs inside a wide lumen owns almost none (its
    # voxels go to the wider lumen around it) and is given back to the pelvis (on the real
    # segmentation above, two such branches owned 2-3 voxels; the smallest calyx kept there
    # holds 0.11 mL, and the generated anatomies' smallest 0.50 mL)
    "min_calyx_ml": 0.02,
    # the ureter's free end (RAS mm); None: the most inferior free end of the tree
    "root_mm": None,
}


@dataclass
class CenterlineTree:
    """The lumen's centreline tree.

    Attributes
    ----------
    vertices : (n, 3) float64, RAS mm.
    edges : (n - 1, 2) int64, indices into ``vertices``.
    radius : (n,) float64, mm: distance from each vertex to the lumen's wall.
    labels : (n,) int32: the calyx label of each vertex (1: pelvis, ureter, major infundibula).
    root : int, the vertex at the ureter's end.
    """

    vertices: np.ndarray
    edges: np.ndarray
    radius: np.ndarray
    labels: np.ndarray
    root: int


@dataclass
class CalyxLabelling:
    """Automatic calyx labels of one segmentation.

    Attributes
    ----------
    volume : LabelVolume
        The labelled volume (0 background, 1 pelvis/ureter/major infundibula, 2.. calyces),
        same grid and affine as the input; ``segment_names`` label -> name.
    calyces : list of dict
        One per calyx, in label order: ``label``, ``name``, ``centroid_mm`` (3,) (of its
        voxels), ``volume_ml``, ``tip_mm`` (3,) (its centreline's end), ``length_mm`` (of its
        centreline branch).
    tree : CenterlineTree
    meta : dict
        Parameters, counts (terminal branches before and after pruning) and timings (s).
    """

    volume: LabelVolume
    calyces: list[dict]
    tree: CenterlineTree
    meta: dict = field(default_factory=dict)

    @property
    def names(self) -> dict[int, str]:
        return {c["label"]: c["name"] for c in self.calyces}


# ----------------------------------------------------------------------------- the lumen
def _largest_component(mask: np.ndarray, voxel_ml: float, name: str) -> np.ndarray:
    """The largest 26-connected part of ``mask``; a warning lists the volumes of the others."""
    from scipy import ndimage

    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return mask
    sizes = np.bincount(lab.ravel())[1:]
    keep = int(np.argmax(sizes)) + 1
    others = sorted(sizes[np.arange(n) != keep - 1].tolist(), reverse=True)
    log.warning("%s: the lumen has %d disconnected parts; keeping the largest (%.2f mL) and "
                "dropping %s", name, n, sizes[keep - 1] * voxel_ml,
                ", ".join(f"{s * voxel_ml:.3f} mL" for s in others[:8])
                + (f" and {len(others) - 8} more" if len(others) > 8 else ""))
    return lab == keep


def _voxel_graph(mask: np.ndarray, spacing: np.ndarray):
    """The 26-connected graph of the True voxels of ``mask`` on a grid of ``spacing`` mm.

    Returns ``idx`` (mask.shape int64: node of each True voxel, numbered in C order, else -1)
    and lists of ``rows``, ``cols`` and ``wts`` arrays, one per neighbour offset: every edge once
    (13 of the 26 offsets), its length in mm."""
    idx = -np.ones(mask.shape, np.int64)
    where = np.flatnonzero(mask.ravel())
    idx.ravel()[where] = np.arange(len(where))
    rows, cols, wts = [], [], []
    for di in (0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                if (di, dj, dk) <= (0, 0, 0):
                    continue          # 13 of the 26 offsets: each edge once
                a = idx[max(0, -di):mask.shape[0] - max(0, di),
                        max(0, -dj):mask.shape[1] - max(0, dj),
                        max(0, -dk):mask.shape[2] - max(0, dk)]
                b = idx[max(0, di):mask.shape[0] + min(0, di) or None,
                        max(0, dj):mask.shape[1] + min(0, dj) or None,
                        max(0, dk):mask.shape[2] + min(0, dk) or None]
                ok = (a >= 0) & (b >= 0)
                rows.append(a[ok])
                cols.append(b[ok])
                wts.append(np.full(int(ok.sum()),
                                   float(np.linalg.norm(np.array([di, dj, dk]) * spacing))))
    return idx, rows, cols, wts


# ----------------------------------------------------------------------------- the tree
def _skeleton_teasar(sub: np.ndarray, spacing: np.ndarray, conf: dict, name: str):
    """TEASAR skeleton (kimimaro) of the (ni, nj, nk) bool ``sub`` on a grid of ``spacing`` mm:
    ``(vertices (n, 3) in index units of sub, edges (n - 1, 2), radius (n,) mm)``. The mask is
    blurred by ``smooth_mm`` and cut at 0.5 first."""
    try:
        import kimimaro
    except ImportError as e:
        raise SegmentationError(f"{name}: mesh.calyx_labels.skeleton 'teasar' needs kimimaro "
                                "(pip install kimimaro==5.8.5; GPL-3.0), or choose 'thinning'") from e
    from scipy import ndimage

    smooth = float(conf["smooth_mm"])
    if smooth > 0:
        pad = int(np.ceil(3 * smooth / spacing.min())) + 1
        blurred = ndimage.gaussian_filter(np.pad(sub, pad).astype(np.float32), smooth / spacing,
                                          mode="constant")[pad:-pad, pad:-pad, pad:-pad] > 0.5
        if blurred.any():
            sub = _largest_component(blurred, float(np.prod(spacing)) / 1000.0, name)

    skels = kimimaro.skeletonize(
        np.ascontiguousarray(sub, np.uint8),
        teasar_params={"scale": float(conf["teasar_scale"]), "const": float(conf["teasar_const_mm"]),
                       "pdrf_scale": 100000, "pdrf_exponent": 4,
                       # no soma: a wide pelvis is a lumen like any other
                       "soma_detection_threshold": 1e12, "soma_acceptance_threshold": 1e12},
        anisotropy=tuple(float(s) for s in spacing), dust_threshold=0, fix_branching=True,
        fix_borders=False, fill_holes=False, progress=False, parallel=1)
    if 1 not in skels or len(skels[1].vertices) < 2:
        raise SegmentationError(f"{name}: the centreline of the lumen could not be built (the "
                                "lumen is a few voxels wide or fewer)")
    s = skels[1]
    return (np.asarray(s.vertices, np.float64) / spacing, np.asarray(s.edges, np.int64),
            np.asarray(s.radius, np.float64))


def _skeleton_thinning(sub: np.ndarray, spacing: np.ndarray, conf: dict, name: str):
    """Centreline tree by thinning of the (ni, nj, nk) bool lumen ``sub`` on a grid of
    ``spacing`` mm:
    ``(vertices (n, 3) in index units of sub, edges (n - 1, 2), radius (n,) mm)``.

    The mask is resampled to isotropic voxels of the finest spacing, blurred by ``smooth_mm``
    and cut at 0.5, and thinned to curves by scikit-image's ``skeletonize`` (Lee et al. 1994);
    the skeleton voxels, joined to their 26 neighbours, are made a tree by the minimum spanning
    tree of their largest connected part (which breaks the loop of a lumen with a hole and
    the little triangles of a 26-connected junction). The radius is the distance to the wall.
    """
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
    from skimage.morphology import skeletonize

    iso = float(spacing.min())
    shape = np.maximum(np.rint((np.array(sub.shape) - 1) * spacing / iso).astype(int) + 1, 1)
    scale = (np.array(sub.shape) - 1) / np.maximum(shape - 1, 1)   # iso index -> sub index
    grid = np.pad(sub.astype(np.float32), 2)
    if np.allclose(spacing, iso):
        field_ = grid
    else:
        coords = np.meshgrid(*[np.arange(-2, n + 2) * sc + 2 for n, sc in zip(shape, scale)],
                             indexing="ij", sparse=True)
        field_ = ndimage.map_coordinates(grid, np.broadcast_arrays(*coords), order=1, cval=0.0)
    smooth = float(conf["smooth_mm"])
    if smooth > 0:
        field_ = ndimage.gaussian_filter(field_, smooth / iso, mode="constant")
    lumen = field_ > 0.5
    if not lumen.any():
        lumen = field_ > 0
    lumen = _largest_component(lumen, iso ** 3 / 1000.0, name)
    skel = skeletonize(lumen)
    pts = np.argwhere(skel)
    if len(pts) < 2:
        raise SegmentationError(f"{name}: the centreline of the lumen could not be built (the "
                                "lumen is a few voxels wide or fewer)")
    _, rows, cols, wts = _voxel_graph(skel, np.full(3, iso))
    n = len(pts)
    g = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    keep = comp == np.bincount(comp).argmax()
    remap = -np.ones(n, np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    mst = minimum_spanning_tree(g.tocsr()[keep][:, keep]).tocoo()
    edges = np.stack([mst.row, mst.col], axis=1).astype(np.int64)
    dist = ndimage.distance_transform_edt(np.pad(lumen, 1), sampling=iso)[1:-1, 1:-1, 1:-1]
    kept = pts[keep]
    radius = dist[tuple(kept.T)].astype(np.float64)
    return (kept - 2) * scale, edges, radius


def _adjacency(n: int, edges: np.ndarray) -> list[list[int]]:
    adj: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        adj[a].append(int(b))
        adj[b].append(int(a))
    return adj


def _branches(adj: list[list[int]], alive: np.ndarray) -> list[list[int]]:
    """The tree's branches: paths between vertices of degree != 2 (each listed once)."""
    deg = np.array([sum(alive[j] for j in nb) if alive[i] else 0 for i, nb in enumerate(adj)])
    nodes = [i for i in range(len(adj)) if alive[i] and deg[i] != 2]
    seen: set[tuple[int, int]] = set()
    out = []
    for s in nodes:
        for nb in adj[s]:
            if not alive[nb] or (s, nb) in seen:
                continue
            path = [s, nb]
            while deg[path[-1]] == 2:
                nxt = [j for j in adj[path[-1]] if alive[j] and j != path[-2]]
                path.append(nxt[0])
            seen.add((path[-1], path[-2]))
            seen.add((s, nb))
            out.append(path)
    return out


def _path_length(v: np.ndarray, path: list[int]) -> float:
    return float(np.linalg.norm(np.diff(v[path], axis=0), axis=1).sum())


def _build_tree(vox: np.ndarray, edges: np.ndarray, radius: np.ndarray, world, conf: dict,
                name: str) -> tuple[CenterlineTree, list[list[int]], dict]:
    """Root the skeleton at the ureter, prune stubs, and label its vertices. Returns the tree
    (labels: PELVIS or -(k+1) for the k-th calyx branch, renumbered by the caller), the calyx
    branches (leaf-first vertex paths, each ending at its junction) and counts."""
    n = len(vox)
    v = world(vox)
    adj = _adjacency(n, edges)
    deg = np.array([len(a) for a in adj])
    leaves = np.flatnonzero(deg == 1)
    if conf["root_mm"] is not None:
        root_mm = np.asarray(conf["root_mm"], float).reshape(3)
        root = int(leaves[np.argmin(np.linalg.norm(v[leaves] - root_mm, axis=1))])
        if np.linalg.norm(v[root] - root_mm) > 10.0:
            log.warning("%s: the nearest free end of the centreline to root_mm %s is %.1f mm "
                        "away", name, root_mm.round(1).tolist(), np.linalg.norm(v[root] - root_mm))
    else:
        root = int(leaves[np.argmin(v[leaves, 2])])       # RAS: the most inferior free end
    n_terminal0 = len(leaves) - 1
    alive = np.ones(n, bool)
    min_mm = float(conf["min_branch_mm"])
    # prune the shortest stubs first, one at a time: removing one can merge its junction's two
    # other branches into one, which changes what the next stub's junction is
    while True:
        stubs = []
        for path in _branches(adj, alive):
            ends = [p for p in (path[0], path[-1]) if sum(alive[j] for j in adj[p]) == 1]
            if len(ends) != 1 or root in ends:
                continue
            path = path if path[0] == ends[0] else path[::-1]
            junction = path[-1]
            # how far the calyx's far wall (its tip vertex plus its radius) lies beyond the
            # wall of the lumen it opens from
            reach = _path_length(v, path) + radius[path[0]] - radius[junction]
            if reach < min_mm:
                stubs.append((reach, path))
        if not stubs:
            break
        _, path = min(stubs, key=lambda s: s[0])
        alive[path[:-1]] = False
    calyx_paths = []
    for path in _branches(adj, alive):
        ends = [p for p in (path[0], path[-1]) if sum(alive[j] for j in adj[p]) == 1]
        if len(ends) == 1 and root not in ends:
            calyx_paths.append(path if path[0] == ends[0] else path[::-1])
        elif len(ends) == 2:          # the whole tree is one path: a lumen without branches
            calyx_paths = []
            break
    # the kept tree, reindexed
    keep = np.flatnonzero(alive)
    remap = -np.ones(n, np.int64)
    remap[keep] = np.arange(len(keep))
    e = edges[alive[edges[:, 0]] & alive[edges[:, 1]]]
    labels = np.full(len(keep), PELVIS, np.int32)
    branches = []
    for k, path in enumerate(calyx_paths):
        j = path[-1]
        # the calyx starts where its branch leaves its junction's lumen
        own = [p for p in path[:-1] if np.linalg.norm(v[p] - v[j]) > radius[j]] or path[:1]
        labels[remap[own]] = -(k + 1)
        branches.append([int(remap[p]) for p in path])
    tree = CenterlineTree(v[keep], remap[e], radius[keep], labels, int(remap[root]))
    return tree, branches, {"n_terminal_branches": n_terminal0, "n_pruned": n_terminal0 - len(calyx_paths)}


# ----------------------------------------------------------------------------- geodesic labels
def _geodesic_owner(sub: np.ndarray, spacing: np.ndarray, src_vox: np.ndarray,
                    src_radius: np.ndarray) -> np.ndarray:
    """For every True voxel of ``sub`` (in C order), the source (index into ``src_vox``) that is
    nearest along the lumen, less its radius: min over s of geodesic(voxel, s) - radius[s].

    The geodesic is Dijkstra's over the 26-connected lumen voxels (edge length in mm); the
    radius offset enters as a virtual start vertex joined to each source by R_max - radius[s].
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    idx, rows, cols, wts = _voxel_graph(sub, spacing)
    n = int(sub.sum())
    cell = np.clip(np.rint(src_vox).astype(np.int64), 0, np.array(sub.shape) - 1)
    src_node = idx[cell[:, 0], cell[:, 1], cell[:, 2]]
    ok = src_node >= 0
    if not ok.any():
        raise SegmentationError("no centreline vertex lies in the lumen")
    rmax = float(src_radius.max())
    rows.append(np.full(int(ok.sum()), n))
    cols.append(src_node[ok])
    wts.append(rmax - src_radius[ok] + 1e-6)
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    g = coo_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                   shape=(n + 1, n + 1)).tocsr()
    dist, pred = dijkstra(g, directed=False, indices=n, return_predecessors=True)
    # the source each voxel descends from: in order of distance, a voxel's predecessor is known
    owner = -np.ones(n + 1, np.int64)
    first = np.full(n + 1, -1, np.int64)
    first[src_node[ok]] = np.flatnonzero(ok)         # voxel of a source -> that source
    order = np.argsort(dist, kind="stable")
    for node in order:                               # noqa: a plain loop, ~0.3 s per 10^5
        if node == n or not np.isfinite(dist[node]):
            continue
        p = pred[node]
        owner[node] = first[node] if p == n else owner[p]
    return owner[:n]


def _drop_empty(tree: CenterlineTree, branches: list[list[int]], vlab: np.ndarray,
                voxel_ml: float, min_ml: float, name: str):
    """Give the calyx branches that own less than ``min_ml`` of lumen back to the pelvis.

    ``vlab`` (n_lumen_voxels,) holds PELVIS or -(k+1) for the k-th branch, as ``tree.labels``
    does; both are relabelled so that the kept branches are numbered 0.. in their old order.
    Returns (tree, kept branches, vlab, how many were dropped)."""
    k = len(branches)
    owned = np.bincount(np.maximum(-vlab - 1, 0)[vlab < 0], minlength=k)[:k] * voxel_ml
    keep = owned >= min_ml
    if keep.all():
        return tree, branches, vlab, 0
    log.info("%s: %d calyx branch(es) own less than %g mL of lumen (%s mL) and are pelvis: "
             "they run inside a wider lumen", name, int((~keep).sum()), min_ml,
             ", ".join(f"{x:.3f}" for x in owned[~keep]))
    new = np.full(k + 1, PELVIS, np.int64)           # index: -label - 1 (0..k-1); k: PELVIS
    new[np.flatnonzero(keep)] = -(np.arange(int(keep.sum())) + 1)

    def relabel(x: np.ndarray) -> np.ndarray:
        return np.where(x < 0, new[np.maximum(-x - 1, 0)], PELVIS).astype(x.dtype)

    tree.labels = relabel(tree.labels)
    return tree, [b for b, ok in zip(branches, keep) if ok], relabel(vlab), int((~keep).sum())


# ----------------------------------------------------------------------------- names
def _names(centroids: np.ndarray, lumen_mm: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Order (superior first along the kidney's long axis) and pole-face names of calyces with
    (k, 3) RAS ``centroids``; ``lumen_mm`` (n, 3), the calyces' voxels, gives the kidney's
    principal axes (the ureter, which would tilt them, is left out)."""
    c0 = lumen_mm.mean(axis=0)
    _, _, vt = np.linalg.svd(lumen_mm - c0, full_matrices=False)
    long_ax = vt[0] if vt[0][2] >= 0 else -vt[0]                 # towards superior
    ant = np.array([0.0, 1.0, 0.0]) - long_ax[1] * long_ax      # anterior, across the long axis
    ant = ant / max(np.linalg.norm(ant), 1e-9)
    s = (centroids - c0) @ long_ax
    a = (centroids - centroids.mean(axis=0)) @ ant
    order = np.lexsort((-a, -s))                                 # superior first, then anterior
    lo, hi = float(s.min()), float(s.max())
    span = max(hi - lo, 1e-9)
    poles = np.where(s >= hi - span / 3, "upper", np.where(s <= lo + span / 3, "lower", "middle"))
    faces = np.where(a >= 0, "anterior", "posterior")
    base = [f"{poles[i]}-{faces[i]}" for i in order]
    names = []
    for i, b in enumerate(base):
        same = [j for j, x in enumerate(base) if x == b]
        names.append(b if len(same) == 1 else f"{b}-{same.index(i) + 1}")
    return order, names


# ----------------------------------------------------------------------------- the entry
def label_calyces(vol: LabelVolume, conf: dict | None = None) -> CalyxLabelling:
    """Label the calyces of a collecting system segmented as one piece.

    Parameters
    ----------
    vol : LabelVolume
        Every voxel > 0 is lumen (labels are merged); the grid may be anisotropic.
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF`.

    Returns
    -------
    CalyxLabelling

    Raises
    ------
    SegmentationError
        No foreground; a centreline tree with fewer than two terminal branches beyond the
        pelvis (the file named, with what was found).
    """
    conf = merge_conf(DEFAULT_CONF, conf, "calyx-label")
    t0 = time.perf_counter()
    name = vol.name
    mask = vol.labels > 0
    if not mask.any():
        raise SegmentationError(f"{name}: the segmentation has no foreground (no voxel > 0): "
                                "nothing to label")
    spacing = vol.spacing_mm.astype(np.float64)
    voxel_ml = float(np.prod(spacing)) / 1000.0
    nz = np.nonzero(mask)
    lo = np.array([a.min() for a in nz]) - 1
    hi = np.array([a.max() for a in nz]) + 2
    lo_c, hi_c = np.maximum(lo, 0), np.minimum(hi, mask.shape)
    sub = _largest_component(mask[lo_c[0]:hi_c[0], lo_c[1]:hi_c[1], lo_c[2]:hi_c[2]], voxel_ml, name)
    affine = np.asarray(vol.affine, np.float64)

    def world(ijk_sub: np.ndarray) -> np.ndarray:
        return (ijk_sub + lo_c) @ affine[:3, :3].T + affine[:3, 3]

    if conf["skeleton"] not in ("teasar", "thinning"):
        raise ValueError(f"mesh.calyx_labels.skeleton must be 'teasar' or 'thinning', not "
                         f"{conf['skeleton']!r}")
    skeleton = _skeleton_teasar if conf["skeleton"] == "teasar" else _skeleton_thinning
    vox, edges, radius = skeleton(sub, spacing, conf, name)
    t_skel = time.perf_counter() - t0
    tree, branches, counts = _build_tree(vox, edges, radius, world, conf, name)
    if len(branches) < 2:
        raise SegmentationError(
            f"{name}: the centreline tree has {len(branches)} terminal branch(es) beyond the "
            f"pelvis ({counts['n_terminal_branches']} before pruning stubs shorter than "
            f"{conf['min_branch_mm']} mm): at least 2 calyces are needed. Is this a whole "
            "collecting system? Label its calyces by hand (a calyx table) or lower "
            "mesh.calyx_labels.min_branch_mm")
    inv = np.linalg.inv(affine)
    tree_vox = tree.vertices @ inv[:3, :3].T + inv[:3, 3] - lo_c
    owner = _geodesic_owner(sub, spacing, tree_vox, tree.radius)
    t_geo = time.perf_counter() - t0 - t_skel

    # calyx numbering: superior first, then anterior
    lumen_ijk = np.argwhere(sub)
    lumen_mm = world(lumen_ijk.astype(np.float64))
    vlab = np.where(owner >= 0, tree.labels[np.maximum(owner, 0)], PELVIS)
    tree, branches, vlab, counts["n_empty"] = _drop_empty(tree, branches, vlab, voxel_ml,
                                                          float(conf["min_calyx_ml"]), name)
    if len(branches) < 2:
        raise SegmentationError(
            f"{name}: only {len(branches)} calyx branch(es) own at least "
            f"{conf['min_calyx_ml']} mL of lumen: at least 2 calyces are needed. Label its "
            "calyces by hand (a calyx table)")
    # each branch's voxel count and centroid in one pass (a branch with no voxel: its tip)
    k_of = np.where(vlab < 0, -vlab - 1, len(branches))          # len(branches): pelvis
    n_vox = np.bincount(k_of, minlength=len(branches) + 1)[:len(branches)]
    sums = np.stack([np.bincount(k_of, weights=lumen_mm[:, d], minlength=len(branches) + 1)
                     [:len(branches)] for d in range(3)], axis=1)
    cents = np.array([sums[k] / n_vox[k] if n_vox[k] else tree.vertices[branches[k][0]]
                      for k in range(len(branches))])
    order, names = _names(cents, lumen_mm[vlab < 0] if (vlab < 0).sum() >= 3 else lumen_mm)
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))

    def renumber(x: np.ndarray) -> np.ndarray:      # -(k+1) -> the k-th branch's final label
        return np.where(x < 0, PELVIS + 1 + rank[np.maximum(-x - 1, 0)], PELVIS).astype(np.int32)

    tree.labels = renumber(tree.labels)
    vlab = renumber(vlab)
    out = np.zeros(mask.shape, np.int32)
    out[lo_c[0]:hi_c[0], lo_c[1]:hi_c[1], lo_c[2]:hi_c[2]][sub] = vlab
    calyces = []
    for i, k in enumerate(order):
        path = branches[int(k)]
        calyces.append({"label": PELVIS + 1 + i, "name": names[i], "centroid_mm": cents[int(k)],
                        "volume_ml": float(n_vox[int(k)]) * voxel_ml,
                        "tip_mm": tree.vertices[path[0]],
                        "length_mm": _path_length(tree.vertices, path)})
    seg_names = {PELVIS: "pelvis", **{c["label"]: c["name"] for c in calyces}}
    labelled = LabelVolume(out, affine, seg_names, vol.path)
    meta = {**{k: v for k, v in conf.items()}, **counts, "n_calyces": len(calyces),
            "lumen_ml": float(sub.sum()) * voxel_ml,
            "timings_s": {"skeleton": round(t_skel, 2), "geodesic": round(t_geo, 2),
                          "total": round(time.perf_counter() - t0, 2)}}
    log.info("%s: %d calyces from %d terminal branches (%d stubs pruned, %d owning no lumen) "
             "in %.1f s: %s", name,
             len(calyces), counts["n_terminal_branches"], counts["n_pruned"], counts["n_empty"],
             meta["timings_s"]["total"],
             ", ".join(f"{c['label']}={c['name']} ({c['volume_ml']:.2f} mL)" for c in calyces))
    return CalyxLabelling(labelled, calyces, tree, meta)


def from_labels(vol: LabelVolume, mesh) -> CalyxLabelling:
    """The review view of a volume labelled by hand: its calyces (those of ``mesh``, a
    :class:`~calyxcheck.segmentation.CTMesh` built from ``vol``) and no centreline tree, so
    that the same ``.seg.nrrd``, calyx table and QA picture can be written for it."""
    spacing = vol.spacing_mm
    voxel_ml = float(np.prod(spacing)) / 1000.0
    affine = np.asarray(vol.affine, np.float64)
    calyces = []
    for c in mesh.calyces:
        ijk = np.argwhere(vol.labels == c["calyx_id"]).astype(np.float64)
        centre = ijk.mean(axis=0) @ affine[:3, :3].T + affine[:3, 3] if len(ijk) else \
            np.array([c["centroid_x_mm"], c["centroid_y_mm"], c["centroid_z_mm"]])
        calyces.append({"label": int(c["calyx_id"]), "name": c["name"], "centroid_mm": centre,
                        "volume_ml": len(ijk) * voxel_ml, "tip_mm": centre, "length_mm": float("nan")})
    names = {int(mesh.pelvis_label): vol.segment_names.get(int(mesh.pelvis_label), "pelvis")} \
        if mesh.pelvis_label and (vol.labels == mesh.pelvis_label).any() else {}
    names.update({c["label"]: c["name"] for c in calyces})
    labelled = LabelVolume(vol.labels, affine, names, vol.path)
    tree = CenterlineTree(np.zeros((0, 3)), np.zeros((0, 2), np.int64), np.zeros(0),
                          np.zeros(0, np.int32), -1)
    return CalyxLabelling(labelled, calyces, tree, {"calyx_labels": "given"})


def compare_labels(truth: np.ndarray, auto: np.ndarray, pelvis: int = PELVIS,
                   split_share: float = 0.2) -> dict:
    """Automatic calyx labels against true ones on the same voxel grid.

    Each true calyx (label > ``pelvis``) is matched to the automatic calyx that covers most of
    it. Returns ``n_true``, ``n_auto``, ``dice`` (true label -> Dice with its match), ``match``
    (true label -> automatic label or None), ``split`` (true calyces of which a second
    automatic calyx holds >= ``split_share``) and ``merged`` (true calyces whose match is also
    another true calyx's match).
    """
    t_ids = [int(x) for x in np.unique(truth) if x > pelvis]
    a_ids = [int(x) for x in np.unique(auto) if x > pelvis]
    sel = (truth > pelvis) | (auto > pelvis)
    tv, av = truth[sel], auto[sel]
    pairs, counts = np.unique(np.stack([tv, av]), axis=1, return_counts=True)
    overlap = {(int(a), int(b)): int(c) for (a, b), c in zip(pairs.T, counts)}
    size_t = {t: int((tv == t).sum()) for t in t_ids}
    size_a = {a: int((av == a).sum()) for a in a_ids}
    dice, match, split = {}, {}, []
    for t in t_ids:
        cover = {a: overlap.get((t, a), 0) for a in a_ids}
        best = max(cover, key=cover.get) if cover and max(cover.values()) > 0 else None
        match[t] = best
        dice[t] = 0.0 if best is None else 2 * cover[best] / (size_t[t] + size_a[best])
        if any(a != best and c >= split_share * size_t[t] for a, c in cover.items()):
            split.append(t)
    merged = sorted(t for t in t_ids if match[t] is not None
                    and sum(match[u] == match[t] for u in t_ids) > 1)
    return {"n_true": len(t_ids), "n_auto": len(a_ids), "dice": dice, "match": match,
            "split": split, "merged": merged}


# ----------------------------------------------------------------------------- writing
def write_seg_nrrd(labelling: CalyxLabelling, path: str | os.PathLike) -> Path:
    """Write the labelled volume as a 3D Slicer segmentation (``.seg.nrrd``), atomically.

    One layer, one segment per label (``pelvis`` = 1, then each calyx with its name and a
    colour of :data:`~calyxcheck.meshrender.CALYX_PALETTE`), the grid in LPS as Slicer writes
    it. Read back by :func:`calyxcheck.segmentation.read_label_volume`, it gives the same labels,
    names and RAS affine; edited in Slicer (segments renamed, split, merged or repainted) it is
    used as given.
    """
    import nrrd

    from .io import atomic_path
    from .meshrender import CALYX_PALETTE, PELVIS_RGB

    path = Path(path)
    vol = labelling.volume
    to_lps = np.diag([-1.0, -1.0, 1.0])
    dirs = (to_lps @ vol.affine[:3, :3]).T           # row a: index axis a's step, LPS mm
    origin = to_lps @ vol.affine[:3, 3]
    header = {"type": "unsigned char" if vol.labels.max() < 256 else "int",
              "dimension": 3, "space": "left-posterior-superior",
              "space directions": dirs, "space origin": origin,
              "kinds": ["domain"] * 3, "encoding": "gzip",
              "Segmentation_MasterRepresentation": "Binary labelmap",
              "Segmentation_ContainedRepresentationNames": "Binary labelmap|",
              "Segmentation_ReferenceImageExtentOffset": "0 0 0"}
    rgbs = {PELVIS: PELVIS_RGB, **{c["label"]: CALYX_PALETTE[i % len(CALYX_PALETTE)]
                                   for i, c in enumerate(labelling.calyces)}}
    for n, (lab, nm) in enumerate(sorted(vol.segment_names.items())):
        where = np.argwhere(vol.labels == lab)
        ext = " ".join(f"{a} {b}" for a, b in zip(where.min(axis=0), where.max(axis=0))) \
            if len(where) else "0 -1 0 -1 0 -1"
        header.update({f"Segment{n}_ID": f"Segment_{lab}", f"Segment{n}_Name": nm,
                       f"Segment{n}_NameAutoGenerated": "0",
                       f"Segment{n}_LabelValue": str(lab), f"Segment{n}_Layer": "0",
                       f"Segment{n}_Color": " ".join(f"{x / 255:.6g}" for x in rgbs.get(lab, PELVIS_RGB)),
                       f"Segment{n}_ColorAutoGenerated": "0", f"Segment{n}_Extent": ext,
                       f"Segment{n}_Tags": "Segmentation.Status:inprogress|"})
    data = vol.labels.astype(np.uint8 if header["type"] == "unsigned char" else np.int32)
    with atomic_path(path) as tmp:
        # pynrrd picks the format from the name; the temporary name keeps the suffix
        nrrd.write(str(tmp), data, header, index_order="F")
        _drop_write_time(tmp)
    return path


def _drop_write_time(path: Path) -> None:
    """Remove the ``# on <date> (GMT).`` comment pynrrd writes into a NRRD header, so that the
    same labels give the same bytes (a rerun of the workflow is compared byte for byte)."""
    raw = Path(path).read_bytes()
    end = raw.find(b"\n\n")                   # the header ends at the first empty line
    head = re.sub(rb"^# on [^\n]*\(GMT\)\.\n", b"", raw[:end + 1], count=1, flags=re.M)
    Path(path).write_bytes(head + raw[end + 1:])


def write_calyx_tsv(labelling: CalyxLabelling, path: str | os.PathLike,
                    n_vertices: dict[int, int] | None = None) -> Path:
    """Write the calyx table: ``label, name, centroid_x_mm, centroid_y_mm, centroid_z_mm,
    volume_ml, n_vertices`` (one row per calyx; ``n_vertices`` on the CT mesh when given, else
    empty). It is also a valid calyx table for ``phantoms.tsv``'s ``calyx_table`` column."""
    from .io import atomic_path

    path = Path(path)
    lines = ["label\tname\tcentroid_x_mm\tcentroid_y_mm\tcentroid_z_mm\tvolume_ml\tn_vertices"]
    for c in labelling.calyces:
        x, y, z = (float(v) for v in c["centroid_mm"])
        nv = "" if n_vertices is None else str(int(n_vertices.get(c["label"], 0)))
        lines.append(f"{c['label']}\t{c['name']}\t{x:.2f}\t{y:.2f}\t{z:.2f}\t{c['volume_ml']:.3f}\t{nv}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path


_VIEWS = {   # name: (viewing direction, image up), RAS
    "anterior": (np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0])),
    "lateral": (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])),
    "superior": (np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0])),
}


def qa_picture(labelling: CalyxLabelling, vertices: np.ndarray, faces: np.ndarray,
               vertex_labels: np.ndarray, path: str | os.PathLike, px: int = 420) -> Path:
    """Write the QA picture (PNG): the labelled mesh from the front (anterior), the side (from
    the patient's left, +x right of the kidney) and above, orthographic, one scale, each calyx
    coloured and numbered at its centroid, the centreline tree drawn over it, and a legend.

    ``vertices`` (n, 3) RAS mm, ``faces`` (m, 3), ``vertex_labels`` (n,): the CT mesh of
    :func:`calyxcheck.segmentation.build_ct_mesh` built from ``labelling.volume``.
    """
    import cv2

    from .io import atomic_write_image
    from .meshrender import CALYX_PALETTE, PELVIS_RGB
    from .visibility import MeshIndex

    ids = [c["label"] for c in labelling.calyces]
    index = MeshIndex.from_arrays(vertices, faces, vertex_labels, ids)
    rgb = {lab: CALYX_PALETTE[i % len(CALYX_PALETTE)] for i, lab in enumerate(ids)}
    face_lab = np.asarray(vertex_labels)[np.asarray(faces)[:, 0]]
    face_rgb = np.array([rgb.get(int(x), PELVIS_RGB) for x in face_lab], np.float64)
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    scale = (px - 40) / float(np.max(vertices.max(axis=0) - vertices.min(axis=0)))  # px per mm
    panels = []
    for view, (d, up) in _VIEWS.items():
        right = np.cross(d, up)
        ii, jj = np.mgrid[0:px, 0:px]
        pts = centre + ((jj.ravel() - px / 2) / scale)[:, None] * right \
            - ((ii.ravel() - px / 2) / scale)[:, None] * up - 500.0 * d
        face, _, _ = index.intersect(pts, np.broadcast_to(d, pts.shape))
        hit = face >= 0
        img = np.full((px * px, 3), 255.0)
        shade = 0.25 + 0.75 * np.abs(index.face_normals[face[hit]] @ d)
        img[hit] = face_rgb[face[hit]] * shade[:, None]
        img = np.ascontiguousarray(img.reshape(px, px, 3)[..., ::-1].clip(0, 255).astype(np.uint8))

        def uv(p: np.ndarray) -> np.ndarray:
            q = p - centre
            return np.stack([q @ right * scale + px / 2, -(q @ up) * scale + px / 2], -1)

        tv = uv(labelling.tree.vertices)
        for a, b in labelling.tree.edges:
            cv2.line(img, tuple(int(round(x)) for x in tv[a]), tuple(int(round(x)) for x in tv[b]),
                     (40, 40, 40), 1, cv2.LINE_AA)
        for c in labelling.calyces:
            u, v = (int(round(x)) for x in uv(np.asarray(c["centroid_mm"])))
            cv2.putText(img, str(c["label"]), (u - 6, v + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (0, 0, 0), 2, cv2.LINE_AA)
            cv2.putText(img, str(c["label"]), (u - 6, v + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(img, view, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
    rows = max(len(ids) + 2, 1)
    legend = np.full((max(px, 18 * rows + 16), 230, 3), 255, np.uint8)
    entries = [(PELVIS, "pelvis, ureter, major", PELVIS_RGB)] + \
        [(c["label"], c["name"], rgb[c["label"]]) for c in labelling.calyces]
    for k, (lab, nm, col) in enumerate(entries):
        y = 20 + 18 * k
        cv2.rectangle(legend, (8, y - 11), (20, y + 1), tuple(int(x) for x in col[::-1]), -1)
        cv2.putText(legend, f"{lab} {nm}", (26, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)
    h = max(px, legend.shape[0])
    panels = [np.pad(p, ((0, h - p.shape[0]), (0, 0), (0, 0)), constant_values=255) for p in panels]
    legend = np.pad(legend, ((0, h - legend.shape[0]), (0, 0), (0, 0)), constant_values=255)
    path = Path(path)
    atomic_write_image(path, np.concatenate([*panels, legend], axis=1))
    return path
