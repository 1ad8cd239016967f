"""Cohort database, threshold calibration and evaluation summary, on planted per-video tables.

Each test writes the per-video parquet files the stages would write (poses, visitation) for a
small cohort whose answers are known by construction -- straight-line trajectories of known
length, chosen visited/missed calyces, a video that localized almost nothing -- and checks the
DuckDB tables and views, the cross-validated threshold and the summary figures against them.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from cohorts import rows_of

from calyxcheck.cohort import build_cohort_db, format_rows, query
from calyxcheck.summary import _pooled_mean_std, summarize, wilson_ci95
from calyxcheck.thresholds import cross_validate, stratified_folds
from calyxcheck.visitation import VISITATION_SCHEMA

REPO = Path(__file__).resolve().parents[1]
FPS = 10.0
CALYCES = [(2, "upper", 100), (3, "middle", 80), (4, "lower", 120)]
HEADER = ["video_id", "phantom_id", "role", "operator_id", "speed", "guidance", "session_date",
          "scope_id", "path", "em_path"]


def write_poses(path: Path, n: int, step_mm: float, localized=None) -> Path:
    """A camera moving along +x by ``step_mm`` per frame (R = I, so t = -centre)."""
    localized = np.ones(n, bool) if localized is None else np.asarray(localized, bool)
    x = step_mm * np.arange(n)
    nan = np.full(n, np.nan)
    table = pa.table({
        "frame": pa.array(np.arange(n) * 2, pa.int64()), "t_s": np.arange(n) * 2 / FPS,
        "localized": localized,
        "reason": [None if ok else "pnp_failed" for ok in localized],
        "qw": np.where(localized, 1.0, nan), "qx": np.where(localized, 0.0, nan),
        "qy": np.where(localized, 0.0, nan), "qz": np.where(localized, 0.0, nan),
        "tx": np.where(localized, -x, nan), "ty": np.where(localized, -1.0, nan),
        "tz": np.where(localized, -2.0, nan),
        "n_inliers": pa.array(np.where(localized, 50, 0), pa.int32()),
        "interpolated": np.zeros(n, bool)})
    pq.write_table(table, path)
    return path


def write_visitation(path: Path, video: str, visited: dict[int, bool], first: dict[int, float]):
    rows = {"video_id": [], "calyx_id": [], "calyx_name": [], "n_vertices": [], "score": [],
            "dwell_s": [], "first_seen_s": [], "n_frames_in_view": [], "visited": [],
            "inside_s": [], "near_score": []}
    for cid, name, nv in CALYCES:
        v = visited[cid]
        for k, val in (("video_id", video), ("calyx_id", cid), ("calyx_name", name),
                       ("n_vertices", nv), ("score", 0.9 if v else 0.2),
                       ("dwell_s", 4.0 if v else 0.5), ("first_seen_s", first.get(cid)),
                       ("n_frames_in_view", 20 if v else 2), ("visited", v),
                       ("inside_s", 2.0 if v else 0.0), ("near_score", 0.9 if v else 0.1)):
            rows[k].append(val)
    pq.write_table(pa.table(rows, schema=VISITATION_SCHEMA), path)


@pytest.fixture()
def cohort(tmp_path):
    """Three query videos of phantom P1 (two trainees and one that localized 1 frame in 10)."""
    calyces = tmp_path / "calyces.parquet"
    pq.write_table(pa.table({"calyx_id": pa.array([c[0] for c in CALYCES], pa.int32()),
                             "name": [c[1] for c in CALYCES],
                             "n_vertices": pa.array([c[2] for c in CALYCES], pa.int64()),
                             "centroid_x_mm": [1.0, 2.0, 3.0], "centroid_y_mm": [0.0] * 3,
                             "centroid_z_mm": [0.0] * 3, "area_mm2": [10.0] * 3}), calyces)
    sheet = [["ref", "P1", "reference", "expert", "slow", "none", "2026-01-01", "s", "r.mp4", ""],
             ["q1", "P1", "query", "t1", "normal", "none", "2026-01-02", "s", "q1.mp4", ""],
             ["q2", "P1", "query", "t2", "normal", "none", "2026-01-02", "s", "q2.mp4", ""],
             ["q3", "P1", "query", "t1", "normal", "none", "2026-01-09", "s", "q3.mp4", ""]]
    samples = tmp_path / "videos.tsv"
    samples.write_text("\n".join("\t".join(r) for r in [HEADER, *sheet]) + "\n")
    vis, poses = {}, {}
    plans = {"q1": ({2: True, 3: True, 4: False}, {3: 1.0, 2: 2.5}, 50, 0.5, None),
             "q2": ({2: True, 3: False, 4: False}, {2: 0.4}, 31, 1.0, None),
             "q3": ({2: False, 3: False, 4: False}, {}, 40, 1.0, np.arange(40) % 10 == 0)}
    for v, (visited, first, n, step, loc) in plans.items():
        poses[v] = write_poses(tmp_path / f"poses_{v}.parquet", n, step, loc)
        vis[v] = tmp_path / f"vis_{v}.parquet"
        write_visitation(vis[v], v, visited, first)
    ann = tmp_path / "annotations.tsv"
    ann.write_text("video_id\tcalyx_label\tvisited\tintent\n"
                   "q1\t2\t1\tvisit\nq1\t3\t1\tvisit\nq1\t4\t1\tvisit\n"
                   "q2\t2\t1\tvisit\nq2\t3\t0\tglance\nq2\t4\t0\tnone\n")
    return {"samples": samples, "visitation": vis, "poses": poses, "calyces": {"P1": calyces},
            "annotations": ann, "db": tmp_path / "out" / "cohort.duckdb"}


def build(c, **kw):
    return build_cohort_db(c["db"], samples=c["samples"], visitation=c["visitation"],
                           poses=c["poses"], calyces=c["calyces"],
                           annotations=c["annotations"], **kw)


def test_tables_and_views(cohort):
    counts = build(cohort)
    assert {"videos", "calyces", "visitation", "trajectory", "annotations", "missed_calyces",
            "commonly_missed", "trainee_progress", "exploration_metrics",
            "classification"} <= set(counts)
    assert counts["videos"] == 4 and counts["visitation"] == 9 and counts["calyces"] == 3
    assert counts["trajectory"] == 50 + 31 + 40
    videos = {r["video_id"]: r for r in rows_of(cohort["db"], "SELECT * FROM videos")}
    assert videos["ref"]["reliable"] is None and videos["ref"]["n_frames"] is None
    assert videos["q1"]["reliable"] and videos["q1"]["warning"] is None
    assert videos["q3"]["reliable"] is False and "10 %" in videos["q3"]["warning"]
    # 50 frames at 0.2 s spacing: 49 steps + one frame interval
    assert videos["q1"]["duration_s"] == pytest.approx(50 * 0.2)
    assert videos["q3"]["localized_fraction"] == pytest.approx(0.1)
    assert videos["q1"]["session_date"] == "2026-01-02"          # sheet columns kept as text


def test_missed_views_leave_out_unreliable_videos(cohort):
    build(cohort)
    missed = rows_of(cohort["db"], "SELECT video_id, calyx_id FROM missed_calyces")
    assert sorted((r["video_id"], r["calyx_id"]) for r in missed) == [
        ("q1", 4), ("q2", 3), ("q2", 4)]                          # q3 missed all, unreliable
    common = {r["calyx_id"]: r for r in rows_of(cohort["db"], "SELECT * FROM commonly_missed")}
    assert common[4]["times_missed"] == 2 and common[4]["miss_rate"] == pytest.approx(1.0)
    assert common[4]["trainees_missed"] == ["t1", "t2"]
    assert common[3]["times_missed"] == 1 and common[3]["miss_rate"] == pytest.approx(0.5)
    assert common[2]["times_missed"] == 0 and common[2]["n_videos"] == 2
    order = [r["calyx_id"] for r in rows_of(cohort["db"], "SELECT * FROM commonly_missed")]
    assert order == [4, 3, 2]                                     # most missed first


def test_exploration_metrics_and_progress(cohort):
    build(cohort)
    m = {r["video_id"]: r for r in rows_of(cohort["db"], "SELECT * FROM exploration_metrics")}
    assert m["q1"]["path_length_mm"] == pytest.approx(49 * 0.5)
    assert m["q2"]["path_length_mm"] == pytest.approx(30 * 1.0)
    assert m["q3"]["path_length_mm"] == pytest.approx(30.0)        # frames 0, 10, 20, 30
    assert m["q1"]["first_visit_order"] == "middle > upper"
    assert m["q1"]["n_visited"] == 2 and m["q1"]["share_visited"] == pytest.approx(2 / 3)
    assert m["q1"]["time_per_calyx_s"] == pytest.approx(4.0)
    traj = rows_of(cohort["db"], "SELECT cx_mm, cy_mm, cz_mm FROM trajectory "
                                 "WHERE video_id = 'q1' AND frame = 20")[0]
    assert (traj["cx_mm"], traj["cy_mm"], traj["cz_mm"]) == pytest.approx((5.0, 1.0, 2.0))
    prog = {(r["operator_id"], r["session_date"]): r
            for r in rows_of(cohort["db"], "SELECT * FROM trainee_progress")}
    assert set(prog) == {("t1", "2026-01-02"), ("t2", "2026-01-02")}   # q3 unreliable
    assert prog[("t2", "2026-01-02")]["share_visited"] == pytest.approx(1 / 3)


def test_classification_view(cohort):
    build(cohort)
    rows = rows_of(cohort["db"], "SELECT * FROM classification")
    assert len(rows) == 6
    wrong = [(r["video_id"], r["calyx_id"]) for r in rows if not r["correct"]]
    assert wrong == [("q1", 4)]
    assert {r["calyx_name"] for r in rows} == {"upper", "middle", "lower"}


def test_rotated_camera_centre(cohort, tmp_path):
    """The SQL centre -R^T t matches numpy for a general rotation."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_rotvec([0.3, -1.1, 0.7])
    c = np.array([4.0, -2.0, 7.5])
    t = -q.as_matrix() @ c
    xyzw = q.as_quat()
    p = cohort["poses"]["q2"]
    tab = pq.read_table(p).to_pydict()
    tab["qw"][0], tab["qx"][0], tab["qy"][0], tab["qz"][0] = xyzw[3], *xyzw[:3]
    tab["tx"][0], tab["ty"][0], tab["tz"][0] = t
    pq.write_table(pa.table(tab, schema=pq.read_schema(p)), p)
    build(cohort)
    r = rows_of(cohort["db"], "SELECT cx_mm, cy_mm, cz_mm FROM trajectory "
                              "WHERE video_id = 'q2' AND frame = 0")[0]
    assert (r["cx_mm"], r["cy_mm"], r["cz_mm"]) == pytest.approx(tuple(c), abs=1e-9)


