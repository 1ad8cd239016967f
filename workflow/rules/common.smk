# Shared set-up of every stage: config and sample-sheet validation, paths, wildcard constraints
# and the named input functions. No rules here (they live in one file per stage).
import os
from pathlib import Path

from snakemake.exceptions import WorkflowError
from snakemake.logging import logger
from snakemake.utils import validate

from calyxcheck.io import SheetError
from calyxcheck.sheets import check_config_values, feature_backend, load_samples, wildcard_regex


validate(config, schema="../schemas/config.schema.yaml")
try:
    check_config_values(config)           # NaN passes every JSON Schema bound
except ValueError as e:
    raise WorkflowError(str(e)) from None

# top-level `features` / `matcher` (`auto`: ALIKED + LightGlue with CUDA, else SIFT) decide the
# backend of both stages; localization takes it from the reference it is given
FEATURES = feature_backend(config)
LEARNED = FEATURES["type"] != "sift"      # such jobs declare resources gpu=1

# NetVLAD retrieval (default off: VLAD): the query side must use the reference's network, so a
# reconstruct.netvlad_checkpoint is localize's too unless localize names one itself
if config["reconstruct"]["netvlad_checkpoint"] is not None \
        and config["localize"]["netvlad_checkpoint"] is None:
    config["localize"]["netvlad_checkpoint"] = config["reconstruct"]["netvlad_checkpoint"]
    if config["localize"]["netvlad_resize_px"] is None:
        config["localize"]["netvlad_resize_px"] = config["reconstruct"]["netvlad_resize_px"]

SCRIPTS = Path(workflow.basedir) / "scripts"
SCHEMAS = Path(workflow.basedir) / "workflow" / "schemas"
# Software environment of every rule (for `--sdm conda`), relative to the rule files.
CONDA_ENV = "../envs/calyxcheck.yaml"


def abspath(path):
    """Absolute form of a config path (relative to the working directory); None stays None."""
    return None if path is None else str(Path(path).expanduser().resolve())


# Outputs stay relative to the working directory (as given), so that targets typed on the
# command line match the rules' output patterns.
RESULTS = os.path.normpath(config["results"])
SAMPLES_TSV = abspath(config["samples"])
PHANTOMS_TSV = abspath(config["phantoms"])
ANNOTATIONS_TSV = abspath(config["annotations"])
GROUND_TRUTH_DIR = abspath(config["ground_truth"])
# calibration.scopes.<id>: the image folder, or {images: folder, mask: field-of-view mask}
CALIBRATION_DIRS = {
    scope: abspath(entry["images"] if isinstance(entry, dict) else entry)
    for scope, entry in config["calibration"]["scopes"].items()
}
SCOPE_MASKS = {
    scope: abspath(entry["mask"]) for scope, entry in config["calibration"]["scopes"].items()
    if isinstance(entry, dict) and entry.get("mask")
}

try:
    VIDEOS, PHANTOMS = load_samples(
        SAMPLES_TSV,
        PHANTOMS_TSV,
        config,
        samples_schema=SCHEMAS / "samples.schema.yaml",
        phantoms_schema=SCHEMAS / "phantoms.schema.yaml",
    )
except SheetError as e:
    raise WorkflowError(str(e)) from None


# Wildcards match only the sheet's own ids, which the schema restricts to safe characters, so
# no wildcard value can name a path outside RESULTS.
wildcard_constraints:
    video=wildcard_regex(VIDEOS),
    phantom=wildcard_regex(PHANTOMS),
    scope=wildcard_regex({v["scope_id"] for v in VIDEOS.values()}),


# ----------------------------------------------------------------------------- input functions
def video_file(wildcards):
    """The source video of one video_id."""
    return VIDEOS[wildcards.video]["path"]


def given_mask(wildcards):
    """The field-of-view mask given for a video (its sheet's mask_path, else its scope's mask
    in the config), or none: the frames stage then detects the field."""
    row = VIDEOS[wildcards.video]
    mask = row.get("mask_path") or SCOPE_MASKS.get(row["scope_id"])
    if mask and not Path(mask).is_file():
        raise WorkflowError(f"calibration.scopes.{row['scope_id']}.mask: field-of-view mask not "
                            f"found: {mask}")
    return [mask] if mask else []


def frames_table(video):
    """Frame table of one video_id (output of the frames stage)."""
    return f"{RESULTS}/frames/{video}/frames.parquet"


def calibration_images(wildcards):
    """Folder of ChArUco images of one scope_id (from config calibration.scopes)."""
    if wildcards.scope not in CALIBRATION_DIRS:
        raise WorkflowError(f"scope {wildcards.scope!r} has no folder under calibration.scopes "
                            f"in the config")
    return CALIBRATION_DIRS[wildcards.scope]


def intrinsics(scope):
    """Calibrated intrinsics of one scope_id (output of the calibration stage)."""
    return f"{RESULTS}/calibration/{scope}/intrinsics.json"


