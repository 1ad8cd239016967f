"""Stage 'reconstruct': a phantom's reference videos -> one COLMAP model (pycolmap).

Order-invariant SfM over the frames of all reference videos of one phantom, as in the paper:

1. local features (:mod:`calyxcheck.features`) inside the field stop;
2. keyframes: blurred frames and near-duplicates of slow videos are dropped (a frame is kept
   when the median image motion of its matches to the last keyframe reaches ``min_flow_px``);
3. pairs: sequential neighbours within each video plus global retrieval across all keyframes
   (VLAD on the phantom's own vocabulary, :mod:`calyxcheck.retrieval`, or NetVLAD when
   ``netvlad_checkpoint`` is configured, :mod:`calyxcheck.netvlad`) — sequential pairs alone
   split the map and drift, retrieval closes the loops;
4. matches and their essential-matrix inliers (OpenCV USAC) written into a COLMAP database;
5. incremental (or global) mapping with the calibrated intrinsics held fixed; the largest model
   is kept.

With ``mapping_stride`` n > 1 (the default) only some keyframes are mapped: at most n
keyframes apart, and closer where the view changes fast -- a keyframe is left out of the
mapping only while it shares at least ``mapping_min_matches`` matches with the last mapped
keyframe of its video at a median motion below ``mapping_min_flow_px``; where the next one
would not, the one before it is mapped. The sequential and retrieval pairs are formed among
the mapped keyframes; each other keyframe is paired with the ``localize_neighbours`` mapped
keyframes before and after it in its video and, once the model is built, registered into it by
PnP on the model's points (:func:`localize_unmapped`), without bundle adjustment, and its
matches triangulated (``triangulate_unmapped``). Mapping cost grows faster than the number of
images, so this is the lever for slow reference videos, where nearly every frame is a keyframe.

With ``em_position_priors`` the keyframes of EM-tracked reference videos carry their tracked
positions into the mapper as position priors (:func:`position_priors`): the global bundle
adjustments hold the model's scale to the track, which keeps a weakly attached stretch from
collapsing to a miniature, and the model comes out in the tracker's frame, in mm.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2  # before pycolmap (see environment-notes.md)
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .camera import Camera, working_camera
from .features import (
    Features,
    colmap_descriptor_type,
    encode_descriptors,
    make_extractor,
    make_matcher,
    normalized_keypoints,
    verify_pair,
)
from .features.matchers.nn_ratio import match
from .io import atomic_write_json, atomic_write_parquet, merge_conf, read_em_track
from .retrieval import Vocabulary, top_k
from .threads import ordered_map, own_threads_only

log = logging.getLogger(__name__)

DEFAULT_CONF = {
    "features": {},                 # see calyxcheck.features.DEFAULT_CONF
    "min_flow_px": 4.0,             # keyframe when the median motion since the last one reaches this
    "max_keyframe_gap": 8,          # ... or after this many frames whatever the motion
    "min_sharpness_rel": 0.35,      # drop frames sharper than this share of the video's median only
    "sequential_overlap": 6,        # pairs with the next n keyframes of the same video
    "retrieval_k": 12,              # plus the n most similar keyframes of any reference video
    # Map every n-th keyframe at most, and where the view changes fast, closer: a keyframe stays
    # unmapped only while it shares >= mapping_min_matches matches with the last mapped one of
    # its video (and, when mapping_min_flow_px is set, their median motion stays below it);
    # where the next one would not, the one before it is mapped, so that consecutive mapped
    # keyframes keep their overlap through a ridge swing or a turn in a cup. The others are
    # registered into the model by PnP afterwards (1: map them all). Mapping time grows
    # faster than the number of images; on demo seed 11, 40 % of the keyframes were mapped.
    "mapping_stride": 4,
    "mapping_min_matches": 80,
    "mapping_min_flow_px": None,
    "localize_neighbours": 2,       # an unmapped keyframe's pairs: this many mapped ones each side
    "triangulate_unmapped": True,   # ... and, once registered, its matches triangulated into points
    "vocabulary_size": 64,
    # NetVLAD checkpoint (calyxcheck.netvlad) for the retrieval pairs instead of VLAD; None: VLAD.
    # Its descriptors are stored in keyframes.parquet (global_descriptor) for localization.
    "netvlad_checkpoint": None,
    "netvlad_resize_px": None,      # NetVLAD input: longer image side resized to this; None: native
    "min_matches": 15,              # matches written for a pair before verification
    "min_inliers": 15,              # two-view inliers for a verified pair
    # ... and for a retrieval pair that is no sequential neighbour (a loop closure): on demo
    # seed 11 B, 2-4 % of those with 15-29 inliers joined places > 15 mm apart (none above 30),
    # and they misplaced a whole stretch of both videos
    "retrieval_min_inliers": 30,
    # ... and never between two EM-tracked keyframes whose sensors were further apart than this
    # (mm; None: no limit), as COLMAP's spatial matcher does with GPS. A look-alike place
    # verifies with >= 30 inliers too: on 6 demo phantoms, 32 such loop pairs (none correct under
    # the ground truth) joined cameras 16.9-48.6 mm apart and folded a stretch of both videos in
    # 4 of them, while 9563 correct loop pairs joined cameras <= 6.2 mm apart at the 99th
    # percentile and one at 16.3 mm (diagnosis: environment-notes.md, "look-alike places")
    "retrieval_max_prior_distance_mm": 12.0,
    # ... and kept only where at least `loop_min_support` other such loop pairs join keyframes
    # within `loop_support_window` mapped keyframes of both of its ends (a loop closure is a
    # place two passes share, seen from several keyframes of each; a look-alike match is a
    # single coincidence). On 6 demo phantoms the correct loop pairs had a median of 22-24
    # supporters and 0.3-1.3 % fewer than 5; the 31 false ones had at most 3
    "loop_min_support": 5,
    "loop_support_window": 6,
    "ransac_px": 1.0,               # essential-matrix RANSAC threshold, px
    "mapper": "incremental",        # incremental | global
    # incremental mapper: a frame registers on >= this many PnP inliers / this inlier share.
    # COLMAP's 30 / 0.25 broke the model where the scope swings past the ridge between two
    # infundibula (close, bright wall, short tracks); 15 / 0.1 keep it in one piece.
    "abs_pose_min_inliers": 15,
    "abs_pose_min_inlier_ratio": 0.1,
    "ba_global_ratio": 1.25,        # global BA after the model grew by this factor (COLMAP: 1.1)
    # Ceres stops a bundle adjustment when the cost changes by less than this share per step
    # (COLMAP: 0, so only the iteration limit or the gradient stops it) -- global BA was 3/4
    # of the mapping time. The local BA keeps COLMAP's 0: stopped early at 1e-5 it let the
    # mapper collapse 572-643 of demo seed 1 phantom A's 1431 keyframes to ~1/5000 scale (2 of
    # 2 mappings); at 0 none collapsed.
    "ba_global_function_tolerance": 1e-5,
    "ba_local_function_tolerance": 0.0,
    "ba_global_max_iterations": 30,  # per global bundle adjustment (COLMAP: the solver default)
    "min_registered_fraction": 0.5,  # fail below this share of keyframes in the largest model
    # An incomplete model: the mapper's 2-thread bundle adjustment does not repeat exactly.
    # One mapping of the tiny cohort in CI (the suite ran 2x slower there than the stop before)
    # left 120 of 958 keyframes out of the largest model; 4 mappings here (seeds 0-2, one on a
    # loaded machine) held 956. Below this share the database is mapped again with the next
    # mapper seeds, up to `incomplete_remap_attempts` times, and the model holding the most
    # keyframes is kept (demo models hold 0.99-1.0).
    "incomplete_below_fraction": 0.95,
    "incomplete_remap_attempts": 1,
    # Scale collapse: the mapper can shrink a weakly attached part of the model to a point (demo
    # seed 1, phantom A: 587 of 1427 keyframes, their points at ~1/5000 of the usual depth, a
    # consistent miniature that no CT similarity can place). A registered image whose median
    # point depth is below this share of the model's median (healthy models: >= 0.5) is
    # collapsed; such images are deregistered and the mapper continues from the rest, at most
    # `collapse_retries` times; whatever is still collapsed stays unregistered. Whether the
    # continuation places them right is luck (environment-notes.md, "scale collapse").
    "collapse_depth_ratio": 0.2,
    "collapse_retries": 1,
    # Position priors: the keyframes of an EM-tracked reference video carry their EM sensor
    # position (tracker frame, mm) into the mapper, whose global bundle adjustments then hold
    # the model to the track (COLMAP's pose priors) and whose models come out in the tracker's
    # frame at millimetre scale. The scale gauge is what a scale collapse and the drift across
    # weakly connected junctions lose; the priors fix it.
    "em_position_priors": True,
    "em_prior_std_mm": 1.0,         # position prior standard deviation per axis, mm
    # Cauchy loss on the priors (COLMAP's scale: chi2(3) 95 %). Off: a stretch that drifts far
    # from its priors then costs quadratically, where the Cauchy loss all but ignores it. On
    # demo seed 7's two reference databases, with the loss 5 of 9 mappings (mapper seeds 0-3,
    # some under load) left a stretch of both videos 4-28 mm off; without it none of 9 quiet
    # ones did, and the demo's own run under load one, 4.6 mm (environment-notes.md).
    "em_prior_robust_loss": False,
    "seed": 0,
    "num_threads": -1,              # COLMAP threads (-1: all cores)
}


class ReconstructionError(RuntimeError):
    """The reference SfM failed or registered too few frames."""


class Keyframe(NamedTuple):
    """One keyframe of :func:`select_keyframes`."""

    name: str                                # image name relative to the frames root
    frame: int                               # source frame index
    features: Features
    global_descriptor: np.ndarray | None     # (D,) float32 NetVLAD descriptor, or None
    mapped: bool = True                      # mapped (else registered by PnP afterwards)


@dataclass
class FrameSet:
    """The frames of one reference video, as the frames stage wrote them."""

    video_id: str
    image_dir: Path      # folder of frame images
    table: Path          # frames.parquet
    mask: Path           # mask.png (255 inside the field stop)


def make_conf(conf: dict | None) -> dict:
    out = merge_conf(DEFAULT_CONF, conf, "reconstruct")
    if out["mapper"] not in ("incremental", "global"):
        raise ValueError(f"reconstruct.mapper must be 'incremental' or 'global', not {out['mapper']!r}")
    for key in ("mapping_stride", "localize_neighbours"):
        if int(out[key]) < 1:
            raise ValueError(f"reconstruct.{key} must be >= 1, not {out[key]!r}")
    return out


def feature_mask(mask_path: Path, erode_px: int = 4) -> np.ndarray:
    """(h, w) uint8 mask for detection: the field stop eroded so its rim yields no features."""
    m = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ReconstructionError(f"{mask_path}: cannot read the field-stop mask")
    return cv2.erode((m > 127).astype(np.uint8) * 255, np.ones((2 * erode_px + 1,) * 2, np.uint8))


def select_keyframes(fs: FrameSet, extractor, conf: dict,
                     describe: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                     workers: int = 1) -> list[Keyframe]:
    """The keyframes of one video, in video order, with their features.

    ``describe`` (grey image, feature mask) -> (D,) global descriptor, e.g. a
    :class:`calyxcheck.netvlad.NetVLADDescriptor`: called on each keyframe's image (read once
    for both) and kept as :attr:`Keyframe.global_descriptor`; None leaves that None.
    ``workers`` >= 2: the frames are read and their features extracted that many frames at a
    time in threads (:func:`calyxcheck.threads.ordered_map`); the keyframes are the same.
    """
    table = pq.read_table(fs.table)
    frames = table["frame"].to_numpy()
    files = table["file"].to_pylist()
    sharp = table["sharpness"].to_numpy()
    mask = feature_mask(fs.mask)
    cut = conf["min_sharpness_rel"] * float(np.median(sharp))
    out: list[Keyframe] = []
    last: Features | None = None
    since = 0
    stride = int(conf.get("mapping_stride", 1))
    last_mapped: Features | None = None
    since_mapped = 0              # keyframes since the last mapped one
    prev: Features | None = None  # the last keyframe, when it is not mapped
    rel = Path(fs.image_dir).parent.name + "/" + Path(fs.image_dir).name

    def read_and_extract(item) -> tuple[np.ndarray, Features] | None:
        _, name, s = item
        if s < cut:
            return None
        grey = cv2.imread(str(Path(fs.image_dir) / name), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise ReconstructionError(f"{Path(fs.image_dir) / name}: cannot read frame image")
        return grey, extractor(grey, mask)

    with own_threads_only(opencv=workers >= 2):
        for (frame, name, _), done in ordered_map(read_and_extract, zip(frames, files, sharp),
                                                  workers, name="keyframes"):
            since += 1
            if done is None:
                continue
            grey, f = done
            if len(f) < 20:
                continue
            # a frame that matches its reference by fewer than 30 features is kept (mapped):
            # the view changed a lot, and the chain must not break there
            keep = (last is None or since >= conf["max_keyframe_gap"]
                    or _moved(last, f, conf["min_flow_px"]))
            if keep:
                g = None if describe is None else np.asarray(describe(grey, mask), np.float32)
                mapped = stride <= 1 or last_mapped is None
                if not mapped and not _overlaps(last_mapped, f, conf):
                    # the chain of mapped keyframes must not lose its overlap: where this one
                    # shares too little with the last mapped keyframe, the one before it is
                    # mapped (it still overlaps), and this one is judged against that
                    mapped = prev is None
                    if prev is not None:
                        out[-1] = out[-1]._replace(mapped=True)
                        last_mapped, since_mapped, prev = prev, 0, None
                        mapped = not _overlaps(last_mapped, f, conf)
                mapped = mapped or since_mapped + 1 >= stride
                out.append(Keyframe(f"{rel}/{name}", int(frame), f, g, mapped))
                last, since = f, 0
                if mapped:
                    last_mapped, since_mapped, prev = f, 0, None
                else:
                    since_mapped, prev = since_mapped + 1, f
    log.info("%s: %d keyframes of %d frames, %d to map (median %d features)", fs.video_id, len(out),
             len(frames), sum(k.mapped for k in out), int(np.median([len(k.features) for k in out])) if out else 0)
    return out


def _overlaps(ref: Features, f: Features, conf: dict) -> bool:
    """Whether the keyframe ``f`` is close enough to the mapped keyframe ``ref`` to be left out
    of the mapping: they share at least ``mapping_min_matches`` matches (and at least 30), whose
    median image motion stays below ``mapping_min_flow_px`` (None: any motion)."""
    n, flow = _matches_and_motion(ref, f)
    bound = conf["mapping_min_flow_px"]
    return n >= max(30, int(conf["mapping_min_matches"])) and (bound is None or flow < bound)


def _moved(ref: Features, f: Features, min_flow_px: float) -> bool:
    """Whether the median image motion of ``f``'s matches to ``ref`` reaches ``min_flow_px``
    -- or they share fewer than 30 matches."""
    n, flow = _matches_and_motion(ref, f)
    return n < 30 or flow >= min_flow_px


def _matches_and_motion(ref: Features, f: Features) -> tuple[int, float]:
    """Number of matches between two keyframes, and their median image motion (px; inf when
    there are none)."""
    m = match(ref.descriptors, f.descriptors)
    if not len(m):
        return 0, float("inf")
    return len(m), float(np.median(np.linalg.norm(ref.keypoints[m[:, 0]] - f.keypoints[m[:, 1]], axis=1)))


def make_pairs(videos: list[str], conf: dict, vlad: np.ndarray,
               positions: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Sequential pairs within each video plus retrieval pairs; (i, j) with i < j, unique.

    videos : (n,) video id per keyframe, in video order; vlad : (n, D) L2-normalised global
    descriptors (VLAD or NetVLAD); positions : (n, 3) EM position priors, mm, NaN where a
    keyframe has none. A retrieval pair of two keyframes with priors further apart than
    ``conf['retrieval_max_prior_distance_mm']`` is not made: the next most similar keyframe
    within reach takes its place. Sequential pairs are never dropped.
    """
    n = len(videos)
    pairs: set[tuple[int, int]] = set()
    vid = np.asarray(videos)
    for i in range(n):
        for j in range(i + 1, min(n, i + 1 + conf["sequential_overlap"])):
            if vid[j] == vid[i]:
                pairs.add((i, j))
    if conf["retrieval_k"] > 0 and n > 1:
        idx = np.arange(n)
        skip = (vid[:, None] == vid[None, :]) & (np.abs(idx[:, None] - idx[None, :]) <= conf["sequential_overlap"])
        skip |= too_far(positions, conf.get("retrieval_max_prior_distance_mm"), n)
        for i, row in enumerate(top_k(vlad, vlad, conf["retrieval_k"], exclude=skip)):
            for j in row:
                if not skip[i, j]:  # top_k pads with excluded ones when fewer are left (short videos)
                    pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def too_far(positions: np.ndarray | None, max_mm: float | None, n: int) -> np.ndarray:
    """(n, n) bool: True where both keyframes have a position prior (``positions`` (n, 3) mm,
    NaN rows: none) and they are more than ``max_mm`` apart; all False without either."""
    if positions is None or max_mm is None:
        return np.zeros((n, n), bool)
    p = np.asarray(positions, float).reshape(n, 3)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)  # NaN where either lacks a prior
    with np.errstate(invalid="ignore"):
        return d > float(max_mm)


