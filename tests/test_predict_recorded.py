"""The predictor on the recorded pilot walks in the paper's room (../shared/data)."""

import numpy as np
import pytest

from companion.predictor import Predictor
from companion.scenario import load_scenario
from companion.settings import PredictorSettings
from tools.replay import resample
from tools.walkio import load_walk


def _run(shared_data, name):
    sc = load_scenario("pilot-room")  # known goals include each walk's destination
    w = load_walk(shared_data / "pilot_walks_same_room" / f"sylvia_{name}.bag")
    s = PredictorSettings.paper()
    t, xy = resample(w, s.dt_s)
    p = Predictor(s, sc.room, sc.goals_m)
    m = []
    for ti, xi in zip(t, xy, strict=True):
        p.observe(ti, xi)
        m.append(p.belief.mean_log_beta())
    speed = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T) / s.dt_s]
    walking = np.flatnonzero(speed > 0.25)
    in_walk = (t >= t[walking[0]]) & (t <= t[walking[-1]])
    return t, xy, np.asarray(m), in_walk


def test_diagonal_keeps_confidence_high(shared_data):
    t, xy, m, in_walk = _run(shared_data, "diagonal")
    # E[log beta] = log 10 = 2.30 is full confidence; log(0.05) = -3.0 none
    assert m[in_walk].min() > 1.5
    assert np.median(m[in_walk]) > 2.2


def test_turn_around_drops_confidence_within_a_second(shared_data):
    t, xy, m, in_walk = _run(shared_data, "turn_around")
    i_turn = int(np.argmax(np.hypot(*(xy - xy[0]).T)))  # farthest from the start: the turn
    before = m[(t >= t[i_turn] - 2.5) & (t < t[i_turn] - 0.5)]
    after = m[(t >= t[i_turn] - 0.5) & (t <= t[i_turn] + 1.0)]
    assert before.mean() > 2.0
    assert after.min() < before.mean() - 1.5


@pytest.mark.slow
def test_on_phone_wandering_drives_confidence_down(shared_data):
    t, xy, m, in_walk = _run(shared_data, "on_phone")
    _, _, m_diag, in_walk_diag = _run(shared_data, "diagonal")
    # wandering she is unexplained at times: confidence falls far below anything the diagonal
    # walk ever shows (E[log beta] 1.5 lower), and well below full confidence (log 10 = 2.30)
    assert m[in_walk].min() < m_diag[in_walk_diag].min() - 1.5
    assert m[in_walk].min() < 0.5
