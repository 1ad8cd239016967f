"""Write a whole synthetic training cohort, with ground truth, in calyxcheck's input layout.

Layout under ``out``::

    config.yaml                 ready for ``snakemake --configfile out/config.yaml``
    videos.tsv                  the sample sheet (one row per video)
    phantoms.tsv                phantom_id, ct_path, calyx_table
    annotations.tsv             expert visited/missed label per (query video, calyx)
    videos/{video_id}.mp4       30 fps, mp4v
    em/{video_id}.tsv           EM tracks of one reference and the expert query (tracker frame, 30 Hz)
    ct/{phantom_id}.nii.gz      CT label volume (0.5 mm voxels, real affine)
    ct/{phantom_id}_calyces.tsv label -> calyx name
    calibration/{scope_id}/     ChArUco images through the scope's lens
    ground_truth/               what a real lab never has: poses, meshes, intrinsics, intents
    contact_sheet.png           sample frames of every video
"""

from __future__ import annotations

import csv
import json
import logging
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..camera import Camera, pose_to_qt
from .anatomy import AnatomyParams
from .phantom import Phantom, build_phantom
from .kidneys import VARIED
from .trajectory import (CAMERA_MARGIN_MM, FPS, SCOPE_RADIUS_MM, Trajectory, generate_trajectory,
                         enterable, trainee_intents)

log = logging.getLogger(__name__)

SCOPE_ID = "scope-A"
CHUNK_FRAMES = 60
SEEN_MM = 30.0          # a wall triangle hit by a pixel's ray within this distance was in view
LOOK_IN_SEEN = 0.5      # a look-in is annotated visited when it showed this share of the calyx


@dataclass(frozen=True)
class Preset:
    n_phantoms: int
    n_trainees: int
    image_px: int
    anatomy: AnatomyParams
    reference_speed: float = 1.0     # multiplier of the reference style's speed
    query_speed: float = 1.0         # multiplier of the expert / trainee styles' speed
    missing_recordings: int = 0      # trainee videos that were never recorded
    texture: str = "realistic"
    n_calibration_images: int = 20
    clearance_mm: float = CAMERA_MARGIN_MM   # camera centre to wall; SCOPE_RADIUS_MM: a scope


PRESETS = {
    # CI: one phantom, four calyces, a few hundred frames per video
    "tiny": Preset(1, 1, 256, AnatomyParams(n_minor=(4, 4), n_major=(2, 2)), reference_speed=1.6,
                   query_speed=1.2, n_calibration_images=14),
    # make demo: two phantoms, three trainees, 20–40 s videos
    "demo": Preset(2, 3, 256, AnatomyParams(n_minor=(5, 6)), reference_speed=1.6),
    # the demo's size with the varied anatomies (7-13 calyces, Sampaio's pelvis types, compound
    # calyces, infundibula 2-8 mm wide) and a 3 mm scope: 35-80 s videos
    "varied": Preset(2, 3, 256, VARIED, reference_speed=1.6, clearance_mm=SCOPE_RADIUS_MM),
    # the paper's experiment: 4 phantoms, 4 trainees with one recording missing (15 videos),
    # in varied anatomies
    "paper": Preset(4, 4, 320, VARIED, reference_speed=1.0, query_speed=0.6,
                    missing_recordings=1, clearance_mm=SCOPE_RADIUS_MM),
}


@dataclass
class VideoPlan:
    video_id: str
    phantom_id: str
    role: str            # reference | query
    operator_id: str
    speed: str           # slow | normal
    guidance: str
    session_date: str
    style: str
    seed: int
    erratic: int
    em: bool = False


# ---------------------------------------------------------------------- worker side
_WORKER: dict = {}


def _worker_init(scenes: dict, camera: Camera, texture: str, realism: str = "standard",
                 media: dict | None = None):
    _WORKER.update(scenes=scenes, built={}, media=media or {}, camera=camera, texture=texture,
                   realism=realism)


