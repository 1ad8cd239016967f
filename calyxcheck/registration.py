"""Stage "registration": the SfM reference point cloud -> the CT wall mesh, as a similarity.

SfM recovers the scene up to a similarity (rotation, translation and an unknown scale), so the
transform sought is ``x_ct = s R x_sfm + t`` with ``x_ct`` in CT millimetres. The paper
initialises ICP by hand; here the initialisation is automatic unless the configuration gives a
manual one:

1. statistical outlier removal on the SfM cloud (SfM clouds carry floaters that would bias every
   moment-based estimate below);
2. a first scale from the principal spreads of the cloud against those of the mesh *surface*
   (both density-equalised, because the cloud is a subset of the wall, never of the volume),
   tried at a few factors around it;
3. rotation hypotheses from the principal axes: every signed permutation that is a proper
   rotation, plus rolls about the long axis (a kidney's two shorter spreads are close, so their
   axes are unreliable), and optionally FPFH + RANSAC global registration on the pre-scaled
   clouds (FPFH is not scale-invariant);
4. every hypothesis refined by scaled point-to-point ICP, coarse to fine; the best few of a cheap
   screening on coarse clouds are refined on the full-resolution ones. A hypothesis whose scale
   runs away is dropped: scaled ICP can shrink the cloud onto a patch of wall, where every
   residual is ~0;
5. the winner is the one whose points lie on the wall and not outside the lumen (the camera saw
   the wall from inside): median absolute surface distance plus a penalty on the fraction of
   points clearly outside the mesh;
6. only if that winner is not convincing (not acceptable, below, or with a fitness under
   ``confident_fitness``), 60 more rotations from a uniform grid: a cloud of part of the
   collecting system can have principal axes far from the whole mesh's.

The result is accepted only if enough points end on the surface (``min_fitness``) with a small
enough residual (``max_rmse_mm``) and few clearly outside the lumen (``max_outside_fraction``);
otherwise :class:`RegistrationError` names the numbers, since every later stage would silently
inherit a wrong transform.

The mesh must be watertight (inside/outside is decided by ray parity); CT meshes from marching
cubes of a label volume are.
"""

from __future__ import annotations

import itertools
import logging
import math
import time

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .io import merge_conf

logger = logging.getLogger(__name__)

DEFAULT_CONF = {
    "inlier_mm": 1.0,              # a point this close to the wall counts as an inlier (fitness)
    "min_fitness": 0.6,            # fail below this fraction of SfM points on the wall
    "max_rmse_mm": 1.5,            # fail above this RMS distance of the inliers to the wall
    "max_outside_fraction": 0.15,  # fail above this fraction of points clearly outside the lumen
    "sor_neighbors": 20,           # statistical outlier removal: neighbours per point
    "sor_std_ratio": 2.0,          # ... and the cut in standard deviations of their mean distance
    "n_scale_trials": 3,           # first-guess scales tried per rotation (odd: includes the guess)
    "scale_trial_ratio": 1.25,     # the extreme trial scales are the guess times/over this
    "roll_step_deg": 30.0,         # rolls about the long principal axis tried at this step
    "use_fpfh": True,              # add FPFH + RANSAC global registrations as hypotheses
    "fallback_grid": True,         # if those give no confident fit, try 60 grid rotations too
    "confident_fitness": 0.85,     # ... confident: acceptable and at least this fitness
    "fpfh_voxel_mm": 2.0,          # voxel of the clouds FPFH is computed on (after pre-scaling)
    "ransac_iterations": 100000,   # RANSAC iterations of the FPFH registration
    "voxel_mm": 0.5,               # SfM cloud voxel for the final ICP and the selection score
                                   # (coarser thinning over-weights the noise tails: more
                                   # scale shrinkage, -0.8 % instead of -0.4 % at 0.5 mm noise)
    "coarse_voxel_mm": 2.5,        # SfM cloud voxel for screening the hypotheses
    "target_spacing_mm": 0.4,      # spacing of the mesh surface samples ICP matches against
    "icp_distances_mm": [8.0, 4.0, 2.0, 1.0],  # coarse-to-fine ICP correspondence cut-offs
    "icp_iterations": 30,          # ICP iterations per cut-off (at most)
    "icp_tolerance": 1e-6,         # ... stopping earlier at this relative change of fit and RMSE
    "max_scale_change": 1.6,       # ICP may move the scale this factor from the trial scale
    "n_refine": 3,                 # screened hypotheses refined at full resolution
    "outside_margin_mm": 1.5,      # a point this far outside the mesh is clearly outside
    "outside_weight_mm": 10.0,     # score penalty (mm) per unit fraction of outside points
    "refine": True,                # refine a manual initialisation by ICP (False: use it as is)
}


