"""One synthetic phantom with a reference trajectory, rendered frame by frame with known poses:
the scene that the feature, retrieval, SfM and learned-feature tests share. The ``world`` and
``mask`` fixtures of ``conftest.py`` build it once per module.

Units: millimetres; poses camera-from-CT (``tr.R[i]``, ``tr.t[i]``).
"""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from calyxcheck.camera import Camera
from calyxcheck.reconstruction import FrameSet
from calyxcheck.synth.anatomy import AnatomyParams
from calyxcheck.synth.phantom import build_phantom
from calyxcheck.synth.render import Scene, render_frame
from calyxcheck.synth.texture import WallTexture
from calyxcheck.synth.trajectory import generate_trajectory

CAM = Camera.endoscope(256)


def build_world():
    """(phantom, scene, reference trajectory) of seed 11: 4 minor calyces on 2 majors."""
    ph = build_phantom(11, AnatomyParams(n_minor=(4, 4), n_major=(2, 2)))
    lo, hi = ph.anatomy.bbox()
    scene = Scene(ph.wall, ph.stones, WallTexture.bake(11, lo, hi))
    tr = generate_trajectory(ph, "reference", np.random.default_rng(11), speed_scale=1.0)
    return ph, scene, tr


def eroded_field_mask() -> np.ndarray:
    """(256, 256) uint8 field-stop mask of CAM, eroded 4 px as the features stage does."""
    return cv2.erode(CAM.field_mask().astype(np.uint8) * 255, np.ones((9, 9), np.uint8))


def render(scene, tr, i) -> np.ndarray:
    """Frame ``i`` of the trajectory as a (256, 256, 3) uint8 BGR image (motion blur from
    frame i - 1)."""
    fr = render_frame(scene, CAM, tr.R[i], tr.t[i], np.random.default_rng(i),
                      prev_pose=(tr.R[i - 1], tr.t[i - 1]))
    return fr.image


def angle_deg(R) -> float:
    """The rotation angle of a (3, 3) rotation matrix, degrees."""
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def transit_pairs(tr, gap: int, n: int) -> list[int]:
    """Frames i where the camera translates >= 1.5 mm and turns < 10° by frame i + gap (the
    sweeps inside cups are rotation-dominated and leave the essential matrix ill-posed)."""
    c = tr.position_mm
    ok = []
    for i in range(50, tr.n_frames - gap - 1, 7):
        turn = np.degrees(np.arccos(np.clip(tr.R[i, 2] @ tr.R[i + gap, 2], -1, 1)))
        if np.linalg.norm(c[i + gap] - c[i]) >= 1.5 and turn < 10:
            ok.append(i)
    return [ok[k] for k in np.linspace(0, len(ok) - 1, n).astype(int)]


def write_video_frames(tmp_path, scene, tr, frames, name="ref") -> FrameSet:
    """Render ``frames`` as the frames stage would write them (JPEGs, frames.parquet,
    mask.png) under ``tmp_path/frames/name``."""
    img_dir = tmp_path / "frames" / name / "images"
    img_dir.mkdir(parents=True)
    files = []
    for i in frames:
        f = f"{i:06d}.jpg"
        cv2.imwrite(str(img_dir / f), render(scene, tr, i), [cv2.IMWRITE_JPEG_QUALITY, 95])
        files.append(f)
    tab = pa.table({"frame": np.array(frames, np.int64), "t_s": np.array(frames) / 30.0, "file": files,
                    "sharpness": np.full(len(frames), 100.0), "brightness": np.full(len(frames), 100.0)})
    pq.write_table(tab, tmp_path / "frames" / name / "frames.parquet")
    cv2.imwrite(str(tmp_path / "frames" / name / "mask.png"), CAM.field_mask().astype(np.uint8) * 255)
    return FrameSet(name, img_dir, tmp_path / "frames" / name / "frames.parquet",
                    tmp_path / "frames" / name / "mask.png")
