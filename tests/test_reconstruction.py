"""Local features, two-view verification, VLAD retrieval and the reference SfM, on rendered
frames of a synthetic phantom with known poses."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scenes import CAM, angle_deg, render, transit_pairs, write_video_frames

from calyxcheck.camera import Camera, camera_center
from calyxcheck.features import make_extractor, make_matcher, verify_pair
from calyxcheck.features.matchers.nn_ratio import match
from calyxcheck.reconstruction import (
    FrameSet,
    ReconstructionError,
    collapsed_images,
    make_pairs,
    supported_loops,
    match_pairs,
    reconstruct,
    recover_collapse,
)
from calyxcheck.registration import apply_similarity, umeyama
from calyxcheck.retrieval import Vocabulary, top_k

def test_verified_relative_pose_matches_ground_truth(world, mask):
    _, scene, tr = world
    ex = make_extractor({})
    errors = []
    # 8 transits: a single pair's error depends on its view (0.2-5 degrees in both the old,
    # periodic, and the present wall texture); the median does not
    for i in transit_pairs(tr, 6, 8):
        j = i + 6
        f1 = ex(cv2.cvtColor(render(scene, tr, i), cv2.COLOR_BGR2GRAY), mask)
        f2 = ex(cv2.cvtColor(render(scene, tr, j), cv2.COLOR_BGR2GRAY), mask)
        m = match(f1.descriptors, f2.descriptors)
        inl, E, R, t = verify_pair(f1.keypoints, f2.keypoints, m, CAM)
        assert inl.sum() >= 40, f"only {inl.sum()} inliers of {len(m)} matches"
        R_gt = tr.R[j] @ tr.R[i].T
        t_gt = tr.t[j] - R_gt @ tr.t[i]
        rot_err = angle_deg(R @ R_gt.T)
        dir_err = np.degrees(np.arccos(np.clip(t @ t_gt / np.linalg.norm(t_gt), -1, 1)))
        errors.append((rot_err, dir_err))
    print(errors)
    rot, dirs = np.array(errors).T
    assert np.median(rot) < 1.5 and rot.max() < 6.0, errors
    assert np.median(dirs) < 8.0 and dirs.max() < 35.0, errors


def test_match_is_mutual_and_respects_the_ratio():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((300, 128)).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    perm = rng.permutation(300)
    b = a[perm] + 0.01 * rng.standard_normal((300, 128)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    m = match(a, b)
    assert len(m) == 300 and np.all(perm[m[:, 1]] == m[:, 0])
    # a duplicate descriptor makes its match ambiguous: the ratio test drops it
    b2 = np.concatenate([b, b[:1]])
    assert len(match(a, b2)) == 299


def test_sift_extractor_is_safe_in_threads(world, mask):
    """One extractor called from 2 threads at once (the localize and reconstruct workers) gives
    exactly the features of one thread: with one shared OpenCV CLAHE object, 164 of 300 demo
    frames came out of it differently."""
    _, scene, tr = world
    ex = make_extractor({})
    greys = [cv2.cvtColor(render(scene, tr, i), cv2.COLOR_BGR2GRAY) for i in range(400, 480, 10)]
    one = [ex(g, mask) for g in greys]
    with ThreadPoolExecutor(2) as pool:
        two = list(pool.map(lambda k: ex(greys[k % len(greys)], mask), range(20 * len(greys))))
    for k, f in enumerate(two):
        ref = one[k % len(greys)]
        assert np.array_equal(f.keypoints, ref.keypoints) and np.array_equal(f.descriptors, ref.descriptors), k


def test_sift_first_octave_0_finds_the_coarser_octaves_keypoints(world, mask):
    """``first_octave: 0`` (what ``localize.query_first_octave: 0`` asks for) gives the keypoints of OpenCV's own scale
    space from octave 0 up, in the same pixel convention: each lies within 1 px of one of the
    full scale space's keypoints of that size (diameter > 3.2 px, octave >= 0) for >= 75 % of
    them, median 0.15 px, no mean offset over 0.05 px (a wrong half-pixel convention gives
    0.25), the same size and descriptor (cosine >= 0.99)."""
    from scipy.spatial import cKDTree

    _, scene, tr = world
    full, half = make_extractor({}), make_extractor({"first_octave": 0})
    offsets, dists = [], []
    for i in range(400, 480, 20):
        g = cv2.cvtColor(render(scene, tr, i), cv2.COLOR_BGR2GRAY)
        a, b = full(g, mask), half(g, mask)
        assert b.image_size == a.image_size and 50 <= len(b) < len(a)
        coarse = a.scales > 3.2
        d, j = cKDTree(a.keypoints[coarse]).query(b.keypoints)
        near = d < 1.0
        assert near.mean() >= 0.75, near.mean()
        offsets.append(b.keypoints[near] - a.keypoints[coarse][j[near]])
        dists.append(d[near])
        np.testing.assert_allclose(np.median(b.scales[near] / a.scales[coarse][j[near]]), 1.0, atol=0.02)
        cos = (b.descriptors[near] * a.descriptors[coarse][j[near]]).sum(axis=1)
        assert np.median(cos) >= 0.99, np.median(cos)
    assert np.median(np.concatenate(dists)) <= 0.15
    assert np.abs(np.concatenate(offsets).mean(axis=0)).max() <= 0.05


def test_threaded_pair_matching_gives_what_one_thread_gives(world, mask):
    """reconstruct's matching and verification in 2 threads (chunks of 3 pairs, so that the
    chunks finish out of order) returns the same matches, inliers and relative poses, in pair
    order, as one thread."""
    _, scene, tr = world
    ex = make_extractor({})
    feats = [ex(cv2.cvtColor(render(scene, tr, i), cv2.COLOR_BGR2GRAY), mask) for i in range(300, 336, 3)]
    pairs = [(i, j) for i in range(len(feats)) for j in range(i + 1, min(len(feats), i + 4))]
    conf = {"min_matches": 15, "ransac_px": 1.0}
    one = list(match_pairs(feats, pairs, make_matcher({}), CAM, conf, workers=1))
    two = list(match_pairs(feats, pairs, make_matcher({}), CAM, conf, workers=2, chunk=3))
    assert len(one) == len(two) == len(pairs)
    assert sum(int(g[0].sum()) >= 15 for _, g in one) >= len(pairs) // 2, "too few verified pairs to compare"
    for (m1, g1), (m2, g2) in zip(one, two):
        np.testing.assert_array_equal(m1, m2)
        np.testing.assert_array_equal(g1[0], g2[0])
        np.testing.assert_allclose(g1[2], g2[2], atol=1e-12)
        np.testing.assert_allclose(g1[3], g2[3], atol=1e-12)


def test_vlad_retrieves_temporal_neighbours(world, mask):
    _, scene, tr = world
    ex = make_extractor({})
    idx = list(range(150, 1200, 60))
    feats = [ex(cv2.cvtColor(render(scene, tr, i), cv2.COLOR_BGR2GRAY), mask) for i in idx]
    feats_near = [ex(cv2.cvtColor(render(scene, tr, i + 4), cv2.COLOR_BGR2GRAY), mask) for i in idx]
    vocab = Vocabulary.train([f.descriptors for f in feats + feats_near], k=32)
    db = np.stack([vocab.vlad(f.descriptors) for f in feats])
    q = np.stack([vocab.vlad(f.descriptors) for f in feats_near])
    hits = top_k(q, db, 1)[:, 0]
    assert np.mean(hits == np.arange(len(idx))) >= 0.8


def test_pairs_are_sequential_within_videos_plus_retrieval():
    videos = ["a"] * 5 + ["b"] * 5
    rng = np.random.default_rng(0)
    vlad = rng.standard_normal((10, 16)).astype(np.float32)
    vlad[9] = vlad[0] + 0.01  # b's last keyframe looks like a's first
    vlad /= np.linalg.norm(vlad, axis=1, keepdims=True)
    seq = make_pairs(videos, {"sequential_overlap": 2, "retrieval_k": 0}, vlad)
    assert seq == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4),
                   (5, 6), (5, 7), (6, 7), (6, 8), (7, 8), (7, 9), (8, 9)]
    both = make_pairs(videos, {"sequential_overlap": 2, "retrieval_k": 1}, vlad)
    assert set(seq) < set(both) and (0, 9) in both
    assert all(i < j for i, j in both) and len(set(both)) == len(both)
    # a short video: more retrieval pairs asked for than keyframes left, no keyframe with itself
    few = make_pairs(["a"] * 4, {"sequential_overlap": 2, "retrieval_k": 5}, vlad[:4])
    assert all(i < j for i, j in few) and set(few) == {(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (0, 3)}


def test_retrieval_pairs_stay_within_reach_of_the_position_priors():
    """A look-alike keyframe whose EM prior is far away is not paired; the next most similar
    one within reach takes its place; keyframes without a prior are paired as before."""
    videos = ["a"] * 5 + ["b"] * 5
    rng = np.random.default_rng(0)
    vlad = rng.standard_normal((10, 16)).astype(np.float32)
    vlad[9] = vlad[0] + 0.01   # looks like a's first, but 40 mm away
    vlad[8] = vlad[0] + 0.3    # looks a little less alike, and is 5 mm away
    vlad /= np.linalg.norm(vlad, axis=1, keepdims=True)
    pos = np.zeros((10, 3))
    pos[9] = [40.0, 0, 0]
    pos[8] = [5.0, 0, 0]
    conf = {"sequential_overlap": 2, "retrieval_k": 1, "retrieval_max_prior_distance_mm": 12.0}
    pairs = make_pairs(videos, conf, vlad, pos)
    assert (0, 9) not in pairs and (0, 8) in pairs
    far = [p for p in pairs if np.linalg.norm(pos[p[0]] - pos[p[1]]) > 12]
    assert all(abs(i - j) <= 2 and videos[i] == videos[j] for i, j in far)  # sequential only
    # without a prior on keyframe 9, or without the limit, the look-alike is paired again
    pos[9] = np.nan
    assert (0, 9) in make_pairs(videos, conf, vlad, pos)
    assert (0, 9) in make_pairs(videos, dict(conf, retrieval_max_prior_distance_mm=None), vlad, pos)


def test_a_lone_loop_pair_is_left_out_and_a_band_of_them_kept():
    """Two passes through one place give a band of loop pairs between neighbouring keyframes
    of both videos; one match between two look-alike places is alone."""
    videos = ["a"] * 40 + ["b"] * 40
    ranks = np.r_[np.arange(40), np.arange(40)]
    band = [(i, 40 + i + d) for i in range(10, 20) for d in (-1, 0, 1)]   # a[10:20] ~ b[10:20]
    lone = (30, 40 + 2)                                                   # a[30] ~ b[2] only
    same_video = [(i, 25 + i + d) for i in range(6) for d in (-1, 0, 1)]  # a[0:6] ~ a[24:32]
    keep = supported_loops(band + [lone] + same_video, videos, ranks, window=3, min_support=5)
    assert set(band) <= keep and set(same_video) <= keep and lone not in keep
    # the window is in ranks: spread the band out and it no longer supports itself
    assert not supported_loops(band, videos, ranks * 10, window=3, min_support=5)
    assert supported_loops([lone], videos, ranks, window=3, min_support=0) == {lone}


# every keyframe mapped (the strided default is tested against this model)
TINY_REF_CONF = {"retrieval_k": 5, "min_flow_px": 0.0, "mapping_stride": 1, "num_threads": 2}
# a strided mapping by the stride alone: no motion or overlap bound is reached
BY_STRIDE = {"mapping_min_flow_px": 1e9, "mapping_min_matches": 0}


@pytest.fixture(scope="module")
def tiny_ref(world, tmp_path_factory):
    """A stretch of a slow reference video, reconstructed: (root folder, summary)."""
    _, scene, tr = world
    root = tmp_path_factory.mktemp("tiny_ref")
    fs = write_video_frames(root, scene, tr, list(range(300, 420, 2)))
    return root, reconstruct([fs], CAM, root / "frames", root / "ref", TINY_REF_CONF)


def _centre_errors(rec, keyframes_parquet, tr) -> np.ndarray:
    """Camera centre errors (mm) of the registered images after a similarity fit to the truth."""
    kf = {r["name"]: r["frame"] for r in pq.read_table(keyframes_parquet).to_pylist()}
    est, gt = [], []
    for img in rec.images.values():
        if img.has_pose:
            est.append(img.projection_center())
            f = kf[img.name]
            gt.append(camera_center(tr.R[f], tr.t[f]))
    est, gt = np.array(est), np.array(gt)
    T = umeyama(est, gt, with_scale=True)
    return np.linalg.norm(apply_similarity(T, est) - gt, axis=1)


def test_reference_sfm_recovers_the_trajectory(world, tiny_ref):
    """Every keyframe registers, nothing is flagged as collapsed, and the camera centres,
    aligned by a similarity, lie within 0.3 mm of the ground truth."""
    import pycolmap

    _, _, tr = world
    root, summary = tiny_ref
    assert summary["registered_fraction"] >= 0.9, summary
    assert summary["reprojection_px"] < 1.0
    assert summary["collapse"] == {"n_collapsed": 0, "rounds": 0, "n_left_unregistered": 0}
    err = _centre_errors(pycolmap.Reconstruction(root / "ref" / "sfm"), root / "ref" / "keyframes.parquet", tr)
    assert np.mean(err) < 0.3 and np.max(err) < 1.0, (np.mean(err), np.max(err))


def test_a_collapsed_part_is_detected_and_mapped_again(world, tiny_ref, tmp_path):
    """The last 20 keyframes and every point they see shrunk 1000x towards their centroid (what
    the mapper did to 41 % of demo seed 1's phantom A): exactly those images are flagged, and
    after deregistering them the continued mapping puts them back on the trajectory (same
    0.3 mm tolerance as the healthy model)."""
    import pycolmap

    _, _, tr = world
    root, summary = tiny_ref
    rec = pycolmap.Reconstruction(root / "ref" / "sfm")
    reg = sorted((img.name, iid) for iid, img in rec.images.items() if img.has_pose)
    shrunk = {iid for _, iid in reg[-20:]}
    centres = {iid: np.asarray(rec.images[iid].projection_center()) for iid in shrunk}
    c0 = np.mean(list(centres.values()), axis=0)
    for iid in shrunk:
        img = rec.images[iid]
        R = np.asarray(img.cam_from_world().rotation.matrix())
        c = c0 + 1e-3 * (centres[iid] - c0)
        img.frame.set_cam_from_world(img.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
    for p in rec.points3D.values():
        if any(el.image_id in shrunk for el in p.track.elements):
            p.xyz = c0 + 1e-3 * (np.asarray(p.xyz) - c0)
    assert set(collapsed_images(rec, 0.2)) == shrunk

    shutil.copy(root / "ref" / "database.db", tmp_path / "database.db")
    fixed, info = recover_collapse(rec, tmp_path / "database.db", root / "frames", tmp_path, TINY_REF_CONF)
    assert info["n_collapsed"] == 20 and info["rounds"] >= 1 and info["n_left_unregistered"] == 0, info
    assert collapsed_images(fixed, 0.2) == []
    assert fixed.num_reg_images() >= 0.9 * summary["n_keyframes"], fixed.num_reg_images()
    err = _centre_errors(fixed, root / "ref" / "keyframes.parquet", tr)
    assert np.mean(err) < 0.3 and np.max(err) < 1.0, (np.mean(err), np.max(err))


def test_the_global_mapper_holds_the_calibrated_intrinsics(world, tiny_ref, tmp_path):
    """``mapper: global`` on the tiny reference's database: one model whose camera keeps the
    calibrated parameters exactly (its bundle adjustment refines focal length and distortion
    unless told not to), and cameras within 0.5 mm of the truth after a similarity fit on this
    short stretch."""
    import pycolmap

    from calyxcheck.reconstruction import _map, make_conf

    _, _, tr = world
    root, summary = tiny_ref
    calibrated = pycolmap.Reconstruction(root / "ref" / "sfm").cameras
    shutil.copy(root / "ref" / "database.db", tmp_path / "database.db")
    (tmp_path / "out").mkdir()
    models = _map(pycolmap, tmp_path / "database.db", root / "frames", tmp_path / "out",
                  make_conf(dict(TINY_REF_CONF, mapper="global")))
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    assert rec.num_reg_images() >= 0.9 * summary["n_keyframes"], rec.num_reg_images()
    for cid, cam in rec.cameras.items():
        np.testing.assert_array_equal(cam.params, calibrated[cid].params)
    err = _centre_errors(rec, root / "ref" / "keyframes.parquet", tr)
    assert np.mean(err) < 0.5, np.mean(err)


@pytest.mark.slow    # maps a reference twice (~10 s)
def test_too_few_registered_frames_is_a_clear_failure(world, tmp_path):
    """Two unrelated stretches of video: at most one of them can be in the largest model. That
    incomplete model is mapped again once with the next mapper seed (which cannot help here),
    reconstruction.json says so, and the job fails naming what registered."""
    _, scene, tr = world
    frames = list(range(300, 340, 2)) + list(range(1000, 1040, 2))
    fs = write_video_frames(tmp_path, scene, tr, frames)
    with pytest.raises(ReconstructionError, match="registered"):
        reconstruct([fs], CAM, tmp_path / "frames", tmp_path / "ref",
                    {"retrieval_k": 0, "min_flow_px": 0.0, "min_registered_fraction": 0.8,
                     "num_threads": 2})
    summary = json.loads((tmp_path / "ref" / "reconstruction.json").read_text())
    mapping = summary["mapping"]
    assert mapping["seeds"] == [0, 1] and mapping["seed"] in (0, 1), mapping
    assert summary["n_registered"] == max(mapping["n_registered"]) <= 0.6 * summary["n_keyframes"], summary


def test_unmapped_keyframes_are_paired_with_their_mapped_neighbours():
    from calyxcheck.reconstruction import localization_pairs

    videos = ["a"] * 7 + ["b"] * 4
    mapped = np.zeros(11, bool)
    mapped[[0, 3, 6, 7, 10]] = True
    pairs = localization_pairs(videos, mapped, 1)
    assert pairs == [(0, 1), (0, 2), (1, 3), (2, 3), (3, 4), (3, 5), (4, 6), (5, 6),
                     (7, 8), (7, 9), (8, 10), (9, 10)]
    two = localization_pairs(videos, mapped, 2)
    assert set(pairs) < set(two) and (1, 6) in two and (0, 4) in two
    assert all(videos[i] == videos[j] for i, j in two)   # never across videos
    assert localization_pairs(videos, np.ones(11, bool), 2) == []


def test_keyframes_are_mapped_by_motion_or_at_most_every_nth(tiny_ref):
    """On the tiny reference's slow frames: with no motion bound every keyframe is mapped;
    with one no frame reaches, every third (the stride); with 12 px, in between, and never more
    than 2 unmapped keyframes in a row."""
    from calyxcheck.reconstruction import make_conf, select_keyframes

    root, _ = tiny_ref
    ref = root / "frames" / "ref"
    fs = FrameSet("ref", ref / "images", ref / "frames.parquet", ref / "mask.png")
    ext = make_extractor({})
    flags = {}
    for flow in (0.0, 12.0, 1e9):
        conf = make_conf(dict(TINY_REF_CONF, mapping_stride=3, mapping_min_flow_px=flow, mapping_min_matches=0))
        flags[flow] = np.array([k.mapped for k in select_keyframes(fs, ext, conf)])
    n = len(flags[0.0])
    assert flags[0.0].all()
    assert np.flatnonzero(flags[1e9]).tolist() == list(range(0, n, 3))
    assert n / 3 < flags[12.0].sum() < n, flags[12.0].sum()
    runs = np.diff(np.flatnonzero(np.r_[True, flags[12.0], True]))
    assert runs.max() <= 3, runs


def test_consecutive_mapped_keyframes_keep_their_overlap(tiny_ref):
    """With an overlap bound between what keyframes 1 and 3 apart share (no motion bound): any
    two consecutive mapped keyframes that are more than one apart share at least that many
    matches, no more than ``mapping_stride`` apart; and the bound maps more keyframes than the
    stride alone, fewer than all."""
    from calyxcheck.reconstruction import make_conf, select_keyframes

    root, _ = tiny_ref
    ref = root / "frames" / "ref"
    fs = FrameSet("ref", ref / "images", ref / "frames.parquet", ref / "mask.png")
    ext = make_extractor({})
    kf = select_keyframes(fs, ext, make_conf(dict(TINY_REF_CONF, mapping_stride=4, **BY_STRIDE)))
    f = [k.features for k in kf]
    near = np.median([len(match(f[i].descriptors, f[i + 1].descriptors)) for i in range(len(f) - 1)])
    far = np.median([len(match(f[i].descriptors, f[i + 3].descriptors)) for i in range(len(f) - 3)])
    bound = int(round((near + far) / 2))
    conf = make_conf(dict(TINY_REF_CONF, mapping_stride=4, mapping_min_flow_px=1e9, mapping_min_matches=bound))
    mapped = np.flatnonzero([k.mapped for k in select_keyframes(fs, ext, conf)])
    assert mapped[0] == 0 and np.diff(mapped).max() <= 4, mapped
    for a, b in zip(mapped[:-1], mapped[1:]):
        if b - a > 1:
            assert len(match(f[a].descriptors, f[b].descriptors)) >= bound, (a, b, bound)
    assert len(range(0, len(kf), 4)) < len(mapped) < len(kf), (len(mapped), len(kf), bound)


def test_a_strided_reference_localizes_the_unmapped_keyframes(world, tiny_ref, tmp_path):
    """``mapping_stride: 3`` on the tiny reference's frames (no motion bound reached): a third
    of the keyframes are mapped, the rest registered by PnP afterwards; as many keyframes
    register as with every keyframe mapped (>= 0.9), and all of them -- mapped and localized --
    lie within the same 0.3 mm (mean) / 1.0 mm (max) of the truth after a similarity fit."""
    import pycolmap

    _, _, tr = world
    root, full = tiny_ref
    ref = root / "frames" / "ref"
    fs = FrameSet("ref", ref / "images", ref / "frames.parquet", ref / "mask.png")
    summary = reconstruct([fs], CAM, root / "frames", tmp_path / "ref",
                          dict(TINY_REF_CONF, mapping_stride=3, **BY_STRIDE))
    n = summary["n_keyframes"]
    assert n == full["n_keyframes"]
    assert summary["n_mapped_keyframes"] == len(range(0, n, 3))
    assert summary["n_pairs"] < full["n_pairs"]
    assert summary["registered_fraction"] >= 0.9, summary
    kf = pq.read_table(tmp_path / "ref" / "keyframes.parquet").to_pydict()
    assert sum(kf["mapped"]) == summary["n_mapped_keyframes"]
    localized = [r for r, m in zip(kf["registered"], kf["mapped"]) if not m]
    assert np.mean(localized) >= 0.9, localized
    rec = pycolmap.Reconstruction(tmp_path / "ref" / "sfm")
    err = _centre_errors(rec, tmp_path / "ref" / "keyframes.parquet", tr)
    assert len(err) == summary["n_registered"]
    assert np.mean(err) < 0.3 and np.max(err) < 1.0, (np.mean(err), np.max(err))
    assert summary["reprojection_px"] < 1.0     # the PnP's 12 px inliers are filtered
    strided = summary["mapping"]["strided"]
    assert strided["n_images"] == n, strided
    assert strided["n_mapped_registered"] + strided["n_localized"] == summary["n_registered"]
    assert "strided_first" not in summary


def test_vocabulary_seeding_is_scipys_kmeans_pp_pick_for_pick():
    """The incremental k-means++ seeding gives SciPy's ``kmeans2(minit="++")`` result exactly
    (the reference models must not change with the faster trainer), on clustered data and on
    data with duplicate rows."""
    from scipy.cluster.vq import kmeans2

    from calyxcheck.retrieval import kmeans_pp

    rng = np.random.default_rng(3)
    blobs = rng.standard_normal((12, 16)) * 5
    x = blobs[rng.integers(12, size=3000)] + rng.standard_normal((3000, 16))
    x[:200] = x[0]                                      # ties in the distances
    for seed in (0, 5, 123456):
        ours, _ = kmeans2(x, kmeans_pp(x, 24, seed), minit="matrix", iter=3)
        scipy_, _ = kmeans2(x, 24, minit="++", seed=seed, iter=3)
        np.testing.assert_array_equal(ours, scipy_)


@pytest.mark.slow    # maps the database twice (~14 s)
def test_a_strided_mapping_that_falls_short_is_redone_with_every_keyframe(tiny_ref, tmp_path):
    """Where the strided model holds fewer than ``incomplete_below_fraction`` of the keyframes
    (here forced by a bound no model meets), the pairs are formed, matched and mapped again
    with every keyframe mapped, the default path; reconstruction.json keeps the first try."""
    import pycolmap

    root, full = tiny_ref
    ref = root / "frames" / "ref"
    fs = FrameSet("ref", ref / "images", ref / "frames.parquet", ref / "mask.png")
    summary = reconstruct([fs], CAM, root / "frames", tmp_path / "ref",
                          dict(TINY_REF_CONF, mapping_stride=3, **BY_STRIDE,
                               incomplete_below_fraction=1.01, incomplete_remap_attempts=0))
    first = summary["strided_first"]
    assert first["n_mapped_keyframes"] == len(range(0, full["n_keyframes"], 3)), first
    assert first["n_pairs"] < summary["n_pairs"] == full["n_pairs"]
    assert summary["n_mapped_keyframes"] == summary["n_keyframes"] == full["n_keyframes"]
    assert "strided" not in summary["mapping"]
    assert all(pq.read_table(tmp_path / "ref" / "keyframes.parquet")["mapped"].to_pylist())
    assert summary["registered_fraction"] >= 0.9, summary
    assert pycolmap.Reconstruction(tmp_path / "ref" / "sfm").num_reg_images() == summary["n_registered"]


@pytest.fixture(scope="module")
def tiny_ref_em(world, tiny_ref, tmp_path_factory):
    """The tiny reference's frames mapped again with an EM track (tracker frame: a random rigid
    motion of the CT, 0.5 mm noise, the sensor at the camera centre, as the generator writes
    them) as position priors, and no loop pair accepted (retrieval_min_inliers out of reach):
    (folder, summary, true sensor position per source frame (n, 3) mm)."""
    from scipy.spatial.transform import Rotation

    _, _, tr = world
    root, _ = tiny_ref
    out = tmp_path_factory.mktemp("tiny_ref_em")
    ref = root / "frames" / "ref"
    fs = FrameSet("ref", ref / "images", ref / "frames.parquet", ref / "mask.png")
    rng = np.random.default_rng(5)
    R_em, t_em = Rotation.random(random_state=5).as_matrix(), np.array([40.0, -120.0, -150.0])
    true_pos = tr.position_mm @ R_em.T + t_em
    noisy = true_pos + rng.normal(0, 0.5 / np.sqrt(3), true_pos.shape)
    em = out / "ref_em.tsv"
    em.write_text("frame\tt_s\tqw\tqx\tqy\tqz\ttx\tty\ttz\n" + "".join(
        f"{i}\t{i / 30:.4f}\t1\t0\t0\t0\t{x:.5f}\t{y:.5f}\t{z:.5f}\n" for i, (x, y, z) in enumerate(noisy)))
    summary = reconstruct([fs], CAM, root / "frames", out / "ref", dict(TINY_REF_CONF, retrieval_min_inliers=10**6),
                          em_tracks={"ref": em})
    return out / "ref", summary, true_pos


def _centre_vs_track(rec, keyframes_parquet, true_pos) -> np.ndarray:
    """Distances (mm) of the registered camera centres from the true sensor positions, no fit."""
    kf = {r["name"]: r["frame"] for r in pq.read_table(keyframes_parquet).to_pylist()}
    return np.array([np.linalg.norm(np.asarray(img.projection_center()) - true_pos[kf[img.name]])
                     for img in rec.images.values() if img.has_pose])


def test_em_position_priors_put_the_model_in_the_tracker_frame_at_mm_scale(world, tiny_ref, tiny_ref_em):
    """With the EM track as position priors the model comes out in the tracker's frame in
    millimetres: its camera centres within 0.5 mm (mean) of the true sensor positions with no
    fit at all, as accurate in shape as without priors. Without the track the same frames give
    a model at the mapper's own arbitrary scale (nowhere near)."""
    import pycolmap

    _, _, tr = world
    root, plain = tiny_ref
    ref, summary, true_pos = tiny_ref_em
    assert summary["position_priors"]["n_keyframes"] == summary["n_keyframes"], summary["position_priors"]
    assert summary["position_priors"]["videos"] == ["ref"]
    assert plain["position_priors"]["n_keyframes"] == 0
    assert summary["registered_fraction"] >= 0.9, summary
    rec = pycolmap.Reconstruction(ref / "sfm")
    with_priors = _centre_vs_track(rec, ref / "keyframes.parquet", true_pos)
    assert np.mean(with_priors) < 0.5 and np.max(with_priors) < 1.5, (np.mean(with_priors), np.max(with_priors))
    without = _centre_vs_track(pycolmap.Reconstruction(root / "ref" / "sfm"), root / "ref" / "keyframes.parquet",
                               true_pos)
    assert np.mean(without) > 20.0, np.mean(without)
    err = _centre_errors(rec, ref / "keyframes.parquet", tr)
    assert np.mean(err) < 0.3 and np.max(err) < 1.0, (np.mean(err), np.max(err))


