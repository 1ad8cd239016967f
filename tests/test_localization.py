"""Query-frame localization (stage 2a) against a reference model built from ground-truth poses.

The reference is a COLMAP model in CT millimetres without SfM error: rendered frames of the slow
reference trajectory, their features written into a COLMAP database as the reconstruct stage
does, pairs verified with the *true* relative poses, and points triangulated by pycolmap with the
true camera poses held fixed. It covers one calyx visit and a short stretch of the ureter. The
query is a different video -- the normal-speed expert trajectory through the same calyx, with
its own noise and motion blur -- and poses are compared with its ground truth.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from calyxcheck.camera import Camera, camera_center, pose_to_qt, qt_to_pose
from calyxcheck.features import make_extractor
from calyxcheck.features.extractors.sift import descriptors_to_uint8
from calyxcheck.features.matchers.nn_ratio import match
from calyxcheck.io import atomic_write_json, atomic_write_parquet
from calyxcheck.localization import (
    POSES_SCHEMA,
    REASONS,
    LocalizationError,
    ReferenceIndex,
    bridge_gaps,
    filter_poses,
    finish_track,
    localize_video,
    localize_main,
    outside_mesh,
    contrast_normalized,
    predict_pose,
    reject_islands,
    speed_limit_mm,
    too_fast,
)
from calyxcheck.reconstruction import feature_mask
from calyxcheck.synth.anatomy import AnatomyParams
from calyxcheck.synth.phantom import build_phantom
from calyxcheck.synth.render import Scene, render_frame
from calyxcheck.synth.texture import WallTexture
from calyxcheck.synth.trajectory import generate_trajectory

CAM = Camera.endoscope(256)
FPS = 30.0
# reference keyframes: a calyx visit, and a short stretch of the ureter far from it
REF_FRAMES = list(range(24, 61, 4)) + list(range(325, 540, 4))
# the expert query through the same calyx (its frames 430-526 look at what reference 325-535 saw)
QUERY_FRAMES = list(range(430, 527, 3))
JUMP_AT = 10                 # position in QUERY_FRAMES where an expert ureter frame is injected
JUMP_FRAME = 20              # ... this one: ~42 mm from the calyx, in the reference
UNREFERENCED = [290, 310, 330, 350]  # expert frames inside another calyx, not in the reference

# the tolerances this test holds localization to (0.5 mm voxels of CT; 256 px frames)
MIN_LOCALIZED = 0.85
MEDIAN_POS_MM, MAX_POS_MM = 0.3, 1.5
MEDIAN_ROT_DEG, MAX_ROT_DEG = 1.0, 3.0


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    yield
    cv2.setNumThreads(n)


@pytest.fixture(scope="module")
def world():
    ph = build_phantom(11, AnatomyParams(n_minor=(4, 4), n_major=(2, 2)))
    lo, hi = ph.anatomy.bbox()
    scene = Scene(ph.wall, ph.stones, WallTexture.bake(11, lo, hi))
    ref = generate_trajectory(ph, "reference", np.random.default_rng(11), speed_scale=1.0)
    expert = generate_trajectory(ph, "expert", np.random.default_rng(12), speed_scale=1.0)
    return ph, scene, ref, expert


def _render(scene, tr, i, seed_offset=0):
    fr = render_frame(scene, CAM, tr.R[i], tr.t[i], np.random.default_rng(seed_offset + i),
                      prev_pose=(tr.R[i - 1], tr.t[i - 1]))
    return fr.image


def _sampson_inliers(kp1, kp2, m, R_rel, t_rel, threshold_px=1.0):
    """Matches consistent with the true relative pose (Sampson distance < threshold)."""
    x1 = CAM.undistort_normalized(np.stack([(kp1[m[:, 0], 0] - CAM.cx) / CAM.fx,
                                            (kp1[m[:, 0], 1] - CAM.cy) / CAM.fy], axis=1))
    x2 = CAM.undistort_normalized(np.stack([(kp2[m[:, 1], 0] - CAM.cx) / CAM.fx,
                                            (kp2[m[:, 1], 1] - CAM.cy) / CAM.fy], axis=1))
    tx = np.array([[0, -t_rel[2], t_rel[1]], [t_rel[2], 0, -t_rel[0]], [-t_rel[1], t_rel[0], 0]])
    E = tx @ R_rel
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], axis=1)
    Ex1, Etx2 = h1 @ E.T, h2 @ E
    num = np.einsum("ij,ij->i", h2, Ex1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return num / np.maximum(den, 1e-18) < (threshold_px / CAM.fx) ** 2, E


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory):
    """A stage-1 reference folder (sfm_ct/, database.db, keyframes.parquet, reconstruction.json)
    triangulated from ground-truth poses."""
    import pycolmap

    _, scene, tr, _ = world
    root = tmp_path_factory.mktemp("loc")
    img_dir = root / "frames" / "ref" / "images"
    img_dir.mkdir(parents=True)
    cv2.imwrite(str(root / "frames" / "ref" / "mask.png"), CAM.field_mask().astype(np.uint8) * 255)
    mask = feature_mask(root / "frames" / "ref" / "mask.png")
    ex = make_extractor({})
    names, feats = [], []
    for i in REF_FRAMES:
        img = _render(scene, tr, i)
        cv2.imwrite(str(img_dir / f"{i:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        names.append(f"ref/images/{i:06d}.jpg")
        feats.append(ex(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), mask))

    out = root / "reference"
    out.mkdir()
    db_path = out / "database.db"
    pycolmap.Database.open(db_path).close()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    reader.camera_params = ",".join(f"{p:.10g}" for p in CAM.to_colmap_params())
    pycolmap.import_images(db_path, root / "frames", pycolmap.CameraMode.SINGLE, names, reader)
    db = pycolmap.Database.open(db_path)
    ids = {img.name: img.image_id for img in db.read_all_images()}
    for name, f in zip(names, feats):
        kp = np.concatenate([f.keypoints + 0.5, f.scales[:, None], np.zeros((len(f), 1), np.float32)],
                            axis=1).astype(np.float32)
        db.write_keypoints(ids[name], kp)
        db.write_descriptors(ids[name], pycolmap.FeatureDescriptors(
            pycolmap.FeatureExtractorType.SIFT, descriptors_to_uint8(f.descriptors)))
    for a in range(len(REF_FRAMES)):
        for b in range(a + 1, min(len(REF_FRAMES), a + 4)):
            i, j = REF_FRAMES[a], REF_FRAMES[b]
            if j - i > 20:  # the two stretches
                continue
            m = match(feats[a].descriptors, feats[b].descriptors)
            R_rel = tr.R[j] @ tr.R[i].T
            t_rel = tr.t[j] - R_rel @ tr.t[i]
            t_rel = t_rel / np.linalg.norm(t_rel)
            inl, E = _sampson_inliers(feats[a].keypoints, feats[b].keypoints, m, R_rel, t_rel)
            if inl.sum() < 15:
                continue
            db.write_matches(ids[names[a]], ids[names[b]], m.astype(np.uint32))
            db.write_two_view_geometry(ids[names[a]], ids[names[b]], pycolmap.TwoViewGeometry(
                config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED, E=E,
                cam2_from_cam1=pycolmap.Rigid3d(pycolmap.Rotation3d(R_rel), t_rel),
                inlier_matches=m[inl].astype(np.uint32)))
    images = {img.image_id: img for img in db.read_all_images()}
    cameras = db.read_all_cameras()
    db.close()

    rec = pycolmap.Reconstruction()
    for cam in cameras:
        rec.add_camera_with_trivial_rig(cam)
    for name, i in zip(names, REF_FRAMES):
        img = images[ids[name]]
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, keypoints=np.zeros((0, 2)), camera_id=img.camera_id,
                           image_id=img.image_id),
            pycolmap.Rigid3d(pycolmap.Rotation3d(tr.R[i]), tr.t[i]))
    sfm_ct = out / "sfm_ct"
    sfm_ct.mkdir()
    rec = pycolmap.triangulate_points(rec, db_path, root / "frames", sfm_ct)
    assert rec.num_points3D() > 1500, rec.summary()
    rec.write(sfm_ct)

    atomic_write_parquet(pa.table({
        "video_id": ["ref"] * len(names), "frame": np.array(REF_FRAMES, np.int64), "name": names,
        "image_id": [int(ids[n]) for n in names], "n_features": [len(f) for f in feats],
        "registered": [True] * len(names)}), out / "keyframes.parquet")
    atomic_write_json(out / "reconstruction.json", {"conf": {"features": {}}})
    return out, mask


@pytest.fixture(scope="module")
def index(reference):
    return ReferenceIndex.from_dir(reference[0])


@pytest.fixture(scope="module")
def query_run(world, index, reference):
    """The expert's calyx visit, localized with the default settings, one frame of it replaced
    by a frame from the ureter (a jump of ~40 mm in 0.1 s)."""
    ph, scene, _, expert = world
    _, mask = reference
    table = localize_video(index, _query_frames(scene, expert), CAM, mask, {}, inside=ph.inside)
    return table, expert


def _query_frames(scene, expert) -> list:
    """(frame, t_s, grey) of the expert's calyx visit, QUERY_FRAMES rendered with noise seed
    offset 1000, the frame at position JUMP_AT replaced by JUMP_FRAME from the ureter."""
    return [(i, i / FPS, cv2.cvtColor(_render(scene, expert, JUMP_FRAME if k == JUMP_AT else i, 1000),
                                      cv2.COLOR_BGR2GRAY))
            for k, i in enumerate(QUERY_FRAMES)]


def _query_errors(table, expert):
    """(localized (n,) bool, localized share without the jump, centre errors mm, rotation
    errors deg) of the frames localized, the jump left out."""
    ok, R, t = _poses(table)
    keep = np.arange(len(QUERY_FRAMES)) != JUMP_AT
    idx = np.nonzero(ok & keep)[0]
    pos = np.array([np.linalg.norm(camera_center(R[k], t[k]) - expert.position_mm[QUERY_FRAMES[k]]) for k in idx])
    rot = np.array([_rot_deg(R[k], expert.R[QUERY_FRAMES[k]]) for k in idx])
    return ok, ok[keep].mean(), pos, rot


def _poses(table):
    qt = np.stack([table[c].to_numpy() for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")], axis=1)
    ok = table["localized"].to_numpy()
    R = np.full((len(qt), 3, 3), np.nan)
    t = np.full((len(qt), 3), np.nan)
    if ok.any():
        R[ok], t[ok] = qt_to_pose(qt[ok])
    return ok, R, t


def _rot_deg(R1, R2):
    return np.degrees(np.arccos(np.clip((np.trace(R1 @ R2.T) - 1) / 2, -1, 1)))


# ---------------------------------------------------------------------- the reference index
def test_index_holds_the_registered_reference(index, world):
    _, _, tr, _ = world
    assert len(index) == len(REF_FRAMES)
    assert list(index.frames) == sorted(REF_FRAMES)  # names sort as frames here
    gt = camera_center(tr.R[index.frames], tr.t[index.frames])
    np.testing.assert_allclose(index.centres, gt, atol=1e-6)
    assert index.nearest(index.centres[5], 3)[0] == 5 and len(index.nearest(gt[0], 3)) == 3
    # each observed keypoint reprojects onto its 3D point with the true pose
    errs = []
    for i in range(0, len(index), 7):
        ids = index.point3D_ids[i]
        has = ids >= 0
        assert has.sum() >= 10 and len(ids) == len(index.keypoints[i]) == len(index.descriptors[i])
        X = index.points(ids[has])
        uv = CAM.project(X @ index.R[i].T + index.t[i])
        errs.append(np.linalg.norm(uv - index.keypoints[i][has], axis=1))
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.5 and np.percentile(errs, 95) < 2.5, np.percentile(errs, [50, 95])


def test_vocabulary_is_deterministic(reference):
    a = ReferenceIndex.from_dir(reference[0], {"vocabulary_samples": 3000})
    b = ReferenceIndex.from_dir(reference[0], {"vocabulary_samples": 3000})
    np.testing.assert_array_equal(a.vocabulary.centers, b.vocabulary.centers)
    np.testing.assert_array_equal(a.vlad, b.vlad)


def test_bad_reference_is_a_clear_error(tmp_path, reference):
    import pycolmap

    with pytest.raises(LocalizationError, match="sfm_ct"):
        ReferenceIndex.from_dir(tmp_path)
    (tmp_path / "sfm_ct").mkdir()
    pycolmap.Reconstruction().write(tmp_path / "sfm_ct")
    (tmp_path / "database.db").write_bytes((reference[0] / "database.db").read_bytes())
    (tmp_path / "keyframes.parquet").write_bytes((reference[0] / "keyframes.parquet").read_bytes())
    with pytest.raises(LocalizationError, match="no registered image"):
        ReferenceIndex.from_dir(tmp_path)


# ---------------------------------------------------------------------- localization
def test_query_video_is_localized_within_tolerance(query_run):
    table, expert = query_run
    ok, frac, pos_err, rot_err = _query_errors(table, expert)
    print(f"localized {frac:.2f}; centre error median {np.median(pos_err):.3f} max {pos_err.max():.3f} mm; "
          f"rotation median {np.median(rot_err):.2f} max {rot_err.max():.2f} deg")
    assert frac >= MIN_LOCALIZED, table.select(["frame", "reason", "n_inliers"]).to_pylist()
    assert np.median(pos_err) < MEDIAN_POS_MM and pos_err.max() < MAX_POS_MM, pos_err
    assert np.median(rot_err) < MEDIAN_ROT_DEG and rot_err.max() < MAX_ROT_DEG, rot_err
    # every accepted pose has enough PnP inliers; none was rejected by the (correct) mesh test
    assert table["n_inliers"].to_numpy()[ok].min() >= 20
    assert "outside_mesh" not in table["reason"].to_pylist()
    assert not table["interpolated"].to_numpy().any()


def test_query_scale_space_from_octave_0_meets_the_same_tolerances(world, index, reference):
    """``query_first_octave: 0`` (off by default) with its safety nets (``full_min_inliers``
    40): the same query localized within the default test's tolerances, the weak frames run
    again with the full scale space (some, not all), the jump still rejected."""
    ph, scene, _, expert = world
    _, mask = reference
    frames = _query_frames(scene, expert)
    table = localize_video(index, frames, CAM, mask, {"query_first_octave": 0}, inside=ph.inside)
    meta = json.loads(table.schema.metadata[b"localization"])
    assert 0 < meta["full_scale_share"] < 0.5, meta["full_scale_share"]
    ok, frac, pos, rot = _query_errors(table, expert)
    assert not ok[JUMP_AT] and frac >= MIN_LOCALIZED
    assert np.median(pos) < MEDIAN_POS_MM and pos.max() < MAX_POS_MM, pos
    assert np.median(rot) < MEDIAN_ROT_DEG and rot.max() < MAX_ROT_DEG, rot


def test_threaded_feature_extraction_gives_the_same_poses(world, index, reference, query_run):
    """workers=2 extracts features ahead in threads; extraction depends on the frame alone, so
    every frame gets the same outcome and pose as in the single-threaded run."""
    ph, scene, _, expert = world
    _, mask = reference
    frames = _query_frames(scene, expert)
    frames[1] = (frames[1][0], frames[1][1], None)     # a blurred frame goes through untouched
    single = localize_video(index, frames, CAM, mask, {}, inside=ph.inside, workers=1)
    threaded = localize_video(index, frames, CAM, mask, {}, inside=ph.inside, workers=2)
    # the same decisions and poses: extraction depends on the frame alone (each thread has its
    # own OpenCV objects; a shared CLAHE once made threaded runs differ by up to 0.01 mm), and
    # BLAS runs on one thread either way
    a, b = single.to_pandas(), threaded.to_pandas()
    exact = ["frame", "t_s", "localized", "reason", "interpolated", "n_inliers"]
    assert a[exact].equals(b[exact]), a[exact].compare(b[exact])
    qt = ["qw", "qx", "qy", "qz", "tx", "ty", "tz"]
    loc = a["localized"].to_numpy()
    (Ra, ta), (Rb, tb) = (qt_to_pose(t[qt].to_numpy()[loc]) for t in (a, b))
    centre_mm = np.linalg.norm(camera_center(Ra, ta) - camera_center(Rb, tb), axis=1)
    angle_deg = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", Ra, Rb) - 1) / 2, -1, 1)))
    assert centre_mm.max() < 1e-6 and angle_deg.max() < 1e-4, (centre_mm.max(), angle_deg.max())
    assert threaded["reason"][1].as_py() == "blurred"

    def broken():
        yield from frames[:3]
        yield (frames[3][0], frames[3][1], np.array("not an image"))
    with pytest.raises(cv2.error):  # the worker thread's error reaches the caller
        localize_video(index, broken(), CAM, mask, {}, inside=ph.inside, workers=2)


def test_injected_jump_is_rejected_as_too_fast(query_run, world):
    table, expert = query_run
    row = table.slice(JUMP_AT, 1).to_pylist()[0]
    # it does localize (the ureter is in the reference) -- ~40 mm away from its neighbours
    assert np.linalg.norm(expert.position_mm[JUMP_FRAME] - expert.position_mm[QUERY_FRAMES[JUMP_AT]]) > 30
    assert row["reason"] == "too_fast" and not row["localized"]
    assert np.isnan([row[c] for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")]).all()
    # the filter does not lock onto the rejected pose: the next frames localize again
    assert table["localized"].to_numpy()[JUMP_AT + 1:JUMP_AT + 4].all()


def test_unreferenced_region_is_not_localized(world, index, reference):
    ph, scene, _, expert = world
    frames = [(i, i / FPS, cv2.cvtColor(_render(scene, expert, i, 1000), cv2.COLOR_BGR2GRAY))
              for i in UNREFERENCED]
    # a blurred frame (grey None) keeps its row too
    frames.insert(1, (300, 300 / FPS, None))
    table = localize_video(index, frames, CAM, reference[1], {}, inside=ph.inside)
    rows = table.to_pylist()
    print("unreferenced:", [(r["frame"], r["reason"], r["n_inliers"]) for r in rows])
    assert [r["frame"] for r in rows] == [290, 300, 310, 330, 350]
    assert not any(r["localized"] for r in rows), rows
    assert rows[1]["reason"] == "blurred"
    failed = {"too_few_features", "no_retrieval_match", "pnp_failed", "too_few_inliers"}
    assert all(r["reason"] in failed for r in rows[:1] + rows[2:]), rows


# ---------------------------------------------------------------------- spatio-temporal filters
def test_outside_mesh_filter(world, query_run):
    ph, _, _, expert = world
    inside_pt = expert.position_mm[QUERY_FRAMES[3]]
    outside_pt = inside_pt + np.array([0.0, 0.0, 60.0])
    assert ph.inside(inside_pt[None])[0] and not ph.inside(outside_pt[None])[0]
    np.testing.assert_array_equal(outside_mesh(np.stack([inside_pt, outside_pt]), ph.inside), [False, True])
    assert not outside_mesh(outside_pt, None)[0]  # no mesh: no check

    # move one accepted pose of the query run outside the lumen: the filter rejects it alone
    table, _ = query_run
    ok = table["localized"].to_numpy()
    k = int(np.nonzero(ok)[0][3])
    moved = _moved(table, {k: [0.0, 0.0, 60.0]})
    R, t = qt_to_pose(np.array([moved[c][k].as_py() for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")]))
    assert not ph.inside(camera_center(R[0], t[0])[None])[0]
    # far from its neighbours too, so open the speed limit to test the mesh filter alone
    out = filter_poses(moved, inside=ph.inside, max_speed_mm_s=1e6)
    reasons = out["reason"].to_pylist()
    assert reasons[k] == "outside_mesh" and not out["localized"].to_numpy()[k]
    assert out["localized"].to_numpy().sum() == ok.sum() - 1


def test_speed_filter_bounds():
    assert speed_limit_mm(0.1) == pytest.approx(135 * 0.1 + 2.0)
    c0 = np.zeros(3)
    assert not too_fast(np.array([15.0, 0, 0]), 0.1, c0, 0.0)   # 15 < 15.5 mm
    assert too_fast(np.array([16.0, 0, 0]), 0.1, c0, 0.0)
    assert not too_fast(np.array([1.9, 0, 0]), 0.0, c0, 0.0)    # the floor
    assert not too_fast(np.array([1e3, 0, 0]), 0.1, None, None)  # nothing accepted yet


def _moved(table, moves: dict[int, np.ndarray]):
    """A copy of a poses table with the camera centres of rows ``k`` shifted by ``moves[k]`` mm
    (rotation kept)."""
    cols = {name: table[name].to_pylist() for name in table.column_names}
    for k, d in moves.items():
        R, t = qt_to_pose(np.array([cols[c][k] for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")]))
        c = camera_center(R[0], t[0]) + np.asarray(d, float)
        for name, v in zip(("tx", "ty", "tz"), -R[0] @ c):
            cols[name][k] = float(v)
    return pa.table(cols, schema=POSES_SCHEMA)


def test_island_filter_rejects_a_pose_that_leaves_the_track_and_comes_back(query_run):
    table, _ = query_run
    # the real track is one run: nothing is rejected
    same = reject_islands(table)
    assert same["reason"].equals(table["reason"]) and same["localized"].equals(table["localized"])
    ok = np.flatnonzero(table["localized"].to_numpy())
    k = int(ok[len(ok) // 2])
    planted = _moved(table, {k: [0.0, 12.0, 0.0]})   # 12 mm off, its neighbours ~1.5 mm apart
    out = reject_islands(planted)
    reasons = out["reason"].to_pylist()
    assert reasons[k] == "isolated" and not out["localized"].to_numpy()[k]
    assert np.isnan(out["tx"].to_numpy()[k]) and out["n_inliers"].to_numpy()[k] > 0
    assert out["localized"].to_numpy().sum() == len(ok) - 1
    # 8 mm is within the jump bound: kept
    assert reject_islands(_moved(table, {k: [0.0, 8.0, 0.0]}))["localized"].to_numpy()[k]


def test_island_filter_keeps_long_runs_and_the_ends(world):
    _, _, _, expert = world
    frames = list(range(400, 520))
    failed = {f: "pnp_failed" for f in [*range(424, 430), *range(431, 436), *range(460, 470),
                                        *range(473, 480), *range(486, 490), *range(494, 500)]}
    table = _gt_table(expert, frames, failed)
    idx = {f: k for k, f in enumerate(frames)}
    off = np.array([0.0, 0.0, 20.0])
    moves = {idx[f]: off for f in [400, 401,            # a short run at the start: kept
                                   430,                 # one pose out and back: rejected
                                   470, 471, 472,       # three together, out and back: rejected
                                   490, 491, 492, 493]}  # four together: kept
    out = reject_islands(_moved(table, moves))
    rejected = [f for f, r in zip(frames, out["reason"].to_pylist()) if r == "isolated"]
    assert rejected == [430, 470, 471, 472]
    assert out["localized"].to_numpy().sum() == len(frames) - len(failed) - 4
    assert reject_islands(_moved(table, moves), min_poses=0)["reason"].equals(table["reason"])
    # with min_poses 5 the run of four goes too
    assert sum(r == "isolated" for r in reject_islands(_moved(table, moves), min_poses=5)[
        "reason"].to_pylist()) == 8

    # finish_track rejects before it bridges: the gaps on either side of 430 (0.23 and 0.2 s;
    # its 20 mm are within the speed limit) are not bridged to it, but 423 -> 436 (0.43 s) is
    done = finish_track(_moved(table, moves), {"max_gap_s": 0.5})
    rows = {r["frame"]: r for r in done.to_pylist()}
    assert rows[430]["interpolated"] and rows[425]["interpolated"] and rows[433]["interpolated"]
    _ok, R, t = _poses(done)
    # on the true path (linear interpolation over 0.43 s of a curve: ~1.5 mm), not 20 mm off
    assert np.linalg.norm(camera_center(R[idx[430]], t[idx[430]]) - expert.position_mm[430]) < 3.0


# ---------------------------------------------------------------------- gap bridging
def _gt_table(expert, frames, failed: dict[int, str]):
    qt = pose_to_qt(expert.R[frames], expert.t[frames])
    bad = np.array([f in failed for f in frames])
    qt[bad] = np.nan
    return pa.Table.from_pydict({
        "frame": np.array(frames, np.int64), "t_s": np.array(frames) / FPS,
        "localized": ~bad, "reason": [failed.get(f) for f in frames],
        **{c: qt[:, j] for j, c in enumerate(("qw", "qx", "qy", "qz", "tx", "ty", "tz"))},
        "n_inliers": np.where(bad, 0, 100).astype(np.int32), "interpolated": np.zeros(len(frames), bool),
    }, schema=POSES_SCHEMA)


def test_bridge_gaps_interpolates_short_gaps_only(world):
    _, _, _, expert = world
    frames = list(range(400, 520))
    short = {f: ("blurred" if f % 2 else "pnp_failed") for f in range(410, 416)}   # 0.23 s
    long = {f: "no_retrieval_match" for f in range(440, 460)}                      # 0.70 s
    table = _gt_table(expert, frames, {**short, **long})
    out = bridge_gaps(table, max_gap_s=0.5)
    assert out.schema.equals(POSES_SCHEMA, check_metadata=False)
    rows = {r["frame"]: r for r in out.to_pylist()}
    _ok, R, t = _poses(out)
    for k, f in enumerate(frames):
        if f in short:
            r = rows[f]
            assert r["localized"] and r["interpolated"] and r["reason"] is None and r["n_inliers"] == 0
            # the expert moves ~0.5 mm/frame on a smooth path: interpolation stays close
            assert np.linalg.norm(camera_center(R[k], t[k]) - expert.position_mm[f]) < 0.5
            assert _rot_deg(R[k], expert.R[f]) < 3.0
        elif f in long:
            assert not rows[f]["localized"] and rows[f]["reason"] == "no_retrieval_match"
        else:
            assert rows[f]["localized"] and not rows[f]["interpolated"]
    summary = json.loads(out.schema.metadata[b"localization"])
    assert summary["n_interpolated"] == len(short) and summary["reasons"] == {"no_retrieval_match": 20}

    # exact interpolation between two poses: centre at the mean, half the rotation
    two = _gt_table(expert, [400, 401, 402], {401: "blurred"})
    mid = _poses(bridge_gaps(two))
    c = camera_center(mid[1][1], mid[2][1])
    c0, c2 = expert.position_mm[400], expert.position_mm[402]
    np.testing.assert_allclose(c, (c0 + c2) / 2, atol=1e-9)
    assert _rot_deg(mid[1][1], expert.R[400]) == pytest.approx(_rot_deg(expert.R[402], expert.R[400]) / 2, abs=1e-6)


def test_bridge_gaps_refuses_a_jump(world):
    _, _, _, expert = world
    frames = [400, 401, 402, 403]
    table = _gt_table(expert, frames, {401: "too_few_inliers", 402: "too_few_inliers"})
    cols = {name: table[name].to_pylist() for name in table.column_names}
    # the last pose 20 mm away after 0.1 s: faster than 135 mm/s + 2 mm
    R = expert.R[403]
    c = expert.position_mm[403] + np.array([20.0, 0.0, 0.0])
    for name, v in zip(("tx", "ty", "tz"), -R @ c):
        cols[name][3] = float(v)
    out = bridge_gaps(pa.table(cols, schema=POSES_SCHEMA))
    assert not out["interpolated"].to_numpy().any()
    assert out["reason"].to_pylist()[1:3] == ["too_few_inliers"] * 2
    # with a higher speed limit the same gap is bridged
    assert out.num_rows == 4 and bridge_gaps(pa.table(cols, schema=POSES_SCHEMA),
                                             max_speed_mm_s=1000)["interpolated"].to_numpy()[1:3].all()


# ---------------------------------------------------------------------- contract and entry point
def test_output_schema_is_the_contract(query_run, tmp_path):
    table, _ = query_run
    expected = [("frame", pa.int64()), ("t_s", pa.float64()), ("localized", pa.bool_()),
                ("reason", pa.string()), ("qw", pa.float64()), ("qx", pa.float64()),
                ("qy", pa.float64()), ("qz", pa.float64()), ("tx", pa.float64()),
                ("ty", pa.float64()), ("tz", pa.float64()), ("n_inliers", pa.int32()),
                ("interpolated", pa.bool_())]
    assert [(f.name, f.type) for f in table.schema] == expected
    assert table.num_rows == len(QUERY_FRAMES)
    assert table["frame"].to_pylist() == QUERY_FRAMES
    ok = table["localized"].to_numpy()
    reasons = table["reason"].to_pylist()
    assert all((r is None) == bool(o) for r, o in zip(reasons, ok))
    assert {r for r in reasons if r is not None} <= set(REASONS)
    qt = np.stack([table[c].to_numpy() for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")], axis=1)
    assert np.isnan(qt[~ok]).all() and np.isfinite(qt[ok]).all()
    np.testing.assert_allclose(np.linalg.norm(qt[ok, :4], axis=1), 1.0, atol=1e-9)
    assert (qt[ok, 0] >= 0).all()
    summary = json.loads(table.schema.metadata[b"localization"])
    assert summary["localized_fraction"] == pytest.approx(ok.mean())
    assert sum(summary["reasons"].values()) == (~ok).sum()
    assert {"features_s", "matching_s", "pnp_s", "total_s"} <= set(summary["timings_s"])
    path = atomic_write_parquet(table, tmp_path / "poses.parquet")
    assert pq.read_table(path).schema.equals(table.schema, check_metadata=True)


def test_main_writes_the_poses_of_a_frames_folder(world, reference, tmp_path):
    """The workflow entry on a frames-stage folder: one frame below the sharpness cut is
    'blurred', then bridged by interpolation between its accepted neighbours."""
    ph, scene, _, expert = world
    d = tmp_path / "frames" / "q"
    (d / "images").mkdir(parents=True)
    frames = [460, 462, 464, 466]
    for i in frames:
        cv2.imwrite(str(d / "images" / f"{i:06d}.jpg"), _render(scene, expert, i, 1000),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(d / "mask.png"), CAM.field_mask().astype(np.uint8) * 255)
    sharp = np.array([100.0, 100.0, 5.0, 100.0])
    pq.write_table(pa.table({"frame": np.array(frames, np.int64), "t_s": np.array(frames) / FPS,
                             "file": [f"{i:06d}.jpg" for i in frames], "sharpness": sharp,
                             "brightness": np.full(4, 100.0)}), d / "frames.parquet")
    CAM.save(tmp_path / "intrinsics.json")
    out = tmp_path / "poses" / "q.parquet"
    summary = localize_main(d, reference[0], tmp_path / "intrinsics.json", out, {"vocabulary_samples": 3000},
                            mesh=ph.inside)
    table = pq.read_table(out)
    rows = table.to_pylist()
    assert [r["localized"] for r in rows] == [True] * 4, rows
    assert [r["interpolated"] for r in rows] == [False, False, True, False]
    assert summary["n_interpolated"] == 1 and summary["localized_fraction"] == 1.0
    meta = json.loads(table.schema.metadata[b"localization"])
    assert meta["n_frames"] == 4 and "index_s" in meta["timings_s"]
    with pytest.raises(LocalizationError, match="frames.parquet"):
        localize_main(tmp_path / "nowhere", reference[0], tmp_path / "intrinsics.json", out)


def test_pnp_inlier_ratio_gate_rejects_and_accepts(world, index, reference):
    """``min_pnp_inlier_ratio`` rejects a pose whose PnP inliers are too small a share of its
    2D-3D correspondences (``too_few_inliers``) and keeps the others: at 1.0 at most half as
    many poses of the query pass as at 0.0 (a RANSAC mostly leaves some correspondence out;
    4 of these 12 frames had none left out), at 0.0 (the default) at least 90 % of the frames
    are localized."""
    ph, scene, _, expert = world
    _, mask = reference
    frames = [(i, i / FPS, cv2.cvtColor(_render(scene, expert, i, 1000), cv2.COLOR_BGR2GRAY))
              for i in QUERY_FRAMES[:12]]
    # steps 1-4 on every frame: the gate is step 4's (a tracked frame has its own ratio gate)
    strict = localize_video(index, frames, CAM, mask, {"min_pnp_inlier_ratio": 1.0, "track_frames": 0},
                            inside=ph.inside)
    loose = localize_video(index, frames, CAM, mask, {"min_pnp_inlier_ratio": 0.0, "track_frames": 0},
                           inside=ph.inside)
    assert loose["localized"].to_numpy().mean() >= 0.9
    s = strict.to_pandas()
    assert s["localized"].mean() <= 0.5 * loose["localized"].to_numpy().mean(), s[["frame", "reason", "n_inliers"]]
    rejected = s[~s["localized"] & loose["localized"].to_numpy()]
    assert len(rejected) and (rejected["reason"] == "too_few_inliers").all()
    # the count the gate saw is kept, as for the min_pnp_inliers gate
    assert (rejected["n_inliers"] >= 20).all()


# ---------------------------------------------------------------------- tracking
def test_tracked_frames_are_as_accurate_as_fully_localized_ones(world, index, reference, query_run):
    """With the default ``track_frames`` most frames between two fully localized ones are
    tracked (their features are not extracted: timings are the benchmark's), and their poses are held to the same tolerances against the ground truth as the
    frames that went through steps 1-4; with tracking off every frame is localized in full."""
    ph, scene, _, expert = world
    _, mask = reference
    frames = [(i, i / FPS, cv2.cvtColor(_render(scene, expert, i, 1000), cv2.COLOR_BGR2GRAY))
              for i in QUERY_FRAMES]
    tracked = localize_video(index, frames, CAM, mask, {}, inside=ph.inside)
    full = localize_video(index, frames, CAM, mask, {"track_frames": 0}, inside=ph.inside)
    meta = {name: json.loads(t.schema.metadata[b"localization"]) for name, t in
            (("tracked", tracked), ("full", full))}
    # cadence 3: at most 2 of 3 frames can be tracked
    assert 0.4 <= meta["tracked"]["tracked_share"] <= 2 / 3 + 1e-9, meta["tracked"]
    assert meta["full"]["tracked_share"] == 0
    for table in (tracked, full):
        ok, R, t = _poses(table)
        assert ok.mean() >= MIN_LOCALIZED, table.select(["frame", "reason", "n_inliers"]).to_pylist()
        idx = np.nonzero(ok)[0]
        pos = np.array([np.linalg.norm(camera_center(R[k], t[k]) - expert.position_mm[QUERY_FRAMES[k]])
                        for k in idx])
        rot = np.array([_rot_deg(R[k], expert.R[QUERY_FRAMES[k]]) for k in idx])
        assert np.median(pos) < MEDIAN_POS_MM and pos.max() < MAX_POS_MM, pos
        assert np.median(rot) < MEDIAN_ROT_DEG and rot.max() < MAX_ROT_DEG, rot
        assert table["n_inliers"].to_numpy()[ok].min() >= 20


def test_predict_pose_continues_a_constant_motion():
    """Constant angular rate and centre velocity are continued exactly; a stale history gives
    the last pose; no history gives None."""
    def pose(s):
        R = Rotation.from_rotvec(s * np.array([0.02, -0.05, 0.01])).as_matrix()
        c = np.array([1.0, 2.0, 3.0]) + s * np.array([0.5, -0.2, 0.3])
        return R, -R @ c
    history = [(0.0, *pose(0.0)), (0.1, *pose(1.0))]
    R, t = predict_pose(history, 0.25)
    R_true, t_true = pose(2.5)
    assert _rot_deg(R, R_true) < 1e-6 and np.abs(t - t_true).max() < 1e-9
    R, t = predict_pose(history, 2.0)                        # too long after: the last pose
    assert np.array_equal(R, history[-1][1]) and np.array_equal(t, history[-1][2])
    R, t = predict_pose(history[-1:], 0.2)
    assert np.array_equal(R, history[-1][1])
    assert predict_pose([], 0.2) is None


def test_contrast_normalized_takes_out_the_tip_light():
    """A frame brightened and stretched (the scope coming closer to the wall) gives nearly
    the same flow image; the texture's structure is kept (correlation with the original)."""
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (128, 128)).astype(np.float32), (0, 0), 2)
    base = cv2.normalize(base, None, 30, 150, cv2.NORM_MINMAX)
    a = contrast_normalized(base.astype(np.uint8), 4.0).astype(float)
    b = contrast_normalized(np.clip(1.5 * base + 20, 0, 255).astype(np.uint8), 4.0).astype(float)
    assert np.median(np.abs(a - b)) <= 2.0, np.median(np.abs(a - b))
    assert np.corrcoef(a.ravel(), base.ravel())[0, 1] > 0.5
