"""Real endoscopy frames through stage 1: field of view, working resolution, reference SfM
(issue 29; not CI).

The 35 sinus-endoscopy frames of ``../shared/data/sinus/`` (1920x1080, already undistorted,
every 25th frame of an in-vivo video; see that folder's README) are written as a 10 fps
video (MJPG, quality 95) and go through the ``frames`` stage (stride 1, so every frame is kept)
and ``reconstruct`` with the project's defaults, for each ``--sizes`` value of
``frames.max_size`` (0: full size). The camera is the published pinhole intrinsics
(``camera_intrinsics_per_view``, no distortion), carried over to the working frames by
:func:`calyxcheck.camera.working_camera`. Figures per size:

* the field of view found and its intersection over union with the published
  ``undistorted_mask.jpg`` (as given, and at its best translation);
* keyframes (``reconstruct``'s own rule: a new keyframe once the tracked flow passes
  ``keyframe_flow_px`` or the overlap drops) and how many of them, and of the frames,
  ``reconstruct`` registered;
* camera centres against the published SfM (``motion.yaml``: ROS ``position`` taken as the
  camera centre, the SfM's own units) after a least-squares similarity fit (Umeyama), as a
  fraction of the trajectory's extent (the largest distance between two published centres):
  mean and max;
* every frame localized against that model as stage 2 would (``localize`` with its defaults,
  the model's own frame standing in for the CT): how many, and their centres against the
  published ones, fitted the same way;
* seconds per frame of ``frames``, ``reconstruct`` and ``localize``.

The published poses are another SfM's estimates, not ground truth. Exits 2 with a message
when the folder is absent (a clone does not have it).

    .venv/bin/python tools/bench_real_frames.py --out /tmp/sinus [--sizes 640,0] [--json rows.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2  # before pycolmap (see DESIGN.md)
import numpy as np
import yaml

import pyarrow.parquet as pq

from calyxcheck import frames as frames_stage
from calyxcheck import localization
from calyxcheck.camera import Camera
from calyxcheck.evaluation import best_shift_iou, mask_iou, measured_centres
from calyxcheck.reconstruction import FrameSet, ReconstructionError, reconstruct, reference_camera
from calyxcheck.registration import apply_similarity, umeyama
from calyxcheck.synth.tower import images_to_video

REPO = Path(__file__).resolve().parents[1]


def published(folder: Path) -> tuple[Camera, np.ndarray]:
    """The published camera (1920x1080 pinhole) and the (n, 3) published camera centres."""
    fx, fy, cx, cy = [float(v) for v in (folder / "camera_intrinsics_per_view").read_text().split()[:4]]
    motion = yaml.safe_load((folder / "motion.yaml").read_text())
    poses = motion["poses[]"]
    centres = np.array([[poses[f"poses[{i}]"]["position"][k] for k in "xyz"]
                        for i in range(len(poses))], float)
    return Camera(1920, 1080, fx, fy, cx, cy), centres


def run(video: Path, camera: Camera, size: int, work: Path, folder: Path, ref_centres: np.ndarray,
        n_images: int) -> dict:
    name = f"sinus-{size or 'full'}"
    d = work / name
    t0 = time.perf_counter()
    table = frames_stage.frames_main(video, d / "images", d / "frames.parquet", d / "mask.png",
                              {"stride": 1, "max_size": size})
    t_frames = time.perf_counter() - t0
    meta = frames_stage.frames_metadata(table)
    row = {"run": name, "working": f"{meta['width']}x{meta['height']}", "field": meta["mask_shape"],
           "frames_s_per_frame": t_frames / n_images}
    # the field at the source size, to compare with the published mask
    src_mask = frames_stage.FieldStop(**{k: v for k, v in {
        "cx": meta["mask_cx"], "cy": meta["mask_cy"], "r": meta["mask_r"],
        "shape": meta["mask_shape"],
        "outline": tuple(map(tuple, meta.get("mask_outline", [])))}.items()})
    s, x0, y0 = meta["scale"], meta["crop_x0"], meta["crop_y0"]
    back = src_mask.transformed(-x0 * s, -y0 * s, 1.0 / s) if s != 1.0 or x0 or y0 else src_mask
    mine = back.mask(meta["source_width"], meta["source_height"]) > 0
    pub = cv2.imread(str(folder / "undistorted_mask.jpg"), cv2.IMREAD_GRAYSCALE) > 127
    row.update(mask_iou=mask_iou(mine, pub), mask_iou_best_shift=best_shift_iou(mine, pub)[0])

    intr = d / "intrinsics.json"
    camera.save(intr)
    fs = FrameSet(name, d / "images", d / "frames.parquet", d / "mask.png")
    t0 = time.perf_counter()
    try:
        summary = reconstruct([fs], reference_camera([fs], intr), work, d / "ref")
    except ReconstructionError as e:
        row.update(error=str(e), reconstruct_s_per_frame=(time.perf_counter() - t0) / n_images)
        return row
    row["reconstruct_s_per_frame"] = (time.perf_counter() - t0) / n_images
    import pycolmap

    rec = pycolmap.Reconstruction(str(d / "ref" / "sfm"))
    est = {int(Path(img.name).stem): np.asarray(img.projection_center())
           for img in rec.images.values() if img.has_pose}
    extent = max(np.linalg.norm(ref_centres[i] - ref_centres[j])
                 for i in range(len(ref_centres)) for j in range(i + 1, len(ref_centres)))

    def fit(centres: dict[int, np.ndarray]) -> tuple[float, float]:
        frames = sorted(centres)
        pts = np.array([centres[f] for f in frames])
        T = umeyama(pts, ref_centres[frames])
        res = np.linalg.norm(apply_similarity(T, pts) - ref_centres[frames], axis=1)
        return float(res.mean() / extent), float(res.max() / extent)

    mean, worst = fit(est)
    row.update(keyframes=summary["n_keyframes"], registered=len(est), frames=n_images,
               keyframes_registered=summary["registered_fraction"],
               centre_mean_of_extent=mean, centre_max_of_extent=worst,
               reprojection_px=summary.get("reprojection_px"))
    # every frame, as stage 2 would place it: localized against the model (no CT here, so the
    # model's own frame stands in for sfm_ct)
    ref = d / "ref"
    (ref / "sfm_ct").unlink(missing_ok=True)
    (ref / "sfm_ct").symlink_to("sfm")
    t0 = time.perf_counter()
    localization.localize_main(d, ref, intr, d / "poses.parquet", threads=2)
    row["localize_s_per_frame"] = (time.perf_counter() - t0) / n_images
    loc = measured_centres(pq.read_table(d / "poses.parquet"))
    mean, worst = fit(loc)
    row.update(localized=len(loc), all_mean_of_extent=mean, all_max_of_extent=worst)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sinus", type=Path, default=REPO.parent / "shared" / "data" / "sinus")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sizes", default="640,0", help="frames.max_size values; 0: full size")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    files = sorted(args.sinus.glob("0*.jpg"))
    if not files:
        print(f"no {args.sinus}/0*.jpg: the real frames are development data in ../shared/data, "
              "not part of a clone; pass --sinus", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    camera, centres = published(args.sinus)
    if len(centres) != len(files):
        print(f"{args.sinus}: {len(files)} frames but {len(centres)} poses in motion.yaml", file=sys.stderr)
        return 2
    video = images_to_video(files, args.out / "sinus.avi", 10.0, "MJPG")
    rows = [run(video, camera, int(s), args.out, args.sinus, centres, len(files))
            for s in args.sizes.split(",")]
    print(f"{'run':<12} {'working':>9} {'field':<8} {'IoU':>5} {'IoU*':>5} {'kf':>3} {'reg':>7} "
          f"{'mean %':>6} {'max %':>6} {'loc':>7} {'mean %':>6} {'max %':>6} {'frames s':>8} "
          f"{'sfm s':>6} {'loc s':>6}   (s per frame; * at the best shift)")
    for r in rows:
        if "error" in r:
            print(f"{r['run']:<12} {r['working']:>9} {r['field']:<8} {r['mask_iou']:>5.3f} "
                  f"{r['mask_iou_best_shift']:>5.3f}  reconstruct failed: {r['error']}")
            continue
        print(f"{r['run']:<12} {r['working']:>9} {r['field']:<8} {r['mask_iou']:>5.3f} "
              f"{r['mask_iou_best_shift']:>5.3f} {r['keyframes']:>3} {r['registered']:>3}/{r['frames']:<3} "
              f"{100 * r['centre_mean_of_extent']:>6.2f} {100 * r['centre_max_of_extent']:>6.2f} "
              f"{r['localized']:>3}/{r['frames']:<3} {100 * r['all_mean_of_extent']:>6.2f} "
              f"{100 * r['all_max_of_extent']:>6.2f} "
              f"{r['frames_s_per_frame']:>8.3f} {r['reconstruct_s_per_frame']:>6.2f} "
              f"{r['localize_s_per_frame']:>6.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
