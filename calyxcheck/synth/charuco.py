"""Synthetic ChArUco calibration images seen through the endoscope lens model.

Every pixel is ray traced through :meth:`Camera.rays_from_pixels`, so the images carry exactly
the distortion, principal point and field stop that the synthetic endoscope videos use, and a
calibration from them can be checked against the true :class:`Camera`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calyxcheck.calibration import make_board
from calyxcheck.camera import Camera

# 5 x 5 squares of 4 mm (20 mm board), as in config.yaml and the config schema's defaults: at
# the 11-17 mm that make it span half to three quarters of a 90 degree scope's field, a marker
# cell is about 3 px at 256 px image width, enough to decode. Smaller markers (a 7 x 7 board of
# 3 mm squares at this distance) start to fail; a 6 x 6 board of 3.5 mm squares is detected as
# reliably and gives about 40 % more corners per view.
BOARD_DEFAULT = {"squares_x": 5, "squares_y": 5, "square_mm": 4.0, "marker_mm": 3.0,
                 "dictionary": "DICT_4X4_50"}

# Board texture resolution; a 0.5 mm marker cell gets 12 texels, far above the pixel footprint.
TEXELS_PER_MM = 24.0
# Printed boards have a white paper margin; without it the black outer squares merge with the
# background and the outer markers lose their quiet zone.
PAPER_MARGIN_SQUARES = 0.5
PAPER_WHITE, PAPER_BLACK, BACKGROUND_GREY = 0.85, 0.06, 0.30  # linear reflectance
LIGHT_BGR = np.array([0.90, 0.97, 1.0])  # slightly warm LED light
SUPERSAMPLE = 2  # samples per pixel along each axis
BLUR_SIGMA_PX = 0.5
READ_NOISE, SHOT_NOISE = 0.004, 0.006  # std in linear full-scale units (shot: at full scale)
# Board width as a fraction of the field diameter (in the undistorted image plane); sets the
# distance for any board and lens.
BOARD_FIELD_FRACTION = (0.5, 0.75)
MAX_TILT_DEG = 40.0
MAX_OBLIQUITY_DEG = 60.0  # rejects poses that see the board almost edge-on
CENTRE_SPREAD = 0.55  # board centres within this fraction of the field-stop radius


def board_texture(board_desc: dict) -> tuple[np.ndarray, float, float]:
    """High-resolution image of the printed board and its paper margin.

    Returns
    -------
    texture : (Ht, Wt) float32
        Linear reflectance, ``PAPER_BLACK`` .. ``PAPER_WHITE``.
    texels_per_mm : float
    margin_mm : float
        Paper margin; board point (X, Y) mm lies at texel ``((X + margin_mm) * texels_per_mm
        - 0.5, (Y + margin_mm) * texels_per_mm - 0.5)`` (texel centres at integers).
    """
    board = make_board(board_desc)
    nx, ny = board.getChessboardSize()
    square = board.getSquareLength()
    # Whole texels per square keep the squares' edges on texel boundaries.
    tex_per_square = int(round(square * TEXELS_PER_MM))
    texels_per_mm = tex_per_square / square
    margin_tex = int(round(PAPER_MARGIN_SQUARES * tex_per_square))
    img = board.generateImage((nx * tex_per_square, ny * tex_per_square), marginSize=0,
                              borderBits=1)
    img = cv2.copyMakeBorder(img, margin_tex, margin_tex, margin_tex, margin_tex,
                             cv2.BORDER_CONSTANT, value=255)
    texture = PAPER_BLACK + (PAPER_WHITE - PAPER_BLACK) * (img.astype(np.float32) / 255.0)
    return texture, texels_per_mm, margin_tex / texels_per_mm


def sample_board_pose(camera: Camera, board_centre_mm: np.ndarray,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random cam_from_board pose of a hand-held calibration view.

    The board centre is put on the ray of a random pixel within ``CENTRE_SPREAD`` of the
    field-stop radius, so that across views board corners reach the edge of the field
    (constraining distortion) and the board sits off-centre on all sides (constraining the
    principal point). Its distance makes it span ``BOARD_FIELD_FRACTION`` of the field. The
    board is rolled freely and tilted up to ``MAX_TILT_DEG``.

    Parameters
    ----------
    camera : Camera
    board_centre_mm : (3,) float
        Centre of the board in board coordinates, mm; the board spans twice that.
    rng : np.random.Generator

    Returns
    -------
    R : (3, 3) float
    t : (3,) float, mm
    """
    r_field = camera.mask_radius if camera.mask_radius > 0 else 0.5 * min(camera.width, camera.height)
    edge = camera.rays_from_pixels(np.array([[camera.cx + r_field, camera.cy]]))[0]
    field_width_per_mm = 2.0 * np.hypot(edge[0], edge[1]) / edge[2]  # at 1 mm distance
    while True:
        rho = CENTRE_SPREAD * r_field * np.sqrt(rng.uniform())
        phi = rng.uniform(0.0, 2.0 * np.pi)
        uv = np.array([[camera.cx + rho * np.cos(phi), camera.cy + rho * np.sin(phi)]])
        ray = camera.rays_from_pixels(uv)[0]
        tilt_axis = rng.uniform(0.0, 2.0 * np.pi)
        tilt = np.radians(MAX_TILT_DEG) * np.sqrt(rng.uniform())
        R = (Rotation.from_rotvec(tilt * np.array([np.cos(tilt_axis), np.sin(tilt_axis), 0.0]))
             * Rotation.from_rotvec([0.0, 0.0, rng.uniform(-np.pi, np.pi)])).as_matrix()
        # Board z points into the board, so a visible board has its z axis along the ray.
        if ray @ R[:, 2] >= np.cos(np.radians(MAX_OBLIQUITY_DEG)):
            break
    fraction = rng.uniform(*BOARD_FIELD_FRACTION)
    distance = 2.0 * max(board_centre_mm[:2]) / (fraction * field_width_per_mm)
    t = distance * ray - R @ board_centre_mm
    return R, t


