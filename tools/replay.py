"""Turning a walk (recorded or generated) into what the predictor consumes."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputError
from companion.grid import Room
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


def check_in_room(walk: Walk, room: Room, margin_m: float = 0.25) -> None:
    """Refuse a walk that leaves the room by more than margin_m (a wrong file or frame)."""
    x, y = walk.xy_m[:, 0], walk.xy_m[:, 1]
    bad = (
        (x < room.x_min_m - margin_m)
        | (x > room.x_max_m + margin_m)
        | (y < room.y_min_m - margin_m)
        | (y > room.y_max_m + margin_m)
    )
    if np.any(bad):
        i = int(np.argmax(bad))
        raise InputError(
            f"{walk.source}: person {walk.person_id!r} is outside the room at t = "
            f"{walk.t_s[i]:.2f} s, position ({x[i]:.2f}, {y[i]:.2f}) m; room is x in "
            f"[{room.x_min_m}, {room.x_max_m}], y in [{room.y_min_m}, {room.y_max_m}]"
        )


def load_walk_spec(
    spec: str,
    scenario: object | None = None,
    *,
    topic: str | None = None,
    person: str | None = None,
    seed: int = 0,
) -> Walk:
    """A walk from a file path (any format tools.walkio reads) or ``generate:KIND``.

    Generated walks (tools.walkgen) use the scenario's human start and goals.
    """
    if spec.startswith("generate:"):
        from tools import walkgen

        return walkgen.generate(spec.split(":", 1)[1], scenario, seed=seed)
    from tools.walkio import load_walk

    return load_walk(spec, person=person, topic=topic)
