"""The synthetic cohort generator: anatomy, CT, renderer, trajectories, EM, annotations.

Every accuracy figure of the pipeline is measured against this generator's ground truth, so
these tests check that the ground truth and the images agree, not only that files exist.
"""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import cv2  # noqa: F401  (before anything that may import pycolmap)
import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh

from calyxcheck.camera import Camera, camera_center, qt_to_pose
from calyxcheck.synth.anatomy import AnatomyParams, generate_anatomy
from calyxcheck.synth.cohort import synthesize
from calyxcheck.synth.phantom import build_phantom
from calyxcheck.synth.render import Scene, render_frame
from calyxcheck.synth.texture import WallTexture
from calyxcheck.synth.trajectory import generate_trajectory

pytestmark = pytest.mark.slow    # generates and renders cohorts end to end

SEEDS = [0, 1, 2, 5]
TINY = AnatomyParams(n_minor=(4, 4), n_major=(2, 2))


@pytest.fixture(scope="module")
def phantom():
    return build_phantom(3, TINY)


@pytest.fixture(scope="module")
def scene(phantom):
    lo, hi = phantom.anatomy.bbox()
    return Scene(phantom.wall, phantom.stones, WallTexture.bake(3, lo, hi))


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    synthesize(out, preset="tiny", seed=123, max_frames=40, workers=2)
    return out


def _read_tsv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh, delimiter="\t"))


# ---------------------------------------------------------------------- anatomy and CT
@pytest.mark.parametrize("seed", SEEDS)
def test_anatomy_dimensions_and_watertight_mesh(seed):
    ph = build_phantom(seed)
    anat = ph.anatomy
    lo, hi = anat.bbox()
    assert np.all(hi - lo < 150.0), "whole system must be under 150 mm"
    assert 5 <= len(anat.calyces) <= 9
    labels, origin = ph.labels, ph.origin
    for cal in anat.calyces:
        assert 9.0 <= 2 * cal.cup.radius <= 11.0
        idx = np.argwhere(labels == cal.label)
        assert len(idx), f"calyx {cal.name} has no voxels"
        pts = origin + idx * ph.voxel_mm
        depth = np.linalg.norm(pts - cal.centerline[0], axis=1).max()
        assert 14.0 <= depth <= 32.0, f"calyx {cal.name} is {depth:.1f} mm deep"
        # the cup is ~10 mm wide across its axis
        across = pts - cal.cup.center
        across -= np.outer(across @ cal.cup.axis, cal.cup.axis)
        assert np.linalg.norm(across, axis=1).max() >= 4.0
    assert ph.wall.is_watertight
    assert ph.wall.volume > 0
    assert len(ph.wall.split(only_watertight=False)) == 1


def test_most_seeds_have_a_hard_to_reach_calyx():
    n = 0
    for seed in range(8):
        anat = generate_anatomy(seed)
        for cal in anat.calyces:
            major = anat.branches[cal.parent]
            d_major = major.centerline[-1] - major.centerline[-2]
            d_major /= np.linalg.norm(d_major)
            if cal.hard_to_reach and cal.cup.axis @ d_major < 0:  # turns back by > 90°
                n += 1
                break
    assert n >= 5, f"only {n}/8 seeds have a calyx that turns back"


