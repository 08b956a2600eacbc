"""The safety claim as statistics: ``wary eval --monte-carlo N`` (issue 7, item 1).

N randomised closed-loop flights (``tools.evaluate.run_one``: the pipeline core that flies, the
SITL's 6D dynamics and FaSTrack controller), each drawn from its own seed, then two counts:

* **violation runs**: flights with at least one 20 ms control step with the robot's true position
  inside the keep-out square of side l round the person's true position (``violations > 0``);
* **tracking escapes**: flights in which the true tracking error left the certified box E on any
  axis (``max_tracking_error_m[a] > bound_m[a] (1 + ESCAPE_RTOL)``: an error within 1e-9 of
  its bound is on it, floating-point rounding).  The disturbances drawn stay within the
  calibrated bound, so the certificate says this count is zero.

The violation fraction is reported with its exact two-sided 95 % Clopper-Pearson interval
(:func:`clopper_pearson`) next to P_th; the claim checked is ``upper95 <= P_th``.

What one trial draws (:func:`draw_trial`; every range is in :class:`MonteCarloSettings`):

* the walk: a kind uniformly among straight, detour, triangle, turn-away and stop-go (two straight
  legs with a stand between them), its points uniformly in the room shrunk by
  ``person_margin_m``, legs at least ``min_person_leg_m`` long; the walker's trip speed uniform in
  ``speed_range_mps``; a stand at the start and at the end (``dwell_range_s``); the detour's
  obstacle (centre along the line, radius), the turn-away's turn (back/left/right, when), the
  triangle's and stop-go's pauses.  The walker's gait (sway, wander, speed fluctuation, ramp-up)
  is ``tools.walkgen``'s own draw;
* what the robot knows: with probability ``p_known_goal`` the points she walks towards are its
  known goals (the model is complete), otherwise one decoy point she never goes to (her real
  goal is unmodelled; the predictor's heading hypothesis is all it has), as in the paper's
  environments;
* the robot: start and goal uniformly in the room shrunk by ``robot_margin_m`` (its tracking box
  must fit inside the room), altitude uniform in ``robot_z_range_m``, start and goal at least
  ``min_robot_leg_m`` apart, the start at least ``start_clearance_m`` from her start (it does not
  begin next to her) and the goal outside her keep-out at t = 0 (Chebyshev distance above
  l/2 + E); it sets off at t = 0;
* the disturbance: none, gusts of a random scale within the calibrated bound and a random period,
  or the tracking game's optimal adversary at the bound (``disturbance_weights``);
* the simulation seed (gusts, the harness's standing-person jitter).

The kind is drawn first; a draw of its geometry whose walk does not fit (``tools.walkgen`` refuses
it: it would leave the room, the turn would come after the goal, no detour side fits) is redrawn,
same kind, from the same trial stream before any flight: a geometric rejection, never one that
looks at a flight's outcome (``Trial.redraws`` counts them).
Trial i of seed S is drawn from ``numpy.random.SeedSequence([S, i])``, so it is the same whatever
N is and can be replayed alone (:func:`replay`, ``wary eval --monte-carlo N --mc-replay I``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.scenario import Scenario
from tools.backend import Backend
from tools.evaluate import EvalSettings, run_one
from tools.walkio import Walk

KINDS = ("straight", "detour", "triangle", "turn-away", "stop-go")
DISTURBANCES = ("none", "gusts", "worst")


@dataclass(frozen=True)
class MonteCarloSettings:
    """The ranges a trial is drawn from (metres, seconds, m/s); see the module docstring."""

    person_margin_m: float = 0.3  # her points this far inside the walls (sway, detours)
    min_person_leg_m: float = 1.5
    speed_range_mps: tuple[float, float] = (0.3, 0.7)  # trip speed, uniform
    dwell_range_s: tuple[float, float] = (0.0, 3.0)  # stand at the start, at the end, pauses
    detour_radius_range_m: tuple[float, float] = (0.15, 0.35)
    turn_after_range_s: tuple[float, float] = (1.5, 4.0)
    p_known_goal: float = 0.5
    robot_margin_m: float = 0.25  # >= the tracking box half-width (0.146 m) + a cell
    robot_z_range_m: tuple[float, float] = (0.5, 1.8)
    min_robot_leg_m: float = 1.0
    start_clearance_m: float = 0.6
    disturbance_weights: tuple[float, float, float] = (0.25, 0.5, 0.25)  # none, gusts, worst
    gust_period_range_s: tuple[float, float] = (0.2, 1.0)
    max_redraws: int = 200

    def __post_init__(self) -> None:
        for name in ("speed_range_mps", "dwell_range_s", "detour_radius_range_m",
                     "turn_after_range_s", "robot_z_range_m", "gust_period_range_s"):  # fmt: skip
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
                raise ValueError(f"{name} must be a range 0 <= lo <= hi, got {(lo, hi)}")
        if not 0.0 <= self.p_known_goal <= 1.0:
            raise ValueError(f"p_known_goal must be in [0, 1], got {self.p_known_goal}")
        w = self.disturbance_weights
        if len(w) != 3 or min(w) < 0 or not math.isclose(sum(w), 1.0):
            raise ValueError(f"disturbance_weights must be 3 weights summing to 1, got {w}")


@dataclass(frozen=True)
class Trial:
    """Everything one randomised flight needs (JSON-able: the record of a violating run)."""

    seed: int  # the root seed S
    index: int  # trial i: drawn from SeedSequence([S, i])
    kind: str
    points_m: tuple[tuple[float, float], ...]  # the walk's points, in order (kind-specific)
    speed_mps: float
    walk_seed: int
    options: dict[str, Any]  # kind-specific: dwells, pauses, detour obstacle, turn
    known_goals_m: tuple[tuple[float, float], ...]
    goals_known: bool  # known goals are where she walks (else a decoy)
    robot_start_m: tuple[float, float, float]
    robot_goal_m: tuple[float, float, float]
    disturbance: str
    sim_seed: int
    method: str = "infer"
    redraws: int = 0  # walks refused by tools.walkgen before this one (geometry only)
    extra: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------------------------ statistics


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided (equal-tailed) Clopper-Pearson interval for a binomial proportion k / n.

    With alpha = 1 - confidence: lower = B^-1(alpha/2; k, n - k + 1) (0 if k = 0) and
    upper = B^-1(1 - alpha/2; k + 1, n - k) (1 if k = n), B^-1 the beta quantile (Clopper and
    Pearson 1934).  For k = 0 the upper limit is 1 - (alpha/2)^(1/n): 0.003682 at n = 1000.
    """
    from scipy.stats import beta

    if isinstance(k, bool) or isinstance(n, bool):
        raise ValueError("k and n must be integers")
    if int(k) != k or int(n) != n or n < 1 or not 0 <= k <= n:
        raise ValueError(f"need integers 0 <= k <= n, n >= 1; got k={k}, n={n}")
    if not (0.0 < confidence < 1.0):
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    k, n = int(k), int(n)
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2.0, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a / 2.0, k + 1, n - k))
    return lo, hi


