"""The varied anatomy family (issue 28): kidneys as varied as real ones, a scope that must stay
clear of the wall, and the hard realism level's highlights, particles, noise and compression.

Ranges are the ones :mod:`calyxcheck.synth.kidneys` states from the literature; the scope's
clearance is :data:`calyxcheck.synth.trajectory.SCOPE_RADIUS_MM`.
"""

from __future__ import annotations

import copy
import csv
import json

import cv2  # noqa: F401  (before anything that may import pycolmap)
import numpy as np
import pytest

from calyxcheck.camera import Camera
from calyxcheck.synth.anatomy import generate_anatomy
from calyxcheck.synth.kidneys import SAMPAIO_TYPES, VARIED
from calyxcheck.synth.phantom import build_phantom
from calyxcheck.synth.render import Scene, render_frame
from calyxcheck.synth.saline import FRAME_EFFECTS, HARD_EFFECTS, Medium, Optics
from calyxcheck.synth.texture import WallTexture
from calyxcheck.synth.trajectory import SCOPE_RADIUS_MM, enterable, generate_trajectory

SEEDS = list(range(8))    # 4 pelvis types, 16 compound calyces, widths 2.0-8.0 mm


@pytest.fixture(scope="module")
def anatomies():
    return {seed: generate_anatomy(seed, VARIED) for seed in SEEDS}


def test_varied_anatomies_cover_the_literature_ranges(anatomies):
    types, compound, widths = set(), 0, []
    for seed, anat in anatomies.items():
        assert 7 <= len(anat.calyces) <= 13, seed
        assert anat.pelvis_type in SAMPAIO_TYPES
        types.add(anat.pelvis_type)
        lo, hi = anat.bbox()
        assert np.all(hi - lo < 150.0)
        for cal in anat.calyces:
            r_inf = float(cal.radius[-1])        # the infundibulum's radius before its cup
            widths.append(2 * r_inf)
            assert 2.0 - 1e-6 <= 2 * r_inf <= 8.0 + 1e-6, (seed, cal.name, 2 * r_inf)
            assert 3.5 <= cal.cup.radius <= 6.0
            compound += cal.cup.compound
        # B2: mid-zone calyces open into the pelvis; B1: a third major calyx
        if anat.pelvis_type == "B2":
            assert any(c.parent == 0 for c in anat.calyces), seed
        majors = {b.name.split(" major")[0] for b in anat.branches if b.kind == "major"}
        assert ("middle" in majors) == (anat.pelvis_type == "B1"), (seed, majors)
        assert len({c.name for c in anat.calyces}) == len(anat.calyces)
    assert len(types) >= 3, types
    assert compound >= 6, compound
    # widths spread over the range: some narrower than a 3 mm scope needs, some over 6 mm
    assert min(widths) < 2 * (SCOPE_RADIUS_MM + 0.3) and max(widths) > 6.0


def test_a_compound_calyx_is_one_label_over_all_its_papillae(anatomies):
    seed, cal = next((s, c) for s, a in anatomies.items() for c in a.calyces if c.cup.compound)
    anat = anatomies[seed]
    centres, radii = cal.cup.spheres()
    assert len(centres) >= 2
    # a point halfway between each lobe's centre and its sphere's wall, away from the papilla
    for c, r in zip(centres, radii):
        _, lab = anat.sdf_and_labels((c - cal.cup.axis * 0.4 * r)[None])
        assert lab[0] == cal.label


