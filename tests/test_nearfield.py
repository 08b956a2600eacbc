"""The kinematic near-field (companion/nearfield.py): disc geometry, the union with the predictor's
forecast in the pipeline, a standing person's keep-out grown by a_max t^2/2, bad input, and a
closed-loop flight (SITL dynamics) with a person walking straight at a hovering robot."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.nearfield import nearfield_grids, nearfield_radii_m, nearfield_sat
from companion.occupancy import Occupancy
from companion.pipeline import Pipeline, PipelineSettings
from companion.planner import PAPER_ROBOT_GOAL_ENU_M, PAPER_ROBOT_START_ENU_M, PAPER_ROOM
from companion.settings import PredictorSettings
from tests.mcflights import before_and_now, fourth_sitting

CELL_M = 0.05


def _pipeline(**kw: object) -> Pipeline:
    return Pipeline(
        PipelineSettings(**kw),  # type: ignore[arg-type]
        PAPER_ROOM,
        [(-0.17, 2.60)],
        np.array([0.1, 0.1, 0.05]),
        np.array(PAPER_ROBOT_START_ENU_M),
        np.array(PAPER_ROBOT_GOAL_ENU_M),
    )


def test_radii_follow_half_a_t_squared_plus_uncertainty_and_stop_at_the_horizon() -> None:
    r = nearfield_radii_m(10, 0.1, 0.5, 2.0, 0.01, 0.1, 3.0, CELL_M)
    t = 0.1 * np.arange(11)
    want = 0.5 * 2.0 * t**2 + 3.0 * (0.01 + 0.1 * t) + CELL_M
    assert np.allclose(r[:6], want[:6])  # t <= 0.5 s
    assert np.all(np.isnan(r[6:]))  # beyond T_nf: nothing
    assert r[5] == pytest.approx(0.25 + 0.18 + 0.05)


def test_disc_is_centred_on_p_plus_v_t_with_mass_one_inside_and_zero_outside() -> None:
    g = _pipeline().grid
    p, v, dt = np.array([0.0, 0.8]), np.array([0.5, -0.2]), 0.2
    r = nearfield_radii_m(5, dt, 1.0, 1.0, 0.0, 0.0, 3.0, g.cell_m)
    occ = nearfield_grids(g, p, v, r, dt)
    xc, yc = g.centers_m()
    for k in range(6):
        c = p + v * dt * k
        d = np.hypot(xc - c[0], yc - c[1])
        assert set(np.unique(occ[k])) <= {0.0, 1.0}
        assert np.all(occ[k][d <= r[k]] == 1.0) and np.all(occ[k][d > r[k]] == 0.0)
        # the mass-weighted centre is the disc's centre (within a cell), its area pi r^2
        m = occ[k].sum()
        assert np.hypot((xc * occ[k]).sum() / m - c[0], (yc * occ[k]).sum() / m - c[1]) < g.cell_m
        if r[k] >= 3 * g.cell_m:  # coarser discs are a handful of cells
            assert m * g.cell_m**2 == pytest.approx(np.pi * r[k] ** 2, rel=0.25)
    # a rectangle touching the disc has mass >= 1 (rejected at any P_th < 1)
    sat = nearfield_sat(g, p, v, np.zeros((2, 2)), np.zeros((2, 2)), dt, 5, 1.0, 1.0, 3.0)
    o = Occupancy(g, 0.0, dt, sat, np.zeros(6))
    c5 = p + v * 1.0
    assert o.rect_mass(5, c5[0] + r[5] - 0.02, c5[0] + r[5] + 0.3, c5[1] - 0.01, c5[1] + 0.01) >= 1
    assert o.rect_mass(5, c5[0] + r[5] + 0.06, c5[0] + r[5] + 0.3, c5[1] - 0.1, c5[1] + 0.1) == 0


def test_bad_input_is_refused_with_a_clear_error() -> None:
    g = _pipeline().grid
    with pytest.raises(ValueError, match="accel_max_mps2"):
        nearfield_radii_m(3, 0.1, 1.0, -1.0, 0.0, 0.0, 3.0, 0.05)
    with pytest.raises(ValueError, match="dt_s"):
        nearfield_radii_m(3, 0.0, 1.0, 1.0, 0.0, 0.0, 3.0, 0.05)
    with pytest.raises(ValueError, match="horizon_s"):
        nearfield_radii_m(3, 0.1, float("nan"), 1.0, 0.0, 0.0, 3.0, 0.05)
    with pytest.raises(ValueError, match="finite"):
        nearfield_grids(g, np.array([np.nan, 0.0]), np.zeros(2), np.ones(3), 0.1)
    with pytest.raises(ValueError, match="covariances"):
        nearfield_sat(g, np.zeros(2), np.zeros(2), np.full((2, 2), np.inf), np.eye(2), 0.1, 3,
                      1.0, 1.0, 3.0)  # fmt: skip
    with pytest.raises(ValueError, match="nearfield_accel_mps2"):
        PipelineSettings(nearfield_accel_mps2=-1.0)
    with pytest.raises(ValueError, match="nearfield_horizon_s"):
        PipelineSettings(nearfield_horizon_s=float("inf"))


def _standing(core: Pipeline, xy: tuple[float, float], t_end_s: float = 2.0) -> None:
    for n in range(int(t_end_s / 0.05) + 1):
        jitter_m = 1e-4 * (-1) ** n  # a bitwise repeat is no news to the tracker (docs)
        core.on_pose("h0", n * 0.05, np.array(xy) + jitter_m)
        core.step(n * 0.05)


def test_pipeline_forecast_is_the_predictor_forecast_plus_the_near_field() -> None:
    # the paper predictor (its 0.1 s steps put one on t = 1 s), 1 m/s^2, 3 sigma
    # at mass 1 a cell (the geometry; the defaults' 2 p_th a cell: the test below)
    nf = {"predictor": PredictorSettings.paper(), "nearfield_accel_mps2": 1.0,
          "nearfield_n_sigma": 3.0, "nearfield_mass_p_th": None}  # fmt: skip
    on, off = _pipeline(nearfield_horizon_s=1.0, **nf), _pipeline(nearfield_horizon_s=0.0, **nf)
    xy = (0.5, 0.5)
    _standing(on, xy)
    _standing(off, xy)
    t = 2.0
    f_on, f_off = on.forecast(t), off.forecast(t)
    assert f_on.dt_s == f_off.dt_s and f_on.n_steps == f_off.n_steps
    dt = f_on.dt_s
    nf = f_on.sat - f_off.sat  # the union bound: the near-field's SAT is added
    assert np.allclose(f_on.slack, f_off.slack)
    g = on.grid
    xc, yc = g.centers_m()
    d = np.hypot(xc - xy[0], yc - xy[1])
    a = on.settings.nearfield_accel_mps2
    kf = on.persons["h0"].tracker.kf
    assert kf is not None
    sigma_p_m = float(np.sqrt(max(kf.P[0, 0], kf.P[2, 2]))) + 1e-3  # covariance grows to t
    sigma_v_mps = float(np.sqrt(max(kf.P[1, 1], kf.P[3, 3])))
    assert sigma_v_mps < 0.2  # a standing track is confident of her speed
    for k in range(f_on.n_steps + 1):
        occ_k = f_on.grid_at(k) - f_off.grid_at(k)
        t_k = k * dt
        if t_k > 1.0 + 1e-9:
            assert np.allclose(nf[k], 0.0)
            continue
        # standing still (v ~ 0): her keep-out grown by a_max t^2/2 (+ 3 sigma + a cell)
        r_min = 0.5 * a * t_k**2 + g.cell_m
        # ... at most by 3 (sigma_p + sigma_v t) of the tracker and the drift of v t (a cell)
        r_max = r_min + 3 * (sigma_p_m + sigma_v_mps * t_k) + g.cell_m
        assert np.all(occ_k[d <= r_min - 1e-9] == pytest.approx(1.0))
        assert np.all(np.abs(occ_k[d > r_max]) < 1e-6)
    # step 10 (1 s): a rectangle 0.55 m from her is rejected only with the near-field
    k1 = round(1.0 / dt)
    args = (xy[0] + 0.52, xy[0] + 0.6, xy[1] - 0.02, xy[1] + 0.02)
    assert f_on.rect_mass(k1, *args) >= 1.0 > 0.01 > f_off.rect_mass(k1, *args)


@pytest.mark.slow
def test_a_person_walking_straight_at_a_hovering_robot_is_avoided() -> None:
    """She stands 1.5 s, then walks east at 0.7 m/s (faster than the robot) along y = 0.8 m
    straight through the robot hovering at (0.2, 0.8), her goal unmodelled (a decoy)."""
    from companion.scenario import load_scenario
    from tools.evaluate import EvalSettings, run_one
    from tools.walkio import Walk

    base = load_scenario("paper-room")
    sc = replace(base, goals_m=((-1.5, 2.4),), robot_start_m=(0.2, 0.8, 1.0),
                 robot_goal_m=(0.2, 0.8, 1.0), human_start_m=(-1.6, 0.8), walk=None,
                 obstacles=())  # fmt: skip
    t = np.arange(0.0, 1.5 + 3.0 / 0.7 + 0.01, 0.05)
    x = np.minimum(-1.6 + 0.7 * np.clip(t - 1.5, 0.0, None), 1.4)
    walk = Walk("h0", t, np.stack([x, np.full_like(t, 0.8)], axis=1), None, "straight-at")
    res = {}
    for horizon_s in (1.0, 0.0):
        # the paper's system with and without a near-field of 1 s, 1 m/s^2, 3 sigma
        pl = replace(PipelineSettings.paper(), nearfield_horizon_s=horizon_s,
                     nearfield_accel_mps2=1.0, nearfield_n_sigma=3.0)  # fmt: skip
        es = EvalSettings(extra_time_s=1.0, pipeline=pl)
        res[horizon_s] = run_one(sc, walk, "infer", es)
    on, off = res[1.0], res[0.0]
    assert on["violations"] == 0
    # she passes through where it hovered: it stepped aside, and with the near-field it keeps
    # well clear (measured 0.81 m on, 0.43 m off; neither enters the keep-out on this walk)
    assert on["min_distance_m"] > 0.6
    assert on["min_distance_m"] > off["min_distance_m"] + 0.2


@pytest.mark.slow
def test_the_defaults_near_field_keeps_clear_of_a_person_setting_off_from_a_stand() -> None:
    """Trial 14 of Monte-Carlo seed 40, the mechanism behind most of the defaults' violations
    before the near-field was on by default (12 of 19 at seed 40: triangle and stop-go walkers).
    She stands 4 s at a corner of her triangle, 0.5 m from the drone waiting for her to clear
    its way; her belief is confident (E[log beta] about 2) in her old heading, so the forecast's
    mass is on the line she came along and the drone waits at P_th (largest marginal 0.0099)
    beside her.  She sets off towards it at 0.6 m/s; the forecast turns a second late, the drone
    (0.25 m/s) cannot get out of the way: 31 control steps inside, 0.03 m.  The near-field (she
    is within a_max t^2 / 2 of where she stands over the next second) keeps the drone out of her
    reach while she stands, so it has the second it needs."""
    base, before, now = before_and_now(40, 14, fourth_sitting(nearfield_horizon_s=0.0))
    assert before["violations"] > 10 and before["min_distance_m"] < 0.1
    assert now["violations"] == 0 and now["reached_goal"]
    assert now["min_distance_m"] > base.keep_out_side_m / 2 + 0.1


def test_a_near_field_cell_weighs_twice_p_th_and_still_rejects_a_plan_touching_it() -> None:
    """The defaults: a cell of her reach holds 2 p_th (a plan touching one is rejected, as at
    mass 1); ``nearfield_mass_p_th=None`` keeps mass 1; 1 or less is refused."""
    on = _pipeline(nearfield_horizon_s=1.0)
    one = _pipeline(nearfield_horizon_s=1.0, nearfield_mass_p_th=None)
    off = _pipeline(nearfield_horizon_s=0.0)
    for p in (on, one, off):
        _standing(p, (0.5, 0.5))
    f_on, f_one, f_off = on.forecast(2.0), one.forecast(2.0), off.forecast(2.0)
    p_th = on.settings.planner.p_th
    cell = (0.52, 0.53, 0.52, 0.53)  # one cell at her feet, step 1
    assert f_on.rect_mass(1, *cell) - f_off.rect_mass(1, *cell) == pytest.approx(2 * p_th)
    assert f_one.rect_mass(1, *cell) - f_off.rect_mass(1, *cell) == pytest.approx(1.0)
    assert f_on.rect_mass(1, *cell) > p_th  # rejected, as at mass 1
    for bad in (1.0, 0.5, float("nan")):
        with pytest.raises(ValueError, match="nearfield_mass_p_th"):
            PipelineSettings(nearfield_mass_p_th=bad)


@pytest.mark.slow
def test_when_every_motion_touches_her_reach_the_drone_leaves_her_predicted_way() -> None:
    """Trial 564 of Monte-Carlo seed 62 (straight walker, the worst-case disturbance): she walks
    at the drone, every motion touches her one-second reach, and the min-risk fallback chose by
    how many cells of that reach it touched (each at mass 1), not by her forecast: 9 control
    steps inside, 0.14 m.  At 2 p_th a cell, the fallback's largest marginal is her forecast's
    and the drone leaves the way she is predicted to walk."""
    base, before, now = before_and_now(62, 564, fourth_sitting(nearfield_mass_p_th=None))
    assert before["violations"] > 3 and before["min_distance_m"] < 0.15
    assert now["violations"] == 0 and now["min_distance_m"] > base.keep_out_side_m / 2 + 0.05