def max_violations_allowed(n: int, p_th: float, confidence: float = 0.95) -> int:
    """The largest k with clopper_pearson(k, n)[1] <= p_th (-1 if even k = 0 exceeds it)."""
    k = -1
    while k + 1 <= n and clopper_pearson(k + 1, n, confidence)[1] <= p_th:
        k += 1
    return k


# ----------------------------------------------------------------------------------- the draws


def _uniform_point(rng: np.random.Generator, room: Any, margin_m: float) -> np.ndarray:
    x = rng.uniform(room.x_min_m + margin_m, room.x_max_m - margin_m)
    y = rng.uniform(room.y_min_m + margin_m, room.y_max_m - margin_m)
    return np.array([x, y])


def _point_far(
    rng: np.random.Generator, room: Any, margin_m: float, others: Sequence[np.ndarray], d_m: float
) -> np.ndarray:
    for _ in range(1000):
        p = _uniform_point(rng, room, margin_m)
        if all(float(np.linalg.norm(p - o)) >= d_m for o in others):
            return p
    raise ValueError(f"no point {d_m} m from the others fits in the room (margin {margin_m} m)")


def _draw_person(
    rng: np.random.Generator, room: Any, mc: MonteCarloSettings, kind: str
) -> tuple[list[np.ndarray], dict[str, Any]]:
    """The walk's points and kind-specific options (not yet checked by walkgen)."""
    m, leg = mc.person_margin_m, mc.min_person_leg_m
    d_lo, d_hi = mc.dwell_range_s
    a = _uniform_point(rng, room, m)
    b = _point_far(rng, room, m, [a], leg)
    opts: dict[str, Any] = {
        "dwell_start_s": float(rng.uniform(d_lo, d_hi)),
        "dwell_goal_s": float(rng.uniform(d_lo, d_hi)),
    }
    if kind == "straight":
        return [a, b], opts
    if kind == "detour":
        f = rng.uniform(0.35, 0.65)
        u = (b - a) / np.linalg.norm(b - a)
        n = np.array([-u[1], u[0]])
        c = a + f * (b - a) + n * rng.uniform(-0.1, 0.1)
        opts["obstacle_center_m"] = [float(c[0]), float(c[1])]
        opts["obstacle_radius_m"] = float(rng.uniform(*mc.detour_radius_range_m))
        return [a, b], opts
    if kind == "triangle":
        c = _point_far(rng, room, m, [a, b], leg)
        opts["pause_s"] = float(rng.uniform(d_lo, d_hi))
        return [a, b, c], opts
    if kind == "turn-away":
        opts["turn"] = ["back", "left", "right"][int(rng.integers(3))]
        opts["turn_after_s"] = float(rng.uniform(*mc.turn_after_range_s))
        return [a, b], opts
    if kind == "stop-go":
        mid = _point_far(rng, room, m, [a], 0.5 * leg)
        b = _point_far(rng, room, m, [mid], 0.5 * leg)
        opts["pause_s"] = float(rng.uniform(max(d_lo, 0.5), max(d_hi, 0.5)))
        return [a, mid, b], opts
    raise ValueError(f"unknown walk kind {kind!r}")


