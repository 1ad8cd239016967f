"""Stage "registration": SfM cloud -> CT mesh similarity, against the generator's ground truth.

The SfM cloud is simulated by :mod:`calyxcheck.synth.sfm_cloud`: rays from the reference
trajectory's view cones, 0.2 mm noise, 4 % outliers, then a random similarity (scale 0.05–20,
any rotation, any translation) that the registration must undo.
"""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calyxcheck.camera import Camera, camera_center
from calyxcheck.registration import (
    DEFAULT_CONF,
    RegistrationError,
    apply_similarity,
    register_to_mesh,
    similarity_parts,
    transform_cam_from_world,
    umeyama,
)
from calyxcheck.synth.sfm_cloud import make_case, point_error_mm, random_similarity

SEEDS = [0, 1, 2, 3]


@functools.lru_cache(maxsize=None)
def case(seed: int):
    """:func:`make_case` with the defaults, built once per test session."""
    return make_case(seed)


def _rotation_about(T: np.ndarray, centre_ct: np.ndarray, angle_deg: float) -> np.ndarray:
    """``T`` followed by a rotation of ``angle_deg`` about an oblique axis through ``centre_ct``."""
    Q = Rotation.from_rotvec(np.radians(angle_deg) * np.array([1.0, 2.0, 2.0]) / 3.0).as_matrix()
    P = np.eye(4)
    P[:3, :3] = Q
    P[:3, 3] = centre_ct - Q @ centre_ct
    return P @ T


