"""The forecast walks at her cruise speed, along a spread of headings round hers.

Two mechanisms of the violating Monte-Carlo flights of seed 64 (docs/montecarlo.md, "Seeds 65-67"):
she slowed into a corner and stood, the speed estimate fell with her (0.34 m/s for a 0.6 m/s
walker) and the forecast of her setting off again was 40 % short; and a confident walker whose
heading estimate was 12 degrees off her line was forecast so narrowly that the drone, fleeing
along her line 0.3 m beside the forecast, was caught.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.grid import Room
from companion.predictor import Predictor, SpeedEstimator
from companion.settings import PredictorSettings

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
GOALS = np.array([[-0.17, 2.60], [0.83, -0.70]])


def walk_then_stop(sp: SpeedEstimator) -> None:
    """5 s at 0.6 m/s, then a 1.5 s slow-down to 0.15 m/s, in 0.1 s steps."""
    for _ in range(50):
        sp.update(0.06, 0.1)
    for v in np.linspace(0.6, 0.15, 16):
        sp.update(v * 0.1, 0.1)


def test_the_forecast_keeps_her_cruise_speed_through_a_slow_down_and_a_stand() -> None:
    sp = SpeedEstimator(PredictorSettings())
    walk_then_stop(sp)
    assert sp.used_mps < 0.42  # the estimate fell with her
    assert sp.forecast_mps > 0.55  # her cruise speed did not
    for _ in range(300):  # 30 s standing: no walking step, nothing decays
        sp.update(0.001, 0.1)
    assert sp.forecast_mps > 0.55
    paper = SpeedEstimator(PredictorSettings(speed_cruise_tau_s=0.0))
    walk_then_stop(paper)
    assert paper.forecast_mps == paper.used_mps < 0.42


def test_a_slower_walker_brings_her_cruise_speed_down_over_its_time_constant() -> None:
    sp = SpeedEstimator(PredictorSettings())  # tau_c = 10 s
    for _ in range(50):
        sp.update(0.06, 0.1)
    for _ in range(300):  # 30 s at 0.3 m/s: 3 time constants
        sp.update(0.03, 0.1)
    assert sp.used_mps == pytest.approx(0.3, abs=0.01)
    assert 0.3 < sp.forecast_mps < 0.3 + 0.3 * np.exp(-3.0) + 0.01


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_settings_refuse_a_bad_cruise_time_constant(bad: float) -> None:
    with pytest.raises(ValueError, match="speed_cruise_tau_s"):
        PredictorSettings(speed_cruise_tau_s=bad)


@pytest.mark.parametrize("bad", [-1, 16, True, 1.5])
def test_settings_refuse_a_bad_heading_spread(bad: object) -> None:
    with pytest.raises(ValueError, match="heading_spread_quanta"):
        PredictorSettings(heading_spread_quanta=bad)  # type: ignore[arg-type]


def confident_walker(spread: int, heading_rad: float = 0.0) -> tuple[Predictor, float, np.ndarray]:
    """A predictor that watched her walk 0.8 m at 0.5 m/s along ``heading_rad``."""
    p = Predictor(PredictorSettings(heading_spread_quanta=spread, places=0), ROOM, GOALS)
    u = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    x = np.array([-0.2, 0.8]) - 0.8 * u
    t = 0.0
    for _ in range(17):
        p.observe(t, x)
        t += 0.1
        x = x + 0.05 * u
    return p, t, x


def lateral_mass_beyond(occ: object, k: int, y0_m: float, d_m: float) -> float:
    g = occ.grid  # type: ignore[attr-defined]
    dens = np.diff(np.diff(occ.sat[k], axis=0), axis=1)  # type: ignore[attr-defined]
    ys = g.y0_m + (np.arange(g.ny) + 0.5) * g.cell_m
    return float(dens[np.abs(ys - y0_m) > d_m].sum())


def test_the_heading_spread_covers_her_line_a_quantum_off_and_keeps_the_mass() -> None:
    masses = {}
    for spread in (0, 1):
        p, t, x = confident_walker(spread)
        assert p.belief.mean_log_beta() > 1.5 and p.belief.goal_marginal()[-1] > 0.95
        occ = p.forecast(t, x)
        k = int(round(2.0 / occ.dt_s))
        masses[spread] = lateral_mass_beyond(occ, k, x[1], 0.25)
        total = occ.sat[:, -1, -1] + occ.slack
        # the mixture's weights sum to 1: no mass made or lost (beyond pruning's 1e-7 scale)
        assert np.all(np.abs(total - 1.0) < 1e-5)
    # 2 s ahead, her mass more than 0.25 m beside the heading's line (measured: 0.009, 0.067)
    assert masses[0] < 0.02 and masses[1] > 0.04


def test_the_spread_across_the_heading_wrap_builds_no_stencil_in_flight() -> None:
    p, t, x = confident_walker(1, heading_rad=np.pi)  # quantum 16 of 32: neighbours 15 and -15
    p.warm_stencils()
    built = p.stencils_built
    p.forecast(t, x)
    assert p.stencils_built == built


@pytest.mark.slow
def test_a_walker_setting_off_from_her_corner_at_cruise_speed_does_not_catch_the_drone() -> None:
    """Seed 64, trial 92 (docs/montecarlo.md, "Seeds 65-67"): a triangle walker (0.48 m/s) stands at
    her last corner; the estimate has fallen to 0.34 m/s, and the drone waits at P_th 0.67 m
    from her on her way back to her start.  She sets off; the forecast, at 0.37 m/s, lets the
    min-risk motion run ahead of her along her line: 10 control steps inside, 0.15 m."""
    from tests.mcflights import before_and_now, fourth_sitting

    _, before, now = before_and_now(64, 92, fourth_sitting())
    assert before["violations"] > 5 and before["min_distance_m"] < 0.2
    assert now["violations"] == 0 and now["min_distance_m"] > 0.3 and now["reached_goal"]
