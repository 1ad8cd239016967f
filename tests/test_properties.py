"""Property-based tests (hypothesis) of the input checks and of the pose filters.

Three groups:

* sample sheets and ids (:mod:`calyxcheck.sheets`): what :func:`check_id` lets through is a safe
  single path component, :func:`wildcard_regex` matches exactly its ids, and
  :func:`load_samples` round-trips any valid generated cohort and names the sheet and the id of
  a duplicated ``video_id`` or an unknown ``phantom_id``;
* the config schema (``workflow/schemas/config.schema.yaml``), with Snakemake's
  default-filling validation: out-of-range values, unknown keys and unknown feature types are
  rejected, generated valid values are accepted and the defaults filled in;
* the spatio-temporal pose filters of :mod:`calyxcheck.localization` (:func:`filter_poses`, the
  table form of what :func:`localize_video` does online) and gap bridging
  (:func:`bridge_gaps`), against a real CT-mesh ``inside`` test (:func:`mesh_inside` of a PLY).

Writing them found five defects, since fixed: an id with a trailing newline passed, NaN passed
every numeric bound, ``stride: 2.0`` passed the schema but not the frames stage, localize.features
took any key, and a SIGTERM'd job left the atomic writer's temporary file behind.
"""

from __future__ import annotations

import copy
import datetime as dt
import itertools
import json
import math
import re
import tempfile
from functools import cache
from pathlib import Path

import jsonschema
import numpy as np
import pyarrow as pa
import pytest
import yaml
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from cohorts import HEADER, SCHEMAS, write_tsv

from calyxcheck.camera import camera_center, pose_to_qt, qt_to_pose
from calyxcheck.io import SheetError
from calyxcheck.localization import (
    POSES_SCHEMA,
    bridge_gaps,
    filter_poses,
    mesh_inside,
    reject_islands,
    speed_limit_mm,
)
from calyxcheck.sheets import (
    ID_MAX_LEN,
    ID_PATTERN,
    ROLES,
    check_id,
    load_samples,
    wildcard_regex,
)

CONFIG_SCHEMA = SCHEMAS / "config.schema.yaml"
QT = ("qw", "qx", "qy", "qz", "tx", "ty", "tz")

