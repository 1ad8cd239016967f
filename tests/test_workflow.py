"""The workflow skeleton: sample-sheet checks, schemas, ``snakemake --lint``, a real run.

The cohort is built by hand in ``tmp_path`` (two tiny videos, the two sheets, a config); the
CT volumes and calibration folders it names do not exist, which the frames stage must not mind.
Snakemake runs as a subprocess with ``-d`` pointing into ``tmp_path``, so its ``.snakemake/``
bookkeeping never touches the repository.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from calyxcheck.frames import frames_metadata
from calyxcheck.io import SheetError, read_sheet
from calyxcheck.sheets import ID_PATTERN, check_id, load_samples, wildcard_regex
from cohorts import (HEADER, N_FRAMES, REPO, SCHEMAS, STRIDE, VIDEO_ROWS, config_of, make_cohort,
                     output, plans_nothing, snakemake, write_tsv)

# ============================================================================ sample sheets
def load(root: Path, **kwargs):
    return load_samples(root / "data" / "videos.tsv", root / "data" / "phantoms.tsv",
                        config_of(root), samples_schema=SCHEMAS / "samples.schema.yaml",
                        phantoms_schema=SCHEMAS / "phantoms.schema.yaml", **kwargs)


def test_load_samples_valid(tmp_path):
    make_cohort(tmp_path)
    videos, phantoms = load(tmp_path)
    assert list(videos) == ["ref.1", "q1"] and list(phantoms) == ["P1", "P2"]
    assert videos["q1"]["path"] == str(tmp_path / "data" / "videos" / "q1.mp4")
    assert videos["q1"]["em_path"] == str(tmp_path / "data" / "em" / "q1.tsv")
    assert videos["ref.1"]["em_path"] is None
    assert videos["q1"]["line"] == 3 and videos["q1"]["guidance"] == "verbal"
    assert phantoms["P2"]["ct_path"] == str(tmp_path / "data" / "ct" / "P2.nrrd")


def test_calyx_table_auto_and_surface_space_pass_through(tmp_path):
    """'auto' is a mode, not a path; a surface mesh's space column is checked by the schema."""
    make_cohort(tmp_path)
    write_tsv(tmp_path / "data" / "phantoms.tsv", ["phantom_id", "ct_path", "calyx_table", "space"],
              [["P1", "ct/P1.stl", "auto", "LPS"], ["P2", "ct/P2.nrrd", "ct/P2.tsv", ""]])
    _, phantoms = load(tmp_path)
    assert phantoms["P1"]["calyx_table"] == "auto" and phantoms["P1"]["space"] == "LPS"
    assert phantoms["P2"]["calyx_table"] == str(tmp_path / "data" / "ct" / "P2.tsv")
    write_tsv(tmp_path / "data" / "phantoms.tsv", ["phantom_id", "ct_path", "calyx_table", "space"],
              [["P1", "ct/P1.stl", "auto", "IJK"], ["P2", "ct/P2.nrrd", "ct/P2.tsv", ""]])
    with pytest.raises(SheetError, match="IJK"):
        load(tmp_path)


def _stage_defaults():
    """Each config block -> the defaults its stage reads, and the keys a rule sets itself."""
    from calyxcheck import (calyxlabels, cohort, frames, localization, reconstruction, reference,
                            registration, segmentation, thresholds, visibility, visitation)

    return {
        "frames": (frames.DEFAULT_CONF, set()),
        "mesh": ({**segmentation.DEFAULT_CONF, "calyx_labels": calyxlabels.DEFAULT_CONF}, set()),
        # num_threads: the rule gives Snakemake's threads
        "reconstruct": (reconstruction.DEFAULT_CONF, {"num_threads"}),
        "register": ({**registration.DEFAULT_CONF, **reference.STAGE_CONF}, set()),
        "localize": (localization.DEFAULT_CONF, set()),
        "visibility": (visibility.DEFAULT_CONF, set()),
        "visitation": (visitation.DEFAULT_CONF, set()),
        "thresholds": (thresholds.DEFAULT_CONF, set()),
        "cohort": (cohort.DEFAULT_CONF, set()),
    }


