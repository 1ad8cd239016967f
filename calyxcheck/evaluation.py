"""Stage 'evaluate': one query video's poses and visitation against whatever truth exists.

Three independent checks, each written only when its truth is available:

``em``
    The paper's protocol (section "Query Localization Accuracy"): 10 % of the localized frames,
    spread over the video, are fiducials that fit the rigid tracker -> CT transform; the error
    is the camera-centre distance on the other 90 % (:func:`calyxcheck.accuracy.em_pose_error`).
    Interpolated (gap-bridged) frames are left out: they are not localizations.
``ground_truth``
    Synthetic cohorts: camera-centre error of every localized frame against the generator's
    pose in the CT frame (no fitting at all), the localized fraction among frames above the
    blur cut, and how many accepted poses are more than ``gross_mm`` from the truth.
``classification``
    Expert annotations (``annotations.tsv``: video_id, calyx_label, visited): per calyx, whether
    the visitation stage's ``visited`` agrees.

Output ``evaluation/{video}.json``::

    {"video_id": ..., "n_frames": ..., "localized_fraction": ...,
     "em": {"mean_mm", "std_mm", "median_mm", "n_fiducials", "n_targets", ...} | null,
     "ground_truth": {"mean_mm", "median_mm", "p90_mm", "max_mm", "far_fraction", "n_frames", "n_gross",
                      "localized_fraction_sharp", "interpolated": {...}} | null,
     "classification": {"n_calyces", "n_correct", "accuracy", "calyces": [...]} | null}
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from .accuracy import em_pose_error, pose_error
from .camera import camera_center, qt_to_pose
from .io import atomic_write_json, read_em_track
from .reference import read_pose_table
from .sheets import read_annotations

log = logging.getLogger(__name__)

GROSS_MM = 10.0


def _centres(poses) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """poses table -> frame (n,), localized (n,), interpolated (n,), centres (n, 3) mm (NaN when
    not localized)."""
    frame = poses["frame"].to_numpy()
    loc = poses["localized"].to_numpy(zero_copy_only=False).astype(bool)
    interp = poses["interpolated"].to_numpy(zero_copy_only=False).astype(bool)
    qt = np.stack([poses[c].to_numpy(zero_copy_only=False).astype(float)
                   for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")], axis=1)
    centres = np.full((len(frame), 3), np.nan)
    if loc.any():
        R, t = qt_to_pose(qt[loc])
        centres[loc] = camera_center(R, t)
    return frame, loc, interp, centres


def measured_centres(poses) -> dict[int, np.ndarray]:
    """frame -> (3,) camera centre (mm) of the localized frames that are not interpolated."""
    frame, loc, interp, centres = _centres(poses)
    return {int(f): c for f, c, keep in zip(frame, centres, loc & ~interp) if keep}


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (h, w) bool masks."""
    return float((a & b).sum()) / float(max((a | b).sum(), 1))


