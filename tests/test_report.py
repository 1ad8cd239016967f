"""Visual feedback (calyxcheck.report): verdicts, the per-video picture, the cohort page and
its headless-Chromium screenshot.

The world is small and known: a "pelvis" sphere at the origin and three "calyx" spheres on
the +x, -x and +z axes (labels 2, 3, 4). A dozen poses sit inside the pelvis; calyx 2 is in
view in frames planted by hand (visited), calyx 4 in one frame (glanced) and calyx 3 never
(missed). The visitation table is computed from that visibility by the project's own stage.
"""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trimesh

from calyxcheck.camera import look_at, pose_to_qt
from calyxcheck.report import (
    GAP_PX,
    MARGIN_PX,
    STATE_RGB,
    calyx_states,
    cohort_html,
    find_chromium,
    video_report_main,
    screenshot_html,
    video_report,
)
from calyxcheck.visibility import POSES_COLUMNS, VISIBILITY_SCHEMA, MeshIndex
from calyxcheck.visitation import VISITATION_SCHEMA, visitation_table

VISITED, MISSED, GLANCED = 2, 3, 4
CENTRES = {1: (0.0, 0.0, 0.0), VISITED: (20.0, 0.0, 0.0), MISSED: (-20.0, 0.0, 0.0),
           GLANCED: (0.0, 0.0, 20.0)}
RADII = {1: 6.0, VISITED: 4.0, MISSED: 4.0, GLANCED: 4.0}
NAMES = {VISITED: "cup-a", MISSED: "cup-b", GLANCED: "cup-c"}
DT = 0.5                      # s between the poses table's frames
N_FRAMES = 12
NOT_LOCALIZED = {3}
INTERPOLATED = {7}
IN_VIEW = {VISITED: {4: 0.6, 5: 0.5, 6: 0.5, 8: 0.1}, GLANCED: {2: 0.3}}   # frame -> share
CONF = {"vs_thd": 0.45, "min_view_share": 0.2, "min_dwell_s": 1.0, "mode": "dwell"}


def _mesh():
    parts, labels = [], []
    for lab, c in CENTRES.items():
        s = trimesh.creation.icosphere(subdivisions=3, radius=RADII[lab])
        s.apply_translation(c)
        parts.append(s)
        labels.append(np.full(len(s.vertices), lab, np.int32))
    mesh = trimesh.util.concatenate(parts)
    return mesh, np.concatenate(labels)


def _poses() -> pa.Table:
    rows = {k: [] for k in POSES_COLUMNS}
    for f in range(N_FRAMES):
        eye = np.array([-3.0 + 6.0 * f / (N_FRAMES - 1), 0.0, 0.0])
        R, t = look_at(eye, [1.0, 0.2, 0.1], [0.0, 0.0, 1.0])
        qt = pose_to_qt(R[None], t[None])[0]
        loc = f not in NOT_LOCALIZED
        rows["frame"].append(f)
        rows["t_s"].append(f * DT)
        rows["localized"].append(loc)
        rows["reason"].append(None if loc else "few inliers")
        for k, v in zip(["qw", "qx", "qy", "qz", "tx", "ty", "tz"], qt):
            rows[k].append(float(v) if loc else None)
        rows["n_inliers"].append(100 if loc else 3)
        rows["interpolated"].append(f in INTERPOLATED)
    return pa.table({k: pa.array(v, POSES_COLUMNS[k]) for k, v in rows.items()})


