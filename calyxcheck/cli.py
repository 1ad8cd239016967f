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

    anatomies = None
    if args.anatomy:
        from .synth.external import AnatomySource

        calyces = args.calyces or []
        if len(calyces) > len(args.anatomy):
            raise SystemExit(f"calyxcheck synth: {len(calyces)} --calyces for "
                             f"{len(args.anatomy)} --anatomy")
        calyces = calyces + [None] * (len(args.anatomy) - len(calyces))
        anatomies = [AnatomySource(Path(a), c, args.space) for a, c in zip(args.anatomy, calyces)]
    cfg = synthesize(args.out, preset=args.preset, seed=args.seed, results=args.results,
                     workers=args.workers, max_frames=args.max_frames, texture=args.texture,
                     phantoms=args.phantoms, trainees=args.trainees, image_px=args.image_px,
                     realism=args.realism, anatomies=anatomies,
                     scope_radius_mm=args.scope_radius)
    print(f"cohort ready: snakemake --cores 2 --configfile {cfg}")
    return 0


def _frames(args: argparse.Namespace) -> int:
    import pyarrow.parquet as pq

    from .frames import frames_main

    out = Path(args.out)
    table = frames_main(args.video, out / "images", out / "frames.parquet", out / "mask.png",
                        {"stride": args.stride, "image_format": args.format,
                         **({} if args.max_size is None else {"max_size": args.max_size})},
                        given_mask=args.mask)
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


def _pairs(items: list[str] | None, option: str) -> dict[str, str]:
    """``VIDEO=PATH`` arguments -> {video: path}; a malformed one or a missing file is an error."""
    out = {}
    for item in items or []:
        video, sep, path = item.partition("=")
        if not sep or not video or not path:
            raise ValueError(f"{option} {item!r}: expected VIDEO=PATH")
        if not Path(path).is_file():
            raise FileNotFoundError(f"{option} {item!r}: {path} does not exist")
        out[video] = path
    return out


def _reference_file(ref: Path, name: str, stage: str) -> str:
    path = ref / name
    if not path.exists():
        raise FileNotFoundError(f"{ref}: no {name} (run `calyxcheck {stage}` into this folder first)")
    return str(path)


def _mesh_file(path: str) -> str:
    if not Path(path).is_file():
        raise FileNotFoundError(f"--mesh {path}: no such file (write it with `calyxcheck mesh`)")
    return path


def _reconstruct(args: argparse.Namespace) -> int:
    import json

    from .reconstruction import reconstruct_main

    dirs = [Path(d).resolve() for d in args.frames]
    roots = sorted({str(d.parent) for d in dirs})
    if len(roots) != 1:
        raise ValueError("the frame folders must share one parent folder (the model's image names are "
                         f"relative to it); got {', '.join(roots)}")
    for d in dirs:
        for name in ("frames.parquet", "mask.png", "images"):
            if not (d / name).exists():
                raise FileNotFoundError(f"{d}: no {name} (write it with `calyxcheck frames VIDEO --out {d}`)")
    names = [d.name for d in dirs]
    if len(set(names)) != len(names):
        raise ValueError(f"a frame folder is given twice: {' '.join(args.frames)}")
    s = reconstruct_main(names, [str(d / "frames.parquet") for d in dirs], [str(d / "mask.png") for d in dirs],
                         [str(d / "images") for d in dirs], args.intrinsics, roots[0], args.out,
                         json.loads(args.conf) if args.conf else {}, threads=args.threads,
                         em_tracks=_pairs(args.em, "--em"))
    print(f"{s['n_registered']}/{s['n_keyframes']} keyframes registered ({s['n_points']} points, "
          f"{s['reprojection_px']:.2f} px) -> {args.out}")
    return 0


