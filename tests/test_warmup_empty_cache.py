"""The core's warm-up on a fresh install: an empty numba cache (issue 14, finding 2).

In a subprocess with ``NUMBA_CACHE_DIR`` pointing at an empty directory, the daemon core's
worker warms up and reports ready (every kernel compiled and written to that cache); then a
flight in which she walks onto the robot's start and stands there (holding fails: the min-risk
fallback, the plan that took 2.7-4 s on an empty cache before) compiles no kernel, writes
nothing to the cache, and no step takes longer than a replan with warm kernels does.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STEP_MAX_S = 0.5  # a step with warm kernels: tens of ms (a compile: seconds)

_SCRIPT = r"""
import json, os, threading, time, multiprocessing as mp
from pathlib import Path
import numpy as np
import companion.forecast as fc, companion.planner_kernel as pk
from companion.daemon_core import _worker
from companion.pipeline import Pipeline, PipelineSettings
from companion.scenario import load_scenario

cache = Path(os.environ["NUMBA_CACHE_DIR"])
def sigs():
    return {f"{m.__name__}.{k}": len(v.signatures) for m in (fc, pk)
            for k, v in vars(m).items() if hasattr(v, "signatures")}
def files():
    return sorted(str(p.relative_to(cache)) for p in cache.rglob("*") if p.is_file())

sc = load_scenario("paper-room")
bound = np.array([0.146, 0.146, 0.072])
st = PipelineSettings.paper()
init = {"settings": st, "room": sc.room, "goals_m": np.asarray(sc.goals_m, dtype=float),
        "bound_m": bound, "start_enu_m": np.asarray(sc.robot_start_m, dtype=float),
        "warm_goal_enu_m": np.asarray(sc.robot_goal_m, dtype=float),
        "warm_person_xy_m": np.array([-0.17, 0.79])}  # (what the old worker wanted)
empty = files() == []
conn, child = mp.Pipe()
t0 = time.perf_counter()
th = threading.Thread(target=_worker, args=(child, init), daemon=True)
th.start()
assert conn.poll(900.0) and conn.recv() == ("ready", None)
warm_s = time.perf_counter() - t0
conn.send(("exit",)); th.join(10.0)
before, cached = sigs(), files()
p = Pipeline(st, sc.room, sc.goals_m, bound, sc.robot_start_m, sc.robot_goal_m)
her = tuple(np.asarray(sc.robot_start_m[:2]) + np.array([0.05, 0.0]))  # on the robot's start
path = [((0.6, 1.2), 0.0), (her, 2.5), (her, 8.0)]
ts = np.array([q[1] for q in path]); xs = np.array([q[0] for q in path])
kinds, step_max_s = set(), 0.0
for n in range(int(8.0 / 0.02)):
    t = n * 0.02
    p.on_pose("h0", t, np.array([np.interp(t, ts, xs[:, 0]), np.interp(t, ts, xs[:, 1])]))
    t1 = time.perf_counter()
    if p.step(t):
        kinds.add(p.plan.kind)
    step_max_s = max(step_max_s, time.perf_counter() - t1)
after = sigs()
print(json.dumps({"empty": empty, "warm_s": warm_s, "cached": len(cached),
                  "written_in_flight": sorted(set(files()) - set(cached)),
                  "new": {k: after[k] - before[k] for k in after if after[k] != before[k]},
                  "kinds": sorted(kinds), "fallbacks": p.fallbacks, "step_max_s": step_max_s}))
"""


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_warm_up_on_an_empty_numba_cache_leaves_nothing_to_compile_in_flight(
    tmp_path: Path,
) -> None:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    run = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=1100)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    r = json.loads(run.stdout.strip().splitlines()[-1])
    step_ms = r["step_max_s"] * 1e3
    print(f"\nempty cache: warm-up {r['warm_s']:.1f} s ({r['cached']} cache files); in flight: "
          f"{r['fallbacks']} fallback plans, slowest step {step_ms:.1f} ms")  # fmt: skip
    assert r["empty"] and r["cached"] > 0  # it started empty; the warm-up compiled into it
    assert r["new"] == {}  # no kernel compiled in flight
    assert r["written_in_flight"] == []
    assert r["fallbacks"] >= 1 and "min-risk" in r["kinds"], r["kinds"]
    assert r["step_max_s"] < STEP_MAX_S, r["step_max_s"]
