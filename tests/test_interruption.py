"""Interruption safety: a Snakemake run stopped mid-job leaves nothing that passes for a result.

The cohort is tests/test_workflow.py's hand-built one (``make_cohort``; Snakemake with the same
command line as its ``snakemake()`` helper, ``--until frames mesh calibrate``), except that the
query video ``q1`` is long (900 frames, 336 x 312 px, kept with stride 1), so that its frames
job runs for a couple of seconds and can be caught in the middle.

One working directory goes through four runs in a row (module fixture ``chain``), each stopped
the way it happens in practice:

A. Ctrl-C in a terminal -- SIGINT to Snakemake's whole process group -- while the q1 frames job
   is writing its images;
B. SIGTERM to the whole process group (``kill -TERM -PGID``, ``timeout``, a batch system's
   cancel) while that job has written its frame table to the atomic writer's temporary file
   and is about to rename it into place (a ``sitecustomize`` on the job's PYTHONPATH holds it
   there: the job's ``os.replace`` onto ``frames/q1/frames.parquet`` waits);
C. SIGTERM to the Snakemake process alone, while the q1 frames job runs: Snakemake 9 treats
   it as "graceful" -- it starts no new job, lets the running one finish, then exits non-zero;
D. a run to completion (``--rerun-incomplete``, as the default profile sets), whose results
   must equal those of a clean run of the same cohort in a fresh directory (``clean``).

After each stop: Snakemake and every job it started are gone; every ``*.parquet`` under
results/ opens with pyarrow; an output left under its final name by a killed job is one that
Snakemake lists as incomplete (and so reruns); no temporary file of
:func:`calyxcheck.io.atomic_path` (``.{name}.{pid}.{hex12}.tmp{suffix}``) is left behind
(the jobs turn SIGTERM into SystemExit, so the writers' cleanup runs).
"""

from __future__ import annotations

import base64
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from cohorts import (
    FPS,
    REPO,
    SNAKEMAKE,
    UNTIL,
    disc_coverage,
    make_cohort,
    output,
    plans_nothing,
    snakemake,
)

pytestmark = pytest.mark.slow    # runs Snakemake jobs, kills and reruns them

LONG_VIDEO = "q1"
LONG_FRAMES, SCALE = 900, 3
FRAMES = Path("results") / "frames" / LONG_VIDEO
LONG_OUTPUTS = (FRAMES / "images", FRAMES / "mask.png", FRAMES / "frames.parquet")
TMP_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.(?P<hex>[0-9a-f]{12})\.tmp(?P<suffix>.*)$")
WAIT_S = 300  # polls return as soon as the state is reached; the bound only matters on a loaded machine

# Loaded by every Python process of a run that has this folder on its PYTHONPATH. Run B: the
# job's os.replace of the tmp file onto the named destination announces itself and waits.
# Runs A and C: every frame image write takes a little longer, so that the job is reliably
# caught mid-way (unslowed, the 900 images take half a second, and a poller on a loaded
# machine saw them only once the job was done).
SITECUSTOMIZE = '''
import os
_slow = os.environ.get("CALYXCHECK_TEST_SLOW_IMWRITE_S")
if _slow:
    import time

    import cv2
    _imwrite = cv2.imwrite

    def imwrite(*args, **kwargs):
        time.sleep(float(_slow))
        return _imwrite(*args, **kwargs)

    cv2.imwrite = imwrite
_target = os.environ.get("CALYXCHECK_TEST_HOLD_REPLACE")
if _target:
    import time
    _replace = os.replace

    def replace(src, dst, *args, **kwargs):
        if os.fspath(dst).endswith(_target):
            with open(os.environ["CALYXCHECK_TEST_HOLD_MARKER"], "w") as fh:
                fh.write(os.fspath(src))
            time.sleep(300)
        return _replace(src, dst, *args, **kwargs)

    os.replace = replace
'''