# database=None: no example database written into the repository (failures print their example)
FEW = settings(max_examples=60, deadline=None, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
SOME = settings(max_examples=150, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# ============================================================================ ids and sheets
#: what may follow the first character of an id
ID_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-"
#: characters that must never reach a path or a shell command line through an id
SHELL_META = set(";&|$`<>()[]{}*?!~#'\"\\%^=,:@+")
WHITESPACE = set(" \t\n\r\x0b\x0c\u00a0\u2003\u3000")
FORBIDDEN = sorted(SHELL_META | WHITESPACE | {"/", "\x00"})

#: valid ids as the sheets use them (short, so that lists of them stay cheap)
IDS = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,15}", fullmatch=True).filter(lambda s: ".." not in s)

#: arbitrary text biased towards the characters that matter here
NASTY_TEXT = st.lists(st.one_of(st.sampled_from(ID_CHARS), st.sampled_from(FORBIDDEN),
                                st.sampled_from(["..", "/..", "../"]), st.characters()),
                      max_size=30).map("".join)


def _is_safe_component(value: str, results: Path) -> bool:
    joined = (results / value).resolve()
    return (joined.parent == results and joined.name == value
            and joined.is_relative_to(results))


@SOME
@given(NASTY_TEXT | IDS)
@example("a" * ID_MAX_LEN)
@example("a" * (ID_MAX_LEN + 1))
def test_accepted_ids_are_safe_path_components(value):
    if check_id(value) is not None:
        return
    assert "/" not in value and "\\" not in value and ".." not in value
    assert not any(c.isspace() for c in value), repr(value)
    assert not set(value) & SHELL_META, repr(value)
    assert value.isascii() and value.isprintable()
    assert not value.startswith((".", "-")) and 1 <= len(value) <= ID_MAX_LEN
    results = Path("/srv/cohort/results")
    assert _is_safe_component(value, results), value
    # and the schemas' pattern (the same text) agrees
    assert re.search(ID_PATTERN, value)


@SOME
@given(IDS, st.sampled_from(FORBIDDEN + ["..", "/../", "a/b"]), IDS | st.just(""), st.booleans())
def test_text_with_a_forbidden_part_is_rejected(prefix, bad, suffix, at_start):
    value = (bad + prefix + suffix) if at_start else (prefix + bad + suffix)
    assert check_id(value) is not None, repr(value)


@FEW
@given(IDS)
@example("v01")
def test_id_with_a_trailing_newline_is_rejected(ident):
    assert check_id(ident + "\n") is not None


def test_schema_id_pattern_rejects_a_trailing_newline():
    schema = yaml.safe_load(CONFIG_SCHEMA.read_text())
    errors = list(jsonschema.Draft202012Validator(schema["$defs"]["id"]).iter_errors("scope-A\n"))
    assert errors


@SOME
@given(st.sets(IDS, max_size=8), st.lists(NASTY_TEXT | IDS, max_size=10))
def test_wildcard_regex_matches_exactly_its_ids(ids, others):
    rx = wildcard_regex(ids)
    # the way Snakemake embeds a wildcard constraint in an output pattern
    path_rx = re.compile(rf"results/frames/(?P<video>{rx})/frames\.parquet$")
    near = [i + s for i in ids for s in ("", "x", ".", "/../x", "\n")] + [i[:-1] for i in ids]
    near += [a + b for a in ids for b in ids] + [f"{a}|{b}" for a in ids for b in ids]
    for s in [*others, *near, ""]:
        assert bool(re.fullmatch(f"(?:{rx})", s)) == (s in ids), (sorted(ids), s)
        m = path_rx.match(f"results/frames/{s}/frames.parquet")
        if s in ids:
            assert m and m["video"] == s
        else:
            assert m is None, (sorted(ids), s)


@st.composite
def cohorts(draw):
    """Rows of a valid video sheet and phantom sheet, and the config they need."""
    phantom_ids = draw(st.lists(IDS, min_size=1, max_size=3, unique_by=str.casefold))
    video_ids = draw(st.lists(IDS, min_size=1, max_size=6, unique_by=str.casefold))
    scopes = draw(st.lists(IDS, min_size=1, max_size=2, unique_by=str.casefold))
    with_em = draw(st.booleans())
    rows, has_reference = [], set()
    for vid in video_ids:
        pid = draw(st.sampled_from(phantom_ids))
        # the first video of a phantom is its reference, so every query has one
        role = draw(st.sampled_from(ROLES)) if pid in has_reference else "reference"
        has_reference.add(pid)
        row = [vid, pid, role, draw(IDS), draw(st.sampled_from(["slow", "normal"])),
               draw(st.sampled_from(["none", "verbal", "gaze"])),
               draw(st.dates(min_value=dt.date(1900, 1, 1))).isoformat(),
               draw(st.sampled_from(scopes)), f"videos/{vid}.mp4"]
        if with_em:
            row.append(draw(st.sampled_from(["", f"em/{vid}.tsv"])))
        row.append(draw(st.from_regex(r"[a-z0-9 ]{0,6}", fullmatch=True)).strip() or "-")
        rows.append(row)
    header = (HEADER if with_em else HEADER[:-1]) + ["notes"]
    phantom_rows = [[p, f"ct/{p}.nii.gz", f"ct/{p}_calyces.tsv"] for p in phantom_ids]
    config = {"calibration": {"scopes": {s: f"cal/{s}" for s in scopes}}}
    pad = draw(st.booleans())
    return header, rows, phantom_rows, config, pad


@pytest.fixture(scope="module")
def sheet_root(tmp_path_factory):
    return tmp_path_factory.mktemp("sheets")


def _write_cohort(root: Path, header, rows, phantom_rows, pad=False):
    d = Path(tempfile.mkdtemp(dir=root))
    cell = (lambda c: f" {c}  ") if pad else (lambda c: c)
    samples = write_tsv(d / "data" / "videos.tsv", header, [[cell(c) for c in r] for r in rows])
    phantoms = write_tsv(d / "data" / "phantoms.tsv", ["phantom_id", "ct_path", "calyx_table"],
                         [[cell(c) for c in r] for r in phantom_rows])
    for r in rows:
        video = d / "data" / r[8]
        video.parent.mkdir(parents=True, exist_ok=True)
        video.touch()
    return samples, phantoms


def _load(samples, phantoms, config):
    return load_samples(samples, phantoms, config, samples_schema=SCHEMAS / "samples.schema.yaml",
                        phantoms_schema=SCHEMAS / "phantoms.schema.yaml")


@FEW
@given(cohorts())
def test_valid_sheet_round_trips(sheet_root, cohort):
    header, rows, phantom_rows, config, pad = cohort
    samples, phantoms_tsv = _write_cohort(sheet_root, header, rows, phantom_rows, pad)
    videos, phantoms = _load(samples, phantoms_tsv, config)
    base = samples.parent.resolve()
    assert list(videos) == [r[0] for r in rows]
    assert list(phantoms) == [r[0] for r in phantom_rows]
    for line, r in enumerate(rows, start=2):
        v = videos[r[0]]
        cells = dict(zip(header, r))
        assert v["line"] == line
        for col in ("phantom_id", "role", "operator_id", "speed", "guidance", "session_date",
                    "scope_id", "notes"):
            assert v[col] == cells[col], col
        assert v["path"] == str(base / cells["path"])
        em = cells.get("em_path", "")
        assert v["em_path"] == (str(base / em) if em else None)
        # every id is a safe folder name under results/
        assert _is_safe_component(v["video_id"], base / "results")
    for p in phantom_rows:
        assert phantoms[p[0]]["ct_path"] == str(base / p[1])
        assert phantoms[p[0]]["calyx_table"] == str(base / p[2])


@FEW
@given(cohorts(), st.data())
def test_duplicate_video_id_names_sheet_and_id(sheet_root, cohort, data):
    header, rows, phantom_rows, config, pad = cohort
    rows = [list(r) for r in rows]
    i = data.draw(st.integers(0, len(rows) - 1))
    case_only = data.draw(st.booleans()) and any(c.isalpha() for c in rows[i][0])
    dup = list(rows[i])
    if case_only:
        dup[0] = dup[0].swapcase()
        dup[8] = f"videos/{dup[0]}_.mp4"
    j = data.draw(st.integers(0, len(rows)))
    rows.insert(j, dup)
    # indices after the insertion: the earlier occurrence is reported as "first"
    first, second = (j, i + 1) if j <= i else (i, j)
    samples, phantoms_tsv = _write_cohort(sheet_root, header, rows, phantom_rows, pad)
    with pytest.raises(SheetError) as info:
        _load(samples, phantoms_tsv, config)
    text = str(info.value)
    assert str(samples.resolve()) in text
    later, earlier = rows[second][0], rows[first][0]
    if case_only:
        assert (f"line {second + 2}: video_id {later!r} differs from {earlier!r} "
                f"(line {first + 2}) only in letter case") in text, text
    else:
        assert f"line {second + 2}: duplicate video_id {later!r} (first on line {first + 2})" in text, text


@FEW
@given(cohorts(), st.data())
def test_unknown_phantom_names_sheet_and_id(sheet_root, cohort, data):
    header, rows, phantom_rows, config, pad = cohort
    rows = [list(r) for r in rows]
    known = {p[0] for p in phantom_rows}
    unknown = data.draw(IDS.filter(lambda p: p not in known))
    i = data.draw(st.integers(0, len(rows) - 1))
    rows[i][1] = unknown
    samples, phantoms_tsv = _write_cohort(sheet_root, header, rows, phantom_rows, pad)
    with pytest.raises(SheetError) as info:
        _load(samples, phantoms_tsv, config)
    text = str(info.value)
    assert (f"{samples.resolve()}: line {i + 2} (video_id {rows[i][0]!r}): phantom_id {unknown!r} "
            f"is not in {phantoms_tsv.resolve()}") in text, text


# ============================================================================ config schema
def _base_config() -> dict:
    """The minimal valid config, as tests/test_workflow.py's make_cohort writes it."""
    return {"samples": "data/videos.tsv", "phantoms": "data/phantoms.tsv", "results": "results",
            "calibration": {"scopes": {"scope-A": "data/calibration/scope-A"}},
            "frames": {"stride": 3}}


@cache
def _schema() -> dict:
    return yaml.safe_load(CONFIG_SCHEMA.read_text())


@cache
def _validator():
    """Draft 2020-12 with Snakemake's default filling (snakemake.utils.validate, set_default):
    before its properties are checked, every absent property with a ``default`` gets it. The
    schema is loaded once here, so each default is copied (Snakemake reloads the file per call)."""
    base = jsonschema.Draft202012Validator
    check_properties = base.VALIDATORS["properties"]

    def set_defaults(validator, properties, instance, schema):
        if isinstance(instance, dict):
            for name, sub in properties.items():
                if "default" in sub:
                    instance.setdefault(name, copy.deepcopy(sub["default"]))
        yield from check_properties(validator, properties, instance, schema)

    return jsonschema.validators.extend(base, {"properties": set_defaults})(_schema())


def _valid(config: dict) -> bool:
    """What workflow/rules/common.smk accepts: the schema, then check_config_values."""
    from calyxcheck.sheets import check_config_values

    try:
        _validator().validate(config)
        check_config_values(config)
    except (jsonschema.ValidationError, ValueError):
        return False
    return True


def _with(path: tuple[str, ...], value) -> dict:
    """The minimal config with ``value`` at ``path`` (blocks along the way created)."""
    config = _base_config()
    node = config
    for key in path[:-1]:
        node = node.setdefault(key, {})
    node[path[-1]] = value
    return config


def _with_block(block: tuple[str, ...], values: dict) -> tuple[dict, dict]:
    """The minimal config with ``values`` set in the block at ``block``; and that block."""
    config = _base_config()
    node = config
    for key in block:
        node = node.setdefault(key, {})
    node.update(values)
    return config, node


def _leaf(sub: dict):
    """A strategy of valid values of a scalar schema, or None for the others."""
    if "enum" in sub:
        return st.sampled_from(sub["enum"])
    if "oneOf" in sub:
        parts = [_leaf(s) for s in sub["oneOf"]]
        return None if None in parts else st.one_of(parts)
    kind = sub.get("type")
    if kind == "boolean":
        return st.booleans()
    if kind == "integer":
        lo = sub.get("minimum", sub.get("exclusiveMinimum", -10**6 - 1) + 1)
        hi = sub.get("maximum", sub.get("exclusiveMaximum", 10**6 + 1) - 1)
        return st.integers(lo, hi)
    if kind == "number":
        lo = sub.get("minimum", sub.get("exclusiveMinimum", -1e6))
        hi = sub.get("maximum", sub.get("exclusiveMaximum", 1e6))
        return st.floats(lo, hi, exclude_min="exclusiveMinimum" in sub,
                         exclude_max="exclusiveMaximum" in sub, allow_nan=False,
                         allow_infinity=False)
    return None


def _resolve(sub: dict) -> dict:
    """A sub-schema with a local ``$ref`` (``#/$defs/name``) merged in, and an ``anyOf`` of null
    or one object reduced to that object (localize.features)."""
    if "anyOf" in sub:
        objects = [_resolve(s) for s in sub["anyOf"] if s.get("type") != "null"]
        if len(objects) == 1:
            sub = {**{k: v for k, v in sub.items() if k != "anyOf"}, **objects[0]}
    if "$ref" in sub:
        name = sub["$ref"].removeprefix("#/$defs/")
        sub = {**_schema()["$defs"][name], **{k: v for k, v in sub.items() if k != "$ref"}}
    return sub


def _blocks(schema=None, path=()):
    """(path, schema) of every object of the config schema with its own properties."""
    schema = _schema() if schema is None else _resolve(schema)
    if schema.get("type") == "object" and "properties" in schema:
        yield path, schema
        for name, sub in schema["properties"].items():
            yield from _blocks(sub, (*path, name))


BLOCKS = dict(_blocks())
CLOSED_BLOCKS = [p for p, s in BLOCKS.items() if s.get("additionalProperties") is False]
LEAVES = {p: {k: _leaf(v) for k, v in s["properties"].items() if _leaf(v) is not None}
          for p, s in _blocks() if p}
LEAVES = {p: leaves for p, leaves in LEAVES.items() if leaves}


def test_the_schema_walk_finds_the_blocks():
    assert () in CLOSED_BLOCKS and ("frames",) in CLOSED_BLOCKS
    assert ("calibration", "board") in CLOSED_BLOCKS and ("reconstruct", "features") in CLOSED_BLOCKS
    assert ("localize",) in LEAVES and "max_speed_mm_s" in LEAVES[("localize",)]


def test_minimal_config_gets_the_defaults():
    config = _base_config()
    assert _valid(config)
    assert config["frames"] == {"stride": 3, "image_format": "jpg", "jpeg_quality": 95, "mask_erode_px": 3, "max_size": 640}
    assert config["localize"]["max_speed_mm_s"] == 135.0 and config["visitation"]["vs_thd"] == 0.45


@SOME
@given(st.integers(max_value=0) | st.floats(allow_nan=False).filter(lambda x: not float(x).is_integer())
       | st.text(max_size=4) | st.booleans() | st.none())
def test_stride_below_one_or_not_an_integer_is_rejected(stride):
    assert not _valid(_with(("frames", "stride"), stride))


@SOME
@given(st.integers(1, 10**9))
def test_positive_stride_is_accepted(stride):
    config = _with(("frames", "stride"), stride)
    assert _valid(config) and config["frames"]["stride"] == stride


def test_every_stride_the_schema_accepts_the_frames_stage_accepts(tmp_path):
    from calyxcheck.frames import VideoError, extract_frames

    config = _with(("frames", "stride"), 2.0)
    if not _valid(config):
        return  # refused up front: fine
    try:
        extract_frames(tmp_path / "missing.mp4", tmp_path / "images", stride=config["frames"]["stride"])
    except VideoError:
        pass  # the missing video: the stride itself was accepted
    except ValueError as e:
        pytest.fail(f"the frames stage refuses a stride the schema accepted: {e}")


@SOME
@given(st.floats(0, 1) | st.integers(0, 1) | st.just("auto"))
def test_vs_thd_in_unit_interval_or_auto_is_accepted(vs_thd):
    config = _with(("visitation", "vs_thd"), vs_thd)
    assert _valid(config) and config["visitation"]["vs_thd"] == vs_thd


@SOME
@given(st.floats(allow_nan=False).filter(lambda x: not 0 <= x <= 1)
       | st.integers().filter(lambda x: not 0 <= x <= 1)
       | st.text(max_size=8).filter(lambda s: s != "auto") | st.booleans() | st.none()
       | st.lists(st.just("auto"), min_size=1, max_size=1))
def test_vs_thd_outside_unit_interval_or_another_string_is_rejected(vs_thd):
    assert not _valid(_with(("visitation", "vs_thd"), vs_thd))


@pytest.mark.parametrize("path", [("visitation", "vs_thd"), ("localize", "max_speed_mm_s")])
def test_nan_is_rejected(path):
    assert not _valid(_with(path, math.nan))


@SOME
@given(st.text(max_size=10).filter(lambda s: s not in ("sift", "aliked")))
def test_unknown_reconstruct_feature_type_is_rejected(kind):
    assert not _valid(_with(("reconstruct", "features", "type"), kind))


@SOME
@given(st.text(max_size=10).filter(lambda s: s not in ("sift", "aliked")))
def test_unknown_localize_feature_type_is_rejected(kind):
    assert not _valid(_with(("localize", "features"), {"type": kind}))


@pytest.mark.parametrize("features", [{"max_keypoint": 500}, {"ratio": 7}])
def test_bad_localize_feature_settings_are_rejected(features):
    assert not _valid(_with(("localize", "features"), features))


@SOME
@given(st.sampled_from(CLOSED_BLOCKS), st.text(min_size=1, max_size=12), st.integers() | st.text(max_size=3))
def test_unknown_key_in_a_closed_block_is_rejected(block, key, value):
    assume(key not in BLOCKS[block]["properties"])
    assert not _valid(_with((*block, key), value)), (block, key)


@st.composite
def block_values(draw):
    block = draw(st.sampled_from(sorted(LEAVES)))
    names = draw(st.sets(st.sampled_from(sorted(LEAVES[block]))))
    return block, {k: draw(LEAVES[block][k]) for k in sorted(names)}


@SOME
@given(block_values())
def test_generated_valid_values_are_accepted_and_the_rest_defaulted(bv):
    block, values = bv
    config, node = _with_block(block, values)
    assert _valid(config), (block, values)      # fills the defaults into ``node`` in place
    preset = _base_config()
    for key in block:
        preset = preset.get(key, {})
    for name, sub in BLOCKS[block]["properties"].items():
        if name in values:
            assert node[name] == values[name]
        elif name in preset:
            assert node[name] == preset[name]
        elif "default" in sub and _leaf(sub) is not None:
            assert node[name] == sub["default"], name


@settings(max_examples=25, deadline=None, database=None)
@given(block_values(), st.booleans())
def test_snakemake_validate_agrees(bv, break_it):
    """The fast validator above behaves as snakemake.utils.validate (which the workflow calls)."""
    from snakemake.exceptions import WorkflowError
    from snakemake.utils import validate

    block, values = bv
    config, node = _with_block(block, values)
    if break_it:
        node["no_such_key"] = 1
    ours = copy.deepcopy(config)
    ok = _valid(ours)
    try:
        validate(config, str(CONFIG_SCHEMA))
        theirs = True
    except WorkflowError:
        theirs = False
    assert ok == theirs == (not break_it)
    if ok:
        assert ours == config


# ============================================================================ pose filters
RADIUS = 10.0
FAILED = ("blurred", "too_few_features", "no_retrieval_match", "pnp_failed", "too_few_inliers")


@pytest.fixture(scope="module")
def inside(tmp_path_factory):
    """The lumen test of a closed CT mesh PLY (an icosphere, radius 10 mm), through the
    workflow's own entry (mesh_inside -> MeshIndex.inside)."""
    import trimesh

    path = tmp_path_factory.mktemp("mesh") / "ct_mesh.ply"
    trimesh.creation.icosphere(subdivisions=2, radius=RADIUS).export(path)
    fn = mesh_inside(path)
    assert fn(np.array([[0.0, 0, 0], [0, 0, RADIUS + 1]])).tolist() == [True, False]
    return fn


unit_quats = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: sum(x * x for x in q) > 0.05)