def mapped_names(keyframes_parquet: Path) -> list[str] | None:
    """The names of the keyframes that ``reconstruct`` mapped (``keyframes.parquet`` column
    ``mapped``), or None where it mapped them all (or the file predates that column, or is
    missing)."""
    path = Path(keyframes_parquet)
    if not path.is_file() or "mapped" not in pq.read_schema(path).names:
        return None
    tab = pq.read_table(path, columns=["name", "mapped"]).to_pydict()
    if all(tab["mapped"]):
        return None
    return [n for n, m in zip(tab["name"], tab["mapped"]) if m]


def localization_pairs(videos: list[str], mapped: np.ndarray, neighbours: int) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of each unmapped keyframe with the ``neighbours`` nearest mapped
    keyframes before it and after it in its video (indices into the keyframes)."""
    vid = np.asarray(videos)
    pairs = set()
    for v in dict.fromkeys(videos):
        idx = np.flatnonzero(vid == v)
        anchors = idx[mapped[idx]]
        for i in idx[~mapped[idx]]:
            k = int(np.searchsorted(anchors, i))
            for j in anchors[max(0, k - neighbours):k + neighbours]:
                pairs.add((min(int(i), int(j)), max(int(i), int(j))))
    return sorted(pairs)


def reconstruct(frame_sets: list[FrameSet], camera: Camera, frames_root: Path, out_dir: Path,
                conf: dict | None = None, em_tracks: dict[str, Path] | None = None) -> dict:
    """Build the reference model of one phantom.

    Parameters
    ----------
    frame_sets : the phantom's reference videos.
    camera : calibrated intrinsics (held fixed in bundle adjustment).
    frames_root : folder the image names are relative to (``{results}/frames``).
    out_dir : receives ``database.db``, ``sfm/`` (the largest model, COLMAP binary),
        ``keyframes.parquet`` and ``reconstruction.json``.

    With ``conf['netvlad_checkpoint']`` set, the retrieval pairs come from NetVLAD descriptors
    of the keyframes (same field-stop mask as the features), stored in ``keyframes.parquet`` as
    the column ``global_descriptor`` (list<float32>, L2 = 1) for localization; the summary's
    ``retrieval`` says ``netvlad`` or ``vlad``.

    ``em_tracks``: video id -> EM track TSV (:func:`calyxcheck.io.read_em_track`) of the
    EM-tracked reference videos; with ``em_position_priors`` their keyframes' sensor positions
    are the mapper's position priors (:func:`position_priors`), and the summary's
    ``position_priors`` says how many.

    Returns the summary written to ``reconstruction.json``; raises ReconstructionError when the
    largest model holds fewer than ``min_registered_fraction`` of the keyframes.
    """
    import pycolmap

    conf = make_conf(conf)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    extractor = make_extractor(conf["features"])
    ftype = extractor.conf["type"]
    # NetVLAD runs on each keyframe inside select_keyframes (one image read per frame); its
    # time, model loading included, is counted in retrieval_s, not features_s
    netvlad_s = 0.0
    describe = None
    if conf["netvlad_checkpoint"] is not None:
        t = time.perf_counter()
        net = _netvlad(conf, extractor.conf)
        netvlad_s = time.perf_counter() - t

        def describe(grey: np.ndarray, mask: np.ndarray) -> np.ndarray:
            nonlocal netvlad_s
            t = time.perf_counter()
            g = net(grey, mask)
            netvlad_s += time.perf_counter() - t
            return g

    keyframes: list[Keyframe] = []
    videos: list[str] = []
    n_frames = 0
    workers = _workers(conf["num_threads"])
    for fs in frame_sets:
        n_frames += pq.read_metadata(fs.table).num_rows
        kf = select_keyframes(fs, extractor, conf, describe, workers=workers)
        keyframes += kf
        videos += [fs.video_id] * len(kf)
    if len(keyframes) < 10:
        raise ReconstructionError(f"only {len(keyframes)} usable keyframes in "
                                  f"{', '.join(f.video_id for f in frame_sets)}")
    timings["features_s"] = time.perf_counter() - t0 - netvlad_s

    t = time.perf_counter()
    if describe is None:
        vocab = Vocabulary.train([k.features.descriptors for k in keyframes],
                                 k=conf["vocabulary_size"], seed=conf["seed"])
        vlad = np.stack([vocab.vlad(k.features.descriptors) for k in keyframes])
    else:
        vlad = np.stack([k.global_descriptor for k in keyframes])
    timings["retrieval_s"] = time.perf_counter() - t + netvlad_s
    names = [k.name for k in keyframes]
    mapped = np.array([k.mapped for k in keyframes], bool)
    priors = (position_priors(keyframes, videos, em_tracks or {})
              if conf["em_position_priors"] else {})
    positions = np.array([priors.get(n, (np.nan,) * 3) for n in names], float).reshape(len(names), 3)
    timings.update(matching_s=0.0, mapping_s=0.0)
    strided_first = None
    while True:
        t = time.perf_counter()
        sub = np.flatnonzero(mapped)
        sub_videos = [videos[k] for k in sub]
        pairs = {(int(sub[i]), int(sub[j])) for i, j in make_pairs(sub_videos, conf, vlad[sub], positions[sub])}
        # the retrieval pairs that are not sequential neighbours: loop closures, held to
        # retrieval_min_inliers (a look-alike place elsewhere in the phantom verifies with few)
        loops = pairs - {(int(sub[i]), int(sub[j]))
                         for i, j in make_pairs(sub_videos, dict(conf, retrieval_k=0), vlad[sub])}
        pairs = sorted(pairs | set(localization_pairs(videos, mapped, int(conf["localize_neighbours"]))))
        timings["retrieval_s"] += time.perf_counter() - t
        log.info("%d keyframes (%d to map), %d pairs", len(keyframes), int(mapped.sum()), len(pairs))

        t = time.perf_counter()
        db_path = out_dir / "database.db"
        ranks = _video_ranks(videos, mapped)
        ids, n_verified, loop_stats = _write_database(db_path, keyframes, pairs, camera, frames_root,
                                                      ftype, make_matcher(extractor.conf), conf,
                                                      workers, priors, loops, videos, ranks)
        timings["matching_s"] += time.perf_counter() - t

        t = time.perf_counter()
        tmp = out_dir / "sfm_models"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        to_map = None if mapped.all() else [n for n, m in zip(names, mapped) if m]
        # a strided mapping is not mapped again with the next seed: the fallback below follows
        best, n_models, collapse, mapping = _map_complete(
            db_path, frames_root, tmp, conf if to_map is None else dict(conf, incomplete_remap_attempts=0),
            len(keyframes), to_map)
        timings["mapping_s"] += time.perf_counter() - t
        n_reg = 0 if best is None else int(best.num_reg_images())
        if to_map is None or n_reg >= conf["incomplete_below_fraction"] * len(keyframes):
            break
        # the mapped keyframes did not hold together (fast views, short tracks): the default
        # path, every keyframe mapped, on a database of its own pairs
        log.warning("the strided mapping (%d of %d keyframes mapped, reconstruct.mapping_stride) "
                    "holds %d keyframes (< %.0f %%, reconstruct.incomplete_below_fraction): "
                    "matching and mapping again with every keyframe mapped", int(mapped.sum()),
                    len(keyframes), n_reg, 100 * conf["incomplete_below_fraction"])
        strided_first = {"n_mapped_keyframes": int(mapped.sum()), "n_registered": n_reg,
                         "n_pairs": len(pairs), "mapping": mapping,
                         "timings_s": {k: round(v, 2) for k, v in timings.items()}}
        mapped[:] = True
    if best is None:
        raise ReconstructionError(f"{out_dir}: COLMAP reconstructed no model from "
                                  f"{len(keyframes)} keyframes of {', '.join(dict.fromkeys(videos))} "
                                  f"({n_verified} verified pairs)")
    sfm_dir = out_dir / "sfm"
    shutil.rmtree(sfm_dir, ignore_errors=True)
    sfm_dir.mkdir()
    best.write(sfm_dir)
    shutil.rmtree(tmp, ignore_errors=True)

    registered = {img.name for img in best.images.values() if img.has_pose}
    columns = {
        "video_id": videos,
        "frame": [k.frame for k in keyframes],
        "name": names,
        "image_id": [int(ids[n]) for n in names],
        "n_features": [len(k.features) for k in keyframes],
        "registered": [n in registered for n in names],
        "mapped": mapped.tolist(),
    }
    if describe is not None:            # the file is unchanged without NetVLAD
        columns["global_descriptor"] = _list_column(vlad)
    tab = pa.table(columns)
    atomic_write_parquet(tab, out_dir / "keyframes.parquet")
    frac = len(registered) / len(keyframes)
    summary = {
        "n_frames": n_frames,
        "n_keyframes": len(keyframes),
        "n_pairs": len(pairs),
        "n_verified_pairs": n_verified,
        # loop pairs with enough inliers, and those left out for want of support
        "loops": loop_stats,
        "n_models": n_models,
        "n_mapped_keyframes": int(mapped.sum()),
        # a strided mapping that did not hold together, before every keyframe was mapped
        **({} if strided_first is None else {"strided_first": strided_first}),
        "n_registered": len(registered),
        "registered_fraction": frac,
        "n_points": int(best.num_points3D()),
        "reprojection_px": float(best.compute_mean_reprojection_error()),
        "collapse": collapse,
        "mapping": mapping,
        "position_priors": {"n_keyframes": len(priors), "std_mm": float(conf["em_prior_std_mm"]),
                            "videos": sorted({v for n, v in zip(names, videos) if n in priors})},
        "per_video_registered": {v: float(np.mean([n in registered for n, vv in zip(names, videos) if vv == v]))
                                 for v in dict.fromkeys(videos)},
        "retrieval": "vlad" if describe is None else "netvlad",
        **({} if describe is None else {"netvlad_checkpoint": str(conf["netvlad_checkpoint"]),
                                        "netvlad_dim": int(vlad.shape[1])}),
        "timings_s": {k: round(v, 2) for k, v in timings.items()},
        "conf": {**conf, "features": extractor.conf},  # resolved: what localization must use
    }
    atomic_write_json(out_dir / "reconstruction.json", summary)
    log.info("largest model: %d/%d keyframes (%.1f %%), %d points, %.2f px; %s", len(registered),
             len(keyframes), 100 * frac, summary["n_points"], summary["reprojection_px"], summary["timings_s"])
    if frac < conf["min_registered_fraction"]:
        per_video = {v: [0, 0] for v in dict.fromkeys(videos)}
        for v, n in zip(videos, names):
            per_video[v][0] += n in registered
            per_video[v][1] += 1
        which = ", ".join(f"{v} {k}/{m}" for v, (k, m) in per_video.items())
        raise ReconstructionError(
            f"{out_dir}: only {100 * frac:.0f} % of {len(keyframes)} keyframes of the reference "
            f"videos ({which} registered) are in the largest model "
            f"(minimum {100 * conf['min_registered_fraction']:.0f} %); the reference videos may be too "
            f"blurred or too fast, or need more pairs (reconstruct.retrieval_k)")
    return summary


def position_priors(keyframes: list[Keyframe], videos: list[str],
                    em_tracks: dict[str, Path]) -> dict[str, np.ndarray]:
    """Keyframe name -> (3,) EM sensor position (tracker frame, mm) at the keyframe's source
    frame, for the keyframes of the videos in ``em_tracks`` (video id -> EM TSV). A keyframe
    whose frame the track lacks gets none."""
    out: dict[str, np.ndarray] = {}
    for video, path in em_tracks.items():
        try:
            frame, pos = read_em_track(path)
        except (OSError, ValueError) as e:
            raise ReconstructionError(f"{path}: cannot read the EM track of {video}: {e}") from e
        at = dict(zip(frame.tolist(), pos))
        for k, v in zip(keyframes, videos):
            if v == video and k.frame in at:
                out[k.name] = np.asarray(at[k.frame], float)
    return out


def _write_database(db_path: Path, keyframes: list[Keyframe], pairs: list[tuple[int, int]],
                    camera: Camera, frames_root: Path, ftype: str, matcher, conf: dict,
                    workers: int, priors: dict[str, np.ndarray] | None,
                    loops: set[tuple[int, int]], videos: list[str],
                    ranks: np.ndarray) -> tuple[dict[str, int], int, dict]:
    """A fresh COLMAP database at ``db_path``: one camera with the calibrated OPENCV
    parameters, one image per keyframe with its keypoints and descriptors, and for each pair
    (indices into ``keyframes``) its matches and, where verified, its two-view geometry.
    ``priors``: keyframe name -> (3,) position prior (mm, Cartesian) with an isotropic
    covariance of ``em_prior_std_mm`` squared. A pair in ``loops`` is verified only with at
    least ``retrieval_min_inliers`` inliers (the others: ``min_inliers``) and only with the
    support of :func:`supported_loops` (``videos``, ``ranks``: per keyframe, its video id and
    its rank among its video's mapped keyframes). Returns (image id per keyframe name, number of
    verified pairs, ``{"n_candidates", "n_unsupported"}`` of the loop pairs)."""
    import pycolmap

    db_path.unlink(missing_ok=True)
    pycolmap.Database.open(db_path).close()  # import_images wants an existing database
    names = [k.name for k in keyframes]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    reader.camera_params = ",".join(f"{p:.10g}" for p in camera.to_colmap_params())
    pycolmap.import_images(db_path, frames_root, pycolmap.CameraMode.SINGLE, names, reader)
    db = pycolmap.Database.open(db_path)
    ids = {img.name: img.image_id for img in db.read_all_images()}
    missing = [n for n in names if n not in ids]
    if missing:
        raise ReconstructionError(f"COLMAP did not import {len(missing)} images, e.g. {missing[0]}")
    cov = np.eye(3) * float(conf["em_prior_std_mm"]) ** 2
    camera_ids = {img.image_id: img.camera_id for img in db.read_all_images()}
    for name, pos in (priors or {}).items():
        data = pycolmap.data_t(sensor_id=pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA,
                                                           id=camera_ids[ids[name]]), id=ids[name])
        db.write_pose_prior(pycolmap.PosePrior(
            corr_data_id=data, position=pos, position_covariance=cov,
            coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    for name, _, f, *_ in keyframes:
        kp = np.concatenate([f.keypoints + 0.5, f.scales[:, None], np.zeros((len(f), 1), np.float32)],
                            axis=1).astype(np.float32)
        db.write_keypoints(ids[name], kp)
        db.write_descriptors(ids[name], pycolmap.FeatureDescriptors(
            colmap_descriptor_type(ftype), encode_descriptors(f.descriptors, ftype)))
    n_verified = 0

    def write_geometry(i: int, j: int, m: np.ndarray, geometry: tuple) -> None:
        inl, E, R_rel, t_rel = geometry
        db.write_two_view_geometry(ids[names[i]], ids[names[j]], pycolmap.TwoViewGeometry(
            config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED, E=E,
            cam2_from_cam1=pycolmap.Rigid3d(pycolmap.Rotation3d(R_rel), t_rel),
            inlier_matches=m[inl].astype(np.uint32)))

    candidates: dict[tuple[int, int], tuple[np.ndarray, tuple]] = {}  # loop pairs, held back
    pair_results = match_pairs([k.features for k in keyframes], pairs, matcher, camera, conf,
                               workers=workers)
    for k, ((i, j), (m, geometry)) in enumerate(zip(pairs, pair_results)):
        if len(m) >= conf["min_matches"]:
            db.write_matches(ids[names[i]], ids[names[j]], m.astype(np.uint32))
            loop = (i, j) in loops
            if geometry[0].sum() >= conf["retrieval_min_inliers" if loop else "min_inliers"]:
                if loop:
                    candidates[i, j] = (m, geometry)
                else:
                    write_geometry(i, j, m, geometry)
                    n_verified += 1
        if (k + 1) % max(1, len(pairs) // 10) == 0:
            log.info("matched and verified %d/%d pairs (%d verified, %d loop pairs to check)",
                     k + 1, len(pairs), n_verified, len(candidates))
    keep = supported_loops(list(candidates), videos, ranks, int(conf["loop_support_window"]),
                           int(conf["loop_min_support"]))
    for (i, j), (m, geometry) in candidates.items():
        if (i, j) in keep:
            write_geometry(i, j, m, geometry)
            n_verified += 1
    db.close()
    if len(keep) < len(candidates):
        log.info("%d of %d loop pairs left out: fewer than %d other loop pairs join the keyframes "
                 "around both ends (reconstruct.loop_min_support)", len(candidates) - len(keep),
                 len(candidates), int(conf["loop_min_support"]))
    return ids, n_verified, {"n_candidates": len(candidates),
                             "n_unsupported": len(candidates) - len(keep)}


def _video_ranks(videos: list[str], mapped: np.ndarray) -> np.ndarray:
    """(n,) int: each keyframe's rank among the mapped keyframes of its video (unmapped ones:
    the rank of the next mapped one), keyframes in video order."""
    ranks = np.zeros(len(videos), np.int64)
    count: dict[str, int] = {}
    for k, (v, m) in enumerate(zip(videos, mapped)):
        ranks[k] = count.get(v, 0)
        count[v] = ranks[k] + int(bool(m))
    return ranks


def supported_loops(loops: list[tuple[int, int]], videos: list[str], ranks: np.ndarray,
                    window: int, min_support: int) -> set[tuple[int, int]]:
    """The loop pairs (i, j) (keyframe indices) that at least ``min_support`` other loop pairs
    of the list support: a pair (i', j') whose ends lie, in the same videos, within ``window``
    ranks (``ranks`` (n,): rank among the video's mapped keyframes) of i and j, either way
    round. Two passes through one place give a band of such pairs; a look-alike match between
    two places is a lone one."""
    if min_support <= 0 or not loops:
        return set(loops)
    vid = np.asarray(videos)
    a = np.array([p[0] for p in loops])
    b = np.array([p[1] for p in loops])
    # both orientations, grouped by the ordered pair of videos
    ends = np.concatenate([np.c_[a, b], np.c_[b, a]])
    owner = np.concatenate([np.arange(len(loops))] * 2)
    keep: set[tuple[int, int]] = set()
    groups: dict[tuple[str, str], list[int]] = {}
    for r, (x, y) in enumerate(ends):
        groups.setdefault((vid[x], vid[y]), []).append(r)
    for (va, vb), rows in groups.items():
        rows = np.asarray(rows)
        ra, rb = ranks[ends[rows, 0]], ranks[ends[rows, 1]]
        near = (np.abs(ra[:, None] - ra[None, :]) <= window) & (np.abs(rb[:, None] - rb[None, :]) <= window)
        own = owner[rows]
        for q in range(len(rows)):
            others = np.unique(own[near[q]])
            if np.count_nonzero(others != own[q]) >= min_support:
                keep.add(loops[own[q]])
    return keep


def _workers(num_threads: int) -> int:
    """COLMAP's thread convention (<= 0: all cores) -> a thread count."""
    return int(num_threads) if int(num_threads) > 0 else (os.cpu_count() or 1)


def match_pairs(features: list[Features], pairs: list[tuple[int, int]], matcher, camera: Camera,
                conf: dict, workers: int = 1, chunk: int = 32) -> Iterator[tuple[np.ndarray, tuple]]:
    """Match and verify image pairs -> per pair, in order, ``(matches (k, 2) int32,
    (inliers (k,) bool, E, R, t))`` as :func:`~calyxcheck.features.verify_pair` returns them
    (no verification below ``conf['min_matches']`` matches: inliers all False).

    features : per image; pairs : (i, j) indices into it. With ``workers`` >= 2, chunks of
    ``chunk`` pairs run in that many threads (NumPy's product, torch's operators and OpenCV's
    RANSAC release the GIL; OpenCV is held to one thread meanwhile, and BLAS always,
    :mod:`calyxcheck.threads`), at most ``2 * workers`` chunks ahead; the results are the same
    as with one worker. That holds for the nn-ratio matcher and for LightGlue on the CPU, whose
    threads each run one pair at a time on one torch thread (the forward pass keeps no state;
    2 threads: ~1.9x the pairs per second of one). LightGlue on a GPU runs in the calling
    thread.
    """
    learned_cpu = bool(getattr(matcher, "torch_cpu", False))
    if not getattr(matcher, "parallel", False):
        workers = 1
    # undistorted normalized keypoints once per image, not twice per pair (~1.5 ms per call);
    # all of them before the threads start, which then only read them
    normalized = {i: normalized_keypoints(camera, features[i].keypoints)
                  for i in sorted({i for pair in pairs for i in pair})}

    def one(i: int, j: int) -> tuple[np.ndarray, tuple]:
        fi, fj = features[i], features[j]
        m = matcher(fi, fj)
        if len(m) < conf["min_matches"]:
            return m, (np.zeros(len(m), bool), None, np.eye(3), np.zeros(3))
        # OpenCV's USAC essential-matrix RANSAC on undistorted points, ~10x faster here than
        # COLMAP's verification; COLMAP's mappers read the inliers and E from the database
        return m, verify_pair(fi.keypoints, fj.keypoints, m, camera, conf["ransac_px"],
                              normalized=(normalized[i], normalized[j]))

    blocks = (pairs[k:k + chunk] for k in range(0, len(pairs), chunk))
    with own_threads_only(opencv=workers >= 2), _torch_threads(1 if learned_cpu and workers >= 2 else 0):
        for _, results in ordered_map(lambda block: [one(i, j) for i, j in block], blocks, workers,
                                      depth=2 * workers, name="match"):
            yield from results


def _torch_threads(n: int):
    """torch's CPU thread count ``n`` within (0: untouched, and torch not imported): set once
    here, so that the matcher's own per-call setting in each worker thread finds it and leaves
    it alone, instead of two threads restoring each other's."""
    if n <= 0:
        return contextlib.nullcontext()
    from .learned import torch_threads

    return torch_threads(n)


def _netvlad(conf: dict, features_conf: dict):
    """The :class:`calyxcheck.netvlad.NetVLADDescriptor` of ``conf['netvlad_checkpoint']``, on
    the torch device of the features; a checkpoint that cannot be used is a
    ReconstructionError naming the file."""
    from .netvlad import NetVLADDescriptor, NetVLADUnavailable

    try:
        return NetVLADDescriptor(conf["netvlad_checkpoint"],
                                 device=str(features_conf.get("device", "auto")),
                                 resize_px=conf["netvlad_resize_px"],
                                 # the job's cores; -1 (all) leaves torch's own setting
                                 num_threads=max(0, int(conf["num_threads"])))
    except (NetVLADUnavailable, ValueError) as e:
        raise ReconstructionError(f"reconstruct.netvlad_checkpoint: {e}") from e


def _list_column(rows: np.ndarray) -> pa.Array:
    """(n, D) float32 -> a list<float32> column of n rows of D values."""
    rows = np.ascontiguousarray(rows, np.float32)
    n, d = rows.shape
    offsets = pa.array(np.arange(n + 1, dtype=np.int64) * d, pa.int32())   # raises past 2**31
    return pa.ListArray.from_arrays(offsets, pa.array(rows.ravel()))


def median_depths(rec) -> dict[int, float]:
    """Image id -> median depth (model units, along the optical axis) of the 3D points the
    image observes, for every registered image that observes at least one."""
    out = {}
    for iid, img in rec.images.items():
        if not img.has_pose:
            continue
        xyz = np.array([rec.points3D[p.point3D_id].xyz for p in img.points2D if p.has_point3D()])
        if len(xyz):
            cfw = img.cam_from_world()
            R, t = np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation)
            out[iid] = float(np.median(xyz @ R[2] + t[2]))
    return out