def _scene(phantom_id: str):
    from .render import Scene
    from .saline import Optics
    from .texture import WallTexture
    import trimesh

    if phantom_id not in _WORKER["built"]:
        d = _WORKER["scenes"][phantom_id]
        wall = trimesh.Trimesh(d["wall_v"], d["wall_f"], process=False)
        stones = trimesh.Trimesh(d["stone_v"], d["stone_f"], process=False) if len(d["stone_f"]) else None
        tex = WallTexture.bake(d["seed"], d["lo"], d["hi"], _WORKER["texture"])
        optics = Optics.draw(d["seed"]) if _WORKER["realism"] == "hard" else None
        _WORKER["built"][phantom_id] = Scene(wall, stones, tex, optics)
    return _WORKER["built"][phantom_id]


def _render_chunk(job):
    """Render frames [f0, f1) of one video.

    Returns frames uint8 (k, h, w, 3), n_subframes (k,), compressed bytes per frame (k,; 0 at
    the standard level), at the hard level the chunk's middle frame rendered at the standard
    level for the contact sheet (else None), and which wall triangles any frame showed within
    SEEN_MM (n_wall_faces,) bool."""
    import copy

    from .render import render_frame

    phantom_id, video_seed, R, t, f0, erratic = job
    scene, cam, realism = _scene(phantom_id), _WORKER["camera"], _WORKER["realism"]
    medium = _WORKER["media"].get(video_seed)
    out, subs, sizes = [], [], []
    seen = np.zeros(scene.n_wall_faces, bool)
    for i in range(1, len(t)):   # row 0 is the previous frame's pose (or a copy for frame 0)
        rng = np.random.default_rng([video_seed, f0 + i - 1])
        prev = (R[i - 1], t[i - 1]) if f0 + i - 1 > 0 else None
        fr = render_frame(scene, cam, R[i], t[i], rng, prev_pose=prev,
                          shutter=0.5 if erratic[i] else 0.25, realism=realism, medium=medium,
                          frame_index=f0 + i - 1)
        out.append(fr.image)
        subs.append(fr.n_subframes)
        sizes.append(fr.n_bytes)
        f = fr.faces[(fr.faces >= 0) & (fr.depth <= SEEN_MM)]
        seen[f[f < scene.n_wall_faces]] = True
    twin = None
    if realism == "hard":
        i = (len(t) - 1) // 2 + 1          # the frame the contact sheet samples
        plain = copy.copy(scene)
        plain.optics = None
        twin = render_frame(plain, cam, R[i], t[i], np.random.default_rng([video_seed, f0 + i - 1]),
                            prev_pose=(R[i - 1], t[i - 1]) if f0 + i - 1 > 0 else None,
                            shutter=0.5 if erratic[i] else 0.25).image
    return np.stack(out), np.array(subs), np.array(sizes), twin, seen


# ---------------------------------------------------------------------- planning
def plan_videos(preset: Preset, phantom_ids: list[str], rng: np.random.Generator) -> list[VideoPlan]:
    plans = []
    guidance = ["verbal", "gaze"]
    for p in phantom_ids:
        for k in (1, 2):
            # as in the paper, one slow and one normal-speed exploration per phantom are EM-tracked
            plans.append(VideoPlan(f"{p}_ref{k}", p, "reference", "expert-1", "slow", "none",
                                   "2026-01-05", "reference", int(rng.integers(2**31)), 0, em=k == 1))
        plans.append(VideoPlan(f"{p}_expert", p, "query", "expert-2", "normal", "none", "2026-01-06",
                               "expert", int(rng.integers(2**31)), 0, em=True))
    trainee_rows = [(p, k) for k in range(preset.n_trainees) for p in phantom_ids]
    missing = set(rng.permutation(len(trainee_rows))[: preset.missing_recordings].tolist())
    for j, (p, k) in enumerate(trainee_rows):
        if j in missing:
            continue
        month = 2 + phantom_ids.index(p)
        plans.append(VideoPlan(f"{p}_trainee-{k + 1}", p, "query", f"trainee-{k + 1}", "normal",
                               guidance[(k + phantom_ids.index(p)) % 2], f"2026-{month:02d}-{10 + 3 * k:02d}",
                               "trainee", int(rng.integers(2**31)), int(rng.integers(1, 3))))
    return plans


