"""Stage 1 glue: register a phantom's SfM model to its CT mesh, and measure its accuracy.

:func:`register_main` and :func:`accuracy_main` are what the workflow's ``register`` and
``accuracy`` rules run; the geometry lives in :mod:`calyxcheck.registration` and
:mod:`calyxcheck.accuracy`.
"""

from __future__ import annotations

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
from .io import atomic_write_json, read_em_track
from .registration import RegistrationError, register_to_mesh, similarity_parts

log = logging.getLogger(__name__)

# The register stage's own settings (config block ``register``), besides those of the global
# similarity (:data:`calyxcheck.registration.DEFAULT_CONF`) and ``manual``; units and meaning
# in workflow/schemas/config.schema.yaml, which must give the same defaults (tests/test_workflow)
STAGE_CONF = {
    "piecewise": True,                  # correct the model piece by piece (calyxcheck/refine.py)
    "piecewise_options": {},            # overrides of calyxcheck.refine.DEFAULT_CONF
    "max_inconsistent_fraction": 0.3,   # refuse above this share of points off their images
    "max_em_error_mm": 3.0,             # refuse above this mean camera-to-EM distance (mm)
    "max_em_outlier_fraction": 0.02,    # ... or above this share of cameras > 3 mm off
    "remap_attempts": 2,                # map the database again this often where refused
}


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


class TrustError(RegistrationError):
    """A registered model that its images or an EM track contradict, although it fits the CT
    wall, or that the piecewise correction cannot bring onto the wall; another mapping of the
    same database may not have the fault."""


def register_main(sfm_dir: str, mesh_ply: str, out_json: str, out_model: str, conf: dict,
                  manual: dict | None = None, keyframes: str | None = None,
                  em_tracks: dict[str, str] | None = None, remap: dict | None = None) -> dict:
    """Similarity ``ct_from_sfm`` of one phantom's model, and the model in CT millimetres.

    ``manual`` (from the config's ``register.manual.<phantom>``) holds either ``matrix`` (4×4)
    or ``landmarks`` {``sfm``: (p, 3), ``ct``: (p, 3)}; it overrides the automatic
    initialisation.

    With ``conf['piecewise']`` (default) and the keyframe table, the global similarity is only
    the starting point: :func:`calyxcheck.refine.refine_piecewise` then corrects the model piece
    by piece against the CT wall (scale drift, breaks at ridge crossings), and the trust checks
    (``min_fitness``, ``max_outside_fraction``) apply to the corrected model. ``ct_from_sfm``
    stays the global similarity; ``sfm_ct/`` is the corrected model.

    The CT wall alone cannot tell a misplaced piece of a model from a right one (a piece of a
    tube fits the tube wherever it slides), so two more checks look at the corrected model
    through other evidence (``registration.json`` "checks"):

    - **images** (with the piecewise correction): the share of SfM points that reproject more
      than ``piecewise_options.max_error_after_px`` from some of their observations once the
      pieces are moved must stay <= ``max_inconsistent_fraction``;
    - **EM** (``em_tracks``: video_id -> EM track of the phantom's EM-tracked reference
      videos, with the keyframe table): the registered keyframes' camera centres against the
      tracked positions, as :func:`calyxcheck.accuracy.em_pose_error` measures them (a rigid
      fit on 10 % of the frames), mean <= ``max_em_error_mm`` and at most
      ``max_em_outlier_fraction`` of them more than 3 mm off.

    Where no similarity fits the whole model (scaled ICP leaves the scale range from every
    start: a model that drifts or breaks, demo seeds 0 B and 9 A) or a check refuses it, the
    model is registered again from its longest run alone, every other run then placed on its
    own by the piecewise correction (``registration.json`` "global_from"), and judged by the
    same checks.

    When one of those two checks still fails, or the corrected model misses the wall bounds
    (``min_fitness``, ``max_outside_fraction``; also where the videos do not cover the
    phantom, which new mappings cannot mend: they cost time before the same failure), and
    ``remap`` is given (``database``, ``image_root``,
    ``summary``: the reconstruct rule's database, frames folder and reconstruction.json;
    ``num_threads``), the database is mapped again with the next mapper seed, up to
    ``conf['remap_attempts']`` times, and the first new model that passes is the one
    registered (``registration.json`` "remap"; ``sfm/`` keeps the first mapping). A manual
    transform refers to the first model's frame, so it is never remapped.

    Anything that still fails is a :class:`~calyxcheck.registration.RegistrationError` that
    names the model, the evidence and what to do; nothing is written.
    """
    import pycolmap

    conf = dict(conf)
    attempts = int(conf.pop("remap_attempts", STAGE_CONF["remap_attempts"]))
    try:
        rec, result = _register_any_start(lambda: pycolmap.Reconstruction(sfm_dir), sfm_dir,
                                          mesh_ply, conf, manual, keyframes, em_tracks)
    except TrustError as first:
        if not remap or manual or attempts <= 0:
            raise
        rec, result = _remap_and_register(first, sfm_dir, mesh_ply, conf, keyframes, em_tracks,
                                          remap, attempts)
    out_model = Path(out_model)
    shutil.rmtree(out_model, ignore_errors=True)
    out_model.mkdir(parents=True)
    rec.write(out_model)
    atomic_write_json(out_json, result)
    log.info("registered %d points: scale %.4f, fitness %.3f, RMSE %.3f mm (%s%s)",
             result["n_points"], result["scale"], result["fitness"], result["inlier_rmse_mm"],
             result["method"], ", piecewise" if "piecewise" in result else "")
    return result


