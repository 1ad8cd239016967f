"""The ``hard`` realism level: what real ureteroscopy in saline adds to a clean render.

``standard`` (the default) renders the wall as :mod:`calyxcheck.synth.render` describes. ``hard``
adds, each from its physical cause rather than as an image filter:

* **wet-wall highlights** — the scope's light guides sit beside the lens (two, ~1.2 mm off
  its axis), and the wet mucosa is a sharp, bright specular reflector with a faint ripple: the
  highlights are small, saturated and move over the wall with every pose change
  (:class:`Optics`);
* **turbidity** — irrigation saline with blood and stone dust scatters light: the wall's
  signal falls as ``exp(-2 sigma d)`` over the way out and back, and the beam's backscatter
  adds a veil that grows with the free path, so far walls lose contrast (:class:`Optics`);
* **floating particles and bubbles** — debris and dust drifting in the flow, lit by the tip
  and in focus only near it, and a few air bubbles with bright rims and a glint; they move
  through the lumen on their own, unlike the wall (:class:`Medium`);
* **sensor noise** — a smaller, noisier sensor than the standard level's (shot noise x2.5, read
  noise x4, some of it in colour);
* **compression** — every frame goes through a 4:2:0 DCT codec at a tower recorder's bitrate
  (JPEG at quality 40: ~0.6 bits per pixel, 1.2 Mbit/s at 256 px and 30 fps) before the mp4
  writer, so blocking and ringing are in the video as they are in recorded tower video.

Every random choice derives from the phantom's or the video's seed, so a frame renders the
same bytes whichever worker renders it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

REALISMS = ("standard", "hard")
# the hard level's effects, each of which can be switched alone (Optics.only, render_frame's
# effects): the first two live in the scene's optics, the others in the frame's rendering
HARD_EFFECTS = ("highlights", "turbidity", "medium", "sensor", "codec")
OPTICS_EFFECTS = HARD_EFFECTS[:2]           # those of Optics.only
FRAME_EFFECTS = HARD_EFFECTS[2:]            # those of render_frame's ``effects``
JPEG_QUALITY = 40
FPS = 30.0


@dataclass(frozen=True)
class Optics:
    """Per-phantom shading of the hard level (all lengths mm).

    ``light_offsets`` (k, 3) are the light guides' positions in camera coordinates;
    ``specular`` and ``shininess`` the wet wall's Blinn-Phong lobe; ``ripple_freq`` (3, 6)
    (rad/mm, two sets of three waves) and ``ripple_amp`` perturb the normals; ``sigma_per_mm`` is the saline's attenuation and
    ``backscatter`` the share of it scattered back into the lens.
    """

    light_offsets: np.ndarray
    specular: float
    shininess: float
    ripple_freq: np.ndarray
    ripple_amp: float
    sigma_per_mm: float
    backscatter: float

    @classmethod
    def draw(cls, seed: int) -> "Optics":
        rng = np.random.default_rng([seed, 5150])
        ang = rng.uniform(0, np.pi)
        off = 1.2 * np.array([[np.cos(ang), np.sin(ang), 0.0], [-np.cos(ang), -np.sin(ang), 0.0]])
        return cls(off, specular=rng.uniform(2.5, 4.0), shininess=rng.uniform(150, 300),
                   ripple_freq=rng.normal(0, 2.5, (3, 6)), ripple_amp=rng.uniform(0.03, 0.06),
                   sigma_per_mm=rng.uniform(0.008, 0.02), backscatter=rng.uniform(0.03, 0.08))

    def only(self, effects) -> "Optics":
        """A copy with only ``effects`` of the two the optics carry: ``"highlights"`` (the wet
        wall's specular lobe and its ripple) and ``"turbidity"`` (attenuation and backscatter);
        the others are switched off. For the effect ablation (``tools/bench_realism.py``)."""
        unknown = set(effects) - set(HARD_EFFECTS)
        if unknown:
            raise ValueError(f"unknown effects {sorted(unknown)}; choose from {list(HARD_EFFECTS)}")
        out = self
        if "highlights" not in effects:
            out = replace(out, specular=0.0, ripple_amp=0.0)
        if "turbidity" not in effects:
            out = replace(out, sigma_per_mm=0.0, backscatter=0.0)
        return out

    def normals(self, hit: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(m, 3) hit points and unit normals -> (m, 3) unit normals with the wet ripple."""
        phase = hit @ self.ripple_freq          # two incommensurate wave sets: no stripes
        n2 = n + self.ripple_amp * (np.sin(phase[:, :3] + np.array([0.0, 2.1, 4.2]))
                                    + np.sin(phase[:, 3:] + np.array([1.3, 3.7, 5.1])))
        return n2 / (np.linalg.norm(n2, axis=1, keepdims=True) + 1e-12)

    def specular_term(self, hit: np.ndarray, n: np.ndarray, R: np.ndarray, origin: np.ndarray,
                      beam: np.ndarray) -> np.ndarray:
        """(m,) specular radiance of the hits from the light guides (Blinn-Phong, 1/d^2)."""
        view = origin - hit
        view /= np.linalg.norm(view, axis=1, keepdims=True) + 1e-12
        out = np.zeros(len(hit), np.float32)
        for off in self.light_offsets:
            light = origin + R.T @ off
            to_l = light - hit
            d2 = np.maximum(np.einsum("ij,ij->i", to_l, to_l), 0.25)
            to_l /= np.sqrt(d2)[:, None]
            h = to_l + view
            h /= np.linalg.norm(h, axis=1, keepdims=True) + 1e-12
            cos_h = np.clip(np.einsum("ij,ij->i", n, h), 0.0, 1.0)
            out += (self.specular * cos_h ** self.shininess * beam / d2).astype(np.float32)
        return out

    def attenuate(self, rgb: np.ndarray, dist: np.ndarray, beam: np.ndarray) -> np.ndarray:
        """Turbid saline along a ray of length ``dist`` (m,) mm: rgb (m, 3) -> (m, 3)."""
        keep = np.exp(-2.0 * self.sigma_per_mm * dist)[:, None]
        # the beam's light scattered back along the ray from 1 mm out to the wall
        veil = self.backscatter * self.sigma_per_mm * beam * (1.0 - 1.0 / np.maximum(dist, 1.0))
        tint = np.array([1.0, 0.93, 0.85], np.float32)     # blood-tinged saline
        return (rgb * keep + veil[:, None] * tint).astype(np.float32)


@dataclass(frozen=True)
class Medium:
    """Particles and bubbles drifting through one video's saline (world mm, CT frame)."""

    p0: np.ndarray          # (n, 3) particle positions at frame 0
    v: np.ndarray           # (n, 3) drift, mm/s
    radius: np.ndarray      # (n,) mm
    albedo: np.ndarray      # (n, 3)
    b0: np.ndarray          # (k, 3) bubble centres at frame 0
    bv: np.ndarray          # (k, 3) bubble drift (they rise), mm/s
    b_radius: np.ndarray    # (k,) mm

    @classmethod
    def draw(cls, video_seed: int, lo: np.ndarray, hi: np.ndarray, path_mm: np.ndarray,
             density_per_mm3: float = 0.012) -> "Medium":
        """Particles at ``density_per_mm3`` through the box ``lo``..``hi`` (mm), and 3-6 bubbles
        1-4 mm from points of the camera's path ``path_mm`` (n, 3) (a bubble is seen where the
        scope goes, carried in with the irrigation). Particles outside the lumen are always
        behind its wall, so they never show."""
        rng = np.random.default_rng([video_seed, 2718])
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        n = int(density_per_mm3 * np.prod(hi - lo))
        p0 = rng.uniform(lo, hi, (n, 3))
        flow = rng.normal(0, 0.4, 3)
        v = flow + rng.normal(0, 0.3, (n, 3)) + np.array([0.0, -0.15, 0.0])   # settling
        radius = np.exp(rng.uniform(np.log(0.02), np.log(0.12), n))
        albedo = np.where(rng.random((n, 1)) < 0.6, rng.uniform(0.7, 1.0, (n, 1)) * [1.0, 0.95, 0.8],
                          rng.uniform(0.25, 0.5, (n, 1)) * [0.8, 0.4, 0.3])   # dust, clots
        k = int(rng.integers(3, 7))
        at = np.asarray(path_mm, float)[rng.integers(0, len(path_mm), k)]
        off = rng.normal(size=(k, 3))
        b0 = at + off / np.linalg.norm(off, axis=1, keepdims=True) * rng.uniform(1.0, 4.0, (k, 1))
        bv = rng.normal(0, 0.2, (k, 3)) + np.array([0.0, 0.0, 0.3])
        return cls(p0, v, radius, albedo.astype(np.float32), b0, bv, rng.uniform(0.2, 0.6, k))

    def at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Particle (n, 3) and bubble (k, 3) positions at ``frame``, mm (drift plus a sway)."""
        t = frame / FPS
        sway = 0.3 * np.sin(t * 0.8 + self.p0[:, ::-1] * 0.7)
        return self.p0 + self.v * t + sway, self.b0 + self.bv * t


def splat_medium(img: np.ndarray, depth: np.ndarray, medium: Medium, frame: int, camera,
                 R: np.ndarray, t: np.ndarray, mask: np.ndarray) -> None:
    """Draw the particles and bubbles in front of the wall into ``img`` (h, w, 3) linear RGB,
    in place; ``depth`` (h, w) mm is the wall's (inf where none). Lit by the tip: 1/d^2."""
    pts, bubbles = medium.at(frame)
    h, w = depth.shape
    for kind, (xyz, rad) in (("particle", (pts, medium.radius)), ("bubble", (bubbles, medium.b_radius))):
        cam = xyz @ R.T + t
        # bubbles closer than 2.5 mm would be pushed aside by the tip's irrigation jet
        front = (cam[:, 2] > (0.8 if kind == "particle" else 2.5)) & (cam[:, 2] < 25.0)
        if not front.any():
            continue
        idx = np.nonzero(front)[0]
        uv = camera.project(cam[idx])
        ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 0) \
            & (uv[:, 1] < h - 1)
        idx, uv = idx[ok], uv[ok]
        for i, (u, v) in zip(idx, uv):
            z = float(np.linalg.norm(cam[i]))
            if not mask[int(v), int(u)] or depth[int(v), int(u)] <= z:
                continue
            r_px = rad[i] * camera.fx / z
            # out of focus near the lens: the blur circle grows as the distance falls
            sigma = max(0.6, r_px * 0.6, 1.5 / z)
            light = 2.0 / max(z, 0.8) ** 2
            if kind == "particle":
                _gauss(img, u, v, sigma, medium.albedo[i] * light * min(1.0, (r_px / sigma) ** 2 + 0.3))
            else:
                _bubble(img, u, v, max(r_px, 1.5), light)


