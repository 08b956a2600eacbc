"""The planner's escape fallback (PlannerSettings.fallback = "escape", companion/planner_kernel.py
escape_xy): exact against brute force over every lattice path of a short window, the twin of
the pure-Python reference, the step-aside motion for a person walking straight at the robot,
the fallback motion's invariants, and a bad setting.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from companion.errors import InputError
from companion.grid import Grid, Room
from companion.planner import Planner, PlannerSettings, blob_occupancy

ROOM = Room(0.0, 2.0, 0.0, 2.0, 0.0, 1.0)
GRID = Grid.over_room(ROOM, 0.1)
BOUND_M = np.array([0.05, 0.05, 0.05])
MOVES = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]


def random_walker(seed: int) -> tuple[np.ndarray, object]:
    """A person 0.4-0.8 m from the robot walking at about it (0.4-0.7 m/s, heading within
    +-30 deg of the robot), forecast spreading: holding at the start fails."""
    rng = np.random.default_rng(300 + seed)
    start = np.array([*rng.uniform(0.5, 1.5, 2), 0.5])
    bearing = rng.uniform(0, 2 * np.pi)
    her = start[:2] + rng.uniform(0.4, 0.8) * np.array([np.cos(bearing), np.sin(bearing)])
    heading = bearing + np.pi + rng.uniform(-0.5, 0.5)
    drift = 0.2 * rng.uniform(0.4, 0.7) * np.array([np.cos(heading), np.sin(heading)])
    centers = her + np.arange(31)[:, None] * drift
    sigma = rng.uniform(0.05, 0.15) + 0.03 * np.arange(31)
    return start, blob_occupancy(GRID, 0.0, 0.2, centers, sigma)


def brute_force(pl: Planner, occ: object, start: np.ndarray, n_steps: int) -> dict[str, tuple]:
    """Every lattice path of n_steps moves: the best (-T, max, sum) and the best (max, sum)."""
    prob = pl.problem(occ, start, [1.9, 1.9, 0.5], 0.0)  # type: ignore[arg-type]
    sx, sy, _ = prob.sidx
    p_th = pl.settings.p_th
    seqs = np.array(list(itertools.product(MOVES, repeat=n_steps)))  # (P, n_steps, 2)
    jx = sx + np.cumsum(seqs[:, :, 0], axis=1)
    jy = sy + np.cumsum(seqs[:, :, 1], axis=1)
    ok = (jx >= 0) & (jx < prob.x_of.size) & (jy >= 0) & (jy < prob.y_of.size)
    ok = ok.all(axis=1)
    jx, jy = jx[ok], jy[ok]
    ok = (prob.xvalid[jx] & prob.yvalid[jy]).all(axis=1)
    jx, jy = jx[ok], jy[ok]
    ks = np.repeat(np.arange(1, n_steps + 1, dtype=np.int64)[None], jx.shape[0], axis=0)
    pos = np.column_stack(
        [prob.x_of[jx].ravel(), prob.y_of[jy].ravel(), np.full(jx.size, start[2])]
    )
    m = prob.marginals(ks.ravel(), pos).reshape(jx.shape)
    above = m > p_th
    t_viol = np.where(above.any(axis=1), above.argmax(axis=1) + 1, n_steps + 1)
    big, tot = m.max(axis=1).tolist(), m.sum(axis=1).tolist()
    esc = min(zip((-t_viol).tolist(), big, tot, strict=True))
    mm = min(zip(big, tot, strict=True))
    return {"escape": tuple(esc), "minimax": tuple(mm)}


def objective(plan_marginals: np.ndarray, n_steps: int, p_th: float) -> tuple:
    m = plan_marginals[:n_steps]
    above = np.nonzero(m > p_th)[0]
    t_viol = int(above[0]) + 1 if above.size else n_steps + 1
    return (-t_viol, float(m.max()), float(m.sum()))


def test_escape_and_minimax_are_exact_against_brute_force() -> None:
    """Over 4 steps (9^4 paths) the escape motion has the longest time to violation, then the
    smallest largest marginal, then the smallest sum; minimax the smallest (largest, sum); and
    on some of these forecasts the two differ: escape stays under P_th for longer."""
    n_steps = 4
    longer = 0
    for seed in range(12):
        start, occ = random_walker(seed)
        plans = {}
        for fb in ("escape", "minimax"):
            s = PlannerSettings(cell_m=0.1, horizon_s=6.0, fallback_horizon_s=1.6, fallback=fb)
            pl = Planner(s, ROOM, BOUND_M)
            plan = pl.plan(occ, start, [1.9, 1.9, 0.5], 0.0)  # type: ignore[arg-type]
            if plan.kind != "min-risk":
                break
            plans[fb] = objective(plan.marginals, n_steps, s.p_th)
        else:
            best = brute_force(pl, occ, start, n_steps)
            assert plans["escape"] == pytest.approx(best["escape"], abs=1e-12)
            assert plans["minimax"][1:] == pytest.approx(best["minimax"], abs=1e-12)
            assert plans["escape"][0] <= plans["minimax"][0]  # never an earlier violation
            longer += plans["escape"][0] < plans["minimax"][0]
    assert longer >= 1


@pytest.mark.parametrize("seed", range(3))
def test_escape_matches_the_pure_python_reference(seed: int) -> None:
    start, occ = random_walker(seed)
    s = PlannerSettings(cell_m=0.1, horizon_s=6.0, fallback_horizon_s=2.0, fallback="escape")
    pl = Planner(s, ROOM, BOUND_M)
    fast = pl.plan(occ, start, [1.9, 1.9, 0.5], 0.0)  # type: ignore[arg-type]
    ref = pl.plan_reference(occ, start, [1.9, 1.9, 0.5], 0.0)  # type: ignore[arg-type]
    assert fast.kind == ref.kind == "min-risk"
    np.testing.assert_array_equal(fast.positions_enu_m, ref.positions_enu_m)
    assert fast.max_marginal == ref.max_marginal and fast.sum_marginal == ref.sum_marginal


def test_escape_steps_aside_from_a_person_walking_straight_at_the_robot() -> None:
    """She walks at 0.6 m/s straight at the robot (0.05 m off her line), to the robot's goal:
    the goal is blocked, holding fails, and the escape motion moves aside at full lateral speed
    (0.25 m/s), never along her line towards her, and keeps every marginal <= P_th over the 3 s
    window while the robot at rest would be inside her keep-out."""
    room = Room(0.0, 4.0, 0.0, 4.0, 0.0, 2.0)
    grid = Grid.over_room(room, 0.05)
    dt_s, horizon_s = 0.1, 4.0
    taus = np.arange(round(horizon_s / dt_s) + 1) * dt_s
    her0, her_v = np.array([2.0, 3.0]), np.array([0.0, -0.6])
    occ = blob_occupancy(grid, 0.0, dt_s, her0 + taus[:, None] * her_v, 0.08 + 0.05 * taus)
    start, goal = np.array([2.05, 1.2, 1.0]), np.array([2.0, 0.6, 1.0])
    s = dataclasses.replace(PlannerSettings.paper(), horizon_s=horizon_s, fallback="escape")
    plan = Planner(s, room, [0.05, 0.05, 0.05]).plan(occ, start, goal, 0.0)
    assert plan.kind == "min-risk" and "holding fails" in (plan.fallback or "")
    assert "first above at none in the window" in (plan.fallback or "")
    p = plan.positions_enu_m
    # invariants: starts at the current state, at most one cell per axis per step, same altitude
    np.testing.assert_array_equal(p[0], start)
    assert np.all(np.abs(np.diff(p, axis=0)) <= s.cell_m + 1e-12)
    assert np.all(np.abs(plan.velocities_enu_mps) <= s.speed_mps * (1 + 1e-9))
    assert np.all(p[:, 2] == start[2])
    # the first second: lateral (perpendicular to her velocity) at full speed, away from her line
    k1 = round(1.0 / s.dt_s)
    lateral_m = p[k1, 0] - start[0]
    assert lateral_m == pytest.approx(0.25, abs=1e-9)
    assert p[k1, 1] <= start[1]  # not towards her
    assert plan.marginals[: round(3.0 / s.dt_s)].max() <= s.p_th
    # holding there instead would be inside her keep-out within the window
    hold = Planner(s, room, [0.05, 0.05, 0.05]).problem(occ, start, goal, 0.0)
    ks = np.arange(1, round(3.0 / s.dt_s) + 1, dtype=np.int64)
    assert hold.marginals(ks, np.repeat(start[None], ks.size, axis=0)).max() > 0.3


def test_a_bad_fallback_setting_is_refused() -> None:
    with pytest.raises(InputError, match="fallback must be one of"):
        PlannerSettings(fallback="run-away")
    with pytest.raises(InputError, match="fallback must be one of"):
        PlannerSettings(fallback=None)  # type: ignore[arg-type]
    assert PlannerSettings.paper().fallback == "minimax"
