"""Which verified pairs of a reference database join the wrong places (synthetic cohorts only).

    bench_loop_pairs.py COHORT PHANTOM [--results R] [--tol-mm 2] [--json F]

COHORT is a generated cohort's folder (``data/`` with ``ground_truth/``); the database is
``R/reference/PHANTOM/database.db`` (R: ``COHORT/results``). Every verified pair's inlier
matches are cast into the true wall with the true poses
(:func:`calyxcheck.evaluation.verified_pair_truth`); a pair with fewer than half of them right
is printed with its true camera distance and the wall offset between its two views. Not CI.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np

from calyxcheck.camera import Camera, working_camera
from calyxcheck.evaluation import verified_pair_truth
from calyxcheck.frames import frames_metadata


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cohort", type=Path)
    ap.add_argument("phantom")
    ap.add_argument("--results", type=Path)
    ap.add_argument("--tol-mm", type=float, default=2.0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    results = a.results or a.cohort / "results"
    gt = a.cohort / "data" / "ground_truth"
    videos = sorted(p.name for p in (results / "frames").glob(f"{a.phantom}_ref*"))
    frames = results / "frames" / videos[0] / "frames.parquet"
    intrinsics = sorted((gt / "intrinsics").glob("*.json"))[0]  # the generator's one scope
    cam = working_camera(Camera.load(intrinsics), frames_metadata(frames), str(intrinsics))
    rows = verified_pair_truth(results / "reference" / a.phantom / "database.db",
                               {v: gt / "poses" / f"{v}.parquet" for v in videos},
                               gt / "meshes" / f"{a.phantom}_wall.ply", cam, a.tol_mm)
    wrong = [r for r in rows if not r["right_fraction"] >= 0.5]
    print(f"{a.phantom}: {len(rows)} verified pairs, {len(wrong)} with fewer than half of their "
          f"inliers right (within {a.tol_mm} mm)")
    for r in sorted(wrong, key=lambda r: -r["n_inliers"]):
        print(f"  {r['image1']}  {r['image2']}  {r['n_inliers']} inliers, "
              f"{100 * r['right_fraction']:.0f} % right, cameras {r['camera_distance_mm']:.1f} mm apart, "
              f"wall offset {np.round(r['offset_mm'], 1).tolist()} mm")
    if a.json:
        a.json.write_text(json.dumps({"phantom": a.phantom, "n_verified": len(rows),
                                      "n_wrong": len(wrong), "wrong": wrong}, indent=1))


if __name__ == "__main__":
    main()