def render_view(camera: Camera, rays: np.ndarray, texture: tuple[np.ndarray, float, float],
                board_centre_mm: np.ndarray, R: np.ndarray, t: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
    """Ray trace one view of the board.

    Parameters
    ----------
    camera : Camera
    rays : (H * s, W * s, 3) float
        Unit camera rays of the supersamples, ``s = SUPERSAMPLE``.
    texture : (texture, texels_per_mm, margin_mm)
        From :func:`board_texture`.
    board_centre_mm : (3,) float
        Centre of the board in board coordinates, mm.
    R, t : (3, 3), (3,) mm
        cam_from_board pose.
    rng : np.random.Generator
        Sensor noise.

    Returns
    -------
    (H, W, 3) uint8
        BGR image, gamma encoded, black outside the field stop.
    """
    tex, texels_per_mm, margin_mm = texture
    s = SUPERSAMPLE
    # Trace in board coordinates: the camera centre and ray directions rotated into the board.
    centre = -R.T @ t
    dirs = rays @ R  # R.T @ d for every ray
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = -centre[2] / dirs[..., 2]
    hit = np.isfinite(depth) & (depth > 0)
    depth = np.where(hit, depth, 0.0)
    map_x = (centre[0] + depth * dirs[..., 0] + margin_mm) * texels_per_mm - 0.5
    map_y = (centre[1] + depth * dirs[..., 1] + margin_mm) * texels_per_mm - 0.5
    map_x = np.where(hit, map_x, -1e6).astype(np.float32)
    map_y = np.where(hit, map_y, -1e6).astype(np.float32)
    reflect = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=-1.0)
    on_paper = reflect >= 0.0

    # Light from the scope tip: inverse-square falloff and Lambertian incidence, with the
    # exposure set so the board centre is at full scale as auto exposure would; the cap keeps
    # close parts of the board from saturating.
    d_ref = np.linalg.norm(R @ board_centre_mm + t)
    irradiance = np.minimum((d_ref / np.maximum(depth, 1e-6)) ** 2, 1.5) * np.abs(dirs[..., 2])
    # The background is far away and out of focus: flat dull grey.
    radiance = np.where(on_paper, reflect * irradiance, BACKGROUND_GREY)
    radiance = radiance.reshape(camera.height, s, camera.width, s).mean(axis=(1, 3))

    mask = camera.field_mask()
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    r_field = camera.mask_radius if camera.mask_radius > 0 else 0.5 * max(camera.width, camera.height)
    r2 = ((u - camera.cx) ** 2 + (v - camera.cy) ** 2) / r_field**2
    vignette = 1.0 - 0.35 * np.minimum(r2, 1.0)
    # The field stop is in the optics, so its edge is blurred along with the scene. np.where
    # also drops rays beyond the stop, where undistortion need not converge.
    linear = cv2.GaussianBlur(np.where(mask, radiance * vignette, 0.0), (0, 0), BLUR_SIGMA_PX)
    linear = linear[..., None] * LIGHT_BGR
    noise_std = np.sqrt(READ_NOISE**2 + SHOT_NOISE**2 * np.clip(linear, 0.0, None))
    linear = linear + noise_std * rng.standard_normal(linear.shape)
    encoded = 255.0 * np.clip(linear, 0.0, 1.0) ** (1.0 / 2.2)
    # Video processors blank everything outside the image circle.
    encoded[~mask] = 0.0
    return np.rint(encoded).astype(np.uint8)


