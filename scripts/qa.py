"""Snakemake script of rule ``qa``: real frame | CT mesh rendered from its estimated pose."""

from calyxcheck.io import run_logged
from calyxcheck.meshrender import qa_main

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"qa {snakemake.wildcards.video}",  # noqa: F821
    qa_main,
    snakemake.input.poses,  # noqa: F821
    snakemake.input.table,  # noqa: F821
    snakemake.input.images,  # noqa: F821
    snakemake.input.mesh,  # noqa: F821
    snakemake.input.labels,  # noqa: F821
    snakemake.input.calyces,  # noqa: F821
    snakemake.input.intrinsics,  # noqa: F821
    snakemake.output.qa,  # noqa: F821
    mask_png=snakemake.input.mask,  # noqa: F821
    n=snakemake.params.n,  # noqa: F821
    seed=snakemake.params.seed,  # noqa: F821
)
