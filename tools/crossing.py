"""Crossing tasks: the drone flies across a recorded person's path (docs/crossings.md).

For every person of a scene file (THÖR, ETH/UCY, ...) whose walk is long enough, a robot task that
crosses her path where and when she passes:

* **eligible walk**: after dropping repeated samples, at least ``min_travel_m`` (4 m) of path
  (sum of sample-to-sample steps) over at least ``min_duration_s`` (5 s), with no gap between
  samples longer than ``max_gap_s`` (1 s, the tracker's ``lost_after_s``): where the recording
  has no sample the harness's "truth" is a straight line between the samples either side, and a
  keep-out entry measured against it is not a measurement (THÖR exp 3 person 32048 has a 5 s gap
  and reappears 0.27 m from the drone);
* **crossing point**: the point of her path at ``fraction`` (0.5, else 0.6, 0.7) of its length,
  and the time t_c she is there;
* **her direction**: her displacement over t_c +- ``heading_window_s`` / 2 (1 s either side);
* **robot direction**: perpendicular to hers, snapped to the nearest of the planner's 8 lattice
  directions (axes and diagonals), so at most 22.5 degrees off the perpendicular.  Off those
  directions the planner's 26-neighbourhood lattice turns a straight leg into a dog-leg (measured
  in free flight: 1.6 m off the line on an 8 m leg at 20 degrees), which would miss her; along
  them the planner's free-space path is the straight line;
* **start and goal**: ``c - a u`` and ``c + b u`` at the scenario's robot altitude, with a and b
  at most ``half_length_max_m`` (4 m), inside the room less ``wall_margin_m`` (0.5 m), each at
  least ``clearance_m`` (1.5 m) from every sample of her walk (the task is a crossing, not a
  goal she walks to or stands on), and a at most what the drone can fly by t_c; both at least
  ``half_length_min_m`` (2 m), else the next fraction, else no task (the reason is kept).  Of
  the two orientations (+u, -u) the one with the larger min(a, b);
* **timing**: the straight-line drone flies at the planner's top speed along u (``speed_mps``
  per axis: v on an axis, v sqrt 2 on a diagonal) and its vehicle trails the reference by
  ``lag_s`` (0.38 s measured in free flight, ``tests/test_crossing.py``); the start delay makes
  it reach c at t_c: delay = t_c - a / v_u - lag (>= 0).

Times are seconds since her first sample (``run_one``'s clock).  Only the crossed person is
replayed: see docs/crossings.md for why.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputError
from companion.grid import Room
from companion.scenario import Scenario
from tools.walkio import Walk, drop_repeats

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CrossingRule:
    """How walks are chosen and crossing tasks built (module docstring)."""

    min_travel_m: float = 4.0
    min_duration_s: float = 5.0
    max_gap_s: float = 1.0
    max_per_file: int = 12  # flights per scene file: every k-th buildable walk
    fractions: tuple[float, ...] = (0.5, 0.6, 0.7)
    heading_window_s: float = 2.0
    min_heading_travel_m: float = 0.3  # she must move this far over the window (not standing)
    half_length_max_m: float = 4.0
    half_length_min_m: float = 2.0
    wall_margin_m: float = 0.5
    clearance_m: float = 1.5
    lag_s: float = 0.38

    def __post_init__(self) -> None:
        if self.max_per_file < 1:
            raise InputError(f"crossings per file must be at least 1, got {self.max_per_file}")


@dataclass(frozen=True)
class CrossingTask:
    """One drone task across one person's path (times since her first sample)."""

    person_id: str
    fraction: float  # of her path length, where the crossing is
    t_cross_s: float
    cross_xy_m: tuple[float, float]
    her_heading: tuple[float, float]  # unit
    her_speed_mps: float  # at the crossing (over the heading window)
    direction: tuple[float, float]  # unit, the robot's, from start to goal
    angle_deg: float  # between her path and the robot's line, 0-90 (90: perpendicular)
    start_m: tuple[float, float, float]
    goal_m: tuple[float, float, float]
    speed_along_mps: float  # the straight-line drone's speed along direction
    delay_s: float
    lag_s: float

    @property
    def start_side_m(self) -> float:
        return float(np.hypot(self.cross_xy_m[0] - self.start_m[0],
                              self.cross_xy_m[1] - self.start_m[1]))  # fmt: skip

    def straight_line_xy(self, t_s: float | FloatArray) -> FloatArray:
        """Where the straight-line drone's vehicle is at t_s (it trails its reference by lag)."""
        t = np.asarray(t_s, dtype=np.float64)
        length = float(np.hypot(self.goal_m[0] - self.start_m[0], self.goal_m[1] - self.start_m[1]))
        s = np.clip((t - self.delay_s - self.lag_s) * self.speed_along_mps, 0.0, length)
        u = np.asarray(self.direction)
        return np.asarray(self.start_m[:2]) + np.multiply.outer(s, u)

    def scenario(self, base: Scenario) -> Scenario:
        """The scene's scenario with this task as the robot's."""
        return replace(
            base,
            robot_start_m=self.start_m,
            robot_goal_m=self.goal_m,
            robot_start_delay_s=self.delay_s,
        )

    def describe(self) -> dict[str, object]:
        return {
            "person": self.person_id,
            "fraction": self.fraction,
            "t_cross_s": round(self.t_cross_s, 3),
            "cross_xy_m": [round(v, 3) for v in self.cross_xy_m],
            "her_speed_mps": round(self.her_speed_mps, 3),
            "angle_deg": round(self.angle_deg, 1),
            "start_m": [round(v, 3) for v in self.start_m],
            "goal_m": [round(v, 3) for v in self.goal_m],
            "delay_s": round(self.delay_s, 3),
        }


