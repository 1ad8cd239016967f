"""The Snakemake profiles: ``profiles/slurm`` (cluster, snakemake-executor-plugin-slurm) and
``profiles/default`` (workstation, picked up automatically), and the per-rule resources the
cluster profile relies on.

Every Snakemake call is a dry run of the hand-built cohort of ``test_workflow.py`` except one,
which submits a single job to a fake ``sbatch`` (a shell script on ``PATH`` that records its
arguments), so no SLURM installation is needed. Snakemake runs with ``-d`` in ``tmp_path``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from cohorts import make_cohort

pytestmark = pytest.mark.slow    # Snakemake dry runs of the workflow profiles

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).parent / "snakemake"
SLURM = REPO / "profiles" / "slurm"
DEFAULT = REPO / "profiles" / "default"
RULE_SOURCES = [REPO / "Snakefile", *sorted((REPO / "workflow" / "rules").glob("*.smk"))]
# Snakemake logs this when the executor it validates against is the local one (even in a dry
# run); with a remote executor such as slurm it does not.
LOCAL_EXECUTOR_LINE = "Assuming unrestricted shared filesystem usage."
# The documented cluster command: without `--workflow-profile none` the workstation profile
# (profiles/default, `cores: all`) is merged in and caps every job's threads, hence its
# --cpus-per-task, at the CPU count of the submitting login node.
SLURM_ARGS = ("--profile", str(SLURM), "--workflow-profile", "none")


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    root = tmp_path_factory.mktemp("profiles")
    make_cohort(root)
    return root


def snakemake(root: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [str(SNAKEMAKE), "-s", str(REPO / "Snakefile"), "-d", str(root),
           "--configfile", str(root / "cohort.yaml"), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=root,
                          check=False)


def output(proc: subprocess.CompletedProcess) -> str:
    return proc.stdout + proc.stderr


def job_counts(text: str) -> dict[str, int]:
    """The dry run's job table (`job  count` rows)."""
    table = text.split("Job stats:", 1)[1].split("total", 1)[0]
    return {m[1]: int(m[2]) for m in re.finditer(r"^(\w+)\s+(\d+)$", table, re.MULTILINE)}


def slurm_profile() -> dict:
    return yaml.safe_load((SLURM / "config.yaml").read_text())


def slurm_default_resources() -> dict:
    return slurm_profile()["default-resources"]


# =============================================================================== SLURM profile
def test_slurm_profile_dry_run(cohort):
    proc = snakemake(cohort, *SLURM_ARGS, "-n")
    text = output(proc)
    assert proc.returncode == 0, text
    assert f"Using profile {SLURM} for setting" in text, text
    counts = job_counts(text)
    assert counts.get("frames") == 2 and counts.get("calibrate") == 1, text
    assert LOCAL_EXECUTOR_LINE not in text, text
    # Every job carries the profile's partition and account (rules name neither).
    defaults = slurm_default_resources()
    resources = re.findall(r"^\s+resources: (.*)$", text, re.MULTILINE)
    assert len(resources) == sum(counts.values()), text
    for line in resources:
        assert f"slurm_partition={defaults['slurm_partition']}" in line, line
        assert f"slurm_account={defaults['slurm_account']}" in line, line
        assert re.search(r"\bmem_mb=\d+", line) and re.search(r"\bruntime=\d+", line), line


def test_slurm_executor_settings_are_validated_in_the_dry_run(cohort):
    """A dry run validates against the executor that would run the jobs: the slurm plugin's
    own settings check rejects a bad plugin option, which the local executor never reads."""
    bad = ("--slurm-status-attempts", "0")
    proc = snakemake(cohort, *SLURM_ARGS, "-n", *bad)
    assert proc.returncode != 0
    assert "status_attempts must be a positive integer" in output(proc), output(proc)
    proc = snakemake(cohort, "-n", *bad)
    assert proc.returncode == 0, output(proc)


FAKE_SBATCH = """#!/bin/sh
# fake sbatch: one argument per line into $FAKE_SLURM_DIR, then a job id as --parsable prints
printf '%s\\n' "$@" > "$FAKE_SLURM_DIR/.sbatch.$$" && mv "$FAKE_SLURM_DIR/.sbatch.$$" "$FAKE_SLURM_DIR/sbatch.$$"
echo 4242
"""


