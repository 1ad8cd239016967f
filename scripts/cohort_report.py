"""Snakemake script of rule ``cohort_report``: cohort.duckdb + pictures -> reports/cohort.html."""

from calyxcheck.cohort import cohort_report_main
from calyxcheck.io import run_logged

sm = snakemake  # noqa: F821 (injected by Snakemake)
run_logged(
    sm.log[0],
    "cohort_report",
    cohort_report_main,
    sm.input.db,
    sm.output.html,
    pictures=dict(zip(sm.params.videos, sm.input.pictures)),
    summary_json=sm.input.summary or None,
)
