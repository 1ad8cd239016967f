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
from cohorts import rows_of

from calyxcheck.synth.cohort import synthesize

pytestmark = pytest.mark.slow    # generates a cohort and runs the whole workflow on it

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
    rec = _json(run / "reference" / "phantom-A" / "reconstruction.json")
    reg = _json(run / "reference" / "phantom-A" / "registration.json")
    # where keyframes went missing: the mapper's models, or the registration's corrections
    why = {k: rec.get(k) for k in ("n_registered", "n_models", "mapping", "collapse", "per_video_registered")}
    why["piecewise"] = {k: reg.get("piecewise", {}).get(k) for k in ("n_runs", "n_breaks", "n_spikes", "n_groups")}
    why["remap"] = reg.get("remap")
    # the rule hands the EM-tracked reference's track to the mapper as position priors
    assert rec["position_priors"]["videos"] == ["phantom-A_ref1"], rec["position_priors"]
    assert rec["position_priors"]["n_keyframes"] >= 0.4 * rec["n_keyframes"], rec["position_priors"]
    assert acc["registered_fraction"] >= 0.9, (acc, why)
    assert acc["reprojection_px"] <= 1.0, acc
    assert acc["chamfer_mean_mm"] <= 0.5, acc
    assert acc["hausdorff99_mm"] <= 3.0, acc
    assert acc["gt_pose_error_mean_mm"] <= 1.0, acc
    assert acc["em_pose_error_mean_mm"] <= 1.5, acc


def test_register_refuses_a_model_its_em_track_contradicts(run, tmp_path):
    """The run's registration passed its image and EM checks with the numbers recorded. Then
    the EM track of the reference video is planted with a misplaced piece (the positions of
    its second half moved 12 mm, as a piece of a model slid along a calyx would be): the same
    model is refused, also when registered again from its longest run, with a message naming
    the track."""
    from calyxcheck.reference import register_main
    from calyxcheck.registration import RegistrationError

    ref = run / "reference" / "phantom-A"
    registration = _json(ref / "registration.json")
    checks = registration["checks"]
    # the model the run accepted: reconstruct's, or (where register refused that one and mapped
    # the database again; 2-thread mapping does not repeat exactly) the new one, as registered
    model = ref / ("sfm" if registration.get("remap") is None else "sfm_ct")
    assert checks["inconsistent_fraction"] <= 0.3, checks
    assert checks["em"]["phantom-A_ref1"]["mean_mm"] <= 1.5, checks
    assert checks["em"]["phantom-A_ref1"]["outlier_fraction"] <= 0.02, checks
    em = run.parent / "data" / "em" / "phantom-A_ref1.tsv"
    lines = em.read_text().splitlines()
    head, rows = lines[0].split("\t"), [line.split("\t") for line in lines[1:]]
    half, col = len(rows) // 2, head.index("tx")
    for r in rows[half:]:
        r[col] = f"{float(r[col]) + 12.0:.6f}"
    bad = tmp_path / "phantom-A_ref1.tsv"
    bad.write_text("\n".join("\t".join(r) for r in [head, *rows]) + "\n")
    with pytest.raises(RegistrationError) as info:
        register_main(str(model), str(ref / "ct_mesh.ply"), str(tmp_path / "r.json"),
                      str(tmp_path / "sfm_ct"), {}, keyframes=str(ref / "keyframes.parquet"),
                      em_tracks={"phantom-A_ref1": str(bad)})
    text = str(info.value)
    assert f"disagrees with the EM track {bad}" in text, text
    assert "need <= 3 mm" in text and "of them more than 3 mm" in text, text
    # registered again from its longest run first (a drifting model's way in), refused too
    assert text.count(f"disagrees with the EM track {bad}") == 2, text
    assert "-- then, from its longest run:" in text, text
    assert not (tmp_path / "r.json").exists()