def best_shift_iou(a: np.ndarray, b: np.ndarray) -> tuple[float, int, int]:
    """IoU of (h, w) bool masks ``a`` and ``b`` at the translation ``(dx, dy)`` px of ``b`` that
    maximises their overlap (circular cross-correlation), and that translation."""
    fa, fb = a.astype(np.float32), b.astype(np.float32)
    corr = np.fft.ifft2(np.fft.fft2(fa) * np.conj(np.fft.fft2(fb))).real
    dy, dx = np.unravel_index(int(np.argmax(corr)), corr.shape)
    inter = float(corr.max())
    h, w = a.shape
    return inter / (fa.sum() + fb.sum() - inter), int(dx if dx <= w // 2 else dx - w), \
        int(dy if dy <= h // 2 else dy - h)


def _with_truth(poses, gt_path):
    frame, loc, interp, est = _centres(poses)
    gt_frame, gt_c = read_pose_table(gt_path)
    lookup = dict(zip(gt_frame.tolist(), range(len(gt_frame))))
    have = np.array([f in lookup for f in frame.tolist()], bool)
    if not have.all():
        raise ValueError(f"{gt_path}: no ground-truth pose for {int((~have).sum())} frames of the "
                         f"poses table (e.g. frame {int(frame[~have][0])})")
    gt = gt_c[[lookup[f] for f in frame.tolist()]] if len(frame) else np.zeros((0, 3))
    return frame, loc, interp, est, gt


def ground_truth_errors(poses, gt_path: str | os.PathLike) -> np.ndarray:
    """Camera-centre errors (mm) of the localized, not interpolated frames against synthetic
    ground truth, in frame order: (n_localized,) float."""
    _, loc, interp, est, gt = _with_truth(poses, gt_path)
    real = loc & ~interp
    return np.linalg.norm(est[real] - gt[real], axis=1)


def evaluate_ground_truth(poses, gt_path: str | os.PathLike, gross_mm: float = GROSS_MM) -> dict:
    """Camera-centre error of the localized frames against synthetic ground truth (CT, mm)."""
    frame, loc, interp, est, gt = _with_truth(poses, gt_path)
    reasons = poses["reason"].to_pylist()
    sharp = np.array([r != "blurred" for r in reasons]) | loc
    out: dict = {"n_frames": len(frame),
                 "localized_fraction_sharp": float((loc & ~interp & sharp).sum() / max(1, sharp.sum()))}
    real = loc & ~interp
    if real.any():
        err = np.linalg.norm(est[real] - gt[real], axis=1)
        out.update(pose_error(est[real], gt[real]), n_frames=int(real.sum()),
                   n_gross=int((err > gross_mm).sum()), gross_mm=gross_mm)
    if (loc & interp).any():
        err = np.linalg.norm(est[loc & interp] - gt[loc & interp], axis=1)
        out["interpolated"] = {"n_frames": len(err), "mean_mm": float(err.mean()),
                               "median_mm": float(np.median(err)), "max_mm": float(err.max())}
    return out


def blurred_frames(frames, gt_path: str | os.PathLike, blur_px: float = 8.0) -> np.ndarray:
    """(n,) bool for the frame numbers ``frames`` (n,): True where the synthetic renderer smeared
    the frame over ``blur_px`` pixels or more (its ground-truth column ``n_subframes``: about one
    sub-frame per pixel of image motion during the exposure, at most 16). On the demo cohort
    ordinary frames have 4-5 px of blur at 256 px and the erratic stretches 8-16, while the
    workflow's sharpness cut (``localize.min_sharpness_rel``) marks almost none of them."""
    gt = pq.read_table(gt_path, columns=["frame", "n_subframes"])
    blur = dict(zip(gt["frame"].to_pylist(), gt["n_subframes"].to_pylist()))
    frames = [int(f) for f in np.asarray(frames).tolist()]
    missing = [f for f in frames if f not in blur]
    if missing:
        raise ValueError(f"{gt_path}: no ground truth for {len(missing)} frames (e.g. frame {missing[0]})")
    return np.array([blur[f] >= blur_px for f in frames], bool)


def evaluate_em(poses, em_path: str | os.PathLike, seed: int = 0) -> dict | None:
    """The paper's EM pose error of the localized (not interpolated) frames, or None with fewer
    than 10 of them."""
    frame, loc, interp, est = _centres(poses)
    em_frame, em_pos = read_em_track(em_path)
    lookup = dict(zip(em_frame.tolist(), range(len(em_frame))))
    use = [i for i in np.flatnonzero(loc & ~interp) if int(frame[i]) in lookup]
    if len(use) < 10:
        log.warning("%s: only %d localized frames with EM; no EM pose error", em_path, len(use))
        return None
    return em_pose_error(est[use], em_pos[[lookup[int(frame[i])] for i in use]], seed=seed)


def evaluate_classification(visitation, annotations_tsv: str | os.PathLike, video_id: str) -> dict | None:
    """Per-calyx agreement of ``visited`` with the expert annotation; None when the sheet has no
    rows for this video."""
    rows = [r for r in read_annotations(annotations_tsv) if r["video_id"] == video_id]
    if not rows:
        return None
    ours = {int(c): bool(v) for c, v in zip(visitation["calyx_id"].to_pylist(),
                                            visitation["visited"].to_pylist())}
    scores = dict(zip(visitation["calyx_id"].to_pylist(), visitation["score"].to_pylist()))
    out = []
    for r in rows:
        c, truth = r["calyx_id"], r["visited"]
        if c not in ours:
            raise ValueError(f"{annotations_tsv}: {video_id} calyx {c} is not a calyx of the "
                             f"phantom's CT mesh")
        out.append({"calyx_id": c, "annotated_visited": truth, "visited": ours[c],
                    "score": float(scores[c]), "correct": ours[c] == truth,
                    "intent": r["intent"]})
    n_ok = sum(o["correct"] for o in out)
    return {"n_calyces": len(out), "n_correct": n_ok, "accuracy": n_ok / len(out), "calyces": out}


def evaluate_main(poses_parquet: str | os.PathLike, visitation_parquet: str | os.PathLike, video_id: str,
                  out_json: str | os.PathLike, gt_poses: str | None = None, em_track: str | None = None,
                  annotations: str | None = None, seed: int = 0) -> dict:
    """Workflow entry: write ``evaluation/{video}.json`` (see the module docstring)."""
    poses = pq.read_table(poses_parquet)
    visitation = pq.read_table(visitation_parquet)
    loc = poses["localized"].to_numpy(zero_copy_only=False).astype(bool)
    out = {"video_id": video_id, "n_frames": int(poses.num_rows),
           "localized_fraction": float(loc.mean()) if len(loc) else 0.0,
           "em": evaluate_em(poses, em_track, seed) if em_track else None,
           "ground_truth": evaluate_ground_truth(poses, gt_poses) if gt_poses else None,
           "classification": (evaluate_classification(visitation, annotations, video_id)
                              if annotations else None)}
    atomic_write_json(out_json, out)
    summary = {"localized": round(out["localized_fraction"], 3)}
    if out["ground_truth"] and "mean_mm" in out["ground_truth"]:
        summary["gt_mean_mm"] = round(out["ground_truth"]["mean_mm"], 3)
    if out["em"]:
        summary["em_mean_mm"] = round(out["em"]["mean_mm"], 3)
    if out["classification"]:
        summary["correct"] = f"{out['classification']['n_correct']}/{out['classification']['n_calyces']}"
    log.info("%s: %s -> %s", video_id, summary, Path(out_json))
    return out


def verified_pair_truth(db_path: str | os.PathLike, gt_poses: dict[str, str | os.PathLike],
                        wall_ply: str | os.PathLike, camera, tol_mm: float = 2.0) -> list[dict]:
    """Every verified pair of a reference database against the generator's truth.

    Each inlier match's two keypoints are cast, with the true poses (``gt_poses``: video id ->
    ground-truth pose parquet, camera-from-CT), into the true wall (``wall_ply``, CT mm); the
    match is right where the two wall points lie within ``tol_mm``. ``camera``: the
    :class:`~calyxcheck.camera.Camera` of the database's keypoints (working size). Image names
    must be ``{video}/images/{frame:06d}.jpg``, as the frames stage writes them.

    Returns one dict per verified pair: ``image1``, ``image2`` (names), ``n_inliers``,
    ``right_fraction`` (of the inliers that hit the wall both times; NaN where none did),
    ``offset_mm`` (3,) median wall-point offset, ``camera_distance_mm`` (true centres).
    The database is read from a copy (pycolmap's ``Database.open`` writes to its file).
    """
    import shutil
    import tempfile

    import pycolmap
    import trimesh

    wall = trimesh.load(wall_ply, process=False)
    rays = trimesh.ray.ray_pyembree.RayMeshIntersector(wall)
    truth = {}
    for video, path in gt_poses.items():
        t = pq.read_table(path).to_pydict()
        R, tt = qt_to_pose(np.array([t[c] for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")]).T)
        for f, Ri, ti in zip(t["frame"], R, tt):
            truth[video, int(f)] = (Ri, ti)
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "database.db"
        shutil.copy(db_path, copy)
        db = pycolmap.Database.open(str(copy))
        try:
            names = {im.image_id: im.name for im in db.read_all_images()}
            cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

            def wall_points(iid: int) -> tuple[np.ndarray, np.ndarray]:
                if iid not in cache:
                    name = Path(names[iid])
                    R, t = truth[name.parts[0], int(name.stem)]
                    kp = db.read_keypoints(iid)[:, :2].astype(np.float64) - 0.5  # COLMAP -> OpenCV
                    d = camera.rays_from_pixels(kp) @ R            # R^T d: CT directions
                    c = camera_center(R[None], t[None])[0]
                    loc, ray, _ = rays.intersects_location(np.repeat(c[None], len(d), 0), d,
                                                           multiple_hits=False)
                    p = np.full((len(d), 3), np.nan)
                    p[ray] = loc
                    cache[iid] = (p, c)
                return cache[iid]

            rows = []
            pair_ids, geometries = db.read_two_view_geometries()
            for pair, g in zip(pair_ids, geometries):
                m = np.asarray(g.inlier_matches)
                if len(m) == 0:
                    continue
                i1, i2 = pair if not isinstance(pair, (int, np.integer)) else pycolmap.pair_id_to_image_pair(pair)
                (p1, c1), (p2, c2) = wall_points(i1), wall_points(i2)
                off = p2[m[:, 1]] - p1[m[:, 0]]
                hit = np.isfinite(off).all(axis=1)
                rows.append({"image1": names[i1], "image2": names[i2], "n_inliers": len(m),
                             "right_fraction": float(np.mean(np.linalg.norm(off[hit], axis=1) < tol_mm))
                             if hit.any() else float("nan"),
                             "offset_mm": np.median(off[hit], axis=0).tolist() if hit.any() else [np.nan] * 3,
                             "camera_distance_mm": float(np.linalg.norm(c2 - c1))})
            return rows
        finally:
            db.close()
