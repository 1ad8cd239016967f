"""Snakemake script of rule ``register``: SfM model -> similarity to the CT mesh, piecewise
correction, trust checks (CT wall, images, EM track), model in CT mm."""

from calyxcheck.io import run_logged
from calyxcheck.reference import register_main

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"register {snakemake.wildcards.phantom}",  # noqa: F821
    register_main,
    snakemake.input.model,  # noqa: F821
    snakemake.input.mesh,  # noqa: F821
    snakemake.output.registration,  # noqa: F821
    snakemake.output.model,  # noqa: F821
    conf=snakemake.params.conf,  # noqa: F821
    manual=snakemake.params.manual,  # noqa: F821
    keyframes=snakemake.input.keyframes,  # noqa: F821
    em_tracks=snakemake.params.em,  # noqa: F821
    remap={"database": snakemake.input.database, "summary": snakemake.input.summary,  # noqa: F821
           "image_root": snakemake.params.frames_root,  # noqa: F821
           "num_threads": snakemake.threads},  # noqa: F821
)
