"""Why the setpoint stream had 200-300 ms gaps while a person was lost (issue 14, finding 6).

The daemon process holds about 120 000 objects after start-up (modules, pymavlink's message
tables, numpy, zenoh).  A full (generation 2) garbage collection traverses them all with the GIL
held, and every thread waits, the setpoint streamer too; the allocations of a lost person's
reach forecast (about 80 kB of JSON per replan, against 9 kB when she is seen) set one off every
1-2 s.  The daemon now freezes its start-up objects (``freeze_startup_objects``, ``gc.freeze``)
before it streams.  Measured in a fresh interpreter holding what the daemon process imports, by
CPU time (``time.thread_time``), so a loaded machine does not change the numbers much.
"""

from __future__ import annotations

import json
import subprocess
import sys

PROBE = r"""
import gc, json, statistics, time
import companion.daemon, tools.cli  # what the daemon process holds

def full_collection_cpu_ms():
    t = time.thread_time()
    gc.collect(2)
    return (time.thread_time() - t) * 1e3

before = statistics.median(full_collection_cpu_ms() for _ in range(3))
frozen = companion.daemon.freeze_startup_objects()
after = statistics.median(full_collection_cpu_ms() for _ in range(3))
print(json.dumps({"before_ms": before, "after_ms": after, "frozen": frozen}))
"""


def test_a_full_collection_after_the_startup_freeze_no_longer_stalls_the_streamer():
    out = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, check=True
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    print("\nfull collection CPU time:", got)
    assert got["frozen"] > 50_000  # the start-up objects are out of the collector's reach
    # a setpoint period is 20 ms: a collection must cost a small part of one, not several
    assert got["after_ms"] < 3.0, got
    assert got["before_ms"] > 5 * got["after_ms"], got
