"""Tiny hand-built cohorts for the workflow tests, and the Snakemake runner they share.

A cohort (:func:`make_cohort`) is two tiny videos of a textured disc on black
(:func:`write_disc_video`: known field stop, sub-pixel truth), the two sample sheets and a
config under ``root``; :func:`snakemake` runs the workflow on it as a subprocess with ``-d``
pointing there, so its ``.snakemake/`` bookkeeping never touches the repository.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2  # before anything that might import pycolmap (see DESIGN.md)
import duckdb
import numpy as np
import yaml

from calyxcheck.camera import Camera
from calyxcheck.synth.charuco import BOARD_DEFAULT, write_calibration_set

# ----------------------------------------------------------------------------- videos
FPS = 30.0


def disc_coverage(width, height, cx, cy, r, ss=4):
    """Fraction of each pixel inside the circle, by ``ss x ss`` supersampling; (h, w) float."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    cov = np.zeros((height, width))
    for dy in off:
        for dx in off:
            cov += (x + dx - cx) ** 2 + (y + dy - cy) ** 2 <= r * r
    return cov / ss**2


def write_disc_video(path, n_frames=20, width=112, height=104, cx=55.3, cy=50.7, r=44.2,
                     blurred=(), gain=1.0, seed=0):
    """Write a textured disc on black; frames in ``blurred`` get a Gaussian blur (sigma 2.5 px).

    The texture (grey 60-255 in 4 px blocks) moves 1 px down and 2 px right per frame, as a
    scope would drift over a wall. ``gain=0`` writes an all-black video.
    """
    rng = np.random.default_rng(seed)
    tex = rng.integers(60, 256, size=(height // 4 + n_frames, width // 4 + n_frames)).astype(np.uint8)
    tex = cv2.resize(tex, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST).astype(np.float64)
    cov = disc_coverage(width, height, cx, cy, r)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (width, height))
    assert writer.isOpened()
    for i in range(n_frames):
        img = tex[i:i + height, 2 * i:2 * i + width]
        if i in blurred:
            img = cv2.GaussianBlur(img, (0, 0), 2.5)
        img = np.clip(img * cov * gain, 0, 255).astype(np.uint8)
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


# ----------------------------------------------------------------------------- cohorts
REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).parent / "snakemake"
SCHEMAS = REPO / "workflow" / "schemas"

HEADER = ["video_id", "phantom_id", "role", "operator_id", "speed", "guidance", "session_date",
          "scope_id", "path", "em_path"]
VIDEO_ROWS = [
    ["ref.1", "P1", "reference", "expert", "slow", "none", "2024-03-01", "scope-A", "videos/ref.1.mp4", ""],
    ["q1", "P1", "query", "t01", "normal", "verbal", "2024-03-02", "scope-A", "videos/q1.mp4", "em/q1.tsv"],
]
N_FRAMES = {"ref.1": 12, "q1": 9}
STRIDE = 3


def write_tsv(path: Path, header, rows) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join("\t".join(r) for r in [header, *rows]) + "\n")
    return path


def make_cohort(root: Path, rows=None, extra_config=None, black=()) -> Path:
    """Write videos, sheets and ``cohort.yaml`` under ``root``; return the config path."""
    rows = VIDEO_ROWS if rows is None else rows
    data = root / "data"
    for i, row in enumerate(rows):
        video = data / row[8]
        if not video.exists() and row[8].endswith(".mp4"):
            video.parent.mkdir(parents=True, exist_ok=True)
            write_disc_video(video, n_frames=N_FRAMES.get(row[0], 8), seed=i,
                             gain=0.0 if row[0] in black else 1.0)
    write_tsv(data / "videos.tsv", HEADER, rows)
    write_small_ct(data / "ct")
    if not (data / "calibration" / "scope-A").exists():
        write_calibration_set(data / "calibration" / "scope-A", Camera.endoscope(256), BOARD_DEFAULT,
                              n_images=10, seed=0)
    write_tsv(data / "phantoms.tsv", ["phantom_id", "ct_path", "calyx_table"],
              [["P1", "ct/P1.nii.gz", "ct/P1_calyces.tsv"], ["P2", "ct/P2.nrrd", "ct/P2_calyces.tsv"]])
    config = {
        "samples": "data/videos.tsv",
        "phantoms": "data/phantoms.tsv",
        "results": "results",
        "calibration": {"scopes": {"scope-A": "data/calibration/scope-A"}},
        "frames": {"stride": STRIDE},
        **(extra_config or {}),
    }
    path = root / "cohort.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def write_small_ct(folder: Path) -> None:
    """A NIfTI (P1) and an NRRD (P2) label volume: a pelvis ball with two calyx balls."""
    import nibabel as nib
    import nrrd

    folder.mkdir(parents=True, exist_ok=True)
    g = np.indices((24, 24, 24)).transpose(1, 2, 3, 0) - 12.0
    vol = np.zeros((24, 24, 24), np.uint8)
    vol[np.linalg.norm(g, axis=-1) < 7] = 1
    for n, lab in enumerate((2, 3)):
        vol[np.linalg.norm(g - [6, 8 * n - 4, 0], axis=-1) < 3] = lab
    affine = np.diag([0.5, 0.5, 0.5, 1.0])
    if not (folder / "P1.nii.gz").exists():
        nib.save(nib.Nifti1Image(vol, affine), str(folder / "P1.nii.gz"))
        nrrd.write(str(folder / "P2.nrrd"), vol, {"space": "left-posterior-superior",
                                                  "space directions": np.diag([0.5, 0.5, 0.5]),
                                                  "space origin": np.zeros(3)})
    for p in ("P1", "P2"):
        write_tsv(folder / f"{p}_calyces.tsv", ["label", "name"], [["2", "upper"], ["3", "lower"]])


def config_of(root: Path) -> dict:
    return yaml.safe_load((root / "cohort.yaml").read_text())


# The hand-made cohort's disc videos cannot be reconstructed, so these tests stop the DAG at the
# stages they exercise (the tiny synthetic cohort runs the whole pipeline elsewhere).
UNTIL = ("--until", "frames", "mesh", "calibrate")


def snakemake(root: Path, *args: str, profile: str = "none",
              configfiles=("cohort.yaml",), until=UNTIL) -> subprocess.CompletedProcess:
    cmd = [str(SNAKEMAKE), "-s", str(REPO / "Snakefile"), "-d", str(root),
           "--configfile", *(str(root / c) for c in configfiles),
           "--workflow-profile", profile, *args, *until]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def plans_nothing(text: str) -> bool:
    """A dry run that would run no job (with --until Snakemake prints an empty job table)."""
    return "Nothing to be done" in text or re.search(r"^total\s+0$", text, re.M) is not None


def output(proc: subprocess.CompletedProcess) -> str:
    return proc.stdout + proc.stderr


# ----------------------------------------------------------------------------- the cohort database
def rows_of(db, sql):
    con = duckdb.connect(str(db), read_only=True)
    try:
        cur = con.execute(sql)
        cols = [d[0] for d in cur.description]
        return [dict(zip(cols, r)) for r in cur.fetchall()]
    finally:
        con.close()
