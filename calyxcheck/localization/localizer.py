"""Every frame of a query video to a camera pose against a :class:`~.index.ReferenceIndex`:
features, candidates, matching, PnP, the optical-flow tracking between full localizations and
the per-frame filters (the steps 1-5 of :mod:`calyxcheck.localization`).

Units: millimetres and seconds; pixels follow OpenCV.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass

import cv2  # before pycolmap (see DESIGN.md)
import numpy as np
import pyarrow as pa
from scipy.spatial.transform import Rotation

from ..camera import Camera, camera_center, pose_to_qt
from ..features import (
    Features,
    decode_descriptors,
    encode_descriptors,
    make_extractor,
    make_matcher,
    normalized_keypoints,
    verify_pair,
)
from ..retrieval import top_k
from ..tables import POSES_SCHEMA, QT_COLUMNS
from ..threads import ordered_map, own_threads_only
from .filters import outside_mesh, poses_table, summarize, too_fast
from .index import ReferenceIndex
from .settings import ESSENTIAL_METHODS, InsideFn, LocalizationError, make_conf, META_KEY

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------- per frame
@dataclass
class _FrameResult:
    """One frame's pose (camera-from-CT R (3, 3), t (3,) mm) or the reason it has none, with
    the PnP inliers behind it: ``points`` (n, 2) float32 pixels (OpenCV convention) and their
    3D point ids ``point_ids`` (n,), which :meth:`_Localizer.track` follows into the next frame."""

    reason: str | None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    n_inliers: int = 0
    points: np.ndarray | None = None
    point_ids: np.ndarray | None = None


@dataclass
class _Track:
    """What tracking carries from one frame to the next: the (h, w) uint8 frame, its PnP
    inliers' pixels (n, 2) float32 and their 3D point ids (n,)."""

    grey: np.ndarray
    points: np.ndarray
    point_ids: np.ndarray


@dataclass
class _Extracted:
    """Step 1's output for one frame: the features, their descriptors after the uint8 round
    trip (n, d) float32, the seconds it took, and with NetVLAD the frame's (D,) float32 global
    descriptor (None with VLAD, which is computed from the descriptors in step 2)."""

    features: Features
    descriptors: np.ndarray
    seconds: float
    global_descriptor: np.ndarray | None = None
    grey: np.ndarray | None = None      # the frame, for a second extraction (full_min_inliers)