def _visibility(index: MeshIndex) -> pa.Table:
    cols = {k: [] for k in VISIBILITY_SCHEMA.names}
    for f in range(N_FRAMES):
        for cid in sorted(IN_VIEW):
            share = IN_VIEW[cid].get(f)
            if share is None:
                continue
            ids = np.nonzero(index.vertex_labels == cid)[0]
            seen = ids[: round(share * len(ids))].astype(np.int32)
            cols["frame"].append(f)
            cols["t_s"].append(f * DT)
            cols["calyx_id"].append(cid)
            cols["n_seen"].append(len(seen))
            cols["vertices"].append(seen.tolist())
            cols["interpolated"].append(f in INTERPOLATED)
            cols["camera_inside"].append(False)
            cols["near_vertices"].append(seen.tolist())
    meta = {"conf": json.dumps({"grid_step_px": 4, "max_view_depth_mm": 30.0,
                                "mark": "triangle"})}
    return pa.table({f.name: pa.array(cols[f.name], f.type) for f in VISIBILITY_SCHEMA},
                    schema=VISIBILITY_SCHEMA.with_metadata(meta))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    mesh, labels = _mesh()
    ids = [VISITED, MISSED, GLANCED]
    index = MeshIndex.from_arrays(mesh.vertices, mesh.faces, labels, ids,
                                  [NAMES[i] for i in ids])
    calyces = pa.table({"calyx_id": pa.array(ids, pa.int32()),
                        "name": [NAMES[i] for i in ids],
                        "n_vertices": pa.array(index.calyx_n_vertices, pa.int64())})
    poses = _poses()
    vis = _visibility(index)
    visitation = visitation_table(vis, poses, calyces, "vid-1", CONF)
    files = {"ply": d / "ct_mesh.ply", "labels": d / "vertex_labels.parquet",
             "calyces": d / "calyces.parquet", "poses": d / "poses.parquet",
             "visibility": d / "visibility.parquet", "visitation": d / "visitation.parquet"}
    mesh.export(files["ply"])
    pq.write_table(pa.table({"vertex": np.arange(len(labels)), "calyx_id": labels}),
                   files["labels"])
    pq.write_table(calyces, files["calyces"])
    pq.write_table(poses, files["poses"])
    pq.write_table(vis, files["visibility"])
    pq.write_table(visitation, files["visitation"])
    return {"dir": d, "index": index, "poses": poses, "visibility": vis,
            "visitation": visitation, "files": files}


def _report(world, **kw):
    layout: dict = {}
    img = video_report(world["index"], world["poses"], world["visitation"], world["visibility"],
                       title="vid-1 | operator t-1 | 1 of 3 calyces visited",
                       subtitle="test", layout=layout, **kw)
    return img, layout


# ----------------------------------------------------------------------------- verdicts
def test_calyx_states_of_planted_rows():
    rows = [  # calyx_id, score, n_frames_in_view, visited
        (1, 0.9, 40, True),     # visited
        (2, 0.7, 10, False),    # seen well but too briefly: glanced
        (3, 0.2, 1, False),     # one frame in view: glanced
        (4, 0.5, 0, False),     # never "in view" but score above vs_thd: glanced
        (5, 0.3, 0, False),     # missed
        (6, 0.0, 0, False),     # missed
    ]
    cols = dict(zip(["calyx_id", "score", "n_frames_in_view", "visited"], zip(*rows)))
    table = pa.table({"video_id": ["v"] * len(rows), "calyx_id": pa.array(cols["calyx_id"],
                                                                            pa.int32()),
                      "calyx_name": [f"c{i}" for i in cols["calyx_id"]],
                      "n_vertices": pa.array([100] * len(rows), pa.int64()),
                      "score": list(cols["score"]), "dwell_s": [0.0] * len(rows),
                      "first_seen_s": [None] * len(rows),
                      "n_frames_in_view": pa.array(cols["n_frames_in_view"], pa.int32()),
                      "visited": list(cols["visited"]),
                      "inside_s": [0.0] * len(rows), "near_score": list(cols["score"])},
                     schema=VISITATION_SCHEMA)
    assert calyx_states(table) == {1: "visited", 2: "glanced", 3: "glanced", 4: "glanced",
                                   5: "missed", 6: "missed"}
    # a stricter score threshold in the table's own conf turns the score-only glance missed
    strict = table.replace_schema_metadata({"conf": json.dumps({"vs_thd": 0.6})})
    assert calyx_states(strict)[4] == "missed"
    assert calyx_states(strict)[2] == "glanced"


def test_world_states(world):
    assert calyx_states(world["visitation"]) == {VISITED: "visited", MISSED: "missed",
                                                 GLANCED: "glanced"}


# ----------------------------------------------------------------------------- the picture
def test_report_size_and_layout(world):
    view_px = 160
    img, layout = _report(world, view_px=view_px, supersample=1)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[1] == 2 * MARGIN_PX + 3 * view_px + 2 * GAP_PX
    assert layout["size"] == (img.shape[1], img.shape[0])
    assert [v["name"] for v in layout["views"]] == ["front", "side", "top"]
    # the views and the timeline do not overlap and fit in the picture
    bottom_of_views = layout["views"][0]["origin"][1] + view_px
    tl = layout["timeline"]
    assert min(y0 for y0, _ in tl["rows"].values()) > bottom_of_views
    assert tl["localized_row"][1] < img.shape[0]
    assert 0 < tl["x0"] < tl["x1"] <= img.shape[1]


def _median_bgr(img, u, v, r=1):
    u, v = round(u), round(v)
    patch = img[v - r:v + r + 1, u - r:u + r + 1].reshape(-1, 3).astype(int)
    return np.median(patch, axis=0)


