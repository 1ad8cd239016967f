"""Snakemake script of rule ``video_report``: one query video -> reports/{video}.png."""

import cv2  # noqa: F401 -- before pycolmap/open3d (see environment-notes.md)

from calyxcheck.io import run_logged
from calyxcheck.report import video_report_main

sm = snakemake  # noqa: F821 (injected by Snakemake)
run_logged(
    sm.log[0],
    f"video_report {sm.wildcards.video}",
    video_report_main,
    sm.input.poses,
    sm.input.visitation,
    sm.input.visibility,
    sm.input.mesh,
    sm.input.labels,
    sm.input.calyces,
    sm.output.png,
    video_id=sm.wildcards.video,
    operator=sm.params.operator,
    view_px=sm.params.conf["view_px"],
)
