"""Pinhole camera with OpenCV radial-tangential distortion, and camera-from-world poses.

Conventions used across calyxcheck:

* Camera frame is OpenCV's: x right, y down, z forward (viewing direction).
* Pixel coordinates are OpenCV's: the centre of pixel (0, 0) is at (0.0, 0.0).
  COLMAP puts it at (0.5, 0.5); :meth:`Camera.to_colmap_params` adds that offset.
* A pose is ``cam_from_world``: ``x_cam = R @ x_world + t``, in millimetres.
* Distortion is OpenCV's 5-parameter model ``(k1, k2, p1, p2, k3)``; ``k3`` is kept 0 so that the
  same numbers are COLMAP's ``OPENCV`` camera model ``fx, fy, cx, cy, k1, k2, p1, p2``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one endoscope at one resolution.

    Attributes
    ----------
    width, height : int
        Image size in pixels.
    fx, fy, cx, cy : float
        Focal lengths and principal point in pixels (OpenCV pixel-centre convention).
    dist : tuple of 5 float
        OpenCV distortion ``(k1, k2, p1, p2, k3)``.
    mask_radius : float
        Radius in pixels of the endoscope's circular field stop, centred on (cx, cy).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    mask_radius: float = field(default=0.0)

    # ------------------------------------------------------------------ construction / io
    @classmethod
    def endoscope(cls, width: int, height: int | None = None, fov_deg: float = 90.0,
                  k1: float = -0.18, k2: float = 0.02) -> "Camera":
        """A typical ureteroscope: square sensor, barrel distortion, circular field stop.

        ``fov_deg`` is the undistorted horizontal field of view; the barrel distortion widens the
        field actually seen inside the mask a little beyond it.
        """
        height = width if height is None else height
        f = 0.5 * width / np.tan(np.radians(fov_deg) / 2.0)
        return cls(width=width, height=height, fx=f, fy=f,
                   cx=(width - 1) / 2.0, cy=(height - 1) / 2.0,
                   dist=(k1, k2, 0.0, 0.0, 0.0), mask_radius=0.47 * min(width, height))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["dist"] = list(self.dist)
        d["model"] = "OPENCV"
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        keys = ("width", "height", "fx", "fy", "cx", "cy", "mask_radius")
        kw = {k: d[k] for k in keys if k in d}
        kw["dist"] = tuple(float(x) for x in (list(d.get("dist", [])) + [0.0] * 5)[:5])
        return cls(**kw)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> "Camera":
        """A camera JSON, or an ``intrinsics.json`` of the calibration stage (key ``camera``)."""
        d = json.loads(Path(path).read_text())
        return cls.from_dict(d.get("camera", d))

    def to_colmap_params(self) -> list[float]:
        """COLMAP ``OPENCV`` params ``[fx, fy, cx, cy, k1, k2, p1, p2]`` (pixel centre at 0.5)."""
        k1, k2, p1, p2, _ = self.dist
        return [self.fx, self.fy, self.cx + 0.5, self.cy + 0.5, k1, k2, p1, p2]

    def scaled(self, width: int, height: int | None = None) -> "Camera":
        """The same lens at another resolution (distortion is in normalized units, unchanged)."""
        height = width if height is None else height
        sx, sy = width / self.width, height / self.height
        return Camera(width, height, self.fx * sx, self.fy * sy,
                      (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                      self.dist, self.mask_radius * min(sx, sy))

    def cropped(self, crop_x0: float, crop_y0: float, scale: float, width: int,
                height: int) -> "Camera":
        """The same lens seen through a crop and a resize: ``x_work = (x_src - crop_x0) * scale``
        (likewise y) in COLMAP's continuous pixel coordinates (pixel ``i`` spans ``[i, i + 1)``),
        which is how :func:`calyxcheck.frames.extract_frames` writes working frames.
        ``width, height``: the working image size in px."""
        s = float(scale)
        return Camera(int(width), int(height), self.fx * s, self.fy * s,
                      (self.cx + 0.5 - crop_x0) * s - 0.5, (self.cy + 0.5 - crop_y0) * s - 0.5,
                      self.dist, self.mask_radius * s)

    # ------------------------------------------------------------------ distortion
    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """(n, 2) undistorted normalized coords -> (n, 2) distorted normalized coords."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort_normalized(self, xyd: np.ndarray, iterations: int = 30) -> np.ndarray:
        """(n, 2) distorted normalized coords -> (n, 2) undistorted, by fixed-point iteration.

        Converges to < 1e-9 inside the field stop for the distortion magnitudes of endoscopes
        (checked by ``tests/test_camera.py``).
        """
        xy = np.array(xyd, dtype=np.float64, copy=True)
        for _ in range(iterations):
            err = self.distort_normalized(xy) - xyd
            xy -= err
        return xy

    # ------------------------------------------------------------------ projection
    def pixel_rays(self) -> np.ndarray:
        """(height, width, 3) unit viewing rays in the camera frame, one per pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        return self.rays_from_pixels(np.stack([u, v], axis=-1).reshape(-1, 2)).reshape(
            self.height, self.width, 3)

    def rays_from_pixels(self, uv: np.ndarray) -> np.ndarray:
        """(n, 2) pixel coords -> (n, 3) unit rays in the camera frame."""
        xyd = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=-1)
        xy = self.undistort_normalized(xyd)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        """(n, 3) points in the camera frame (mm) -> (n, 2) pixel coords; NaN behind the camera."""
        z = pts_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pts_cam[:, :2] / z[:, None]
        xy[z <= 1e-9] = np.nan
        xyd = self.distort_normalized(xy)
        return np.stack([xyd[:, 0] * self.fx + self.cx, xyd[:, 1] * self.fy + self.cy], axis=-1)

    def on_image(self, uv: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) pixel coords -> (n,) bool: finite, rounding to a pixel of the image and, with
        a (height, width) bool ``mask``, to one where it is True."""
        uv = np.asarray(uv, np.float64)
        finite = np.all(np.isfinite(uv), axis=1)
        u = np.where(finite, np.round(uv[:, 0]), -1).astype(np.int64)
        v = np.where(finite, np.round(uv[:, 1]), -1).astype(np.int64)
        ok = finite & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        if mask is not None:
            ok[ok] = mask[v[ok], u[ok]]
        return ok

    def field_mask(self) -> np.ndarray:
        """(height, width) bool, True inside the circular field stop."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        r = self.mask_radius if self.mask_radius > 0 else np.inf
        return (u - self.cx) ** 2 + (v - self.cy) ** 2 <= r * r

    def check_mask(self, mask: np.ndarray | None) -> np.ndarray:
        """A field-stop mask for this camera's images: ``mask`` (height, width) as bool, or
        :meth:`field_mask` when it is None. Raises ValueError when its shape is not the
        image's."""
        if mask is None:
            return self.field_mask()
        mask = np.asarray(mask)
        if mask.shape != (self.height, self.width):
            raise ValueError(f"mask of shape {mask.shape} does not match the camera's image "
                             f"size ({self.height}, {self.width})")
        return mask.astype(bool)


