"""The whole pipeline on a tiny cohort inside an external anatomy (issue 28).

A three-calyx collecting system is written as a surface mesh in LPS, as a lab would export it
from 3D Slicer; ``synthesize(anatomies=[...])`` renders a tiny cohort inside it (automatic calyx
labels, a 3 mm scope) at 192 px, and Snakemake's default target runs on it. The figures are
checked against the cohort's ground truth with the pipeline's own targets.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2  # noqa: F401  (before anything that may import pycolmap)
import pytest

from calyxcheck.synth.anatomy import AnatomyParams
from calyxcheck.synth.cohort import synthesize
from calyxcheck.synth.external import AnatomySource
from calyxcheck.synth.phantom import build_phantom

# renders a cohort of its own and runs the whole workflow on it (~3.5 min alone, ~5 beside the
# rest of the suite): make test-extended
pytestmark = [pytest.mark.slow, pytest.mark.extended]

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).parent / "snakemake"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("external")
    wall = build_phantom(7, AnatomyParams(n_minor=(3, 3), n_major=(2, 2))).wall.copy()
    wall.vertices[:, :2] *= -1                   # RAS -> LPS, 3D Slicer's STL frame
    wall.export(root / "kidney.stl")
    synthesize(root / "data", preset="tiny", seed=5, results=root / "results", workers=2,
               image_px=192, anatomies=[AnatomySource(root / "kidney.stl")])
    proc = subprocess.run(
        [str(SNAKEMAKE), "--snakefile", str(REPO / "Snakefile"), "-d", str(root / "work"),
         "--cores", "2", "--configfile", str(root / "data" / "config.yaml")],
        capture_output=True, text=True, timeout=3000, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    return root


def test_the_cohort_is_a_cohort_inside_the_file(run):
    meta = json.loads((run / "data" / "ground_truth" / "cohort.json").read_text())
    ph = meta["phantoms"]["phantom-A"]
    assert ph["family"] == "external" and ph["source"].endswith("kidney.stl")
    assert len(ph["calyces"]) == 3 and ph["clearance_mm"] == 1.5
    # the references enter every calyx and sweep it: most of each calyx's wall was in view
    import csv

    with open(run / "data" / "ground_truth" / "seen_fraction.tsv", newline="") as fh:
        seen = [float(r["seen_fraction"]) for r in csv.DictReader(fh, delimiter="\t")
                if r["video_id"] == "phantom-A_ref1"]
    assert len(seen) == 3 and min(seen) >= 0.7, seen


def test_stage_1_and_2_meet_their_targets_inside_it(run):
    s = json.loads((run / "results" / "evaluation" / "summary.json").read_text())
    ref = s["reference"]["phantom-A"]
    assert ref["registered_fraction"] >= 0.9, ref
    assert ref["gt_pose_error_mean_mm"] <= 1.0, ref          # cameras vs the truth
    assert ref["chamfer_mean_mm"] <= 0.6, ref
    assert s["localized_fraction"] >= 0.9, s
    assert s["query_pose_error_mm"]["median"] <= 1.5, s["query_pose_error_mm"]
    c = s["classification"]
    assert c["n_calyces"] == 6 and c["n_correct"] >= 5, c
