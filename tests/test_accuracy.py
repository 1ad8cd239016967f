"""Reconstruction and pose metrics on cases whose answers are known in closed form."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from scipy.stats import chi

from calyxcheck.accuracy import (
    em_pose_error,
    fiducial_indices,
    fit_rigid_from_fiducials,
    pose_error,
    reconstruction_accuracy,
    surface_distances,
)
from calyxcheck.registration import apply_similarity, sample_surface
from calyxcheck.synth.anatomy import AnatomyParams
from calyxcheck.synth.phantom import build_phantom


@pytest.fixture(scope="module")
def wall():
    return build_phantom(4, AnatomyParams(n_minor=(4, 4), n_major=(2, 2))).wall


@pytest.fixture(scope="module")
def sphere():
    """An icosphere of radius 30 mm (faces within 0.02 mm of the true sphere)."""
    return trimesh.creation.icosphere(subdivisions=5, radius=30.0)


def _rigid(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-300.0, 300.0, 3)
    return T


# ---------------------------------------------------------------------- reconstruction
def test_points_on_the_wall_have_zero_chamfer_and_offsets_along_normals_measure_1mm(wall):
    pts, face = trimesh.sample.sample_surface(wall, 20000, seed=0)
    on = reconstruction_accuracy(pts, wall.vertices, wall.faces, n_surface_samples=20000)
    assert on["n_points"] == 20000
    assert on["chamfer_mean_mm"] < 1e-4 and on["hausdorff99_mm"] < 1e-4
    # out of the lumen along the outward face normals: exactly 1 mm except where the wall folds
    off = pts + wall.face_normals[face]
    d = surface_distances(off, wall.vertices, wall.faces)
    assert d.mean() == pytest.approx(1.0, abs=0.05)
    m = reconstruction_accuracy(off, wall.vertices, wall.faces, n_surface_samples=20000)
    assert m["chamfer_mean_mm"] == pytest.approx(d.mean())
    assert m["chamfer_std_mm"] < 0.05


def test_hausdorff99_sees_the_outliers_that_the_mean_hides(sphere):
    pts = sample_surface(sphere.vertices, sphere.faces, 10000, np.random.default_rng(1))
    radial = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    pts[:200] += 5.0 * radial[:200]                        # 2 % floaters 5 mm off the wall
    m = reconstruction_accuracy(pts, sphere.vertices, sphere.faces, n_surface_samples=20000)
    assert m["chamfer_mean_mm"] == pytest.approx(0.1, abs=0.01)       # 2 % of 5 mm
    assert m["chamfer_std_mm"] == pytest.approx(np.sqrt(0.02 * 25 - 0.01), abs=0.02)
    assert m["hausdorff99_mm"] == pytest.approx(5.0, abs=0.05)


def test_coverage_of_the_whole_surface_and_of_half_of_it(sphere):
    dense = sample_surface(sphere.vertices, sphere.faces, 60000, np.random.default_rng(2))
    whole = reconstruction_accuracy(dense, sphere.vertices, sphere.faces)
    assert whole["coverage_1mm"] > 0.99
    half = reconstruction_accuracy(dense[dense[:, 2] > 0], sphere.vertices, sphere.faces)
    # the cap z > -1 mm is covered: (1 + 1/30) / 2 of the sphere
    assert half["coverage_1mm"] == pytest.approx((1 + 1 / 30) / 2, abs=0.01)
    # 50 scattered points each cover a 1 mm disc: 50 π / (4 π 30²) of the sphere
    sparse = reconstruction_accuracy(dense[:50], sphere.vertices, sphere.faces)
    assert sparse["coverage_1mm"] == pytest.approx(50 / 3600, rel=0.1)


# ---------------------------------------------------------------------- EM pose error
def test_fiducials_are_a_tenth_of_the_frames_spread_over_the_video():
    idx = fiducial_indices(1000, 0.1, np.random.default_rng(0))
    assert len(idx) == 100 and len(set(idx)) == 100
    assert np.all(idx // 10 == np.arange(100))              # one in every block of 10 frames
    np.testing.assert_array_equal(idx, fiducial_indices(1000, 0.1, np.random.default_rng(0)))
    assert len(fiducial_indices(12, 0.1, np.random.default_rng(0))) == 3   # never fewer than 3


def test_fit_rigid_from_fiducials_ignores_a_bad_fiducial():
    rng = np.random.default_rng(4)
    src = rng.uniform(-40.0, 40.0, (30, 3))
    T = _rigid(rng)
    dst = apply_similarity(T, src) + rng.normal(0.0, 0.3, src.shape)
    dst[7] += [15.0, 0.0, 0.0]
    T_est, inliers = fit_rigid_from_fiducials(src, dst, inlier_mm=2.0, seed=0)
    assert not inliers[7] and inliers.sum() == 29
    probe = rng.uniform(-40.0, 40.0, (100, 3))
    assert np.abs(apply_similarity(T_est, probe) - apply_similarity(T, probe)).max() < 0.5


def _em_walk(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) camera centres, mm: a smooth random walk through a kidney-sized volume."""
    steps = rng.normal(0.0, 0.6, (n, 3))
    return np.cumsum(steps, axis=0) + rng.uniform(-20.0, 20.0, 3)


