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
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2  # before pycolmap (see DESIGN.md)
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial.transform import Rotation, Slerp

from .camera import Camera, camera_center, pose_to_qt, qt_to_pose, working_camera
from .features import (
    Features,
    decode_descriptors,
    encode_descriptors,
    make_extractor,
    make_matcher,
    normalized_keypoints,
    verify_pair,
)
from .features import make_conf as feature_conf
from .frames import frames_metadata
from .io import atomic_write_parquet, merge_conf
from .retrieval import Vocabulary, top_k
from .tables import POSES_SCHEMA, QT_COLUMNS
from .threads import ordered_map, own_threads_only

__all__ = [
    "DEFAULT_CONF",
    "POSES_SCHEMA",
    "REASONS",
    "LocalizationError",
    "ReferenceIndex",
    "add_arguments",
    "bridge_gaps",
    "filter_poses",
    "finish_track",
    "localize_video",
    "main",
    "mesh_inside",
    "outside_mesh",
    "reject_islands",
    "run",
    "speed_limit_mm",
    "summarize",
    "too_fast",
]

log = logging.getLogger(__name__)

DEFAULT_CONF = {
    "features": None,            # extractor settings; None: those the reference was built with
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
    "essential_method": "fast",  # OpenCV robust estimator of that filter (_ESSENTIAL_METHODS)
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

_ESSENTIAL_METHODS = {"magsac": cv2.USAC_MAGSAC, "fast": cv2.USAC_FAST,
                      "default": cv2.USAC_DEFAULT, "accurate": cv2.USAC_ACCURATE,
                      "ransac": cv2.RANSAC}

REASONS = ("blurred", "too_few_features", "no_retrieval_match", "pnp_failed", "too_few_inliers",
           "outside_mesh", "too_fast", "isolated")

_META_KEY = b"localization"

InsideFn = Callable[[np.ndarray], np.ndarray]


class LocalizationError(ValueError):
    """An input of the localization stage is missing or unusable; the message names the file."""


def make_conf(conf: dict | None) -> dict:
    """DEFAULT_CONF updated with ``conf``; unknown keys are an error."""
    return merge_conf(DEFAULT_CONF, conf, "localize")


# ---------------------------------------------------------------------- the reference
def open_database_readonly(database: Path):
    """A COLMAP database opened read-only with sqlite3 (the file is never written).

    Returns ``(ids, read_keypoints, read_descriptors, close)``: image name -> image_id, and
    functions image_id -> (n, cols) float32 keypoints (COLMAP pixels) and (n, d) uint8
    descriptors.
    """
    import sqlite3

    try:
        con = sqlite3.connect(f"{Path(database).resolve().as_uri()}?mode=ro", uri=True)
        ids = {name: int(iid) for iid, name in con.execute("SELECT image_id, name FROM images")}
    except sqlite3.Error as e:
        raise LocalizationError(f"{database}: not a readable COLMAP database: {e}") from None

    def _blob(table: str, iid: int, dtype) -> np.ndarray:
        row = con.execute(f"SELECT rows, cols, data FROM {table} WHERE image_id = ?",
                          (iid,)).fetchone()
        if row is None or row[0] == 0:
            return np.zeros((0, row[1] if row else 0), dtype)
        rows, cols, data = row
        arr = np.frombuffer(data, dtype)
        if arr.size != rows * cols:
            raise LocalizationError(f"{database}: {table} of image {iid} hold {len(data)} bytes, "
                                    f"not {rows} x {cols} {np.dtype(dtype).name}")
        return arr.reshape(rows, cols)

    return (ids, lambda iid: _blob("keypoints", iid, np.float32),
            lambda iid: _blob("descriptors", iid, np.uint8), con.close)


@dataclass(eq=False)
class ReferenceIndex:
    """What localization needs of a registered reference model, loaded once per phantom.

    Built by :meth:`from_files` (or :meth:`from_dir`) from the registered COLMAP model
    (``sfm_ct/``, CT mm), its ``database.db`` (keypoints and descriptors of every keyframe) and
    ``keyframes.parquet``. Only registered images are kept. Descriptors stay in COLMAP's uint8
    form (128 B per feature instead of 512) and are converted per match.

    The VLAD vocabulary is trained here on a sample of the reference descriptors. It is
    deterministic: the sample is drawn and k-means is seeded from ``seed`` alone, so the same
    reference and settings always give the same vocabulary and hence the same retrieval. With
    ``netvlad_checkpoint`` set there is no vocabulary: the global descriptors are the NetVLAD
    ones stage 1 stored in ``keyframes.parquet`` (column ``global_descriptor``).

    Attributes
    ----------
    names : list of str, (n,)
        COLMAP image names of the registered reference images.
    image_ids : (n,) int64
        Their COLMAP image ids.
    video_ids : list of str, (n,)
        Reference video of each image (``keyframes.parquet``).
    frames : (n,) int64
        Source-frame index of each image in its video.
    keypoints : list of (m_i, 2) float32
        Keypoints, OpenCV pixel convention.
    descriptors : list of (m_i, d) uint8
        Descriptor rows as the database stores them (see :func:`~calyxcheck.features.encode_descriptors`).
    point3D_ids : list of (m_i,) int64
        The model's 3D point observed by each keypoint, -1 when none.
    point_ids : (p,) int64, sorted
        Ids of the model's 3D points; ``point_xyz[k]`` is the position of ``point_ids[k]``.
    point_xyz : (p, 3) float64
        3D point positions, CT mm.
    R : (n, 3, 3) float64, t : (n, 3) float64
        Camera-from-CT poses of the reference images (mm).
    centres : (n, 3) float64
        Camera centres, CT mm.
    camera : Camera
        The model's (first) camera, for a consistency check against the query intrinsics.
    features_conf : dict
        The feature-extractor settings queries must use.
    vocabulary : Vocabulary or None
        None with NetVLAD.
    vlad : (n, D) float32
        Global descriptors of the reference images, L2-normalised: VLAD (D = k * d) or NetVLAD.
    source : str
        The model folder it was built from.
    retrieval : str
        ``"vlad"`` or ``"netvlad"``: what ``vlad`` holds.
    """

    names: list[str]
    image_ids: np.ndarray
    video_ids: list[str]
    frames: np.ndarray
    keypoints: list[np.ndarray]
    descriptors: list[np.ndarray]
    point3D_ids: list[np.ndarray]
    point_ids: np.ndarray
    point_xyz: np.ndarray
    R: np.ndarray
    t: np.ndarray
    centres: np.ndarray
    camera: Camera
    features_conf: dict
    vocabulary: Vocabulary | None
    vlad: np.ndarray
    source: str = ""
    retrieval: str = "vlad"

    def __len__(self) -> int:
        return len(self.names)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dir(cls, reference_dir: str | Path, conf: dict | None = None) -> ReferenceIndex:
        """The index of a stage-1 output folder ``reference/{phantom}/``.

        Reads ``sfm_ct/``, ``database.db``, ``keyframes.parquet`` and, when present,
        ``reconstruction.json`` (for the feature settings the reference was built with, and
        to warn when its NetVLAD settings differ from ``conf``'s).
        """
        d = Path(reference_dir)
        features_conf = None
        rj = d / "reconstruction.json"
        if rj.is_file():
            try:
                ref_conf = json.loads(rj.read_text()).get("conf", {})
                features_conf = ref_conf.get("features")
            except (json.JSONDecodeError, AttributeError) as e:
                raise LocalizationError(f"{rj}: not a reconstruction summary ({e})") from e
            _check_netvlad_settings(make_conf(conf), ref_conf, rj)
        return cls.from_files(d / "sfm_ct", d / "database.db", d / "keyframes.parquet", conf,
                              reference_features=features_conf)

    @classmethod
    def from_files(cls, model_dir: str | Path, database: str | Path, keyframes: str | Path,
                   conf: dict | None = None, reference_features: dict | None = None) -> ReferenceIndex:
        """Build the index from explicit paths.

        Parameters
        ----------
        model_dir : the registered COLMAP model (``sfm_ct/``), CT mm.
        database : its COLMAP ``database.db`` (keypoints +0.5 px, uint8 descriptors).
        keyframes : ``keyframes.parquet`` of the reconstruction (``video_id, frame, name``).
        conf : localization settings (:data:`DEFAULT_CONF`; ``features``, ``vocabulary_size``,
            ``vocabulary_samples``, ``seed`` and ``netvlad_checkpoint`` are used here).
        reference_features : the extractor settings the reference was built with; used when
            ``conf['features']`` is None.

        Raises
        ------
        LocalizationError
            A file is missing or unreadable, the model has no registered image or 3D point, or
            the database or keyframe table does not belong to the model; with
            ``netvlad_checkpoint``, the keyframe table has no usable ``global_descriptor``
            column (the reference was built without NetVLAD).
        """
        import pycolmap

        conf = make_conf(conf)
        model_dir, database, keyframes = Path(model_dir), Path(database), Path(keyframes)
        if not model_dir.is_dir():
            raise LocalizationError(f"{model_dir}: registered reference model (sfm_ct/) not found")
        if not database.is_file():
            raise LocalizationError(f"{database}: COLMAP database of the reference not found")
        if not keyframes.is_file():
            raise LocalizationError(f"{keyframes}: keyframe table of the reference not found")
        try:
            rec = pycolmap.Reconstruction(model_dir)
        except Exception as e:  # pycolmap raises plain RuntimeErrors / ValueErrors
            raise LocalizationError(f"{model_dir}: cannot read the COLMAP model ({e})") from e
        images = sorted((img for img in rec.images.values() if img.has_pose), key=lambda i: i.name)
        if not images:
            raise LocalizationError(f"{model_dir}: the model has no registered image")
        if rec.num_points3D() == 0:
            raise LocalizationError(f"{model_dir}: the model has no 3D points")

        kf = pq.read_table(keyframes)
        missing_cols = {"video_id", "frame", "name"} - set(kf.column_names)
        if missing_cols:
            raise LocalizationError(f"{keyframes}: missing column(s) {', '.join(sorted(missing_cols))}")
        kf_rows = {r["name"]: r for r in kf.select(["video_id", "frame", "name"]).to_pylist()}
        unknown = [img.name for img in images if img.name not in kf_rows]
        if unknown:
            raise LocalizationError(f"{keyframes}: {len(unknown)} registered images of {model_dir} "
                                    f"are not listed, e.g. {unknown[0]!r}; the files come from "
                                    "different reconstructions")

        # 3D points: sorted ids for a searchsorted lookup instead of a dict of objects
        pids = np.array(sorted(rec.point3D_ids()), np.int64)
        xyz = np.array([rec.points3D[int(p)].xyz for p in pids], np.float64).reshape(-1, 3)

        # read-only, straight from SQLite: pycolmap's Database.open writes to the file, and a
        # new mtime on database.db would make Snakemake rerun every other localization
        db_ids, read_keypoints, read_descriptors, close = open_database_readonly(database)
        try:
            keypoints, descriptors, point3D_ids = [], [], []
            for img in images:
                if img.name not in db_ids:
                    raise LocalizationError(f"{database}: image {img.name!r} of {model_dir} is not in "
                                            "the database")
                iid = db_ids[img.name]
                kp = read_keypoints(iid)
                desc = read_descriptors(iid)
                n2d = img.num_points2D()
                if len(kp) != n2d or len(desc) != n2d:
                    raise LocalizationError(
                        f"{database}: image {img.name!r} has {len(kp)} keypoints and {len(desc)} "
                        f"descriptors but {n2d} points in {model_dir}; the database does not "
                        "belong to the model")
                ids = np.full(n2d, -1, np.int64)
                obs = img.get_observation_point2D_idxs()
                if obs:
                    pts = img.points2D
                    ids[obs] = [pts[i].point3D_id for i in obs]
                keypoints.append(np.ascontiguousarray(kp[:, :2] - 0.5))  # COLMAP -> OpenCV pixels
                descriptors.append(desc)
                point3D_ids.append(ids)
        finally:
            close()

        R = np.stack([img.cam_from_world().rotation.matrix() for img in images])
        t = np.stack([np.asarray(img.cam_from_world().translation, np.float64) for img in images])
        cam = rec.cameras[images[0].camera_id]
        p = list(cam.params)
        dist = (p[4], p[5], p[6], p[7], 0.0) if cam.model.name == "OPENCV" else (0.0,) * 5
        model_camera = Camera(int(cam.width), int(cam.height), cam.focal_length_x, cam.focal_length_y,
                              cam.principal_point_x - 0.5, cam.principal_point_y - 0.5, dist)

        fconf = conf["features"] if conf["features"] is not None else (reference_features or {})
        if conf["features"] is not None and reference_features is not None \
                and feature_conf(conf["features"]) != feature_conf(reference_features):
            log.warning("localize.features %s differ from the reference's %s; matching suffers",
                        conf["features"], reference_features)
        ftype = feature_conf(fconf)["type"]
        if reference_features is not None and feature_conf(reference_features)["type"] != ftype:
            raise LocalizationError(f"{database}: the reference holds {feature_conf(reference_features)['type']} "
                                    f"descriptors; localize.features cannot switch them to {ftype}")

        if conf["netvlad_checkpoint"] is not None:
            # NetVLAD: the descriptors stage 1 computed with the network, nothing to train
            vocab = None
            vlad = _stored_global_descriptors(kf, [img.name for img in images], keyframes)
        else:
            # vocabulary: a fixed-seed sample (memory stays bounded whatever the model's size)
            rng = np.random.default_rng(int(conf["seed"]))
            per_image = max(1, math.ceil(conf["vocabulary_samples"] / len(images)))
            try:
                sample = [decode_descriptors(d[rng.choice(len(d), min(per_image, len(d)), replace=False)], ftype)
                          for d in descriptors if len(d)]
            except ValueError as e:
                raise LocalizationError(f"{database}: {e}") from e
            try:
                vocab = Vocabulary.train(sample, k=int(conf["vocabulary_size"]),
                                         max_samples=int(conf["vocabulary_samples"]), seed=int(conf["seed"]))
            except ValueError as e:
                raise LocalizationError(f"{database}: {e}") from e
            vlad = np.stack([vocab.vlad(decode_descriptors(d, ftype)) for d in descriptors]).astype(np.float32)
        index = cls(
            names=[img.name for img in images],
            image_ids=np.array([db_ids[img.name] for img in images], np.int64),
            video_ids=[str(kf_rows[img.name]["video_id"]) for img in images],
            frames=np.array([int(kf_rows[img.name]["frame"]) for img in images], np.int64),
            keypoints=keypoints, descriptors=descriptors, point3D_ids=point3D_ids,
            point_ids=pids, point_xyz=xyz, R=R, t=t, centres=camera_center(R, t),
            camera=model_camera, features_conf=dict(fconf), vocabulary=vocab, vlad=vlad,
            source=str(model_dir), retrieval="vlad" if vocab is not None else "netvlad",
        )
        log.info("reference %s: %d registered images, %d 3D points, %d features (median %d / image)",
                 model_dir, len(images), len(pids), sum(len(k) for k in keypoints),
                 int(np.median([len(k) for k in keypoints])))
        return index

    # ------------------------------------------------------------------ queries
    def features(self, i: int, triangulated_only: bool = False) -> tuple[Features, np.ndarray]:
        """Features of reference image ``i`` (float descriptors, L2-normalised) and the
        (n,) indices of its keypoints they are; ``triangulated_only``: only the keypoints that
        are observations of a 3D point (the only ones PnP can use)."""
        sel = np.nonzero(self.point3D_ids[i] >= 0)[0] if triangulated_only else \
            np.arange(len(self.keypoints[i]))
        return Features(self.keypoints[i][sel], np.zeros(len(sel), np.float32),
                        decode_descriptors(self.descriptors[i][sel], self.features_conf.get("type", "sift")),
                        (self.camera.width, self.camera.height)), sel

    def points(self, ids: np.ndarray) -> np.ndarray:
        """(k,) 3D point ids (all present in the model) -> (k, 3) positions, CT mm."""
        return self.point_xyz[np.searchsorted(self.point_ids, ids)]

    def nearest(self, centre_mm: np.ndarray, k: int) -> np.ndarray:
        """Indices (<= k,) of the reference images whose camera centres are nearest ``centre_mm``."""
        if k <= 0:
            return np.zeros(0, np.int64)
        d = np.linalg.norm(self.centres - np.asarray(centre_mm, float), axis=1)
        k = min(k, len(d))
        idx = np.argpartition(d, k - 1)[:k]
        return idx[np.argsort(d[idx])]


def _stored_global_descriptors(kf: pa.Table, names: list[str], keyframes: Path) -> np.ndarray:
    """(n, D) float32 NetVLAD descriptors of the images ``names`` from the keyframe table's
    ``global_descriptor`` column (rows matched by name), as stage 1 wrote them."""
    col = "global_descriptor"
    if col not in kf.column_names:
        raise LocalizationError(
            f"{keyframes}: no '{col}' column: the reference was built without NetVLAD, but "
            "localize.netvlad_checkpoint is set; set reconstruct.netvlad_checkpoint (the same "
            "checkpoint) and rebuild the reference, or set localize.netvlad_checkpoint to null "
            "for VLAD")
    row_of = {name: i for i, name in enumerate(kf["name"].to_pylist())}
    rows = kf[col].take(pa.array([row_of[n] for n in names], pa.int64())).combine_chunks()
    if not (pa.types.is_list(rows.type) or pa.types.is_large_list(rows.type)) or rows.null_count:
        raise LocalizationError(f"{keyframes}: '{col}' is not a list of numbers per image "
                                f"({rows.type}, {rows.null_count} null)")
    lengths = rows.value_lengths().to_numpy(zero_copy_only=False)
    if len(set(lengths.tolist())) != 1 or lengths[0] == 0:
        raise LocalizationError(f"{keyframes}: the images' '{col}' have different or no lengths "
                                f"({sorted(set(lengths.tolist()))[:5]})")
    try:
        values = rows.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
    except (pa.ArrowInvalid, TypeError, ValueError) as e:
        raise LocalizationError(f"{keyframes}: '{col}' does not hold numbers ({e})") from e
    out = values.reshape(len(names), int(lengths[0]))
    if not np.isfinite(out).all():
        raise LocalizationError(f"{keyframes}: '{col}' holds non-finite values")
    return np.ascontiguousarray(out)


def _check_netvlad_settings(conf: dict, ref_conf: dict, summary: Path) -> None:
    """Warn when localization's NetVLAD settings differ from those the reference was built with
    (its ``reconstruction.json`` ``conf``): query and reference descriptors must come from the
    same network on the same input size."""
    ckpt = conf["netvlad_checkpoint"]
    ref_ckpt = ref_conf.get("netvlad_checkpoint") if isinstance(ref_conf, dict) else None
    if ckpt is None or ref_ckpt is None:
        return                           # VLAD; or NetVLAD without a reference to compare
    if Path(ckpt).expanduser().resolve() != Path(ref_ckpt).expanduser().resolve():
        log.warning("localize.netvlad_checkpoint %s is not the checkpoint the reference was "
                    "built with (%s, %s); retrieval needs the same network", ckpt, ref_ckpt, summary)
    if conf["netvlad_resize_px"] != ref_conf.get("netvlad_resize_px"):
        log.warning("localize.netvlad_resize_px %s differs from the reference's %s (%s); "
                    "retrieval suffers", conf["netvlad_resize_px"],
                    ref_conf.get("netvlad_resize_px"), summary)


# ---------------------------------------------------------------------- spatio-temporal filters
def speed_limit_mm(dt_s: float | np.ndarray, max_speed_mm_s: float = 135.0,
                   floor_mm: float = 2.0) -> float | np.ndarray:
    """Largest plausible camera displacement (mm) over ``dt_s`` seconds: ``v_max |dt| + floor``."""
    return max_speed_mm_s * np.abs(dt_s) + floor_mm


def too_fast(centre_mm: np.ndarray, t_s: float, last_centre_mm: np.ndarray | None,
             last_t_s: float | None, max_speed_mm_s: float = 135.0, floor_mm: float = 2.0) -> bool:
    """Whether a camera centre (3,) mm at ``t_s`` is farther from the last accepted one than the
    speed limit allows (:func:`speed_limit_mm`). False when there is no last accepted pose."""
    if last_centre_mm is None or last_t_s is None:
        return False
    dist = float(np.linalg.norm(np.asarray(centre_mm, float) - np.asarray(last_centre_mm, float)))
    return dist > speed_limit_mm(t_s - last_t_s, max_speed_mm_s, floor_mm)


def outside_mesh(centres_mm: np.ndarray, inside: InsideFn | None) -> np.ndarray:
    """(n, 3) or (3,) camera centres, mm -> (n,) bool, True where ``inside`` says outside.

    ``inside`` maps (n, 3) points to (n,) bool (e.g.
    :meth:`calyxcheck.visibility.MeshIndex.inside`); None accepts everything.
    """
    c = np.atleast_2d(np.asarray(centres_mm, np.float64))
    if inside is None:
        return np.zeros(len(c), bool)
    ok = np.asarray(inside(c), bool).reshape(-1)
    if ok.shape != (len(c),):
        raise ValueError(f"inside() returned shape {ok.shape} for {len(c)} points")
    return ~ok


def filter_poses(table: pa.Table, inside: InsideFn | None = None, max_speed_mm_s: float = 135.0,
                 floor_mm: float = 2.0) -> pa.Table:
    """Apply the two spatio-temporal filters to a poses table, in time order.

    A localized row whose camera centre is outside the mesh becomes ``outside_mesh``; one farther
    from the last *accepted* row than the speed limit becomes ``too_fast``. Rejected rows get
    NaN poses (their ``n_inliers`` is kept). This is what :func:`localize_video` does online; it
    is here for tables from elsewhere and for tests. Interpolated rows are left as they are.
    """
    order = np.argsort(table["t_s"].to_numpy(), kind="stable")
    cols = _columns(table)
    last_c = last_t = None
    for i in order:
        if not cols["localized"][i] or cols["interpolated"][i]:
            continue
        R, t = qt_to_pose(np.array([cols[k][i] for k in QT_COLUMNS]))
        c = camera_center(R[0], t[0])
        reason = None
        if outside_mesh(c, inside)[0]:
            reason = "outside_mesh"
        elif too_fast(c, cols["t_s"][i], last_c, last_t, max_speed_mm_s, floor_mm):
            reason = "too_fast"
        if reason is None:
            last_c, last_t = c, cols["t_s"][i]
        else:
            _reject(cols, i, reason)
    return _table(cols, table.schema.metadata)


def reject_islands(table: pa.Table, jump_mm: float = 10.0, min_poses: int = 4) -> pa.Table:
    """Reject short runs of accepted poses that leave the trajectory and come back.

    The accepted, not interpolated rows, in time order, are cut into runs wherever two
    consecutive ones have camera centres more than ``jump_mm`` apart (at 15 poses per second
    a correct track moves well under 1 mm from one pose to the next). A run of fewer than
    ``min_poses`` rows with a run before it *and* a run after it -- a jump on both sides -- is
    rejected with reason ``isolated`` (NaN pose, ``n_inliers`` kept). A short run at the start
    or end of the video is kept: with a jump on one side only it cannot be told from a correct
    relocalization. ``min_poses <= 1`` turns the filter off.

    This catches what the speed filter cannot: after a gap of failed frames, a pose in a part
    of the phantom the reference lacks can be matched to a similar-looking wall elsewhere, and
    ``max_speed_mm_s * dt`` then allows any distance. Interpolated rows are left as they are,
    so apply it before :func:`bridge_gaps`. Returns a new table, same rows and metadata.
    """
    cols = _columns(table)
    order = np.argsort(cols["t_s"], kind="stable")
    acc = np.array([i for i in order if cols["localized"][i] and not cols["interpolated"][i]],
                   np.int64)
    if min_poses <= 1 or len(acc) < 3:
        return _table(cols, table.schema.metadata)
    centres = camera_center(*qt_to_pose(np.stack([[cols[k][i] for k in QT_COLUMNS] for i in acc])))
    cut = np.flatnonzero(np.linalg.norm(np.diff(centres, axis=0), axis=1) > jump_mm) + 1
    bounds = np.r_[0, cut, len(acc)]
    n = 0
    for a, b in itertools.pairwise(bounds):
        if 0 < a and b < len(acc) and b - a < min_poses:
            for i in acc[a:b]:
                _reject(cols, int(i), "isolated")
            n += b - a
    if n:
        log.info("rejected %d isolated pose(s): runs of fewer than %d that jump > %.0f mm on "
                 "both sides", n, min_poses, jump_mm)
    return _table(cols, table.schema.metadata)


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


class _Localizer:
    """Per-frame steps 1-4 against one index (stateless between frames except the timers)."""

    def __init__(self, index: ReferenceIndex, camera: Camera, mask: np.ndarray | None, conf: dict):
        import pycolmap

        self.index, self.camera, self.conf = index, camera, conf
        self.mask = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8) * 255
        self.extractor = make_extractor(index.features_conf)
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
        from .netvlad import NetVLADDescriptor, NetVLADUnavailable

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

    def extract(self, grey: np.ndarray) -> _Extracted:
        """Step 1 alone (thread-safe: no state is touched), so it can run ahead of the rest;
        with NetVLAD, the frame's global descriptor too."""
        t0 = time.perf_counter()
        grey = _as_grey(grey)
        q = self.extractor(grey, self.mask)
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
        return _Extracted(q, q.descriptors, time.perf_counter() - t0, g)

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
        """Steps 1-4 of one frame: ``grey`` (h, w) uint8, or its :meth:`extract` result."""
        conf, index = self.conf, self.index
        ex = grey if isinstance(grey, _Extracted) else self.extract(grey)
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
                                       pose=False, method=_ESSENTIAL_METHODS[conf["essential_method"]],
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
        their 3D points gives the pose, accepted with ``min_pnp_inliers`` inliers that are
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
                if R is not None and n >= n_need and n >= conf["min_pnp_inlier_ratio"] * len(pts) \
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
        "n_tracks_lost": loc.n_track_lost,
        "n_reference_images": len(index),
        "reference": index.source,
        "conf": conf,
    }
    table = _table(cols, {_META_KEY: json.dumps(summary).encode()})
    summary = summarize(table)
    log.info("localized %d of %d frames (%.1f %%); reasons %s; %.0f ms per frame",
             summary["n_localized"], summary["n_frames"], 100 * summary["localized_fraction"],
             summary["reasons"], summary["timings_s"]["per_frame_ms"])
    return table


