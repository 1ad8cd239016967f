# calyxcheck: which kidney calyces did a ureteroscopy trainee explore?
#   snakemake --cores N --configfile DIR/config.yaml
# See workflow/schemas/config.schema.yaml for every config key and workflow/rules/ for the stages.
from snakemake.utils import min_version

min_version("9.0")


configfile: "config.yaml"


include: "workflow/rules/common.smk"
include: "workflow/rules/frames.smk"
include: "workflow/rules/calibration.smk"
include: "workflow/rules/mesh.smk"
include: "workflow/rules/reference.smk"
include: "workflow/rules/query.smk"
include: "workflow/rules/cohort.smk"


localrules:
    all,
    reference,
    query,
    report,


rule all:
    input:
        all_targets,
    default_target: True


rule reference:
    input:
        reference_targets,


rule query:
    input:
        query_targets,


rule report:
    input:
        cohort_targets,
