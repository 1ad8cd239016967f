"""Stage "calibration": endoscope intrinsics from ChArUco board images.

The result is a :class:`~calyxcheck.camera.Camera` whose distortion uses OpenCV's 5-parameter
model with ``k3`` held at 0, so the same numbers are COLMAP's ``OPENCV`` camera model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calyxcheck.camera import Camera
from calyxcheck.io import atomic_write_json

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
BOARD_KEYS = ("squares_x", "squares_y", "square_mm", "marker_mm", "dictionary")
# Fewer corners than this leave a view's pose nearly unconstrained and only add noise.
MIN_CORNERS_PER_VIEW = 6
# The fit is repeated without corners whose residual exceeds OUTLIER_SIGMAS times the corner
# noise and MIN_OUTLIER_PX; a few rounds converge.
OUTLIER_SIGMAS = 5.0
MIN_OUTLIER_PX = 0.25
OUTLIER_ROUNDS = 5
# A view showing this many markers that are not on the described board sees another board
# (e.g. one with more squares); one stray decode is tolerated.
MAX_FOREIGN_MARKERS = 1


class CalibrationError(ValueError):
    """Calibration images are missing, unreadable, or do not give a trustworthy calibration."""


def make_board(desc: dict) -> cv2.aruco.CharucoBoard:
    """ChArUco board from a board description.

    Parameters
    ----------
    desc : dict
        ``squares_x``, ``squares_y`` (int, squares along x and y), ``square_mm`` and
        ``marker_mm`` (float, side lengths in mm) and ``dictionary`` (an OpenCV predefined ArUco
        dictionary name such as ``"DICT_4X4_50"``).

    Returns
    -------
    cv2.aruco.CharucoBoard
        Board with object points in mm; origin at the board's top-left outer corner, x along the
        squares_x direction, y down, z into the board.

    Raises
    ------
    ValueError
        If a key is missing or a value is impossible (unknown dictionary, marker not smaller than
        its square, more markers than the dictionary holds).
    """
    missing = [k for k in BOARD_KEYS if k not in desc]
    if missing:
        raise ValueError(f"board description lacks {', '.join(missing)}; "
                         f"it needs {', '.join(BOARD_KEYS)}")
    nx, ny = int(desc["squares_x"]), int(desc["squares_y"])
    square, marker = float(desc["square_mm"]), float(desc["marker_mm"])
    name = str(desc["dictionary"])
    if nx < 2 or ny < 2:
        raise ValueError(f"board description: squares_x and squares_y must be >= 2, "
                         f"got {nx} x {ny}")
    if not 0.0 < marker < square:
        raise ValueError(f"board description: need 0 < marker_mm < square_mm, "
                         f"got {marker} and {square}")
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ValueError(f"board description: unknown ArUco dictionary {name!r} "
                         "(e.g. 'DICT_4X4_50')")
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    n_markers = (nx * ny) // 2
    if n_markers > dictionary.bytesList.shape[0]:
        raise ValueError(f"board description: a {nx} x {ny} board needs {n_markers} markers but "
                         f"{name} has only {dictionary.bytesList.shape[0]}")
    return cv2.aruco.CharucoBoard((nx, ny), square, marker, dictionary)


def list_images(image_dir: Path) -> list[Path]:
    """Image files (png/jpg/jpeg/bmp/tif/tiff, any case) directly in ``image_dir``, sorted by name."""
    return sorted((p for p in Path(image_dir).iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES), key=lambda p: p.name)


def bright_field(max_gray: np.ndarray) -> np.ndarray:
    """(H, W) bool, True where the scene is seen, False behind the endoscope's field stop.

    Parameters
    ----------
    max_gray : (H, W) array
        Per-pixel maximum of the grey images; the maximum fills in where one view is dark.
    """
    img = max_gray.astype(np.float64)
    # Outside a field stop is near black; 20 % of the bright level separates it from vignetted
    # or poorly lit content inside.
    return img > max(0.2 * np.percentile(img, 99), 8.0)


def estimate_mask_radius(field: np.ndarray, cx: float, cy: float) -> float:
    """Radius of the circular field of view around (cx, cy).

    Parameters
    ----------
    field : (H, W) bool
        :func:`bright_field` of the images.
    cx, cy : float
        Centre of the field stop in px (the principal point, by the :class:`Camera` convention).

    Returns
    -------
    float
        Radius in px where the bright fraction of 1 px wide rings around the centre falls
        through one half, which stays right when the circle is clipped by the image border;
        0.0 (no field stop) if the bright field reaches the farthest image corner.
    """
    h, w = field.shape
    v, u = np.mgrid[0:h, 0:w]
    ring = np.rint(np.hypot(u - cx, v - cy)).astype(np.int64).ravel()
    n_all = np.bincount(ring)
    n_bright = np.bincount(ring, weights=field.ravel(), minlength=len(n_all))
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = n_bright / n_all
    dark = np.flatnonzero((frac < 0.5) & (n_all > 0))
    dark = dark[dark > 0]
    if len(dark) == 0:
        return 0.0
    k = int(dark[0])
    # Linear interpolation of the 0.5 crossing between ring k - 1 (bright) and ring k (dark).
    f0, f1 = frac[k - 1], frac[k]
    return float(k - 1 + (f0 - 0.5) / max(f0 - f1, 1e-9))


@dataclass
class _Detection:
    corners: np.ndarray  # (n, 2) float32 px
    ids: np.ndarray  # (n,) int, ChArUco corner ids
    foreign_ids: list[int]  # decoded markers of the dictionary that are not on the board


def _detect(paths: list[Path], board: cv2.aruco.CharucoBoard,
            image_dir: Path) -> tuple[list[_Detection], tuple[int, int], np.ndarray]:
    """ChArUco corners of every image.

    Returns
    -------
    detections : list of _Detection, one per image
    image_size : (width, height) px
    max_gray : (H, W) uint8, per-pixel maximum over the images
    """
    params = cv2.aruco.CharucoParameters()
    # One detected neighbour marker suffices to place a corner. Near the field stop the barrel
    # distortion squeezes the outer marker of a corner below decodable size; requiring both
    # (OpenCV's default) leaves the outer part of the field, where distortion is largest,
    # without corners. The extra corners that this lets through wrongly are near the field stop
    # or far off and are removed by the field test and the residual test.
    params.minMarkers = 1
    detector = cv2.aruco.CharucoDetector(board, params)
    board_ids = set(board.getIds().ravel().tolist())
    detections = []
    image_size: tuple[int, int] | None = None
    max_gray: np.ndarray | None = None
    for path in paths:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise CalibrationError(f"calibration image {path} in {image_dir} cannot be read "
                                   "(corrupt or not an image)")
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        size = (gray.shape[1], gray.shape[0])
        if image_size is None:
            image_size, max_gray = size, gray.copy()
        elif size != image_size:
            raise CalibrationError(
                f"calibration image {path} in {image_dir} is {size[0]}x{size[1]} px, the first "
                f"image is {image_size[0]}x{image_size[1]} px")
        else:
            np.maximum(max_gray, gray, out=max_gray)
        corners, ids, _, marker_ids = detector.detectBoard(gray)
        markers = set() if marker_ids is None else set(marker_ids.ravel().tolist())
        if ids is None:
            corners, ids = np.empty((0, 2)), np.empty(0)
        det = _Detection(corners=corners.reshape(-1, 2).astype(np.float32),
                         ids=ids.ravel().astype(np.int64), foreign_ids=sorted(markers - board_ids))
        detections.append(det)
        logger.debug("%s: %d ChArUco corners, foreign markers %s", path.name, len(det.ids),
                     det.foreign_ids)
    return detections, image_size, max_gray


def _calibrate_robust(obj_points: list[np.ndarray], img_points: list[np.ndarray],
                      image_size: tuple[int, int]):
    """``cv2.calibrateCamera`` (k3 = 0), refitted without corners that reproject far off.

    Parameters
    ----------
    obj_points : list of (n_i, 3) float32, mm
    img_points : list of (n_i, 2) float32, px
    image_size : (width, height) px

    Returns
    -------
    rms : float
        RMS reprojection error of the kept corners, px.
    K : (3, 3) float
    dist : (5,) float
    keep : list of (n_i,) bool
        Corners kept; a view keeps none if fewer than ``MIN_CORNERS_PER_VIEW`` survive.
    view_rms : list of float
        Per-view RMS over kept corners, px (NaN for dropped views).
    """
    w, h = image_size
    # A centred principal point and a 90 degree field of view start the optimisation inside the
    # basin of an endoscope; OpenCV's homography-based start is poor when the board is only
    # partly visible in many views.
    K0 = np.array([[0.5 * w, 0.0, (w - 1) / 2.0], [0.0, 0.5 * w, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)

    def fit(keep):
        views = [i for i, k in enumerate(keep) if k.sum() >= MIN_CORNERS_PER_VIEW]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [obj_points[i][keep[i]] for i in views], [img_points[i][keep[i]] for i in views],
            image_size, K0.copy(), np.zeros(5), flags=flags, criteria=criteria)
        residual = {}
        for i, rvec, tvec in zip(views, rvecs, tvecs):
            proj, _ = cv2.projectPoints(obj_points[i], rvec, tvec, K, dist)
            residual[i] = np.linalg.norm(proj.reshape(-1, 2) - img_points[i], axis=1)
        return rms, K, dist, views, residual

    keep = [np.ones(len(p), bool) for p in img_points]
    for _ in range(OUTLIER_ROUNDS):
        rms, K, dist, views, residual = fit(keep)
        kept = np.concatenate([residual[i][keep[i]] for i in views])
        # Residual norms of good corners are Rayleigh distributed: sigma = median / 1.1774.
        limit = max(OUTLIER_SIGMAS * np.median(kept) / 1.1774, MIN_OUTLIER_PX)
        new_keep = [k & (residual[i] <= limit) if i in residual else np.zeros_like(k)
                    for i, k in enumerate(keep)]
        if (all((a == b).all() for a, b in zip(keep, new_keep))
                or not any(k.sum() >= MIN_CORNERS_PER_VIEW for k in new_keep)):
            break
        keep = new_keep
    else:
        rms, K, dist, views, residual = fit(keep)
    keep = [k if i in residual else np.zeros_like(k) for i, k in enumerate(keep)]
    view_rms = [float(np.sqrt(np.mean(residual[i][k] ** 2))) if k.any() else float("nan")
                for i, k in enumerate(keep)]
    return float(rms), K, np.ravel(dist), keep, view_rms


def calibrate_charuco(image_dir: str | Path, board_desc: dict, min_views: int = 8,
                      max_rms_px: float = 1.0,
                      mask_radius: float | None = None) -> tuple[Camera, dict]:
    """Calibrate the endoscope from ChArUco images.

    Corners whose refinement window reaches the field stop are dropped (the black edge pulls
    them off), corners that reproject more than 5 sigma off are dropped and the calibration
    refitted, and views that show markers which are not on the described board are not used.

    Parameters
    ----------
    image_dir : Path
        Folder of calibration images, all the same size; read in name order.
    board_desc : dict
        Board description, see :func:`make_board`.
    min_views : int
        Fewest views with >= 6 usable ChArUco corners that give a calibration.
    max_rms_px : float
        Largest accepted RMS reprojection error in px.
    mask_radius : float or None
        Field-stop radius in px; None estimates it from the images.

    Returns
    -------
    camera : Camera
        Intrinsics, ``dist = (k1, k2, p1, p2, 0)``.
    report : dict
        ``rms_px`` (float), ``n_views_used`` (int), ``n_images`` (int), ``image_size``
        ([width, height] px), ``views`` (one per image: ``{"file", "n_corners",
        "n_corners_used", "used", "foreign_markers"}``, plus ``"rms_px"`` for used views;
        ``n_corners`` counts the detected corners, ``n_corners_used`` those in the final fit,
        ``foreign_markers`` the ids of decoded markers that are not on the board).

    Raises
    ------
    CalibrationError
        Folder missing or without images, an image unreadable or of another size, fewer than
        ``min_views`` usable views, or RMS above ``max_rms_px``.
    """
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise CalibrationError(f"calibration image folder {image_dir} does not exist")
    paths = list_images(image_dir)
    if not paths:
        raise CalibrationError(f"calibration image folder {image_dir} contains no images "
                               f"({'/'.join(s[1:] for s in IMAGE_SUFFIXES)})")
    try:
        board = make_board(board_desc)
    except ValueError as exc:
        raise CalibrationError(f"calibrating from {image_dir}: {exc}") from None
    logger.info("calibrating from %d images in %s", len(paths), image_dir)
    detections, image_size, max_gray = _detect(paths, board, image_dir)
    w, h = image_size

    field = bright_field(max_gray)
    # cornerSubPix windows grow with the squares' size in px, hence with the resolution.
    r = max(3, round(min(w, h) / 64))
    safe = cv2.erode(field.astype(np.uint8),
                     cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) > 0
    board_corners = board.getChessboardCorners().astype(np.float32)
    candidates = []  # (image index, object points (n, 3) mm, image points (n, 2) px)
    n_foreign = 0
    for i, det in enumerate(detections):
        if len(det.foreign_ids) > MAX_FOREIGN_MARKERS:
            n_foreign += 1
            continue
        px = np.clip(np.rint(det.corners).astype(np.int64), 0, [w - 1, h - 1])
        inside = safe[px[:, 1], px[:, 0]]
        if inside.sum() >= MIN_CORNERS_PER_VIEW:
            candidates.append((i, board_corners[det.ids[inside]], det.corners[inside]))

    def too_few(n_found: int, why: str) -> CalibrationError:
        foreign = (f"; {n_foreign} images show markers that are not on the described board"
                   if n_foreign else "")
        return CalibrationError(
            f"only {n_found} of {len(paths)} images in {image_dir} show the ChArUco board{why} "
            f"(>= {MIN_CORNERS_PER_VIEW} corners), need {min_views}{foreign}: the board may be "
            "out of view, or differ from the board description in the config (check squares_x/"
            f"squares_y/dictionary, now {board_desc.get('squares_x')}x"
            f"{board_desc.get('squares_y')} {board_desc.get('dictionary')})")

    logger.info("%d of %d images show >= %d board corners", len(candidates), len(paths),
                MIN_CORNERS_PER_VIEW)
    if len(candidates) < max(min_views, 1):
        raise too_few(len(candidates), "")
    rms, K, dist, keep, view_rms = _calibrate_robust([c[1] for c in candidates],
                                                     [c[2] for c in candidates], image_size)
    n_used = sum(bool(k.any()) for k in keep)
    n_kept = sum(int(k.sum()) for k in keep)
    n_cand = sum(len(k) for k in keep)
    logger.info("calibration RMS %.3f px from %d views, %d of %d corners kept: fx %.2f fy %.2f "
                "cx %.2f cy %.2f dist %s", rms, n_used, n_kept, n_cand, K[0, 0], K[1, 1],
                K[0, 2], K[1, 2], np.round(dist[:4], 5).tolist())
    if n_used < min_views:
        raise too_few(n_used, " consistently")

    views = [{"file": p.name, "n_corners": len(d.ids), "n_corners_used": 0, "used": False,
              "foreign_markers": d.foreign_ids} for p, d in zip(paths, detections)]
    for (i, _, _), k, e in zip(candidates, keep, view_rms):
        if k.any():
            views[i].update(n_corners_used=int(k.sum()), used=True, rms_px=e)
    if rms > max_rms_px:
        worst = max((v for v in views if v["used"]), key=lambda v: v["rms_px"])
        raise CalibrationError(
            f"calibration from {image_dir} has RMS reprojection error {rms:.3f} px > "
            f"{max_rms_px} px (worst view {worst['file']}: {worst['rms_px']:.3f} px); check for "
            "motion blur, a bent board, or a wrong square_mm/marker_mm in the board description")

    if mask_radius is None:
        mask_radius = estimate_mask_radius(field, float(K[0, 2]), float(K[1, 2]))
        logger.info("estimated field-stop radius %.1f px", mask_radius)
    camera = Camera(width=w, height=h, fx=float(K[0, 0]), fy=float(K[1, 1]),
                    cx=float(K[0, 2]), cy=float(K[1, 2]),
                    dist=(float(dist[0]), float(dist[1]), float(dist[2]), float(dist[3]), 0.0),
                    mask_radius=float(mask_radius))
    report = {"rms_px": rms, "n_views_used": n_used, "n_images": len(paths), "views": views,
              "image_size": [w, h]}
    return camera, report


def write_intrinsics(path: str | Path, camera: Camera, report: dict) -> None:
    """Write the calibration as JSON, atomically.

    The file holds ``camera`` (:meth:`Camera.to_dict`, model ``"OPENCV"``), ``K`` (3x3 list, px),
    ``dist`` (``[k1, k2, p1, p2, k3]``), ``image_size`` ([width, height] px), ``rms_px``,
    ``n_views_used``, ``n_images`` and ``views``. A temporary file in the same folder is renamed
    over ``path`` so readers never see a half-written file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"camera": camera.to_dict(), "K": camera.K.tolist(), "dist": list(camera.dist),
           "image_size": [camera.width, camera.height], "rms_px": report["rms_px"],
           "n_views_used": report["n_views_used"], "n_images": report.get("n_images"),
           "views": report.get("views", [])}
    atomic_write_json(path, doc)
    logger.info("wrote intrinsics to %s", path)


def calibrate_main(image_dir: str | Path, out_path: str | Path, conf: dict) -> Camera:
    """Calibrate one scope from ``conf`` (keys ``board``, ``min_views``, ``max_rms_px``) and
    write ``out_path``; what the workflow's ``calibrate`` rule runs."""
    camera, report = calibrate_charuco(Path(image_dir), conf["board"],
                                       min_views=int(conf["min_views"]),
                                       max_rms_px=float(conf["max_rms_px"]))
    write_intrinsics(out_path, camera, report)
    logger.info("%s: fx %.2f fy %.2f cx %.2f cy %.2f, RMS %.3f px from %d views -> %s", image_dir,
                camera.fx, camera.fy, camera.cx, camera.cy, report["rms_px"], report["n_views_used"],
                out_path)
    return camera
