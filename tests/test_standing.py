"""A standing person is no evidence of her goal or of the model's confidence (PredictorSettings.
standing_is_evidence): the paper's Q ties "stay" with the best heading, so scoring a standing
person's jitter as steps drives the belief to the highest beta, and the forecast of someone who
has not yet chosen where to go becomes its sharpest."""

from __future__ import annotations

import numpy as np

from companion.grid import Room
from companion.predictor import Predictor
from companion.settings import PredictorSettings

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
GOALS = [[-0.17, 2.60], [0.83, -0.70]]


def _stand(settings: PredictorSettings, seconds: float) -> Predictor:
    """She stands at (0.5, 0.5) with the 1 mm jitter of a filtered mocap position."""
    p = Predictor(settings, ROOM, GOALS)
    rng = np.random.default_rng(3)
    for k in range(round(seconds / settings.dt_s) + 1):
        p.observe(k * settings.dt_s, np.array([0.5, 0.5]) + rng.normal(0.0, 1e-3, 2))
    return p


def test_standing_keeps_confidence_where_it_was_and_lets_it_relax() -> None:
    s = PredictorSettings.paper()
    prior = _stand(s, 0.0).belief.mean_log_beta()
    ours = _stand(s, 3.0)
    assert ours.standing_steps == 30 and ours.updates == 30
    # only the HMM time update ran: the belief stays at the (uniform) prior
    assert abs(ours.belief.mean_log_beta() - prior) < 1e-6
    np.testing.assert_allclose(ours.belief.goal_marginal(), [1 / 3] * 3, atol=1e-9)
    # the paper's update scores the jitter as "stay", which ties with walking to the goal
    paper = _stand(s.with_(standing_is_evidence=True), 3.0)
    assert paper.standing_steps == 0
    assert paper.belief.mean_log_beta() > prior + 1.5  # within 3 s, near the top beta (log 10)


def test_a_walking_person_is_still_scored() -> None:
    s = PredictorSettings.paper()
    p = Predictor(s, ROOM, GOALS)
    start = np.array([1.5, -0.9])
    to_goal = (np.array(GOALS[0]) - start) / np.linalg.norm(np.array(GOALS[0]) - start)
    for k in range(31):  # 0.5 m/s straight at the first goal for 3 s
        p.observe(k * s.dt_s, start + 0.05 * k * to_goal)
    assert p.standing_steps == 0
    assert p.belief.goal_marginal()[0] > 0.8 and p.belief.mean_log_beta() > 1.5


def test_standing_at_a_known_goal_is_having_arrived() -> None:
    """At a goal "stay" is the model's best action by two step lengths: scored, the belief
    settles on that goal, where a belief left to relax would send her on to every other goal
    (the drone then waited 0.3 m short of its own goal in sylvia_right_angle while she stood at
    hers, 1.2 m away)."""
    s = PredictorSettings.paper()
    p = Predictor(s, ROOM, GOALS)
    rng = np.random.default_rng(4)
    at = np.array(GOALS[1]) + [0.2, 0.1]  # 0.22 m from the goal: within standing_goal_radius_m
    for k in range(31):
        p.observe(k * s.dt_s, at + rng.normal(0.0, 1e-3, 2))
    assert p.standing_steps == 0
    assert p.belief.goal_marginal()[1] > 0.6 and p.belief.mean_log_beta() > 1.5
