"""Small file helpers shared by the stages: atomic writers and a strict TSV reader.

Every writer here writes to a temporary name in the destination folder and renames it into place
with :func:`os.replace`, which is atomic on POSIX file systems: a reader (or Snakemake deciding
what is up to date) sees either the old file, the complete new one, or nothing -- never a half
written file left behind by a killed job.
"""

from __future__ import annotations

import csv
import os
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

__all__ = [
    "SheetError",
    "atomic_path",
    "atomic_write_image",
    "atomic_write_parquet",
    "read_sheet",
    "read_em_track",
    "read_sheet_rows",
]


class SheetError(ValueError):
    """A sample sheet (TSV) is malformed or inconsistent; the message names the sheet and row."""


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    Parameters
    ----------
    path : path-like
        Final destination. Its folder is created if missing.
    suffix : str, optional
        Suffix of the temporary name. Defaults to ``path``'s own suffix, because some writers
        (``cv2.imwrite``) pick the file format from the extension.

    Yields
    ------
    pathlib.Path
        The temporary path to write to. It is removed if the block raises.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if suffix is None else suffix
    # Same folder as the destination, so that os.replace never crosses a file system. A unique
    # name rather than mkstemp: mkstemp creates the file 0600, which would survive the rename
    # and hide results from the rest of a lab sharing the folder; the writer's own open()
    # honours the umask.
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:12]}.tmp{suffix}"
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_parquet(table, path: str | os.PathLike) -> Path:
    """Write a :class:`pyarrow.Table` to ``path`` atomically.

    Parameters
    ----------
    table : pyarrow.Table
        The table, schema metadata included.
    path : path-like
        Destination ``.parquet`` file.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path


def atomic_write_image(path: str | os.PathLike, image: np.ndarray, params: Sequence[int] = ()) -> Path:
    """Write an image with ``cv2.imwrite`` atomically; the format follows ``path``'s extension.

    Raises
    ------
    OSError
        When OpenCV reports that it could not write the file (cv2 only returns ``False``).
    """
    import cv2

    path = Path(path)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), image, list(params)):
            raise OSError(f"{path}: OpenCV could not write the image")
    return path


def read_sheet_rows(path: str | os.PathLike) -> list[tuple[int, dict[str, str]]]:
    """Read a tab-separated sheet with a header line, keeping each row's line number.

    Cells and header names are stripped of surrounding white space; blank lines are skipped.

    Parameters
    ----------
    path : path-like
        The TSV file.

    Returns
    -------
    list of (int, dict)
        ``(line_number, {column: value})`` per data row; line numbers are 1-based, as an editor
        shows them, so that error messages can point at the row.

    Raises
    ------
    SheetError
        The file is missing or empty, a header name is empty or repeated, or a row has a
        different number of cells than the header.
    """
    path = Path(path)
    if not path.is_file():
        raise SheetError(f"{path}: sample sheet not found")
    with path.open(newline="", encoding="utf-8-sig") as fh:
        # QUOTE_NONE: paths and ids never need quoting, and a stray quote must stay visible.
        reader = csv.reader(fh, delimiter="\t", quoting=csv.QUOTE_NONE)
        header: list[str] | None = None
        rows: list[tuple[int, dict[str, str]]] = []
        for cells in reader:
            if not any(c.strip() for c in cells):
                continue
            cells = [c.strip() for c in cells]
            if header is None:
                header = cells
                if any(not name for name in header):
                    raise SheetError(f"{path}: line {reader.line_num}: empty column name in the header")
                repeated = sorted({name for name in header if header.count(name) > 1})
                if repeated:
                    raise SheetError(f"{path}: line {reader.line_num}: repeated column(s) {', '.join(repeated)}")
                continue
            if len(cells) != len(header):
                raise SheetError(
                    f"{path}: line {reader.line_num}: {len(cells)} tab-separated cells, but the header "
                    f"has {len(header)} columns ({', '.join(header)})")
            rows.append((reader.line_num, dict(zip(header, cells))))
    if header is None:
        raise SheetError(f"{path}: empty sheet (no header line)")
    return rows


def read_sheet(path: str | os.PathLike) -> list[dict[str, str]]:
    """Read a tab-separated sheet with a header line into one ``dict`` per row.

    See :func:`read_sheet_rows` for the parsing rules and errors.
    """
    return [row for _, row in read_sheet_rows(path)]


def run_logged(log_path: str | os.PathLike, what: str, func, *args, **kwargs):
    """Run ``func(*args, **kwargs)`` with logging sent to ``log_path``; log any failure there.

    The Snakemake scripts are three lines around this: the job's log file gets the library's
    progress messages, whatever compiled libraries print to stderr, and, on failure, the
    traceback, while the exception still propagates so that Snakemake marks the job failed and
    removes its partial outputs (like ``2> {log}`` in a shell rule).
    """
    import logging

    open(log_path, "w").close()
    # both handles append, so Python's records and the C++ libraries' stderr (COLMAP's mapper
    # progress) interleave in the job's log instead of overwriting each other
    logging.basicConfig(filename=str(log_path), filemode="a", level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)
    # SIGTERM (Snakemake stopping, a cluster's time limit) becomes SystemExit, so that the
    # atomic writers' cleanup runs and no temporary file is left beside an output
    import signal

    def _terminate(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _terminate)
    console = os.dup(2)
    stderr_fd = os.open(log_path, os.O_WRONLY | os.O_APPEND)
    os.dup2(stderr_fd, 2)
    os.close(stderr_fd)
    try:
        return func(*args, **kwargs)
    except Exception as e:
        # one line in the log (the traceback follows once, from the uncaught exception) and the
        # same line on the console, where Snakemake itself only says "check log file(s)"
        logging.getLogger("calyxcheck.rule").error("%s failed: %s", what, e)
        os.write(console, f"calyxcheck: {what} failed: {e}\n  (log: {log_path})\n".encode())
        raise
    finally:
        os.close(console)


def merge_conf(defaults: dict, conf: dict | None, what: str) -> dict:
    """``defaults`` updated with ``conf``; an unknown key is an error (a typo must not pass
    silently as a default). ``what`` names the settings in the message."""
    conf = dict(conf or {})
    unknown = sorted(set(conf) - set(defaults))
    if unknown:
        raise ValueError(f"unknown {what} settings: {', '.join(unknown)} "
                         f"(known: {', '.join(sorted(defaults))})")
    return {**defaults, **conf}


def atomic_write_json(path: str | os.PathLike, obj) -> Path:
    """Write ``obj`` as indented JSON to ``path`` through :func:`atomic_path` (flushed to disk
    before the rename), so a reader never sees a half-written file."""
    import json

    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            json.dump(obj, fh, indent=2)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def read_em_track(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """EM TSV (``frame, t_s, qw, qx, qy, qz, tx, ty, tz``, tracker_from_sensor, mm) ->
    frame (n,), sensor positions (n, 3) in the tracker frame."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    need = {"frame", "tx", "ty", "tz"}
    if not rows or not need <= set(rows[0]):
        raise ValueError(f"{path}: an EM track needs the columns {sorted(need)}")
    frame = np.array([int(r["frame"]) for r in rows])
    pos = np.array([[float(r["tx"]), float(r["ty"]), float(r["tz"])] for r in rows])
    return frame, pos