@pytest.mark.parametrize("block", sorted(_stage_defaults()))
def test_schema_defaults_are_the_stages_defaults(block):
    """Both ways: every setting a stage reads can be set in the config block of the same name
    (or is set by its rule), every key there is one the stage reads, and the schema's default
    is the stage's. A sub-block described by properties is compared key by key; the feature
    overrides (``$defs/features``) default to each stage's own settings, so only their keys
    are compared."""
    from calyxcheck import features

    stage, by_rule = _stage_defaults()[block]
    schema = yaml.safe_load((SCHEMAS / "config.schema.yaml").read_text())
    props = schema["properties"][block]["properties"]
    if block == "register":
        props = {k: v for k, v in props.items() if k != "manual"}   # per phantom, not a default
    assert set(props) == set(stage) - by_rule, (
        f"only in the schema: {sorted(set(props) - set(stage))}; "
        f"only in the stage: {sorted(set(stage) - by_rule - set(props))}")
    for key, sub in props.items():
        if sub.get("$ref") == "#/$defs/features":
            assert set(schema["$defs"]["features"]["properties"]) == set(features.DEFAULT_CONF)
            assert sub["default"] == stage[key], key
        elif "properties" in sub:
            assert set(sub["properties"]) == set(stage[key]), key
            for k2, s2 in sub["properties"].items():
                assert s2["default"] == stage[key][k2], f"{key}.{k2}"
        else:
            assert sub["default"] == stage[key], key


def test_load_samples_without_em_column(tmp_path):
    make_cohort(tmp_path)
    write_tsv(tmp_path / "data" / "videos.tsv", HEADER[:-1], [r[:-1] for r in VIDEO_ROWS])
    videos, _ = load(tmp_path)
    assert videos["q1"]["em_path"] is None


def _set(row_index, column, value):
    rows = [list(r) for r in VIDEO_ROWS]
    rows[row_index][HEADER.index(column)] = value
    return rows


BAD_SHEETS = {
    "duplicate id": (VIDEO_ROWS + [VIDEO_ROWS[1]], r"line 4: duplicate video_id 'q1' \(first on line 3\)"),
    "id case clash": (VIDEO_ROWS + [_set(1, "video_id", "Q1")[1]], r"line 4: video_id 'Q1' differs from 'q1'"),
    "unknown phantom": (_set(1, "phantom_id", "P9"), r"line 3 \(video_id 'q1'\): phantom_id 'P9' is not in .*phantoms\.tsv"),
    "unknown scope": (_set(1, "scope_id", "scope-B"), r"line 3 \(video_id 'q1'\): scope_id 'scope-B' has no calibration image folder"),
    "missing video": (_set(1, "path", "videos/missing.mp4"), r"line 3 \(video_id 'q1'\): video file not found: .*missing\.mp4"),
    "slash": (_set(1, "video_id", "a/b"), r"line 3: video_id 'a/b' is not a valid id"),
    "dotdot": (_set(1, "video_id", ".."), r"line 3: video_id '\.\.' contains '\.\.'"),
    "dotdot inside": (_set(1, "video_id", "a..b"), r"line 3: video_id 'a\.\.b' contains '\.\.'"),
    "space": (_set(1, "video_id", "x y"), r"line 3: video_id 'x y' is not a valid id"),
    "semicolon": (_set(1, "video_id", "a;rm"), r"line 3: video_id 'a;rm' is not a valid id"),
    "hidden": (_set(1, "video_id", ".q1"), r"line 3: video_id '\.q1' is not a valid id"),
    "bad operator": (_set(1, "operator_id", "t 01"), r"line 3: operator_id 't 01' is not a valid id"),
    "bad phantom id": (_set(1, "phantom_id", "../P1"), r"line 3: phantom_id '\.\./P1' contains '\.\.'"),
    "bad role": (_set(1, "role", "trainee"), r"line 3 \(video_id 'q1'\): column 'role': 'trainee' is not one of"),
    "bad speed": (_set(1, "speed", "fast"), r"line 3 \(video_id 'q1'\): column 'speed'"),
    "bad date": (_set(1, "session_date", "2024-02-30"), r"line 3 \(video_id 'q1'\): session_date '2024-02-30' is not a date"),
    "date format": (_set(1, "session_date", "02/03/2024"), r"line 3 \(video_id 'q1'\): column 'session_date'"),
}