def _remap_and_register(first: TrustError, sfm_dir: str, mesh_ply: str, conf: dict,
                        keyframes: str | None, em_tracks: dict[str, str] | None, remap: dict,
                        attempts: int):
    """``attempts`` new mappings of the reference database (mapper seeds after those
    reconstruct tried) until one registers and passes the checks -> (model in CT, result)."""
    import tempfile

    import pycolmap

    from .reconstruction import map_database, mapped_names

    summary = json.loads(Path(remap["summary"]).read_text())
    rconf = summary["conf"]
    # after the seeds reconstruct tried (it maps again when a model is incomplete)
    last = max(summary.get("mapping", {}).get("seeds") or [int(rconf.get("seed", 0))])
    db = Path(remap["database"])
    # with reconstruct.mapping_stride > 1 only the keyframes reconstruct mapped are mapped again
    kf_path = Path(keyframes) if keyframes else Path(remap["summary"]).with_name("keyframes.parquet")
    mapped = mapped_names(kf_path)
    errors = [str(first)]
    for k in range(1, attempts + 1):
        seed = last + k
        log.warning("%s\n-> mapping the reference database again with mapper seed %d (attempt %d "
                    "of %d, register.remap_attempts)", errors[-1], seed, k, attempts)
        mconf = {**rconf, "seed": seed, "num_threads": int(remap.get("num_threads", 1))}
        with tempfile.TemporaryDirectory(dir=db.parent) as tmp:
            tmp = Path(tmp)
            for suffix in ("", "-wal", "-shm"):    # SQLite's write-ahead log holds pages too
                if Path(f"{db}{suffix}").is_file():
                    shutil.copy(f"{db}{suffix}", tmp / f"database.db{suffix}")  # the mapper writes
            (tmp / "models").mkdir()
            rec, _, collapse = map_database(tmp / "database.db", Path(remap["image_root"]),
                                            tmp / "models", mconf, mapped)
            if rec is None:
                errors.append(f"mapping with seed {seed} gave no model")
                continue
            n_reg, reproj = rec.num_reg_images(), float(rec.compute_mean_reprojection_error())
            (tmp / "model").mkdir()
            rec.write(tmp / "model")    # a fresh copy for each start (_register_any_start)
            try:
                rec, result = _register_any_start(
                    lambda: pycolmap.Reconstruction(tmp / "model"),
                    f"{sfm_dir} (mapped again, seed {seed})", mesh_ply, conf, None, keyframes,
                    em_tracks)
            except RegistrationError as e:
                errors.append(str(e))
                continue
        result["remap"] = {"attempt": k, "seed": seed, "n_registered": int(n_reg),
                           "reprojection_px": reproj, "collapse": collapse, "refused": errors}
        log.warning("the model mapped again with seed %d passed the checks (%d keyframes)", seed, n_reg)
        return rec, result
    raise RegistrationError(" -- then, mapped again: ".join(errors)
                            + f" ({attempts} new mapping(s) tried, register.remap_attempts)")


