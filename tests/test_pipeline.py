"""The pipeline core (companion/pipeline.py), driven with time passed in: fixed-rate belief ticks,
forecast + replan at the replan rate, setpoints along the plan, plans from the reference state,
going round a parked person, a lost person, the methods' beliefs, bad input.

The robot here follows its reference exactly (the pipeline never sees the measured robot state);
the closed loop with the SITL's dynamics is tests/test_eval.py.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from companion.pipeline import (
    Pipeline,
    PipelineSettings,
    hold_plan,
    lost_person_occupancy,
    parse_method,
    splice_plans,
)
from companion.planner import PAPER_ROBOT_GOAL_ENU_M, PAPER_ROBOT_START_ENU_M, PAPER_ROOM, Plan
from companion.settings import PredictorSettings, log_spaced

GOALS_M = [(-0.17, 2.60)]  # the paper room's known goal
BOUND_M = np.array([0.1, 0.1, 0.05])  # tracking-error half-widths
START = np.array(PAPER_ROBOT_START_ENU_M)  # (-0.27, 2.24, 1.5)
GOAL = np.array(PAPER_ROBOT_GOAL_ENU_M)  # (-0.27, -0.80, 1.5)
CONTROL_DT_S = 0.02  # the daemon streams setpoints at 50 Hz
POSE_DT_S = 0.01  # mocap at 100 Hz
STRAIGHT_S = abs(GOAL[1] - START[1]) / 0.25  # 12.16 s at the speed limit

# the paper's walker: start (1.61, -1.02) to the known goal at 0.47 m/s
A_M = np.array([1.61, -1.02])
U = (np.array(GOALS_M[0]) - A_M) / np.linalg.norm(np.array(GOALS_M[0]) - A_M)


def diagonal(t_s: float) -> np.ndarray:
    return A_M + U * 0.47 * t_s


def make(method: str = "infer", goal: np.ndarray | None = GOAL, **kw: object) -> Pipeline:
    return Pipeline(
        PipelineSettings(method=method, **kw),  # type: ignore[arg-type]
        PAPER_ROOM,
        GOALS_M,
        BOUND_M,
        START,
        goal,
    )


def fly(
    core: Pipeline,
    t_end_s: float,
    person: Callable[[float], np.ndarray | None] | None,
    until_goal: bool = False,
) -> dict[str, list]:
    """The lockstep loop of a daemon, without dynamics: poses at 100 Hz, a step and a setpoint
    every control period.  Returns the replan times, the setpoints and the plans."""
    out: dict[str, list] = {"t": [], "pos": [], "vel": [], "replans": [], "plans": [], "ref": []}
    n_pose = 0
    for n in range(round(t_end_s / CONTROL_DT_S) + 1):
        t = n * CONTROL_DT_S
        while person is not None and n_pose * POSE_DT_S <= t + 1e-9:
            xy = person(n_pose * POSE_DT_S)
            if xy is not None:
                core.on_pose("h0", n_pose * POSE_DT_S, xy)
            n_pose += 1
        ref_before, _ = core.setpoint(t)  # the reference the previous plan gives at t
        if core.step(t):
            out["replans"].append(t)
            out["plans"].append(core.plan)
            out["ref"].append(ref_before)
        pos, vel = core.setpoint(t)
        out["t"].append(t)
        out["pos"].append(pos)
        out["vel"].append(vel)
        if until_goal and core.reached_goal(t):
            break
    return out


def test_belief_ticks_at_the_fixed_rate_whatever_the_caller_does() -> None:
    dt = PipelineSettings().predictor.dt_s  # 0.1 s
    # called every control period, poses at 100 Hz
    core = make(goal=None)
    fly(core, 2.0, diagonal)
    assert len(core.timings.belief_ms) == round(2.0 / dt)  # ticks at 0.1, 0.2, ..., 2.0
    assert core.plans == 0  # no goal, no plans
    p = core.persons["h0"]
    assert p.predictor.updates == round(2.0 / dt) - 1  # the first tick only records a position
    # called rarely and fed sparse poses: the ticks are caught up, never skipped or doubled
    sparse = make(goal=None)
    for k in range(7):  # poses every 0.3 s, no step() in between
        sparse.on_pose("h0", 0.3 * k, diagonal(0.3 * k))
    sparse.step(2.0)
    assert len(sparse.timings.belief_ms) == round(2.0 / dt)
    # ticks with a fresh sample observe it, the others only run the HMM time update
    assert sparse.persons["h0"].predictor.updates == 6  # fresh at 0.1(records), 0.4, ..., 1.9
    assert sparse.persons["h0"].next_tick_s == pytest.approx(2.1)


def test_forecast_and_replan_at_the_replan_rate() -> None:
    core = make()
    out = fly(core, 3.0, diagonal)
    period = core.settings.replan_period_s  # 0.2 s
    np.testing.assert_allclose(out["replans"], np.arange(0.0, 3.0 + 1e-9, period), atol=1e-9)
    assert core.plans == 16
    assert len(core.timings.plan_ms) == len(core.timings.forecast_ms) == 16
    for t, plan in zip(out["replans"], out["plans"], strict=True):
        assert plan.times_s[0] == pytest.approx(t)
    # each replan used a forecast made then, from the person's filtered position
    occ = core.last_occupancy
    assert occ is not None and occ.t0_s == pytest.approx(3.0)
    # the forecast's mass is all there (past the near-field's second, which adds its disc)
    assert occ.total_mass(occ.n_steps) + occ.slack[-1] == pytest.approx(1.0, abs=1e-3)
    assert occ.total_mass(0) + occ.slack[0] >= 1.0 - 1e-3
    g = occ.grid_at(0)
    xc, yc = occ.grid.centers_m()
    centre = np.array([(g * xc).sum(), (g * yc).sum()]) / g.sum()
    assert np.linalg.norm(centre - diagonal(3.0)) < 0.03


def test_the_setpoint_is_along_the_plan_within_the_speed_limit() -> None:
    core = make()
    out = fly(core, 6.0, diagonal)
    speed = core.settings.planner.speed_mps
    rng = np.random.default_rng(3)
    for i, plan in enumerate(out["plans"][:-1]):
        t0, t1 = out["replans"][i], out["replans"][i + 1]
        for t in rng.uniform(t0, t1, 5):
            pos, vel = plan.sample(t)
            j = int(np.searchsorted(plan.times_s, t, side="right")) - 1
            if j >= len(plan.times_s) - 1:  # past the plan's end: hold
                np.testing.assert_array_equal(pos, plan.positions_enu_m[-1])
                np.testing.assert_array_equal(vel, 0.0)
                continue
            a, b = plan.positions_enu_m[j], plan.positions_enu_m[j + 1]
            # the position is on the segment a-b, where the plan's time says
            frac = (t - plan.times_s[j]) / (plan.times_s[j + 1] - plan.times_s[j])
            assert 0.0 <= frac <= 1.0
            np.testing.assert_allclose(pos, a + frac * (b - a), atol=1e-12)
            assert np.all(pos >= np.minimum(a, b) - 1e-12) and np.all(
                pos <= np.maximum(a, b) + 1e-12
            )
            # the velocity is the segment's, and within the per-axis speed limit
            np.testing.assert_allclose(
                vel * (plan.times_s[j + 1] - plan.times_s[j]), b - a, atol=1e-12
            )
            assert np.all(np.abs(vel) <= speed + 1e-9)
    # the streamed setpoints move no faster than the limit, across replans too
    pos = np.array(out["pos"])
    step = np.abs(np.diff(pos, axis=0))
    assert np.all(step <= speed * CONTROL_DT_S + 1e-9)
    assert np.all(np.abs(np.array(out["vel"])) <= speed + 1e-9)
    assert pos[-1, 1] < START[1] - 1.0  # and it did fly


def line_plan(
    t0_s: float, p0_m: np.ndarray, vels_mps: list[list[float]], dt_s: float = 0.2
) -> Plan:
    """A plan from p0_m at t0_s, one segment of dt_s per velocity, then hold (as the planner's:
    knots at t0_s + k dt_s, each velocity its segment's)."""
    vel = np.array([*vels_mps, [0.0, 0.0, 0.0]])
    times = t0_s + dt_s * np.arange(len(vel))
    pos = p0_m + np.concatenate([np.zeros((1, 3)), np.cumsum(vel[:-1] * dt_s, axis=0)])
    return replace(hold_plan(p0_m, t0_s), times_s=times, positions_enu_m=pos,
                   velocities_enu_mps=vel, kind="progress")  # fmt: skip


def vehicle_reference_jumps_m(setpoints: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The reference jump the vehicle sees at each control step: ``SimVehicle`` moves its
    reference on at the setpoint's velocity until the next setpoint; the jump is how far the next
    setpoint's position is from where it got to (per control step, largest axis)."""
    from sitl.factory import load_vehicle_and_certificate
    from sitl.vehicle import SimVehicle

    params, cert = load_vehicle_and_certificate()
    sim = SimVehicle(params, cert, ground_z_m=None)
    sim.reset(setpoints[0][0])
    jumps = []
    for n, (pos, vel) in enumerate(setpoints):
        if n > 0:
            sim.advance_to(n * CONTROL_DT_S)
            jumps.append(float(np.max(np.abs(sim.reference_enu_m - pos))))
        sim.set_reference(pos, vel)
    return np.array(jumps)


def test_setpoints_meet_at_a_spliced_knot_an_ulp_after_a_control_step() -> None:
    """Trial 94 of docs/faults.md's overrun row, reduced: a late plan planned ahead by 0.5 s at
    0.7 s starts at 0.7000000000000001 + 0.5 = 1.2000000000000002, one ulp after the control
    step 60 * 0.02 = 1.2.  The plan's own sample there is the segment's before the knot, so a
    vehicle handed that velocity for 20 ms ended 5 mm (0.25 m/s x 20 ms on x and z) from the next
    setpoint.  The setpoint's mean velocity over the control interval meets it."""
    t_plan_s = 0.7000000000000001  # 35 * 0.02 as the lockstep's grid has it
    t_new_s = t_plan_s + 0.5
    assert t_new_s > 60 * CONTROL_DT_S  # the knot is just after a control step
    current = line_plan(0.0, START, [[0.0, -0.25, 0.0]] * 20)  # along y, x and z still
    new = line_plan(t_new_s, current.sample(t_new_s)[0], [[0.25, -0.25, -0.25]] * 10)
    core = make()
    core.plan = splice_plans(current, new, t_plan_s)
    ts = [n * CONTROL_DT_S for n in range(35, 100)]
    setpoints = [core.setpoint(t, CONTROL_DT_S) for t in ts]
    jumps = vehicle_reference_jumps_m(setpoints)
    assert jumps.max() < 1e-9, jumps.max()  # was 5 mm
    speed = core.settings.planner.speed_mps
    assert np.all(np.abs([v for _, v in setpoints]) <= speed * (1 + 1e-9))
    # the old sampler (the plan's velocity at t) on the same plan: the 5 mm jump at the knot
    old = vehicle_reference_jumps_m([core.plan.sample(t) for t in ts])
    assert old.max() == pytest.approx(0.25 * CONTROL_DT_S, rel=1e-6)
    assert ts[int(np.argmax(old)) + 1] == pytest.approx(1.22)  # seen at the step after the knot


def test_a_splice_s_velocities_are_its_segments_at_a_knot_an_ulp_after_now() -> None:
    """The current plan turns at 3 * 0.2 = 0.6000000000000001, one ulp after the control step
    30 * 0.02 = 0.6 where the late plan is spliced in.  That knot is dropped as a duplicate of
    now; the spliced segment from now is the turned one, and its velocity must say so (it was
    the velocity before the turn: Plan.velocities_enu_mps no longer matched the positions)."""
    now_s = 30 * CONTROL_DT_S
    current = line_plan(0.0, START, [[0.0, -0.25, 0.0]] * 3 + [[0.25, 0.0, 0.0]] * 10)
    assert current.times_s[3] > now_s
    new = line_plan(1.4, current.sample(1.4)[0], [[0.0, 0.0, -0.25]] * 3)
    sp = splice_plans(current, new, now_s)
    assert sp.times_s[0] == now_s and sp.times_s[1] == pytest.approx(0.8)
    np.testing.assert_allclose(sp.velocities_enu_mps[0], [0.25, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(
        sp.velocities_enu_mps[:-1] * np.diff(sp.times_s)[:, None],
        np.diff(sp.positions_enu_m, axis=0),
        atol=1e-12,
    )


@pytest.mark.parametrize("knot_s", [1.19, 1.1999, 1.2000000000000002, 1.2])
def test_setpoints_meet_across_a_knot_anywhere_between_control_steps(knot_s: float) -> None:
    """A knot off the control grid (as the daemon's streamer always has: it samples at its own
    clock), where the velocity turns round on y and the plan then ends between two steps: the
    vehicle's reference never jumps, and the mean velocity keeps the per-axis speed limit."""
    a = line_plan(0.0, START, [[0.25, -0.25, 0.0]])
    plan = replace(
        a,
        times_s=np.array([0.0, knot_s, knot_s + 0.31]),
        positions_enu_m=START + np.array([[0, 0, 0], [0.25 * knot_s, -0.25 * knot_s, 0],
                                          [0.25 * knot_s, -0.25 * knot_s + 0.25 * 0.31, 0]]),
        velocities_enu_mps=np.array([[0.25, -0.25, 0.0], [0.0, 0.25, 0.0], [0.0, 0.0, 0.0]]),
    )  # fmt: skip
    setpoints = [plan.setpoint(n * CONTROL_DT_S, CONTROL_DT_S) for n in range(100)]
    assert vehicle_reference_jumps_m(setpoints).max() < 1e-9
    vel = np.array([v for _, v in setpoints])
    assert np.all(np.abs(vel) <= 0.25 * (1 + 1e-9))
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-12)  # held at the end, no overshoot
    old = vehicle_reference_jumps_m([plan.sample(n * CONTROL_DT_S) for n in range(100)])
    assert old.max() > 1e-3  # the instantaneous velocity did jump (2.5 to 10 mm)


def test_setpoint_and_splice_invariants_raise() -> None:
    core = make()
    for bad in (0.0, -0.02, math.nan, math.inf):
        with pytest.raises(ValueError, match="setpoint interval"):
            core.setpoint(0.0, bad)
    # a plan faster than the planner's per-axis speed is refused, never streamed or clipped
    core.plan = line_plan(0.0, START, [[0.0, -0.3, 0.0]])
    with pytest.raises(AssertionError, match="pipeline invariant: setpoint velocity"):
        core.setpoint(0.1)
    # a late plan must start where the current one is at its start
    current = line_plan(0.0, START, [[0.0, -0.25, 0.0]] * 10)
    away = line_plan(1.0, current.sample(1.0)[0] + [0.0, 0.0, 0.01], [[0.25, 0.0, 0.0]])
    with pytest.raises(ValueError, match="starts 0.01"):
        splice_plans(current, away, 0.5)


def test_plans_start_from_the_reference_state() -> None:
    """Each plan starts where the previous plan's reference is at the replan time (not where the
    robot is measured: the pipeline takes no robot measurement at all)."""
    core = make()
    out = fly(core, 4.0, diagonal)
    np.testing.assert_array_equal(out["plans"][0].positions_enu_m[0], START)
    for ref, plan in zip(out["ref"][1:], out["plans"][1:], strict=True):
        np.testing.assert_allclose(plan.positions_enu_m[0], ref, atol=1e-12)
    assert len(out["plans"]) == 21


def _cheb(pos: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return np.max(np.abs(pos[:, :2] - xy[None, :]), axis=1)


def test_a_person_parked_on_the_straight_line_is_gone_round_at_the_right_clearance() -> None:
    # no one: the straight line in the time the speed limit gives
    free = make()
    out = fly(free, 20.0, None, until_goal=True)
    t_free = out["t"][-1]
    # (reached = the reference within goal_tolerance_m = 5.1 cm of the goal: 0.2 s early)
    t_reach = STRAIGHT_S - free.settings.goal_tolerance_m / 0.25
    assert t_free == pytest.approx(t_reach, abs=2 * CONTROL_DT_S)
    assert np.max(np.abs(np.array(out["pos"])[:, 0] - START[0])) < 1e-9
    # a person standing on the line at (-0.27, 0.7), her positions jittering by 0.3 mm
    person = np.array([-0.27, 0.7])
    rng = np.random.default_rng(0)
    core = make()
    out = fly(core, 25.0, lambda t: person + rng.normal(0.0, 3e-4, 2), until_goal=True)
    assert core.reached_goal(out["t"][-1])
    assert core.fallbacks == 0
    pos = np.array(out["pos"])
    cheb = _cheb(pos, person)
    # Proposition 1: the keep-out square (half side l/2) grown by the tracking error box
    # (bound_m each side) never holds the person's mass, so the reference keeps at least
    # l/2 + bound_m from her (Chebyshev, in the plane) - minus at most half a lattice cell where a
    # diagonal move cuts the square's corner between two checked states
    clearance = core.settings.planner.keep_out_side_m / 2 + BOUND_M[0]  # 0.25 m
    assert cheb.min() >= clearance - 0.5 * core.settings.planner.cell_m
    # ... and not much more: it goes round her, not round the room (the near-field's disc round
    # a standing person, a_max T^2 / 2 + a cell at its horizon T, is the berth it adds; the way
    # round where she stands, companion/roundabout.py, steers its progress leaves round the
    # cells her forecast holds above P_th at the window's end, which swings it out 0.05 m
    # further: 0.70 m, 0.65 m before)
    st = core.settings
    nf_m = 0.5 * st.nearfield_accel_mps2 * st.nearfield_horizon_s**2 + core.grid.cell_m
    assert cheb.min() <= clearance + nf_m
    assert np.max(np.abs(pos[:, 0] - START[0])) <= clearance + nf_m + 0.16
    # per-axis speed limit: side-stepping costs little time
    assert out["t"][-1] <= t_free + 3.0


def test_a_lost_person_makes_her_reachable_disk_occupied_and_the_robot_holds() -> None:
    core = make()
    last_seen_s = 3.0
    fly(core, 3.3, lambda t: diagonal(t) if t <= last_seen_s + 1e-9 else None)
    assert not core.persons["h0"].tracker.lost(3.3) and core.fallbacks == 0
    last_xy = diagonal(last_seen_s)
    lost_after = core.settings.tracker.lost_after_s
    # keep stepping without any sample: lost after lost_after_s
    kinds, refs = [], []
    t = 3.3
    while t < 6.0:
        t = round(t + CONTROL_DT_S, 10)
        if core.step(t):
            kinds.append((t, core.plan.kind, core.plan.fallback))
            refs.append(core.setpoint(t)[0])
    assert core.status(6.0)["people"]["h0"]["lost"]
    after = [(tk, kind, fb) for tk, kind, fb in kinds if tk > last_seen_s + lost_after]
    assert after and all(kind in ("hold", "min-risk") and fb for _, kind, fb in after)
    # (the replan at exactly lost_after_s, from the 1 s dropout's wide estimate, falls back too)
    assert core.fallbacks == sum(1 for _, _, fb in kinds if fb) >= len(after)
    # the robot does not press on towards its goal while she may be anywhere: it holds or
    # backs away from her growing disc, never more than a lattice cell nearer its goal
    to_goal = [
        float(np.linalg.norm(r[:2] - GOAL[:2]))
        for tk, r in zip([k[0] for k in kinds], refs, strict=True)
        if tk > 4.1
    ]
    assert to_goal and min(to_goal) > to_goal[0] - 0.05
    # the forecast the planner got: every cell within 1.5 m/s * (unseen + tau) (+ a cell)
    occ = core.last_occupancy
    assert occ is not None
    unseen = occ.t0_s - last_seen_s
    speed = core.settings.lost_speed_mps
    cell = occ.grid.cell_m
    xc, yc = occ.grid.centers_m()
    d = np.hypot(xc - last_xy[0], yc - last_xy[1])
    for k in (0, 5, 10):
        grid_k = occ.grid_at(k)
        r = speed * (unseen + k * occ.dt_s) + cell
        assert np.all(grid_k[d <= r - 1e-9] == 1.0)
        assert np.all(grid_k[d > r + 1e-9] == 0.0)
    # so the robot's goal counts as occupied long before the end of the forecast
    k_goal = math.ceil((np.hypot(*(GOAL[:2] - last_xy)) - cell) / speed / occ.dt_s - unseen)
    hx = hy = core.settings.planner.keep_out_side_m / 2
    assert k_goal < occ.n_steps
    assert occ.rect_mass(k_goal + 1, GOAL[0] - hx, GOAL[0] + hx, GOAL[1] - hy, GOAL[1] + hy) >= 1
    # she is seen again, far from the robot: a new track, and the next plan is a regular one
    assert core.on_pose("h0", 6.0, [1.4, -0.9]) == "accepted"
    assert not core.persons["h0"].tracker.lost(6.0)
    for n in range(1, 30):
        core.on_pose("h0", 6.0 + n * POSE_DT_S, [1.4, -0.9 + 1e-4 * n])
    core.step(6.3)
    assert core.plan.fallback is None and core.plan.kind in ("goal", "progress")


def test_lost_person_occupancy_radii() -> None:
    grid = make(goal=None).grid
    occ = lost_person_occupancy(grid, np.array([0.0, 0.5]), 1.2, 10.0, 0.1, 4, 1.5)
    assert occ.n_steps == 4 and occ.t0_s == 10.0
    xc, yc = grid.centers_m()
    d = np.hypot(xc, yc - 0.5)
    for k in range(5):
        r = 1.5 * (1.2 + 0.1 * k) + grid.cell_m
        assert occ.total_mass(k) == pytest.approx(float(np.sum(d <= r)))
    assert np.all(occ.slack == 0.0)


def test_methods_fixed_and_infer_belief_shapes() -> None:
    goals = [(-0.17, 2.60), (-2.0, 0.78)]
    cores = {}
    paper_model = PredictorSettings.paper().with_(heading_goal=False)  # the paper's goal set
    for m in ("infer", "fixed:10", "fixed:0.05"):
        ps = PipelineSettings(method=m, predictor=paper_model)
        core = Pipeline(ps, PAPER_ROOM, goals, BOUND_M, START, GOAL)
        fly(core, 3.0, diagonal)
        cores[m] = core.persons["h0"].predictor
    inf, f10, f005 = cores["infer"], cores["fixed:10"], cores["fixed:0.05"]
    np.testing.assert_allclose(inf.betas, log_spaced(0.05, 10.0, 10))
    assert inf.belief.probs.shape == (2, 10)  # (goals, betas)
    np.testing.assert_array_equal(f10.betas, [10.0])
    assert f10.belief.probs.shape == (2, 1)
    np.testing.assert_array_equal(f005.betas, [0.05])
    for p in cores.values():
        assert p.belief.probs.sum() == pytest.approx(1.0)
    # she walks straight at the first goal: infer's confidence rises to the top beta, and the
    # confident models tell her goal; beta = 0.05 explains any step, so it hardly can
    assert inf.belief.beta_marginal()[-1] > 0.9
    assert inf.belief.goal_marginal()[0] > 0.99 and f10.belief.goal_marginal()[0] > 0.99
    assert 0.5 < f005.belief.goal_marginal()[0] < 0.7
    # the fixed methods forecast as sharp (fixed:10) or as spread (fixed:0.05) as their beta
    xy = diagonal(3.0)

    def spread(p: object) -> float:
        occ = p.forecast(3.0, xy)  # type: ignore[attr-defined]
        g = occ.grid_at(occ.n_steps)
        xc, yc = occ.grid.centers_m()
        mx, my = (g * xc).sum() / g.sum(), (g * yc).sum() / g.sum()
        return float(np.sqrt((g * ((xc - mx) ** 2 + (yc - my) ** 2)).sum() / g.sum()))

    # (4 s ahead: 0.19 m for beta = 10 and for the confident infer, 0.33 m for beta = 0.05)
    assert spread(f005) > 1.5 * spread(f10)
    assert spread(inf) == pytest.approx(spread(f10), rel=0.1)


@pytest.mark.parametrize("method", ["bogus", "Infer", "fixed:", "fixed:abc", "fixed:-1", "fixed:0",
                                    "fixed:nan", "fixed:inf", ""])  # fmt: skip
def test_unknown_methods_are_refused(method: str) -> None:
    with pytest.raises(ValueError, match="unknown method"):
        parse_method(method)
    with pytest.raises(ValueError, match="unknown method"):
        PipelineSettings(method=method)


def test_method_parsing() -> None:
    assert parse_method("infer") is None
    assert parse_method("fixed:10") == 10.0
    assert parse_method("fixed:0.05") == 0.05


@pytest.mark.parametrize(
    "goal",
    [(5.0, 0.0, 1.5), (-0.27, -1.5, 1.5), (0.0, 0.0, 2.5), (0.0, 0.0, -0.1), (math.nan, 0.0, 1.0)],
)
def test_a_goal_outside_the_room_is_refused(goal: tuple[float, float, float]) -> None:
    with pytest.raises(ValueError, match="not a finite point inside the room"):
        make(goal=np.array(goal))
    core = make()
    with pytest.raises(ValueError, match="not a finite point inside the room"):
        core.set_goal(goal)
    np.testing.assert_array_equal(core.goal_enu_m, GOAL)  # the old goal stays


@pytest.mark.parametrize(
    ("t_s", "xy"),
    [
        (0.1, [math.nan, 0.0]),
        (0.1, [0.0, -math.inf]),
        (math.nan, [0.0, 0.0]),
        (math.inf, [0.0, 0.0]),
    ],
)
def test_a_non_finite_pose_is_refused_and_creates_nobody(t_s: float, xy: list[float]) -> None:
    core = make()
    with pytest.raises(ValueError, match="must be finite"):
        core.on_pose("h0", t_s, xy)
    assert core.persons == {}
    assert core.step(0.0)  # still works
    assert core.plan.fallback is None and core.plan.kind == "progress"


def test_other_bad_inputs() -> None:
    core = make()
    with pytest.raises(ValueError):
        core.on_pose("h0", 0.0, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="time must be finite"):
        core.step(math.nan)
    with pytest.raises(ValueError, match="start must be finite"):
        Pipeline(PipelineSettings(), PAPER_ROOM, GOALS_M, BOUND_M, [math.nan, 0.0, 1.0], GOAL)
    with pytest.raises(ValueError, match="replan_period_s"):
        PipelineSettings(replan_period_s=0.0)
    # a sample from the past is stale, not a crash
    core.on_pose("h0", 1.0, [0.0, 0.0])
    core.on_pose("h0", 1.01, [0.001, 0.0])
    assert core.on_pose("h0", 0.5, [0.0, 0.1]) == "stale"