# ---------------------------------------------------------------------- main entry
def synthesize(out: str | Path, preset: str = "demo", seed: int = 0, results: str | Path | None = None,
               workers: int | None = None, max_frames: int | None = None,
               texture: str | None = None, phantoms: int | None = None,
               trainees: int | None = None, image_px: int | None = None,
               realism: str = "standard", anatomies: list | None = None,
               scope_radius_mm: float | None = None) -> Path:
    """Generate a whole cohort into ``out`` and return the path of its ``config.yaml``.

    Parameters
    ----------
    out : output folder (created).
    preset : ``tiny`` | ``demo`` | ``varied`` | ``paper`` (see PRESETS).
    seed : every random choice derives from it; same seed, same bytes.
    results : where the pipeline's outputs go (default ``out/results``).
    workers : render processes (default: all cores).
    max_frames : cap each video at this many frames (quick looks and tests).
    texture : override the preset's wall texture (``realistic`` | ``dense``).
    realism : ``standard`` (default) or ``hard``: wet-wall highlights from the tip's light
        guides, turbid saline, floating particles and bubbles, a noisier sensor and a tower
        recorder's compression (:mod:`calyxcheck.synth.saline`); the contact sheet then shows
        each sample at both levels.
    anatomies : :class:`calyxcheck.synth.external.AnatomySource` list: one phantom inside each
        (a lab's label volume or surface mesh) instead of the preset's generated anatomies;
        the preset still sets the videos, their speed and size.
    scope_radius_mm : the scope tip's radius, which every camera keeps from the wall and
        which decides which calyces can be entered (default: SCOPE_RADIUS_MM, 1.5 mm, for
        varied and external anatomies; the classic presets keep the camera 0.6 mm clear).
    phantoms, trainees : override the preset's counts (e.g. one ``paper`` phantom with no
        trainees for the stage-1 benchmark). The first phantoms and their reference and
        expert videos are the same as in the whole preset's cohort of that seed.
    image_px : override the preset's frame size (square, px), e.g. the demo's anatomies and
        explorations at the paper's 320 px; the anatomies and camera paths (mm) are the same
        whatever the size.
    """
    import cv2  # before anything that may load pycolmap (see environment-notes.md)

    from .charuco import BOARD_DEFAULT, write_calibration_set

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    pr = PRESETS[preset]
    from .saline import REALISMS

    if realism not in REALISMS:
        raise ValueError(f"unknown realism {realism!r}; choose one of {list(REALISMS)}")
    if texture is not None:
        pr = replace(pr, texture=texture)
    if image_px is not None:
        if not 128 <= int(image_px) <= 1080:
            raise ValueError(f"image_px must be 128-1080, not {image_px}")
        pr = replace(pr, image_px=int(image_px))
    if anatomies:
        if phantoms is not None and int(phantoms) != len(anatomies):
            raise ValueError(f"{len(anatomies)} anatomies make {len(anatomies)} phantoms, not "
                             f"{phantoms}")
        phantoms = len(anatomies)
    if phantoms is not None or trainees is not None:
        n_p = pr.n_phantoms if phantoms is None else int(phantoms)
        n_t = pr.n_trainees if trainees is None else int(trainees)
        if not 1 <= n_p <= 26 or n_t < 0:
            raise ValueError(f"phantoms must be 1-26 and trainees >= 0, not {n_p} and {n_t}")
        pr = replace(pr, n_phantoms=n_p, n_trainees=n_t, missing_recordings=min(pr.missing_recordings, n_p * n_t))
    out = Path(out).resolve()
    results = Path(results).resolve() if results else out / "results"
    for sub in ("videos", "em", "ct", "calibration", "ground_truth/poses", "ground_truth/meshes"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    rng = np.random.default_rng(seed)
    camera = Camera.endoscope(pr.image_px)
    phantom_ids = [f"phantom-{chr(ord('A') + i)}" for i in range(pr.n_phantoms)]

    # phantoms: anatomy, CT, meshes
    phantoms: dict[str, Phantom] = {}
    for i, pid in enumerate(phantom_ids):
        if anatomies:
            from .external import external_phantom

            ph = external_phantom(anatomies[i], seed * 1000 + i)
        else:
            ph = build_phantom(seed * 1000 + i, pr.anatomy)
        phantoms[pid] = ph
        _write_ct(out, pid, ph)
        ph.wall.export(out / "ground_truth" / "meshes" / f"{pid}_wall.ply")
        if len(ph.stones.faces):
            ph.stones.export(out / "ground_truth" / "meshes" / f"{pid}_stones.ply")
        log.info("%s: %d calyces, %d stones, wall %d faces", pid, len(ph.anatomy.calyces),
                 len(ph.stone_spheres), len(ph.wall.faces))

    # calibration
    cal_dir = out / "calibration" / SCOPE_ID
    write_calibration_set(cal_dir, camera, BOARD_DEFAULT, n_images=pr.n_calibration_images, seed=seed)
    (out / "ground_truth" / "intrinsics").mkdir(exist_ok=True)
    camera.save(out / "ground_truth" / "intrinsics" / f"{SCOPE_ID}.json")

    # trajectories: a lab's own anatomy is explored with a real scope's clearance
    clearance = SCOPE_RADIUS_MM if anatomies else pr.clearance_mm
    if scope_radius_mm is not None:
        if not 0.5 <= float(scope_radius_mm) <= 3.0:
            raise ValueError(f"scope_radius_mm must be 0.5-3 mm, not {scope_radius_mm}")
        clearance = float(scope_radius_mm)
    plans = plan_videos(pr, phantom_ids, rng)
    trajs: dict[str, Trajectory] = {}
    for plan in plans:
        ph = phantoms[plan.phantom_id]
        vrng = np.random.default_rng(plan.seed)
        intents = trainee_intents(ph.anatomy, vrng) if plan.style == "trainee" else None
        speed = pr.reference_speed if plan.style == "reference" else pr.query_speed
        tr = generate_trajectory(ph, plan.style, vrng, intents, plan.erratic, speed_scale=speed,
                                 clearance_mm=clearance)
        if max_frames is not None and tr.n_frames > max_frames:
            tr = _truncate(tr, max_frames)
        trajs[plan.video_id] = tr

    # render all videos in a process pool, in chunks, writing each mp4 in frame order
    scenes = {pid: dict(wall_v=np.asarray(ph.wall.vertices), wall_f=np.asarray(ph.wall.faces),
                        stone_v=np.asarray(ph.stones.vertices), stone_f=np.asarray(ph.stones.faces),
                        seed=seed * 1000 + i, lo=ph.anatomy.bbox()[0], hi=ph.anatomy.bbox()[1])
              for i, (pid, ph) in enumerate(phantoms.items())}
    jobs, owners = [], []
    for plan in plans:
        tr = trajs[plan.video_id]
        for f0 in range(0, tr.n_frames, CHUNK_FRAMES):
            f1 = min(f0 + CHUNK_FRAMES, tr.n_frames)
            lo = max(f0 - 1, 0)
            R = np.concatenate([tr.R[lo:lo + 1], tr.R[f0:f1]])
            t = np.concatenate([tr.t[lo:lo + 1], tr.t[f0:f1]])
            er = np.concatenate([[False], tr.erratic[f0:f1]])
            jobs.append((plan.phantom_id, plan.seed, R, t, f0, er))
            owners.append(plan.video_id)
    n_total = sum(tr.n_frames for tr in trajs.values())
    workers = workers or os.cpu_count() or 1
    log.info("rendering %d videos, %d frames at %d px on %d processes", len(plans), n_total,
             pr.image_px, workers)
    writers: dict[str, cv2.VideoWriter] = {}
    subframes: dict[str, list] = {p.video_id: [] for p in plans}
    samples: dict[str, list] = {p.video_id: [] for p in plans}
    t_render = time.perf_counter()
    done = 0
    n_bytes = 0
    twins: dict[str, list] = {p.video_id: [] for p in plans}
    seen_faces: dict[str, np.ndarray] = {}
    media = {}
    if realism == "hard":
        from .saline import Medium

        media = {p.seed: Medium.draw(p.seed, *phantoms[p.phantom_id].anatomy.bbox(),
                                     trajs[p.video_id].position_mm) for p in plans}
    with ProcessPoolExecutor(workers, initializer=_worker_init,
                             initargs=(scenes, camera, pr.texture, realism, media)) as pool:
        for (frames, subs, sizes, twin, seen), vid in zip(pool.map(_render_chunk, jobs, chunksize=1),
                                                          owners):
            n_bytes += int(sizes.sum())
            seen_faces[vid] = seen if vid not in seen_faces else seen_faces[vid] | seen
            if twin is not None:
                twins[vid].append(twin)
            if vid not in writers:
                tmp = out / "videos" / f".{vid}.tmp.mp4"
                writers[vid] = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), FPS,
                                               (camera.width, camera.height))
            for fr in frames:
                writers[vid].write(fr)
            subframes[vid].extend(subs.tolist())
            samples[vid].append(frames[len(frames) // 2])
            done += len(frames)
            if len(subframes[vid]) == trajs[vid].n_frames:
                writers.pop(vid).release()
                os.replace(out / "videos" / f".{vid}.tmp.mp4", out / "videos" / f"{vid}.mp4")
                log.info("rendered %s (%d frames) — %d/%d frames, %.0f fps", vid, trajs[vid].n_frames,
                         done, n_total, done / (time.perf_counter() - t_render))
    render_s = time.perf_counter() - t_render

    # ground truth, EM, sheets, annotations, config
    em_rng = np.random.default_rng([seed, 4242])
    for plan in plans:
        _write_gt_poses(out, plan.video_id, trajs[plan.video_id], subframes[plan.video_id])
        if plan.em:
            _write_em(out, plan.video_id, trajs[plan.video_id], em_rng)
    walls = {pid: wall_calyces(ph) for pid, ph in phantoms.items()}
    seen = {p.video_id: seen_fractions(*walls[p.phantom_id], seen_faces[p.video_id]) for p in plans}
    _write_seen(out, plans, seen)
    _write_sheets(out, plans, phantoms, trajs, seen)
    cfg = _write_config(out, results)
    _contact_sheet(out / "contact_sheet.png", samples, plans, twins if realism == "hard" else None)
    summary = dict(
        preset=preset, seed=seed, image_px=pr.image_px, texture=pr.texture, realism=realism,
        bitrate_kbit_s=round(n_bytes * 8 * FPS / n_total / 1000, 1) if realism == "hard" else None,
        n_frames=n_total, render_s=round(render_s, 1), render_fps=round(n_total / render_s, 1),
        total_s=round(time.perf_counter() - t_start, 1), workers=workers,
        videos={p.video_id: dict(asdict(p), n_frames=trajs[p.video_id].n_frames,
                                 duration_s=round(trajs[p.video_id].n_frames / FPS, 2),
                                 intent={str(k): v for k, v in trajs[p.video_id].intent.items()})
                for p in plans},
        phantoms={pid: dict(seed=scenes[pid]["seed"], calyces=ph.anatomy.calyx_table(),
                            family="external" if anatomies else pr.anatomy.family,
                            source=str(anatomies[i].path) if anatomies else None,
                            pelvis_type=ph.anatomy.pelvis_type,
                            hard_to_reach=[c.label for c in ph.anatomy.calyces if c.hard_to_reach],
                            compound=[c.label for c in ph.anatomy.calyces if c.cup.compound],
                            not_enterable=[c.label for c in ph.anatomy.calyces
                                           if not enterable(c, clearance, ph.anatomy)],
                            clearance_mm=clearance,
                            extent_mm=np.round(ph.anatomy.bbox()[1] - ph.anatomy.bbox()[0], 1).tolist())
                  for i, (pid, ph) in enumerate(phantoms.items())},
    )
    (out / "ground_truth" / "cohort.json").write_text(json.dumps(summary, indent=2))
    log.info("cohort written to %s in %.0f s (render %.0f s, %.1f frames/s)", out, summary["total_s"],
             render_s, summary["render_fps"])
    return cfg


def _truncate(tr: Trajectory, n: int) -> Trajectory:
    return Trajectory(tr.R[:n], tr.t[:n], tr.position_mm[:n], tr.erratic[:n], tr.intent, tr.fps,
                      tr.style, tr.in_calyx[:n])


# ---------------------------------------------------------------------- writers
def _write_ct(out: Path, pid: str, ph: Phantom):
    import nibabel as nib

    img = nib.Nifti1Image(ph.nifti_data(), ph.nifti_affine())
    img.header.set_xyzt_units("mm", "sec")
    img.set_qform(ph.nifti_affine(), code=1)
    img.set_sform(ph.nifti_affine(), code=1)
    nib.save(img, out / "ct" / f"{pid}.nii.gz")
    with open(out / "ct" / f"{pid}_calyces.tsv", "w", newline="") as fh:
        w = csv.writer(fh, delimiter="\t")
        w.writerow(["label", "name"])
        for row in ph.anatomy.calyx_table():
            w.writerow([row["label"], row["name"]])


def _write_gt_poses(out: Path, vid: str, tr: Trajectory, subframes: list[int]):
    import pyarrow as pa
    import pyarrow.parquet as pq

    qt = pose_to_qt(tr.R, tr.t)
    table = pa.table({
        "frame": np.arange(tr.n_frames, dtype=np.int64),
        "t_s": np.arange(tr.n_frames) / tr.fps,
        **{k: qt[:, i] for i, k in enumerate(["qw", "qx", "qy", "qz", "tx", "ty", "tz"])},
        "erratic": tr.erratic,
        "in_calyx": tr.in_calyx.astype(np.int32),
        "n_subframes": np.asarray(subframes, np.int32),
    })
    table = table.replace_schema_metadata({"frame": "cam_from_ct", "units": "mm, s"})
    pq.write_table(table, out / "ground_truth" / "poses" / f"{vid}.parquet")


def _write_em(out: Path, vid: str, tr: Trajectory, rng: np.random.Generator):
    """EM sensor at the scope tip: tracker_from_sensor = tracker_from_ct ∘ ct_from_cam, noisy."""
    from scipy.spatial.transform import Rotation

    R_em = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    t_em = rng.uniform(-200, 200, 3) + np.array([0, 0, -150.0])
    ct_from_cam_R = np.transpose(tr.R, (0, 2, 1))
    ct_from_cam_t = tr.position_mm
    R = R_em @ ct_from_cam_R
    t = ct_from_cam_t @ R_em.T + t_em
    noise_R = Rotation.from_rotvec(rng.normal(0, np.radians(1.0) / np.sqrt(3), (len(t), 3))).as_matrix()
    R = noise_R @ R
    t = t + rng.normal(0, 0.5 / np.sqrt(3), t.shape)
    qt = pose_to_qt(R, t)
    with open(out / "em" / f"{vid}.tsv", "w", newline="") as fh:
        w = csv.writer(fh, delimiter="\t")
        w.writerow(["frame", "t_s", "qw", "qx", "qy", "qz", "tx", "ty", "tz"])
        for i, row in enumerate(qt):
            w.writerow([i, f"{i / tr.fps:.6f}", *[f"{x:.6f}" for x in row]])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R_em, t_em
    (out / "ground_truth" / f"{vid}_tracker_from_ct.json").write_text(
        json.dumps({"tracker_from_ct": M.tolist(), "sensor": "camera centre, camera axes",
                    "noise": {"position_mm_rms": 0.5, "rotation_deg_rms": 1.0}}, indent=2))


def wall_calyces(ph: Phantom) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Per wall triangle the calyx label whose lumen lies 0.3 mm inside it (0: none) (f,), the
    triangles' areas (f,) mm^2, and the phantom's calyx labels."""
    wall = ph.wall
    inner = wall.triangles_center - 0.3 * wall.face_normals      # normals point out of the lumen
    _, lab = ph.anatomy.sdf_and_labels(inner)
    return lab, np.asarray(wall.area_faces), [r["label"] for r in ph.anatomy.calyx_table()]


def seen_fractions(face_label: np.ndarray, area: np.ndarray, calyces: list[int],
                   seen: np.ndarray) -> dict[int, float]:
    """Calyx label -> the share of its wall's area that a video showed (within SEEN_MM), from
    the triangles its frames hit (``seen`` (f,) bool) and :func:`wall_calyces`'s labels."""
    out = {}
    for label in calyces:
        own = face_label == label
        out[label] = float(area[own & seen].sum() / max(area[own].sum(), 1e-9))
    return out


def _write_seen(out: Path, plans: list[VideoPlan], seen: dict[str, dict[int, float]]):
    with open(out / "ground_truth" / "seen_fraction.tsv", "w", newline="") as fh:
        w = csv.writer(fh, delimiter="\t")
        w.writerow(["video_id", "calyx_label", "seen_fraction"])
        for p in plans:
            for label, frac in sorted(seen[p.video_id].items()):
                w.writerow([p.video_id, label, f"{frac:.4f}"])


def _write_sheets(out: Path, plans: list[VideoPlan], phantoms: dict, trajs: dict,
                  seen: dict[str, dict[int, float]]):
    cols = ["video_id", "phantom_id", "role", "operator_id", "speed", "guidance", "session_date",
            "scope_id", "path", "em_path"]
    with open(out / "videos.tsv", "w", newline="") as fh:
        w = csv.writer(fh, delimiter="\t")
        w.writerow(cols)
        for p in plans:
            w.writerow([p.video_id, p.phantom_id, p.role, p.operator_id, p.speed, p.guidance,
                        p.session_date, SCOPE_ID, f"videos/{p.video_id}.mp4",
                        f"em/{p.video_id}.tsv" if p.em else ""])
    with open(out / "phantoms.tsv", "w", newline="") as fh:
        w = csv.writer(fh, delimiter="\t")
        w.writerow(["phantom_id", "ct_path", "calyx_table"])
        for pid in phantoms:
            w.writerow([pid, f"ct/{pid}.nii.gz", f"ct/{pid}_calyces.tsv"])
    with open(out / "annotations.tsv", "w", newline="") as fh:
        w = csv.writer(fh, delimiter="\t")
        w.writerow(["video_id", "calyx_label", "calyx_name", "visited", "intent"])
        for p in plans:
            if p.role != "query":
                continue
            names = {c["label"]: c["name"] for c in phantoms[p.phantom_id].anatomy.calyx_table()}
            for label, how in sorted(trajs[p.video_id].intent.items()):
                # a calyx too narrow to enter, looked into from its mouth, was explored as far
                # as the scope allows: visited when that showed at least LOOK_IN_SEEN of its
                # wall, as a reviewer would have seen it; a narrow passage that hides it, no
                visited = how == "visit" or (how == "look-in" and seen[p.video_id][label] >= LOOK_IN_SEEN)
                w.writerow([p.video_id, label, names[label], int(visited), how])


def _write_config(out: Path, results: Path) -> Path:
    import yaml

    from .charuco import BOARD_DEFAULT

    cfg = {
        "samples": str(out / "videos.tsv"),
        "phantoms": str(out / "phantoms.tsv"),
        "results": str(results),
        "annotations": str(out / "annotations.tsv"),
        "ground_truth": str(out / "ground_truth"),
        "calibration": {"board": dict(BOARD_DEFAULT), "scopes": {SCOPE_ID: str(out / "calibration" / SCOPE_ID)}},
    }
    path = out / "config.yaml"
    header = "# Written by `calyxcheck synth`; every key not given here takes the schema's default.\n"
    path.write_text(header + yaml.safe_dump(cfg, sort_keys=False))
    return path


def _contact_sheet(path: Path, samples: dict[str, list], plans: list[VideoPlan],
                   twins: dict[str, list] | None = None, per_row: int = 8):
    """One row of evenly spaced sample frames per video, labelled with the video id; with
    ``twins`` (the same frames at the standard level, for a hard cohort) a row of those above
    each video's row."""
    import cv2

    def row_of(frames, idx, text):
        row = np.hstack([cv2.resize(frames[i], (128, 128), interpolation=cv2.INTER_AREA) for i in idx])
        cv2.putText(row, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        return row

    rows = []
    for p in plans:
        frames = samples[p.video_id]
        if not frames:
            continue
        idx = np.linspace(0, len(frames) - 1, per_row).round().astype(int)
        if twins:
            rows.append(row_of(twins[p.video_id], idx, f"{p.video_id} (standard)"))
            rows.append(row_of(frames, idx, f"{p.video_id} (hard)"))
        else:
            rows.append(row_of(frames, idx, p.video_id))
    if rows:
        cv2.imwrite(str(path), np.vstack(rows))