def test_a_model_its_images_contradict_is_mapped_again(run, tmp_path):
    """Every camera of the reference model turned 8 degrees about a random axis, centres and
    points kept: the CT wall sees nothing wrong, but after the correction most points
    reproject far off their observations. The model is refused, the database is mapped again
    with the next mapper seed (the rule's remap), and that model passes its checks, its
    cameras within 1 mm of the truth. (Demo seed 4 phantom B took this path.)

    To keep it short (~40 s instead of ~85) the reference is cut to its EM-tracked video: the
    model loses ref2's cameras and the keyframes table ref2's rows, so the remap maps ref1's
    strided keyframes only (reconstruct.mapping_stride's own path) and registers the rest of
    the real database by PnP, as a run does."""
    import numpy as np
    import pyarrow.compute as pc
    import pycolmap
    from scipy.spatial.transform import Rotation

    from calyxcheck.reference import accuracy_main, register_main

    ref = run / "reference" / "phantom-A"
    video = "phantom-A_ref1"
    keyframes = pq.read_table(ref / "keyframes.parquet")
    keyframes = keyframes.filter(pc.equal(keyframes["video_id"], video))
    pq.write_table(keyframes, tmp_path / "keyframes.parquet")
    mine = set(keyframes["name"].to_pylist())
    rec = pycolmap.Reconstruction(ref / "sfm")
    for img in list(rec.images.values()):
        if img.has_pose and img.name not in mine:
            rec.deregister_frame(img.frame_id)
    rng = np.random.default_rng(0)
    for img in rec.images.values():
        if not img.has_pose:
            continue
        c = np.asarray(img.projection_center())
        axis = rng.normal(size=3)
        R = Rotation.from_rotvec(np.radians(8.0) * axis / np.linalg.norm(axis)).as_matrix() \
            @ np.asarray(img.cam_from_world().rotation.matrix())
        img.frame.set_cam_from_world(img.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
    (tmp_path / "sfm").mkdir()
    rec.write(tmp_path / "sfm")
    data = run.parent / "data"
    em = {video: str(data / "em" / f"{video}.tsv")}
    out_json, out_model = tmp_path / "registration.json", tmp_path / "sfm_ct"
    result = register_main(str(tmp_path / "sfm"), str(ref / "ct_mesh.ply"), str(out_json), str(out_model),
                           {}, keyframes=str(tmp_path / "keyframes.parquet"), em_tracks=em,
                           remap={"database": str(ref / "database.db"), "image_root": str(run / "frames"),
                                  "summary": str(ref / "reconstruction.json"), "num_threads": 2})
    remap = result["remap"]
    assert remap["attempt"] == 1 and remap["seed"] == 1, remap
    assert "contradicts the images" in remap["refused"][0], remap
    assert result["checks"]["inconsistent_fraction"] <= 0.3, result["checks"]
    assert result["checks"]["em"][video]["mean_mm"] <= 1.5, result["checks"]
    gt = {video: str(data / "ground_truth" / "poses" / f"{video}.parquet")}
    acc = accuracy_main(str(out_model), str(ref / "ct_mesh.ply"), str(ref / "reconstruction.json"),
                        str(tmp_path / "keyframes.parquet"), str(tmp_path / "accuracy.json"), em, gt,
                        registration_json=str(out_json))
    assert acc["remapped"] == {"seed": 1, "attempt": 1}, acc
    assert acc["registered_fraction"] >= 0.9 and acc["gt_pose_error_mean_mm"] <= 1.0, acc


def test_register_and_accuracy_commands_reproduce_the_workflow(run, tmp_path):
    """``calyxcheck register`` and ``calyxcheck accuracy`` on the run's reference folder, with
    the same EM track and ground truth as the rules: the same registration, and the same
    accuracy within 0.05 mm (the model, mesh and checks are the rules'; only the wiring is new)."""
    ref = run / "reference" / "phantom-A"
    data = run.parent / "data"
    em = f"phantom-A_ref1={data / 'em' / 'phantom-A_ref1.tsv'}"
    gt = [f"--gt={v}={data / 'ground_truth' / 'poses' / f'{v}.parquet'}" for v in ("phantom-A_ref1", "phantom-A_ref2")]
    cli = [str(Path(sys.executable).parent / "calyxcheck")]
    out = tmp_path / "registered"
    # where the rule refused reconstruct's model and mapped the database again, so may the command
    remap = [] if _json(ref / "registration.json").get("remap") is None else ["--frames", str(run / "frames")]
    for argv in (["register", str(ref), "--mesh", str(ref / "ct_mesh.ply"), "--em", em, "--out", str(out), *remap],
                 ["accuracy", str(ref), "--mesh", str(ref / "ct_mesh.ply"), "--em", em, *gt,
                  "--registered", str(out)]):
        proc = subprocess.run(cli + argv, capture_output=True, text=True, timeout=900, check=False)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    mine, theirs = _json(out / "registration.json"), _json(ref / "registration.json")
    assert mine["method"] == theirs["method"], (mine["method"], theirs["method"])
    assert abs(mine["scale"] / theirs["scale"] - 1) <= 0.01, (mine["scale"], theirs["scale"])
    a, b = _json(out / "accuracy.json"), _json(ref / "accuracy.json")
    for key in ("chamfer_mean_mm", "gt_pose_error_mean_mm", "em_pose_error_mean_mm"):
        assert abs(a[key] - b[key]) <= 0.05, (key, a[key], b[key])
    assert a["registered_fraction"] == pytest.approx(b["registered_fraction"], abs=0.01), (a, b)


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


# ================================================================================ cohort level
QUERIES = ("phantom-A_expert", "phantom-A_trainee-1")


def test_cohort_database_agrees_with_annotations(run):
    db = run / "cohort.duckdb"
    names = {r["table_name"] for r in rows_of(db, "SELECT table_name FROM information_schema.tables")}
    assert {"videos", "calyces", "visitation", "annotations", "trajectory", "missed_calyces",
            "commonly_missed", "trainee_progress", "exploration_metrics"} <= names, names
    cls = rows_of(db, "SELECT * FROM classification")
    # where the pipeline classified a calyx correctly, commonly_missed counts it as the
    # annotation says: times_missed per calyx = annotated misses among the correct rows
    common = {r["calyx_id"]: r for r in rows_of(db, "SELECT * FROM commonly_missed")}
    for calyx, row in common.items():
        rows = [c for c in cls if c["calyx_id"] == calyx]
        if all(c["correct"] for c in rows):
            assert row["times_missed"] == sum(not c["annotated_visited"] for c in rows), (row, rows)
        assert row["n_videos"] == len(QUERIES)
    metrics = {r["video_id"]: r for r in rows_of(db, "SELECT * FROM exploration_metrics")}
    assert set(metrics) == set(QUERIES)
    for video, m in metrics.items():
        ev = _json(run / "evaluation" / f"{video}.json")
        assert m["reliable"] and m["n_calyces"] == 4
        assert m["duration_s"] > 5 and 10 < m["path_length_mm"] < 2000, m
        assert abs(m["localized_fraction"] - ev["localized_fraction"]) < 1e-9


def test_evaluation_summary(run):
    s = _json(run / "evaluation" / "summary.json")
    assert set(s["classification"]) >= {"n_calyces", "n_correct", "accuracy", "ci95", "vs_thd"}
    assert s["classification"]["n_calyces"] == 8 and s["classification"]["n_correct"] >= 6, s
    lo, hi = s["classification"]["ci95"]
    assert lo <= s["classification"]["accuracy"] <= hi
    q = s["query_pose_error_mm"]
    assert set(q) >= {"mean", "median", "p90", "n_frames"} and q["median"] <= 1.5, q
    assert s["em_query_pose_error_mm"]["mean"] <= 2.0, s["em_query_pose_error_mm"]
    assert s["localized_fraction"] >= 0.85
    assert s["reference"]["phantom-A"] == _json(run / "reference" / "phantom-A" / "accuracy.json")
    md = (run / "evaluation" / "summary.md").read_text()
    assert "Table 1" in md and "| paper | 1 | 1.0 ± 1.8 |" in md and "| calyxcheck | phantom-A |" in md


def test_report_pictures_and_cohort_page(run, tmp_path):
    import cv2

    from calyxcheck.report import screenshot_html

    for video in QUERIES:
        img = cv2.imread(str(run / "reports" / f"{video}.png"))
        assert img is not None and img.shape[1] >= 800, video
    html = run / "reports" / "cohort.html"
    text = html.read_text()
    assert "Commonly missed calyces" in text and text.count("data:image/png;base64,") >= len(QUERIES)
    shot = screenshot_html(html, tmp_path / "cohort.png", width=1280, height=1600)
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (1600, 1280)
    assert (img < 200).any(axis=2).mean() > 0.02, "the rendered page is blank"


def _dry_run(root: Path, *configs: Path) -> dict[str, int]:
    """Jobs a dry run would run, by rule (from Snakemake's job table)."""
    import re

    proc = subprocess.run(
        [str(SNAKEMAKE), "--snakefile", str(REPO / "Snakefile"), "-d", str(root / "work"), "-n",
         "--cores", "2", "--configfile", str(root / "data" / "config.yaml"),
         *(str(c) for c in configs)],
        capture_output=True, text=True, timeout=600, check=False)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-4000:]
    table = text.split("Job stats:")[1].split("total")[0] if "Job stats:" in text else ""
    return {m[1]: int(m[2]) for m in re.finditer(r"^(\w+)\s+(\d+)$", table, re.M)}


