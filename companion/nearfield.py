"""Kinematic near-field: where a person can physically be in the next second, forecast-free.

The belief-based forecast (``companion.predictor``) can be wrong for about a second after she sets
off from a stand or when her goal is unmodelled (``docs/montecarlo.md``); a walker at 0.5-0.8 m/s
closes 0.5-0.8 m in that second.  The near-field bounds her position over a short horizon
T_nf by kinematics alone: from the tracker's position p and velocity v, with her acceleration
bounded by a_max (|a| <= a_max), at t_k = k dt

    |x_H(t_k) - (p + v t_k)| <= a_max t_k^2 / 2        (double integrator, |a| <= a_max)

and, with the tracker's uncertainty (sigma_p the largest position standard deviation, sigma_v the
largest velocity standard deviation, n_sigma of each) and one grid cell for the rounding of cell
centres,

    r_k = a_max t_k^2 / 2 + n_sigma (sigma_p + sigma_v t_k) + cell_m,   for t_k <= T_nf.

Every cell whose centre lies within r_k of p + v t_k holds mass 1 at step k, so any planner
rectangle touching it has a marginal >= 1 > P_th and is rejected (the same device as
``companion.pipeline.lost_person_occupancy``).  Steps after T_nf hold nothing.  The result is
added to the predictor's forecast (union bound: summed-area tables add).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.grid import Grid
from companion.occupancy import summed_area


def nearfield_radii_m(
    n_steps: int,
    dt_s: float,
    horizon_s: float,
    accel_max_mps2: float,
    pos_std_m: float,
    vel_std_mps: float,
    n_sigma: float,
    cell_m: float,
) -> NDArray[np.float64]:
    """r_k for k = 0..n_steps (module docstring); NaN where t_k > horizon_s (no near-field)."""
    for name, v in (
        ("dt_s", dt_s),
        ("cell_m", cell_m),
    ):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive, got {v}")
    for name, v in (
        ("horizon_s", horizon_s),
        ("accel_max_mps2", accel_max_mps2),
        ("pos_std_m", pos_std_m),
        ("vel_std_mps", vel_std_mps),
        ("n_sigma", n_sigma),
    ):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    t_s = dt_s * np.arange(n_steps + 1)
    r_m = 0.5 * accel_max_mps2 * t_s**2 + n_sigma * (pos_std_m + vel_std_mps * t_s) + cell_m
    return np.where(t_s <= horizon_s + 1e-9, r_m, np.nan)


def nearfield_grids(
    grid: Grid,
    pos_xy_m: NDArray[np.float64],
    vel_xy_mps: NDArray[np.float64],
    radii_m: NDArray[np.float64],
    dt_s: float,
) -> NDArray[np.float64]:
    """Indicator grids occ[k, iy, ix]: 1 where the cell centre is within radii_m[k] of
    pos + vel t_k, 0 elsewhere and wherever radii_m[k] is NaN (beyond the horizon).

    A centre off the grid (a person at or past the room's edge, or her extrapolation) is first
    moved to the nearest point of the box of cell centres.  That projection is onto a convex set,
    so it brings no cell centre further away: every cell within r of the true centre is still
    marked, and the disc is never empty (before, a person 10 cm past the edge had no near-field
    and a lost one no disc until it grew back onto the grid)."""
    p = np.asarray(pos_xy_m, dtype=np.float64).reshape(2)
    v = np.asarray(vel_xy_mps, dtype=np.float64).reshape(2)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise ValueError("near-field position and velocity must be finite")
    xs = grid.x0_m + (np.arange(grid.nx) + 0.5) * grid.cell_m
    ys = grid.y0_m + (np.arange(grid.ny) + 0.5) * grid.cell_m
    t_s = dt_s * np.arange(len(radii_m))
    cx = np.clip(p[0] + v[0] * t_s, xs[0], xs[-1])
    cy = np.clip(p[1] + v[1] * t_s, ys[0], ys[-1])
    occ = np.zeros((len(radii_m), grid.ny, grid.nx))
    for k, r in enumerate(np.asarray(radii_m, dtype=np.float64)):
        if not r >= 0.0:  # NaN (beyond the horizon): no cell
            continue
        # only the disc's bounding box of centres (a cell of slack each side) is measured
        c0, c1 = np.searchsorted(xs, (cx[k] - r - grid.cell_m, cx[k] + r + grid.cell_m))
        r0, r1 = np.searchsorted(ys, (cy[k] - r - grid.cell_m, cy[k] + r + grid.cell_m))
        d_m = np.hypot(xs[None, c0:c1] - cx[k], ys[r0:r1, None] - cy[k])
        occ[k, r0:r1, c0:c1] = d_m <= r
    return occ


def nearfield_sat(
    grid: Grid,
    pos_xy_m: NDArray[np.float64],
    vel_xy_mps: NDArray[np.float64],
    pos_cov_m2: NDArray[np.float64],
    vel_cov_m2ps2: NDArray[np.float64],
    dt_s: float,
    n_steps: int,
    horizon_s: float,
    accel_max_mps2: float,
    n_sigma: float,
) -> NDArray[np.float64]:
    """Summed-area tables (n_on, ny + 1, nx + 1) of the near-field of one track over its steps
    k = 0..n_on - 1 (those with t_k <= horizon_s; the forecast's later steps hold nothing), to
    be added to the first n_on steps of the forecast's ``sat``.  The standard deviations are the
    square roots of the largest eigenvalues of the 2x2 position and velocity covariances."""
    pc = np.asarray(pos_cov_m2, dtype=np.float64).reshape(2, 2)
    vc = np.asarray(vel_cov_m2ps2, dtype=np.float64).reshape(2, 2)
    if not (np.all(np.isfinite(pc)) and np.all(np.isfinite(vc))):
        raise ValueError("near-field covariances must be finite")
    pos_std_m = math.sqrt(max(0.0, float(np.linalg.eigvalsh(pc).max())))
    vel_std_mps = math.sqrt(max(0.0, float(np.linalg.eigvalsh(vc).max())))
    radii = nearfield_radii_m(
        n_steps, dt_s, horizon_s, accel_max_mps2, pos_std_m, vel_std_mps, n_sigma, grid.cell_m
    )
    # the near-field's steps (t_k <= horizon_s) are a prefix; the tables after it would be zero,
    # so only the prefix is built (the whole forecast window cost 15 ms a replan, the prefix 4)
    n_on = int(np.count_nonzero(np.isfinite(radii)))
    if n_on == 0:
        return np.zeros((0, grid.ny + 1, grid.nx + 1))
    return summed_area(nearfield_grids(grid, pos_xy_m, vel_xy_mps, radii[:n_on], dt_s))