def build_walk(trial: Trial, room: Any) -> Walk:
    """The trial's walk (``tools.walkgen``; deterministic in ``trial.walk_seed``)."""
    from tools import walkgen

    pts = [tuple(p) for p in trial.points_m]
    o = trial.options
    kw: dict[str, Any] = {"speed_mps": trial.speed_mps, "room": room}
    seed = trial.walk_seed
    if trial.kind == "straight":
        return walkgen.straight(
            pts[0], pts[1], seed=seed, dwell_start_s=o["dwell_start_s"],
            dwell_goal_s=o["dwell_goal_s"], **kw,
        )  # fmt: skip
    if trial.kind == "detour":
        w = walkgen.detour(
            pts[0], pts[1], tuple(o["obstacle_center_m"]), o["obstacle_radius_m"], seed=seed,
            dwell_goal_s=o["dwell_goal_s"], **kw,
        )  # fmt: skip
        return _prepend_stand(w, o["dwell_start_s"])
    if trial.kind == "triangle":
        w = walkgen.triangle(pts[0], pts[1], pts[2], seed=seed, pause_s=o["pause_s"], **kw)
        return _prepend_stand(w, o["dwell_start_s"])
    if trial.kind == "turn-away":
        w = walkgen.turn_away(
            pts[0], pts[1], seed=seed, turn_after_s=o["turn_after_s"], turn=o["turn"], **kw
        )
        return _prepend_stand(w, o["dwell_start_s"])
    if trial.kind == "stop-go":
        rng = np.random.default_rng(seed)
        s1, s2 = (int(x) for x in rng.integers(0, 2**31, 2))
        w1 = walkgen.straight(
            pts[0], pts[1], seed=s1, dwell_start_s=o["dwell_start_s"], dwell_goal_s=o["pause_s"],
            **kw,
        )  # fmt: skip
        w2 = walkgen.straight(pts[1], pts[2], seed=s2, dwell_goal_s=o["dwell_goal_s"], **kw)
        return _concat(w1, w2, "montecarlo:stop-go")
    raise ValueError(f"unknown walk kind {trial.kind!r}")


def _prepend_stand(w: Walk, stand_s: float) -> Walk:
    """She stands still at her first point for ``stand_s`` before the walk (0.2 mm jitter)."""
    if stand_s <= 0.0:
        return w
    dt = float(np.median(np.diff(w.t_s)))
    t0 = np.arange(0.0, stand_s, dt)
    jit = np.random.default_rng(len(t0)).normal(0.0, 2e-4, (len(t0), 2))
    xy0 = w.xy_m[0] + jit
    return Walk(
        w.person_id,
        np.concatenate([t0, w.t_s + t0[-1] + dt]),
        np.vstack([xy0, w.xy_m]),
        None,
        w.source,
    )


def _concat(w1: Walk, w2: Walk, source: str) -> Walk:
    dt = float(np.median(np.diff(w1.t_s)))
    t = np.concatenate([w1.t_s, w2.t_s[1:] + w1.t_s[-1] + dt])
    xy = np.vstack([w1.xy_m, w2.xy_m[1:]])
    return Walk(w1.person_id, t, xy, None, source)


def _keep_out_half_m(scenario: Scenario, bound_m: Sequence[float]) -> float:
    return 0.5 * scenario.keep_out_side_m + max(float(bound_m[0]), float(bound_m[1]))


