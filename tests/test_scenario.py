import pytest

from companion.errors import InputError
from companion.scenario import builtin_names, load_scenario

GOOD = """
name = "t"
[room]
x_m = [-2.0, 2.0]
y_m = [-1.0, 3.0]
[human]
goals = [[0.0, 2.5]]
[robot]
start = [-1.0, 2.0, 1.5]
goal = [1.0, -0.5, 1.5]
"""


def _write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_builtins_load():
    names = builtin_names()
    assert {"paper-room", "paper-triangle", "paper-obstacle", "pilot-room"} <= set(names)
    sc = load_scenario("paper-room")
    assert sc.room.x_min_m == -2.0 and sc.room.y_max_m == 2.62
    assert sc.goals_m == ((-0.17, 2.60),)
    assert sc.keep_out_side_m == 0.3 and sc.p_th == 0.01 and sc.robot_speed_mps == 0.25
    tri = load_scenario("paper-triangle")
    assert len(tri.goals_m) == 2 and tri.robot_start_delay_s > 0
    obs = load_scenario("paper-obstacle")
    assert len(obs.obstacles) == 1 and not obs.obstacles[0].known


def test_a_good_file_loads(tmp_path):
    sc = load_scenario(_write(tmp_path, GOOD))
    assert sc.name == "t" and sc.robot_goal_m == (1.0, -0.5, 1.5) and sc.p_th == 0.01


@pytest.mark.parametrize(
    "change, needle",
    [
        (("[human]\ngoals = [[0.0, 2.5]]", ""), "missing key 'human'"),
        (("goals = [[0.0, 2.5]]", "goals = []"), "non-empty"),
        (("goals = [[0.0, 2.5]]", "goals = [[0.0, nan]]"), "finite"),
        (("goals = [[0.0, 2.5]]", "goals = [[9.0, 2.5]]"), "outside the room"),
        (("goal = [1.0, -0.5, 1.5]", "goal = [5.0, -0.5, 1.5]"), "outside the room"),
        (("goal = [1.0, -0.5, 1.5]", "goal = [1.0, -0.5, 3.5]"), "outside the room"),
        (("start = [-1.0, 2.0, 1.5]", 'start = "here"'), "list of 3"),
        (("x_m = [-2.0, 2.0]", "x_m = [2.0, -2.0]"), "min < max"),
        (("x_m = [-2.0, 2.0]", "x_m = [-2.0, 2.0"), "not valid TOML"),
        (("[robot]", "[robot]\nspeed_mps = -1"), "speed_mps"),
    ],
)
def test_garbage_is_one_clear_error(tmp_path, change, needle):
    text = GOOD.replace(*change)
    with pytest.raises(InputError, match=needle):
        load_scenario(_write(tmp_path, text))


def test_goal_inside_an_obstacle_and_unknown_names(tmp_path):
    text = GOOD + "\n[[obstacles]]\nx_m = [0.5, 1.5]\ny_m = [-1.0, 0.0]\n"
    with pytest.raises(InputError, match="inside obstacle"):
        load_scenario(_write(tmp_path, text))
    with pytest.raises(InputError, match="neither a file nor a built-in"):
        load_scenario("no-such-scenario")
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError):
        load_scenario(bad)
