"""Read and check the cohort's sample sheets (``videos.tsv`` and ``phantoms.tsv``).

The workflow calls :func:`load_samples` once, from ``workflow/rules/common.smk``; it is a plain
function so that every check can be tested without Snakemake. All problems found are reported
together in one :class:`~calyxcheck.io.SheetError`, one line per problem, each naming the sheet,
the line and the id, so that a user can fix a sheet in one go.

Ids end up in output paths (``results/frames/{video_id}/...``); :data:`ID_PATTERN` is what keeps
a sheet from writing outside ``results/``. The same pattern is in the JSON schemas and, built
from the actual ids, in the workflow's ``wildcard_constraints``.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from calyxcheck.io import SheetError, read_sheet, read_sheet_rows

__all__ = [
    "ID_COLUMNS_PHANTOMS",
    "ID_COLUMNS_VIDEOS",
    "ID_MAX_LEN",
    "ID_PATTERN",
    "ROLES",
    "check_id",
    "load_samples",
    "wildcard_regex",
]

#: A letter or digit, then letters, digits, ``_ . -``; no ``..`` anywhere (so no ``..`` path part
#: and no hidden file names). Keep in sync with ``$defs.id`` in ``workflow/schemas/*.schema.yaml``
#: (a test compares them).
ID_PATTERN = r"^(?!.*\.\.)[A-Za-z0-9][A-Za-z0-9_.-]*(?!\n)$"
ID_MAX_LEN = 128
_ID_RE = re.compile(ID_PATTERN)

ROLES = ("reference", "query")
VIDEO_COLUMNS = ("video_id", "phantom_id", "role", "operator_id", "speed", "guidance",
                 "session_date", "scope_id", "path")
PHANTOM_COLUMNS = ("phantom_id", "ct_path", "calyx_table")
ID_COLUMNS_VIDEOS = ("video_id", "phantom_id", "operator_id", "scope_id")
ID_COLUMNS_PHANTOMS = ("phantom_id",)


def feature_backend(config: dict) -> dict:
    """Resolve the top-level ``features`` / ``matcher`` choice into ``config['reconstruct']
    ['features']`` (in place) and return that block resolved (:func:`calyxcheck.features.make_conf`).

    ``auto`` is decided here, where Snakemake runs (:func:`calyxcheck.features.resolve_auto`);
    a cluster whose head node has no GPU should name the backend. An ALIKED choice whose
    weights are not installed fails now, with the install command, rather than in a job.
    """
    from .features import make_conf, resolve_auto

    rec = config.setdefault("reconstruct", {})
    block = dict(rec.get("features") or {})
    top_f, top_m = config.get("features"), config.get("matcher")
    if top_f is not None or top_m is not None:
        f, _ = resolve_auto(top_f if top_f is not None else block.get("type", "sift"), "auto")
        m_choice = top_m if top_m is not None else block.get("matcher")
        # unnamed, the matcher follows the features: LightGlue for ALIKED (the paper's pair)
        m = ("lightglue" if f == "aliked" else "nn-ratio") if m_choice is None else \
            resolve_auto(f, m_choice)[1]
        block.update(type=f, matcher=m)
    try:
        resolved = make_conf(block)
    except ValueError as e:
        raise ValueError(f"config features/matcher: {e}") from None
    rec["features"] = block
    if resolved["type"] == "aliked":
        from .learned import weights_path

        weights_path("aliked-n16")
        if resolved["matcher"] == "lightglue":
            weights_path("aliked_lightglue")
    return resolved


def check_config_values(config, path: str = "config") -> None:
    """Raise ValueError naming every number in ``config`` that is NaN or infinite.

    JSON Schema's ``minimum``/``maximum`` cannot catch NaN (every comparison with it is false),
    and a NaN threshold would pass silently into the stages (``score > nan`` is never true).
    """
    bad = []

    def walk(node, where):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{where}.{k}")
        elif isinstance(node, (list, tuple)):
            for i, v in enumerate(node):
                walk(v, f"{where}[{i}]")
        elif isinstance(node, float) and not math.isfinite(node):
            bad.append(f"{where} = {node}")

    walk(config, path)
    if bad:
        raise ValueError("config values must be finite numbers: " + ", ".join(bad))


def check_id(value: str) -> str | None:
    """Why ``value`` is not a valid id, or ``None`` when it is.

    Parameters
    ----------
    value : str
        A candidate ``video_id``, ``phantom_id``, ``operator_id`` or ``scope_id``.
    """
    if not value:
        return "is empty"
    if len(value) > ID_MAX_LEN:
        return f"is longer than {ID_MAX_LEN} characters"
    if ".." in value:
        return "contains '..'"
    if not _ID_RE.match(value):
        return ("is not a valid id (allowed: a letter or digit, then letters, digits, '_', '.', '-'; "
                "no spaces, slashes or other characters)")
    return None


def wildcard_regex(ids) -> str:
    """A regular expression matching exactly the given ids, for ``wildcard_constraints``.

    Longer ids come first so that an id that is a prefix of another never shadows it.
    """
    ids = sorted(set(ids), key=lambda s: (-len(s), s))
    if not ids:
        # Matches nothing: with no ids, no job may be built from this wildcard.
        return r"(?!)"
    return "|".join(re.escape(i) for i in ids)


# ----------------------------------------------------------------------------------- internals
def _load_schema(schema) -> dict | None:
    if schema is None or isinstance(schema, Mapping):
        return schema
    import yaml

    with open(schema, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def _resolve(value: str, base: Path) -> str:
    """Absolute path of a sheet cell; relative cells are relative to the sheet's folder."""
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())


