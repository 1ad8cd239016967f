"""Snakemake script of rule ``evaluate``: a query video against EM, ground truth, annotations."""

from calyxcheck.evaluation import evaluate_main
from calyxcheck.io import run_logged

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"evaluate {snakemake.wildcards.video}",  # noqa: F821
    evaluate_main,
    snakemake.input.poses,  # noqa: F821
    snakemake.input.visitation,  # noqa: F821
    snakemake.wildcards.video,  # noqa: F821
    snakemake.output.evaluation,  # noqa: F821
    gt_poses=snakemake.input.gt or None,  # noqa: F821
    em_track=snakemake.input.em or None,  # noqa: F821
    annotations=snakemake.input.annotations or None,  # noqa: F821
)
