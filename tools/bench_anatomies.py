"""The whole pipeline on cohorts in varied, real and hard conditions (issue 28; not CI).

Each cohort is generated with ``calyxcheck synth`` (its arguments are given per cohort), the
workflow's default target runs on it (stage 1, stage 2, evaluation), and one table per cohort
prints what issue 3's and issue 4's targets are about:

* stage 1 per phantom: registered fraction, chamfer mean (mm), coverage within 1 mm, EM error
  (mm), the reference cameras' mean distance from the truth (mm; target <= 2) and the share of
  them over 3 mm;
* stage 2: localized fraction, query pose error median / mean / p90 (mm; target median
  <= 1.5);
* calyx classification: correct of annotated, accuracy and its 95 % CI (target >= 95 %), and
  the errors by intent (a ``look-in`` is a calyx too narrow for the scope, looked into).

    .venv/bin/python tools/bench_anatomies.py --out /tmp/anat \\
        --cohort varied-101="--preset varied --seed 101" \\
        --cohort pcnl="--preset demo --phantoms 1 --anatomy ../shared/data/pcnl/Calyx_Segmentation.seg.nrrd" \\
        --cohort hard-102="--preset varied --seed 102 --realism hard" [--json rows.json]

Without ``--cohort`` it runs those three (the pcnl one only where ``../shared/data`` is). A
finished cohort is not recomputed (``OUT/NAME/results/evaluation/summary.json``), so the
script can be stopped and started again. Figures come from generated cohorts, or from a real
segmentation's shape with generated videos: say which when quoting them.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PCNL = REPO.parent / "shared" / "data" / "pcnl" / "Calyx_Segmentation.seg.nrrd"


def default_cohorts() -> dict[str, str]:
    out = {"varied-101": "--preset varied --seed 101"}
    if PCNL.is_file():
        out["pcnl"] = f"--preset demo --phantoms 1 --seed 7 --anatomy {PCNL}"
    out["hard-102"] = "--preset varied --seed 102 --realism hard"
    return out


def run_cohort(out: Path, name: str, synth_args: str, cores: int) -> dict:
    """Generate (once) and run one cohort; its evaluation summary plus timings."""
    root = out / name
    data, results = root / "data", root / "results"
    t0 = time.perf_counter()
    if not (data / "config.yaml").is_file():
        subprocess.run([str(BIN / "calyxcheck"), "synth", "--out", str(data), "--results",
                        str(results), *shlex.split(synth_args)], check=True)
    t_synth = time.perf_counter() - t0
    summary = results / "evaluation" / "summary.json"
    t1 = time.perf_counter()
    if not summary.is_file():
        proc = subprocess.run([str(BIN / "snakemake"), "--snakefile", str(REPO / "Snakefile"), "-d",
                               str(root / "work"), "--cores", str(cores), "--keep-going",
                               "--configfile", str(data / "config.yaml")],
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0 and not summary.is_file():
            return {"cohort": name, "error": (proc.stderr or proc.stdout)[-1500:]}
    row = {"cohort": name, "synth_args": synth_args, "synth_s": round(t_synth, 1),
           "pipeline_s": round(time.perf_counter() - t1, 1),
           "summary": json.loads(summary.read_text())}
    meta = data / "ground_truth" / "cohort.json"
    if meta.is_file():
        m = json.loads(meta.read_text())
        row["phantoms"] = {p: {k: v.get(k) for k in ("family", "pelvis_type", "compound",
                                                      "not_enterable", "source")}
                           | {"n_calyces": len(v["calyces"])} for p, v in m["phantoms"].items()}
        row["realism"] = m.get("realism")
    return row


def print_row(r: dict) -> None:
    print(f"\n== {r['cohort']}: synth {r.get('synth_args', '')}")
    if "error" in r:
        print(f"FAILED: {r['error']}")
        return
    s = r["summary"]
    for pid, info in (r.get("phantoms") or {}).items():
        print(f"   {pid}: {info['n_calyces']} calyces, {info.get('family')} "
              f"{info.get('pelvis_type') or ''}; compound {info.get('compound')}; too narrow "
              f"for the scope {info.get('not_enterable')}")
    print(f"{'phantom':<12}{'reg.frac':>9}{'chamfer':>9}{'cov 1mm':>9}{'EM mm':>8}{'GT mm':>8}"
          f"{'GT >3mm':>8}")
    for pid, a in sorted(s.get("reference", {}).items()):
        print(f"{pid:<12}{a['registered_fraction']:>9.3f}{a['chamfer_mean_mm']:>9.3f}"
              f"{a.get('coverage_1mm', float('nan')):>9.3f}{a.get('em_pose_error_mean_mm', float('nan')):>8.3f}"
              f"{a.get('gt_pose_error_mean_mm', float('nan')):>8.3f}"
              f"{a.get('gt_pose_error_far_fraction', float('nan')):>8.3f}")
    q = s.get("query_pose_error_mm") or {}
    print(f"stage 2: localized {s.get('localized_fraction', float('nan')):.3f}; pose error median "
          f"{q.get('median', float('nan')):.2f} / mean {q.get('mean', float('nan')):.2f} / p90 "
          f"{q.get('p90', float('nan')):.2f} mm over {q.get('n_frames')} frames")
    c = s.get("classification") or {}
    if c:
        errs = {}
        for e in c.get("errors", []):
            errs[e.get("intent")] = errs.get(e.get("intent"), 0) + 1
        print(f"classification: {c['n_correct']} of {c['n_calyces']} "
              f"({100 * c['accuracy']:.1f} %, 95 % CI {100 * c['ci95'][0]:.1f}-{100 * c['ci95'][1]:.1f}); "
              f"errors by intent {errs or 'none'}")
    print(f"time: synth {r['synth_s']:.0f} s, pipeline {r['pipeline_s']:.0f} s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cohort", action="append", metavar="NAME=SYNTH_ARGS",
                    help="a cohort and its `calyxcheck synth` arguments (repeatable)")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    cohorts = default_cohorts()
    if args.cohort:
        cohorts = dict(c.split("=", 1) for c in args.cohort)
    rows = []
    for name, synth_args in cohorts.items():
        r = run_cohort(args.out, name, synth_args, args.cores)
        print_row(r)
        rows.append(r)
        sys.stdout.flush()
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
