"""Stage 1 glue: register a phantom's SfM model to its CT mesh, and measure its accuracy.

:func:`register_main` and :func:`accuracy_main` are what the workflow's ``register`` and
``accuracy`` rules run; the geometry lives in :mod:`calyxcheck.registration` and
:mod:`calyxcheck.accuracy`.
"""

from __future__ import annotations

import csv
import json
import logging
import shutil
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap; see environment-notes.md)
import numpy as np
import pyarrow.parquet as pq
import trimesh

from .accuracy import em_pose_error, pose_error, reconstruction_accuracy
from .camera import camera_center, qt_to_pose
from .io import atomic_write_json
from .registration import register_to_mesh, similarity_parts

log = logging.getLogger(__name__)


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """CT mesh PLY -> vertices (n, 3) mm, faces (m, 3); vertex order kept (labels index it)."""
    mesh = trimesh.load(str(path), process=False, force="mesh")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def model_points(rec, min_track: int = 3, max_error_px: float = 2.0) -> np.ndarray:
    """(n, 3) SfM points seen in at least ``min_track`` images with a small reprojection error."""
    pts = [p.xyz for p in rec.points3D.values()
           if p.track.length() >= min_track and p.error <= max_error_px]
    return np.array(pts, np.float64).reshape(-1, 3)


def camera_centres(rec) -> dict[str, np.ndarray]:
    """Image name -> (3,) camera centre in the model's frame, for every registered image."""
    return {img.name: np.asarray(img.projection_center()) for img in rec.images.values() if img.has_pose}


def register_main(sfm_dir: str, mesh_ply: str, out_json: str, out_model: str, conf: dict,
                  manual: dict | None = None, keyframes: str | None = None) -> dict:
    """Similarity ``ct_from_sfm`` of one phantom's model, and the model in CT millimetres.

    ``manual`` (from the config's ``register.manual.<phantom>``) holds either ``matrix`` (4×4)
    or ``landmarks`` {``sfm``: (p, 3), ``ct``: (p, 3)}; it overrides the automatic
    initialisation.

    With ``conf['piecewise']`` (default) and the keyframe table, the global similarity is only
    the starting point: :func:`calyxcheck.refine.refine_piecewise` then corrects the model piece
    by piece against the CT wall (scale drift, breaks at ridge crossings), and the trust checks
    (``min_fitness``, ``max_outside_fraction``) apply to the corrected model. ``ct_from_sfm``
    stays the global similarity; ``sfm_ct/`` is the corrected model.
    """
    import pycolmap

    from .refine import refine_piecewise
    from .registration import DEFAULT_CONF as REG_DEFAULTS
    from .registration import RegistrationError

    conf = dict(conf)
    piecewise = bool(conf.pop("piecewise", True)) and keyframes is not None
    piecewise_conf = conf.pop("piecewise_options", None) or {}
    rec = pycolmap.Reconstruction(sfm_dir)
    pts = model_points(rec)
    verts, faces = load_mesh(mesh_ply)
    initial = landmarks = None
    if manual:
        if "matrix" in manual:
            initial = np.asarray(manual["matrix"], float)
        if "landmarks" in manual:
            landmarks = (np.asarray(manual["landmarks"]["sfm"], float),
                         np.asarray(manual["landmarks"]["ct"], float))
    reg_conf = {k: v for k, v in conf.items() if k != "manual"}
    checks = {**REG_DEFAULTS, **reg_conf}
    if piecewise:
        # the best global hypothesis, judged after the piecewise correction rather than now
        reg_conf = {**reg_conf, "min_fitness": 0.0, "max_rmse_mm": 1e9, "max_outside_fraction": 1.0}
    try:
        result = register_to_mesh(pts, verts, faces, reg_conf, initial=initial, landmarks=landmarks)
    except RegistrationError as e:
        raise RegistrationError(f"{sfm_dir}: registration to {mesh_ply}: {e}") from None
    T = np.asarray(result["ct_from_sfm"], float)
    scale, R, t = similarity_parts(T)
    rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t))
    if piecewise:
        rec, report = refine_piecewise(rec, verts, faces, keyframes, piecewise_conf)
        after = report["after"]
        result["piecewise"] = report
        result["fitness_global"], result["fitness"] = result["fitness"], after["fitness"]
        result["outside_fraction_global"] = result.get("outside_fraction")
        result["outside_fraction"] = after["outside_fraction"]
        if after["fitness"] < checks["min_fitness"] or after["outside_fraction"] > checks["max_outside_fraction"]:
            raise RegistrationError(
                f"{sfm_dir}: registration to {mesh_ply} is not trustworthy even after the "
                f"piecewise correction: fitness {after['fitness']:.3f} (need >= "
                f"{checks['min_fitness']}), {after['outside_fraction']:.3f} of points clearly "
                f"outside the lumen (need <= {checks['max_outside_fraction']}); the reference "
                f"videos may not cover the phantom, or need a manual initial transform "
                f"(register.manual)")
    out_model = Path(out_model)
    shutil.rmtree(out_model, ignore_errors=True)
    out_model.mkdir(parents=True)
    rec.write(out_model)
    atomic_write_json(out_json, result)
    log.info("registered %d points: scale %.4f, fitness %.3f, RMSE %.3f mm (%s%s)", len(pts), scale,
             result["fitness"], result["inlier_rmse_mm"], result["method"],
             ", piecewise" if piecewise else "")
    return result