def references_of(phantom):
    """video_ids of one phantom's reference videos, in sheet order."""
    return [v for v, row in VIDEOS.items()
            if row["phantom_id"] == phantom and row["role"] == "reference"]


def reference_videos(wildcards):
    return references_of(wildcards.phantom)


def reference_frame_tables(wildcards):
    return [frames_table(v) for v in reference_videos(wildcards)]


def reference_masks(wildcards):
    return [f"{RESULTS}/frames/{v}/mask.png" for v in reference_videos(wildcards)]


def reference_image_dirs(wildcards):
    return [f"{RESULTS}/frames/{v}/images" for v in reference_videos(wildcards)]


def reference_intrinsics(wildcards):
    """Intrinsics of the scope that recorded the phantom's reference videos (one scope)."""
    scopes = sorted({VIDEOS[v]["scope_id"] for v in reference_videos(wildcards)})
    if len(scopes) != 1:
        raise WorkflowError(f"the reference videos of {wildcards.phantom} were recorded with "
                            f"{len(scopes)} scopes ({', '.join(scopes)}); the reference model "
                            f"needs one")
    return intrinsics(scopes[0])


def manual_registration(wildcards):
    """The config's manual initial transform of one phantom (register.manual), or None."""
    return config["register"]["manual"].get(wildcards.phantom)


def em_track_of(video):
    """The video's EM track, or None when the sheet names none or the file does not exist (EM
    is evaluation data only: a missing file skips that evaluation with a warning instead of
    stopping the cohort's DAG)."""
    path = VIDEOS[video].get("em_path")
    if not path:
        return None
    if not Path(path).is_file():
        if path not in _WARNED_EM:
            _WARNED_EM.add(path)
            logger.warning(f"{SAMPLES_TSV}: the EM track of {video}, {path}, does not exist; its "
                           f"EM pose error is not computed")
        return None
    return path


_WARNED_EM = set()


def reference_em_track_map(wildcards):
    """video_id -> EM track of the phantom's EM-tracked reference videos."""
    return {v: em_track_of(v) for v in reference_videos(wildcards) if em_track_of(v)}


def reference_em_tracks(wildcards):
    return sorted(reference_em_track_map(wildcards).values())


def reference_gt_pose_map(wildcards):
    """video_id -> synthetic ground-truth poses of the reference videos (when the config names
    a ground_truth folder that has them)."""
    if not GROUND_TRUTH_DIR:
        return {}
    out = {v: str(Path(GROUND_TRUTH_DIR) / "poses" / f"{v}.parquet") for v in reference_videos(wildcards)}
    return {v: p for v, p in out.items() if Path(p).is_file()}


def reference_gt_poses(wildcards):
    return sorted(reference_gt_pose_map(wildcards).values())


def accuracy_json(phantom):
    return f"{RESULTS}/reference/{phantom}/accuracy.json"


def ct_volume(wildcards):
    """CT label volume of one phantom_id (absolute, from the phantom sheet)."""
    return PHANTOMS[wildcards.phantom]["ct_path"]


def calyx_table(wildcards):
    """Calyx table (label -> name TSV) of one phantom_id (absolute, from the phantom sheet);
    none when the sheet leaves it empty (the names then come from a .seg.nrrd's segments) or
    says 'auto' (the calyces are labelled automatically: calyx_labels_mode)."""
    value = PHANTOMS[wildcards.phantom].get("calyx_table") or ""
    return [] if value.strip().lower() in ("", "auto") else value


def calyx_labels_mode(wildcards):
    """'auto' when the phantom sheet asks for automatic calyx labels, else ''."""
    value = PHANTOMS[wildcards.phantom].get("calyx_table") or ""
    return "auto" if value.strip().lower() == "auto" else ""


def ct_space(wildcards):
    """Frame of a surface-mesh ct_path (phantom sheet column 'space'; '' = the default)."""
    return PHANTOMS[wildcards.phantom].get("space") or ""


def ct_mesh(phantom):
    """Labelled CT mesh of one phantom_id (output of the mesh stage)."""
    return f"{RESULTS}/reference/{phantom}/ct_mesh.ply"


def query_videos():
    """video_ids of the query videos (trainee and expert explorations), in sheet order, whose
    phantom has reference videos to localize them against (the others get one warning)."""
    out = []
    for v, row in VIDEOS.items():
        if row["role"] != "query":
            continue
        if references_of(row["phantom_id"]):
            out.append(v)
        elif v not in _WARNED_NO_REFERENCE:
            _WARNED_NO_REFERENCE.add(v)
            logger.warning(f"{SAMPLES_TSV}: phantom {row['phantom_id']} has no reference video, "
                           f"so {v} cannot be localized and is left out")
    return out


_WARNED_NO_REFERENCE = set()


def phantom_of(wildcards):
    return VIDEOS[wildcards.video]["phantom_id"]


