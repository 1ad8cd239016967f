"""SIFT vs ALIKED + LightGlue on one cohort, side by side (issue 7; not CI).

Runs the whole workflow (``snakemake all``) once per feature configuration on the same
cohort, each into its own results folder (``OUT/<name>/results``; the frames are extracted
again for each, so the runs share nothing), optionally on a subset of the phantoms, then
prints per configuration:

- per phantom, the reference: keyframes, registered fraction, chamfer, the registered
  cameras' error against the synthetic truth, the EM error, and stage-1 seconds by step
  (``reconstruction.json`` ``timings_s``; ``register`` from the job's log is not included);
- per query video and pooled over them: the localized fraction (a pose of its own, not
  interpolated) of all frames, of the sharp ones and of the blurred ones, the camera-centre
  error of the localized frames against the truth (mean / median / p90), the calyx
  classification accuracy against the annotations, and ``localize`` seconds per frame (the
  rule's benchmark file). Blurred: with synthetic ground truth, the frames the renderer
  smeared over ``--blur-px`` pixels or more (its ``n_subframes``; the demo's typical blur is
  4-5 px at 256 px, its erratic stretches 8-16); without, the frames below the workflow's
  sharpness cut (``localize.min_sharpness_rel`` x the video's median).

With ``--try-blurred`` the query frames below the sharpness cut are localized too
(``localize.min_sharpness_rel: 0``) in every configuration; by default they are skipped, as
in the workflow, and only interpolated.

    .venv/bin/python tools/compare_features.py --data data/demo --out /tmp/cmp \\
        --phantoms phantom-A --cores 2 --try-blurred [--json /tmp/cmp/compare.json]

A finished configuration is not run again (Snakemake finds its outputs), so the script can be
stopped and restarted; ``--report-only`` prints the tables of what is there. On a 2-core CPU
``aliked-lightglue`` costs 1.5-3 h per demo phantom, by the machine's speed that day (demo seed 7
phantom A: 35-82 min of matching for ~17 300 reference pairs, 0.12-0.29 s per pair on 2
threads; ``register`` 33 min with two new mappings; 1.4-3.3 s per query frame), SIFT 7 min;
on a GPU, minutes. Quote the CPU times as this machine's, beside SIFT's from the same session.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import yaml

from calyxcheck.evaluation import blurred_frames
from calyxcheck.io import read_sheet

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

#: name -> top-level config overrides
CONFIGS = {
    "sift": {"features": "sift", "matcher": "nn-ratio"},
    "aliked-lightglue": {"features": "aliked", "matcher": "lightglue"},
    "aliked-nn": {"features": "aliked", "matcher": "nn-ratio"},
}
#: the workflow's default sharpness cut (calyxcheck.localization DEFAULT_CONF), unless the
#: cohort's config names one
MIN_SHARPNESS_REL = 0.35
#: sheet columns holding paths (relative ones are relative to the sheet's folder)
PATH_COLUMNS = ("path", "em_path", "ct_path", "calyx_table")


def _write_tsv(path: Path, rows: list[dict], fields: list[str]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fields, delimiter="\t", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def subset_sheets(config: dict, data: Path, phantoms: list[str] | None, out: Path) -> dict:
    """Config overrides pointing at copies of the video and phantom sheets restricted to
    ``phantoms`` (none: no overrides)."""
    if not phantoms:
        return {}
    out.mkdir(parents=True, exist_ok=True)
    over = {}
    for key, col in (("samples", "phantom_id"), ("phantoms", "phantom_id")):
        src = Path(config[key])
        src = src if src.is_absolute() else data / src
        every = read_sheet(src)
        fields = list(every[0]) if every else []
        rows = [r for r in every if r[col] in phantoms]
        for r in rows:   # the copy lives elsewhere: cells relative to the sheet made absolute
            for c in PATH_COLUMNS:
                if r.get(c) and not Path(r[c]).is_absolute():
                    r[c] = str((src.parent / r[c]).resolve())
        if not rows:
            raise SystemExit(f"{src}: no rows for the phantoms {phantoms}")
        dst = out / src.name
        _write_tsv(dst, rows, fields)
        over[key] = str(dst)
    return over


def run_config(name: str, data: Path, out: Path, over: dict, cores: int, try_blurred: bool) -> float:
    """``snakemake all`` of one configuration; wall seconds (the log is OUT/<name>/snakemake.log)."""
    root = out / name
    root.mkdir(parents=True, exist_ok=True)
    cfg = {**over, **CONFIGS[name], "results": str(root / "results")}
    if try_blurred:
        cfg["localize"] = {"min_sharpness_rel": 0.0}
    # a second config file (merged over the cohort's, key by key): --config would pass
    # nested numbers as strings
    overrides = root / "overrides.yaml"
    overrides.write_text(yaml.safe_dump(cfg, sort_keys=False))
    cmd = [str(BIN / "snakemake"), "all", "--snakefile", str(REPO / "Snakefile"),
           "-d", str(root / "work"), "--cores", str(cores), "--keep-going",
           "--configfile", str(data / "config.yaml"), str(overrides)]
    print(f"[{name}] {' '.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    with open(root / "snakemake.log", "a") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False)
    wall = time.perf_counter() - t0
    print(f"[{name}] finished in {wall / 60:.1f} min (exit {proc.returncode})", flush=True)
    return wall


def _bench_s(path: Path) -> float | None:
    if not path.is_file():
        return None
    rows = read_sheet(path)
    return float(rows[-1]["s"]) if rows else None


def reference_rows(results: Path) -> list[dict]:
    rows = []
    for rec in sorted((results / "reference").glob("*/reconstruction.json")):
        phantom = rec.parent.name
        r = json.loads(rec.read_text())
        acc_path = rec.parent / "accuracy.json"
        acc = json.loads(acc_path.read_text()) if acc_path.is_file() else {}
        row = {"phantom": phantom, "n_keyframes": r.get("n_keyframes"),
               "timings_s": r.get("timings_s", {}),
               "reconstruct_s": _bench_s(results / "benchmarks" / "reconstruct" / f"{phantom}.tsv"),
               "accepted": bool(acc)}
        for k in ("registered_fraction", "chamfer_mean_mm", "hausdorff99_mm", "coverage_1mm",
                  "reprojection_px", "em_pose_error_mean_mm", "gt_pose_error_mean_mm",
                  "gt_pose_error_far_fraction"):
            row[k] = acc.get(k)
        if not acc:
            log = results / "logs" / "register" / f"{phantom}.log"
            errs = [ln for ln in (log.read_text().splitlines() if log.is_file() else [])
                    if "Error" in ln or "failed" in ln]
            # "...Error: <sfm path>: what was wrong (...)" -> what was wrong
            msg = errs[-1].split("Error: ", 1)[-1] if errs else "no accuracy.json"
            row["error"] = msg.split(": ", 1)[-1] if msg.startswith("/") else msg
            row["registered_fraction"] = r.get("registered_fraction")
        rows.append(row)
    return rows


def query_rows(results: Path, cut_rel: float, gt_dir: Path | None, blur_px: float) -> list[dict]:
    """One row per evaluated query video. Blurred frames: with synthetic ground truth, those the
    renderer blurred over ``blur_px`` or more pixels (``n_subframes``); without it, those below
    ``cut_rel`` x the video's median sharpness."""
    rows = []
    for ev_path in sorted((results / "evaluation").glob("*.json")):
        video = ev_path.stem
        if not (results / "poses" / f"{video}.parquet").is_file():
            continue                      # summary.json: the pooled evaluation, not a video
        ev = json.loads(ev_path.read_text())
        poses = pq.read_table(results / "poses" / f"{video}.parquet").to_pandas()
        frames = pq.read_table(results / "frames" / video / "frames.parquet").to_pandas()
        gt_path = gt_dir / "poses" / f"{video}.parquet" if gt_dir else None
        if gt_path is not None and gt_path.is_file():
            blurred = blurred_frames(poses["frame"].to_numpy(), gt_path, blur_px)
        else:
            sharp_by_frame = dict(zip(frames["frame"], frames["sharpness"]))
            s = np.array([sharp_by_frame[f] for f in poses["frame"]], float)
            blurred = s < cut_rel * float(np.median(frames["sharpness"]))
        real = poses["localized"].to_numpy(bool) & ~poses["interpolated"].to_numpy(bool)
        gt_ev = ev.get("ground_truth") or {}
        cls = ev.get("classification") or {}
        loc_s = _bench_s(results / "benchmarks" / "localize" / f"{video}.tsv")
        rows.append({
            "video": video, "n_frames": len(poses), "n_blurred": int(blurred.sum()),
            "localized_all": float(real.mean()) if len(real) else 0.0,
            "localized_sharp": float(real[~blurred].mean()) if (~blurred).any() else None,
            "localized_blurred": float(real[blurred].mean()) if blurred.any() else None,
            "n_localized": int(real.sum()),
            "gt_mean_mm": gt_ev.get("mean_mm"), "gt_median_mm": gt_ev.get("median_mm"),
            "gt_p90_mm": gt_ev.get("p90_mm"),
            "n_calyces": cls.get("n_calyces"), "n_correct": cls.get("n_correct"),
            "localize_s": loc_s,
            "s_per_frame": loc_s / len(poses) if loc_s and len(poses) else None,
        })
    return rows


