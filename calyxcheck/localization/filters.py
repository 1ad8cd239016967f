"""The filters that judge a poses table (:data:`calyxcheck.tables.POSES_SCHEMA`) as a whole or
pose by pose: the speed limit, the lumen, isolated runs, the bridging of short gaps, and the
table's summary. Pure functions of the table (and of an inside-the-lumen test); nothing is
invented: a rejected pose becomes NaN with its ``reason``.

Units: millimetres and seconds.
"""

from __future__ import annotations

import itertools
import json
import logging

import numpy as np
import pyarrow as pa
from scipy.spatial.transform import Rotation, Slerp

from ..camera import camera_center, pose_to_qt, qt_to_pose
from ..tables import POSES_SCHEMA, QT_COLUMNS
from .settings import InsideFn, make_conf, META_KEY, REASONS

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------- spatio-temporal filters
def speed_limit_mm(dt_s: float | np.ndarray, max_speed_mm_s: float = 135.0,
                   floor_mm: float = 2.0) -> float | np.ndarray:
    """Largest plausible camera displacement (mm) over ``dt_s`` seconds: ``v_max |dt| + floor``."""
    return max_speed_mm_s * np.abs(dt_s) + floor_mm


def too_fast(centre_mm: np.ndarray, t_s: float, last_centre_mm: np.ndarray | None,
             last_t_s: float | None, max_speed_mm_s: float = 135.0, floor_mm: float = 2.0) -> bool:
    """Whether a camera centre (3,) mm at ``t_s`` is farther from the last accepted one than the
    speed limit allows (:func:`speed_limit_mm`). False when there is no last accepted pose."""
    if last_centre_mm is None or last_t_s is None:
        return False
    dist = float(np.linalg.norm(np.asarray(centre_mm, float) - np.asarray(last_centre_mm, float)))
    return dist > speed_limit_mm(t_s - last_t_s, max_speed_mm_s, floor_mm)


def outside_mesh(centres_mm: np.ndarray, inside: InsideFn | None) -> np.ndarray:
    """(n, 3) or (3,) camera centres, mm -> (n,) bool, True where ``inside`` says outside.

    ``inside`` maps (n, 3) points to (n,) bool (e.g.
    :meth:`calyxcheck.visibility.MeshIndex.inside`); None accepts everything.
    """
    c = np.atleast_2d(np.asarray(centres_mm, np.float64))
    if inside is None:
        return np.zeros(len(c), bool)
    ok = np.asarray(inside(c), bool).reshape(-1)
    if ok.shape != (len(c),):
        raise ValueError(f"inside() returned shape {ok.shape} for {len(c)} points")
    return ~ok


def filter_poses(table: pa.Table, inside: InsideFn | None = None, max_speed_mm_s: float = 135.0,
                 floor_mm: float = 2.0) -> pa.Table:
    """Apply the two spatio-temporal filters to a poses table, in time order.

    A localized row whose camera centre is outside the mesh becomes ``outside_mesh``; one farther
    from the last *accepted* row than the speed limit becomes ``too_fast``. Rejected rows get
    NaN poses (their ``n_inliers`` is kept). This is what :func:`localize_video` does online; it
    is here for tables from elsewhere and for tests. Interpolated rows are left as they are.
    """
    order = np.argsort(table["t_s"].to_numpy(), kind="stable")
    cols = _columns(table)
    last_c = last_t = None
    for i in order:
        if not cols["localized"][i] or cols["interpolated"][i]:
            continue
        R, t = qt_to_pose(np.array([cols[k][i] for k in QT_COLUMNS]))
        c = camera_center(R[0], t[0])
        reason = None
        if outside_mesh(c, inside)[0]:
            reason = "outside_mesh"
        elif too_fast(c, cols["t_s"][i], last_c, last_t, max_speed_mm_s, floor_mm):
            reason = "too_fast"
        if reason is None:
            last_c, last_t = c, cols["t_s"][i]
        else:
            _reject(cols, i, reason)
    return poses_table(cols, table.schema.metadata)


