"""Stage-1 benchmark: reconstruct one phantom's reference again, into a scratch folder (not CI).

Reads the frames, masks and intrinsics of a finished run (``RESULTS/frames``,
``RESULTS/calibration``) and the video table of its cohort, runs
:func:`calyxcheck.reconstruction.main` with the defaults (or ``--conf``) on ``--threads``
cores, writes the model under ``OUT`` (nothing under ``RESULTS`` is touched) and prints the
time of each step, the total per 2000 reference frames (linear scaling, as
``tools/bench_pipeline.py``) and the model's size. ``register`` is not timed here: its
Snakemake benchmark is in ``RESULTS/benchmarks/register/``. Machines here are shared: run it
alone and compare ratios on the same machine.

    .venv/bin/python tools/bench_reconstruct.py data/demo/videos.tsv results/demo phantom-A /tmp/rec
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
from pathlib import Path

from calyxcheck.reconstruction import reconstruct_main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("videos", type=Path, help="the cohort's videos.tsv (video_id, phantom_id, role)")
    ap.add_argument("results", type=Path, help="results folder of a run whose frames stage is done")
    ap.add_argument("phantom", help="phantom id")
    ap.add_argument("out", type=Path, help="scratch folder for the model (created)")
    ap.add_argument("--intrinsics", type=Path, default=None,
                    help="intrinsics JSON (default: the only one under RESULTS/calibration/)")
    ap.add_argument("--conf", default=None, help="JSON object of reconstruct overrides")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-em", action="store_true",
                    help="pass no EM track (by default the sheet's em_path of each reference video)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    with open(args.videos, newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    videos = [r["video_id"] for r in rows if r["phantom_id"] == args.phantom and r["role"] == "reference"]
    if not videos:
        print(f"{args.videos}: no reference video of phantom {args.phantom!r}", file=sys.stderr)
        return 1
    intrinsics = args.intrinsics or next(iter(sorted((args.results / "calibration").glob("*/intrinsics.json"))), None)
    if intrinsics is None:
        print(f"{args.results}/calibration: no intrinsics.json; pass --intrinsics", file=sys.stderr)
        return 1
    frames = args.results / "frames"
    missing = [v for v in videos if not (frames / v / "frames.parquet").is_file()]
    if missing:
        print(f"{frames}: no frames of {', '.join(missing)} (run the frames stage first)", file=sys.stderr)
        return 1
    # the EM-tracked reference videos' tracks, as the workflow passes them (position priors)
    em = {} if args.no_em else {r["video_id"]: str(args.videos.parent / r["em_path"]) for r in rows
                                if r["video_id"] in videos and r.get("em_path")}
    s = reconstruct_main(videos, [str(frames / v / "frames.parquet") for v in videos],
                         [str(frames / v / "mask.png") for v in videos], [str(frames / v / "images") for v in videos],
                         str(intrinsics), str(frames), str(args.out),
                         json.loads(args.conf) if args.conf else {}, threads=args.threads, em_tracks=em)
    t = s["timings_s"]
    total = sum(t.values())
    print(f"{args.phantom}: {s['n_frames']} frames, {s['n_keyframes']} keyframes, {s['n_pairs']} pairs "
          f"({s['n_verified_pairs']} verified), {s['n_registered']} registered, {s['n_points']} points, "
          f"{s['reprojection_px']:.2f} px")
    print("  ".join(f"{k[:-2]} {v:.0f} s" for k, v in t.items())
          + f"  total {total:.0f} s = {total * 2000 / max(s['n_frames'], 1) / 60:.1f} min per 2000 frames"
          f" ({args.threads} threads; register not included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