def _register(args: argparse.Namespace) -> int:
    import json

    import yaml

    from .reference import register_main

    ref, mesh, em = Path(args.reference), _mesh_file(args.mesh), _pairs(args.em, "--em")
    out = Path(args.out) if args.out else ref
    manual = yaml.safe_load(Path(args.manual).read_text()) if args.manual else None
    remap = None
    if args.frames:
        remap = {"database": _reference_file(ref, "database.db", "reconstruct"),
                 "summary": _reference_file(ref, "reconstruction.json", "reconstruct"),
                 "image_root": args.frames, "num_threads": args.threads}
    r = register_main(_reference_file(ref, "sfm", "reconstruct"), mesh, str(out / "registration.json"),
                      str(out / "sfm_ct"), json.loads(args.conf) if args.conf else {}, manual=manual,
                      keyframes=_reference_file(ref, "keyframes.parquet", "reconstruct"),
                      em_tracks=em, remap=remap)
    print(f"scale {r['scale']:.4f}, fitness {r['fitness']:.3f}, RMSE {r['inlier_rmse_mm']:.3f} mm "
          f"({r['method']}) -> {out}/registration.json, {out}/sfm_ct")
    return 0


def _accuracy(args: argparse.Namespace) -> int:
    from .reference import accuracy_main

    ref, mesh = Path(args.reference), _mesh_file(args.mesh)
    em, gt = _pairs(args.em, "--em"), _pairs(args.gt, "--gt")
    registered = Path(args.registered) if args.registered else ref
    out = args.out or str(registered / "accuracy.json")
    a = accuracy_main(_reference_file(registered, "sfm_ct", "register"), mesh,
                      _reference_file(ref, "reconstruction.json", "reconstruct"),
                      _reference_file(ref, "keyframes.parquet", "reconstruct"), out,
                      em_tracks=em, gt_poses=gt,
                      registration_json=_reference_file(registered, "registration.json", "register"))
    shown = ("registered_fraction", "chamfer_mean_mm", "hausdorff99_mm", "coverage_1mm", "reprojection_px",
             "em_pose_error_mean_mm", "gt_pose_error_mean_mm")
    print(", ".join(f"{k} {a[k]:.3f}" for k in shown if k in a) + f" -> {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="calyxcheck", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write a synthetic cohort with ground truth")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--preset", choices=["tiny", "demo", "varied", "paper"], default="demo",
                   help="tiny: CI; demo: make demo; varied: the demo's size in varied anatomies "
                        "(7-13 calyces, Sampaio's pelvis types, compound calyces); paper: the "
                        "paper's experiment in varied anatomies")
    s.add_argument("--anatomy", action="append", metavar="PATH",
                   help="a phantom inside this anatomy (label volume: .nii[.gz], .nrrd, .seg.nrrd; "
                        "or a closed surface mesh: .stl, .ply, .obj) instead of a generated one; "
                        "repeat for several phantoms")
    s.add_argument("--calyces", action="append", metavar="TSV|auto",
                   help="calyx labels of the matching --anatomy: its calyx table (label, name), "
                        "or auto (centreline-tree labels; the default for a one-label volume or "
                        "a mesh)")
    s.add_argument("--space", choices=["LPS", "RAS"], default=None,
                   help="frame of a surface mesh's coordinates (default LPS, as 3D Slicer "
                        "exports)")
    s.add_argument("--scope-radius", type=float, default=None, metavar="MM",
                   help="the scope tip's radius: cameras keep it from the wall, and a calyx "
                        "narrower than it is looked into, not entered (default 1.5 for varied "
                        "and --anatomy phantoms)")
    s.add_argument("--realism", choices=["standard", "hard"], default="standard",
                   help="hard: wet-wall highlights, turbid saline, particles and bubbles, a "
                        "noisier sensor and a tower recorder's compression")
    s.add_argument("--results", default=None, help="results folder for the config (default OUT/results)")
    s.add_argument("--workers", type=int, default=None, help="render processes (default: all cores)")
    s.add_argument("--max-frames", type=int, default=None, help="cap each video (quick looks, tests)")
    s.add_argument("--texture", choices=["realistic", "dense"], default=None,
                   help="wall texture (default: the preset's, realistic)")
    s.add_argument("--phantoms", type=int, default=None, help="number of phantoms (default: the preset's)")
    s.add_argument("--trainees", type=int, default=None, help="trainees per phantom (default: the preset's)")
    s.add_argument("--image-px", type=int, default=None,
                   help="frame size, px (default: the preset's: tiny and demo 256, paper 320)")
    s.set_defaults(func=_synth)

    f = sub.add_parser("frames", help="stride-sample a video, detect the field of view, score sharpness")
    f.add_argument("video")
    f.add_argument("--out", required=True, help="frame folder (frames.parquet, mask.png, images)")
    f.add_argument("--stride", type=int, default=2)
    f.add_argument("--format", choices=["jpg", "png"], default="jpg")
    f.add_argument("--max-size", type=int, default=None,
                   help="working resolution, longest side in px: larger videos are cropped to the "
                        "field of view and resized (0: the video's own size; default: the "
                        "frames stage's, 640)")
    f.add_argument("--mask", default=None,
                   help="field-of-view mask (PNG at the video's size, white inside) to use "
                        "instead of detecting the field")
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

    r = sub.add_parser("reconstruct", help="reference videos' frames -> COLMAP model (stage 1)")
    r.add_argument("frames", nargs="+", help="frame folder of each reference video of the phantom "
                   "(`calyxcheck frames` output; the folder name is the video id; one parent folder)")
    r.add_argument("--intrinsics", required=True, help="intrinsics JSON of the scope (`calyxcheck calibrate`)")
    r.add_argument("--out", required=True, help="reference folder to write (sfm/, database.db, keyframes.parquet, "
                   "reconstruction.json)")
    r.add_argument("--conf", default=None, help="JSON object of reconstruct settings (config.yaml's reconstruct)")
    r.add_argument("--em", action="append", metavar="VIDEO=TRACK",
                   help="EM track of an EM-tracked reference video (repeat per video): position priors")
    r.add_argument("--threads", type=int, default=2)
    r.set_defaults(func=_reconstruct)

    g = sub.add_parser("register", help="SfM model -> CT mesh similarity, piecewise correction, trust checks")
    g.add_argument("reference", help="reference folder written by `calyxcheck reconstruct`")
    g.add_argument("--mesh", required=True, help="ct_mesh.ply of the phantom (`calyxcheck mesh`)")
    g.add_argument("--em", action="append", metavar="VIDEO=TRACK",
                   help="EM track of an EM-tracked reference video (repeat per video): the EM check")
    g.add_argument("--manual", default=None,
                   help="YAML/JSON manual initial transform: {matrix: 4x4} or {landmarks: {sfm: [[x,y,z],...], "
                        "ct: [...]}} (>= 3 pairs); overrides the automatic initialisation")
    g.add_argument("--frames", default=None, help="the frame folders' parent: allows a new mapping of the "
                   "database when a check refuses the model (register.remap_attempts)")
    g.add_argument("--out", default=None, help="folder for registration.json and sfm_ct/ (default: REFERENCE)")
    g.add_argument("--conf", default=None, help="JSON object of register settings (config.yaml's register)")
    g.add_argument("--threads", type=int, default=2, help="threads of a new mapping")
    g.set_defaults(func=_register)

    a = sub.add_parser("accuracy", help="registered reference model -> accuracy.json")
    a.add_argument("reference", help="reference folder after `calyxcheck register`")
    a.add_argument("--mesh", required=True, help="ct_mesh.ply of the phantom")
    a.add_argument("--em", action="append", metavar="VIDEO=TRACK", help="EM track of a reference video (repeat)")
    a.add_argument("--gt", action="append", metavar="VIDEO=POSES", help="ground-truth poses parquet (synthetic)")
    a.add_argument("--registered", default=None,
                   help="folder of registration.json and sfm_ct/ (register's --out; default: REFERENCE)")
    a.add_argument("--out", default=None, help="accuracy JSON to write (default: REGISTERED/accuracy.json)")
    a.set_defaults(func=_accuracy)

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