def test_a_new_trainee_video_plans_only_its_jobs_and_the_cohort(run):
    import shutil

    root = run.parent
    data = root / "data"
    rows = (data / "videos.tsv").read_text().splitlines()
    header = rows[0].split("\t")
    row = dict(zip(header, next(r for r in rows if r.startswith("phantom-A_trainee-1\t")).split("\t")))
    shutil.copy(Path(row["path"]) if Path(row["path"]).is_absolute() else data / row["path"],
                data / "videos" / "phantom-A_trainee-9.mp4")
    row.update(video_id="phantom-A_trainee-9", operator_id="trainee-9",
               path=str(data / "videos" / "phantom-A_trainee-9.mp4"), em_path="")
    sheet = data / "videos_plus_one.tsv"
    sheet.write_text("\n".join(rows + ["\t".join(row[h] for h in header)]) + "\n")
    override = root / "plus_one.yaml"
    override.write_text(f"samples: {sheet}\n")
    jobs = _dry_run(root, override)
    per_video = {"frames", "localize", "visibility", "visitation", "qa", "evaluate", "video_report"}
    cohort_level = {"cohort", "summary", "cohort_report", "all"}
    assert jobs == {rule: 1 for rule in per_video | cohort_level}, jobs


def test_a_changed_parameter_reruns_exactly_the_jobs_that_read_it(run):
    root = run.parent
    override = root / "dwell.yaml"
    override.write_text("visitation: {min_dwell_s: 3.0}\n")
    jobs = _dry_run(root, override)
    n = len(QUERIES)
    assert jobs == {"visitation": n, "evaluate": n, "video_report": n, "cohort": 1,
                    "summary": 1, "cohort_report": 1, "all": 1}, jobs