def test_em_pose_error_matches_the_noise_it_was_given():
    """EM positions = a rigid transform of the true centres plus isotropic N(0, 0.5² I) noise
    per axis: each target error is 0.5 mm times a chi(3) variable, mean 0.5·√(8/π) ≈ 0.798 mm,
    plus the small error of the transform fitted on ~100 fiducials (a few %)."""
    rng = np.random.default_rng(6)
    sigma = 0.5
    centres = _em_walk(rng, 1000)
    tracker_from_ct = _rigid(rng)
    em = apply_similarity(tracker_from_ct, centres) + rng.normal(0.0, sigma, centres.shape)
    r = em_pose_error(centres, em, fiducial_fraction=0.1, seed=0)
    assert r["n_fiducials"] == 100 and r["n_targets"] == 900
    assert r["n_fiducial_inliers"] == 100
    expected_mean = sigma * chi(3).mean()
    assert r["mean_mm"] == pytest.approx(expected_mean, rel=0.05)
    assert r["mean_mm"] >= expected_mean * 0.97   # a fitted transform can only add error
    assert r["median_mm"] == pytest.approx(sigma * chi(3).median(), rel=0.06)
    assert r["std_mm"] == pytest.approx(sigma * chi(3).std(), rel=0.1)


def test_em_pose_error_survives_mislocalized_fiducials():
    rng = np.random.default_rng(8)
    centres = _em_walk(rng, 600)
    em = apply_similarity(_rigid(rng), centres) + rng.normal(0.0, 0.5, centres.shape)
    bad = rng.choice(600, 60, replace=False)             # 10 % of frames 10-30 mm off
    d = rng.normal(size=(60, 3))
    centres_sfm = centres.copy()
    centres_sfm[bad] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(10, 30, (60, 1))
    r = em_pose_error(centres_sfm, em, seed=1)
    assert r["n_fiducial_inliers"] < r["n_fiducials"]
    # the bad frames are among the targets too: the median is that of the good 90 % shifted to
    # their 0.5 / 0.9 quantile
    assert r["median_mm"] == pytest.approx(0.5 * chi(3).ppf(0.5 / 0.9), rel=0.08)
    plain = em_pose_error(centres_sfm, em, seed=1, inlier_mm=1e6)  # least squares on all
    assert plain["median_mm"] > 1.3 * r["median_mm"]


# ---------------------------------------------------------------------- pose error
def test_pose_error_statistics():
    gt = np.random.default_rng(0).uniform(-50.0, 50.0, (10, 3))
    offsets = np.arange(10.0)[:, None] * np.array([0.6, 0.0, 0.8])   # |offset| = 0 .. 9 mm
    r = pose_error(gt + offsets, gt)
    assert r == pytest.approx({"mean_mm": 4.5, "median_mm": 4.5, "p90_mm": 8.1, "max_mm": 9.0,
                               "far_fraction": 0.6, "n": 10})          # 4 .. 9 mm are > 3 mm
    with pytest.raises(ValueError, match="pair up"):
        pose_error(gt[:5], gt)