def draw_trial(
    seed: int,
    index: int,
    scenario: Scenario,
    bound_m: Sequence[float],
    mc: MonteCarloSettings | None = None,
    method: str = "infer",
) -> Trial:
    """Trial ``index`` of root ``seed`` in ``scenario``'s room (a pure function of its inputs)."""
    mc = mc or MonteCarloSettings()
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if isinstance(index, bool) or int(index) != index or index < 0:
        raise ValueError(f"trial index must be an integer >= 0, got {index!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))
    room = scenario.room
    redraws = 0
    kind = KINDS[int(rng.integers(len(KINDS)))]
    while True:
        pts, opts = _draw_person(rng, room, mc, kind)
        speed = float(rng.uniform(*mc.speed_range_mps))
        walk_seed = int(rng.integers(0, 2**31))
        trial = Trial(
            seed=int(seed), index=int(index), kind=kind,
            points_m=tuple((float(p[0]), float(p[1])) for p in pts), speed_mps=speed,
            walk_seed=walk_seed, options=opts, known_goals_m=(), goals_known=False,
            robot_start_m=(0.0, 0.0, 0.0), robot_goal_m=(0.0, 0.0, 0.0), disturbance="none",
            sim_seed=0, method=method, redraws=redraws,
        )  # fmt: skip
        try:
            build_walk(trial, room)
        except ValueError:
            redraws += 1
            if redraws > mc.max_redraws:
                raise ValueError(
                    f"trial {index}: {redraws} walks in a row do not fit in the room; "
                    "is the room too small for the settings?"
                ) from None
            continue
        break
    # what the robot knows about her goals
    known = bool(rng.random() < mc.p_known_goal)
    if known:
        towards = {"straight": [1], "detour": [1], "triangle": [1, 2], "turn-away": [1],
                   "stop-go": [1, 2]}[kind]  # fmt: skip
        goals = [pts[i] for i in towards]
    else:
        goals = [_point_far(rng, room, mc.person_margin_m, pts, 1.0)]
    # the robot's task
    rm = mc.robot_margin_m
    person0 = pts[0]
    half = _keep_out_half_m(scenario, bound_m)
    for _ in range(10_000):
        s = _uniform_point(rng, room, rm)
        g = _uniform_point(rng, room, rm)
        if (
            np.linalg.norm(s - g) >= mc.min_robot_leg_m
            and np.linalg.norm(s - person0) >= mc.start_clearance_m
            and np.max(np.abs(g - person0)) > half
        ):
            break
    else:
        raise ValueError("no robot start and goal satisfy the constraints in this room")
    zs, zg = (float(z) for z in rng.uniform(*mc.robot_z_range_m, 2))
    # the disturbance, within the calibrated bound
    dk = DISTURBANCES[int(rng.choice(3, p=np.asarray(mc.disturbance_weights)))]
    if dk == "gusts":
        scale = float(rng.uniform(0.0, 1.0))
        scale = max(scale, 1e-3)
        dist = f"gusts:{scale:.4f}:{rng.uniform(*mc.gust_period_range_s):.3f}"
    else:
        dist = dk
    sim_seed = int(rng.integers(0, 2**31))
    return replace(
        trial,
        known_goals_m=tuple((float(p[0]), float(p[1])) for p in goals),
        goals_known=known,
        robot_start_m=(float(s[0]), float(s[1]), zs),
        robot_goal_m=(float(g[0]), float(g[1]), zg),
        disturbance=dist,
        sim_seed=sim_seed,
    )


def draw_trials(
    seed: int,
    n: int,
    scenario: Scenario,
    bound_m: Sequence[float],
    mc: MonteCarloSettings | None = None,
    method: str = "infer",
) -> list[Trial]:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"the number of trials must be an integer >= 1, got {n!r}")
    return [draw_trial(seed, i, scenario, bound_m, mc, method) for i in range(int(n))]


# ------------------------------------------------------------------------------------ the runner


def scenario_for(trial: Trial, base: Scenario) -> Scenario:
    """The base scenario (room, l, P_th, robot speed) with the trial's robot task and goals."""
    return replace(
        base,
        name=f"{base.name}-mc{trial.seed}-{trial.index}",
        goals_m=trial.known_goals_m,
        robot_start_m=trial.robot_start_m,
        robot_goal_m=trial.robot_goal_m,
        robot_start_delay_s=0.0,
        human_start_m=trial.points_m[0],
        walk=None,
        obstacles=(),
    )


