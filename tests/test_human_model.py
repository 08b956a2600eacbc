import numpy as np
import pytest

from companion.human_model import (
    action_directions,
    log_policy,
    observed_step_loglik,
    q_values,
)

DIRS = action_directions(16)


def policy(x, g, beta, step=0.1):
    return np.exp(log_policy(q_values(x, g, step, DIRS), beta))


def test_policy_normalised_for_all_betas():
    for beta in (0.05, 0.5, 10.0):
        p = policy([0.0, 0.0], [2.0, 1.0], beta)
        assert p.sum() == pytest.approx(1.0)
        assert np.all(p > 0)


def test_beta_ten_is_confident_and_beta_small_is_near_uniform():
    # goal due east: heading 0 (action 1) is best, and ties with "stay" under the paper's Q
    p10 = policy([0.0, 0.0], [3.0, 0.0], 10.0)
    best_lobe = p10[0] + p10[1] + p10[2] + p10[16]  # stay + best heading and its two neighbours
    assert best_lobe > 0.85
    assert p10[9] < 1e-8  # walking straight away from the goal
    p005 = policy([0.0, 0.0], [3.0, 0.0], 0.05)
    assert p005.max() / p005.min() < 1.11  # exp(0.05 * 2): within about 10 % of uniform


def test_q_is_in_step_lengths():
    q = q_values([0.0, 0.0], [5.0, 0.0], 0.2, DIRS)
    # best heading and worst heading differ by exactly two step lengths
    assert q[1] - q[9] == pytest.approx(2.0, abs=1e-9)
    assert q[0] == pytest.approx(q[1])  # stay ties with the best heading (paper's Q)


def test_observed_step_likelihood_matches_definition():
    x, u, g = np.array([0.3, -0.2]), np.array([0.05, 0.02]), np.array([1.0, 1.0])
    betas = np.array([0.05, 1.0, 10.0])
    ll = observed_step_loglik(x, u, [g], betas, 0.06, DIRS)
    for bi, b in enumerate(betas):
        q_obs = -(np.linalg.norm(u) + np.linalg.norm(x + u - g)) / 0.06
        q_all = q_values(x, g, 0.06, DIRS)
        expect = b * q_obs - np.log(np.exp(b * q_all).sum())
        assert ll[0, bi] == pytest.approx(expect, rel=1e-12)


def test_person_on_goal_and_garbage():
    ll = observed_step_loglik([1.0, 1.0], [0.0, 0.001], [[1.0, 1.0]], [0.05, 10.0], 0.05, DIRS)
    assert np.all(np.isfinite(ll))
    assert ll[0, 1] > ll[0, 0]  # standing on the goal is what a confident model expects
    with pytest.raises(ValueError, match="finite"):
        observed_step_loglik([np.nan, 0], [0, 0], [[1, 1]], [1.0], 0.05, DIRS)
    with pytest.raises(ValueError, match="positive"):
        q_values([0, 0], [1, 1], 0.0, DIRS)
