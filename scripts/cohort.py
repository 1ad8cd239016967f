"""Snakemake script of rule ``cohort``: every query video's results -> cohort.duckdb."""

from pathlib import Path

from calyxcheck.cohort import cohort_main
from calyxcheck.io import run_logged

sm = snakemake  # noqa: F821 (injected by Snakemake)
videos, phantoms = sm.params.videos, sm.params.phantoms
run_logged(
    sm.log[0],
    "cohort",
    cohort_main,
    sm.output.db,
    samples=sm.input.samples,
    visitation=dict(zip(videos, sm.input.visitation)),
    poses=dict(zip(videos, sm.input.poses)),
    calyces={Path(p).parent.name: p for p in sm.input.calyces},
    annotations=sm.input.annotations or None,
    conf=sm.params.conf,
)
