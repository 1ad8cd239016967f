"""Snakemake script of rule ``thresholds``: annotated videos -> calibrated VS_thd (thresholds.json)."""

from calyxcheck.io import run_logged
from calyxcheck.thresholds import thresholds_main

sm = snakemake  # noqa: F821 (injected by Snakemake)
run_logged(
    sm.log[0],
    "thresholds",
    thresholds_main,
    {v: {"visibility": sm.input[f"visibility_{v}"], "poses": sm.input[f"poses_{v}"],
         "calyces": sm.input[f"calyces_{v}"]} for v in sm.params.videos},
    sm.input.annotations,
    sm.output.thresholds,
    visitation_conf=sm.params.visitation,
    conf=sm.params.conf,
)
