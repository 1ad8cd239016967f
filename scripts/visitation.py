"""Snakemake script of rule ``visitation``: seen vertices -> score, dwell and visited per calyx."""

from calyxcheck.io import run_logged
from calyxcheck.visitation import visitation_main

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"visitation {snakemake.wildcards.video}",  # noqa: F821
    visitation_main,
    snakemake.input.visibility,  # noqa: F821
    snakemake.input.poses,  # noqa: F821
    snakemake.input.calyces,  # noqa: F821
    snakemake.wildcards.video,  # noqa: F821
    snakemake.output.visitation,  # noqa: F821
    conf=snakemake.params.conf,  # noqa: F821
    thresholds_json=snakemake.input.get("thresholds"),  # noqa: F821 (only with vs_thd: auto)
)
