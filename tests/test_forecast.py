import numpy as np
import pytest

from companion.forecast import choose_components
from companion.grid import Grid, Room
from companion.occupancy import Occupancy, summed_area
from companion.predictor import Predictor
from companion.settings import PredictorSettings

ROOM = Room(-2.0, 1.66, -1.04, 2.62)
GOALS = np.array([[-0.17, 2.60], [0.78, 1.71], [-2.0, 0.78]])


def _predictor(**kw):
    s = PredictorSettings.paper().with_(horizon_s=2.0, cell_m=0.1, **kw)
    return Predictor(s, ROOM, GOALS)


def test_mass_is_conserved_up_to_reported_slack():
    p = _predictor(drop_weight=0.0)
    occ = p.forecast(0.0, (1.5, -0.9))  # near a corner: the walls must not leak mass
    for k in range(occ.n_steps + 1):
        m = occ.total_mass(k)
        assert m <= 1.0 + 1e-5
        assert m + occ.slack[k] >= 1.0 - 1e-5
    assert occ.slack[-1] < 1e-3
    assert np.all(np.diff(occ.slack) >= 0)


def test_kernel_matches_pure_numpy_reference():
    p = _predictor(drop_weight=0.0)
    p.belief.probs = (
        np.random.default_rng(0)
        .dirichlet(np.ones(p.belief.probs.size))
        .reshape(p.belief.probs.shape)
    )
    fast = p.forecast(0.0, (0.1, 0.4))
    ref = p.forecast(0.0, (0.1, 0.4), use_kernel=False)
    for k in range(fast.n_steps + 1):
        diff = np.abs(fast.grid_at(k) - ref.grid_at(k)).sum()
        # the kernel only differs by what it pruned, which it reports as slack
        assert diff <= fast.slack[k] + 1e-5


def test_rect_mass_matches_direct_sum_and_is_an_upper_bound():
    p = _predictor()
    occ = p.forecast(0.0, (0.0, 0.5))
    rng = np.random.default_rng(7)
    g = occ.grid
    for _ in range(200):
        k = int(rng.integers(0, occ.n_steps + 1))
        x0, x1 = np.sort(rng.uniform(g.x0_m - 0.2, g.x_max_m + 0.2, 2))
        y0, y1 = np.sort(rng.uniform(g.y0_m - 0.2, g.y_max_m + 0.2, 2))
        dense = occ.grid_at(k)
        xc, yc = g.centers_m()
        half = g.cell_m / 2
        touch = (xc + half > x0) & (xc - half < x1) & (yc + half > y0) & (yc - half < y1)
        direct = dense[touch].sum() + occ.slack[k]
        assert occ.rect_mass(k, x0, x1, y0, y1) == pytest.approx(direct, abs=1e-9)


def test_summed_area_table_definition():
    occ = np.random.default_rng(2).random((3, 5, 4))
    sat = summed_area(occ)
    assert sat[1, 3, 2] == pytest.approx(occ[1, :3, :2].sum())
    g = Grid(0.0, 0.0, 1.0, 4, 5)
    o = Occupancy.from_grids(g, 0.0, 0.5, occ)
    np.testing.assert_allclose(o.grid_at(2), occ[2])
    assert o.step_at(0.74) == (1, 2)
    with pytest.raises(ValueError, match="horizon"):
        o.step_at(1.6)
    with pytest.raises(IndexError):
        o.rect_mass(5, 0, 1, 0, 1)


def test_dropped_components_keep_the_bound():
    p = _predictor(drop_weight=0.0)
    probs = np.full(p.belief.probs.shape, 1e-4)
    probs[0, -1] = 1.0
    p.belief.probs = probs / probs.sum()
    full = p.forecast(0.0, (0.3, 0.0))
    p2 = _predictor(drop_weight=5e-3)
    p2.belief.probs = p.belief.probs.copy()
    cheap = p2.forecast(0.0, (0.3, 0.0))
    idx, _, dropped = choose_components(p.belief.probs, 5e-3)
    assert dropped > 0 and idx.size < p.belief.probs.size
    rng = np.random.default_rng(11)
    for _ in range(200):
        k = int(rng.integers(0, full.n_steps + 1))
        x0, y0 = rng.uniform(-2, 1.5), rng.uniform(-1, 2.5)
        r = (k, x0, x0 + rng.uniform(0.05, 1.0), y0, y0 + rng.uniform(0.05, 1.0))
        assert cheap.rect_mass(*r) >= full.rect_mass(*r) - full.slack[k] - 1e-7


def test_confident_forecast_heads_for_the_goal():
    p = _predictor(beta_values=(10.0,), drop_weight=0.0, heading_goal=False)
    p = Predictor(p.settings, ROOM, GOALS[:1])
    occ = p.forecast(0.0, (-0.17, 0.0))  # goal due north, 2.6 m away
    k = occ.n_steps
    north = occ.rect_mass(k, -0.5, 0.2, 0.05, 1.5) - occ.slack[k]
    south = occ.rect_mass(k, -0.5, 0.2, -1.04, -0.05) - occ.slack[k]
    assert north > 0.8 and south < 0.01


def test_garbage_start_is_refused():
    p = _predictor()
    with pytest.raises(ValueError, match="finite"):
        p.forecast(0.0, (np.nan, 0.0))


def test_heading_hypothesis_forecasts_her_straight_walk_to_an_unknown_goal():
    # she walks due east; the only known goal is far north: the heading hypothesis explains her
    s = PredictorSettings.paper().with_(horizon_s=2.0, cell_m=0.1)
    p = Predictor(s, ROOM, GOALS[:1])
    for i in range(25):
        p.observe(0.1 * i, (-1.5 + 0.045 * i, -0.5))
    goal_post = p.belief.goal_marginal()
    assert goal_post[-1] > 0.9  # the heading hypothesis
    assert p.belief.mean_log_beta() > 1.5
    occ = p.forecast(2.4, (-1.5 + 0.045 * 24, -0.5))
    k = occ.n_steps
    east = occ.rect_mass(k, -0.4, 1.66, -1.04, 0.0) - occ.slack[k]
    assert east > 0.8
    off = _predictor(heading_goal=False)
    off = Predictor(off.settings, ROOM, GOALS[:1])
    for i in range(25):
        off.observe(0.1 * i, (-1.5 + 0.045 * i, -0.5))
    assert off.belief.mean_log_beta() < 0.0  # without it she looks irrational


def test_wide_and_narrow_kernels_agree_with_the_reference():
    from companion import forecast as fc

    s = PredictorSettings.paper().with_(horizon_s=3.0, cell_m=0.05, drop_weight=0.0)
    p = Predictor(s, ROOM, GOALS)
    assert p.grid.nx >= fc.WIDE_GRID_CELLS  # this grid takes the wide kernel
    st = p.stencils()
    idx, w, _ = fc.choose_components(p.belief.probs[:3], 0.0)
    w = w / w.sum()
    si, sw = fc.start_splat(p.grid, np.array([0.2, 0.6]))
    n = 20
    outs = []
    for kernel in (fc._propagate_kernel_r1, fc._propagate_kernel_r1_wide):
        occ = np.zeros((n + 1, p.grid.ny, p.grid.nx))
        pruned = np.zeros(n + 1)
        kernel(st.gather, idx, w, si, sw, n, 1e-7, occ, pruned)
        outs.append((occ, pruned))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])
    ref = fc.propagate_reference(st, idx, w, si, sw, n)
    for k in range(n + 1):
        assert np.abs(outs[1][0][k] - ref[k]).sum() <= outs[1][1][: k + 1].sum() + 1e-5
