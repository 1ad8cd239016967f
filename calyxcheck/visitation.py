"""Stage 'visitation': per-frame visibility -> per calyx, was it explored?

For one query video and every calyx of the phantom (``calyces.parquet``):

``score``
    ``|union over the video of the calyx's seen vertices| / n_vertices`` (the paper's visitation
    score, 0..1).
``dwell_s``
    Time the calyx was *in view*: a localized frame counts when it saw at least
    ``min_view_share`` of the calyx's vertices (``n_seen / n_vertices``), and each such frame
    contributes one frame interval -- the median time step between consecutive frames of the
    poses table (every kept frame, localized or not), so gaps left by frames that could not be
    localized are not counted as viewing time.
``first_seen_s``
    Time of the first frame in which the calyx was in view (same rule as dwell); null when it
    never was. From the pelvis a single frame can see 20-30 % of a calyx the scope never
    entered, so ``min_view_share`` is 0.1 by default.
``n_frames_in_view``
    The number of frames counted in ``dwell_s``.
``inside_s``
    Time the scope tip was *inside* the calyx: the localized frames whose camera centre the
    visibility stage found enclosed by the calyx's wall (``camera_inside``), one frame
    interval each, as for ``dwell_s``.
``near_score``
    The score counting only the vertices seen from close range: ``|union of near_vertices| /
    n_vertices``, where the visibility stage's ``near_vertices`` are the seen vertices within
    ``near_mm`` (10 mm) of the camera centre.
``visited``
    ``score > vs_thd``, and in ``mode="near"`` (default) also ``near_score >=
    min_near_score``; in ``mode="inside"`` also ``inside_s >= min_inside_s`` instead, in
    ``mode="dwell"`` ``dwell_s >= min_dwell_s``. The paper's rule (``mode="paper"``) is the
    score alone; its main failure was a brief glance into a calyx, which the human annotators
    marked missed, counted as a visit, and it proposed the scope's trajectory as the remedy.
    Time *in view* does not separate the two on every cohort (demo seed 3: glances in view up
    to 3.7 s, visits as little as 1.8 s). Time *inside* does in calyces behind a narrow
    infundibulum, but not where a calyx opens wider than the branch it drains into (a scope at
    its mouth is already "inside") or where the calyx is a shallow cup (a scope exploring it
    stays at the mouth). A calyx explored was seen close up; one glanced at was seen from its
    mouth, its far wall 10-25 mm away (docs/tuning.md gives the figures).

With ``use_interpolated=False`` the frames whose pose the localization interpolated (rather
than estimated) are left out of all of the above.

Output ``visitation/{video}.parquet`` (:data:`VISITATION_SCHEMA`): one row per calyx, in the
order of ``calyces.parquet``: ``video_id`` (string), ``calyx_id`` (int32), ``calyx_name``
(string), ``n_vertices`` (int64), ``score`` (float64), ``dwell_s`` (float64), ``first_seen_s``
(float64, null when never in view), ``n_frames_in_view`` (int32), ``visited`` (bool),
``inside_s`` (float64), ``near_score`` (float64). Schema
metadata (JSON values): ``conf``, ``frame_interval_s``, ``n_frames``, ``n_frames_used``,
``visibility``, ``poses``, ``calyces``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .io import atomic_write_parquet, merge_conf
from .tables import (
    VISIBILITY_SCHEMA,
    VISITATION_SCHEMA,
    check_poses,
    read_parquet,
    require_columns,
)

__all__ = [
    "DEFAULT_CONF",
    "VISITATION_SCHEMA",
    "add_arguments",
    "classify",
    "frame_interval_s",
    "visitation_main",
    "run",
    "visitation_table",
]

logger = logging.getLogger(__name__)

DEFAULT_CONF = {
    "vs_thd": 0.45,            # visited when the score is above this (the paper's mean VS_thd)
    # a frame has the calyx in view when it sees this share of it; with 0.05 every calyx seen
    # from the pelvis was "in view" for >= 1.5 s and the dwell rule caught nothing
    "min_view_share": 0.1,
    # mode "dwell": also in view at least this long, s. On ground-truth poses of the demo
    # cohort (8 videos, 40 annotated calyces) glances were in view <= 2.07 s and visits
    # >= 3.07 s at share 0.1; 2.5 s is the middle of that gap. Threshold calibration should
    # learn it from a lab's own annotations.
    "min_dwell_s": 2.5,
    # mode "inside": also inside the calyx at least this long, s. On demo seeds 1 and 3 (88
    # annotated calyces, localized poses) glances had <= 0.33 s inside, visits >= 1.0 s.
    "min_inside_s": 0.7,
    # mode "near": also seen this share of the calyx from within the visibility stage's
    # near_mm. On five generated cohorts (252 annotated calyces: demo seed 7 and the varied
    # kidneys of seeds 101, 103, 104, and one in the real pcnl segmentation) visits' 5th
    # percentile was 0.85 and no glance or skip reached 0.51; 0.55-0.75 all gave 249/252.
    "min_near_score": 0.65,
    # "paper": score only; "dwell": score and time in view; "inside": score and time inside;
    # "near": score and share seen close up
    "mode": "near",
    "use_interpolated": True,  # count frames whose pose was interpolated by the localization
}
_MODES = ("paper", "dwell", "inside", "near")

def classify(scores, dwell, conf: dict | None = None, inside=None, near=None) -> np.ndarray:
    """Visited or missed, from visitation scores, dwell times and times inside.

    Parameters
    ----------
    scores : (n,) float
        Visitation scores, 0..1.
    dwell : (n,) float
        Dwell times (in view), s; used in mode "dwell".
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF` (``vs_thd``, ``min_dwell_s``, ``min_inside_s``,
        ``mode`` are used), so that threshold calibration can call it with candidate
        thresholds.
    inside : (n,) float, optional
        Times inside the calyx, s; needed in mode "inside".
    near : (n,) float, optional
        Near scores (share seen close up, 0..1); needed in mode "near".

    Returns
    -------
    (n,) bool
        ``scores > vs_thd``, and ``dwell >= min_dwell_s`` too in mode "dwell",
        ``inside >= min_inside_s`` in mode "inside", ``near >= min_near_score`` in mode
        "near".
    """
    conf = merge_conf(DEFAULT_CONF, conf, "visitation")
    if conf["mode"] not in _MODES:
        raise ValueError(f"visitation mode must be one of {', '.join(_MODES)}, got "
                         f"{conf['mode']!r}")
    scores = np.asarray(scores, np.float64)
    visited = scores > float(conf["vs_thd"])
    if conf["mode"] == "dwell":
        dwell = np.broadcast_to(np.asarray(dwell, np.float64), scores.shape)
        visited &= dwell >= float(conf["min_dwell_s"])
    elif conf["mode"] == "inside":
        if inside is None:
            raise ValueError("visitation mode 'inside' needs the times inside each calyx")
        inside = np.broadcast_to(np.asarray(inside, np.float64), scores.shape)
        visited &= inside >= float(conf["min_inside_s"])
    elif conf["mode"] == "near":
        if near is None:
            raise ValueError("visitation mode 'near' needs the near scores of each calyx")
        near = np.broadcast_to(np.asarray(near, np.float64), scores.shape)
        visited &= near >= float(conf["min_near_score"])
    return visited


def frame_interval_s(poses: pa.Table) -> float:
    """Median time step (s) between consecutive frames of a poses table; 0 with < 2 frames."""
    t = np.unique(poses["t_s"].to_numpy(zero_copy_only=False).astype(np.float64))
    if len(t) < 2:
        return 0.0
    return float(np.median(np.diff(t)))


def _check_visibility(vis: pa.Table, name) -> pa.Table:
    # columns added after the first release: their absence means an older visibility stage
    for late in ("camera_inside", "near_vertices"):
        if late not in vis.column_names and {"frame", "calyx_id", "vertices"} <= set(
                vis.column_names):
            raise ValueError(f"{name}: no column {late!r}: it was written by an older version "
                             "of the visibility stage; run that stage again (remove the file, "
                             "or snakemake --forcerun visibility)")
    require_columns(vis, VISIBILITY_SCHEMA.names, name)
    try:
        return pa.table({f.name: vis[f.name].cast(f.type) for f in VISIBILITY_SCHEMA})
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
        raise ValueError(f"{name}: a column does not have the visibility contract's type "
                         f"({VISIBILITY_SCHEMA}): {e}") from None


def visitation_table(visibility: pa.Table, poses: pa.Table, calyces: pa.Table, video_id: str,
                     conf: dict | None = None, *, names: dict | None = None) -> pa.Table:
    """Score every calyx of one video (see the module docstring).

    Parameters
    ----------
    visibility : pyarrow.Table
        The video's visibility table (:data:`calyxcheck.tables.VISIBILITY_SCHEMA`).
    poses : pyarrow.Table
        The video's poses table (for the frame interval).
    calyces : pyarrow.Table
        ``calyces.parquet`` of the phantom (``calyx_id``, ``name``, ``n_vertices``).
    video_id : str
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF`.
    names : dict, optional
        ``{"visibility", "poses", "calyces"}`` -> file names, for messages and metadata.

    Returns
    -------
    pyarrow.Table
        :data:`VISITATION_SCHEMA`, one row per calyx, with metadata.
    """
    conf = merge_conf(DEFAULT_CONF, conf, "visitation")
    if conf["mode"] not in _MODES:
        raise ValueError(f"visitation mode must be one of {', '.join(_MODES)}, got "
                         f"{conf['mode']!r}")
    names = {"visibility": "visibility table", "poses": "poses table",
             "calyces": "calyx table", **(names or {})}
    visibility = _check_visibility(visibility, names["visibility"])
    poses = check_poses(poses, names["poses"])
    require_columns(calyces, ["calyx_id", "name", "n_vertices"], names["calyces"])
    ids = calyces["calyx_id"].to_numpy(zero_copy_only=False).astype(np.int32)
    cal_names = [str(s) for s in calyces["name"].to_pylist()]
    n_vert = calyces["n_vertices"].to_numpy(zero_copy_only=False).astype(np.int64)
    if (n_vert <= 0).any():
        # a label so small that the mesh kept no vertex of it: it can never be seen
        logger.warning("%s: calyx id(s) %s have no mesh vertices; they score 0", names["calyces"],
                       ids[n_vert <= 0].tolist())

    vis_ids = visibility["calyx_id"].to_numpy(zero_copy_only=False)
    unknown = sorted(set(np.unique(vis_ids).tolist()) - set(ids.tolist()))
    if unknown:
        raise ValueError(f"{names['visibility']}: calyx id(s) {unknown} are not in "
                         f"{names['calyces']}: the visibility was computed on another mesh")
    stray = np.setdiff1d(visibility["frame"].to_numpy(zero_copy_only=False),
                         poses["frame"].to_numpy(zero_copy_only=False))
    if len(stray):
        raise ValueError(f"{names['visibility']}: frame(s) {stray[:5].tolist()} are not in "
                         f"{names['poses']}: the visibility was computed from other poses")
    dt = frame_interval_s(poses)
    if poses.num_rows < 2:
        logger.warning("%s: fewer than two frames; every dwell time is 0", names["poses"])
    if not conf["use_interpolated"]:
        keep = ~visibility["interpolated"].fill_null(False).to_numpy(zero_copy_only=False)
        visibility = visibility.filter(pa.array(keep))
        vis_ids = visibility["calyx_id"].to_numpy(zero_copy_only=False)
    frames_used = len(np.unique(visibility["frame"].to_numpy(zero_copy_only=False)))
    t_s = visibility["t_s"].to_numpy(zero_copy_only=False)
    n_seen = visibility["n_seen"].to_numpy(zero_copy_only=False)
    cam_inside = visibility["camera_inside"].fill_null(False).to_numpy(zero_copy_only=False)
    vertices = visibility["vertices"]
    near_vertices = visibility["near_vertices"]

    score = np.zeros(len(ids))
    dwell = np.zeros(len(ids))
    inside = np.zeros(len(ids))
    near = np.zeros(len(ids))
    n_in_view = np.zeros(len(ids), np.int32)
    first: list[float | None] = [None] * len(ids)
    for k, (cid, nv) in enumerate(zip(ids, n_vert)):
        rows = np.nonzero(vis_ids == cid)[0]
        if len(rows) == 0 or nv <= 0:
            continue
        take = pa.array(rows)
        score[k] = len(np.unique(pc.list_flatten(vertices.take(take)).to_numpy())) / nv
        near[k] = len(np.unique(pc.list_flatten(near_vertices.take(take)).to_numpy())) / nv
        inside[k] = int(cam_inside[rows].sum()) * dt
        in_view = rows[n_seen[rows] / nv >= float(conf["min_view_share"])]
        n_in_view[k] = len(in_view)
        dwell[k] = len(in_view) * dt
        if len(in_view):
            first[k] = float(t_s[in_view].min())
    if (score > 1.0 + 1e-9).any():
        k = int(np.argmax(score))
        raise ValueError(f"{names['visibility']}: calyx {int(ids[k])} has more distinct seen "
                         f"vertices than {names['calyces']} gives it ({n_vert[k]}): the files "
                         "come from different meshes")
    visited = classify(score, dwell, conf, inside, near)
    meta = {"conf": conf, "frame_interval_s": dt, "n_frames": int(poses.num_rows),
            "n_frames_used": int(frames_used), **{k: str(v) for k, v in names.items()}}
    arrays = [pa.array([str(video_id)] * len(ids), pa.string()), pa.array(ids, pa.int32()),
              pa.array(cal_names, pa.string()), pa.array(n_vert, pa.int64()),
              pa.array(score, pa.float64()), pa.array(dwell, pa.float64()),
              pa.array(first, pa.float64()), pa.array(n_in_view, pa.int32()),
              pa.array(visited, pa.bool_()), pa.array(inside, pa.float64()),
              pa.array(near, pa.float64())]
    schema = VISITATION_SCHEMA.with_metadata({k: json.dumps(v) for k, v in meta.items()})
    return pa.Table.from_arrays(arrays, schema=schema)


def visitation_main(visibility_parquet: str | os.PathLike, poses_parquet: str | os.PathLike,
                    calyces_parquet: str | os.PathLike, video_id: str, out_parquet: str | os.PathLike,
                    conf: dict | None = None, thresholds_json: str | os.PathLike | None = None) -> pa.Table:
    """Run the stage for one video: read the three tables, score, write ``out_parquet``.

    Parameters
    ----------
    visibility_parquet : path-like
        ``visibility/{video}.parquet``.
    poses_parquet : path-like
        ``poses/{video}.parquet``.
    calyces_parquet : path-like
        The phantom's ``calyces.parquet``.
    video_id : str
    out_parquet : path-like
        ``visitation/{video}.parquet``, written atomically.
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF` (the workflow passes config ``visitation``).
        ``vs_thd: "auto"`` takes the threshold from ``thresholds_json``.
    thresholds_json : path-like, optional
        ``thresholds.json`` of the threshold calibration (:mod:`calyxcheck.thresholds`).

    Returns
    -------
    pyarrow.Table
        What was written.
    """
    conf = dict(conf or {})
    if conf.get("vs_thd") == "auto":
        if thresholds_json is None:
            raise ValueError("visitation vs_thd is 'auto' but no thresholds.json was given (the "
                             "threshold calibration needs an annotation sheet)")
        conf["vs_thd"] = float(json.loads(Path(thresholds_json).read_text())["vs_thd"])
        logger.info("vs_thd %.3f from %s", conf["vs_thd"], thresholds_json)
    visibility_parquet, poses_parquet, calyces_parquet = (
        Path(p) for p in (visibility_parquet, poses_parquet, calyces_parquet))
    vis = read_parquet(visibility_parquet, "visibility table")
    poses = read_parquet(poses_parquet, "poses table")
    calyces = read_parquet(calyces_parquet, "calyx table")
    table = visitation_table(vis, poses, calyces, video_id, conf,
                             names={"visibility": visibility_parquet, "poses": poses_parquet,
                                    "calyces": calyces_parquet})
    atomic_write_parquet(table, out_parquet)
    visited = table["visited"].to_pylist()
    logger.info("wrote %s: %d of %d calyces visited (%s)", out_parquet, sum(visited),
                len(visited), ", ".join(f"{n}={s:.2f}" for n, s in
                                        zip(table["calyx_name"].to_pylist(),
                                            table["score"].to_pylist())))
    return table


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``calyxcheck visitation``."""
    p.add_argument("visibility", type=Path, help="visibility parquet of the video")
    p.add_argument("--poses", type=Path, required=True, help="poses parquet of the video")
    p.add_argument("--calyces", type=Path, required=True, help="calyces.parquet of the phantom")
    p.add_argument("--video-id", required=True)
    p.add_argument("--out", type=Path, required=True, help="output visitation parquet")
    p.add_argument("--vs-thd", type=float, default=DEFAULT_CONF["vs_thd"])
    p.add_argument("--min-view-share", type=float, default=DEFAULT_CONF["min_view_share"])
    p.add_argument("--min-dwell-s", type=float, default=DEFAULT_CONF["min_dwell_s"])
    p.add_argument("--min-inside-s", type=float, default=DEFAULT_CONF["min_inside_s"])
    p.add_argument("--min-near-score", type=float, default=DEFAULT_CONF["min_near_score"])
    p.add_argument("--mode", choices=list(_MODES), default=DEFAULT_CONF["mode"])
    p.add_argument("--no-interpolated", action="store_true",
                   help="leave out frames whose pose was interpolated")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``calyxcheck visitation`` from parsed :func:`add_arguments` arguments."""
    conf = {"vs_thd": args.vs_thd, "min_view_share": args.min_view_share,
            "min_dwell_s": args.min_dwell_s, "min_inside_s": args.min_inside_s,
            "min_near_score": args.min_near_score, "mode": args.mode,
            "use_interpolated": not args.no_interpolated}
    table = visitation_main(args.visibility, args.poses, args.calyces, args.video_id, args.out, conf)
    for row in table.to_pylist():
        print(f"{row['calyx_name']}: score {row['score']:.2f}, dwell {row['dwell_s']:.1f} s, "
              f"{'visited' if row['visited'] else 'missed'}")
    return 0