def reference_file(name):
    """Input function: one file of the query video's phantom's reference (``reference/{phantom}``)."""
    return lambda wildcards: f"{RESULTS}/reference/{phantom_of(wildcards)}/{name}"


def video_intrinsics(wildcards):
    """Intrinsics of the scope that recorded one video."""
    return intrinsics(VIDEOS[wildcards.video]["scope_id"])


def video_em_track(wildcards):
    """The video's EM track, or none."""
    return em_track_of(wildcards.video) or []


def video_gt_poses(wildcards):
    """Synthetic ground-truth poses of one video, or none."""
    return gt_poses_of(wildcards.video) or []


def annotations_file(wildcards=None):
    """The annotation sheet, or none when the config names none or it does not exist (the
    evaluation against annotations is then skipped, with one warning; nothing fails)."""
    annotated_videos()                       # warns once when the configured file is missing
    return ANNOTATIONS_TSV if ANNOTATIONS_TSV and Path(ANNOTATIONS_TSV).is_file() else []


def query_targets(wildcards):
    """Stage 2 of every query video: poses, visibility, visitation, QA pictures, evaluation."""
    return [f"{RESULTS}/{what}/{v}{ext}" for v in query_videos()
            for what, ext in (("visitation", ".parquet"), ("evaluation", ".json"), ("qa", ""))]


def all_targets(wildcards):
    """Everything the workflow builds by default: every stage of every video and phantom."""
    scopes = {v["scope_id"] for v in VIDEOS.values()}
    return ([frames_table(video) for video in VIDEOS] + [ct_mesh(p) for p in PHANTOMS]
            + [intrinsics(s) for s in sorted(scopes)] + reference_targets(wildcards)
            + query_targets(wildcards) + (cohort_targets(wildcards) if query_videos() else []))


def reference_targets(wildcards):
    """Stage 1 of every phantom that has reference videos (target rule ``reference``)."""
    return [accuracy_json(p) for p in PHANTOMS if references_of(p)]


# ------------------------------------------------------------------------------- cohort level
def annotated_videos():
    """Query videos that have rows in the annotation sheet (read once, when the DAG is built)."""
    global _ANNOTATED
    if _ANNOTATED is None:
        _ANNOTATED = set()
        if ANNOTATIONS_TSV:
            if not Path(ANNOTATIONS_TSV).is_file():
                logger.warning(f"the annotation sheet {ANNOTATIONS_TSV} does not exist; nothing "
                               f"is evaluated against annotations")
            else:
                from calyxcheck.io import read_sheet

                try:
                    _ANNOTATED = {r.get("video_id") for r in read_sheet(ANNOTATIONS_TSV)}
                except SheetError as e:
                    raise WorkflowError(str(e)) from None
    return [v for v in query_videos() if v in _ANNOTATED]


_ANNOTATED = None
AUTO_THRESHOLD = config["visitation"]["vs_thd"] == "auto"
THRESHOLDS_JSON = f"{RESULTS}/thresholds.json"


def visitation_threshold(wildcards):
    """With visitation.vs_thd auto, the visitation rule waits for the calibrated threshold."""
    return {"thresholds": THRESHOLDS_JSON} if AUTO_THRESHOLD else {}


def phantom_file(video, name):
    return f"{RESULTS}/reference/{VIDEOS[video]['phantom_id']}/{name}"


def threshold_inputs(wildcards):
    videos = annotated_videos()
    if not videos:
        raise WorkflowError("visitation.vs_thd is auto, but no query video has annotations "
                            f"({ANNOTATIONS_TSV or 'config annotations is not set'}); set a "
                            "number instead")
    return {**{f"visibility_{v}": f"{RESULTS}/visibility/{v}.parquet" for v in videos},
            **{f"poses_{v}": f"{RESULTS}/poses/{v}.parquet" for v in videos},
            **{f"calyces_{v}": phantom_file(v, "calyces.parquet") for v in videos}}


def query_phantoms():
    return sorted({VIDEOS[v]["phantom_id"] for v in query_videos()})


def has_ground_truth():
    """Whether an evaluation summary can say anything: annotations, EM tracks or synthetic
    ground-truth poses of the query videos."""
    return bool(annotated_videos() or any(em_track_of(v) or gt_poses_of(v) for v in query_videos()))


def gt_poses_of(video):
    """Synthetic ground-truth poses of one video (config ground_truth/poses/), or None."""
    if not GROUND_TRUTH_DIR:
        return None
    p = Path(GROUND_TRUTH_DIR) / "poses" / f"{video}.parquet"
    return str(p) if p.is_file() else None


def cohort_targets(wildcards):
    """The cohort database, per-video pictures, the cohort page and, with truth, the summary."""
    out = [f"{RESULTS}/cohort.duckdb", f"{RESULTS}/reports/cohort.html"]
    out += [f"{RESULTS}/reports/{v}.png" for v in query_videos()]
    if has_ground_truth():
        out.append(f"{RESULTS}/evaluation/summary.json")
    return out
