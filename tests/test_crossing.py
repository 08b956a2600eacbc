"""Crossing studies (tools/crossing.py, ``wary eval --crossings``): the task construction on
synthetic walks, the vehicle meeting her when the task says, one recorded crossing flight, and
the command's refusals of bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.scenario import load_scenario, parse_scenario
from tools.cli import main as wary_main
from tools.crossing import CrossingRule, CrossingTask, choose_tasks, crossing_task
from tools.evaluate import run_one
from tools.walkio import Walk, load_walks, save_walk_csv

ROOM = {"x_m": [-6.0, 6.0], "y_m": [-5.0, 5.0], "z_m": [0.0, 3.0]}


def _scenario(speed: float = 0.5):  # type: ignore[no-untyped-def]
    return parse_scenario({
        "name": "box", "room": ROOM, "human": {"goals": [[5.0, 1.0]]},
        "robot": {"start": [0.0, 4.0, 2.0], "goal": [0.0, -4.0, 2.0], "speed_mps": speed},
    })  # fmt: skip


def _line_walk(p0: tuple[float, float], p1: tuple[float, float], speed: float, pid: str = "a",
               t0: float = 0.0, rate_hz: float = 10.0) -> Walk:  # fmt: skip
    d = float(np.hypot(p1[0] - p0[0], p1[1] - p0[1]))
    t = np.arange(0.0, d / speed + 1e-9, 1.0 / rate_hz)
    f = (t * speed / d)[:, None]
    xy = np.asarray(p0) + f * (np.asarray(p1) - np.asarray(p0))
    return Walk(pid, t + t0, xy, None, "synthetic")


def _inside(task: CrossingTask, margin: float) -> bool:
    r = ROOM
    return all(
        r["x_m"][0] + margin - 1e-9 <= p[0] <= r["x_m"][1] - margin + 1e-9
        and r["y_m"][0] + margin - 1e-9 <= p[1] <= r["y_m"][1] - margin + 1e-9
        for p in (task.start_m, task.goal_m)
    )


def test_a_straight_walk_gets_a_perpendicular_task_inside_the_room_that_meets_her() -> None:
    sc = _scenario()
    rule = CrossingRule()
    walk = _line_walk((-5.0, 0.5), (5.0, 0.5), speed=1.0, t0=3.0)  # 10 m east in 10 s
    task = crossing_task(walk, sc, rule)
    assert isinstance(task, CrossingTask), task
    # at the middle of her path, 5 s after her first sample (times are hers, from 0)
    assert task.fraction == 0.5
    assert task.t_cross_s == pytest.approx(5.0, abs=0.01)
    assert task.cross_xy_m == pytest.approx((0.0, 0.5), abs=0.01)
    # perpendicular: along y, at the robot's altitude, inside the room less the wall margin
    assert task.angle_deg == pytest.approx(90.0, abs=1e-6)
    assert abs(task.direction[0]) < 1e-9 and abs(abs(task.direction[1]) - 1.0) < 1e-9
    assert task.start_m[2] == task.goal_m[2] == sc.robot_start_m[2]
    assert _inside(task, rule.wall_margin_m)
    assert task.start_m[1] * task.goal_m[1] < 0  # on opposite sides of her path (y = 0.5)
    assert (task.start_m[1] - 0.5) * (task.goal_m[1] - 0.5) < 0
    for p in (task.start_m, task.goal_m):
        assert rule.half_length_min_m - 1e-9 <= math.dist(p[:2], task.cross_xy_m) <= 4.0 + 1e-9
        assert np.min(np.hypot(*(walk.xy_m - np.asarray(p[:2])).T)) >= rule.clearance_m - 1e-9
    # the straight-line drone is at the crossing point when she is: within 5 cm at t_c
    her = np.array([np.interp(task.t_cross_s, walk.t_s - 3.0, walk.xy_m[:, k]) for k in (0, 1)])
    assert np.hypot(*(task.straight_line_xy(task.t_cross_s) - her)) < 0.05
    assert task.delay_s >= 0.0
    # the scenario of the task: the scene's room and safety, the task's start, goal and delay
    s2 = task.scenario(sc)
    assert (s2.room, s2.keep_out_side_m, s2.p_th) == (sc.room, sc.keep_out_side_m, sc.p_th)
    assert (s2.robot_start_m, s2.robot_goal_m) == (task.start_m, task.goal_m)
    assert s2.robot_start_delay_s == task.delay_s


def test_an_oblique_walk_is_crossed_along_the_nearest_lattice_direction() -> None:
    sc = _scenario()
    a = math.radians(30.0)
    p0 = (-4.0 * math.cos(a), -4.0 * math.sin(a))
    walk = _line_walk(p0, (-p0[0], -p0[1]), speed=0.8)
    task = crossing_task(walk, sc)
    assert isinstance(task, CrossingTask), task
    # 30 degrees + 90 = 120, snapped to 135 (a diagonal): 75 degrees from her heading
    assert task.angle_deg == pytest.approx(75.0, abs=0.5)
    u = np.abs(task.direction)
    assert u == pytest.approx([math.sqrt(0.5)] * 2)
    assert task.speed_along_mps == pytest.approx(0.5 * math.sqrt(2.0))
    her = np.array([np.interp(task.t_cross_s, walk.t_s, walk.xy_m[:, k]) for k in (0, 1)])
    assert np.hypot(*(task.straight_line_xy(task.t_cross_s) - her)) < 0.05


def test_walks_are_chosen_by_the_rule_every_kth_and_short_or_cornered_ones_are_left_out() -> None:
    sc = _scenario()
    walks = [_line_walk((-5.0, y), (5.0, y), 1.0, pid=f"p{i}") for i, y in
             enumerate((-1.0, -0.5, 0.0, 0.5, 1.0, 1.5))]  # fmt: skip
    walks.append(_line_walk((-1.0, 0.0), (1.0, 0.0), 0.5, pid="short"))  # 2 m: too short
    walks.append(_line_walk((0.0, -1.5), (0.0, 4.0), 0.6, pid="north"))  # 5.5 m in 9.2 s: kept
    walks.append(_line_walk((0.0, 0.0), (0.0, 4.4), 1.0, pid="fast"))  # 4.4 m in 4.4 s: < 5 s
    # along the wall, 0.3 m from it: no 2 m leg fits on its wall side
    walks.append(_line_walk((-5.0, 4.7), (5.0, 4.7), 1.0, pid="wall"))
    # 1.6 s without a sample (3.9 to 5.5 s): her "truth" there would be made up
    gap = _line_walk((-5.0, -2.0), (5.0, -2.0), 1.0, pid="gap")
    keep = (gap.t_s < 4.0) | (gap.t_s > 5.45)
    walks.append(Walk("gap", gap.t_s[keep], gap.xy_m[keep], None, "synthetic"))
    ch = choose_tasks(walks, sc, "synthetic", CrossingRule(max_per_file=3))
    assert (ch.persons, ch.eligible, ch.buildable) == (11, 8, 7)
    assert ch.skipped == {"too short": 2, "no room for a 2 m leg either side": 1,
                          "a gap in the recording": 1}  # fmt: skip
    assert crossing_task(walks[-1], sc) == "a gap in the recording (1.6 s without a sample)"
    assert ch.every == 3  # ceil(7 / 3)
    assert [t.person_id for t in ch.tasks] == ["p0", "p3", "north"]
    # her middle comes too early for a 2 m leg (3.5 s: 1.56 m at 0.5 m/s, less the lag), and
    # 0.6 too (4.2 s): the crossing moves on to 0.7 of her path (4.9 s: 2.26 m)
    hurry = crossing_task(_line_walk((0.0, -3.0), (0.0, 4.0), 1.0), sc)
    assert isinstance(hurry, CrossingTask) and hurry.fraction == 0.7
    assert hurry.delay_s == pytest.approx(0.0, abs=1e-9)


@pytest.mark.slow
def test_the_vehicle_reaches_the_crossing_point_when_the_task_says() -> None:
    """The drone flies the task of a 10 m walk while the only person in the room stands in a
    far corner: its vehicle passes the crossing point at t_c (the 0.38 s lag is right)."""
    sc = _scenario()
    walk = _line_walk((-5.0, 0.5), (5.0, 0.5), speed=1.0)
    task = crossing_task(walk, sc)
    assert isinstance(task, CrossingTask)
    corner = Walk("c", np.array([0.0, 0.1]), np.array([[-5.5, -4.5], [-5.5, -4.5001]]), None, "c")
    res = run_one(task.scenario(sc), corner, "infer", record=True)
    assert res["reached_goal"] and res["violations"] == 0
    t = np.array(res["trace"]["t"])
    robot = np.array(res["trace"]["robot"])[:, :2]
    i = int(np.argmin(np.hypot(*(robot - np.asarray(task.cross_xy_m)).T)))
    assert np.hypot(*(robot[i] - task.cross_xy_m)) < 0.05
    assert abs(t[i] - task.t_cross_s) < 0.1


@pytest.mark.slow
def test_a_recorded_hotel_crossing_is_flown_without_entering_and_arrives(
    shared_data: Path,
) -> None:
    """seq_hotel, person 143 (1.3 m/s): the drone crosses her path 4.99 s into her walk."""
    sc = load_scenario("hotel")
    walks = load_walks(shared_data / "eth_ucy" / "seq_hotel" / "obsmat.txt")
    walk = next(w for w in walks if w.person_id == "143")
    task = crossing_task(walk, sc)
    assert isinstance(task, CrossingTask), task
    assert task.t_cross_s == pytest.approx(4.99, abs=0.01)
    res = run_one(task.scenario(sc), walk, "infer")
    assert res["violations"] == 0
    assert res["reached_goal"]
    assert res["min_distance_m"] > sc.keep_out_side_m / 2


# ------------------------------------------------------------------------------------ the command


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = wary_main(["eval", "--quiet", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_refuses_bad_crossing_input_in_one_line_before_any_flight(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    box = tmp_path / "box.toml"
    box.write_text(
        'name = "box"\n[room]\nx_m = [-6.0, 6.0]\ny_m = [-5.0, 5.0]\nz_m = [0.0, 3.0]\n'
        "[human]\ngoals = [[5.0, 1.0]]\n[robot]\nstart = [0.0, 4.0, 2.0]\n"
        "goal = [0.0, -4.0, 2.0]\nspeed_mps = 0.5\n"
    )
    good = [_line_walk((-5.0, y), (5.0, y), 1.0, pid=f"p{i}") for i, y in enumerate((0.0, 1.0))]
    scene = tmp_path / "scene.csv"
    save_walk_csv(scene, good)
    far = tmp_path / "far.csv"  # everyone 40 m away: another scene's frame
    save_walk_csv(far, [_line_walk((40.0, y), (50.0, y), 1.0, pid=f"q{i}")
                        for i, y in enumerate((0.0, 1.0, 2.0))])  # fmt: skip
    one_out = tmp_path / "one_out.csv"
    save_walk_csv(one_out, [*good, _line_walk((-5.0, 2.0), (9.0, 2.0), 1.0, pid="leaver")])
    short = tmp_path / "short.csv"
    save_walk_csv(short, [_line_walk((-1.0, y), (1.0, y), 0.5, pid=f"s{i}")
                          for i, y in enumerate((0.0, 1.0))])  # fmt: skip
    garbage = tmp_path / "garbage.txt"
    garbage.write_bytes(b"\x00\xff\x13 not a walk")
    o = str(tmp_path / "o")
    base = ["--scenario", str(box)]
    cases = [
        ([*base, "--crossings", str(tmp_path / "none*.csv"), "--out", o], "no such file"),
        ([*base, "--crossings", str(tmp_path), "--out", o], "a directory; give the scene file"),
        ([*base, "--crossings", str(far), "--out", o],
         "3 of 3 persons are outside the room: not this scene's frame (wrong --scenario?)"),
        ([*base, "--crossings", str(one_out), "--out", o],
         "person 'leaver' is outside the room at t = 11.30 s, position (6.30, 2.00) m"),
        ([*base, "--crossings", str(short), "--out", o], "no crossing task: 2 persons, 0 with"),
        ([*base, "--crossings", str(garbage), "--out", o], "garbage.txt"),
        ([*base, "--crossings", str(scene)], "a study needs --out DIR"),
        ([*base, "--crossings", str(scene), "--walks", str(scene), "--out", o],
         "--crossings is a study of its own: not with --walks"),
        ([*base, "--crossings", str(scene), "--walk", str(scene), "--out", o], "not with --walk"),
        ([*base, "--crossings", str(scene), "--reproduce-paper", "--out", o],
         "not with --reproduce-paper"),
        ([*base, "--crossings", str(scene), "--monte-carlo", "5", "--out", o],
         "not with --monte-carlo"),
        ([*base, "--crossings", str(scene), "--max-crossings", "0", "--out", o], "at least 1"),
        ([*base, "--crossings", str(scene), "--methods", "bogus", "--out", o],
         "unknown method 'bogus'"),
        (["--scenario", "thor", "--crossings", str(scene), "--out", o, "--disturbance", "storm"],
         "storm"),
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


def test_help_names_the_crossing_study(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        wary_main(["eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--crossings FILE_OR_GLOB" in text and "--max-crossings N" in text
    assert "only she is replayed" in text
