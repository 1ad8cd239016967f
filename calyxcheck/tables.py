"""The parquet tables the stages hand each other: their schemas and the checks on reading.

One place for the file contract of ``poses/{video}.parquet`` (stage ``localize``),
``visibility/{video}.parquet`` (stage ``visibility``) and ``visitation/{video}.parquet`` (stage
``visitation``), and for reading any parquet with an error that names the file. The columns'
meanings are in the README's output table and in the writing stage's module docstring.

Poses are camera-from-CT: quaternion ``qw, qx, qy, qz`` (scalar first) and translation
``tx, ty, tz`` in millimetres.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from .camera import qt_to_pose

__all__ = [
    "POSES_COLUMNS",
    "POSES_SCHEMA",
    "QT_COLUMNS",
    "VISIBILITY_SCHEMA",
    "VISITATION_SCHEMA",
    "check_poses",
    "localized_poses",
    "read_parquet",
    "read_poses",
    "require_columns",
]

# ----------------------------------------------------------------------------- schemas
# stage 'localize': one row per query frame; the pose NaN where not localized
POSES_SCHEMA = pa.schema([
    ("frame", pa.int64()), ("t_s", pa.float64()), ("localized", pa.bool_()),
    ("reason", pa.string()),
    ("qw", pa.float64()), ("qx", pa.float64()), ("qy", pa.float64()), ("qz", pa.float64()),
    ("tx", pa.float64()), ("ty", pa.float64()), ("tz", pa.float64()),
    ("n_inliers", pa.int32()), ("interpolated", pa.bool_()),
])
# column -> arrow type of the poses contract
POSES_COLUMNS = {f.name: f.type for f in POSES_SCHEMA}
# the pose's columns, in the order of calyxcheck.camera.qt_to_pose
QT_COLUMNS = ("qw", "qx", "qy", "qz", "tx", "ty", "tz")

# stage 'visibility': one row per localized frame and calyx seen or enclosing the camera
VISIBILITY_SCHEMA = pa.schema([
    ("frame", pa.int64()), ("t_s", pa.float64()), ("calyx_id", pa.int32()),
    ("n_seen", pa.int32()), ("vertices", pa.list_(pa.int32())), ("interpolated", pa.bool_()),
    ("camera_inside", pa.bool_()), ("near_vertices", pa.list_(pa.int32())),
])

# stage 'visitation': one row per calyx of the video's phantom
VISITATION_SCHEMA = pa.schema([
    ("video_id", pa.string()), ("calyx_id", pa.int32()), ("calyx_name", pa.string()),
    ("n_vertices", pa.int64()), ("score", pa.float64()), ("dwell_s", pa.float64()),
    ("first_seen_s", pa.float64()), ("n_frames_in_view", pa.int32()), ("visited", pa.bool_()),
    ("inside_s", pa.float64()), ("near_score", pa.float64()),
])


# ----------------------------------------------------------------------------- reading
def read_parquet(path: str | os.PathLike, what: str) -> pa.Table:
    """Read a parquet file; ``what`` names the table in the errors.

    Raises
    ------
    FileNotFoundError
        ``path`` is not a file.
    ValueError
        It cannot be read as parquet (damaged, or another format).
    """
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    try:
        return pq.read_table(path)
    except Exception as e:  # pyarrow raises ArrowInvalid, OSError ... for damaged files
        raise ValueError(f"{path}: cannot read the {what} (not a parquet file?): {e}") from e


def require_columns(table: pa.Table, columns, name) -> None:
    """Raise ValueError naming ``name`` and the missing ones unless ``table`` has every one of
    ``columns``."""
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise ValueError(f"{name}: missing column(s) {', '.join(missing)} "
                         f"(has: {', '.join(table.column_names)})")


# ----------------------------------------------------------------------------- poses
def check_poses(table: pa.Table, name: str | os.PathLike = "poses table") -> pa.Table:
    """Check a poses table against the 'localize' contract (:data:`POSES_COLUMNS`).

    Returns the table with its columns cast to the contract's types.

    Raises
    ------
    ValueError
        A column is missing or of an incompatible type, frames repeat, or a localized frame
        has no finite pose; the message names ``name`` and the column.
    """
    require_columns(table, POSES_COLUMNS, name)
    cols = {}
    for col, typ in POSES_COLUMNS.items():
        arr = table[col]
        if arr.type != typ:
            try:
                arr = arr.cast(typ)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
                raise ValueError(f"{name}: column {col!r} has type {table[col].type}, expected "
                                 f"{typ}: {e}") from None
        cols[col] = arr
    out = pa.table(cols)
    frame = out["frame"].to_numpy(zero_copy_only=False)
    if out["frame"].null_count or len(np.unique(frame)) != len(frame):
        raise ValueError(f"{name}: column 'frame' must be unique and not null")
    t_s = out["t_s"].to_numpy(zero_copy_only=False)
    if out["t_s"].null_count or not np.isfinite(t_s).all():
        raise ValueError(f"{name}: column 't_s' has null or non-finite values")
    loc = out["localized"].fill_null(False).to_numpy(zero_copy_only=False)
    if loc.any():
        qt = np.stack([out[c].to_numpy(zero_copy_only=False).astype(np.float64)
                       for c in QT_COLUMNS], axis=1)[loc]
        bad = ~np.isfinite(qt).all(axis=1) | (np.linalg.norm(qt[:, :4], axis=1) < 1e-6)
        if bad.any():
            raise ValueError(f"{name}: {int(bad.sum())} localized frame(s) (first: frame "
                             f"{int(frame[loc][bad][0])}) have a null, NaN or zero pose in "
                             f"columns {', '.join(QT_COLUMNS)}")
    return out


def read_poses(path: str | os.PathLike) -> pa.Table:
    """Read and check a poses parquet (:func:`check_poses`); errors name the file."""
    path = Path(path)
    return check_poses(read_parquet(path, "poses table"), path)


def localized_poses(poses: pa.Table):
    """The localized frames of a checked poses table.

    Returns
    -------
    frame : (n,) int64
    t_s : (n,) float64
    R : (n, 3, 3) float64
        Camera-from-CT rotations.
    t : (n, 3) float64
        Camera-from-CT translations, mm.
    interpolated : (n,) bool
    """
    loc = poses["localized"].fill_null(False).to_numpy(zero_copy_only=False)
    frame = poses["frame"].to_numpy(zero_copy_only=False)[loc]
    t_s = poses["t_s"].to_numpy(zero_copy_only=False)[loc]
    interp = poses["interpolated"].fill_null(False).to_numpy(zero_copy_only=False)[loc]
    if not loc.any():
        return frame, t_s, np.zeros((0, 3, 3)), np.zeros((0, 3)), interp
    qt = np.stack([poses[c].to_numpy(zero_copy_only=False).astype(np.float64)
                   for c in QT_COLUMNS], axis=1)[loc]
    qt[:, :4] /= np.linalg.norm(qt[:, :4], axis=1, keepdims=True)
    R, t = qt_to_pose(qt)
    order = np.argsort(frame, kind="stable")
    return frame[order], t_s[order], R[order], t[order], interp[order]
