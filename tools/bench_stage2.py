"""Stage-2 benchmark: localize + visibility + visitation of query videos, per step, with accuracy.

Runs the library functions of the three stages on query videos of a finished run (frames and
reference already there; nothing under ``results/`` is written) and prints, per video and
pooled: frames, ms per frame of each step, seconds per 1000 frames, frames per second, the
localized fraction and, with ``--ground-truth``, the camera-centre error (mm) and the rotation
error (degrees, p90 and max) against the synthetic truth. ``--width 320`` upscales the query
frames (bicubic) and the calibration to 320 px before anything runs, to time the issue's 320 px
case against a 256 px demo reference; the accuracy of an upscaled run is not that of native
320 px frames. Not for CI: machines here are shared, so quote medians of repeats and compare
ratios on the same machine.

    .venv/bin/python tools/bench_stage2.py results/demo --ground-truth data/demo/ground_truth \\
        --videos phantom-B_expert,phantom-A_trainee-2 --threads 2 --width 320 --repeat 3

``--processes 2 --threads 1`` runs the videos as the workflow does on two cores: one core a
video, two at a time, each process loading its reference; the pooled line is then the cohort's
throughput (the per-frame sums over the two cores) and the last line its wall clock.
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing as mp
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2  # before pycolmap (see environment-notes.md)
import numpy as np
import pyarrow.parquet as pq

from calyxcheck.camera import Camera, working_camera
from calyxcheck.evaluation import blurred_frames, evaluate_classification, ground_truth_errors
from calyxcheck.frames import frames_metadata
from calyxcheck.localization import (
    ReferenceIndex,
    finish_track,
    localize_video,
    make_conf,
    mesh_inside,
)
from calyxcheck.visibility import MeshIndex, visibility_table
from calyxcheck.visitation import visitation_table


def _phantom(video: str) -> str:
    return video.split("_", 1)[0]


def _frames(frames_dir: Path, width: int | None, cut_rel: float, max_frames: int | None = None):
    """(list of (frame, t_s, grey or None), mask (h, w) uint8 before erosion)."""
    table = pq.read_table(frames_dir / "frames.parquet")
    mask = cv2.imread(str(frames_dir / "mask.png"), cv2.IMREAD_GRAYSCALE)
    h0, w0 = mask.shape
    size = None if width is None or width == w0 else (int(width), round(width * h0 / w0))
    if size is not None:
        mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
    sharp = table["sharpness"].to_numpy().astype(float)
    cut = cut_rel * float(np.median(sharp)) if len(sharp) else 0.0
    out = []
    for f, t_s, name, s in list(zip(table["frame"].to_numpy(), table["t_s"].to_numpy(),
                                    table["file"].to_pylist(), sharp))[:max_frames]:
        if s < cut:
            out.append((int(f), float(t_s), None))
            continue
        grey = cv2.imread(str(frames_dir / "images" / name), cv2.IMREAD_GRAYSCALE)
        if size is not None:
            grey = cv2.resize(grey, size, interpolation=cv2.INTER_CUBIC)
        out.append((int(f), float(t_s), grey))
    return out, mask


def run_video(results: Path, video: str, intrinsics: Path, conf: dict, threads: int,
              width: int | None, gt_dir: Path | None, cache: dict, max_frames: int | None = None,
              annotations: Path | None = None, blur_px: float = 8.0) -> dict:
    ref = results / "reference" / _phantom(video)
    if ref not in cache:
        cache[ref] = (ReferenceIndex.from_dir(ref, conf),
                      MeshIndex(ref / "ct_mesh.ply", ref / "vertex_labels.parquet", ref / "calyces.parquet"),
                      mesh_inside(ref / "ct_mesh.ply"),
                      pq.read_table(ref / "calyces.parquet"))
    index, mesh, inside, calyces = cache[ref]
    frames, raw_mask = _frames(results / "frames" / video, width, conf["min_sharpness_rel"], max_frames)
    h, w = raw_mask.shape
    camera = working_camera(Camera.load(intrinsics),
                            frames_metadata(results / "frames" / video / "frames.parquet"),
                            str(intrinsics))
    if (camera.width, camera.height) != (w, h):      # --width: the frames were upscaled
        camera = camera.scaled(w, h)
    erode = np.ones((9, 9), np.uint8)  # reconstruction.feature_mask's 4 px erosion
    feat_mask = cv2.erode((raw_mask > 127).astype(np.uint8) * 255, erode)

    cv2.setNumThreads(1 if threads >= 2 else threads)
    t0 = time.perf_counter()
    poses = localize_video(index, frames, camera, feat_mask, conf, inside=inside, workers=threads)
    poses = finish_track(poses, conf, inside)
    t1 = time.perf_counter()
    vis = visibility_table(mesh, camera, raw_mask > 127, poses, None)
    t2 = time.perf_counter()
    visits = visitation_table(vis, poses, calyces, video, None)
    t3 = time.perf_counter()
    n = poses.num_rows
    meta = json.loads(poses.schema.metadata[b"localization"])
    out = {"video": video, "width": w, "frames": n,
           "localize_ms": 1000 * (t1 - t0) / n, "visibility_ms": 1000 * (t2 - t1) / n,
           "visitation_ms": 1000 * (t3 - t2) / n,
           **{f"{k[:-2]}_ms": 1000 * meta["timings_s"][k] / n
              for k in ("features_s", "retrieval_s", "matching_s", "pnp_s", "tracking_s")},
           "tracked": float(meta.get("tracked_share", 0.0)),
           "localized": float(np.mean(poses["localized"].to_numpy()))}
    if gt_dir is not None and (gt_dir / "poses" / f"{video}.parquet").is_file():
        gt_path = gt_dir / "poses" / f"{video}.parquet"
        err = ground_truth_errors(poses, gt_path)
        out.update(err_mean=float(err.mean()), err_median=float(np.median(err)),
                   err_p90=float(np.percentile(err, 90)), err_max=float(err.max()),
                   n_gross=int((err > 10).sum()))
        rot = rotation_errors_deg(poses, gt_path)
        out.update(rot_p90=float(np.percentile(rot, 90)), rot_max=float(rot.max()))
        # a pose of its own (not interpolated) on the frames the renderer blurred, and the rest
        blurred = blurred_frames(poses["frame"].to_numpy(), gt_path, blur_px)
        real = poses["localized"].to_numpy() & ~poses["interpolated"].to_numpy()
        out.update(n_blurred=int(blurred.sum()),
                   loc_blurred=float(real[blurred].mean()) if blurred.any() else float("nan"),
                   loc_sharp=float(real[~blurred].mean()) if (~blurred).any() else float("nan"))
    if annotations is not None:
        cls = evaluate_classification(visits, annotations, video)
        if cls is not None:
            out.update(n_calyces=cls["n_calyces"], n_correct=cls["n_correct"])
    return out


def rotation_errors_deg(poses, gt_path: Path) -> np.ndarray:
    """Rotation errors (degrees) of the localized, not interpolated frames against the
    synthetic truth (both camera-from-CT), in frame order."""
    gt = pq.read_table(gt_path).to_pandas().set_index("frame")
    tab = poses.to_pandas()
    tab = tab[tab["localized"] & ~tab["interpolated"]]
    cols = ["qw", "qx", "qy", "qz"]
    q_est = tab[cols].to_numpy(float)
    q_gt = gt.loc[tab["frame"].to_numpy(), cols].to_numpy(float)
    dot = np.abs(np.sum(q_est * q_gt, axis=1) / (np.linalg.norm(q_est, axis=1) * np.linalg.norm(q_gt, axis=1)))
    return np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0)))


def _run_alone(video: str, run) -> dict:
    """``run(video, cache=...)`` in a process of its own, with a reference cache of its own
    (each video loads its reference, as a workflow job does)."""
    row = run(video, cache={})
    print(f"# {video}: {row['localize_ms']:.1f} ms/frame localize", file=sys.stderr)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path, help="results folder of a finished run (frames/, reference/)")
    ap.add_argument("--videos", default=None, help="comma-separated query videos (default: all with poses)")
    ap.add_argument("--intrinsics", type=Path, default=None,
                    help="intrinsics JSON (default: the only one under RESULTS/calibration/)")
    ap.add_argument("--ground-truth", type=Path, default=None, help="synthetic ground-truth folder")
    ap.add_argument("--conf", default=None, help="JSON object of localize overrides")
    ap.add_argument("--threads", type=int, default=2, help="cores for one video (the rule's threads)")
    ap.add_argument("--processes", type=int, default=1,
                    help="videos at a time, each in its own process (with --threads 1: the "
                         "workflow's layout on a machine with that many cores)")
    ap.add_argument("--width", type=int, default=None, help="upscale query frames to this width (px)")
    ap.add_argument("--repeat", type=int, default=1, help="repeats; medians are printed")
    ap.add_argument("--annotations", type=Path, default=None,
                    help="annotation sheet: also the calyx classification of each video (of the "
                         "frames run, so only meaningful without --max-frames)")
    ap.add_argument("--blur-px", type=float, default=8.0,
                    help="with --ground-truth: frames the renderer blurred over this many px are "
                         "'blurred' (calyxcheck.evaluation.blurred_frames)")
    ap.add_argument("--max-frames", type=int, default=None,
                    help="only the first N frames of each video (for slow configurations)")
    args = ap.parse_args(argv)

    results = args.results
    if args.videos:
        videos = args.videos.split(",")
    else:
        videos = sorted(p.stem for p in (results / "poses").glob("*.parquet") if not p.name.startswith("."))
    intr = args.intrinsics or next(iter(sorted((results / "calibration").glob("*/intrinsics.json"))), None)
    if intr is None:
        print(f"{results}/calibration: no intrinsics.json; pass --intrinsics", file=sys.stderr)
        return 1
    conf = make_conf(json.loads(args.conf) if args.conf else None)
    cache: dict = {}
    rows: dict[str, list[dict]] = {v: [] for v in videos}
    walls = []
    run = functools.partial(run_video, results, intrinsics=intr, conf=conf, threads=args.threads,
                            width=args.width, gt_dir=args.ground_truth, max_frames=args.max_frames,
                            annotations=args.annotations, blur_px=args.blur_px)
    for r in range(args.repeat):
        t0 = time.perf_counter()
        if args.processes > 1:
            # the cohort's layout: one process a video, `processes` videos side by side (each
            # loads its reference, as a Snakemake job does)
            with ProcessPoolExecutor(args.processes, mp_context=mp.get_context("fork")) as pool:
                for v, row in zip(videos, pool.map(functools.partial(_run_alone, run=run), videos)):
                    rows[v].append(row)
        else:
            for v in videos:
                rows[v].append(run(v, cache=cache))
                print(f"# repeat {r + 1}/{args.repeat} {v}: {rows[v][-1]['localize_ms']:.1f} "
                      "ms/frame localize", file=sys.stderr)
        walls.append(time.perf_counter() - t0)

    keys = ("features_ms", "localize_ms", "visibility_ms", "visitation_ms")
    parts = ("features_ms", "retrieval_ms", "matching_ms", "pnp_ms", "tracking_ms")
    print(f"threads {args.threads}, {args.processes} video(s) at a time, width {args.width or 'native'}, "
          f"{args.repeat} repeat(s), medians")
    print(f"{'video':<22}{'px':>5}{'frames':>7}{'feat ms':>8}{'loc ms':>8}{'vis ms':>8}{'vst ms':>8}"
          f"{'s/1000':>8}{'fps':>7}{'loc %':>7}{'err mean':>9}{'median':>8}{'p90':>7}{'max':>7}{'>10mm':>6}"
          f"{'rot p90':>8}{'max':>6}")
    tot_frames, tot = 0, dict.fromkeys(keys, 0.0)
    for v in videos:
        med = {k: statistics.median(x[k] for x in rows[v]) for k in keys}
        first = rows[v][0]
        per = med["localize_ms"] + med["visibility_ms"] + med["visitation_ms"]
        tot_frames += first["frames"]
        for k in keys:
            tot[k] += med[k] * first["frames"]
        acc = (f"{first['err_mean']:>9.2f}{first['err_median']:>8.2f}{first['err_p90']:>7.2f}"
               f"{first['err_max']:>7.2f}{first['n_gross']:>6d}{first['rot_p90']:>8.2f}"
               f"{first['rot_max']:>6.2f}") if "err_mean" in first else ""
        print(f"{v:<22}{first['width']:>5}{first['frames']:>7}{med['features_ms']:>8.1f}"
              f"{med['localize_ms']:>8.1f}{med['visibility_ms']:>8.1f}{med['visitation_ms']:>8.2f}"
              f"{per:>8.1f}{1000 / per:>7.1f}{100 * first['localized']:>7.1f}{acc}")
    per = sum(tot[k] for k in keys[1:]) / max(tot_frames, 1) / args.processes
    print(f"{'pooled':<22}{'':>5}{tot_frames:>7}{tot['features_ms'] / tot_frames:>8.1f}"
          f"{tot['localize_ms'] / tot_frames:>8.1f}{tot['visibility_ms'] / tot_frames:>8.1f}"
          f"{tot['visitation_ms'] / tot_frames:>8.2f}{per:>8.1f}{1000 / per:>7.1f}")
    if any("n_blurred" in rows[v][0] or "n_calyces" in rows[v][0] for v in videos):
        print(f"\n{'video':<22}{'sharp':>7}{'loc %':>7}{'blurred':>8}{'loc %':>7}{'calyces right':>15}")
        for v in videos:
            f = rows[v][0]
            cal = f"{f['n_correct']}/{f['n_calyces']}" if "n_calyces" in f else "-"
            print(f"{v:<22}{f['frames'] - f.get('n_blurred', 0):>7}{100 * f.get('loc_sharp', float('nan')):>7.1f}"
                  f"{f.get('n_blurred', 0):>8}{100 * f.get('loc_blurred', float('nan')):>7.1f}{cal:>15}")
        print(f"(blurred: the renderer smeared the frame over {args.blur_px:g} px or more; loc %: "
              "a pose of its own, not interpolated)")
    print("(s/1000: stage-2 seconds per 1000 frames = the sum of the three steps' ms per frame, "
          "over --processes on the pooled line; feat ms is inside loc ms, and runs in worker "
          "threads when threads >= 2)")
    wall = statistics.median(walls)
    print(f"wall clock: {wall:.1f} s for {tot_frames} frames = {1000 * wall / max(tot_frames, 1):.1f} s per "
          f"1000 frames ({args.processes} video(s) at a time; reference loading"
          f"{' once per video' if args.processes > 1 else ' once per phantom'} included)")
    print("\nlocalize by step, ms per frame (thread time; medians over repeats, pooled over videos)")
    pooled = {k: sum(statistics.median(x[k] for x in rows[v]) * rows[v][0]["frames"] for v in videos)
              / max(tot_frames, 1) for k in parts}
    print("  ".join(f"{k[:-3]} {pooled[k]:.1f}" for k in parts))
    tracked = sum(rows[v][0]["tracked"] * rows[v][0]["frames"] for v in videos) / max(tot_frames, 1)
    print(f"frames localized by tracking (localize.track_frames): {100 * tracked:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
