"""The pipeline core's memory over a long flight, faster than real time.

``wary bench --soak`` runs the whole loop in real time, so an hour takes an hour.  This drives
only the daemon's pipeline core (``companion.daemon_core``) with the soak's long walk
(:func:`tools.soak.long_walk`, the ``demo-crossing`` scenario, one person or several), as fast
as it answers, with the messages the daemon sends, in its order:

- one ``("tick", k, poses, goal, goal_at, tracking)`` per grid point (``GRID_DT_S`` = 20 ms)
  with the poses stamped by then, a new goal every ``--goal-period-s`` (alternately the
  scenario's robot goal and its start, as the soak sends them on Zenoh) and one tracking sample
  per tick: the reference of the latest plan, plus 1 cm of noise as the measured position;
- ``--process``: the core in its own spawned process (``CoreProcess``, as the daemon runs it;
  its RSS is read from ``/proc``); default: ``_worker`` in a thread of this process over a real
  pipe, so that Python's ``gc`` and ``tracemalloc`` see the core's objects.

Every ``--every-s`` simulated seconds one row (stderr, and ``--json OUT``): RSS of the core,
plans so far, the forecast stencil sets alive (count and MB) and the largest number any
predictor's memo holds (thread mode), the numba specialisations compiled, and with ``--trace``
the bytes ``tracemalloc`` traces plus the allocations that grew most since the last row.

    python -m tools.core_soak --sim-s 3600 --every-s 300 --process      # RSS of the real child
    python -m tools.core_soak --sim-s 3600 --every-s 300 --trace        # what Python holds

docs/bench.md ("Soak") has the measured hour.  Time is simulated; nothing is asserted.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import multiprocessing as mp
import os
import sys
import threading
import time
import tracemalloc
from pathlib import Path
from typing import IO, Any

import numpy as np


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.core_soak",
        description="Drive the daemon's pipeline core faster than real time through the soak's "
        "long walk; report its memory every few simulated minutes.",
    )
    p.add_argument("--sim-s", type=float, default=3600.0, help="simulated seconds [3600]")
    p.add_argument("--every-s", type=float, default=300.0, help="a row every this many [300]")
    p.add_argument("--goal-period-s", type=float, default=20.0, help="a new goal every [20]")
    p.add_argument("--people", type=int, default=1, help="walkers h0, h1, ... [1]")
    p.add_argument(
        "--process", action="store_true", help="the core in a spawned CoreProcess (real RSS)"
    )
    p.add_argument("--trace", action="store_true", help="tracemalloc on (thread mode; slower)")
    p.add_argument("--frames", type=int, default=1, help="tracemalloc frames per trace [1]")
    p.add_argument("--top", type=int, default=5, help="allocations shown per row with --trace")
    p.add_argument("--json", type=Path, help="write the rows as JSON")
    return p


def _check(a: argparse.Namespace) -> None:
    for name in ("sim_s", "every_s", "goal_period_s"):
        v = getattr(a, name)
        if not (math.isfinite(v) and v > 0):
            raise SystemExit(f"--{name.replace('_', '-')} must be a positive number, got {v:g}")
    if a.people < 1 or a.frames < 1 or a.top < 0:
        raise SystemExit("--people and --frames must be >= 1, --top >= 0")
    if a.process and a.trace:
        raise SystemExit("--trace needs the core in this process: drop --process")
    if a.json is not None and not a.json.resolve().parent.is_dir():
        raise SystemExit(f"--json {a.json}: directory does not exist")


def _live_stencils() -> dict[str, Any]:
    """Stencil sets alive (any owner) and the largest predictor memo, via gc."""
    from companion.forecast import Stencils
    from companion.pipeline import Pipeline

    objs = gc.get_objects()
    sets = [o for o in objs if isinstance(o, Stencils)]
    memos = [
        len(person.predictor._memo)
        for o in objs
        if isinstance(o, Pipeline)
        for person in o.persons.values()
    ]
    return {
        "stencil_sets": len(sets),
        "stencil_mb": round(sum(s.gather.nbytes for s in sets) / 2**20, 1),
        "largest_memo": max(memos, default=0),
        "pipelines": sum(isinstance(o, Pipeline) for o in objs),
    }


def _numba_signatures() -> int:
    """Compiled specialisations of the numba dispatchers in the core's modules."""
    from numba.core.registry import CPUDispatcher

    from companion import forecast, nearfield, occupancy, planner, planner_kernel

    return sum(
        len(v.signatures)
        for mod in (forecast, planner_kernel, planner, occupancy, nearfield)
        for v in vars(mod).values()
        if isinstance(v, CPUDispatcher)
    )


