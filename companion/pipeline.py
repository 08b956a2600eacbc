"""The pipeline core: pose samples in, setpoints out, with time passed in.

One object that the evaluation harness (lockstep, faster than real time) and the companion daemon
(real time) both drive:

    core = Pipeline(settings, room, goals_m, bound_m, robot_start_enu_m, robot_goal_enu_m)
    core.on_pose("h0", t_s, xy_m)      # whenever a pose arrives (validated upstream)
    core.step(now_s)                   # belief updates at a fixed rate, forecast + replan when due
    pos, vel = core.setpoint(now_s)    # the reference along the current plan, at any time

Per person: a constant-velocity Kalman filter (``tracker``), then the confidence-aware predictor
updated every ``predictor.dt_s`` from the filtered position (a period with no accepted sample only
runs the HMM time update).  Every ``replan_period_s`` each person's forecast is made from her
filtered position and covariance, the forecasts are summed (a union bound over people), and the
planner replans from the current *reference* state.  A person not seen for
``tracker.lost_after_s`` is treated as possibly anywhere she could have walked since: every cell
within ``lost_speed_mps * (now - last seen + tau)`` of her last position counts as occupied.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.grid import Grid, Room
from companion.occupancy import Occupancy, summed_area
from companion.planner import Plan, Planner, PlannerSettings
from companion.predictor import Predictor
from companion.settings import PredictorSettings
from companion.tracker import PersonTracker, TrackerSettings


def parse_method(method: str) -> float | None:
    """``infer`` -> None (beta inferred); ``fixed:B`` -> B (the paper's baselines)."""
    if method == "infer":
        return None
    if method.startswith("fixed:"):
        try:
            b = float(method.split(":", 1)[1])
        except ValueError:
            b = float("nan")
        if math.isfinite(b) and b > 0:
            return b
    raise ValueError(f"unknown method {method!r}: use infer or fixed:BETA (e.g. fixed:0.05)")


@dataclass(frozen=True)
class PipelineSettings:
    predictor: PredictorSettings = field(default_factory=PredictorSettings.paper)
    planner: PlannerSettings = field(default_factory=PlannerSettings.paper)
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    method: str = "infer"
    replan_period_s: float = 0.2
    lost_speed_mps: float = 1.5
    goal_tolerance_m: float = 0.051

    def __post_init__(self) -> None:
        parse_method(self.method)
        if not (math.isfinite(self.replan_period_s) and self.replan_period_s > 0):
            raise ValueError(f"replan_period_s must be positive, got {self.replan_period_s}")

    def predictor_for_method(self) -> PredictorSettings:
        beta = parse_method(self.method)
        if beta is None:
            return self.predictor
        return self.predictor.with_(beta_values=(beta,), beta_prior=None)


class _Person:
    def __init__(self, settings: PipelineSettings, predictor: Predictor, t_s: float) -> None:
        self.tracker = PersonTracker(settings.tracker)
        self.predictor = predictor
        dt = predictor.settings.dt_s
        self.next_tick_s = math.floor(t_s / dt) * dt + dt
        self.fresh = False  # an accepted sample since the last belief tick


def _recent() -> deque[float]:
    return deque(maxlen=20_000)  # a daemon runs for hours: keep the latest samples only


@dataclass
class Timings:
    """Wall-clock cost of the core's work (the latest 20 000 samples of each)."""

    forecast_ms: deque[float] = field(default_factory=_recent)
    plan_ms: deque[float] = field(default_factory=_recent)
    belief_ms: deque[float] = field(default_factory=_recent)

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for name in ("forecast_ms", "plan_ms", "belief_ms"):
            v = np.asarray(getattr(self, name))
            if v.size:
                out[f"{name[:-3]}_p50_ms"] = float(np.percentile(v, 50))
                out[f"{name[:-3]}_p99_ms"] = float(np.percentile(v, 99))
                out[f"{name[:-3]}_max_ms"] = float(v.max())
        return out


class Pipeline:
    def __init__(
        self,
        settings: PipelineSettings,
        room: Room,
        goals_m: ArrayLike,
        bound_m: ArrayLike,
        robot_start_enu_m: ArrayLike,
        robot_goal_enu_m: ArrayLike | None = None,
        t0_s: float = 0.0,
    ) -> None:
        self.settings = settings
        self.room = room
        self.goals_m = np.atleast_2d(np.asarray(goals_m, dtype=np.float64))
        self.bound_m = np.asarray(bound_m, dtype=np.float64).reshape(3)
        self._pred_settings = settings.predictor_for_method()
        self.grid = Grid.over_room(room, self._pred_settings.cell_m)
        self.planner = Planner(settings.planner, room, self.bound_m)
        start = np.asarray(robot_start_enu_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(start)):
            raise ValueError("robot start must be finite")
        self.goal_enu_m: NDArray[np.float64] | None = None
        if robot_goal_enu_m is not None:
            self.set_goal(robot_goal_enu_m)
        self.persons: dict[str, _Person] = {}
        self.plan: Plan = hold_plan(start, t0_s)
        self.next_replan_s = t0_s
        self.plans = 0
        self.fallbacks = 0
        self.last_fallback: str | None = None
        self.timings = Timings()
        self.last_occupancy: Occupancy | None = None
        self.pose_results: dict[str, int] = {}

    # -- inputs ---------------------------------------------------------------------------------
    def set_goal(self, goal_enu_m: ArrayLike) -> None:
        g = np.asarray(goal_enu_m, dtype=np.float64).reshape(3)
        r = self.room
        if not (
            np.all(np.isfinite(g))
            and r.contains_xy(float(g[0]), float(g[1]))
            and r.z_min_m <= g[2] <= r.z_max_m
        ):
            raise ValueError(f"robot goal {g.tolist()} is not a finite point inside the room")
        self.goal_enu_m = g
        self.next_replan_s = -math.inf  # replan at the next step

    def _person(self, person_id: str, t_s: float) -> _Person:
        p = self.persons.get(person_id)
        if p is None:
            pred = Predictor(self._pred_settings, self.room, self.goals_m, grid=self.grid)
            p = _Person(self.settings, pred, t_s)
            self.persons[person_id] = p
        return p

    def on_pose(self, person_id: str, t_s: float, xy_m: ArrayLike) -> str:
        """One validated pose sample; returns the tracker verdict (accepted, repeat, gated...)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(2)
        if not (math.isfinite(t_s) and np.all(np.isfinite(xy))):
            raise ValueError(f"pose of {person_id!r} must be finite, got t={t_s}, xy={xy.tolist()}")
        p = self._person(person_id, t_s)
        self._ticks(p, t_s)
        verdict = p.tracker.update(t_s, xy)
        if verdict in ("accepted", "reinit"):
            p.fresh = True
            if verdict == "reinit":
                p.predictor.reset_track()
        self.pose_results[verdict] = self.pose_results.get(verdict, 0) + 1
        return verdict

    def _ticks(self, p: _Person, now_s: float) -> None:
        dt = p.predictor.settings.dt_s
        while p.next_tick_s <= now_s + 1e-9:
            t = p.next_tick_s
            t0 = time.perf_counter()
            if p.tracker.kf is not None and p.tracker.lost(t):
                p.predictor.reset_track()
            elif p.fresh and p.tracker.kf is not None:
                xy, _ = p.tracker.estimate(t)
                p.predictor.observe(t, xy)
                p.fresh = False
            else:
                p.predictor.coast(t)
            self.timings.belief_ms.append(1e3 * (time.perf_counter() - t0))
            p.next_tick_s = t + dt

    # -- the loop body --------------------------------------------------------------------------
    def step(self, now_s: float) -> bool:
        """Belief ticks due by now_s; then forecast and replan if due.  True if it replanned."""
        if not math.isfinite(now_s):
            raise ValueError("time must be finite")
        for p in self.persons.values():
            self._ticks(p, now_s)
        # 1 ns tolerance, as the belief ticks: k * dt_control + period must not miss a step
        if now_s < self.next_replan_s - 1e-9 or self.goal_enu_m is None:
            return False
        self.next_replan_s = now_s + self.settings.replan_period_s
        t0 = time.perf_counter()
        occ = self.forecast(now_s)
        t1 = time.perf_counter()
        start, _ = self.plan.sample(max(now_s, float(self.plan.times_s[0])))
        plan = self.planner.plan(occ, start, self.goal_enu_m, now_s)
        t2 = time.perf_counter()
        self.timings.forecast_ms.append(1e3 * (t1 - t0))
        self.timings.plan_ms.append(1e3 * (t2 - t1))
        self.plan = plan
        self.plans += 1
        if plan.fallback is not None:
            self.fallbacks += 1
            self.last_fallback = plan.fallback
        self.last_occupancy = occ
        return True

    def forecast_clock(self) -> tuple[float, int]:
        """One forecast clock for everyone: the shortest step among the people (in the
        predictor's "cell" mode that is the fastest walker's), so their forecasts add up."""
        s = self._pred_settings
        clocks = [p.predictor.forecast_clock() for p in self.persons.values()]
        if not clocks:
            return s.dt_s, s.n_steps
        dt = min(c[0] for c in clocks)
        return dt, max(1, math.ceil(s.horizon_s / dt - 1e-9))

    def forecast(self, now_s: float) -> Occupancy:
        """The summed forecast of everyone in the room (union bound), from now_s."""
        dt, n = self.forecast_clock()
        occs = []
        for p in self.persons.values():
            if p.tracker.kf is None:
                continue
            if p.tracker.lost(now_s):
                assert p.tracker.last_accept_s is not None
                xy, _ = p.tracker.estimate(p.tracker.last_accept_s)
                occs.append(
                    lost_person_occupancy(
                        self.grid,
                        xy,
                        now_s - p.tracker.last_accept_s,
                        now_s,
                        dt,
                        n,
                        self.settings.lost_speed_mps,
                    )  # fmt: skip
                )
            else:
                xy, cov = p.tracker.estimate(now_s)
                occs.append(p.predictor.forecast(now_s, xy, cov_m2=cov, clock=(dt, n)))
        if not occs:
            return Occupancy(
                self.grid,
                now_s,
                dt,
                np.zeros((n + 1, self.grid.ny + 1, self.grid.nx + 1)),
                np.zeros(n + 1),
            )
        if len(occs) == 1:
            return occs[0]
        return Occupancy(
            self.grid,
            now_s,
            dt,
            np.sum([o.sat for o in occs], axis=0),
            np.sum([o.slack for o in occs], axis=0),
        )

    def setpoint(self, now_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Reference (position_enu_m, velocity_enu_mps) along the current plan at now_s."""
        return self.plan.sample(max(now_s, float(self.plan.times_s[0])))

    def reached_goal(self, now_s: float) -> bool:
        if self.goal_enu_m is None:
            return False
        pos, _ = self.setpoint(now_s)
        return bool(np.linalg.norm(pos - self.goal_enu_m) <= self.settings.goal_tolerance_m)

    def status(self, now_s: float) -> dict[str, Any]:
        people = {}
        for pid, p in self.persons.items():
            entry: dict[str, Any] = {"lost": p.tracker.lost(now_s), **p.tracker.counts}
            entry.update(p.predictor.summary())
            people[pid] = entry
        return {
            "t": now_s,
            "plans": self.plans,
            "fallbacks": self.fallbacks,
            "last_fallback": self.last_fallback,
            "plan_kind": self.plan.kind,
            "max_marginal": self.plan.max_marginal,
            "sum_marginal": self.plan.sum_marginal,
            "people": people,
        }


def hold_plan(pos: NDArray[np.float64], t_s: float) -> Plan:
    """A plan that holds at ``pos`` (room frame ENU) from ``t_s`` on: the reference before the
    first replan, and the daemon's on a resumed link."""
    return Plan(
        times_s=np.array([t_s]),
        positions_enu_m=pos[None, :].copy(),
        velocities_enu_mps=np.zeros((1, 3)),
        max_marginal=0.0,
        sum_marginal=0.0,
        fallback=None,
        expansions=0,
        reached_goal=False,
        kind="hold",
    )


def lost_person_occupancy(
    grid: Grid,
    last_xy_m: NDArray[np.float64],
    unseen_s: float,
    now_s: float,
    dt_s: float,
    n_steps: int,
    speed_mps: float,
) -> Occupancy:
    """Everywhere a lost person could have walked: every cell within speed * (unseen + k dt) of
    her last position (plus a cell) holds mass 1, so any rectangle touching it is rejected."""
    xc, yc = grid.centers_m()
    d = np.hypot(xc - last_xy_m[0], yc - last_xy_m[1])
    radii = speed_mps * (unseen_s + dt_s * np.arange(n_steps + 1)) + grid.cell_m
    occ = (d[None, :, :] <= radii[:, None, None]).astype(np.float64)
    return Occupancy(grid, now_s, dt_s, summed_area(occ), np.zeros(n_steps + 1))