class RegistrationError(ValueError):
    """The SfM cloud cannot be registered to the mesh well enough to be trusted."""


# ---------------------------------------------------------------------- similarity helpers
def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """Least-squares similarity (or rigid) transform taking ``src`` onto ``dst`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : (n, 3) float
        Corresponding points, n >= 3 and not collinear.
    with_scale : bool
        Estimate a scale; otherwise the transform is rigid.

    Returns
    -------
    (4, 4) float
        ``T`` with ``dst ≈ s R src + t``; the top-left block is ``s R``.

    Raises
    ------
    ValueError
        Fewer than 3 pairs, mismatched shapes, or degenerate (collinear or coincident) points.
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two (n, 3) arrays of equal shape, got {src.shape} "
                         f"and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got {len(src)}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, d, Vt = np.linalg.svd(cov)
    var_s = float(np.mean(np.sum(xs * xs, axis=1)))
    # rank < 2 leaves the rotation about the common line undetermined
    if var_s <= 0.0 or d[1] <= 1e-12 * max(d[0], 1e-300):
        raise ValueError("umeyama: the points are collinear or coincident")
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # the best orthogonal fit is a reflection
        S[2] = -1.0
    R = U @ np.diag(S) @ Vt
    s = float(np.sum(d * S) / var_s) if with_scale else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


def similarity_parts(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Split a (4, 4) similarity into scale, (3, 3) rotation and (3,) translation.

    Raises
    ------
    ValueError
        If ``T`` is not a similarity with a positive scale and a proper rotation.
    """
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"a similarity transform must be a finite (4, 4) matrix, got {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"a similarity transform's last row must be 0 0 0 1, got {T[3]}")
    M = T[:3, :3]
    det = np.linalg.det(M)
    if det <= 0:
        raise ValueError(f"a similarity transform needs a proper rotation and positive scale "
                         f"(det = {det:.3g})")
    s = det ** (1.0 / 3.0)
    R = M / s
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4):
        raise ValueError("the (3, 3) block is not a scaled rotation (shear or anisotropic scale)")
    return s, R, T[:3, 3].copy()


