"""The closed-loop lockstep evaluation (tools/evaluate.py, tools/study.py, ``wary eval``): a flight
across a crossing person, the tracking certificate under the worst-case disturbance, the CLI's
refusals, and a tiny study's outputs.

Kept short on purpose (the whole file well under a minute on 2 busy cores): short walks, one or
two flights per test, and the study over a short robot leg.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from companion.scenario import load_scenario
from tools import walkgen
from tools.cli import main as wary_main
from tools.evaluate import EvalSettings, run_one
from tools.walkio import Walk, save_walk_csv

RUN_FIELDS = (
    "walk", "method", "min_distance_m", "travel_time_s", "reached_goal", "violations",
    "max_tracking_error_m", "plans", "fallbacks",
)  # fmt: skip


def crossing_walk(seed: int = 1, speed_mps: float = 0.35) -> Walk:
    """She walks east to west across the room at y = 0.9 m, through the robot's line x = -0.27
    at about 5.3 s - when the robot (2.24 -> -0.80 at 0.25 m/s) is there too."""
    return walkgen.straight(
        (1.55, 0.9), (-1.9, 0.9), seed=seed, speed_mps=speed_mps, dwell_goal_s=1.0
    )


@pytest.fixture(scope="module")
def paper_room():  # type: ignore[no-untyped-def]
    return load_scenario("paper-room")


@pytest.mark.slow
def test_a_flight_across_a_crossing_person_is_safe_and_arrives(paper_room) -> None:  # type: ignore[no-untyped-def]
    walk = crossing_walk()
    # the paper's system, the defaults (the cautious preset gives way further: 0.79 m here)
    from companion.pipeline import PipelineSettings

    res = run_one(
        paper_room, walk, "infer", EvalSettings(pipeline=PipelineSettings.paper()), record=True
    )
    tr = res["trace"]
    robot, human = np.array(tr["robot"]), np.array(tr["human"])
    d = np.hypot(*(robot[:, :2] - human).T)
    # they really cross: the person passes the robot's line while the robot is within 0.7 m
    # (0.62 m measured; it gives way further since the near-field is on by default)
    i = int(np.argmin(np.abs(human[:, 0] - paper_room.robot_start_m[0])))
    assert abs(robot[i, 1] - human[i, 1]) < 0.7
    # the metrics: safe, arrived, and the metrics agree with the trace
    assert res["violations"] == 0
    assert res["reached_goal"] and res["travel_time_s"] is not None
    assert res["min_distance_m"] >= paper_room.keep_out_side_m / 2
    assert res["min_distance_m"] == pytest.approx(float(d.min()))
    cheb = np.max(np.abs(robot[:, :2] - human), axis=1)
    assert np.all(cheb >= paper_room.keep_out_side_m / 2)
    goal = np.array(paper_room.robot_goal_m)
    k = round(res["travel_time_s"] / EvalSettings().control_dt_s)
    assert np.linalg.norm(robot[k] - goal) <= EvalSettings().arrive_tol_m
    assert np.all(np.linalg.norm(robot[:k] - goal, axis=1) > EvalSettings().arrive_tol_m)
    # a 3.04 m leg at 0.25 m/s: at least the straight-line time, and not much more
    assert 12.16 - 0.5 <= res["travel_time_s"] <= 20.0
    assert res["plans"] >= res["travel_time_s"] / 0.2 - 1
    for key in ("forecast_p50_ms", "forecast_p99_ms", "plan_p50_ms", "plan_p99_ms"):
        assert res[key] >= 0.0
    assert res["poses"]["accepted"] > 0.9 * len(walk)


@pytest.mark.slow
def test_tracking_error_stays_within_the_certificate_under_the_worst_disturbance(
    paper_room,  # type: ignore[no-untyped-def]
) -> None:
    walk = crossing_walk()
    # the flight ends 2 s after the walk whether or not it arrived (under the worst case the
    # true position may stay a bound away from the goal, farther than arrive_tol_m)
    res = run_one(paper_room, walk, "infer", EvalSettings(disturbance="worst", extra_time_s=2.0))
    err, bound = np.array(res["max_tracking_error_m"]), np.array(res["bound_m"])
    assert np.all(err <= bound), (err, bound)
    assert err[0] > 0.9 * bound[0]  # the adversary really pushed to the edge of the box
    # and from telemetry: no escape, the guarantee kept (docs/faults.md)
    assert res["reactions"]["tracking_escapes"] == 0 and res["guarantee_holds"]
    assert res["true_bound_violation_steps"] == 0
    assert np.all(np.array(res["max_observed_error_m"]) <= bound)
    assert res["violations"] == 0
    assert res["min_distance_m"] >= paper_room.keep_out_side_m / 2


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = wary_main(["eval", "--quiet", *args])
    out, err = capsys.readouterr()
    return code, out, err


def _scenario(path: Path, goal: str, obstacle: str = "") -> Path:
    path.write_text(
        f"""name = "bad"
