"""Snakemake script of rule ``calibrate``: one scope's ChArUco images -> intrinsics.json."""

from calyxcheck.calibration import calibrate_main
from calyxcheck.io import run_logged

run_logged(
    snakemake.log[0],  # noqa: F821 (injected by Snakemake)
    f"calibrate {snakemake.wildcards.scope}",  # noqa: F821
    calibrate_main,
    snakemake.input.images,  # noqa: F821
    snakemake.output.intrinsics,  # noqa: F821
    dict(snakemake.params.items()),  # noqa: F821
)