def test_nifti_labels_affine_and_mesh_labels(cohort):
    import nibabel as nib

    img = nib.load(cohort / "ct" / "phantom-A.nii.gz")
    data = np.asarray(img.dataobj)
    table = _read_tsv(cohort / "ct" / "phantom-A_calyces.tsv")
    calyx_labels = {int(r["label"]) for r in table}
    assert set(np.unique(data).tolist()) == {0, 1} | calyx_labels
    assert np.allclose(np.abs(np.diag(img.affine)[:3]), 0.5)
    assert np.linalg.det(img.affine[:3, :3]) > 0 and img.affine[0, 0] < 0  # flipped x and y
    # the affine puts every label where the generator's anatomy has it
    ph = build_phantom(json.loads((cohort / "ground_truth" / "cohort.json").read_text())
                       ["phantoms"]["phantom-A"]["seed"], TINY)
    rng = np.random.default_rng(0)
    for lab in sorted(calyx_labels | {1}):
        vox = np.argwhere(data == lab)
        vox = vox[rng.choice(len(vox), min(300, len(vox)), replace=False)]
        world = nib.affines.apply_affine(img.affine, vox)
        sdf, truth = ph.anatomy.sdf_and_labels(world)
        assert np.all(sdf < 0.5 * np.sqrt(3) * 0.5 + 1e-6)
        assert np.mean(truth == lab) > 0.99
    # every calyx label lies on the wall mesh (vertices sampled just inside the lumen)
    wall = trimesh.load(cohort / "ground_truth" / "meshes" / "phantom-A_wall.ply", process=False)
    inside = wall.vertices - 0.4 * wall.vertex_normals
    ijk = np.round(nib.affines.apply_affine(np.linalg.inv(img.affine), inside)).astype(int)
    ijk = np.clip(ijk, 0, np.array(data.shape) - 1)
    on_mesh = set(np.unique(data[ijk[:, 0], ijk[:, 1], ijk[:, 2]]).tolist())
    assert calyx_labels <= on_mesh


# ---------------------------------------------------------------------- renderer
def test_wall_points_project_onto_the_pixels_that_draw_them(phantom, scene):
    """The poses and the images agree: each pixel's first hit, projected through the pose and
    the intrinsics, lands back on that pixel."""
    cam = Camera.endoscope(256)
    tr = generate_trajectory(phantom, "reference", np.random.default_rng(0), speed_scale=1.6)
    for i in (50, tr.n_frames // 2, tr.n_frames - 30):
        fr = render_frame(scene, cam, tr.R[i], tr.t[i], np.random.default_rng(i))
        v, u = np.nonzero(np.isfinite(fr.depth_mm))
        assert len(u) > 0.95 * cam.field_mask().sum()
        pts = fr.hit_mm[v, u].astype(np.float64)
        uv = cam.project(pts @ tr.R[i].T + tr.t[i])
        err = np.linalg.norm(uv - np.stack([u, v], axis=1), axis=1)
        assert np.percentile(err, 99) < 0.01 and err.max() < 0.05
        centre = camera_center(tr.R[i], tr.t[i])
        assert np.allclose(np.linalg.norm(pts - centre, axis=1), fr.depth_mm[v, u], atol=1e-3)
        assert fr.image[~cam.field_mask()].max() == 0  # black outside the field stop


def test_motion_blur_grows_with_speed(phantom, scene):
    cam = Camera.endoscope(256)
    tr = generate_trajectory(phantom, "expert", np.random.default_rng(1))
    i = tr.n_frames // 3
    still = render_frame(scene, cam, tr.R[i], tr.t[i], np.random.default_rng(0),
                         prev_pose=(tr.R[i], tr.t[i]))
    moving = render_frame(scene, cam, tr.R[i], tr.t[i], np.random.default_rng(0),
                          prev_pose=(tr.R[i - 6], tr.t[i - 6]), shutter=1.0)
    assert still.n_subframes == 1 and moving.n_subframes > 4

    def lap_var(img):
        g = cv2.resize(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32), (128, 128),
                       interpolation=cv2.INTER_AREA)
        inner = cv2.resize(cam.field_mask().astype(np.uint8), (128, 128)) > 0
        inner = cv2.erode(inner.astype(np.uint8), np.ones((5, 5))) > 0
        return cv2.Laplacian(g, cv2.CV_32F)[inner].var()

    assert lap_var(moving.image) < 0.7 * lap_var(still.image)


