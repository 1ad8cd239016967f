"""Snakemake script of rule ``visibility``: poses -> seen vertices per frame and calyx."""

from calyxcheck.io import run_logged
from calyxcheck.visibility import visibility_main

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"visibility {snakemake.wildcards.video}",  # noqa: F821
    visibility_main,
    snakemake.input.poses,  # noqa: F821
    snakemake.input.mesh,  # noqa: F821
    snakemake.input.labels,  # noqa: F821
    snakemake.input.calyces,  # noqa: F821
    snakemake.input.intrinsics,  # noqa: F821
    snakemake.input.mask,  # noqa: F821
    snakemake.output.visibility,  # noqa: F821
    conf=snakemake.params.conf,  # noqa: F821
    frames_table=snakemake.input.table,  # noqa: F821
)