# ---------------------------------------------------------------------- gap bridging
def bridge_gaps(table: pa.Table, max_gap_s: float = 0.5, max_speed_mm_s: float = 135.0,
                floor_mm: float = 2.0, inside: InsideFn | None = None) -> pa.Table:
    """Interpolate the frames between two accepted poses that are close in time and space.

    Between two consecutive accepted (not interpolated) rows less than ``max_gap_s`` apart whose
    camera centres are within the speed limit (:func:`speed_limit_mm`) of each other, every
    failed row -- whatever its reason, ``blurred`` included -- gets the interpolated pose (camera
    centre linear in time, rotation by slerp), ``localized = True``, ``interpolated = True``,
    ``reason`` null and ``n_inliers`` 0. Longer gaps, gaps across a jump, and (with ``inside``)
    gaps whose interpolated centres would leave the lumen stay failed.

    Returns a new table with the input's rows in the input's order and its metadata (the
    ``localization`` summary's counts are brought up to date).
    """
    cols = _columns(table)
    t = cols["t_s"]
    order = np.argsort(t, kind="stable")
    anchors = [i for i in order if cols["localized"][i] and not cols["interpolated"][i]]
    pos = {i: p for p, i in enumerate(order)}
    n_bridged = 0
    for a, b in itertools.pairwise(anchors):
        between = order[pos[a] + 1:pos[b]]
        if len(between) == 0:
            continue
        dt = t[b] - t[a]
        if not 0 < dt < max_gap_s:
            continue
        Ra, ta = qt_to_pose(np.array([cols[k][a] for k in QT_COLUMNS]))
        Rb, tb = qt_to_pose(np.array([cols[k][b] for k in QT_COLUMNS]))
        ca, cb = camera_center(Ra[0], ta[0]), camera_center(Rb[0], tb[0])
        if np.linalg.norm(cb - ca) > speed_limit_mm(dt, max_speed_mm_s, floor_mm):
            continue
        s = np.clip((t[between] - t[a]) / dt, 0.0, 1.0)
        centres = (1 - s)[:, None] * ca + s[:, None] * cb
        if outside_mesh(centres, inside).any():
            continue
        R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([Ra[0], Rb[0]])))(s).as_matrix()
        qt = pose_to_qt(R, -np.einsum("nij,nj->ni", R, centres))
        for row, v in zip(between, qt):
            for name, x in zip(QT_COLUMNS, v):
                cols[name][row] = x
            cols["localized"][row] = True
            cols["interpolated"][row] = True
            cols["reason"][row] = None
            cols["n_inliers"][row] = 0
        n_bridged += len(between)
    out = _table(cols, table.schema.metadata)
    if n_bridged:
        log.info("bridged %d frames by interpolation", n_bridged)
    return out


