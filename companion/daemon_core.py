"""The pipeline core in its own process, so that its numba kernels cannot stall the streamer.

Measured on this project's 2-core machine: a forecast or plan call holds Python's GIL for up to
~200 ms (numba kernels are compiled without ``nogil``), and a setpoint thread in the same process
then misses ten ticks in a row.  So the daemon runs :class:`companion.pipeline.Pipeline` in a
child process (``spawn``) and talks to it over a pipe:

- time in the core is ``tau = t_mono - anchor``, the anchor being the first accepted pose (or
  the mission start if nobody came): the core is created then (``("reset", start_enu_m)``), so
  that its belief ticks fall where the lockstep evaluation's do;
- the daemon sends ``("tick", k_to, poses, goal_enu_m | None, goal_at_tau_s)`` when the previous
  tick was answered; poses are ``(person_id, tau_s, x_m, y_m, t_wall_s, rx_wall_s)``;
- the core keeps the poses not yet due (in stamp order) and runs the **lockstep grid**: for each
  ``tau = k * GRID_DT_S`` up to ``k_to`` it feeds the poses with stamps <= tau, sets the goal when
  ``tau >= goal_at``, then calls ``step(tau)`` -- exactly the sequence of calls
  ``tools.evaluate.run_one`` makes, so the same walk gives the same plans.  After a stall it
  catches up at most ``MAX_CATCH_UP`` grid points (the skipped ones only delay replans);
- it answers :class:`TickResult`, with the new plan (times shifted back to the daemon's
  monotonic clock), the belief summary, the compact forecast and its peak grid when it
  replanned, and every tick the tracking state (``tracking``: ``guarantee_holds``,
  ``effective_bound_m``, ``max_observed_error_m``, the escape counters, ``landing``) and the
  pipeline's new notes (``notes``: a person lost, outside the room, faster than the model);
- ``("adopt", plan)`` (core time; no answer): the daemon discarded a late plan (the vehicle had
  passed its start, ``companion.supervision.ReferenceGate``) and flies ``plan``; the pipeline
  carries on from it and replans at its next grid point (``Pipeline.adopt_flown``);
- tracking samples ``(tau_s, pos_enu_m, ref_enu_m)`` (telemetry matched to the streamed
  reference by :mod:`companion.tracking`) come with the tick too and are fed to
  ``observe_tracking`` at the first grid point at or after their time, before its ``step``.

The core is pure: time comes in the message.  The daemon's threads then hold the GIL only for
short Python work.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import signal
import time
import traceback
from dataclasses import dataclass, field, replace
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.grid import Room
from companion.pipeline import Pipeline, PipelineSettings
from companion.planner import Plan
from companion.warmup import warm_up

PoseItem = tuple[str, float, float, float, float, float]
TrackItem = tuple[float, tuple[float, float, float], tuple[float, float, float]]
GRID_DT_S = 0.02  # tools.evaluate.EvalSettings.control_dt_s
MAX_CATCH_UP = 25  # grid points (0.5 s)
STAMP_TOL_S = 1e-6  # wall-clock stamps carry ~2e-7 s of rounding
ERRORS_KEPT = 20  # the latest core error reports (tracebacks) kept by CoreProcess


class CoreLost(RuntimeError):
    """The pipe to the core process broke (the process died, or its end was closed)."""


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
    tracking: dict[str, Any] = field(default_factory=dict)
    # the pipeline's new notes (Pipeline.note: a person lost, outside the room, too fast, and
    # back), (daemon monotonic time, text), for the daemon to say
    notes: list[tuple[float, str]] = field(default_factory=list)


def tracking_state(p: Pipeline, observed: int, actions: dict[str, int]) -> dict[str, Any]:
    """What the daemon publishes of the pipeline's tracking check (docs/daemon.md)."""
    r = p.reactions
    return {
        "guarantee_holds": p.guarantee_holds,
        "effective_bound_m": p.effective_bound_m.tolist(),
        "max_observed_error_m": p.max_observed_error_m.tolist(),
        "observed": observed,
        "tracking_escapes": r["tracking_escapes"],
        "widenings": r["widenings"],
        "landings": r["landings"],
        "landing": p.landing_since_s is not None,
        "actions": dict(actions),
    }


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
        # before take-off: every numba kernel and stencil set the flight may need (companion/
        # warmup.py; the old warm-up here left the fallbacks' kernels and all but one heading
        # set to the first replan that needed them: 2.7-4 s on an empty cache)
        warm_up(init["settings"], init["room"], init["goals_m"], init["bound_m"],
                init["start_enu_m"], init["warm_goal_enu_m"])  # fmt: skip
        conn.send(("ready", None))
    except Exception:  # noqa: BLE001 - reported to the daemon, which stops cleanly
        conn.send(("error", traceback.format_exc()))
        return
    p: Pipeline | None = None
    anchor_s = 0.0
    k_next = 0
    queue: list[PoseItem] = []
    goal: Any = None
    goal_at_s = math.inf
    newest: tuple[float, float] | None = None
    tq: list[TrackItem] = []  # tracking samples not yet due
    observed = 0
    actions: dict[str, int] = {}
    notes_seen = 0  # of the pipeline's notes, those already sent
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "exit":
            return
        if kind == "summary":
            conn.send(("summary", {} if p is None else {
                "plans": p.plans, "fallbacks": p.fallbacks, "last_fallback": p.last_fallback,
                "tracker": dict(p.pose_results), "timings": p.timings.summary()}))  # fmt: skip
            continue
        try:
            if kind == "reset":
                _, start_enu_m, anchor_s = msg
                p = _make(init, start_enu_m)
                k_next, queue, goal, goal_at_s, newest = 0, [], None, math.inf, None
                tq, observed, actions, notes_seen = [], 0, {}, 0
                continue
            if kind == "adopt":
                if p is not None:
                    p.adopt_flown(msg[1])
                continue
            assert p is not None, "tick before reset"
            _, k_to, poses, new_goal, new_goal_at_s, track = msg
            queue.extend(poses)
            # stamp order: a person whose clock runs ahead (the validator allows seconds) must not
            # hold back the others' poses that arrived after hers (each person's stamps increase)
            queue.sort(key=lambda item: item[1])
            tq.extend(track)
            if new_goal is not None:
                goal, goal_at_s = new_goal, new_goal_at_s
            verdicts: dict[str, int] = {}
            replanned = False
            k_from = max(k_next, k_to - MAX_CATCH_UP)
            tau = k_to * GRID_DT_S
            for k in range(k_from, k_to + 1):
                tau = k * GRID_DT_S
                n_due = 0
                while n_due < len(queue) and queue[n_due][1] <= tau + STAMP_TOL_S:
                    n_due += 1
                for pid, t_s, x_m, y_m, t_wall_s, rx_wall_s in queue[:n_due]:
                    v = p.on_pose(pid, t_s, np.array([x_m, y_m]))
                    verdicts[v] = verdicts.get(v, 0) + 1
                    newest = (t_wall_s, rx_wall_s)
                del queue[:n_due]
                if goal is not None and tau >= goal_at_s - STAMP_TOL_S:
                    p.set_goal(goal)
                    goal = None
                n_due = 0
                while n_due < len(tq) and tq[n_due][0] <= tau + STAMP_TOL_S:
                    n_due += 1
                for t_s, pos, ref in tq[:n_due]:
                    done = p.observe_tracking(max(t_s, 0.0), pos, ref)  # finite: matched
                    observed += 1
                    if done is not None:
                        actions[done] = actions.get(done, 0) + 1
                del tq[:n_due]
                replanned = p.step(tau) or replanned
            k_next = max(k_next, k_to + 1)
            res = TickResult(tau + anchor_s, replanned, p.reached_goal(tau), verdicts)
            res.tracking = tracking_state(p, observed, actions)
            res.notes = [(t + anchor_s, text) for t, text in p.notes_since(notes_seen)]
            notes_seen = p.notes_total
            if replanned:
                res.plan = replace(p.plan, times_s=p.plan.times_s + anchor_s)
                if newest is not None:  # latency is reported for plans that used a new pose
                    res.newest_pose_t_wall_s, res.newest_pose_rx_wall_s = newest
                    newest = None
                res.status = p.status(tau)
                res.forecast, res.peak_grid = compact_forecast(p)
                if res.forecast:
                    res.forecast["t0"] = res.forecast["t0"] + anchor_s
            conn.send(("tick", res))
        except Exception:  # noqa: BLE001 - one bad tick is reported, the core carries on
            conn.send(("error", traceback.format_exc()))