def collapsed_images(rec, min_depth_ratio: float) -> list[int]:
    """Ids of the registered images whose median point depth (:func:`median_depths`) is below
    ``min_depth_ratio`` x the median over the model's images: parts the mapper shrank towards a
    point. Images observing no point are not judged.

    The reference is the model's median, so a collapse of more than half of the images is not
    recognised as such (the model then is the miniature, consistent in itself)."""
    depths = median_depths(rec)
    if not depths:
        return []
    ref = float(np.median(list(depths.values())))
    return sorted(i for i, d in depths.items() if not d >= min_depth_ratio * ref)


def map_database(db_path: Path, image_root: Path, work: Path, conf: dict,
                 mapped: list[str] | None = None, report: dict | None = None):
    """COLMAP's mapper on a database with :func:`make_conf` settings, the largest model kept
    and a scale collapse in it recovered (:func:`recover_collapse`), in the folder ``work``.

    ``mapped``: names of the images to map (None: all); the database's other images are then
    registered into the model by PnP (:func:`localize_unmapped`). ``report``, when given,
    receives ``n_images`` (the database's), ``n_mapped_registered`` and ``n_localized``.

    Returns ``(model or None when the mapper made none, number of models, collapse summary or
    None)``. The mapper writes to the database; pass a copy to keep the original unchanged."""
    import pycolmap

    models = _map(pycolmap, db_path, image_root, work, conf, image_names=mapped)
    if not models:
        return None, 0, None
    ranked = sorted(models.values(), key=lambda r: -r.num_reg_images())
    best, merged = ranked[0], {"n_models": 0, "n_images": 0}
    if conf["em_position_priors"] and len(ranked) > 1:
        merged = merge_prior_aligned(ranked, read_position_priors(db_path),
                                     3.0 * float(conf["em_prior_std_mm"]))
    if report is not None:
        report["merged"] = merged
    best, collapse = recover_collapse(best, db_path, image_root, work, conf, image_names=mapped)
    if mapped is None:
        return best, len(models), collapse
    n_mapped = int(best.num_reg_images())
    n_localized = localize_unmapped(best, db_path, conf)
    database = pycolmap.Database.open(str(db_path))
    n_images = int(database.num_images())
    database.close()
    if report is not None:
        report.update(n_images=n_images, n_mapped_registered=n_mapped, n_localized=int(n_localized))
    return best, len(models), collapse