class _Problems:
    """Collects problems so that one error can list them all."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def add(self, sheet: Path, line: int | None, what: str, ident: str | None = None) -> None:
        where = f"{sheet}" + (f": line {line}" if line is not None else "")
        who = f" ({ident})" if ident else ""
        self.lines.append(f"{where}{who}: {what}")

    def raise_if_any(self) -> None:
        if self.lines:
            n = len(self.lines)
            head = "1 problem in the sample sheets" if n == 1 else f"{n} problems in the sample sheets"
            raise SheetError(head + ":\n  " + "\n  ".join(self.lines))


def _read_checked(path: Path, required: tuple[str, ...], id_columns: tuple[str, ...],
                  key: str, schema: dict | None, problems: _Problems) -> list[tuple[int, dict]]:
    """Read one sheet; check its header, ids, key uniqueness and (optionally) its schema."""
    rows = read_sheet_rows(path)
    header = set(rows[0][1]) if rows else set()
    if rows:
        missing = [c for c in required if c not in header]
        if missing:
            # Without its columns no row can be checked; report this alone.
            raise SheetError(f"{path}: missing column(s) {', '.join(missing)} "
                             f"(required: {', '.join(required)})")
    validator = None
    if schema is not None:
        import jsonschema

        validator = jsonschema.Draft202012Validator(schema)
        defaults = {k: v["default"] for k, v in schema.get("properties", {}).items()
                    if isinstance(v, Mapping) and "default" in v}
    seen: dict[str, int] = {}
    seen_folded: dict[str, tuple[str, int]] = {}
    for line, row in rows:
        ident = f"{key} {row.get(key, '')!r}"
        bad_columns = set()
        for col in id_columns:
            why = check_id(row.get(col, ""))
            if why is not None:
                problems.add(path, line, f"{col} {row.get(col, '')!r} {why}", None)
                bad_columns.add(col)
        if validator is not None:
            for col, value in defaults.items():
                row.setdefault(col, value)
            for err in sorted(validator.iter_errors(row), key=lambda e: list(e.path)):
                col = err.path[0] if err.path else None
                if col in bad_columns:
                    continue  # already reported above, more readably
                prefix = f"column {col!r}: " if col is not None else ""
                problems.add(path, line, prefix + err.message, ident)
        value = row.get(key, "")
        if key not in bad_columns:
            if value in seen:
                problems.add(path, line, f"duplicate {key} {value!r} (first on line {seen[value]})")
            elif value.casefold() in seen_folded:
                other, other_line = seen_folded[value.casefold()]
                problems.add(path, line, f"{key} {value!r} differs from {other!r} (line {other_line}) "
                             "only in letter case; the two would share output folders on "
                             "case-insensitive file systems")
            else:
                seen[value] = line
                seen_folded[value.casefold()] = (value, line)
    return rows


# -------------------------------------------------------------------------------- public entry
def load_samples(samples_path: str | os.PathLike, phantoms_path: str | os.PathLike,
                 config: Mapping[str, Any], *, samples_schema=None, phantoms_schema=None,
                 check_files: bool = True) -> tuple[dict[str, dict], dict[str, dict]]:
    """Read the video and phantom sheets, check them against each other and the config.

    Parameters
    ----------
    samples_path : path-like
        ``videos.tsv``: ``video_id, phantom_id, role, operator_id, speed, guidance,
        session_date, scope_id, path`` and optionally ``em_path`` and ``mask_path``; extra
        columns pass through.
    phantoms_path : path-like
        ``phantoms.tsv``: ``phantom_id, ct_path, calyx_table``.
    config : mapping
        The workflow config; ``config["calibration"]["scopes"]`` lists the known scope ids.
    samples_schema, phantoms_schema : path-like or dict, optional
        JSON schemas (YAML or JSON files, or already loaded) that each row must satisfy --
        ``workflow/schemas/samples.schema.yaml`` and ``phantoms.schema.yaml``. Missing optional
        columns get the schema's defaults. Without a schema only the checks below run.
    check_files : bool
        Check that every video file exists (CT volumes, calyx tables and EM tracks are checked
        by the stages that read them).

    Returns
    -------
    videos : dict
        ``video_id -> row`` in sheet order. A row is a ``dict`` of the sheet's cells (strings)
        with ``path`` made absolute, ``em_path`` and ``mask_path`` absolute or ``None``, and
        ``line`` (int, the row's line in the sheet).
    phantoms : dict
        ``phantom_id -> row`` in sheet order, with ``ct_path`` and ``calyx_table`` absolute
        (``calyx_table`` kept as ``auto`` when it says so) and ``line`` added.

    Raises
    ------
    SheetError
        Listing every problem found, each with sheet, line and id: a malformed sheet, a missing
        column, an invalid id (``a/b``, ``..``, ``x y``), a duplicate id, a schema violation, an
        impossible date, an unknown ``phantom_id``, a ``scope_id`` without an entry in
        ``calibration.scopes``, a missing video file, an empty video sheet. (A query video whose
        phantom has no reference video is not an error here: the workflow leaves it out with a
        warning.)
    """
    samples_path = Path(samples_path).resolve()
    phantoms_path = Path(phantoms_path).resolve()
    problems = _Problems()

    phantom_rows = _read_checked(phantoms_path, PHANTOM_COLUMNS, ID_COLUMNS_PHANTOMS, "phantom_id",
                                 _load_schema(phantoms_schema), problems)
    video_rows = _read_checked(samples_path, VIDEO_COLUMNS, ID_COLUMNS_VIDEOS, "video_id",
                               _load_schema(samples_schema), problems)
    if not video_rows:
        problems.add(samples_path, None, "no videos (the sheet has a header but no rows)")

    phantoms: dict[str, dict] = {}
    for line, row in phantom_rows:
        pid = row["phantom_id"]
        if pid in phantoms:
            continue  # duplicate, reported above
        row = dict(row, line=line)
        for col in ("ct_path", "calyx_table"):
            # 'auto': the calyces are labelled from the lumen's centreline (calyxcheck.calyxlabels)
            if row[col] and not (col == "calyx_table" and row[col].strip().lower() == "auto"):
                row[col] = _resolve(row[col], phantoms_path.parent)
        phantoms[pid] = row

    scopes = (config.get("calibration") or {}).get("scopes") or {}
    videos: dict[str, dict] = {}
    for line, row in video_rows:
        vid = row["video_id"]
        ident = f"video_id {vid!r}"
        row = dict(row, line=line)
        if row["role"] not in ROLES:
            if samples_schema is None:  # the schema's enum already said so
                problems.add(samples_path, line, f"role {row['role']!r} is not one of {', '.join(ROLES)}", ident)
        date = row["session_date"]
        try:
            dt.date.fromisoformat(date)
        except ValueError:
            if re.fullmatch(r"[0-9]{4}-[0-9]{2}-[0-9]{2}", date) or samples_schema is None:
                problems.add(samples_path, line, f"session_date {date!r} is not a date (YYYY-MM-DD)", ident)
        pid = row["phantom_id"]
        if check_id(pid) is None and pid not in phantoms:
            known = ", ".join(phantoms) or "none"
            problems.add(samples_path, line,
                         f"phantom_id {pid!r} is not in {phantoms_path} (known: {known})", ident)
        sid = row["scope_id"]
        if check_id(sid) is None and sid not in scopes:
            known = ", ".join(scopes) or "none"
            problems.add(samples_path, line,
                         f"scope_id {sid!r} has no calibration image folder in the config "
                         f"(calibration.scopes has: {known})", ident)
        if row["path"]:
            row["path"] = _resolve(row["path"], samples_path.parent)
            if check_files and not Path(row["path"]).is_file():
                problems.add(samples_path, line, f"video file not found: {row['path']}", ident)
        em = row.get("em_path") or ""
        row["em_path"] = _resolve(em, samples_path.parent) if em else None
        mask = row.get("mask_path") or ""
        row["mask_path"] = _resolve(mask, samples_path.parent) if mask else None
        if mask and check_files and not Path(row["mask_path"]).is_file():
            problems.add(samples_path, line, f"mask_path: field-of-view mask not found: "
                         f"{row['mask_path']}", ident)
        if vid not in videos:
            videos[vid] = row

    # A query of a phantom without a reference video cannot be localized; the workflow leaves it
    # out with a warning (common.smk query_videos) rather than stopping the whole cohort.

    problems.raise_if_any()
    return videos, phantoms


_TRUE, _FALSE = ("1", "true", "yes"), ("0", "false", "no")


def read_annotations(path: str | os.PathLike) -> list[dict]:
    """The expert annotation sheet, checked: one dict per row with ``video_id`` (str),
    ``calyx_id`` (int, the sheet's ``calyx_label``), ``visited`` (bool, from 0/1, true/false or
    yes/no), ``calyx_name`` and ``intent`` (str or None).

    Raises
    ------
    ValueError
        Naming the sheet (and line) when a column is missing, a label is not an integer, or
        ``visited`` is not a yes/no value.
    """
    rows = read_sheet(path)
    if not rows:
        return []
    need = {"video_id", "calyx_label", "visited"}
    if not need <= set(rows[0]):
        raise ValueError(f"{path}: the annotation sheet needs the columns "
                         f"{', '.join(sorted(need))}; it has {', '.join(rows[0])}")
    out = []
    for line, r in enumerate(rows, start=2):
        try:
            calyx = int(r["calyx_label"])
        except ValueError:
            raise ValueError(f"{path}, line {line}: calyx_label {r['calyx_label']!r} is not an "
                             f"integer label") from None
        flag = str(r["visited"]).strip().lower()
        if flag not in _TRUE + _FALSE:
            raise ValueError(f"{path}, line {line}: visited must be 0 or 1, got {r['visited']!r}")
        out.append({"video_id": r["video_id"], "calyx_id": calyx, "visited": flag in _TRUE,
                    "calyx_name": r.get("calyx_name") or None, "intent": r.get("intent") or None})
    return out
