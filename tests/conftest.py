"""Test-session settings shared by every module.

``make test``, ``make test-extended`` (CI runs both) and ``make test-fast`` run the suite in
two pytest-xdist workers, one module per worker at a time (``--dist loadfile``, so a module's
fixtures are built once). ``make test`` leaves out the tests marked ``extended`` (the whole
workflow on a cohort of its own beyond the tiny pipeline's, and the learned features end to end
on the CPU, the GPU path's check), which ``make test-extended`` runs; ``make test-fast`` also
leaves out those marked ``slow``: those that run end to end (Snakemake jobs, a generated
cohort, a whole reference) or take over ~10 s. In ``make test`` the tiny
pipeline module takes about half of the suite's time on its own, so it is collected first and
starts at once on one worker while the other works through the rest; collected where it sorts,
it would start last and the suite would wait for it alone.
"""

from __future__ import annotations

import pytest
import scenes

# slowest first (seconds on two cores, alone): the tiny pipeline ~700, the interruption chain ~60
FIRST = ("test_pipeline_tiny.py", "test_interruption.py")


def pytest_collection_modifyitems(session, config, items):
    def rank(item) -> int:
        name = item.path.name
        return FIRST.index(name) if name in FIRST else len(FIRST)

    items.sort(key=rank)           # stable: the order within and among the others is kept


# ----------------------------------------------------------------------------- shared fixtures
# A module that defines a fixture of the same name (test_localization's own `world`) uses its own.
@pytest.fixture(scope="module")
def world():
    """(phantom, scene, reference trajectory) of one rendered synthetic phantom (tests/scenes.py)."""
    return scenes.build_world()


@pytest.fixture(scope="module")
def mask():
    """The 256 px test camera's field-stop mask, eroded as the features stage does (uint8)."""
    return scenes.eroded_field_mask()