def travel_m(walk: Walk) -> float:
    """Path length: the sum of her sample-to-sample steps (repeats dropped)."""
    w = drop_repeats(walk)
    return float(np.sum(np.hypot(*np.diff(w.xy_m, axis=0).T))) if len(w) > 1 else 0.0


def longest_gap_s(walk: Walk) -> float:
    """The longest time between two distinct samples."""
    w = drop_repeats(walk)
    return float(np.max(np.diff(w.t_s))) if len(w) > 1 else 0.0


def eligible(walk: Walk, rule: CrossingRule) -> bool:
    """Long enough (travel and duration) and without a gap in the recording (module docstring)."""
    w = drop_repeats(walk)
    return (
        w.duration_s >= rule.min_duration_s
        and travel_m(w) >= rule.min_travel_m
        and longest_gap_s(w) <= rule.max_gap_s
    )


def _at(t: FloatArray, xy: FloatArray, ts: float) -> FloatArray:
    return np.array([np.interp(ts, t, xy[:, 0]), np.interp(ts, t, xy[:, 1])])


def _room_reach(room: Room, c: FloatArray, u: FloatArray, margin: float) -> float:
    """The largest s >= 0 with c + s u inside the room shrunk by margin (0 if c is not)."""
    lo = np.array([room.x_min_m + margin, room.y_min_m + margin])
    hi = np.array([room.x_max_m - margin, room.y_max_m - margin])
    if np.any(c < lo) or np.any(c > hi):
        return 0.0
    s = math.inf
    for i in range(2):
        if u[i] > 1e-12:
            s = min(s, (hi[i] - c[i]) / u[i])
        elif u[i] < -1e-12:
            s = min(s, (lo[i] - c[i]) / u[i])
    return float(s)


def _clear_reach(c: FloatArray, u: FloatArray, s_max: float, path: FloatArray, clear: float,
                 s_min: float) -> float:  # fmt: skip
    """The largest s in [s_min, s_max] (0.05 m steps down) with c + s u at least ``clear`` from
    every point of ``path``; 0 if none."""
    s = s_max
    while s >= s_min - 1e-9:
        p = c + s * u
        if float(np.min(np.hypot(*(path - p).T))) >= clear:
            return s
        s -= 0.05
    return 0.0


