"""Automatic calyx labels (calyxcheck/calyxlabels.py) and surface meshes as CT input.

Ground truth: generated anatomies, whose CT carries one label per calyx; merged into one label,
they are labelled again and compared voxel by voxel. The real phantom segmentation in
``../shared/data/pcnl`` (development data a clone does not have) is run where present.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh

from calyxcheck import calyxlabels
from calyxcheck.calyxlabels import compare_labels, label_calyces, write_seg_nrrd
from calyxcheck.segmentation import (
    LabelVolume,
    SegmentationError,
    mesh_main,
    read_label_volume,
    read_surface_mesh,
)
from calyxcheck.synth.anatomy import generate_anatomy
from calyxcheck.synth.cohort import PRESETS
from calyxcheck.synth.phantom import anatomy_label_volume

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "pcnl" / "Calyx_Segmentation.seg.nrrd"


@pytest.fixture(scope="module")
def tiny_anatomy():
    """A generated 4-calyx anatomy (the tiny preset's family): true labels and the merged
    one-label volume."""
    labels, affine = anatomy_label_volume(generate_anatomy(3, PRESETS["tiny"].anatomy))
    truth = LabelVolume(labels, affine, {}, Path("tiny-anatomy-3"))
    merged = LabelVolume((labels > 0).astype(np.int32), affine, {}, Path("merged-3"))
    return truth, merged


@pytest.fixture(scope="module")
def tiny_labelled(tiny_anatomy):
    return label_calyces(tiny_anatomy[1])


def test_auto_labels_match_the_generated_truth(tiny_anatomy, tiny_labelled):
    truth, _ = tiny_anatomy
    s = compare_labels(truth.labels, tiny_labelled.volume.labels)
    assert s["n_true"] == 4 and s["n_auto"] == 4
    assert min(s["dice"].values()) >= 0.85, s["dice"]
    assert not s["split"] and not s["merged"]
    # the pelvis, ureter and majors keep label 1: most of the true pelvis voxels
    pelvis = truth.labels == 1
    assert (tiny_labelled.volume.labels[pelvis] == 1).mean() > 0.9
    # nothing outside the lumen is labelled, nothing inside is left out
    assert np.array_equal(tiny_labelled.volume.labels > 0, truth.labels > 0)


def test_thinning_backend_matches_the_generated_truth_too(tiny_anatomy):
    truth, merged = tiny_anatomy
    s = compare_labels(truth.labels, label_calyces(merged, {"skeleton": "thinning"}).volume.labels)
    assert s["n_true"] == s["n_auto"] == 4 and min(s["dice"].values()) >= 0.85, s["dice"]
    assert not s["split"] and not s["merged"]


def test_names_are_unique_and_ordered_superior_first(tiny_labelled):
    names = [c["name"] for c in tiny_labelled.calyces]
    assert len(set(names)) == len(names)
    assert all(n.split("-")[0] in ("upper", "middle", "lower") for n in names)
    assert all(n.split("-")[1] in ("anterior", "posterior") for n in names)
    z = [c["centroid_mm"][2] for c in tiny_labelled.calyces]
    assert names[0].startswith("upper") and names[-1].startswith("lower")
    assert z[0] == max(z)
    assert [c["label"] for c in tiny_labelled.calyces] == list(range(2, 2 + len(names)))


def test_the_centreline_tree_is_rooted_at_the_ureter(tiny_anatomy, tiny_labelled):
    tree = tiny_labelled.tree
    assert len(tree.edges) == len(tree.vertices) - 1         # a tree
    lumen = np.argwhere(tiny_anatomy[1].labels > 0)
    lowest = (lumen @ tiny_anatomy[1].affine[:3, :3].T + tiny_anatomy[1].affine[:3, 3])[:, 2].min()
    assert tree.vertices[tree.root, 2] < lowest + 5.0          # the ureter's end (mm)
    assert tree.labels[tree.root] == calyxlabels.PELVIS
    # every calyx has centreline vertices of its own
    assert set(tree.labels.tolist()) == {1, *[c["label"] for c in tiny_labelled.calyces]}


def test_seg_nrrd_round_trip_keeps_labels_names_and_frame(tiny_labelled, tmp_path):
    path = write_seg_nrrd(tiny_labelled, tmp_path / "labels.seg.nrrd")
    back = read_label_volume(path)
    assert np.array_equal(back.labels, tiny_labelled.volume.labels)
    np.testing.assert_allclose(back.affine, tiny_labelled.volume.affine, atol=1e-9)
    assert back.segment_names == tiny_labelled.volume.segment_names
    assert back.segment_names[1] == "pelvis"
    # the same labels, the same bytes: a rerun of the workflow is compared byte for byte, and
    # pynrrd stamps the writing time into the header
    again = write_seg_nrrd(tiny_labelled, tmp_path / "again.seg.nrrd")
    assert again.read_bytes() == path.read_bytes()
    assert b"(GMT)" not in path.read_bytes()[:512]          # no writing time, in any second


def test_an_edited_segmentation_is_used_as_given(tiny_labelled, tmp_path):
    """A reviewed .seg.nrrd (here two calyces merged and one renamed, as a person would in
    Slicer) goes through the mesh stage with its own labels, not new automatic ones."""
    lab = tiny_labelled
    edited = lab.volume.labels.copy()
    edited[edited == 3] = 2
    names = {k: v for k, v in lab.volume.segment_names.items() if k != 3}
    names[2] = "upper compound"
    review = calyxlabels.CalyxLabelling(LabelVolume(edited, lab.volume.affine, names, None),
                                        [c for c in lab.calyces if c["label"] != 3], lab.tree)
    src = write_seg_nrrd(review, tmp_path / "edited.seg.nrrd")
    out = tmp_path / "mesh"
    mesh = mesh_main(src, None, out / "ct_mesh.ply", out / "vertex_labels.parquet",
                     out / "calyces.parquet", out_calyx_tsv=out / "calyx_table.tsv")
    assert [(c["calyx_id"], c["name"]) for c in mesh.calyces] == \
        [(k, v) for k, v in sorted(names.items()) if k != 1]
    assert "calyx_labels" not in mesh.meta
    rows = (out / "calyx_table.tsv").read_text().splitlines()
    assert rows[0].split("\t") == ["label", "name", "centroid_x_mm", "centroid_y_mm",
                                   "centroid_z_mm", "volume_ml", "n_vertices"]
    assert rows[1].split("\t")[1] == "upper compound" and int(rows[1].split("\t")[-1]) > 0


def test_mesh_stage_labels_a_one_label_volume_and_writes_the_review_files(tiny_anatomy, tmp_path):
    import nibabel as nib

    _, merged = tiny_anatomy
    src = tmp_path / "one_label.nii.gz"
    img = nib.Nifti1Image(merged.labels.astype(np.uint8) * 6, merged.affine)   # label 6 alone
    img.set_sform(merged.affine, code=1)
    nib.save(img, src)
    out = tmp_path / "mesh"
    mesh = mesh_main(src, None, out / "ct_mesh.ply", out / "vertex_labels.parquet",
                     out / "calyces.parquet", out_segmentation=out / "labels.seg.nrrd",
                     out_calyx_tsv=out / "calyx_table.tsv", out_qa=out / "qa.png")
    assert len(mesh.calyces) == 4 and mesh.pelvis_label == 1 and mesh.watertight
    assert mesh.meta["calyx_labels"] == "auto"
    assert set(np.unique(mesh.vertex_labels)) == {1, 2, 3, 4, 5}
    import cv2

    qa = cv2.imread(str(out / "qa.png"))
    assert qa is not None and qa.shape[1] > 3 * qa.shape[0]        # three views and a legend
    assert read_label_volume(out / "labels.seg.nrrd").segment_names[2] == mesh.calyces[0]["name"]


# ----------------------------------------------------------------------------- surface meshes
@pytest.mark.parametrize("space", ["LPS", "RAS"])
def test_surface_mesh_lands_in_ras_whatever_its_space(space, tmp_path):
    """A box off the origin (centre (10, 5, -3) mm in the file): read as LPS its centre is
    (-10, -5, -3) RAS, read as RAS it stays; the volume is kept."""
    box = trimesh.creation.box(extents=(30, 20, 40))
    box.apply_translation((10, 5, -3))
    stl = tmp_path / "system.stl"
    box.export(stl)
    vol = read_surface_mesh(stl, space, voxel_mm=0.5)
    ijk = np.argwhere(vol.labels > 0)
    centre = (ijk @ vol.affine[:3, :3].T + vol.affine[:3, 3]).mean(axis=0)
    flip = np.array([-1.0, -1.0, 1.0]) if space == "LPS" else np.ones(3)
    np.testing.assert_allclose(centre, np.array([10.0, 5.0, -3.0]) * flip, atol=0.3)
    assert abs(len(ijk) * 0.125 / (30 * 20 * 40) - 1) < 0.03       # volume within 3 %


def test_surface_mesh_keeps_the_largest_body_and_says_so(tmp_path, caplog):
    big = trimesh.creation.icosphere(subdivisions=3, radius=12)
    small = trimesh.creation.icosphere(subdivisions=2, radius=3)
    small.apply_translation((40, 0, 0))
    (tmp_path / "two.ply").write_bytes(trimesh.util.concatenate([big, small]).export(file_type="ply"))
    with caplog.at_level(logging.WARNING):
        vol = read_surface_mesh(tmp_path / "two.ply", "RAS")
    assert "2 disconnected bodies" in caplog.text and "0.1" in caplog.text
    xyz = np.argwhere(vol.labels > 0) @ vol.affine[:3, :3].T + vol.affine[:3, 3]
    assert np.abs(xyz).max() < 12.5                                 # the small one is gone


def test_surface_mesh_with_a_small_hole_is_repaired(tmp_path, caplog):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=10)
    near = np.argsort(np.linalg.norm(sphere.triangles_center - [0, 0, 10], axis=1))
    sphere.update_faces(np.isin(np.arange(len(sphere.faces)), near[:3], invert=True))
    sphere.export(tmp_path / "holed.stl")                 # three faces, ~4 mm across, missing
    with caplog.at_level(logging.WARNING):
        vol = read_surface_mesh(tmp_path / "holed.stl", "RAS")
    assert "holes (up to 10 mm) were filled" in caplog.text
    assert abs((vol.labels > 0).sum() * 0.125 / sphere.volume - 1) < 0.03


def test_open_surface_mesh_is_a_clear_error(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=10)
    cap = sphere.triangles_center[:, 2] > 6.0          # an opening ~16 mm across at the top
    sphere.update_faces(~cap)
    sphere.export(tmp_path / "open.stl")
    with pytest.raises(SegmentationError, match=r"open\.stl: the surface is not closed"):
        read_surface_mesh(tmp_path / "open.stl")


def test_unknown_space_is_a_clear_error(tmp_path):
    trimesh.creation.box().export(tmp_path / "b.stl")
    with pytest.raises(SegmentationError, match=r"b\.stl: unknown space 'XYZ'"):
        read_surface_mesh(tmp_path / "b.stl", "XYZ")


def test_surface_mesh_with_a_calyx_table_is_refused(tmp_path):
    trimesh.creation.box(extents=(10, 10, 10)).export(tmp_path / "b.stl")
    (tmp_path / "t.tsv").write_text("label\tname\n2\tupper\n")
    out = tmp_path / "o"
    with pytest.raises(SegmentationError, match="carries no labels"):
        mesh_main(tmp_path / "b.stl", tmp_path / "t.tsv", out / "m.ply", out / "l.parquet",
                  out / "c.parquet")


# ----------------------------------------------------------------------------- reliability
def test_empty_segmentation_is_a_clear_error():
    vol = LabelVolume(np.zeros((10, 10, 10), np.int32), np.eye(4), {}, Path("empty.nii.gz"))
    with pytest.raises(SegmentationError, match=r"empty\.nii\.gz: the segmentation has no foreground"):
        label_calyces(vol)


def test_a_tube_without_branches_is_a_clear_error():
    """A straight tube has one path and no calyx: fewer than 2 terminal branches."""
    ii, jj, kk = np.mgrid[0:30, 0:30, 0:120]
    tube = ((ii - 15) ** 2 + (jj - 15) ** 2 <= 36) & (kk > 5) & (kk < 115)
    vol = LabelVolume(tube.astype(np.int32), np.diag([0.5, 0.5, 0.5, 1.0]), {}, Path("tube.nrrd"))
    with pytest.raises(SegmentationError, match=r"tube\.nrrd: the centreline tree has 0 terminal"):
        label_calyces(vol)


def test_unknown_option_is_refused():
    vol = LabelVolume(np.ones((4, 4, 4), np.int32), np.eye(4), {}, None)
    with pytest.raises(ValueError, match="teasar_sclae"):
        label_calyces(vol, {"teasar_sclae": 2})


def test_a_branch_that_owns_no_lumen_goes_back_to_the_pelvis():
    """Three calyx branches, the middle one owning 2 voxels (0.002 mL): it becomes pelvis, and
    the others keep their order, numbered without the gap."""
    tree = calyxlabels.CenterlineTree(np.zeros((4, 3)), np.array([[0, 1], [0, 2], [0, 3]]),
                                      np.ones(4), np.array([1, -1, -2, -3], np.int32), 0)
    vlab = np.array([1] * 10 + [-1] * 500 + [-2] * 2 + [-3] * 300, np.int32)
    branches = [[1, 0], [2, 0], [3, 0]]
    tree, kept, vlab2, n = calyxlabels._drop_empty(tree, branches, vlab, 0.001, 0.02, "x")
    assert n == 1 and kept == [[1, 0], [3, 0]]
    assert tree.labels.tolist() == [1, -1, 1, -2]
    assert (vlab2 == -1).sum() == 500 and (vlab2 == -2).sum() == 300 and (vlab2 == 1).sum() == 12


# ----------------------------------------------------------------------------- real data
@pytest.mark.skipif(not REAL.is_file(), reason=f"{REAL} is absent: the real phantom segmentation "
                                               "is development data in ../shared/data, not part "
                                               "of a clone")
@pytest.mark.slow    # the real 512x512x324 segmentation (~13 s)
def test_real_phantom_segmentation_gets_calyx_labels(tmp_path):
    """The real phantom's one-segment CT (dilated, 39 mL): a watertight mesh with 7-13 calyces
    (the range of real collecting systems) that are each a connected part of the wall."""
    out = tmp_path / "real"
    mesh = mesh_main(REAL, None, out / "ct_mesh.ply", out / "vertex_labels.parquet",
                     out / "calyces.parquet", out_qa=out / "qa.png")
    assert mesh.watertight and mesh.meta["calyx_labels"] == "auto"
    assert 7 <= len(mesh.calyces) <= 13, [c["name"] for c in mesh.calyces]
    assert len({c["name"] for c in mesh.calyces}) == len(mesh.calyces)
    # two of its branches run inside the dilated lower pelvis and own 2-3 voxels: no calyx
    # without a wall of its own is kept
    assert min(c["n_vertices"] for c in mesh.calyces) >= 50, \
        [(c["name"], c["n_vertices"]) for c in mesh.calyces]
    assert (out / "qa.png").stat().st_size > 10_000