def finish_track(table: pa.Table, conf: dict | None = None,
                 inside: InsideFn | None = None) -> pa.Table:
    """What follows :func:`localize_video` once the whole video is done: :func:`reject_islands`
    (``island_jump_mm``, ``island_min_poses``), then :func:`bridge_gaps` when ``max_gap_s > 0``.
    ``conf``: overrides of :data:`DEFAULT_CONF`; ``inside`` as for :func:`bridge_gaps`."""
    conf = make_conf(conf)
    table = reject_islands(table, conf["island_jump_mm"], conf["island_min_poses"])
    if conf["max_gap_s"] > 0:
        table = bridge_gaps(table, conf["max_gap_s"], conf["max_speed_mm_s"], conf["floor_mm"],
                            inside=inside)
    return table


# ---------------------------------------------------------------------- table helpers
def summarize(table: pa.Table) -> dict:
    """The ``localization`` summary of a poses table with its counts recomputed from the rows:
    ``n_frames``, ``n_localized``, ``localized_fraction``, ``n_interpolated``, ``reasons``
    ({reason: count} of the failed rows), plus what :func:`localize_video` stored (timings,
    configuration)."""
    meta = table.schema.metadata or {}
    summary = json.loads(meta[_META_KEY]) if _META_KEY in meta else {}
    loc = table["localized"].to_numpy(zero_copy_only=False).astype(bool)
    interp = table["interpolated"].to_numpy(zero_copy_only=False).astype(bool)
    reasons = [r for r in table["reason"].to_pylist() if r is not None]
    n = table.num_rows
    summary.update({
        "n_frames": n,
        "n_localized": int(loc.sum()),
        "localized_fraction": float(loc.mean()) if n else 0.0,
        "n_interpolated": int(interp.sum()),
        "localized_fraction_without_interpolation": float((loc & ~interp).mean()) if n else 0.0,
        "reasons": {r: reasons.count(r) for r in REASONS if r in reasons},
    })
    return summary