[room]
x_m = [-2.0, 1.66]
y_m = [-1.04, 2.62]
[human]
goals = [[-0.17, 2.60]]
start = [1.61, -1.02]
[robot]
start = [-0.27, 2.24, 1.5]
goal = {goal}
{obstacle}
"""
    )
    return path


def test_cli_bad_inputs_are_one_clear_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    outside = tmp_path / "outside.csv"
    outside.write_text("t,x,y\n0.0,0.0,0.0\n0.1,0.05,0.0\n0.2,5.0,0.0\n0.3,5.05,0.0\n")
    in_obstacle = _scenario(
        tmp_path / "goal_in_obstacle.toml",
        "[-0.27, -0.80, 1.5]",
        "[[obstacles]]\nx_m = [-0.5, 0.0]\ny_m = [-1.0, -0.5]\nknown = true",
    )
    goal_outside = _scenario(tmp_path / "goal_outside.toml", "[3.0, -0.80, 1.5]")
    cases = [
        (["--walk", str(outside)], "outside the room at t = 0.20 s, position (5.00, 0.00)"),
        (["--scenario", str(in_obstacle), "--walk", "generate:straight"], "inside obstacle 0"),
        (["--scenario", str(goal_outside), "--walk", "generate:straight"],
         "[robot] goal = [3.0, -0.8, 1.5] is outside the room"),
        (["--walk", "generate:straight", "--method", "fixed:ten"], "unknown method 'fixed:ten'"),
        (["--walk", "generate:straight", "--method", "bogus"], "unknown method 'bogus'"),
        (["--walks", str(tmp_path)], "a study needs --out DIR"),
        (["--reproduce-paper"], "a study needs --out DIR"),
        (["--walks", str(tmp_path / "*.nothing"), "--out", str(tmp_path / "o")], "no files"),
        (["--walks", str(outside), "--methods", "infer,fixed:", "--out", str(tmp_path / "o")],
         "unknown method 'fixed:'"),
        (["--walks", str(outside), "--out", str(tmp_path / "o")], "outside the room"),
        (["--walk", str(tmp_path / "missing.csv")], "missing.csv"),
        (["--scenario", "no-such-scenario", "--walk", "generate:straight"],
         "neither a file nor a built-in"),
        ([], "give --walk FILE"),
        (["--walk", "generate:straight", "--disturbance", "hurricane"], "hurricane"),
        (["--walk", "generate:straight", "--nearfield", "soon"], "'soon' is not a number"),
        (["--walk", "generate:straight", "--nearfield", "1,1,1,1"], "expected T_S[,A_MPS2"),
        (["--walk", "generate:straight", "--nearfield", "-1"], "nearfield_horizon_s"),
        (["--walk", "generate:straight", "--forecast-margin", "0.5"],
         "forecast_speed_margin must be at least 1"),
        (["--walk", "generate:straight", "--forecast-margin", "nan"],
         "forecast_speed_margin must be at least 1"),
        (["--walk", "generate:straight", "--heading-tau", "0"], "heading_tau_s must be positive"),
        (["--walk", "generate:straight", "--heading-tau", "inf"], "heading_tau_s must be positive"),
        (["--walk", "generate:straight", "--oracle", "soon"], "--oracle 'soon': expected a number"),
        (["--walk", "generate:straight", "--oracle", "-2"], "must be a positive number"),
        (["--walk", "generate:straight", "--oracle", "nan"], "must be a positive number"),
    ]  # fmt: skip
    for args, needle in cases:
        code, out, err = _cli(args, capsys)
        assert code == 2, (args, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1, (args, err)
        assert lines[0].startswith("wary eval: error: "), (args, err)
        assert needle in lines[0], (args, err)
        assert "Traceback" not in err and out == ""
    assert not (tmp_path / "o").exists()  # nothing written by a refused study


def _short_scenario(path: Path) -> Path:
    """The paper room with a 1.6 m robot leg (6.4 s) across the walkers' line y = 0.9."""
    path.write_text(
        """name = "short-leg"
[room]
x_m = [-2.0, 1.66]
y_m = [-1.04, 2.62]
[human]
goals = [[-1.9, 0.9]]
start = [1.55, 0.9]
[robot]
start = [-0.27, 1.6, 1.5]
goal = [-0.27, 0.0, 1.5]
[safety]
keep_out_side_m = 0.3
p_th = 0.01
"""
    )
    return path