def test_auto_threshold_is_learned_from_the_annotations(run):
    root = run.parent
    override = root / "auto.yaml"
    override.write_text("visitation: {vs_thd: auto}\n")
    proc = subprocess.run(
        # the target before --configfile, which takes every value after it
        [str(SNAKEMAKE), str(run / "thresholds.json"), "--snakefile", str(REPO / "Snakefile"),
         "-d", str(root / "work"), "--cores", "1",
         "--configfile", str(root / "data" / "config.yaml"), str(override)],
        capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    t = _json(run / "thresholds.json")
    assert t["n_calyces"] == 8 and t["n_missed"] == 2, t
    assert t["folds"] == 5 and t["repeats"] == 5 and len(t["accuracy"]["per_repeat"]) == 5
    assert t["mean_score_missed"] < t["vs_thd"] < t["mean_score_visited"], t
    lo, hi = t["accuracy"]["ci95"]
    assert lo <= t["accuracy"]["mean"] <= hi and t["accuracy"]["mean"] >= 0.75, t
    # the learned threshold feeds every visitation job, nothing upstream of it
    jobs = _dry_run(root, override)
    assert jobs.get("visitation") == len(QUERIES) and "thresholds" not in jobs, jobs
    assert not {"localize", "visibility", "frames"} & set(jobs), jobs