def test_the_varied_family_is_the_same_on_every_run(anatomies):
    again = generate_anatomy(3, VARIED)
    a = anatomies[3]
    assert [c.name for c in again.calyces] == [c.name for c in a.calyces]
    for c1, c2 in zip(again.branches, a.branches):
        np.testing.assert_array_equal(c1.centerline, c2.centerline)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_the_scope_stays_clear_of_the_wall_and_looks_into_narrow_calyces(seed):
    ph = build_phantom(seed, VARIED)
    anat = ph.anatomy
    assert ph.wall.is_watertight and len(ph.wall.split(only_watertight=False)) == 1
    assert sorted(set(np.unique(ph.labels)) - {0, 1}) == [c.label for c in anat.calyces]
    narrow = [c for c in anat.calyces if not enterable(c, SCOPE_RADIUS_MM)]
    assert narrow, "these seeds have a calyx too narrow for the scope"
    for style in ("reference", "trainee"):
        tr = generate_trajectory(ph, style, np.random.default_rng(seed),
                                 erratic_stretches=2 if style == "trainee" else 0,
                                 clearance_mm=SCOPE_RADIUS_MM)
        clear = -anat.sdf(tr.position_mm)
        assert clear.min() >= 0.95 * SCOPE_RADIUS_MM, f"{style}: {clear.min():.2f} mm from the wall"
        for cal in anat.calyces:
            centres, radii = cal.cup.spheres()
            in_cup = (np.linalg.norm(tr.position_mm[:, None] - centres[None], axis=2) < radii).any(axis=1)
            if cal in narrow:
                assert tr.intent[cal.label] == "look-in"
                assert not in_cup.any(), f"{cal.name} is too narrow to enter, yet was entered"
            else:
                assert tr.intent[cal.label] == "visit"
                assert in_cup.any(), f"{cal.name} was never entered"
                # every papilla's cup of a compound calyx is swept: the camera looks at it
                for c in centres:
                    to_c = c - tr.position_mm
                    to_c /= np.linalg.norm(to_c, axis=1, keepdims=True)
                    assert (np.einsum("ij,ij->i", tr.R[:, 2], to_c) > 0.95).any(), cal.name


# ---------------------------------------------------------------------- hard realism
@pytest.fixture(scope="module")
def scenes():
    ph = build_phantom(2, VARIED)
    lo, hi = ph.anatomy.bbox()
    tex = WallTexture.bake(2, lo, hi)
    hard = Scene(ph.wall, ph.stones, tex, Optics.draw(2))
    plain = copy.copy(hard)
    plain.optics = None
    tr = generate_trajectory(ph, "reference", np.random.default_rng(2), speed_scale=1.6,
                             clearance_mm=SCOPE_RADIUS_MM)
    return ph, plain, hard, tr, Medium.draw(5, lo, hi, tr.position_mm)


def _render(scene, tr, f, seed, **kw):
    return render_frame(scene, Camera.endoscope(256), tr.R[f], tr.t[f], np.random.default_rng(seed),
                        prev_pose=(tr.R[f - 1], tr.t[f - 1]), **kw)


def test_hard_realism_adds_saturated_highlights_that_move_with_the_pose(scenes):
    ph, plain, hard, tr, medium = scenes
    frames = np.linspace(40, tr.n_frames - 40, 12).astype(int)
    sat = {"standard": [], "hard": []}
    masks = []
    for f in frames:
        for name, sc in (("standard", plain), ("hard", hard)):
            img = _render(sc, tr, f, f, realism=name, medium=medium if name == "hard" else None,
                          frame_index=int(f)).image
            m = (img.min(axis=2) >= 245)
            sat[name].append(m.mean())
            if name == "hard":
                masks.append(m)
    # the wet wall shows highlights in most frames; the standard level's are too faint to clip
    assert np.mean(np.array(sat["hard"]) > 5e-4) >= 0.5, sat["hard"]
    assert np.median(sat["hard"]) > 5 * np.median(sat["standard"]) + 1e-4, sat
    # and they are not painted on the image: frames a few poses apart have them elsewhere
    inter = [(a & b).sum() / max(a.sum(), 1) for a, b in zip(masks[:-1], masks[1:])]
    assert np.median(inter) < 0.5, inter


def test_hard_realism_is_noisier_compressed_and_has_particles(scenes):
    ph, plain, hard, tr, medium = scenes
    f = tr.n_frames // 3
    diffs = {}
    for name, sc in (("standard", plain), ("hard", hard)):
        a = _render(sc, tr, f, 1, realism=name, medium=medium if name == "hard" else None, frame_index=f)
        b = _render(sc, tr, f, 2, realism=name, medium=medium if name == "hard" else None, frame_index=f)
        mask = a.mask
        diffs[name] = float(np.std(a.image[mask].astype(float) - b.image[mask].astype(float)) / np.sqrt(2))
        if name == "hard":
            assert 0 < a.n_bytes < a.image.size / 8, "compressed to under 1 bit per pixel"
    # one frame's noise (8-bit levels) grows by half at least, after the codec has removed
    # part of it (standard 4.8, hard 7.9 at this pose when the test was written)
    assert diffs["hard"] >= 1.4 * diffs["standard"], diffs
    assert 1.0 < diffs["standard"] < 6.0 and diffs["hard"] < 20.0, diffs
    # particles drift on their own: the same pose at two times differs where they are
    a = _render(hard, tr, f, 1, realism="hard", medium=medium, frame_index=f)
    b = _render(hard, tr, f, 1, realism="hard", medium=medium, frame_index=f + 90)
    d = np.abs(a.image.astype(int) - b.image.astype(int)).max(axis=2)
    assert (d > 60).sum() >= 3, "no particle moved between the two times"


