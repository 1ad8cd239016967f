"""The settings of stage 'localize', the reasons a frame is not localized, and its error.

:data:`DEFAULT_CONF` is the one source of the stage's defaults in code; the config schema
(``workflow/schemas/config.schema.yaml``, block ``localize``) gives the same values, with units.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2  # before pycolmap (see DESIGN.md)
import numpy as np

from ..io import merge_conf

DEFAULT_CONF = {
    "features": None,            # extractor settings; None: those the reference was built with
    # SIFT's first octave for query frames (features.first_octave), whatever the reference's:
    # -1 OpenCV's doubled image, as the reference; 0 the frame's own resolution (a third of
    # the SIFT time; not the default yet: environment-notes.md, "Stage 2 on 2026-12-25")
    "query_first_octave": -1,
    # with query_first_octave 0: a frame localized from those features with fewer PnP inliers
    # than this, or not at all, goes through steps 1-4 again with the full scale space, and a
    # tracked pose needs as many, else the frame goes through steps 1-4 (0: neither)
    "full_min_inliers": 40,
    "min_sharpness_rel": 0.35,   # main(): frames below this share of the median sharpness: blurred
    "min_features": 30,          # fewer query features: too_few_features
    "retrieval_k": 10,           # candidates by global (VLAD or NetVLAD) retrieval
    "prior_k": 5,                # plus the reference images nearest the last accepted pose
    "vocabulary_size": 64,       # VLAD words (trained on the reference descriptors)
    "vocabulary_samples": 10000,  # descriptors sampled to train it (k-means++ cost grows with it)
    # NetVLAD checkpoint (calyxcheck.netvlad) for retrieval instead of VLAD; None: VLAD. The
    # reference must have been built with the same one (keyframes.parquet global_descriptor)
    "netvlad_checkpoint": None,
    "netvlad_resize_px": None,   # NetVLAD input: longer image side resized to this; None: native
    "max_survivors": 2,          # stop matching once this many candidates survived (0: all)
    "triangulated_only": True,   # match only the reference keypoints that have a 3D point
    "min_inliers": 15,           # essential-matrix inliers for a candidate to survive
    "min_inlier_ratio": 0.25,    # ... and inliers / matches
    "ransac_px": 1.0,            # essential-matrix RANSAC threshold, px (undistorted)
    "essential_method": "fast",  # OpenCV robust estimator of that filter (ESSENTIAL_METHODS)
    "essential_max_iters": 300,  # ... and its iteration cap
    "pnp_max_error_px": 4.0,     # PnP RANSAC reprojection threshold, px at 256 px image width
    "min_pnp_inliers": 20,       # PnP inliers to accept a pose
    # ... and inliers / 2D-3D correspondences. Off: the 4 gross poses of tiny seed 0 (0.65-0.69)
    # overlap correct demo poses (seed 2: 0.5th percentile 0.72, lowest 0.59), and the demo
    # seeds have no gross pose to remove.
    "min_pnp_inlier_ratio": 0.0,
    "max_speed_mm_s": 135.0,     # speed filter: the paper's maximum scope-tip speed
    "floor_mm": 2.0,             # ... plus this distance, whatever the time step
    # reject_islands(): a run of fewer than island_min_poses accepted poses that is more than
    # island_jump_mm from its neighbours on both sides is rejected (island_min_poses 0: off).
    # Over demo seeds 1 and 2 and tiny seed 0 (5521 poses) this removed all 5 poses > 10 mm off
    # and 1 correct pose.
    "island_jump_mm": 10.0,
    "island_min_poses": 4,
    "max_gap_s": 0.5,            # main(): bridge gaps shorter than this (0: no bridging)
    # tracking between full localizations (_Localizer.track): up to track_frames frames after
    # one localized by steps 1-4 are localized by following its PnP inliers with pyramidal
    # Lucas-Kanade optical flow and PnP on them (0: steps 1-4 on every frame). A point is kept
    # when the flow back lands within track_max_fb_px of where it started; a tracked pose needs
    # min_pnp_inliers inliers that are at least track_min_inlier_ratio of the points carried
    # over, else the frame goes through steps 1-4 as any other
    "track_frames": 2,
    "track_max_points": 80,      # at most this many of the inliers are followed (the flow's cost)
    "track_max_fb_px": 0.5,
    "track_min_inlier_ratio": 0.5,
    "seed": 0,                   # vocabulary sampling, k-means and PnP RANSAC
}

ESSENTIAL_METHODS = {"magsac": cv2.USAC_MAGSAC, "fast": cv2.USAC_FAST,
                      "default": cv2.USAC_DEFAULT, "accurate": cv2.USAC_ACCURATE,
                      "ransac": cv2.RANSAC}

REASONS = ("blurred", "too_few_features", "no_retrieval_match", "pnp_failed", "too_few_inliers",
           "outside_mesh", "too_fast", "isolated")

META_KEY = b"localization"

InsideFn = Callable[[np.ndarray], np.ndarray]


class LocalizationError(ValueError):
    """An input of the localization stage is missing or unusable; the message names the file."""


def make_conf(conf: dict | None) -> dict:
    """DEFAULT_CONF updated with ``conf``; unknown keys are an error."""
    return merge_conf(DEFAULT_CONF, conf, "localize")
