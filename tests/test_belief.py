import numpy as np
import pytest

from companion.belief import Belief, hmm_transition, measurement_update, time_update
from companion.grid import Room
from companion.human_model import action_directions, observed_step_loglik
from companion.predictor import Predictor, SpeedEstimator
from companion.settings import PredictorSettings

ROOM = Room(-2.0, 1.66, -1.04, 2.62)
GOALS = np.array([[-0.17, 2.60], [0.78, 1.71]])


def test_hmm_transition_matches_definition():
    n, eps = 6, 0.1
    t = hmm_transition(n, eps)
    assert np.allclose(t.sum(axis=1), 1.0)  # row-stochastic
    assert t[0, 0] == pytest.approx(1 - eps + eps / n)
    assert t[0, 1] == pytest.approx(eps / n)
    b = np.random.default_rng(1).dirichlet(np.ones(n))
    np.testing.assert_allclose(t.T @ b, time_update(b, eps))
    # the uniform distribution is stationary, and repeated updates converge to it
    u = np.full(n, 1 / n)
    np.testing.assert_allclose(t.T @ u, u)
    bb = b.copy()
    for _ in range(500):
        bb = time_update(bb, eps)
    np.testing.assert_allclose(bb, u, atol=1e-12)
    assert time_update(b, eps).min() >= eps / n  # never collapses


def test_measurement_update_is_bayes():
    b = np.array([0.2, 0.3, 0.5])
    ll = np.log(np.array([0.1, 0.6, 0.3]))
    post = measurement_update(b, ll)
    expect = b * np.exp(ll) / (b * np.exp(ll)).sum()
    np.testing.assert_allclose(post, expect)
    with pytest.raises(ValueError):
        measurement_update(b, np.array([0.0, np.nan, 0.0]))


def _walk(n=12, dt=0.1, speed=0.45, heading=np.pi / 2, start=(0.2, -0.5)):
    rng = np.random.default_rng(3)
    t = np.arange(n) * dt
    d = speed * dt * np.array([np.cos(heading), np.sin(heading)])
    xy = np.asarray(start) + np.arange(n)[:, None] * d + rng.normal(0, 0.004, (n, 2))
    return t, xy


def test_predictor_belief_matches_brute_force_bayes_over_steps():
    s = PredictorSettings.paper().with_(
        beta_values=(0.05, 0.5, 2.0, 10.0), epsilon=0.03, heading_goal=False
    )
    p = Predictor(s, ROOM, GOALS)
    t, xy = _walk()
    dirs = action_directions(s.n_headings)
    n = GOALS.shape[0] * 4
    trans = hmm_transition(n, s.epsilon)
    brute = np.full(n, 1 / n)
    speed = SpeedEstimator(s)
    for i, (ti, xi) in enumerate(zip(t, xy, strict=True)):
        p.observe(ti, xi)
        if i == 0:
            continue
        step = xi - xy[i - 1]
        speed.update(float(np.hypot(*step)), 0.1)
        lik = np.exp(
            observed_step_loglik(xy[i - 1], step, GOALS, s.beta_values, speed.used_mps * 0.1, dirs)
        ).ravel()
        brute = trans.T @ brute
        brute = lik * brute / (lik * brute).sum()
    np.testing.assert_allclose(p.belief.probs.ravel(), brute, rtol=1e-9, atol=1e-12)
    # walking due north from (0.2, -0.5) points at goal 0 ((-0.17, 2.6)) more than goal 1
    assert p.belief.goal_marginal()[0] > 0.5


def test_belief_never_collapses_on_awkward_steps():
    s = PredictorSettings.paper()
    p = Predictor(s, ROOM, GOALS)
    p.observe(0.0, (1.60, 0.0))
    p.observe(0.1, (1.70, 0.0))  # a step out of the room (mocap noise at the wall)
    p.observe(0.2, (1.70, 0.0))  # zero-length step: a repeated sample, no measurement
    p.observe(0.3, (-0.17, 2.60))  # a jump onto the goal
    p.observe(0.4, (-0.17, 2.60 + 1e-4))  # standing on the goal
    p.observe(0.5, (8.0, 8.0))  # a teleport far outside
    p.observe(0.6, (8.0, 8.0 + 1e-3))
    probs = p.belief.probs
    assert np.all(np.isfinite(probs)) and probs.sum() == pytest.approx(1.0)
    assert probs.min() >= s.epsilon / probs.size * 0.999  # every hypothesis keeps its floor
    assert p.skipped_repeats == 1
    with pytest.raises(ValueError, match="increase"):
        p.observe(0.6, (0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        p.observe(0.7, (np.nan, 0.0))


def test_speed_is_estimated_online_and_ignores_standing():
    s = PredictorSettings.paper()
    p = Predictor(s, ROOM, GOALS)
    t, xy = _walk(n=60, speed=0.8)
    for ti, xi in zip(t, xy, strict=True):
        p.observe(ti, xi)
    assert p.speed.used_mps == pytest.approx(0.8, abs=0.05)
    for k in range(30):  # she stops: small jitter only
        p.observe(t[-1] + 0.1 * (k + 1), xy[-1] + 1e-3 * (k % 2))
    assert p.speed.used_mps == pytest.approx(0.8, abs=0.05)


def test_belief_class_marginals():
    b = Belief((0.05, 1.0, 10.0), 2)
    assert b.beta_marginal() == pytest.approx([1 / 3] * 3)
    assert b.goal_marginal() == pytest.approx([0.5, 0.5])
    assert b.mean_log_beta() == pytest.approx(np.mean(np.log([0.05, 1.0, 10.0])))