def write_long_video(path: Path, n_frames: int = LONG_FRAMES, scale: int = SCALE, seed: int = 1) -> Path:
    """test_frames' textured disc on black, ``scale`` times larger, with a wrapping texture (so
    that memory does not grow with the length)."""
    w, h = 112 * scale, 104 * scale
    rng = np.random.default_rng(seed)
    tex = rng.integers(60, 256, size=(h // 4 + 8, w // 4 + 8)).astype(np.uint8)
    tex = cv2.resize(tex, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST).astype(np.float64)
    cov = disc_coverage(w, h, 55.3 * scale, 50.7 * scale, 44.2 * scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (w, h))
    assert writer.isOpened()
    for i in range(n_frames):
        img = np.roll(tex, (i, 2 * i), axis=(0, 1))[:h, :w]
        writer.write(cv2.cvtColor(np.clip(img * cov, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def command(root: Path, *args: str) -> list[str]:
    """The command line of test_workflow.snakemake() (profile none, cohort.yaml, --until)."""
    return [str(SNAKEMAKE), "-s", str(REPO / "Snakefile"), "-d", str(root),
            "--configfile", str(root / "cohort.yaml"), "--workflow-profile", "none", *args, *UNTIL]


def _until(condition, what: str, proc: subprocess.Popen | None = None, timeout: float = WAIT_S):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"Snakemake exited (rc {proc.returncode}) before {what}")
        time.sleep(0.02)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _default_sigint() -> None:
    """In the child before exec: Ctrl-C does what it does in a terminal. A test suite started in
    the background (`make test &`, a CI runner) inherits SIGINT *ignored*, and Snakemake and
    its jobs would then never see the Ctrl-C of run A."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupted_run(root: Path, log: Path, ready, ready_what: str, send, env=None) -> dict:
    """Start Snakemake, wait for ``ready()``, call ``send(pid)``, wait for the exit.

    Snakemake leads its own process group, so that ``send`` can signal it and its jobs
    together and so that no job can be missed by the clean-up.
    """
    with log.open("w") as fh:
        proc = subprocess.Popen(command(root, "--cores", "1", "--rerun-incomplete"), stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True,
                                preexec_fn=_default_sigint, env={**os.environ, **(env or {})})
    pgid = proc.pid
    try:
        _until(ready, ready_what, proc)
        t0 = time.monotonic()
        send(pgid)
        rc = proc.wait(timeout=WAIT_S)
        exit_s = time.monotonic() - t0
        # the jobs it started go with it (a job outliving Snakemake would still write results)
        deadline = time.monotonic() + 10
        while _group_alive(pgid) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = _group_alive(pgid)
    finally:
        if proc.poll() is None or _group_alive(pgid):
            try:
                os.killpg(pgid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=10)
    return {"rc": rc, "exit_s": exit_s, "processes_left": left, "log": log.read_text(),
            **state(root), "dry_run": output(snakemake(root, "-n")),
            "dry_run_incomplete": output(snakemake(root, "-n", "--rerun-incomplete"))}


def _images(root: Path) -> int:
    d = root / FRAMES / "images"
    try:
        return sum(1 for p in d.iterdir() if p.suffix == ".jpg")
    except FileNotFoundError:
        return 0


def _long_job_mid_way(root: Path):
    return lambda: _images(root) >= 20 and not (root / FRAMES / "frames.parquet").exists()


def _readable(path: Path) -> bool:
    try:
        pq.read_table(path)
    except Exception:  # noqa: BLE001 -- any failure to read is what this looks for
        return False
    return True


def state(root: Path) -> dict:
    """What a run left: result files, atomic-writer temporaries, unreadable parquets, the
    outputs Snakemake has marked incomplete, and the long job's outputs present."""
    results = root / "results"
    files = sorted(p.relative_to(root) for p in results.rglob("*") if p.is_file()) if results.exists() else []
    marks = root / ".snakemake" / "incomplete"
    incomplete = {Path(base64.urlsafe_b64decode(p.name).decode()) for p in marks.iterdir()} \
        if marks.is_dir() else set()
    return {
        "files": files,
        "tmp": [f for f in files if TMP_NAME.match(f.name)],
        "bad_parquet": [f for f in files if f.suffix == ".parquet" and not TMP_NAME.match(f.name)
                        and not _readable(root / f)],
        "incomplete": incomplete,
        "present": {o for o in LONG_OUTPUTS if (root / o).exists()},
    }


def planned_outputs(dry_run: str) -> set[Path]:
    """Outputs of the jobs a dry run plans (its ``output:`` lines)."""
    out = set()
    for line in dry_run.splitlines():
        m = re.match(r"^\s+output: (.*)$", line)
        if m:
            out |= {Path(p.strip()) for p in m.group(1).split(",")}
    return out


# ==================================================================================== fixtures
@pytest.fixture(scope="module")
def template(tmp_path_factory):
    root = tmp_path_factory.mktemp("template")
    write_long_video(root / "data" / "videos" / f"{LONG_VIDEO}.mp4")
    make_cohort(root, extra_config={"frames": {"stride": 1}})
    return root


def _copy(template: Path, tmp_path_factory, name: str) -> Path:
    root = tmp_path_factory.mktemp(name) / "cohort"
    shutil.copytree(template, root)
    return root


@pytest.fixture(scope="module")
def clean(template, tmp_path_factory):
    root = _copy(template, tmp_path_factory, "clean")
    proc = snakemake(root, "--cores", "1")
    assert proc.returncode == 0, output(proc)
    return root


@pytest.fixture(scope="module")
def chain(template, tmp_path_factory):
    root = _copy(template, tmp_path_factory, "interrupted")
    logs = root.parent
    hook = logs / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(SITECUSTOMIZE)
    marker = logs / "held.txt"
    runs = {}
    # A: Ctrl-C while the long job writes images
    slow = {"PYTHONPATH": os.pathsep.join(filter(None, [str(hook), os.environ.get("PYTHONPATH")])),
            "CALYXCHECK_TEST_SLOW_IMWRITE_S": "0.01"}
    runs["A"] = interrupted_run(root, logs / "A.log", _long_job_mid_way(root), "the q1 frames job",
                                lambda pgid: os.killpg(pgid, signal.SIGINT), env=slow)
    # B: SIGTERM to the group while the frame table waits, written, under its temporary name
    runs["B"] = interrupted_run(
        root, logs / "B.log", marker.exists, "the q1 frame table's rename",
        lambda pgid: os.killpg(pgid, signal.SIGTERM),
        env={"PYTHONPATH": os.pathsep.join(filter(None, [str(hook), os.environ.get("PYTHONPATH")])),
             "CALYXCHECK_TEST_HOLD_REPLACE": str(FRAMES / "frames.parquet"),
             "CALYXCHECK_TEST_HOLD_MARKER": str(marker)})
    runs["B"]["held_tmp"] = Path(marker.read_text())
    # C: SIGTERM to Snakemake alone while the long job runs
    runs["C"] = interrupted_run(root, logs / "C.log", _long_job_mid_way(root), "the q1 frames job",
                                lambda pgid: os.kill(pgid, signal.SIGTERM), env=slow)
    # D: to the end
    proc = snakemake(root, "--cores", "1", "--rerun-incomplete")
    runs["D"] = {"rc": proc.returncode, "log": output(proc), **state(root),
                 "dry_run": output(snakemake(root, "-n"))}
    runs["root"] = root
    return runs


# ======================================================================= after every stop
@pytest.mark.parametrize("run", ["A", "B", "C"])
def test_snakemake_and_its_jobs_are_gone(chain, run):
    r = chain[run]
    assert r["rc"] != 0, r["log"]              # an interrupted run never reports success
    assert not r["processes_left"], f"run {run}: processes of the run outlived Snakemake"


@pytest.mark.parametrize("run", ["A", "B", "C", "D"])
def test_every_parquet_opens(chain, run):
    assert chain[run]["bad_parquet"] == [], chain[run]["bad_parquet"]


@pytest.mark.parametrize("run", ["A", "C"])
def test_no_atomic_writer_temporaries_left(chain, run):
    # C runs after B, whose leftover (see below) is still there; only new ones count
    new = set(chain[run]["tmp"]) - set(chain["B"]["tmp"] if run == "C" else [])
    assert not new, new


# ================================================================================ A: Ctrl-C
def test_ctrl_c_kills_the_job_and_flags_what_it_left(chain):
    r = chain["A"]
    assert "Terminating processes on user request" in r["log"], r["log"]
    assert re.search(r"died with <Signals\.SIGINT", r["log"]), r["log"]
    # the frame table is written last and atomically: it never appears
    assert FRAMES / "frames.parquet" not in r["present"]
    # Snakemake keeps a killed job's partial outputs on Ctrl-C but marks them incomplete
    assert r["present"], "nothing of the interrupted job was left: the test caught it too late?"
    assert r["present"] <= r["incomplete"], (r["present"], r["incomplete"])
    # ... so that a rerun refuses to trust them ...
    assert "IncompleteFilesException" in r["dry_run"], r["dry_run"]
    for o in r["present"]:
        assert str(o) in r["dry_run"]
    # ... and --rerun-incomplete redoes the job
    assert set(LONG_OUTPUTS) <= planned_outputs(r["dry_run_incomplete"]), r["dry_run_incomplete"]


# ======================================================================= B: SIGTERM to the group
def test_group_sigterm_removes_the_killed_jobs_outputs(chain):
    r = chain["B"]
    # the job turns SIGTERM into SystemExit (calyxcheck.io.run_logged) so its writers clean up
    assert re.search(r"died with <Signals\.SIGTERM|returned non-zero exit status 143", r["log"]), r["log"]
    assert "Removing output files of failed job frames" in r["log"], r["log"]
    assert r["present"] == set(), r["present"]          # no final name of the killed job
    assert r["incomplete"] == set(), r["incomplete"]
    # so a plain rerun plans the job again (nothing to --rerun-incomplete)
    assert "IncompleteFilesException" not in r["dry_run"], r["dry_run"]
    assert set(LONG_OUTPUTS) <= planned_outputs(r["dry_run"]), r["dry_run"]


def test_group_sigterm_leaves_no_atomic_writer_temporaries(chain):
    r = chain["B"]
    assert not r["tmp"], r["tmp"]


def test_the_held_file_was_the_atomic_writers_temporary(chain):
    """Run B caught the job where intended: between writing the table and renaming it."""
    held = chain["B"]["held_tmp"]
    m = TMP_NAME.match(held.name)
    assert m and m["name"] == "frames.parquet" and m["suffix"] == ".parquet", held


# ====================================================================== C: SIGTERM, Snakemake only
def test_sigterm_to_snakemake_lets_the_running_job_finish_and_starts_no_other(chain):
    r = chain["C"]
    log = r["log"]
    assert "Will exit after finishing currently running jobs" in log, log
    assert "died with" not in log, log                 # the job was not killed
    # no job was started after the signal
    after = log[log.index("Will exit after finishing currently running jobs"):]
    assert not re.search(r"^(local)?rule \w+:$", after, re.MULTILINE), after
    # the running job finished, completely and not flagged incomplete
    assert r["present"] == set(LONG_OUTPUTS) and not r["incomplete"], (r["present"], r["incomplete"])
    planned = planned_outputs(r["dry_run"])
    assert not planned & set(LONG_OUTPUTS), planned
    # what is still planned was never started: none of its outputs exists
    existed = set(r["files"])
    for p in planned:
        assert not any(f == p or f.is_relative_to(p) for f in existed), p


# ========================================================================= D: the rerun
def test_rerun_completes_and_plans_nothing_more(chain):
    r = chain["D"]
    assert r["rc"] == 0, r["log"]
    assert plans_nothing(r["dry_run"]), r["dry_run"]
    assert not r["incomplete"]


def _results(root: Path) -> dict[Path, Path]:
    """Result files, without logs, benchmarks and atomic-writer leftovers."""
    out = {}
    for p in (root / "results").rglob("*"):
        rel = p.relative_to(root / "results")
        if p.is_file() and rel.parts[0] not in ("logs", "benchmarks") and not TMP_NAME.match(p.name):
            out[rel] = p
    return out


def test_rerun_results_equal_a_clean_run(chain, clean):
    ours, theirs = _results(chain["root"]), _results(clean)
    assert sorted(ours) == sorted(theirs)
    # the frame tables: same rows and the same metadata (fps, stride, mask circle, paths)
    for video_dir in sorted({p.parent for p in theirs if p.name == "frames.parquet"}):
        a = pq.read_table(ours[video_dir / "frames.parquet"])
        b = pq.read_table(theirs[video_dir / "frames.parquet"])
        assert a.equals(b, check_metadata=True), video_dir
        images = sorted(p.name for p in theirs if p.parent == video_dir / "images" and p.suffix == ".jpg")
        assert images == b.column("file").to_pylist()
    # and every other file byte for byte (the writers are deterministic: nothing legitimately
    # differs outside logs/ and benchmarks/)
    differ = [rel for rel in theirs if ours[rel].read_bytes() != theirs[rel].read_bytes()]
    assert not differ, differ
    assert len([p for p in theirs if p.suffix == ".jpg"]) >= LONG_FRAMES
