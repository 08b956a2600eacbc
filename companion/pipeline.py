"""The pipeline core: pose samples in, setpoints out, with time passed in.

One object that the evaluation harness (lockstep, faster than real time) and the companion daemon
(real time) both drive:

    core = Pipeline(settings, room, goals_m, bound_m, robot_start_enu_m, robot_goal_enu_m)
    core.on_pose("h0", t_s, xy_m)      # whenever a pose arrives (validated upstream)
    core.step(now_s)                   # belief updates at a fixed rate, forecast + replan when due
    pos, vel = core.setpoint(now_s, 0.02)  # the reference now, its mean velocity over 20 ms

Per person: a constant-velocity Kalman filter (``tracker``), then the confidence-aware predictor
updated every ``predictor.dt_s`` from the filtered position (a period with no accepted sample only
runs the HMM time update).  Every ``replan_period_s`` each person's forecast is made from her
filtered position and covariance, the forecasts are summed (a union bound over people), and the
planner replans from the current *reference* state.  A person not seen for
``tracker.lost_after_s`` is treated as possibly anywhere she could have walked since: every cell
within ``lost_speed_mps * (now - last seen + tau)`` of her last position counts as occupied.  A
person faster than the model, or whose position std exceeds ``wide_start_m``, is forecast by
reach the same way; the core says each of these in words (``Pipeline.notes``; docs/predict.md,
"Edges").
"""

from __future__ import annotations

import copy
import math
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.grid import Grid, Room
from companion.nearfield import nearfield_grids, nearfield_sat
from companion.occupancy import Occupancy, summed_area
from companion.places import merge_places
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


ESCAPE_REACTIONS = ("widen", "land", "none")
SPLICE_CONTINUITY_M = 1e-6  # splice_plans: the new plan starts this close to the current one
SETPOINT_INTERVAL_S = 0.02  # the setpoint period: 50 Hz, as the daemon streams and wary eval steps
PRESETS = ("paper", "cautious")  # PipelineSettings.preset(name)
REACTION_KEYS = (
    "lost_person_forecasts", "lost_episodes", "overruns", "replans_skipped",
    "late_plans_adopted", "late_plans_discarded", "tracking_escapes", "widenings", "landings",
    "reinit_ghosts", "ghost_forecasts", "outside_room_forecasts", "outside_room_episodes",
    "too_fast_forecasts", "too_fast_episodes", "uncertain_forecasts", "uncertain_episodes",
)  # fmt: skip
NOTES_KEPT = 200  # the latest notes (Pipeline.notes) kept
TOO_FAST_CLEAR = 0.9  # a too-fast person is back within the model below this times speed_max


