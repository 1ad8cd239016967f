"""Stage 'mesh': CT label volume -> labelled triangle mesh, checked against the generator's truth.

One synthetic phantom (4 minor calyces) is built per module. Its label volume is written by the
tests themselves in every supported form -- NIfTI with the generator's flipped-x/y affine, NRRD
in LPS, a two-layer 3D Slicer ``.seg.nrrd``, an anisotropic (0.5 x 0.5 x 1.0 mm) volume with
all three axes flipped -- and each mesh is measured against the generator's exact wall:
``|sdf(vertex)|`` (mesh -> truth) and the distance from the true wall's vertices to the mesh
(truth -> mesh, open3d ray-casting scene). Labels are compared with the generator's own label
function just inside the wall.
"""

from __future__ import annotations

import logging

import nibabel as nib
import nrrd
import numpy as np
import open3d as o3d
import pyarrow.parquet as pq
import pytest
import trimesh

from calyxcheck.segmentation import (CTMesh, SegmentationError, build_ct_mesh, cli, mesh_main,
                                     read_calyx_table, read_label_volume, write_ct_mesh)
from calyxcheck.synth.anatomy import AnatomyParams
from calyxcheck.synth.phantom import build_phantom

TINY = AnatomyParams(n_minor=(4, 4), n_major=(2, 2))
LPS = np.diag([-1.0, -1.0, 1.0, 1.0])   # RAS <-> LPS (its own inverse)


# ----------------------------------------------------------------------------- writers
def write_nifti(path, data, affine):
    img = nib.Nifti1Image(np.asarray(data), affine)
    img.header.set_xyzt_units("mm", "sec")
    img.set_sform(affine, code=1)
    img.set_qform(affine, code=1)
    nib.save(img, str(path))
    return path


def nrrd_geometry(affine_ras):
    """'space directions' rows and 'space origin' of an LPS NRRD with this RAS affine."""
    a = LPS @ affine_ras
    return a[:3, :3].T.copy(), a[:3, 3].copy()


def write_nrrd_lps(path, data, affine_ras):
    dirs, origin = nrrd_geometry(affine_ras)
    nrrd.write(str(path), np.asarray(data), {"space": "left-posterior-superior",
                                             "space directions": dirs, "space origin": origin,
                                             "kinds": ["domain"] * 3})
    return path


def write_seg_nrrd(path, layers, affine_ras, segments):
    """``layers`` (n_layers, i, j, k); ``segments`` [(name, label_value, layer)]."""
    dirs, origin = nrrd_geometry(affine_ras)
    header = {"space": "left-posterior-superior",
              "space directions": np.vstack([np.full((1, 3), np.nan), dirs]),
              "space origin": origin, "kinds": ["list", "domain", "domain", "domain"]}
    for n, (name, value, layer) in enumerate(segments):
        header[f"Segment{n}_ID"] = f"Segment_{n}"
        header[f"Segment{n}_Name"] = name
        header[f"Segment{n}_LabelValue"] = str(value)
        header[f"Segment{n}_Layer"] = str(layer)
    nrrd.write(str(path), np.asarray(layers), header)
    return path


def write_tsv(path, rows, header=("label", "name")):
    path.write_text("\n".join("\t".join(map(str, r)) for r in [header, *rows]) + "\n")
    return path


# ----------------------------------------------------------------------------- truth
def normals_of(mesh: CTMesh) -> np.ndarray:
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).vertex_normals


