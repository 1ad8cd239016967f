"""The bad-input matrix of the reliability issue: one planted defect per case.

Every bad input must stop with ONE clear message that names the file and what is wrong, and in
the workflow (``--keep-going``, as in ``profiles/default``) the other videos' and phantoms'
results must still be complete. Cases that other test files already assert with their message
are not repeated here (the matrix of which test checks which case is in the reliability
issue); this file holds the gaps:

- videos that open but decode only partly, that hold no video stream or no frames, and a
  damaged video inside the workflow;
- a failing calibration and a failing CT inside the workflow (the others finish);
- the reference SfM's ``min_registered_fraction`` and the registration's ``min_fitness`` /
  ``max_outside_fraction`` trust checks, with planted inputs instead of a real SfM;
- sample-sheet ids with shell metacharacters, a query whose phantom has no reference, a
  config ``annotations`` file that does not exist;
- config values outside the schema;
- the stage-1 subcommands (``calyxcheck reconstruct | register | accuracy``) given a folder or
  file that is not there.

Cases marked ``xfail(strict=True)`` are open findings: the test states the behaviour the
pipeline should have, and the reason says what it does now.
"""

from __future__ import annotations

import json
import re
import shutil
import wave
from pathlib import Path

import cv2  # before pycolmap (see DESIGN.md)
import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from cohorts import (
    write_disc_video,
    N_FRAMES,
    REPO,
    SCHEMAS,
    STRIDE,
    VIDEO_ROWS,
    config_of,
    make_cohort,
    output,
    snakemake,
)

from calyxcheck.camera import Camera
from calyxcheck.frames import VideoError, extract_frames
from calyxcheck.frames import frames_main
from calyxcheck.io import SheetError
from calyxcheck.reconstruction import FrameSet, ReconstructionError, reconstruct
from calyxcheck.registration import RegistrationError, register_to_mesh
from calyxcheck.sheets import check_id

pytestmark = pytest.mark.slow    # runs Snakemake on broken cohorts (dry runs and real jobs)

DEFAULT_PROFILE = str(REPO / "profiles" / "default")


# =============================================================================== helpers
def damage_mp4_payload(path: Path, keep_bytes: int) -> Path:
    """Overwrite the coded frames of an mp4 after the first ``keep_bytes`` of its ``mdat``
    with random bytes; the container (``moov``: frame count, codec, fps) stays intact, so the
    file opens and the decoder stops early."""
    data = bytearray(path.read_bytes())
    start = data.find(b"mdat") + 4 + keep_bytes
    end = data.find(b"moov") - 4
    assert 0 < start < end, (start, end)
    data[start:end] = np.random.default_rng(0).integers(0, 256, end - start, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    return path


def truncated_avi(path: Path, n_frames: int = 20) -> Path:
    """An MJPG AVI of the disc video cut in half (as a copy interrupted mid-way would)."""
    src = write_disc_video(path.with_suffix(".src.mp4"), n_frames=n_frames)
    cap = cv2.VideoCapture(str(src))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (112, 104))
    assert writer.isOpened()
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        writer.write(frame)
    writer.release()
    cap.release()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def run_workflow(root: Path) -> str:
    """The hand-built cohort through ``profiles/default`` (``--keep-going``) on one core, stopped
    at frames / mesh / calibrate; returns Snakemake's output. The run must fail (a planted
    defect) without stopping the other jobs."""
    proc = snakemake(root, "--cores", "1", profile=DEFAULT_PROFILE)
    text = output(proc)
    assert proc.returncode != 0, text
    assert "Exiting because a job execution failed" in text, text
    return text


def log_of(root: Path, rule: str, name: str) -> str:
    return (root / "results" / "logs" / rule / f"{name}.log").read_text()


def assert_frames_complete(root: Path, video: str) -> None:
    out = root / "results" / "frames" / video
    table = pq.read_table(out / "frames.parquet")
    assert table.column("frame").to_pylist() == list(range(0, N_FRAMES[video], STRIDE))
    assert sorted(p.name for p in (out / "images").glob("*.jpg")) == table.column("file").to_pylist()
    assert (out / "mask.png").is_file()


