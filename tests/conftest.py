"""Shared fixtures; how many pytest-xdist workers the suite runs on (``-n auto`` in pyproject's
addopts: ``pytest_xdist_auto_num_workers``), and in which groups and order its files run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tools.logsetup import unconfigure

REPO = Path(__file__).resolve().parents[1]
# the whole suite on this 2-core machine: two workers (--dist loadgroup, the groups below)
SUITE_WORKERS = 2
# the files that fly in real time (a SITL, a daemon, MAVLink/Zenoh peers, deadlines of 1 s,
# setpoint gaps): one xdist group, so that they fly one at a time on one worker, as in a serial
# run, while the other worker runs the rest.  Two flights at once missed their deadlines on this
# loaded machine (11-12 tests failed in such suite runs, 3 in a serial run under that load).
FLIGHT_FILES = (  # longest first
    "test_daemon_supervision.py",
    "test_crash_restart.py",
    "test_daemon_failsafe.py",
    "test_daemon_hostile.py",
    "test_signing_e2e.py",
    "test_daemon_tracking.py",
    "test_soak.py",
    "test_intake_hostile.py",
    "test_e2e_demo.py",
    "test_physics_checks.py",
    "test_mavlink_client.py",
    "test_mavlink_exposure.py",
    "test_sitl_mavsdk.py",
    "test_files_hostile.py",
    "test_sitl_cli.py",
    "test_ardupilot.py",
)
# every other file is a group of its own (a module's shared fixtures stay on one worker); the
# long ones first, so that none is left to run alone at the end
# (test_core_soak.py counts the stencil sets its run builds: first on its worker, as alone)
LONG_FILES_FIRST = (
    "test_core_soak.py",
    "test_crossing.py",
    "test_warmup_empty_cache.py",
    "test_edges.py",
    "test_daemon_core.py",
    "test_calibration_hji.py",
    "test_calibration_controller.py",
    "test_eval.py",
    "test_daemon.py",
    "test_oracle.py",
    "test_study_backend.py",
    "test_study_resume.py",
)
# under xdist the worker running anything but the flights does so at this niceness, so that the
# real-time flights on the other worker (and the SITL, daemon and peers they start, which inherit
# their worker's) get the CPU they need when both want it: at equal priority, the e2e demo's
# lockstep comparison and a hostile-peer Zenoh test failed in two of five two-worker runs
BACKGROUND_NICE = 10
# the recorded walks live beside the checkout (../shared/data); WARY_SHARED_DATA overrides
SHARED_DATA = Path(os.environ.get("WARY_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"recorded walks not found at {SHARED_DATA} (../shared/data beside the repo)")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _no_wary_log_handler_left_behind():
    """``tools.cli.main`` installs a stderr log handler on the root logger (as the command
    does); remove it after each test so that one test's ``wary`` run does not print into the
    next one's captured stderr."""
    yield
    unconfigure()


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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under xdist (``-n``): the flights first (one group), then the long files, then the rest
    as collected; each file's tests keep their order (some share one flight, in file order).
    A serial run (the default) keeps pytest's own order: test_core_soak counts the stencil sets
    its run builds, which holds only before the flight files have built theirs in-process."""
    if getattr(config.option, "numprocesses", None):
        rank = {name: i for i, name in enumerate(FLIGHT_FILES + LONG_FILES_FIRST)}
        items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
    for item in items:
        flight = item.path.name in FLIGHT_FILES
        item.add_marker(pytest.mark.xdist_group("flights" if flight else item.path.stem))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Under xdist, a test that does not fly in real time runs at ``BACKGROUND_NICE``.  Only ever
    raised (lowering needs privilege): the worker given the flights starts with them, at the
    niceness it was started with."""
    if "PYTEST_XDIST_WORKER" not in os.environ or item.path.name in FLIGHT_FILES:
        return
    if os.getpriority(os.PRIO_PROCESS, 0) < BACKGROUND_NICE:
        os.setpriority(os.PRIO_PROCESS, 0, BACKGROUND_NICE)
