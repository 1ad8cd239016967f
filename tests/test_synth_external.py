"""Phantoms inside a lab's own anatomy (``calyxcheck synth --anatomy``, issue 28).

The "lab's anatomy" here is a generated one written as a surface mesh in LPS (as 3D Slicer
exports), so the truth is known: the automatic labels must find its calyces, the explorations
must stay in its lumen with the scope clear of the wall, and the CT written must be the file's.
"""

from __future__ import annotations

import csv
from pathlib import Path

import cv2  # noqa: F401  (before anything that may import pycolmap)
import numpy as np
import pytest

from calyxcheck.ctio import SegmentationError
from calyxcheck.synth.anatomy import AnatomyParams
from calyxcheck.synth.external import AnatomySource, external_phantom
from calyxcheck.synth.phantom import build_phantom
from calyxcheck.synth.trajectory import SCOPE_RADIUS_MM, generate_trajectory, trainee_intents

SMALL = AnatomyParams(n_minor=(3, 3), n_major=(2, 2))


def write_lps_mesh(path: Path, seed: int = 7):
    """A generated anatomy's wall as an STL in LPS (x, y negated); returns the phantom."""
    ph = build_phantom(seed, SMALL)
    mesh = ph.wall.copy()
    mesh.vertices[:, :2] *= -1
    mesh.export(path)
    return ph


@pytest.fixture(scope="module")
def external(tmp_path_factory):
    d = tmp_path_factory.mktemp("ext")
    truth = write_lps_mesh(d / "kidney.stl")
    return truth, external_phantom(AnatomySource(d / "kidney.stl"), seed=5), d


def test_the_calyces_of_the_file_are_found_where_they_are(external):
    truth, ph, _ = external
    assert len(ph.anatomy.calyces) == len(truth.anatomy.calyces) == 3
    # each true cup lies in one calyx of the automatic labels, a different one for each
    _, at_cups = ph.anatomy.sdf_and_labels(np.array([t.cup.center for t in truth.anatomy.calyces]))
    assert sorted(at_cups.tolist()) == sorted(c.label for c in ph.anatomy.calyces), at_cups
    # the written CT is the labelled lumen on the voxelized file's grid, in RAS
    lab = ph.nifti_data()
    assert sorted(set(np.unique(lab).tolist()) - {0, 1}) == [c["label"] for c in ph.anatomy.calyx_table()]
    ijk = np.argwhere(lab > 0)
    world = ijk @ ph.nifti_affine()[:3, :3].T + ph.nifti_affine()[:3, 3]
    assert truth.inside(world[::50], -0.8).mean() > 0.98, "the lumen is where the file has it"
    assert ph.wall.is_watertight


@pytest.mark.parametrize("style", ["reference", "expert", "trainee"])
def test_explorations_stay_in_the_lumen_with_the_scope_clear(external, style):
    truth, ph, _ = external
    rng = np.random.default_rng(3)
    intents = trainee_intents(ph.anatomy, rng) if style == "trainee" else None
    tr = generate_trajectory(ph, style, rng, intents, erratic_stretches=2 if style == "trainee" else 0,
                             speed_scale=1.6 if style == "reference" else 1.0,
                             clearance_mm=SCOPE_RADIUS_MM)
    # against the lumen the pipeline gets, and against the anatomy the file was made from
    assert ph.clearance(tr.position_mm).min() >= 0.95 * SCOPE_RADIUS_MM
    assert (-truth.anatomy.sdf(tr.position_mm)).min() >= SCOPE_RADIUS_MM - 0.5
    for cal in ph.anatomy.calyces:
        inside = (tr.in_calyx == cal.label).sum()
        if tr.intent[cal.label] == "visit":
            assert inside >= 10, f"{style}: {cal.name} visited but never entered"
        elif tr.intent[cal.label] in ("skip", "look-in"):
            assert inside <= 3, f"{style}: {cal.name} ({tr.intent[cal.label]}) entered"


def test_bad_anatomies_are_refused_with_the_file_named(tmp_path, external):
    _, _, d = external
    with pytest.raises(SegmentationError, match="none.tsv: calyx table not found"):
        external_phantom(AnatomySource(d / "kidney.stl", space="RAS", calyces=str(tmp_path / "none.tsv")), 1)
    empty = tmp_path / "empty.nii.gz"
    import nibabel as nib

    nib.save(nib.Nifti1Image(np.zeros((8, 8, 8), np.int16), np.eye(4)), str(empty))
    with pytest.raises(SegmentationError, match="empty.nii.gz"):
        external_phantom(AnatomySource(empty), 1)
    with pytest.raises(SegmentationError, match="surface meshes only"):
        external_phantom(AnatomySource(empty, space="LPS"), 1)


@pytest.mark.slow
def test_a_cohort_inside_the_file_is_written_like_a_generated_one(tmp_path):
    from calyxcheck.synth.cohort import synthesize

    write_lps_mesh(tmp_path / "kidney.stl")
    synthesize(tmp_path / "data", preset="tiny", seed=2, max_frames=20, workers=2,
               anatomies=[AnatomySource(tmp_path / "kidney.stl")])
    d = tmp_path / "data"
    with open(d / "phantoms.tsv", newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    assert [r["phantom_id"] for r in rows] == ["phantom-A"]
    from calyxcheck.ctio import read_calyx_table, read_label_volume

    vol = read_label_volume(d / rows[0]["ct_path"])
    names = read_calyx_table(d / rows[0]["calyx_table"])
    assert len(names) == 3 and set(names) <= set(np.unique(vol.labels).tolist())
    assert len(list((d / "videos").glob("*.mp4"))) == 4
    assert len(list((d / "ground_truth" / "poses").glob("*.parquet"))) == 4