# an error within this fraction of the bound is on it: the worst-case disturbance drives the
# error onto the certified box's face, and its last bits are floating-point rounding (seed 65
# trial 46 read 1 + 1.6e-15 of its bound)
ESCAPE_RTOL = 1e-9


def tracking_escaped(err_m: np.ndarray, bound_m: np.ndarray) -> bool:
    """Whether the true tracking error left the certified box, per axis, beyond rounding."""
    err = np.asarray(err_m, dtype=np.float64)
    bound = np.asarray(bound_m, dtype=np.float64)
    return bool(np.any(err > bound * (1.0 + ESCAPE_RTOL)))


def run_trial(
    trial: Trial, base: Scenario, settings: EvalSettings | None = None, record: bool = False
) -> dict[str, Any]:
    """One randomised flight: ``run_one`` on the trial's scenario, walk and disturbance."""
    es = replace(settings or EvalSettings(), disturbance=trial.disturbance, seed=trial.sim_seed)
    sc = scenario_for(trial, base)
    walk = build_walk(trial, base.room)
    res = run_one(sc, walk, trial.method, es, record=record)
    err = np.asarray(res["max_tracking_error_m"])
    bound = np.asarray(res["bound_m"])
    res["tracking_escape"] = tracking_escaped(err, bound)
    res["tracking_ratio"] = float(np.max(err / bound))
    res["violated"] = res["violations"] > 0
    res["walk_s"] = float(walk.t_s[-1] - walk.t_s[0])
    res["goal_clearance_m"] = goal_clearance_m(trial, walk, base, res["bound_m"])
    res["trial"] = asdict(trial)
    return res


def goal_clearance_m(trial: Trial, walk: Walk, base: Scenario, bound_m: Sequence[float]) -> float:
    """How far her final stand lies from the drone's collision box at its goal (the box of
    half-side l/2 + the tracking bound that the planner keeps clear of her; 0 when she stands
    in it).  She stands there from her walk's end to the flight's end."""
    half_m = 0.5 * base.keep_out_side_m + np.asarray(bound_m, dtype=np.float64)[:2]
    gap_m = np.abs(np.asarray(walk.xy_m[-1]) - np.asarray(trial.robot_goal_m[:2])) - half_m
    return float(np.hypot(*np.maximum(gap_m, 0.0)))


def nearfield_reach_m(settings: EvalSettings) -> float:
    """The near-field's smallest reach round a person standing still, at its horizon T_nf:
    a_max T_nf^2 / 2 (``companion.nearfield``, without the tracker's sigma and the cell's
    rounding, which only add to it).  A goal whose collision box lies within it of where she
    stands is closed to the drone while she stands there, by construction of the near-field."""
    ps = settings.pipeline
    return 0.5 * ps.nearfield_accel_mps2 * ps.nearfield_horizon_s**2


_ROW_KEYS = ("violations", "violated", "tracking_escape", "tracking_ratio", "min_distance_m",
             "reached_goal", "travel_time_s", "plans", "fallbacks", "sim_s", "wall_s", "walk_s",
             "plan_max_ms", "forecast_max_ms", "goal_clearance_m")  # fmt: skip


_Job = tuple[Trial | tuple[int, int, MonteCarloSettings | None, str], Scenario, EvalSettings | None]


def _job(args: _Job) -> dict[str, Any]:
    """One flight: a drawn ``Trial``, or ``(seed, index, mc, method)`` drawn here (in parallel)."""
    trial, base, es = args
    if not isinstance(trial, Trial):
        from sitl.factory import load_vehicle_and_certificate

        seed, index, mc, method = trial
        trial = draw_trial(seed, index, base, load_vehicle_and_certificate()[1].bound_m, mc, method)
    res = run_trial(trial, base, es)
    row = {k: res.get(k) for k in _ROW_KEYS}
    row["trial"] = res["trial"]
    return row


def run_trials(
    trials: Sequence[Trial | tuple[int, int, MonteCarloSettings | None, str]],
    base: Scenario,
    settings: EvalSettings | None = None,
    workers: int | None = None,
    progress: bool = True,
    study: StudyRun | None = None,
) -> list[dict[str, Any]]:
    """Every trial (a ``Trial``, or ``(seed, index, mc, method)`` to draw in the worker) on
    ``workers`` processes (default: all cores), in trial order (``tools.study.run_jobs``);
    ``study``: another backend, a checkpoint to write or resume."""
    from tools.study import run_jobs

    study = study or StudyRun()
    jobs: list[_Job] = [(t, base, settings) for t in trials]
    return run_jobs(jobs, workers=workers, progress=progress, fn=_job,
                    checkpoint=study.checkpoint, resume=study.resume,
                    backend=study.backend)  # fmt: skip


