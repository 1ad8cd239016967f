"""A synthetic phantom: anatomy, its CT label volume, the wall mesh and kidney stones."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from .anatomy import Anatomy, AnatomyParams, generate_anatomy

CT_VOXEL_MM = 0.5


@dataclass
class Phantom:
    anatomy: Anatomy
    labels: np.ndarray        # (nx, ny, nz) uint8, grid axes = world axes
    sdf: np.ndarray           # (nx, ny, nz) float32 mm
    origin: np.ndarray        # (3,) world mm of voxel (0, 0, 0)
    voxel_mm: float
    wall: trimesh.Trimesh     # lumen wall, world mm, watertight, normals pointing out of the lumen
    stones: trimesh.Trimesh   # stones in the video but not in the CT
    stone_spheres: np.ndarray  # (k, 4) centre xyz + bounding radius, mm

    def nifti_affine(self) -> np.ndarray:
        """(4, 4) voxel -> world affine of the written NIfTI.

        The volume is stored with its x and y axes reversed (a negative-spacing affine, as
        scanners in LPS produce after conversion to RAS), so readers must honour the affine.
        """
        return flipped_affine(self.labels.shape, self.origin, self.voxel_mm)

    def nifti_data(self) -> np.ndarray:
        """The label volume in the storage order that matches :meth:`nifti_affine`."""
        return np.ascontiguousarray(self.labels[::-1, ::-1, :])

    def clearance(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) distance to the nearest wall or stone, mm (negative: inside either)."""
        p = np.atleast_2d(p)
        out = -self.anatomy.sdf(p)
        for c in self.stone_spheres:
            out = np.minimum(out, np.linalg.norm(p - c[:3], axis=1) - c[3])
        return out

    def inside(self, p: np.ndarray, margin_mm: float = 0.0) -> np.ndarray:
        """(n, 3) -> (n,) bool: inside the lumen by at least ``margin_mm`` and clear of stones."""
        p = np.atleast_2d(p)
        ok = self.anatomy.sdf(p) < -margin_mm
        for c in self.stone_spheres:
            ok &= np.linalg.norm(p - c[:3], axis=1) > c[3] + margin_mm
        return ok


def flipped_affine(shape: tuple[int, int, int], origin: np.ndarray, voxel_mm: float) -> np.ndarray:
    """(4, 4) voxel -> world affine of a grid (world axes, voxel (0, 0, 0) at ``origin`` mm)
    stored with its x and y axes reversed, as :meth:`Phantom.nifti_affine` writes it."""
    nx, ny, _ = shape
    a = np.diag([-voxel_mm, -voxel_mm, voxel_mm, 1.0])
    a[:3, 3] = np.asarray(origin, float) + np.array([(nx - 1) * voxel_mm, (ny - 1) * voxel_mm, 0.0])
    return a


def anatomy_label_volume(anatomy: Anatomy, voxel_mm: float = CT_VOXEL_MM):
    """The anatomy's CT labels as the generator writes them, without the wall mesh and stones
    of :func:`build_phantom`: ``(labels (ni, nj, nk) int32 in storage order, affine (4, 4))``."""
    labels, _, origin = anatomy.label_volume(voxel_mm)
    return (np.ascontiguousarray(labels[::-1, ::-1, :]).astype(np.int32),
            flipped_affine(labels.shape, origin, voxel_mm))


def build_phantom(seed: int, params: AnatomyParams = AnatomyParams(), n_stones: tuple[int, int] = (2, 4)) -> Phantom:
    """Generate anatomy, CT volume, wall mesh and stones for one phantom (deterministic)."""
    anatomy = generate_anatomy(seed, params)
    labels, sdf, origin = anatomy.label_volume(CT_VOXEL_MM)
    wall = mesh_from_sdf(sdf, origin, CT_VOXEL_MM)
    rng = np.random.default_rng([seed, 31337])
    stones, spheres = _make_stones(anatomy, rng, int(rng.integers(n_stones[0], n_stones[1] + 1)))
    return Phantom(anatomy, labels, sdf, origin, CT_VOXEL_MM, wall, stones, spheres)


def mesh_from_sdf(sdf: np.ndarray, origin: np.ndarray, voxel_mm: float) -> trimesh.Trimesh:
    """Marching cubes of the zero level of a (nx, ny, nz) SDF grid -> watertight mesh in mm."""
    padded = np.pad(sdf, 1, constant_values=float(sdf.max()))
    v, f, _, _ = marching_cubes(padded, 0.0, spacing=(voxel_mm,) * 3)
    v = v - voxel_mm + origin
    mesh = trimesh.Trimesh(v, f, process=True)
    if mesh.volume < 0:  # orient outward from the lumen (positive volume)
        mesh.invert()
    return mesh


def _make_stones(anatomy: Anatomy, rng: np.random.Generator, n: int):
    """Rough ellipsoidal stones resting on the side walls of random cups (never on the axis,
    where the scope travels)."""
    meshes, spheres = [], []
    cups = [c for c in anatomy.calyces]
    for i in rng.permutation(len(cups))[:n]:
        cup = cups[i].cup
        r = rng.uniform(0.9, 1.6)
        # a direction 70–110° from the cup axis: the side wall
        a = np.array([1.0, 0.0, 0.0]) if abs(cup.axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(cup.axis, a)
        u /= np.linalg.norm(u)
        v = np.cross(cup.axis, u)
        phi = rng.uniform(0, 2 * np.pi)
        th = np.radians(rng.uniform(70, 110))
        d = np.cos(th) * cup.axis + np.sin(th) * (np.cos(phi) * u + np.sin(phi) * v)
        center = cup.center + d * (cup.radius - 0.5 * r)
        s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        bump = 1.0 + 0.12 * np.sin(rng.uniform(2, 5) * s.vertices[:, :1] + rng.uniform(0, 6)) \
            * np.cos(rng.uniform(2, 5) * s.vertices[:, 1:2])
        scale = r * rng.uniform(0.75, 1.15, 3)
        s.vertices = s.vertices * bump * scale
        s.vertices = s.vertices @ _random_rotation(rng).T + center
        meshes.append(s)
        spheres.append([*center, float(np.max(scale) * 1.15)])
    stones = trimesh.util.concatenate(meshes) if meshes else trimesh.Trimesh()
    return stones, np.array(spheres, float).reshape(-1, 4)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))