@pytest.mark.parametrize("texture, threshold, min_features, min_inliers", [
    # measured (seeds 3 and 11, 12 frame pairs each, stride 2, 256 px, reference speed 1.6):
    # realistic, OpenCV's default contrast threshold 0.04: median 37 features, 12 inliers;
    # realistic at 0.01 (what the reference stage uses): median ~460 features, 120–170 inliers;
    # dense at 0.04: median ~170 features, 40–70 inliers.
    ("realistic", 0.01, 250, 60),
    ("dense", 0.04, 90, 20),
])
def test_sift_finds_features_and_adjacent_frames_match(phantom, texture, threshold, min_features,
                                                       min_inliers):
    lo, hi = phantom.anatomy.bbox()
    scene = Scene(phantom.wall, phantom.stones, WallTexture.bake(3, lo, hi, texture))
    cam = Camera.endoscope(256)
    tr = generate_trajectory(phantom, "reference", np.random.default_rng(3), speed_scale=1.6)
    sift = cv2.SIFT_create(contrastThreshold=threshold)
    mask = cv2.erode(cam.field_mask().astype(np.uint8) * 255, np.ones((7, 7), np.uint8))
    n_feat, n_inl = [], []
    for i in np.linspace(100, tr.n_frames - 100, 8).astype(int):
        kd = []
        for j in (i, i + 2):
            fr = render_frame(scene, cam, tr.R[j], tr.t[j], np.random.default_rng(j),
                              prev_pose=(tr.R[j - 1], tr.t[j - 1]))
            kd.append(sift.detectAndCompute(cv2.cvtColor(fr.image, cv2.COLOR_BGR2GRAY), mask))
        (k1, d1), (k2, d2) = kd
        n_feat.append(len(k1))
        good = [a for a, b in cv2.BFMatcher().knnMatch(d1, d2, k=2) if a.distance < 0.8 * b.distance]
        p1 = np.float32([k1[g.queryIdx].pt for g in good])
        p2 = np.float32([k2[g.trainIdx].pt for g in good])
        _, inl = cv2.findEssentialMat(p1, p2, cam.K, cv2.USAC_MAGSAC, 0.999, 1.0)
        n_inl.append(0 if inl is None else int(inl.sum()))
    assert np.median(n_feat) >= min_features, n_feat
    assert np.median(n_inl) >= min_inliers, n_inl


def test_texture_setting_changes_feature_count(phantom):
    """``dense`` is the easy texture: far more default-threshold SIFT features than realistic."""
    lo, hi = phantom.anatomy.bbox()
    cam = Camera.endoscope(256)
    tr = generate_trajectory(phantom, "reference", np.random.default_rng(3), speed_scale=1.6)
    counts = {}
    for kind in ("realistic", "dense"):
        sc = Scene(phantom.wall, phantom.stones, WallTexture.bake(3, lo, hi, kind))
        counts[kind] = np.median([
            len(cv2.SIFT_create().detect(cv2.cvtColor(render_frame(
                sc, cam, tr.R[i], tr.t[i], np.random.default_rng(i)).image, cv2.COLOR_BGR2GRAY)))
            for i in range(100, tr.n_frames - 100, 150)])
    assert counts["dense"] > 2.5 * counts["realistic"], counts


