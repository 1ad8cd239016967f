"""Time and memory per stage of a finished run, from what the workflow recorded (not CI).

Stage 1 per phantom, split by step (features, retrieval, matching + verification, mapping from
``reconstruction.json``; register from its Snakemake benchmark), normalised to 2000 reference
frames; stage 2 per query video (localize, visibility: wall seconds, ms per frame, peak RSS).
Machines here are shared: quote medians and compare ratios on the same machine.

    .venv/bin/python tools/bench_pipeline.py results/demo
"""

from __future__ import annotations

import csv
import json
import statistics
import sys
from pathlib import Path


def bench(path: Path) -> dict | None:
    """Snakemake benchmark TSV -> {s, max_rss (MB), cpu_time}; None when missing."""
    if not path.is_file():
        return None
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    if not rows:
        return None
    r = rows[-1]
    return {"s": float(r["s"]), "max_rss": float(r["max_rss"]) if r["max_rss"] not in ("", "-") else None}


def main(results: Path) -> int:
    ref = sorted((results / "reference").glob("*/reconstruction.json"))
    if not ref and not (results / "poses").is_dir():
        print(f"{results}: no stage-1 or stage-2 outputs yet", file=sys.stderr)
        return 1
    print("stage 1 (reference), seconds")
    print(f"{'phantom':<14}{'frames':>8}{'keyframes':>10}{'features':>10}{'retrieval':>10}{'matching':>10}"
          f"{'mapping':>10}{'register':>10}{'total':>10}{'per 2000':>10}{'RSS MB':>8}")
    for p in ref:
        phantom = p.parent.name
        s = json.loads(p.read_text())
        t = s["timings_s"]
        reg = bench(results / "benchmarks" / "register" / f"{phantom}.tsv")
        rec = bench(results / "benchmarks" / "reconstruct" / f"{phantom}.tsv")
        total = sum(t.values()) + (reg["s"] if reg else 0.0)
        kf = s["n_keyframes"]
        frames = s.get("n_frames", kf)  # input reference frames (older runs: keyframes)
        print(f"{phantom:<14}{frames:>8}{kf:>10}{t['features_s']:>10.0f}{t['retrieval_s']:>10.0f}"
              f"{t['matching_s']:>10.0f}{t['mapping_s']:>10.0f}"
              f"{(reg['s'] if reg else float('nan')):>10.0f}{total:>10.0f}"
              f"{total * 2000 / max(frames, 1):>10.0f}"
              f"{(rec['max_rss'] if rec and rec['max_rss'] else float('nan')):>8.0f}")
    poses = sorted(p for p in (results / "poses").glob("*.parquet")
                   if not p.name.startswith(".")) if (results / "poses").is_dir() else []
    if poses:
        import pyarrow.parquet as pq

        print("\nstage 2 (query), seconds")
        print(f"{'video':<24}{'frames':>8}{'localized':>10}{'localize':>10}{'ms/frame':>10}"
              f"{'visibility':>11}{'RSS MB':>8}")
        per_frame = []
        for p in poses:
            video = p.stem
            n = pq.read_metadata(p).num_rows
            meta = json.loads(pq.read_schema(p).metadata[b"localization"])
            lo = bench(results / "benchmarks" / "localize" / f"{video}.tsv")
            vi = bench(results / "benchmarks" / "visibility" / f"{video}.tsv")
            wall = lo["s"] if lo else meta["timings_s"].get("wall_s", float("nan"))
            per_frame.append(1000 * wall / max(n, 1))
            print(f"{video:<24}{n:>8}{meta['localized_fraction']:>10.3f}{wall:>10.0f}"
                  f"{per_frame[-1]:>10.0f}{(vi['s'] if vi else float('nan')):>11.0f}"
                  f"{(lo['max_rss'] if lo and lo['max_rss'] else float('nan')):>8.0f}")
        print(f"median localize cost: {statistics.median(per_frame):.0f} ms per frame (all steps)")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    sys.exit(main(Path(sys.argv[1])))
