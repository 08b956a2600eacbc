"""The progress plan's way round a person who stays put (companion/roundabout.py).

The mechanism (docs/montecarlo.md, "Stalls"): behind a person standing between the drone and its
goal, the forecast window (4 s) is shorter than any way round her, the progress leaf was scored
by the straight line through her, and the best leaf was to wait at P_th from her; every replan
waited again, for the rest of the flight.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.grid import Grid
from companion.pipeline import PipelineSettings
from companion.planner import PAPER_ROOM, Planner, PlannerSettings, blob_occupancy
from companion.roundabout import BLOCKED_FACTOR, cost_to_go

BOUND_M = np.array([0.05, 0.05, 0.05])
GRID = Grid.over_room(PAPER_ROOM, 0.05)
# on a diagonal, so that no lattice move round her shortens the per-axis time-to-go (the straight
# heuristic's time term) and waiting ties with every way round her
START = np.array([-1.5, 2.0, 1.5])
GOAL = np.array([1.2, -0.7, 1.5])
HER_M = np.array([-0.15, 0.65])  # standing on the line between them


def standing(t0_s: float, n_steps: int = 20) -> float:
    """Her forecast: a still Gaussian of 0.2 m round HER_M, 4 s of 0.2 s steps from t0_s."""
    return blob_occupancy(GRID, t0_s, 0.2, np.repeat(HER_M[None], n_steps + 1, 0), 0.2)


def fly(planner: Planner, seconds: float) -> tuple[np.ndarray, float]:
    """Closed loop on a perfect tracker: replan every 0.2 s on her (still) forecast, follow the
    plan; returns (the drone's positions, the closest its xy came to the goal)."""
    pos = START.copy()
    track = [pos.copy()]
    t = 0.0
    while t < seconds - 1e-9:
        plan = planner.plan(standing(t), pos, GOAL, t)
        t += 0.2
        pos, _ = plan.sample(t)
        track.append(pos.copy())
        if np.linalg.norm(pos - GOAL) < 1e-6:
            break
    xy = np.array(track)
    return xy, float(np.min(np.hypot(*(xy[:, :2] - GOAL[:2]).T)))


def test_behind_a_standing_person_the_drone_goes_round_her_instead_of_waiting() -> None:
    on = Planner(PlannerSettings.paper(), PAPER_ROOM, BOUND_M)
    off = Planner(
        dataclasses.replace(PlannerSettings.paper(), round_her=False), PAPER_ROOM, BOUND_M
    )
    track_on, closest_on = fly(on, 40.0)
    track_off, closest_off = fly(off, 40.0)
    # the straight-line leaf: it waits at P_th on her near side for the whole 40 s
    assert closest_off > 1.0
    assert np.all(np.hypot(*(track_off[-25:, :2] - START[:2]).T) < np.hypot(*(HER_M - START[:2])))
    # round her: at the goal, having passed her at more than her keep-out
    assert closest_on < 1e-6
    assert np.min(np.hypot(*(track_on[:, :2] - HER_M).T)) > 0.3
    assert len(track_on) * 0.2 < 40.0


def test_a_plan_that_can_reach_the_goal_inside_the_window_ignores_it() -> None:
    """Where a goal plan is possible the admissible heuristic stays (the optimal plan)."""
    on = Planner(PlannerSettings.paper(), PAPER_ROOM, BOUND_M)
    near = np.array([0.9, -0.4, 1.5])
    prob = on.problem(standing(0.0, n_steps=150), near, GOAL, 0.0)
    assert not prob.use_round


def test_the_kernel_and_the_pure_python_search_choose_the_same_leaf() -> None:
    pl = Planner(PlannerSettings.paper(), PAPER_ROOM, BOUND_M)
    occ = standing(0.0, n_steps=10)  # 2 s: a small search
    start = np.array([-0.8, 1.3, 1.5])
    prob = pl.problem(occ, start, GOAL, 0.0)
    assert prob.use_round
    fast = pl.plan(occ, start, GOAL, 0.0)
    ref = pl.plan_reference(occ, start, GOAL, 0.0)
    assert fast.kind == ref.kind == "progress"
    np.testing.assert_allclose(fast.positions_enu_m, ref.positions_enu_m, atol=1e-12)


def test_cost_to_go_goes_round_a_blocked_cell_and_is_the_straight_cost_without_one() -> None:
    xs = np.arange(11) * 0.1
    ys = np.arange(11) * 0.1
    valid = np.ones((11, 11), dtype=bool)
    free = cost_to_go(
        xs, ys, valid, np.zeros((11, 11), dtype=bool), np.array([0.5, 0.0]), 0.1, 0.05
    )
    # straight down the column: 10 moves of 0.1 m + c0 dt, the last one free-form onto the goal
    assert free[10, 5] == pytest.approx(10 * 0.15, abs=1e-12)
    wall = np.zeros((11, 11), dtype=bool)
    wall[5, 2:9] = True  # a bar across the way
    c = cost_to_go(xs, ys, valid, wall, np.array([0.5, 0.0]), 0.1, 0.05)
    assert c[10, 5] > free[10, 5] + 0.2  # round the bar's end
    assert c[10, 5] < free[10, 5] * BLOCKED_FACTOR  # not through it
    assert np.all(c >= free - 1e-12)
    invalid = valid.copy()
    invalid[:, 0] = False
    assert np.all(
        np.isinf(cost_to_go(xs, ys, invalid, wall, np.array([0.5, 0.0]), 0.1, 0.05)[:, 0])
    )


@pytest.mark.parametrize(
    "bad",
    [
        {"valid": np.ones((3, 4), dtype=bool)},
        {"cell_m": 0.0},
        {"c0dt": float("nan")},
    ],
)
def test_cost_to_go_refuses_bad_input(bad: dict) -> None:
    kw = {
        "x_of": np.arange(5) * 0.1,
        "y_of": np.arange(5) * 0.1,
        "valid": np.ones((5, 5), dtype=bool),
        "blocked": np.zeros((5, 5), dtype=bool),
        "goal_xy_m": np.array([0.2, 0.2]),
        "cell_m": 0.1,
        "c0dt": 0.05,
    }
    kw.update(bad)
    with pytest.raises(ValueError):
        cost_to_go(**kw)


@pytest.mark.slow
def test_a_drone_stalled_behind_a_person_who_stood_reaches_its_goal_round_her() -> None:
    """Seed 65, trial 561 (docs/montecarlo.md, "Seeds 65-67"): a straight walker stops 1.2 m from
    the drone's goal and stands for the rest of the flight; the drone, behind her, waited at
    P_th for 25 s.  Round her it reaches the goal, without entering."""
    from tests.mcflights import before_and_now

    off = PipelineSettings(planner=dataclasses.replace(PlannerSettings.paper(), round_her=False))
    _, before, now = before_and_now(65, 561, off)
    assert not before["reached_goal"] and before["violations"] == 0
    assert now["reached_goal"] and now["violations"] == 0 and now["min_distance_m"] > 0.3
