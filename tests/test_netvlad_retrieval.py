"""NetVLAD as the global retrieval of both stages (``reconstruct.netvlad_checkpoint`` /
``localize.netvlad_checkpoint``), default off.

A small random checkpoint (:func:`calyxcheck.netvlad.save_random_checkpoint`): these tests check
the wiring -- the descriptors stored with the reference, the index reading them, the query
frames described in the feature threads, the errors -- not NetVLAD's retrieval quality. The
reference is the short translation stretch of tests/test_backends.py.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scenes import CAM, eroded_field_mask, render, write_video_frames

from calyxcheck.camera import camera_center, qt_to_pose
from calyxcheck.localization import LocalizationError, ReferenceIndex, localize_video
from calyxcheck.netvlad import ENCODER_DIM, NetVLADDescriptor, save_random_checkpoint
from calyxcheck.reconstruction import ReconstructionError, feature_mask, reconstruct
from calyxcheck.registration import apply_similarity, umeyama

K = 8                                   # clusters: D = 8 * 512 = 4096
RESIZE_PX = 128                         # the network sees 128 px frames: 4x faster than 256 px
REF_FRAMES = list(range(300, 324, 2))   # 12 frames along the major calyx (as test_backends.py)
QUERY = [303, 311, 319]                 # held out, between keyframes
KEYFRAME_COLUMNS = ["video_id", "frame", "name", "image_id", "n_features", "registered", "mapped"]


def _conf(ckpt=None) -> dict:
    conf = {"retrieval_k": 2, "sequential_overlap": 3, "min_flow_px": 0.0, "num_threads": 2}
    if ckpt is not None:
        conf.update(netvlad_checkpoint=str(ckpt), netvlad_resize_px=RESIZE_PX)
    return conf


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return save_random_checkpoint(tmp_path_factory.mktemp("netvlad") / "random.pth.tar", k=K)


@pytest.fixture(scope="module")
def refs(world, ckpt, tmp_path_factory):  # noqa: F811
    """The same frames reconstructed with NetVLAD and with VLAD: {"netvlad"|"vlad": (dir,
    summary)}, and the frames root."""
    _, scene, tr = world
    root = tmp_path_factory.mktemp("netvlad_refs")
    fs = write_video_frames(root, scene, tr, REF_FRAMES)
    out = {}
    for kind, c in (("netvlad", ckpt), ("vlad", None)):
        out[kind] = (root / kind, reconstruct([fs], CAM, root / "frames", root / kind, _conf(c)))
    return out, root / "frames", fs


def _index(ref_dir, summary, conf):
    return ReferenceIndex.from_files(ref_dir / "sfm", ref_dir / "database.db",
                                     ref_dir / "keyframes.parquet", conf,
                                     reference_features=summary["conf"]["features"])


# ---------------------------------------------------------------------- stage 1
def test_reference_stores_netvlad_descriptors_only_when_configured(refs, ckpt):
    (nv_dir, nv_sum), (vl_dir, vl_sum) = refs[0]["netvlad"], refs[0]["vlad"]
    frames_root, fs = refs[1], refs[2]
    assert nv_sum["registered_fraction"] >= 0.9 and vl_sum["registered_fraction"] >= 0.9

    tab = pq.read_table(nv_dir / "keyframes.parquet")
    assert tab.column_names == [*KEYFRAME_COLUMNS, "global_descriptor"]
    assert tab.schema.field("global_descriptor").type == pa.list_(pa.float32())
    g = np.array(tab["global_descriptor"].to_pylist(), np.float32)
    assert g.shape == (tab.num_rows, K * ENCODER_DIM) and tab.num_rows == nv_sum["n_keyframes"]
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-5)
    # the network on the keyframe's image inside the same (eroded) mask as its features
    net = NetVLADDescriptor(ckpt, device="cpu", resize_px=RESIZE_PX)
    for row in (0, tab.num_rows - 1):
        grey = cv2.imread(str(frames_root / tab["name"][row].as_py()), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_allclose(g[row], net(grey, feature_mask(fs.mask)), atol=1e-4)
    summary = json.loads((nv_dir / "reconstruction.json").read_text())
    assert summary["retrieval"] == "netvlad" and summary["netvlad_checkpoint"] == str(ckpt)
    assert summary["netvlad_dim"] == K * ENCODER_DIM and "retrieval_s" in summary["timings_s"]

    # without the option the file contract is unchanged
    assert pq.read_table(vl_dir / "keyframes.parquet").column_names == KEYFRAME_COLUMNS
    summary = json.loads((vl_dir / "reconstruction.json").read_text())
    assert summary["retrieval"] == "vlad" and "netvlad_checkpoint" not in summary
    assert summary["conf"]["netvlad_checkpoint"] is None


def test_unusable_checkpoint_stops_the_reconstruction(refs, tmp_path):
    fs = refs[2]
    with pytest.raises(ReconstructionError, match="netvlad_checkpoint.*no such file"):
        reconstruct([fs], CAM, refs[1], tmp_path / "ref", _conf(tmp_path / "missing.pth"))


# ---------------------------------------------------------------------- stage 2
def test_netvlad_index_localizes_held_out_frames(refs, ckpt, world):  # noqa: F811
    _, scene, tr = world
    ref_dir, summary = refs[0]["netvlad"]
    # prior_k 0: the retrieved frames are the only candidates. retrieval_k 3 of 12 is enough
    # even with random weights: on this stretch they still rank each query's temporal
    # neighbours first (the untrained VGG features keep the image layout)
    conf = {"netvlad_checkpoint": str(ckpt), "netvlad_resize_px": RESIZE_PX, "retrieval_k": 3,
            "prior_k": 0, "floor_mm": 1e6}
    index = _index(ref_dir, summary, conf)
    assert index.retrieval == "netvlad" and index.vocabulary is None
    kf = pq.read_table(ref_dir / "keyframes.parquet")
    stored = dict(zip(kf["name"].to_pylist(), kf["global_descriptor"].to_pylist()))
    np.testing.assert_array_equal(index.vlad, np.array([stored[n] for n in index.names], np.float32))

    mask = eroded_field_mask()
    frames = [(i, i / 30.0, cv2.cvtColor(render(scene, tr, i), cv2.COLOR_BGR2GRAY)) for i in QUERY]
    table = localize_video(index, frames, CAM, mask, conf, workers=2)   # NetVLAD in the workers
    assert table["localized"].to_pylist() == [True] * 3, table.to_pylist()
    meta = json.loads(table.schema.metadata[b"localization"])
    assert meta["conf"]["netvlad_checkpoint"] == str(ckpt) and meta["n_candidates_mean"] <= 3

    import pycolmap

    rec = pycolmap.Reconstruction(ref_dir / "sfm")
    kf_frame = dict(zip(kf["name"].to_pylist(), kf["frame"].to_pylist()))
    imgs = [img for img in rec.images.values() if img.has_pose]
    est = np.array([img.projection_center() for img in imgs])
    gt = np.array([camera_center(tr.R[kf_frame[img.name]], tr.t[kf_frame[img.name]]) for img in imgs])
    T = umeyama(est, gt, with_scale=True)
    qt = np.stack([table[c].to_numpy() for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")], axis=1)
    R, t = qt_to_pose(qt)
    err = np.linalg.norm(apply_similarity(T, camera_center(R, t))
                         - np.array([camera_center(tr.R[i], tr.t[i]) for i in QUERY]), axis=1)
    assert err.max() < 0.5, err


def test_netvlad_on_a_vlad_reference_is_a_clear_error(refs, ckpt):
    ref_dir, summary = refs[0]["vlad"]
    with pytest.raises(LocalizationError, match=r"keyframes\.parquet.*without NetVLAD"):
        _index(ref_dir, summary, {"netvlad_checkpoint": str(ckpt)})
    # a VLAD index handed to a NetVLAD localizer, and the other way round
    vlad_index = _index(ref_dir, summary, {"vocabulary_size": 8})
    with pytest.raises(LocalizationError, match="VLAD descriptors"):
        localize_video(vlad_index, [], CAM, None, {"netvlad_checkpoint": str(ckpt)})
    nv_dir, nv_summary = refs[0]["netvlad"]
    nv_index = _index(nv_dir, nv_summary, {"netvlad_checkpoint": str(ckpt)})
    with pytest.raises(LocalizationError, match="netvlad_checkpoint must name"):
        localize_video(nv_index, [], CAM, None, {})


def test_another_network_is_a_clear_error(refs, ckpt, tmp_path):
    ref_dir, summary = refs[0]["netvlad"]
    index = _index(ref_dir, summary, {"netvlad_checkpoint": str(ckpt)})
    other = save_random_checkpoint(tmp_path / "k4.pth", k=4)          # 2048-D, not 4096-D
    with pytest.raises(LocalizationError, match="2048-D descriptors but the reference.*4096-D"):
        localize_video(index, [], CAM, None, {"netvlad_checkpoint": str(other)})
    # a VLAD index of the same NetVLAD-built reference still works as before
    vlad = _index(ref_dir, summary, {"vocabulary_size": 8})
    assert vlad.retrieval == "vlad" and vlad.vocabulary is not None
    assert vlad.vlad.shape == (len(vlad), 8 * 128)