def assert_mesh_complete(root: Path, phantom: str) -> None:
    out = root / "results" / "reference" / phantom
    calyces = pq.read_table(out / "calyces.parquet")
    assert calyces.column("name").to_pylist() == ["upper", "lower"]
    assert len(trimesh.load(out / "ct_mesh.ply", process=False).faces) > 0
    assert pq.read_table(out / "vertex_labels.parquet").num_rows > 0


def dry_run(root: Path) -> tuple[int, str]:
    proc = snakemake(root, "-n")
    return proc.returncode, output(proc)


# ======================================================================== 1. videos
@pytest.mark.parametrize("kind", ["truncated mp4 (moov lost)", "container without frames",
                                  "audio only"])
def test_undecodable_video_is_named(tmp_path, kind):
    path = tmp_path / "v.mp4"
    if kind == "truncated mp4 (moov lost)":
        good = write_disc_video(tmp_path / "good.mp4", n_frames=20).read_bytes()
        path.write_bytes(good[: int(0.6 * len(good))])
    elif kind == "container without frames":
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (112, 104))
        writer.release()
        assert path.stat().st_size > 0
    else:  # a WAV file behind a video extension: a container with no video stream
        with wave.open(str(path), "wb") as w:
            w.setnchannels(1)
            w.setsampwidth(2)
            w.setframerate(8000)
            w.writeframes(np.zeros(8000, np.int16).tobytes())
    with pytest.raises(VideoError) as info:
        extract_frames(path, tmp_path / "out", stride=2)
    assert str(path) in str(info.value)
    assert "cannot open the video" in str(info.value)
    assert not (tmp_path / "out").exists()


DAMAGED = {
    # the coded frames are random after the first two: the decoder stops after frame 2 of 20
    "mp4 damaged after frame 2, stride 1": ("mp4", 6000, 1),
    "mp4 damaged after frame 2, stride 2": ("mp4", 6000, 2),
    # the first frame already damaged: one frame decodes (grey) of the 20 the container lists
    "mp4 damaged from frame 0, stride 2": ("mp4", 200, 2),
    "avi cut in half, stride 2": ("avi", None, 2),
}


@pytest.mark.parametrize("case", DAMAGED)
def test_partly_decodable_video_is_an_error(tmp_path, case):
    fmt, keep, stride = DAMAGED[case]
    if fmt == "mp4":
        path = damage_mp4_payload(write_disc_video(tmp_path / "v.mp4", n_frames=20), keep)
    else:
        path = truncated_avi(tmp_path / "v.avi")
    with pytest.raises(VideoError) as info:
        extract_frames(path, tmp_path / "out", stride=stride)
    text = str(info.value)
    assert str(path) in text
    assert re.search(r"truncated|damaged|corrupt", text), text
    assert "of 20" in text or "reports 20" in text, text  # says how much of the video is missing
    assert "lower frames.stride" not in text, text


def test_damaged_video_in_the_workflow(tmp_path):
    make_cohort(tmp_path)
    q1 = tmp_path / "data" / "videos" / "q1.mp4"
    q1.write_bytes(q1.read_bytes()[:2000])  # cut: the moov atom at the end is lost
    text = run_workflow(tmp_path)
    assert "Error in rule frames" in text and "wildcards: video=q1" in text, text
    log = log_of(tmp_path, "frames", "q1")
    assert f"{q1}: cannot open the video" in log, log
    assert not (tmp_path / "results" / "frames" / "q1" / "frames.parquet").exists()
    assert not (tmp_path / "results" / "frames" / "q1" / "images").exists()
    assert_frames_complete(tmp_path, "ref.1")
    assert_mesh_complete(tmp_path, "P1")
    assert_mesh_complete(tmp_path, "P2")
    assert (tmp_path / "results" / "calibration" / "scope-A" / "intrinsics.json").is_file()


# ============================================================ 2. calibration (workflow)
def test_wrong_board_fails_calibration_only(tmp_path):
    make_cohort(tmp_path, extra_config={"calibration": {
        "scopes": {"scope-A": "data/calibration/scope-A"}, "board": {"dictionary": "DICT_5X5_50"}}})
    text = run_workflow(tmp_path)
    assert "Error in rule calibrate" in text, text
    log = log_of(tmp_path, "calibrate", "scope-A")
    folder = tmp_path / "data" / "calibration" / "scope-A"
    assert f"only 0 of 10 images in {folder} show the ChArUco board" in log, log
    assert "now 5x5 DICT_5X5_50" in log, log
    assert not (tmp_path / "results" / "calibration" / "scope-A" / "intrinsics.json").exists()
    for video in ("ref.1", "q1"):
        assert_frames_complete(tmp_path, video)
    assert_mesh_complete(tmp_path, "P1")
    assert_mesh_complete(tmp_path, "P2")


