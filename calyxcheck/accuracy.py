"""Reconstruction and pose accuracy, as the paper reports them.

* Reference reconstruction against the CT wall: one-sided chamfer distance (SfM point -> mesh)
  mean and standard deviation, its 99th percentile (the paper's "99 percentile Hausdorff"), and
  coverage: the fraction of the CT surface with an SfM point within 1 mm.
* EM-tracked reference frames: 10 % of the localized frames are fiducials that fix the rigid
  tracker -> CT transform; the camera-centre error is measured on the other 90 % (targets).
* Poses against known ground truth (synthetic data): camera-centre error statistics.

Distances are in mm; the mesh is the CT wall in mm (open3d ray casting for point -> triangle
distances, a k-d tree on the SfM points for coverage).
"""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from calyxcheck.registration import apply_similarity, raycasting_scene, sample_surface, umeyama

logger = logging.getLogger(__name__)

COVERAGE_RADIUS_MM = 1.0     # the paper's correspondence radius for coverage


def _points(a: np.ndarray, name: str, min_n: int = 1) -> np.ndarray:
    a = np.asarray(a, float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < min_n:
        raise ValueError(f"{name} must be (n, 3) with n >= {min_n}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return a


def surface_distances(points: np.ndarray, mesh_vertices: np.ndarray,
                      mesh_faces: np.ndarray) -> np.ndarray:
    """Unsigned distance of each point to a triangle mesh.

    Parameters
    ----------
    points : (n, 3) float, mm
    mesh_vertices : (m, 3) float, mm
    mesh_faces : (k, 3) int

    Returns
    -------
    (n,) float, mm
    """
    points = _points(points, "points")
    scene = raycasting_scene(mesh_vertices, mesh_faces)
    # float32 inside open3d: ~6e-5 mm resolution at 500 mm from the origin, ample here
    q = o3d.core.Tensor(points.astype(np.float32))
    return scene.compute_distance(q).numpy().astype(float)


def reconstruction_accuracy(points_ct: np.ndarray, mesh_vertices: np.ndarray,
                            mesh_faces: np.ndarray, n_surface_samples: int = 200_000,
                            seed: int = 0) -> dict:
    """The paper's reconstruction metrics of a registered SfM cloud against the CT wall.

    Parameters
    ----------
    points_ct : (n, 3) float
        SfM points mapped into CT by the registration, mm.
    mesh_vertices : (m, 3) float, mm
    mesh_faces : (k, 3) int
    n_surface_samples : int
        Points sampled uniformly (by area) on the mesh for coverage.
    seed : int
        Seeds the surface sampling.

    Returns
    -------
    dict
        ``n_points``; ``chamfer_mean_mm``, ``chamfer_std_mm`` (one-sided, SfM point -> mesh);
        ``hausdorff99_mm`` (99th percentile of those distances); ``coverage_1mm`` (fraction of
        surface samples with an SfM point within 1 mm, 0–1).
    """
    points_ct = _points(points_ct, "points_ct")
    d = surface_distances(points_ct, mesh_vertices, mesh_faces)
    samples = sample_surface(mesh_vertices, mesh_faces, int(n_surface_samples),
                             np.random.default_rng(seed))
    nearest, _ = cKDTree(points_ct).query(samples, k=1, distance_upper_bound=COVERAGE_RADIUS_MM)
    out = {
        "n_points": int(len(points_ct)),
        "chamfer_mean_mm": float(d.mean()),
        "chamfer_std_mm": float(d.std()),
        "hausdorff99_mm": float(np.percentile(d, 99.0)),
        "coverage_1mm": float(np.mean(np.isfinite(nearest))),
    }
    logger.info("reconstruction: %d points, chamfer %.3f ± %.3f mm, Hausdorff99 %.3f mm, "
                "coverage %.1f %%", out["n_points"], out["chamfer_mean_mm"],
                out["chamfer_std_mm"], out["hausdorff99_mm"], 100.0 * out["coverage_1mm"])
    return out


def fit_rigid_from_fiducials(src: np.ndarray, dst: np.ndarray, inlier_mm: float = 3.0,
                             n_iterations: int = 500,
                             seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transform ``dst ≈ R src + t`` from fiducial pairs, robust to a few bad pairs.

    RANSAC over minimal 3-point sets picks the largest consensus within ``inlier_mm``; the
    transform is then the least-squares (Umeyama, no scale) fit to that consensus. The paper
    registers the SfM and EM frames "robustly": a mislocalized fiducial frame must not tilt the
    whole transform.

    Parameters
    ----------
    src, dst : (n, 3) float, mm
        Corresponding points, n >= 3 (e.g. EM sensor positions and SfM camera centres in CT).
    inlier_mm : float
        Consensus radius; set it above the expected noise of the pairs.
    n_iterations : int
        RANSAC samples; 0 fits all pairs by least squares.
    seed : int

    Returns
    -------
    T : (4, 4) float
        dst_from_src rigid transform.
    inliers : (n,) bool
        The pairs the final fit used.
    """
    src = _points(src, "src", 3)
    dst = _points(dst, "dst", 3)
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must pair up, got {src.shape} and {dst.shape}")
    rng = np.random.default_rng(seed)
    best = np.ones(len(src), bool)
    if n_iterations > 0 and len(src) > 3:
        best_count = -1
        for _ in range(n_iterations):
            idx = rng.choice(len(src), 3, replace=False)
            try:
                T = umeyama(src[idx], dst[idx], with_scale=False)
            except ValueError:  # a collinear sample
                continue
            inl = np.linalg.norm(apply_similarity(T, src) - dst, axis=1) <= inlier_mm
            if inl.sum() > best_count:
                best, best_count = inl, int(inl.sum())
        if best_count < 3:
            raise ValueError(f"no 3 fiducial pairs agree within {inlier_mm} mm")
    T = umeyama(src[best], dst[best], with_scale=False)
    # one least-squares pass over the consensus of the refitted transform
    inl = np.linalg.norm(apply_similarity(T, src) - dst, axis=1) <= inlier_mm
    if n_iterations > 0 and inl.sum() >= 3:
        best = inl
        T = umeyama(src[best], dst[best], with_scale=False)
    return T, best


def fiducial_indices(n: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``fraction`` of ``n`` frames (at least 3), one drawn at random from each of
    equal consecutive blocks, so the fiducials are spread evenly over the video."""
    k = min(n, max(3, int(round(fraction * n))))
    edges = np.linspace(0, n, k + 1)
    lo, hi = np.ceil(edges[:-1]).astype(int), np.ceil(edges[1:]).astype(int)
    return lo + (rng.random(k) * (hi - lo)).astype(int)


def em_pose_error(sfm_centres_ct: np.ndarray, em_positions_tracker: np.ndarray,
                  fiducial_fraction: float = 0.1, seed: int = 0, inlier_mm: float = 3.0) -> dict:
    """Camera-centre error of SfM-localized frames against EM tracking (the paper's protocol).

    Parameters
    ----------
    sfm_centres_ct : (n, 3) float
        Camera centres of the localized frames, CT mm.
    em_positions_tracker : (n, 3) float
        EM sensor positions of the same frames, tracker mm.
    fiducial_fraction : float
        Share of the frames used as fiducials for the tracker -> CT transform.
    seed : int
        Seeds which frame of each block is the fiducial and the RANSAC.
    inlier_mm : float
        RANSAC consensus radius of the fiducial fit.

    Returns
    -------
    dict
        ``mean_mm``, ``std_mm``, ``median_mm`` of the target frames' errors,
        ``outlier_fraction`` (the share of them farther than ``inlier_mm``: a misplaced piece
        of the model shows there even when the mean stays small), ``n_fiducials``,
        ``n_targets``, ``n_fiducial_inliers``.
    """
    sfm = _points(sfm_centres_ct, "sfm_centres_ct", 4)
    em = _points(em_positions_tracker, "em_positions_tracker", 4)
    if sfm.shape != em.shape:
        raise ValueError(f"SfM and EM positions must pair up, got {sfm.shape} and {em.shape}")
    if not 0.0 < fiducial_fraction < 1.0:
        raise ValueError(f"fiducial_fraction must be in (0, 1), got {fiducial_fraction}")
    rng = np.random.default_rng(seed)
    fid = fiducial_indices(len(sfm), fiducial_fraction, rng)
    target = np.ones(len(sfm), bool)
    target[fid] = False
    if not target.any():
        raise ValueError(f"no target frames left after {len(fid)} fiducials of {len(sfm)}")
    T, inl = fit_rigid_from_fiducials(em[fid], sfm[fid], inlier_mm=inlier_mm,
                                      seed=int(rng.integers(2**31)))
    err = np.linalg.norm(apply_similarity(T, em[target]) - sfm[target], axis=1)
    out = {
        "mean_mm": float(err.mean()),
        "std_mm": float(err.std()),
        "median_mm": float(np.median(err)),
        "outlier_fraction": float(np.mean(err > inlier_mm)),
        "n_fiducials": int(len(fid)),
        "n_targets": int(target.sum()),
        "n_fiducial_inliers": int(inl.sum()),
    }
    logger.info("EM pose error: %.3f ± %.3f mm (median %.3f) over %d targets, %d fiducials",
                out["mean_mm"], out["std_mm"], out["median_mm"], out["n_targets"],
                out["n_fiducials"])
    return out


def pose_error(est_centres: np.ndarray, gt_centres: np.ndarray, far_mm: float = 3.0) -> dict:
    """Camera-centre error statistics against ground truth in the same frame.

    Parameters
    ----------
    est_centres, gt_centres : (n, 3) float, mm
    far_mm : float
        ``far_fraction`` counts the centres more than this far off (a misplaced stretch hides
        in a small mean: demo seed 8 phantom A's ref2, 57 of 657 keyframes 3-34 mm off, mean
        1.3 mm).

    Returns
    -------
    dict
        ``mean_mm``, ``median_mm``, ``p90_mm``, ``max_mm``, ``far_fraction``, ``n``.
    """
    est = _points(est_centres, "est_centres")
    gt = _points(gt_centres, "gt_centres")
    if est.shape != gt.shape:
        raise ValueError(f"estimated and true centres must pair up, got {est.shape} and {gt.shape}")
    err = np.linalg.norm(est - gt, axis=1)
    return {
        "mean_mm": float(err.mean()),
        "median_mm": float(np.median(err)),
        "p90_mm": float(np.percentile(err, 90.0)),
        "max_mm": float(err.max()),
        "far_fraction": float(np.mean(err > far_mm)),
        "n": int(len(err)),
    }