def _wall_view(tex: WallTexture, y0: float, z0: float, x: float = 20.0, size_mm: float = 10.0,
               step_mm: float = 0.04) -> np.ndarray:
    """(n, n) uint8: the texture of a wall facing +x, size_mm square from (x, y0, z0), sampled
    every step_mm (about what a 256 px frame shows of a wall 5 mm away)."""
    g = np.arange(0.0, size_mm, step_mm)
    Y, Z = np.meshgrid(g, g)
    p = np.c_[np.full(Y.size, x), y0 + Y.ravel(), z0 + Z.ravel()]
    a = tex.albedo(p, np.tile([1.0, 0.0, 0.0], (len(p), 1)), np.full(len(p), step_mm))[:, 1]
    return cv2.normalize(a.reshape(Y.shape), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _homography_inliers(a: np.ndarray, b: np.ndarray) -> int:
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    m = [x[0] for x in cv2.BFMatcher().knnMatch(da, db, k=2)
         if len(x) == 2 and x[0].distance < 0.8 * x[1].distance]
    if len(m) < 8:
        return 0
    pa = np.float32([ka[x.queryIdx].pt for x in m])
    pb = np.float32([kb[x.trainIdx].pt for x in m])
    _, inl = cv2.findHomography(pa, pb, cv2.RANSAC, 2.0)
    return 0 if inl is None else int(inl.sum())


def test_wall_texture_has_no_copies_a_tile_period_away():
    """The fine texture comes from 16 mm periodic tiles. Read through the per-cell random
    offsets, a wall view and the view one or two periods away along the tile axes, or on a
    parallel wall further along the projection axis, share no more SIFT matches than chance
    (before the cells: 21-259 homography inliers a period away, median ~120, enough for a false
    loop closure), while the same place seen 2 mm aside still matches well, which shows the
    check can see a copy."""
    from calyxcheck.synth.texture import TILE_MM

    tex = WallTexture.bake(3, np.zeros(3), np.full(3, 80.0))
    rng = np.random.default_rng(1)
    copies, same = [], []
    for y0, z0 in rng.uniform(10.0, 40.0, (6, 2)):
        view = _wall_view(tex, y0, z0)
        same.append(_homography_inliers(view, _wall_view(tex, y0 + 2.0, z0 + 1.0)))
        for dy, dz in ((1, 0), (0, 1), (1, 1), (2, 0)):
            copies.append(_homography_inliers(view, _wall_view(tex, y0 + dy * TILE_MM, z0 + dz * TILE_MM)))
        # a parallel wall 7 mm further along the projection axis (a projection repeats there)
        copies.append(_homography_inliers(view, _wall_view(tex, y0, z0, x=27.0)))
    assert min(same) >= 100, same
    assert np.median(copies) <= 20 and max(copies) <= 40, sorted(copies)


# ---------------------------------------------------------------------- trajectories
@pytest.mark.parametrize("seed", SEEDS)
def test_skipped_calyces_are_never_entered_and_glances_stay_out_of_the_cup(seed):
    ph = build_phantom(seed, TINY)
    labels = [c.label for c in ph.anatomy.calyces]
    intents = {lab: "visit" for lab in labels}
    intents[labels[seed % len(labels)]] = "skip"
    intents[labels[(seed + 1) % len(labels)]] = "glance"
    tr = generate_trajectory(ph, "trainee", np.random.default_rng(seed), intents, erratic_stretches=2)
    assert ph.inside(tr.position_mm).all()
    for cal in ph.anatomy.calyces:
        in_cup = np.linalg.norm(tr.position_mm - cal.cup.center, axis=1) < cal.cup.radius
        if intents[cal.label] == "skip":
            # "entered": the camera got further than the calyx's mouth (its label region starts
            # at the junction, where a scope working on a sibling calyx may hover)
            assert _depth_into(cal, tr.position_mm[tr.in_calyx == cal.label]) < 4.0, \
                f"skipped {cal.name} was entered"
        if intents[cal.label] in ("skip", "glance"):
            assert not in_cup.any(), f"{intents[cal.label]} {cal.name} reached the cup"
        else:
            assert in_cup.any(), f"visited {cal.name} never reached its cup"
    # bounded motion outside the erratic stretches
    step = np.linalg.norm(np.diff(tr.position_mm, axis=0), axis=1)
    calm = ~(tr.erratic[1:] | tr.erratic[:-1])
    assert np.percentile(step[calm], 99) < 1.0
    assert tr.erratic.sum() > 0


def _depth_into(cal, pts: np.ndarray) -> float:
    """How far along a calyx's centreline (mm from its junction) the points reach; 0 if none."""
    if len(pts) == 0:
        return 0.0
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(cal.centerline, axis=0), axis=1))])
    nearest = np.argmin(np.linalg.norm(pts[:, None] - cal.centerline[None], axis=2), axis=1)
    return float(s[nearest].max())


