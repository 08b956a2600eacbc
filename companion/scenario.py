"""Scenarios: the room, what the robot knows about people, the robot's task and its safety settings.

A scenario is a TOML file (see ``docs/scenarios.md``)::

    name = "paper-room"
    [room]
    x_m = [-2.0, 1.66]        # room frame (ENU), metres
    y_m = [-1.04, 2.62]
    z_m = [0.0, 2.0]
    [human]
    goals = [[-0.17, 2.60]]   # goals the robot knows about
    start = [1.61, -1.02]     # where generated walkers start (optional)
    walk = "path/or/generator" # optional: what to replay
    [robot]
    start = [-0.27, 2.24, 1.5]
    goal = [-0.27, -0.80, 1.5]
    speed_mps = 0.25          # per axis
    start_delay_s = 0.0       # the robot leaves this long after the walk starts
    [safety]
    keep_out_side_m = 0.3     # l
    p_th = 0.01

Built-in scenarios live beside this module (``scenarios/NAME.toml``) and are loaded by name.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.errors import InputError
from companion.grid import Room

BUILTIN_DIR = Path(__file__).with_name("scenarios")


@dataclass(frozen=True)
class Obstacle:
    """An axis-aligned floor obstacle (metres, room frame).  ``known`` = in the robot's model."""

    x_m: tuple[float, float]
    y_m: tuple[float, float]
    known: bool = False


@dataclass(frozen=True)
class Scenario:
    name: str
    room: Room
    goals_m: tuple[tuple[float, float], ...]
    robot_start_m: tuple[float, float, float]
    robot_goal_m: tuple[float, float, float]
    robot_speed_mps: float = 0.25
    robot_start_delay_s: float = 0.0
    keep_out_side_m: float = 0.3
    p_th: float = 0.01
    human_start_m: tuple[float, float] | None = None
    walk: str | None = None
    obstacles: tuple[Obstacle, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)
    source: str = ""


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def _req(table: dict[str, Any], key: str, where: str) -> Any:
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table, got {type(table).__name__}")
    if key not in table:
        raise InputError(f"{where}: missing key '{key}'")
    return table[key]


