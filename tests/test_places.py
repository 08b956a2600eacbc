"""Places she stood at become goals of her belief (companion/places.py, Sec. III-C).

The mechanism (docs/montecarlo.md, seed 61): she stands at her start, walks her triangle and,
from its last corner, walks back to the start, which no goal of the scenario names.  Her first
steps back were read as a low-confidence random walk round the corner and the drone, hovering
at its goal on her way, was a second late: 6 of seed 61's 7 violating flights.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.belief import Belief
from companion.grid import Room
from companion.places import StandWatch
from companion.predictor import Predictor
from companion.settings import PredictorSettings
from tests.mcflights import before_and_now, fourth_sitting

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
GOALS = np.array([[-0.17, 2.60], [0.83, -0.70]])
NONE = np.zeros((0, 2))


def test_a_long_stand_away_from_every_goal_is_a_place_when_she_walks_off() -> None:
    w = StandWatch(dwell_s=1.0, radius_m=0.5)
    at = np.array([0.1, 0.2])
    for k in range(12):  # 1.1 s standing
        assert w.step(0.1 * k, at, False, GOALS) is None
    t = 1.1
    for k in range(1, 11):  # she walks off at 0.5 m/s: a place once she is 0.5 m away
        t += 0.1
        assert w.step(t, at + [0.05 * k, 0.0], True, GOALS) is None
    place = w.step(t + 0.1, at + [0.55, 0.0], True, GOALS)
    assert place is not None and np.allclose(place, at)
    assert w.at_m is None  # walking: no stand


def _stand_then_leave(w: StandWatch, at: np.ndarray, stand_s: float, known: np.ndarray):
    t = 0.0
    for _ in range(round(stand_s / 0.1) + 1):
        w.step(t, at, False, known)
        t += 0.1
    return w.step(t, at + [0.6, 0.0], True, known)


def test_a_short_stand_or_one_at_a_known_goal_or_place_is_not_a_place() -> None:
    w = StandWatch(dwell_s=1.0, radius_m=0.5)
    assert _stand_then_leave(w, np.array([0.1, 0.2]), 0.8, GOALS) is None
    at_goal = GOALS[1] + [0.3, 0.2]  # 0.36 m from a known goal
    assert _stand_then_leave(w, at_goal, 2.0, GOALS) is None
    assert _stand_then_leave(w, np.array([1.0, 1.0]), 2.0, np.array([[1.2, 1.1]])) is None
    assert _stand_then_leave(w, np.array([1.0, 1.0]), 2.0, NONE) is not None


def test_a_burst_of_noise_in_a_stand_or_a_slow_walk_makes_no_place() -> None:
    """Mocap noise (5-20 cm jumps) while she stands, then she stands on: no place; a walker who
    slows below the walking threshold for 0.3 s and walks on: no place (0.3 s of standing)."""
    w = StandWatch(dwell_s=1.0, radius_m=0.5)
    rng = np.random.default_rng(2)
    at = np.array([0.4, 0.4])
    for k in range(60):  # 6 s; a burst of noise from 2 s to 2.5 s
        noisy = 2.0 <= 0.1 * k < 2.5
        xy = at + (rng.uniform(-0.2, 0.2, 2) if noisy else 0.0)
        assert w.step(0.1 * k, xy, noisy, GOALS) is None
    assert w.at_m is not None and w.stood_s == pytest.approx(5.4)  # still the same stand
    slow = StandWatch(dwell_s=1.0, radius_m=0.5)
    t, x = 0.0, -1.5
    for k in range(40):  # 0.4 m/s, but 3 steps at 0.1 m/s round k = 10
        v = 0.1 if 10 <= k < 13 else 0.4
        x += v * 0.1
        t += 0.1
        assert slow.step(t, np.array([x, 0.0]), v >= 0.15, GOALS) is None


@pytest.mark.parametrize("dwell_s, radius_m", [(0.0, 0.5), (1.0, -1.0), (float("nan"), 0.5)])
def test_stand_watch_refuses_bad_settings(dwell_s: float, radius_m: float) -> None:
    with pytest.raises(ValueError, match="place"):
        StandWatch(dwell_s=dwell_s, radius_m=radius_m)


@pytest.mark.parametrize("bad", [{"places": -1}, {"places": 1.5}, {"places": True},
                                 {"place_dwell_s": 0.0}, {"place_prior": 1.0},
                                 {"place_prior": 0.0}])  # fmt: skip
def test_predictor_settings_refuse_bad_place_settings(bad: dict) -> None:
    with pytest.raises(ValueError, match="place"):
        PredictorSettings(**bad)


def test_a_new_goal_takes_its_mass_and_forgetting_one_renormalises() -> None:
    b = Belief((0.1, 1.0, 10.0), 2)
    b.add_goal(0.1)
    assert b.probs.shape == (3, 3)
    np.testing.assert_allclose(b.goal_marginal(), [0.45, 0.45, 0.1])
    b.drop_goal(0)
    np.testing.assert_allclose(b.goal_marginal(), [0.45 / 0.55, 0.1 / 0.55])
    with pytest.raises(ValueError):
        b.add_goal(1.0)
    with pytest.raises(ValueError):
        b.drop_goal(5)


def _walk_back(settings: PredictorSettings) -> tuple[Predictor, list[float]]:
    """She stands 1.5 s at S = (-1.0, 0.0), walks 2 s east at 0.5 m/s, stands 2 s, then walks
    back west towards S; returns her belief's mass on "S" over the first 0.6 s back (or on the
    heading goal when there are no places)."""
    p = Predictor(settings, ROOM, GOALS)
    rng = np.random.default_rng(1)
    s, dt = np.array([-1.0, 0.0]), settings.dt_s
    t, xy = 0.0, s.copy()
    plan = [(15, 0.0), (20, 0.05), (20, 0.0)]
    for n, step_m in plan:
        for _ in range(n):
            xy = xy + [step_m, 0.0]
            p.observe(t, xy + rng.normal(0.0, 1e-3, 2))
            t += dt
    back: list[float] = []
    for _ in range(6):
        xy = xy - [0.05, 0.0]
        p.observe(t, xy + rng.normal(0.0, 1e-3, 2))
        t += dt
        gm = p.belief.goal_marginal()
        back.append(float(gm[len(GOALS) + 1]) if p.places_m else float(gm[len(GOALS)]))
    return p, back


def test_walking_back_to_where_she_stood_is_read_as_a_confident_walk_to_it() -> None:
    ours, back = _walk_back(PredictorSettings())
    # S; where she stood before turning back is a place only once she is 0.5 m from it
    assert len(ours.places_m) == 1 and np.allclose(ours.places_m[0], [-1.0, 0.0], atol=0.01)
    assert ours.belief.probs.shape[0] == len(GOALS) + 2  # known goals, heading, the place
    # three steps back and the place holds most of her belief, confidently
    assert back[2] > 0.5 and back[-1] > 0.8
    assert ours.belief.mean_log_beta() > 1.0
    paper, _ = _walk_back(PredictorSettings(places=0))
    assert paper.places_m == [] and paper.belief.probs.shape[0] == len(GOALS) + 1
    # without the place, her heading (still east) cannot explain her: low confidence
    assert paper.belief.mean_log_beta() < ours.belief.mean_log_beta() - 1.0


def test_the_oldest_place_is_forgotten_first() -> None:
    s = PredictorSettings(places=1)
    p = Predictor(s, ROOM, GOALS)
    t = 0.0
    for x in (-1.5, -0.5, 0.5):  # three stands of 1.5 s, 1 m apart, walked between
        for _ in range(15):
            p.observe(t, np.array([x, 0.0]))
            p.observe(t + 0.05, np.array([x + 1e-4, 0.0]))
            t += 0.1
        for k in range(1, 21):
            p.observe(t, np.array([x + 0.05 * k, 0.0]))
            t += 0.1
    assert len(p.places_m) == 1 and np.allclose(p.places_m[0], [0.5, 0.0], atol=0.01)
    assert p.belief.probs.shape[0] == len(GOALS) + 2


def test_a_place_forecast_builds_no_stencil_after_the_warm_up() -> None:
    p, _ = _walk_back(PredictorSettings())
    fresh = Predictor(PredictorSettings(), ROOM, GOALS)
    fresh.warm_stencils()
    p.stencils_built = 0
    occ = p.forecast(10.0, np.array([-0.3, 0.0]))
    assert p.stencils_built == 0  # the place's sets are the warmed heading sets
    assert occ.sat.shape[0] > 1


@pytest.mark.slow
def test_the_drone_is_not_caught_on_her_way_back_to_where_she_started() -> None:
    """Trial 642 of Monte-Carlo seed 61 (a triangle walker; her goals known to the robot but not
    her start, where she stood 1.6 s).  The drone sits at its goal, 0.3 m off her way back from
    the last corner to her start; without places her first steps back read as a random walk and
    the drone was a second late: 13 control steps inside, 0.11 m.  With the place her steps are
    a confident walk to it from the third one on."""
    # the defaults before this sitting: no places, a near-field cell at mass 1 (with the cell at
    # 2 p_th this flight is clean without places too: tests/test_nearfield.py)
    off = fourth_sitting({"places": 0}, nearfield_mass_p_th=None)
    base, before, now = before_and_now(61, 642, off)
    assert before["violations"] > 5 and before["min_distance_m"] < 0.15
    assert now["violations"] == 0 and now["reached_goal"]
    assert now["min_distance_m"] > base.keep_out_side_m / 2 + 0.2


def test_on_the_papers_triangle_walk_her_start_is_learned_and_her_return_is_confident() -> None:
    """The paper's unmodelled-goal environment walked twice (``wary bench --only human_model``):
    her start is a place as she leaves it, and her belief on her second walk back to it is
    more confident than without places (docs/predict.md has the numbers)."""
    from tools.human_model_bench import STAND_S, bench_triangle

    r = bench_triangle()
    assert r["discovered_after_s"] is not None and r["discovered_after_s"] < STAND_S + 3.0
    assert r["mean_log_beta_lap2_with"] > r["mean_log_beta_lap2_without"] + 0.2
    assert r["mean_log_beta_lap1_return"] > r["mean_log_beta_lap1_return_without"] + 0.2
