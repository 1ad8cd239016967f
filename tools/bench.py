"""The project's benchmark (``make bench``; not CI): one fixed-seed cohort, end to end.

1. ``calyxcheck synth --preset demo --seed SEED`` into ``OUT/data`` (timed: the generator is part
   of a newcomer's wait), unless it is there already;
2. the whole workflow on it (``snakemake --cores CORES``), timed;
3. per step, from the jobs' Snakemake benchmarks: seconds, frames per second and peak RSS;
   stage 1 seconds per 2000 reference frames, stage 2 seconds per 1000 query frames;
4. stage 2 again in this process (``tools/bench_stage2.py``'s ``run_video``), ``--repeat``
   times, medians: localize / visibility / visitation ms per frame, visibility Mrays/s, and the
   scaling at 250 / 500 / 1000 query frames (the first N frames of the query videos in turn);
5. the accuracy figures of the same run (each reference's ``accuracy.json``, the
   ``evaluation/summary.json`` of the queries).

Prints one table and writes everything to ``--json`` (default ``bench.json``). Machines here
are shared: run it alone, quote medians and compare ratios on the same machine.

    .venv/bin/python tools/bench.py --out bench --seed 7 --cores 2 --json bench.json
"""

from __future__ import annotations

import argparse
import csv
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
STAGE1 = ("reconstruct", "register")
STAGE2 = ("localize", "visibility")


def _benchmarks(results: Path) -> dict[str, dict[str, dict]]:
    """rule -> wildcard -> {s, max_rss MB} from Snakemake's benchmark TSVs (last row)."""
    out: dict[str, dict[str, dict]] = {}
    for tsv in sorted((results / "benchmarks").glob("*/*.tsv")):
        with open(tsv, newline="") as fh:
            rows = list(csv.DictReader(fh, delimiter="\t"))
        if rows:
            rss = rows[-1].get("max_rss", "")
            out.setdefault(tsv.parent.name, {})[tsv.stem] = {
                "s": float(rows[-1]["s"]), "max_rss_mb": float(rss) if rss not in ("", "-", "NA") else None}
    return out


def _n_frames(results: Path, video: str) -> int:
    return pq.read_metadata(results / "frames" / video / "frames.parquet").num_rows


def _sheet(data: Path) -> list[dict]:
    with open(data / "videos.tsv", newline="") as fh:
        return list(csv.DictReader(fh, delimiter="\t"))


def workflow_figures(data: Path, results: Path) -> dict:
    """Per-step seconds, frames/s and peak RSS, and the per-2000 / per-1000 frame figures."""
    bench = _benchmarks(results)
    sheet = _sheet(data)
    refs = {r["phantom_id"]: [] for r in sheet}
    for r in sheet:
        if r["role"] == "reference":
            refs[r["phantom_id"]].append(r["video_id"])
    queries = [r["video_id"] for r in sheet if r["role"] == "query" and (results / "poses" / f"{r['video_id']}.parquet").is_file()]
    frames_of = {v: _n_frames(results, v) for v in (*[v for vs in refs.values() for v in vs], *queries)
                 if (results / "frames" / v / "frames.parquet").is_file()}
    steps = {}
    for rule, jobs in bench.items():
        if rule in STAGE1:
            n = sum(frames_of.get(v, 0) for p in jobs for v in refs.get(p, []))
        elif rule in ("frames", *STAGE2):
            n = sum(frames_of.get(v, 0) for v in jobs)
        else:
            n = 0
        s = sum(j["s"] for j in jobs.values())
        rss = [j["max_rss_mb"] for j in jobs.values() if j["max_rss_mb"] is not None]
        steps[rule] = {"jobs": len(jobs), "s": round(s, 1), "frames": n,
                       "frames_per_s": round(n / s, 1) if n and s else None,
                       "peak_rss_mb": max(rss) if rss else None}
    stage1 = {}
    for p, vs in refs.items():
        n = sum(frames_of.get(v, 0) for v in vs)
        s = sum(bench.get(rule, {}).get(p, {}).get("s", 0.0) for rule in STAGE1)
        if n and s:
            stage1[p] = {"frames": n, "s": round(s, 1), "s_per_2000_frames": round(2000 * s / n, 1)}
    n2 = sum(frames_of.get(v, 0) for v in queries)
    s2 = sum(bench.get(rule, {}).get(v, {}).get("s", 0.0) for rule in STAGE2 for v in queries)
    return {"steps": steps, "stage1": stage1,
            "stage2": {"frames": n2, "s": round(s2, 1),
                       "s_per_1000_frames": round(1000 * s2 / n2, 1) if n2 else None},
            "peak_rss_mb": max((x["peak_rss_mb"] or 0) for x in steps.values()) if steps else None}