@st.composite
def pose_tables(draw, max_rows=16, with_interpolated=False, shuffle=False):
    """A poses table: a random walk of camera centres around the mesh (some steps too fast,
    some outside), random rotations, some failed rows; t_s non-decreasing (repeats too)."""
    n = draw(st.integers(1, max_rows))
    dts = draw(st.lists(st.sampled_from([0.0, 1 / 30, 0.05, 0.1, 0.2, 0.4]) | st.floats(0, 0.6),
                        min_size=n, max_size=n))
    t = np.cumsum(dts)
    start = np.array(draw(st.tuples(*[st.floats(-6, 6)] * 3)))
    small, jump = st.tuples(*[st.floats(-2, 2)] * 3), st.tuples(*[st.floats(-12, 12)] * 3)
    steps = draw(st.lists(st.one_of(small, small, jump), min_size=n, max_size=n))
    centres = np.clip(start + np.cumsum(np.array(steps) * (np.arange(n) > 0)[:, None], axis=0), -12, 12)
    q = np.array(draw(st.lists(unit_quats, min_size=n, max_size=n)))
    R = Rotation.from_quat(q).as_matrix()
    qt = pose_to_qt(R, -np.einsum("nij,nj->ni", R, centres))
    localized = np.array(draw(st.lists(st.sampled_from([True, True, True, False]), min_size=n,
                                       max_size=n)))
    interpolated = np.zeros(n, bool)
    if with_interpolated:
        interpolated = localized & np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    qt[~localized] = np.nan
    reasons = [None if ok else draw(st.sampled_from(FAILED)) for ok in localized]
    n_inliers = np.array(draw(st.lists(st.integers(0, 500), min_size=n, max_size=n)), np.int32)
    order = np.arange(n)
    if shuffle:
        order = np.array(draw(st.permutations(list(range(n)))), int)
    cols = {"frame": np.arange(n, dtype=np.int64) * 3, "t_s": t, "localized": localized,
            "reason": reasons, **{c: qt[:, k] for k, c in enumerate(QT)},
            "n_inliers": n_inliers, "interpolated": interpolated}
    cols = {k: [v[i] for i in order] if isinstance(v, list) else np.asarray(v)[order]
            for k, v in cols.items()}
    return pa.Table.from_pydict(cols, schema=POSES_SCHEMA)


