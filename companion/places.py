"""Places she stood: goals the model learns online (Sec. III-C "online model updates").

The scenario names the goals the robot knows; a person also goes where it does not - back to
where she came from, to a place she stopped at before.  The robot cannot know those places in
advance, but it sees her stand at them.  A *place* is where she stood for at least ``dwell_s``
(the time of her standing steps, slower than the model's walking speed threshold, within
``radius_m`` of where the stand began) that no known goal explains (farther than ``radius_m``
from every known goal) and no place already remembered covers (farther than ``radius_m`` from
each).  It becomes a place when she has walked off, more than ``radius_m`` from where the stand
began (a burst of mocap noise, or her shuffling on the spot, does not end a stand): from then on
"she walks back to it" is a goal hypothesis of her belief (``companion.predictor``), so that
the first steps of her return are read as a confident walk towards it, not as a low-confidence
random walk round where she stands (docs/montecarlo.md: the drone hovering on her way back to
her start; 6 of seed 61's 7 violating flights).

This module only decides *when* a place is made: a pure state machine over her steps, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass
class StandWatch:
    """Her current stand: where it began, when she was last seen, and how long she has stood
    (the standing steps' time) within ``radius_m`` of it; ``at_m`` None: no stand."""

    dwell_s: float
    radius_m: float
    at_m: NDArray[np.float64] | None = None
    last_t_s: float = 0.0
    stood_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("dwell_s", "radius_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"place {name} must be positive, got {v}")

    def reset(self) -> None:
        """Forget the stand (she was not seen for a while: it does not span the gap)."""
        self.at_m = None

    def step(
        self,
        t_s: float,
        xy_m: NDArray[np.float64],
        walking: bool,
        known_m: NDArray[np.float64],
    ) -> NDArray[np.float64] | None:
        """One of her steps (at t_s she is at xy_m; ``walking``: the step was faster than the
        model's walking threshold).  Returns the new place when a stand ends here - she is
        more than ``radius_m`` from where it began - after at least ``dwell_s`` of standing
        steps, with no known goal or place (rows of ``known_m``, possibly none) within
        ``radius_m`` of it; otherwise None.  Walking steps within the radius (shuffling, a
        burst of mocap noise) neither end a stand nor count as standing."""
        at = self.at_m
        if at is None:
            if not walking:
                self.at_m, self.last_t_s, self.stood_s = np.array(xy_m, dtype=np.float64), t_s, 0.0
            return None
        dt_s, self.last_t_s = t_s - self.last_t_s, t_s
        if float(np.hypot(*(np.asarray(xy_m) - at))) <= self.radius_m:
            if not walking:
                self.stood_s += dt_s
            return None
        self.at_m = None
        if self.stood_s < self.dwell_s:
            return None
        if known_m.size and float(np.hypot(*(known_m - at).T).min()) <= self.radius_m:
            return None
        return at


def merge_places(places_m: Sequence[ArrayLike], radius_m: float) -> NDArray[np.float64]:
    """The places (n, 2) in order, one per ``radius_m``: a later place replaces an earlier one
    within ``radius_m`` of it (she stood there again), so the newest come last."""
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"place radius must be positive, got {radius_m}")
    out: list[NDArray[np.float64]] = []
    for q in places_m:
        qa = np.asarray(q, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(qa)):
            raise ValueError(f"a place must be a finite (x, y), got {qa.tolist()}")
        out = [o for o in out if float(np.hypot(*(o - qa))) > radius_m] + [qa]
    return np.array(out, dtype=np.float64).reshape(-1, 2)
