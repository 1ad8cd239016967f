# Shared set-up of every stage: config and sample-sheet validation, paths, wildcard constraints
# and the named input functions. No rules here (they live in one file per stage).
import os
from pathlib import Path

from snakemake.exceptions import WorkflowError
from snakemake.utils import validate

from calyxcheck.io import SheetError
from calyxcheck.sheets import load_samples, wildcard_regex


validate(config, schema="../schemas/config.schema.yaml")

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
CALIBRATION_DIRS = {
    scope: abspath(folder) for scope, folder in config["calibration"]["scopes"].items()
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


def ct_volume(wildcards):
    """CT label volume of one phantom_id (absolute, from the phantom sheet)."""
    return PHANTOMS[wildcards.phantom]["ct_path"]


def calyx_table(wildcards):
    """Calyx table (label -> name TSV) of one phantom_id (absolute, from the phantom sheet);
    none when the sheet leaves it empty (the names then come from a .seg.nrrd's segments)."""
    return PHANTOMS[wildcards.phantom].get("calyx_table") or []


def ct_mesh(phantom):
    """Labelled CT mesh of one phantom_id (output of the mesh stage)."""
    return f"{RESULTS}/reference/{phantom}/ct_mesh.ply"


def all_targets(wildcards):
    """Everything the workflow builds by default; later stages add their outputs here."""
    scopes = {v["scope_id"] for v in VIDEOS.values()}
    return ([frames_table(video) for video in VIDEOS] + [ct_mesh(p) for p in PHANTOMS]
            + [intrinsics(s) for s in sorted(scopes)])
