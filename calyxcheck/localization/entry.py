"""The workflow entry point of stage 'localize' (:func:`localize_main`, called by
``scripts/localize.py``) and its command line (``calyxcheck localize``): the frames stage's
output and a reference folder in, ``poses/{video}.parquet`` out.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import cv2  # before pycolmap (see DESIGN.md)
import numpy as np
import pyarrow.parquet as pq

from ..camera import Camera, working_camera
from ..frames import frames_metadata
from ..io import atomic_write_parquet
from .filters import finish_track, summarize
from .index import ReferenceIndex
from .localizer import localize_video
from .settings import InsideFn, LocalizationError, make_conf, META_KEY

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------- workflow entry
def mesh_inside(mesh: str | Path | InsideFn | None) -> InsideFn | None:
    """An ``inside`` callable from a CT mesh PLY (through
    :class:`calyxcheck.visibility.MeshIndex`, so that both stages agree on what is inside), or
    the callable itself, or None."""
    if mesh is None or callable(mesh):
        return mesh
    import trimesh

    from ..visibility import MeshIndex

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


def localize_main(frames_dir: str | Path, reference_dir: str | Path, intrinsics: str | Path,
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
    from ..reconstruction import ReconstructionError, feature_mask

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
    poses = poses.replace_schema_metadata({META_KEY: json.dumps(summary).encode()})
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
    s = localize_main(args.frames, args.reference, args.intrinsics, args.out,
                      json.loads(args.conf) if args.conf else None, mesh=args.mesh, threads=args.threads)
    print(f"localized {100 * s['localized_fraction']:.1f} % of {s['n_frames']} frames -> {args.out}")
    return 0
