"""The safe planner (companion/planner.py): safety of every returned state, timing of the
straight line, clearance round a standing person, fallbacks, z moves, kernel vs reference,
bad input.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.errors import InputError
from companion.grid import Grid, Room
from companion.occupancy import Occupancy
from companion.planner import (
    PAPER_ROBOT_GOAL_ENU_M,
    PAPER_ROBOT_START_ENU_M,
    PAPER_ROOM,
    Plan,
    Planner,
    PlannerSettings,
    blob_occupancy,
)
from tools.planner_bench import bench_planner

BOUND_M = np.array([0.05, 0.05, 0.05])  # tracking-error half-widths
START = np.array(PAPER_ROBOT_START_ENU_M)
GOAL = np.array(PAPER_ROBOT_GOAL_ENU_M)
GRID = Grid.over_room(PAPER_ROOM, 0.05)


def empty_forecast(n_steps: int, dt_s: float = 0.2, t0_s: float = 0.0) -> Occupancy:
    return Occupancy.from_grids(GRID, t0_s, dt_s, np.zeros((n_steps + 1, GRID.ny, GRID.nx)))


def point_person(xy_m: tuple[float, float], n_steps: int, dt_s: float = 0.2) -> Occupancy:
    """All of the person's mass in the one grid cell holding xy_m, at every step."""
    occ = np.zeros((n_steps + 1, GRID.ny, GRID.nx))
    ix = int((xy_m[0] - GRID.x0_m) // GRID.cell_m)
    iy = int((xy_m[1] - GRID.y0_m) // GRID.cell_m)
    occ[:, iy, ix] = 1.0
    return Occupancy.from_grids(GRID, 0.0, dt_s, occ)


def crossing_walker(t0_s: float, horizon_s: float, dt_s: float) -> Occupancy:
    """A person walking the paper room's diagonal at 0.47 m/s, forecast spreading with time."""
    a = np.array([1.61, -1.02])
    b = np.array([-0.17, 2.60])
    u = (b - a) / np.linalg.norm(b - a)
    taus = t0_s + np.arange(round(horizon_s / dt_s) + 1) * dt_s
    centers = a + np.minimum(0.47 * taus, np.linalg.norm(b - a))[:, None] * u
    return blob_occupancy(GRID, t0_s, dt_s, centers, 0.06 + 0.1 * (taus - t0_s))


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner(PlannerSettings.paper(), PAPER_ROOM, BOUND_M)


def check_plan_safe(plan: Plan, occ: Occupancy, settings: PlannerSettings, room: Room) -> None:
    """Every planned state (and the hold at the end, to checked_until_s) passes the rejection
    rule, recomputed independently with Occupancy.rect_mass at both bracketing forecast steps."""
    hx = settings.keep_out_side_m / 2 + BOUND_M[0]
    hy = settings.keep_out_side_m / 2 + BOUND_M[1]
    t0 = plan.times_s[0]
    n_checked = round((plan.checked_until_s - t0) / settings.dt_s)
    assert plan.checked_until_s <= occ.t0_s + occ.horizon_s + 1e-9, "checked past the forecast"
    for k in range(1, n_checked + 1):
        t = t0 + k * settings.dt_s
        p, _ = plan.sample(t)
        ka, kb = occ.step_at(t)
        m = max(occ.rect_mass(kf, p[0] - hx, p[0] + hx, p[1] - hy, p[1] + hy) for kf in (ka, kb))
        assert m <= settings.p_th, f"state at {t:.2f} s has marginal {m} > p_th"
        assert m == pytest.approx(plan.marginals[k - 1], abs=1e-12)
        for a, (lo, hi) in enumerate(
            (
                (room.x_min_m, room.x_max_m),
                (room.y_min_m, room.y_max_m),
                (room.z_min_m, room.z_max_m),
            )
        ):
            assert lo - 1e-9 <= p[a] - BOUND_M[a] and p[a] + BOUND_M[a] <= hi + 1e-9
    assert plan.max_marginal == pytest.approx(max(plan.marginals), abs=1e-15)
    assert plan.sum_marginal == pytest.approx(sum(plan.marginals), abs=1e-12)
    speeds = np.abs(plan.velocities_enu_mps)
    assert speeds.max() <= settings.speed_mps * (1 + 1e-6)


def test_straight_line_without_people_takes_the_speed_limit_time(planner: Planner) -> None:
    occ = empty_forecast(100)  # 20 s of forecast, longer than the 12.2 s leg
    plan = planner.plan(occ, START, GOAL, 0.0)
    assert plan.reached_goal and plan.kind == "goal" and plan.fallback is None
    # 3.04 m along y at 0.25 m/s: 12.16 s; the 5 cm / 0.2 s lattice gives 61 steps = 12.2 s
    assert 3.04 / 0.25 - 1e-9 <= plan.duration_s <= 12.2 + 1e-9
    np.testing.assert_allclose(plan.positions_enu_m[:, 0], -0.27, atol=1e-12)
    np.testing.assert_allclose(plan.positions_enu_m[:, 2], 1.5, atol=1e-12)
    np.testing.assert_allclose(plan.positions_enu_m[-1], GOAL, atol=1e-12)
    length = np.linalg.norm(np.diff(plan.positions_enu_m, axis=0), axis=1).sum()
    assert length == pytest.approx(3.04, abs=1e-9)
    assert plan.max_marginal == 0.0 and plan.sum_marginal == 0.0
    assert plan.expansions <= 70  # the heuristic is exact in free space: no wasted search
    check_plan_safe(plan, occ, planner.settings, PAPER_ROOM)


def test_sample_is_piecewise_linear_and_holds_at_the_end(planner: Planner) -> None:
    plan = planner.plan(empty_forecast(100), START, GOAL, 5.0 - 5.0)
    p, v = plan.sample(1.0)  # 5 steps of 5 cm towards -y
    np.testing.assert_allclose(p, START + [0, -0.25, 0], atol=1e-12)
    np.testing.assert_allclose(v, [0, -0.25, 0], atol=1e-12)
    p, v = plan.sample(1.1)
    np.testing.assert_allclose(p, START + [0, -0.275, 0], atol=1e-12)
    p, v = plan.sample(100.0)
    np.testing.assert_allclose(p, GOAL, atol=1e-12)
    np.testing.assert_allclose(v, 0.0)
    with pytest.raises(ValueError, match="before the plan"):
        plan.sample(-0.5)
    with pytest.raises(ValueError, match="finite"):
        plan.sample(float("nan"))


def test_goes_round_a_standing_person_at_the_right_clearance(planner: Planner) -> None:
    her = (-0.27, 0.72)  # on the straight line, half way
    occ = point_person(her, 150)
    plan = planner.plan(occ, START, GOAL, 0.0)
    assert plan.reached_goal and plan.fallback is None
    check_plan_safe(plan, occ, planner.settings, PAPER_ROOM)
    half = planner.settings.keep_out_side_m / 2 + BOUND_M[0]  # (l + E)/2 with E = 2 * bound
    ts = np.arange(plan.times_s[0], plan.times_s[-1] + 1e-9, 0.05)
    d = np.array([np.hypot(*(plan.sample(t)[0][:2] - her)) for t in ts])
    assert d.min() >= half - planner.settings.cell_m
    # also under the stricter reading of the clearance, l/2 + E with E the full box width
    assert (
        d.min() >= planner.settings.keep_out_side_m / 2 + 2 * BOUND_M[0] - planner.settings.cell_m
    )
    # and no wider than needed: the closest pass is within two cells of the rectangle's edge
    assert d.min() <= half + 2 * GRID.cell_m + 1e-9
    assert plan.duration_s < 12.2 + 3.0  # a detour, not a long wait


def test_crossing_walker_plans_are_safe_at_every_replan(planner: Planner) -> None:
    """Closed loop on the planner alone: follow the plan, replan every 0.5 s against a forecast
    whose dt (0.15 s) differs from the planner's (0.2 s) and whose horizon (4 s) is short."""
    ref = START.copy()
    t = 0.0
    kinds = set()
    for _ in range(60):
        occ = crossing_walker(t, 4.0, 0.15)
        plan = planner.plan(occ, ref, GOAL, t)
        kinds.add(plan.kind)
        if plan.fallback is None:
            check_plan_safe(plan, occ, planner.settings, PAPER_ROOM)
            assert plan.times_s[-1] <= occ.t0_s + occ.horizon_s + 1e-9
        if plan.reached_goal and plan.duration_s < 0.5:
            break
        t += 0.5
        ref, _ = plan.sample(t)
    assert "progress" in kinds  # the 4 s forecast is shorter than the leg
    assert np.allclose(ref, GOAL, atol=0.1), f"never got to the goal, ended at {ref}"


def test_person_parked_on_the_goal_falls_back_to_hold(planner: Planner) -> None:
    occ = point_person((GOAL[0], GOAL[1]), 150)
    plan = planner.plan(occ, START, GOAL, 0.0)
    assert not plan.reached_goal and plan.kind == "hold"
    assert plan.fallback is not None and "goal is not safe" in plan.fallback
    assert "holding passes" in plan.fallback
    np.testing.assert_allclose(plan.positions_enu_m, np.repeat(START[None], len(plan.times_s), 0))
    check_plan_safe(plan, occ, planner.settings, PAPER_ROOM)


def test_free_but_unreachable_goal_exhausts_the_search_then_holds() -> None:
    s = dataclasses.replace(PlannerSettings.paper(), max_expansions=3000)
    pl = Planner(s, PAPER_ROOM, BOUND_M)
    xs, ys = GRID.centers_m()
    ring = (np.abs(np.hypot(xs - GOAL[0], ys - GOAL[1]) - 0.45) < 0.06).astype(float)
    occ = Occupancy.from_grids(GRID, 0.0, 0.2, np.repeat((ring / ring.sum())[None], 151, 0))
    plan = pl.plan(occ, START, GOAL, 0.0)
    assert plan.kind == "hold" and plan.fallback is not None
    assert "search budget exhausted" in plan.fallback and plan.expansions == 3000


def test_boxed_in_robot_moves_to_minimise_the_largest_marginal(planner: Planner) -> None:
    # the person is right on the robot: holding fails, the fallback runs away from her
    her = START[:2] + [0.05, -0.05]
    occ = blob_occupancy(GRID, 0.0, 0.2, np.repeat(her[None], 151, 0), 0.25)
    plan = planner.plan(occ, START, GOAL, 0.0)
    assert plan.kind == "min-risk" and not plan.reached_goal
    assert plan.fallback is not None and "holding fails" in plan.fallback
    hold_max = float(plan.fallback.split("largest marginal ")[1].split(" ")[0])
    window = plan.marginals[: len(plan.times_s) - 1]
    assert window.max() < hold_max
    # no straight full-speed escape in any of the 8 plane directions does better over the window
    hx = planner.settings.keep_out_side_m / 2 + BOUND_M[0]
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            worst = 0.0
            for k in range(1, len(plan.times_s)):
                x = max(
                    PAPER_ROOM.x_min_m + 0.05,
                    min(PAPER_ROOM.x_max_m - 0.05, START[0] + dx * 0.05 * k),
                )
                y = max(
                    PAPER_ROOM.y_min_m + 0.05,
                    min(PAPER_ROOM.y_max_m - 0.05, START[1] + dy * 0.05 * k),
                )
                worst = max(worst, occ.rect_mass(k, x - hx, x + hx, y - hx, y + hx))
            assert window.max() <= worst + 1e-12
    assert (plan.positions_enu_m[:, 2] == START[2]).all()


def test_goal_at_another_altitude() -> None:
    for free_z in (False, True):
        s = dataclasses.replace(PlannerSettings.paper(), free_z=free_z)
        pl = Planner(s, PAPER_ROOM, BOUND_M)
        start = np.array([-0.27, 2.24, 1.0])
        goal = np.array([-0.27, 1.24, 1.62])
        occ = empty_forecast(100)
        plan = pl.plan(occ, start, goal, 0.0)
        assert plan.reached_goal and plan.fallback is None
        np.testing.assert_allclose(plan.positions_enu_m[-1], goal, atol=1e-12)
        # y needs 1.0 / 0.25 = 4 s; z (0.62 m) fits inside it at the same per-axis speed
        assert plan.duration_s == pytest.approx(4.0, abs=1e-9)
        z = plan.positions_enu_m[:, 2]
        assert np.all(np.diff(z) >= -1e-12)
        check_plan_safe(plan, occ, s, PAPER_ROOM)
    # a pure climb
    plan = pl.plan(occ, start, start + [0, 0, 0.5], 0.0)
    assert plan.reached_goal and plan.duration_s == pytest.approx(2.0, abs=1e-9)


def small_problem(seed: int) -> tuple[Planner, Occupancy, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    room = Room(0.0, 2.0, 0.0, 2.0, 0.0, 1.0)
    grid = Grid.over_room(room, 0.1)
    s = PlannerSettings(cell_m=0.1, horizon_s=8.0, max_expansions=5000, free_z=bool(seed % 2))
    n = int(rng.integers(8, 30))
    dt_f = float(rng.choice([0.2, 0.3, 0.5]))
    a, b = rng.uniform(0.3, 1.7, 2), rng.uniform(0.3, 1.7, 2)
    centers = a + np.linspace(0, 1, n + 1)[:, None] * (b - a)
    occ = blob_occupancy(
        grid, 0.0, dt_f, centers, rng.uniform(0.08, 0.3), slack=np.full(n + 1, 1e-4)
    )
    start = np.array([*rng.uniform(0.2, 1.8, 2), rng.uniform(0.2, 0.8)])
    goal = np.array([*rng.uniform(0.2, 1.8, 2), rng.uniform(0.2, 0.8)])
    return Planner(s, room, [0.05, 0.08, 0.05]), occ, start, goal


def path_cost(plan: Plan, c0_m_per_s: float) -> float:
    length = np.linalg.norm(np.diff(plan.positions_enu_m, axis=0), axis=1).sum()
    return float(length + c0_m_per_s * plan.duration_s)


@pytest.mark.parametrize("seed", range(12))
def test_kernel_matches_pure_python_reference(seed: int) -> None:
    pl, occ, start, goal = small_problem(seed)
    fast = pl.plan(occ, start, goal, 0.1)
    ref = pl.plan_reference(occ, start, goal, 0.1)
    assert fast.kind == ref.kind and fast.reached_goal == ref.reached_goal
    assert (fast.fallback is None) == (ref.fallback is None)
    if fast.fallback is None:
        assert path_cost(fast, pl.settings.c0_m_per_s) == pytest.approx(
            path_cost(ref, pl.settings.c0_m_per_s), abs=1e-6
        )
        assert fast.expansions == pytest.approx(ref.expansions, rel=0.2, abs=5)
    else:
        np.testing.assert_allclose(fast.positions_enu_m, ref.positions_enu_m)
    for plan in (fast, ref):
        if plan.fallback is None:
            hx, hy = 0.15 + 0.05, 0.15 + 0.08
            for k, t in enumerate(plan.times_s[1:], start=1):
                p, _ = plan.sample(float(t))
                m = max(
                    occ.rect_mass(kf, p[0] - hx, p[0] + hx, p[1] - hy, p[1] + hy)
                    for kf in occ.step_at(t)
                )
                assert m <= pl.settings.p_th
                assert plan.marginals[k - 1] == pytest.approx(m, abs=1e-12)


def test_short_forecast_gives_a_progress_plan_that_stops_at_its_end(planner: Planner) -> None:
    occ = empty_forecast(10, dt_s=0.2)  # 2 s of forecast for a 12 s leg
    plan = planner.plan(occ, START, GOAL, 0.0)
    assert plan.kind == "progress" and not plan.reached_goal and plan.fallback is None
    assert plan.times_s[-1] == pytest.approx(2.0) and plan.checked_until_s == pytest.approx(2.0)
    np.testing.assert_allclose(plan.positions_enu_m[-1], START + [0, -0.5, 0], atol=1e-12)


def test_a_plan_made_late_in_a_forecast_uses_only_what_is_left(planner: Planner) -> None:
    occ = empty_forecast(20, dt_s=0.2)  # ends at 4.0 s
    plan = planner.plan(occ, START, GOAL, 3.0)
    assert plan.checked_until_s <= 4.0 + 1e-9 and plan.times_s[-1] <= 4.0 + 1e-9
    with pytest.raises(InputError, match="no time past the forecast"):
        planner.plan(occ, START, GOAL, 3.95)


def test_goal_in_a_static_persons_keep_out_is_reported_not_an_error(planner: Planner) -> None:
    occ = point_person((GOAL[0] + 0.1, GOAL[1]), 150)
    plan = planner.plan(occ, START, GOAL, 0.0)
    assert plan.fallback is not None and "keep-out" in plan.fallback and not plan.reached_goal


@pytest.mark.parametrize(
    ("start", "goal", "match"),
    [
        (START, [5.0, 0.0, 1.5], "goal .* outside the room"),
        (START, [0.0, 0.0, 2.5], "goal .* outside the room"),
        ([float("nan"), 2.24, 1.5], GOAL, "finite"),
        (START, [0.0, 0.0], "3 numbers"),
        (START, "here", "3 numbers"),
        (START, [0.0, 0.0, 1.98], "goal z .* tracking-error box"),
        ([-1.98, 0.0, 1.5], GOAL, "start x .* tracking-error box"),
    ],
)
def test_bad_positions_are_clear_errors(
    planner: Planner, start: object, goal: object, match: str
) -> None:
    with pytest.raises(InputError, match=match):
        planner.plan(empty_forecast(20), start, goal, 0.0)  # type: ignore[arg-type]


def test_bad_forecasts_times_and_bounds_are_clear_errors(planner: Planner) -> None:
    bad = np.zeros((11, GRID.ny, GRID.nx))
    bad[3, 5, 5] = np.nan
    with pytest.raises(InputError, match="NaN"):
        planner.plan(Occupancy.from_grids(GRID, 0.0, 0.2, bad), START, GOAL, 0.0)
    with pytest.raises(InputError, match="negative slack"):
        planner.plan(
            Occupancy.from_grids(GRID, 0.0, 0.2, np.zeros_like(bad), np.full(11, -0.1)),
            START,
            GOAL,
            0.0,
        )
    with pytest.raises(InputError, match="finite number of seconds"):
        planner.plan(empty_forecast(20), START, GOAL, float("inf"))
    with pytest.raises(InputError, match="before the forecast"):
        planner.plan(empty_forecast(20, t0_s=10.0), START, GOAL, 0.0)
    with pytest.raises(InputError, match="Occupancy"):
        planner.plan(np.zeros(3), START, GOAL, 0.0)  # type: ignore[arg-type]
    for bound in ([0.1, 0.1], [0.1, -0.1, 0.1], [0.1, math.inf, 0.1]):
        with pytest.raises(InputError, match="bound_m"):
            Planner(PlannerSettings.paper(), PAPER_ROOM, bound)


@pytest.mark.parametrize(
    "change",
    [
        {"cell_m": 0.0},
        {"speed_mps": -1.0},
        {"p_th": 1.5},
        {"p_th": float("nan")},
        {"max_expansions": 0},
        {"max_expansions": 2.5},
        {"horizon_s": float("inf")},
        {"c0_m_per_s": 0.0},
        {"keep_out_side_m": -0.3},
    ],
)
def test_bad_settings_are_clear_errors(change: dict[str, float]) -> None:
    with pytest.raises(InputError, match="planner setting"):
        PlannerSettings(**change)  # type: ignore[arg-type]


def test_presets() -> None:
    p = PlannerSettings.paper()
    assert (p.cell_m, p.speed_mps, p.p_th, p.keep_out_side_m) == (0.05, 0.25, 0.01, 0.3)
    assert p.dt_s == pytest.approx(0.2)
    assert PlannerSettings.coarse().dt_s == pytest.approx(0.4)


def test_bench_planner_reports_the_numbers_wary_bench_needs() -> None:
    out = bench_planner(repeats=1)
    assert out["replan_ms"] > 0 and out["replan_worst_ms"] >= 0
    assert out["replans"] >= 10 and out["cell_m"] == 0.05


def test_person_on_the_goal_with_a_short_forecast_still_makes_safe_progress(
    planner: Planner,
) -> None:
    """The forecast (4 s) ends long before the leg: no verdict on the goal is possible, so the
    planner approaches safely instead of holding at the start."""
    occ = point_person((GOAL[0], GOAL[1]), 20)
    plan = planner.plan(occ, START, GOAL, 0.0)
    assert plan.kind == "progress" and plan.fallback is None and not plan.reached_goal
    assert plan.positions_enu_m[-1][1] == pytest.approx(START[1] - 4.0 * 0.25)
    check_plan_safe(plan, occ, planner.settings, PAPER_ROOM)
    # near her, the progress plan stops outside her keep-out
    near = np.array([GOAL[0], GOAL[1] + 0.5, GOAL[2]])
    plan = planner.plan(occ, near, GOAL, 0.0)
    assert plan.fallback is None and not plan.reached_goal
    check_plan_safe(plan, occ, planner.settings, PAPER_ROOM)


@pytest.mark.parametrize("seed", range(4))
def test_min_risk_fallback_matches_pure_python_reference(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    room = Room(0.0, 2.0, 0.0, 2.0, 0.0, 1.0)
    grid = Grid.over_room(room, 0.1)
    s = PlannerSettings(cell_m=0.1, horizon_s=6.0, fallback_horizon_s=2.0)
    pl = Planner(s, room, [0.05, 0.05, 0.05])
    start = np.array([*rng.uniform(0.3, 1.7, 2), 0.5])
    her = start[:2] + rng.uniform(-0.1, 0.1, 2)
    drift = rng.uniform(-0.05, 0.05, 2)
    centers = her + np.arange(31)[:, None] * drift
    occ = blob_occupancy(grid, 0.0, 0.2, centers, rng.uniform(0.2, 0.4))
    fast = pl.plan(occ, start, [1.9, 1.9, 0.5], 0.0)
    ref = pl.plan_reference(occ, start, [1.9, 1.9, 0.5], 0.0)
    assert fast.kind == ref.kind == "min-risk"
    np.testing.assert_array_equal(fast.positions_enu_m, ref.positions_enu_m)
    assert fast.max_marginal == ref.max_marginal and fast.sum_marginal == ref.sum_marginal


def test_settings_for_a_scenario_and_a_plan_that_starts_on_the_goal(planner: Planner) -> None:
    from companion.scenario import load_scenario

    scn = load_scenario("paper-room")
    base = PlannerSettings(speed_mps=1.0, p_th=0.2, keep_out_side_m=1.0, horizon_s=10.0)
    s = base.for_scenario(scn)  # the scenario's three, the rest kept
    assert (s.speed_mps, s.keep_out_side_m, s.p_th, s.horizon_s) == (0.25, 0.3, 0.01, 10.0)
    plan = planner.plan(empty_forecast(20), GOAL, GOAL, 0.0)
    assert plan.kind == "goal" and plan.reached_goal and len(plan.times_s) == 1
    p, v = plan.sample(3.0)
    np.testing.assert_allclose(p, GOAL)
    np.testing.assert_allclose(v, 0.0)


@pytest.mark.parametrize("seed", range(8))
def test_astar_cost_equals_uniform_cost_search(seed: int) -> None:
    """The heuristic is admissible: A*'s goal plans cost what Dijkstra's (h = 0) cost, with a
    walker crossing between start and goal and a forecast that covers the whole horizon."""
    from companion.planner import _reference_search

    rng = np.random.default_rng(200 + seed)
    room = Room(0.0, 2.0, 0.0, 2.0, 0.0, 1.0)
    grid = Grid.over_room(room, 0.1)
    pl = Planner(PlannerSettings(cell_m=0.1, horizon_s=10.0), room, [0.05, 0.05, 0.05])
    start = np.array([0.3, rng.uniform(0.3, 1.7), 0.5])
    goal = np.array([1.7, rng.uniform(0.3, 1.7), 0.5])
    a = np.array([rng.uniform(0.8, 1.2), 0.0])
    centers = a + np.arange(61)[:, None] * np.array([0.0, 0.2 * rng.uniform(0.2, 0.5)])
    occ = blob_occupancy(grid, 0.0, 0.2, centers, rng.uniform(0.05, 0.15))
    prob = pl.problem(occ, start, goal, 0.0)
    fast = pl.plan(occ, start, goal, 0.0)
    assert not prob.allow_leaf and fast.kind == "goal"
    status, path, expansions = _reference_search(prob, 0.0, use_heuristic=False)
    assert path is not None and expansions > fast.expansions
    c0 = pl.settings.c0_m_per_s
    steps = len(path) - 1
    dijkstra = np.linalg.norm(np.diff(path, axis=0), axis=1).sum() + c0 * steps * pl.settings.dt_s
    assert path_cost(fast, c0) == pytest.approx(dijkstra, abs=1e-6)


def test_closed_loop_with_the_real_predictor_forecast(planner: Planner) -> None:
    """The predictor's own forecast (4 s at 0.1 s, 5 cm) for a person walking to the known
    goal across the robot's leg: every plan passes the re-check and the robot arrives."""
    from companion.predictor import Predictor
    from companion.settings import PredictorSettings

    pred = Predictor(PredictorSettings.paper(), PAPER_ROOM, [(-0.17, 2.60)])
    a, b = np.array([1.61, -1.02]), np.array([-0.17, 2.60])
    length = float(np.linalg.norm(b - a))
    ref, t, plan, min_d = START.copy(), 0.0, None, math.inf
    for i in range(250):
        t = round(0.1 * i, 6)
        xy = a + min(0.47 * t, length) * (b - a) / length
        pred.observe(t, xy)
        if i % 5 == 0:
            occ = pred.forecast(t, xy)
            if plan is not None:
                ref, _ = plan.sample(t)
            plan = planner.plan(occ, ref, GOAL, t)
            assert plan.fallback is None
            check_plan_safe(plan, occ, planner.settings, PAPER_ROOM)
        assert plan is not None
        p, _ = plan.sample(t)
        min_d = min(min_d, float(np.hypot(*(p[:2] - xy))))
        if np.allclose(p, GOAL, atol=1e-9):
            break
    assert np.allclose(p, GOAL, atol=1e-9) and t < 14.0
    assert min_d > planner.settings.keep_out_side_m / 2 + BOUND_M[0]


def test_mass_that_left_the_grid_counts_where_the_rectangle_leaves_the_grid() -> None:
    base = empty_forecast(100)
    off = Occupancy(base.grid, 0.0, 0.2, base.sat, base.slack, out_of_room=np.full(101, 0.05))
    near_wall = np.array([-0.27, PAPER_ROOM.y_min_m + 0.1, 1.5])  # its rectangle leaves the grid
    pl = Planner(PlannerSettings.paper(), PAPER_ROOM, BOUND_M)
    plan = pl.plan(off, START, near_wall, 0.0)
    assert not plan.reached_goal and plan.fallback is not None and "keep-out" in plan.fallback
    assert pl.plan(off, START, GOAL, 0.0).reached_goal  # away from the walls it does not count
    lax = Planner(
        dataclasses.replace(PlannerSettings.paper(), count_off_grid_mass=False), PAPER_ROOM, BOUND_M
    )
    assert lax.plan(off, START, near_wall, 0.0).reached_goal