def test_calyces_coloured_by_verdict_at_their_centroids(world):
    img, layout = _report(world, views=("front", "top"), view_px=200)
    index = world["index"]
    checked = 0
    for view in layout["views"]:
        cam, R, t = view["camera"], view["R"], view["t"]
        ox, oy = view["origin"]
        for cid in (VISITED, MISSED, GLANCED):
            if view["name"] == "top" and cid == GLANCED:
                continue
            c = index.vertices[index.vertex_labels == cid].mean(axis=0)
            u, v = cam.project((c @ R.T + t)[None])[0]
            assert 0 <= u < cam.width and 0 <= v < cam.height
            b, g, r = _median_bgr(img, ox + u, oy + v)
            if cid == VISITED:
                assert g > r + 60 and g > b + 40, (view["name"], (b, g, r))
            elif cid == MISSED:
                assert r > g + 100 and r > b + 100, (view["name"], (b, g, r))
            else:  # amber: red and green high, blue low
                assert r > 180 and g > 110 and b < 90, (view["name"], (b, g, r))
            checked += 1
    assert checked == 5
    # the background of a view is white and the trajectory (navy) is drawn somewhere
    ox, oy = layout["views"][0]["origin"]
    assert (img[oy + 2, ox + 2] == 255).all()
    panel = img[oy:oy + 200, ox:ox + 200].astype(int)
    navy = (np.abs(panel - np.array([140, 52, 24])).sum(axis=2) < 40)
    assert navy.sum() > 20