def apply_similarity(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (n, 3) points by a (4, 4) similarity or rigid transform: ``s R p + t`` per row."""
    T = np.asarray(T, float)
    return np.asarray(points, float) @ T[:3, :3].T + T[:3, 3]


def transform_cam_from_world(R: np.ndarray, t: np.ndarray,
                             T_ct_from_sfm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-from-SfM pose(s) -> camera-from-CT pose(s) in CT millimetres.

    With ``x_ct = s R_T x_sfm + t_T`` and ``x_cam = R x_sfm + t`` (SfM units), the camera frame is
    rescaled to mm (``s x_cam``, which projects to the same pixels), so
    ``R' = R R_T^T`` and ``t' = s t - R' t_T``; the camera centre maps as a point.

    Parameters
    ----------
    R : (..., 3, 3) float
        cam_from_sfm rotations.
    t : (..., 3) float
        cam_from_sfm translations, SfM units.
    T_ct_from_sfm : (4, 4) float
        The registration's similarity.

    Returns
    -------
    R_cam_from_ct : (..., 3, 3) float
    t_cam_from_ct : (..., 3) float, mm
    """
    s, R_T, t_T = similarity_parts(T_ct_from_sfm)
    R_new = np.einsum("...ij,kj->...ik", np.asarray(R, float), R_T)
    t_new = s * np.asarray(t, float) - np.einsum("...ij,j->...i", R_new, t_T)
    return R_new, t_new


# ---------------------------------------------------------------------- the mesh side
def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly distributed over a triangle mesh's surface (area-weighted)."""
    tri = np.asarray(vertices, float)[np.asarray(faces, np.int64)]          # (k, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0                     # fold the unit square onto the triangle
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    a = tri[face]
    return a[:, 0] + u[:, None] * (a[:, 1] - a[:, 0]) + v[:, None] * (a[:, 2] - a[:, 0])


def mesh_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Surface area of a triangle mesh, in squared units of ``vertices``."""
    tri = np.asarray(vertices, float)[np.asarray(faces, np.int64)]
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                      axis=1).sum())


def raycasting_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """An open3d ray-casting scene of one triangle mesh, for distance and inside queries."""
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices, np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


class _Surface:
    """The CT wall as registration needs it: distance queries and surface sample clouds."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, conf: dict,
                 rng: np.random.Generator):
        vertices = np.asarray(vertices, float)
        faces = np.asarray(faces, np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 \
                or len(faces) == 0:
            raise ValueError(f"mesh must be (m, 3) vertices and (k, 3) faces, got {vertices.shape} "
                             f"and {faces.shape}")
        self.scene = raycasting_scene(vertices, faces)
        n = int(math.ceil(mesh_area(vertices, faces) / conf["target_spacing_mm"] ** 2))
        self.samples = sample_surface(vertices, faces, n, rng)
        self.fine = _pcd(self.samples)
        # twice as dense as the coarse source cloud, so that nearest-sample distances measure the
        # distance to the wall rather than the sampling
        self.coarse = _pcd(voxel_subsample(self.samples, conf["coarse_voxel_mm"] / 2.0))
        self.centre, self.axes, self.spreads = _principal_axes(
            voxel_subsample(self.samples, conf["voxel_mm"]))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(n,) signed distance to the wall, mm; negative inside the lumen."""
        q = o3d.core.Tensor(np.asarray(points, np.float32))
        return self.scene.compute_signed_distance(q).numpy().astype(float)


def voxel_subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(k, 3) one of the given points per occupied voxel of side ``voxel``.

    Unlike open3d's ``voxel_down_sample``, which averages, this keeps points on the surface:
    averaging the points of a voxel that straddles a curved 2–3 mm lumen moves them into the
    lumen, and scaled ICP then shrinks the cloud to match.
    """
    points = np.asarray(points, float)
    key = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return points[np.sort(first)]


def _pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))