@dataclass(frozen=True)
class PipelineSettings:
    """The companion's settings; two named presets (``PRESETS``, ``preset = NAME`` in the
    daemon's ``[pipeline]`` table, ``wary eval --preset NAME``):

    * :meth:`paper` (the defaults): the paper's system with our predictor additions and the
      kinematic near-field over 1 s (0.5 m/s^2, 1 sigma): a person who sets off from a stand or
      turns is kept a second's reach away (docs/montecarlo.md, "The near-field by default");
    * :meth:`cautious`: the predictor's ``cautious`` preset, the near-field over 2 s
      (0.3 m/s^2, 1 sigma) and the planner's ``escape`` fallback.  It costs reached goals: the
      robot keeps about 0.9 m from a standing person, so a goal that close to where she stands
      is not reached while she stands there (docs/montecarlo.md)."""

    predictor: PredictorSettings = field(default_factory=PredictorSettings.paper)
    planner: PlannerSettings = field(default_factory=PlannerSettings.paper)
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    method: str = "infer"
    replan_period_s: float = 0.2
    lost_speed_mps: float = 1.5
    goal_tolerance_m: float = 0.051
    # faults (docs/faults.md): the tracking error observed from telemetry leaving the calibrated
    # box E, and late plans
    escape_reaction: str = "widen"  # widen | land | none (see Pipeline.observe_tracking)
    escape_tol_m: float = 0.002  # measured error beyond bound_m + this is an escape
    escape_widen_factor: float = 1.25  # widen the box to this times the largest observed error
    escape_land_factor: float = 3.0  # land once the observed error exceeds this times bound_m
    splice_tol_m: float = 1e-3  # a late plan is adopted only this close to the reference
    # plan from where the reference will be this much later (0 in the lockstep evaluation): the
    # daemon's plans reach the streamer 56-91 ms after their grid time (measured), so it plans
    # 0.15 s ahead and a plan that comes in by then takes over exactly where the reference is
    plan_ahead_s: float = 0.0
    reinit_ghost_s: float = 2.0  # after a track restart the old track stays a lost person this long
    # kinematic near-field (companion/nearfield.py): over the first nearfield_horizon_s she is
    # within a_max t^2/2 (+ n_sigma tracker std + a cell) of p + v t, mass 1; 0 disables it.
    # Defaults: 1 s, the time the drone needs to get out of her way (0.2 m sideways at 0.25 m/s
    # plus a replan), and 0.5 m/s^2, the middle of the generated walkers' 0.4-0.6 m/s^2 set-off
    # (tools/walkgen.py): without it the forecast of a person who sets off from a stand, or
    # turns, is a second late, and the drone had waited at P_th beside her (docs/montecarlo.md,
    # "The near-field by default").  The cautious preset: 2 s, 0.3 m/s^2
    nearfield_horizon_s: float = 1.0
    nearfield_accel_mps2: float = 0.5
    nearfield_n_sigma: float = 1.0
    # the mass of a near-field cell, as a multiple of the planner's p_th: > 1, so that a plan
    # touching one is rejected exactly as at mass 1 (the search and the hold decide the same),
    # but small enough that when every motion touches her reach, the min-risk fallback's
    # largest marginal is her forecast's, not a count of reachable cells: it leaves the way she
    # is predicted to walk instead of trading cells of where she could be (docs/montecarlo.md,
    # seed 63: 8 violating flights at mass 1, 5 at 2 p_th, none new).  None: mass 1
    nearfield_mass_p_th: float | None = 2.0
    # a track whose position is this uncertain (largest std, m) is forecast by reach, not by the
    # model: a fresh track coasting on repeated mocap samples (its velocity std is 1 m/s), or a
    # dropout.  The model's forecast from so wide a start costs 40-80 ms (every cell of the room
    # in every hypothesis' window) and already blocks the planner round her; the reach disc is
    # its support at mass 1 (docs/predict.md, "Edges")
    wide_start_m: float = 0.2

    def __post_init__(self) -> None:
        parse_method(self.method)
        if not (math.isfinite(self.replan_period_s) and self.replan_period_s > 0):
            raise ValueError(f"replan_period_s must be positive, got {self.replan_period_s}")
        if self.escape_reaction not in ESCAPE_REACTIONS:
            raise ValueError(
                f"escape_reaction must be one of {', '.join(ESCAPE_REACTIONS)}, "
                f"got {self.escape_reaction!r}"
            )
        m = self.nearfield_mass_p_th
        if m is not None and not (math.isfinite(m) and m > 1.0):
            raise ValueError(f"nearfield_mass_p_th must be above 1 (or None), got {m}")
        for name in ("escape_tol_m", "splice_tol_m", "reinit_ghost_s", "nearfield_horizon_s",
                     "nearfield_accel_mps2", "nearfield_n_sigma", "wide_start_m",
                     "plan_ahead_s"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if not (math.isfinite(self.escape_widen_factor) and self.escape_widen_factor >= 1):
            raise ValueError(f"escape_widen_factor must be >= 1, got {self.escape_widen_factor}")
        if not (math.isfinite(self.escape_land_factor) and self.escape_land_factor >= 1):
            raise ValueError(f"escape_land_factor must be >= 1, got {self.escape_land_factor}")

    @staticmethod
    def paper() -> PipelineSettings:
        """The defaults: the paper predictor preset and the 1 s near-field (``--preset paper``)."""
        return PipelineSettings()

    @staticmethod
    def cautious() -> PipelineSettings:
        """The preset the Monte-Carlo claim holds for at N = 1000 held out (class docstring).

        The escape fallback ranks motions first by how long they keep every marginal under
        P_th; with the near-field's mass-1 cells filling the window's end, minimax flipped its
        dodge's side as her velocity estimate turned (docs/montecarlo.md)."""
        return PipelineSettings(
            predictor=PredictorSettings.cautious(),
            planner=replace(PlannerSettings.paper(), fallback="escape"),
            nearfield_horizon_s=2.0,
            nearfield_accel_mps2=0.3,
            nearfield_n_sigma=1.0,
        )

    @staticmethod
    def preset(name: str) -> PipelineSettings:
        """``paper`` or ``cautious``; anything else is an error naming both."""
        if name not in PRESETS:
            raise ValueError(f"unknown pipeline preset {name!r} (one of {', '.join(PRESETS)})")
        return PipelineSettings.paper() if name == "paper" else PipelineSettings.cautious()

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
        self.was_lost = False  # lost at the last replan (to count lost episodes)
        # after a track restart: the old track (no more measurements) and until when it is kept
        self.ghost: tuple[PersonTracker, float] | None = None
        self.outside = False  # outside the room at the last replan (docs/predict.md, "Edges")
        self.too_fast = False  # faster than the model's speed_max: forecast by reach alone
        self.uncertain = False  # her position std above wide_start_m: forecast by reach alone


def _recent() -> deque[float]:
    return deque(maxlen=20_000)  # a daemon runs for hours: keep the latest samples only


@dataclass
class Timings:
    """Wall-clock cost of the core's work (the latest 20 000 samples of each)."""

    forecast_ms: deque[float] = field(default_factory=_recent)
    plan_ms: deque[float] = field(default_factory=_recent)
    belief_ms: deque[float] = field(default_factory=_recent)
    # the forecast's CPU time in this thread (time.thread_time): on a machine shared with other
    # jobs its wall time also counts their share of the cores, this does not
    forecast_cpu_ms: deque[float] = field(default_factory=_recent)

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for name in ("forecast_ms", "plan_ms", "belief_ms", "forecast_cpu_ms"):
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
        places_m: ArrayLike = (),
    ) -> None:
        """``places_m``: places learned in earlier flights (``companion.places_file``); every
        person's belief starts with them (``Predictor``)."""
        self.settings = settings
        self.room = room
        self.goals_m = np.atleast_2d(np.asarray(goals_m, dtype=np.float64))
        self.start_places_m = np.asarray(places_m, dtype=np.float64).reshape(-1, 2)
        self.bound_m = np.asarray(bound_m, dtype=np.float64).reshape(3)
        self._pred_settings = settings.predictor_for_method()
        self.grid = Grid.over_room(room, self._pred_settings.cell_m)
        self.planner = Planner(settings.planner, room, self.bound_m)
        start = np.asarray(robot_start_enu_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(start)):
            raise ValueError("robot start must be finite")
        self.goal_enu_m: NDArray[np.float64] | None = None
        self.landing_since_s: float | None = None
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
        # reactions to faults (docs/faults.md), counted for the metrics
        self.reactions: dict[str, int] = dict.fromkeys(REACTION_KEYS, 0)
        self.pending: tuple[Plan, float, Occupancy] | None = None  # a late plan, when it is due
        self._overdue = False  # a replan fell due while the planner was busy
        self._latencies_s: deque[float] = deque(maxlen=5)  # of the latest plans (0: on time)
        self._computed_s = t0_s  # when the pending plan was started
        self.effective_bound_m = self.bound_m.copy()  # the planner's box (widened on escapes)
        self.max_observed_error_m = np.zeros(3)
        self.guarantee_holds = True  # False once the observed tracking error has left E
        self._outside = False
        self.final_descent = False  # straight down to the floor, no more replans
        # what the core did at the edges of its model, in words (a person lost, outside the room,
        # too fast, and back): the latest NOTES_KEPT as (t_s, text); notes_total counts them all,
        # so a reader that remembers the count it has seen takes only the new ones
        self.notes: deque[tuple[float, str]] = deque(maxlen=NOTES_KEPT)
        self.notes_total = 0

    def note(self, t_s: float, text: str) -> None:
        """One line for the log (the daemon says it; the evaluation keeps it in its metrics)."""
        self.notes.append((t_s, text))
        self.notes_total += 1

    def notes_since(self, seen: int) -> list[tuple[float, str]]:
        """The notes after the first ``seen`` (at most the NOTES_KEPT latest)."""
        new = self.notes_total - seen
        return list(self.notes)[-new:] if new > 0 else []

    def places_m(self) -> NDArray[np.float64]:
        """The places known now (n, 2): those it started with, then every person's, the newest
        last, one per ``standing_goal_radius_m`` (a later one replaces an earlier one there)."""
        seen = [
            *self.start_places_m,
            *(q for p in self.persons.values() for q in p.predictor.places_m),
        ]
        return merge_places(seen, self._pred_settings.standing_goal_radius_m)

    # -- inputs ---------------------------------------------------------------------------------
    def set_goal(self, goal_enu_m: ArrayLike) -> None:
        """A new goal for the robot (replans at the next step); ignored once landing."""
        if self.landing_since_s is not None:
            return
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
            pred = Predictor(
                self._pred_settings, self.room, self.goals_m, grid=self.grid,
                places_m=self.start_places_m,
            )  # fmt: skip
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
        tr = p.tracker
        # a restart is imminent: keep the old track (rare, so the copy is cheap on average)
        old = (
            copy.deepcopy(tr)
            if tr.kf is not None and tr.consecutive_rejects >= tr.settings.reinit_after - 1
            else None
        )
        verdict = tr.update(t_s, xy)
        if verdict in ("accepted", "reinit"):
            p.fresh = True
            if verdict == "reinit":
                p.predictor.reset_track()
                if old is not None and self.settings.reinit_ghost_s > 0:
                    # the track jumped: either she really is there, or the mocap confused her
                    # with someone else (an identity swap).  Until that is settled the old track
                    # stays in the forecast as a person no longer seen (a ghost)
                    p.ghost = (old, t_s + self.settings.reinit_ghost_s)
                    self.reactions["reinit_ghosts"] += 1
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
                p.predictor.observe(t, xy, update_speed=not p.too_fast)
                p.fresh = False
            else:
                p.predictor.coast(t)
            self.timings.belief_ms.append(1e3 * (time.perf_counter() - t0))
            p.next_tick_s = t + dt

    # -- the loop body --------------------------------------------------------------------------
    def step(self, now_s: float, plan_latency_s: float = 0.0) -> bool:
        """Belief ticks due by now_s; then forecast and replan if due.  True if a new plan was
        adopted.

        ``plan_latency_s`` models a slow planner where computation does not advance time (the
        lockstep evaluation's overrun fault, docs/faults.md): the plan started now becomes
        available only at now + plan_latency_s.  Meanwhile the current plan is kept and no other
        replan starts (one planner); each replan that falls due then is skipped (counted), and
        the next starts as soon as the late one is in.  A late plan is adopted only if it agrees
        with the reference where the reference is then (within ``splice_tol_m``; both started
        from the same reference state, so they agree when the new plan continues the old one);
        one that would make the reference jump is discarded - a jump is outside the planner's
        kinematic model p_ref' = v_ref, |v_ref| <= speed, so outside the tracking certificate -
        and a replan starts at once.  A plan later than ``replan_period_s`` is an overrun.
        """
        if not math.isfinite(now_s):
            raise ValueError("time must be finite")
        if not (math.isfinite(plan_latency_s) and plan_latency_s >= 0):
            raise ValueError(f"plan_latency_s must be finite and >= 0, got {plan_latency_s}")
        for p in self.persons.values():
            self._ticks(p, now_s)
        adopted = False
        period = self.settings.replan_period_s
        if self.pending is not None:
            if now_s < self.pending[1] - 1e-9:  # the planner is still busy
                if self.next_replan_s == -math.inf:
                    # a replan at once was asked for (a new goal, a widening): it stays asked
                    # for and starts as soon as the late plan is in (-inf + period is -inf)
                    self._overdue = True
                else:
                    while now_s >= self.next_replan_s - 1e-9:
                        self.reactions["replans_skipped"] += 1
                        self.next_replan_s += period
                        self._overdue = True
                return False
            adopted = self._adopt_late(now_s)
            if self._overdue:
                self.next_replan_s = min(self.next_replan_s, now_s)
                self._overdue = False
        if self.final_descent:
            return adopted
        if self.landing_since_s is not None and self.reached_goal(now_s):
            # over the landing spot, low: the last bit straight down to the floor
            pos, _ = self.setpoint(now_s)
            self.plan = land_plan(pos, now_s, self.settings.planner.speed_mps, self.room.z_min_m)
            self.final_descent = True
            return True
        # 1 ns tolerance, as the belief ticks: k * dt_control + period must not miss a step
        if now_s < self.next_replan_s - 1e-9 or self.goal_enu_m is None:
            return adopted
        self.next_replan_s = now_s + period
        for pid, p in self.persons.items():  # the edges (counted; forecast() applies them)
            lost = p.tracker.kf is not None and p.tracker.lost(now_s)
            if lost:
                self._edge_episode(
                    "lost_person_forecasts", "lost_episodes", p.was_lost, now_s,
                    f"{pid} lost: no pose accepted for {_unseen_s(p.tracker, now_s):.1f} s; "
                    "counted as anywhere she could have walked since, at "
                    f"{self.settings.lost_speed_mps:g} m/s",
                )  # fmt: skip
            elif p.was_lost and p.tracker.kf is not None:
                self.note(now_s, f"{pid} tracked again")
            p.was_lost = lost
            if p.tracker.kf is not None and not lost:
                self._edge_states(pid, p, now_s)
            if p.ghost is not None and now_s >= p.ghost[1]:
                p.ghost = None
            if p.ghost is not None:
                self.reactions["ghost_forecasts"] += 1
        t0, c0 = time.perf_counter(), time.thread_time()
        occ = self.forecast(now_s)
        t1, c1 = time.perf_counter(), time.thread_time()
        # plan from where the reference will be when the plan is expected in: the largest latency
        # of the latest plans (0 while the planner is on time: the lockstep's instant plan)
        ahead_s = max(self.settings.plan_ahead_s, max(self._latencies_s, default=0.0))
        t_start = max(now_s + ahead_s, float(self.plan.times_s[0]))
        start, _ = self.plan.sample(t_start)
        if not self._box_fits(start, self.effective_bound_m):  # only after a widening
            self.land(now_s)
            return True
        plan = self.planner.plan(occ, start, self.goal_enu_m, t_start)
        t2 = time.perf_counter()
        self.timings.forecast_ms.append(1e3 * (t1 - t0))
        self.timings.forecast_cpu_ms.append(1e3 * (c1 - c0))
        self.timings.plan_ms.append(1e3 * (t2 - t1))
        if plan_latency_s > 0:
            self.pending = (plan, now_s + plan_latency_s, occ)
            if plan_latency_s > period + 1e-9:
                self.reactions["overruns"] += 1
            self._computed_s = now_s
            return adopted
        self._latencies_s.append(0.0)
        self._adopt(splice_plans(self.plan, plan, now_s), occ)
        return True

    def adopt_flown(self, plan: Plan) -> None:
        """The reference actually flown is ``plan`` (the daemon discarded a late plan of ours,
        whose start the vehicle had passed): carry on from it, and replan at the next step."""
        if plan.times_s.size == 0 or not np.all(np.isfinite(plan.positions_enu_m)):
            raise ValueError("adopt_flown needs a plan with finite knots")
        self.plan = plan
        self.pending = None
        self.next_replan_s = -math.inf

    def _adopt(self, plan: Plan, occ: Occupancy) -> None:
        self.plan = plan
        self.plans += 1
        if plan.fallback is not None:
            self.fallbacks += 1
            self.last_fallback = plan.fallback
        self.last_occupancy = occ

    def _adopt_late(self, now_s: float) -> bool:
        assert self.pending is not None
        plan, _, occ = self.pending
        self.pending = None
        self._latencies_s.append(now_s - self._computed_s)
        if float(plan.times_s[0]) >= now_s - 1e-9:  # planned ahead far enough: continuous
            self._adopt(splice_plans(self.plan, plan, now_s), occ)
            self.reactions["late_plans_adopted"] += 1
            return True
        new_pos, _ = plan.sample(now_s)
        cur_pos, _ = self.setpoint(now_s)
        if float(np.max(np.abs(new_pos - cur_pos))) <= self.settings.splice_tol_m:
            self._adopt(plan, occ)
            self.reactions["late_plans_adopted"] += 1
            return True
        self.reactions["late_plans_discarded"] += 1
        self.next_replan_s = min(self.next_replan_s, now_s)  # replan at once from here
        return False

    def observe_tracking(
        self, t_s: float, robot_enu_m: ArrayLike, reference_enu_m: ArrayLike
    ) -> str | None:
        """The vehicle's measured position (telemetry) and the reference it was tracking then.

        FaSTrack's certificate (docs/calibration.md) says |p - p_ref| <= bound_m per axis as long
        as the disturbance stays within the calibrated bound.  An error beyond bound_m +
        ``escape_tol_m`` proves the disturbance exceeds it: the guarantee no longer holds
        (``guarantee_holds`` turns False for the rest of the flight; each exit from the box is a
        counted escape).  The reaction (``escape_reaction``):

        - ``widen`` (default): the planner's box becomes ``escape_widen_factor`` times the largest
          error observed (per axis, never shrinking), and it replans at once from the reference,
          so that Prop. 1's rectangle (l + E) covers the error the vehicle really has; each
          growth is a counted widening.  Once the error exceeds ``escape_land_factor`` times
          bound_m the wind is too strong to plan round: land;
        - ``land``: land at the first escape;
        - ``none``: count only.

        Landing: the reference descends at the planner's speed straight down to the floor from
        where it is; no more replans.  Returns "escape", "widen", "land" or None (what was done).
        """
        pos = np.asarray(robot_enu_m, dtype=np.float64).reshape(3)
        ref = np.asarray(reference_enu_m, dtype=np.float64).reshape(3)
        if not (math.isfinite(t_s) and np.all(np.isfinite(pos)) and np.all(np.isfinite(ref))):
            raise ValueError("observe_tracking: time and positions must be finite")
        err = np.abs(pos - ref)
        np.maximum(self.max_observed_error_m, err, out=self.max_observed_error_m)
        if self.landing_since_s is not None:
            return None
        s = self.settings
        outside = bool(np.any(err > self.bound_m + s.escape_tol_m))
        out: str | None = None
        if outside and not self._outside:
            self.reactions["tracking_escapes"] += 1
            self.guarantee_holds = False
            out = "escape"
        self._outside = outside
        if not outside or s.escape_reaction == "none":
            return out
        if s.escape_reaction == "land" or np.any(err > s.escape_land_factor * self.bound_m):
            self.land(t_s)
            return "land"
        if np.any(err > self.effective_bound_m + s.escape_tol_m):
            wider = np.maximum(self.effective_bound_m, s.escape_widen_factor * err)
            ref_now, _ = self.setpoint(t_s)
            if not (self._box_fits(ref_now, wider) and self._box_fits(self.goal_enu_m, wider)):
                self.land(t_s)  # the mission does not fit the room with the wider box
                return "land"
            self.effective_bound_m = wider
            self.planner = Planner(s.planner, self.room, self.effective_bound_m)
            self.reactions["widenings"] += 1
            self.next_replan_s = -math.inf
            return "widen"
        return out

    def _edge_states(self, pid: str, p: _Person, now_s: float) -> None:
        """Count and say when a tracked person is outside the room, faster than the model, or
        uncertain (position std above ``wide_start_m``), and when she is back.

        Outside the room (her filtered position; real mocap puts a person a few cm past a wall
        line): her forecast starts from the grid's nearest edge cells and every forecast
        rectangle past the edge is answered by them (``Occupancy.cell_range``), so her mass is
        kept and counted; back inside once 2 cm in.  Faster than the predictor's
        ``speed_max_mps`` (her filtered speed): the model cannot forecast her (its speed estimate
        is held at that maximum, so its support ends short of her); her forecast is then every
        cell she could reach at her own speed (``_track_occupancy``), until her speed is known
        to be below ``TOO_FAST_CLEAR`` times the maximum (speed + 2 sigma of the filter)."""
        xy, _ = p.tracker.estimate(now_s)
        r = self.room
        x, y = float(xy[0]), float(xy[1])
        past_m = max(r.x_min_m - x, x - r.x_max_m, r.y_min_m - y, y - r.y_max_m)
        if past_m > 0:
            self._edge_episode(
                "outside_room_forecasts", "outside_room_episodes", p.outside, now_s,
                f"{pid} is {100 * past_m:.0f} cm outside the room at ({x:.2f}, {y:.2f}) m: "
                "forecast from the grid's nearest edge, her mass counted there",
            )  # fmt: skip
            p.outside = True
        elif p.outside and past_m <= -0.02:
            p.outside = False
            self.note(now_s, f"{pid} back inside the room at ({x:.2f}, {y:.2f}) m")
        v_max = self._pred_settings.speed_max_mps
        speed = float(np.hypot(*p.tracker.velocity()))
        if speed > v_max:
            if not p.too_fast:
                self.reactions["too_fast_episodes"] += 1
                self.note(now_s, f"{pid} moves at {speed:.2f} m/s, faster than the model's "
                          f"speed_max {v_max:g} m/s: counted as anywhere she can reach at "
                          f"{self._reach_speed(speed):.2f} m/s")  # fmt: skip
            p.too_fast = True
        elif p.too_fast and speed + 2.0 * _speed_std(p.tracker) <= TOO_FAST_CLEAR * v_max:
            # known to be slower: a restarted track's speed is unknown (std 1 m/s) until it has
            # seen her move, and the runner it lost is not taken for a person standing still
            p.too_fast = False
            self.note(now_s, f"{pid} back within the model's speed ({speed:.2f} m/s)")
        if p.too_fast:
            self.reactions["too_fast_forecasts"] += 1
        sigma_m = _pos_std(p.tracker, now_s)
        if sigma_m > self.settings.wide_start_m:
            self._edge_episode(
                "uncertain_forecasts", "uncertain_episodes", p.uncertain, now_s,
                f"{pid}'s position is uncertain (std {100 * sigma_m:.0f} cm, "
                f"{_unseen_s(p.tracker, now_s):.1f} s since a pose was accepted): counted as "
                "anywhere her forecast could reach from within 4 std, and she could have "
                "walked since at the lost speed",
            )  # fmt: skip
            p.uncertain = True
        elif p.uncertain:
            p.uncertain = False
            self.note(now_s, f"{pid}'s position is known again (std {100 * sigma_m:.0f} cm)")

    def _edge_episode(
        self, forecasts: str, episodes: str, ongoing: bool, now_s: float, text: str
    ) -> None:
        """One replan in an edge state: counted in ``forecasts``; a new episode (``ongoing``
        False) is also counted in ``episodes`` and said in words (``notes``)."""
        self.reactions[forecasts] += 1
        if not ongoing:
            self.reactions[episodes] += 1
            self.note(now_s, text)

    def _reach_speed(self, speed_mps: float) -> float:
        """The speed of a too-fast person's reach disc: hers with the forecast's margin."""
        return max(
            self.settings.lost_speed_mps, speed_mps * self._pred_settings.forecast_speed_margin
        )

    def _box_fits(self, center: NDArray[np.float64] | None, half_m: NDArray[np.float64]) -> bool:
        """The box center +- half_m inside the room (the planner's condition on start and goal)."""
        if center is None:
            return True
        r = self.room
        lo = np.array([r.x_min_m, r.y_min_m, r.z_min_m]) - 1e-9
        hi = np.array([r.x_max_m, r.y_max_m, r.z_max_m]) + 1e-9
        return bool(np.all(center - half_m >= lo) and np.all(center + half_m <= hi))

    def land(self, t_s: float) -> None:
        """Land below where the reference is now, still planning round people: the goal becomes
        that point as low as the planner's box allows (z_min_m + box), so the descent is a plan
        like any other (the planner holds aloft while the spot is not safe to hold); once the
        reference is there, the last bit straight down to the floor (``land_plan``) and no more
        replans.  If that low goal does not fit the box, straight down from here."""
        if self.landing_since_s is not None:
            return
        self.landing_since_s = t_s
        self.reactions["landings"] += 1
        self.pending = None
        pos, _ = self.setpoint(t_s)
        low = pos.copy()
        low[2] = self.room.z_min_m + self.effective_bound_m[2] + 1e-6
        if low[2] < pos[2] and self._box_fits(low, self.effective_bound_m):
            self.goal_enu_m = low
            self.next_replan_s = -math.inf
            return
        self.plan = land_plan(pos, t_s, self.settings.planner.speed_mps, self.room.z_min_m)
        self.final_descent = True

    def _reach(self, p: _Person, tracker: PersonTracker, now_s: float) -> str | None:
        """Why this track of hers is forecast by a reach disc instead of the model (None: it
        is not): "lost", "too_fast" (faster than the model: her track's hysteresis state, an
        old track's own speed) or "uncertain" (position std above ``wide_start_m``)."""
        if tracker.kf is None or tracker.lost(now_s):
            return "lost"
        if tracker is p.tracker:
            fast = p.too_fast
        else:
            fast = float(np.hypot(*tracker.velocity())) > self._pred_settings.speed_max_mps
        if fast:
            return "too_fast"
        if _pos_std(tracker, now_s) > self.settings.wide_start_m:
            return "uncertain"
        return None

    def _by_reach(self, p: _Person, now_s: float) -> bool:
        """Every track of hers is forecast by a reach disc, none by the model (her track and,
        after a restart, the old one while it is kept)."""
        tracks = [p.tracker]
        if p.ghost is not None and now_s < p.ghost[1]:
            tracks.append(p.ghost[0])
        return all(self._reach(p, tr, now_s) is not None for tr in tracks)

    def forecast_clock(self, now_s: float | None = None) -> tuple[float, int]:
        """One forecast clock for everyone: the shortest step among the people (in the
        predictor's "cell" mode that is the fastest walker's), so their forecasts add up.

        With ``now_s``, people forecast by reach alone (lost, or faster than the model) do not
        set it: their discs are drawn on any clock, and a runner's speed estimate (held at the
        model's maximum) would otherwise give everyone's forecast 4-8 times the steps (176 in
        the paper preset, 320 in the cautious one: 0.1-0.5 s per forecast, a stall)."""
        s = self._pred_settings
        clocks = [
            p.predictor.forecast_clock()
            for p in self.persons.values()
            if now_s is None or not self._by_reach(p, now_s)
        ]
        if not clocks:
            return s.dt_s, s.n_steps
        dt = min(c[0] for c in clocks)
        return dt, max(1, math.ceil(s.horizon_s / dt - 1e-9))

    def forecast(self, now_s: float) -> Occupancy:
        """The summed forecast of everyone in the room (union bound), from now_s."""
        dt, n = self.forecast_clock(now_s)
        occs = []
        for p in self.persons.values():
            if p.tracker.kf is None:
                continue
            occs.append(self._track_occupancy(p, p.tracker, now_s, dt, n))
            if p.ghost is not None and now_s < p.ghost[1]:
                occs.append(self._track_occupancy(p, p.ghost[0], now_s, dt, n))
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

    def _track_occupancy(
        self, p: _Person, tracker: PersonTracker, now_s: float, dt: float, n: int
    ) -> Occupancy:
        """One track's forecast: from its filtered position and covariance, or, once it is lost,
        everywhere she could have walked since it last saw her (``lost_person_occupancy``)."""
        if tracker.lost(now_s):
            assert tracker.last_accept_s is not None
            xy, _ = tracker.estimate(tracker.last_accept_s)
            return lost_person_occupancy(
                self.grid,
                xy,
                now_s - tracker.last_accept_s,
                now_s,
                dt,
                n,
                self.settings.lost_speed_mps,
            )  # fmt: skip
        xy, cov = tracker.estimate(now_s)
        sigma_m = math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov).max())))
        why = self._reach(p, tracker, now_s)
        if why == "too_fast":
            # beyond the model: everywhere she can reach at her speed (a superset of what the
            # model's forecast, walking at most speed_max, could cover), plus her uncertainty
            reach = self._reach_speed(float(np.hypot(*tracker.velocity())))
            occ = lost_person_occupancy(self.grid, xy, 3.0 * sigma_m / reach, now_s, dt, n, reach)
        elif why == "uncertain":
            # the model's own support at mass 1: its start box (start_gaussian: 4 std + a cell
            # either side, inside the circle of sqrt(2) times that) and a step at the forecast's
            # speed, which the stencils' interpolation spreads up to a cell on each axis: sqrt(2)
            # cells per step along a diagonal (one cell per step left a diagonal rim uncovered)
            reach = (
                math.sqrt(2.0)
                * p.predictor.speed.forecast_mps
                * self._pred_settings.forecast_speed_margin
            )
            box_m = math.sqrt(2.0) * (4.0 * sigma_m + self.grid.cell_m)
            occ = self._uncertain_occupancy(tracker, xy, box_m, reach, now_s, dt, n)
        else:
            occ = p.predictor.forecast(now_s, xy, cov_m2=cov, clock=(dt, n))
        st = self.settings
        if st.nearfield_horizon_s <= 0 or tracker.kf is None:
            return occ
        vel_cov = np.asarray(tracker.kf.P)[np.ix_([1, 3], [1, 3])]
        nf = nearfield_sat(
            self.grid, xy, tracker.velocity(), cov, vel_cov, dt, occ.n_steps,
            st.nearfield_horizon_s, st.nearfield_accel_mps2, st.nearfield_n_sigma,
        )  # fmt: skip
        if st.nearfield_mass_p_th is not None:
            nf = nf * (st.nearfield_mass_p_th * st.planner.p_th)
        sat = occ.sat.copy()
        sat[: nf.shape[0]] += nf  # union bound: the masses add (the near-field's steps only)
        return replace(occ, sat=sat)

    def _uncertain_occupancy(
        self,
        tracker: PersonTracker,
        xy_m: NDArray[np.float64],
        box_m: float,
        reach_mps: float,
        now_s: float,
        dt: float,
        n: int,
    ) -> Occupancy:
        """An uncertain track's forecast: the cells in both of two discs that each hold her.

        The model's support (radius ``box_m + reach t_k`` round her filtered position) and the
        lost person's reach (radius ``lost_speed (unseen + t_k) + cell`` round her last accepted
        position, ``lost_person_occupancy``) are each a superset of where she can be, so their
        intersection is too.  Alone, the first was the larger for the first second after the
        poses stop: the agile filter's position std grows as q t^3 / 3 (26 cm after 0.4 s, a
        1.5 m disc at once), so a person 0.4 s unseen blocked the room ahead of a person lost
        for a second (recorded: the study's mocap freezes as she arrives, docs/recorded.md)."""
        radii_u = box_m + reach_mps * dt * np.arange(n + 1)
        inside = nearfield_grids(self.grid, xy_m, np.zeros(2), radii_u, dt)
        seen = tracker.last_accept_s
        if seen is not None:
            last_xy, _ = tracker.estimate(seen)
            unseen_s = max(0.0, now_s - seen)
            radii_l = self.settings.lost_speed_mps * (unseen_s + dt * np.arange(n + 1))
            lost = nearfield_grids(self.grid, last_xy, np.zeros(2), radii_l + self.grid.cell_m, dt)
            inside = np.minimum(inside, lost)
        return Occupancy(self.grid, now_s, dt, summed_area(inside), np.zeros(n + 1))

    def setpoint(
        self, now_s: float, interval_s: float = SETPOINT_INTERVAL_S
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The setpoint for the vehicle at now_s: (position_enu_m, velocity_enu_mps), the
        reference along the current plan at now_s and its mean velocity over the next
        ``interval_s``, the setpoint period (``Plan.setpoint``: the vehicle's reference, moved on
        at that velocity, meets the next setpoint whatever the plan's knots).

        The velocity is checked against the planner's per-axis speed, the kinematic model the
        tracking certificate covers; a plan that breaks it raises (a bug, never clipped)."""
        pos, vel = self.plan.setpoint(max(now_s, float(self.plan.times_s[0])), interval_s)
        speed_mps = self.settings.planner.speed_mps
        if np.any(np.abs(vel) > speed_mps * (1 + 1e-6)):  # the planner's own tolerance
            raise AssertionError(
                f"pipeline invariant: setpoint velocity {vel.tolist()} m/s at t = {now_s} s "
                f"exceeds the planner's {speed_mps} m/s per axis (plan {self.plan.kind!r})"
            )
        return pos, vel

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
            "guarantee_holds": self.guarantee_holds,
            "effective_bound_m": self.effective_bound_m.tolist(),
            "reactions": dict(self.reactions),
            "places_m": self.places_m().tolist(),
        }


def _unseen_s(tracker: PersonTracker, now_s: float) -> float:
    """Seconds since the tracker last accepted a pose (0 if it never has)."""
    seen = tracker.last_accept_s
    return now_s - (seen if seen is not None else now_s)


def _pos_std(tracker: PersonTracker, now_s: float) -> float:
    """The filter's position standard deviation at now_s (largest axis), m."""
    _, cov = tracker.estimate(now_s)
    return math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov).max())))