def reject_islands(table: pa.Table, jump_mm: float = 10.0, min_poses: int = 4) -> pa.Table:
    """Reject short runs of accepted poses that leave the trajectory and come back.

    The accepted, not interpolated rows, in time order, are cut into runs wherever two
    consecutive ones have camera centres more than ``jump_mm`` apart (at 15 poses per second
    a correct track moves well under 1 mm from one pose to the next). A run of fewer than
    ``min_poses`` rows with a run before it *and* a run after it -- a jump on both sides -- is
    rejected with reason ``isolated`` (NaN pose, ``n_inliers`` kept). A short run at the start
    or end of the video is kept: with a jump on one side only it cannot be told from a correct
    relocalization. ``min_poses <= 1`` turns the filter off.

    This catches what the speed filter cannot: after a gap of failed frames, a pose in a part
    of the phantom the reference lacks can be matched to a similar-looking wall elsewhere, and
    ``max_speed_mm_s * dt`` then allows any distance. Interpolated rows are left as they are,
    so apply it before :func:`bridge_gaps`. Returns a new table, same rows and metadata.
    """
    cols = _columns(table)
    order = np.argsort(cols["t_s"], kind="stable")
    acc = np.array([i for i in order if cols["localized"][i] and not cols["interpolated"][i]],
                   np.int64)
    if min_poses <= 1 or len(acc) < 3:
        return poses_table(cols, table.schema.metadata)
    centres = camera_center(*qt_to_pose(np.stack([[cols[k][i] for k in QT_COLUMNS] for i in acc])))
    cut = np.flatnonzero(np.linalg.norm(np.diff(centres, axis=0), axis=1) > jump_mm) + 1
    bounds = np.r_[0, cut, len(acc)]
    n = 0
    for a, b in itertools.pairwise(bounds):
        if 0 < a and b < len(acc) and b - a < min_poses:
            for i in acc[a:b]:
                _reject(cols, int(i), "isolated")
            n += b - a
    if n:
        log.info("rejected %d isolated pose(s): runs of fewer than %d that jump > %.0f mm on "
                 "both sides", n, min_poses, jump_mm)
    return poses_table(cols, table.schema.metadata)


# ---------------------------------------------------------------------- gap bridging
def bridge_gaps(table: pa.Table, max_gap_s: float = 0.5, max_speed_mm_s: float = 135.0,
                floor_mm: float = 2.0, inside: InsideFn | None = None) -> pa.Table:
    """Interpolate the frames between two accepted poses that are close in time and space.

    Between two consecutive accepted (not interpolated) rows less than ``max_gap_s`` apart whose
    camera centres are within the speed limit (:func:`speed_limit_mm`) of each other, every
    failed row -- whatever its reason, ``blurred`` included -- gets the interpolated pose (camera
    centre linear in time, rotation by slerp), ``localized = True``, ``interpolated = True``,
    ``reason`` null and ``n_inliers`` 0. Longer gaps, gaps across a jump, and (with ``inside``)
    gaps whose interpolated centres would leave the lumen stay failed.

    Returns a new table with the input's rows in the input's order and its metadata (the
    ``localization`` summary's counts are brought up to date).
    """
    cols = _columns(table)
    t = cols["t_s"]
    order = np.argsort(t, kind="stable")
    anchors = [i for i in order if cols["localized"][i] and not cols["interpolated"][i]]
    pos = {i: p for p, i in enumerate(order)}
    n_bridged = 0
    for a, b in itertools.pairwise(anchors):
        between = order[pos[a] + 1:pos[b]]
        if len(between) == 0:
            continue
        dt = t[b] - t[a]
        if not 0 < dt < max_gap_s:
            continue
        Ra, ta = qt_to_pose(np.array([cols[k][a] for k in QT_COLUMNS]))
        Rb, tb = qt_to_pose(np.array([cols[k][b] for k in QT_COLUMNS]))
        ca, cb = camera_center(Ra[0], ta[0]), camera_center(Rb[0], tb[0])
        if np.linalg.norm(cb - ca) > speed_limit_mm(dt, max_speed_mm_s, floor_mm):
            continue
        s = np.clip((t[between] - t[a]) / dt, 0.0, 1.0)
        centres = (1 - s)[:, None] * ca + s[:, None] * cb
        if outside_mesh(centres, inside).any():
            continue
        R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([Ra[0], Rb[0]])))(s).as_matrix()
        qt = pose_to_qt(R, -np.einsum("nij,nj->ni", R, centres))
        for row, v in zip(between, qt):
            for name, x in zip(QT_COLUMNS, v):
                cols[name][row] = x
            cols["localized"][row] = True
            cols["interpolated"][row] = True
            cols["reason"][row] = None
            cols["n_inliers"][row] = 0
        n_bridged += len(between)
    out = poses_table(cols, table.schema.metadata)
    if n_bridged:
        log.info("bridged %d frames by interpolation", n_bridged)
    return out


