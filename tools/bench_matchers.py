"""LightGlue vs nn-ratio on the image pairs of one ALIKED reference (issue 7; not CI).

A finished reference built with ``features: aliked`` (either matcher) holds every keyframe's
ALIKED keypoints and descriptors in its ``database.db`` (a SIFT reference gives the nn-ratio
row alone, as a baseline). This rebuilds the reference's image
pairs as ``reconstruct`` made them (sequential neighbours + VLAD retrieval, with the settings in
its ``reconstruction.json``; the count is checked against it), draws a random sample, and
matches and verifies each sampled pair with both matchers, as ``reconstruct`` does
(:func:`calyxcheck.reconstruction.match_pairs`: OpenCV's USAC essential matrix on undistorted
points). It prints per matcher: the verified fraction (>= ``min_inliers`` inliers), inliers
per verified pair, milliseconds per pair with ``--threads`` workers, and, with synthetic ground
truth, the error of the verified relative poses: rotation (median, fraction over 5 degrees) and
translation direction (median, on the pairs at least 1 mm apart). So the matchers can be compared on the reference's
own pairs at a fraction of the cost of mapping with LightGlue on the CPU.

    .venv/bin/python tools/bench_matchers.py /tmp/cmp/aliked-nn/results/reference/phantom-A \\
        --ground-truth data/demo/ground_truth --pairs 400 --threads 2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, see environment-notes.md)
import numpy as np
import pyarrow.parquet as pq

from calyxcheck.camera import Camera, qt_to_pose
from calyxcheck.features import Features, decode_descriptors, make_conf, make_matcher
from calyxcheck.localization import open_database_readonly
from calyxcheck.reconstruction import make_pairs, match_pairs
from calyxcheck.retrieval import Vocabulary


def load_features(ref: Path, camera: Camera, ftype: str) -> tuple[list[dict], list[Features]]:
    """Keyframe rows (keyframes.parquet order: reconstruct's order) and their features."""
    rows = pq.read_table(ref / "keyframes.parquet").to_pylist()
    ids, read_kp, read_desc, close = open_database_readonly(ref / "database.db")
    feats = []
    try:
        for r in rows:
            iid = ids[r["name"]]
            kp = read_kp(iid)
            f = Features(np.ascontiguousarray(kp[:, :2] - 0.5, np.float32),   # COLMAP -> OpenCV px
                         np.ascontiguousarray(kp[:, 2], np.float32),
                         np.array(decode_descriptors(read_desc(iid), ftype)))   # writable
            f.image_size = (camera.width, camera.height)
            feats.append(f)
    finally:
        close()
    return rows, feats


def gt_poses(gt_dir: Path, videos: set[str]) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    out = {}
    for v in videos:
        tab = pq.read_table(gt_dir / "poses" / f"{v}.parquet")
        qt = np.stack([tab[c].to_numpy() for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")], axis=1)
        R, t = qt_to_pose(qt)
        for f, Ri, ti in zip(tab["frame"].to_numpy(), R, t):
            out[(v, int(f))] = (Ri, ti)
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("reference", type=Path, help="results/reference/<phantom> of an ALIKED reference")
    ap.add_argument("--intrinsics", type=Path, default=None,
                    help="intrinsics JSON (default: the only one under RESULTS/calibration/)")
    ap.add_argument("--ground-truth", type=Path, default=None, help="synthetic ground-truth folder")
    ap.add_argument("--pairs", type=int, default=400, help="pairs sampled from the reference's")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    ref = args.reference
    summary = json.loads((ref / "reconstruction.json").read_text())
    conf = summary["conf"]
    ftype = conf["features"]["type"]
    # LightGlue needs ALIKED's features; a SIFT reference gives the nn-ratio baseline alone
    matchers = ("nn-ratio", "lightglue") if ftype == "aliked" else ("nn-ratio",)
    results = ref.parents[1]
    intr = args.intrinsics or next(iter(sorted((results / "calibration").glob("*/intrinsics.json"))), None)
    if intr is None:
        print(f"{results}/calibration: no intrinsics.json; pass --intrinsics", file=sys.stderr)
        return 1
    camera = Camera.load(intr)
    rows, feats = load_features(ref, camera, ftype)
    vocab = Vocabulary.train([f.descriptors for f in feats], k=conf["vocabulary_size"], seed=conf["seed"])
    vlad = np.stack([vocab.vlad(f.descriptors) for f in feats])
    pairs = make_pairs([r["video_id"] for r in rows], conf, vlad)
    if len(pairs) != summary["n_pairs"]:
        print(f"warning: {len(pairs)} pairs rebuilt, the reference had {summary['n_pairs']}",
              file=sys.stderr)
    rng = np.random.default_rng(args.seed)
    sample = [pairs[k] for k in sorted(rng.choice(len(pairs), min(args.pairs, len(pairs)), replace=False))]
    truth = gt_poses(args.ground_truth, {r["video_id"] for r in rows}) if args.ground_truth else None

    print(f"{ref}: {len(rows)} keyframes, {len(pairs)} pairs, {len(sample)} sampled, "
          f"{args.threads} thread(s)")
    print(f"{'matcher':<10}{'ms/pair':>8}{'matched':>8}{'verified':>9}{'inliers med':>12}"
          f"{'p10':>5}{'rot med deg':>12}{'rot > 5':>8}{'dir med deg':>12}{'n dir':>6}")
    for name in matchers:
        fconf = make_conf({**conf["features"], "matcher": name})
        matcher = make_matcher(fconf)
        t0 = time.perf_counter()
        out = list(match_pairs(feats, sample, matcher, camera, conf, workers=args.threads))
        ms = 1000 * (time.perf_counter() - t0) / len(sample)
        n_matched = sum(len(m) >= conf["min_matches"] for m, _ in out)
        inl, rot, dirs = [], [], []
        for (i, j), (m, (mask, E, R, t)) in zip(sample, out):
            if mask.sum() < conf["min_inliers"]:
                continue
            inl.append(int(mask.sum()))
            if truth is not None:
                Ri, ti = truth[(rows[i]["video_id"], rows[i]["frame"])]
                Rj, tj = truth[(rows[j]["video_id"], rows[j]["frame"])]
                R_gt = Rj @ Ri.T                        # cam_j from cam_i
                t_gt = tj - R_gt @ ti
                rot.append(float(np.degrees(np.linalg.norm(cv2.Rodrigues(R.T @ R_gt)[0]))))
                # a direction only over a baseline that defines one (>= 1 mm; sequential
                # keyframes are ~0.1-0.5 mm apart at ~10 mm depth)
                if np.linalg.norm(t_gt) >= 1.0:
                    dirs.append(_angle_deg(np.ravel(t), t_gt))
        bad = float(np.mean(np.array(rot) > 5)) if rot else float("nan")
        med = (lambda x: float(np.median(x)) if x else float("nan"))
        print(f"{name:<10}{ms:>8.0f}{n_matched / len(sample):>8.3f}{len(inl) / len(sample):>9.3f}"
              f"{med(inl):>12.0f}{(np.percentile(inl, 10) if inl else float('nan')):>5.0f}"
              f"{med(rot):>12.2f}{bad:>8.3f}{med(dirs):>12.2f}{len(dirs):>6}", flush=True)
    print("(matched: >= min_matches matches; verified: >= min_inliers essential-matrix inliers; "
          "rot: the verified relative rotation's error against the truth, rot > 5: the fraction over "
          "5 degrees; dir: the translation direction's error, on the n dir pairs >= 1 mm apart)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
