"""Piecewise CT-guided correction (calyxcheck.refine) on a synthetic drifted model."""

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

pycolmap = pytest.importorskip("pycolmap")

from calyxcheck.refine import refine_piecewise, weighted_umeyama
from calyxcheck.registration import apply_similarity

R_MAJOR, R_MINOR = 30.0, 5.0
F, W = 200.0, 400


def _drift(theta):
    """Scale about the torus centre, varying smoothly along the trajectory (±8 %). Its rate
    must stay low: the points take their observers' drift, the cameras their own, so a fast drift
    is not a similarity per segment and leaves ~1 mm that no piecewise similarity can remove.."""
    return 1.0 + 0.08 * np.sin(theta + 0.5)


def _radius(theta):
    """The tube's radius varies along it (a uniform torus would let pieces slide freely)."""
    return R_MINOR * (1.0 + 0.25 * np.sin(9.0 * theta))


def _drifted_model(rng, n_cams=120, n_pts=4000):
    """A tube-following camera path in a bumpy torus 'lumen', with a smooth scale drift applied to
    cameras and points (each point by its observers' mean position on the path)."""
    theta_c = np.linspace(0.0, 1.5 * np.pi, n_cams)
    centres = np.stack([R_MAJOR * np.cos(theta_c), R_MAJOR * np.sin(theta_c), 0.3 * np.sin(5 * theta_c)], 1)
    theta_p = rng.uniform(0.0, 1.5 * np.pi + 0.3, n_pts)
    phi = rng.uniform(0, 2 * np.pi, n_pts)
    r = _radius(theta_p)
    pts = np.stack([(R_MAJOR + r * np.cos(phi)) * np.cos(theta_p),
                    (R_MAJOR + r * np.cos(phi)) * np.sin(theta_p), r * np.sin(phi)], 1)
    rots = []
    for th in theta_c:
        z = np.array([-np.sin(th), np.cos(th), 0.0])          # forward: the path's tangent
        x = np.array([np.cos(th), np.sin(th), 0.0])
        rots.append(np.stack([x, np.cross(z, x), z]))          # rows: camera axes in world
    # observers: cameras up to 0.25 rad behind the point, seeing it in front within the image
    obs = []
    for i in range(n_pts):
        cams = np.where((theta_c < theta_p[i] - 0.03) & (theta_c > theta_p[i] - 0.25))[0]
        ok = []
        for k in cams:
            pc = rots[k] @ (pts[i] - centres[k])
            if pc[2] > 0.5 and np.all(np.abs(F * pc[:2] / pc[2]) < W / 2 - 1):
                ok.append(k)
        obs.append(ok)
    theta_pt = np.array([theta_c[o].mean() if o else 0.0 for o in obs])
    c_d = centres * _drift(theta_c)[:, None]
    p_d = pts * _drift(theta_pt)[:, None]

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=W, height=W, params=[F, F, W / 2, W / 2], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    per_img = [[] for _ in range(n_cams)]
    for i, o in enumerate(obs):
        for k in o:
            per_img[k].append(i)
    kp_index = {}
    for k in range(n_cams):
        uv = []
        for n, i in enumerate(per_img[k]):
            pc = rots[k] @ (p_d[i] - c_d[k])                    # consistent with the drifted model
            uv.append(F * pc[:2] / pc[2] + W / 2)
            kp_index[(k, i)] = n
        img = pycolmap.Image(name=f"v1_{k:05d}.png", keypoints=np.array(uv).reshape(-1, 2),
                             camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(
            img, pycolmap.Rigid3d(pycolmap.Rotation3d(rots[k]), -rots[k] @ c_d[k]))
    for i, o in enumerate(obs):
        if len(o) < 2:
            continue
        track = pycolmap.Track()
        for k in o:
            track.add_element(k + 1, kp_index[(k, i)])
        pid = rec.add_point3D(p_d[i], track)
        for k in o:
            rec.image(k + 1).set_point3D_for_point2D(kp_index[(k, i)], pid)
    rec.update_point_3d_errors()
    rows = [{"video_id": "v1", "frame": k, "name": f"v1_{k:05d}.png"} for k in range(n_cams)]
    return rec, rows, centres


def _torus():
    m = trimesh.creation.torus(major_radius=R_MAJOR, minor_radius=R_MINOR,
                               major_sections=128, minor_sections=32)
    v = np.asarray(m.vertices, float)
    th = np.arctan2(v[:, 1], v[:, 0])
    axis = np.stack([R_MAJOR * np.cos(th), R_MAJOR * np.sin(th), np.zeros_like(th)], 1)
    v = axis + (v - axis) * (_radius(th) / R_MINOR)[:, None]
    return v, np.asarray(m.faces, np.int64)


def _errors(rec, rows, gt):
    name = {r["name"]: r["frame"] for r in rows}
    return np.array([np.linalg.norm(img.projection_center() - gt[name[img.name]])
                     for img in rec.images.values()])


def _move_camera(rec, image_id: int, offset_mm) -> None:
    """Shift one camera's centre by ``offset_mm`` (3,), keeping its rotation: a mapper's misplaced camera."""
    img = rec.images[image_id]
    R = np.asarray(img.cam_from_world().rotation.matrix())
    c = np.asarray(img.projection_center()) + np.asarray(offset_mm, float)
    img.frame.set_cam_from_world(img.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))