# =================================================================== 3. CT (workflow)
def test_unreadable_ct_fails_that_phantom_only(tmp_path):
    make_cohort(tmp_path)
    ct = tmp_path / "data" / "ct" / "P2.nrrd"
    ct.write_bytes(b"NRRD0004\nthis is not a header\n")
    text = run_workflow(tmp_path)
    assert "Error in rule mesh" in text and "wildcards: phantom=P2" in text, text
    log = log_of(tmp_path, "mesh", "P2")
    assert f"{ct}: cannot read the NRRD file" in log, log
    assert not (tmp_path / "results" / "reference" / "P2" / "ct_mesh.ply").exists()
    assert_mesh_complete(tmp_path, "P1")
    for video in ("ref.1", "q1"):
        assert_frames_complete(tmp_path, video)


@pytest.mark.parametrize("missing, rule", [("data/ct/P2.nrrd", "mesh"),
                                           ("data/ct/P2_calyces.tsv", "mesh"),
                                           ("data/calibration/scope-A", "calibrate")])
def test_missing_stage_input_stops_before_any_job_naming_it(tmp_path, missing, rule):
    """A CT volume, calyx table or calibration folder that does not exist is a missing input of
    its job: Snakemake refuses the whole DAG before any job runs (``--keep-going`` does not
    apply to DAG errors), naming the file -- like a missing video in the sample sheet."""
    make_cohort(tmp_path)
    path = tmp_path / missing
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink()
    rc, text = dry_run(tmp_path)
    assert rc != 0
    assert f"MissingInputException in rule {rule}" in text, text
    assert f"affected files:\n        {path}" in text, text


# ======================================================= 4. reference SfM and registration
class _FakeImage:
    def __init__(self, name: str, has_pose: bool):
        self.name, self.has_pose = name, has_pose
        self.points2D = []          # no observations: the scale-collapse check judges nothing


class _FakeModel:
    """What :func:`reconstruct` reads of COLMAP's largest model."""

    def __init__(self, images):
        self.images = dict(enumerate(images))

    def num_reg_images(self):
        return sum(img.has_pose for img in self.images.values())

    def num_points3D(self):
        return 100

    def compute_mean_reprojection_error(self):
        return 0.5

    def write(self, path):
        Path(path, "fake_model").write_text("stub")


@pytest.fixture(scope="module")
def few_registered(tmp_path_factory):
    """:func:`reconstruct` on real frames (features, pairs, COLMAP database) whose mapping is
    replaced by a model that registered 3 keyframes: (exception, n_keyframes, out_dir)."""
    import pycolmap

    import calyxcheck.reconstruction as rc

    root = tmp_path_factory.mktemp("sfm")
    video = write_disc_video(root / "ref.1.mp4", n_frames=16)
    d = root / "frames" / "ref.1"
    frames_main(video, d / "images", d / "frames.parquet", d / "mask.png", {"stride": 1})
    fs = FrameSet("ref.1", d / "images", d / "frames.parquet", d / "mask.png")

    def fake_map(_pycolmap, db_path, _image_root, _out, _conf, **_):
        db = pycolmap.Database.open(db_path)
        names = sorted(img.name for img in db.read_all_images())
        db.close()
        return {0: _FakeModel(_FakeImage(n, i < 3) for i, n in enumerate(names))}

    mp = pytest.MonkeyPatch()
    mp.setattr(rc, "_map", fake_map)
    try:
        with pytest.raises(ReconstructionError) as info:
            reconstruct([fs], Camera.endoscope(112, 104), root / "frames", root / "ref",
                        {"min_flow_px": 0.0, "retrieval_k": 0, "vocabulary_size": 8,
                         "mapping_stride": 1, "num_threads": 1})   # the stand-in maps them all
    finally:
        mp.undo()
    n = pq.read_table(root / "ref" / "keyframes.parquet").num_rows
    return info.value, n, root / "ref"


