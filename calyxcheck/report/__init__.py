"""Visual feedback: per video, which calyces were explored; and a self-contained cohort page.

The package: :mod:`.video` (the per-video picture, ``reports/{video}.png``, and its workflow
entry), :mod:`.page` (the cohort page, ``reports/cohort.html``) and :mod:`.browser` (headless
Chromium, which renders a page to a PNG).
"""

from __future__ import annotations

# the video figure first: it imports cv2 before anything imports pycolmap
from .video import (
    GAP_PX,
    MARGIN_PX,
    OTHER_RGB,
    STATE_RGB,
    VIEWS,
    calyx_states,
    video_report_main,
    video_report,
    view_camera,
)
from .page import cohort_html
from .browser import find_chromium, screenshot_html

__all__ = [
    "GAP_PX",
    "MARGIN_PX",
    "OTHER_RGB",
    "STATE_RGB",
    "VIEWS",
    "calyx_states",
    "cohort_html",
    "find_chromium",
    "video_report_main",
    "screenshot_html",
    "video_report",
    "view_camera",
]