def test_loop_pairs_are_held_to_their_own_inlier_bound(tiny_ref, tiny_ref_em):
    """The same keyframes and pairs: with retrieval_min_inliers out of reach no loop pair (a
    retrieval pair beyond the sequential neighbours) is verified, while the sequential pairs
    verify as before; with the default bound loop pairs of this slow stretch verify too."""
    import pycolmap

    def verified(db_path):
        kf = pq.read_table(db_path.parent / "keyframes.parquet").to_pylist()
        pos = {r["image_id"]: k for k, r in enumerate(kf)}
        db = pycolmap.Database.open(str(db_path))
        try:
            pairs = [pycolmap.pair_id_to_image_pair(p) for p in db.read_two_view_geometries()[0]]
        finally:
            db.close()
        gaps = np.array([abs(pos[a] - pos[b]) for a, b in pairs])
        return int((gaps <= 6).sum()), int((gaps > 6).sum())   # sequential_overlap: 6

    root, _ = tiny_ref
    seq_plain, loops_plain = verified(root / "ref" / "database.db")
    seq_em, loops_em = verified(tiny_ref_em[0] / "database.db")
    assert loops_plain > 0 and loops_em == 0, (loops_plain, loops_em)
    assert seq_em == seq_plain > 0, (seq_em, seq_plain)