def crossing_task(
    walk: Walk, scenario: Scenario, rule: CrossingRule | None = None
) -> CrossingTask | str:
    """The crossing task for this walk in this scene, or why there is none (a short reason)."""
    r = rule or CrossingRule()
    w = drop_repeats(walk)
    if longest_gap_s(w) > r.max_gap_s:
        return f"a gap in the recording ({longest_gap_s(w):.1f} s without a sample)"
    if not eligible(w, r):
        return (f"too short ({travel_m(w):.1f} m in {w.duration_s:.1f} s; needs "
                f"{r.min_travel_m:g} m and {r.min_duration_s:g} s)")  # fmt: skip
    t = w.t_s - walk.t_s[0]
    xy = w.xy_m
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    v = scenario.robot_speed_mps
    z = scenario.robot_start_m[2]
    why = "no fraction worked"
    for frac in r.fractions:
        tc = float(np.interp(frac * arc[-1], arc, t))
        c = _at(t, xy, tc)
        half = 0.5 * r.heading_window_s
        d = _at(t, xy, min(tc + half, t[-1])) - _at(t, xy, max(tc - half, t[0]))
        span = min(tc + half, t[-1]) - max(tc - half, t[0])
        if float(np.hypot(*d)) < r.min_heading_travel_m or span <= 0:
            why = f"standing at the crossing (fraction {frac:g})"
            continue
        h = d / np.hypot(*d)
        perp = math.atan2(h[0], -h[1])  # h rotated by +90 degrees
        snapped = round(perp / (math.pi / 4)) * (math.pi / 4)
        u0 = np.array([math.cos(snapped), math.sin(snapped)])
        u0[np.abs(u0) < 1e-12] = 0.0
        v_u = v / float(np.max(np.abs(u0)))
        best: tuple[float, float, float, FloatArray] | None = None
        for u in (u0, -u0):
            a_max = min(r.half_length_max_m, _room_reach(scenario.room, c, -u, r.wall_margin_m),
                        v_u * (tc - r.lag_s))  # fmt: skip
            b_max = min(r.half_length_max_m, _room_reach(scenario.room, c, u, r.wall_margin_m))
            a = _clear_reach(c, -u, a_max, xy, r.clearance_m, r.half_length_min_m)
            b = _clear_reach(c, u, b_max, xy, r.clearance_m, r.half_length_min_m)
            if min(a, b) >= r.half_length_min_m - 1e-9 and (best is None or min(a, b) > min(
                    best[0], best[1]) + 1e-9):  # fmt: skip
                best = (a, b, 0.0, u)
        if best is None:
            why = (f"no room for a {r.half_length_min_m:g} m leg either side "
                   f"(walls, her path, or too early to reach; fraction {frac:g})")  # fmt: skip
            continue
        a, b, _, u = best
        start = c - a * u
        goal = c + b * u
        delay = max(0.0, tc - a / v_u - r.lag_s)
        cosang = float(np.clip(abs(np.dot(h, u)), 0.0, 1.0))
        return CrossingTask(
            person_id=walk.person_id,
            fraction=frac,
            t_cross_s=tc,
            cross_xy_m=(float(c[0]), float(c[1])),
            her_heading=(float(h[0]), float(h[1])),
            her_speed_mps=float(np.hypot(*d) / span),
            direction=(float(u[0]), float(u[1])),
            angle_deg=math.degrees(math.acos(cosang)),
            start_m=(float(start[0]), float(start[1]), float(z)),
            goal_m=(float(goal[0]), float(goal[1]), float(z)),
            speed_along_mps=v_u,
            delay_s=delay,
            lag_s=r.lag_s,
        )
    return why


def check_scene_in_room(walks: Sequence[Walk], scenario: Scenario, source: str,
                        margin_m: float = 0.25) -> None:  # fmt: skip
    """Refuse a scene file with anyone outside the scenario's room by more than margin_m: most of
    them outside is a file of another scene's frame (wrong --scenario), one is a person leaving
    the room."""
    room = scenario.room
    outside = []
    for w in walks:
        x, y = w.xy_m[:, 0], w.xy_m[:, 1]
        bad = ((x < room.x_min_m - margin_m) | (x > room.x_max_m + margin_m)
               | (y < room.y_min_m - margin_m) | (y > room.y_max_m + margin_m))  # fmt: skip
        if np.any(bad):
            outside.append((w, int(np.argmax(bad))))
    if not outside:
        return
    where = (f"room of scenario {scenario.name!r} is x in [{room.x_min_m:g}, {room.x_max_m:g}], "
             f"y in [{room.y_min_m:g}, {room.y_max_m:g}]")  # fmt: skip
    if 2 * len(outside) > len(walks):
        xy = np.concatenate([w.xy_m for w in walks])
        raise InputError(
            f"{source}: {len(outside)} of {len(walks)} persons are outside the room: not this "
            f"scene's frame (wrong --scenario?); the file spans x in [{xy[:, 0].min():.2f}, "
            f"{xy[:, 0].max():.2f}], y in [{xy[:, 1].min():.2f}, {xy[:, 1].max():.2f}]; the {where}"
        )
    w, i = outside[0]
    more = f" (and {len(outside) - 1} more persons)" if len(outside) > 1 else ""
    raise InputError(
        f"{source}: person {w.person_id!r} is outside the room at t = {w.t_s[i]:.2f} s, position "
        f"({w.xy_m[i, 0]:.2f}, {w.xy_m[i, 1]:.2f}) m{more}; the {where}"
    )


@dataclass(frozen=True)
class SceneChoice:
    """What a scene file gave: the tasks flown and how many persons were left out and why."""

    source: str
    persons: int
    eligible: int
    buildable: int
    every: int
    tasks: tuple[CrossingTask, ...]
    skipped: dict[str, int]