@pytest.mark.parametrize("case", BAD_SHEETS)
def test_load_samples_rejects(tmp_path, case):
    rows, message = BAD_SHEETS[case]
    make_cohort(tmp_path, rows=rows)
    if case == "missing video":
        (tmp_path / "data" / "videos" / "missing.mp4").unlink()
    with pytest.raises(SheetError) as info:
        load(tmp_path)
    text = str(info.value)
    assert str(tmp_path / "data" / "videos.tsv") in text
    assert re.search(message, text), text


def test_load_samples_reports_every_problem(tmp_path):
    rows = [_set(0, "phantom_id", "P9")[0], _set(1, "scope_id", "scope-Z")[1]]
    make_cohort(tmp_path, rows=rows)
    with pytest.raises(SheetError, match="problems in the sample sheets") as info:
        load(tmp_path)
    assert "'P9'" in str(info.value) and "'scope-Z'" in str(info.value)


def test_load_samples_missing_column_and_ragged_rows(tmp_path):
    make_cohort(tmp_path)
    sheet = tmp_path / "data" / "videos.tsv"
    write_tsv(sheet, [h for h in HEADER if h != "scope_id"], [r[:7] + r[8:] for r in VIDEO_ROWS])
    with pytest.raises(SheetError, match=r"videos\.tsv: missing column\(s\) scope_id"):
        load(tmp_path)
    sheet.write_text("\t".join(HEADER) + "\n" + "\t".join(VIDEO_ROWS[0][:5]) + "\n")
    with pytest.raises(SheetError, match=r"videos\.tsv: line 2: 5 tab-separated cells"):
        load(tmp_path)


def test_duplicate_phantom(tmp_path):
    make_cohort(tmp_path)
    write_tsv(tmp_path / "data" / "phantoms.tsv", ["phantom_id", "ct_path", "calyx_table"],
              [["P1", "a.nii", "a.tsv"], ["P1", "b.nii", "b.tsv"]])
    with pytest.raises(SheetError, match=r"phantoms\.tsv: line 3: duplicate phantom_id 'P1'"):
        load(tmp_path)


def test_checks_run_without_schema(tmp_path):
    make_cohort(tmp_path, rows=_set(1, "video_id", "a/b"))
    with pytest.raises(SheetError, match="'a/b' is not a valid id"):
        load_samples(tmp_path / "data" / "videos.tsv", tmp_path / "data" / "phantoms.tsv",
                     config_of(tmp_path))


def test_id_pattern_is_the_schemas():
    for name in ("config", "samples", "phantoms"):
        schema = yaml.safe_load((SCHEMAS / f"{name}.schema.yaml").read_text())
        assert schema["$defs"]["id"]["pattern"] == ID_PATTERN, name


@pytest.mark.parametrize("ident, ok", [("v01", True), ("P1_a.b-c", True), ("a", True),
                                       ("a/b", False), ("..", False), ("a..b", False),
                                       ("x y", False), ("a;rm", False), ("-a", False),
                                       (".a", False), ("", False), ("é", False), ("a" * 129, False)])
def test_check_id(ident, ok):
    assert (check_id(ident) is None) == ok


def test_wildcard_regex():
    rx = re.compile(f"(?:{wildcard_regex(['v.1', 'v11', 'v1'])})")
    assert rx.fullmatch("v.1") and rx.fullmatch("v1") and rx.fullmatch("v11")
    assert not rx.fullmatch("vx1") and not rx.fullmatch("v1/../x")
    assert not re.fullmatch(wildcard_regex([]), "")