def _speed_std(tracker: PersonTracker) -> float:
    """The filter's velocity standard deviation (largest axis), m/s."""
    assert tracker.kf is not None
    vel_cov = np.asarray(tracker.kf.P)[np.ix_([1, 3], [1, 3])]
    return math.sqrt(max(0.0, float(np.linalg.eigvalsh(vel_cov).max())))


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


def splice_plans(current: Plan, new: Plan, now_s: float) -> Plan:
    """``new`` as it takes over from ``current`` at now_s: if it starts later (planned ahead, from
    where ``current`` is at its start), ``current`` from now_s to that start, then ``new``; the
    reference stays continuous.  A plan starting by now_s is returned as it is.

    Each spliced segment's velocity is its own (Delta p / Delta t to the next knot), as the
    planner's: ``current``'s velocity sampled at a knot would be the segment's before a knot of
    ``current`` that lies within 1 ns after it (dropped as a duplicate).  ``new`` must start where
    ``current`` is then (within ``SPLICE_CONTINUITY_M``), else ValueError: a jump there would be
    outside the planner's kinematic model."""
    t_new = float(new.times_s[0])
    if t_new <= now_s + 1e-9:
        return new
    ts = current.times_s
    inner = ts[(ts > now_s + 1e-9) & (ts < t_new - 1e-9)]
    knots = np.concatenate([[now_s], inner])
    pos = np.array([current.sample(max(t, float(ts[0])))[0] for t in knots])
    gap_m = float(np.max(np.abs(current.sample(t_new)[0] - new.positions_enu_m[0])))
    if gap_m > SPLICE_CONTINUITY_M:
        raise ValueError(
            f"splice at {now_s} s: the new plan starts {gap_m} m from where the current one is at "
            f"its start ({t_new} s)"
        )
    ends_m = np.concatenate([pos[1:], new.positions_enu_m[:1]])
    ends_s = np.concatenate([knots[1:], [t_new]])
    vel = (ends_m - pos) / (ends_s - knots)[:, None]
    return replace(
        new,
        times_s=np.concatenate([knots, new.times_s]),
        positions_enu_m=np.concatenate([pos, new.positions_enu_m]),
        velocities_enu_mps=np.concatenate([vel, new.velocities_enu_mps]),
    )