def test_failed_rebuild_keeps_the_old_database(cohort):
    build(cohort)
    before = cohort["db"].read_bytes()
    cohort["visitation"]["q2"].write_bytes(b"not a parquet file")
    with pytest.raises(duckdb.Error):
        build(cohort)
    assert cohort["db"].read_bytes() == before
    assert sorted(p.name for p in cohort["db"].parent.iterdir()) == ["cohort.duckdb"]


def test_missing_input_names_the_file(cohort):
    cohort["poses"]["q1"].unlink()
    with pytest.raises(FileNotFoundError, match="poses_q1.parquet"):
        build(cohort)
    assert not cohort["db"].exists()


def test_without_annotations(cohort):
    cohort["annotations"] = None
    counts = build(cohort)
    assert "annotations" not in counts and "classification" not in counts


def test_cli_show(cohort):
    build(cohort)
    exe = Path(sys.executable).parent / "calyxcheck"
    proc = subprocess.run([str(exe), "cohort", "--db", str(cohort["db"]), "--show",
                           "commonly-missed"], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[1].split()[:3] == ["phantom_id", "calyx_id", "calyx_name"]
    assert lines[3].split()[:3] == ["P1", "4", "lower"] and "100 %" in lines[3]
    cols, rows = query(cohort["db"], "commonly_missed")
    assert format_rows(cols, rows).count("\n") == len(rows) + 1
    with pytest.raises(ValueError, match="no table or view"):
        query(cohort["db"], "nonsense")


# ==================================================================== threshold calibration
def test_stratified_folds_spread_each_class():
    truth = np.array([True] * 13 + [False] * 7)
    fold = stratified_folds(truth, 5, np.random.default_rng(1))
    for cls in (True, False):
        counts = np.bincount(fold[truth == cls], minlength=5)
        assert counts.max() - counts.min() <= 1
    assert np.bincount(fold, minlength=5).max() - np.bincount(fold, minlength=5).min() <= 1


def test_cross_validation_learns_the_midpoint():
    rng = np.random.default_rng(0)
    pos = rng.uniform(0.8, 1.0, 30)
    neg = rng.uniform(0.0, 0.3, 10)
    scores = np.r_[pos, neg]
    truth = np.r_[np.ones(30, bool), np.zeros(10, bool)]
    out = cross_validate(scores, np.full(40, 10.0), truth, folds=5, repeats=5, seed=3,
                         visitation_conf={"mode": "dwell", "min_dwell_s": 2.5})
    mid = 0.5 * (pos.mean() + neg.mean())
    assert out["vs_thd"] == pytest.approx(mid, abs=0.03)
    assert out["vs_thd_sd"] < 0.03
    assert out["accuracy"]["mean"] == 1.0 and out["accuracy"]["ci95"] == [1.0, 1.0]
    assert len(out["accuracy"]["per_repeat"]) == 5


def test_cross_validation_dwell_mode_catches_glances():
    # glances: high score, short dwell, annotated missed -> only the dwell mode gets them right
    scores = np.r_[np.full(20, 0.9), np.full(6, 0.7), np.full(6, 0.1)]
    dwell = np.r_[np.full(20, 5.0), np.full(6, 1.0), np.full(6, 0.2)]
    truth = np.r_[np.ones(20, bool), np.zeros(12, bool)]
    out = cross_validate(scores, dwell, truth, folds=4, repeats=3, seed=0,
                         visitation_conf={"mode": "dwell", "min_dwell_s": 2.5})
    assert out["accuracy"]["mean"] == 1.0
    assert out["accuracy_paper_mode"]["mean"] < 0.9       # threshold ~0.6: glances pass it
    lo, hi = out["accuracy_paper_mode"]["ci95"]
    assert lo <= out["accuracy_paper_mode"]["mean"] <= hi


def test_cross_validation_needs_both_classes():
    with pytest.raises(ValueError, match="annotated missed"):
        cross_validate(np.ones(10), np.ones(10), np.r_[np.ones(9, bool), [False]])


# ======================================================================= evaluation summary
def test_wilson_interval():
    lo, hi = wilson_ci95(40, 40)
    assert hi == 1.0 and lo == pytest.approx(0.9124, abs=1e-4)
    lo, hi = wilson_ci95(69, 74)          # the paper's 69/74
    assert lo == pytest.approx(0.8514, abs=1e-3) and hi == pytest.approx(0.9707, abs=1e-3)


def test_pooled_mean_std_matches_concatenation():
    rng = np.random.default_rng(2)
    a, b = rng.normal(1, 0.3, 50), rng.normal(2, 0.5, 80)
    got = _pooled_mean_std([(a.mean(), a.std(), 50), (b.mean(), b.std(), 80)])
    allv = np.r_[a, b]
    assert got["mean"] == pytest.approx(allv.mean()) and got["std"] == pytest.approx(allv.std())


def test_summarize_pools_frames_and_calyces():
    ev = {"q1": {"n_frames": 100, "localized_fraction": 0.9, "em": None,
                 "classification": {"calyces": [{"calyx_id": 2, "correct": True},
                                                {"calyx_id": 3, "correct": False}]}},
          "q2": {"n_frames": 300, "localized_fraction": 0.5,
                 "em": {"mean_mm": 1.0, "std_mm": 0.5, "n_targets": 90},
                 "classification": {"calyces": [{"calyx_id": 2, "correct": True}]}}}
    errs = {"q1": np.arange(10.0), "q2": np.array([100.0])}
    s = summarize(ev, gt_errors=errs, accuracy={"P1": {"chamfer_mean_mm": 0.3}}, vs_thd=0.45)
    assert s["classification"]["n_calyces"] == 3 and s["classification"]["n_correct"] == 2
    assert s["classification"]["errors"] == [{"calyx_id": 3, "correct": False, "video_id": "q1"}]
    assert s["classification"]["vs_thd"] == 0.45
    assert s["query_pose_error_mm"]["n_frames"] == 11 and s["query_pose_error_mm"]["n_gross"] == 1
    assert s["query_pose_error_mm"]["median"] == pytest.approx(5.0)
    assert s["localized_fraction"] == pytest.approx((90 + 150) / 400)
    assert s["em_query_pose_error_mm"] == {"mean": 1.0, "std": 0.5, "n_frames": 90}
    assert math.isclose(s["reference"]["P1"]["chamfer_mean_mm"], 0.3)