def _rows(table: pa.Table) -> list[dict]:
    return table.to_pylist()


def _centre(row: dict) -> np.ndarray:
    R, t = qt_to_pose(np.array([row[c] for c in QT]))
    return camera_center(R[0], t[0])


def _time_order(table: pa.Table) -> np.ndarray:
    return np.argsort(table["t_s"].to_numpy(), kind="stable")


def _accepted(table: pa.Table) -> np.ndarray:
    return table["localized"].to_numpy(zero_copy_only=False).astype(bool)


def _same_row(a: dict, b: dict) -> bool:
    return all(a[k] == b[k] or (isinstance(a[k], float) and math.isnan(a[k]) and math.isnan(b[k]))
               for k in a)


thresholds = st.tuples(st.floats(5.0, 150.0), st.floats(0.0, 3.0))


@SOME
@given(pose_tables(with_interpolated=True, shuffle=True), thresholds)
def test_filter_never_accepts_a_pose_outside_the_mesh(inside, table, th):
    v, f = th
    out = filter_poses(table, inside=inside, max_speed_mm_s=v, floor_mm=f)
    assert out.schema.equals(POSES_SCHEMA, check_metadata=False)
    for a, b in zip(_rows(table), _rows(out)):
        assert (a["frame"], a["t_s"], a["n_inliers"], a["interpolated"]) == \
            (b["frame"], b["t_s"], b["n_inliers"], b["interpolated"])
        if not a["localized"] or a["interpolated"]:
            assert _same_row(a, b)      # failed rows and interpolated rows are left alone
            continue
        out_of_mesh = not inside(_centre(a)[None])[0]
        if out_of_mesh:
            assert not b["localized"] and b["reason"] == "outside_mesh"
        if not b["localized"]:
            assert b["reason"] in ("outside_mesh", "too_fast")
            assert all(math.isnan(b[c]) for c in QT)
        else:
            assert _same_row(a, b) and not out_of_mesh


