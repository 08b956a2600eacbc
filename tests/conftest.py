"""Shared fixtures, and how many pytest-xdist workers the suite runs on (``-n auto`` in
pyproject's addopts: see ``pytest_xdist_auto_num_workers``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# the whole suite on this 2-core machine: two workers, each taking whole files (--dist loadfile
# keeps a module's shared rig on one worker).  A third one gained little and made the real-time
# flights (supervision deadlines of 1 s, setpoint gaps) miss under load.
SUITE_WORKERS = 2
# the files that take longest (real-time flights; seconds measured under xdist, see README),
# longest first: the workers start them first, so that no long file is left to run alone at
# the end while the other workers have nothing to do ("longest processing time first")
# (test_core_soak.py counts the stencil sets its run builds: first on its worker, as alone)
LONG_FILES_FIRST = (
    "test_core_soak.py",
    "test_daemon_supervision.py",
    "test_daemon_failsafe.py",
    "test_crash_restart.py",
    "test_crossing.py",
    "test_daemon_hostile.py",
    "test_daemon_tracking.py",
    "test_signing_e2e.py",
    "test_soak.py",
    "test_intake_hostile.py",
    "test_e2e_demo.py",
    "test_mavlink_client.py",
    "test_daemon_core.py",
    "test_warmup_empty_cache.py",
    "test_edges.py",
    "test_physics_checks.py",
    "test_calibration_controller.py",
    "test_eval.py",
)
# the recorded walks live beside the checkout (../shared/data); WARY_SHARED_DATA overrides
SHARED_DATA = Path(os.environ.get("WARY_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"recorded walks not found at {SHARED_DATA} (../shared/data beside the repo)")
    return SHARED_DATA


def _test_files(config: pytest.Config) -> set[Path]:
    """The test files the command line selects (files named, or found under folders named)."""
    files: set[Path] = set()
    for arg in config.args or [str(REPO / "tests")]:
        path = Path(config.invocation_params.dir, arg.split("::", 1)[0])
        if path.is_dir():
            files.update(path.rglob("test_*.py"))
        elif path.is_file():
            files.add(path.resolve())
    return files


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: SUITE_WORKERS for the suite, fewer for fewer files, and no workers at all
    (in-process, as before) for a single file.  ``-n N`` on the command line overrides it."""
    n = min(SUITE_WORKERS, len(_test_files(config)))
    return n if n > 1 else 0


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The long files first (LONG_FILES_FIRST's order), then the rest as collected; the tests
    of a file keep their order (some share one flight, in file order)."""
    rank = {name: i for i, name in enumerate(LONG_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