@dataclass(frozen=True)
class StudyRun:
    """Where a study's flights run (None: the local pool of ``workers``) and its checkpoint
    (``tools.study.run_jobs``)."""

    backend: Backend | None = None
    checkpoint: Path | None = None
    resume: bool = False


def summarise(
    rows: Sequence[dict[str, Any]],
    p_th: float,
    confidence: float = 0.95,
    goal_reach_m: float | None = None,
) -> dict:
    """The statistics of ``wary eval --monte-carlo`` (the ``--json`` object without the rows).
    With ``goal_reach_m`` (``nearfield_reach_m``) the goals are also counted apart from those her
    final stand closed (``goals``)."""
    n = len(rows)
    if n < 1:
        raise ValueError("no runs to summarise")
    k = sum(1 for r in rows if r["violated"])
    esc = sum(1 for r in rows if r["tracking_escape"])
    lo, hi = clopper_pearson(k, n, confidence)
    elo, ehi = clopper_pearson(esc, n, confidence)
    min_d = np.array([r["min_distance_m"] for r in rows], dtype=np.float64)

    def by(key: Any) -> dict[str, dict[str, int]]:
        groups: dict[str, dict[str, int]] = {}
        for r in rows:
            g = groups.setdefault(key(r["trial"]), {"runs": 0, "violation_runs": 0})
            g["runs"] += 1
            g["violation_runs"] += int(r["violated"])
        return dict(sorted(groups.items()))

    def ident(r: dict[str, Any]) -> dict[str, Any]:
        t = r["trial"]
        keys = ("violations", "min_distance_m", "tracking_ratio")
        return {
            **{k: t[k] for k in ("seed", "index", "kind", "disturbance")},
            **{k: r[k] for k in keys},
        }

    return {
        "runs": n,
        "violation_runs": k,
        "violation_rate": k / n,
        "violation_rate_lower95": lo,
        "violation_rate_upper95": hi,
        "confidence": confidence,
        "interval": "Clopper-Pearson, exact, two-sided equal-tailed",
        "p_th": float(p_th),
        "max_violation_runs_allowed": max_violations_allowed(n, p_th, confidence),
        "claim_holds": bool(hi <= p_th and esc == 0),
        "tracking_escapes": esc,
        "tracking_escape_rate_upper95": ehi,
        "largest_tracking_ratio": float(max(r["tracking_ratio"] for r in rows)),
        "reached_goal_runs": sum(1 for r in rows if r["reached_goal"]),
        "runs_with_fallbacks": sum(1 for r in rows if r["fallbacks"]),
        "min_distance_m": {
            "min": float(min_d.min()),
            "p01": float(np.percentile(min_d, 1)),
            "p50": float(np.median(min_d)),
        },
        "simulated_s": float(sum(r["sim_s"] for r in rows)),
        "flight_wall_s": float(sum(r["wall_s"] for r in rows)),
        "by_kind": by(lambda t: t["kind"]),
        "by_disturbance": by(lambda t: t["disturbance"].split(":")[0]),
        "by_goals_known": by(lambda t: "known" if t["goals_known"] else "decoy"),
        "violating": [ident(r) for r in rows if r["violated"]],
        "escapes": [ident(r) for r in rows if r["tracking_escape"]],
        "goals": _goal_counts(rows, goal_reach_m),
    }


def _goal_counts(rows: Sequence[dict[str, Any]], reach_m: float | None) -> dict[str, Any]:
    """Goals reached, and the goals missed split by why: ``closed`` where she stood, for the
    rest of the flight, within the near-field's reach of the goal's collision box (no safe
    planner reaches those while she stands there), ``open`` the others (listed: those are the
    drone's own misses)."""
    missed = [r for r in rows if not r["reached_goal"]]
    if reach_m is None or any(r.get("goal_clearance_m") is None for r in rows):
        return {"reached": len(rows) - len(missed), "runs": len(rows)}
    closed = [r for r in rows if r["goal_clearance_m"] <= reach_m]
    open_missed = [r for r in missed if r["goal_clearance_m"] > reach_m]
    return {
        "reached": len(rows) - len(missed),
        "runs": len(rows),
        "closed_reach_m": float(reach_m),
        "closed_runs": len(closed),
        "closed_missed": sum(1 for r in closed if not r["reached_goal"]),
        "open_runs": len(rows) - len(closed),
        "open_missed": len(open_missed),
        "open_missed_trials": [
            {
                "seed": r["trial"]["seed"],
                "index": r["trial"]["index"],
                "kind": r["trial"]["kind"],
                "goal_clearance_m": r["goal_clearance_m"],
            }
            for r in open_missed
        ],  # fmt: skip
    }