def pooled(rows: list[dict]) -> dict:
    """Frame-weighted pool of query rows (the camera error weighted by localized frames)."""
    n = sum(r["n_frames"] for r in rows)
    nb = sum(r["n_blurred"] for r in rows)
    nl = sum(r["n_localized"] for r in rows)
    out = {"video": "pooled", "n_frames": n, "n_blurred": nb, "n_localized": nl,
           "localized_all": nl / n if n else None}
    loc_b = sum(r["localized_blurred"] * r["n_blurred"] for r in rows if r["n_blurred"])
    loc_s = sum(r["localized_sharp"] * (r["n_frames"] - r["n_blurred"]) for r in rows
                if r["localized_sharp"] is not None)
    out["localized_blurred"] = loc_b / nb if nb else None
    out["localized_sharp"] = loc_s / (n - nb) if n - nb else None
    with_err = [r for r in rows if r["gt_mean_mm"] is not None]
    k = sum(r["n_localized"] for r in with_err)
    out["gt_mean_mm"] = sum(r["gt_mean_mm"] * r["n_localized"] for r in with_err) / k if k else None
    out["gt_median_mm"] = out["gt_p90_mm"] = None      # not poolable from the summaries
    cal = [r for r in rows if r["n_calyces"]]
    out["n_calyces"] = sum(r["n_calyces"] for r in cal) if cal else None
    out["n_correct"] = sum(r["n_correct"] for r in cal) if cal else None
    secs = [r["localize_s"] for r in rows if r["localize_s"]]
    out["localize_s"] = sum(secs) if secs else None
    out["s_per_frame"] = out["localize_s"] / n if secs and n else None
    return out


