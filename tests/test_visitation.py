"""Stage 'visitation': scores, dwell and first-seen times against trajectories' known intents,
and the classification rules on small constructed tables.

The world (phantom, mesh, trainee trajectory, poses in the 'localize' contract) is the one of
``test_visibility``: in one major calyx one minor calyx is visited and the other only glanced
into; both minor calyces of the other major are skipped, so the scope never enters that major.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from worlds import make_world

from calyxcheck.visibility import VISIBILITY_SCHEMA
from calyxcheck.visibility import visibility_main
from calyxcheck.visitation import (
    DEFAULT_CONF,
    VISITATION_SCHEMA,
    classify,
    frame_interval_s,
    visitation_main,
    visitation_table,
)

DT = 2 / 30   # frame interval of the world's poses table: every 2nd frame of a 30 fps video


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    w = make_world(tmp_path_factory.mktemp("world"))
    m = w["mesh"]
    w["visibility_path"] = w["dir"] / "visibility.parquet"
    visibility_main(w["poses_path"], m["ply"], m["labels"], m["calyces"], w["intrinsics"],
                    w["mask_png"], w["visibility_path"], conf={})
    return w


def run_main(world, out, conf=None, visibility=None, poses=None):
    return visitation_main(visibility or world["visibility_path"], poses or world["poses_path"],
                           world["mesh"]["calyces"], "trainee-1", out, conf)


def rows_by_calyx(table: pa.Table) -> dict[int, dict]:
    return {r["calyx_id"]: r for r in table.to_pylist()}


# ----------------------------------------------------------------------------- ground truth
def test_visited_calyx_scores_high_skipped_ones_zero_and_a_glance_is_brief(world, tmp_path):
    table = run_main(world, tmp_path / "visitation.parquet")
    rows = rows_by_calyx(table)
    visit, glance, skips = rows[world["visit"]], rows[world["glance"]], world["skips"]
    traj = world["traj"]
    # measured: visit 0.95, glance 0.52, skipped 0.0 (the scope never enters their major)
    assert visit["score"] > 0.8
    assert visit["visited"]
    for s in skips:
        assert rows[s]["score"] < 0.02 and not rows[s]["visited"]
        assert rows[s]["dwell_s"] == 0.0 and rows[s]["first_seen_s"] is None
    # measured dwell: visit 6.6 s, glance 2.1 s; the glance is at the mouth, never inside
    assert glance["dwell_s"] < 0.5 * visit["dwell_s"]
    assert glance["n_frames_in_view"] > 0 and glance["score"] < visit["score"]
    assert visit["dwell_s"] == pytest.approx(visit["n_frames_in_view"] * DT)
    # in view before the camera enters the calyx, but not long before (it looks in first)
    entered = np.nonzero(traj.in_calyx == world["visit"])[0][0] / traj.fps
    assert entered - 3.0 < visit["first_seen_s"] <= entered
    # the visit's view time is at least the time the camera spends inside it
    inside_s = (traj.in_calyx == world["visit"]).sum() / traj.fps
    assert visit["dwell_s"] > 0.5 * inside_s
    # time inside: measured visit 2.2 s of the anatomy's 2.97 s (its mouth and the unlocalized
    # frames are not counted), glance 0
    assert 0.6 * inside_s <= visit["inside_s"] <= inside_s + DT
    assert glance["inside_s"] < DEFAULT_CONF["min_inside_s"] <= visit["inside_s"]
    assert all(rows[s]["inside_s"] == 0.0 for s in skips)
    # seen close up (default mode): measured visit 0.94 (all it saw), glance 0.25: the default
    # rule calls the glance missed
    assert glance["near_score"] < DEFAULT_CONF["min_near_score"] <= visit["near_score"]
    assert visit["near_score"] <= visit["score"] and glance["near_score"] <= glance["score"]
    assert not glance["visited"] and all(rows[s]["near_score"] == 0.0 for s in skips)


def test_visitation_table_follows_the_contract(world, tmp_path):
    out = tmp_path / "visitation" / "v.parquet"
    run_main(world, out)
    read = pq.read_table(out)
    assert read.schema.remove_metadata() == VISITATION_SCHEMA
    assert read.column_names == ["video_id", "calyx_id", "calyx_name", "n_vertices", "score",
                                 "dwell_s", "first_seen_s", "n_frames_in_view", "visited",
                                 "inside_s", "near_score"]
    calyces = pq.read_table(world["mesh"]["calyces"])
    assert read["calyx_id"].to_pylist() == calyces["calyx_id"].to_pylist()   # every calyx
    assert read["calyx_name"].to_pylist() == calyces["name"].to_pylist()
    assert read["n_vertices"].to_pylist() == calyces["n_vertices"].to_pylist()
    assert set(read["video_id"].to_pylist()) == {"trainee-1"}
    meta = {k.decode(): json.loads(v) for k, v in read.schema.metadata.items()}
    assert meta["conf"] == DEFAULT_CONF
    assert meta["frame_interval_s"] == pytest.approx(DT)
    assert not list(out.parent.glob(".*.tmp*"))
    # the score is the share of distinct vertices over the video
    vis = pq.read_table(world["visibility_path"])
    for r in read.to_pylist():
        seen = [v for row in vis.to_pylist() if row["calyx_id"] == r["calyx_id"]
                for v in row["vertices"]]
        assert r["score"] == pytest.approx(len(set(seen)) / r["n_vertices"])
        near = [v for row in vis.to_pylist() if row["calyx_id"] == r["calyx_id"]
                for v in row["near_vertices"]]
        assert r["near_score"] == pytest.approx(len(set(near)) / r["n_vertices"])


def test_interpolated_frames_are_left_out_on_request(world, tmp_path):
    both = rows_by_calyx(run_main(world, tmp_path / "a.parquet"))
    conf = {"use_interpolated": False}
    without = rows_by_calyx(run_main(world, tmp_path / "b.parquet", conf))
    vis = pq.read_table(world["visibility_path"]).to_pylist()
    for cid, r in without.items():
        n = both[cid]["n_vertices"]
        kept = [row for row in vis if row["calyx_id"] == cid and not row["interpolated"]]
        in_view = [row for row in kept if row["n_seen"] / n >= DEFAULT_CONF["min_view_share"]]
        assert r["n_frames_in_view"] == len(in_view)
        assert r["score"] == pytest.approx(len({v for row in kept for v in row["vertices"]}) / n)
        assert r["score"] <= both[cid]["score"]
    visit = world["visit"]
    dropped = both[visit]["n_frames_in_view"] - without[visit]["n_frames_in_view"]
    assert dropped > 5                       # every 5th localized frame is interpolated
    assert without[visit]["dwell_s"] == pytest.approx(both[visit]["dwell_s"] - dropped * DT)


# ----------------------------------------------------------------------------- constructed
def constructed(seen: dict[int, list[tuple[int, list[int]]]], n_frames: int = 40,
                dt: float = 0.1, interpolated: set[int] = frozenset(),
                inside: dict[int, set[int]] | None = None, near: dict[int, int] | None = None):
    """Visibility, poses and calyx tables of a made-up video.

    ``seen``: calyx id -> [(frame, vertex ids)]; calyx ids 10 and 20 have 100 vertices each,
    30 has 50. ``inside``: calyx id -> the frames whose camera is inside it (they must be among
    its ``seen`` frames). ``near``: calyx id -> vertex id below which its seen vertices are
    also seen close up (default: none is). Frames are ``0 .. n_frames - 1`` at ``dt`` seconds; the odd ones from
    30 on are not localized (they leave the median frame interval at ``dt``).
    """
    inside, near = inside or {}, near or {}
    rows = []
    for cid, frames in seen.items():
        for f, verts in frames:
            rows.append({"frame": f, "t_s": f * dt, "calyx_id": cid, "n_seen": len(verts),
                         "vertices": sorted(verts), "interpolated": f in interpolated,
                         "camera_inside": f in inside.get(cid, set()),
                         "near_vertices": sorted(v for v in verts if v < near.get(cid, 0))})
    rows.sort(key=lambda r: (r["frame"], r["calyx_id"]))
    vis = pa.Table.from_pylist(rows, schema=VISIBILITY_SCHEMA)
    frame = np.arange(n_frames)
    loc = (frame < 30) | (frame % 2 == 0)
    nan = np.where(loc, 0.0, np.nan)
    poses = pa.table({
        "frame": pa.array(frame, pa.int64()), "t_s": frame * dt, "localized": loc,
        "reason": pa.array([None if ok else "no pose" for ok in loc], pa.string()),
        "qw": np.where(loc, 1.0, np.nan), "qx": nan, "qy": nan, "qz": nan,
        "tx": nan, "ty": nan, "tz": nan,
        "n_inliers": pa.array(np.full(n_frames, 50), pa.int32()),
        "interpolated": pa.array([int(f) in interpolated for f in frame])})
    calyces = pa.table({"calyx_id": pa.array([10, 20, 30], pa.int32()),
                        "name": ["a", "b", "c"], "n_vertices": pa.array([100, 100, 50])})
    return vis, poses, calyces


def test_dwell_mode_rejects_a_high_scoring_glance_that_paper_mode_accepts():
    # calyx 10: 60 distinct vertices in 3 frames (0.3 s) -- a quick, wide glance;
    # calyx 20: 50 distinct vertices spread over 10 frames (1.0 s); 30: 4 vertices once.
    seen = {10: [(f, list(range(20 * k, 20 * k + 20))) for k, f in enumerate((4, 5, 6))],
            20: [(f, list(range(min(5 * k, 40), min(5 * k, 40) + 10)))
                 for k, f in enumerate(range(10, 20))],
            30: [(2, [1, 2, 3, 4])]}
    vis, poses, calyces = constructed(seen)
    base = {"min_view_share": 0.05, "min_dwell_s": 0.5}  # the mechanism, not the defaults
    paper = rows_by_calyx(visitation_table(vis, poses, calyces, "v", {**base, "mode": "paper"}))
    dwell = rows_by_calyx(visitation_table(vis, poses, calyces, "v", {**base, "mode": "dwell"}))
    assert frame_interval_s(poses) == pytest.approx(0.1)
    assert paper[10]["score"] == pytest.approx(0.6) and paper[20]["score"] == pytest.approx(0.5)
    assert paper[10]["dwell_s"] == pytest.approx(0.3) and paper[20]["dwell_s"] == pytest.approx(1.0)
    assert paper[10]["visited"] and paper[20]["visited"]
    assert not dwell[10]["visited"] and dwell[20]["visited"]
    # calyx 30: 4 of 50 vertices (8 %) once: in view (>= 5 %), far from visited
    assert paper[30]["n_frames_in_view"] == 1 and paper[30]["first_seen_s"] == pytest.approx(0.2)
    assert not paper[30]["visited"]
    assert paper[10]["first_seen_s"] == pytest.approx(0.4)
    # a frame that sees less than min_view_share adds to the score but not to the dwell
    high = rows_by_calyx(visitation_table(vis, poses, calyces, "v", {**base, "min_view_share": 0.15}))
    assert high[20]["n_frames_in_view"] == 0 and high[20]["first_seen_s"] is None
    assert high[20]["score"] == pytest.approx(0.5) and not high[20]["visited"]
    assert high[10]["n_frames_in_view"] == 3


def test_inside_mode_rejects_a_long_look_from_the_mouth_and_keeps_a_short_visit():
    # calyx 10: looked at for 2 s (20 frames, 70 % of it) without entering -- what dwell mode
    # takes for a visit; calyx 20: in view 0.8 s, the scope inside it for 0.8 s
    seen = {10: [(f, list(range(70))) for f in range(0, 20)],
            20: [(f, list(range(60))) for f in range(20, 28)]}
    vis, poses, calyces = constructed(seen, inside={20: set(range(20, 28))})
    base = {"min_view_share": 0.1, "min_dwell_s": 1.5, "min_inside_s": 0.5}
    dwell = rows_by_calyx(visitation_table(vis, poses, calyces, "v", {**base, "mode": "dwell"}))
    inside = rows_by_calyx(visitation_table(vis, poses, calyces, "v", {**base, "mode": "inside"}))
    assert dwell[10]["visited"] and not dwell[20]["visited"]
    assert not inside[10]["visited"] and inside[20]["visited"]
    assert inside[10]["inside_s"] == 0.0 and inside[20]["inside_s"] == pytest.approx(0.8)
    assert inside[20]["dwell_s"] == pytest.approx(0.8) and inside[30]["inside_s"] == 0.0
    # a visitation table written before the column existed is refused with the remedy
    with pytest.raises(ValueError, match="camera_inside.*older version.*visibility"):
        visitation_table(vis.drop_columns(["camera_inside"]), poses, calyces, "v", base)


def test_near_mode_tells_a_look_from_the_mouth_from_exploring_a_shallow_cup():
    # calyx 10: behind a mouth wider than itself, looked into for 2 s; the camera at the mouth
    # counts as inside, and 70 % of the wall is seen, all of it from afar (10 % close up).
    # calyx 20: a shallow cup explored from its mouth, never "inside", 90 % seen, 80 % close up
    seen = {10: [(f, list(range(70))) for f in range(0, 20)],
            20: [(f, list(range(10 * (f - 20), 10 * (f - 20) + 30))) for f in range(20, 27)]}
    vis, poses, calyces = constructed(seen, inside={10: set(range(0, 20))},
                                      near={10: 10, 20: 80})
    base = {"min_inside_s": 0.5, "min_near_score": 0.65}
    inside = rows_by_calyx(visitation_table(vis, poses, calyces, "v", {**base, "mode": "inside"}))
    near = rows_by_calyx(visitation_table(vis, poses, calyces, "v", {**base, "mode": "near"}))
    assert inside[10]["visited"] and not inside[20]["visited"]
    assert not near[10]["visited"] and near[20]["visited"]
    assert near[10]["near_score"] == pytest.approx(0.1)
    assert near[20]["score"] == pytest.approx(0.9) and near[20]["near_score"] == pytest.approx(0.8)
    assert near[30]["near_score"] == 0.0 and not near[30]["visited"]
    # seen close up but too little of it in all: the score rule still applies
    low = rows_by_calyx(visitation_table(vis, poses, calyces, "v",
                                         {**base, "mode": "near", "vs_thd": 0.95}))
    assert not low[20]["visited"]
    # a visibility table written before the column existed is refused with the remedy
    with pytest.raises(ValueError, match="near_vertices.*older version.*visibility"):
        visitation_table(vis.drop_columns(["near_vertices"]), poses, calyces, "v", base)


def test_classify_thresholds():
    scores = np.array([0.45, 0.46, 0.9, 0.9, 0.1])
    dwell = np.array([5.0, 5.0, 0.5, 0.49, 9.0])
    inside = np.array([1.0, 0.7, 0.69, 2.0, 3.0])
    assert classify(scores, dwell, {"mode": "dwell", "min_dwell_s": 0.5}).tolist() == \
        [False, True, True, False, False]
    assert classify(scores, dwell, {"mode": "paper"}).tolist() == [False, True, True, True, False]
    assert classify(scores, dwell, {"mode": "dwell", "vs_thd": 0.05, "min_dwell_s": 0.0}).all()
    assert classify(scores, dwell, {"mode": "inside"}, inside).tolist() == \
        [False, True, False, True, False]
    near = np.array([1.0, 0.65, 0.64, 0.9, 1.0])
    assert classify(scores, dwell, {}, inside, near).tolist() == [False, True, False, True, False]
    with pytest.raises(ValueError, match="needs the times inside"):
        classify(scores, dwell, {"mode": "inside"})
    with pytest.raises(ValueError, match="needs the near scores"):
        classify(scores, dwell, {}, inside)
    with pytest.raises(ValueError, match="mode"):
        classify(scores, dwell, {"mode": "both"})
    with pytest.raises(ValueError, match="unknown visitation settings: vs_thr"):
        classify(scores, dwell, {"vs_thr": 0.5})


def test_a_calyx_seen_only_in_interpolated_frames():
    vis, poses, calyces = constructed({20: [(f, list(range(10 * f, 10 * f + 10)))
                                            for f in range(8)]},
                                      interpolated=set(range(8)))
    base = {"mode": "dwell", "min_dwell_s": 0.5}  # 8 frames at 10 fps
    on = rows_by_calyx(visitation_table(vis, poses, calyces, "v", base))
    off = rows_by_calyx(visitation_table(vis, poses, calyces, "v", {**base, "use_interpolated": False}))
    assert on[20]["score"] == pytest.approx(0.8) and on[20]["visited"]
    assert off[20]["score"] == 0.0 and off[20]["dwell_s"] == 0.0
    assert off[20]["first_seen_s"] is None and not off[20]["visited"]
    assert [r["score"] for r in off.values()] == [0.0, 0.0, 0.0]       # every calyx has a row


def test_bad_inputs_name_the_file(world, tmp_path):
    vis, poses, calyces = constructed({40: [(1, [1, 2])]})
    for name, table in (("vis.parquet", vis), ("poses.parquet", poses),
                        ("cal.parquet", calyces)):
        pq.write_table(table, tmp_path / name)
    with pytest.raises(ValueError, match=r"vis\.parquet.*calyx id\(s\) \[40\].*cal\.parquet"):
        visitation_main(tmp_path / "vis.parquet", tmp_path / "poses.parquet", tmp_path / "cal.parquet",
                        "v", tmp_path / "out.parquet")
    pq.write_table(poses.drop_columns(["t_s"]), tmp_path / "poses_no_t.parquet")
    with pytest.raises(ValueError, match=r"poses_no_t\.parquet.*t_s"):
        visitation_main(world["visibility_path"], tmp_path / "poses_no_t.parquet",
                        world["mesh"]["calyces"], "v", tmp_path / "out.parquet")
    pq.write_table(vis.drop_columns(["vertices"]), tmp_path / "vis_no_v.parquet")
    with pytest.raises(ValueError, match=r"vis_no_v\.parquet.*vertices"):
        visitation_main(tmp_path / "vis_no_v.parquet", tmp_path / "poses.parquet",
                        tmp_path / "cal.parquet", "v", tmp_path / "out.parquet")
    with pytest.raises(FileNotFoundError, match=r"missing\.parquet"):
        visitation_main(tmp_path / "missing.parquet", tmp_path / "poses.parquet",
                        tmp_path / "cal.parquet", "v", tmp_path / "out.parquet")
    assert not (tmp_path / "out.parquet").exists()


def test_a_video_with_no_localized_frame_misses_every_calyx(world, tmp_path, caplog):
    """Valid, empty outputs and a warning, not a crash."""
    poses = pq.read_table(world["poses_path"])
    n = poses.num_rows
    nan = pa.array([float("nan")] * n)
    failed = poses.set_column(poses.schema.get_field_index("localized"), "localized",
                              pa.array([False] * n))
    failed = failed.set_column(failed.schema.get_field_index("reason"), "reason",
                               pa.array(["no_retrieval_match"] * n))
    failed = failed.set_column(failed.schema.get_field_index("interpolated"), "interpolated",
                               pa.array([False] * n))
    for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz"):
        failed = failed.set_column(failed.schema.get_field_index(c), c, nan)
    pq.write_table(failed, tmp_path / "poses.parquet")
    with caplog.at_level("WARNING"):
        m = world["mesh"]
        vis = visibility_main(tmp_path / "poses.parquet", m["ply"], m["labels"], m["calyces"],
                              world["intrinsics"], world["mask_png"], tmp_path / "vis.parquet")
    assert vis.num_rows == 0 and "every calyx" in caplog.text
    out = visitation_main(tmp_path / "vis.parquet", tmp_path / "poses.parquet", m["calyces"], "v",
                          tmp_path / "visit.parquet")
    assert out.num_rows == pq.read_table(m["calyces"]).num_rows
    assert not any(out["visited"].to_pylist()) and set(out["score"].to_pylist()) == {0.0}
