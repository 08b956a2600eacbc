"""The planner's benchmark (``wary bench``'s "planner" section): replan timings at 5 cm in the
paper's room on fixed synthetic forecasts, and with the predictor's forecasts in the loop.

Bench fixtures, not product code: they moved here from ``companion/planner.py`` so the planner
module holds the planner only (issue 15).
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from companion.grid import Grid
from companion.occupancy import Occupancy
from companion.planner import (
    PAPER_ROBOT_GOAL_ENU_M,
    PAPER_ROBOT_START_ENU_M,
    PAPER_ROOM,
    FloatArray,
    Plan,
    Planner,
    PlannerSettings,
    blob_occupancy,
)


def _walk_forecast(grid: Grid, t_s: float, horizon_s: float, dt_s: float) -> Occupancy:
    """A person walking the paper room's diagonal at 0.47 m/s; the forecast spreads with time."""
    a = np.array([1.61, -1.02])
    b = np.array([-0.17, 2.60])
    u = (b - a) / np.linalg.norm(b - a)
    n = round(horizon_s / dt_s)
    taus = t_s + np.arange(n + 1) * dt_s
    dist = np.minimum(0.47 * taus, np.linalg.norm(b - a))
    centers = a[None, :] + dist[:, None] * u[None, :]
    sigma = 0.06 + 0.1 * (taus - t_s)
    return blob_occupancy(grid, t_s, dt_s, centers, sigma)


def _static(grid: Grid, occ2d: FloatArray, horizon_s: float, dt_s: float) -> Occupancy:
    n = round(horizon_s / dt_s)
    return Occupancy.from_grids(grid, 0.0, dt_s, np.repeat((occ2d / occ2d.sum())[None], n + 1, 0))


def bench_planner(repeats: int = 5) -> dict[str, float | int | str]:
    """Replan timings at 5 cm in the paper's room.

    Full replan (``replan_ms``, the median): the real predictor (paper settings: 4 s at 0.1 s,
    5 cm) observes a person walking from (1.61, -1.02) to the known goal (-0.17, 2.60) at
    0.47 m/s, across the robot's leg (-0.27, 2.24, 1.5) -> (-0.27, -0.80, 1.5); every 0.5 s it
    forecasts (summed-area tables included) and the planner replans from the reference; the robot
    follows its plan.  ``forecast_ms`` and ``search_ms`` split it.  ``synthetic_*``: the planner
    alone against synthetic walker forecasts of 4 s and 10 s.
    Worst (``replan_worst_ms``): the slowest planner case's median over ``repeats`` (so that
    another process's noise is not taken for the planner's; ``replan_worst_max_ms`` is the single
    slowest call), plus the predictor's median forecast time for a person standing on the goal:
    a person parked on the robot's goal (no plan: the goal check proves it before any search)
    with 4 s and 30 s forecasts; a ring of forecast mass round a free goal with a 30 s forecast
    (no plan: the search runs to its budget); the same ring plus a person on the robot (boxed in:
    holding fails, the min-risk motion); the ring plus a person walking up to the robot (budget,
    then holding fails, then the min-risk motion).  Returns milliseconds of wall time; the
    ``*_cpu_ms`` twins are this thread's CPU time (robust to a busy machine).
    """
    s = PlannerSettings.paper()
    bound = np.array([0.05, 0.05, 0.05])
    planner = Planner(s, PAPER_ROOM, bound)
    grid = Grid.over_room(PAPER_ROOM, 0.05)
    start = np.array(PAPER_ROBOT_START_ENU_M)
    goal = np.array(PAPER_ROBOT_GOAL_ENU_M)
    xs, ys = grid.centers_m()
    ring = (np.abs(np.hypot(xs - goal[0], ys - goal[1]) - 0.45) < 0.06).astype(np.float64)
    ring /= ring.sum()
    on_robot = np.exp(-0.5 * ((xs - start[0]) ** 2 + (ys - start[1]) ** 2) / 0.25**2)
    on_robot /= on_robot.sum()
    parked = np.exp(-0.5 * ((xs - goal[0]) ** 2 + (ys - goal[1]) ** 2) / 0.1**2)
    # a person walking at 0.47 m/s from 1.5 m away to the robot's start, staying there
    taus = np.arange(151) * 0.2
    far = start[:2] + np.array([1.5, 0.0])
    frac = np.minimum(0.47 * taus / 1.5, 1.0)[:, None]
    coming = blob_occupancy(grid, 0.0, 0.2, far + frac * (start[:2] - far), 0.25)
    ring_coming = np.stack([coming.grid_at(k) + ring for k in range(151)]) / 2.0
    cases = {
        "parked_on_goal_4s": _static(grid, parked, 4.0, 0.1),
        "parked_on_goal_30s": _static(grid, parked, 30.0, 0.2),
        "ring_round_goal_30s": _static(grid, ring, 30.0, 0.2),
        "ring_and_person_on_robot_30s": _static(grid, ring + on_robot, 30.0, 0.2),
        "ring_and_person_coming_30s": Occupancy.from_grids(grid, 0.0, 0.2, ring_coming),
    }
    # warm-up: compile or load the numba cache for every path
    for occ in cases.values():
        planner.plan(occ, start, goal, 0.0)

    full, full_cpu, fc_ms, search_ms, standing_fc, standing_fc_cpu = _bench_with_predictor(
        planner, repeats
    )
    typical: list[float] = []
    typical_cpu: list[float] = []
    expansions: list[int] = []
    for _ in range(repeats):
        for horizon_s in (4.0, 10.0):
            ref = start.copy()
            t = 0.0
            while t < 40.0:
                occ = _walk_forecast(grid, t, horizon_s, 0.1)
                t1, c1 = time.perf_counter(), time.thread_time()
                plan = planner.plan(occ, ref, goal, t)
                typical.append((time.perf_counter() - t1) * 1e3)
                typical_cpu.append((time.thread_time() - c1) * 1e3)
                expansions.append(plan.expansions)
                if plan.reached_goal and plan.duration_s < 0.5:
                    break
                t += 0.5
                ref, _ = plan.sample(t)

    worst: dict[str, float] = {}
    worst_cpu: dict[str, float] = {}
    worst_max = 0.0
    for name, occ in cases.items():
        times = []
        cpu = []
        for _ in range(repeats):
            t1, c1 = time.perf_counter(), time.thread_time()
            planner.plan(occ, start, goal, 0.0)
            times.append((time.perf_counter() - t1) * 1e3)
            cpu.append((time.thread_time() - c1) * 1e3)
        worst[name] = statistics.median(times)
        worst_cpu[name] = statistics.median(cpu)
        worst_max = max(worst_max, max(times))
    worst_name = max(worst, key=lambda k: worst[k])
    return {
        "replan_ms": statistics.median(full),
        "replan_p90_ms": float(np.percentile(full, 90)),
        "replan_max_ms": max(full),
        "forecast_ms": statistics.median(fc_ms),
        "search_ms": statistics.median(search_ms),
        "replan_worst_ms": worst[worst_name] + standing_fc,
        "replan_worst_case": worst_name,
        "replan_worst_search_ms": worst[worst_name],
        "replan_worst_max_ms": worst_max,
        "standing_forecast_ms": standing_fc,
        "replan_cpu_ms": statistics.median(full_cpu),
        "replan_worst_cpu_ms": max(worst_cpu.values()) + standing_fc_cpu,
        "replan_worst_search_cpu_ms": max(worst_cpu.values()),
        **{f"worst_{k}_ms": v for k, v in worst.items()},
        "synthetic_search_ms": statistics.median(typical),
        "synthetic_search_p90_ms": float(np.percentile(typical, 90)),
        "synthetic_search_cpu_ms": statistics.median(typical_cpu),
        "replans": len(full) + len(typical),
        "median_expansions": int(statistics.median(expansions)),
        "max_expansions_used": max(expansions),
        "cell_m": s.cell_m,
        "max_expansions": s.max_expansions,
        "load_avg_1min": os.getloadavg()[0],  # other jobs on the machine inflate wall times
    }


