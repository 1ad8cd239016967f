"""Snakemake script of rule ``frames``: one video -> frame images, mask, frame table."""

import logging

from calyxcheck.frames import main

logging.basicConfig(
    filename=snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    filemode="w",
    level=logging.INFO,
    format="%(asctime)s %(levelname)s %(name)s: %(message)s",
)
log = logging.getLogger("rule.frames")

try:
    import cv2

    cv2.setNumThreads(snakemake.threads)  # noqa: F821 -- stay within the job's cores
    main(
        snakemake.input.video,  # noqa: F821
        image_dir=snakemake.output.images,  # noqa: F821
        table_path=snakemake.output.table,  # noqa: F821
        mask_path=snakemake.output.mask,  # noqa: F821
        conf=dict(snakemake.params.items()),  # noqa: F821
        threads=snakemake.threads,  # noqa: F821
    )
except Exception:
    log.exception("frames failed for video %s", snakemake.wildcards.video)  # noqa: F821
    raise