def _columns(table: pa.Table) -> dict[str, np.ndarray]:
    missing = [f.name for f in POSES_SCHEMA if f.name not in table.column_names]
    if missing:
        raise ValueError(f"not a poses table: missing column(s) {', '.join(missing)}")
    cols = {}
    for f in POSES_SCHEMA:
        c = table[f.name]
        if f.name == "reason":
            cols[f.name] = np.array(c.to_pylist(), dtype=object)
        elif f.name in QT_COLUMNS:
            cols[f.name] = c.to_numpy(zero_copy_only=False).astype(np.float64).copy()
        else:
            cols[f.name] = c.to_numpy(zero_copy_only=False).copy()
    return cols


def _table(cols: dict[str, np.ndarray], metadata: dict | None) -> pa.Table:
    """A :data:`POSES_SCHEMA` table of the columns, with ``metadata`` and an up-to-date summary."""
    arrays = [pa.array(list(cols["reason"]) if f.name == "reason" else np.asarray(cols[f.name]),
                       type=f.type) for f in POSES_SCHEMA]
    table = pa.Table.from_arrays(arrays, schema=POSES_SCHEMA).replace_schema_metadata(metadata or {})
    meta = dict(metadata or {})
    meta[_META_KEY] = json.dumps(summarize(table)).encode()
    return table.replace_schema_metadata(meta)