def choose_tasks(walks: Sequence[Walk], scenario: Scenario, source: str,
                 rule: CrossingRule | None = None) -> SceneChoice:  # fmt: skip
    """The crossing tasks of a scene file: every eligible walk's task (file order), then every
    k-th of them (from the first) with k = ceil(buildable / max_per_file)."""
    r = rule or CrossingRule()
    built: list[CrossingTask] = []
    skipped: dict[str, int] = {}
    n_eligible = 0
    for w in walks:
        if not eligible(w, r):
            key = "too short" if longest_gap_s(w) <= r.max_gap_s else "a gap in the recording"
            skipped[key] = skipped.get(key, 0) + 1
            continue
        n_eligible += 1
        task = crossing_task(w, scenario, r)
        if isinstance(task, str):
            key = task.split(" (")[0].split(";")[0]
            skipped[key] = skipped.get(key, 0) + 1
        else:
            built.append(task)
    if not built:
        raise InputError(
            f"{source}: no crossing task: {len(walks)} persons, {n_eligible} with at least "
            f"{r.min_travel_m:g} m in {r.min_duration_s:g} s (no gap over {r.max_gap_s:g} s), "
            "none with room for a crossing "
            f"({', '.join(f'{k}: {v}' for k, v in skipped.items()) or 'none'})"
        )
    k = max(1, math.ceil(len(built) / r.max_per_file))
    return SceneChoice(source, len(walks), n_eligible, len(built), k, tuple(built[::k]), skipped)


# ------------------------------------------------------------------------------------- the study


@dataclass(frozen=True)
class CrossingJob:
    """One crossing flight of a study (picklable: the worker reloads the scene file)."""

    env: str
    scenario: str  # a built-in name or a TOML path
    path: str  # the scene file
    task: CrossingTask
    method: str
    settings: object  # tools.evaluate.EvalSettings (kept loose to avoid an import cycle)


_WALKS_CACHE: dict[str, tuple[Walk, ...]] = {}


def _scene_walks(path: str) -> tuple[Walk, ...]:
    from tools.walkio import load_walks

    if path not in _WALKS_CACHE:
        _WALKS_CACHE.clear()  # one scene at a time per worker
        _WALKS_CACHE[path] = tuple(load_walks(path))
    return _WALKS_CACHE[path]


def run_crossing_job(job: CrossingJob) -> dict[str, Any]:
    """One crossing flight: her walk replayed, the drone on the job's task (``run_one``)."""
    from pathlib import Path

    from companion.scenario import load_scenario
    from tools.evaluate import EvalSettings, run_one

    walk = next(w for w in _scene_walks(job.path) if w.person_id == job.task.person_id)
    settings = job.settings if isinstance(job.settings, EvalSettings) else None
    res = run_one(job.task.scenario(load_scenario(job.scenario)), walk, job.method, settings)
    return {"env": job.env, "walk": f"{Path(job.path).name}#{walk.person_id}",
            "crossing": job.task.describe(), **res}  # fmt: skip


def _num(r: dict[str, Any], key: str) -> float:
    return float(r[key])


def crossing_report(results: Sequence[dict[str, Any]], choices: Sequence[SceneChoice],
                    envs: Sequence[str]) -> list[str]:  # fmt: skip
    """Markdown lines: per scene file the persons, the flights and the keep-out entries, then one
    row per flight."""
    lines = [
        "",
        "## Crossings",
        "",
        "| scene | persons | eligible | with a task | flown (every k-th) | method | entry runs | "
        "entry steps | goals reached | median / smallest closest approach (m) | "
        "median travel time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for env, ch in zip(envs, choices, strict=True):
        rs = [r for r in results if r["env"] == env]
        for m in sorted({str(r["method"]) for r in rs}):
            ms = [r for r in rs if r["method"] == m]
            d = [_num(r, "min_distance_m") for r in ms]
            tt = [_num(r, "travel_time_s") for r in ms if r["travel_time_s"] is not None]
            reached = sum(1 for r in ms if r["reached_goal"])
            runs = sum(1 for r in ms if int(r["violations"]) > 0)
            steps = sum(int(r["violations"]) for r in ms)
            t_med = f"{np.median(tt):.1f}" if tt else "-"
            lines.append(
                f"| {env} | {ch.persons} | {ch.eligible} | {ch.buildable} | {len(ms)} "
                f"({ch.every}) | {m} | {runs} | {steps} | {reached}/{len(ms)} "
                f"({100.0 * reached / len(ms):.0f} %) | {np.median(d):.2f} / {min(d):.2f} | "
                f"{t_med} |"
            )
    lines += [
        "",
        "| flight | method | her speed (m/s) | angle (deg) | delay (s) | closest (m) | "
        "entry steps | reached | travel (s) | fallbacks | tracker verdicts |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        c = r["crossing"]
        tt = r["travel_time_s"]
        poses = r.get("poses", {})
        lines.append(
            f"| {r['walk']} | {r['method']} | {c['her_speed_mps']:.2f} | "
            f"{c['angle_deg']:.0f} | {c['delay_s']:.1f} | {_num(r, 'min_distance_m'):.2f} | "
            f"{r['violations']} | {'yes' if r['reached_goal'] else 'NO'} | "
            f"{'-' if tt is None else f'{float(tt):.1f}'} | {r['fallbacks']} | "
            f"{', '.join(f'{k} {v}' for k, v in sorted(poses.items()))} |"
        )
    return lines
