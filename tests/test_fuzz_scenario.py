"""Fuzzing the scenario TOML loader (companion/scenario.py).

Property (docs/fuzzing.md): any TOML document either loads into a ``Scenario`` whose invariants
hold (finite room with min < max, the robot's start and goal inside it, the human's goals within
0.5 m of it, speed in (0, 10] m/s, p_th in (0, 1], obstacles with min < max, the goal in none),
or raises ``InputError`` whose one-line message names the source.  Two layers: the parsed tables
(every shipped scenario with items replaced by hostile values, deleted, or added), and the file
bytes (shipped scenarios mutated byte-wise, then read with ``load_scenario``).
"""

from __future__ import annotations

import math
import tomllib

from hypothesis import example, given
from hypothesis import strategies as st

from companion.errors import InputError
from companion.scenario import BUILTIN_DIR, Scenario, builtin_names, load_scenario, parse_scenario
from tests.fuzzutil import (
    assert_clean_rejection,
    check_reader,
    edits,
    fuzz_settings,
    json_values,
    mutate,
    tree_mutations,
)

SOURCE = "fuzz-scenario.toml"
SHIPPED = {name: (BUILTIN_DIR / f"{name}.toml").read_bytes() for name in builtin_names()}
TABLES = {name: tomllib.loads(data.decode()) for name, data in SHIPPED.items()}
#: What tomllib can hand over besides JSON's values: dates, times, datetimes.
toml_values = st.one_of(json_values, st.datetimes(), st.dates(), st.times())


def _finite(*vals: float) -> bool:
    return all(isinstance(v, float) and math.isfinite(v) for v in vals)


def scenario_invariants(s: Scenario) -> None:
    r = s.room
    assert _finite(r.x_min_m, r.x_max_m, r.y_min_m, r.y_max_m, r.z_min_m, r.z_max_m)
    assert r.x_min_m < r.x_max_m and r.y_min_m < r.y_max_m and r.z_min_m < r.z_max_m
    assert s.goals_m and all(len(g) == 2 and _finite(*g) for g in s.goals_m)
    assert all(r.contains_xy(g[0], g[1], margin_m=0.5) for g in s.goals_m)
    for p in (s.robot_start_m, s.robot_goal_m):
        assert len(p) == 3 and _finite(*p)
        assert r.contains_xy(p[0], p[1]) and r.z_min_m <= p[2] <= r.z_max_m
    assert 0.0 < s.robot_speed_mps <= 10.0 and 0.0 <= s.robot_start_delay_s <= 1e4
    assert 0.0 < s.keep_out_side_m <= 10.0 and 0.0 < s.p_th <= 1.0
    assert s.human_start_m is None or (len(s.human_start_m) == 2 and _finite(*s.human_start_m))
    assert s.walk is None or isinstance(s.walk, str)
    assert isinstance(s.name, str)
    for ob in s.obstacles:
        assert _finite(*ob.x_m, *ob.y_m) and ob.x_m[0] < ob.x_m[1] and ob.y_m[0] < ob.y_m[1]
        assert isinstance(ob.known, bool)
        gx, gy = s.robot_goal_m[:2]
        assert not (ob.x_m[0] <= gx <= ob.x_m[1] and ob.y_m[0] <= gy <= ob.y_m[1])


def _parse_property(data: object) -> None:
    parse = lambda: parse_scenario(data, SOURCE)  # type: ignore[arg-type]  # noqa: E731
    check_reader(parse, InputError, scenario_invariants, SOURCE)


PAPER = TABLES["paper-room"]


@fuzz_settings(150)
@given(st.sampled_from(sorted(TABLES)).flatmap(lambda n: tree_mutations(TABLES[n], toml_values)))
@example({**PAPER, "room": 5})  # a table that is a number
@example({**PAPER, "room": "x_m"})  # ... or a string
@example({**PAPER, "human": [1, 2]})
@example({**PAPER, "safety": [0.3]})
@example({**PAPER, "obstacles": 3})
@example({**PAPER, "obstacles": [{"x_m": "ab", "y_m": [0, 1]}]})
@example({**PAPER, "room": {**PAPER["room"], "x_m": [-(10**400), 1.66]}})
@example({**PAPER, "robot": {**PAPER["robot"], "speed_mps": 10**400}})
def test_scenario_tables_mutated(data):
    _parse_property(data)


@fuzz_settings(100)
@given(toml_values)
def test_scenario_tables_from_nothing(data):
    _parse_property(data)


@fuzz_settings(150)
@given(st.sampled_from(sorted(SHIPPED)), edits)
def test_scenario_files_mutated(tmp_path_factory, name, es):
    path = tmp_path_factory.getbasetemp() / "fuzz-scenario.toml"
    path.write_bytes(mutate(SHIPPED[name], es))
    check_reader(lambda: load_scenario(path), InputError, scenario_invariants, str(path))


@fuzz_settings(60)
@given(st.text(max_size=40))
@example("a\x00b")  # a NUL in a path
@example("x" * 300)  # a name longer than the file system allows
@example("../" * 3)
def test_scenario_names(name):
    check_reader(lambda: load_scenario(name), InputError, scenario_invariants)


def test_every_shipped_scenario_satisfies_the_invariants():
    for name in SHIPPED:
        scenario_invariants(load_scenario(name))
    assert len(SHIPPED) >= 5


def test_regressions_found_by_fuzzing(tmp_path):
    """Each was a crash (TypeError, AttributeError, OverflowError, OSError, bare ValueError)."""
    cases = [
        ({**PAPER, "room": 5}, "[room]: expected a table"),
        ({**PAPER, "safety": [0.3]}, "[safety]: expected a table"),
        ({**PAPER, "obstacles": 3}, "obstacles: expected an array of tables"),
        ({**PAPER, "robot": {**PAPER["robot"], "speed_mps": 10**400}}, "expected a number"),
        ({**PAPER, "obstacles": [{"x_m": [0, 1], "y_m": [0, 1], "known": "no"}]}, "known"),
        ({**PAPER, "obstacles": [{"x_m": "ab", "y_m": [0, 1]}]}, "[[obstacles]][0] x_m"),
    ]
    for data, reason in cases:
        try:
            parse_scenario(data, SOURCE)
        except InputError as exc:
            assert_clean_rejection(exc, InputError, SOURCE, reason)
        else:
            raise AssertionError(f"accepted {data}")
    big = tmp_path / "big.toml"
    big.write_text(SHIPPED["paper-room"].decode() + "\n[extra]\nn = " + "1" * 5000 + "\n")
    for name, reason in ((big, "not valid TOML"), ("x" * 300, "neither a file"), (tmp_path, "")):
        try:
            load_scenario(name)
        except InputError as exc:
            assert_clean_rejection(exc, InputError, reason)
        else:
            raise AssertionError(f"loaded {name}")