def core_soak(a: argparse.Namespace, out: IO[str] = sys.stderr) -> list[dict[str, Any]]:
    """Run it (module docstring); returns the rows."""
    from calibration.artifact import load_certificate
    from companion.daemon_core import GRID_DT_S, CoreProcess, _worker
    from companion.pipeline import PipelineSettings
    from companion.planner import Plan
    from companion.scenario import load_scenario
    from tools.soak import SOAK_SCENARIO, long_walk, rss_mb

    sc = load_scenario(SOAK_SCENARIO)
    bound_m = np.asarray(load_certificate().bound_m, dtype=np.float64)
    settings = PipelineSettings()
    start = np.asarray(sc.robot_start_m, dtype=np.float64)
    goal = np.asarray(sc.robot_goal_m, dtype=np.float64)
    r = sc.room
    walks = [long_walk(sc, a.sim_s + 60.0, 1000 * j) for j in range(a.people)]
    # (t_s, id, x_m, y_m) in time order; a later walker 7 ms behind, so no stamps coincide
    samples = sorted(
        (float(t - w.t_s[0]) + 0.007 * j, f"h{j}", float(xy[0]), float(xy[1]))
        for j, w in enumerate(walks)
        for t, xy in zip(w.t_s, w.xy_m, strict=True)
    )
    print(f"[core_soak] {a.people} x {walks[0].source}, {len(samples)} poses, "
          f"{a.sim_s:g} s simulated", file=out)  # fmt: skip
    if a.trace:
        tracemalloc.start(a.frames)
    thread = core = None
    if a.process:
        core = CoreProcess(settings, r, sc.goals_m, bound_m, start, goal)
        conn = core._conn
    else:
        init = {
            "settings": settings, "room": r, "goals_m": np.asarray(sc.goals_m, dtype=np.float64),
            "bound_m": bound_m, "start_enu_m": start, "warm_goal_enu_m": goal,
        }  # fmt: skip
        conn, child = mp.Pipe()
        thread = threading.Thread(target=_worker, args=(child, init), daemon=True)
        thread.start()
        kind, detail = conn.recv()
        if kind != "ready":
            raise RuntimeError(f"pipeline core failed to start:\n{detail}")
    conn.send(("reset", start, 0.0))
    pid = core.proc.pid if core is not None else os.getpid()
    rng = np.random.default_rng(1)
    goals = [start, goal]
    k_goal, send_first, next_goal_s = 1, True, a.goal_period_s
    plan: Plan | None = None
    plans, i = 0, 0
    every_k = max(1, round(a.every_s / GRID_DT_S))
    rows: list[dict[str, Any]] = []
    prev = None
    wall0 = time.perf_counter()
    try:
        for k in range(int(a.sim_s / GRID_DT_S + 1e-9) + 1):
            tau = k * GRID_DT_S
            poses = []
            while i < len(samples) and samples[i][0] <= tau + 1e-9:
                t_s, pid_s, x_m, y_m = samples[i]
                poses.append((pid_s, round(t_s, 6), x_m, y_m, 1.8e9 + t_s, 1.8e9 + t_s + 0.003))
                i += 1
            new_goal = goal.copy() if send_first else None
            send_first = False
            if tau >= next_goal_s - 1e-9:
                next_goal_s += a.goal_period_s
                k_goal += 1
                new_goal = goals[k_goal % 2].copy()
            track = []
            if plan is not None:
                ref, _ = plan.sample(max(tau, float(plan.times_s[0])))
                pos = ref + rng.normal(0.0, 0.01, 3)
                track = [(round(tau, 6), (pos[0], pos[1], pos[2]), (ref[0], ref[1], ref[2]))]
            conn.send(("tick", k, poses, new_goal, tau, track))
            kind, res = conn.recv()
            if kind != "tick":
                raise RuntimeError(f"core error at tau = {tau:.2f} s:\n{res}")
            if res.plan is not None:
                plan = res.plan
                plans += 1
            if k % every_k:
                continue
            gc.collect()
            row: dict[str, Any] = {
                "sim_min": round(tau / 60.0, 2),
                "wall_s": round(time.perf_counter() - wall0, 1),
                "rss_mb": round(rss_mb(pid) or math.nan, 1),
                "plans": plans,
            }
            if not a.process:
                row.update(_live_stencils())
                row["numba_signatures"] = _numba_signatures()
            if a.trace:
                row["traced_mb"] = round(tracemalloc.get_traced_memory()[0] / 2**20, 1)
                snap = tracemalloc.take_snapshot().filter_traces(
                    [tracemalloc.Filter(False, tracemalloc.__file__)]
                )
                if prev is not None:
                    row["top_growth"] = [
                        f"{d.size_diff / 2**20:+.2f} MB ({d.size / 2**20:.2f} MB, "
                        f"{d.count_diff:+d} blocks) {d.traceback.format()[0].strip()}"
                        for d in snap.compare_to(prev, "traceback")[: a.top]
                    ]
                prev = snap
            rows.append(row)
            print(json.dumps(row), file=out, flush=True)
    finally:
        if core is not None:
            core.close()
        else:
            conn.send(("exit",))
            assert thread is not None
            thread.join(10.0)
        if a.trace:
            tracemalloc.stop()
    return rows


def main(argv: list[str] | None = None) -> int:
    from tools.logsetup import configure

    a = _parser().parse_args(argv)
    configure()
    _check(a)
    rows = core_soak(a)
    if a.json is not None:
        a.json.write_text(json.dumps({"core_soak": rows}, indent=1) + "\n")
        logging.getLogger(__name__).info("wrote %s", a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
