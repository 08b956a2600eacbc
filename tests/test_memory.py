"""Memory a long flight must not add (issue 15, item 5; docs/bench.md "Soak").

The bounded buffers the companion allocates up front (the planner's search buffers, the setpoint
streamer's gap ring) are resident once allocated: ``np.zeros`` maps pages that count only once
written, so before, a search reaching further than any before page-faulted mid-replan and the
core's memory stepped up in flight (a 10-minute soak's core stepped up 2.2 MB at minute 9.5), and
the gap ring grew the main process by 1.4 MB an hour.  Measured here as the resident set
(``VmRSS``) of this process across the allocation: it must rise by about the buffers' size at once.
"""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import REPO

# Each measurement runs in a fresh interpreter: in a long-lived process (a pytest-xdist worker)
# memory freed by earlier tests stays resident and the allocator reuses it (glibc also raises its
# mmap threshold after large frees), so a fresh allocation can be resident without being written
# and the resident set would not tell (measured: 0.0 MB in a suite run).
_MEASURE = """
import gc, json, os, sys
from tools.soak import rss_mb
def rss():
    gc.collect()
    return rss_mb(os.getpid())
{setup}
before = rss()
obj = {make}
grew = rss() - before
print(json.dumps({{"grew_mb": grew, "check": {check}}}))
"""


def _grown(setup: str, make: str, check: str) -> dict[str, object]:
    code = _MEASURE.format(setup=setup, make=make, check=check)
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def test_planner_search_buffers_are_resident_when_made() -> None:
    r = _grown(
        "import numpy as np\nfrom companion.planner import PlannerSettings, _Buffers",
        "_Buffers.make(PlannerSettings().max_expansions)",
        "[obj.nbytes / 2**20, bool(np.any(obj.n_g) or np.any(obj.tkeys))]",
    )
    size_mb, nonzero = r["check"]  # type: ignore[misc]
    assert size_mb > 15.0  # 6 000 expansions: 168 002 nodes and a 2^19-slot hash table
    assert r["grew_mb"] >= 0.9 * size_mb, (r, size_mb)  # type: ignore[operator]
    assert not nonzero  # still zeros


def test_setpoint_gap_ring_is_resident_when_made() -> None:
    r = _grown(
        "from companion.mavlink.offboard import GapStats",
        "GapStats(keep=400_000)",  # 3.05 MB of float64
        "[obj.add(0.02), obj.summary()['count'], obj.summary()['max_ms']][1:]",
    )
    assert r["grew_mb"] >= 0.9 * 400_000 * 8 / 2**20, r  # type: ignore[operator]
    assert r["check"] == [1.0, 20.0]