def read_position_priors(db_path: Path) -> dict[int, np.ndarray]:
    """Image id -> (3,) position prior (mm) of the database's images that have one."""
    import pycolmap

    database = pycolmap.Database.open(str(db_path))
    try:
        return {int(p.corr_data_id.id): np.asarray(p.position, float)
                for p in database.read_all_pose_priors() if p.has_position()}
    finally:
        database.close()


def prior_residuals(rec, priors: dict[int, np.ndarray]) -> np.ndarray:
    """(k,) distances (mm) of the registered images' camera centres in ``rec`` from their
    position priors, for the k registered images that have one."""
    return np.array([np.linalg.norm(np.asarray(img.projection_center()) - priors[iid])
                     for iid, img in rec.images.items() if img.has_pose and iid in priors])


def merge_prior_aligned(models: list, priors: dict[int, np.ndarray], max_median_mm: float,
                        min_images: int = 10) -> dict:
    """Merge into ``models[0]`` (in place) the other models of the same database that the
    mapper aligned to the position priors as well: the incremental mapper starts a new model
    where the views stop connecting (a stretch that only weak, unverified-looking loop pairs
    would join), and with priors every model holding EM-tracked keyframes comes out in the
    tracker's frame, so they need no joining transform. A model counts as aligned when at
    least ``min_images`` of its registered images have priors and their median distance from
    them is at most ``max_median_mm``; ``models[0]`` itself must be, or nothing is merged.

    The merged images keep their poses; the points whose whole track lies in them are added.
    Returns ``{"n_models": merged models, "n_images": images added}``."""
    import pycolmap

    out = {"n_models": 0, "n_images": 0}

    def aligned(rec) -> bool:
        e = prior_residuals(rec, priors)
        return len(e) >= min_images and float(np.median(e)) <= max_median_mm

    best = models[0]
    if not aligned(best):
        return out
    for other in models[1:]:
        if not aligned(other):
            continue
        new = {iid for iid, img in other.images.items()
               if img.has_pose and not (best.exists_image(iid) and best.images[iid].has_pose)}
        for iid in sorted(new):
            src = other.images[iid]
            if best.exists_image(iid):
                img = best.images[iid]
                img.frame.set_cam_from_world(img.camera_id, src.cam_from_world())
                best.register_frame(img.frame_id)
            else:           # one frame per image here (frame id = image id, as imported)
                best.add_image_with_trivial_frame(pycolmap.Image(
                    name=src.name, camera_id=src.camera_id, image_id=iid,
                    points2D=pycolmap.Point2DList([pycolmap.Point2D(p.xy) for p in src.points2D])),
                    src.cam_from_world())
        for p in other.points3D.values():
            if all(el.image_id in new for el in p.track.elements):
                best.add_point3D(p.xyz, p.track, p.color)
        out["n_models"] += 1
        out["n_images"] += len(new)
    if out["n_models"]:
        best.update_point_3d_errors()
        log.info("merged %d more model(s) aligned to the position priors into the largest: "
                 "%d images added (%d registered)", out["n_models"], out["n_images"], best.num_reg_images())
    return out