def _registered_errors(rec, rows, gt):
    """(n,) camera centre errors of the images that still have a pose."""
    name = {r["name"]: r["frame"] for r in rows}
    return np.array([np.linalg.norm(im.projection_center() - gt[name[im.name]])
                     for im in rec.images.values() if im.has_pose])


def test_weighted_umeyama_recovers_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    T = np.eye(4)
    T[:3, :3] = 1.7 * Rotation.random(random_state=2).as_matrix()
    T[:3, 3] = [3.0, -2.0, 1.0]
    dst = apply_similarity(T, src)
    dst[:5] += 100.0                             # outliers, given zero weight
    w = np.ones(50)
    w[:5] = 0.0
    assert np.allclose(weighted_umeyama(src, dst, w), T, atol=1e-8)


def test_refine_removes_smooth_scale_drift():
    rng = np.random.default_rng(0)
    rec, rows, gt = _drifted_model(rng)
    verts, faces = _torus()
    before = _errors(rec, rows, gt)
    assert before.mean() > 1.0                   # the drift is real: ~1.7 mm mean, 2.4 mm max
    rec, report = refine_piecewise(rec, verts, faces, rows,
                                   {"reregister_anchor": False, "segment_keyframes": 20,
                                    "segment_overlap": 6})
    after = _errors(rec, rows, gt)
    assert report["n_breaks"] == 0 and report["n_segments"] >= 6
    assert after.mean() < 0.4 and after.mean() < before.mean() / 3.0, (before.mean(), after.mean())
    assert report["after"]["median_distance_mm"] < report["before"]["median_distance_mm"]