def _principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid (3,), axes as the columns of a proper rotation (3, 3), and spreads (3,): the
    standard deviations along the axes, descending."""
    c = points.mean(axis=0)
    w, V = np.linalg.eigh(np.cov((points - c).T))
    order = np.argsort(w)[::-1]
    w, V = w[order], V[:, order]
    if np.linalg.det(V) < 0:
        V[:, 2] *= -1.0
    return c, V, np.sqrt(np.maximum(w, 0.0))


# ---------------------------------------------------------------------- hypotheses
def _rotation_hypotheses(axes_src: np.ndarray, axes_dst: np.ndarray,
                         roll_step_deg: float) -> list[np.ndarray]:
    """Rotations taking the source principal frame onto the target's.

    Every signed permutation with determinant +1 (24) plus, for both signs of the long axis,
    rolls about it every ``roll_step_deg``; duplicates (within 1°) are dropped.
    """
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[np.arange(3), perm] = signs
            if np.linalg.det(M) > 0:
                mats.append(M)
    for theta in np.radians(np.arange(0.0, 360.0, roll_step_deg)):
        c, s = np.cos(theta), np.sin(theta)
        mats.append(np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]]))
        mats.append(np.array([[-1.0, 0, 0], [0, c, s], [0, s, -c]]))  # long axis flipped
    out: list[np.ndarray] = []
    for M in mats:
        R = axes_dst @ M @ axes_src.T
        if all(np.trace(R.T @ Q) < 1.0 + 2.0 * np.cos(np.radians(1.0)) for Q in out):
            out.append(R)
    return out


def _fpfh(points: np.ndarray, voxel: float):
    """Voxel-subsampled cloud with estimated normals, and its FPFH features."""
    down = _pcd(voxel_subsample(points, voxel))
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100))
    return down, feat


def _fpfh_hypotheses(src: np.ndarray, surface: _Surface, conf: dict,
                     seed: int) -> list[tuple[str, np.ndarray]]:
    """Global FPFH + RANSAC registrations of the pre-scaled source onto the surface samples."""
    voxel = conf["fpfh_voxel_mm"]
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    src_down, src_feat = _fpfh(src, voxel)
    dst_down, dst_feat = _fpfh(surface.samples, voxel)
    out = []
    # the pre-scaling is only a first guess, so RANSAC may adjust the scale as well
    for with_scaling in (False, True):
        res = reg.registration_ransac_based_on_feature_matching(
            src_down, dst_down, src_feat, dst_feat, mutual_filter=True,
            max_correspondence_distance=1.5 * voxel,
            estimation_method=reg.TransformationEstimationPointToPoint(with_scaling=with_scaling),
            ransac_n=3,
            checkers=[reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                      reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            criteria=reg.RANSACConvergenceCriteria(conf["ransac_iterations"], 0.999))
        T = np.asarray(res.transformation)
        if res.fitness > 0 and np.linalg.det(T[:3, :3]) > 0:
            out.append((f"fpfh-ransac{'-scaled' if with_scaling else ''}", T))
    return out


# ---------------------------------------------------------------------- ICP and scoring
def _scaled_icp(src: o3d.geometry.PointCloud, dst: o3d.geometry.PointCloud, init: np.ndarray,
                conf: dict, s_ref: float = 1.0) -> np.ndarray | None:
    """Scaled point-to-point ICP through the coarse-to-fine cut-offs; (4, 4) src -> dst.

    Returns None if the scale leaves ``max_scale_change`` of ``s_ref`` (the hypothesis' trial
    scale; ``src`` is already roughly in mm): scaled ICP has a degenerate optimum where the cloud
    shrinks onto a patch of wall (every residual ~0), and a partial shrink lands on a wrong fit
    with a plausible fitness. ``s_ref`` stays the trial scale through screening and refinement,
    so that the two cannot each shrink by the allowed factor.
    """
    reg = o3d.pipelines.registration
    est = reg.TransformationEstimationPointToPoint(with_scaling=True)
    tol = float(conf["icp_tolerance"])
    crit = reg.ICPConvergenceCriteria(relative_fitness=tol, relative_rmse=tol,
                                      max_iteration=int(conf["icp_iterations"]))
    T = np.asarray(init, float)
    log_bound = math.log(float(conf["max_scale_change"]))
    for d in conf["icp_distances_mm"]:
        res = reg.registration_icp(src, dst, float(d), T, est, crit)
        if res.fitness == 0.0:  # nothing within the cut-off: keep the last estimate
            break
        T = np.asarray(res.transformation)
        det = np.linalg.det(T[:3, :3])
        if not det > 0 or abs(math.log(det) / 3.0 - math.log(s_ref)) > log_bound:
            return None
    return T


def _score(surface: _Surface, points_ct: np.ndarray, conf: dict) -> float:
    """Selection score, mm (lower is better): the points must lie on the wall, inside the lumen."""
    d = surface.signed_distance(points_ct)
    outside = float(np.mean(d > conf["outside_margin_mm"]))
    return float(np.median(np.abs(d))) + conf["outside_weight_mm"] * outside


def _remove_outliers(points: np.ndarray, conf: dict) -> np.ndarray:
    pcd = _pcd(points)
    _, keep = pcd.remove_statistical_outlier(int(conf["sor_neighbors"]),
                                             float(conf["sor_std_ratio"]))
    return points[np.asarray(keep, np.int64)]


def _prescale(points: np.ndarray, surface: _Surface, conf: dict) -> tuple[np.ndarray, np.ndarray]:
    """First similarity guess (4, 4) sfm -> ct from principal spreads, and the source's axes.

    The spreads are measured on voxel-equalised clouds so that where the camera dwelt (dense SfM
    points) does not weigh more than where it passed; the cloud is first normalised by its RMS
    radius so that one relative voxel size serves any SfM scale.
    """
    c = points.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum((points - c) ** 2, axis=1))))
    if not rms > 0:
        raise RegistrationError("the SfM cloud has no extent (all points coincide)")
    unit = (points - c) / rms
    ref_mm = float(np.sqrt(np.sum(surface.spreads ** 2)))
    # the voxel, in units of the RMS radius, that corresponds to voxel_mm on the mesh
    equal = voxel_subsample(unit, conf["voxel_mm"] / ref_mm)
    c_eq, axes, spreads = _principal_axes(equal)
    s0 = ref_mm / float(np.sqrt(np.sum(spreads ** 2)))
    T = np.eye(4)
    T[:3, :3] = (s0 / rms) * np.eye(3)
    T[:3, 3] = -(s0 / rms) * (c + rms * c_eq)    # equalised centroid to the origin, in mm
    return T, axes


def _grid_rotations(axes_src: np.ndarray, axes_dst: np.ndarray) -> list[np.ndarray]:
    """The 60 rotations of the icosahedral group between the principal frames: every rotation
    lies within 44° of one of them, inside scaled ICP's basin (about 30–45° here)."""
    return [axes_dst @ G @ axes_src.T for G in Rotation.create_group("I").as_matrix()]