# ---------------------------------------------------------------------- the written cohort
def test_cohort_layout_sheets_and_annotations(cohort):
    from calyxcheck.sheets import load_samples

    videos = _read_tsv(cohort / "videos.tsv")
    roles = [v["role"] for v in videos]
    assert roles.count("reference") == 2 and roles.count("query") == 2
    for v in videos:
        assert (cohort / v["path"]).is_file()
        assert (cohort / "ground_truth" / "poses" / f"{v['video_id']}.parquet").is_file()
    em = [v for v in videos if v["em_path"]]
    assert sorted(v["video_id"] for v in em) == ["phantom-A_expert", "phantom-A_ref1"]
    assert all((cohort / v["em_path"]).is_file() for v in em)
    import yaml

    cfg = yaml.safe_load((cohort / "config.yaml").read_text())
    assert Path(cfg["results"]) == cohort / "results"
    vids, phantoms = load_samples(cfg["samples"], cfg["phantoms"], cfg)
    assert set(vids) == {v["video_id"] for v in videos} and set(phantoms) == {"phantom-A"}
    # annotations follow the trajectories' intent: a glance or a skip is "missed"
    summary = json.loads((cohort / "ground_truth" / "cohort.json").read_text())
    ann = _read_tsv(cohort / "annotations.tsv")
    n_cal = len(summary["phantoms"]["phantom-A"]["calyces"])
    assert len(ann) == 2 * n_cal
    for row in ann:
        intent = summary["videos"][row["video_id"]]["intent"][row["calyx_label"]]
        assert row["intent"] == intent
        assert row["visited"] == ("1" if intent == "visit" else "0")
    assert (cohort / "contact_sheet.png").is_file()


def test_video_frames_are_the_ground_truth_poses(cohort):
    """Re-rendering frame k at ground-truth pose k reproduces the decoded video frame k (up to
    mp4 compression), and clearly better than the neighbouring poses do (no off-by-one)."""
    summary = json.loads((cohort / "ground_truth" / "cohort.json").read_text())
    seed = summary["phantoms"]["phantom-A"]["seed"]
    gt = cohort / "ground_truth"
    wall = trimesh.load(gt / "meshes" / "phantom-A_wall.ply", process=False)
    stones = trimesh.load(gt / "meshes" / "phantom-A_stones.ply", process=False)
    ph = build_phantom(seed, TINY)
    lo, hi = ph.anatomy.bbox()
    sc = Scene(wall, stones, WallTexture.bake(seed, lo, hi))
    cam = Camera.load(gt / "intrinsics" / "scope-A.json")
    vid = "phantom-A_expert"
    R, t = _poses(gt, vid)
    cap = cv2.VideoCapture(str(cohort / "videos" / f"{vid}.mp4"))
    frames = [cap.read()[1] for _ in range(31)]
    k = 30
    mask = cam.field_mask()

    def psnr(a, b):
        mse = np.mean((a[mask].astype(float) - b[mask].astype(float)) ** 2)
        return 10 * np.log10(255 ** 2 / mse)

    def at(j):
        return render_frame(sc, cam, R[j], t[j], np.random.default_rng([summary["videos"][vid]["seed"], j]),
                            prev_pose=(R[j - 1], t[j - 1])).image

    same = psnr(frames[k], at(k))
    assert same > 28.0
    assert same > psnr(frames[k], at(k - 3)) + 3.0
    assert same > psnr(frames[k], at(k + 3)) + 3.0


def _poses(gt: Path, vid: str):
    tab = pq.read_table(gt / "poses" / f"{vid}.parquet")
    qt = np.stack([tab[c].to_numpy() for c in ["qw", "qx", "qy", "qz", "tx", "ty", "tz"]], axis=1)
    return qt_to_pose(qt)


def test_em_track_is_the_pose_in_the_tracker_frame_with_stated_noise(cohort):
    vid = "phantom-A_expert"
    M = np.array(json.loads((cohort / "ground_truth" / f"{vid}_tracker_from_ct.json").read_text())
                 ["tracker_from_ct"])
    em = _read_tsv(cohort / "em" / f"{vid}.tsv")
    qt = np.array([[float(r[c]) for c in ["qw", "qx", "qy", "qz", "tx", "ty", "tz"]] for r in em])
    R_em, t_em = qt_to_pose(qt)              # tracker_from_sensor
    R, t = _poses(cohort / "ground_truth", vid)
    assert len(em) == len(t)
    centre_ct = camera_center(R, t)
    sensor_ct = (t_em - M[:3, 3]) @ M[:3, :3]  # ct_from_tracker applied to the sensor position
    err = np.linalg.norm(sensor_ct - centre_ct, axis=1)
    assert 0.3 < np.sqrt(np.mean(err ** 2)) < 0.7  # 0.5 mm RMS stated
    # rotation: ct_from_sensor vs ct_from_camera, ~1° RMS
    Rs = np.einsum("ij,njk->nik", M[:3, :3].T, R_em)
    rel = np.einsum("nji,njk->nik", Rs, np.transpose(R, (0, 2, 1)))
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert 0.5 < np.sqrt(np.mean(ang ** 2)) < 1.6


