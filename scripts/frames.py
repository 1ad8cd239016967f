"""Snakemake script of rule ``frames``: one video -> frame images, mask, frame table."""

import cv2

from calyxcheck.frames import frames_main
from calyxcheck.io import run_logged

cv2.setNumThreads(snakemake.threads)  # noqa: F821 -- stay within the job's cores
run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"frames {snakemake.wildcards.video}",  # noqa: F821
    frames_main,
    snakemake.input.video,  # noqa: F821
    image_dir=snakemake.output.images,  # noqa: F821
    table_path=snakemake.output.table,  # noqa: F821
    mask_path=snakemake.output.mask,  # noqa: F821
    conf=dict(snakemake.params.items()),  # noqa: F821
    threads=snakemake.threads,  # noqa: F821
    given_mask=(snakemake.input.given_mask or [None])[0] if "given_mask" in snakemake.input.keys() else None,  # noqa: F821
)