def test_too_few_registered_keyframes_fail(few_registered):
    err, n, out = few_registered
    assert n >= 10
    pct = round(100 * 3 / n)
    assert (f"only {pct} % of {n} keyframes of the reference videos (ref.1 3/{n} registered) are "
            f"in the largest model (minimum 50 %)") in str(err)
    # the numbers stay on disk for the diagnosis (the rule's outputs are removed on failure)
    summary = json.loads((out / "reconstruction.json").read_text())
    assert summary["n_registered"] == 3 and summary["n_keyframes"] == n


def test_too_few_registered_keyframes_names_the_videos(few_registered):
    err, _, out = few_registered
    assert "ref.1" in str(err) or str(out) in str(err), str(err)


def _sphere(tmp_path: Path, radius: float = 10.0):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    path = tmp_path / "ct_mesh.ply"
    mesh.export(path)
    return path, np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


def _shell_points(n: int, radius: float, seed: int) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * d / np.linalg.norm(d, axis=1, keepdims=True)


AS_GIVEN = {"refine": False}  # a manual identity used as it is: the planted points are judged


def test_points_outside_the_lumen_fail_the_registration(tmp_path):
    """80 % of the points on the wall (fitness 0.8 passes), 20 % 3 mm outside it: only
    ``max_outside_fraction`` (0.15) rejects the registration."""
    _, v, f = _sphere(tmp_path)
    pts = np.vstack([_shell_points(160, 10.0, 1), _shell_points(40, 13.0, 2)])
    with pytest.raises(RegistrationError) as info:
        register_to_mesh(pts, v, f, AS_GIVEN, initial=np.eye(4))
    text = str(info.value)
    assert "fitness 0.8" in text
    assert "0.200 of points more than 1.5 mm outside the lumen (need <= 0.15)" in text, text
    ok = register_to_mesh(pts, v, f, {**AS_GIVEN, "max_outside_fraction": 0.25}, initial=np.eye(4))
    assert ok["outside_fraction"] == pytest.approx(0.2) and ok["fitness"] == pytest.approx(0.8)


class _FakeReconstruction:
    def __init__(self, path):
        self.path = path

    def transform(self, sim):
        pass

    def write(self, path):
        Path(path, "fake_model").write_text("stub")


@pytest.fixture
def stub_model(tmp_path, monkeypatch):
    """``register_main``'s inputs without COLMAP: the model's points are planted, and the
    piecewise correction reports the quality the test gives it."""
    import pycolmap

    import calyxcheck.reference as ref
    from calyxcheck import refine

    mesh, _, _ = _sphere(tmp_path)
    sfm = tmp_path / "sfm"
    sfm.mkdir()
    state = {"points": _shell_points(200, 10.0, 3), "after": None, "deleted": 0}
    monkeypatch.setattr(pycolmap, "Reconstruction", _FakeReconstruction)
    monkeypatch.setattr(ref, "model_points", lambda rec: state["points"])
    monkeypatch.setattr(refine, "refine_piecewise", lambda rec, v, f, kf, conf: (rec, {
        "after": state["after"], "n_points_checked": 1000, "n_points_inconsistent": state["deleted"],
        "segment_scales": [0.64, 1.97], "n_breaks": 10}))
    return sfm, mesh, state


@pytest.mark.parametrize("after, what", [
    ({"fitness": 0.4, "outside_fraction": 0.0}, r"fitness 0\.400 \(need >= 0\.6\)"),
    ({"fitness": 0.9, "outside_fraction": 0.3}, (r"0\.300 of points clearly outside the lumen "
                                                 r"\(need <= 0\.15\)")),
])
def test_piecewise_registration_below_the_bounds_fails(tmp_path, stub_model, after, what):
    from calyxcheck.reference import register_main

    sfm, mesh, state = stub_model
    state["after"] = after
    out_json, out_model = tmp_path / "registration.json", tmp_path / "sfm_ct"
    with pytest.raises(RegistrationError) as info:
        register_main(str(sfm), str(mesh), str(out_json), str(out_model), {**AS_GIVEN},
                      manual={"matrix": np.eye(4).tolist()}, keyframes="keyframes.parquet")
    text = str(info.value)
    assert f"{sfm}: registration to {mesh} is not trustworthy" in text, text
    assert re.search(what, text), text
    assert not out_json.exists() and not out_model.exists()   # fail, not continue