def read_pose_table(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth poses parquet -> frame (n,), camera centres (n, 3) mm (cam_from_ct)."""
    tab = pq.read_table(path)
    qt = np.stack([tab[c].to_numpy() for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")], axis=1)
    R, t = qt_to_pose(qt)
    return tab["frame"].to_numpy(), camera_center(R, t)


def read_em_track(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """EM TSV (``frame, t_s, qw, qx, qy, qz, tx, ty, tz``, tracker_from_sensor, mm) ->
    frame (n,), sensor positions (n, 3) in the tracker frame."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    need = {"frame", "tx", "ty", "tz"}
    if not rows or not need <= set(rows[0]):
        raise ValueError(f"{path}: an EM track needs the columns {sorted(need)}")
    frame = np.array([int(r["frame"]) for r in rows])
    pos = np.array([[float(r["tx"]), float(r["ty"]), float(r["tz"])] for r in rows])
    return frame, pos


def accuracy_main(model_ct: str, mesh_ply: str, reconstruction_json: str, keyframes: str,
                  out_json: str, em_tracks: dict[str, str], gt_poses: dict[str, str],
                  seed: int = 0) -> dict:
    """``accuracy.json`` of one phantom's registered reference model (see DESIGN.md)."""
    import pycolmap

    rec = pycolmap.Reconstruction(model_ct)
    verts, faces = load_mesh(mesh_ply)
    summary = json.loads(Path(reconstruction_json).read_text())
    acc = reconstruction_accuracy(model_points(rec, min_track=2, max_error_px=np.inf), verts, faces, seed=seed)
    out = {
        "registered_fraction": summary["registered_fraction"],
        "n_keyframes": summary["n_keyframes"],
        **acc,
        # the SfM model's own mean reprojection error; the piecewise correction to CT trades
        # some of it for metric accuracy, which reprojection_px_ct shows
        "reprojection_px": summary["reprojection_px"],
        "reprojection_px_ct": float(rec.compute_mean_reprojection_error()),
    }
    kf = pq.read_table(keyframes).to_pylist()
    centres = camera_centres(rec)
    for video, em_path in sorted(em_tracks.items()):
        rows = [r for r in kf if r["video_id"] == video and r["name"] in centres]
        if len(rows) < 10:
            log.warning("%s: only %d registered keyframes; no EM pose error", video, len(rows))
            continue
        em_frame, em_pos = read_em_track(em_path)
        lookup = dict(zip(em_frame.tolist(), range(len(em_frame))))
        rows = [r for r in rows if r["frame"] in lookup]
        e = em_pose_error(np.array([centres[r["name"]] for r in rows]),
                          em_pos[[lookup[r["frame"]] for r in rows]], seed=seed)
        out["em_pose_error_mean_mm"] = e["mean_mm"]
        out["em_pose_error_std_mm"] = e["std_mm"]
        out.setdefault("em_pose_error", {})[video] = e
    if gt_poses:
        est, gt = [], []
        for video, path in sorted(gt_poses.items()):
            frames, gt_c = read_pose_table(path)
            lookup = dict(zip(frames.tolist(), range(len(frames))))
            for r in kf:
                if r["video_id"] == video and r["name"] in centres and r["frame"] in lookup:
                    est.append(centres[r["name"]])
                    gt.append(gt_c[lookup[r["frame"]]])
        if est:
            e = pose_error(np.array(est), np.array(gt))
            out["gt_pose_error_mean_mm"] = e["mean_mm"]
            out["gt_pose_error_median_mm"] = e["median_mm"]
            out["gt_pose_error_p90_mm"] = e["p90_mm"]
    atomic_write_json(out_json, out)
    log.info("accuracy: %s", {k: (round(v, 3) if isinstance(v, float) else v) for k, v in out.items()
                              if not isinstance(v, dict)})
    return out