def test_calibration_images_recover_the_lens(cohort):
    from calyxcheck.calibration import calibrate_charuco
    from calyxcheck.synth.charuco import BOARD_DEFAULT

    truth = Camera.load(cohort / "ground_truth" / "intrinsics" / "scope-A.json")
    cam, report = calibrate_charuco(cohort / "calibration" / "scope-A", BOARD_DEFAULT)
    assert abs(cam.fx / truth.fx - 1) < 0.01 and abs(cam.fy / truth.fy - 1) < 0.01
    assert report["n_views_used"] >= 0.8 * report["n_images"]


def test_fewer_trainees_keep_the_same_phantom_and_reference_videos(cohort, tmp_path):
    """``trainees=0`` (the stage-1 benchmark's cohort): no trainee rows, and the phantom, the
    reference and expert videos' true poses are those of the whole preset's cohort."""
    synthesize(tmp_path, preset="tiny", seed=123, max_frames=40, workers=1, trainees=0)
    videos = _read_tsv(tmp_path / "videos.tsv")
    assert [v["video_id"] for v in videos] == ["phantom-A_ref1", "phantom-A_ref2", "phantom-A_expert"]
    for v in videos:
        name = f"ground_truth/poses/{v['video_id']}.parquet"
        assert pq.read_table(tmp_path / name).equals(pq.read_table(cohort / name)), name
    assert (tmp_path / "ct" / "phantom-A.nii.gz").read_bytes() == (cohort / "ct" / "phantom-A.nii.gz").read_bytes()
    with pytest.raises(ValueError, match="phantoms must be 1-26"):
        synthesize(tmp_path / "bad", preset="tiny", phantoms=0)


def test_same_seed_same_bytes(cohort, tmp_path):
    synthesize(tmp_path, preset="tiny", seed=123, max_frames=40, workers=1)

    def digest(root: Path) -> dict:
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()
                and p.name not in ("config.yaml", "cohort.json")}

    a, b = digest(cohort), digest(tmp_path)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    # cohort.json differs only in timings and paths; config.yaml only in paths
    sa = json.loads((cohort / "ground_truth" / "cohort.json").read_text())
    sb = json.loads((tmp_path / "ground_truth" / "cohort.json").read_text())
    assert sa["videos"] == sb["videos"] and sa["phantoms"] == sb["phantoms"]


def test_blurred_frames_are_those_the_renderer_smeared(cohort):
    """calyxcheck.evaluation.blurred_frames reads the renderer's own blur (n_subframes) from the
    ground truth: the frames at or over the bound, and a clear error for a frame it lacks."""
    from calyxcheck.evaluation import blurred_frames

    path = next(iter(sorted((cohort / "ground_truth" / "poses").glob("*.parquet"))))
    gt = pq.read_table(path, columns=["frame", "n_subframes"])
    frames, subs = gt["frame"].to_numpy(), gt["n_subframes"].to_numpy()
    bound = float(np.median(subs))
    got = blurred_frames(frames[::-1], path, bound)
    np.testing.assert_array_equal(got, (subs >= bound)[::-1])
    assert 0 < got.sum() < len(got)
    with pytest.raises(ValueError, match=f"{path.name}.*frame {int(frames.max()) + 1}"):
        blurred_frames([int(frames.max()) + 1], path)


def test_parse_seeds_reads_lists_and_inclusive_ranges():
    from calyxcheck.synth import parse_seeds

    assert parse_seeds("3") == [3]
    assert parse_seeds("0-2, 7,9-10") == [0, 1, 2, 7, 9, 10]
    for bad in ("5-2", "a", "1-"):
        with pytest.raises(ValueError, match="seeds"):
            parse_seeds(bad)