def finish_track(table: pa.Table, conf: dict | None = None,
                 inside: InsideFn | None = None) -> pa.Table:
    """What follows :func:`localize_video` once the whole video is done: :func:`reject_islands`
    (``island_jump_mm``, ``island_min_poses``), then :func:`bridge_gaps` when ``max_gap_s > 0``.
    ``conf``: overrides of :data:`DEFAULT_CONF`; ``inside`` as for :func:`bridge_gaps`."""
    conf = make_conf(conf)
    table = reject_islands(table, conf["island_jump_mm"], conf["island_min_poses"])
    if conf["max_gap_s"] > 0:
        table = bridge_gaps(table, conf["max_gap_s"], conf["max_speed_mm_s"], conf["floor_mm"],
                            inside=inside)
    return table


# ---------------------------------------------------------------------- table helpers
def summarize(table: pa.Table) -> dict:
    """The ``localization`` summary of a poses table with its counts recomputed from the rows:
    ``n_frames``, ``n_localized``, ``localized_fraction``, ``n_interpolated``, ``reasons``
    ({reason: count} of the failed rows), plus what :func:`localize_video` stored (timings,
    configuration)."""
    meta = table.schema.metadata or {}
    summary = json.loads(meta[META_KEY]) if META_KEY in meta else {}
    loc = table["localized"].to_numpy(zero_copy_only=False).astype(bool)
    interp = table["interpolated"].to_numpy(zero_copy_only=False).astype(bool)
    reasons = [r for r in table["reason"].to_pylist() if r is not None]
    n = table.num_rows
    summary.update({
        "n_frames": n,
        "n_localized": int(loc.sum()),
        "localized_fraction": float(loc.mean()) if n else 0.0,
        "n_interpolated": int(interp.sum()),
        "localized_fraction_without_interpolation": float((loc & ~interp).mean()) if n else 0.0,
        "reasons": {r: reasons.count(r) for r in REASONS if r in reasons},
    })
    return summary


def _columns(table: pa.Table) -> dict[str, np.ndarray]:
    missing = [f.name for f in POSES_SCHEMA if f.name not in table.column_names]
    if missing:
        raise ValueError(f"not a poses table: missing column(s) {', '.join(missing)}")
    cols = {}
    for f in POSES_SCHEMA:
        c = table[f.name]
        if f.name == "reason":
            cols[f.name] = np.array(c.to_pylist(), dtype=object)
        elif f.name in QT_COLUMNS:
            cols[f.name] = c.to_numpy(zero_copy_only=False).astype(np.float64).copy()
        else:
            cols[f.name] = c.to_numpy(zero_copy_only=False).copy()
    return cols


def poses_table(cols: dict[str, np.ndarray], metadata: dict | None) -> pa.Table:
    """A :data:`POSES_SCHEMA` table of the columns, with ``metadata`` and an up-to-date summary."""
    arrays = [pa.array(list(cols["reason"]) if f.name == "reason" else np.asarray(cols[f.name]),
                       type=f.type) for f in POSES_SCHEMA]
    table = pa.Table.from_arrays(arrays, schema=POSES_SCHEMA).replace_schema_metadata(metadata or {})
    meta = dict(metadata or {})
    meta[META_KEY] = json.dumps(summarize(table)).encode()
    return table.replace_schema_metadata(meta)


def _reject(cols: dict[str, np.ndarray], i: int, reason: str) -> None:
    cols["localized"][i] = False
    cols["reason"][i] = reason
    for name in QT_COLUMNS:
        cols[name][i] = np.nan