def _reject(cols: dict[str, np.ndarray], i: int, reason: str) -> None:
    cols["localized"][i] = False
    cols["reason"][i] = reason
    for name in QT_COLUMNS:
        cols[name][i] = np.nan


# ---------------------------------------------------------------------- workflow entry
def mesh_inside(mesh: str | Path | InsideFn | None) -> InsideFn | None:
    """An ``inside`` callable from a CT mesh PLY (through
    :class:`calyxcheck.visibility.MeshIndex`, so that both stages agree on what is inside), or
    the callable itself, or None."""
    if mesh is None or callable(mesh):
        return mesh
    import trimesh

    from .visibility import MeshIndex

    path = Path(mesh)
    if not path.is_file():
        raise LocalizationError(f"{path}: CT mesh not found")
    m = trimesh.load(str(path), process=False, force="mesh")
    if len(m.faces) == 0:
        raise LocalizationError(f"{path}: the CT mesh has no faces")
    v = np.asarray(m.vertices, np.float64)
    return MeshIndex.from_arrays(v, np.asarray(m.faces, np.int64), np.zeros(len(v), np.int32), [],
                                 name=str(path)).inside


def _frame_source(frames_dir: Path):
    """(frames table, image folder, mask path) of a frames-stage folder."""
    table_path = frames_dir / "frames.parquet"
    if not table_path.is_file():
        raise LocalizationError(f"{table_path}: frame table not found")
    table = pq.read_table(table_path)
    missing = {"frame", "t_s", "file", "sharpness"} - set(table.column_names)
    if missing:
        raise LocalizationError(f"{table_path}: missing column(s) {', '.join(sorted(missing))}")
    meta = {k.decode(): json.loads(v) for k, v in (table.schema.metadata or {}).items()
            if not k.startswith(b"ARROW:") and not k.startswith(b"pandas")}
    image_dir = frames_dir / meta["image_dir"] if "image_dir" in meta else (
        frames_dir / "images" if (frames_dir / "images").is_dir() else frames_dir)
    mask_path = frames_dir / meta.get("mask_file", "mask.png")
    if not mask_path.is_file():
        raise LocalizationError(f"{mask_path}: field-stop mask not found")
    return table, image_dir, mask_path