def test_read_sheet(tmp_path):
    p = tmp_path / "s.tsv"
    p.write_text("a\t b \n\n1\t2 \n")
    assert read_sheet(p) == [{"a": "1", "b": "2"}]
    p.write_text("a\ta\n1\t2\n")
    with pytest.raises(SheetError, match="repeated column"):
        read_sheet(p)
    with pytest.raises(SheetError, match="not found"):
        read_sheet(tmp_path / "missing.tsv")


def test_config_schema_defaults():
    from snakemake.utils import validate

    config = {"samples": "s.tsv", "phantoms": "p.tsv", "results": "r",
              "calibration": {"scopes": {"scope-A": "cal/A"}}}
    validate(config, str(SCHEMAS / "config.schema.yaml"))
    assert config["frames"] == {"stride": 2, "image_format": "jpg", "jpeg_quality": 95, "mask_erode_px": 3, "max_size": 640}
    assert config["calibration"]["board"]["dictionary"] == "DICT_4X4_50"
    assert config["calibration"]["min_views"] == 8 and config["annotations"] is None
    # The shipped default config is valid as it stands.
    validate(yaml.safe_load((REPO / "config.yaml").read_text()), str(SCHEMAS / "config.schema.yaml"))
    for bad in ({"frames": {"stride": 0}}, {"frames": {"strid": 2}}, {"unknown_key": 1},
                {"calibration": {"scopes": {"a/b": "x"}}}):
        with pytest.raises(Exception):
            validate({**config, **bad}, str(SCHEMAS / "config.schema.yaml"))


def test_every_schema_property_is_described():
    def walk(node, where):
        if isinstance(node, dict):
            for name, sub in node.get("properties", {}).items():
                assert "description" in sub, f"{where}.{name}"
            for key, sub in node.items():
                walk(sub, f"{where}.{key}")

    for name in ("config", "samples", "phantoms"):
        walk(yaml.safe_load((SCHEMAS / f"{name}.schema.yaml").read_text()), name)


# ================================================================================ Snakemake
@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    root = tmp_path_factory.mktemp("cohort")
    make_cohort(root)
    return root


@pytest.fixture(scope="module")
def ran(cohort):
    proc = snakemake(cohort, "--cores", "2")
    assert proc.returncode == 0, output(proc)
    return cohort


def test_lint_is_clean(cohort):
    env = REPO / "workflow" / "envs" / "calyxcheck.yaml"
    assert env.is_file(), f"{env} is missing: without it the rules declare no software environment"
    proc = snakemake(cohort, "--lint", until=())
    text = output(proc)
    assert proc.returncode == 0, text
    # Clean means the congratulation and nothing else: no lints, no warnings.
    lines = [line for line in text.splitlines() if line.strip()]
    assert lines == ["Congratulations, your workflow is in a good condition!"], text


@pytest.mark.slow    # runs the workflow's jobs
def test_run_frames(ran):
    for video, n in N_FRAMES.items():
        out = ran / "results" / "frames" / video
        table = pq.read_table(out / "frames.parquet")
        expected = list(range(0, n, STRIDE))
        assert table.column("frame").to_pylist() == expected
        assert sorted(p.name for p in (out / "images").glob("*.jpg")) == table.column("file").to_pylist()
        assert (out / "mask.png").is_file()
        meta = frames_metadata(out / "frames.parquet")
        assert meta["stride"] == STRIDE and meta["n_source_frames"] == n
        assert abs(meta["mask_r"] - 44.2) < 2.0
        assert meta["mask_shape"] == "circle" and meta["mask_source"] == "detected"
        assert (ran / "results" / "logs" / "frames" / f"{video}.log").read_text().count("field of view") == 1
        assert (ran / "results" / "benchmarks" / "frames" / f"{video}.tsv").is_file()


