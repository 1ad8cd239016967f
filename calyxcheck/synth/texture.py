"""Baked procedural wall texture, looked up by triplanar mapping with mip levels.

Evaluating a multi-octave procedural texture at every ray hit dominated render time in a
prototype, so the texture is baked once per phantom:

* three periodic 2-D albedo tiles (one per projection plane) holding the fine detail — mucosal
  grain, sparse vessels — at ~16 µm per texel, each with a box-filtered mip pyramid so that a
  distant wall is not aliased (aliasing would flicker frame to frame, which real video does not);
* a coarse 3-D volume (1 mm grid over the phantom) holding soft colour patches and a gentle
  domain warp;
* per projection plane, a 3-D lattice of CELL_MM cells, each reading the tile at its own random
  offset, blended across the cell borders by a variance-preserving weighting (Heitz & Neyret,
  "High-performance by-example noise", 2018), so that the texture does not repeat anywhere in
  the phantom. The lattice is 3-D because a projection alone repeats along its axis: two
  parallel walls facing that axis, a few mm apart, would show the same pattern.

The cells matter. With the tiles alone, every wall patch had exact copies TILE_MM apart along
the tile axes (the smooth warp only shifts a copy by a millimetre or two, which a feature
matcher does not notice): on 6 demo phantoms 32 loop-closure pairs of the reference videos, each
verified with 30-77 inliers, joined such copies 17-50 mm apart, and in 4 of the 6 they folded a
stretch of the reference model. A silicone phantom's pigment or a urothelium does not repeat
like that.

Two realism settings: ``realistic`` (the default: soft patches, sparse vessels, low-contrast
grain — what a silicone phantom or urothelium looks like, hard for feature matching) and
``dense`` (high-contrast multi-scale speckle; easy for SfM, for experiments only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.ndimage import gaussian_filter

TILE_PX = 1024
TILE_MM = 16.0
CELL_MM = 4.0           # one random tile offset per cell of this size, per projection plane
CELL_BLEND = 0.15       # share of a cell, at each border, over which it blends into the next
CELL_GRID = 64          # offsets table per plane: CELL_GRID^2 cells across, 256 mm before it repeats
CELL_DEPTH = 32         # ... and CELL_DEPTH cells along the projection axis, 128 mm
VOLUME_STEP_MM = 1.0
PLANE_AXES = np.array([[1, 2], [0, 2], [0, 1]])  # tile k spans these world axes
TEXTURES = ("realistic", "dense")


def _periodic_noise(rng: np.random.Generator, n: int, sigma_px: float) -> np.ndarray:
    """(n, n) zero-mean unit-std noise, periodic, with features of ~sigma_px texels."""
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n)
    fx, fy = np.meshgrid(f, f)
    g = np.exp(-2 * (np.pi * sigma_px) ** 2 * (fx ** 2 + fy ** 2))
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * g))
    return (out - out.mean()) / (out.std() + 1e-12)


def _vessels(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """(n, n) float in [0, 1]: opacity of a sparse, branching, periodic vessel network."""
    import cv2

    canvas = np.zeros((3 * n, 3 * n), np.float32)  # draw on a 3×3 tiling, fold back: periodic
    for _ in range(count):
        p = rng.uniform(n, 2 * n, 2)
        heading = rng.uniform(0, 2 * np.pi)
        width = rng.uniform(2.0, 10.0)
        stack = [(p, heading, width, int(rng.integers(60, 160)))]
        while stack:
            p, heading, width, steps = stack.pop()
            pts = [p.copy()]
            for _ in range(steps):
                heading += rng.normal(0, 0.12)
                p = p + 6.0 * np.array([np.cos(heading), np.sin(heading)])
                pts.append(p.copy())
                if width > 3.5 and rng.random() < 0.015:
                    stack.append((p.copy(), heading + rng.choice([-1, 1]) * rng.uniform(0.5, 1.2),
                                  width * 0.6, steps // 2))
            cv2.polylines(canvas, [np.round(np.array(pts) * 4).astype(np.int32)], False, 1.0,
                          thickness=max(1, int(round(width))), lineType=cv2.LINE_AA, shift=2)
    folded = sum(canvas[i * n:(i + 1) * n, j * n:(j + 1) * n] for i in range(3) for j in range(3))
    return np.clip(gaussian_filter(folded, 1.5, mode="wrap"), 0.0, 1.0)


def _make_tile(rng: np.random.Generator, kind: str) -> np.ndarray:
    """(TILE_PX, TILE_PX, 3) float32 RGB albedo multiplier around 1."""
    n = TILE_PX
    if kind == "dense":
        speckle = (0.6 * _periodic_noise(rng, n, 5.0) + 0.6 * _periodic_noise(rng, n, 12.0)
                   + 0.4 * _periodic_noise(rng, n, 30.0))
        lum = 1.0 + 0.55 * np.tanh(speckle)
        tile = np.repeat(lum[..., None], 3, axis=2)
    else:
        # pigment mottling at 0.1–0.6 mm (what a cast silicone phantom or urothelium shows at a
        # few mm), a faint grain that only resolves up close, and a vessel network
        mottle = (0.10 * _periodic_noise(rng, n, 6.0) + 0.12 * _periodic_noise(rng, n, 14.0)
                  + 0.09 * _periodic_noise(rng, n, 36.0))
        grain = 0.05 * _periodic_noise(rng, n, 2.0)
        lum = 1.0 + mottle + grain
        tile = np.repeat(lum[..., None], 3, axis=2)
        ves = _vessels(rng, n, count=int(rng.integers(10, 16)))[..., None]
        vessel_rgb = np.array([0.55, 0.22, 0.28])
        tile = tile * (1 - 0.7 * ves) + vessel_rgb / np.array([0.86, 0.58, 0.52]) * 0.7 * ves
    return tile.astype(np.float32)


def _mips(tile: np.ndarray, levels: int) -> list[np.ndarray]:
    out = [tile]
    for _ in range(levels - 1):
        t = out[-1]
        out.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    return out


@dataclass
class WallTexture:
    """Baked texture of one phantom; see the module docstring."""

    mips: list[list[np.ndarray]]   # [plane][level] -> (n, n, 3) float32
    volume: np.ndarray             # (nx, ny, nz, 3) float32: patch, warp_u, warp_v
    volume_origin: np.ndarray      # (3,) mm
    base_rgb: np.ndarray           # (3,) albedo of the wall
    patch_amp: float
    cell_offsets: np.ndarray       # (3, CELL_GRID, CELL_GRID, CELL_DEPTH, 2) float64: tile units
    tile_mean: np.ndarray          # (3, 3) float64: mean texel per plane and channel
    _flat_cache: tuple | None = None

    @classmethod
    def bake(cls, seed: int, bbox_lo: np.ndarray, bbox_hi: np.ndarray, kind: str = "realistic") -> "WallTexture":
        if kind not in TEXTURES:
            raise ValueError(f"unknown texture {kind!r}; choose one of {TEXTURES}")
        rng = np.random.default_rng([seed, 7919])
        levels = int(np.log2(TILE_PX)) - 2
        mips = [_mips(_make_tile(rng, kind), levels) for _ in range(3)]
        lo = np.asarray(bbox_lo, float) - 2.0
        shape = tuple(np.ceil((np.asarray(bbox_hi) + 2.0 - lo) / VOLUME_STEP_MM).astype(int) + 1)
        vol = np.stack([gaussian_filter(rng.standard_normal(shape), s) for s in (3.0, 6.0, 6.0)], -1)
        vol /= vol.reshape(-1, 3).std(0) + 1e-12
        patch_amp = 0.22 if kind == "realistic" else 0.10
        offsets = rng.uniform(0.0, 1.0, (3, CELL_GRID, CELL_GRID, CELL_DEPTH, 2))  # drawn last
        tile_mean = np.array([m[0].reshape(-1, 3).mean(0) for m in mips], np.float64)
        return cls(mips, vol.astype(np.float32), lo, np.array([0.86, 0.58, 0.52]), patch_amp,
                   offsets, tile_mean)

    def albedo(self, p: np.ndarray, normal: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
        """Albedo at wall points.

        The volume is interpolated trilinearly (clamped at its border), the two strongest of
        the three triplanar projections (weights |n|^4; the third carries < 10 % almost
        everywhere) are looked up bilinearly in the periodic tiles at the two mip levels around
        the pixel's footprint, each through its plane's cell lattice (one cell inside a cell,
        up to eight at a corner, blended so as to keep the texture's variance), and blended.
        One compiled pass per point (:func:`_albedo_kernel`):
        the same arithmetic in NumPy was half of the renderer's time.

        Parameters
        ----------
        p : (n, 3) hit points, mm
        normal : (n, 3) unit surface normals
        footprint_mm : (n,) size of one image pixel on the wall, mm (selects the mip level)

        Returns
        -------
        (n, 3) float32 RGB albedo in [0, 1]
        """
        flat, offsets = self._flat()
        out = np.empty((len(p), 3), np.float32)
        _albedo_kernel(np.ascontiguousarray(p, np.float64), np.ascontiguousarray(normal, np.float64),
                       np.ascontiguousarray(footprint_mm, np.float64), self.volume,
                       self.volume_origin.astype(np.float64), flat, offsets,
                       self.base_rgb.astype(np.float64), float(self.patch_amp),
                       np.ascontiguousarray(self.cell_offsets, np.float64),
                       np.ascontiguousarray(self.tile_mean, np.float64), out)
        return out

    def _flat(self) -> tuple[np.ndarray, np.ndarray]:
        """All planes' mip levels in one (total, 3) array, and the row offset of each
        (plane, level), shape (3, n_levels)."""
        if getattr(self, "_flat_cache", None) is None:
            arrays, offsets, pos = [], np.zeros((3, len(self.mips[0])), np.int64), 0
            for k, levels in enumerate(self.mips):
                for lv, img in enumerate(levels):
                    offsets[k, lv] = pos
                    arrays.append(img.reshape(-1, 3))
                    pos += img.shape[0] * img.shape[1]
            self._flat_cache = (np.concatenate(arrays), offsets)
        return self._flat_cache


@njit(cache=True, nogil=True)
def _tile_bilinear(flat, base, n, u, v, out3, weight):
    """Add ``weight`` x the bilinear lookup at tile units (u, v) of the periodic n x n tile
    whose texels start at row ``base`` of ``flat`` into ``out3`` (3,)."""
    x = u * n - 0.5
    y = v * n - 0.5
    xf, yf = np.floor(x), np.floor(y)
    fx, fy = x - xf, y - yf
    m = n - 1                      # n is a power of two: & m is the periodic wrap (also < 0)
    x0, y0 = int(xf) & m, int(yf) & m
    x1, y1 = (x0 + 1) & m, (y0 + 1) & m
    r0, r1 = base + y0 * n, base + y1 * n
    for c in range(3):
        top = flat[r0 + x0, c] * (1 - fx) + flat[r0 + x1, c] * fx
        bot = flat[r1 + x0, c] * (1 - fx) + flat[r1 + x1, c] * fx
        out3[c] += weight * (top * (1 - fy) + bot * fy)


@njit(cache=True, nogil=True)
def _cell_weights(s, w, c):
    """1-D cell blend at cell coordinate ``s``: writes the (up to 2) cells ``c`` (2,) int64 and
    their weights ``w`` (2,), summing to 1; returns how many. A cell has weight 1 inside and
    blends with its neighbour (smoothstep) over CELL_BLEND of its width at each border, 0.5
    each on the border itself."""
    i = np.floor(s)
    f = s - i
    c[0] = int(i)
    if f < CELL_BLEND:
        x = f / CELL_BLEND
        w[0] = 0.5 + 0.5 * x * x * (3.0 - 2.0 * x)
        w[1] = 1.0 - w[0]
        c[1] = c[0] - 1
        return 2
    if f > 1.0 - CELL_BLEND:
        x = (1.0 - f) / CELL_BLEND
        w[0] = 0.5 + 0.5 * x * x * (3.0 - 2.0 * x)
        w[1] = 1.0 - w[0]
        c[1] = c[0] + 1
        return 2
    w[0] = 1.0
    return 1


@njit(cache=True, nogil=True)
def _tile_cells(flat, base0, n0, base1, n1, lf, u, v, w, k, cell_offsets, mean, out3, weight,
                tmp, wu, wv, ww, cu, cv, cw):
    """Add ``weight`` x the texel at tile units (u, v) of plane ``k``'s tile, between its mip
    levels at rows ``base0`` (size n0) and ``base1`` (n1) in the ratio ``lf``, read through the
    plane's cell lattice at (u, v, w) (w: tile units along the projection axis), into
    ``out3`` (3,): per covering cell, the bilinear lookups at
    (u, v) + the cell's offset; the cells' values blended as
    mean + sum w_i (T_i - mean) / sqrt(sum w_i^2), which keeps the texture's contrast where
    cells overlap."""
    scale = TILE_MM / CELL_MM
    nu = _cell_weights(u * scale, wu, cu)
    nv = _cell_weights(v * scale, wv, cv)
    nw = _cell_weights(w * scale, ww, cw)
    m = CELL_GRID - 1
    md = CELL_DEPTH - 1
    for ch in range(3):
        tmp[ch] = 0.0
    w2 = 0.0
    wsum = 0.0
    for a in range(nu):
        for b in range(nv):
            for d in range(nw):
                wc = wu[a] * wv[b] * ww[d]
                w2 += wc * wc
                wsum += wc
                iu, iv, iw = cu[a] & m, cv[b] & m, cw[d] & md
                uu = u + cell_offsets[k, iu, iv, iw, 0]
                vv = v + cell_offsets[k, iu, iv, iw, 1]
                _tile_bilinear(flat, base0, n0, uu, vv, tmp, wc * (1.0 - lf))
                _tile_bilinear(flat, base1, n1, uu, vv, tmp, wc * lf)
    g = 1.0 / np.sqrt(w2)
    for ch in range(3):
        out3[ch] += weight * (mean[k, ch] + g * (tmp[ch] - wsum * mean[k, ch]))


@njit(cache=True, nogil=True)
def _albedo_kernel(p, normal, footprint, volume, origin, flat, offsets, base_rgb, patch_amp,
                   cell_offsets, tile_mean, out):
    """:meth:`WallTexture.albedo` for every point; writes ``out`` (n, 3) float32.

    p, normal : (n, 3) float64; footprint : (n,) mm; volume : (nx, ny, nz, 3) float32 on the
    VOLUME_STEP_MM grid from ``origin`` (3,); flat, offsets : :meth:`WallTexture._flat`;
    cell_offsets (3, CELL_GRID, CELL_GRID, CELL_DEPTH, 2), tile_mean (3, 3): :class:`WallTexture`.
    """
    nx, ny, nz = volume.shape[0], volume.shape[1], volume.shape[2]
    dims = (nx, ny, nz)
    n_levels = offsets.shape[1]
    texel_mm = TILE_MM / TILE_PX
    vol = np.empty(3)
    acc = np.empty(3)
    pw = np.empty(3)
    w = np.empty(3)
    idx = np.empty(3, np.int64)
    frac = np.empty(3)
    tmp = np.empty(3)
    bu, bv, bw = np.empty(2), np.empty(2), np.empty(2)  # cell blend weights
    cu, cv, cw = np.empty(2, np.int64), np.empty(2, np.int64), np.empty(2, np.int64)
    for i in range(p.shape[0]):
        # coarse volume: trilinear, coordinates clamped to the grid
        for a in range(3):
            c = (p[i, a] - origin[a]) / VOLUME_STEP_MM
            c = min(max(c, 0.0), dims[a] - 1.0)
            k = min(int(np.floor(c)), dims[a] - 2)
            idx[a] = k
            frac[a] = c - k
        for ch in range(3):
            vol[ch] = 0.0
        for dx in range(2):
            wx = frac[0] if dx else 1.0 - frac[0]
            for dy in range(2):
                wy = frac[1] if dy else 1.0 - frac[1]
                for dz in range(2):
                    wz = frac[2] if dz else 1.0 - frac[2]
                    ww = wx * wy * wz
                    for ch in range(3):
                        vol[ch] += ww * volume[idx[0] + dx, idx[1] + dy, idx[2] + dz, ch]
        # domain warp (mm), then the two strongest triplanar projections
        pw[0] = p[i, 0] + 1.5 * vol[1]
        pw[1] = p[i, 1] + 1.5 * vol[2]
        pw[2] = p[i, 2] + 1.5 * vol[1]
        for a in range(3):
            w2 = normal[i, a] * normal[i, a]
            w[a] = w2 * w2
        weakest = 2
        if w[1] < w[weakest]:
            weakest = 1
        if w[0] < w[weakest]:
            weakest = 0
        level = np.log2(max(footprint[i], 1e-6) / texel_mm)
        level = min(max(level, 0.0), n_levels - 1.001)
        l0 = int(np.floor(level))
        lf = level - l0
        n0, n1 = TILE_PX >> l0, TILE_PX >> (l0 + 1)
        wsum = 0.0
        for k in range(3):
            if k != weakest:
                wsum += w[k]
        for ch in range(3):
            acc[ch] = 0.0
        for k in range(3):
            if k == weakest:
                continue
            wk = w[k] / wsum
            u = pw[PLANE_AXES[k, 0]] / TILE_MM
            v = pw[PLANE_AXES[k, 1]] / TILE_MM
            _tile_cells(flat, offsets[k, l0], n0, offsets[k, l0 + 1], n1, lf, u, v,
                        pw[k] / TILE_MM, k, cell_offsets, tile_mean, acc, wk, tmp, bu, bv, bw,
                        cu, cv, cw)
        patch = 1.0 + patch_amp * np.tanh(vol[0])
        for ch in range(3):
            out[i, ch] = min(max(acc[ch] * patch * base_rgb[ch], 0.0), 1.0)