@SOME
@given(pose_tables(), thresholds)
def test_accepted_chain_respects_the_speed_limit_and_rejections_are_justified(inside, table, th):
    """Soundness and greediness: each accepted pose is within the limit of the previously
    accepted one, and each ``too_fast`` pose is beyond the limit of the last accepted before it
    (in time order)."""
    v, f = th
    out = filter_poses(table, inside=inside, max_speed_mm_s=v, floor_mm=f)
    rows_in, rows_out = _rows(table), _rows(out)
    last = None
    for i in _time_order(table):
        a, b = rows_in[i], rows_out[i]
        if not a["localized"] or b["reason"] == "outside_mesh":
            continue
        c = _centre(a)
        limit = None if last is None else speed_limit_mm(a["t_s"] - last[1], v, f)
        if b["localized"]:
            assert limit is None or np.linalg.norm(c - last[0]) <= limit
            last = (c, a["t_s"])
        else:
            assert b["reason"] == "too_fast" and last is not None
            assert np.linalg.norm(c - last[0]) > limit


@SOME
@given(pose_tables(), thresholds, st.floats(0, 100), st.floats(0, 3))
def test_looser_thresholds_first_change_is_a_gain(inside, table, th, more_speed, more_floor):
    """Raising max_speed_mm_s / floor_mm is not monotone in the accepted set (see the example
    below), but the decisions agree up to the first frame where they differ, and there the looser
    thresholds accept what the stricter rejected. The outside-mesh rejections do not depend on
    the thresholds at all, and when the strict thresholds accept every pose inside the mesh so do
    the looser ones."""
    v, f = th
    strict = filter_poses(table, inside=inside, max_speed_mm_s=v, floor_mm=f)
    loose = filter_poses(table, inside=inside, max_speed_mm_s=v + more_speed, floor_mm=f + more_floor)
    rs, rl = strict["reason"].to_pylist(), loose["reason"].to_pylist()
    assert [r == "outside_mesh" for r in rs] == [r == "outside_mesh" for r in rl]
    a_s, a_l = _accepted(strict), _accepted(loose)
    for i in _time_order(table):
        if a_s[i] != a_l[i]:
            assert a_l[i] and not a_s[i] and rs[i] == "too_fast"
            break
    if "too_fast" not in rs:
        assert "too_fast" not in rl and (a_s == a_l).all()