def test_the_hard_effects_switch_one_at_a_time(scenes):
    """The ablation's switches (tools/bench_realism.py): none of the hard level's effects is the
    standard level but for its faint specular lobe; all of them is the hard level byte for
    byte; the codec alone changes the frame and reports its size; the sensor alone makes it
    noisier."""
    ph, plain, hard, tr, medium = scenes
    f = tr.n_frames // 2
    std = _render(plain, tr, f, 3).image
    no_effect = Scene(ph.wall, ph.stones, hard.texture, hard.optics.only(()))
    none = _render(no_effect, tr, f, 3, realism="hard", medium=medium, frame_index=f, effects=frozenset())
    # with both optics effects off the wall has no specular lobe at all, where the standard
    # level has its faint one: the same frame but for that
    assert none.n_bytes == 0
    assert np.abs(none.image.astype(int) - std.astype(int)).mean() < 2.0
    full = _render(hard, tr, f, 3, realism="hard", medium=medium, frame_index=f)
    every = Scene(ph.wall, ph.stones, hard.texture, hard.optics.only(HARD_EFFECTS))
    same = _render(every, tr, f, 3, realism="hard", medium=medium, frame_index=f,
                   effects=frozenset(FRAME_EFFECTS))
    np.testing.assert_array_equal(full.image, same.image)
    codec = _render(plain, tr, f, 3, realism="hard", frame_index=f, effects=frozenset({"codec"}))
    assert codec.n_bytes > 0 and not np.array_equal(codec.image, std)
    a, b = (_render(plain, tr, f, s, realism="hard", frame_index=f, effects=frozenset({"sensor"}))
            for s in (1, 2))
    m = a.mask
    noisy = np.std(a.image[m].astype(float) - b.image[m].astype(float))
    quiet = np.std(_render(plain, tr, f, 1).image[m].astype(float)
                   - _render(plain, tr, f, 2).image[m].astype(float))
    assert noisy > 2 * quiet, (noisy, quiet)
    with pytest.raises(ValueError, match="unknown effects"):
        hard.optics.only({"fog"})


@pytest.mark.slow
def test_a_varied_hard_cohort_annotates_look_ins_by_what_they_showed_and_both_levels(tmp_path):
    from calyxcheck.synth.cohort import synthesize

    synthesize(tmp_path, preset="varied", seed=4, max_frames=24, workers=2, phantoms=1,
               trainees=1, realism="hard")
    meta = json.loads((tmp_path / "ground_truth" / "cohort.json").read_text())
    ph = meta["phantoms"]["phantom-A"]
    assert ph["family"] == "varied" and ph["pelvis_type"] in SAMPAIO_TYPES
    assert meta["realism"] == "hard" and 300 < meta["bitrate_kbit_s"] < 3000
    with open(tmp_path / "annotations.tsv", newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    with open(tmp_path / "ground_truth" / "seen_fraction.tsv", newline="") as fh:
        seen = {(r["video_id"], r["calyx_label"]): float(r["seen_fraction"])
                for r in csv.DictReader(fh, delimiter="\t")}
    assert len(seen) == 4 * len(ph["calyces"]) and all(0 <= v <= 1 for v in seen.values())
    for r in rows:
        if int(r["calyx_label"]) in ph["not_enterable"] and r["intent"] != "glance" \
                and r["intent"] != "skip":
            # looked into: visited when the look showed half of the calyx's wall
            assert r["intent"] == "look-in"
            assert r["visited"] == str(int(seen[(r["video_id"], r["calyx_label"])] >= 0.5))
        else:
            assert r["intent"] in ("visit", "glance", "skip")
            assert r["visited"] == str(int(r["intent"] == "visit"))
    sheet = cv2.imread(str(tmp_path / "contact_sheet.png"))
    assert sheet.shape[0] == 128 * 2 * 4, "a standard and a hard row for each of 4 videos"