def _make(init: dict[str, Any], start_enu_m: Any) -> Pipeline:
    return Pipeline(
        init["settings"],
        init["room"],
        init["goals_m"],
        init["bound_m"],
        np.asarray(start_enu_m, dtype=np.float64),
        None,
        t0_s=0.0,
        places_m=init.get("places_m", ()),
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
        warm_goal_enu_m: NDArray[np.float64],
        ready_timeout_s: float = 180.0,  # a fresh machine compiles the numba kernels first
        places_m: Any = (),  # places learned before (Pipeline(places_m=...))
    ) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        init = {
            "settings": settings,
            "room": room,
            "goals_m": np.asarray(goals_m, dtype=np.float64),
            "bound_m": np.asarray(bound_m, dtype=np.float64),
            "start_enu_m": np.asarray(start_enu_m, dtype=np.float64),
            "warm_goal_enu_m": np.asarray(warm_goal_enu_m, dtype=np.float64),
            "places_m": np.asarray(places_m, dtype=np.float64).reshape(-1, 2),
        }
        self.proc = ctx.Process(target=_worker, args=(child, init), name="wary-core", daemon=True)
        self.proc.start()
        child.close()
        self.in_flight = False
        self.in_flight_since_s: float | None = None  # monotonic: when the tick in flight was sent
        self.errors: list[str] = []  # the latest ERRORS_KEPT reports (one can come every tick)
        self.error_count = 0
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

    def death_cause(self) -> str:
        """Why the process is gone, in words (its exit code; a signal by name)."""
        code = self.proc.exitcode
        if code is None:
            return "the core process is running"
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            return f"the core process (pid {self.proc.pid}) was killed by {name}"
        return f"the core process (pid {self.proc.pid}) exited with code {code}"

    def _send(self, msg: tuple[Any, ...]) -> None:
        try:
            self._conn.send(msg)
        except (OSError, EOFError, ValueError) as exc:  # ValueError: the connection is closed
            raise CoreLost(f"pipe to the core process: {type(exc).__name__}: {exc}") from None

    def reset(self, start_enu_m: Any, anchor_mono_s: float) -> None:
        """A fresh pipeline at ``start_enu_m``; core time 0 is ``anchor_mono_s``."""
        if self.in_flight:
            raise RuntimeError("reset while a tick is in flight")
        start = np.asarray(start_enu_m, dtype=np.float64).reshape(3)
        self._send(("reset", start, float(anchor_mono_s)))

    def adopt(self, plan_core_time: Plan) -> None:
        """The daemon flies ``plan_core_time`` (core time) instead of the core's late plan."""
        if self.in_flight:
            raise RuntimeError("adopt while a tick is in flight")
        self._send(("adopt", plan_core_time))

    def tick(
        self,
        k_to: int,
        poses: list[PoseItem],
        goal_enu_m: Any | None,
        goal_at_s: float,
        tracking: list[TrackItem] | None = None,
    ) -> None:
        """Run the grid up to ``k_to`` (call only when not :attr:`in_flight`); ``tracking``:
        matched telemetry samples in core time, oldest first."""
        if self.in_flight:
            raise RuntimeError("tick while a tick is in flight")
        g = None if goal_enu_m is None else np.asarray(goal_enu_m, dtype=np.float64)
        self._send(("tick", int(k_to), poses, g, float(goal_at_s), list(tracking or [])))
        self.in_flight = True
        self.in_flight_since_s = time.monotonic()

    def poll(self, timeout_s: float) -> TickResult | None:
        """The answer to the tick in flight, waiting up to ``timeout_s``; None if not yet.
        A broken pipe (the process killed) raises :class:`CoreLost`."""
        try:
            if not self.in_flight or not self._conn.poll(timeout_s):
                return None
            kind, obj = self._conn.recv()
        except (OSError, EOFError, ValueError) as exc:
            raise CoreLost(f"pipe from the core process: {type(exc).__name__}: {exc}") from None
        self.in_flight = False
        self.in_flight_since_s = None
        if kind == "error":
            self.error_count += 1
            self.errors.append(str(obj))
            del self.errors[:-ERRORS_KEPT]
            return None
        if kind != "tick":
            raise CoreLost(f"the core process answered {kind!r} to a tick")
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
        except (EOFError, OSError, ValueError):
            pass
        return {}

    def kill(self) -> None:
        """Stop at once (SIGKILL: a stopped or stalled process ignores anything gentler)."""
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=2.0)
        self._conn.close()

    def close(self) -> None:
        try:
            self._conn.send(("exit",))
        except (OSError, ValueError):
            pass
        self.proc.join(timeout=3.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=2.0)
        self._conn.close()