def test_timeline_cells_filled_exactly_in_the_planted_frames(world):
    img, layout = _report(world, view_px=120, supersample=1)
    tl = layout["timeline"]

    def cell(f, row):
        t = f * DT
        x = tl["x0"] + (t + DT / 2 - tl["t0"]) / (tl["t1"] - tl["t0"]) * (tl["x1"] - tl["x0"])
        y0, y1 = row
        return tuple(int(c) for c in img[(y0 + y1) // 2, round(x)])

    def bgr(rgb):
        return tuple(int(c) for c in rgb[::-1])

    for cid, state in ((VISITED, "visited"), (GLANCED, "glanced"), (MISSED, "missed")):
        full = bgr(STATE_RGB[state])
        filled = [f for f in range(N_FRAMES) if cell(f, tl["rows"][cid]) == full]
        in_view = sorted(f for f, s in IN_VIEW.get(cid, {}).items()
                         if s >= CONF["min_view_share"])
        assert filled == in_view, (cid, filled)
    # frame 8 saw 10 % of the visited calyx: below the table's min_view_share (0.2), tinted
    c8 = cell(8, tl["rows"][VISITED])
    assert c8 != bgr(STATE_RGB["visited"]) and c8 != (244, 244, 244) and c8 != (255, 255, 255)
    # the localized row: empty where not localized, lighter where interpolated
    loc = [cell(f, tl["localized_row"]) for f in range(N_FRAMES)]
    assert loc[3] == (244, 244, 244)
    estimated = {loc[f] for f in range(N_FRAMES) if f not in NOT_LOCALIZED | INTERPOLATED}
    assert len(estimated) == 1
    assert sum(loc[7]) > sum(next(iter(estimated)))


def test_timeline_underlines_the_frames_with_the_scope_inside(world):
    """camera_inside in frames 5 and 6 of the visited calyx (in view) and 9 (a row with nothing
    of it seen, as the visibility stage writes for the enclosing calyx): exactly those cells
    get the dark underline, and frame 9's cell is not tinted as if part of it were seen."""
    from calyxcheck.report.video import INK_RGB, _mix

    vis = world["visibility"]
    cols = {n: vis[n].to_pylist() for n in vis.column_names}
    inside = [cid == VISITED and f in (5, 6) for f, cid in zip(cols["frame"], cols["calyx_id"])]
    cols["camera_inside"] = inside
    for k, v in (("frame", 9), ("t_s", 9 * DT), ("calyx_id", VISITED), ("n_seen", 0),
                 ("vertices", []), ("interpolated", False), ("camera_inside", True),
                 ("near_vertices", [])):
        cols[k].append(v)
    vis = pa.table({f.name: pa.array(cols[f.name], f.type) for f in vis.schema},
                   schema=vis.schema)
    layout: dict = {}
    img = video_report(world["index"], world["poses"], world["visitation"], vis, title="t",
                       view_px=120, supersample=1, layout=layout)
    tl = layout["timeline"]
    y0, y1 = tl["rows"][VISITED]

    def px(f, y):
        x = tl["x0"] + (f * DT + DT / 2 - tl["t0"]) / (tl["t1"] - tl["t0"]) * (tl["x1"] - tl["x0"])
        return tuple(int(c) for c in img[y, round(x)])

    dark = tuple(int(c) for c in _mix(STATE_RGB["visited"], INK_RGB, 0.6)[::-1])
    assert [f for f in range(N_FRAMES) if px(f, y1 - 1) == dark] == [5, 6, 9]
    assert px(9, (y0 + y1) // 2) == (244, 244, 244)
    assert px(5, (y0 + y1) // 2) == tuple(int(c) for c in STATE_RGB["visited"][::-1])


def test_video_report_main_writes_the_png(world, tmp_path):
    f = world["files"]
    out = video_report_main(f["poses"], f["visitation"], f["visibility"], f["ply"], f["labels"],
                            f["calyces"], tmp_path / "reports" / "vid-1.png", video_id="vid-1",
                            operator="t-1")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] == 2 * MARGIN_PX + 3 * 460 + 2 * GAP_PX
    assert not list(out.parent.glob(".*tmp*"))


def test_report_of_a_video_that_was_never_localized(world):
    poses = world["poses"]
    lost = poses.set_column(poses.schema.get_field_index("localized"), "localized",
                            pa.array([False] * poses.num_rows))
    for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz"):
        lost = lost.set_column(lost.schema.get_field_index(c), c,
                               pa.nulls(poses.num_rows, pa.float64()))
    empty = world["visibility"].slice(0, 0)
    calyces = pa.table({"calyx_id": pa.array(world["index"].calyx_ids, pa.int32()),
                        "name": world["index"].calyx_names,
                        "n_vertices": pa.array(world["index"].calyx_n_vertices, pa.int64())})
    visitation = visitation_table(empty, lost, calyces, "vid-0", CONF)
    assert set(calyx_states(visitation).values()) == {"missed"}
    layout: dict = {}
    img = video_report(world["index"], lost, visitation, empty, title="lost", view_px=100,
                       supersample=1, layout=layout)
    assert img.shape[:2][::-1] == layout["size"]
    tl = layout["timeline"]
    y0, y1 = tl["localized_row"]
    strip = img[(y0 + y1) // 2, tl["x0"]:tl["x1"]]
    assert (strip == 244).all()                     # nothing localized


def test_video_report_rejects_another_phantoms_visitation(world):
    other = world["visitation"].filter(pa.array([True, True, False]))
    with pytest.raises(ValueError, match="different phantoms"):
        video_report(world["index"], world["poses"], other, world["visibility"], title="x")


# ----------------------------------------------------------------------------- the cohort page
def _solid_png(path, rgb, w=240, h=120):
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = rgb[::-1]
    cv2.imwrite(str(path), img)
    return path


ROWS = [
    {"video_id": "v-1", "operator": "<script>alert(1)</script>", "detection_rate": 0.8333,
     "score": 0.912345, "n_frames": 305, "first_seen_s": None, "reliable": True},
    {"video_id": "v-2", "operator": "A & B", "detection_rate": 1.0, "score": 1234.5,
     "n_frames": 12, "first_seen_s": 2.25, "reliable": False},
    {"video_id": "v-3", "operator": "zed", "detection_rate": float("nan"), "score": 0.0001234,
     "n_frames": 0, "first_seen_s": 0.5, "reliable": True, "extra": "only here"},
]


def test_cohort_html_is_self_contained_escaped_and_complete(tmp_path):
    png = _solid_png(tmp_path / "fig.png", (200, 0, 200))
    out = cohort_html(tmp_path / "page" / "cohort.html", title="Cohort <1>",
                      intro="Which calyces & how long.",
                      tables=[{"heading": "Per video", "caption": "one row <per> video",
                               "rows": ROWS},
                              {"heading": "Empty", "caption": "", "rows": []}],
                      figures=[{"caption": "figure \"one\"", "path": png}])
    page = out.read_text(encoding="utf-8")
    assert "<script" not in page.lower()
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "Cohort &lt;1&gt;" in page and "A &amp; B" in page and "&lt;per&gt;" in page
    b64 = __import__("base64").b64encode(png.read_bytes()).decode()
    assert f"data:image/png;base64,{b64}" in page
    # no external resource of any kind
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//|file:)""", page)
    assert "<link" not in page and "@import" not in page
    tbody = page.split("<tbody>")[1].split("</tbody>")[0]
    assert tbody.count("<tr>") == len(ROWS)
    for r in ROWS:
        assert f"<td>{r['video_id']}</td>" in tbody
    assert "83.3 %" in page and "100 %" in page           # *_rate as a percentage
    assert "0.912" in page and "1,234" in page and "0.000123" in page
    assert page.count("\u2013") >= 2                      # None and NaN
    assert "<th>extra</th>" in page and "only here" in page
    assert not list(out.parent.glob(".*tmp*"))


def test_cohort_html_missing_figure(tmp_path):
    with pytest.raises(FileNotFoundError, match="figure not found"):
        cohort_html(tmp_path / "c.html", title="t", figures=[{"caption": "x",
                                                              "path": tmp_path / "no.png"}])


# ----------------------------------------------------------------------------- screenshots
def test_no_chromium_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("CALYXCHECK_CHROMIUM", str(tmp_path / "nowhere" / "chromium"))
    with pytest.raises(RuntimeError, match="CALYXCHECK_CHROMIUM"):
        find_chromium()
    monkeypatch.delenv("CALYXCHECK_CHROMIUM")
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(RuntimeError, match="Debian package 'chromium'"):
        find_chromium()
    page = tmp_path / "p.html"
    page.write_text("<p>x</p>")
    with pytest.raises(RuntimeError, match="chromium"):
        screenshot_html(page, tmp_path / "p.png")


def test_screenshot_of_a_cohort_page(tmp_path):
    try:
        find_chromium()
    except RuntimeError as e:
        pytest.fail(f"headless Chromium is needed for this test and was not found ({e}). "
                    "`make test` installs the Debian package chromium (apt-get install "
                    "chromium); or set CALYXCHECK_CHROMIUM to a Chromium/Chrome binary.")
    fig_rgb = (200, 0, 200)
    png = _solid_png(tmp_path / "fig.png", fig_rgb)
    page = cohort_html(tmp_path / "cohort.html", title="Cohort", intro="intro",
                       tables=[{"heading": "T", "caption": "c", "rows": ROWS[:2]}],
                       figures=[{"caption": "magenta", "path": png}])
    out = screenshot_html(page, tmp_path / "shots" / "cohort.png", width=800, height=600,
                          timeout_s=90)
    img = cv2.imread(str(out))
    assert img is not None and img.shape[:2] == (600, 800)
    non_white = (img.astype(int).sum(axis=2) < 720).sum()
    assert non_white > 2000
    # the table header's colour (#1f3a5f) and the embedded figure's are on the screen
    header = np.abs(img.astype(int) - np.array([0x5f, 0x3a, 0x1f])).sum(axis=2) <= 12
    assert header.sum() > 500
    figure = np.abs(img.astype(int) - np.array(fig_rgb[::-1])).sum(axis=2) <= 12
    assert figure.sum() > 0.8 * 240 * 120
    assert not list(out.parent.glob(".*tmp*"))


def test_screenshot_missing_page(tmp_path):
    with pytest.raises(FileNotFoundError):
        screenshot_html(tmp_path / "none.html", tmp_path / "x.png")


def test_chromium_on_path_is_found_by_name(monkeypatch):
    monkeypatch.delenv("CALYXCHECK_CHROMIUM", raising=False)
    found = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")
                  if shutil.which(n)), None)
    if found is None:
        with pytest.raises(RuntimeError):
            find_chromium()
    else:
        assert find_chromium() == found


def test_screenshot_errors_of_a_misbehaving_browser(monkeypatch, tmp_path):
    page = tmp_path / "p.html"
    page.write_text("<p>x</p>")
    quiet = tmp_path / "quiet-browser"
    quiet.write_text("#!/bin/sh\nexit 0\n")
    quiet.chmod(0o755)
    monkeypatch.setenv("CALYXCHECK_CHROMIUM", str(quiet))
    with pytest.raises(RuntimeError, match="wrote no screenshot"):
        screenshot_html(page, tmp_path / "a.png")
    slow = tmp_path / "slow-browser"
    slow.write_text("#!/bin/sh\nsleep 30\n")
    slow.chmod(0o755)
    monkeypatch.setenv("CALYXCHECK_CHROMIUM", str(slow))
    with pytest.raises(RuntimeError, match="within 1 s"):
        screenshot_html(page, tmp_path / "b.png", timeout_s=1)
    assert not (tmp_path / "a.png").exists() and not (tmp_path / "b.png").exists()
    assert not list(tmp_path.glob(".*tmp*"))
