from __future__ import annotations

import os
from pathlib import Path

import pytest

from tools.logsetup import unconfigure

REPO = Path(__file__).resolve().parents[1]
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