def _runs(table: pa.Table, jump_mm: float) -> list[list[int]]:
    """Row indices of the accepted, not interpolated rows in time order, cut where consecutive
    camera centres are more than ``jump_mm`` apart."""
    rows = _rows(table)
    runs: list[list[int]] = []
    last = None
    for i in _time_order(table):
        if not rows[i]["localized"] or rows[i]["interpolated"]:
            continue
        c = _centre(rows[i])
        if last is None or np.linalg.norm(c - last) > jump_mm:
            runs.append([])
        runs[-1].append(int(i))
        last = c
    return runs


@SOME
@given(pose_tables(with_interpolated=True, shuffle=True), st.floats(1.0, 15.0), st.integers(0, 5))
def test_island_filter_only_removes_and_leaves_no_short_run_inside(table, jump_mm, min_poses):
    """reject_islands only turns accepted rows into ``isolated`` ones; afterwards no run shorter
    than ``min_poses`` is left except the first and the last, so a second pass changes nothing."""
    out = reject_islands(table, jump_mm, min_poses)
    assert out.schema.equals(POSES_SCHEMA, check_metadata=False)
    for a, b in zip(_rows(table), _rows(out)):
        if not _same_row(a, b):
            assert a["localized"] and not a["interpolated"] and min_poses > 1
            assert not b["localized"] and b["reason"] == "isolated"
            assert all(math.isnan(b[c]) for c in QT) and b["n_inliers"] == a["n_inliers"]
    runs = _runs(out, jump_mm)
    if min_poses > 1:
        assert all(len(r) >= min_poses for r in runs[1:-1])
    again = reject_islands(out, jump_mm, min_poses)
    assert all(_same_row(a, b) for a, b in zip(_rows(out), _rows(again)))


