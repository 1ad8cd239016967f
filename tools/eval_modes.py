"""Classification errors of each visitation mode on a finished run with annotations (not CI).

For every query video with visibility and poses: the paper's rule (score > vs_thd), the
dwell-aware rule (time in view), the inside rule (time with the scope inside the calyx), the
near rule (share of the calyx seen close up; the default), and each with and without the
gap-bridged (interpolated) frames, all against the expert annotations. Prints one line per
mode with the errors split into missed visits and glances or skips counted as visits.

    .venv/bin/python tools/eval_modes.py results/demo data/demo/annotations.tsv
"""

from __future__ import annotations

import sys
from pathlib import Path

import pyarrow.parquet as pq

from calyxcheck.io import read_sheet
from calyxcheck.visitation import DEFAULT_CONF, visitation_table

MODES = {
    "paper (score only)": {"mode": "paper"},
    "paper, no gap bridging": {"mode": "paper", "use_interpolated": False},
    "dwell-aware": {"mode": "dwell"},
    "dwell-aware, no gap bridging": {"mode": "dwell", "use_interpolated": False},
    "inside": {"mode": "inside"},
    "inside, no gap bridging": {"mode": "inside", "use_interpolated": False},
    "near (seen close up)": {"mode": "near"},
    "near, no gap bridging": {"mode": "near", "use_interpolated": False},
}


def main(results: Path, annotations: Path) -> int:
    truth: dict[tuple[str, int], tuple[bool, str]] = {}
    for r in read_sheet(annotations):
        truth[(r["video_id"], int(r["calyx_label"]))] = (r["visited"].strip() in ("1", "true"), r.get("intent", ""))
    videos = sorted(p.stem for p in (results / "visibility").glob("*.parquet")
                    if not p.name.startswith("."))  # not an interrupted writer's temporary
    if not videos:
        print(f"{results}: no visibility tables", file=sys.stderr)
        return 1
    print(f"defaults: {DEFAULT_CONF}")
    for name, conf in MODES.items():
        n = wrong_missed = wrong_visited = 0
        detail = []
        for v in videos:
            phantom = v.split("_")[0]
            calyces = pq.read_table(results / "reference" / phantom / "calyces.parquet")
            tab = visitation_table(pq.read_table(results / "visibility" / f"{v}.parquet"),
                                   pq.read_table(results / "poses" / f"{v}.parquet"), calyces, v, conf)
            for row in tab.to_pylist():
                key = (v, row["calyx_id"])
                if key not in truth:
                    continue
                n += 1
                visited, intent = truth[key]
                if row["visited"] != visited:
                    wrong_missed += visited
                    wrong_visited += not visited
                    detail.append(f"{v}:{row['calyx_id']}({intent}, score {row['score']:.2f}, "
                                  f"dwell {row['dwell_s']:.1f} s, inside {row['inside_s']:.1f} s, "
                                  f"near {row['near_score']:.2f})")
        err = wrong_missed + wrong_visited
        print(f"{name:<30} {n - err}/{n} correct ({100 * (n - err) / max(n, 1):.1f} %): "
              f"{wrong_missed} visits missed, {wrong_visited} non-visits counted"
              + (f"  [{'; '.join(detail)}]" if detail else ""))
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
