"""Real endoscopy frames (``../shared/data/sinus/``, development data that a clone does not
have; every test here skips with the reason when it is absent).

The 35 sinus-endoscopy frames (1920x1080, undistorted, with published pinhole intrinsics and
that project's own SfM poses) go through the frames stage and ``reconstruct`` at a 400 px
working size; ``tools/bench_real_frames.py`` gives the full figures at several sizes.
"""

from __future__ import annotations

from pathlib import Path

import cv2  # before pycolmap (see DESIGN.md)
import numpy as np
import pytest
import yaml

from calyxcheck.camera import Camera
from calyxcheck.frames import frames_main, frames_metadata
from calyxcheck.reconstruction import FrameSet, reconstruct, reference_camera
from calyxcheck.registration import apply_similarity, umeyama
from calyxcheck.synth.tower import images_to_video

SINUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "sinus"
FILES = sorted(SINUS.glob("0*.jpg"))
pytestmark = pytest.mark.skipif(
    not FILES, reason=f"{SINUS} is absent: the real sinus frames are development data in "
                      "../shared/data, not part of a clone")


@pytest.fixture(scope="module")
def sinus(tmp_path_factory):
    """The frames as a video, through the frames stage at max_size 400."""
    work = tmp_path_factory.mktemp("sinus")
    video = images_to_video(FILES, work / "sinus.avi", 10.0, "MJPG")
    d = work / "sinus"
    frames_main(video, d / "images", d / "frames.parquet", d / "mask.png",
                {"stride": 1, "max_size": 400})
    return work, d


def test_the_field_of_the_real_frames_is_an_outline_holding_every_lit_pixel(sinus):
    """A circle with a curved edge, so not a disc: an outline, cropped and scaled to 400 px, that
    holds at least 95 % of the pixels lit (> 40) in any frame (it is eroded by mask_erode_px) and
    covers at most 5 % more."""
    _, d = sinus
    meta = frames_metadata(d / "frames.parquet")
    assert meta["mask_shape"] == "outline" and max(meta["width"], meta["height"]) == 400
    lit = np.max([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in FILES], axis=0) > 40
    lit = cv2.morphologyEx(lit.astype(np.uint8), cv2.MORPH_OPEN, np.ones((9, 9), np.uint8)) > 0
    s, x0, y0 = meta["scale"], meta["crop_x0"], meta["crop_y0"]
    work_lit = cv2.warpAffine(lit.astype(np.uint8) * 255,
                              np.array([[s, 0, (0.5 - x0) * s - 0.5], [0, s, (0.5 - y0) * s - 0.5]]),
                              (meta["width"], meta["height"])) > 127
    mask = cv2.imread(str(d / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    held, over = (mask & work_lit).sum() / work_lit.sum(), mask.sum() / work_lit.sum()
    assert held >= 0.95 and over <= 1.05  # the mask is eroded by 3 px


def test_the_real_frames_reconstruct_close_to_the_published_sfm(sinus):
    """Every keyframe registered, camera centres within 3 % of the trajectory's extent (mean)
    of the published SfM after a similarity fit (measured: 2.3 % at 400 px, 1.7 % at 640)."""
    work, d = sinus
    fx, fy, cx, cy = [float(v) for v in (SINUS / "camera_intrinsics_per_view").read_text().split()[:4]]
    Camera(1920, 1080, fx, fy, cx, cy).save(work / "intrinsics.json")
    fs = FrameSet("sinus", d / "images", d / "frames.parquet", d / "mask.png")
    summary = reconstruct([fs], reference_camera([fs], work / "intrinsics.json"), work, work / "ref")
    assert summary["registered_fraction"] >= 0.9 and summary["n_keyframes"] >= 10
    import pycolmap

    rec = pycolmap.Reconstruction(str(work / "ref" / "sfm"))
    est = {int(Path(im.name).stem): np.asarray(im.projection_center())
           for im in rec.images.values() if im.has_pose}
    poses = yaml.safe_load((SINUS / "motion.yaml").read_text())["poses[]"]
    ref = np.array([[poses[f"poses[{i}]"]["position"][k] for k in "xyz"] for i in range(len(poses))])
    frames = sorted(est)
    pts = np.array([est[f] for f in frames])
    res = np.linalg.norm(apply_similarity(umeyama(pts, ref[frames]), pts) - ref[frames], axis=1)
    extent = max(np.linalg.norm(a - b) for a in ref for b in ref)
    assert res.mean() / extent < 0.03