def rule_resource(rule: str, name: str) -> int | None:
    """A rule's resource as an integer literal in its source, None when it is an expression."""
    m = re.search(rf"^\s*{name}\s*=\s*(\d+)\s*,?\s*(?:#.*)?$",
                  rule_sources()[rule].get("resources", ""), re.MULTILINE)
    return int(m[1]) if m else None


def test_slurm_submission_with_fake_sbatch(tmp_path):
    """A real (not dry) run submits through sbatch with the profile's partition and account,
    the rule's mem_mb and runtime, and threads as --cpus-per-task (not capped locally)."""
    work = tmp_path / "work"
    make_cohort(work)
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "sbatch").write_text(FAKE_SBATCH)
    defaults = slurm_default_resources()
    # The plugin checks the account with sacctmgr before submitting.
    (fake / "sacctmgr").write_text(f"#!/bin/sh\necho '{defaults['slurm_account']}'\n")
    (fake / "scancel").write_text("#!/bin/sh\n")
    for f in fake.iterdir():
        f.chmod(0o755)
    env = {**os.environ, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}",
           "FAKE_SLURM_DIR": str(tmp_path)}
    target = "results/calibration/scope-A/intrinsics.json"
    cmd = [str(SNAKEMAKE), "-s", str(REPO / "Snakefile"), "-d", str(work),
           "--configfile", str(work / "cohort.yaml"), *SLURM_ARGS,
           "--set-threads", "calibrate=64", "--", target]
    log = tmp_path / "snakemake.log"
    with log.open("w") as sink:
        proc = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT, cwd=work, env=env)
        try:
            deadline = time.monotonic() + 60
            while ("has been submitted" not in log.read_text() and proc.poll() is None
                   and time.monotonic() < deadline):
                time.sleep(0.2)
        finally:
            proc.kill()  # the job never runs; Snakemake would wait for its status for good
            proc.wait()
    text = log.read_text()
    calls = list(tmp_path.glob("sbatch.*"))
    assert len(calls) == 1, text
    args = calls[0].read_text().splitlines()

    def value(flag):
        return args[args.index(flag) + 1]

    assert value("-p") == defaults["slurm_partition"] and value("-A") == defaults["slurm_account"]
    if rule_resource("calibrate", "mem_mb") is not None:
        assert value("--mem") == str(rule_resource("calibrate", "mem_mb"))
    if rule_resource("calibrate", "runtime") is not None:
        assert value("-t") == str(rule_resource("calibrate", "runtime"))
    assert "--cpus-per-task=64" in args, args
    profile = slurm_profile()
    if profile.get("slurm-jobname-prefix"):
        assert value("--job-name").startswith(profile["slurm-jobname-prefix"] + "_")
    assert value("--output") == str(work.resolve() / ".snakemake" / "slurm_logs" / "rule_calibrate"
                                    / "scope-A" / "%j.log")
    wrap = next(a for a in args if a.startswith("--wrap="))
    assert "--executor slurm-jobstep" in wrap and "--target-jobs 'calibrate:scope=scope-A'" in wrap
    assert "has been submitted with SLURM jobid 4242" in text, text


# ============================================================================= default profile
def test_default_profile_dry_run(cohort):
    """Without --profile, profiles/default (next to the Snakefile) is used, with the local
    executor."""
    proc = snakemake(cohort, "-n")
    text = output(proc)
    assert proc.returncode == 0, text
    assert f"Using workflow specific profile {DEFAULT} for setting" in text, text
    assert LOCAL_EXECUTOR_LINE in text, text
    counts = job_counts(text)
    assert counts.get("frames") == 2 and counts.get("calibrate") == 1, text
    assert "slurm_partition" not in text and "slurm_account" not in text


# ============================================================================= rule resources
def _directives(body: str) -> dict[str, str]:
    """`directive: text` of one rule body (the text may span the deeper-indented lines)."""
    lines = [line for line in body.splitlines() if line.strip() and not line.strip().startswith("#")]
    if not lines:
        return {}
    indent = min(len(line) - len(line.lstrip()) for line in lines)
    out, key = {}, None
    for line in lines:
        m = re.match(rf"^ {{{indent}}}(\w+):(.*)$", line)
        if m and len(line) - len(line.lstrip()) == indent:
            key = m[1]
            out[key] = m[2].strip()
        elif key is not None:
            out[key] += "\n" + line.strip()
    return out


