"""Snakemake script of rule ``mesh``: one phantom's CT label volume -> labelled mesh and tables."""

import logging

from calyxcheck.segmentation import main

logging.basicConfig(
    filename=snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    filemode="w",
    level=logging.INFO,
    format="%(asctime)s %(levelname)s %(name)s: %(message)s",
)
log = logging.getLogger("rule.mesh")

try:
    main(
        snakemake.input.ct,  # noqa: F821
        snakemake.input.calyx_table or None,  # noqa: F821 -- empty: names from a .seg.nrrd
        out_ply=snakemake.output.ply,  # noqa: F821
        out_labels=snakemake.output.vertex_labels,  # noqa: F821
        out_calyces=snakemake.output.calyces,  # noqa: F821
        conf=dict(snakemake.params.items()),  # noqa: F821
    )
except Exception:
    log.exception("mesh failed for phantom %s", snakemake.wildcards.phantom)  # noqa: F821
    raise