class _Localizer:
    """Per-frame steps 1-4 against one index (stateless between frames except the timers)."""

    def __init__(self, index: ReferenceIndex, camera: Camera, mask: np.ndarray | None, conf: dict):
        import pycolmap

        self.index, self.camera, self.conf = index, camera, conf
        self.mask = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8) * 255
        # the reference's extractor settings; for SIFT the query's own first octave, and the
        # full scale space (first octave -1) for the frames that come out weak from it
        fconf = dict(index.features_conf)
        self.full_extractor = None
        if fconf.get("type", "sift") == "sift":
            if int(conf["query_first_octave"]) == 0 and int(conf["full_min_inliers"]) > 0:
                self.full_extractor = make_extractor({**fconf, "first_octave": -1})
            fconf["first_octave"] = int(conf["query_first_octave"])
        self.extractor = make_extractor(fconf)
        self.fconf = self.extractor.conf
        self.matcher = make_matcher(self.fconf)
        self.pycolmap = pycolmap
        self.pnp_camera = pycolmap.Camera(model="OPENCV", width=camera.width, height=camera.height,
                                          params=camera.to_colmap_params())
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = float(conf["pnp_max_error_px"]) * camera.width / 256.0
        est.ransac.random_seed = int(conf["seed"])
        self.est_options = est
        self.ref_options = pycolmap.AbsolutePoseRefinementOptions()
        # undistorted normalized keypoints of the reference frames, computed when a frame is
        # first a candidate (the undistortion is fixed-point iteration, ~1.5 ms per call)
        self._ref_normalized: dict[int, np.ndarray] = {}
        self.netvlad = self._netvlad(index, conf)
        self.timings = dict.fromkeys(("features_s", "retrieval_s", "matching_s", "pnp_s",
                                      "tracking_s"), 0.0)
        self.n_candidates = self.n_survivors = self.n_retrievals = 0
        self.n_tracked = self.n_track_lost = 0
        self.n_full_scale = 0        # frames extracted again with the full scale space
        self._flow_win = (21, 21)
        self._flow_levels = 3
        # the feature mask, where tracked points must stay (None: the whole image)
        self._inside_mask = None if self.mask is None else self.mask > 0

    def _netvlad(self, index: ReferenceIndex, conf: dict):
        """The NetVLAD network of ``conf['netvlad_checkpoint']`` (None: VLAD), checked against
        what the index holds."""
        ckpt = conf["netvlad_checkpoint"]
        if ckpt is None:
            if index.retrieval != "vlad":
                raise LocalizationError(f"the index of {index.source} holds NetVLAD descriptors; "
                                        "localize.netvlad_checkpoint must name the network")
            return None
        if index.retrieval != "netvlad":
            raise LocalizationError(f"the index of {index.source} holds VLAD descriptors: build it "
                                    "with localize.netvlad_checkpoint set (the reference's "
                                    "keyframes.parquet must hold NetVLAD global_descriptor)")
        from ..netvlad import NetVLADDescriptor, NetVLADUnavailable

        try:
            # one torch thread per call, as ALIKED: extract runs in the feature worker threads
            net = NetVLADDescriptor(ckpt, device=str(self.fconf.get("device", "auto")),
                                    resize_px=conf["netvlad_resize_px"], num_threads=1)
        except (NetVLADUnavailable, ValueError) as e:
            raise LocalizationError(f"localize.netvlad_checkpoint: {e}") from e
        if net.dim != index.vlad.shape[1]:
            raise LocalizationError(
                f"localize.netvlad_checkpoint {ckpt} gives {net.dim}-D descriptors but the reference "
                f"{index.source} holds {index.vlad.shape[1]}-D ones (keyframes.parquet "
                "global_descriptor): it was built with another NetVLAD network; use the same "
                "checkpoint for reconstruct and localize")
        return net

    def extract(self, grey: np.ndarray, full: bool = False) -> _Extracted:
        """Step 1 alone (thread-safe: no state is touched), so it can run ahead of the rest;
        with NetVLAD, the frame's global descriptor too. ``full``: with the full scale space
        (the extractor for ``full_min_inliers``)."""
        t0 = time.perf_counter()
        grey = _as_grey(grey)
        q = (self.full_extractor if full else self.extractor)(grey, self.mask)
        # the same storage round trip as the reference's descriptors, so both sides match alike
        t = self.fconf["type"]
        q = Features(q.keypoints, q.scales, decode_descriptors(encode_descriptors(q.descriptors, t), t),
                     q.image_size)
        # NetVLAD here, in the worker threads (the model is only read), so its time is part of
        # features_s and retrieval_s is the similarity search alone; not for a frame that
        # fails on too few features before retrieval
        g = None
        if self.netvlad is not None and self.conf["retrieval_k"] > 0 \
                and len(q) >= self.conf["min_features"]:
            g = self.netvlad(grey, self.mask)
        return _Extracted(q, q.descriptors, time.perf_counter() - t0, g,
                          grey if self.full_extractor is not None and not full else None)

    def _retrieve(self, ex: _Extracted, qdesc: np.ndarray) -> list[int]:
        """Step 2's global retrieval: the top ``retrieval_k`` reference images of one frame."""
        if self.netvlad is None:
            g = self.index.vocabulary.vlad(qdesc)
        elif ex.global_descriptor is None:
            raise ValueError("NetVLAD retrieval needs the global descriptor of extract()")
        else:
            g = ex.global_descriptor
        return [int(i) for i in top_k(g[None], self.index.vlad, int(self.conf["retrieval_k"]))[0]]

    def __call__(self, grey: np.ndarray | _Extracted, prior_centre: np.ndarray | None) -> _FrameResult:
        """Steps 1-4 of one frame: ``grey`` (h, w) uint8, or its :meth:`extract` result.

        With ``query_first_octave`` 0, a frame that is not localized from those features, or
        has fewer than ``full_min_inliers`` PnP inliers, goes through steps 1-4 once more with
        the full scale space; the result with more inliers is kept."""
        ex = grey if isinstance(grey, _Extracted) else self.extract(grey)
        res = self._steps(ex, prior_centre)
        if self.full_extractor is None or ex.grey is None or \
                (res.reason is None and res.n_inliers >= int(self.conf["full_min_inliers"])):
            return res
        self.n_full_scale += 1
        again = self._steps(self.extract(ex.grey, full=True), prior_centre)
        if again.reason is None and (res.reason is not None or again.n_inliers > res.n_inliers):
            return again
        return res

    def _steps(self, ex: _Extracted, prior_centre: np.ndarray | None) -> _FrameResult:
        """Steps 2-4 of one frame from its step-1 result."""
        conf, index = self.conf, self.index
        q, qdesc = ex.features, ex.descriptors
        self.timings["features_s"] += ex.seconds
        t1 = time.perf_counter()
        if len(q) < conf["min_features"]:
            return _FrameResult("too_few_features")

        # the temporal prior first: next to the last accepted pose the reference frames almost
        # always survive, so max_survivors is reached before any retrieved frame is tried; the
        # global retrieval is then computed only when the prior's frames run out (the same
        # candidates in the same order as computing it up front, at a fraction of the cost)
        cand = [] if prior_centre is None else [int(i) for i in index.nearest(prior_centre, int(conf["prior_k"]))]
        retrieval_done = conf["retrieval_k"] <= 0
        self.timings["retrieval_s"] += time.perf_counter() - t1

        # steps 3-4: matching, the essential-matrix filter, and 2D-3D correspondences
        corr_q, corr_p, weight = [], [], []
        tried = 0
        q_norm = None
        t_retrieval = 0.0
        t2 = time.perf_counter()
        k = 0
        while True:
            if conf["max_survivors"] and len(corr_q) >= conf["max_survivors"]:
                break
            if k == len(cand):
                if retrieval_done:
                    break
                t_r = time.perf_counter()
                cand += [i for i in self._retrieve(ex, qdesc) if i not in cand]
                retrieval_done = True
                t_retrieval += time.perf_counter() - t_r
                continue
            i = cand[k]
            k += 1
            tried += 1
            ref, sel = index.features(i, bool(conf["triangulated_only"]))
            m = self.matcher(q, ref)
            m[:, 1] = sel[m[:, 1]]                  # back to the image's keypoint indices
            if len(m) < conf["min_inliers"]:
                continue
            if q_norm is None:
                q_norm = normalized_keypoints(self.camera, q.keypoints)
            if i not in self._ref_normalized:
                self._ref_normalized[i] = normalized_keypoints(index.camera, index.keypoints[i])
            inl, _, _, _ = verify_pair(q.keypoints, index.keypoints[i], m, self.camera,
                                       float(conf["ransac_px"]),
                                       normalized=(q_norm, self._ref_normalized[i]),
                                       pose=False, method=ESSENTIAL_METHODS[conf["essential_method"]],
                                       max_iters=int(conf["essential_max_iters"]))
            n_inl = int(inl.sum())
            if n_inl < conf["min_inliers"] or n_inl < conf["min_inlier_ratio"] * len(m):
                continue
            self.n_survivors += 1
            m = m[inl]
            pid = index.point3D_ids[i][m[:, 1]]
            has = pid >= 0
            corr_q.append(m[has, 0])
            corr_p.append(pid[has])
            weight.append(np.full(int(has.sum()), n_inl))
        self.n_candidates += tried
        self.n_retrievals += int(retrieval_done and conf["retrieval_k"] > 0)
        t3 = time.perf_counter()
        self.timings["matching_s"] += t3 - t2 - t_retrieval
        self.timings["retrieval_s"] += t_retrieval
        if not corr_q:
            return _FrameResult("no_retrieval_match")
        qi, pid = _dedupe(np.concatenate(corr_q), np.concatenate(corr_p), np.concatenate(weight))
        if len(qi) < max(conf["min_pnp_inliers"], 4):
            return _FrameResult("too_few_inliers", n_inliers=0)

        pts2d = q.keypoints[qi].astype(np.float64) + 0.5  # OpenCV -> COLMAP pixel convention
        pts3d = index.points(pid)
        try:
            res = self.pycolmap.estimate_and_refine_absolute_pose(
                pts2d, pts3d, self.pnp_camera, self.est_options, self.ref_options)
        except (RuntimeError, ValueError) as e:  # a degenerate configuration
            log.debug("PnP raised %s", e)
            res = None
        self.timings["pnp_s"] += time.perf_counter() - t3
        if res is None:
            return _FrameResult("pnp_failed")
        n = int(res["num_inliers"])
        if n < conf["min_pnp_inliers"] or n < conf["min_pnp_inlier_ratio"] * len(qi):
            return _FrameResult("too_few_inliers", n_inliers=n)
        R, t = _pose(res)
        if R is None:
            return _FrameResult("pnp_failed")
        keep = np.asarray(res["inlier_mask"], bool).reshape(-1)
        return _FrameResult(None, R, t, n, q.keypoints[qi][keep], pid[keep])

    # ------------------------------------------------------------------ tracking
    def flow_image(self, grey: np.ndarray) -> np.ndarray:
        """The (h, w) uint8 frame as optical flow sees it (:func:`contrast_normalized`, over
        4 px at 256 px width): the tip light brightens the wall as the scope comes closer,
        which raw Lucas-Kanade takes for motion (on 150 frames of a demo reference video,
        held-out seed 41 A ref2 at 256 px, 41 % of the tracks held on raw frames, 71 % after
        CLAHE, 83 % normalized)."""
        return contrast_normalized(grey, 4.0 * self.camera.width / 256.0)

    def start_track(self, res: _FrameResult, grey: np.ndarray) -> _Track | None:
        """The track to follow from an accepted frame, (h, w) uint8 ``grey`` (None when it
        has too few inliers)."""
        if res.points is None or len(res.points) < self.conf["min_pnp_inliers"]:
            return None
        keep = _spread(len(res.points), int(self.conf["track_max_points"]))
        return _Track(self.flow_image(grey), np.ascontiguousarray(res.points[keep], np.float32),
                      res.point_ids[keep])

    def track(self, track: _Track, grey: np.ndarray,
              predicted: tuple[np.ndarray, np.ndarray] | None = None,
              ) -> tuple[_FrameResult | None, _Track | None]:
        """Localize a frame, (h, w) uint8 ``grey``, by following ``track``'s points into it.

        ``predicted``: the frame's camera-from-CT pose (R (3, 3), t (3,) mm) predicted by
        :func:`predict_pose`; the flow then starts where it projects the points (a point it
        does not project into the image starts where it was). Without it, flow from the old
        positions tracked 19 % of 600 demo frames at 320 px instead of 48 %. Each point is followed by
        pyramidal Lucas-Kanade flow and back; it is kept when the flow succeeded both ways,
        lands inside the feature mask, and the backward flow ends within ``track_max_fb_px``
        of the start. PnP as in step 4 (same threshold, camera fixed) on the kept points and
        their 3D points gives the pose, accepted with ``min_pnp_inliers`` inliers (with
        ``query_first_octave`` 0, ``full_min_inliers``) that are
        ``min_pnp_inlier_ratio`` of the kept points and ``track_min_inlier_ratio`` of the
        points carried over. Returns (result, track for the next frame), or (None, None) when
        the track is lost: the frame then needs steps 1-4.
        """
        conf = self.conf
        t0 = time.perf_counter()
        try:
            grey = self.flow_image(grey)
            p0 = track.points.reshape(-1, 1, 2)
            guess = p0.copy()
            if predicted is not None:
                R, t = predicted
                uv = self.camera.project(self.index.points(track.point_ids) @ R.T + t)
                ok = self.camera.on_image(uv)
                guess[ok, 0] = uv[ok]
            flow = dict(winSize=self._flow_win, maxLevel=self._flow_levels,
                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(track.grey, grey, p0, guess.copy(), **flow)
            pb, st2, _ = cv2.calcOpticalFlowPyrLK(grey, track.grey, p1, p0.copy(), **flow)
            p1, pb = p1.reshape(-1, 2), pb.reshape(-1, 2)
            ok = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & \
                (np.linalg.norm(pb - track.points, axis=1) <= conf["track_max_fb_px"])
            ok &= self.camera.on_image(p1, self._inside_mask)
            n_need = max(int(conf["min_pnp_inliers"]), 4)
            # a tracked pose must be as strong as a full-path pose that skips the full scale space
            n_track = n_need if self.full_extractor is None else \
                max(n_need, int(conf["full_min_inliers"]))
            res = None
            if ok.sum() >= n_need:
                pts, pid = p1[ok], track.point_ids[ok]
                try:
                    res = self.pycolmap.estimate_and_refine_absolute_pose(
                        pts.astype(np.float64) + 0.5, self.index.points(pid), self.pnp_camera,
                        self.est_options, self.ref_options)
                except (RuntimeError, ValueError) as e:
                    log.debug("tracked PnP raised %s", e)
            if res is not None:
                n = int(res["num_inliers"])
                R, t = _pose(res)
                if R is not None and n >= n_track and n >= conf["min_pnp_inlier_ratio"] * len(pts) \
                        and n >= conf["track_min_inlier_ratio"] * len(track.points):
                    keep = np.asarray(res["inlier_mask"], bool).reshape(-1)
                    self.n_tracked += 1
                    out = _FrameResult(None, R, t, n, pts[keep], pid[keep])
                    return out, _Track(grey, np.ascontiguousarray(pts[keep]), pid[keep])
            self.n_track_lost += 1
            return None, None
        finally:
            self.timings["tracking_s"] += time.perf_counter() - t0


def _as_grey(image) -> np.ndarray:
    """(h, w) uint8 as it is, (h, w, 3) BGR converted to grey."""
    image = np.asarray(image)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def _spread(n: int, k: int) -> np.ndarray:
    """Indices of ``k`` of ``n`` items evenly spaced through them (all when ``n <= k``)."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(np.int64))


def contrast_normalized(grey: np.ndarray, sigma_px: float) -> np.ndarray:
    """(h, w) uint8 -> (h, w) uint8 with the local mean and contrast over a Gaussian of
    ``sigma_px`` taken out: ``128 + 40 (g - mean) / (std + 2)``, clipped."""
    f = grey.astype(np.float32)
    mean = cv2.GaussianBlur(f, (0, 0), sigma_px)
    dev = f - mean
    std = np.sqrt(cv2.GaussianBlur(dev * dev, (0, 0), sigma_px))
    return np.clip(128.0 + 40.0 * dev / (std + 2.0), 0, 255).astype(np.uint8)


def predict_pose(history: list[tuple[float, np.ndarray, np.ndarray]], t_s: float,
                 max_dt_s: float = 0.5) -> tuple[np.ndarray, np.ndarray] | None:
    """The camera-from-CT pose (R (3, 3), t (3,) mm) at ``t_s`` seconds by constant velocity
    from the last two accepted poses ``history`` = [(t_s, R, t), ...] (oldest first): the
    rotation continues at the same angular rate and the camera centre at the same speed. The
    last pose alone when there is one, or the two are more than ``max_dt_s`` apart or
    ``t_s`` is more than ``max_dt_s`` after the last; None without history."""
    if not history:
        return None
    t1, R1, tr1 = history[-1]
    if len(history) < 2 or not 0 < t1 - history[-2][0] <= max_dt_s or not 0 < t_s - t1 <= max_dt_s:
        return R1, tr1
    t0, R0, tr0 = history[-2]
    s = (t_s - t1) / (t1 - t0)
    rel = Rotation.from_matrix(R1 @ R0.T).as_rotvec()      # in the camera frame
    R = Rotation.from_rotvec(s * rel).as_matrix() @ R1
    c0, c1 = camera_center(R0, tr0), camera_center(R1, tr1)
    c = c1 + s * (c1 - c0)
    return R, -R @ c


def _pose(res: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(R (3, 3), t (3,)) of a pycolmap absolute-pose result, (None, None) when not finite."""
    pose = res["cam_from_world"]
    R = np.asarray(pose.rotation.matrix(), np.float64)
    t = np.asarray(pose.translation, np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None, None
    return R, t


def _dedupe(q_idx: np.ndarray, p_ids: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One 3D point per query keypoint: the one most reference images agree on (ties: the
    candidate with more essential-matrix inliers, then the lower id).

    q_idx, p_ids, weight : (k,) query keypoint index, 3D point id, the candidate's inlier count.
    Returns the unique query indices and their chosen point ids.
    """
    key = np.stack([q_idx.astype(np.int64), p_ids.astype(np.int64)])
    pairs, inv, counts = np.unique(key, axis=1, return_inverse=True, return_counts=True)
    # best weight of each (q, p) pair: the strongest candidate that proposed it
    w = np.zeros(pairs.shape[1])
    np.maximum.at(w, inv.ravel(), weight.astype(float))
    order = np.lexsort((pairs[1], -w, -counts, pairs[0]))
    q_sorted = pairs[0][order]
    keep = np.ones(len(order), bool)
    keep[1:] = q_sorted[1:] != q_sorted[:-1]
    sel = order[keep]
    return pairs[0][sel], pairs[1][sel]


# ---------------------------------------------------------------------- the video
def localize_video(index: ReferenceIndex, frames: Iterable[tuple[int, float, np.ndarray | None]],
                   camera: Camera, mask: np.ndarray | None, conf: dict | None = None,
                   inside: InsideFn | None = None, n_frames: int | None = None,
                   workers: int = 1) -> pa.Table:
    """Localize every frame of one query video against a reference.

    Parameters
    ----------
    index : ReferenceIndex
        The phantom's reference.
    frames : iterable of (frame, t_s, grey)
        In time order: source-frame index, time in seconds, and the (h, w) uint8 grey image
        (BGR is converted). ``grey = None`` marks a frame the caller rejected as blurred: it gets
        the row ``reason = 'blurred'`` without being processed.
    camera : Camera
        Calibrated intrinsics of the query video (held fixed in PnP).
    mask : (h, w) uint8 or bool, optional
        Where features may be detected (the field stop, eroded as for the reference; see
        :func:`calyxcheck.reconstruction.feature_mask`).
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF`.
    inside : callable, optional
        (n, 3) CT-mm points -> (n,) bool, True inside the lumen (e.g.
        :meth:`calyxcheck.visibility.MeshIndex.inside`); None: no outside-mesh filter.
    n_frames : int, optional
        Number of frames, for progress logging (taken from ``len(frames)`` when it has one).
    workers : int
        2 or more: the local features of the next frames that step 1 is scheduled for are
        extracted by this many threads while this one matches and tracks; the poses are the
        same either way, since extraction depends on the frame alone and the schedule on its
        position.

    Returns
    -------
    pyarrow.Table
        :data:`POSES_SCHEMA`, one row per frame, ``interpolated`` all False; the summary JSON
        under the schema metadata key ``localization``.
    """
    conf = make_conf(conf)
    if (camera.width, camera.height) != (index.camera.width, index.camera.height) or \
            abs(camera.fx / index.camera.fx - 1) > 0.01:
        # handled: each side's keypoints are undistorted and normalized with its own camera
        log.info("query camera %dx%d f=%.1f differs from the reference's %dx%d f=%.1f",
                 camera.width, camera.height, camera.fx, index.camera.width, index.camera.height,
                 index.camera.fx)
    if n_frames is None and hasattr(frames, "__len__"):
        n_frames = len(frames)
    loc = _Localizer(index, camera, mask, conf)
    rows: dict[str, list] = {name: [] for name in POSES_SCHEMA.names}
    last_c = last_t = None
    t_start = time.perf_counter()
    every = max(1, (n_frames or 1000) // 10)
    k = 0
    # every (track_frames + 1)-th frame goes through steps 1-4; the frames between are tracked
    # from the last accepted pose, and only those whose track is lost need steps 1-4 too. The
    # schedule depends on the frame's position alone, so the poses do not depend on `workers`
    cadence = int(conf["track_frames"]) + 1

    def scheduled(position: int) -> bool:
        return position % cadence == 0

    # the features of the next scheduled frames are extracted by the workers while this thread
    # matches and tracks
    def extract_ahead(item):
        position, (_, _, grey) = item
        return None if grey is None or not scheduled(position) else loc.extract(grey)

    stream = ordered_map(extract_ahead, enumerate(frames), workers, depth=6,
                         name="localize-features") if workers >= 2 else \
        ((item, None) for item in enumerate(frames))
    track: _Track | None = None
    history: list[tuple[float, np.ndarray, np.ndarray]] = []   # the last two accepted poses
    # BLAS on one thread: the parallelism is the frame pipeline's (calyxcheck.threads)
    with own_threads_only(opencv=False):
        for k, ((position, (frame, t_s, grey)), extracted) in enumerate(stream, start=1):
            if grey is None:
                res = _FrameResult("blurred")
            else:
                grey = _as_grey(grey)
                res = None
                if cadence > 1 and track is not None and not scheduled(position):
                    res, track = loc.track(track, grey, predict_pose(history, float(t_s)))
                if res is None:
                    res = loc(extracted if extracted is not None else grey, last_c)
                    track = None
            if res.reason is None:
                c = camera_center(res.R, res.t)
                if outside_mesh(c, inside)[0]:
                    res.reason = "outside_mesh"
                elif too_fast(c, float(t_s), last_c, last_t, conf["max_speed_mm_s"], conf["floor_mm"]):
                    res.reason = "too_fast"
                else:
                    last_c, last_t = c, float(t_s)
                    history = [*history[-1:], (float(t_s), res.R, res.t)]
            if cadence > 1:
                # a rejected pose is not followed; a tracked one continues its own track
                if res.reason is not None:
                    track = None
                elif track is None:
                    track = loc.start_track(res, grey)
            rows["frame"].append(int(frame))
            rows["t_s"].append(float(t_s))
            rows["localized"].append(res.reason is None)
            rows["reason"].append(res.reason)
            qt = pose_to_qt(res.R, res.t)[0] if res.reason is None else np.full(7, np.nan)
            for name, v in zip(QT_COLUMNS, qt):
                rows[name].append(float(v))
            rows["n_inliers"].append(int(res.n_inliers))
            rows["interpolated"].append(False)
            if k % every == 0:
                done = np.mean(rows["localized"])
                log.info("localized %d/%s frames (%.0f %% so far)", k, n_frames if n_frames else "?",
                         100 * done)
    elapsed = time.perf_counter() - t_start
    cols = {f.name: np.array(rows[f.name], dtype=object if f.name == "reason" else
                             f.type.to_pandas_dtype()) for f in POSES_SCHEMA}
    summary = {
        "timings_s": {**{key: round(v, 3) for key, v in loc.timings.items()},
                      "total_s": round(elapsed, 3),
                      "per_frame_ms": round(1000 * elapsed / max(k, 1), 1)},
        "n_candidates_mean": round(loc.n_candidates / max(k, 1), 2),
        "n_surviving_candidates_mean": round(loc.n_survivors / max(k, 1), 2),
        "retrieval_share": round(loc.n_retrievals / max(k, 1), 3),  # frames that needed step 2
        "tracked_share": round(loc.n_tracked / max(k, 1), 3),       # frames localized by tracking
        # frames extracted again with the full scale space (full_min_inliers)
        "full_scale_share": round(loc.n_full_scale / max(k, 1), 3),
        "n_tracks_lost": loc.n_track_lost,
        "n_reference_images": len(index),
        "reference": index.source,
        "conf": conf,
    }
    table = poses_table(cols, {META_KEY: json.dumps(summary).encode()})
    summary = summarize(table)
    log.info("localized %d of %d frames (%.1f %%); reasons %s; %.0f ms per frame",
             summary["n_localized"], summary["n_frames"], 100 * summary["localized_fraction"],
             summary["reasons"], summary["timings_s"]["per_frame_ms"])
    return table
