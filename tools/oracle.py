"""The oracle forecast: her true future as the planner's forecast (``wary eval --oracle``).

An evaluation device, never flown: it answers "how many of these flights could *any* predictor
have kept clean, with this robot, this planner and this tracking certificate?".  The companion
flies exactly as usual (tracking, replanning every ``replan_period_s``, the planner's search and
its min-risk fallback, the SITL's dynamics and disturbance) except that the forecast handed to
the planner is the person's true position, step by step over the forecast horizon:

    occ_k(c) = 1  if her true position x_H(t_s + k dt_s) lies in cell c,   0 otherwise,

for k = 0 .. n_steps (the predictor's own dt_s and horizon).  Every planner rectangle that
touches her cell at a bracketing forecast step has marginal 1 > P_th and is rejected, so a plan
that passes keeps its keep-out rectangle (l + E wide) off her true path at every lattice state
of the horizon.  A violation that remains with the oracle is one no forecast could have
prevented: the robot (``speed_mps`` per axis) could not get out of her way in time from where it
was, or she crossed it between two lattice states (the planner's documented approximation).
So the oracle's violation count is a floor for the Monte-Carlo claim under that distribution
(``docs/montecarlo.md``).

``oracle:H`` (``horizon_s = H``) is the decomposition between the two: the companion's own
forecast (predictor and near-field, unchanged) *plus* her true cell over the first H seconds
(the summed-area tables add, as the near-field's do).  What a perfect H-second look-ahead would
remove from the violation count is what the forecast's first H seconds cost.

Her truth after the walk ends is where she stopped (as the evaluation's truth).  A true position
past the grid's edge (recorded walks may leave the room by up to ``WALK_ROOM_MARGIN_M``, which
``wary eval`` accepts with a warning) lights the nearest edge cell, where the model's forecast
holds her too (``Occupancy.cell_range``); one further out than that margin is a harness error,
raised.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.grid import Grid
from companion.occupancy import Occupancy
from companion.pipeline import Pipeline
from tools.replay import WALK_ROOM_MARGIN_M

Truth = Callable[[float], np.ndarray]  # t_s -> her true (x, y) in the room frame (ENU, metres)


def oracle_occupancy(
    truth: Truth, grid: Grid, t0_s: float, dt_s: float, n_steps: int, horizon_s: float = math.inf
) -> Occupancy:
    """The one-hot forecast of her true positions at t0_s + k dt_s, k = 0..n_steps (steps after
    ``horizon_s`` are empty)."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"oracle forecast dt_s must be positive, got {dt_s}")
    if n_steps < 1:
        raise ValueError(f"oracle forecast needs n_steps >= 1, got {n_steps}")
    occ = np.zeros((n_steps + 1, grid.ny, grid.nx))
    for k in range(n_steps + 1):
        if k * dt_s > horizon_s + 1e-9:
            break
        x_m, y_m = (float(v) for v in truth(t0_s + k * dt_s))
        past_m = max(grid.x0_m - x_m, x_m - grid.x_max_m, grid.y0_m - y_m, y_m - grid.y_max_m, 0.0)
        if not (math.isfinite(x_m) and math.isfinite(y_m)) or past_m > WALK_ROOM_MARGIN_M:
            raise ValueError(
                f"oracle forecast: her true position ({x_m:.3f}, {y_m:.3f}) m at "
                f"t = {t0_s + k * dt_s:.2f} s is outside the forecast grid by more than "
                f"{WALK_ROOM_MARGIN_M} m"
            )
        ix = min(max(math.floor((x_m - grid.x0_m) / grid.cell_m), 0), grid.nx - 1)
        iy = min(max(math.floor((y_m - grid.y0_m) / grid.cell_m), 0), grid.ny - 1)
        occ[k, iy, ix] = 1.0
    return Occupancy.from_grids(grid, t0_s, dt_s, occ)


class OraclePipeline(Pipeline):
    """The pipeline with ``forecast`` replaced by :func:`oracle_occupancy` of ``truth``.

    Everything else (pose intake, tracking, replanning, splicing, fallbacks, the tracking check)
    is the flying pipeline's own code."""

    def __init__(
        self, *args: Any, truth: Truth, horizon_s: float | None = None, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        if horizon_s is not None and not (math.isfinite(horizon_s) and horizon_s > 0):
            raise ValueError(f"oracle horizon must be positive seconds, got {horizon_s}")
        self._truth = truth
        self._horizon_s = horizon_s

    def forecast(self, now_s: float) -> Occupancy:
        if self._horizon_s is None:  # her truth alone, on the predictor's step and horizon
            s = self._pred_settings
            return oracle_occupancy(self._truth, self.grid, now_s, s.dt_s, s.n_steps)
        model = super().forecast(now_s)  # the companion's own forecast, on its own clock
        truth = oracle_occupancy(
            self._truth, self.grid, now_s, model.dt_s, model.n_steps, self._horizon_s
        )
        return Occupancy(
            self.grid, now_s, model.dt_s, model.sat + truth.sat, model.slack, model.out_of_room
        )


def parse_forecast(text: str) -> float | None:
    """``EvalSettings.forecast``: "model" (None: no oracle), "oracle" (inf) or "oracle:H"."""
    if text == "model":
        return None
    if text == "oracle":
        return math.inf
    head, _, tail = text.partition(":")
    if head == "oracle" and tail:
        try:
            h = float(tail)
        except ValueError:
            h = math.nan
        if math.isfinite(h) and h > 0:
            return h
    raise ValueError(
        f"forecast must be model, oracle or oracle:H (H > 0 seconds of her truth), got {text!r}"
    )