# ---------------------------------------------------------------------- similarity helpers
def test_umeyama_recovers_similarity_and_rigid_transforms():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3)) * 10.0
    T = random_similarity(rng)
    np.testing.assert_allclose(umeyama(src, apply_similarity(T, src)), T, atol=1e-8)
    _, R, t = similarity_parts(T)
    rigid = np.eye(4)
    rigid[:3, :3], rigid[:3, 3] = R, t
    np.testing.assert_allclose(umeyama(src, apply_similarity(rigid, src), with_scale=False), rigid,
                               atol=1e-8)
    # a mirrored target still gives a proper rotation (the least-squares one), never a reflection
    M = umeyama(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(M[:3, :3]) > 0


def test_umeyama_rejects_degenerate_input():
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        umeyama(line, line + 1.0)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(line[:2], line[:2])


def test_camera_pose_conversion_keeps_every_projection():
    """A camera of the SfM world (the CT world moved by a similarity) and its converted
    camera-from-CT pose see every point at the same pixel, and the centre maps as a point."""
    rng = np.random.default_rng(3)
    cam = Camera.endoscope(256)
    sfm_from_ct = random_similarity(rng)
    s, R_S, _ = similarity_parts(sfm_from_ct)
    R_ct = Rotation.random(5, random_state=rng).as_matrix()             # cam_from_ct
    centre_ct = rng.uniform(-50.0, 50.0, (5, 3))
    t_ct = -np.einsum("nij,nj->ni", R_ct, centre_ct)
    # the SfM camera: its centre is a point of the SfM world, its axes turn with that world
    R_sfm = R_ct @ R_S.T
    t_sfm = -np.einsum("nij,nj->ni", R_sfm, apply_similarity(sfm_from_ct, centre_ct))
    R_new, t_new = transform_cam_from_world(R_sfm, t_sfm, np.linalg.inv(sfm_from_ct))
    for i in range(5):
        pts_ct = centre_ct[i] + (rng.uniform(-8, 8, (50, 3)) + [0, 0, 20]) @ R_ct[i]
        uv_sfm = cam.project(apply_similarity(sfm_from_ct, pts_ct) @ R_sfm[i].T + t_sfm[i])
        uv_ct = cam.project(pts_ct @ R_new[i].T + t_new[i])
        uv_true = cam.project(pts_ct @ R_ct[i].T + t_ct[i])
        np.testing.assert_allclose(uv_sfm, uv_true, atol=1e-6)
        np.testing.assert_allclose(uv_ct, uv_true, atol=1e-6)
    np.testing.assert_allclose(camera_center(R_new, t_new), centre_ct, atol=1e-8)
    np.testing.assert_allclose(R_new, R_ct, atol=1e-10)


# ---------------------------------------------------------------------- automatic registration
@pytest.mark.parametrize("seed", SEEDS)
def test_automatic_registration_recovers_the_similarity(seed):
    ph, clean, sfm, T_true = case(seed)
    res = register_to_mesh(sfm, ph.wall.vertices, ph.wall.faces, seed=seed)
    err = point_error_mm(res["ct_from_sfm"], T_true, clean)
    assert err.mean() <= 0.5, f"mean point error {err.mean():.3f} mm"
    assert abs(res["scale"] / similarity_parts(T_true)[0] - 1.0) <= 0.01
    assert res["method"] == "auto"
    assert res["fitness"] >= 0.9          # 4 % outliers plus the noise tail
    assert res["inlier_rmse_mm"] <= 0.3   # 0.2 mm noise
    assert res["hypotheses_tried"] >= 24
    assert res["n_points"] == len(sfm) > res["n_points_used"]
    json.dumps(res)  # registration.json takes it as is


def test_a_cloud_of_part_of_the_kidney_registers():
    """Half the exploration: the cloud's principal axes are far from the mesh's (this seed needs
    the rotation grid), and its spread gives a first scale 30 % too large."""
    ph, clean, sfm, T_true = make_case(24, explored=0.5)
    res = register_to_mesh(sfm, ph.wall.vertices, ph.wall.faces, seed=24)
    assert point_error_mm(res["ct_from_sfm"], T_true, clean).mean() <= 0.5
    assert abs(res["scale"] / similarity_parts(T_true)[0] - 1.0) <= 0.01


def test_a_random_cloud_is_rejected():
    ph = case(0)[0]
    junk = np.random.default_rng(5).uniform(-3.0, 3.0, (300, 3))
    with pytest.raises(RegistrationError, match="fitness"):
        register_to_mesh(junk, ph.wall.vertices, ph.wall.faces)


def test_another_phantoms_cloud_is_rejected():
    ph = case(0)[0]
    other = case(1)[2]
    with pytest.raises(RegistrationError, match="fitness"):
        register_to_mesh(other, ph.wall.vertices, ph.wall.faces)


# ---------------------------------------------------------------------- manual initialisation
def test_manual_matrix_is_refined_by_scaled_icp():
    ph, clean, sfm, T_true = case(0)
    rough = _rotation_about(T_true, clean.mean(axis=0), 5.0)
    rough[:3, :4] *= 1.04
    rough[:3, 3] += [1.5, -1.0, 1.0]
    assert point_error_mm(rough, T_true, clean).mean() > 2.0
    res = register_to_mesh(sfm, ph.wall.vertices, ph.wall.faces, initial=rough)
    assert res["method"] == "manual-matrix" and res["hypotheses_tried"] == 1
    assert point_error_mm(res["ct_from_sfm"], T_true, clean).mean() <= 0.5
    assert abs(res["scale"] / similarity_parts(T_true)[0] - 1.0) <= 0.01


def test_manual_landmarks_initialise_the_registration():
    ph, clean, sfm, T_true = case(2)
    rng = np.random.default_rng(1)
    picked = clean[rng.choice(len(clean), 4, replace=False)]
    sfm_landmarks = apply_similarity(np.linalg.inv(T_true), picked)
    ct_landmarks = picked + rng.normal(0.0, 1.0, picked.shape)   # clicked to about 1 mm
    res = register_to_mesh(sfm, ph.wall.vertices, ph.wall.faces,
                           landmarks=(sfm_landmarks, ct_landmarks))
    assert res["method"] == "manual-landmarks"
    assert point_error_mm(res["ct_from_sfm"], T_true, clean).mean() <= 0.5


def test_a_bad_manual_matrix_without_refinement_fails_loudly():
    ph, clean, sfm, T_true = case(0)
    conf = {"refine": False}
    good = register_to_mesh(sfm, ph.wall.vertices, ph.wall.faces, conf, initial=T_true)
    assert good["fitness"] >= 0.9 and not good["refined"]
    np.testing.assert_allclose(good["ct_from_sfm"], T_true)
    bad = _rotation_about(T_true, clean.mean(axis=0), 15.0)
    with pytest.raises(RegistrationError, match=r"fitness 0\.\d+ \(need >= 0.6\)"):
        register_to_mesh(sfm, ph.wall.vertices, ph.wall.faces, conf, initial=bad)


def test_invalid_requests_are_refused():
    ph, _, sfm, T_true = case(0)
    v, f = ph.wall.vertices, ph.wall.faces
    with pytest.raises(ValueError, match="unknown registration settings: inlier"):
        register_to_mesh(sfm, v, f, {"inlier": 2.0})
    with pytest.raises(ValueError, match="not both"):
        register_to_mesh(sfm, v, f, initial=T_true, landmarks=(sfm[:3], sfm[:3]))
    with pytest.raises(ValueError, match="proper rotation"):
        register_to_mesh(sfm, v, f, initial=np.diag([1.0, 1.0, -1.0, 1.0]))
    assert set(DEFAULT_CONF) >= {"inlier_mm", "min_fitness", "max_rmse_mm", "n_scale_trials",
                                 "icp_iterations", "use_fpfh", "voxel_mm"}