def test_a_correction_the_images_contradict_fails(tmp_path, stub_model):
    """The wall fit is fine after the correction, but 68 % of the points (demo seed 4 phantom
    B's share) no longer reproject onto their observations: the model is refused; at 10 %
    (the most among the healthy demo models) it is written, with the share recorded."""
    from calyxcheck.reference import register_main

    sfm, mesh, state = stub_model
    state["after"] = {"fitness": 0.94, "outside_fraction": 0.01}
    state["deleted"] = 680
    out_json, out_model = tmp_path / "registration.json", tmp_path / "sfm_ct"
    args = (str(sfm), str(mesh), str(out_json), str(out_model), {**AS_GIVEN})
    kwargs = {"manual": {"matrix": np.eye(4).tolist()}, "keyframes": "keyframes.parquet"}
    with pytest.raises(RegistrationError) as info:
        register_main(*args, **kwargs)
    text = str(info.value)
    assert f"{sfm}: the piecewise correction to {mesh} contradicts the images" in text, text
    assert "68 % of 1000 SfM points" in text and "need <= 30 %" in text, text
    assert "segment scales 0.64-1.97, 10 breaks" in text, text
    assert not out_json.exists() and not out_model.exists()
    state["deleted"] = 100
    result = register_main(*args, **kwargs)
    assert result["checks"]["inconsistent_fraction"] == pytest.approx(0.1)
    assert json.loads(out_json.read_text())["checks"]["inconsistent_fraction"] == pytest.approx(0.1)


def test_global_registration_failure_names_the_model(tmp_path, stub_model):
    from calyxcheck.reference import register_main

    sfm, mesh, state = stub_model
    state["points"] = np.vstack([_shell_points(100, 10.0, 4), _shell_points(100, 6.0, 5)])
    with pytest.raises(RegistrationError) as info:
        register_main(str(sfm), str(mesh), str(tmp_path / "r.json"), str(tmp_path / "sfm_ct"),
                      {**AS_GIVEN, "piecewise": False}, manual={"matrix": np.eye(4).tolist()},
                      keyframes="keyframes.parquet")
    text = str(info.value)
    assert "fitness 0.500" in text, text  # the check itself works
    assert str(sfm) in text and str(mesh) in text, text


# ============================================================================ 6. sheets
METACHARACTERS = ["a$(id)", "a`id`", "a|b", "a&b", "a>b", "a<b", "a'b", 'a"b', "a*b", "a?b",
                  "a\\b", "a!b", "a#b", "a~b", "a=b", "a,b", "a:b", "a{b}", "a[b]", "a%b",
                  "a\u00a0b", "~a", "a\u2215b"]


def test_ids_with_shell_metacharacters_are_rejected(tmp_path):
    for ident in METACHARACTERS:
        assert check_id(ident) is not None, ident
    rows = [list(VIDEO_ROWS[0])] + [
        [ident, "P1", "query", "t01", "normal", "none", "2024-03-02", "scope-A", "videos/q1.mp4", ""]
        for ident in METACHARACTERS]
    make_cohort(tmp_path, rows=rows)
    from calyxcheck.sheets import load_samples

    with pytest.raises(SheetError) as info:
        load_samples(tmp_path / "data" / "videos.tsv", tmp_path / "data" / "phantoms.tsv",
                     config_of(tmp_path), samples_schema=SCHEMAS / "samples.schema.yaml",
                     phantoms_schema=SCHEMAS / "phantoms.schema.yaml")
    text = str(info.value)
    assert f"{len(METACHARACTERS)} problems in the sample sheets" in text, text
    for line, ident in enumerate(METACHARACTERS, start=3):
        assert f"videos.tsv: line {line}: video_id {ident!r} is not a valid id" in text, ident


def test_query_without_reference_is_left_out_with_a_warning(tmp_path):
    rows = [list(VIDEO_ROWS[0]), list(VIDEO_ROWS[1])]
    rows[0][1] = "P2"  # the only reference is of P2, the query of P1
    make_cohort(tmp_path, rows=rows)
    rc, text = dry_run(tmp_path)
    assert rc == 0, text
    assert "phantom P1 has no reference video, so q1 cannot be localized and is left out" in text
    assert "results/frames/q1/frames.parquet" in text  # its frames are still extracted