BLOCK = re.compile(r"^(rule|checkpoint|localrules)\b\s*(\w*)\s*:[^\n]*\n((?:[ \t]+[^\n]*\n|[ \t]*\n)*)",
                   re.MULTILINE)


def parse_rules(text: str) -> tuple[dict[str, dict[str, str]], set[str]]:
    """The directives of every `rule`/`checkpoint` in a Snakemake source, and its localrules."""
    rules, local = {}, set()
    for kind, name, body in BLOCK.findall(text + "\n"):
        if kind == "localrules":
            local |= set(re.findall(r"\w+", re.sub(r"#.*", "", body)))
        else:
            assert name not in rules, f"rule {name} defined twice"
            rules[name] = _directives(body)
    return rules, local


def rule_sources() -> dict[str, dict[str, str] | None]:
    """rule name -> its directives, over the Snakefile and workflow/rules/*.smk; the rules named
    under `localrules:` map to None."""
    rules, local = {}, set()
    for path in RULE_SOURCES:
        r, loc = parse_rules(path.read_text())
        assert not set(r) & set(rules), f"{path}: rules defined twice: {set(r) & set(rules)}"
        rules.update(r)
        local |= loc
    return {name: (None if name in local else d) for name, d in rules.items()}


def test_every_rule_declares_threads_mem_mb_and_runtime(cohort):
    proc = snakemake(cohort, "--list-rules", "--workflow-profile", "none")
    assert proc.returncode == 0, output(proc)
    listed = set(proc.stdout.split())
    sources = rule_sources()
    assert listed <= set(sources), f"rules not found in {[p.name for p in RULE_SOURCES]}: " \
                                   f"{sorted(listed - set(sources))}"
    missing = []
    for name in sorted(listed):
        directives = sources[name]
        if directives is None:  # a localrule runs on the submitting host, never through SLURM
            continue
        resources = directives.get("resources", "")
        if "threads" not in directives:
            missing.append(f"{name}: threads")
        for key in ("mem_mb", "runtime"):
            if not re.search(rf"(?:^|[\s,]){key}\s*=", resources):
                missing.append(f"{name}: resources {key}")
    assert not missing, "rules without a SLURM-relevant declaration: " + ", ".join(missing)
    # Cluster specifics stay in the profile.
    for path in RULE_SOURCES:
        assert not re.search(r"slurm_(partition|account)", path.read_text()), path


def test_rule_parser_sees_a_missing_declaration():
    rules, local = parse_rules(
        "localrules:\n    b,\n\n\nrule a:\n    threads: 2\n    resources:\n        mem_mb=10,\n"
        "        # a comment\n        runtime=5,\n    script:\n        'x.py'\n\n\n"
        "rule b:\n    resources: mem_mb=10\n\n\nrule c:\n    params:\n        runtime=1,\n")
    assert local == {"b"}
    assert rules["a"]["threads"] == "2" and "runtime=5" in rules["a"]["resources"]
    assert "threads" not in rules["b"] and rules["b"]["resources"] == "mem_mb=10"
    assert "resources" not in rules["c"] and "runtime=1" in rules["c"]["params"]


def test_learned_features_route_reconstruct_and_localize_to_a_gpu(cohort):
    """`--config features=aliked` (issue 7): the jobs that run ALIKED / LightGlue ask SLURM for
    a GPU (resources gpu=1), the others do not; with SIFT no job does."""
    def gpu_rules(*extra: str) -> set[str]:
        proc = snakemake(cohort, *SLURM_ARGS, "-n", *extra)
        text = output(proc)
        assert proc.returncode == 0, text
        jobs = re.findall(r"^rule (\w+):\n(?:.*\n)*?\s+resources: (.*)$", text, re.MULTILINE)
        assert jobs, text
        return {rule for rule, res in jobs if re.search(r"\bgpu=1\b", res)}, {r for r, _ in jobs}

    learned, rules = gpu_rules("--config", "features=aliked", "matcher=lightglue")
    assert "reconstruct" in rules and "localize" in rules, rules
    assert learned == {"reconstruct", "localize"}, learned
    sift, _ = gpu_rules()
    assert sift == set()
