"""Endoscope renderer: Embree ray casting from inside the lumen.

Image formation, in order: one ray per pixel inside the field stop through the distorted lens
(:meth:`Camera.pixel_rays`); first hit on the wall or a stone (Embree via trimesh/embreex);
albedo from the baked texture; a point light at the camera with inverse-square fall-off, an LED
beam profile, Lambert + Blinn-Phong specular (wet mucosa) shading and a little inter-reflection;
motion blur as the mean of sub-frames along the motion during the exposure (flow-warped);
auto-exposure from the 90th-percentile luminance; vignetting; shot and read noise; sRGB-like
gamma; the black circular field stop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation, Slerp

from ..camera import Camera, camera_center
from .saline import FRAME_EFFECTS, Medium, Optics, compress, splat_medium
from .texture import WallTexture

AMBIENT = 0.06            # share of the mean irradiance that arrives by inter-reflection
SPECULAR = 0.35
SHININESS = 60.0
STONE_RGB = np.array([0.78, 0.70, 0.52])
MAX_SUBFRAMES = 16


@dataclass
class Frame:
    """One rendered image and what the renderer knows about it.

    The depth and hit images are built on first use from the field-stop pixels' values: the
    video writer needs only ``image``, and filling two more full images per frame cost 7 % of
    the render.
    """

    image: np.ndarray        # (h, w, 3) uint8 BGR
    n_subframes: int
    mask: np.ndarray         # (h, w) bool: pixels inside the field stop
    depth: np.ndarray        # (k,) float32 per field-stop pixel (row-major), inf: no hit
    hits: np.ndarray         # (k, 3) float32 per field-stop pixel, NaN: no hit
    n_bytes: int = 0         # the compressed frame's size (hard realism), bytes
    faces: np.ndarray | None = None   # (k,) triangle per field-stop pixel, -1: none

    @property
    def depth_mm(self) -> np.ndarray:
        """(h, w) float32 distance along the ray to the first hit, mm; inf: none."""
        out = np.full(self.mask.shape, np.inf, np.float32)
        out[self.mask] = self.depth
        return out

    @property
    def hit_mm(self) -> np.ndarray:
        """(h, w, 3) float32 first-hit points in world mm; NaN: none."""
        out = np.full((*self.mask.shape, 3), np.nan, np.float32)
        out[self.mask] = self.hits
        return out


class Scene:
    """A phantom as the camera sees it: the wall mesh, kidney stones, and the baked texture.

    Parameters
    ----------
    wall : trimesh.Trimesh
        Lumen wall in world mm.
    stones : trimesh.Trimesh or None
        Stones (absent from the CT), world mm.
    texture : WallTexture
    optics : Optics or None
        The hard realism level's wet-wall highlights and turbid saline (None: standard).
    """

    def __init__(self, wall: trimesh.Trimesh, stones: trimesh.Trimesh | None, texture: WallTexture,
                 optics: Optics | None = None):
        self.optics = optics
        parts = [wall] + ([stones] if stones is not None and len(stones.faces) else [])
        self.mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else wall.copy()
        self.n_wall_faces = len(wall.faces)
        self.texture = texture
        self.vertex_normals = np.asarray(self.mesh.vertex_normals, np.float32)
        self.faces = np.asarray(self.mesh.faces, np.int64)
        # embreex directly: its hit record carries the barycentric (u, v) and distance, which
        # trimesh's wrapper recomputes in Python at several times Embree's own cost
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self._embree, np.asarray(self.mesh.vertices, np.float32),
                     self.faces.astype(np.int32))
        self._ray_cache: dict[Camera, tuple[np.ndarray, np.ndarray]] = {}
        self._pix_cache: dict[Camera, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _camera_rays(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        if camera not in self._ray_cache:
            mask = camera.field_mask()
            self._ray_cache[camera] = (mask, camera.pixel_rays()[mask])
        return self._ray_cache[camera]

    def _field_pixels(self, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row-major flat indices (k,) of the field-stop pixels and their x, y (k,).

        Gathers and scatters by these indices are several times faster than boolean-mask
        indexing, which the renderer does a few times per frame."""
        if camera not in self._pix_cache:
            mask, _ = self._camera_rays(camera)
            idx = np.flatnonzero(mask)
            self._pix_cache[camera] = (idx, idx % mask.shape[1], idx // mask.shape[1])
        return self._pix_cache[camera]

    def cast(self, camera: Camera, R: np.ndarray, t: np.ndarray):
        """First hits of the pixel rays inside the field stop.

        Returns
        -------
        ray_idx : (m,) indices into the masked pixels whose ray hit something
        tri : (m,) triangle ids
        bary : (m, 3) barycentric coordinates of the hits
        dist : (m,) distance from the camera centre, mm
        dirs_world : (k, 3) unit ray directions of all masked pixels
        """
        _, rays_cam = self._camera_rays(camera)
        dirs = (rays_cam @ R).astype(np.float32)  # R^T @ d per row: camera -> world directions
        origin = camera_center(R, t)
        origins = np.broadcast_to(origin.astype(np.float32), dirs.shape).copy()
        res = self._embree.run(origins, dirs, output=1)
        ray_idx = np.nonzero(res["geomID"] >= 0)[0]
        u, v = res["u"][ray_idx], res["v"][ray_idx]
        bary = np.stack([1.0 - u - v, u, v], axis=1)
        return ray_idx, res["primID"][ray_idx].astype(np.int64), bary, res["tfar"][ray_idx], dirs

    def radiance(self, camera: Camera, R: np.ndarray, t: np.ndarray):
        """Linear RGB radiance of the masked pixels (k, 3), depth (k,), hit points (k, 3) and
        the triangle each pixel sees (k,; -1: none; ids >= ``n_wall_faces`` are stones)."""
        ray_idx, tri, bary, dist, dirs = self.cast(camera, R, t)
        k = len(dirs)
        origin = camera_center(R, t)
        rgb = np.zeros((k, 3), np.float32)
        depth = np.full(k, np.inf, np.float32)
        hits = np.full((k, 3), np.nan, np.float32)
        faces = np.full(k, -1, np.int64)
        if len(tri) == 0:
            return rgb, depth, hits, faces
        d = dirs[ray_idx]
        hit = origin + d * dist[:, None]
        vn = self.vertex_normals[self.faces[tri]]                # (m, 3, 3)
        n = np.einsum("mi,mij->mj", bary, vn)
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        cos_i = np.abs(np.einsum("ij,ij->i", n, d))
        footprint = dist / (camera.fx * np.maximum(cos_i, 0.25))
        albedo = self.texture.albedo(hit, n, footprint)
        if self.optics is not None:     # the wet wall's ripple shades, the texture stays put
            n = self.optics.normals(hit, n)
            cos_i = np.abs(np.einsum("ij,ij->i", n, d))
        stone = tri >= self.n_wall_faces
        if stone.any():
            albedo[stone] = STONE_RGB * (0.75 + 0.5 * albedo[stone] / self.texture.base_rgb)
        cam_axis = R[2]
        beam = np.clip(d @ cam_axis, 0.0, 1.0) ** 1.5             # LED angular profile
        irradiance = beam / np.maximum(dist, 0.5) ** 2
        shade = albedo * (cos_i * irradiance)[:, None]
        shade += AMBIENT * albedo * float(np.median(irradiance))
        if self.optics is None:
            spec = SPECULAR * cos_i ** SHININESS * irradiance
        else:
            spec = self.optics.specular_term(hit, n * np.sign(-np.einsum("ij,ij->i", n, d))[:, None],
                                             R, origin, beam)
        spec[stone] *= 0.3                                        # stones are matte
        rgb[ray_idx] = shade + spec[:, None]
        if self.optics is not None:
            rgb[ray_idx] = self.optics.attenuate(rgb[ray_idx], dist, beam)
        depth[ray_idx] = dist
        hits[ray_idx] = hit
        faces[ray_idx] = tri
        return rgb, depth, hits, faces


def interpolate_pose(R0, t0, R1, t1, a: float):
    """Pose at fraction ``a`` from pose 0 to pose 1: camera centre linear, rotation slerp."""
    rots = Rotation.from_matrix(np.stack([R0, R1]))
    R = Slerp([0.0, 1.0], rots)([a]).as_matrix()[0]
    c = (1 - a) * camera_center(R0, t0) + a * camera_center(R1, t1)
    return R, -R @ c


def blur_length_px(camera: Camera, hits: np.ndarray, R_prev, t_prev, R, t) -> float:
    """90th percentile image motion (px) of the wall points ``hits`` (k, 3) between two poses."""
    ok = np.isfinite(hits[:, 0])
    if ok.sum() < 10:
        return 0.0
    pts = hits[ok][:: max(1, ok.sum() // 2000)].astype(np.float64)
    uv1 = camera.project(pts @ R.T + t)
    uv0 = camera.project(pts @ R_prev.T + t_prev)
    m = np.linalg.norm(uv1 - uv0, axis=1)
    m = m[np.isfinite(m)]
    return float(np.percentile(m, 90)) if len(m) else 0.0


def _flow_blur(camera: Camera, mask: np.ndarray, pix: tuple, rgb: np.ndarray, hits: np.ndarray,
               R0, t0, n_sub: int) -> np.ndarray:
    """Mean of ``n_sub`` sub-frame images along the motion from pose 0 to the frame's pose.

    Each sub-frame is the sharp image backward-warped by a fraction of the optical flow of the
    visible wall points (their projection at the exposure-start pose minus their pixel). Within
    one exposure the flow is close to linear in time, so one projection serves all sub-frames;
    the approximation is exact away from occlusion boundaries and costs one remap per sub-frame
    instead of a ray cast.
    """
    import cv2

    h, w = mask.shape
    idx, xx, yy = pix               # Scene._field_pixels: the field stop's flat indices, x, y
    img = np.zeros((h, w, 3), np.float32)
    img.reshape(-1, 3)[idx] = rgb
    ok = np.isfinite(hits[:, 0])
    uv = np.full((len(hits), 2), np.nan)
    uv[ok] = camera.project(hits[ok].astype(np.float64) @ R0.T + t0)
    flow = np.where(np.isfinite(uv), uv - np.stack([xx, yy], axis=1), 0.0).astype(np.float32)
    flow_img = np.zeros((h, w, 2), np.float32)    # zero outside the field stop: no motion
    flow_img.reshape(-1, 2)[idx] = flow
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)), -1)
    acc = img.copy()
    for s in range(1, n_sub):
        a = s / (n_sub - 1)  # 1 at the exposure start
        acc += cv2.remap(img, grid - np.float32(a) * flow_img, None, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    return np.take(acc.reshape(-1, 3), idx, axis=0) / n_sub


def render_frame(scene: Scene, camera: Camera, R: np.ndarray, t: np.ndarray,
                 rng: np.random.Generator, prev_pose: tuple | None = None, shutter: float = 0.25,
                 noise: float = 1.0, realism: str = "standard", medium: Medium | None = None,
                 frame_index: int = 0, effects: frozenset | None = None) -> Frame:
    """Render one video frame at pose (R, t) (cam_from_world, mm).

    ``prev_pose`` (R, t) is the previous frame's pose; the exposure covers the last ``shutter``
    fraction of the frame interval, integrated with as many sub-frames as the image motion needs
    (about one per pixel of blur, at most ``MAX_SUBFRAMES``; see :func:`_flow_blur`).
    ``realism="hard"`` (:mod:`calyxcheck.synth.saline`) draws ``medium``'s particles and
    bubbles as they are at ``frame_index``, uses a noisier sensor and compresses the frame;
    the highlights and turbidity come with the scene's ``optics``. ``effects``, at the hard
    level: which of its image-side effects apply, a subset of
    :data:`~calyxcheck.synth.saline.FRAME_EFFECTS` (None: all three); the effect ablation of
    ``tools/bench_realism.py`` uses it, with :meth:`~calyxcheck.synth.saline.Optics.only` for
    the scene's two.
    """
    rgb, depth, hits, faces = scene.radiance(camera, R, t)
    mask, _ = scene._camera_rays(camera)
    pix = scene._field_pixels(camera)
    n_sub = 1
    if prev_pose is not None and shutter > 0:
        R0, t0 = interpolate_pose(prev_pose[0], prev_pose[1], R, t, 1.0 - shutter)
        blur = blur_length_px(camera, hits, R0, t0, R, t)
        n_sub = int(np.clip(np.ceil(blur / 1.0), 1, MAX_SUBFRAMES))
        if n_sub > 1:
            rgb = _flow_blur(camera, mask, pix, rgb, hits, R0, t0, n_sub)
    hard = realism == "hard"
    effects = frozenset(FRAME_EFFECTS if effects is None else effects) if hard else frozenset()
    if "medium" in effects and medium is not None:
        full = np.zeros((camera.height, camera.width, 3), np.float32)
        full.reshape(-1, 3)[pix[0]] = rgb
        depth_img = np.full(mask.shape, np.inf, np.float32)
        depth_img.reshape(-1)[pix[0]] = depth
        splat_medium(full, depth_img, medium, frame_index, camera, R, t, mask)
        rgb = full.reshape(-1, 3)[pix[0]]
    lum = rgb @ np.array([0.3, 0.59, 0.11], np.float32)
    gain = 0.8 / max(float(np.percentile(lum, 90)), 1e-6)
    img = rgb * gain
    # vignetting: radial loss of the relay optics
    _, xx, yy = pix
    r2 = ((xx - camera.cx) ** 2 + (yy - camera.cy) ** 2) / max(camera.mask_radius, 1.0) ** 2
    img *= (1.0 - 0.35 * r2)[:, None]
    if noise > 0:
        sensor = "sensor" in effects
        shot, read = (0.0015 * 2.5 ** 2, 0.016) if sensor else (0.0015, 0.004)
        sigma = noise * np.sqrt(shot * np.clip(img, 0, None) + read ** 2)
        img = img + sigma * rng.standard_normal(img.shape).astype(np.float32)
        if sensor:  # a share of it common to the channels (luma), as a Bayer sensor's is
            img = img + 0.5 * sigma * rng.standard_normal((len(img), 1)).astype(np.float32)
    img = np.clip(img, 0.0, 1.0) ** (1 / 2.2)
    out = np.zeros((camera.height, camera.width, 3), np.uint8)
    out.reshape(-1, 3)[pix[0]] = np.round(img[:, ::-1] * 255).astype(np.uint8)  # RGB -> BGR
    n_bytes = 0
    if "codec" in effects:
        out, n_bytes = compress(out)
    return Frame(out, n_sub, mask, depth, hits, n_bytes, faces)