def _line_table(t, x):
    """Accepted poses at times t with centres (x, 0, 0), identity rotation."""
    n = len(t)
    qt = np.zeros((n, 7))
    qt[:, 0] = 1.0
    qt[:, 4] = -np.asarray(x, float)
    return pa.Table.from_pydict({
        "frame": np.arange(n, dtype=np.int64), "t_s": np.asarray(t, float),
        "localized": np.ones(n, bool), "reason": [None] * n,
        **{c: qt[:, k] for k, c in enumerate(QT)},
        "n_inliers": np.full(n, 50, np.int32), "interpolated": np.zeros(n, bool)}, schema=POSES_SCHEMA)


def test_looser_speed_limit_can_reject_a_later_pose():
    """By design the speed limit is relative to the last *accepted* pose, so accepting one more
    pose (a looser limit) changes the reference for the next ones: 0 -> 15 -> -5 mm at 1 s steps
    keeps {0, -5} at 10 mm/s but {0, 15} at 15 mm/s. A superset property would be false."""
    table = _line_table([0.0, 1.0, 2.0], [0.0, 15.0, -5.0])
    strict = filter_poses(table, max_speed_mm_s=10.0, floor_mm=0.0)
    loose = filter_poses(table, max_speed_mm_s=15.0, floor_mm=0.0)
    assert _accepted(strict).tolist() == [True, False, True]
    assert _accepted(loose).tolist() == [True, True, False]


@SOME
@given(pose_tables(with_interpolated=True, shuffle=True), thresholds)
def test_filter_is_idempotent(inside, table, th):
    v, f = th
    once = filter_poses(table, inside=inside, max_speed_mm_s=v, floor_mm=f)
    twice = filter_poses(once, inside=inside, max_speed_mm_s=v, floor_mm=f)
    assert all(_same_row(a, b) for a, b in zip(_rows(once), _rows(twice)))


def _geodesic_deg(R1, R2) -> float:
    return float(np.degrees(Rotation.from_matrix(R1.T @ R2).magnitude()))


