"""Field-of-view detection (stage ``frames``) on tower-style recordings and real frames (not CI).

Tower-style: one video of a generated cohort is written as an endoscopy tower records it
(:func:`calyxcheck.synth.tower.towerize`: 1920x1080, the picture in a circle, a circle cut by
the frame edge, an octagon and a rounded square, with a static text line and a running
timestamp outside the field), and the detected mask (``mask_erode_px: 0``) is compared with the
true field at the source size (``max_size: 0``): the shape found, intersection over union, and whether any overlay pixel is inside.

Real: the 35 sinus-endoscopy frames of ``../shared/data/sinus/`` (1920x1080, see its README)
are written as a 10 fps video and the detected mask compared with the published
``undistorted_mask.jpg``, as given and at its best translation (the published mask need not be
of these frames' geometry). Skipped with a message when the folder is absent.

    .venv/bin/python tools/bench_field_of_view.py data/demo/videos/phantom-A_trainee-1.mp4 \\
        --out /tmp/fov [--frames 300] [--sinus ../shared/data/sinus]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2  # before pycolmap (see environment-notes.md)
import numpy as np

from calyxcheck.evaluation import best_shift_iou, mask_iou
from calyxcheck.frames import extract_frames, frames_metadata
from calyxcheck.synth.tower import SHAPES, images_to_video, towerize

REPO = Path(__file__).resolve().parents[1]


def detect(video: Path, out: Path, stride: int) -> tuple[dict, np.ndarray, float]:
    t0 = time.perf_counter()
    table = extract_frames(video, out / "images", stride=stride, mask_path=out / "mask.png",
                           mask_erode_px=0, max_size=0)
    seconds = time.perf_counter() - t0
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    return frames_metadata(table), mask, seconds


def tower_rows(video: Path, out: Path, n_frames: int, stride: int) -> list[dict]:
    rows = []
    for shape in SHAPES:
        folder = out / shape
        folder.mkdir(parents=True, exist_ok=True)
        truth = towerize(video, folder / "tower.mp4", shape=shape, max_frames=n_frames)
        meta, mask, seconds = detect(folder / "tower.mp4", folder, stride)
        field = truth["coverage"] >= 0.5
        rows.append({"data": f"tower {shape}", "found": meta["mask_shape"],
                     "vertices": len(meta.get("mask_outline", [])), "iou": mask_iou(mask, field),
                     "overlay_px_in_mask": int((mask & truth["overlay"]).sum()),
                     "ms_per_frame": 1000 * seconds / max(len(range(0, truth["n_frames"], stride)), 1)})
    return rows


def sinus_row(folder: Path, out: Path) -> dict | None:
    files = sorted(folder.glob("0*.jpg"))
    if not files:
        print(f"skipped the real frames: no {folder}/0*.jpg (the folder is part of the "
              "development data in ../shared/data, not of a clone)")
        return None
    out.mkdir(parents=True, exist_ok=True)
    images_to_video(files, out / "sinus.mp4", 10.0)
    meta, mask, seconds = detect(out / "sinus.mp4", out, 1)
    published = cv2.imread(str(folder / "undistorted_mask.jpg"), cv2.IMREAD_GRAYSCALE) > 127
    shifted, dx, dy = best_shift_iou(mask, published)
    return {"data": "sinus (real)", "found": meta["mask_shape"],
            "vertices": len(meta.get("mask_outline", [])), "iou": mask_iou(mask, published),
            "iou_best_shift": shifted, "best_shift_px": [dx, dy],
            "ms_per_frame": 1000 * seconds / len(files)}


def _jsonable(rows: list[dict]) -> list[dict]:
    return [{k: (float(v) if isinstance(v, np.floating) else v) for k, v in r.items()} for r in rows]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("video", type=Path, help="a generated video (e.g. data/demo/videos/*.mp4)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=300, help="source frames per tower recording")
    ap.add_argument("--stride", type=int, default=10, help="frames stage stride")
    ap.add_argument("--sinus", type=Path, default=REPO.parent / "shared" / "data" / "sinus")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = tower_rows(args.video, args.out, args.frames, args.stride)
    row = sinus_row(args.sinus, args.out / "sinus")
    rows += [row] if row else []
    print(f"{'data':<22} {'found':<15} {'vertices':>8} {'IoU':>6} {'overlay px':>10} {'ms/frame':>9}")
    for r in rows:
        extra = (f"   IoU {r['iou_best_shift']:.3f} at the best shift {r['best_shift_px']} px"
                 if "iou_best_shift" in r else "")
        print(f"{r['data']:<22} {r['found']:<15} {r['vertices']:>8} {r['iou']:>6.3f} "
              f"{r.get('overlay_px_in_mask', '-'):>10} {r['ms_per_frame']:>9.1f}{extra}")
    if args.json:
        args.json.write_text(json.dumps(_jsonable(rows), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
