"""An occupancy forecast: where a person may be at each future step, with O(1) rectangle queries.

``Occupancy`` is what the predictor hands to the planner.  For step k (time ``t0_s + k*dt_s``) it
holds the summed-area table ``sat[k]`` of the forecast mass on the grid and ``slack[k]``, an upper
bound on the mass the forecast does not show (belief components dropped for speed, cell mass pruned
below a threshold).  ``rect_mass`` is therefore an upper bound on the true forecast probability that
the person is inside the rectangle:

    P(x_H^k in R) <= sum of cell masses over the cells that touch R  +  slack[k].

Cells touching R are found by rounding outwards, so the bound never shrinks the rectangle; a
rectangle at or past the grid's edge is answered by the nearest edge cells, where the forecast
holds a person standing off the grid (``Occupancy.cell_range``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.grid import Grid


def summed_area(occ: NDArray[np.floating]) -> NDArray[np.float64]:
    """Summed-area tables of occ[..., ny, nx]: sat[..., i, j] = occ[..., :i, :j].sum()."""
    occ = np.asarray(occ, dtype=np.float64)
    sat = np.zeros(occ.shape[:-2] + (occ.shape[-2] + 1, occ.shape[-1] + 1), dtype=np.float64)
    sat[..., 1:, 1:] = occ.cumsum(axis=-2).cumsum(axis=-1)
    return sat


def _clamped_range(
    lo_m: float, hi_m: float, origin_m: float, cell_m: float, n: int
) -> tuple[int, int]:
    """Cells [i0, i1) of one axis touching [lo_m, hi_m], clamped onto the grid, at least one."""
    i0 = min(max(0, math.floor((lo_m - origin_m) / cell_m)), n - 1)
    i1 = max(min(n, math.ceil((hi_m - origin_m) / cell_m)), i0 + 1)
    return i0, i1


@dataclass(frozen=True)
class Occupancy:
    """Forecast occupancy on ``grid`` for steps k = 0..n_steps at times t0_s + k*dt_s."""

    grid: Grid
    t0_s: float
    dt_s: float
    sat: NDArray[np.float64]  # (n_steps+1, ny+1, nx+1)
    slack: NDArray[np.float64]  # (n_steps+1,)
    out_of_room: NDArray[np.float64] | None = None  # (n_steps+1,) mass that left the grid

    def __post_init__(self) -> None:
        g = self.grid
        if self.sat.ndim != 3 or self.sat.shape[1:] != (g.ny + 1, g.nx + 1):
            raise ValueError(f"sat shape {self.sat.shape} does not match grid {g.ny}x{g.nx}")
        if self.slack.shape != (self.sat.shape[0],):
            raise ValueError("slack needs one entry per step")
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {self.dt_s}")

    @staticmethod
    def from_grids(
        grid: Grid,
        t0_s: float,
        dt_s: float,
        occ: NDArray[np.floating],
        slack: NDArray[np.floating] | None = None,
    ) -> Occupancy:
        """Build from dense occupancy grids occ[k, iy, ix] (tests, synthetic forecasts)."""
        occ = np.asarray(occ, dtype=np.float64)
        if occ.ndim != 3:
            raise ValueError(f"occ must be (steps, ny, nx), got {occ.shape}")
        s = np.zeros(occ.shape[0]) if slack is None else np.asarray(slack, dtype=np.float64)
        return Occupancy(grid, float(t0_s), float(dt_s), summed_area(occ), s)

    @property
    def n_steps(self) -> int:
        """Number of future steps (step 0 is now)."""
        return self.sat.shape[0] - 1

    @property
    def horizon_s(self) -> float:
        return self.n_steps * self.dt_s

    def total_mass(self, k: int) -> float:
        return float(self.sat[k, -1, -1])

    def grid_at(self, k: int) -> NDArray[np.float64]:
        """The dense occupancy of step k (recovered from its summed-area table)."""
        s = self.sat[k]
        return s[1:, 1:] - s[:-1, 1:] - s[1:, :-1] + s[:-1, :-1]

    def cell_range(
        self, x_min_m: float, x_max_m: float, y_min_m: float, y_max_m: float
    ) -> tuple[int, int, int, int]:
        """Half-open index ranges [ix0, ix1) x [iy0, iy1) of the cells that touch the rectangle,
        never empty.

        A person off the grid is held in its nearest edge cells (``forecast.start_splat`` clamps
        her there, and no forecast mass leaves the grid), so a rectangle at or past the grid's
        edge is answered by the edge cells nearest it (a point on a cell boundary by one cell):
        her mass is counted wherever she stands, and the answer stays an upper bound.  Before,
        a rectangle wholly past the edge got an empty range (mass 0: she vanished, and
        ``wary predict`` crashed on the empty slice)."""
        for v in (x_min_m, x_max_m, y_min_m, y_max_m):
            if not math.isfinite(v):
                raise ValueError(
                    f"rectangle bounds must be finite, got x [{x_min_m}, {x_max_m}], "
                    f"y [{y_min_m}, {y_max_m}]"
                )
        if x_max_m < x_min_m or y_max_m < y_min_m:
            raise ValueError(
                f"rectangle needs min <= max, got x [{x_min_m}, {x_max_m}], "
                f"y [{y_min_m}, {y_max_m}]"
            )
        g = self.grid
        ix0, ix1 = _clamped_range(x_min_m, x_max_m, g.x0_m, g.cell_m, g.nx)
        iy0, iy1 = _clamped_range(y_min_m, y_max_m, g.y0_m, g.cell_m, g.ny)
        return ix0, ix1, iy0, iy1

    def rect_mass(
        self, k: int, x_min_m: float, x_max_m: float, y_min_m: float, y_max_m: float
    ) -> float:
        """Upper bound on the probability the person is in the rectangle at step k (O(1))."""
        if not 0 <= k <= self.n_steps:
            raise IndexError(f"step {k} outside the forecast (0..{self.n_steps})")
        ix0, ix1, iy0, iy1 = self.cell_range(x_min_m, x_max_m, y_min_m, y_max_m)
        s = self.sat[k]
        inside = 0.0
        if ix1 > ix0 and iy1 > iy0:
            inside = float(s[iy1, ix1] - s[iy0, ix1] - s[iy1, ix0] + s[iy0, ix0])
        return inside + float(self.slack[k])

    def step_at(self, t_s: float) -> tuple[int, int]:
        """The forecast steps bracketing time t_s (floor, ceil), clipped to the horizon's ends.

        Callers that need a bound at an arbitrary time take the larger mass of the two.
        Raises if t_s is beyond the horizon: time past the forecast is not free.
        """
        u = (t_s - self.t0_s) / self.dt_s
        if u > self.n_steps + 1e-9:
            raise ValueError(f"time {t_s:.3f} s is beyond the forecast horizon")
        u = max(0.0, u)
        return int(math.floor(u + 1e-9)), min(self.n_steps, int(math.ceil(u - 1e-9)))