def _bench_with_predictor(
    planner: Planner, repeats: int
) -> tuple[list[float], list[float], list[float], list[float], float, float]:
    """Closed loop with the real predictor; returns per-replan totals (wall, CPU), forecast and
    search times, and the median forecast time for a person standing on the robot's goal."""
    from companion.predictor import Predictor
    from companion.settings import PredictorSettings

    goal = np.array(PAPER_ROBOT_GOAL_ENU_M)
    a, b = np.array([1.61, -1.02]), np.array([-0.17, 2.60])
    length = float(np.linalg.norm(b - a))
    full: list[float] = []
    full_cpu: list[float] = []
    fc_ms: list[float] = []
    search_ms: list[float] = []
    for rep in range(repeats + 1):  # the first pass warms the caches up and is not counted
        pred = Predictor(PredictorSettings.paper(), PAPER_ROOM, [(-0.17, 2.60)])
        ref = np.array(PAPER_ROBOT_START_ENU_M)
        plan: Plan | None = None
        for i in range(300):
            t = round(0.1 * i, 6)
            xy = a + min(0.47 * t, length) * (b - a) / length
            pred.observe(t, xy)
            if i % 5:
                continue
            if plan is not None:
                ref, _ = plan.sample(t)
            t0, c0 = time.perf_counter(), time.thread_time()
            occ = pred.forecast(t, xy)
            t1 = time.perf_counter()
            plan = planner.plan(occ, ref, goal, t)
            t2, c2 = time.perf_counter(), time.thread_time()
            if rep:
                full.append((t2 - t0) * 1e3)
                full_cpu.append((c2 - c0) * 1e3)
                fc_ms.append((t1 - t0) * 1e3)
                search_ms.append((t2 - t1) * 1e3)
            if plan.reached_goal and plan.duration_s < 0.5:
                break
    pred = Predictor(PredictorSettings.paper(), PAPER_ROOM, [(-0.17, 2.60)])
    for i in range(20):
        pred.observe(0.1 * i, goal[:2])
    standing = []
    standing_cpu = []
    for _ in range(repeats + 1):
        t0, c0 = time.perf_counter(), time.thread_time()
        pred.forecast(2.0, goal[:2])
        standing.append((time.perf_counter() - t0) * 1e3)
        standing_cpu.append((time.thread_time() - c0) * 1e3)
    return (
        full,
        full_cpu,
        fc_ms,
        search_ms,
        statistics.median(standing[1:]),
        statistics.median(standing_cpu[1:]),
    )