def truth_to_mesh(ph, mesh: CTMesh) -> np.ndarray:
    """(n_wall,) distance, mm, from each true wall vertex to the mesh surface."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(ph.wall.vertices.astype(np.float32))).numpy()


def metrics(ph, mesh: CTMesh) -> dict:
    d = np.abs(ph.anatomy.sdf(mesh.vertices))
    back = truth_to_mesh(ph, mesh)
    _, truth_labels = ph.anatomy.sdf_and_labels(mesh.vertices - 0.3 * normals_of(mesh))
    m = {"mean": d.mean(), "p99": np.percentile(d, 99), "within_half_mm": (d <= 0.5).mean(),
         "back_mean": back.mean(), "back_p99": np.percentile(back, 99), "back_max": back.max(),
         "label_agreement": (truth_labels == mesh.vertex_labels).mean()}
    print({k: round(float(v), 4) for k, v in m.items()})
    return m


def assert_like_truth(ph, mesh, mean=0.1, p99=0.3, back_max=0.5):
    m = metrics(ph, mesh)
    assert m["within_half_mm"] >= 0.99
    assert m["mean"] < mean and m["p99"] < p99
    assert m["back_mean"] < mean and m["back_max"] <= back_max
    assert m["label_agreement"] >= 0.97
    assert mesh.watertight and trimesh.Trimesh(mesh.vertices, mesh.faces).is_watertight
    assert mesh.to_trimesh().volume > 0
    return m


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def ph():
    return build_phantom(3, TINY)


@pytest.fixture(scope="module")
def table(ph):
    return {row["label"]: row["name"] for row in ph.anatomy.calyx_table()}


@pytest.fixture(scope="module")
def files(ph, table, tmp_path_factory):
    d = tmp_path_factory.mktemp("ct")
    tsv = write_tsv(d / "P_calyces.tsv", sorted(table.items()))
    nii = write_nifti(d / "P.nii.gz", ph.nifti_data(), ph.nifti_affine())
    return {"dir": d, "tsv": tsv, "nii": nii}


@pytest.fixture(scope="module")
def nifti_run(files, tmp_path_factory):
    """The whole stage through :func:`main` on the NIfTI: (mesh, output paths)."""
    out = tmp_path_factory.mktemp("mesh")
    paths = (out / "ct_mesh.ply", out / "vertex_labels.parquet", out / "calyces.parquet")
    mesh = mesh_main(files["nii"], files["tsv"], *paths, conf={})
    return mesh, paths


@pytest.fixture(scope="module")
def nifti_mesh(nifti_run):
    return nifti_run[0]


# ----------------------------------------------------------------------------- NIfTI
def test_nifti_mesh_lies_on_the_true_wall(ph, nifti_mesh):
    # Measured: mean |sdf| 0.046 mm, p99 0.158 mm; truth -> mesh mean 0.049, max 0.25 mm.
    assert_like_truth(ph, nifti_mesh)


def test_nifti_mesh_is_closed_and_faces_outwards(ph, nifti_mesh):
    mesh = nifti_mesh
    volume = mesh.to_trimesh().volume
    assert volume == pytest.approx(ph.wall.volume, rel=0.03)
    n = normals_of(mesh)
    outside = ph.anatomy.sdf(mesh.vertices + 0.25 * n)
    inside = ph.anatomy.sdf(mesh.vertices - 0.25 * n)
    assert (outside > inside).mean() > 0.99
    assert len(mesh.faces) <= 60000


def test_every_calyx_is_on_the_mesh_with_its_name_centroid_and_area(ph, table, nifti_mesh):
    mesh = nifti_mesh
    assert set(np.unique(mesh.vertex_labels)) == {1, *table}        # never 0: all on the lumen
    assert [c["calyx_id"] for c in mesh.calyces] == sorted(table)
    wall_n = ph.wall.vertex_normals                                    # outwards (positive volume)
    _, wall_labels = ph.anatomy.sdf_and_labels(ph.wall.vertices - 0.3 * wall_n)
    wall_area = np.zeros(len(ph.wall.vertices))
    for i in range(3):
        np.add.at(wall_area, ph.wall.faces[:, i], ph.wall.area_faces / 3)
    for c in mesh.calyces:
        assert c["name"] == table[c["calyx_id"]]
        on = wall_labels == c["calyx_id"]
        truth_c = (ph.wall.vertices[on] * wall_area[on, None]).sum(0) / wall_area[on].sum()
        got = np.array([c["centroid_x_mm"], c["centroid_y_mm"], c["centroid_z_mm"]])
        assert np.linalg.norm(got - truth_c) < 0.5
        assert c["area_mm2"] == pytest.approx(wall_area[on].sum(), rel=0.05)
        assert c["n_vertices"] == int((mesh.vertex_labels == c["calyx_id"]).sum())


def test_written_files_round_trip(nifti_run):
    mesh, (ply, labels, calyces) = nifti_run
    loaded = trimesh.load(ply, process=False)
    assert np.array_equal(loaded.vertices, mesh.vertices)
    assert np.array_equal(loaded.faces, mesh.faces)
    lab = pq.read_table(labels)
    assert lab.schema.field("vertex").type == "int64"
    assert lab.schema.field("calyx_id").type == "int32"
    assert np.array_equal(lab["vertex"].to_numpy(), np.arange(len(mesh.vertices)))
    assert np.array_equal(lab["calyx_id"].to_numpy(), mesh.vertex_labels)
    cal = pq.read_table(calyces)
    assert cal.column_names == ["calyx_id", "name", "n_vertices", "centroid_x_mm",
                                "centroid_y_mm", "centroid_z_mm", "area_mm2"]
    assert cal.to_pylist() == mesh.calyces
    meta = cal.schema.metadata
    assert meta[b"pelvis_label"] == b"1" and meta[b"watertight"] == b"true"
    assert not list(ply.parent.glob(".*.tmp*"))                       # no temp files left


# ----------------------------------------------------------------------------- NRRD / seg.nrrd
def test_nrrd_in_lps_gives_the_same_mesh(ph, files, nifti_mesh, table):
    path = write_nrrd_lps(files["dir"] / "P.nrrd", ph.nifti_data(), ph.nifti_affine())
    vol = read_label_volume(path)
    assert np.allclose(vol.affine, ph.nifti_affine())
    assert vol.segment_names == {}
    mesh = build_ct_mesh(vol, table)
    assert np.abs(mesh.vertices - nifti_mesh.vertices).max() < 0.01
    assert np.array_equal(mesh.faces, nifti_mesh.faces)
    assert np.array_equal(mesh.vertex_labels, nifti_mesh.vertex_labels)


def test_two_layer_seg_nrrd_gives_the_same_mesh_and_its_names(ph, files, nifti_mesh, table):
    data = ph.nifti_data()
    upper = [lab for lab, name in table.items() if name.startswith("upper")]
    in_layer1 = np.isin(data, upper)
    layers = np.stack([np.where(in_layer1, 0, data), np.where(in_layer1, data, 0)])
    names = {lab: f"Calyx {name}" for lab, name in table.items()}
    segments = [("Pelvis and ureter", 1, 0)] + [(names[lab], lab, 1 if lab in upper else 0)
                                                for lab in sorted(table)]
    path = write_seg_nrrd(files["dir"] / "P.seg.nrrd", layers.astype(np.uint8), ph.nifti_affine(),
                          segments)
    vol = read_label_volume(path)
    assert vol.segment_names == {1: "Pelvis and ureter", **names}
    assert np.array_equal(vol.labels, data)
    mesh = build_ct_mesh(vol, None)
    assert np.abs(mesh.vertices - nifti_mesh.vertices).max() < 0.01
    assert np.array_equal(mesh.vertex_labels, nifti_mesh.vertex_labels)
    assert {c["calyx_id"]: c["name"] for c in mesh.calyces} == names   # pelvis is not a calyx


# ----------------------------------------------------------------------------- anisotropic
def test_anisotropic_voxels_and_flipped_axes(ph, files, table):
    # Every other z slice of the NIfTI storage (0.5 x 0.5 x 1.0 mm voxels, point-sampled at the
    # new voxel centres), stored with z reversed too: all three axes flipped, det < 0.
    data = ph.nifti_data()[:, :, ::2][:, :, ::-1]
    affine = ph.nifti_affine().copy()
    affine[:3, 2] *= 2.0
    nz = data.shape[2]
    affine[:3, 3] += affine[:3, 2] * (nz - 1)
    affine[:3, 2] *= -1.0
    assert np.linalg.det(affine[:3, :3]) < 0
    path = write_nifti(files["dir"] / "P_aniso.nii.gz", data, affine)
    vol = read_label_volume(path)
    assert np.allclose(vol.spacing_mm, [0.5, 0.5, 1.0])
    mesh = build_ct_mesh(vol, table)
    # Measured: mean |sdf| 0.064 mm, p99 0.265 mm; truth -> mesh max 0.40 mm (< 1 z voxel).
    assert_like_truth(ph, mesh, mean=0.12, p99=0.4, back_max=0.75)
    assert {c["calyx_id"] for c in mesh.calyces} == set(table)


def test_world_order_grid_in_ras_nrrd(ph, files, table):
    # The generator's own grid (axes = world axes, no flips) in an RAS NRRD: a different storage
    # and frame, the same surface.
    dirs = np.eye(3) * ph.voxel_mm
    path = files["dir"] / "P_ras.nrrd"
    nrrd.write(str(path), ph.labels, {"space": "right-anterior-superior", "space directions": dirs,
                                      "space origin": ph.origin})
    mesh = build_ct_mesh(read_label_volume(path), table)
    assert_like_truth(ph, mesh)


# ----------------------------------------------------------------------------- decimation
@pytest.mark.parametrize("budget", [15000, 4000])
def test_decimation_keeps_the_budget_labels_and_accuracy(ph, files, table, budget):
    vol = read_label_volume(files["nii"])
    mesh = build_ct_mesh(vol, table, face_budget=budget)
    assert len(mesh.faces) <= budget
    assert set(np.unique(mesh.vertex_labels)) == {1, *table}
    # Measured (15000 / 4000 faces): mean |sdf| 0.053 / 0.059 mm, p99 0.163 / 0.175 mm.
    m = metrics(ph, mesh)
    assert m["mean"] < 0.15 and m["back_mean"] < 0.15 and m["label_agreement"] >= 0.97
    assert mesh.watertight == trimesh.Trimesh(mesh.vertices, mesh.faces).is_watertight
    assert mesh.to_trimesh().volume > 0


# ----------------------------------------------------------------------------- errors
def small_volume(labels=(1,), shape=(24, 24, 24)):
    """A ball of label 1 with a small ball per further label at its +x side."""
    g = np.indices(shape).transpose(1, 2, 3, 0) - np.array(shape) / 2
    vol = np.zeros(shape, np.uint8)
    vol[np.linalg.norm(g, axis=-1) < 7] = labels[0]
    for n, lab in enumerate(labels[1:]):
        vol[np.linalg.norm(g - [6, 4 * n - 4, 0], axis=-1) < 3] = lab
    return vol


@pytest.mark.parametrize("name", ["bad.nii.gz", "bad.nii", "bad.nrrd", "bad.seg.nrrd"])
def test_unreadable_file(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"\x1f\x8b this is not a volume" * 10)
    with pytest.raises(SegmentationError, match=name.replace(".", r"\.")):
        read_label_volume(path)


def test_missing_or_unknown_file(tmp_path):
    with pytest.raises(SegmentationError, match="not found"):
        read_label_volume(tmp_path / "nothing.nii.gz")
    (tmp_path / "ct.mha").write_bytes(b"x")
    with pytest.raises(SegmentationError, match=r"ct\.mha.*unknown CT volume format"):
        read_label_volume(tmp_path / "ct.mha")


def test_intensity_volume_is_not_a_label_volume(tmp_path):
    path = write_nifti(tmp_path / "ct.nii.gz", small_volume().astype(np.float32) * 0.37, np.eye(4))
    with pytest.raises(SegmentationError, match=r"ct\.nii\.gz.*non-integer"):
        read_label_volume(path)


def test_no_calyx_labels(tmp_path):
    path = write_nifti(tmp_path / "pelvis_only.nii.gz", small_volume((1,)), np.eye(4))
    vol = read_label_volume(path)
    with pytest.raises(SegmentationError, match=r"pelvis_only\.nii\.gz: no calyx labels"):
        build_ct_mesh(vol, None)
    empty = write_nifti(tmp_path / "empty.nii.gz", np.zeros((5, 5, 5), np.uint8), np.eye(4))
    with pytest.raises(SegmentationError, match=r"empty\.nii\.gz.*empty"):
        build_ct_mesh(read_label_volume(empty), None)


def test_calyx_table_label_missing_from_the_volume(tmp_path):
    ct = write_nifti(tmp_path / "ct.nii.gz", small_volume((1, 2, 3)), np.eye(4))
    tsv = write_tsv(tmp_path / "calyces.tsv", [(2, "upper"), (3, "middle"), (7, "lower")])
    with pytest.raises(SegmentationError) as err:
        mesh_main(ct, tsv, tmp_path / "m.ply", tmp_path / "l.parquet", tmp_path / "c.parquet")
    msg = str(err.value)
    assert "7 ('lower')" in msg and "calyces.tsv" in msg and "ct.nii.gz" in msg
    assert not (tmp_path / "m.ply").exists()


def test_label_not_in_the_table_is_a_calyx_with_a_warning(tmp_path, caplog):
    vol = read_label_volume(write_nifti(tmp_path / "ct.nii.gz", small_volume((1, 2, 3)), np.eye(4)))
    with caplog.at_level(logging.WARNING, logger="calyxcheck.segmentation"):
        mesh = build_ct_mesh(vol, {2: "upper"})
    assert {c["calyx_id"]: c["name"] for c in mesh.calyces} == {2: "upper", 3: "label_3"}
    assert any("label 3 is not in" in r.getMessage() for r in caplog.records)


def test_overlapping_seg_nrrd_layers_name_both_segments(tmp_path):
    base = small_volume((1, 2))
    layers = np.stack([(base > 0).astype(np.uint8), (base == 2).astype(np.uint8) * 2])
    path = write_seg_nrrd(tmp_path / "ct.seg.nrrd", layers, np.eye(4),
                          [("pelvis", 1, 0), ("upper calyx", 2, 1)])
    with pytest.raises(SegmentationError, match=r"ct\.seg\.nrrd.*overlapping.*'pelvis' and "
                                                r"'upper calyx'"):
        read_label_volume(path)


def test_seg_nrrd_segments_sharing_a_label_value(tmp_path):
    base = small_volume((1, 2))
    layers = np.stack([(base == 1).astype(np.uint8), (base == 2).astype(np.uint8)])
    path = write_seg_nrrd(tmp_path / "ct.seg.nrrd", layers, np.eye(4),
                          [("pelvis", 1, 0), ("upper calyx", 1, 1)])
    with pytest.raises(SegmentationError,
                       match=r"ct\.seg\.nrrd.*'pelvis'.*'upper calyx'.*label value 1"):
        read_label_volume(path)


@pytest.mark.parametrize("rows, header, match", [
    ([(2, "a")], ("label", "calyx"), "without column.*name"),
    ([("two", "a")], ("label", "name"), "line 2: label 'two' is not an integer"),
    ([(2, "a"), (3, "b"), (2, "c")], ("label", "name"), "line 4: label 2 is listed twice.*line 2"),
    ([(0, "a")], ("label", "name"), "must be >= 1"),
])
def test_calyx_table_errors(tmp_path, rows, header, match):
    path = write_tsv(tmp_path / "calyces.tsv", rows, header)
    with pytest.raises(SegmentationError, match=r"calyces\.tsv.*" + match):
        read_calyx_table(path)


def test_calyx_table_missing_file(tmp_path):
    with pytest.raises(SegmentationError, match=r"none\.tsv: calyx table not found"):
        read_calyx_table(tmp_path / "none.tsv")


# ----------------------------------------------------------------------------- command line
def test_cli(tmp_path, caplog):
    ct = write_nifti(tmp_path / "ct.nii.gz", small_volume((1, 2, 3)), np.diag([0.5, 0.5, 0.5, 1]))
    tsv = write_tsv(tmp_path / "calyces.tsv", [(2, "upper"), (3, "lower")])
    out = tmp_path / "out"
    assert cli([str(ct), "--calyces", str(tsv), "--out", str(out), "--face-budget", "500"]) == 0
    assert len(trimesh.load(out / "ct_mesh.ply", process=False).faces) <= 500
    assert pq.read_table(out / "calyces.parquet")["name"].to_pylist() == ["upper", "lower"]
    assert pq.read_table(out / "vertex_labels.parquet").num_rows > 0
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"junk")
    with caplog.at_level(logging.ERROR):
        assert cli([str(bad), "--out", str(tmp_path / "out2")]) == 2
    assert "bad.nii.gz" in caplog.text
    assert not (tmp_path / "out2").exists()


def test_a_bad_mesh_writes_nothing(tmp_path, nifti_mesh):
    bad = CTMesh(nifti_mesh.vertices, nifti_mesh.faces, nifti_mesh.vertex_labels,
                 [{"calyx_id": "x"}], True)
    with pytest.raises(Exception):
        write_ct_mesh(bad, tmp_path / "m.ply", tmp_path / "l.parquet", tmp_path / "c.parquet")
    assert not list(tmp_path.iterdir())