def test_models_aligned_to_the_priors_are_merged(tiny_ref_em, tmp_path):
    """The prior-aligned model cut in two (the second half of its images deregistered from one
    copy, the first half from another, as the mapper leaves a stretch that no verified pair
    joins): merged, every image is back where it was and the points of the second half are
    back; a copy moved 20 mm off its priors is not merged."""
    import pycolmap

    from calyxcheck.reconstruction import merge_prior_aligned, read_position_priors

    ref, _, _ = tiny_ref_em
    priors = read_position_priors(ref / "database.db")
    whole = pycolmap.Reconstruction(ref / "sfm")
    reg = sorted(iid for iid, img in whole.images.items() if img.has_pose)
    first, second = reg[: len(reg) // 2], reg[len(reg) // 2:]

    def part(keep):
        rec = pycolmap.Reconstruction(ref / "sfm")
        for iid in reg:
            if iid not in keep:
                rec.deregister_frame(rec.images[iid].frame_id)
        for pid in [pid for pid, p in rec.points3D.items() if p.track.length() < 2]:
            rec.delete_point3D(pid)
        return rec

    a, b = part(set(first)), part(set(second))
    n_points_b = b.num_points3D()
    moved = part(set(second))
    moved.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(), np.array([20.0, 0.0, 0.0])))
    assert merge_prior_aligned([a, moved], priors, 3.0) == {"n_models": 0, "n_images": 0}
    assert merge_prior_aligned([a, b], priors, 3.0) == {"n_models": 1, "n_images": len(second)}
    assert sorted(iid for iid, img in a.images.items() if img.has_pose) == reg
    for iid in reg:
        assert np.allclose(a.images[iid].projection_center(), whole.images[iid].projection_center(), atol=1e-6)
    assert a.num_points3D() >= n_points_b, (a.num_points3D(), n_points_b)
    assert a.compute_mean_reprojection_error() < 1.0