def _register_any_start(load, sfm_dir: str, mesh_ply: str, conf: dict, manual: dict | None,
                        keyframes: str | None, em_tracks: dict[str, str] | None):
    """:func:`_register_model` from the whole model; where that fails (no similarity fits, or a
    check refuses the corrected model) and the piecewise correction is on, again from the
    model's longest run (a fresh ``load()``: the first try moved the model). The error of both
    is a :class:`TrustError` (a new mapping may help) where either was one."""
    try:
        return _register_model(load(), sfm_dir, mesh_ply, conf, manual, keyframes, em_tracks)
    except RegistrationError as first:
        if manual or keyframes is None or not conf.get("piecewise", STAGE_CONF["piecewise"]):
            raise
        log.warning("%s\n-> registering from the model's longest run instead", first)
        try:
            rec, result = _register_model(load(), sfm_dir, mesh_ply, conf, None, keyframes,
                                          em_tracks, start="longest_run")
        except RegistrationError as second:
            kind = TrustError if isinstance(first, TrustError) or isinstance(second, TrustError) \
                else RegistrationError
            raise kind(f"{first} -- then, from its longest run: {second}") from None
        result["global_from"]["whole_model"] = str(first)
    return rec, result


def _register_longest_run(rec, sfm_dir: str, mesh_ply: str, verts: np.ndarray, faces: np.ndarray,
                          reg_conf: dict, keyframes: str, piecewise_conf: dict) -> tuple[dict, dict]:
    """The global similarity from the model's longest run alone -> (register_to_mesh's result,
    the piecewise options with every run a group of its own).

    A model that drifts or breaks may fit the CT wall under no one similarity while its longest
    run (a stretch of one video between two breaks) does; the piecewise correction then places
    every other run on its own, from its breaks or the 3D points it shares with runs already
    placed, and the checks judge the result."""
    from .refine import largest_run_points

    sub, n_run = largest_run_points(rec, keyframes, piecewise_conf)
    log.warning("%s: registering its longest run (%d keyframes, %d points) alone; the piecewise "
                "correction places the other runs one by one", sfm_dir, n_run, len(sub))
    try:
        result = register_to_mesh(sub, verts, faces, reg_conf)
    except RegistrationError as e:
        raise RegistrationError(f"{sfm_dir}: registration to {mesh_ply}: its longest run "
                                f"({n_run} keyframes) alone: {e}") from None
    result["global_from"] = {"longest_run_keyframes": n_run}
    return result, {**piecewise_conf, "runs_as_groups": True}


