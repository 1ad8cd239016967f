"""Camera model: distortion round trip, projection of rays, poses, COLMAP conversion."""

import numpy as np
import pytest

from calyxcheck.camera import Camera, camera_center, look_at, pose_to_qt, qt_to_pose


@pytest.mark.parametrize("width", [256, 320])
def test_rays_project_back_to_their_pixels_inside_the_field_stop(width):
    cam = Camera.endoscope(width)
    mask = cam.field_mask()
    v, u = np.nonzero(mask)
    uv = np.stack([u, v], axis=1).astype(float)
    rays = cam.rays_from_pixels(uv)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    back = cam.project(rays * 7.3)  # any depth
    assert np.abs(back - uv).max() < 1e-6


def test_barrel_distortion_widens_the_field_of_view():
    cam = Camera.endoscope(256, fov_deg=90.0)
    edge = cam.rays_from_pixels(np.array([[cam.cx + cam.mask_radius, cam.cy]]))[0]
    half_angle = np.degrees(np.arctan2(edge[0], edge[2]))
    assert 45.0 < half_angle < 60.0


def test_points_behind_the_camera_do_not_project():
    cam = Camera.endoscope(128)
    uv = cam.project(np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 2.0]]))
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


def test_look_at_pose_and_quaternion_round_trip():
    rng = np.random.default_rng(0)
    eye, fwd = rng.normal(size=3) * 10, rng.normal(size=3)
    R, t = look_at(eye, fwd, np.array([0.0, 0.0, 1.0]))
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(camera_center(R, t), eye)
    assert np.allclose(R[2], fwd / np.linalg.norm(fwd))  # camera z looks forward
    assert R[1] @ np.array([0.0, 0.0, 1.0]) < 0          # image "up" (-y) points to +z
    qt = pose_to_qt(R[None], t[None])
    assert qt[0, 0] >= 0
    R2, t2 = qt_to_pose(qt)
    assert np.allclose(R2[0], R) and np.allclose(t2[0], t)


def test_save_load_scaled_and_colmap_params(tmp_path):
    cam = Camera.endoscope(256)
    cam.save(tmp_path / "c.json")
    assert Camera.load(tmp_path / "c.json") == cam
    big = cam.scaled(512)
    assert np.isclose(big.fx, 2 * cam.fx) and np.isclose(big.cx, 255.5)
    params = cam.to_colmap_params()
    assert params[2] == cam.cx + 0.5 and params[4] == cam.dist[0]


def test_on_image_rounds_to_pixels_of_the_image_and_the_mask():
    cam = Camera.endoscope(8, 6)
    uv = np.array([[0.0, 0.0], [7.4, 5.4], [7.6, 2.0], [-0.6, 1.0], [np.nan, 1.0], [3.0, 2.0]])
    np.testing.assert_array_equal(cam.on_image(uv), [True, True, False, False, False, True])
    mask = np.ones((6, 8), bool)
    mask[2, 3] = False
    np.testing.assert_array_equal(cam.on_image(uv, mask), [True, True, False, False, False, False])
