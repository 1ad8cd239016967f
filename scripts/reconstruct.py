"""Snakemake script of rule ``reconstruct``: a phantom's reference frames -> COLMAP model."""

from calyxcheck.io import run_logged
from calyxcheck.reconstruction import reconstruct_main

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"reconstruct {snakemake.wildcards.phantom}",  # noqa: F821
    reconstruct_main,
    videos=snakemake.params.videos,  # noqa: F821
    tables=snakemake.input.tables,  # noqa: F821
    masks=snakemake.input.masks,  # noqa: F821
    image_dirs=snakemake.input.images,  # noqa: F821
    intrinsics=snakemake.input.intrinsics,  # noqa: F821
    frames_root=snakemake.params.frames_root,  # noqa: F821
    out_dir=snakemake.output.model.rsplit("/", 1)[0],  # noqa: F821
    conf=snakemake.params.conf,  # noqa: F821
    threads=snakemake.threads,  # noqa: F821
    em_tracks=snakemake.params.em,  # noqa: F821
)
