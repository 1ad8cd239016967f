"""Stage 'visibility' (and the mesh renderer), checked against the synthetic generator's truth.

One synthetic phantom (2 major, 4 minor calyces) is built per module, its CT written as NIfTI
and meshed by the mesh stage; a trainee trajectory with known intents (visit / glance / skip
both calyces of the other major) gives the ground-truth poses, written in the 'localize'
contract with a few frames marked not localized and a few interpolated. Geometry is measured
against the generator's exact signed distance and against independent rays.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from worlds import make_world, poses_table

from calyxcheck.camera import Camera, camera_center
from calyxcheck.meshrender import (
    calyx_colors,
    qa_main,
    qa_pair,
    render_mesh,
    sample_frames,
)
from calyxcheck.visibility import (
    DEFAULT_CONF,
    POSES_COLUMNS,
    VISIBILITY_SCHEMA,
    MeshIndex,
    grid_pixels,
    visibility_main,
    read_poses,
    seen_vertices,
    visibility_table,
)

@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("world"))


@pytest.fixture(scope="module")
def index(world):
    m = world["mesh"]
    return MeshIndex(m["ply"], m["labels"], m["calyces"])


@pytest.fixture(scope="module")
def run_main(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("vis") / "visibility" / "v.parquet"
    m = world["mesh"]
    table = visibility_main(world["poses_path"], m["ply"], m["labels"], m["calyces"], world["intrinsics"],
                            world["mask_png"], out, conf={})
    return table, out


def sample_poses(traj, n: int = 24):
    idx = np.linspace(0, traj.n_frames - 1, n).astype(int)
    return [(traj.R[i], traj.t[i]) for i in idx]


# ----------------------------------------------------------------------------- inside
def test_cameras_inside_the_lumen_are_inside_and_others_are_not(world, index):
    ph, traj = world["ph"], world["traj"]
    assert index.inside(traj.position_mm).all()             # the generator keeps them inside
    v, n = index.vertices, index.vertex_normals
    sub = slice(None, None, 7)
    assert index.inside(v[sub] - 0.5 * n[sub]).mean() > 0.995
    assert index.inside(v[sub] + 0.5 * n[sub]).mean() < 0.005
    assert not index.inside(traj.position_mm + np.array([300.0, 0.0, 0.0])).any()
    # random points of the bounding box, clear of the wall by 0.5 mm, against the true SDF
    rng = np.random.default_rng(5)
    lo, hi = ph.anatomy.bbox(5.0)
    p = rng.uniform(lo, hi, (20000, 3))
    sdf = ph.anatomy.sdf(p)
    clear = np.abs(sdf) > 0.5
    assert (sdf[clear] < 0).sum() > 300                      # enough inside points to judge
    assert (index.inside(p[clear]) == (sdf[clear] < 0)).mean() > 0.999


# ----------------------------------------------------------------------------- rays
def test_grid_rays_land_on_the_true_wall(world, index):
    ph, camera, mask = world["ph"], world["camera"], world["mask"]
    uv = grid_pixels(mask, 4)
    assert mask[uv[:, 1].astype(int), uv[:, 0].astype(int)].all()
    assert len(uv) == pytest.approx(mask.sum() / 16, rel=0.05)
    for R, t in sample_poses(world["traj"], 8):
        face, hit, depth = index.cast(camera, R, t, 4, mask)
        assert face.shape == depth.shape == (len(uv),) and hit.shape == (len(uv), 3)
        ok = face >= 0
        assert ok.mean() > 0.99                                 # a closed lumen: every ray hits
        assert np.isnan(hit[~ok]).all() and np.isinf(depth[~ok]).all()
        centre = camera_center(R, t)
        assert np.allclose(np.linalg.norm(hit[ok] - centre, axis=1), depth[ok], atol=1e-3)
        # measured: p99 |sdf| ~0.1 mm (the mesh's own accuracy)
        assert np.percentile(np.abs(ph.anatomy.sdf(hit[ok])), 99) < 0.3
        # the hits project back onto their pixels
        back = camera.project(hit[ok] @ R.T + t)
        assert np.abs(back - uv[ok]).max() < 0.05


def test_seen_vertices_are_in_front_within_depth_inside_the_mask_and_unoccluded(world, index):
    camera, mask = world["camera"], world["mask"]
    counts = []
    for R, t in sample_poses(world["traj"]):
        seen = seen_vertices(index, camera, R, t, mask, grid_step_px=4, max_view_depth_mm=30.0)
        assert np.array_equal(seen, np.unique(seen))
        if len(seen) == 0:
            continue
        p_cam = index.vertices[seen] @ R.T + t
        dist = np.linalg.norm(p_cam, axis=1)
        assert (p_cam[:, 2] > 0).all() and (dist <= 30.0).all()
        uv = np.round(camera.project(p_cam)).astype(int)
        assert ((uv >= 0) & (uv < [camera.width, camera.height])).all()
        assert mask[uv[:, 1], uv[:, 0]].all()
        # an independent ray from the camera to each seen vertex meets no wall much before it
        # (the vertex is a corner of a hit triangle: up to about one edge, ~0.7 mm, hidden)
        centre = camera_center(R, t)
        dirs = (index.vertices[seen] - centre) / dist[:, None]
        _, _, first = index.intersect(centre, dirs)
        assert (first >= dist - 1.0).mean() > 0.97
        counts.append(len(seen))
        shallow = seen_vertices(index, camera, R, t, mask, max_view_depth_mm=8.0)
        assert set(shallow) <= set(seen)
        assert (np.linalg.norm(index.vertices[shallow] @ R.T + t, axis=1) <= 8.0).all()
        nearest = seen_vertices(index, camera, R, t, mask, mark="nearest")
        assert set(nearest) <= set(seen)
    assert len(counts) >= 20 and np.median(counts) > 200


def test_a_camera_looking_out_of_the_lumen_sees_nothing(world, index):
    # outside the mesh, looking at its outer side: those hits are not on the lumen side
    ph, camera = world["ph"], world["camera"]
    lo, hi = ph.anatomy.bbox(0.0)
    from calyxcheck.camera import look_at

    eye = np.array([hi[0] + 20.0, 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])])
    R, t = look_at(eye, np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    face, _, _ = index.cast(camera, R, t)
    assert (face >= 0).any()
    assert len(seen_vertices(index, camera, R, t, max_view_depth_mm=1e3)) == 0


def test_a_camera_looking_into_a_calyx_marks_it_and_not_the_calyx_behind_it(world, index):
    """Issue 4's two-calyx check, for every minor calyx of the phantom: a camera in the
    infundibulum, 2 mm short of the cup and looking along the cup's axis, sees a large share
    (>= 25 %) of that calyx, that calyx takes the most seen vertices, and the calyx most
    directly behind the camera gets none."""
    from calyxcheck.camera import look_at

    camera, mask = world["camera"], world["mask"]
    cups = {c.label: c.cup for c in world["ph"].anatomy.calyces}
    ids = index.calyx_ids.tolist()
    checked = 0
    for label, cup in cups.items():
        eye = cup.center - cup.axis * (cup.radius + 2.0)
        if not index.inside(eye[None])[0]:
            continue
        R, t = look_at(eye, cup.axis, np.array([0.0, 0.0, 1.0]))
        seen = seen_vertices(index, camera, R, t, mask)
        per = {c: int((index.vertex_labels[seen] == c).sum()) for c in ids}
        n_label = int(index.calyx_n_vertices[ids.index(label)])
        assert per[label] >= 0.25 * n_label, (label, per[label], n_label)
        assert per[label] == max(per.values()), (label, per)
        # behind: the other calyx whose cup lies most nearly along -axis from the eye
        cos = {o: float(np.dot(_unit(c.center - eye), cup.axis)) for o, c in cups.items() if o != label}
        behind = min(cos, key=cos.get)
        assert cos[behind] < -0.5            # it really is behind the camera
        assert per[behind] == 0, (label, behind, per)
        checked += 1
    assert checked >= 3


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------- the table
def test_visibility_table_follows_the_contract(world, index, run_main):
    _, out = run_main
    assert out.is_file() and not list(out.parent.glob(".*.tmp*"))
    read = pq.read_table(out)
    assert read.schema.remove_metadata() == VISIBILITY_SCHEMA
    meta = {k.decode(): json.loads(v) for k, v in read.schema.metadata.items()}
    assert meta["conf"] == DEFAULT_CONF
    poses = world["poses"]
    loc = poses["localized"].to_numpy(zero_copy_only=False)
    assert meta["n_frames"] == poses.num_rows and meta["n_localized"] == int(loc.sum())
    assert meta["n_outside"] == 0 and meta["poses"] == "poses.parquet"
    rows = read.to_pylist()
    frames = poses["frame"].to_numpy()
    t_of = dict(zip(frames.tolist(), poses["t_s"].to_pylist()))
    interp_of = dict(zip(frames.tolist(), poses["interpolated"].to_pylist()))
    assert {r["frame"] for r in rows} <= set(frames[loc].tolist())
    assert set(frames[loc].tolist()) - {r["frame"] for r in rows}  # some saw no calyx
    keys = [(r["frame"], r["calyx_id"]) for r in rows]
    assert keys == sorted(set(keys))                              # one row per (frame, calyx)
    calyx_ids = set(index.calyx_ids.tolist())
    centre = dict(zip(frames.tolist(), world["traj"].position_mm[frames]))
    enclosing = dict(zip(frames.tolist(), index.enclosing_calyx(np.stack(list(centre.values())))))
    for r in rows:
        # a row per calyx seen, plus the one the camera is in even if it saw nothing of it
        assert r["calyx_id"] in calyx_ids and r["n_seen"] == len(r["vertices"])
        assert r["n_seen"] > 0 or r["camera_inside"]
        assert r["camera_inside"] == (r["calyx_id"] == enclosing[r["frame"]])
        assert r["vertices"] == sorted(set(r["vertices"]))
        assert (index.vertex_labels[r["vertices"]] == r["calyx_id"]).all()
        assert r["t_s"] == t_of[r["frame"]] and r["interpolated"] == interp_of[r["frame"]]
        # seen close up: exactly the seen vertices within near_mm of the camera centre
        d = np.linalg.norm(index.vertices[r["vertices"]] - centre[r["frame"]], axis=1)
        near = np.asarray(r["vertices"], np.int64)[d <= DEFAULT_CONF["near_mm"]]
        assert r["near_vertices"] == near.tolist()
    assert any(r["interpolated"] for r in rows)
    n_near = sum(len(r["near_vertices"]) for r in rows)
    assert 0 < n_near < sum(r["n_seen"] for r in rows)       # some seen close, some farther
    inside_frames = {r["frame"] for r in rows if r["camera_inside"]}
    assert inside_frames == {f for f in frames[loc].tolist() if enclosing[f] >= 0} != set()
    # the same as the per-frame function for one frame
    f = rows[len(rows) // 2]["frame"]
    i = int(np.nonzero(frames == f)[0][0])
    R, t = world["traj"].R[f], world["traj"].t[f]
    seen = seen_vertices(index, world["camera"], R, t, world["mask"])
    got = sorted(v for r in rows if r["frame"] == f for v in r["vertices"])
    assert got == sorted(v for v in seen.tolist() if index.vertex_labels[v] in calyx_ids)
    assert poses["localized"][i].as_py()


def test_the_calyx_the_camera_is_inside(world, index):
    """enclosing_calyx against the generator's anatomy (``in_calyx``: which calyx the camera
    centre is in). Measured: 78 of the visit's 89 frames found inside it (the rest at its
    mouth), no frame given a calyx the camera is not in, and none of the glance's 10 frames,
    which the anatomy counts as just inside the mouth."""
    traj = world["traj"]
    gt = traj.in_calyx
    enc = index.enclosing_calyx(traj.position_mm)
    assert enc.shape == gt.shape and enc.dtype == np.int32
    assert (enc[enc >= 0] == gt[enc >= 0]).all()
    visit, glance = world["visit"], world["glance"]
    assert (enc == visit).sum() >= 0.8 * (gt == visit).sum()
    assert (enc == glance).sum() <= 3 and not np.isin(enc, world["skips"]).any()
    assert ((gt == 0) <= (enc == -1)).all()           # in the pelvis or a major calyx: none
    far = traj.position_mm[::20] + np.array([300.0, 0.0, 0.0])
    assert (index.enclosing_calyx(far) == -1).all()   # outside, most rays miss the mesh
    assert index.enclosing_calyx(np.zeros((0, 3))).shape == (0,)


def test_no_localized_frame_gives_an_empty_table(world, index):
    poses = poses_table(world["traj"]).slice(0, 10)
    poses = poses.set_column(2, "localized", pa.array([False] * 10))
    table = visibility_table(index, world["camera"], world["mask"], poses, {})
    assert table.num_rows == 0 and table.schema.remove_metadata() == VISIBILITY_SCHEMA


def test_bad_inputs_name_the_file_and_the_fault(world, index, tmp_path):
    poses = world["poses"]
    for col in ("tz", "interpolated"):
        p = tmp_path / f"no_{col}.parquet"
        pq.write_table(poses.drop_columns([col]), p)
        with pytest.raises(ValueError, match=rf"no_{col}\.parquet.*{col}"):
            read_poses(p)
    bad = poses.set_column(poses.column_names.index("qw"), "qw",
                           pa.array(np.full(poses.num_rows, np.nan)))
    p = tmp_path / "nan_pose.parquet"
    pq.write_table(bad, p)
    with pytest.raises(ValueError, match=r"nan_pose\.parquet.*localized frame"):
        read_poses(p)
    p = tmp_path / "str_frame.parquet"
    pq.write_table(poses.set_column(0, "frame", pa.array(["x"] * poses.num_rows)), p)
    with pytest.raises(ValueError, match=r"str_frame\.parquet.*'frame'"):
        read_poses(p)
    assert set(POSES_COLUMNS) <= set(poses.column_names)
    m = world["mesh"]
    labels = pq.read_table(m["labels"])
    short = tmp_path / "vertex_labels.parquet"
    pq.write_table(labels.slice(0, 100), short)
    with pytest.raises(ValueError, match=r"vertex_labels\.parquet.*different meshes"):
        MeshIndex(m["ply"], short, m["calyces"])
    with pytest.raises(ValueError, match="unknown visibility settings: grid_step"):
        visibility_table(index, world["camera"], world["mask"], poses, {"grid_step": 2})
    with pytest.raises(ValueError, match="mask of shape"):
        seen_vertices(index, world["camera"], np.eye(3), np.zeros(3), np.ones((10, 10), bool))


def test_camera_is_rescaled_to_the_mask(world, index, tmp_path):
    # intrinsics calibrated at twice the video's resolution: same rays after rescaling
    big = world["camera"].scaled(512)
    big.save(tmp_path / "intrinsics.json")
    m = world["mesh"]
    poses = world["poses"].slice(0, 40)
    pq.write_table(poses, tmp_path / "p.parquet")
    a = visibility_main(tmp_path / "p.parquet", m["ply"], m["labels"], m["calyces"],
                        tmp_path / "intrinsics.json", world["mask_png"], tmp_path / "a.parquet")
    b = visibility_main(tmp_path / "p.parquet", m["ply"], m["labels"], m["calyces"], world["intrinsics"],
                        world["mask_png"], tmp_path / "b.parquet")
    assert a.select(["frame", "calyx_id", "n_seen"]).to_pylist() == \
        b.select(["frame", "calyx_id", "n_seen"]).to_pylist()


# ----------------------------------------------------------------------------- the renderer
def test_render_shows_the_wall_in_calyx_colours_inside_the_mask(world, index):
    camera, mask, traj = world["camera"], world["mask"], world["traj"]
    visit = world["visit"]
    inside = np.nonzero(traj.in_calyx == visit)[0]
    f = int(inside[len(inside) // 2])
    colors = calyx_colors(index, {visit: (255, 0, 0)}, other_rgb=(0, 0, 255))
    img = render_mesh(index, camera, traj.R[f], traj.t[f], mask, vertex_rgb=colors)
    assert img.shape == (camera.height, camera.width, 3) and img.dtype == np.uint8
    assert not img[~mask].any()
    lit = img[mask].max(axis=1) > 0
    assert lit.mean() > 0.99
    # inside the visited calyx the view is mostly that calyx: red (BGR channel 2) dominates
    red = img[mask][:, 2].astype(int) > img[mask][:, 0].astype(int)
    assert red.mean() > 0.5
    # flat per-face colours give the same coverage
    face_rgb = np.full((len(index.faces), 3), 200, np.uint8)
    flat = render_mesh(index, camera, traj.R[f], traj.t[f], mask, face_rgb=face_rgb)
    assert (flat[mask].max(axis=1) > 0).mean() > 0.99
    assert (flat[mask][:, 0] == flat[mask][:, 1]).all()


def test_qa_main_writes_side_by_side_pictures_of_sampled_localized_frames(world, tmp_path):
    picks = sample_frames(np.arange(100), 8, seed=1)
    assert len(picks) == 8 and (np.diff(picks) > 0).all()
    assert [p // 12.5 for p in picks] == list(range(8))          # one per eighth
    assert np.array_equal(sample_frames(np.arange(5), 8), np.arange(5))
    # the frames stage's layout, with plain grey images as the "video"
    poses = world["poses"]
    images = tmp_path / "images"
    images.mkdir()
    rows = []
    for f, t_s in zip(poses["frame"].to_pylist(), poses["t_s"].to_pylist()):
        rows.append({"frame": f, "t_s": t_s, "file": f"{f:06d}.jpg", "sharpness": 1.0,
                     "brightness": 1.0})
        cv2.imwrite(str(images / f"{f:06d}.jpg"), np.full((256, 256, 3), 90, np.uint8))
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "frames.parquet")
    m = world["mesh"]
    out = tmp_path / "qa" / "v"
    out.mkdir(parents=True)
    (out / "000001.png").write_bytes(b"stale")
    written = qa_main(world["poses_path"], tmp_path / "frames.parquet", images, m["ply"],
                      m["labels"], m["calyces"], world["intrinsics"], out,
                      mask_png=world["mask_png"], n=8, seed=0)
    assert len(written) == 8 and sorted(out.iterdir()) == written
    loc = set(np.asarray(poses["frame"])[poses["localized"].to_numpy(zero_copy_only=False)])
    for p in written:
        assert int(p.stem) in loc and p.name == f"{int(p.stem):06d}.png"
        img = cv2.imread(str(p))
        assert img.shape == (256, 2 * 256 + 4, 3)
        assert img[:, 260:][world["mask"]].max(axis=1).mean() > 0   # the render is not black
    pair = qa_pair(np.zeros((128, 128), np.uint8), np.zeros((256, 256, 3), np.uint8), "x")
    assert pair.shape == (128, 128 + 4 + 128, 3)


def test_the_camera_follows_the_frames_crop_and_scale(tmp_path):
    """With the video's frame table, visibility's camera is the calibration carried over to
    the working frames (a 1920x1080 calibration, frames cropped at (456, 40) and scaled by
    0.4); a mask of another size than those frames is refused."""
    from calyxcheck.visibility import load_camera_and_mask

    Camera(1920, 1080, 700.0, 700.0, 959.5, 539.5).save(tmp_path / "intrinsics.json")
    meta = {"width": 400, "height": 400, "source_width": 1920, "source_height": 1080,
            "crop_x0": 456.0, "crop_y0": 40.0, "scale": 0.4}
    pq.write_table(pa.table({"frame": [0]}).replace_schema_metadata(
        {k: json.dumps(v) for k, v in meta.items()}), tmp_path / "frames.parquet")
    cv2.imwrite(str(tmp_path / "mask.png"), np.full((400, 400), 255, np.uint8))
    cam, mask = load_camera_and_mask(tmp_path / "intrinsics.json", tmp_path / "mask.png",
                                     tmp_path / "frames.parquet")
    assert (cam.width, cam.height) == (400, 400) and mask.shape == (400, 400)
    assert cam.fx == pytest.approx(280.0)
    assert cam.cx == pytest.approx((959.5 + 0.5 - 456.0) * 0.4 - 0.5)
    assert cam.cy == pytest.approx((539.5 + 0.5 - 40.0) * 0.4 - 0.5)
    cv2.imwrite(str(tmp_path / "mask.png"), np.full((300, 300), 255, np.uint8))
    with pytest.raises(ValueError, match="mask size 300x300 is not the size of the frames"):
        load_camera_and_mask(tmp_path / "intrinsics.json", tmp_path / "mask.png",
                             tmp_path / "frames.parquet")
