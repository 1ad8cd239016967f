"""CT-guided piecewise similarity correction of a reference SfM model (prototype).

A single similarity to CT cannot fix a model whose scale drifts along the trajectory, or one
with a "break": where the scope swings close past a ridge, tracks last 2–3 keyframes, and the
mapper continues with a piece displaced by tens of millimetres (the camera centre then jumps
~100× the median step between two consecutive keyframes). This module corrects such a model,
already mapped into CT by a global similarity, piece by piece against the CT wall:

1. **runs**: each video's registered keyframes, in frame order, cut where the camera centre
   steps more than ``jump_factor`` × the video's median step (a mapping break, not motion);
   a lone keyframe with such a step on both sides is one camera off the path, not two
   breaks: it is left out and deregistered;
2. **groups**: runs that share many 3D points (co-visibility) move together; the largest group
   (the *anchor*) is re-registered to the mesh on its own points by
   :func:`calyxcheck.registration.register_to_mesh` (its global search, thresholds loosened:
   the acceptance is reported, not enforced) when the input fit is poor;
3. **placement** of every other group, best first (each round every pending group is placed
   from what is placed so far, and the best fit to the wall is committed): a calyx piece alone fits into the wrong calyx equally well, so it is placed by the
   temporal continuity across its breaks (the keyframes on both sides of a break are a few mm
   apart in reality), or by the 3D points it shares with placed groups (one place in
   reality), plus the wall: rotation hypotheses about the anchors × a few scales, each
   refined by the anchored ICP below, scored by the median wall distance, the fraction of
   points outside the lumen and the anchor residual; breaks and shared points are tried
   apart and the better fit to the wall is kept. With ``runs_as_groups`` (set by register
   when the global similarity came from the longest run alone) every run is a group of its
   own. A small group (< ``min_points`` wall points) with no anchor is deregistered, and so
   is a run with fewer than ``min_points`` wall points of its own (nothing but its breaks
   would hold it);
4. **segments**: each run is split into overlapping windows of ``segment_keyframes``; each
   gets a similarity ``S_j`` (initialised from its group's, or from that scaled where the
   segment's points alone fit the wall markedly better at another scale), and all are refined
   jointly (Jacobi iterations) by weighted Umeyama on: closest wall points of the 3D points mainly seen
   by the segment (Cauchy weights, cut-off), the camera centres shared with overlapping segments
   (must map where the neighbour maps them), the centres across breaks (weaker), and a weak
   prior to the current transform;
5. **apply**: every image by a blend of its segments' similarities (triangular weights within
   the segment), every 3D point by the blend over the segments that observe it (weights: the
   observation counts), so that neighbouring pieces stay continuous; optionally a bundle
   adjustment with fixed intrinsics.

Ground truth is not used. Distances are in CT millimetres.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .io import merge_conf
from .registration import (
    RegistrationError,
    apply_similarity,
    raycasting_scene,
    register_to_mesh,
    similarity_parts,
    voxel_subsample,
)

logger = logging.getLogger(__name__)

DEFAULT_CONF = {
    "jump_factor": 20.0,            # a camera step this many median steps long is a break
    "segment_keyframes": 30,        # keyframes per segment
    "segment_overlap": 10,          # keyframes shared by consecutive segments of a run
    "group_share_fraction": 0.05,   # runs sharing this fraction of the smaller's points: a group
    "reregister_anchor": "auto",    # re-register the largest group: True | False | "auto"
    "reregister_below_fitness": 0.85,  # "auto": only if the input fit has a lower fitness ...
    "reregister_above_outside": 0.05,  # ... or a larger outside fraction
    "registration": {},             # overrides of registration.DEFAULT_CONF for that step
    "place_groups": True,           # place the other groups from their breaks + the wall
    # each run a group of its own, placed from its breaks or shared points (register sets it
    # where the global similarity came from the longest run alone)
    "runs_as_groups": False,
    "place_min_shared_points": 20,  # groups are placed from >= this many shared 3D points
    "min_run_keyframes": 30,        # with runs_as_groups: shorter runs are deregistered
    "place_scale_ratio": 1.2,       # placement scales: the anchor's correction ×/÷ this, and ×1
    "place_iterations": 10,         # anchored ICP iterations per cut-off and hypothesis
    "place_distances_mm": [8.0, 4.0, 2.0],  # coarse-to-fine cut-offs of the placement ICP
    "place_points": 800,            # points per placement hypothesis (random subset)
    "max_scale_change": 1.5,        # a placement hypothesis whose scale runs this far is dropped
    "iterations": 40,               # joint segment iterations (at most)
    "tolerance_mm": 0.002,          # ... stopping when no camera centre moves more than this
    # before those iterations, each segment fitted alone at other scales (_search_segment_scales)
    "segment_scales_search": True,
    "search_scale_factors": [1.25, 1.5, 0.8, 0.667],   # x the current scale, about its cameras
    "search_margin": 0.8,           # kept if its median wall distance < this x the unscaled one's
    "min_track": 3,                 # 3D points used against the wall: track length ...
    "max_error_px": 2.0,            # ... and reprojection error
    "voxel_mm": 0.5,                # points thinned to one per voxel (after the first mapping)
    "max_points_per_segment": 1500,  # and at most this many per segment (random subset)
    "robust_mm": 1.0,               # Cauchy scale of the wall residuals
    "max_distance_mm": 4.0,         # wall residuals beyond this get no weight
    "continuity_weight": 0.5,       # shared-camera pairs' total weight / the data weight
    "jump_weight": 0.2,             # break pairs' total weight / the data weight (per segment)
    "prior_weight": 0.05,           # prior pairs' total weight / the data weight
    "min_points": 20,               # segments with fewer wall points keep continuity + prior only
    "outside_margin_mm": 1.5,       # a point this far outside the wall is clearly outside
    "outside_weight_mm": 10.0,      # score penalty per unit outside fraction (placement)
    "anchor_weight_mm": 0.2,        # score penalty per mm of mean break residual (placement)
    "max_error_after_px": 8.0,      # observations reprojecting worse after the correction: cut
    "split_tracks": True,           # ... by re-placing the point (_split_track); False: delete it
    "split_min_observations": 4,    # ... if it keeps at least this many observations
    # A bundle adjustment afterwards undoes part of the correction: a full one re-drifts (demo
    # phantom-A camera error 0.195 -> 0.586 mm); a points-only one (poses fixed) slides the
    # poorly conditioned points along their rays (phantom-B chamfer 0.24 -> 0.50 mm,
    # Hausdorff99 2.0 -> 4.1 mm, for 2.1 -> 1.7 px reprojection). The blended points stay.
    "bundle_adjust": False,         # full bundle adjustment (intrinsics fixed)
    "ba_iterations": 50,
    "num_threads": 1,
    "seed": 0,
}


# ---------------------------------------------------------------------- small helpers
def weighted_umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least-squares similarity ``dst ≈ s R src + t`` as a (4, 4) matrix.

    Raises ValueError for fewer than 3 weighted pairs or degenerate (collinear) points.
    """
    src, dst, w = np.asarray(src, float), np.asarray(dst, float), np.asarray(w, float)
    keep = w > 0
    if keep.sum() < 3:
        raise ValueError("weighted_umeyama needs at least 3 pairs of positive weight")
    src, dst, w = src[keep], dst[keep], w[keep] / w[keep].sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    U, d, Vt = np.linalg.svd(cov)
    var_s = float(w @ np.sum(xs * xs, axis=1))
    if var_s <= 0.0 or d[1] <= 1e-9 * max(d[0], 1e-300):
        raise ValueError("weighted_umeyama: the points are collinear or coincident")
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = U @ np.diag(S) @ Vt
    s = float(np.sum(d * S) / var_s)
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