def render_charuco_images(camera: Camera, board_desc: dict, n_images: int,
                          rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Render calibration views of a ChArUco board through ``camera``.

    Parameters
    ----------
    camera : Camera
        Lens model, including the field stop.
    board_desc : dict
        Board description, see :func:`calyxcheck.calibration.make_board`.
    n_images : int
    rng : np.random.Generator
        Source of poses and sensor noise; equal generators give identical images.

    Returns
    -------
    list of (image, R, t)
        ``image`` (H, W, 3) uint8 BGR; ``R`` (3, 3) and ``t`` (3,) mm, the cam_from_board pose
        in the board frame of :func:`make_board`.
    """
    board = make_board(board_desc)
    nx, ny = board.getChessboardSize()
    square = board.getSquareLength()
    texture = board_texture(board_desc)
    s = SUPERSAMPLE
    # Supersample centres inside pixel (u, v), whose centre is (u, v) by the OpenCV convention.
    offsets = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(camera.width)[:, None] + offsets[None, :]).ravel()
    vs = (np.arange(camera.height)[:, None] + offsets[None, :]).ravel()
    uu, vv = np.meshgrid(us, vs)
    rays = camera.rays_from_pixels(np.stack([uu.ravel(), vv.ravel()], axis=1)).reshape(
        camera.height * s, camera.width * s, 3)
    centre = np.array([nx * square / 2.0, ny * square / 2.0, 0.0])
    views = []
    for _ in range(n_images):
        R, t = sample_board_pose(camera, centre, rng)
        views.append((render_view(camera, rays, texture, centre, R, t, rng), R, t))
    return views


def write_calibration_set(out_dir: str | Path, camera: Camera, board_desc: dict,
                          n_images: int = 20, seed: int = 0) -> list[Path]:
    """Render ``n_images`` views and write them as ``out_dir/img_000.png`` ...; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, (img, _, _) in enumerate(render_charuco_images(camera, board_desc, n_images,
                                                          np.random.default_rng(seed))):
        path = out_dir / f"img_{i:03d}.png"
        if not cv2.imwrite(str(path), img):
            raise OSError(f"could not write {path}")
        paths.append(path)
    return paths