def localize_unmapped(rec, db_path: Path, conf: dict) -> int:
    """Register the database's unregistered images into ``rec`` (in place) by COLMAP's PnP on
    the model's points (``IncrementalMapper.register_next_image``: RANSAC with the configured
    ``abs_pose_min_inliers`` / ``abs_pose_min_inlier_ratio``, then a pose refinement with the
    intrinsics fixed); each registered image's inliers join the points' tracks. Neither the
    points nor the mapped images move. With ``conf['triangulate_unmapped']`` the registered
    images' other matches are then triangulated into new points (COLMAP's triangulator and
    point filter). Returns the number registered.

    The images are tried in name order (video, then frame); an image whose matched images are
    not registered finds no 2D-3D correspondences and stays out."""
    import pycolmap

    t = time.perf_counter()
    opts = _incremental_options(pycolmap, conf)
    cache_opts = pycolmap.DatabaseCacheOptions()
    cache_opts.min_num_matches = int(opts.min_num_matches)
    cache_opts.ignore_watermarks = bool(opts.ignore_watermarks)
    database = pycolmap.Database.open(str(db_path))
    try:
        cache = pycolmap.DatabaseCache.create(database, cache_opts)
    finally:
        database.close()
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(rec)
    mapper_opts = opts.get_mapper()
    todo = sorted((img.name, iid) for iid, img in rec.images.items() if not img.has_pose)
    new = [iid for _, iid in todo if mapper.register_next_image(mapper_opts, iid)]
    mapper.end_reconstruction(False)
    # the PnP keeps its RANSAC inliers (COLMAP: 12 px) in the tracks, which the mapper's bundle
    # adjustment and filter would then clean; here the observations off by more than the
    # mapper's filter bound go, and an image left with fewer than the PnP's minimum goes too
    bound = float(mapper_opts.filter_max_reproj_error)
    n_obs = n_dropped = 0
    for iid in new:
        img = rec.images[iid]
        cam = rec.cameras[img.camera_id]
        cfw = img.cam_from_world()
        idx = [k for k, p in enumerate(img.points2D) if p.has_point3D()]
        xyz = np.array([rec.points3D[img.points2D[k].point3D_id].xyz for k in idx]).reshape(-1, 3)
        uv = np.array([img.points2D[k].xy for k in idx]).reshape(-1, 2)
        R, tr = np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation)
        proj = cam.img_from_cam(xyz @ R.T + tr)         # NaN behind the camera
        ok = np.linalg.norm(np.asarray(proj) - uv, axis=1) <= bound
        for k in np.asarray(idx)[~ok]:
            rec.delete_observation(iid, int(k))
        n_obs += int(ok.sum())
        if ok.sum() < int(conf["abs_pose_min_inliers"]):
            rec.deregister_frame(img.frame_id)
            n_dropped += 1
    rec.update_point_3d_errors()
    n_new_points = 0
    if conf["triangulate_unmapped"]:
        # the unmapped keyframes' matches to their mapped neighbours that no point holds yet
        # become points too (the model's wall coverage and the queries' 2D-3D matches need
        # them); the mapper's filter then drops those that reproject badly or are seen at a
        # small angle
        n_before = int(rec.num_points3D())
        mapper.begin_reconstruction(rec)
        tri_opts = opts.get_triangulation()
        for iid in new:
            if rec.images[iid].has_pose:
                mapper.triangulate_image(tri_opts, iid)
        mapper.filter_points(mapper_opts)
        mapper.end_reconstruction(False)
        rec.update_point_3d_errors()
        n_new_points = int(rec.num_points3D()) - n_before
    log.info("registered %d of %d unmapped keyframes into the model by PnP (%d observations "
             "within %.0f px; %d images left with too few dropped again; %d points triangulated), "
             "%.0f s", len(new) - n_dropped, len(todo), n_obs, bound, n_dropped, n_new_points,
             time.perf_counter() - t)
    return len(new) - n_dropped