def table(summary: dict[str, Any]) -> str:
    """The printed table: counts, rate and its interval next to P_th."""
    s = summary
    pct = 100.0
    verdict = "holds" if s["claim_holds"] else "DOES NOT HOLD"
    k_max = s["max_violation_runs_allowed"]
    allowed = (
        f"at most {k_max} violation runs of {s['runs']} keep the upper limit <= P_th"
        if k_max >= 0
        else f"{s['runs']} runs are too few for the upper limit to reach P_th even with none"
    )
    lines = [
        "| runs | violation runs | rate | 95 % CI (Clopper-Pearson) | P_th | tracking escapes |",
        "|---|---|---|---|---|---|",
        f"| {s['runs']} | {s['violation_runs']} | {pct * s['violation_rate']:.2f} % | "
        f"[{pct * s['violation_rate_lower95']:.3f} %, {pct * s['violation_rate_upper95']:.3f} %] | "
        f"{pct * s['p_th']:.2f} % | {s['tracking_escapes']} |",
        "",
        f"claim (upper 95 % limit <= P_th and no tracking escape): {verdict}; {allowed}; "
        f"largest tracking error / bound {s['largest_tracking_ratio']:.3f}",
        f"smallest distance to the person {s['min_distance_m']['min']:.3f} m (1st percentile "
        f"{s['min_distance_m']['p01']:.3f} m, median {s['min_distance_m']['p50']:.3f} m); "
        f"{s['reached_goal_runs']}/{s['runs']} reached their goal",
    ]
    g = s.get("goals", {})
    if "open_runs" in g:
        lines.append(
            f"goals: {g['closed_runs']} closed by where she stood at the flight's end (within "
            f"the near-field's reach, {g['closed_reach_m']:.2f} m, of the goal's box; "
            f"{g['closed_missed']} missed); of the {g['open_runs']} open, "
            f"{g['open_runs'] - g['open_missed']} reached"
            + (
                " (open misses (seed, index): "
                + ", ".join(f"({m['seed']}, {m['index']})" for m in g["open_missed_trials"])
                + ")"
                if g["open_missed_trials"]
                else ""
            )
        )
    if s["violating"]:
        lines.append(
            "violating trials (seed, index): "
            + ", ".join(f"({v['seed']}, {v['index']})" for v in s["violating"])
        )
    if s["escapes"]:
        lines.append(
            "tracking escapes (seed, index): "
            + ", ".join(f"({v['seed']}, {v['index']})" for v in s["escapes"])
        )
    return "\n".join(lines)


def monte_carlo(
    n: int,
    base: Scenario,
    seed: int = 0,
    method: str = "infer",
    workers: int | None = None,
    progress: bool = True,
    settings: EvalSettings | None = None,
    mc: MonteCarloSettings | None = None,
    study: StudyRun | None = None,
) -> dict[str, Any]:
    """Draw and fly ``n`` trials; the summary plus ``rows`` (one per flight) and ``wall_s``."""
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"the number of trials must be an integer >= 1, got {n!r}")
    t0 = time.perf_counter()
    jobs = [(int(seed), i, mc, method) for i in range(int(n))]
    rows = run_trials(jobs, base, settings, workers=workers, progress=progress, study=study)
    out = summarise(rows, base.p_th, goal_reach_m=nearfield_reach_m(settings or EvalSettings()))
    backend = (study.backend if study else None) or Backend(workers=workers)
    out.update(
        seed=int(seed), method=method, scenario=base.name, wall_s=time.perf_counter() - t0,
        workers=backend.n_workers, settings=asdict(mc or MonteCarloSettings()),
        rows=rows,
    )  # fmt: skip
    return out


def replay(
    seed: int,
    index: int,
    base: Scenario,
    method: str = "infer",
    mc: MonteCarloSettings | None = None,
    record: bool = True,
    settings: EvalSettings | None = None,
) -> dict[str, Any]:
    """Trial ``index`` of ``seed`` again, alone (with its traces if ``record``), with the same
    evaluation settings (faults, companion options) as the run it came from."""
    from sitl.factory import load_vehicle_and_certificate

    _, cert = load_vehicle_and_certificate()
    trial = draw_trial(seed, index, base, cert.bound_m, mc, method)
    return run_trial(trial, base, settings, record=record)


# ------------------------------------------------------------------------------------ the command


