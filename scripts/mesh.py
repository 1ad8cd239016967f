"""Snakemake script of rule ``mesh``: one phantom's CT label volume -> labelled mesh and tables."""

from calyxcheck.io import run_logged
from calyxcheck.segmentation import mesh_main

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"mesh {snakemake.wildcards.phantom}",  # noqa: F821
    mesh_main,
    snakemake.input.ct,  # noqa: F821
    # a table, 'auto', or none (names from a .seg.nrrd; automatic labels for one label)
    snakemake.input.calyx_table or snakemake.params.labels or None,  # noqa: F821
    out_ply=snakemake.output.ply,  # noqa: F821
    out_labels=snakemake.output.vertex_labels,  # noqa: F821
    out_calyces=snakemake.output.calyces,  # noqa: F821
    conf=dict(snakemake.params.conf),  # noqa: F821
    space=snakemake.params.space or None,  # noqa: F821
    out_segmentation=snakemake.output.segmentation,  # noqa: F821
    out_calyx_tsv=snakemake.output.calyx_tsv,  # noqa: F821
    out_qa=snakemake.output.qa,  # noqa: F821
)