def _sim(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return T


class _Wall:
    """Closest-point and signed-distance queries on the CT mesh."""

    def __init__(self, vertices, faces):
        self.scene = raycasting_scene(vertices, faces)

    def closest(self, pts: np.ndarray) -> np.ndarray:
        q = o3d.core.Tensor(np.asarray(pts, np.float32))
        return self.scene.compute_closest_points(q)["points"].numpy().astype(float)

    def signed(self, pts: np.ndarray) -> np.ndarray:
        q = o3d.core.Tensor(np.asarray(pts, np.float32))
        return self.scene.compute_signed_distance(q).numpy().astype(float)


def _keyframe_rows(keyframes_table) -> list[dict]:
    if isinstance(keyframes_table, (str, bytes)) or hasattr(keyframes_table, "__fspath__"):
        import pyarrow.parquet as pq
        keyframes_table = pq.read_table(keyframes_table)
    if hasattr(keyframes_table, "to_pylist"):
        keyframes_table = keyframes_table.to_pylist()
    rows = list(keyframes_table)
    for r in rows[:1]:
        missing = {"video_id", "frame", "name"} - set(r)
        if missing:
            raise ValueError(f"keyframes table lacks the columns {sorted(missing)}")
    return rows


def _quality(wall: _Wall, pts: np.ndarray, conf: dict) -> dict:
    d = wall.signed(pts)
    return {"fitness": float(np.mean(np.abs(d) <= 1.0)),
            "median_distance_mm": float(np.median(np.abs(d))),
            "outside_fraction": float(np.mean(d > conf["outside_margin_mm"]))}


# ---------------------------------------------------------------------- structure
@dataclass
class _Structure:
    """A model's runs, breaks, segments and groups (:func:`_structure`); ids are ``rec``'s."""

    runs: list[list[int]]           # each video's keyframes between breaks, in frame order
    breaks: list[tuple[int, int]]   # (last image of a run, first of the next)
    spikes: list[int]               # lone keyframes off the path: left out, deregistered
    segments: list[list[int]]       # overlapping windows of the runs
    seg_run: list[int]              # segment -> its run
    img_segs: dict[int, list[tuple[int, float]]]   # image -> (segment, triangular weight)
    pids: list[int]                 # 3D points observed by some run
    obs: list[collections.Counter]  # per such point: observations per segment
    centre: dict[int, np.ndarray]   # image -> (3,) camera centre, model frame
    group_of_run: list[int]         # run -> its group (runs sharing enough points)
    n_groups: int
    run_points: collections.Counter  # run -> 3D points it observes

    def run_index(self, iid: int) -> int:
        """The run holding image ``iid``."""
        for k, run in enumerate(self.runs):
            if iid in run:
                return k
        raise KeyError(iid)


def _structure(rec, rows: list[dict], conf: dict) -> _Structure:
    """Runs, segments, groups, breaks and the point -> segment bookkeeping."""
    name2id = {img.name: iid for iid, img in rec.images.items() if img.has_pose}
    centre = {iid: np.asarray(rec.images[iid].projection_center(), float) for iid in name2id.values()}
    runs, breaks = [], []            # runs: list of image-id lists; breaks: (img_a, img_b)
    spikes = []                      # lone keyframes off the path: left out, deregistered
    videos = sorted({r["video_id"] for r in rows})
    for video in videos:
        vr = sorted((r for r in rows if r["video_id"] == video and r["name"] in name2id),
                    key=lambda r: r["frame"])
        ids = [name2id[r["name"]] for r in vr]
        if not ids:
            continue
        if len(ids) < 3:
            runs.append(ids)
            continue
        c = np.array([centre[i] for i in ids])
        step = np.linalg.norm(np.diff(c, axis=0), axis=1)
        med = float(np.median(step))
        bound = conf["jump_factor"] * max(med, 1e-12)
        # A keyframe with a jump on both sides (or at an end of the video, on its one side) is
        # one camera the mapper put off the path, not a break of the model: cut, it became a
        # run of its own and the run before it a piece held only by weak break terms (demo seed
        # 8, both phantoms: ref2's first 68 keyframes then slid 12-34 mm along the lumen). It is
        # left out of the runs, and deregistered by refine_piecewise.
        big = np.r_[True, step > bound, True]           # big[k]: jump before keyframe k
        lone = [k for k in range(len(ids)) if big[k] and big[k + 1]
                and (k in (0, len(ids) - 1) or np.linalg.norm(c[k + 1] - c[k - 1]) <= bound)]
        if lone and len(lone) < len(ids) - 2:
            spikes += [ids[k] for k in lone]
            drop = set(lone)
            ids = [i for k, i in enumerate(ids) if k not in drop]
            c = np.array([centre[i] for i in ids])
            step = np.linalg.norm(np.diff(c, axis=0), axis=1)
        cuts = np.where(step > bound)[0]
        bounds = [0, *(cuts + 1).tolist(), len(ids)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            runs.append(ids[a:b])
        breaks += [(ids[k], ids[k + 1]) for k in cuts.tolist()]
    run_of = {i: k for k, run in enumerate(runs) for i in run}

    # segments: overlapping windows of each run; member weights are triangular
    L, O = int(conf["segment_keyframes"]), int(conf["segment_overlap"])
    if L < 2 or not 0 <= O < L:
        raise ValueError(f"need segment_keyframes >= 2 and 0 <= segment_overlap < it, got {L}, {O}")
    segments, seg_run = [], []
    for k, run in enumerate(runs):
        n = len(run)
        if n <= L:
            starts = [0]
        else:
            m = int(math.ceil((n - L) / (L - O)))
            starts = np.round(np.linspace(0, n - L, m + 1)).astype(int).tolist()
        for a in starts:
            segments.append(run[a:a + L])
            seg_run.append(k)
    img_segs: dict[int, list[tuple[int, float]]] = collections.defaultdict(list)
    for j, seg in enumerate(segments):
        n = len(seg)
        for pos, iid in enumerate(seg):
            w = 1.0 - abs((pos + 0.5) / n - 0.5) * 2.0 + 1e-3   # triangular, > 0 at the ends
            img_segs[iid].append((j, w))

    # points: observation counts per segment (an image counts for each of its segments)
    pids, obs = [], []
    share = collections.Counter()
    run_pts = collections.Counter()
    for pid, p in rec.points3D.items():
        cnt = collections.Counter()
        rcnt = set()
        for el in p.track.elements:
            iid = el.image_id
            if iid not in run_of:
                continue
            rcnt.add(run_of[iid])
            for j, w in img_segs[iid]:
                cnt[j] += 1
        if not cnt:
            continue
        pids.append(pid)
        obs.append(cnt)
        for a in rcnt:
            run_pts[a] += 1
            for b in rcnt:
                if a < b:
                    share[(a, b)] += 1

    # groups: union-find over runs sharing enough points
    parent = list(range(len(runs)))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a
    for (a, b), n in share.items():
        if conf["runs_as_groups"]:      # every run placed on its own
            break
        if n >= conf["group_share_fraction"] * max(1, min(run_pts[a], run_pts[b])):
            parent[find(a)] = find(b)
    roots = sorted({find(k) for k in range(len(runs))})
    group_of_run = [roots.index(find(k)) for k in range(len(runs))]
    return _Structure(runs=runs, breaks=breaks, spikes=spikes, segments=segments, seg_run=seg_run,
                      img_segs=dict(img_segs), pids=pids, obs=obs, centre=centre,
                      group_of_run=group_of_run, n_groups=len(roots), run_points=run_pts)


# ---------------------------------------------------------------------- anchored ICP
def _anchored_icp(wall: _Wall, X: np.ndarray, T: np.ndarray, anchors_src: np.ndarray,
                  anchors_dst: np.ndarray, conf: dict, iterations: int,
                  distances: list[float] | None = None) -> np.ndarray | None:
    """ICP of the points X (current CT coords) with anchors (break camera centres, or shared 3D
    points: where the correction must map them), from the correction T; together the anchors
    weigh ``jump_weight`` x the wall term.
    None if the scale runs more than ``max_scale_change`` from the start (collapse)."""
    wa = float(conf["jump_weight"])
    s0 = similarity_parts(T)[0]
    cutoffs = [conf["max_distance_mm"]] if not distances else list(distances)
    for it in range(iterations * len(cutoffs)):
        cut = cutoffs[it // iterations]
        Y = apply_similarity(T, X)
        cp = wall.closest(Y)
        d = np.linalg.norm(Y - cp, axis=1)
        w = 1.0 / (1.0 + (d / max(conf["robust_mm"], cut / 4.0)) ** 2)
        w[d > cut] = 0.0
        src, dst, ww = [X], [cp], [w]
        if len(anchors_src):
            src.append(anchors_src)
            dst.append(anchors_dst)
            ww.append(np.full(len(anchors_src), wa * max(w.sum(), 1.0) / len(anchors_src)))
        try:
            T_new = weighted_umeyama(np.concatenate(src), np.concatenate(dst), np.concatenate(ww))
        except ValueError:
            break
        s, _, _ = similarity_parts(T_new)
        if not s0 / conf["max_scale_change"] < s < s0 * conf["max_scale_change"]:
            return None
        T = T_new
    return T


def _place_group(wall: _Wall, X: np.ndarray, anchors_src: np.ndarray, anchors_dst: np.ndarray,
                 T_init: np.ndarray, s_ref: float, conf: dict,
                 rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Best correction of one group from rotation hypotheses about its anchors (break camera
    centres, or shared 3D points)."""
    if len(X) > conf["place_points"]:
        X = X[rng.choice(len(X), int(conf["place_points"]), replace=False)]
    c_src = anchors_src.mean(axis=0)
    c_dst = anchors_dst.mean(axis=0)
    _, R0, _ = similarity_parts(T_init)
    rots = [np.eye(3)] + [G for G in Rotation.create_group("I").as_matrix()
                          if not np.allclose(G, np.eye(3))]
    r = float(conf["place_scale_ratio"])
    scales = [s_ref, s_ref * r, s_ref / r]
    best = None
    for G in rots:
        for s in scales:
            R = G @ R0
            T = _sim(s, R, c_dst - s * R @ c_src)
            T = _anchored_icp(wall, X, T, anchors_src, anchors_dst, conf,
                              int(conf["place_iterations"]), conf["place_distances_mm"])
            if T is None:
                continue
            Y = apply_similarity(T, X)
            q = _quality(wall, Y, conf)
            res = float(np.mean(np.linalg.norm(apply_similarity(T, anchors_src) - anchors_dst,
                                               axis=1)))
            score = (q["median_distance_mm"] + conf["outside_weight_mm"] * q["outside_fraction"]
                     + conf["anchor_weight_mm"] * res)
            if best is None or score < best[0]:
                best = (score, T, {**q, "anchor_residual_mm": res, "score": score})
    if best is None:
        return None, {"collapsed": True}
    # the winner, refined longer
    T = _anchored_icp(wall, X, best[1], anchors_src, anchors_dst, conf,
                      3 * int(conf["place_iterations"]))
    return (best[1] if T is None else T), best[2]


def _search_segment_scales(wall: _Wall, Xs: list[np.ndarray], T_seg: list[np.ndarray],
                           seg_cams: list[np.ndarray], conf: dict) -> dict:
    """Start a segment at another scale where that fits the wall markedly better (in place).

    The SfM model can shrink a stretch within a few keyframes (demo seed 6 phantom B, a calyx
    both reference videos visit once: ~1/1.5 of the scale elsewhere, consistent in itself).
    Started from the global similarity, the joint refinement then settles in a local minimum,
    scaling those segments *down* (0.80-0.94) where the truth needs 1.46-1.58, 3-6 mm off,
    although the right scale puts their points closer to the wall (0.11-0.14 against
    0.22-0.55 mm, median). So each segment's points are fitted alone (ICP with scale, the
    placement's cut-offs) from its current similarity scaled by each of
    ``search_scale_factors`` about its cameras' centroid; the best fit replaces the start when
    its median wall distance is below ``search_margin`` x that of the unscaled fit (or of the
    start, where the unscaled fit's scale ran away). The joint refinement then reconciles
    neighbours.

    Xs : per segment (n_j, 3) points, mm, in the model's frame; T_seg : per segment 4x4
    similarity; seg_cams : per segment (m_j, 3) camera centres. Returns a report:
    ``changed`` lists (segment, factor, median mm unscaled, median mm chosen).
    """
    empty = np.zeros((0, 3))
    changed = []
    for j, X in enumerate(Xs):
        if len(X) < conf["min_points"]:
            continue
        c = apply_similarity(T_seg[j], seg_cams[j]).mean(axis=0)
        fits = {}
        for f in [1.0] + [float(f) for f in conf["search_scale_factors"] if float(f) != 1.0]:
            T = _anchored_icp(wall, X, _sim(f, np.eye(3), c - f * c) @ T_seg[j], empty, empty,
                              conf, int(conf["place_iterations"]), conf["place_distances_mm"])
            if T is not None:
                fits[f] = (float(np.median(np.abs(wall.signed(apply_similarity(T, X))))), T)
        if not fits:
            continue
        # the unscaled fit, or the start itself where that fit's scale ran away
        ref = fits[1.0][0] if 1.0 in fits else float(
            np.median(np.abs(wall.signed(apply_similarity(T_seg[j], X)))))
        f = min(fits, key=lambda k: fits[k][0])
        if f != 1.0 and fits[f][0] < conf["search_margin"] * ref:
            T_seg[j] = fits[f][1]
            changed.append((j, f, round(ref, 3), round(fits[f][0], 3)))
    return {"n_changed": len(changed), "changed": changed}


# ---------------------------------------------------------------------- the stage
def largest_run_points(rec, keyframes_table, conf: dict | None = None) -> tuple[np.ndarray, int]:
    """The SfM points of the model's longest run (a stretch of one video between two breaks,
    :func:`refine_piecewise`'s structure): (n, 3) points, in the model's units, that at least
    half of their observations place in that run, and the run's keyframe count.

    A drifting model as a whole may fit the CT wall under no similarity (demo seed 0 phantom B:
    7 runs, 9 mm jumps at the breaks), while its longest run does (468 keyframes, cameras
    0.44 mm from the truth): a start for the piecewise correction, which places the rest."""
    conf = merge_conf(DEFAULT_CONF, conf, "refine")
    st = _structure(rec, _keyframe_rows(keyframes_table), conf)
    if not st.runs:
        return np.zeros((0, 3)), 0
    run = set(max(st.runs, key=len))
    pts = [p.xyz for p in rec.points3D.values()
           if 2 * sum(el.image_id in run for el in p.track.elements) >= p.track.length()]
    return np.asarray(pts, float).reshape(-1, 3), len(run)


@dataclass
class _Piecewise:
    """What the phases of :func:`refine_piecewise` share, filled in phase by phase.

    Image ids and 3D point ids are ``rec``'s; transforms are (4, 4) similarities from the
    input model's frame (CT mm after the global similarity) to the corrected one.
    """

    conf: dict
    rng: np.random.Generator
    wall: _Wall
    mesh_vertices: np.ndarray       # (m, 3) float, mm
    mesh_faces: np.ndarray          # (k, 3) int
    st: _Structure
    report: dict
    seg_group: list[int]            # segment -> its group
    # _wall_points
    good: set[int] = field(default_factory=set)     # point ids used against the wall
    xyz: dict[int, np.ndarray] = field(default_factory=dict)   # point id -> (3,), uncorrected
    Xs: list[np.ndarray] = field(default_factory=list)   # segment -> (n, 3) thinned wall points
    # _register_anchor
    gpts: dict[int, np.ndarray] = field(default_factory=dict)   # group -> (n, 3) wall points
    T_group: list[np.ndarray] = field(default_factory=list)     # group -> its correction
    anchor: int = -1                # the largest group
    s_ref: float = 1.0              # the anchor's correction's scale
    # _runs_without_wall, _place_groups: images deregistered
    unplaced: list[int] = field(default_factory=list)
    weak: set[int] = field(default_factory=set)     # those of runs without wall points
    # _refine_segments
    T_seg: list[np.ndarray] = field(default_factory=list)      # segment -> its correction

    @property
    def nseg(self) -> int:
        return len(self.st.segments)


def refine_piecewise(rec, mesh_vertices: np.ndarray, mesh_faces: np.ndarray, keyframes_table,
                     conf: dict | None = None):
    """Correct a CT-registered SfM model piecewise against the CT wall.

    Parameters
    ----------
    rec : pycolmap.Reconstruction
        The model already mapped into CT (mm) by a global similarity. Modified in place.
    mesh_vertices : (m, 3) float, mm
    mesh_faces : (k, 3) int
    keyframes_table : pyarrow.Table | list of dicts | path of a parquet
        With ``video_id``, ``frame``, ``name`` (the image names of ``rec``).
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF`.

    Returns
    -------
    rec : pycolmap.Reconstruction
        The same object, corrected.
    report : dict
        Structure (runs, breaks, groups, segments), the placement of each group, per-segment
        scales, iterations, wall quality before and after, run time.

    The phases, in order (the module docstring says what each does): :func:`_structure`,
    :func:`_wall_points`, :func:`_register_anchor`, :func:`_runs_without_wall`,
    :func:`_place_groups`, :func:`_refine_segments`, :func:`_apply_corrections`,
    :func:`_repair_points` and, with ``bundle_adjust``, :func:`_bundle_adjust`.
    """
    t0 = time.perf_counter()
    conf = merge_conf(DEFAULT_CONF, conf, "refine")
    st = _structure(rec, _keyframe_rows(keyframes_table), conf)
    nseg = len(st.segments)
    if nseg == 0:
        raise ValueError("no registered keyframe of the table is in the model")
    p = _Piecewise(conf=conf, rng=np.random.default_rng(int(conf["seed"])),
                   wall=_Wall(mesh_vertices, mesh_faces), mesh_vertices=mesh_vertices,
                   mesh_faces=mesh_faces, st=st, report={},
                   seg_group=[st.group_of_run[st.seg_run[j]] for j in range(nseg)])
    _wall_points(rec, p)
    _register_anchor(p)
    _runs_without_wall(p)
    if conf["place_groups"]:
        _place_groups(p)
    else:
        p.T_group = [p.T_group[p.anchor].copy() for _ in range(st.n_groups)]
    _refine_segments(p)
    _apply_corrections(rec, p)
    _repair_points(rec, p)
    if conf["bundle_adjust"]:
        _bundle_adjust(rec, p)
    report, before = p.report, p.report["before"]
    after_pts = np.array([rec.points3D[q].xyz for q in p.good
                          if q in p.xyz and rec.exists_point3D(q)]).reshape(-1, 3)
    report["after"] = _quality(p.wall, after_pts, conf)
    report["runtime_s"] = time.perf_counter() - t0
    logger.info("piecewise refinement: %d runs, %d breaks, %d lone keyframes left out, %d groups, "
                "%d segments, %d iterations; fitness %.3f -> %.3f, outside %.3f -> %.3f, %.1f s",
                report["n_runs"], report["n_breaks"], report["n_spikes"], report["n_groups"], nseg,
                report["iterations"], before["fitness"],
                report["after"]["fitness"], before["outside_fraction"],
                report["after"]["outside_fraction"], report["runtime_s"])
    return rec, report


def _wall_points(rec, p: _Piecewise) -> None:
    """The 3D points held against the wall: tracks of ``min_track`` or more within
    ``max_error_px``, each given to the segment that observes it most, thinned per segment to
    one per ``voxel_mm`` and at most ``max_points_per_segment`` (``p.good``, ``p.xyz``,
    ``p.Xs``); the wall quality before the correction and the structure go into the report."""
    conf, st = p.conf, p.st
    p.good = {pid for pid, pt in rec.points3D.items()
              if pt.track.length() >= conf["min_track"] and pt.error <= conf["max_error_px"]}
    p.xyz = {pid: np.asarray(rec.points3D[pid].xyz, float) for pid in st.pids}
    seg_pts: list[list[int]] = [[] for _ in range(p.nseg)]
    for pid, cnt in zip(st.pids, st.obs):
        if pid in p.good:
            seg_pts[cnt.most_common(1)[0][0]].append(pid)
    p.Xs = []
    for j in range(p.nseg):
        P = np.array([p.xyz[q] for q in seg_pts[j]]).reshape(-1, 3)
        if len(P):
            P = voxel_subsample(P, conf["voxel_mm"])
        if len(P) > conf["max_points_per_segment"]:
            P = P[p.rng.choice(len(P), int(conf["max_points_per_segment"]), replace=False)]
        p.Xs.append(P)
    all_good = np.array([p.xyz[q] for q in p.good if q in p.xyz]).reshape(-1, 3)
    p.report.update({"n_runs": len(st.runs), "run_lengths": [len(r) for r in st.runs],
                     "n_breaks": len(st.breaks), "n_spikes": len(st.spikes),
                     "n_groups": st.n_groups, "n_segments": p.nseg,
                     "before": _quality(p.wall, all_good, conf)})


def _register_anchor(p: _Piecewise) -> None:
    """Every group's correction starts as the identity; the largest group (the anchor) is
    registered to the mesh again on its own points where its input fit is poor
    (``reregister_anchor``), keeping the input's similarity if that fails."""
    conf, report = p.conf, p.report
    p.T_group = [np.eye(4) for _ in range(p.st.n_groups)]
    gpts = collections.defaultdict(list)
    for j in range(p.nseg):
        gpts[p.seg_group[j]].append(p.Xs[j])
    p.gpts = {g: np.concatenate(v) for g, v in gpts.items()}
    anchor = p.anchor = max(p.gpts, key=lambda g: len(p.gpts[g]))
    report["anchor_group"] = int(anchor)
    redo = conf["reregister_anchor"]
    q_anchor = _quality(p.wall, p.gpts[anchor], conf)
    if redo == "auto":
        redo = (q_anchor["fitness"] < conf["reregister_below_fitness"]
                or q_anchor["outside_fraction"] > conf["reregister_above_outside"])
    report["anchor_input_quality"] = q_anchor
    if redo:
        reg_conf = {"min_fitness": 0.0, "max_rmse_mm": 1e9, "max_outside_fraction": 1.0,
                    **conf["registration"]}
        try:
            res = register_to_mesh(p.gpts[anchor], p.mesh_vertices, p.mesh_faces, reg_conf,
                                   seed=int(conf["seed"]))
            p.T_group[anchor] = np.asarray(res["ct_from_sfm"], float)
            report["anchor_registration"] = {k: v for k, v in res.items() if k != "ct_from_sfm"}
        except RegistrationError as exc:   # keep the input's global similarity
            report["anchor_registration"] = {"error": str(exc)}
    p.s_ref = similarity_parts(p.T_group[anchor])[0]
    report["placement"] = {}


def _runs_without_wall(p: _Piecewise) -> None:
    """Deregister the runs with fewer than ``min_points`` wall points of their own (``p.weak``),
    unless no run has that many.

    Such a run gets no wall term in the joint refinement and shares no camera with another
    run: only its breaks -- where the model is wrong -- and the prior hold it, so it stays
    where the global similarity put it (paper seed 1 with mapping_stride 4: ref1's first two
    keyframes, 35 mm from the truth; their points are mostly the next run's)."""
    st = p.st
    run_wall = [0] * len(st.runs)
    for j in range(p.nseg):
        run_wall[st.seg_run[j]] += len(p.Xs[j])
    without = [k for k, n in enumerate(run_wall) if n < p.conf["min_points"]]
    if len(without) == len(run_wall):
        without = []
    for k in without:
        p.unplaced += st.runs[k]
    p.report["runs_without_wall_points"] = [len(st.runs[k]) for k in without]   # their keyframes
    p.weak = set(p.unplaced)


def _place_groups(p: _Piecewise) -> None:
    """Place every group but the anchor, best fit to the wall first, from its breaks to placed
    groups or the 3D points it shares with them (:func:`_place_group`); groups nothing
    connects take the anchor's correction, and are deregistered when too small to place."""
    conf, st, report, weak = p.conf, p.st, p.report, p.weak
    T_group, anchor, centre = p.T_group, p.anchor, st.centre
    placed = {anchor}
    # per good point: observations per group (a group's segments), for the shared-point anchors
    pt_groups = []
    for pid, cnt in zip(st.pids, st.obs):
        if pid not in p.good:
            continue
        gc = collections.Counter()
        for j, n in cnt.items():
            gc[p.seg_group[j]] += n
        if len(gc) > 1:
            pt_groups.append((p.xyz[pid], gc))
    pending = set(range(st.n_groups)) - placed
    if conf["runs_as_groups"]:
        # a short run alone fits the wall in the wrong place as well as in the right one
        # (demo seed 0 phantom A: ref2's last 13 keyframes, placed 6.9 mm off, and the break
        # terms then pulled the end of the run before them 3-9 mm off): deregistered
        for k, run in enumerate(st.runs):
            g = st.group_of_run[k]
            if len(run) < conf["min_run_keyframes"] and g != anchor:
                p.unplaced += [i for i in run if i not in weak]
                pending.discard(g)
                T_group[g] = T_group[anchor].copy()
                report["placement"][int(g)] = {"short_run_deregistered": len(run)}
    # group -> (anchors: counts and the placed groups they come from, wall score, kind, T, info)
    tried: dict[int, tuple] = {}
    while pending:
        # every pending group placed from what is placed now (again only where its
        # anchors changed); the best fit to the wall is kept first. Placed in a fixed order
        # instead, ref2's second run of demo seed 0 phantom A went before ref1's run at
        # the same calyx and, from its one break, 61 deg off, fitness 0.59
        for g in sorted(pending):
            if len(p.gpts.get(g, ())) < conf["min_points"]:
                continue
            b_src, b_dst, b_from = [], [], set()
            for a, b in st.breaks:
                if a in weak or b in weak:
                    continue
                ga = st.group_of_run[st.run_index(a)]
                gb = st.group_of_run[st.run_index(b)]
                for me, other, im_me, im_other in ((ga, gb, a, b), (gb, ga, b, a)):
                    if me == g and other in placed:
                        b_src.append(centre[im_me])
                        b_dst.append(apply_similarity(T_group[other], centre[im_other][None])[0])
                        b_from.add(other)
            # 3D points this group and a placed one both observe: one place in reality,
            # so the correction must map them where the placed group's does (ref2's runs
            # have no break to ref1's; demo seed 0 phantom B)
            p_src, p_dst, p_from = [], [], set()
            for x, gc in pt_groups:
                if g in gc:
                    h = max((h for h in gc if h in placed), key=lambda h: gc[h], default=None)
                    if h is not None:
                        p_src.append(x)
                        p_dst.append(apply_similarity(T_group[h], x[None])[0])
                        p_from.add(h)
            if len(p_src) < conf["place_min_shared_points"]:
                p_src, p_dst, p_from = [], [], set()
            # the same counts can come from other groups (a shared point goes to the placed
            # group that observes it most, which a newly placed group can be): placed again
            key = (len(b_src), len(p_src), frozenset(b_from), frozenset(p_from))
            if key[:2] == (0, 0) or (g in tried and tried[g][0] == key):
                continue
            if len(p_src) > conf["place_points"]:
                keep = p.rng.choice(len(p_src), int(conf["place_points"]), replace=False)
                p_src, p_dst = [p_src[k] for k in keep], [p_dst[k] for k in keep]
            # each kind of anchor on its own, the better fit to the wall kept: mixed, the
            # points seen across a break (the ones the mapper got wrong there) pulled ref1's
            # second run of demo seed 0 phantom B 40 % outside the lumen
            fits = []
            for kind, a_src, a_dst in (("breaks", b_src, b_dst), ("shared_points", p_src, p_dst)):
                if not a_src:
                    continue
                T, info = _place_group(p.wall, p.gpts[g], np.array(a_src), np.array(a_dst),
                                       T_group[anchor], p.s_ref, conf, p.rng)
                if T is not None:
                    fits.append((info["median_distance_mm"]
                                 + conf["outside_weight_mm"] * info["outside_fraction"], kind, T, info))
            if fits:
                score, kind, T, info = min(fits, key=lambda f: f[0])
                info = {**info, "wall_scores": {f[1]: round(f[0], 3) for f in fits}}
            else:              # every hypothesis collapsed: the anchor's correction
                score, kind, T, info = math.inf, None, T_group[anchor].copy(), {"collapsed": True}
            tried[g] = (key, score, kind, T, info)
        ready = [g for g in pending if g in tried]
        if not ready:      # unconnected groups: the anchor's correction
            for g in pending:
                T_group[g] = T_group[anchor].copy()
                report["placement"][int(g)] = {"unconnected": True}
                if len(p.gpts.get(g, ())) < conf["min_points"]:
                    # too few points to place and nothing to place them by (demo seed 0
                    # phantom B: a run of one keyframe, 224 mm off): deregistered
                    p.unplaced += [iid for k, run in enumerate(st.runs)
                                   if st.group_of_run[k] == g for iid in run if iid not in weak]
            break
        g = min(ready, key=lambda g: (tried[g][1], g))
        (n_b, n_p, _, _), _, kind, T, info = tried[g]
        T_group[g] = T
        report["placement"][int(g)] = {**info, "anchors": kind, "n_breaks": n_b,
                                       "n_shared_points": n_p, "order": len(placed) - 1,
                                       "scale": similarity_parts(T)[0]}
        placed.add(g)
        pending.discard(g)


def _refine_segments(p: _Piecewise) -> None:
    """Every segment's correction ``p.T_seg[j]``, started from its group's and refined jointly
    (Jacobi iterations of weighted Umeyama) on its wall points, the cameras it shares with
    overlapping segments, the cameras across its breaks and a weak prior."""
    conf, st, report = p.conf, p.st, p.report
    centre, img_segs, Xs, nseg = st.centre, st.img_segs, p.Xs, p.nseg
    T_seg = [p.T_group[p.seg_group[j]].copy() for j in range(nseg)]
    seg_cams = [np.array([centre[i] for i in seg]) for seg in st.segments]
    shared = [[] for _ in range(nseg)]          # (image id, other segment)
    for iid, lst in img_segs.items():
        for j, _ in lst:
            for k, _ in lst:
                if j != k:
                    shared[j].append((iid, k))
    brk = [[] for _ in range(nseg)]             # (my image, other image, its segments)
    gone = set(p.unplaced)
    for a, b in st.breaks:
        if a in gone or b in gone:
            continue
        for me, other in ((a, b), (b, a)):
            for j, _ in img_segs[me]:
                brk[j].append((me, other))
    if conf["segment_scales_search"]:
        report["segment_search"] = _search_segment_scales(p.wall, Xs, T_seg, seg_cams, conf)
    n_iter, moved = 0, math.inf
    for n_iter in range(1, int(conf["iterations"]) + 1):
        Y = [apply_similarity(T_seg[j], Xs[j]) for j in range(nseg)]
        sizes = [len(y) for y in Y]
        cp_all = p.wall.closest(np.concatenate(Y)) if sum(sizes) else np.zeros((0, 3))
        cps = np.split(cp_all, np.cumsum(sizes)[:-1])
        new = []
        for j in range(nseg):
            src, dst, ww = [], [], []
            wsum = 0.0
            if sizes[j] >= conf["min_points"]:
                d = np.linalg.norm(Y[j] - cps[j], axis=1)
                w = 1.0 / (1.0 + (d / conf["robust_mm"]) ** 2)
                w[d > conf["max_distance_mm"]] = 0.0
                src.append(Xs[j]); dst.append(cps[j]); ww.append(w)
                wsum = float(w.sum())
            base = max(wsum, 10.0)
            if shared[j]:
                cs = np.array([centre[i] for i, _ in shared[j]])
                ct = np.array([apply_similarity(T_seg[k], centre[i][None])[0] for i, k in shared[j]])
                src.append(cs); dst.append(ct)
                ww.append(np.full(len(cs), conf["continuity_weight"] * base / len(cs)))
            if brk[j] and conf["jump_weight"] > 0:
                cs, ct = [], []
                for me, other in brk[j]:
                    tgt = _blend_point(T_seg, img_segs[other], centre[other])
                    cs.append(centre[me]); ct.append(tgt)
                src.append(np.array(cs)); dst.append(np.array(ct))
                ww.append(np.full(len(cs), conf["jump_weight"] * base / len(cs)))
            P = Xs[j] if len(Xs[j]) >= 3 else seg_cams[j]
            src.append(P); dst.append(apply_similarity(T_seg[j], P))
            ww.append(np.full(len(P), conf["prior_weight"] * base / len(P)))
            try:
                T_new = weighted_umeyama(np.concatenate(src), np.concatenate(dst),
                                         np.concatenate(ww))
                s = similarity_parts(T_new)[0]
                if not 0.5 * p.s_ref < s < 2.0 * p.s_ref:
                    T_new = T_seg[j]
            except ValueError:
                T_new = T_seg[j]
            new.append(T_new)
        moved = max(float(np.max(np.linalg.norm(apply_similarity(new[j], seg_cams[j])
                                                - apply_similarity(T_seg[j], seg_cams[j]), axis=1)))
                    for j in range(nseg))
        T_seg = new
        if moved < conf["tolerance_mm"]:
            break
    p.T_seg = T_seg
    report["iterations"] = n_iter
    report["last_move_mm"] = moved
    report["segment_scales"] = [round(similarity_parts(T)[0], 4) for T in T_seg]


def _apply_corrections(rec, p: _Piecewise) -> None:
    """Deregister the lone and unplaceable keyframes; move every other image by the blend of
    its segments' corrections (triangular weights) and every 3D point by the blend over the
    segments of its majority's group that observe it (observation counts)."""
    import pycolmap

    st, T_seg = p.st, p.T_seg
    for iid in st.spikes + p.unplaced:  # off the path (_structure), or unplaceable
        rec.deregister_frame(rec.images[iid].frame_id)   # (points left on one image go too)
    p.report["n_unplaced"] = len(p.unplaced)
    gone = set(p.unplaced)
    for iid, lst in st.img_segs.items():
        if iid in gone:
            continue
        img = rec.images[iid]
        ws = np.array([w for _, w in lst])
        ws = ws / ws.sum()
        parts = [similarity_parts(T_seg[j]) for j, _ in lst]
        Rb = Rotation.from_matrix(np.array([q[1] for q in parts])).mean(weights=ws).as_matrix()
        c_new = sum(w * apply_similarity(T_seg[j], st.centre[iid][None])[0]
                    for (j, _), w in zip(lst, ws))
        cfw = img.cam_from_world()
        R_c = np.asarray(cfw.rotation.matrix())
        R_new = R_c @ Rb.T
        t_new = -R_new @ c_new
        img.frame.set_cam_from_world(img.camera_id,
                                     pycolmap.Rigid3d(pycolmap.Rotation3d(R_new), t_new))
    for pid, cnt in zip(st.pids, st.obs):
        if not rec.exists_point3D(pid):
            continue
        g = p.seg_group[cnt.most_common(1)[0][0]]      # blend within the majority's group only
        cnt = {j: n for j, n in cnt.items() if p.seg_group[j] == g}
        tot = sum(cnt.values())
        x = p.xyz[pid][None]
        rec.points3D[pid].xyz = sum(n * apply_similarity(T_seg[j], x)[0] for j, n in cnt.items()) / tot
    rec.update_point_3d_errors()


def _repair_points(rec, p: _Piecewise) -> None:
    """Points whose blend reprojects worse than ``max_error_after_px`` on some observations:
    re-placed by one observing segment's correction (:func:`_split_track`), or deleted.

    Such points are seen across a break, or by segments whose corrections disagree there.
    Deleting them all emptied whole stretches of demo seed 3 phantom B (2-17 of 160-420 points
    left in some keyframes), where query frames then found no match. Instead the point is put
    where one observing segment's correction maps it, the one that keeps most observations
    within the bound, and the others are cut from its track; a point no segment can place on
    ``split_min_observations`` of them goes."""
    conf, st, report = p.conf, p.st, p.report
    thr = float(conf["max_error_after_px"])
    bad = [k for k, pid in enumerate(st.pids)
           if rec.exists_point3D(pid) and not rec.points3D[pid].error <= thr]
    n_split = n_dropped = n_deleted = 0
    for k in bad:
        pid = st.pids[k]
        cut = (_split_track(rec, pid, [p.T_seg[j] for j in st.obs[k]], p.xyz[pid], thr,
                            int(conf["split_min_observations"]))
               if conf["split_tracks"] else None)
        if cut is not None:
            n_split += 1
            n_dropped += cut
        else:
            rec.delete_point3D(pid)
            n_deleted += 1
    rec.update_point_3d_errors()
    report["n_points_checked"] = len(st.pids)
    report["n_points_inconsistent"] = len(bad)
    report["n_points_split"] = n_split
    report["n_observations_dropped"] = n_dropped
    report["n_points_deleted"] = n_deleted
    report["reprojection_px_after_correction"] = float(rec.compute_mean_reprojection_error())


def _bundle_adjust(rec, p: _Piecewise) -> None:
    """A full bundle adjustment with the intrinsics fixed (``ba_iterations``, ``num_threads``)."""
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = False
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.solver_options.max_num_iterations = int(p.conf["ba_iterations"])
    opts.ceres.solver_options.num_threads = int(p.conf["num_threads"])
    pycolmap.bundle_adjustment(rec, opts)
    rec.update_point_3d_errors()
    p.report["reprojection_px_after_ba"] = float(rec.compute_mean_reprojection_error())


def _split_track(rec, pid: int, transforms: list[np.ndarray], x: np.ndarray,
                 thr_px: float, min_kept: int = 4) -> int | None:
    """Re-place one inconsistent 3D point by the correction of one of its observing segments.

    Each similarity of ``transforms`` (the observing segments' ``S_j``, (4, 4)) maps the
    point's uncorrected position ``x`` (3,); the one under which most observations reproject
    within ``thr_px`` (ties: the smaller summed error) wins if it keeps at least ``min_kept``
    (and 2). The point is moved there and its other observations are cut from the track.

    Returns the number of observations cut (0 when one segment's correction alone fits them
    all), or None with nothing changed when no transform keeps enough; the caller then
    deletes the point.
    """
    track = [(el.image_id, el.point2D_idx) for el in rec.points3D[pid].track.elements]
    xy = np.array([rec.images[i].points2D[j].xy for i, j in track])
    best = None
    for T in {id(T): T for T in transforms}.values():
        y = apply_similarity(T, x[None])[0]
        err = np.full(len(track), np.inf)
        for k, (i, _) in enumerate(track):
            img = rec.images[i]
            xc = img.cam_from_world() * y
            if xc[2] > 0:
                proj = rec.cameras[img.camera_id].img_from_cam(xc)
                if proj is not None:
                    err[k] = float(np.linalg.norm(np.asarray(proj) - xy[k]))
        ok = err <= thr_px
        key = (int(ok.sum()), -float(err[ok].sum()))
        if best is None or key > best[0]:
            best = (key, y, ok)
    if best is None or best[0][0] < max(2, min_kept):
        return None
    _, y, ok = best
    rec.points3D[pid].xyz = y
    for (i, j), keep in zip(track, ok):
        if not keep:
            rec.delete_observation(i, j)
    return int((~ok).sum())


def _blend_point(T_seg: list[np.ndarray], segs: list[tuple[int, float]], x: np.ndarray) -> np.ndarray:
    ws = np.array([w for _, w in segs])
    ws = ws / ws.sum()
    return sum(w * apply_similarity(T_seg[j], x[None])[0] for (j, _), w in zip(segs, ws))
