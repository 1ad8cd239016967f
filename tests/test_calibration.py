"""ChArUco calibration against images ray traced through a known endoscope lens."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from calyxcheck.calibration import (MIN_CORNERS_PER_VIEW, CalibrationError, calibrate_charuco,
                                    make_board, write_intrinsics)
from calyxcheck.camera import Camera
from calyxcheck.synth.charuco import BOARD_DEFAULT, render_charuco_images, write_calibration_set


def field_rays(camera: Camera) -> np.ndarray:
    """(n, 3) rays of every pixel inside the field stop."""
    return camera.pixel_rays()[camera.field_mask()]


def check_recovers(truth: Camera, tmp_path, seed: int) -> tuple[Camera, dict]:
    write_calibration_set(tmp_path, truth, BOARD_DEFAULT, n_images=20, seed=seed)
    est, report = calibrate_charuco(tmp_path, BOARD_DEFAULT)

    assert report["n_images"] == 20 and report["n_views_used"] >= 16
    assert report["image_size"] == [truth.width, truth.height]
    assert report["rms_px"] < 0.3
    assert abs(est.fx / truth.fx - 1) < 0.01 and abs(est.fy / truth.fy - 1) < 0.01
    assert abs(est.cx - truth.cx) < 2.0 and abs(est.cy - truth.cy) < 2.0
    assert est.dist[4] == 0.0
    rays = field_rays(truth)
    # Distortion alone: the estimated intrinsics with the true and with the estimated distortion.
    with_true_dist = dataclasses.replace(est, dist=truth.dist)
    dist_err = np.linalg.norm(est.project(rays) - with_true_dist.project(rays), axis=1)
    assert dist_err.max() < 0.5, f"distortion off by up to {dist_err.max():.3f} px"
    # Whole model: where each ray lands, estimated vs true camera.
    full_err = np.linalg.norm(est.project(rays) - truth.project(rays), axis=1)
    assert full_err.max() < 1.0, f"projection off by up to {full_err.max():.3f} px"
    assert abs(est.mask_radius - truth.mask_radius) < 1.5
    return est, report


def test_rendered_boards_are_detected_where_the_lens_model_puts_them():
    truth = Camera.endoscope(256)
    board = make_board(BOARD_DEFAULT)
    detector = cv2.aruco.CharucoDetector(board)  # OpenCV defaults, not the calibration's tuning
    views = render_charuco_images(truth, BOARD_DEFAULT, 20, np.random.default_rng(1))
    n_detected, errors = 0, []
    for img, R, t in views:
        assert img.shape == (256, 256, 3) and img.dtype == np.uint8
        assert (img[~truth.field_mask()] == 0).all()
        corners, ids, _, _ = detector.detectBoard(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
        if ids is None or len(ids) < MIN_CORNERS_PER_VIEW:
            continue
        n_detected += 1
        expected = truth.project(board.getChessboardCorners()[ids.ravel()] @ R.T + t)
        errors.append(np.linalg.norm(corners.reshape(-1, 2) - expected, axis=1))
    assert n_detected >= 0.8 * len(views)
    errors = np.concatenate(errors)
    # Detected corners sit where Camera.project puts the board corners: the renderer and the
    # lens model agree on pixel convention and distortion.
    assert np.median(errors) < 0.15 and np.percentile(errors, 95) < 0.5


def test_rendering_is_deterministic():
    cam = Camera.endoscope(128)
    a = render_charuco_images(cam, BOARD_DEFAULT, 2, np.random.default_rng(7))
    b = render_charuco_images(cam, BOARD_DEFAULT, 2, np.random.default_rng(7))
    for (ia, Ra, ta), (ib, Rb, tb) in zip(a, b):
        assert np.array_equal(ia, ib) and np.array_equal(Ra, Rb) and np.array_equal(ta, tb)


def test_calibration_recovers_endoscope_256(tmp_path):
    truth = Camera.endoscope(256)
    est, report = check_recovers(truth, tmp_path / "images", seed=0)

    out = tmp_path / "out" / "intrinsics.json"
    write_intrinsics(out, est, report)
    doc = json.loads(out.read_text())
    assert Camera.from_dict(doc["camera"]) == est and doc["camera"]["model"] == "OPENCV"
    assert np.allclose(doc["K"], est.K) and doc["dist"] == list(est.dist)
    assert doc["image_size"] == [256, 256] and doc["rms_px"] == report["rms_px"]
    assert doc["n_views_used"] == report["n_views_used"]
    assert [p.name for p in out.parent.iterdir()] == ["intrinsics.json"]


def test_calibration_recovers_endoscope_320(tmp_path):
    check_recovers(Camera.endoscope(320), tmp_path, seed=3)


def test_given_mask_radius_is_kept(tmp_path):
    write_calibration_set(tmp_path, Camera.endoscope(256), BOARD_DEFAULT, n_images=8, seed=5)
    est, _ = calibrate_charuco(tmp_path, BOARD_DEFAULT, min_views=6, mask_radius=100.0)
    assert est.mask_radius == 100.0


# ---------------------------------------------------------------------- errors
def test_missing_folder(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist") as exc:
        calibrate_charuco(tmp_path / "nope", BOARD_DEFAULT)
    assert str(tmp_path / "nope") in str(exc.value)


def test_empty_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("not an image")
    with pytest.raises(CalibrationError, match="no images") as exc:
        calibrate_charuco(tmp_path, BOARD_DEFAULT)
    assert str(tmp_path) in str(exc.value)


def test_images_without_board(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(10):
        cv2.imwrite(str(tmp_path / f"noise_{i}.png"), rng.integers(0, 256, (256, 256, 3), np.uint8))
    with pytest.raises(CalibrationError, match="board") as exc:
        calibrate_charuco(tmp_path, BOARD_DEFAULT)
    assert str(tmp_path) in str(exc.value) and "only 0 of 10" in str(exc.value)


def test_too_few_views(tmp_path):
    write_calibration_set(tmp_path, Camera.endoscope(256), BOARD_DEFAULT, n_images=5, seed=2)
    with pytest.raises(CalibrationError, match=r"only 5 of 5 images .* need 8") as exc:
        calibrate_charuco(tmp_path, BOARD_DEFAULT, min_views=8)
    assert str(tmp_path) in str(exc.value)


@pytest.mark.parametrize("wrong", [{"dictionary": "DICT_5X5_50"},
                                   {"squares_x": 6, "squares_y": 6},
                                   {"squares_x": 4, "squares_y": 4}])
def test_board_description_differs_from_board(tmp_path, wrong):
    write_calibration_set(tmp_path, Camera.endoscope(256), BOARD_DEFAULT, n_images=5, seed=4)
    with pytest.raises(CalibrationError, match="only 0 of 5 images") as exc:
        calibrate_charuco(tmp_path, {**BOARD_DEFAULT, **wrong}, min_views=3)
    assert "board description" in str(exc.value)
    assert "squares_x/squares_y/dictionary" in str(exc.value)


def test_corrupt_image_is_named(tmp_path):
    write_calibration_set(tmp_path, Camera.endoscope(256), BOARD_DEFAULT, n_images=3, seed=0)
    good = (tmp_path / "img_001.png").read_bytes()
    (tmp_path / "img_001.png").write_bytes(good[:40])  # truncated: header only
    with pytest.raises(CalibrationError, match="img_001.png") as exc:
        calibrate_charuco(tmp_path, BOARD_DEFAULT)
    assert "cannot be read" in str(exc.value)


def test_rms_limit(tmp_path):
    write_calibration_set(tmp_path, Camera.endoscope(256), BOARD_DEFAULT, n_images=8, seed=6)
    with pytest.raises(CalibrationError, match="RMS reprojection error"):
        calibrate_charuco(tmp_path, BOARD_DEFAULT, min_views=6, max_rms_px=0.01)