@pytest.mark.slow    # runs the workflow's jobs
def test_given_masks_of_the_scope_and_of_the_sheet(tmp_path):
    """calibration.scopes.<id>.mask is used for the scope's videos, a sheet's mask_path wins."""
    import cv2

    scope_mask, own_mask = np.zeros((104, 112), np.uint8), np.zeros((104, 112), np.uint8)
    cv2.circle(scope_mask, (56, 52), 40, 255, -1)
    cv2.rectangle(own_mask, (20, 20), (90, 80), 255, -1)
    (tmp_path / "data").mkdir()
    cv2.imwrite(str(tmp_path / "data" / "scope_mask.png"), scope_mask)
    cv2.imwrite(str(tmp_path / "data" / "q1_mask.png"), own_mask)
    rows = [r + [m] for r, m in zip(VIDEO_ROWS, ["", "q1_mask.png"])]
    make_cohort(tmp_path, rows=rows, extra_config={"calibration": {"scopes": {"scope-A": {
        "images": "data/calibration/scope-A", "mask": "data/scope_mask.png"}}}})
    write_tsv(tmp_path / "data" / "videos.tsv", HEADER + ["mask_path"], rows)
    proc = snakemake(tmp_path, "--cores", "1", until=("--until", "frames"))
    assert proc.returncode == 0, output(proc)
    for video, given, expect in (("ref.1", "scope_mask.png", scope_mask), ("q1", "q1_mask.png", own_mask)):
        meta = frames_metadata(tmp_path / "results" / "frames" / video / "frames.parquet")
        assert meta["mask_shape"] == "given" and meta["mask_source"].endswith(given)
        written = cv2.imread(str(tmp_path / "results" / "frames" / video / "mask.png"), 0) > 0
        # the given mask shrunk by mask_erode_px (3): inside it, and most of it
        assert not (written & (expect == 0)).any() and written.sum() > 0.8 * (expect > 0).sum()
    # a missing mask is named before any job runs
    (tmp_path / "data" / "q1_mask.png").unlink()
    proc = snakemake(tmp_path, "-n", until=("--until", "frames"))
    assert proc.returncode != 0 and "mask_path: field-of-view mask not found" in output(proc)


@pytest.mark.slow    # runs the workflow's jobs
def test_dry_run_after_run_plans_nothing(ran):
    proc = snakemake(ran, "-n")
    assert proc.returncode == 0, output(proc)
    assert plans_nothing(output(proc)), output(proc)


@pytest.mark.slow    # runs the workflow's jobs
def test_changed_param_reruns_exactly_those_jobs(ran):
    # A second config file overrides the first key by key, as a user's override would.
    (ran / "stride2.yaml").write_text("frames: {stride: 2}\n")
    proc = snakemake(ran, "-n", configfiles=("cohort.yaml", "stride2.yaml"))
    text = output(proc)
    assert proc.returncode == 0, text
    assert re.search(r"^frames\s+2$", text, re.M), text
    assert "Params have changed" in text, text


@pytest.mark.slow    # runs the workflow's jobs
def test_default_profile(ran):
    proc = snakemake(ran, "-n", profile=str(REPO / "profiles" / "default"))
    assert proc.returncode == 0, output(proc)
    assert plans_nothing(output(proc))


def test_bad_sheet_stops_before_any_job(tmp_path):
    make_cohort(tmp_path, rows=_set(1, "video_id", "a;rm"))
    proc = snakemake(tmp_path, "-n")
    assert proc.returncode != 0
    assert "video_id 'a;rm' is not a valid id" in output(proc), output(proc)
    assert str(tmp_path / "data" / "videos.tsv") in output(proc)


def test_bad_config_is_rejected(tmp_path):
    make_cohort(tmp_path, extra_config={"frames": {"stride": 0}})
    proc = snakemake(tmp_path, "-n")
    assert proc.returncode != 0
    assert "stride" in output(proc)


@pytest.mark.slow    # runs the workflow's jobs
def test_one_bad_video_does_not_stop_the_others(tmp_path):
    make_cohort(tmp_path, black={"q1"})
    proc = snakemake(tmp_path, "--cores", "2", "--keep-going")
    assert proc.returncode != 0
    frames = tmp_path / "results" / "frames"
    assert (frames / "ref.1" / "frames.parquet").is_file()
    assert not (frames / "q1" / "frames.parquet").exists()
    assert not (frames / "q1" / "images").exists()
    log = (tmp_path / "results" / "logs" / "frames" / "q1.log").read_text()
    assert "no field stop found" in log and "q1.mp4" in log