def stage2_figures(data: Path, results: Path, repeat: int, threads: int) -> dict:
    """Stage 2 in this process, medians of ``repeat`` runs: per video and pooled, the scaling at
    250 / 500 / 1000 frames, and the visibility ray rate."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))   # its sibling bench_stage2.py
    import cv2  # before pycolmap (see environment-notes.md)
    from bench_stage2 import run_video

    from calyxcheck.localization import make_conf
    from calyxcheck.visibility import DEFAULT_CONF as VIS_CONF
    from calyxcheck.visibility import grid_pixels

    queries = [r["video_id"] for r in _sheet(data) if r["role"] == "query"
               and (results / "poses" / f"{r['video_id']}.parquet").is_file()]
    intr = next(iter(sorted((results / "calibration").glob("*/intrinsics.json"))))
    conf = make_conf(None)
    cache: dict = {}
    gt = data / "ground_truth" if (data / "ground_truth").is_dir() else None

    def pooled(max_total: int | None) -> dict:
        runs = []
        for _ in range(repeat):
            left, rows = max_total, []
            for v in queries:
                if left is not None and left <= 0:
                    break
                rows.append(run_video(results, v, intr, conf, threads, None, gt, cache, left))
                if left is not None:
                    left -= rows[-1]["frames"]
            n = sum(r["frames"] for r in rows)
            runs.append({"frames": n, **{k: sum(r[k] * r["frames"] for r in rows) / n
                                         for k in ("localize_ms", "visibility_ms", "visitation_ms",
                                                   "features_ms", "matching_ms", "pnp_ms")},
                         "localized": sum(r["localized"] * r["frames"] for r in rows) / n,
                         "err_mean_mm": (sum(r["err_mean"] * r["frames"] for r in rows) / n
                                         if all("err_mean" in r for r in rows) else None)})
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0] if runs[0][k] is not None}
        med["s_per_1000_frames"] = med["localize_ms"] + med["visibility_ms"] + med["visitation_ms"]
        return {k: round(v, 3) for k, v in med.items()}

    out = {"repeat": repeat, "threads": threads, "all": pooled(None),
           "scaling": {str(n): pooled(n) for n in (250, 500, 1000)}}
    mask = cv2.imread(str(results / "frames" / queries[0] / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    rays = len(grid_pixels(mask, VIS_CONF["grid_step_px"])) + VIS_CONF["surround_rays"]
    out["visibility_rays_per_frame"] = rays
    out["visibility_mrays_per_s"] = round(rays / out["all"]["visibility_ms"] / 1000, 2)
    return out


def accuracy_figures(results: Path) -> dict:
    out = {"reference": {p.parent.name: json.loads(p.read_text())
                         for p in sorted((results / "reference").glob("*/accuracy.json"))}}
    summary = results / "evaluation" / "summary.json"
    if summary.is_file():
        s = json.loads(summary.read_text())
        out["queries"] = {k: s[k] for k in ("classification", "query_pose_error_mm", "localized_fraction",
                                            "em_query_pose_error_mm") if k in s}
    return out


def print_table(b: dict) -> None:
    print(f"\ncalyxcheck benchmark: demo seed {b['seed']}, {b['cores']} cores")
    gen = "already generated" if b["synth_s"] is None else f"{b['synth_s']:.0f} s"
    print(f"  generator {gen}   workflow {b['workflow_s']:.0f} s")
    print(f"{'step':<16}{'jobs':>5}{'s':>9}{'frames':>8}{'frames/s':>10}{'peak RSS MB':>13}")
    for rule, x in sorted(b["workflow"]["steps"].items(), key=lambda kv: -kv[1]["s"]):
        fps = f"{x['frames_per_s']:.1f}" if x["frames_per_s"] else "-"
        rss = f"{x['peak_rss_mb']:.0f}" if x["peak_rss_mb"] else "-"
        print(f"{rule:<16}{x['jobs']:>5}{x['s']:>9.1f}{x['frames'] or '':>8}{fps:>10}{rss:>13}")
    for p, x in b["workflow"]["stage1"].items():
        acc = b["accuracy"]["reference"].get(p, {})
        print(f"stage 1 {p}: {x['s_per_2000_frames'] / 60:.1f} min per 2000 frames ({x['frames']} frames); "
              f"cameras {acc.get('gt_pose_error_mean_mm', float('nan')):.3f} mm from the truth, "
              f"registered {acc.get('registered_fraction', float('nan')):.3f}, chamfer "
              f"{acc.get('chamfer_mean_mm', float('nan')):.3f} mm")
    s2 = b["workflow"]["stage2"]
    print(f"stage 2 (jobs): {s2['s_per_1000_frames']} s of job time per 1000 frames ({s2['frames']} "
          "frames; a localize job takes one core, so on N cores N of them run at a time)")
    if "stage2" in b:
        a = b["stage2"]["all"]
        print(f"stage 2 (in process, one video at a time on {b['stage2']['threads']} threads, median of "
              f"{b['stage2']['repeat']}): {a['s_per_1000_frames']:.1f} s per 1000 "
              f"frames (localize {a['localize_ms']:.1f}, visibility {a['visibility_ms']:.1f}, visitation "
              f"{a['visitation_ms']:.2f} ms per frame); localized {a['localized']:.3f}"
              + (f", error {a['err_mean_mm']:.2f} mm" if "err_mean_mm" in a else ""))
        print("  scaling: " + ", ".join(f"{n} frames {x['s_per_1000_frames']:.1f} s/1000"
                                        for n, x in b["stage2"]["scaling"].items()))
        print(f"  visibility {b['stage2']['visibility_mrays_per_s']} Mrays/s "
              f"({b['stage2']['visibility_rays_per_frame']} rays per frame)")
    q = b["accuracy"].get("queries", {})
    if "classification" in q:
        c = q["classification"]
        print(f"calyces right {c['n_correct']}/{c['n_calyces']}; query pose error median "
              f"{q['query_pose_error_mm']['median']:.2f} mm; localized {q['localized_fraction']:.3f}")
    print(f"peak RSS of any job {b['workflow']['peak_rss_mb']:.0f} MB; this process "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("bench"), help="folder for the cohort and results")
    ap.add_argument("--seed", type=int, default=7, help="demo seed (7: make demo's cohort)")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3, help="repeats of the in-process stage-2 runs")
    ap.add_argument("--json", type=Path, default=Path("bench.json"))
    ap.add_argument("--skip-stage2", action="store_true", help="no in-process stage-2 runs")
    args = ap.parse_args(argv)
    data, results = args.out / "data", (args.out / "results").resolve()

    synth_s = None                      # None: the cohort was there already
    if not (data / "config.yaml").is_file():
        t = time.perf_counter()
        subprocess.run([str(BIN / "calyxcheck"), "synth", "--preset", "demo", "--seed", str(args.seed),
                        "--out", str(data), "--results", str(results)], check=True)
        synth_s = round(time.perf_counter() - t, 1)
    t = time.perf_counter()
    proc = subprocess.run([str(BIN / "snakemake"), "--snakefile", str(REPO / "Snakefile"), "-d",
                           str(args.out / "work"), "--cores", str(args.cores),
                           "--configfile", str(data / "config.yaml")], check=False)
    workflow_s = time.perf_counter() - t
    if proc.returncode != 0:
        print(f"the workflow failed (exit {proc.returncode}); see {results}/logs", file=sys.stderr)
        return proc.returncode
    b = {"seed": args.seed, "cores": args.cores, "synth_s": synth_s,
         "workflow_s": round(workflow_s, 1), "workflow": workflow_figures(data, results),
         "accuracy": accuracy_figures(results)}
    if not args.skip_stage2:
        b["stage2"] = stage2_figures(data, results, args.repeat, args.cores)
    args.json.write_text(json.dumps(b, indent=2) + "\n")
    print_table(b)
    print(f"\n-> {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