@pytest.mark.slow
def test_a_tiny_study_writes_metrics_report_and_box_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scen = _short_scenario(tmp_path / "short.toml")
    walks = tmp_path / "walks"
    walks.mkdir()
    for seed, speed in ((1, 0.45), (2, 0.4)):  # 2.3 m walks across the robot's line
        w = walkgen.straight((0.9, 0.9), (-1.4, 0.9), seed=seed, speed_mps=speed, dwell_goal_s=0.3)
        save_walk_csv(walks / f"cross-{seed}.csv", w)
    out = tmp_path / "study"
    # in-process (the pool's workers fork this process, already warm), 2 workers
    code, _, err = _cli(
        ["--scenario", str(scen), "--walks", str(walks / "*.csv"),
         "--methods", "infer,fixed:0.05,fixed:10", "--workers", "2", "--out", str(out)],
        capsys,
    )  # fmt: skip
    assert code == 0, err  # 0: no violation for infer
    metrics = json.loads((out / "metrics.json").read_text())
    assert isinstance(metrics, list) and len(metrics) == 6
    methods = ("infer", "fixed:0.05", "fixed:10")
    pairs = {(m["walk"], m["method"]) for m in metrics}
    assert pairs == {(f"cross-{s}.csv", m) for s in (1, 2) for m in methods}
    for m in metrics:
        for key in RUN_FIELDS:
            assert key in m, key
        assert "trace" not in m
        assert m["env"] == "short-leg"
        assert len(m["max_tracking_error_m"]) == 3
        for key in ("forecast_p50_ms", "forecast_p99_ms", "plan_p50_ms", "plan_p99_ms"):
            assert m[key] >= 0.0
        assert isinstance(m["reached_goal"], bool) and isinstance(m["violations"], int)
        if m["reached_goal"]:
            assert 6.4 - 0.5 <= m["travel_time_s"] <= 40.0
        assert m["min_distance_m"] > 0.0
        assert m["plans"] >= 1
    assert all(m["violations"] == 0 for m in metrics if m["method"] == "infer")
    # report.md: one row per method, with the medians of metrics.json
    report = (out / "report.md").read_text()
    assert report.startswith("# wary eval report")
    assert "Command: `wary eval" in report
    rows = {}
    for line in report.splitlines():
        if line.startswith("| short-leg |"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[1]] = cells
    assert set(rows) == set(methods)
    for method, cells in rows.items():
        mine = [m for m in metrics if m["method"] == method]
        assert cells[2] == "2"  # runs
        med = float(np.median([m["min_distance_m"] for m in mine]))
        assert float(cells[3]) == pytest.approx(med, abs=0.006)  # printed with 2 decimals
        assert cells[6] == f"{sum(m['reached_goal'] for m in mine)}/2"
        assert cells[7] == str(sum(m["violations"] for m in mine))
    for png in ("short-leg_min_distance.png", "short-leg_time_difference.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_nearfield_flag_sets_the_pipeline_and_reaches_a_monte_carlo_replay() -> None:
    from companion.pipeline import PipelineSettings
    from companion.scenario import load_scenario
    from tools.eval_cli import nearfield_settings
    from tools.evaluate import EvalSettings
    from tools.montecarlo_eval import replay

    kw = nearfield_settings("1, 0.5")
    assert kw == {"nearfield_horizon_s": 1.0, "nearfield_accel_mps2": 0.5}
    assert nearfield_settings(None) == {}
    # trial 0 of seed 0 flies 0.425 m from her at its closest without the near-field; with it
    # (1 s, 1 m/s^2, 1 sigma) the robot keeps its distance (0.616 m measured): the option must
    # reach the replayed flight, not only the settings object
    base = load_scenario("paper-room")
    on = EvalSettings(pipeline=PipelineSettings(**nearfield_settings("1,1,1")))
    off = EvalSettings(pipeline=PipelineSettings(nearfield_horizon_s=0.0))
    r_off = replay(0, 0, base, record=False, settings=off)
    r_on = replay(0, 0, base, record=False, settings=on)
    assert r_off["violations"] == 0 and r_on["violations"] == 0
    assert r_on["min_distance_m"] > r_off["min_distance_m"] + 0.1


def test_preset_flag_reaches_the_flight(capsys: pytest.CaptureFixture[str]) -> None:
    """``--preset cautious`` flies the cautious companion, ``--nearfield 0`` the defaults without
    their near-field: trial 33 of seed 0 (the first Monte-Carlo violator of the defaults before
    the near-field, with the issue-13 walkers: 40 violating steps, 0.054 m) is clean with the
    cautious preset (0.254 m) and with the defaults.  (With the old walkers this was trial 43:
    58 steps, 0.048 m; 0.570 m.)"""
    replay = ["--monte-carlo", "1000", "--mc-replay", "33"]
    assert _cli([*replay, "--nearfield", "0"], capsys)[0] == 1  # the replayed flight violated
    assert _cli(replay, capsys)[0] == 0  # the defaults: their near-field keeps her clear
    assert _cli([*replay, "--preset", "cautious"], capsys)[0] == 0
    with pytest.raises(SystemExit) as exc:
        _cli([*replay, "--preset", "brave"], capsys)
    assert exc.value.code == 2 and "invalid choice: 'brave'" in capsys.readouterr().err


def _pinned_trial_586():  # type: ignore[no-untyped-def]
    """Trial 586 of seed 1 as it was drawn before the issue-13 walkers, with its walk, from
    tests/data (every trial's walk changed with the walkers; this flight is about the planner's
    fallback, so its walk is kept as recorded: ``Trial`` JSON and the walk's CSV)."""
    from tools.montecarlo_eval import Trial
    from tools.walkio import load_walk

    data = Path(__file__).parent / "data"
    d = json.loads((data / "mc-seed1-trial586-old-walkers.json").read_text())
    for k in ("points_m", "known_goals_m"):
        d[k] = tuple(tuple(p) for p in d[k])
    for k in ("robot_start_m", "robot_goal_m"):
        d[k] = tuple(d[k])
    return Trial(**d), load_walk(data / "mc-seed1-trial586-old-walkers-walk.csv")


def test_cautious_preset_escapes_instead_of_dithering() -> None:
    """The cautious preset's fallback is ``escape`` (keep every marginal <= P_th for as long as
    possible), not ``minimax``.  Trial 586 of seed 1, a held-out violator of the cautious preset
    with minimax: she sets off towards the robot and minimax turns its dodge back into her path
    after 1.2 s of fallback (17 violating steps, closest 0.005 m); escape keeps dodging (0.64 m).
    Flown on the trial's pinned walk (``_pinned_trial_586``); with the issue-13 walkers trial 586
    is clean with both (0.88 m) and trials 0-99 of seed 1 have no minimax violator."""
    from dataclasses import replace

    from companion.pipeline import PipelineSettings
    from tools.evaluate import run_one
    from tools.montecarlo_eval import companion_options, scenario_for

    cautious = PipelineSettings.cautious()
    assert cautious.planner.fallback == "escape"
    # the Monte-Carlo JSON records it with the claim
    assert companion_options(EvalSettings(pipeline=cautious))["fallback"] == "escape"
    # the finding's companion: the tracker and the belief update as they were then (with the
    # agile tracker and standing read as no evidence, both fallbacks fly this walk clean)
    from companion.tracker import TrackerSettings

    then = replace(
        cautious,
        tracker=TrackerSettings(accel_var_m2ps4=1.0),
        predictor=cautious.predictor.with_(standing_is_evidence=True),
    )
    minimax = replace(then, planner=replace(cautious.planner, fallback="minimax"))
    base = load_scenario("paper-room")
    trial, walk = _pinned_trial_586()
    sc = scenario_for(trial, base)

    def fly(pipeline: PipelineSettings) -> dict:
        es = EvalSettings(pipeline=pipeline, disturbance=trial.disturbance, seed=trial.sim_seed)
        return run_one(sc, walk, trial.method, es)

    r_mm, r_esc = fly(minimax), fly(then)
    assert r_mm["violations"] >= 10 and r_mm["min_distance_m"] < 0.15
    assert r_esc["violations"] == 0 and r_esc["min_distance_m"] > 0.15
