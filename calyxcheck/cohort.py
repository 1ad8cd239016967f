"""Stage 'cohort': every per-video result -> one DuckDB database a training lab can query.

``results/cohort.duckdb`` is rebuilt from scratch each time from the per-video parquet files
(DuckDB reads them directly with ``read_parquet``), the sample sheets and the annotations. It
is written under a temporary name in the same folder and renamed onto its final name only when
complete, so a reader (or an interrupted run) never sees a half-built database.

Tables
------
``videos``
    One row per video of the sample sheet: every sheet column (text), plus for query videos
    ``n_frames``, ``duration_s`` (first to last kept frame plus one frame interval),
    ``localized_fraction`` (localized or interpolated frames / frames), ``reliable``
    (``localized_fraction >= min_localized_fraction``) and ``warning`` (why it is not
    reliable, else null). A trainee video whose frames localized nowhere is *unreliable* -- the
    pipeline could not follow the scope -- and is left out of the "missed" views below rather
    than counted as a trainee who missed every calyx.
``calyces``
    ``phantom_id``, ``calyx_id``, ``calyx_name``, ``n_vertices``, ``area_mm2``,
    ``centroid_{x,y,z}_mm`` (CT frame) of each phantom's labelled CT mesh.
``visitation``
    ``video_id``, ``phantom_id``, ``operator_id``, ``session_date``, ``calyx_id``,
    ``calyx_name``, ``score``, ``dwell_s``, ``first_seen_s``, ``n_frames_in_view``,
    ``visited``, ``inside_s``, ``near_score`` (each null in files written before it existed)
    -- the visitation parquet files of every query video.
``trajectory``
    ``video_id``, ``frame``, ``t_s``, ``localized``, ``interpolated``, ``reason``, the camera
    centre ``cx_mm``, ``cy_mm``, ``cz_mm`` in CT (null when not localized), ``n_inliers`` -- the
    poses parquet files, with the centre ``-R^T t`` computed in SQL from the quaternion.
``annotations`` (when an annotation sheet is given)
    ``video_id``, ``calyx_id``, ``calyx_name``, ``annotated_visited``, ``intent``.

Views
-----
``missed_calyces``
    One row per calyx missed in a reliable query video, with phantom, trainee and session.
``commonly_missed``
    Per phantom and calyx over the reliable query videos: ``n_videos``, ``n_trainees``,
    ``times_missed``, ``miss_rate``, ``trainees_missed`` (list).
``exploration_metrics``
    Per query video: ``duration_s``, ``path_length_mm`` (sum of the steps between consecutive
    localized camera centres), ``n_calyces``, ``n_visited``, ``share_visited``,
    ``time_per_calyx_s`` (mean dwell over the visited calyces), ``first_visit_order``
    (visited calyces in order of first view), ``reliable``.
``trainee_progress``
    Per trainee (``operator_id``) and ``session_date`` over reliable videos: ``n_videos``,
    ``n_calyces``, ``n_visited``, ``share_visited``, ``exploration_time_s``,
    ``path_length_mm``.
``classification`` (when annotations exist)
    Each annotated calyx with the pipeline's ``visited`` and whether they agree.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from pathlib import Path

from .io import atomic_path, merge_conf, read_sheet
from .sheets import read_annotations

__all__ = [
    "DEFAULT_CONF",
    "VIEWS",
    "add_arguments",
    "build_cohort_db",
    "format_rows",
    "cohort_main",
    "overview",
    "query",
    "run",
]

logger = logging.getLogger(__name__)

DEFAULT_CONF = {
    # a query video with fewer localized frames than this share is marked unreliable and left
    # out of the "missed" views (the pipeline could not follow it; the trainee did not
    # necessarily miss anything)
    "min_localized_fraction": 0.3,
}

# name on the command line -> view
VIEWS = {
    "commonly-missed": "commonly_missed",
    "missed-calyces": "missed_calyces",
    "trainee-progress": "trainee_progress",
    "exploration-metrics": "exploration_metrics",
    "videos": "videos",
    "calyces": "calyces",
    "classification": "classification",
}


def _q(con, sql: str, params=None) -> list[tuple]:
    """Run one statement and fetch it to the end (duckdb 2.x refuses the next statement while
    a result is unfinished)."""
    return con.execute(sql, params or []).fetchall()


def _sql_list(paths) -> str:
    return "[" + ", ".join("'" + str(p).replace("'", "''") + "'" for p in paths) + "]"


def _check_files(paths, what: str) -> None:
    missing = [str(p) for p in paths if not Path(p).is_file()]
    if missing:
        raise FileNotFoundError(f"{what} not found: {', '.join(missing)}")


# Camera centre c = -R^T t with R from the unit quaternion (w, x, y, z).
_CENTRE_SQL = """
    -((1 - 2*(qy*qy + qz*qz)) * tx + (2*(qx*qy + qw*qz)) * ty + (2*(qx*qz - qw*qy)) * tz) AS cx_mm,
    -((2*(qx*qy - qw*qz)) * tx + (1 - 2*(qx*qx + qz*qz)) * ty + (2*(qy*qz + qw*qx)) * tz) AS cy_mm,
    -((2*(qx*qz + qw*qy)) * tx + (2*(qy*qz - qw*qx)) * ty + (1 - 2*(qx*qx + qy*qy)) * tz) AS cz_mm