def is_finite_number(v: Any) -> bool:
    """A TOML int or float (not a bool) that is finite as a float (ints can exceed the range)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _floats(value: Any, n: int, what: str) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise InputError(f"{what}: expected a list of {n} numbers, got {value!r}")
    out = []
    for v in value:
        if not is_finite_number(v):
            raise InputError(f"{what}: expected finite numbers, got {value!r}")
        out.append(float(v))
    return tuple(out)


def _number(value: Any, what: str, lo: float, hi: float) -> float:
    if not is_finite_number(value):
        raise InputError(f"{what}: expected a number, got {value!r}")
    if not lo < float(value) <= hi:
        raise InputError(f"{what}: {value} is outside ({lo}, {hi}]")
    return float(value)


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Build a Scenario from parsed TOML, with one clear error for the first thing wrong."""
    room_t = _req(data, "room", source)
    x = _floats(_req(room_t, "x_m", f"{source} [room]"), 2, f"{source} [room] x_m")
    y = _floats(_req(room_t, "y_m", f"{source} [room]"), 2, f"{source} [room] y_m")
    z = _floats(room_t.get("z_m", [0.0, 2.0]), 2, f"{source} [room] z_m")
    try:
        room = Room(x[0], x[1], y[0], y[1], z[0], z[1])
    except ValueError as exc:
        raise InputError(f"{source} [room]: {exc}") from None
    human = _req(data, "human", source)
    goals_raw = _req(human, "goals", f"{source} [human]")
    if not isinstance(goals_raw, list) or not goals_raw:
        raise InputError(f"{source} [human] goals: expected a non-empty list of [x, y]")
    goals = tuple(
        tuple(_floats(g, 2, f"{source} [human] goals[{i}]")) for i, g in enumerate(goals_raw)
    )
    for i, g in enumerate(goals):
        if not room.contains_xy(g[0], g[1], margin_m=0.5):
            raise InputError(f"{source} [human] goals[{i}] = {list(g)} is outside the room")
    robot = _req(data, "robot", source)
    start = _floats(_req(robot, "start", f"{source} [robot]"), 3, f"{source} [robot] start")
    goal = _floats(_req(robot, "goal", f"{source} [robot]"), 3, f"{source} [robot] goal")
    for what, p in (("start", start), ("goal", goal)):
        if not (room.contains_xy(p[0], p[1]) and room.z_min_m <= p[2] <= room.z_max_m):
            raise InputError(f"{source} [robot] {what} = {list(p)} is outside the room")
    speed = _number(robot.get("speed_mps", 0.25), f"{source} [robot] speed_mps", 0.0, 10.0)
    delay_raw = robot.get("start_delay_s", 0.0)
    delay = 0.0 if delay_raw == 0 else _number(delay_raw, f"{source} [robot] start_delay_s", 0, 1e4)
    safety = data.get("safety", {})
    if not isinstance(safety, dict):
        raise InputError(f"{source} [safety]: expected a table, got {type(safety).__name__}")
    side = _number(safety.get("keep_out_side_m", 0.3), f"{source} [safety] keep_out_side_m", 0, 10)
    p_th = _number(safety.get("p_th", 0.01), f"{source} [safety] p_th", 0.0, 1.0)
    hstart = human.get("start")
    human_start = None if hstart is None else _floats(hstart, 2, f"{source} [human] start")
    obstacles = []
    obstacles_raw = data.get("obstacles", [])
    if not isinstance(obstacles_raw, list):
        raise InputError(f"{source} obstacles: expected an array of tables [[obstacles]]")
    for i, ob in enumerate(obstacles_raw):
        where = f"{source} [[obstacles]][{i}]"
        ox = _floats(_req(ob, "x_m", where), 2, f"{where} x_m")
        oy = _floats(_req(ob, "y_m", where), 2, f"{where} y_m")
        if ox[1] <= ox[0] or oy[1] <= oy[0]:
            raise InputError(f"{source} obstacle {i}: bounds must have min < max")
        known = ob.get("known", False)
        if not isinstance(known, bool):  # bool("no") would be True
            raise InputError(f"{where} known: expected true or false, got {known!r}")
        obstacles.append(Obstacle((ox[0], ox[1]), (oy[0], oy[1]), known))
    for i, ob in enumerate(obstacles):
        if ob.x_m[0] <= goal[0] <= ob.x_m[1] and ob.y_m[0] <= goal[1] <= ob.y_m[1]:
            raise InputError(f"{source}: the robot goal {list(goal)} is inside obstacle {i}")
    walk = human.get("walk")
    if walk is not None and not isinstance(walk, str):
        raise InputError(f"{source} [human] walk: expected a string, got {walk!r}")
    known = {"name", "room", "human", "robot", "safety", "obstacles"}
    return Scenario(
        name=str(data.get("name", Path(source).stem)),
        room=room,
        goals_m=goals,  # type: ignore[arg-type]
        robot_start_m=start,  # type: ignore[arg-type]
        robot_goal_m=goal,  # type: ignore[arg-type]
        robot_speed_mps=speed,
        robot_start_delay_s=delay,
        keep_out_side_m=side,
        p_th=p_th,
        human_start_m=human_start,  # type: ignore[arg-type]
        walk=walk,
        obstacles=tuple(obstacles),
        extra={k: v for k, v in data.items() if k not in known},
        source=source,
    )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name (``paper-room``) or a TOML file by path."""
    text = str(name_or_path)
    path = Path(text)
    try:
        if not path.suffix and (BUILTIN_DIR / f"{text}.toml").exists():
            path = BUILTIN_DIR / f"{text}.toml"
        found = path.is_file()
    except OSError:  # e.g. a name longer than the file system allows
        found = False
    if not found:
        raise InputError(
            f"scenario {text!r} is neither a file nor a built-in ({', '.join(builtin_names())})"
        )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except ValueError as exc:  # TOMLDecodeError, UnicodeDecodeError, an int of > 4300 digits
        raise InputError(f"{path}: not valid TOML: {exc}") from None
    return parse_scenario(data, source=str(path))