# ---------------------------------------------------------------------- working images
def working_camera(camera: Camera, frames_meta: dict, name: str = "the calibration",
                   size: tuple[int, int] | None = None) -> Camera:
    """The calibrated camera of the frames that the frames stage wrote: every stage that pairs
    intrinsics with frames goes through here.

    Two steps, both exact:

    1. A calibration at another size than the video (calibration images are often taken at
       another resolution) is rescaled to the video's size (:meth:`Camera.scaled`); the two
       must have the same aspect ratio.
    2. The frames stage's crop and resize (``crop_x0``, ``crop_y0``, ``scale`` in the frame
       table's metadata) are applied (:meth:`Camera.cropped`).

    Parameters
    ----------
    camera : Camera
        As calibrated, at the calibration images' size.
    frames_meta : dict
        :func:`calyxcheck.frames.frames_metadata` of the video's frame table: ``width``,
        ``height`` (working px) and, when the frames were cropped or resized,
        ``source_width``, ``source_height``, ``crop_x0``, ``crop_y0``, ``scale``.
    name : str
        What to call the calibration in errors (its file).
    size : (width, height), optional
        The working frames' size where ``frames_meta`` has none (a table written by hand, whose
        frames are the video's: the mask's size).

    Raises
    ------
    ValueError
        The calibration and the video have different aspect ratios.
    """
    if size is not None:
        frames_meta = {"width": size[0], "height": size[1], **frames_meta}
    w, h = int(frames_meta["width"]), int(frames_meta["height"])
    sw = int(frames_meta.get("source_width", w))
    sh = int(frames_meta.get("source_height", h))
    if (camera.width, camera.height) != (sw, sh):
        if abs(sw / sh - camera.width / camera.height) > 1e-3:
            video = frames_meta.get("video", "the video")
            raise ValueError(f"{name}: calibrated at {camera.width}x{camera.height} px but "
                             f"{video} is {sw}x{sh} px, another aspect ratio; calibrate with "
                             "images of the videos' own size (or aspect ratio)")
        camera = camera.scaled(sw, sh)
    x0, y0 = float(frames_meta.get("crop_x0", 0.0)), float(frames_meta.get("crop_y0", 0.0))
    s = float(frames_meta.get("scale", 1.0))
    if (x0, y0, s, w, h) == (0.0, 0.0, 1.0, sw, sh):
        return camera
    return camera.cropped(x0, y0, s, w, h)


# ---------------------------------------------------------------------- poses
def look_at(eye_mm: np.ndarray, forward: np.ndarray, up_hint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-from-world (R (3, 3), t (3,)) of a camera at ``eye_mm`` looking along ``forward``.

    ``up_hint`` fixes the roll: the image's "up" (-y) is as close to it as possible.
    """
    z = np.asarray(forward, float)
    z = z / np.linalg.norm(z)
    up = np.asarray(up_hint, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # up parallel to forward: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=0)  # rows: camera axes in world coords
    return R, -R @ np.asarray(eye_mm, float)


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3,) camera centre in world coordinates of a cam_from_world pose; batched over leading axes."""
    return -np.einsum("...ji,...j->...i", R, t)


def pose_to_qt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 3, 3), (n, 3) -> (n, 7) ``qw, qx, qy, qz, tx, ty, tz`` (scalar-first quaternion)."""
    q = Rotation.from_matrix(R).as_quat()  # scipy: x, y, z, w
    q = np.atleast_2d(q)
    q = np.concatenate([q[:, 3:4], q[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)  # canonical sign: qw >= 0
    return np.concatenate([q, np.atleast_2d(t)], axis=1)


def qt_to_pose(qt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 7) ``qw, qx, qy, qz, tx, ty, tz`` -> R (n, 3, 3), t (n, 3)."""
    qt = np.atleast_2d(qt)
    R = Rotation.from_quat(np.concatenate([qt[:, 1:4], qt[:, :1]], axis=1)).as_matrix()
    return R, qt[:, 4:7].copy()