def land_plan(
    pos_enu_m: NDArray[np.float64], t_s: float, speed_mps: float, floor_z_m: float
) -> Plan:
    """Straight down from ``pos_enu_m`` at ``speed_mps`` to ``floor_z_m``, then stay there."""
    pos = np.asarray(pos_enu_m, dtype=np.float64).reshape(3)
    if not (math.isfinite(speed_mps) and speed_mps > 0):
        raise ValueError(f"landing speed must be positive, got {speed_mps}")
    drop_m = max(0.0, float(pos[2]) - floor_z_m)
    end = pos.copy()
    end[2] = min(float(pos[2]), floor_z_m)
    dur_s = drop_m / speed_mps
    hold = replace(hold_plan(end, t_s), kind="land")
    if dur_s <= 0:
        return hold
    return replace(
        hold,
        times_s=np.array([t_s, t_s + dur_s]),
        positions_enu_m=np.stack([pos, end]),
        velocities_enu_mps=np.array([[0.0, 0.0, -speed_mps], [0.0, 0.0, 0.0]]),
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
    radii = np.asarray(
        speed_mps * (unseen_s + dt_s * np.arange(n_steps + 1)) + grid.cell_m, dtype=np.float64
    )
    occ = nearfield_grids(grid, last_xy_m, np.zeros(2), radii, dt_s)  # discs round her last fix
    return Occupancy(grid, now_s, dt_s, summed_area(occ), np.zeros(n_steps + 1))
