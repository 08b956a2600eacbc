"""``wary eval --monte-carlo N`` (tools/montecarlo_eval.py): the Clopper-Pearson interval against
known values, the trial generator (deterministic in its seed, every draw inside its constraints),
a small run through the real machinery (pipeline, SITL dynamics, FaSTrack controller), injected
failures that the counts must catch, the bounded-gust spec, and the command's refusals.

About 40 s on 2 busy cores: the flights are the cost, so there are few and they are short.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom

from companion.scenario import load_scenario
from sitl.disturbance import make_disturbance
from sitl.errors import SitlError
from sitl.factory import load_vehicle_and_certificate
from tools.cli import main as wary_main
from tools.montecarlo_eval import (
    KINDS,
    MonteCarloSettings,
    Trial,
    build_walk,
    clopper_pearson,
    draw_trial,
    draw_trials,
    goal_clearance_m,
    max_violations_allowed,
    nearfield_reach_m,
    replay,
    run_trials,
    summarise,
)

JSON_FIELDS = ("runs", "violation_runs", "violation_rate", "violation_rate_upper95",
               "tracking_escapes", "p_th", "violation_rate_lower95", "claim_holds", "violating",
               "rows", "seed", "command")  # fmt: skip


@pytest.fixture(scope="module")
def room_scenario():  # type: ignore[no-untyped-def]
    return load_scenario("paper-room")


@pytest.fixture(scope="module")
def bound_m() -> np.ndarray:
    return np.asarray(load_vehicle_and_certificate()[1].bound_m)


# ---------------------------------------------------------------------------------- statistics


def test_a_goal_her_final_stand_closes_is_counted_apart(room_scenario, bound_m) -> None:  # type: ignore[no-untyped-def]
    from tools.evaluate import EvalSettings
    from tools.walkio import Walk

    trial = draw_trial(5, 0, room_scenario, bound_m)
    gx, gy = trial.robot_goal_m[:2]
    half_m = 0.5 * room_scenario.keep_out_side_m + float(bound_m[0])

    def stand_at(x: float, y: float) -> Walk:
        return Walk("p", np.array([0.0, 1.0]), np.array([[0.0, 0.0], [x, y]]), None, "test")

    assert goal_clearance_m(trial, stand_at(gx + 0.1, gy), room_scenario, bound_m) == 0.0
    d = goal_clearance_m(trial, stand_at(gx + half_m + 0.3, gy), room_scenario, bound_m)
    assert d == pytest.approx(0.3)
    reach_m = nearfield_reach_m(EvalSettings())
    assert reach_m == pytest.approx(0.25)  # 0.5 m/s^2 over the 1 s horizon, the defaults
    t = {"seed": 5, "index": 0, "kind": "straight"}
    base = {"violated": False, "tracking_escape": False, "tracking_ratio": 0.5,
            "min_distance_m": 1.0, "fallbacks": 0, "sim_s": 10.0, "wall_s": 1.0}  # fmt: skip
    rows = [
        {**base, "reached_goal": True, "goal_clearance_m": 0.1, "trial": t},
        {**base, "reached_goal": False, "goal_clearance_m": 0.1, "trial": t},
        {**base, "reached_goal": False, "goal_clearance_m": 0.3, "trial": {**t, "index": 7}},
        {**base, "reached_goal": True, "goal_clearance_m": 2.0, "trial": t},
    ]
    for r in rows:
        r["trial"] = {**r["trial"], "disturbance": "none", "goals_known": True}
    g = summarise(rows, room_scenario.p_th, goal_reach_m=reach_m)["goals"]
    assert (g["reached"], g["closed_runs"], g["closed_missed"]) == (2, 2, 1)
    assert (g["open_runs"], g["open_missed"]) == (2, 1)
    assert [(m["seed"], m["index"]) for m in g["open_missed_trials"]] == [(5, 7)]


def test_clopper_pearson_known_values() -> None:
    # k = 0: the upper limit solves (1 - p)^n = alpha/2 (two-sided 95 %), the "rule of 3.7"
    lo, hi = clopper_pearson(0, 1000)
    assert lo == 0.0
    assert hi == pytest.approx(1.0 - 0.025 ** (1.0 / 1000.0), rel=1e-9)
    assert hi == pytest.approx(0.003682, abs=1e-6)
    # k = n mirrors it
    lo, hi = clopper_pearson(1000, 1000)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** (1.0 / 1000.0), rel=1e-9)
    # the textbook example 5 of 10: [0.1871, 0.8129]
    lo, hi = clopper_pearson(5, 10)
    assert (lo, hi) == (pytest.approx(0.187086, abs=1e-6), pytest.approx(0.812914, abs=1e-6))
    # the defining property, checked with the binomial itself (not the beta quantile):
    # P(X <= k | upper) = alpha/2 and P(X >= k | lower) = alpha/2
    for k, n in ((3, 1000), (1, 20), (17, 400)):
        lo, hi = clopper_pearson(k, n)
        assert binom.cdf(k, n, hi) == pytest.approx(0.025, rel=1e-6)
        assert binom.sf(k - 1, n, lo) == pytest.approx(0.025, rel=1e-6)
        assert lo < k / n < hi
    # 99 % is wider than 95 %
    assert clopper_pearson(3, 1000, 0.99)[1] > clopper_pearson(3, 1000)[1]


def test_violation_runs_allowed_at_p_th_one_percent() -> None:
    assert max_violations_allowed(1000, 0.01) == 3  # upper95(3/1000) = 0.874 %, (4/1000) = 1.02 %
    assert clopper_pearson(3, 1000)[1] < 0.01 < clopper_pearson(4, 1000)[1]
    # with none at all, n >= ln(0.025) / ln(0.99) = 367.04 flights are needed
    assert max_violations_allowed(368, 0.01) == 0
    assert max_violations_allowed(367, 0.01) == -1
    assert max_violations_allowed(100, 0.01) == -1


@pytest.mark.parametrize(
    "k, n, conf",
    [(-1, 10, 0.95), (11, 10, 0.95), (0, 0, 0.95), (1.5, 10, 0.95), (1, 10, 1.0), (1, 10, 0.0),
     (True, 10, 0.95), (1, 10, math.nan)],
)  # fmt: skip
def test_clopper_pearson_refuses_garbage(k, n, conf) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError):
        clopper_pearson(k, n, conf)


# ---------------------------------------------------------------------------------- the draws


def test_trials_are_deterministic_in_the_seed_and_inside_their_constraints(
    room_scenario, bound_m
) -> None:  # type: ignore[no-untyped-def]
    mc = MonteCarloSettings()
    room = room_scenario.room
    trials = draw_trials(3, 16, room_scenario, bound_m)
    # the same seed gives the same trials; trial i does not depend on N; another seed differs
    assert draw_trials(3, 4, room_scenario, bound_m) == trials[:4]
    assert draw_trial(3, 13, room_scenario, bound_m) == trials[13]
    assert draw_trials(4, 3, room_scenario, bound_m) != trials[:3]
    half = 0.5 * room_scenario.keep_out_side_m + float(max(bound_m[:2]))
    kinds, dists = set(), set()
    for t in trials:
        kinds.add(t.kind)
        dists.add(t.disturbance.split(":")[0])
        for p in (t.robot_start_m, t.robot_goal_m):
            assert room.contains_xy(p[0], p[1], -mc.robot_margin_m), p
            assert mc.robot_z_range_m[0] <= p[2] <= mc.robot_z_range_m[1]
            # the tracking box round it is inside the room
            assert room.contains_xy(p[0], p[1], -float(max(bound_m[:2])))
        s, g = np.array(t.robot_start_m[:2]), np.array(t.robot_goal_m[:2])
        person0 = np.array(t.points_m[0])
        assert np.linalg.norm(s - g) >= mc.min_robot_leg_m
        assert np.linalg.norm(s - person0) >= mc.start_clearance_m
        assert np.max(np.abs(g - person0)) > half  # the goal is not in her keep-out at t = 0
        assert mc.speed_range_mps[0] <= t.speed_mps <= mc.speed_range_mps[1]
        for p in t.points_m:
            assert room.contains_xy(p[0], p[1], -mc.person_margin_m)
        if t.disturbance.startswith("gusts:"):
            scale = float(t.disturbance.split(":")[1])
            assert 0.0 < scale <= 1.0  # within the calibrated bound
        assert t.disturbance in ("none", "worst") or t.disturbance.startswith("gusts:")
        # the walk: inside the room, from her first point, at about the drawn speed
        w = build_walk(t, room)
        assert all(room.contains_xy(float(x), float(y)) for x, y in w.xy_m)
        assert np.allclose(w.xy_m[0], t.points_m[0], atol=0.02)
        if t.goals_known:
            assert any(np.allclose(g_, p_) for g_ in t.known_goals_m for p_ in t.points_m[1:])
        else:
            assert min(np.linalg.norm(np.array(t.known_goals_m[0]) - p_) for p_ in t.points_m) >= 1
    assert kinds == set(KINDS) and dists == {"none", "gusts", "worst"}
    assert any(t.goals_known for t in trials) and not all(t.goals_known for t in trials)


@pytest.mark.parametrize("seed, index", [(-1, 0), (0, -2), (1.5, 0), (True, 0)])
def test_draw_refuses_bad_seeds(seed, index, room_scenario, bound_m) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError):
        draw_trial(seed, index, room_scenario, bound_m)


def test_settings_refuse_garbage() -> None:
    with pytest.raises(ValueError, match="speed_range_mps"):
        MonteCarloSettings(speed_range_mps=(0.7, 0.3))
    with pytest.raises(ValueError, match="p_known_goal"):
        MonteCarloSettings(p_known_goal=1.5)
    with pytest.raises(ValueError, match="disturbance_weights"):
        MonteCarloSettings(disturbance_weights=(0.5, 0.5, 0.5))


def test_bounded_gusts_spec() -> None:
    v = load_vehicle_and_certificate()[0]
    d = make_disturbance("gusts:0.5:0.25", v)
    assert d.dv_max_mps == pytest.approx(0.5 * v.dv_max_mps)
    assert d.da_max_mps2 == pytest.approx(0.5 * v.da_max_mps2)
    assert d.period_s == 0.25  # type: ignore[attr-defined]
    assert make_disturbance("gusts:1", v).dv_max_mps == pytest.approx(v.dv_max_mps)
    for bad, why in (("gusts:0", "scale"), ("gusts:1.5", "overload"), ("gusts:x", "SCALE"),
                     ("gusts:nan", "scale"), ("gusts:0.5:-1", "period"),
                     ("gusts:0.5:1:2", "SCALE")):  # fmt: skip
        with pytest.raises(SitlError, match=why):
            make_disturbance(bad, v)


# ----------------------------------------------------------------------- the real machinery


def _injected(room_scenario, kind: str) -> Trial:  # type: ignore[no-untyped-def]
    """Short hand-made trials: a person standing on the robot's start (a violation at t = 0,
    whatever the planner does), or wind at three times the calibrated bound (a tracking escape)."""
    base = Trial(
        seed=99, index=0, kind="straight", points_m=((-1.2, 0.2), (0.4, 0.2)), speed_mps=0.7,
        walk_seed=5, options={"dwell_start_s": 0.0, "dwell_goal_s": 0.5},
        known_goals_m=((0.4, 0.2),), goals_known=True, robot_start_m=(0.5, 1.8, 1.5),
        robot_goal_m=(-0.5, 1.8, 1.5), disturbance="none", sim_seed=1,
    )  # fmt: skip
    if kind == "on-robot":
        return replace(base, index=1, robot_start_m=(-1.2, 0.2, 1.5), robot_goal_m=(-1.2, 1.4, 1.5),
                       options={"dwell_start_s": 1.0, "dwell_goal_s": 0.5})  # fmt: skip
    if kind == "overload":
        return replace(base, index=2, disturbance="overload:3")
    return base


@pytest.mark.slow
def test_injected_failures_are_counted(room_scenario) -> None:  # type: ignore[no-untyped-def]
    trials = [_injected(room_scenario, k) for k in ("clean", "on-robot", "overload")]
    rows = run_trials(trials, room_scenario, workers=1, progress=False)
    clean, on_robot, overload = rows
    assert clean["violations"] == 0 and not clean["tracking_escape"]
    assert on_robot["violations"] > 0 and on_robot["min_distance_m"] < 0.05
    assert overload["tracking_escape"] and overload["tracking_ratio"] > 1.0
    s = summarise(rows, room_scenario.p_th)
    assert s["runs"] == 3 and s["violation_runs"] == 1 + int(overload["violated"])
    assert s["violation_rate"] == pytest.approx(s["violation_runs"] / 3)
    assert s["tracking_escapes"] == 1 and not s["claim_holds"]
    assert (99, 1) in {(v["seed"], v["index"]) for v in s["violating"]}
    assert [(e["seed"], e["index"]) for e in s["escapes"]] == [(99, 2)]


@pytest.mark.slow
def test_a_small_run_through_the_command(tmp_path: Path, room_scenario) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "mc.json"
    code = wary_main(["eval", "--monte-carlo", "4", "--seed", "11", "--workers", "2",
                      "--quiet", "--json", str(out)])  # fmt: skip
    d = json.loads(out.read_text())
    for k in JSON_FIELDS:
        assert k in d, k
    assert d["runs"] == 4 and len(d["rows"]) == 4
    assert d["tracking_escapes"] == 0  # within the calibrated bound: the certificate holds
    assert d["largest_tracking_ratio"] <= 1.0
    assert d["violation_rate"] == pytest.approx(d["violation_runs"] / 4)
    assert d["violation_rate_upper95"] == pytest.approx(clopper_pearson(d["violation_runs"], 4)[1])
    assert d["p_th"] == room_scenario.p_th and d["seed"] == 11
    # the companion settings the claim is about are recorded: the shipped defaults here
    assert d["companion"] == {"preset": "paper", "forecast": "model",
                              "forecast_speed_margin": 1.1, "heading_tau_s": 0.7,
                              "places": 2, "nearfield_horizon_s": 1.0, "nearfield_accel_mps2": 0.5,
                              "nearfield_n_sigma": 1.0, "fallback": "minimax"}  # fmt: skip
    assert [r["trial"]["index"] for r in d["rows"]] == [0, 1, 2, 3]
    assert all(r["sim_s"] > 3.0 and r["plans"] > 5 for r in d["rows"])  # real flights
    # 4 runs cannot bring the upper limit to 1 %: the claim is not shown, exit status 1
    assert not d["claim_holds"] and code == 1
    # a trial replays alone to the same flight
    row = d["rows"][2]
    again = replay(11, 2, room_scenario, record=False)
    assert again["violations"] == row["violations"]
    assert again["min_distance_m"] == pytest.approx(row["min_distance_m"], abs=1e-9)
    assert again["plans"] == row["plans"]


# ------------------------------------------------------------------------------- the command


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--monte-carlo", "0"], "at least 1"),
        (["--monte-carlo", "-5"], "at least 1"),
        (["--mc-replay", "2"], "needs --monte-carlo"),
        (["--monte-carlo", "3", "--mc-replay", "3"], "trial index in [0, 2]"),
        (["--monte-carlo", "3", "--mc-replay", "-1"], "trial index"),
        (["--monte-carlo", "3", "--walk", "generate:straight"], "drop --walk"),
        (["--monte-carlo", "3", "--walks", "/tmp"], "drop --walks"),
        (["--monte-carlo", "3", "--out", "/tmp/x"], "drop --out"),
        (["--monte-carlo", "3", "--reproduce-paper"], "pick one"),
        (["--monte-carlo", "3", "--disturbance", "worst"], "drop --disturbance"),
        (["--monte-carlo", "3", "--seed", "-1"], "--seed"),
        (["--monte-carlo", "3", "--workers", "0"], "--workers"),
        (["--monte-carlo", "3", "--method", "bogus"], "unknown method"),
        (["--monte-carlo", "3", "--scenario", "/nonexistent.toml"], "nonexistent"),
    ],
)
def test_command_refuses_bad_flags(argv, message, capsys) -> None:  # type: ignore[no-untyped-def]
    assert wary_main(["eval", "--quiet", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wary eval: error:") and message in err and "\n" not in err


def test_command_refuses_a_non_integer_count(capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        wary_main(["eval", "--monte-carlo", "many"])
    assert exc.value.code == 2
    assert "invalid int value: 'many'" in capsys.readouterr().err


def test_an_error_on_the_bound_to_the_last_bits_is_not_an_escape_and_one_a_micron_past_is() -> None:
    from tools.montecarlo_eval import tracking_escaped

    bound = np.array([0.14639489772271275, 0.14639489772271275, 0.07195882883705436])
    on_face = bound * np.array([1.0 + 1.6e-15, 0.5, 0.2])  # seed 65 trial 46, worst disturbance
    assert not tracking_escaped(on_face, bound)
    assert tracking_escaped(bound + np.array([0.0, 1e-6, 0.0]), bound)
    assert tracking_escaped(np.array([0.0, 0.0, 0.08]), bound)
