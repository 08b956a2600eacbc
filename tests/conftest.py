"""Shared fixtures, and how many pytest-xdist workers the suite runs on (``-n auto`` in
pyproject's addopts: see ``pytest_xdist_auto_num_workers``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# the whole suite on this 2-core machine: three workers, each taking whole files (--dist
# loadfile keeps a module's shared rig on one worker).  Half of a worker's wall time is waiting
# on real-time flights, so a third worker fills the cores; a fourth only loads them.
SUITE_WORKERS = 3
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
