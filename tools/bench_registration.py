"""Success rate and accuracy of automatic registration over many synthetic phantoms (not CI).

For each seed: a phantom, an honestly simulated SfM cloud (calyxcheck.synth.sfm_cloud), a random
similarity; automatic registration must bring the clean points back within ``--max-error-mm``
(mean) and the scale within 1 %. Prints one line per seed and the success count.

    .venv/bin/python tools/bench_registration.py --seeds 0-9 [--set use_fpfh=false ...]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

from calyxcheck.registration import RegistrationError, register_to_mesh, similarity_parts
from calyxcheck.synth import parse_seeds
from calyxcheck.synth.anatomy import AnatomyParams
from calyxcheck.synth.sfm_cloud import TINY, make_case, point_error_mm

logger = logging.getLogger("bench_registration")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,3,5-7")
    ap.add_argument("--max-error-mm", type=float, default=0.5)
    ap.add_argument("--noise-mm", type=float, default=0.2, help="SfM point noise (std per axis)")
    ap.add_argument("--outliers", type=float, default=0.04, help="outlier fraction")
    ap.add_argument("--poses", type=int, default=150, help="camera poses that see the wall")
    ap.add_argument("--full-anatomy", action="store_true",
                    help="the generator's default anatomy (5-9 minor calyces) instead of 4")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                    help="registration setting override, e.g. use_fpfh=false")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    conf = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    ok = 0
    seeds = parse_seeds(args.seeds)
    for seed in seeds:
        ph, clean, sfm, T_true = make_case(
            seed, AnatomyParams() if args.full_anatomy else TINY, args.noise_mm, args.outliers,
            args.poses)
        s_true = similarity_parts(T_true)[0]
        t0 = time.perf_counter()
        try:
            res = register_to_mesh(sfm, ph.wall.vertices, ph.wall.faces, conf, seed=seed)
        except RegistrationError as exc:
            logger.info("seed %d: FAILED (%s) in %.1f s", seed, exc, time.perf_counter() - t0)
            continue
        err = point_error_mm(res["ct_from_sfm"], T_true, clean)
        scale_err = res["scale"] / s_true - 1.0
        good = err.mean() <= args.max_error_mm and abs(scale_err) <= 0.01
        ok += good
        logger.info("seed %d: %s  error mean %.3f max %.3f mm  scale %+.3f %%  fitness %.3f  "
                    "rmse %.3f mm  outside %.3f  score %.3f  %d points  from %s  %.1f s", seed,
                    "ok  " if good else "BAD ", err.mean(), err.max(), 100 * scale_err,
                    res["fitness"], res["inlier_rmse_mm"], res["outside_fraction"], res["score"],
                    res["n_points"], res["initialisation"], time.perf_counter() - t0)
    logger.info("%d / %d seeds registered", ok, len(seeds))
    return 0 if ok == len(seeds) else 1


if __name__ == "__main__":
    sys.exit(main())