"""

_VIEWS_SQL = {
    "missed_calyces": """
        CREATE VIEW missed_calyces AS
        SELECT v.video_id, v.phantom_id, v.operator_id, v.session_date, v.calyx_id,
               v.calyx_name, v.score, v.dwell_s
        FROM visitation v JOIN videos USING (video_id)
        WHERE NOT v.visited AND videos.reliable
        ORDER BY v.phantom_id, v.video_id, v.calyx_id""",
    "commonly_missed": """
        CREATE VIEW commonly_missed AS
        SELECT v.phantom_id, v.calyx_id, any_value(v.calyx_name) AS calyx_name,
               count(*) AS n_videos, count(DISTINCT v.operator_id) AS n_trainees,
               count(*) FILTER (WHERE NOT v.visited) AS times_missed,
               (count(*) FILTER (WHERE NOT v.visited)) / count(*) AS miss_rate,
               list(DISTINCT v.operator_id ORDER BY v.operator_id)
                   FILTER (WHERE NOT v.visited) AS trainees_missed
        FROM visitation v JOIN videos USING (video_id)
        WHERE videos.reliable
        GROUP BY v.phantom_id, v.calyx_id
        ORDER BY miss_rate DESC, v.phantom_id, v.calyx_id""",
    "exploration_metrics": """
        CREATE VIEW exploration_metrics AS
        WITH steps AS (
            SELECT video_id,
                   sqrt(power(cx_mm - lag(cx_mm) OVER w, 2) + power(cy_mm - lag(cy_mm) OVER w, 2)
                        + power(cz_mm - lag(cz_mm) OVER w, 2)) AS step_mm
            FROM trajectory WHERE localized
            WINDOW w AS (PARTITION BY video_id ORDER BY frame)),
        paths AS (SELECT video_id, coalesce(sum(step_mm), 0) AS path_length_mm
                  FROM steps GROUP BY video_id),
        calyx AS (
            SELECT video_id, count(*) AS n_calyces, count(*) FILTER (WHERE visited) AS n_visited,
                   avg(dwell_s) FILTER (WHERE visited) AS time_per_calyx_s,
                   string_agg(calyx_name, ' > ' ORDER BY first_seen_s)
                       FILTER (WHERE visited) AS first_visit_order
            FROM visitation GROUP BY video_id)
        SELECT videos.video_id, videos.phantom_id, videos.operator_id, videos.session_date,
               videos.duration_s, coalesce(paths.path_length_mm, 0) AS path_length_mm,
               calyx.n_calyces, calyx.n_visited, calyx.n_visited / calyx.n_calyces AS share_visited,
               calyx.time_per_calyx_s, calyx.first_visit_order, videos.localized_fraction,
               videos.reliable
        FROM videos JOIN calyx USING (video_id) LEFT JOIN paths USING (video_id)
        ORDER BY videos.phantom_id, videos.video_id""",
    "trainee_progress": """
        CREATE VIEW trainee_progress AS
        SELECT operator_id, session_date, count(*) AS n_videos, sum(n_calyces) AS n_calyces,
               sum(n_visited) AS n_visited, sum(n_visited) / sum(n_calyces) AS share_visited,
               sum(duration_s) AS exploration_time_s, sum(path_length_mm) AS path_length_mm
        FROM exploration_metrics WHERE reliable
        GROUP BY operator_id, session_date
        ORDER BY operator_id, session_date""",
    "classification": """
        CREATE VIEW classification AS
        SELECT a.video_id, v.phantom_id, v.operator_id, a.calyx_id, v.calyx_name, a.intent,
               a.annotated_visited, v.visited, v.score, v.dwell_s,
               a.annotated_visited = v.visited AS correct
        FROM annotations a JOIN visitation v USING (video_id, calyx_id)
        ORDER BY a.video_id, a.calyx_id""",
}


def _load_annotations(con, annotations) -> bool:
    rows = read_annotations(annotations)
    if not rows:
        return False
    _q(con, "CREATE TABLE annotations (video_id VARCHAR, calyx_id INTEGER, calyx_name VARCHAR, "
            "annotated_visited BOOLEAN, intent VARCHAR)")
    con.executemany("INSERT INTO annotations VALUES (?, ?, ?, ?, ?)",
                    [(r["video_id"], r["calyx_id"], r["calyx_name"], r["visited"], r["intent"])
                     for r in rows])
    return True


def build_cohort_db(db_path: str | os.PathLike, *, samples: str | os.PathLike,
                    visitation: dict[str, str | os.PathLike],
                    poses: dict[str, str | os.PathLike],
                    calyces: dict[str, str | os.PathLike],
                    annotations: str | os.PathLike | None = None,
                    conf: dict | None = None) -> dict:
    """Build ``cohort.duckdb`` from the per-video results (see the module docstring).

    Parameters
    ----------
    db_path : path-like
        The database to (re)write; replaced atomically.
    samples : path-like
        The sample sheet (``videos.tsv``); every column goes into table ``videos``.
    visitation, poses : dict video_id -> path
        ``visitation/{video}.parquet`` and ``poses/{video}.parquet`` of the query videos (the
        same keys).
    calyces : dict phantom_id -> path
        Each phantom's ``calyces.parquet``.
    annotations : path-like, optional
        The annotation sheet (``video_id``, ``calyx_label``, ``visited``, optional
        ``calyx_name``, ``intent``).
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF`.

    Returns
    -------
    dict
        Row counts per table and view.
    """
    import duckdb

    conf = merge_conf(DEFAULT_CONF, conf, "cohort")
    samples = Path(samples)
    if set(visitation) != set(poses):
        raise ValueError("build_cohort_db: visitation and poses must name the same videos, got "
                         f"{sorted(set(visitation) ^ set(poses))} in only one of them")
    sheet = read_sheet(samples)
    if not sheet or "video_id" not in sheet[0]:
        raise ValueError(f"{samples}: the sample sheet has no rows or no video_id column")
    by_id = {r["video_id"]: r for r in sheet}
    unknown = sorted(set(visitation) - set(by_id))
    if unknown:
        raise ValueError(f"{samples}: results given for videos not in the sheet: {unknown}")
    _check_files(list(visitation.values()) + list(poses.values()) + list(calyces.values()),
                 "cohort inputs")
    videos = sorted(visitation)
    db_path = Path(db_path)
    db_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(db_path) as tmp:
        wal = Path(str(tmp) + ".wal")
        con = duckdb.connect(str(tmp))
        try:
            _build(con, sheet, videos, visitation, poses, calyces, annotations, conf)
            counts = {name: _q(con, f"SELECT count(*) FROM {name}")[0][0]
                      for name in _tables_and_views(con)}
            _q(con, "CHECKPOINT")
        except BaseException:
            con.close()
            wal.unlink(missing_ok=True)
            raise
        con.close()
        wal.unlink(missing_ok=True)        # nothing is pending after CHECKPOINT + close
    logger.info("wrote %s: %s", db_path, ", ".join(f"{k} {v}" for k, v in counts.items()))
    return counts


def _tables_and_views(con) -> list[str]:
    return [r[0] for r in _q(con, "SELECT table_name FROM information_schema.tables "
                                  "ORDER BY table_type, table_name")]


def _build(con, sheet, videos, visitation, poses, calyces, annotations, conf) -> None:
    columns = list(sheet[0])
    col_sql = ", ".join(f'"{c}" VARCHAR' for c in columns)
    _q(con, f"CREATE TABLE sheet ({col_sql})")
    con.executemany(f"INSERT INTO sheet VALUES ({', '.join('?' * len(columns))})",
                    [tuple(r.get(c) or None for c in columns) for r in sheet])

    # calyces of every phantom
    parts = []
    for phantom, path in sorted(calyces.items()):
        parts.append(f"SELECT '{phantom}' AS phantom_id, calyx_id, name AS calyx_name, n_vertices, "
                     f"area_mm2, centroid_x_mm, centroid_y_mm, centroid_z_mm "
                     f"FROM read_parquet({_sql_list([path])})")
    _q(con, "CREATE TABLE calyces AS " + (" UNION ALL ".join(parts) if parts else
            "SELECT NULL::VARCHAR AS phantom_id, NULL::INTEGER AS calyx_id, "
            "NULL::VARCHAR AS calyx_name, NULL::BIGINT AS n_vertices, NULL::DOUBLE AS area_mm2, "
            "NULL::DOUBLE AS centroid_x_mm, NULL::DOUBLE AS centroid_y_mm, "
            "NULL::DOUBLE AS centroid_z_mm WHERE false"))

    # one mapping file -> video, so a file name never has to be parsed
    _q(con, "CREATE TEMP TABLE files (video_id VARCHAR, kind VARCHAR, path VARCHAR)")
    con.executemany("INSERT INTO files VALUES (?, ?, ?)",
                    [(v, "poses", str(poses[v])) for v in videos]
                    + [(v, "visitation", str(visitation[v])) for v in videos])
    if videos:
        traj_src = (f"SELECT * FROM read_parquet({_sql_list(poses[v] for v in videos)}, "
                    f"filename = true, union_by_name = true)")
        vis_src = (f"SELECT * FROM read_parquet({_sql_list(visitation[v] for v in videos)}, "
                   f"filename = true, union_by_name = true)")
    else:
        traj_src = ("SELECT NULL::BIGINT AS frame, NULL::DOUBLE AS t_s, NULL::BOOLEAN AS localized, "
                    "NULL::BOOLEAN AS interpolated, NULL::VARCHAR AS reason, "
                    "NULL::BIGINT AS n_inliers, NULL::DOUBLE AS qw, NULL::DOUBLE AS qx, "
                    "NULL::DOUBLE AS qy, NULL::DOUBLE AS qz, NULL::DOUBLE AS tx, "
                    "NULL::DOUBLE AS ty, NULL::DOUBLE AS tz, NULL::VARCHAR AS filename WHERE false")
        vis_src = ("SELECT NULL::INTEGER AS calyx_id, NULL::VARCHAR AS calyx_name, "
                   "NULL::DOUBLE AS score, NULL::DOUBLE AS dwell_s, NULL::DOUBLE AS first_seen_s, "
                   "NULL::INTEGER AS n_frames_in_view, NULL::BOOLEAN AS visited, "
                   "NULL::DOUBLE AS inside_s, NULL::DOUBLE AS near_score, "
                   "NULL::VARCHAR AS filename WHERE false")
    _q(con, f"""
        CREATE TABLE trajectory AS
        SELECT f.video_id, p.frame, p.t_s, p.localized, p.interpolated, p.reason,
               CASE WHEN p.localized THEN p.n_inliers END AS n_inliers,
               {_CENTRE_SQL}
        FROM ({traj_src}) p JOIN files f ON f.path = p.filename AND f.kind = 'poses'
        ORDER BY f.video_id, p.frame""")
    _q(con, """UPDATE trajectory SET cx_mm = NULL, cy_mm = NULL, cz_mm = NULL
               WHERE NOT localized""")

    # videos: the sheet plus what the poses say
    _q(con, f"""
        CREATE TABLE videos AS
        WITH stats AS (
            SELECT video_id, count(*) AS n_frames,
                   max(t_s) - min(t_s) + coalesce(median(dt), 0) AS duration_s,
                   avg(localized::INTEGER) AS localized_fraction
            FROM (SELECT video_id, t_s, localized,
                         t_s - lag(t_s) OVER (PARTITION BY video_id ORDER BY frame) AS dt
                  FROM trajectory)
            GROUP BY video_id)
        SELECT sheet.*, stats.n_frames, stats.duration_s, stats.localized_fraction,
               CASE WHEN stats.video_id IS NULL THEN NULL
                    ELSE coalesce(stats.localized_fraction, 0) >= {float(conf['min_localized_fraction'])}
               END AS reliable,
               CASE WHEN stats.video_id IS NOT NULL
                         AND coalesce(stats.localized_fraction, 0) < {float(conf['min_localized_fraction'])}
                    THEN printf('only %.0f %% of the frames localized (< %.0f %%): the result says '
                                'nothing about which calyces were explored',
                                100 * coalesce(stats.localized_fraction, 0),
                                100 * {float(conf['min_localized_fraction'])})
               END AS warning
        FROM sheet LEFT JOIN stats USING (video_id)""")
    _q(con, "DROP TABLE sheet")

    _q(con, f"""
        CREATE TABLE visitation AS
        SELECT f.video_id, videos.phantom_id, videos.operator_id, videos.session_date,
               x.calyx_id, x.calyx_name, x.score, x.dwell_s, x.first_seen_s, x.n_frames_in_view,
               x.visited, x.inside_s, x.near_score
        FROM ({vis_src}) x JOIN files f ON f.path = x.filename AND f.kind = 'visitation'
        JOIN videos ON videos.video_id = f.video_id
        ORDER BY f.video_id, x.calyx_id""")
    have_annotations = annotations is not None and _load_annotations(con, annotations)
    if have_annotations:
        _q(con, """UPDATE annotations SET calyx_name = c.calyx_name FROM calyces c, videos v
                   WHERE annotations.calyx_name IS NULL AND v.video_id = annotations.video_id
                     AND c.phantom_id = v.phantom_id AND c.calyx_id = annotations.calyx_id""")
    for name, sql in _VIEWS_SQL.items():
        if name == "classification" and not have_annotations:
            continue
        _q(con, sql)
    _q(con, "DROP TABLE files")


def query(db_path: str | os.PathLike, view: str) -> tuple[list[str], list[tuple]]:
    """Column names and rows of one table or view of a cohort database (read-only)."""
    import duckdb

    db_path = Path(db_path)
    if not db_path.is_file():
        raise FileNotFoundError(f"{db_path}: no cohort database (run the workflow first)")
    con = duckdb.connect(str(db_path), read_only=True)
    try:
        names = {r[0] for r in _q(con, "SELECT table_name FROM information_schema.tables")}
        if view not in names:
            raise ValueError(f"{db_path}: has no table or view {view!r} (it has "
                             f"{', '.join(sorted(names))})")
        cur = con.execute(f"SELECT * FROM {view}")
        rows = cur.fetchall()
        columns = [d[0] for d in cur.description]
    finally:
        con.close()
    return columns, rows


def _fmt(value, column: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        if column.endswith(("rate", "share", "fraction")) or column.startswith("share"):
            return f"{100 * value:.0f} %"
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    if isinstance(value, (list, tuple)):
        return ", ".join(str(v) for v in value)
    return str(value)


def format_rows(columns: list[str], rows: list[tuple]) -> str:
    """Rows as an aligned plain-text table (numbers right-aligned, rates as percentages)."""
    cells = [[_fmt(v, c) for v, c in zip(r, columns)] for r in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    numeric = [all(isinstance(r[i], (int, float)) and not isinstance(r[i], bool)
                   for r in rows if r[i] is not None) and rows for i in range(len(columns))]

    def line(vals):
        return "  ".join(v.rjust(w) if num else v.ljust(w)
                         for v, w, num in zip(vals, widths, numeric)).rstrip()

    out = [line(columns), line(["-" * w for w in widths])] + [line(r) for r in cells]
    if not rows:
        out.append("(no rows)")
    return "\n".join(out)


def overview(db_path: str | os.PathLike) -> str:
    """What a lab reads first: per query video the calyces visited and missed, the videos that
    could not be followed, and the calyces missed most often."""
    cols, rows = query(db_path, "exploration_metrics")
    metrics = [dict(zip(cols, r)) for r in rows]
    cols, rows = query(db_path, "visitation")
    missed: dict[str, list[str]] = {}
    for r in (dict(zip(cols, r)) for r in rows):
        if not r["visited"]:
            missed.setdefault(r["video_id"], []).append(r["calyx_name"])
    cols, rows = query(db_path, "videos")
    warnings = {r[cols.index("video_id")]: r[cols.index("warning")] for r in rows}
    out = ["Per query video (calyces visited; missed):"]
    width = max([len(m["video_id"]) + len(m["operator_id"] or "") for m in metrics] + [0]) + 3
    for m in metrics:
        who = f"{m['video_id']} ({m['operator_id']})".ljust(width)
        if not m["reliable"]:
            out.append(f"  {who} UNRELIABLE: {warnings.get(m['video_id'])}")
            continue
        gone = missed.get(m["video_id"], [])
        out.append(f"  {who} {m['n_visited']}/{m['n_calyces']} visited"
                   + (f"; missed: {', '.join(gone)}" if gone else "; none missed"))
    cols, rows = query(db_path, "commonly_missed")
    common = [dict(zip(cols, r)) for r in rows if r[cols.index("times_missed")]]
    out.append("Commonly missed calyces:" if common else "No calyx was missed.")
    for c in common[:10]:
        out.append(f"  {c['phantom_id']} {c['calyx_name']}: missed in {c['times_missed']} of "
                   f"{c['n_videos']} videos ({100 * c['miss_rate']:.0f} %) by "
                   f"{', '.join(c['trainees_missed'] or [])}")
    return "\n".join(out)


def cohort_main(db_path, *, samples, visitation, poses, calyces, annotations=None, conf=None) -> dict:
    """Workflow entry (rule ``cohort``): build the database and log what it holds."""
    counts = build_cohort_db(db_path, samples=samples, visitation=visitation, poses=poses,
                             calyces=calyces, annotations=annotations, conf=conf)
    columns, rows = query(db_path, "commonly_missed")
    logger.info("commonly missed calyces:\n%s", format_rows(columns, rows))
    return counts


def _results_layout(results: Path, samples: Path, phantoms: Path):
    """The per-video files of a finished run in the workflow's results layout."""
    sheet = read_sheet(samples)
    queries = [r["video_id"] for r in sheet if r.get("role") == "query"
               and (results / "visitation" / f"{r['video_id']}.parquet").is_file()]
    visitation = {v: results / "visitation" / f"{v}.parquet" for v in queries}
    poses = {v: results / "poses" / f"{v}.parquet" for v in queries}
    calyces = {}
    for r in read_sheet(phantoms):
        p = results / "reference" / r["phantom_id"] / "calyces.parquet"
        if p.is_file():
            calyces[r["phantom_id"]] = p
    return visitation, poses, calyces


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``calyxcheck cohort``."""
    p.add_argument("--db", type=Path, required=True, help="the cohort database")
    p.add_argument("--show", choices=list(VIEWS), action="append",
                   help="print a table or view (repeatable); e.g. --show commonly-missed")
    p.add_argument("--overview", action="store_true",
                   help="print per video the calyces visited and missed, and the commonly "
                        "missed calyces")
    b = p.add_argument_group("build (instead of reading) the database from a finished run")
    b.add_argument("--build", action="store_true", help="rebuild --db from --results")
    b.add_argument("--results", type=Path, help="the run's results folder")
    b.add_argument("--samples", type=Path, help="the sample sheet (videos.tsv)")
    b.add_argument("--phantoms", type=Path, help="the phantom sheet (phantoms.tsv)")
    b.add_argument("--annotations", type=Path, help="the annotation sheet, optional")
    b.add_argument("--min-localized-fraction", type=float,
                   default=DEFAULT_CONF["min_localized_fraction"])
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``calyxcheck cohort`` from parsed :func:`add_arguments` arguments."""
    if args.build:
        missing = [n for n in ("results", "samples", "phantoms") if getattr(args, n) is None]
        if missing:
            print(f"calyxcheck cohort --build needs {', '.join('--' + m for m in missing)}",
                  file=sys.stderr)
            return 2
        visitation, poses, calyces = _results_layout(args.results, args.samples, args.phantoms)
        counts = build_cohort_db(args.db, samples=args.samples, visitation=visitation,
                                 poses=poses, calyces=calyces, annotations=args.annotations,
                                 conf={"min_localized_fraction": args.min_localized_fraction})
        print(f"wrote {args.db}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if args.overview:
        print(overview(args.db))
    for name in args.show or ([] if args.build or args.overview else ["commonly-missed"]):
        columns, rows = query(args.db, VIEWS[name])
        print(f"\n{name} ({args.db})")
        print(format_rows(columns, rows))
    return 0


_PAGE_TABLES = [
    ("commonly_missed", "Commonly missed calyces",
     "Per phantom and calyx, over the reliable query videos: how many videos and trainees "
     "explored the phantom, how often the calyx was missed and by whom."),
    ("trainee_progress", "Trainee progress",
     "Per trainee and session: share of the calyces visited, total exploration time and "
     "scope path length."),
    ("exploration_metrics", "Exploration per video",
     "Duration, path length of the localized trajectory, calyces visited, mean dwell per visited "
     "calyx and the order in which calyces were first explored."),
    ("missed_calyces", "Missed calyces",
     "Every calyx missed in a reliable query video, with its visitation score and dwell time."),
]


def cohort_report_main(db_path: str | os.PathLike, out_html: str | os.PathLike, *,
                       pictures: dict[str, str | os.PathLike], summary_json=None,
                       title: str = "calyxcheck cohort report") -> Path:
    """Workflow entry (rule ``cohort_report``): the self-contained cohort HTML page.

    Parameters
    ----------
    db_path : path-like
        ``cohort.duckdb``.
    out_html : path-like
    pictures : dict video_id -> path
        Per-video report pictures (``reports/{video}.png``).
    summary_json : path-like, optional
        ``evaluation/summary.json``; its headline figures are shown when given.
    """
    import json

    from .report import cohort_html

    tables = []
    columns, rows = query(db_path, "videos")
    bad = [dict(zip(columns, r)) for r in rows if r[columns.index("reliable")] is False]
    if bad:
        tables.append({"heading": "Videos the pipeline could not follow",
                       "caption": "Too few frames localized to say which calyces were explored; "
                                  "they are left out of every table below.",
                       "rows": [{k: b[k] for k in ("video_id", "phantom_id", "operator_id",
                                                   "localized_fraction", "warning")} for b in bad]})
    for view, heading, caption in _PAGE_TABLES:
        columns, rows = query(db_path, view)
        tables.append({"heading": heading, "caption": caption,
                       "rows": [dict(zip(columns, r)) for r in rows]})
    intro = (f"{len(pictures)} query videos. A calyx counts as visited when enough of its "
             f"surface was seen (visitation score) for long enough (dwell time).")
    if summary_json:
        s = json.loads(Path(summary_json).read_text())
        rows = []
        if s.get("classification"):
            c = s["classification"]
            rows.append({"measure": "calyx classification vs annotations",
                         "value": f"{c['n_correct']}/{c['n_calyces']} "
                                  f"({100 * c['accuracy']:.1f} %, 95 % CI "
                                  f"{100 * c['ci95'][0]:.1f}-{100 * c['ci95'][1]:.1f} %)"})
        if s.get("query_pose_error_mm"):
            q = s["query_pose_error_mm"]
            rows.append({"measure": "query pose error vs ground truth (mm)",
                         "value": f"mean {q['mean']:.2f}, median {q['median']:.2f}, "
                                  f"p90 {q['p90']:.2f} over {q['n_frames']} frames"})
        if s.get("em_query_pose_error_mm"):
            e = s["em_query_pose_error_mm"]
            rows.append({"measure": "expert query pose error vs EM (mm)",
                         "value": f"{e['mean']:.2f} ± {e['std']:.2f}"})
        for ph, a in s.get("reference", {}).items():
            rows.append({"measure": f"reference {ph}: SfM vs CT (mm)",
                         "value": f"chamfer {a['chamfer_mean_mm']:.2f}, Hausdorff99 "
                                  f"{a['hausdorff99_mm']:.2f}, coverage "
                                  f"{100 * a['coverage_1mm']:.0f} %"})
        tables.append({"heading": "Evaluation against ground truth",
                       "caption": "Where the cohort has annotations, EM tracks or synthetic "
                                  "poses (see evaluation/summary.md beside the paper's tables).",
                       "rows": rows})
    figures = [{"caption": f"{v}: CT mesh with calyces visited (green), glanced (amber), missed "
                           f"(red), the localized trajectory, and the timeline of calyces in view",
                "path": p} for v, p in pictures.items()]
    out = cohort_html(out_html, title=title, intro=intro, tables=tables, figures=figures)
    logger.info("wrote %s (%d tables, %d pictures)", out_html, len(tables), len(figures))
    return out