def _map_complete(db_path: Path, image_root: Path, work: Path, conf: dict, n_keyframes: int,
                  mapped: list[str] | None = None):
    """:func:`map_database` with the configured seed, and again with the next seeds while the
    largest model holds fewer than ``incomplete_below_fraction`` of the ``n_keyframes``
    (at most ``incomplete_remap_attempts`` more mappings) -> ``(model or None, number of
    models, collapse summary, mapping summary)``, for the model holding the most keyframes.

    The mapping summary: ``seeds`` tried, ``n_registered`` per seed, the ``seed`` kept,
    ``merged`` (:func:`merge_prior_aligned`'s count for it), and with ``mapped`` (a strided
    mapping) ``strided``: :func:`map_database`'s report for it.
    (``register``'s new mappings start after the last seed tried.)"""
    tried, n_reg, best, kept = [], [], (None, 0, None), None
    for k in range(int(conf["incomplete_remap_attempts"]) + 1):
        seed = int(conf["seed"]) + k
        if k:
            log.warning("the largest model holds %d of %d keyframes (< %.0f %%, "
                        "reconstruct.incomplete_below_fraction): mapping the database again "
                        "with mapper seed %d", max(n_reg), n_keyframes,
                        100 * conf["incomplete_below_fraction"], seed)
        sub = work / f"seed_{seed}"
        sub.mkdir(parents=True, exist_ok=True)
        report: dict = {}
        rec, n_models, collapse = map_database(db_path, image_root, sub, dict(conf, seed=seed), mapped,
                                               report)
        tried.append(seed)
        n_reg.append(0 if rec is None else int(rec.num_reg_images()))
        if rec is not None and (kept is None or n_reg[-1] > max(n_reg[:-1])):
            best, kept, strided = (rec, n_models, collapse), seed, report
        if max(n_reg) >= conf["incomplete_below_fraction"] * n_keyframes:
            break
    summary = {"seeds": tried, "n_registered": n_reg, "seed": kept}
    if kept is not None:
        # models the position priors placed and that were merged into the largest
        summary["merged"] = strided.pop("merged", {"n_models": 0, "n_images": 0})
    if mapped is not None and kept is not None:
        summary["strided"] = strided
    return (*best, summary)


