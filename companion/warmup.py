"""Before take-off: every kernel and stencil set a flight may need, compiled, loaded and built.

numba compiles each kernel (or loads it from its on-disk cache) at its first call in a process,
and the predictor builds a stencil set the first time it needs one (a new heading quantum).  On
this project's 2-core machine loading a kernel from the cache takes up to ~1 s, compiling it on
an empty cache seconds (the first min-risk fallback plan took 2.7-4 s), and building one of
``infer``'s stencil sets 40-90 ms.  In flight any of these is a stalled replan.  The daemon's old
warm-up ran one forecast and one plan from a free start, so neither fallback kernel (``minimax``,
``escape``), nor the goal-blocked path, nor any heading set but one was ready at take-off.

:func:`warm_up` does all of it on a throw-away problem with the flight's own settings, room and
goals: every stencil set (``Predictor.warm_stencils``), the forecast kernels with a point and a
Gaussian start, a plan through each planner path (search to the goal, goal blocked, holding, and
the min-risk motion with each fallback), the near-field, a lost person, a second person and a
person faster than the model.  The daemon's core process runs it before it reports ready, and
``tools.evaluate.run_one`` before its timed loop, so the evaluation's forecast and plan timings
are in-flight timings.  Within one process a second call with the same settings and room only
makes sure of the stencil sets (built if the goals are new or the shared cache let some go):
the kernels stay compiled, and the Monte-Carlo study's 1000 flights do not each pay for the
whole warm-up.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from companion.grid import Grid, Room
from companion.pipeline import Pipeline, PipelineSettings
from companion.planner import FALLBACKS, Planner, blob_occupancy
from companion.predictor import Predictor


@dataclass(frozen=True)
class WarmUp:
    """What :func:`warm_up` did: wall seconds, stencil sets built, and each planner case's
    outcome (its plan kind, and the fallback's first words) - so a test can see every path ran."""

    seconds: float
    stencil_sets_built: int
    plans: dict[str, str]
    repeated: bool = False  # kernels already warm in this process: only the stencil sets


_WARMED: set[Any] = set()  # (settings, room) whose kernels and paths ran in this process


def warm_up(
    settings: PipelineSettings,
    room: Room,
    goals_m: ArrayLike,
    bound_m: ArrayLike,
    start_enu_m: ArrayLike,
    goal_enu_m: ArrayLike,
) -> WarmUp:
    """Exercise everything a flight with these settings may need (module docstring).

    ``start_enu_m`` and ``goal_enu_m`` are a valid robot start and goal in the room (the
    flight's own); the people of the throw-away problem are placed round them."""
    goals = np.atleast_2d(np.asarray(goals_m, dtype=np.float64))
    bound = np.asarray(bound_m, dtype=np.float64).reshape(3)
    start = np.asarray(start_enu_m, dtype=np.float64).reshape(3)
    goal = np.asarray(goal_enu_m, dtype=np.float64).reshape(3)
    t0 = time.perf_counter()
    pred_settings = settings.predictor_for_method()
    grid = Grid.over_room(room, pred_settings.cell_m)  # the pipeline's
    pred = Predictor(pred_settings, room, goals, grid=grid)
    built = pred.warm_stencils()  # lookups only, once they are all in the shared cache
    key = (settings, room)  # the kernels and paths do not depend on the goals or the bound
    if key in _WARMED:
        return WarmUp(time.perf_counter() - t0, built, {}, repeated=True)
    pipe = Pipeline(settings, room, goals, bound, start, goal, t0_s=0.0)
    assert pipe.grid == grid
    centre = np.array([0.5 * (room.x_min_m + room.x_max_m), 0.5 * (room.y_min_m + room.y_max_m)])
    # the belief update and the forecast kernels, from a point and from a Gaussian start
    pred.observe(0.0, centre)
    pred.observe(0.1, centre + np.array([0.05, 0.0]))
    for cov in (None, np.eye(2) * 1e-4, np.eye(2) * 0.05):
        pred.forecast(0.1, centre, cov_m2=cov)
    plans: dict[str, str] = {}
    # every planner path, with each fallback (the flight's settings but for the fallback): a
    # forecast as long as the planner's horizon (the search reaches the goal; a person on the
    # goal blocks it before any search; one on the robot boxes it in: holding fails, the
    # min-risk motion) and one shorter (a progress plan)
    ps = settings.planner
    n_full = math.ceil(ps.horizon_s / ps.dt_s) + 1
    n_short = max(2, math.ceil(settings.predictor.horizon_s / ps.dt_s))
    cases = {
        "goal": (None, n_full),
        "progress": (None, n_short),
        "goal_blocked": (goal[:2], n_full),
        "boxed_in": (start[:2], n_short),
    }
    for fb in FALLBACKS:
        planner = Planner(replace(ps, fallback=fb), room, bound)
        for name, (at, n) in cases.items():
            where = centre if at is None else at
            occ = blob_occupancy(grid, 0.0, ps.dt_s, np.tile(where, (n + 1, 1)), 0.1)
            if at is None:
                occ = replace(occ, sat=0.0 * occ.sat)  # nobody
            plan = planner.plan(occ, start, goal, 0.0)
            plans[f"{fb}:{name}"] = plan.kind + ("" if plan.fallback is None else " (fallback)")
    # the pipeline end to end: a person walking up to the robot and standing on it and a second
    # one (forecasts, near-field, their sum, the fallbacks), then one faster than the model, then
    # nobody seen (lost)
    dt = 0.02
    for i in range(30):  # 0.6 s
        t = i * dt
        pipe.on_pose("warm-a", t, centre + min(1.0, t / 0.5) * (start[:2] - centre))
        pipe.on_pose("warm-b", t, centre + np.array([0.0, 0.2 + 0.0005 * i]))
        pipe.step(t)
    for i in range(30, 45):  # 0.3 s at 2.5 m/s
        t = i * dt
        pipe.on_pose("warm-fast", t, np.array([room.x_min_m + 0.1 + 2.5 * (t - 0.6), centre[1]]))
        pipe.step(t)
    for i in range(45, 120):  # nobody seen for 1.5 s: all lost
        pipe.step(i * dt)
    plans["pipeline"] = (
        f"{pipe.plans} plans, {pipe.fallbacks} fallbacks, "
        f"{pipe.reactions['too_fast_forecasts']} too fast, "
        f"{pipe.reactions['lost_person_forecasts']} lost"
    )
    del pipe  # its planner's search buffers (~16 MB) and predictors go now
    _WARMED.add(key)
    return WarmUp(time.perf_counter() - t0, built, plans)