def _gauss(img, u, v, sigma, rgb):
    h, w, _ = img.shape
    r = int(np.ceil(3 * sigma))
    x0, x1, y0, y1 = max(int(u) - r, 0), min(int(u) + r + 2, w), max(int(v) - r, 0), min(int(v) + r + 2, h)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    g = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2)).astype(np.float32)
    img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - 0.5 * g[..., None]) + g[..., None] * np.asarray(rgb, np.float32)


def _bubble(img, u, v, r_px, light):
    """A bubble: transparent, a bright thin rim and a glint towards the light."""
    h, w, _ = img.shape
    r = int(np.ceil(r_px * 1.3)) + 1
    x0, x1, y0, y1 = max(int(u) - r, 0), min(int(u) + r + 2, w), max(int(v) - r, 0), min(int(v) + r + 2, h)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    rho = np.hypot(xx - u, yy - v) / r_px
    rim = np.exp(-((rho - 0.92) / 0.09) ** 2)
    glint = np.exp(-(np.hypot(xx - (u - 0.35 * r_px), yy - (v - 0.35 * r_px)) / max(0.08 * r_px, 0.6)) ** 2)
    inside = (rho < 1.0)[..., None]
    patch = img[y0:y1, x0:x1]
    patch = np.where(inside, patch * 0.92, patch)       # a little light lost through the film
    img[y0:y1, x0:x1] = patch + ((0.15 * rim + 0.6 * glint) * light)[..., None].astype(np.float32)


def compress(bgr: np.ndarray, quality: int = JPEG_QUALITY) -> tuple[np.ndarray, int]:
    """A frame (h, w, 3) uint8 through a 4:2:0 DCT codec at ``quality``: (frame, its bytes)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR), int(buf.size)