def recover_collapse(rec, db_path: Path, image_root: Path, work: Path, conf: dict,
                     image_names: list[str] | None = None):
    """Deregister the collapsed images of ``rec`` (:func:`collapsed_images`) and let the mapper
    continue from the rest, at most ``conf['collapse_retries']`` times; images still collapsed
    after that are left unregistered. Returns the model (the input object when nothing
    collapsed, else the largest continued model) and a summary: ``n_collapsed`` (first check),
    ``rounds`` (continuations run), ``n_left_unregistered``. The global mapper cannot continue
    a model: there the collapsed images are only deregistered.

    Points that reproject worse than 4 px (COLMAP's filter bound) once the collapsed images are
    gone are deleted before the mapper continues: the bundle adjustment had pulled the points
    seen on both sides of the collapse between the two scales. ``image_names``: the images the
    continuation may register (None: all), as :func:`map_database`'s ``mapped``."""
    import pycolmap

    conf = make_conf(conf)
    info = {"n_collapsed": 0, "rounds": 0, "n_left_unregistered": 0}
    retries = int(conf["collapse_retries"]) if conf["mapper"] == "incremental" else 0
    for rnd in range(retries + 1):
        bad = collapsed_images(rec, float(conf["collapse_depth_ratio"]))
        if rnd == 0:
            info["n_collapsed"] = len(bad)
        if not bad:
            break
        n_reg = rec.num_reg_images()
        for iid in bad:
            if rec.images[iid].has_pose:          # frames hold one image each here
                rec.deregister_frame(rec.images[iid].frame_id)
        rec.update_point_3d_errors()
        for pid in [pid for pid, p in rec.points3D.items() if not p.error <= 4.0]:
            rec.delete_point3D(pid)
        if rnd == retries:
            info["n_left_unregistered"] = len(bad)
            log.warning("scale collapse: %d of %d registered keyframes still sit at < %.2f x the "
                        "model's median depth; they are left unregistered", len(bad), n_reg,
                        conf["collapse_depth_ratio"])
            break
        log.warning("scale collapse: %d of %d registered keyframes sit at < %.2f x the model's "
                    "median depth; deregistered, mapping continues from the other %d (round %d)",
                    len(bad), n_reg, conf["collapse_depth_ratio"], rec.num_reg_images(), rnd + 1)
        start, out = work / f"collapse_{rnd}_in", work / f"collapse_{rnd}"
        for d in (start, out):
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir(parents=True)
        rec.write(start)
        models = _map(pycolmap, db_path, image_root, out, conf, input_path=start,
                      image_names=image_names)
        info["rounds"] += 1
        if models:
            rec = max(models.values(), key=lambda r: r.num_reg_images())
    return rec, info