def _f(x, spec: str = ".3f") -> str:
    return "—" if x is None else format(x, spec)


def print_tables(report: dict) -> None:
    print("\n## Reference (stage 1)\n")
    print("| config | phantom | keyframes | registered | chamfer mm | H99 mm | GT camera mean mm "
          "| > 3 mm | EM mm | features / retrieval / matching / mapping s | reconstruct s "
          "| s per keyframe |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, rep in report.items():
        for r in rep["reference"]:
            t = r["timings_s"]
            steps = " / ".join(_f(t.get(f"{k}_s"), ".0f") for k in ("features", "retrieval",
                                                                     "matching", "mapping"))
            per = (r["reconstruct_s"] / r["n_keyframes"]) if r["reconstruct_s"] and r["n_keyframes"] else None
            if not r["accepted"]:
                print(f"| {name} | {r['phantom']} | {r['n_keyframes']} | {_f(r['registered_fraction'])} "
                      f"| refused: {r['error'][:170]}… | | | | | {steps} "
                      f"| {_f(r['reconstruct_s'], '.0f')} | {_f(per, '.2f')} |")
                continue
            print(f"| {name} | {r['phantom']} | {r['n_keyframes']} | {_f(r['registered_fraction'])} "
                  f"| {_f(r['chamfer_mean_mm'])} | {_f(r['hausdorff99_mm'], '.2f')} "
                  f"| {_f(r['gt_pose_error_mean_mm'])} | {_f(r['gt_pose_error_far_fraction'])} "
                  f"| {_f(r['em_pose_error_mean_mm'])} | {steps} | {_f(r['reconstruct_s'], '.0f')} "
                  f"| {_f(per, '.2f')} |")
    print("\n## Queries (stage 2)\n")
    print("| config | video | frames | blurred | localized all | sharp | blurred "
          "| GT error mean / median / p90 mm | calyces right | localize s per frame |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, rep in report.items():
        for r in rep["queries"] + [rep["pooled"]]:
            cal = "—" if r["n_calyces"] is None else f"{r['n_correct']}/{r['n_calyces']}"
            print(f"| {name} | {r['video']} | {r['n_frames']} | {r['n_blurred']} "
                  f"| {_f(r['localized_all'])} | {_f(r['localized_sharp'])} "
                  f"| {_f(r['localized_blurred'])} | {_f(r['gt_mean_mm'])} / "
                  f"{_f(r['gt_median_mm'])} / {_f(r['gt_p90_mm'])} | {cal} "
                  f"| {_f(r['s_per_frame'], '.3f')} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True,
                    help="cohort folder with config.yaml (calyxcheck synth --out)")
    ap.add_argument("--out", type=Path, required=True, help="one results folder per configuration")
    ap.add_argument("--configs", default="sift,aliked-lightglue",
                    help=f"comma-separated, of {', '.join(CONFIGS)}")
    ap.add_argument("--phantoms", default=None, help="comma-separated phantom ids (default: all)")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--try-blurred", action="store_true",
                    help="localize the query frames below the sharpness cut too")
    ap.add_argument("--blur-px", type=float, default=8.0,
                    help="with ground truth: frames blurred over this many pixels count as blurred")
    ap.add_argument("--report-only", action="store_true", help="print what is there, run nothing")
    ap.add_argument("--json", type=Path, help="write the tables' rows here too")
    args = ap.parse_args()

    names = [n.strip() for n in args.configs.split(",") if n.strip()]
    unknown = [n for n in names if n not in CONFIGS]
    if unknown:
        ap.error(f"unknown configuration(s) {unknown}; choose from {list(CONFIGS)}")
    data = args.data.resolve()
    config = yaml.safe_load((data / "config.yaml").read_text())
    phantoms = [p.strip() for p in args.phantoms.split(",")] if args.phantoms else None
    # --report-only writes nothing: OUT/sheets may be what the stored results were made from
    over = {} if args.report_only else subset_sheets(config, data, phantoms,
                                                     args.out.resolve() / "sheets")
    report = {}
    for name in names:
        wall = None
        if not args.report_only:
            wall = run_config(name, data, args.out.resolve(), over, args.cores, args.try_blurred)
        results = args.out.resolve() / name / "results"
        cut = float((config.get("localize") or {}).get("min_sharpness_rel", MIN_SHARPNESS_REL))
        gt_dir = Path(config["ground_truth"]) if config.get("ground_truth") else None
        queries = query_rows(results, cut, gt_dir, args.blur_px)
        report[name] = {"wall_s": wall, "reference": reference_rows(results),
                        "queries": queries, "pooled": pooled(queries)}
    print_tables(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