def test_missing_annotation_file_skips_the_evaluation(tmp_path):
    make_cohort(tmp_path, extra_config={"annotations": "data/no_such_annotations.tsv"})
    rc, text = dry_run(tmp_path)
    assert "no_such_annotations.tsv does not exist; nothing is evaluated against annotations" in text
    assert rc == 0, text
    assert "MissingInputException" not in text


# ============================================================================ 7. config
@pytest.mark.parametrize("extra, key, why", [
    ({"frames": {"stride": -2}}, "['frames']['stride']", "-2 is less than the minimum of 1"),
    ({"register": {"min_fitness": 1.5}}, "['register']['min_fitness']",
     "1.5 is greater than the maximum of 1"),
    ({"visitation": {"vs_thd": 1.5}}, "['visitation']['vs_thd']",
     "1.5 is not valid under any of the given schemas"),
    ({"reconstruct": {"features": {"type": "orb"}}}, "['reconstruct']['features']['type']",
     "'orb' is not one of ['sift', 'aliked']"),
])
def test_config_out_of_schema_stops_before_any_job(tmp_path, extra, key, why):
    make_cohort(tmp_path, extra_config=extra)
    rc, text = dry_run(tmp_path)
    assert rc != 0
    assert "Error validating config file" in text and why in text, text
    assert f"On instance{key}" in text, text
    assert "Job stats" not in text


def test_unknown_localize_feature_type_is_rejected_by_the_schema(tmp_path):
    make_cohort(tmp_path, extra_config={"localize": {"features": {"type": "orb"}}})
    rc, text = dry_run(tmp_path)
    assert rc != 0, text
    assert "'orb' is not one of ['sift', 'aliked']" in text, text


# ============================================================================ 8. stage-1 command line
def _cli(argv: list[str], capsys) -> tuple[int, str]:
    from calyxcheck.cli import main

    rc = main(argv)
    return rc, capsys.readouterr().err


def test_reconstruct_command_names_a_frame_folder_without_its_table(tmp_path, capsys):
    (tmp_path / "frames" / "v1" / "images").mkdir(parents=True)
    (tmp_path / "frames" / "v1" / "mask.png").write_bytes(b"")
    rc, err = _cli(["reconstruct", str(tmp_path / "frames" / "v1"), "--intrinsics", str(tmp_path / "k.json"),
                    "--out", str(tmp_path / "ref")], capsys)
    assert rc == 2
    assert err.count("\n") == 1, err
    assert f"{tmp_path / 'frames' / 'v1'}: no frames.parquet (write it with `calyxcheck frames" in err, err
    assert not (tmp_path / "ref").exists()


def test_reconstruct_command_wants_the_frame_folders_under_one_parent(tmp_path, capsys):
    rc, err = _cli(["reconstruct", str(tmp_path / "a" / "v1"), str(tmp_path / "b" / "v2"),
                    "--intrinsics", str(tmp_path / "k.json"), "--out", str(tmp_path / "ref")], capsys)
    assert rc == 2
    assert "must share one parent folder" in err and str(tmp_path / "a") in err and str(tmp_path / "b") in err, err


def test_register_and_accuracy_commands_name_what_is_missing(tmp_path, capsys):
    mesh = tmp_path / "ct_mesh.ply"
    trimesh.creation.icosphere(subdivisions=1, radius=5.0).export(mesh)
    (tmp_path / "ref").mkdir()
    rc, err = _cli(["register", str(tmp_path / "ref"), "--mesh", str(mesh)], capsys)
    assert rc == 2 and f"{tmp_path / 'ref'}: no sfm (run `calyxcheck reconstruct` into this folder first)" in err, err
    rc, err = _cli(["register", str(tmp_path / "ref"), "--mesh", str(tmp_path / "no.ply")], capsys)
    assert rc == 2 and f"--mesh {tmp_path / 'no.ply'}: no such file" in err, err
    rc, err = _cli(["accuracy", str(tmp_path / "ref"), "--mesh", str(mesh), "--em", "phantom-A_ref1"], capsys)
    assert rc == 2 and "--em 'phantom-A_ref1': expected VIDEO=PATH" in err, err
    rc, err = _cli(["accuracy", str(tmp_path / "ref"), "--mesh", str(mesh)], capsys)
    assert rc == 2 and f"{tmp_path / 'ref'}: no sfm_ct (run `calyxcheck register` into this folder first)" in err, err