def _frames_folder(path, meta, size):
    """A frames-stage folder holding only what reference_camera reads: the table's metadata
    and the mask."""
    path.mkdir(parents=True)
    table = pa.table({"frame": pa.array([0], pa.int64())}).replace_schema_metadata(
        {k: json.dumps(v) for k, v in meta.items()})
    pq.write_table(table, path / "frames.parquet")
    cv2.imwrite(str(path / "mask.png"), np.full((size[1], size[0]), 255, np.uint8))
    return FrameSet(path.name, path / "images", path / "frames.parquet", path / "mask.png")


def test_reference_videos_share_one_working_camera_or_are_refused(tmp_path):
    """Reference videos cropped alike by the frames stage give the model its one camera (the
    calibration carried over to the working frames); cropped differently, a clear error that
    says how to make them alike."""
    from calyxcheck.reconstruction import reference_camera

    cam = Camera(1920, 1080, 700.0, 700.0, 959.5, 539.5)
    cam.save(tmp_path / "intrinsics.json")
    meta = {"width": 400, "height": 400, "source_width": 1920, "source_height": 1080,
            "crop_x0": 456.0, "crop_y0": 40.0, "scale": 0.4}
    a = _frames_folder(tmp_path / "ref1", meta, (400, 400))
    b = _frames_folder(tmp_path / "ref2", meta, (400, 400))
    work = reference_camera([a, b], tmp_path / "intrinsics.json")
    assert (work.width, work.height) == (400, 400)
    assert work.fx == pytest.approx(280.0) and work.cx == pytest.approx((960 - 456) * 0.4 - 0.5)
    c = _frames_folder(tmp_path / "ref3", {**meta, "crop_x0": 464.0}, (400, 400))
    with pytest.raises(ReconstructionError, match=r"ref1 and ref3 were cropped or scaled "
                                                  r"differently.*calibration.scopes.<scope>.mask"):
        reference_camera([a, c], tmp_path / "intrinsics.json")