def _best_hypothesis(hyps: list[tuple[str, np.ndarray, float]], coarse_pts: np.ndarray,
                     fine_pts: np.ndarray, surface: _Surface,
                     conf: dict) -> tuple[float, str, np.ndarray] | None:
    """Screen hypotheses (pre-scaled source -> CT) by ICP on the coarse clouds, refine the best
    ``n_refine`` on the fine ones; (score, name, (4, 4)) of the winner, None if all collapsed."""
    coarse, fine = _pcd(coarse_pts), _pcd(fine_pts)
    screened = []
    for name, H, s_ref in hyps:
        H = _scaled_icp(coarse, surface.coarse, H, conf, s_ref)
        if H is not None:
            score = _score(surface, apply_similarity(H, coarse_pts), conf)
            screened.append((score, name, H, s_ref))
    screened.sort(key=lambda x: x[0])
    logger.debug("%d of %d hypotheses kept their scale; best: %s", len(screened), len(hyps),
                 ", ".join(f"{name} {score:.3f} mm" for score, name, _, _ in screened[:5]))
    best, n_refined = None, 0
    for _, name, H, s_ref in screened:
        if n_refined == int(conf["n_refine"]):
            break
        H = _scaled_icp(fine, surface.fine, H, conf, s_ref)
        if H is None:
            continue
        n_refined += 1
        score = _score(surface, apply_similarity(H, fine_pts), conf)
        if best is None or score < best[0]:
            best = (score, name, H)
    return best


