"""Stage 'localize' (the paper's stage 2a): every frame of a query video -> a camera pose in CT mm.

The reference model of the phantom (stage 'reference': ``sfm_ct/``, the COLMAP model registered
into the CT frame, with its ``database.db`` and ``keyframes.parquet``) is loaded once into a
:class:`ReferenceIndex`. Each query frame then goes through, in order:

1. local features (:mod:`calyxcheck.features`, with the same settings as the reference) inside
   the field stop;
2. candidate reference images: the top ``retrieval_k`` by global retrieval -- VLAD
   (:mod:`calyxcheck.retrieval`), or NetVLAD as in the paper when ``netvlad_checkpoint`` is
   configured (:mod:`calyxcheck.netvlad`; the reference's descriptors are those stage 1 stored
   in ``keyframes.parquet``) -- plus a temporal prior: the ``prior_k`` reference images whose
   camera centres are nearest the last accepted pose;
3. local matching to each candidate and a RANSAC essential-matrix filter
   (:func:`calyxcheck.features.verify_pair`) that drops a candidate with fewer than
   ``min_inliers`` inliers or an inlier ratio below ``min_inlier_ratio``;
4. the 2D--3D correspondences of the surviving candidates' inlier matches (one 3D point per
   query keypoint, by vote), and PnP with LO-RANSAC and refinement, the calibrated camera held
   fixed (``pycolmap.estimate_and_refine_absolute_pose``); accepted with at least
   ``min_pnp_inliers`` inliers that are at least ``min_pnp_inlier_ratio`` of the
   correspondences;
   Between two frames that go through steps 1-4, up to ``track_frames`` frames are tracked
   instead (:meth:`_Localizer.track`): the last pose's PnP inliers are followed into the
   frame by pyramidal Lucas-Kanade optical flow on contrast-normalised images, checked by
   the flow back, and PnP as in step 4 on them gives the pose. A frame whose track is lost
   (too few points kept or inliers) goes through steps 1-4. Which frames go through steps
   1-4 regardless is fixed by their position in the video, so the poses do not depend on
   the number of threads;
5. spatio-temporal filters (pure functions, :func:`outside_mesh` and :func:`too_fast`): a camera
   centre outside the CT lumen is rejected, and so is a pose farther from the last accepted one
   than ``max_speed_mm_s * dt + floor_mm`` (the paper's 135 mm/s);
6. once the whole video is localized, a filter that looks both ways (:func:`reject_islands`): a
   short run of poses that jumps more than ``island_jump_mm`` away from the poses before it and
   from those after it is rejected as ``isolated``. The speed filter alone cannot catch it: after
   a gap of a second it allows 137 mm, more than a kidney.

Every frame keeps a row: when a frame is not localized its pose is NaN and ``reason`` says at
which step it failed. A failed frame never inherits a pose from a retrieved image (hloc's
fallback): a wrong pose would mark calyces as seen that were not. Short gaps between two accepted
poses can afterwards be bridged by interpolation (:func:`bridge_gaps`), marked
``interpolated``; :func:`finish_track` applies step 6 and the bridging in that order.

Output schema (:data:`POSES_SCHEMA`), one row per query frame:
``frame`` int64, ``t_s`` float64, ``localized`` bool, ``reason`` string (null when localized;
else one of :data:`REASONS`), ``qw, qx, qy, qz, tx, ty, tz`` float64 (camera-from-CT,
``x_cam = R x_ct + t``, mm, scalar-first unit quaternion with ``qw >= 0``; NaN when not
localized), ``n_inliers`` int32 (PnP inliers; 0 when PnP did not run), ``interpolated`` bool.
The schema metadata key ``localization`` holds a JSON summary (localized fraction, per-reason
counts, timings, configuration).

Units: millimetres and seconds. Pixels follow OpenCV (pixel centre (0, 0) at (0.0, 0.0));
COLMAP's +0.5 offset is added only where pycolmap is called.

The package: :mod:`.settings` (defaults, reasons, the error), :mod:`.index` (the reference),
:mod:`.localizer` (steps 1-5, frame by frame), :mod:`.filters` (step 6, gap bridging, the
table's summary) and :mod:`.entry` (the workflow entry and the command line).
"""

from __future__ import annotations

from ..tables import POSES_SCHEMA
# settings first: it imports cv2, which must come before pycolmap
from .settings import DEFAULT_CONF, REASONS, LocalizationError, make_conf
from .index import ReferenceIndex, open_database_readonly
from .filters import (
    bridge_gaps,
    filter_poses,
    finish_track,
    outside_mesh,
    reject_islands,
    speed_limit_mm,
    summarize,
    too_fast,
)
from .localizer import contrast_normalized, localize_video, predict_pose
from .entry import add_arguments, localize_main, mesh_inside, run

__all__ = [
    "DEFAULT_CONF",
    "POSES_SCHEMA",
    "REASONS",
    "LocalizationError",
    "ReferenceIndex",
    "add_arguments",
    "bridge_gaps",
    "contrast_normalized",
    "filter_poses",
    "finish_track",
    "localize_video",
    "localize_main",
    "make_conf",
    "mesh_inside",
    "open_database_readonly",
    "outside_mesh",
    "predict_pose",
    "reject_islands",
    "run",
    "speed_limit_mm",
    "summarize",
    "too_fast",
]