def _expected_bridges(table, max_gap_s, v, f, inside):
    """The specification of bridge_gaps: {row: (s, anchor a, anchor b)} of the rows to bridge."""
    rows = _rows(table)
    order = _time_order(table)
    anchors = [p for p, i in enumerate(order) if rows[i]["localized"] and not rows[i]["interpolated"]]
    out = {}
    for pa_, pb in itertools.pairwise(anchors):
        a, b = order[pa_], order[pb]
        between = order[pa_ + 1:pb]
        dt_ = rows[b]["t_s"] - rows[a]["t_s"]
        if len(between) == 0 or not 0 < dt_ < max_gap_s:
            continue
        ca, cb = _centre(rows[a]), _centre(rows[b])
        if np.linalg.norm(cb - ca) > speed_limit_mm(dt_, v, f):
            continue
        s = np.clip([(rows[i]["t_s"] - rows[a]["t_s"]) / dt_ for i in between], 0, 1)
        centres = (1 - s)[:, None] * ca + s[:, None] * cb
        if inside is not None and not inside(centres).all():
            continue
        out.update({int(i): (float(si), int(a), int(b)) for i, si in zip(between, s)})
    return out


@SOME
@given(pose_tables(with_interpolated=True, shuffle=True), st.sampled_from([0.0, 0.1, 0.3, 0.5, 1.0]),
       thresholds, st.booleans())
def test_bridge_gaps_follows_its_specification(inside, table, max_gap_s, th, use_mesh):
    v, f = th
    mesh = inside if use_mesh else None
    out = bridge_gaps(table, max_gap_s=max_gap_s, max_speed_mm_s=v, floor_mm=f, inside=mesh)
    expected = _expected_bridges(table, max_gap_s, v, f, mesh)
    rows_in, rows_out = _rows(table), _rows(out)
    for i, (a, b) in enumerate(zip(rows_in, rows_out)):
        if a["localized"] and not a["interpolated"]:
            assert _same_row(a, b)                  # anchors are never touched nor marked
            continue
        if i not in expected:
            assert _same_row(a, b), (i, a, b)     # no gap across a long time or a jump
            continue
        s, ia, ib = expected[i]
        ra, rb = rows_in[ia], rows_in[ib]
        assert 0 < rb["t_s"] - ra["t_s"] < max_gap_s
        assert b["localized"] and b["interpolated"] and b["reason"] is None and b["n_inliers"] == 0
        q = np.array([b[c] for c in QT[:4]])
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] >= 0
        ca, cb, c = _centre(ra), _centre(rb), _centre(b)
        np.testing.assert_allclose(c, (1 - s) * ca + s * cb, atol=1e-8)
        if mesh is not None:
            assert mesh(c[None])[0]
        # the rotation on the shortest arc between the anchors' rotations, at the fraction s
        Ra, Rb, R = (qt_to_pose(np.array([r[k] for k in QT]))[0][0] for r in (ra, rb, b))
        total = _geodesic_deg(Ra, Rb)
        assert _geodesic_deg(Ra, R) == pytest.approx(s * total, abs=1e-6)
        assert _geodesic_deg(R, Rb) == pytest.approx((1 - s) * total, abs=1e-6)
    summary = json.loads(out.schema.metadata[b"localization"])
    assert summary["n_interpolated"] == int(out["interpolated"].to_numpy().sum())
    # bridging again changes nothing
    again = bridge_gaps(out, max_gap_s=max_gap_s, max_speed_mm_s=v, floor_mm=f, inside=mesh)
    for a, b in zip(rows_out, _rows(again)):
        assert all(_close(a[k], b[k]) for k in a), (a, b)


def _close(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float):
        return (math.isnan(x) and math.isnan(y)) or abs(x - y) < 1e-9
    return x == y


@SOME
@given(pose_tables(max_rows=20), thresholds, st.sampled_from([0.2, 0.5, 1.0]))
def test_filtered_and_bridged_track_is_plausible(inside, table, th, max_gap_s):
    """What localize_main() does (filters, then bridging with the same limits and mesh): every
    localized pose -- measured or interpolated -- is inside the mesh, each is within the speed
    limit of the previous localized one, and every quaternion is a unit one."""
    v, f = th
    out = bridge_gaps(filter_poses(table, inside=inside, max_speed_mm_s=v, floor_mm=f),
                      max_gap_s, v, f, inside=inside)
    rows = _rows(out)
    prev = None
    for i in _time_order(out):
        r = rows[i]
        if not r["localized"]:
            continue
        q = np.array([r[c] for c in QT[:4]])
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] >= 0
        c = _centre(r)
        assert inside(c[None])[0]
        if prev is not None:
            assert np.linalg.norm(c - prev[0]) <= speed_limit_mm(r["t_s"] - prev[1], v, f) + 1e-9
        prev = (c, r["t_s"])
