"""Cost-to-go round where she stands: the progress plan's way past a person who stays put.

When the goal cannot be reached inside the forecast window, the planner's search ends at a
"progress" leaf at the window's last step, scored g + h (``companion.planner``).  With h the
straight-line distance, the line through a person counts as free after the window, so behind a
person who stands the best leaf is to wait where she blocks the line, at P_th from her, and every
replan waits again: the drone stalled 0.7 m from her for the rest of the flight while a way round
her was open (docs/montecarlo.md, "Seeds 65-67", "Stalls").

Here the leaf's cost-to-go is that of the cheapest lattice path to the goal at full speed, where
a move into a lattice cell where she stands costs ``BLOCKED_FACTOR`` times more.  Where she stands
(``Planner``'s ``_round_cost``): the cells whose rectangle marginal exceeds p_th at the window's
last step, in the connected pieces that hold a cell her forecast holds above p_th through the
whole window.  A stand and the spread round it, not a walker's way: round every cell of her
window the drone waited for a crossing walker to clear the room (a paper-room crossing took
18.6 s instead of 12.0 s), and round where a walker is at the window's end it followed her into
the corner she was walking to (seed 65 trial 831).

    C(c) = min over 8-connected lattice paths c -> goal of
           sum over their moves of w(cell entered) (move length + c0 dt),
    w = BLOCKED_FACTOR where she stands (above), 1 elsewhere,

with the planner's own step cost (``PlannerSettings.c0_m_per_s``), seeded at the cells within one
lattice step of the goal with their free-form step to it (Dijkstra over the valid cells, moves of
cell and sqrt(2) cell).  A blocked cell is dear, not forbidden: when she will stand at the goal, or
between the drone and it with no way round, the cost still falls towards the goal.  Only
leaf-only searches use it (the goal cannot be held, or not reached, inside the window): where a
goal plan is possible the admissible straight-line heuristic keeps the search optimal.  Safety
does not depend on it: it only orders plans that all passed.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

BLOCKED_FACTOR = 5.0  # a move into a cell she is forecast to hold costs this many times more
_SQRT2 = math.sqrt(2.0)


@njit(cache=True)
def lattice_cost(weight, seed, cell_m, c0dt):  # type: ignore[no-untyped-def]
    """C over the (ny, nx) lattice: ``weight`` the cost factor of entering each cell (inf: not
    a lattice cell), ``seed`` the seeds' start costs (inf where not a seed)."""
    ny, nx = weight.shape
    dist = np.full((ny, nx), np.inf)
    heap = [(0.0, 0)]
    heap.pop()
    for iy in range(ny):
        for ix in range(nx):
            if weight[iy, ix] < np.inf and seed[iy, ix] < np.inf:
                dist[iy, ix] = seed[iy, ix]
                heapq.heappush(heap, (seed[iy, ix], iy * nx + ix))
    while len(heap) > 0:
        d, flat = heapq.heappop(heap)
        iy = flat // nx
        ix = flat - iy * nx
        if d > dist[iy, ix]:
            continue
        for dy in range(-1, 2):
            jy = iy + dy
            if jy < 0 or jy >= ny:
                continue
            for dx in range(-1, 2):
                jx = ix + dx
                if (dx == 0 and dy == 0) or jx < 0 or jx >= nx or not weight[jy, jx] < np.inf:
                    continue
                step = c0dt + cell_m * (_SQRT2 if dx != 0 and dy != 0 else 1.0)
                nd = d + weight[jy, jx] * step
                if nd < dist[jy, jx]:
                    dist[jy, jx] = nd
                    heapq.heappush(heap, (nd, jy * nx + jx))
    return dist


def cost_to_go(
    x_of: NDArray[np.float64],
    y_of: NDArray[np.float64],
    valid: NDArray[np.bool_],
    blocked: NDArray[np.bool_],
    goal_xy_m: NDArray[np.float64],
    cell_m: float,
    c0dt: float,
) -> NDArray[np.float64]:
    """The leaves' cost-to-go C (ny, nx) (module docstring) over the lattice cells
    (x_of[ix], y_of[iy]): ``valid`` those the drone may be at, ``blocked`` where she stands
    (module docstring).  Inf where a cell is not valid."""
    shape = (y_of.size, x_of.size)
    if valid.shape != shape or blocked.shape != shape:
        raise ValueError(f"masks {valid.shape}, {blocked.shape} do not match the lattice {shape}")
    for name, v in (("cell_m", cell_m), ("c0dt", c0dt)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive, got {v}")
    dx = goal_xy_m[0] - x_of[None, :]
    dy = goal_xy_m[1] - y_of[:, None]
    near = (np.abs(dx) <= cell_m + 1e-9) & (np.abs(dy) <= cell_m + 1e-9)
    seed = np.where(near, np.hypot(dx, dy) + c0dt, np.inf)
    weight = np.where(valid, np.where(blocked, BLOCKED_FACTOR, 1.0), np.inf)
    return lattice_cost(weight, seed, float(cell_m), float(c0dt))
