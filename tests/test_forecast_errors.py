"""tools/forecast_errors.py: the forecast's heading and speed against where people then walk."""

from __future__ import annotations

import numpy as np
import pytest

from companion.settings import PredictorSettings
from tools.forecast_errors import forecast_table, heading_errors, speed_ratios


def straight(speed_mps: float = 0.5, seconds: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, seconds, 0.01)
    return t, np.column_stack([speed_mps * t, np.zeros_like(t)])


def test_a_straight_walker_is_forecast_on_her_line_at_her_speed_over_the_margin() -> None:
    t, xy = straight()
    s = PredictorSettings()
    he = heading_errors(t, xy, s)
    assert len(he[2.0][0]) > 30 and max(he[2.0][0]) < 1e-6 and max(he[2.0][1]) < 1e-6
    r = np.array(speed_ratios(t, xy, s)[1.0])
    # her 0.5 m/s over the forecast's 1.1 x 0.5 (the estimate has converged from its 0.47 prior)
    assert np.median(r) == pytest.approx(1 / 1.1, abs=0.01)


def test_a_right_angle_turn_shows_as_a_heading_error_and_a_sprint_as_a_speed_ratio() -> None:
    t = np.arange(0.0, 8.0, 0.01)
    x = np.where(t < 4, 0.5 * t, 2.0)
    y = np.where(t < 4, 0.0, 0.5 * (t - 4))
    he = heading_errors(t, np.column_stack([x, y]), PredictorSettings())
    assert max(he[2.0][0]) > 40  # before the corner she is forecast straight on
    fast = np.where(t < 4, 0.5 * t, 2.0 + 1.5 * (t - 4))  # then 1.5 m/s
    r = speed_ratios(t, np.column_stack([fast, np.zeros_like(t)]), PredictorSettings())
    assert max(r[1.0]) > 2.0


def test_garbage_tracks_are_refused_and_skipped_in_the_table() -> None:
    with pytest.raises(ValueError, match="at least 2 samples"):
        heading_errors(np.array([0.0]), np.zeros((1, 2)), PredictorSettings())
    with pytest.raises(ValueError, match="increase"):
        speed_ratios(np.array([0.0, 1.0, 0.5]), np.eye(3)[:, :2], PredictorSettings())
    bad = (np.array([0.0]), np.zeros((1, 2)))
    out = forecast_table([("one good, one bad", [straight(), bad])], PredictorSettings())
    assert "one good, one bad (2)" in out and out.count("|") > 10
