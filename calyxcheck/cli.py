"""``calyxcheck`` command line: the synthetic cohort generator and one subcommand per stage.

Each stage subcommand takes explicit paths, so a stage can be run or debugged without
Snakemake; the workflow's scripts call the same library functions.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path


def _synth(args: argparse.Namespace) -> int:
    from .synth.cohort import synthesize

    cfg = synthesize(args.out, preset=args.preset, seed=args.seed, results=args.results,
                     workers=args.workers, max_frames=args.max_frames, texture=args.texture)
    print(f"cohort ready: snakemake --cores 2 --configfile {cfg}")
    return 0


def _frames(args: argparse.Namespace) -> int:
    import pyarrow.parquet as pq

    from .frames import main

    out = Path(args.out)
    table = main(args.video, out / "images", out / "frames.parquet", out / "mask.png",
                 {"stride": args.stride, "image_format": args.format})
    print(f"{pq.read_metadata(table).num_rows} frames -> {out}/images, {out}/frames.parquet, {out}/mask.png")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    import yaml

    from .calibration import calibrate_charuco, write_intrinsics
    from .synth.charuco import BOARD_DEFAULT

    board = yaml.safe_load(Path(args.board).read_text()) if args.board else dict(BOARD_DEFAULT)
    camera, report = calibrate_charuco(Path(args.images), board, min_views=args.min_views,
                                       max_rms_px=args.max_rms)
    write_intrinsics(Path(args.out), camera, report)
    print(f"fx={camera.fx:.2f} fy={camera.fy:.2f} rms={report['rms_px']:.3f} px "
          f"({report['n_views_used']} views) -> {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="calyxcheck", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write a synthetic cohort with ground truth")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--preset", choices=["tiny", "demo", "paper"], default="demo")
    s.add_argument("--results", default=None, help="results folder for the config (default OUT/results)")
    s.add_argument("--workers", type=int, default=None, help="render processes (default: all cores)")
    s.add_argument("--max-frames", type=int, default=None, help="cap each video (quick looks, tests)")
    s.add_argument("--texture", choices=["realistic", "dense"], default=None,
                   help="wall texture (default: the preset's, realistic)")
    s.set_defaults(func=_synth)

    f = sub.add_parser("frames", help="stride-sample a video, detect the field stop, score sharpness")
    f.add_argument("video")
    f.add_argument("--out", required=True, help="frame folder (frames.parquet, mask.png, images)")
    f.add_argument("--stride", type=int, default=2)
    f.add_argument("--format", choices=["jpg", "png"], default="jpg")
    f.set_defaults(func=_frames)

    # stages whose module defines its own add_arguments(parser) and run(args)
    from . import cohort, localization, segmentation, visibility, visitation

    for name, module, help_text in (
            ("mesh", segmentation, "CT label volume -> labelled triangle mesh (mm)"),
            ("localize", localization, "query video frames -> poses against a reference (stage 2a)"),
            ("visibility", visibility, "poses -> CT mesh vertices seen per frame (Embree)"),
            ("visitation", visitation, "seen vertices -> score, dwell and visited per calyx"),
            ("cohort", cohort, "per-video results -> cohort DuckDB; print its views")):
        stage = sub.add_parser(name, help=help_text)
        module.add_arguments(stage)
        stage.set_defaults(func=module.run)

    c = sub.add_parser("calibrate", help="ChArUco images -> intrinsics.json")
    c.add_argument("images", help="folder of calibration images")
    c.add_argument("--out", required=True, help="intrinsics JSON to write")
    c.add_argument("--board", default=None, help="YAML board description (default: the synthetic board)")
    c.add_argument("--min-views", type=int, default=8)
    c.add_argument("--max-rms", type=float, default=1.0)
    c.set_defaults(func=_calibrate)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        # one clear line for the user; tracebacks only with --verbose
        if args.verbose:
            raise
        print(f"calyxcheck {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
