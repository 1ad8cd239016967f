"""A simulated SfM point cloud of a generated phantom, with the similarity that undoes it: the
ground truth against which automatic registration (:mod:`calyxcheck.registration`) is
measured, by the tests and by ``tools/bench_registration.py``.

The cloud is simulated honestly: first hits of rays cast from the reference trajectory's
camera centres inside their view cones (only walls the camera saw, within the light's reach),
with 0.2 mm noise and 4 % outliers, then moved by a random similarity (scale 0.05-20, any
rotation, any translation) that the registration must undo. Units: CT millimetres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..camera import camera_center
from ..registration import apply_similarity
from .anatomy import AnatomyParams
from .phantom import build_phantom
from .trajectory import generate_trajectory

__all__ = ["TINY", "seen_wall_points", "corrupt", "random_similarity", "make_case",
           "point_error_mm"]

# a small anatomy: 4 minor calyces on 2 majors
TINY = AnatomyParams(n_minor=(4, 4), n_major=(2, 2))


def seen_wall_points(wall, traj, rng: np.random.Generator, n_poses: int = 150,
                     rays_per_pose: int = 60, cone_deg: float = 45.0,
                     max_depth_mm: float = 15.0) -> np.ndarray:
    """(n, 3) first hits (world mm) of rays in the view cones of poses spread over ``traj``."""
    idx = np.linspace(0, traj.n_frames - 1, n_poses).astype(int)
    R = traj.R[idx]
    cos_t = rng.uniform(np.cos(np.radians(cone_deg)), 1.0, (n_poses, rays_per_pose))
    sin_t = np.sqrt(1.0 - cos_t ** 2)
    phi = rng.uniform(0.0, 2.0 * np.pi, (n_poses, rays_per_pose))
    # rows of R are the camera axes in world coordinates; z looks forward
    dirs = (cos_t[..., None] * R[:, None, 2] + sin_t[..., None]
            * (np.cos(phi)[..., None] * R[:, None, 0] + np.sin(phi)[..., None] * R[:, None, 1]))
    origins = np.repeat(camera_center(R, traj.t[idx]), rays_per_pose, axis=0)
    hits, ray, _ = wall.ray.intersects_location(origins, dirs.reshape(-1, 3), multiple_hits=False)
    return hits[np.linalg.norm(hits - origins[ray], axis=1) < max_depth_mm]


def corrupt(points: np.ndarray, rng: np.random.Generator, noise_mm: float = 0.2,
            outlier_fraction: float = 0.04) -> np.ndarray:
    """Noisy copy of ``points`` plus outliers: half uniform in the padded bounding box, half
    floaters 2–6 mm off the wall (these survive statistical outlier removal)."""
    noisy = points + rng.normal(0.0, noise_mm, points.shape)
    n_out = int(round(outlier_fraction * len(points)))
    lo, hi = points.min(axis=0) - 10.0, points.max(axis=0) + 10.0
    far = rng.uniform(lo, hi, (n_out // 2, 3))
    d = rng.normal(size=(n_out - n_out // 2, 3))
    d *= rng.uniform(2.0, 6.0, (len(d), 1)) / np.linalg.norm(d, axis=1, keepdims=True)
    near = points[rng.integers(0, len(points), len(d))] + d
    return np.vstack([noisy, far, near])


def random_similarity(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) sfm_from_ct: log-uniform scale 0.05–20, uniform rotation, translation to 500."""
    T = np.eye(4)
    T[:3, :3] = np.exp(rng.uniform(np.log(0.05), np.log(20.0))) \
        * Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-500.0, 500.0, 3)
    return T


def make_case(seed: int, params: AnatomyParams = TINY, noise_mm: float = 0.2,
              outlier_fraction: float = 0.04, n_poses: int = 150, explored: float = 1.0):
    """Phantom, clean seen points (CT mm), SfM cloud, and the true ct_from_sfm.

    ``explored`` is the leading share of the reference trajectory whose frames are seen (1: the
    whole exploration; less: only the calyces visited first).
    """
    ph = build_phantom(seed, params)
    tr = generate_trajectory(ph, "reference", np.random.default_rng(seed), speed_scale=1.6)
    n = max(1, int(explored * tr.n_frames))
    tr.R, tr.t = tr.R[:n], tr.t[:n]
    rng = np.random.default_rng([seed, 7])
    clean = seen_wall_points(ph.wall, tr, rng, n_poses=n_poses)
    sfm_from_ct = random_similarity(rng)
    sfm = apply_similarity(sfm_from_ct, corrupt(clean, rng, noise_mm, outlier_fraction))
    return ph, clean, sfm, np.linalg.inv(sfm_from_ct)


def point_error_mm(T_est, T_true, clean_ct: np.ndarray) -> np.ndarray:
    """(n,) distance between the clean points mapped by the estimate and their truth, mm."""
    sfm = apply_similarity(np.linalg.inv(T_true), clean_ct)
    return np.linalg.norm(apply_similarity(np.asarray(T_est), sfm) - clean_ct, axis=1)
