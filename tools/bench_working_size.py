"""The working resolution (``frames.max_size``) on a tower-style recording (issue 29; not CI).

One query video of a finished synthetic run is written as an endoscopy tower records it
(:func:`calyxcheck.synth.tower.towerize`: 1920x1080, the picture in an octagonal field left of
centre, a patient line and a running timestamp outside it), with the run's calibration carried
over to the recording (:func:`calyxcheck.synth.tower.tower_camera`, which is what calibrating
ChArUco images recorded the same way gives). The ``frames`` and ``localize`` stages then run on
it at each ``--sizes`` (0: the recording's full 1920x1080) and on the original video (at its
own size, re-encoded the same way), against the run's reference model. Figures per run:

* ms per source frame of ``frames`` (decode, crop and resize, write), ms per kept frame of
  ``localize`` (wall, 2 threads, loading the reference index left out) and of its feature
  extraction (thread time);
* localized fraction; camera-centre error against the ground truth (median, p90, mm);
* median camera-centre distance from the full-size run's poses on the frames both localized;
* visibility (the ``visibility`` stage with the working camera and mask): per calyx, the
  share of its vertices seen over the video; the largest difference from the full-size run
  over the calyces, in percentage points.

    .venv/bin/python tools/bench_working_size.py /tmp/seeds/seed-31 --video phantom-A_expert \\
        [--frames 150] [--sizes 0,640,400] [--json rows.json]

``COHORT`` is a folder with ``data/`` (a generated cohort) and ``results/`` (its stage 1 done,
e.g. by ``tools/bench_reference_seeds.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2  # before pycolmap (see DESIGN.md)
import numpy as np
import pyarrow.parquet as pq
import yaml

from calyxcheck import frames as frames_stage
from calyxcheck import localization, visibility
from calyxcheck.camera import Camera
from calyxcheck.evaluation import ground_truth_errors, measured_centres
from calyxcheck.synth.tower import tower_camera, towerize


def _reencode(src: Path, out: Path, max_frames: int) -> None:
    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    n = 0
    while n < max_frames:
        ok, frame = cap.read()
        if not ok:
            break
        writer.write(frame)
        n += 1
    cap.release()
    writer.release()


def run(name: str, video: Path, intrinsics: Path, max_size: int, work: Path, ref: Path,
        conf: dict, gt: Path | None) -> dict:
    d = work / name
    t0 = time.perf_counter()
    table = frames_stage.frames_main(video, d / "images", d / "frames.parquet", d / "mask.png",
                              {"stride": conf["stride"], "max_size": max_size}, threads=1)
    t_frames = time.perf_counter() - t0
    meta = frames_stage.frames_metadata(table)
    t0 = time.perf_counter()
    localization.localize_main(d, ref, intrinsics, d / "poses.parquet", conf["localize"],
                      mesh=ref / "ct_mesh.ply", threads=2)
    t_loc = time.perf_counter() - t0
    poses = pq.read_table(d / "poses.parquet")
    n = poses.num_rows
    tm = json.loads(poses.schema.metadata[b"localization"])["timings_s"]
    row = {"run": name, "size": f"{meta['width']}x{meta['height']}", "scale": meta["scale"],
           "frames_ms": 1000 * t_frames / meta["n_source_frames"],
           "localize_ms": float(tm["per_frame_ms"]),       # wall, the reference index left out
           "features_ms": 1000 * float(tm["features_s"]) / n,  # thread time
           "index_s": float(tm["index_s"]), "localize_wall_s": t_loc,
           "localized": float(np.mean(poses["localized"].to_numpy())), "n_frames": n}
    if gt is not None and gt.is_file():
        err = ground_truth_errors(poses, gt)
        row.update(err_median=float(np.median(err)), err_p90=float(np.percentile(err, 90)))
    row["_centres"] = measured_centres(poses)
    vis = visibility.visibility_main(d / "poses.parquet", ref / "ct_mesh.ply", ref / "vertex_labels.parquet",
                          ref / "calyces.parquet", intrinsics, d / "mask.png",
                          d / "visibility.parquet", frames_table=d / "frames.parquet").to_pydict()
    seen: dict[int, set] = {}
    for cid, verts in zip(vis["calyx_id"], vis["vertices"]):
        seen.setdefault(int(cid), set()).update(verts)
    row["_seen"] = seen
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("cohort", type=Path, help="folder with data/ and results/ of a finished stage 1")
    ap.add_argument("--video", required=True, help="a query video_id of the cohort")
    ap.add_argument("--frames", type=int, default=150, help="kept frames (source frames / stride)")
    ap.add_argument("--sizes", default="0,640,400", help="frames.max_size values; 0: full size")
    ap.add_argument("--shape", default="octagon")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: COHORT/working-size)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    data, results = args.cohort / "data", args.cohort / "results"
    config = yaml.safe_load((data / "config.yaml").read_text())
    stride = int((config.get("frames") or {}).get("stride", frames_stage.DEFAULT_CONF["stride"]))
    conf = {"stride": stride, "localize": config.get("localize") or {}}
    phantom = args.video.rsplit("_", 1)[0]
    ref = results / "reference" / phantom
    intr = next(iter(sorted((results / "calibration").glob("*/intrinsics.json"))), None)
    if intr is None or not (ref / "sfm_ct").is_dir():
        print(f"{results}: stage 1 of {phantom} is not done (no calibration or sfm_ct)", file=sys.stderr)
        return 2
    work = args.out or args.cohort / "working-size"
    work.mkdir(parents=True, exist_ok=True)
    src = data / "videos" / f"{args.video}.mp4"
    n_src = args.frames * stride
    original = work / "original.mp4"
    _reencode(src, original, n_src)
    truth = towerize(src, work / "tower.mp4", shape=args.shape, max_frames=n_src)
    tower_json = work / "tower_intrinsics.json"
    tower_camera(Camera.load(intr), truth).save(tower_json)
    gt = data / "ground_truth" / "poses" / f"{args.video}.parquet"

    rows = [run("original", original, intr, 0, work, ref, conf, gt)]
    print(f"{'run':<14} {'working':>9} {'scale':>6} {'frames ms':>9} {'loc ms':>7} {'feat ms':>7} {'loc.':>6} "
          f"{'err med':>7} {'err p90':>7} {'vs full':>7} {'seen pp':>7}", flush=True)
    for size in [int(s) for s in args.sizes.split(",")]:
        rows.append(run(f"tower-{size or 'full'}", work / "tower.mp4", tower_json, size, work,
                        ref, conf, gt))
    full = next((r["_centres"] for r in rows if r["run"] == "tower-full"), None)
    full_seen = next((r["_seen"] for r in rows if r["run"] == "tower-full"), None)
    calyces = pq.read_table(ref / "calyces.parquet").to_pydict()
    n_vertices = dict(zip(calyces["calyx_id"], calyces["n_vertices"]))
    for r in rows:
        c, seen = r.pop("_centres"), r.pop("_seen")
        if full_seen is not None:
            # per calyx, the share of its vertices seen over the video, against the full-size run
            diff = [abs(len(seen.get(k, ())) - len(full_seen.get(k, ()))) / n_vertices[k]
                    for k in n_vertices if n_vertices[k]]
            r["seen_share_max_diff"] = float(max(diff)) if diff else float("nan")
        if full is not None:
            common = sorted(set(c) & set(full))
            r["vs_full_median_mm"] = (float(np.median([np.linalg.norm(c[f] - full[f]) for f in common]))
                                      if common else float("nan"))
        print(f"{r['run']:<14} {r['size']:>9} {r['scale']:>6.3f} {r['frames_ms']:>9.1f} "
              f"{r['localize_ms']:>7.1f} {r['features_ms']:>7.1f} {r['localized']:>6.3f} {r.get('err_median', float('nan')):>7.3f} "
              f"{r.get('err_p90', float('nan')):>7.3f} {r.get('vs_full_median_mm', float('nan')):>7.3f} "
              f"{100 * r.get('seen_share_max_diff', float('nan')):>7.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
