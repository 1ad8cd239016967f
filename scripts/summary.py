"""Snakemake script of rule ``summary``: per-video evaluations -> evaluation/summary.{json,md}."""

from pathlib import Path

from calyxcheck.io import run_logged
from calyxcheck.summary import summary_main

sm = snakemake  # noqa: F821 (injected by Snakemake)
run_logged(
    sm.log[0],
    "summary",
    summary_main,
    dict(zip(sm.params.videos, sm.input.evaluation)),
    sm.output.json,
    sm.output.md,
    phantom_of=sm.params.phantom_of,
    accuracy_jsons={Path(p).parent.name: p for p in sm.input.accuracy},
    gt_poses={v: (p, g) for v, p, g in zip(sm.params.gt_videos, sm.input.poses, sm.input.gt)},
    vs_thd=sm.params.vs_thd,
    thresholds_json=sm.input.thresholds or None,
)
