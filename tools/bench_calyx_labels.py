"""Automatic calyx labels against the truth of generated anatomies (issue 27; not CI).

For each seed and each preset's anatomy family, a collecting system is generated, its CT label
volume (stored with flipped x and y, as the generator writes it) is merged into one label, and
:func:`calyxcheck.calyxlabels.label_calyces` labels it again. Each true calyx is matched to the
automatic calyx that covers most of it; the table gives, per anatomy, the true and found calyx
counts, the per-calyx Dice, the calyces split in two (a second automatic calyx holds >= 20 % of
the true one) or merged with a neighbour (one automatic calyx is the best match of two true
ones), the time and the peak memory. With ``--real PATH`` a real segmentation (one segment) is
labelled too and its QA picture written. Prints one line per anatomy and the counts the issue
asks for (count exactly right on >= 9 of 10 anatomies, Dice >= 0.85 for >= 90 % of calyces).

    .venv/bin/python tools/bench_calyx_labels.py --seeds 0-9 [--presets tiny,demo,paper]
        [--conf '{"min_branch_mm": 5}'] [--real ../shared/data/pcnl/Calyx_Segmentation.seg.nrrd
        --qa /tmp/real_qa.png] [--json rows.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

from calyxcheck.calyxlabels import compare_labels, label_calyces, qa_picture
from calyxcheck.segmentation import LabelVolume, build_ct_mesh, read_label_volume
from calyxcheck.synth import parse_seeds
from calyxcheck.synth.anatomy import generate_anatomy
from calyxcheck.synth.cohort import PRESETS
from calyxcheck.synth.phantom import anatomy_label_volume


def truth_volume(seed: int, preset: str) -> LabelVolume:
    """The generated anatomy's labelled CT, in the generator's storage order (x, y flipped)."""
    labels, affine = anatomy_label_volume(generate_anatomy(seed, PRESETS[preset].anatomy))
    return LabelVolume(labels, affine, {}, Path(f"{preset}-anatomy-{seed}"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--presets", default="tiny,demo,paper",
                    help="whose anatomy families (comma-separated)")
    ap.add_argument("--conf", default="{}", help="JSON overrides of calyxlabels.DEFAULT_CONF")
    ap.add_argument("--min-dice", type=float, default=0.85)
    ap.add_argument("--real", type=Path, help="a real one-segment segmentation to label too")
    ap.add_argument("--qa", type=Path, help="where to write the real segmentation's QA picture")
    ap.add_argument("--json", type=Path, help="write the rows here")
    args = ap.parse_args()
    conf = json.loads(args.conf)

    rows = []
    print(f"{'anatomy':<18} {'true':>4} {'found':>5} {'min Dice':>8} {'mean Dice':>9} "
          f"{'split':>6} {'merged':>7} {'s':>5} {'peak MB':>7}")
    for preset in args.presets.split(","):
        for seed in parse_seeds(args.seeds):
            vol = truth_volume(seed, preset)
            merged = LabelVolume((vol.labels > 0).astype(np.int32), vol.affine, {}, vol.path)
            t0 = time.perf_counter()
            lab = label_calyces(merged, conf)
            secs = time.perf_counter() - t0
            s = compare_labels(vol.labels, lab.volume.labels)
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            d = list(s["dice"].values())
            rows.append({"anatomy": str(vol.path), "preset": preset, "seed": seed, "seconds": secs,
                         "peak_rss_mb": peak, **{k: v for k, v in s.items() if k not in ("dice", "match")},
                         "dice": d, "meta": lab.meta})
            print(f"{str(vol.path):<18} {s['n_true']:>4} {s['n_auto']:>5} {min(d):>8.3f} "
                  f"{np.mean(d):>9.3f} {len(s['split']):>6} {len(s['merged']):>7} {secs:>5.1f} "
                  f"{peak:>7.0f}", flush=True)
    dice = [x for r in rows for x in r["dice"]]
    n_right = sum(r["n_true"] == r["n_auto"] for r in rows)
    print(f"calyx count exactly right: {n_right} of {len(rows)} anatomies")
    print(f"per-calyx Dice >= {args.min_dice}: {sum(x >= args.min_dice for x in dice)} of "
          f"{len(dice)} calyces ({100 * np.mean([x >= args.min_dice for x in dice]):.1f} %); "
          f"median {np.median(dice):.3f}")
    print(f"split calyces: {sum(len(r['split']) for r in rows)}; merged: "
          f"{sum(len(r['merged']) for r in rows)}; time per anatomy median "
          f"{np.median([r['seconds'] for r in rows]):.1f} s, max "
          f"{max(r['seconds'] for r in rows):.1f} s; peak RSS "
          f"{max(r['peak_rss_mb'] for r in rows):.0f} MB")
    if args.real:
        t0 = time.perf_counter()
        vol = read_label_volume(args.real)
        lab = label_calyces(vol, conf)
        secs = time.perf_counter() - t0
        print(f"{args.real}: {len(lab.calyces)} calyces ({lab.meta['n_terminal_branches']} "
              f"terminal branches, {lab.meta['n_pruned']} pruned, {lab.meta['n_empty']} owning no "
              f"lumen), {lab.meta['lumen_ml']:.1f} mL, "
              f"{secs:.1f} s (read included); peak RSS "
              f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
        for c in lab.calyces:
            print(f"  {c['label']:>3} {c['name']:<22} {c['volume_ml']:6.2f} mL  branch "
                  f"{c['length_mm']:5.1f} mm  centroid {np.round(c['centroid_mm'], 1).tolist()}")
        if args.qa:
            mesh = build_ct_mesh(lab.volume, lab.names, pelvis_label=1)
            qa_picture(lab, mesh.vertices, mesh.faces, mesh.vertex_labels, args.qa)
            print(f"QA picture: {args.qa}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
