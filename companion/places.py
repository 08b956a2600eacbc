"""Places she stood: goals the model learns online (Sec. III-C "online model updates").

The scenario names the goals the robot knows; a person also goes where it does not - back to
where she came from, to a place she stopped at before.  The robot cannot know those places in
advance, but it sees her stand at them.  A *place* is where she stood for at least ``dwell_s``
(consecutive standing steps, slower than the model's walking speed threshold) that no known goal
explains (farther than ``radius_m`` from every known goal) and no place already remembered
covers (farther than ``radius_m`` from each).  It becomes a place when she walks off: from then
on "she walks back to it" is a goal hypothesis of her belief (``companion.predictor``), so that
the first steps of her return are read as a confident walk towards it, not as a low-confidence
random walk round where she stands (docs/montecarlo.md: the drone hovering on her way back to
her start; 6 of seed 61's 7 violating flights).

This module only decides *when* a place is made: a pure state machine over her steps, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass
class StandWatch:
    """Her current stand: where and since when she has stood (None: she is walking)."""

    dwell_s: float
    radius_m: float
    since_s: float | None = None
    at_m: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        for name in ("dwell_s", "radius_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"place {name} must be positive, got {v}")

    def step(
        self,
        t_s: float,
        xy_m: NDArray[np.float64],
        walking: bool,
        known_m: NDArray[np.float64],
    ) -> NDArray[np.float64] | None:
        """One of her steps (at t_s she is at xy_m).  Returns the new place when a stand of at
        least ``dwell_s`` ends here with her walking off and no known goal or place (rows of
        ``known_m``, possibly none) within ``radius_m`` of it; otherwise None."""
        if not walking:
            if self.since_s is None:
                self.since_s, self.at_m = t_s, np.array(xy_m, dtype=np.float64)
            return None
        since, at = self.since_s, self.at_m
        self.since_s = self.at_m = None
        if since is None or at is None or t_s - since < self.dwell_s:
            return None
        if known_m.size and float(np.hypot(*(known_m - at).T).min()) <= self.radius_m:
            return None
        return at