def _register_model(rec, sfm_dir: str, mesh_ply: str, conf: dict, manual: dict | None,
                    keyframes: str | None, em_tracks: dict[str, str] | None,
                    start: str = "model"):
    """One model through the global similarity, the piecewise correction and the checks of
    :func:`register_main` -> (the model, moved into CT mm; the registration.json dict).
    ``sfm_dir`` only names the model in messages. ``start``: the global similarity from the
    whole model ("model") or from its longest run alone ("longest_run",
    :func:`_register_longest_run`; needs the piecewise correction)."""
    import pycolmap

    from .refine import refine_piecewise
    from .registration import DEFAULT_CONF as REG_DEFAULTS

    conf = dict(conf)
    piecewise = bool(conf.pop("piecewise", STAGE_CONF["piecewise"])) and keyframes is not None
    piecewise_conf = conf.pop("piecewise_options", None) or {}
    max_inconsistent = float(conf.pop("max_inconsistent_fraction",
                                      STAGE_CONF["max_inconsistent_fraction"]))
    max_em_mm = float(conf.pop("max_em_error_mm", STAGE_CONF["max_em_error_mm"]))
    max_em_outliers = float(conf.pop("max_em_outlier_fraction",
                                      STAGE_CONF["max_em_outlier_fraction"]))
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
    if start == "longest_run":
        result, piecewise_conf = _register_longest_run(rec, sfm_dir, mesh_ply, verts, faces,
                                                       reg_conf, keyframes, piecewise_conf)
    else:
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
            # a trust failure (a new mapping may help): demo seed 4 phantom B's first mapping
            # fitted the wall at 0.909 under one similarity, but the mapper had shrunk parts of
            # it (a scale collapse, 17 keyframes left out), refine found 434 breaks in it, and
            # the correction ended at fitness 0.040; the next mapper seed gave a model 0.12 mm
            # from the truth
            raise TrustError(
                f"{sfm_dir}: registration to {mesh_ply} is not trustworthy even after the "
                f"piecewise correction: fitness {after['fitness']:.3f} (need >= "
                f"{checks['min_fitness']}), {after['outside_fraction']:.3f} of points clearly "
                f"outside the lumen (need <= {checks['max_outside_fraction']}); the reference "
                f"videos may not cover the phantom, or need a manual initial transform "
                f"(register.manual)")
        result["checks"] = {"inconsistent_fraction": _check_images(report, max_inconsistent, sfm_dir, mesh_ply)}
    if em_tracks and keyframes is not None:
        errors = em_errors(rec, pq.read_table(keyframes).to_pylist(), em_tracks)
        result.setdefault("checks", {})["em"] = errors
        for video, e in errors.items():
            if not (e["mean_mm"] <= max_em_mm and e["outlier_fraction"] <= max_em_outliers):
                raise TrustError(
                    f"{sfm_dir}: the registered model disagrees with the EM track "
                    f"{em_tracks[video]}: its {video} cameras are {e['mean_mm']:.1f} mm (mean; "
                    f"median {e['median_mm']:.1f}) from the tracked positions after a rigid fit "
                    f"on {e['n_fiducials']} fiducial frames, {100 * e['outlier_fraction']:.1f} % "
                    f"of them more than 3 mm (need <= {max_em_mm:g} mm, register.max_em_error_mm, "
                    f"and <= {100 * max_em_outliers:g} %, register.max_em_outlier_fraction). "
                    f"A piece of the model is misplaced although it fits "
                    f"the CT wall (fitness {result['fitness']:.3f}), or the track is not this "
                    f"video's: allow more new mappings (register.remap_attempts), record the "
                    f"reference again, or give register.manual landmarks")
    return rec, result


def _check_images(report: dict, bound: float, sfm_dir: str, mesh_ply: str) -> float:
    """Share of the SfM points the piecewise correction left inconsistent with their images;
    a RegistrationError above ``bound``."""
    frac = report["n_points_inconsistent"] / max(report["n_points_checked"], 1)
    if not frac <= bound:
        scales = report.get("segment_scales") or [float("nan")]
        raise TrustError(
            f"{sfm_dir}: the piecewise correction to {mesh_ply} contradicts the images: "
            f"{100 * frac:.0f} % of {report['n_points_checked']} SfM points no longer reproject "
            f"onto their observations after it (need <= {100 * bound:g} %, "
            f"register.max_inconsistent_fraction). The model drifts or breaks more than the CT "
            f"wall can correct (segment scales {min(scales):.2f}-{max(scales):.2f}, "
            f"{report.get('n_breaks', 0)} breaks): allow more new mappings "
            f"(register.remap_attempts), or record the reference videos again, more slowly")
    return frac


