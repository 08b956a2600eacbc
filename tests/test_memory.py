"""Memory a long flight must not add (issue 15, item 5; docs/bench.md "Soak").

The bounded buffers the companion allocates up front (the planner's search buffers, the setpoint
streamer's gap ring) are resident once allocated: ``np.zeros`` maps pages that count only once
written, so before, a search reaching further than any before page-faulted mid-replan and the
core's memory stepped up in flight (a 10-minute soak's core stepped up 2.2 MB at minute 9.5), and
the gap ring grew the main process by 1.4 MB an hour.  Measured here as the resident set
(``VmRSS``) of this process across the allocation: it must rise by about the buffers' size at once.
"""

from __future__ import annotations

import gc
import os

import numpy as np

from companion.mavlink.offboard import GapStats
from companion.planner import PlannerSettings, _Buffers
from tools.soak import rss_mb


def _rss_now_mb() -> float:
    gc.collect()
    rss = rss_mb(os.getpid())
    if rss is None:
        raise RuntimeError("no /proc/self/status VmRSS")
    return rss


def test_planner_search_buffers_are_resident_when_made() -> None:
    before_mb = _rss_now_mb()
    buf = _Buffers.make(PlannerSettings().max_expansions)
    grew_mb = _rss_now_mb() - before_mb
    size_mb = buf.nbytes / 2**20
    assert size_mb > 15.0  # 6 000 expansions: 168 002 nodes and a 2^19-slot hash table
    assert grew_mb >= 0.9 * size_mb, (grew_mb, size_mb)
    assert not np.any(buf.n_g) and not np.any(buf.tkeys)  # still zeros


def test_setpoint_gap_ring_is_resident_when_made() -> None:
    before_mb = _rss_now_mb()
    gaps = GapStats(keep=400_000)  # 3.05 MB of float64
    grew_mb = _rss_now_mb() - before_mb
    assert grew_mb >= 0.9 * 400_000 * 8 / 2**20, grew_mb
    gaps.add(0.02)
    assert gaps.summary()["count"] == 1.0 and gaps.summary()["max_ms"] == 20.0