def test_an_inconsistent_point_keeps_the_observations_one_correction_explains():
    """``_split_track`` on a point seen by >= 5 cameras of the synthetic model: with the cameras
    of the later part of its track (2 of 5) moved 3 mm sideways (a break between two corrections), the
    point is placed by the correction that explains the most observations (identity, not a
    3 mm shift) and only the moved cameras' observations are cut; when no correction keeps
    ``min_kept`` observations nothing changes and None asks the caller to delete the point."""
    from calyxcheck.refine import _split_track

    rec, _, _ = _drifted_model(np.random.default_rng(3), n_pts=1500)
    pid = next(p for p, pt in rec.points3D.items() if pt.track.length() >= 5)
    x = np.asarray(rec.points3D[pid].xyz, float).copy()
    track = sorted(el.image_id for el in rec.points3D[pid].track.elements)
    kept = track[:(len(track) + 1) // 2]
    moved = track[len(kept):]
    for iid in moved:
        img = rec.images[iid]
        R = np.asarray(img.cam_from_world().rotation.matrix())
        c = np.asarray(img.projection_center()) + R.T @ np.array([3.0, 0.0, 0.0])
        img.frame.set_cam_from_world(img.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
    shift = np.eye(4)
    shift[:3, 3] = [0.0, 0.0, 3.0]
    rec.points3D[pid].xyz = x + 1.0                          # the blend: off for every camera
    assert _split_track(rec, pid, [shift, shift], x, 8.0, min_kept=len(track)) is None
    np.testing.assert_allclose(rec.points3D[pid].xyz, x + 1.0)
    cut = _split_track(rec, pid, [shift, np.eye(4)], x, 8.0, min_kept=3)
    assert cut == len(moved), (cut, len(moved))
    np.testing.assert_allclose(rec.points3D[pid].xyz, x)
    assert sorted(el.image_id for el in rec.points3D[pid].track.elements) == kept


def test_a_shrunk_segment_is_started_at_its_scale():
    """``_search_segment_scales``: a stretch of the bumpy tube whose points and cameras the SfM
    shrank to 1/1.5 about their cameras (as seed 6 phantom B's calyx) starts at x1.5, where its
    points fit the wall better than the unscaled fit leaves them and its cameras are within
    0.05 mm of the truth; a right stretch keeps its start (no factor beats its fit by the
    margin)."""
    from calyxcheck.io import merge_conf
    from calyxcheck.refine import DEFAULT_CONF, _search_segment_scales, _Wall

    rng = np.random.default_rng(5)
    verts, faces = _torus()
    wall = _Wall(verts, faces)
    Xs, cams, truth = [], [], []
    for lo, hi, shrink in ((1.0, 1.3, 1 / 1.5), (2.5, 2.8, 1.0)):
        th = rng.uniform(lo, hi, 1500)
        phi = rng.uniform(0, 2 * np.pi, 1500)
        r = _radius(th)
        pts = np.stack([(R_MAJOR + r * np.cos(phi)) * np.cos(th),
                        (R_MAJOR + r * np.cos(phi)) * np.sin(th), r * np.sin(phi)], 1)
        tc = np.linspace(lo, hi, 20)
        c = np.stack([R_MAJOR * np.cos(tc), R_MAJOR * np.sin(tc), np.zeros_like(tc)], 1)
        mid = c.mean(axis=0)
        Xs.append(mid + shrink * (pts - mid))
        cams.append(mid + shrink * (c - mid))
        truth.append(c)
    T_seg = [np.eye(4), np.eye(4)]
    report = _search_segment_scales(wall, Xs, T_seg, cams, merge_conf(DEFAULT_CONF, {}, "refine"))
    assert [(j, f) for j, f, _, _ in report["changed"]] == [(0, 1.5)], report
    _, _, unscaled, chosen = report["changed"][0]
    assert chosen < 0.8 * unscaled
    assert np.abs(apply_similarity(T_seg[0], cams[0]) - truth[0]).max() < 0.05
    np.testing.assert_array_equal(T_seg[1], np.eye(4))


def test_a_lone_camera_off_the_path_is_left_out_not_cut():
    """One camera the mapper put 40 mm (34 median steps) off the path (as in demo seed 8's
    ref2: a keyframe on its own between two jumps) is not two breaks: the run stays whole,
    the camera is deregistered and the drift is removed as without it. (Cut there, it made
    ref2's first 68 keyframes a piece held by weak break terms, which slid 12-34 mm.)"""
    rec, rows, gt = _drifted_model(np.random.default_rng(0))
    verts, faces = _torus()
    lone = 61
    _move_camera(rec, lone, [0.0, 0.0, 40.0])
    rec, report = refine_piecewise(rec, verts, faces, rows,
                                   {"reregister_anchor": False, "segment_keyframes": 20,
                                    "segment_overlap": 6})
    assert report["n_spikes"] == 1 and report["n_breaks"] == 0 and report["n_runs"] == 1, report
    assert not rec.images[lone].has_pose
    after = _registered_errors(rec, rows, gt)
    assert len(after) == len(rows) - 1 and after.mean() < 0.4, after.mean()


def test_a_run_without_wall_points_of_its_own_is_deregistered():
    """The first two cameras of the video put 35 mm off the path together (as the mapper
    placed ref1's first two keyframes of paper seed 1 with mapping_stride 4): a break cuts
    them off as a run of two, whose points are mostly the next cameras' (a point's observers
    are the cameras behind it), so no wall term holds the run and it would stay 35 mm off.
    It is deregistered; the rest is corrected as without it."""
    rec, rows, gt = _drifted_model(np.random.default_rng(0))
    verts, faces = _torus()
    for iid in (1, 2):                           # image ids of frames 0 and 1
        _move_camera(rec, iid, [0.0, 0.0, 35.0])
    rec, report = refine_piecewise(rec, verts, faces, rows,
                                   {"reregister_anchor": False, "segment_keyframes": 20,
                                    "segment_overlap": 6})
    assert report["n_breaks"] == 1 and report["run_lengths"][0] == 2, report
    assert report["runs_without_wall_points"] == [2], report
    assert not rec.images[1].has_pose and not rec.images[2].has_pose
    after = _registered_errors(rec, rows, gt)
    assert len(after) == len(rows) - 2 and after.mean() < 0.4 and after.max() < 2.0, after


def _hinge_second_video(rec, rows, first: int, angle_deg: float, scale: float):
    """Name the keyframes from ``first`` on a second video, and move that video's part of the
    model by a similarity about its first camera (a rotation ``angle_deg`` about the vertical
    and ``scale``): a piece of a drifting model that the start's similarity leaves hinged off.
    Points only the second video sees move with it; points both see stay (one position, as in
    a real model). Returns the new rows."""
    S = np.eye(4)
    S[:3, :3] = scale * Rotation.from_euler("z", angle_deg, degrees=True).as_matrix()
    hinge = np.asarray(rec.images[first + 1].projection_center())
    S[:3, 3] = hinge - S[:3, :3] @ hinge
    second = {k + 1 for k in range(first, len(rows))}
    for iid in second:
        img = rec.images[iid]
        R = np.asarray(img.cam_from_world().rotation.matrix())
        Rs = S[:3, :3] / scale
        c = apply_similarity(S, np.asarray(img.projection_center())[None])[0]
        img.frame.set_cam_from_world(img.camera_id,
                                     pycolmap.Rigid3d(pycolmap.Rotation3d(R @ Rs.T), -(R @ Rs.T) @ c))
    for pid, p in rec.points3D.items():
        if all(el.image_id in second for el in p.track.elements):
            p.xyz = apply_similarity(S, np.asarray(p.xyz)[None])[0]
    rec.update_point_3d_errors()
    return [{**r, "video_id": "v2", "name": r["name"]} if k >= first else r
            for k, r in enumerate(rows)]


@pytest.mark.slow    # ~10 s
def test_a_run_with_no_break_to_the_anchor_is_placed_from_the_points_it_shares():
    """Two videos, each one run, every run a group of its own (``runs_as_groups``, as register
    sets it when the longest run started the registration): the second video's part of the
    model is hinged 30 deg and x1.15 off about where the videos meet (as ref2's runs of demo
    seed 0 phantom B, which have no break to ref1's). Placed from the 3D points both videos
    see, both videos come within 0.5 mm (mean) of the truth; not placed (the anchor's
    correction), the joint refinement leaves them more than 3 mm off.

    The shared points keep the first video's positions, so the hinge makes them reproject
    off in the second video's images; ``max_error_px`` is opened so that they count (in a
    mapped model they reproject in both)."""
    verts, faces = _torus()
    out = {}
    for label, extra in (("placed", {}), ("not placed", {"place_min_shared_points": 10**9})):
        rec, rows, gt = _drifted_model(np.random.default_rng(0))
        rows = _hinge_second_video(rec, rows, 75, 30.0, 1.15)
        rec, report = refine_piecewise(rec, verts, faces, rows,
                                       {"reregister_anchor": False, "segment_keyframes": 20,
                                        "segment_overlap": 6, "runs_as_groups": True,
                                        "max_error_px": 1e9, **extra})
        assert report["n_runs"] == 2 and report["n_groups"] == 2 and report["anchor_group"] == 0
        frame = {r["name"]: (r["video_id"], r["frame"]) for r in rows}
        err = {"v1": [], "v2": []}
        for img in rec.images.values():
            video, k = frame[img.name]
            err[video].append(np.linalg.norm(img.projection_center() - gt[k]))
        out[label] = ({v: float(np.mean(e)) for v, e in err.items()}, report["placement"][1])
    err, placement = out["placed"]
    assert placement["anchors"] == "shared_points" and placement["n_shared_points"] >= 20, placement
    assert max(err.values()) < 0.5, (err, placement)
    err_off, placement_off = out["not placed"]
    assert placement_off.get("unconnected") and max(err_off.values()) > 3.0, (err_off, placement_off)
