"""Automatic registration on real SfM over several synthetic cohorts (issue 3; not CI).

For each seed, a synthetic cohort is generated and the workflow's stage 1 runs on it
(frames, calibration, mesh, reference SfM, automatic CT registration, accuracy:
``snakemake reference``). The registration counts as a success when the registered
reference cameras are within ``--max-error-mm`` of their ground truth (mean, CT frame, no
fitting) and at most ``--max-far-fraction`` of them more than 3 mm off (a misplaced stretch of
one video hides in a small mean). Prints one line per phantom and the counts (right; refused,
which a lab sees; accepted although wrong, which it does not; seeds with every phantom right,
the issue's measure); with ``--json`` also writes the rows.

    .venv/bin/python tools/bench_reference_seeds.py --out /tmp/seeds --seeds 0-9 [--preset demo] [--trainees 0]

A seed's folders are kept (``OUT/seed-N/data``, ``OUT/seed-N/results``) and a finished seed is
not recomputed, so the script can be stopped and restarted. With ``--trainees 0`` a demo seed
takes ~11 min on two cores with the stage-1 defaults of issue 30 (~3 min to render, 3-4 min of
stage 1 per phantom, more where ``register`` maps a database again).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from calyxcheck.synth import parse_seeds

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def stage1_time(results: Path, phantom: str) -> dict:
    """Stage-1 seconds of one phantom (the reconstruct and register jobs' Snakemake benchmarks),
    its reference frames, minutes per 2000 of them, and the mapper seeds reconstruct tried."""
    import csv

    secs = 0.0
    for rule in ("reconstruct", "register"):
        path = results / "benchmarks" / rule / f"{phantom}.tsv"
        if path.is_file():
            with open(path, newline="") as fh:
                secs += float(list(csv.DictReader(fh, delimiter="\t"))[-1]["s"])
    rec = json.loads((results / "reference" / phantom / "reconstruction.json").read_text())
    frames = int(rec.get("n_frames", rec["n_keyframes"]))
    return {"stage1_s": secs, "n_reference_frames": frames,
            "stage1_min_per_2000": secs / 60 * 2000 / max(frames, 1),
            "mapping_seeds": rec.get("mapping", {}).get("seeds", [])}


def run_seed(out: Path, seed: int, preset: str, cores: int, trainees: int | None = None,
             phantoms: int | None = None, image_px: int | None = None) -> list[dict]:
    """Stage 1 of one synthetic cohort; one dict per phantom (its accuracy.json + timing).
    ``trainees``: trainee videos per phantom (None: the preset's; stage 1 needs none, and the
    phantoms and reference videos are the same whatever the count); ``phantoms``: phantoms per
    cohort (None: the preset's); ``image_px``: frame size, px (None: the preset's)."""
    root = out / f"seed-{seed}"
    data, results = root / "data", root / "results"
    if not (data / "config.yaml").is_file():
        extra = [] if trainees is None else ["--trainees", str(trainees)]
        extra += [] if phantoms is None else ["--phantoms", str(phantoms)]
        extra += [] if image_px is None else ["--image-px", str(image_px)]
        subprocess.run([str(BIN / "calyxcheck"), "synth", "--preset", preset, "--seed", str(seed),
                        "--out", str(data), "--results", str(results), *extra], check=True)
    t0 = time.perf_counter()
    proc = subprocess.run([str(BIN / "snakemake"), "reference", "--snakefile",
                           str(REPO / "Snakefile"), "-d", str(root / "work"), "--cores", str(cores),
                           "--keep-going", "--configfile", str(data / "config.yaml")],
                          capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    rows = []
    for acc in sorted((results / "reference").glob("*/accuracy.json")):
        rows.append({"seed": seed, "phantom": acc.parent.name, "wall_s": wall,
                     **json.loads(acc.read_text()), **stage1_time(results, acc.parent.name)})
    if proc.returncode != 0:
        failed = sorted(p.parent.name for p in (results / "reference").glob("*/ct_mesh.ply")
                        if not (p.parent / "accuracy.json").is_file())
        for phantom in failed:
            logs = sorted((results / "logs").glob(f"*/{phantom}.log"))
            last = [line for p in logs for line in p.read_text().splitlines()
                    if "failed" in line or "Error" in line][-1:] or ["see the logs"]
            rows.append({"seed": seed, "phantom": phantom, "wall_s": wall, "error": last[0]})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the cohorts and results")
    ap.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 1,4,7")
    ap.add_argument("--preset", default="demo", choices=["tiny", "demo", "varied", "paper"])
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--phantoms", type=int, default=None,
                    help="phantoms per cohort (default: the preset's)")
    ap.add_argument("--trainees", type=int, default=None,
                    help="trainee videos per phantom in a new cohort (default: the preset's); "
                         "0 renders no trainee video, which stage 1 does not read (demo seed 5: "
                         "7255 of 10 978 frames)")
    ap.add_argument("--image-px", type=int, default=None,
                    help="frame size of a new cohort, px (default: the preset's; demo 256, "
                         "paper 320): --preset demo --image-px 320 is issue 30's stage-1 time "
                         "target")
    ap.add_argument("--max-error-mm", type=float, default=2.0)
    ap.add_argument("--max-far-fraction", type=float, default=0.02,
                    help="and at most this share of the cameras more than 3 mm off (the EM "
                         "check's bound)")
    ap.add_argument("--json", type=Path, help="write every row here too")
    args = ap.parse_args()

    rows = []
    print(f"{'seed':>4} {'phantom':<12} {'reg.frac':>8} {'chamfer':>8} {'haus99':>7} "
          f"{'gt mean':>8} {'gt >3mm':>8} {'EM mean':>8} {'min/2000':>8}  result")
    for seed in parse_seeds(args.seeds):
        for r in run_seed(args.out, seed, args.preset, args.cores, args.trainees, args.phantoms,
                          args.image_px):
            rows.append(r)
            if "error" in r:
                print(f"{seed:>4} {r['phantom']:<12} {'':>8} {'':>8} {'':>7} {'':>8} {'':>8} {'':>8} "
                      f"{r['wall_s']:>7.0f}  FAILED: {r['error']}", flush=True)
                continue
            # right: the mean within the bound, and no misplaced stretch hiding in it
            ok = (r.get("gt_pose_error_mean_mm", float("inf")) <= args.max_error_mm
                  and r.get("gt_pose_error_far_fraction", float("inf")) <= args.max_far_fraction)
            r["success"] = ok
            # right at the first mapping: right, with one mapper seed and no remap by register
            r["first_mapping"] = ok and not r.get("remapped") and len(r.get("mapping_seeds") or [0]) == 1
            print(f"{seed:>4} {r['phantom']:<12} {r['registered_fraction']:>8.3f} "
                  f"{r['chamfer_mean_mm']:>8.3f} {r['hausdorff99_mm']:>7.2f} "
                  f"{r.get('gt_pose_error_mean_mm', float('nan')):>8.3f} "
                  f"{r.get('gt_pose_error_far_fraction', float('nan')):>8.3f} "
                  f"{r.get('em_pose_error_mean_mm', float('nan')):>8.3f} "
                  f"{r.get('stage1_min_per_2000', float('nan')):>8.1f}  "
                  f"{'ok' if ok else 'FAILED'}"
                  + (f" (mapped again, seed {r['remapped']['seed']})" if r.get("remapped") else ""),
                  flush=True)
    n_ok = sum(bool(r.get("success")) for r in rows)
    n_first = sum(bool(r.get("first_mapping")) for r in rows)
    per_2000 = sorted(r["stage1_min_per_2000"] for r in rows if "stage1_min_per_2000" in r)
    n_failed = sum("error" in r for r in rows)
    print(f"automatic registration right (mean <= {args.max_error_mm} mm, <= "
          f"{100 * args.max_far_fraction:g} % > 3 mm): {n_ok} of {len(rows)} "
          f"reference models; {n_failed} refused (a job failed: the trust checks or an "
          f"earlier step), {len(rows) - n_ok - n_failed} accepted although wrong (silent)")
    print(f"right at the first mapping (one mapper seed, no remap): {n_first} of {len(rows)}")
    if per_2000:
        print(f"stage 1 (reconstruct + register) per 2000 reference frames: median "
              f"{per_2000[len(per_2000) // 2]:.1f} min, max {per_2000[-1]:.1f} min")
    by_seed: dict[int, bool] = {}
    for r in rows:
        by_seed[r["seed"]] = by_seed.get(r["seed"], True) and bool(r.get("success"))
    print(f"seeds with every phantom's registration right: {sum(by_seed.values())} of {len(by_seed)}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if rows and n_ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
