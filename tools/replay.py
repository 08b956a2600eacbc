"""Turning a walk (recorded or generated) into what the predictor consumes."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputError
from companion.grid import Room
from companion.scenario import Scenario
from tools.walkio import Walk, drop_repeats


def resample(walk: Walk, dt_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions at t0, t0 + dt, ... by linear interpolation, after dropping repeated samples.

    Repeats (the mocap logger re-sending the last pose) are removed first so that interpolation
    runs between real samples instead of reading the repeat as a stop followed by a jump.
    """
    if not dt_s > 0:
        raise InputError(f"dt must be positive, got {dt_s}")
    w = drop_repeats(walk)
    if len(w) < 2 or w.duration_s <= 0:
        raise InputError(f"{walk.source}: walk of {walk.person_id!r} has fewer than two samples")
    t = np.arange(w.t_s[0], w.t_s[-1] + 1e-9, dt_s)
    xy = np.column_stack([np.interp(t, w.t_s, w.xy_m[:, 0]), np.interp(t, w.t_s, w.xy_m[:, 1])])
    return t, xy


WALK_ROOM_MARGIN_M = 0.25  # a walk further than this outside the room is a wrong file or frame


def check_in_room(walk: Walk, room: Room, margin_m: float = WALK_ROOM_MARGIN_M) -> str | None:
    """Refuse a walk that leaves the room by more than margin_m (a wrong file or frame).

    A walk that leaves it by less (real mocap: a person a few cm past a wall line, or past the
    forecast grid's edge) is accepted: the companion forecasts her from the nearest edge of its
    grid and counts her mass there.  Returns then a warning for the user (None if she stays
    inside), naming how far out she went and when."""
    x, y = walk.xy_m[:, 0], walk.xy_m[:, 1]  # finite: Walk refuses anything else
    past = np.maximum.reduce(
        [room.x_min_m - x, x - room.x_max_m, room.y_min_m - y, y - room.y_max_m, np.zeros_like(x)]
    )
    bounds = f"room is x in [{room.x_min_m}, {room.x_max_m}], y in [{room.y_min_m}, {room.y_max_m}]"
    bad = past > margin_m
    if np.any(bad):
        i = int(np.argmax(bad))
        raise InputError(
            f"{walk.source}: person {walk.person_id!r} is outside the room at t = "
            f"{walk.t_s[i]:.2f} s, position ({x[i]:.2f}, {y[i]:.2f}) m; {bounds} "
            f"(a walk may leave it by at most {margin_m} m)"
        )
    if not np.any(past > 0):
        return None
    out = past > 0
    i = int(np.argmax(past))
    t_out = walk.t_s[out]
    return (
        f"{walk.source}: person {walk.person_id!r} is outside the room in {int(out.sum())} of "
        f"{len(past)} samples (from t = {t_out[0]:.2f} s, at most {100 * past[i]:.0f} cm out at "
        f"t = {walk.t_s[i]:.2f} s, ({x[i]:.2f}, {y[i]:.2f}) m; {bounds}); accepted: the "
        "companion forecasts her from the nearest edge of its grid and counts her mass there"
    )


def generate_for(kind: str, scenario: Scenario | None, *, seed: int = 0) -> Walk:
    """A generated walk (tools.walkgen spec) in the scenario's room, from its human start to its
    first known goal (the second known goal is the triangle's second corner)."""
    from tools import walkgen

    if scenario is None:
        return walkgen.generate(kind, seed=seed)
    kw: dict[str, Any] = {"room": scenario.room, "goal_m": scenario.goals_m[0]}
    if scenario.human_start_m is not None:
        kw["start_m"] = scenario.human_start_m
    if len(scenario.goals_m) > 1:
        kw["goal_b_m"] = scenario.goals_m[1]
    unknown = [ob for ob in scenario.obstacles if not ob.known]
    if unknown:
        ob = unknown[0]
        kw["obstacle_center_m"] = (0.5 * (ob.x_m[0] + ob.x_m[1]), 0.5 * (ob.y_m[0] + ob.y_m[1]))
        kw["obstacle_radius_m"] = 0.5 * max(ob.x_m[1] - ob.x_m[0], ob.y_m[1] - ob.y_m[0])
    return walkgen.generate(kind, seed=seed, **kw)


def load_walk_spec(
    spec: str,
    scenario: Scenario | None = None,
    *,
    topic: str | None = None,
    person: str | None = None,
    seed: int = 0,
) -> Walk:
    """A walk from a file path (any format tools.walkio reads) or ``generate:KIND``.

    Generated walks (tools.walkgen) use the scenario's human start and goals.
    """
    if spec.startswith("generate:"):
        return generate_for(spec.split(":", 1)[1], scenario, seed=seed)
    from tools.walkio import load_walk

    return load_walk(spec, person=person, topic=topic)