def _auto_initial(points: np.ndarray, all_points: np.ndarray, surface: _Surface, conf: dict,
                  seed: int) -> tuple[np.ndarray, str, int]:
    """Best similarity (4, 4) sfm -> ct, the winning hypothesis' name, and how many hypotheses
    were tried.

    ``points`` are the outlier-filtered SfM points the estimate uses; ``all_points`` decide, as
    the final acceptance does, whether the principal-axis and FPFH hypotheses gave a convincing
    fit or the rotation grid is needed too (when the cloud covers only part of the mesh its
    principal axes can be far from the mesh's).
    """
    S0, axes_src = _prescale(points, surface, conf)
    pre = apply_similarity(S0, points)                       # roughly mm, centred at 0
    coarse_pts = voxel_subsample(pre, conf["coarse_voxel_mm"])
    fine_pts = voxel_subsample(pre, conf["voxel_mm"])

    n = int(conf["n_scale_trials"])
    r = math.log(float(conf["scale_trial_ratio"]))
    factors = np.exp(np.linspace(-r, r, n)) if n > 1 else np.ones(1)

    def around(prefix: str, rotations: list[np.ndarray]) -> list[tuple[str, np.ndarray, float]]:
        out = []
        for i, R in enumerate(rotations):
            for f in factors:
                H = np.eye(4)
                H[:3, :3] = f * R
                H[:3, 3] = surface.centre
                out.append((f"{prefix}-{i}-x{f:.2f}", H, float(f)))
        return out

    first = around("pca", _rotation_hypotheses(axes_src, surface.axes, conf["roll_step_deg"]))
    if conf["use_fpfh"]:
        first += [(name, H, 1.0) for name, H in _fpfh_hypotheses(pre, surface, conf, seed)]
    rounds = [first]
    if conf["fallback_grid"]:
        rounds.append(around("grid", _grid_rotations(axes_src, surface.axes)))

    best, n_tried = None, 0
    for k, hyps in enumerate(rounds):
        if k > 0:
            logger.info("no confident fit from the principal axes; trying %d more hypotheses "
                        "from a rotation grid", len(hyps))
        n_tried += len(hyps)
        found = _best_hypothesis(hyps, coarse_pts, fine_pts, surface, conf)
        if found is not None and (best is None or found[0] < best[0]):
            best = found
        if best is not None:
            q = _quality(surface, best[2] @ S0, all_points, conf)
            if _acceptable(q, conf) and q["fitness"] >= conf["confident_fitness"]:
                break
    if best is None:
        raise RegistrationError(f"scaled ICP changed the scale by more than a factor "
                                f"{conf['max_scale_change']} from all {n_tried} initial "
                                "hypotheses (fitness not computed): the cloud does not fit the "
                                "mesh")
    return best[2] @ S0, best[1], n_tried


def _quality(surface: _Surface, T: np.ndarray, points: np.ndarray, conf: dict) -> dict:
    """Acceptance numbers of the similarity ``T`` (ct_from_sfm) over (n, 3) SfM points."""
    d = surface.signed_distance(apply_similarity(T, points))
    inlier = np.abs(d) <= conf["inlier_mm"]
    return {
        "fitness": float(np.mean(inlier)),
        "inlier_rmse_mm": float(np.sqrt(np.mean(d[inlier] ** 2))) if inlier.any() else math.inf,
        "median_distance_mm": float(np.median(np.abs(d))),
        "outside_fraction": float(np.mean(d > conf["outside_margin_mm"])),
    }


def _acceptable(q: dict, conf: dict) -> bool:
    return (q["fitness"] >= conf["min_fitness"] and q["inlier_rmse_mm"] <= conf["max_rmse_mm"]
            and q["outside_fraction"] <= conf["max_outside_fraction"])


