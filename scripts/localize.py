"""Snakemake script of rule ``localize``: one query video -> poses/{video}.parquet."""

from pathlib import Path

import cv2  # before pycolmap (see environment-notes.md)

from calyxcheck.io import run_logged
from calyxcheck.localization import localize_main

cv2.setNumThreads(snakemake.threads)  # noqa: F821 -- stay within the job's cores
run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"localize {snakemake.wildcards.video}",  # noqa: F821
    localize_main,
    Path(snakemake.input.table).parent,  # noqa: F821
    Path(snakemake.input.model).parent,  # noqa: F821
    snakemake.input.intrinsics,  # noqa: F821
    snakemake.output.poses,  # noqa: F821
    conf=snakemake.params.conf,  # noqa: F821
    mesh=snakemake.input.mesh,  # noqa: F821
    threads=snakemake.threads,  # noqa: F821
)