def main(frames_dir: str | Path, reference_dir: str | Path, intrinsics: str | Path,
         out: str | Path, conf: dict | None = None, mesh: str | Path | InsideFn | None = None,
         threads: int = 1) -> dict:
    """Workflow entry: localize one query video and write ``poses/{video}.parquet``.

    Parameters
    ----------
    frames_dir : the video's frames-stage folder (``frames.parquet``, ``mask.png``, images).
    reference_dir : the phantom's ``reference/{phantom}/`` (``sfm_ct/``, ``database.db``,
        ``keyframes.parquet``, ``reconstruction.json``).
    intrinsics : the scope's intrinsics JSON (:meth:`Camera.load`), carried over to the
        working frames by :func:`calyxcheck.camera.working_camera`.
    out : the poses parquet to write (atomically).
    conf : overrides of :data:`DEFAULT_CONF`.
    mesh : the CT mesh PLY, or an ``inside`` callable, for the outside-mesh filter; None: none.
    threads : cores for this video. 2 or more: the features of the next frames are extracted by
        that many threads while the current one is matched (OpenCV then runs single-threaded in
        each, which measured faster than OpenCV's own threads).

    Returns the summary stored in the parquet's metadata (``localization`` key).
    """
    from .reconstruction import ReconstructionError, feature_mask

    cv2.setNumThreads(1 if threads >= 2 else int(threads))
    conf = make_conf(conf)
    t0 = time.perf_counter()
    frames_dir = Path(frames_dir)
    table, image_dir, mask_path = _frame_source(frames_dir)
    try:
        mask = feature_mask(mask_path)  # the same erosion as the reference's features
    except ReconstructionError as e:
        raise LocalizationError(str(e)) from e
    h, w = mask.shape
    try:
        camera = working_camera(Camera.load(intrinsics), frames_metadata(table), str(intrinsics),
                                size=(w, h))
    except ValueError as e:
        raise LocalizationError(str(e)) from e
    if (camera.width, camera.height) != (w, h):
        raise LocalizationError(f"{mask_path}: mask size {w}x{h} is not the size of the frames "
                                f"in {frames_dir / 'frames.parquet'} ({camera.width}x{camera.height})")
    inside = mesh_inside(mesh)
    index = ReferenceIndex.from_dir(reference_dir, conf)
    t_index = time.perf_counter() - t0

    sharp = table["sharpness"].to_numpy().astype(float)
    cut = conf["min_sharpness_rel"] * float(np.median(sharp)) if len(sharp) else 0.0
    frames = table["frame"].to_numpy()
    times = table["t_s"].to_numpy()
    files = table["file"].to_pylist()

    def source():
        for f, t_s, name, s in zip(frames, times, files, sharp):
            if s < cut:
                yield int(f), float(t_s), None
                continue
            grey = cv2.imread(str(image_dir / name), cv2.IMREAD_GRAYSCALE)
            if grey is None:
                raise LocalizationError(f"{image_dir / name}: cannot read frame image")
            yield int(f), float(t_s), grey

    log.info("%s: %d frames, %d below the sharpness cut %.1f", frames_dir, len(frames),
             int((sharp < cut).sum()), cut)
    poses = localize_video(index, source(), camera, mask, conf, inside=inside, n_frames=len(frames),
                           workers=threads)
    poses = finish_track(poses, conf, inside)
    summary = summarize(poses)
    summary["timings_s"]["index_s"] = round(t_index, 3)
    summary["timings_s"]["wall_s"] = round(time.perf_counter() - t0, 3)
    summary.update({"frames": str(frames_dir), "sharpness_cut": cut,
                    "mesh_filter": inside is not None})
    poses = poses.replace_schema_metadata({_META_KEY: json.dumps(summary).encode()})
    atomic_write_parquet(poses, out)
    log.info("%s: %.1f %% of %d frames localized (%d interpolated); %s", out,
             100 * summary["localized_fraction"], summary["n_frames"], summary["n_interpolated"],
             summary["reasons"])
    return summary


def add_arguments(ap) -> None:
    """Arguments of ``calyxcheck localize``."""
    ap.add_argument("frames", help="frames folder of the query video (frames.parquet, mask.png, images/)")
    ap.add_argument("reference", help="reference/{phantom}/ folder (sfm_ct/, database.db, keyframes.parquet)")
    ap.add_argument("intrinsics", help="intrinsics JSON of the scope")
    ap.add_argument("--out", required=True, help="poses parquet to write")
    ap.add_argument("--mesh", default=None, help="CT mesh PLY for the outside-the-lumen filter")
    ap.add_argument("--conf", default=None, help="JSON object of localize settings")
    ap.add_argument("--threads", type=int, default=1)


def run(args) -> int:
    """``calyxcheck localize`` from parsed :func:`add_arguments` arguments."""
    s = main(args.frames, args.reference, args.intrinsics, args.out,
             json.loads(args.conf) if args.conf else None, mesh=args.mesh, threads=args.threads)
    print(f"localized {100 * s['localized_fraction']:.1f} % of {s['n_frames']} frames -> {args.out}")
    return 0
