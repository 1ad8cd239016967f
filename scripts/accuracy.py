"""Snakemake script of rule ``accuracy``: the registered reference model's accuracy.json."""

from calyxcheck.io import run_logged
from calyxcheck.reference import accuracy_main

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"accuracy {snakemake.wildcards.phantom}",  # noqa: F821
    accuracy_main,
    snakemake.input.model,  # noqa: F821
    snakemake.input.mesh,  # noqa: F821
    snakemake.input.summary,  # noqa: F821
    snakemake.input.keyframes,  # noqa: F821
    snakemake.output.accuracy,  # noqa: F821
    em_tracks=snakemake.params.em,  # noqa: F821
    gt_poses=snakemake.params.gt,  # noqa: F821
    registration_json=snakemake.input.registration,  # noqa: F821
)