def em_errors(rec, keyframes: list[dict], em_tracks: dict[str, str], seed: int = 0,
              min_frames: int = 10) -> dict[str, dict]:
    """EM pose error of a CT-registered model's keyframes, per EM-tracked reference video.

    Parameters
    ----------
    rec : pycolmap.Reconstruction
        The model in CT mm.
    keyframes : list of dict
        Rows of ``keyframes.parquet`` (``video_id``, ``frame``, ``name``).
    em_tracks : dict
        video_id -> EM track TSV (:func:`read_em_track`).
    seed, min_frames
        Seed of :func:`calyxcheck.accuracy.em_pose_error`; a video with fewer registered
        keyframes that the track covers is skipped, with a warning.

    Returns
    -------
    dict
        video_id -> :func:`calyxcheck.accuracy.em_pose_error` (``mean_mm``, ``median_mm``, ...).
    """
    centres = camera_centres(rec)
    out = {}
    for video, em_path in sorted(em_tracks.items()):
        em_frame, em_pos = read_em_track(em_path)
        lookup = dict(zip(em_frame.tolist(), range(len(em_frame))))
        rows = [r for r in keyframes if r["video_id"] == video and r["name"] in centres
                and r["frame"] in lookup]
        if len(rows) < min_frames:
            log.warning("%s: only %d registered keyframes with EM positions; no EM pose error",
                        video, len(rows))
            continue
        out[video] = em_pose_error(np.array([centres[r["name"]] for r in rows]),
                                   em_pos[[lookup[r["frame"]] for r in rows]], seed=seed)
    return out


def read_pose_table(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth poses parquet -> frame (n,), camera centres (n, 3) mm (cam_from_ct)."""
    tab = pq.read_table(path)
    qt = np.stack([tab[c].to_numpy() for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")], axis=1)
    R, t = qt_to_pose(qt)
    return tab["frame"].to_numpy(), camera_center(R, t)


def accuracy_main(model_ct: str, mesh_ply: str, reconstruction_json: str, keyframes: str,
                  out_json: str, em_tracks: dict[str, str], gt_poses: dict[str, str],
                  seed: int = 0, registration_json: str | None = None) -> dict:
    """``accuracy.json`` of one phantom's registered reference model (see DESIGN.md).

    ``registration_json`` (optional): when ``register`` mapped the database again, the new
    model's own reprojection error replaces reconstruct's, and ``remapped`` is set."""
    import pycolmap

    rec = pycolmap.Reconstruction(model_ct)
    verts, faces = load_mesh(mesh_ply)
    summary = json.loads(Path(reconstruction_json).read_text())
    acc = reconstruction_accuracy(model_points(rec, min_track=2, max_error_px=np.inf), verts, faces, seed=seed)
    kf = pq.read_table(keyframes).to_pylist()
    centres = camera_centres(rec)
    out = {
        # of the registered model (a new mapping in register may differ from reconstruct's)
        "registered_fraction": sum(r["name"] in centres for r in kf) / max(len(kf), 1),
        "n_keyframes": summary["n_keyframes"],
        **acc,
        # the SfM model's own mean reprojection error; the piecewise correction to CT trades
        # some of it for metric accuracy, which reprojection_px_ct shows
        "reprojection_px": summary["reprojection_px"],
        "reprojection_px_ct": float(rec.compute_mean_reprojection_error()),
    }
    remap = json.loads(Path(registration_json).read_text()).get("remap") if registration_json else None
    if remap:
        out["reprojection_px"] = remap["reprojection_px"]
        out["remapped"] = {"seed": remap["seed"], "attempt": remap["attempt"]}
    for video, e in em_errors(rec, kf, em_tracks, seed=seed).items():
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
            out["gt_pose_error_max_mm"] = e["max_mm"]
            out["gt_pose_error_far_fraction"] = e["far_fraction"]   # share > 3 mm off
    atomic_write_json(out_json, out)
    log.info("accuracy: %s", {k: (round(v, 3) if isinstance(v, float) else v) for k, v in out.items()
                              if not isinstance(v, dict)})
    return out
