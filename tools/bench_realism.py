"""Which effect of the ``hard`` realism level breaks stage 1's two-view geometry (not CI).

Renders frames of one reference video of a generated cohort again, each time with the hard
level's effects (:data:`calyxcheck.synth.saline.HARD_EFFECTS`) switched one at a time: the
standard level, the hard level, the hard level without each effect, and the standard level with
each effect alone. For every configuration it runs stage 1's own SIFT extraction, matching and
essential-matrix verification (``reconstruct``'s defaults) on pairs of frames 4, 8 and 16
apart (the strided mapping's keyframe spacing is 4) and prints the share of pairs that verify
with at least ``min_inliers`` inliers, per spacing, and the median inliers per pair. The frames
are the video's own: same poses, the same noise stream, so ``hard`` reproduces its frames.

    .venv/bin/python tools/bench_realism.py /tmp/anat/hard-102/data --video phantom-A_ref1
    .venv/bin/python tools/bench_realism.py COHORT --features '{"first_octave": 0}' --blur 0.8

``--features`` overrides the feature conf (as ``reconstruct.features`` in the config) and
``--blur`` smooths each grey frame (Gaussian, sigma in px) before extraction, an experiment
that is not a pipeline setting. Figures are printed, never asserted; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2  # before pycolmap (see environment-notes.md)
import numpy as np
import pyarrow.parquet as pq

from calyxcheck.camera import Camera, camera_center, qt_to_pose
from calyxcheck.features import make_conf, make_extractor, make_matcher
from calyxcheck.reconstruction import DEFAULT_CONF as RECON_CONF
from calyxcheck.reconstruction import match_pairs
from calyxcheck.synth.cohort import PRESETS
from calyxcheck.synth.phantom import build_phantom
from calyxcheck.synth.render import Scene, render_frame
from calyxcheck.synth.saline import FRAME_EFFECTS, HARD_EFFECTS, OPTICS_EFFECTS, Medium, Optics
from calyxcheck.synth.texture import WallTexture
from calyxcheck.tables import QT_COLUMNS

OFFSETS = (4, 8, 16)


def configurations() -> dict[str, frozenset]:
    """Name -> the hard effects on: standard, hard, hard without each, standard with each."""
    out = {"standard": frozenset(), "hard": frozenset(HARD_EFFECTS)}
    out.update({f"hard without {e}": frozenset(HARD_EFFECTS) - {e} for e in HARD_EFFECTS})
    out.update({f"standard with {e}": frozenset({e}) for e in HARD_EFFECTS})
    return out


def load_video(cohort: Path, summary: dict, video: str):
    """The phantom of ``video`` rebuilt, its seed, its poses (R (n, 3, 3), t (n, 3) mm);
    ``summary``: the cohort's ``ground_truth/cohort.json``."""
    if video not in summary["videos"]:
        raise SystemExit(f"{cohort}: no video {video!r} in ground_truth/cohort.json")
    pid = summary["videos"][video]["phantom_id"]
    ph_info = summary["phantoms"][pid]
    if ph_info.get("family") == "external":
        raise SystemExit(f"{cohort}: {pid} is an external anatomy; this tool rebuilds generated ones")
    ph = build_phantom(int(ph_info["seed"]), PRESETS[summary["preset"]].anatomy)
    t = pq.read_table(cohort / "ground_truth" / "poses" / f"{video}.parquet")
    qt = np.stack([t[c].to_numpy() for c in QT_COLUMNS], axis=1)
    R, tt = qt_to_pose(qt)
    return ph, int(ph_info["seed"]), R, tt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cohort", type=Path, help="a generated cohort's data folder (calyxcheck synth --out)")
    ap.add_argument("--video", default=None, help="a reference video (default: the first)")
    ap.add_argument("--anchors", type=int, default=36, help="pairs per spacing, spread over the video")
    ap.add_argument("--configs", default=None,
                    help="comma-separated configuration names (default: all; see --list)")
    ap.add_argument("--list", action="store_true", help="list the configurations and exit")
    ap.add_argument("--features", default="{}", help="feature conf overrides, JSON")
    ap.add_argument("--blur", type=float, default=0.0, help="Gaussian sigma (px) before extraction")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    confs = configurations()
    if args.list:
        print("\n".join(confs))
        return 0
    names = list(confs) if args.configs is None else [c.strip() for c in args.configs.split(",")]
    unknown = [n for n in names if n not in confs]
    if unknown:
        raise SystemExit(f"unknown configurations {unknown}; --list shows them")
    summary = json.loads((args.cohort / "ground_truth" / "cohort.json").read_text())
    video = args.video or next(v for v, d in summary["videos"].items() if d["role"] == "reference")
    ph, seed, R, t = load_video(args.cohort, summary, video)
    camera = Camera.endoscope(int(summary["image_px"]))
    lo, hi = ph.anatomy.bbox()
    texture = WallTexture.bake(seed, lo, hi, summary["texture"])
    optics = Optics.draw(seed)
    video_seed = int(summary["videos"][video]["seed"])
    medium = Medium.draw(video_seed, lo, hi, camera_center(R, t))
    stones = ph.stones if len(ph.stones.faces) else None
    n = len(R)
    anchors = np.linspace(max(OFFSETS), n - 1 - max(OFFSETS), args.anchors).astype(int)
    frames = sorted({int(a + o) for a in anchors for o in (0,) + OFFSETS})
    index = {f: k for k, f in enumerate(frames)}
    pairs = [(index[int(a)], index[int(a + o)]) for a in anchors for o in OFFSETS]
    fconf = make_conf(json.loads(args.features))
    extract, matcher = make_extractor(fconf), make_matcher(fconf)
    verify = {"min_matches": RECON_CONF["min_matches"], "ransac_px": RECON_CONF["ransac_px"]}
    min_inliers = int(RECON_CONF["min_inliers"])
    field = cv2.erode(camera.field_mask().astype(np.uint8) * 255, np.ones((9, 9), np.uint8))
    print(f"{video} of {args.cohort} ({summary['preset']} seed {summary['seed']}, {camera.width} px): "
          f"{len(frames)} frames, {len(pairs)} pairs {OFFSETS[0]}-{OFFSETS[-1]} frames apart; "
          f"features {json.dumps(json.loads(args.features))}, blur {args.blur} px")
    head = " ".join(f"{'@' + str(o):>5s}" for o in OFFSETS)
    print(f"{'configuration':30s} {'kp/frame':>8s} {'verified':>8s} {head} {'inliers':>7s} {'s':>5s}")
    rows = []
    for name in names:
        on = confs[name]
        t0 = time.perf_counter()
        scene = Scene(ph.wall, stones, texture, optics.only(on) if on & set(OPTICS_EFFECTS) else None)
        feats = []
        for f in frames:
            img = render_frame(scene, camera, R[f], t[f], np.random.default_rng([video_seed, f]),
                               prev_pose=(R[f - 1], t[f - 1]) if f > 0 else None,
                               realism="hard" if on else "standard", medium=medium, frame_index=f,
                               effects=on & set(FRAME_EFFECTS)).image
            grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            if args.blur > 0:
                grey = cv2.GaussianBlur(grey, (0, 0), args.blur)
            feats.append(extract(grey, field))
        res = list(match_pairs(feats, pairs, matcher, camera, verify))
        inliers = np.array([int(v[0].sum()) for _, v in res])
        ok = inliers >= min_inliers
        per = [float(ok[k::len(OFFSETS)].mean()) for k in range(len(OFFSETS))]
        row = dict(configuration=name, effects=sorted(on), keypoints=float(np.mean([len(f.keypoints) for f in feats])),
                   verified=float(ok.mean()), verified_by_offset=dict(zip(map(str, OFFSETS), per)),
                   median_inliers=float(np.median(inliers)), seconds=time.perf_counter() - t0)
        rows.append(row)
        print(f"{name:30s} {row['keypoints']:8.0f} {row['verified']:8.2f} "
              + " ".join(f"{p:5.2f}" for p in per) + f" {row['median_inliers']:7.0f} {row['seconds']:5.0f}",
              flush=True)
    if args.json:
        args.json.write_text(json.dumps(dict(cohort=str(args.cohort), video=video, features=json.loads(args.features),
                                             blur_px=args.blur, rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
