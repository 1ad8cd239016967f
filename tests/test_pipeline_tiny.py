"""The whole pipeline on the synthetic ``tiny`` cohort, measured against its ground truth.

One phantom (four calyces), two reference videos, an EM-tracked expert query and a trainee with
erratic, blurred stretches. The module fixture generates the cohort and runs Snakemake's default
target once (frames, calibration, mesh, reference SfM + CT registration + accuracy, then for
each query video localization, visibility, visitation, QA pictures and evaluation); the tests
read what it wrote. It is the slowest test module (several minutes on two cores).

Everything runs with the defaults. (With every third frame instead of every second, the
reference model of this cohort shrank one calyx branch five-fold at its junction, which no
registration can repair: the frame stride is not a knob to save CI time.)
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from calyxcheck.synth.cohort import synthesize

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).parent / "snakemake"
SEED = 3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    synthesize(root / "data", preset="tiny", seed=SEED, results=root / "results", workers=2)
    proc = subprocess.run(
        [str(SNAKEMAKE), "--snakefile", str(REPO / "Snakefile"), "-d", str(root / "work"),
         "--cores", "2", "--configfile", str(root / "data" / "config.yaml")],
        capture_output=True, text=True, timeout=3000, check=False)
    logs = "\n".join(f"--- {p}\n{p.read_text()[-3000:]}" for p in sorted((root / "results" / "logs").rglob("*.log"))
                     if "Error" in p.read_text())
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:] + logs
    return root / "results"


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def test_reference_model_is_accurate(run):
    acc = _json(run / "reference" / "phantom-A" / "accuracy.json")
    assert acc["registered_fraction"] >= 0.9, acc
    assert acc["reprojection_px"] <= 1.0, acc
    assert acc["chamfer_mean_mm"] <= 0.5, acc
    assert acc["hausdorff99_mm"] <= 3.0, acc
    assert acc["gt_pose_error_mean_mm"] <= 1.0, acc
    assert acc["em_pose_error_mean_mm"] <= 1.5, acc


def test_expert_query_is_localized_against_ground_truth(run):
    ev = _json(run / "evaluation" / "phantom-A_expert.json")
    gt = ev["ground_truth"]
    assert gt["localized_fraction_sharp"] >= 0.9, gt
    assert gt["median_mm"] <= 1.5 and gt["mean_mm"] <= 2.0, gt
    assert gt["n_gross"] == 0, gt
    assert ev["em"]["mean_mm"] <= 2.0, ev["em"]


def test_poses_table_follows_the_contract(run):
    tab = pq.read_table(run / "poses" / "phantom-A_trainee-1.parquet")
    assert tab.column_names == ["frame", "t_s", "localized", "reason", "qw", "qx", "qy", "qz",
                                "tx", "ty", "tz", "n_inliers", "interpolated"]
    rows = tab.to_pylist()
    assert all((r["reason"] is None) == r["localized"] for r in rows)
    assert all(r["qw"] != r["qw"] for r in rows if not r["localized"])  # NaN: no invented pose


def test_trainee_calyces_are_classified_against_annotations(run):
    for video in ("phantom-A_expert", "phantom-A_trainee-1"):
        cls = _json(run / "evaluation" / f"{video}.json")["classification"]
        assert cls["n_calyces"] == 4, cls
        assert cls["n_correct"] >= 3, cls


def test_qa_pictures_are_written(run):
    pics = sorted((run / "qa" / "phantom-A_expert").glob("*.png"))
    assert len(pics) == 8