def companion_options(settings: EvalSettings) -> dict[str, float | str]:
    """The companion settings a Monte-Carlo claim depends on (recorded in ``--json``); with an
    oracle the flights are an evaluation floor, not the companion's claim (tools/oracle.py)."""
    ps = settings.pipeline
    return {
        "forecast": settings.forecast,
        "forecast_speed_margin": ps.predictor.forecast_speed_margin,
        "heading_tau_s": ps.predictor.heading_tau_s,
        "places": ps.predictor.places,
        "nearfield_horizon_s": ps.nearfield_horizon_s,
        "nearfield_accel_mps2": ps.nearfield_accel_mps2,
        "nearfield_n_sigma": ps.nearfield_n_sigma,
        "fallback": ps.planner.fallback,
    }


def _study_run(args: Any) -> StudyRun:
    """``--backend``, ``--scheduler``, ``--workers`` and the checkpoint beside ``--json``."""
    from tools.eval_cli import json_checkpoint, study_backend

    checkpoint, resume = json_checkpoint(args.json, getattr(args, "resume", None))
    return StudyRun(backend=study_backend(args), checkpoint=checkpoint, resume=resume)


def run_cli(args: Any, settings: EvalSettings, command: str) -> int:
    """``wary eval --monte-carlo N [--seed S] [--workers W] [--json OUT] [--mc-replay I]``.

    Exit status 0 if the claim holds (upper 95 % limit <= P_th and no tracking escape), 1 if not
    (a replay: 1 if that flight violated or escaped); bad flags raise ``InputError`` (exit 2).
    """
    import json

    from companion.errors import InputError
    from companion.pipeline import parse_method
    from companion.scenario import load_scenario

    n = args.monte_carlo
    replay_index = getattr(args, "mc_replay", None)
    if n is None:
        raise InputError("--mc-replay needs --monte-carlo N (the run it replays a trial of)")
    if n < 1:
        raise InputError(f"--monte-carlo must be at least 1, got {n}")
    if replay_index is not None and not 0 <= replay_index < n:
        raise InputError(f"--mc-replay must be a trial index in [0, {n - 1}], got {replay_index}")
    for flag, value in (("--walk", args.walk), ("--walks", args.walks), ("--out", args.out)):
        if value:
            raise InputError(f"--monte-carlo draws its own walks and writes --json; drop {flag}")
    if args.reproduce_paper:
        raise InputError("--monte-carlo and --reproduce-paper are different runs; pick one")
    if str(args.disturbance).strip().lower() != "none":
        raise InputError("--monte-carlo draws each flight's disturbance; drop --disturbance")
    if args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    parse_method(args.method)
    base = load_scenario(args.scenario)
    quiet = bool(getattr(args, "quiet", False))
    if replay_index is not None:
        if getattr(args, "resume", None) is not None:
            raise InputError("--mc-replay flies one trial: drop --resume")
        res = replay(
            args.seed,
            replay_index,
            base,
            args.method,
            record=args.json is not None,
            settings=settings,
        )
        if args.json:
            args.json.write_text(json.dumps(res, indent=1))
        if not quiet:
            t = res["trial"]
            goals = "known" if t["goals_known"] else "decoy"
            print(f"trial ({t['seed']}, {t['index']}): {t['kind']} walk at {t['speed_mps']:.2f} "
                  f"m/s, disturbance {t['disturbance']}, goals {goals}")  # fmt: skip
            for k in ("violations", "min_distance_m", "max_tracking_error_m", "bound_m",
                      "reached_goal", "travel_time_s", "plans", "fallbacks"):  # fmt: skip
                print(f"{k:22s} {res[k]}")
        return 1 if res["violated"] or res["tracking_escape"] else 0
    out = monte_carlo(
        n, base, seed=args.seed, method=args.method, workers=args.workers,
        progress=not quiet, settings=settings, study=_study_run(args),
    )  # fmt: skip
    out["command"] = command
    out["companion"] = {"preset": getattr(args, "preset", "paper"), **companion_options(settings)}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    if not quiet:
        print(f"wary eval --monte-carlo: {n} flights in {out['scenario']}'s room, seed "
              f"{out['seed']}, method {out['method']}, {out['wall_s']:.0f} s wall")  # fmt: skip
        if settings.forecast != "model":
            print(f"forecast {settings.forecast}: her true future was given to the planner; "
                  "this is an evaluation floor (tools/oracle.py), not the companion's "
                  "claim")  # fmt: skip
        print(table(out))
    return 0 if out["claim_holds"] else 1