def _map(pycolmap, db_path: Path, image_root: Path, out: Path, conf: dict,
         input_path: Path | None = None, image_names: list[str] | None = None) -> dict:
    """COLMAP's mapper on the database -> {index: Reconstruction}; an incremental mapping
    continues the model in ``input_path`` when given. ``image_names``: map only these images
    (None: all)."""
    if conf["mapper"] == "global":
        opts = pycolmap.GlobalPipelineOptions()
        opts.num_threads = int(conf["num_threads"])
        opts.random_seed = int(conf["seed"])
        opts.min_model_size = 10
        # the calibrated intrinsics are held fixed, as in the incremental mapper (the global
        # mapper's bundle adjustment refines focal length and distortion by default)
        ba = opts.mapper.bundle_adjustment
        ba.refine_focal_length = False
        ba.refine_principal_point = False
        ba.refine_extra_params = False
        if image_names is not None:
            opts.image_names = list(image_names)
        return pycolmap.global_mapping(db_path, image_root, out, opts)
    opts = _incremental_options(pycolmap, conf)
    if image_names is not None:
        opts.image_names = list(image_names)
    database = pycolmap.Database.open(str(db_path))
    try:
        # the database's position priors (em_position_priors) hold the global bundle adjustments
        opts.use_prior_position = bool(conf["em_position_priors"]) and database.num_pose_priors() >= 3
    finally:
        database.close()
    opts.use_robust_loss_on_prior_position = bool(conf["em_prior_robust_loss"])
    return pycolmap.incremental_mapping(db_path, image_root, out, opts, input_path=input_path or "")


def _incremental_options(pycolmap, conf: dict):
    """``pycolmap.IncrementalPipelineOptions`` of a :func:`make_conf` configuration."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.multiple_models = True
    opts.random_seed = int(conf["seed"])
    opts.min_model_size = 10
    opts.mapper.abs_pose_min_num_inliers = int(conf["abs_pose_min_inliers"])
    opts.mapper.abs_pose_min_inlier_ratio = float(conf["abs_pose_min_inlier_ratio"])
    opts.ba_global_frames_ratio = float(conf["ba_global_ratio"])
    opts.ba_global_points_ratio = float(conf["ba_global_ratio"])
    opts.ba_global_function_tolerance = float(conf["ba_global_function_tolerance"])
    opts.ba_local_function_tolerance = float(conf["ba_local_function_tolerance"])
    opts.ba_global_max_num_iterations = int(conf["ba_global_max_iterations"])
    opts.num_threads = int(conf["num_threads"])
    return opts


def reference_camera(sets: list[FrameSet], intrinsics: str | Path) -> Camera:
    """The one camera of the reference videos' working frames
    (:func:`calyxcheck.camera.working_camera` of each video's frame table).

    Raises
    ------
    ReconstructionError
        The videos' frames were cropped or scaled differently (the model has one camera).
    """
    from .frames import frames_metadata

    base = Camera.load(intrinsics)
    cams = []
    for fs in sets:
        mask = cv2.imread(str(fs.mask), cv2.IMREAD_GRAYSCALE)
        size = None if mask is None else (mask.shape[1], mask.shape[0])
        try:
            cams.append(working_camera(base, frames_metadata(fs.table), str(intrinsics), size=size))
        except (ValueError, KeyError) as e:
            raise ReconstructionError(f"{fs.table}: {e}") from e
    for fs, cam in zip(sets[1:], cams[1:]):
        a, b = cams[0], cam
        if (a.width, a.height) != (b.width, b.height) or max(
                abs(a.fx - b.fx), abs(a.fy - b.fy), abs(a.cx - b.cx), abs(a.cy - b.cy)) > 1e-6:
            raise ReconstructionError(
                f"reference videos {sets[0].video_id} and {fs.video_id} were cropped or scaled "
                f"differently by the frames stage ({a.width}x{a.height} px, principal point "
                f"({a.cx:.2f}, {a.cy:.2f}) against {b.width}x{b.height}, ({b.cx:.2f}, {b.cy:.2f})); "
                "the reference model has one camera: give their scope one field-of-view mask "
                "(calibration.scopes.<scope>.mask) so that its videos are cropped alike")
    return cams[0]


def reconstruct_main(videos: list[str], tables: list[str], masks: list[str], image_dirs: list[str],
                     intrinsics: str, frames_root: str, out_dir: str, conf: dict, threads: int = 1,
                     em_tracks: dict[str, str] | None = None) -> dict:
    """Workflow entry: the frames stage's outputs of each reference video (and the EM tracks
    of the EM-tracked ones, video id -> TSV) -> the model."""
    cv2.setNumThreads(threads)
    sets = [FrameSet(v, Path(d), Path(t), Path(m)) for v, t, m, d in zip(videos, tables, masks, image_dirs)]
    return reconstruct(sets, reference_camera(sets, intrinsics), Path(frames_root), Path(out_dir),
                       dict(conf, num_threads=threads),
                       em_tracks={v: Path(p) for v, p in (em_tracks or {}).items()})