# ---------------------------------------------------------------------- the stage
def register_to_mesh(points_sfm: np.ndarray, mesh_vertices: np.ndarray, mesh_faces: np.ndarray,
                     conf: dict | None = None, initial: np.ndarray | None = None,
                     landmarks: tuple[np.ndarray, np.ndarray] | None = None,
                     seed: int = 0) -> dict:
    """Register an SfM point cloud to a CT wall mesh as a similarity transform.

    Parameters
    ----------
    points_sfm : (n, 3) float
        SfM points, arbitrary units and frame.
    mesh_vertices : (m, 3) float
        CT wall mesh vertices, mm; the mesh must be watertight.
    mesh_faces : (k, 3) int
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF`; unknown keys are an error.
    initial : (4, 4) float, optional
        Manual similarity ct_from_sfm used instead of the automatic initialisation.
    landmarks : ((p, 3), (p, 3)) float, optional
        Manual initialisation from p >= 3 corresponding points (SfM, CT mm), fitted by
        :func:`umeyama`. At most one of ``initial`` and ``landmarks``.
    seed : int
        Seeds the surface sampling and RANSAC; the result is deterministic given it.

    Returns
    -------
    dict
        ``ct_from_sfm`` ((4, 4) nested list, ``s R | t``), ``scale``, ``fitness`` (fraction of all
        input points within ``inlier_mm`` of the wall), ``inlier_rmse_mm``, ``median_distance_mm``,
        ``outside_fraction`` (of all points, beyond ``outside_margin_mm`` outside the lumen),
        ``score`` (the selection score over the points used, mm: median absolute distance plus
        ``outside_weight_mm`` times the outside fraction), ``method`` (``auto`` |
        ``manual-matrix`` | ``manual-landmarks``), ``initialisation`` (the winning automatic
        hypothesis, e.g. ``pca-3-x1.00`` or ``fpfh-ransac``; else the method), ``refined``,
        ``n_points``, ``n_points_used`` (after outlier removal; manual methods use all),
        ``hypotheses_tried``, ``runtime_s``.

    Raises
    ------
    RegistrationError
        If the fitness is below ``min_fitness`` or the inlier RMSE above ``max_rmse_mm``.
    ValueError
        Malformed inputs or configuration.
    """
    t_start = time.perf_counter()
    conf = merge_conf(DEFAULT_CONF, conf, "registration")
    points = np.asarray(points_sfm, float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 10:
        raise ValueError(f"points_sfm must be (n, 3) with n >= 10, got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points_sfm contains NaN or infinite coordinates")
    if initial is not None and landmarks is not None:
        raise ValueError("give either a manual matrix or landmarks, not both")
    rng = np.random.default_rng(seed)
    surface = _Surface(mesh_vertices, mesh_faces, conf, rng)

    if initial is not None or landmarks is not None:
        if initial is not None:
            method = "manual-matrix"
            T0 = np.asarray(initial, float)
            similarity_parts(T0)  # validates
        else:
            method = "manual-landmarks"
            src, dst = (np.asarray(a, float) for a in landmarks)
            T0 = umeyama(src, dst, with_scale=True)
        used = points
        T = T0
        if conf["refine"]:
            mapped = _pcd(voxel_subsample(apply_similarity(T0, points), conf["voxel_mm"]))
            H = _scaled_icp(mapped, surface.fine, np.eye(4), conf)
            if H is None:
                raise RegistrationError(
                    f"scaled ICP from the {method} initialisation changed the scale by more than "
                    f"a factor {conf['max_scale_change']} (fitness undefined): the "
                    "initialisation is too far off")
            T = H @ T0
        n_tried = 1
        initialisation = method
    else:
        method = "auto"
        used = _remove_outliers(points, conf)
        if len(used) < 10:
            raise RegistrationError(f"only {len(used)} of {len(points)} SfM points survive "
                                    "outlier removal")
        T, initialisation, n_tried = _auto_initial(used, points, surface, conf, seed)

    scale, _, _ = similarity_parts(T)
    q = _quality(surface, T, points, conf)
    out = {
        "ct_from_sfm": T.tolist(),
        "scale": float(scale),
        **q,
        "score": _score(surface, apply_similarity(T, used), conf),
        "method": method,
        "initialisation": initialisation,
        "refined": bool(method == "auto" or conf["refine"]),
        "n_points": int(len(points)),
        "n_points_used": int(len(used)),
        "hypotheses_tried": int(n_tried),
        "runtime_s": time.perf_counter() - t_start,
    }
    logger.info("registration (%s, from %s): scale %.5g, fitness %.3f, inlier RMSE %.3f mm, "
                "outside %.3f, score %.3f mm, %d hypotheses, %.1f s", method, initialisation,
                scale, q["fitness"], q["inlier_rmse_mm"], q["outside_fraction"], out["score"],
                n_tried, out["runtime_s"])
    if not _acceptable(q, conf):
        raise RegistrationError(
            f"registration ({method}) is not trustworthy: fitness {q['fitness']:.3f} (need >= "
            f"{conf['min_fitness']}) of points within {conf['inlier_mm']} mm, inlier RMSE "
            f"{q['inlier_rmse_mm']:.3f} mm (need <= {conf['max_rmse_mm']} mm), "
            f"{q['outside_fraction']:.3f} "
            f"of points more than {conf['outside_margin_mm']} mm outside the lumen (need <= "
            f"{conf['max_outside_fraction']}), scale {scale:.5g}")
    return out
