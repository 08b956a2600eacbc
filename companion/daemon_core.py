"""The pipeline core in its own process, so that its numba kernels cannot stall the streamer.

Measured on this project's 2-core machine: a forecast or plan call holds Python's GIL for up to
~200 ms (numba kernels are compiled without ``nogil``), and a setpoint thread in the same process
then misses ten ticks in a row.  So the daemon runs :class:`companion.pipeline.Pipeline` in a
child process (``spawn``) and talks to it over a pipe:

- the daemon sends ``("tick", now_s, poses, goal_enu_m | None)`` when the previous tick was
  answered (ticks coalesce while the core is busy: poses accumulate, none is lost);
  ``poses`` is a list of ``(person_id, t_s, x_m, y_m, t_wall_s, rx_wall_s)``, ``t_s`` already on
  the daemon's monotonic time base;
- the core applies the poses in order (``on_pose``), sets the goal if one came, calls
  ``step(now_s)`` and answers :class:`TickResult` (with the new plan, the belief summary, the
  compact forecast and its peak grid when it replanned).

The core is pure: time comes in the message.  The daemon's threads then hold the GIL only for
short Python work.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.grid import Room
from companion.pipeline import Pipeline, PipelineSettings
from companion.planner import Plan

PoseItem = tuple[str, float, float, float, float, float]


@dataclass
class TickResult:
    now_s: float
    replanned: bool
    reached_goal_ref: bool
    verdicts: dict[str, int]
    plan: Plan | None = None
    newest_pose_t_wall_s: float | None = None
    newest_pose_rx_wall_s: float | None = None
    status: dict[str, Any] = field(default_factory=dict)
    forecast: dict[str, Any] = field(default_factory=dict)
    peak_grid: NDArray[np.float64] | None = None


def compact_forecast(pipeline: Pipeline, min_mass: float = 1e-3) -> tuple[dict[str, Any], Any]:
    """The last forecast as a small JSON object (per cell, the largest mass over the horizon,
    sparse ``[ix, iy, p]`` with p >= min_mass; total mass and slack per step) and the dense
    peak grid (ny, nx) for the live view."""
    occ = pipeline.last_occupancy
    if occ is None:
        return {}, None
    g = occ.grid
    peak = np.zeros((g.ny, g.nx))
    totals = []
    for k in range(occ.n_steps + 1):
        np.maximum(peak, occ.grid_at(k), out=peak)
        totals.append(round(occ.total_mass(k), 5))
    iy, ix = np.nonzero(peak >= min_mass)
    obj = {
        "t0": occ.t0_s,
        "dt_s": occ.dt_s,
        "n_steps": occ.n_steps,
        "x0_m": g.x0_m,
        "y0_m": g.y0_m,
        "cell_m": g.cell_m,
        "nx": g.nx,
        "ny": g.ny,
        "peak": [
            [int(a), int(b), round(float(peak[b, a]), 4)] for a, b in zip(ix, iy, strict=True)
        ],
        "total_mass": totals,
        "slack": [round(float(s), 5) for s in occ.slack],
    }
    return obj, peak


def _worker(conn: Connection, init: dict[str, Any]) -> None:
    try:
        p = _make(init)
        # warm up the numba kernels (loading them from cache takes ~1 s the first time)
        warm = _make(init)
        warm.set_goal(init["warm_goal_enu_m"])
        warm.on_pose("warm", init["t0_s"], init["warm_person_xy_m"])
        warm.step(init["t0_s"])
        conn.send(("ready", None))
    except Exception:  # noqa: BLE001 - reported to the daemon, which stops cleanly
        conn.send(("error", traceback.format_exc()))
        return
    newest: tuple[float, float] | None = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "exit":
            return
        if kind == "summary":
            conn.send(("summary", {"plans": p.plans, "fallbacks": p.fallbacks,
                                   "last_fallback": p.last_fallback,
                                   "tracker": dict(p.pose_results),
                                   "timings": p.timings.summary()}))  # fmt: skip
            continue
        try:
            _, now_s, poses, goal = msg
            verdicts: dict[str, int] = {}
            for pid, t_s, x_m, y_m, t_wall_s, rx_wall_s in poses:
                v = p.on_pose(pid, t_s, np.array([x_m, y_m]))
                verdicts[v] = verdicts.get(v, 0) + 1
                newest = (t_wall_s, rx_wall_s)
            if goal is not None:
                p.set_goal(goal)
            replanned = p.step(now_s)
            res = TickResult(now_s, replanned, p.reached_goal(now_s), verdicts)
            if replanned:
                res.plan = p.plan
                if newest is not None:
                    res.newest_pose_t_wall_s, res.newest_pose_rx_wall_s = newest
                res.status = p.status(now_s)
                res.forecast, res.peak_grid = compact_forecast(p)
            conn.send(("tick", res))
        except Exception:  # noqa: BLE001 - one bad tick is reported, the core carries on
            conn.send(("error", traceback.format_exc()))


def _make(init: dict[str, Any]) -> Pipeline:
    return Pipeline(
        init["settings"],
        init["room"],
        init["goals_m"],
        init["bound_m"],
        init["start_enu_m"],
        None,
        t0_s=init["t0_s"],
    )


class CoreProcess:
    """The pipeline in a child process; :meth:`tick` / :meth:`poll` from one daemon thread."""

    def __init__(
        self,
        settings: PipelineSettings,
        room: Room,
        goals_m: Any,
        bound_m: Any,
        start_enu_m: NDArray[np.float64],
        t0_s: float,
        warm_goal_enu_m: NDArray[np.float64],
        ready_timeout_s: float = 60.0,
    ) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        cx, cy = 0.5 * (room.x_min_m + room.x_max_m), 0.5 * (room.y_min_m + room.y_max_m)
        init = {
            "settings": settings,
            "room": room,
            "goals_m": np.asarray(goals_m, dtype=np.float64),
            "bound_m": np.asarray(bound_m, dtype=np.float64),
            "start_enu_m": np.asarray(start_enu_m, dtype=np.float64),
            "t0_s": float(t0_s),
            "warm_goal_enu_m": np.asarray(warm_goal_enu_m, dtype=np.float64),
            "warm_person_xy_m": np.array([cx, cy]),
        }
        self.proc = ctx.Process(target=_worker, args=(child, init), name="wary-core", daemon=True)
        self.proc.start()
        child.close()
        self.in_flight = False
        self.errors: list[str] = []
        if not self._conn.poll(ready_timeout_s):
            self.close()
            raise TimeoutError(f"pipeline core process not ready within {ready_timeout_s:g} s")
        kind, detail = self._conn.recv()
        if kind != "ready":
            self.close()
            raise RuntimeError(f"pipeline core process failed to start:\n{detail}")

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def tick(self, now_s: float, poses: list[PoseItem], goal_enu_m: Any | None) -> None:
        """Send one tick (call only when not :attr:`in_flight`)."""
        assert not self.in_flight
        g = None if goal_enu_m is None else np.asarray(goal_enu_m, dtype=np.float64)
        self._conn.send(("tick", float(now_s), poses, g))
        self.in_flight = True

    def poll(self, timeout_s: float) -> TickResult | None:
        """The answer to the tick in flight, waiting up to ``timeout_s``; None if not yet."""
        if not self.in_flight or not self._conn.poll(timeout_s):
            return None
        kind, obj = self._conn.recv()
        self.in_flight = False
        if kind == "error":
            self.errors.append(str(obj))
            return None
        assert kind == "tick"
        res: TickResult = obj
        return res

    def summary(self, timeout_s: float = 5.0) -> dict[str, Any]:
        """Counters of the core (plans, fallbacks, tracker verdicts, timings)."""
        try:
            if self.in_flight and self._conn.poll(timeout_s):
                self._conn.recv()
                self.in_flight = False
            self._conn.send(("summary",))
            if self._conn.poll(timeout_s):
                kind, obj = self._conn.recv()
                if kind == "summary":
                    return dict(obj)
        except (EOFError, OSError, BrokenPipeError):
            pass
        return {}

    def close(self) -> None:
        try:
            self._conn.send(("exit",))
        except (OSError, BrokenPipeError):
            pass
        self.proc.join(timeout=3.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=2.0)
        self._conn.close()
