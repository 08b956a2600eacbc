"""The occupancy forecast: propagate the person's position distribution through the policy.

Paper eq. (pred_recursive), for each hypothesis (beta, g):
    P(x^{k+1}) = sum_x sum_u 1{x^{k+1} = x + u} P(u | x; beta, g) P(x^k = x),
then the forecast is the belief-weighted mixture over hypotheses.

On the grid: the person stands at cell centres; a step of s = L / cell cells in heading theta lands
between cells and its mass is split bilinearly over the four cells round the landing point.
Actions whose landing point is outside the room are impossible there (the person cannot walk
through walls): the policy is renormalised over the feasible ones, so no mass leaves the room.
Merging all K + 1 actions' bilinear weights gives, per cell, a (2R + 1)^2 stencil (R = ceil(s)),
precomputed once per (goal, beta, quantised speed) and reused until the speed estimate moves.

Speed: from a known start the support grows by at most R cells a step, so each hypothesis works in
a window that grows with k; edge rows and columns of the window whose mass falls below
``trim_line_mass`` are pruned, hypotheses of negligible belief weight (together at most
``drop_weight``) are skipped, and both are carried as *slack*: an upper bound, per step, on the
forecast mass not shown.  Rectangle queries add the slack, so collision probabilities computed
from the forecast remain upper bounds on the model's.

Two implementations: a compiled kernel (numba) and a pure-numpy reference that tests compare it
against.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from companion.grid import Grid, Room
from companion.human_model import action_directions
from companion.occupancy import Occupancy

# from this many grid columns on, the row-vectorised radius-1 kernel is used
WIDE_GRID_CELLS = 48


@dataclass(frozen=True)
class Stencils:
    """Per-hypothesis, per-cell transition stencils, in gather layout:

    gather[c, o, iy, ix] = P(next cell = (iy, ix) | cell (iy - dy[o], ix - dx[o]); hypothesis c),
    hypotheses ordered goal-major: c = goal_index * n_beta + beta_index.  The kernel's inner loop
    then runs over contiguous cells of one row, which the compiler vectorises.
    """

    gather: NDArray[np.float32]  # (C, S, ny, nx)
    dy: NDArray[np.int64]  # (S,)
    dx: NDArray[np.int64]  # (S,)
    radius: int
    step_cells: float


@numba.njit(cache=True)
def _stencil_kernel(
    pos: np.ndarray,  # (ny, nx, 2) the person's position in each cell, metres
    goals: np.ndarray,  # (G, 2)
    dirs: np.ndarray,  # (A, 2) unit step directions, row 0 = stay
    step_m: float,
    feasible: np.ndarray,  # (ny, nx, A) bool
    betas: np.ndarray,  # (B,)
    corner_dx: np.ndarray,  # (A, 4) bilinear corner offsets of each action's landing point
    corner_dy: np.ndarray,
    corner_w: np.ndarray,  # (A, 4) bilinear weights
    radius: int,
    out: np.ndarray,  # (G*B, S, ny, nx) float32, zero on entry: gather layout
) -> None:
    n_g = goals.shape[0]
    ny, nx, n_a = feasible.shape
    side = 2 * radius + 1
    q = np.empty((ny, nx, n_a))
    p = np.empty(n_a)
    for g in range(n_g):
        # Q(x, u; g) = -(|u| + |x + u - g|) / L   (as human_model.q_values)
        for iy in range(ny):
            for ix in range(nx):
                for a in range(n_a):
                    ux, uy = step_m * dirs[a, 0], step_m * dirs[a, 1]
                    ex = pos[iy, ix, 0] + ux - goals[g, 0]
                    ey = pos[iy, ix, 1] + uy - goals[g, 1]
                    q[iy, ix, a] = (
                        -(math.sqrt(ux * ux + uy * uy) + math.sqrt(ex * ex + ey * ey)) / step_m
                    )
        # one hypothesis at a time, so that its table stays in cache while it is written
        for b in range(betas.shape[0]):
            c = g * betas.shape[0] + b
            beta = betas[b]
            for iy in range(ny):
                for ix in range(nx):
                    zmax = -1e300
                    for a in range(n_a):
                        if feasible[iy, ix, a]:
                            zmax = max(zmax, beta * q[iy, ix, a])
                    tot = 0.0
                    for a in range(n_a):
                        if feasible[iy, ix, a]:
                            p[a] = math.exp(beta * q[iy, ix, a] - zmax)
                            tot += p[a]
                        else:
                            p[a] = 0.0
                    for a in range(n_a):
                        pa = p[a] / tot
                        if pa == 0.0:
                            continue
                        for n in range(4):
                            w = corner_w[a, n]
                            if w <= 1e-12:
                                continue
                            ty = min(max(iy + corner_dy[a, n], 0), ny - 1)
                            tx = min(max(ix + corner_dx[a, n], 0), nx - 1)
                            slot = (ty - iy + radius) * side + (tx - ix + radius)
                            out[c, slot, ty, tx] += pa * w


def build_stencils(
    grid: Grid,
    room: Room,
    goals_m: NDArray[np.float64],
    betas: NDArray[np.float64],
    step_m: float,
    n_headings: int,
) -> Stencils:
    """Precompute the stencils for every (goal, beta) at step length ``step_m``."""
    if not step_m > 0:
        raise ValueError(f"step length must be positive, got {step_m}")
    s = step_m / grid.cell_m
    radius = max(1, math.ceil(s - 1e-9))
    side = 2 * radius + 1
    oy, ox = np.divmod(np.arange(side * side), side)
    dy, dx = oy - radius, ox - radius
    dirs = action_directions(n_headings)
    xc, yc = grid.centers_m()
    # the person's position in a cell whose centre lies outside the room is the nearest room point
    px = np.clip(xc, room.x_min_m, room.x_max_m)
    py = np.clip(yc, room.y_min_m, room.y_max_m)
    pos = np.ascontiguousarray(np.stack([px, py], axis=-1))  # (ny, nx, 2)
    # landing points and feasibility: stay is always feasible
    land_x = px[..., None] + step_m * dirs[:, 0]
    land_y = py[..., None] + step_m * dirs[:, 1]
    tol = 1e-9
    feasible = (
        (land_x >= room.x_min_m - tol)
        & (land_x <= room.x_max_m + tol)
        & (land_y >= room.y_min_m - tol)
        & (land_y <= room.y_max_m + tol)
    )
    feasible[..., 0] = True
    # bilinear split of each action's landing point, in cell units relative to the source cell
    n_a = dirs.shape[0]
    corner_dx = np.zeros((n_a, 4), dtype=np.int64)
    corner_dy = np.zeros((n_a, 4), dtype=np.int64)
    corner_w = np.zeros((n_a, 4))
    for a in range(n_a):
        fx, fy = s * dirs[a, 0], s * dirs[a, 1]
        x0, y0 = math.floor(fx + 1e-12), math.floor(fy + 1e-12)
        ax, ay = fx - x0, fy - y0
        corner_dx[a] = (x0, x0 + 1, x0, x0 + 1)
        corner_dy[a] = (y0, y0, y0 + 1, y0 + 1)
        corner_w[a] = ((1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay)
    goals = np.ascontiguousarray(np.atleast_2d(np.asarray(goals_m, dtype=np.float64)))
    betas_arr = np.asarray(betas, dtype=np.float64)
    n_c = goals.shape[0] * betas_arr.size
    gather = np.zeros((n_c, side * side, grid.ny, grid.nx), dtype=np.float32)
    _stencil_kernel(
        pos, goals, dirs, step_m, feasible, betas_arr, corner_dx, corner_dy, corner_w,
        radius, gather,
    )  # fmt: skip
    # every cell's outgoing weights sum to one, so the whole table sums to C * cells
    total = float(gather.sum(dtype=np.float64))
    assert abs(total - n_c * grid.cells) < 1e-4 * n_c * grid.cells, "stencils must sum to one"
    return Stencils(gather, dy.astype(np.int64), dx.astype(np.int64), radius, s)


def start_splat(
    grid: Grid, xy_m: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Bilinear split of a point over the four nearest cell centres: (4, 2) [iy, ix] and (4,) w.

    A point within half a cell of the grid's edge puts its edge share in the edge cell itself.
    """
    fx, fy = grid.to_cell_float(float(xy_m[0]), float(xy_m[1]))
    x0, y0 = math.floor(fx), math.floor(fy)
    ax, ay = fx - x0, fy - y0
    xa, xb = min(max(x0, 0), grid.nx - 1), min(max(x0 + 1, 0), grid.nx - 1)
    ya, yb = min(max(y0, 0), grid.ny - 1), min(max(y0 + 1, 0), grid.ny - 1)
    idx = np.array([[ya, xa], [ya, xb], [yb, xa], [yb, xb]], dtype=np.int64)
    w = np.array([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay])
    return idx, w


def start_gaussian(
    grid: Grid, xy_m: NDArray[np.float64], cov_m2: NDArray[np.float64], n_sigma: float = 4.0
) -> tuple[NDArray[np.int64], NDArray[np.float64], float]:
    """A Gaussian start (mean xy_m, covariance cov_m2) over the cells within n_sigma per axis.

    Returns (cells (n, 2) [iy, ix], weights (n,) summing to one, tail): ``tail`` bounds the
    Gaussian mass outside the box (2 * per-axis two-sided tail), which callers add to the slack.
    When the spread is below half a cell this is the bilinear point split, with zero tail.
    """
    cov = np.asarray(cov_m2, dtype=np.float64)
    if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
        raise ValueError("start covariance must be a finite 2 x 2 matrix")
    sx, sy = math.sqrt(max(cov[0, 0], 0.0)), math.sqrt(max(cov[1, 1], 0.0))
    if max(sx, sy) < 0.5 * grid.cell_m:
        idx, w = start_splat(grid, xy_m)
        return idx, w, 0.0
    xc, yc = grid.centers_m()
    sel = (np.abs(xc - xy_m[0]) <= n_sigma * max(sx, 1e-9) + grid.cell_m) & (
        np.abs(yc - xy_m[1]) <= n_sigma * max(sy, 1e-9) + grid.cell_m
    )
    iy, ix = np.nonzero(sel)
    if iy.size == 0:  # the mean is off the grid: clamp to the nearest cell
        idx, w = start_splat(grid, xy_m)
        return idx, w, 0.0
    d = np.stack([xc[iy, ix] - xy_m[0], yc[iy, ix] - xy_m[1]], axis=1)
    inv = np.linalg.inv(cov + np.eye(2) * (0.25 * grid.cell_m) ** 2)
    w = np.exp(-0.5 * np.einsum("ni,ij,nj->n", d, inv, d))
    w /= w.sum()
    tail = 2.0 * math.erfc(n_sigma / math.sqrt(2.0))
    return np.stack([iy, ix], axis=1).astype(np.int64), w, tail


@numba.njit(cache=True, inline="always")
def _place_start(
    cur: np.ndarray,
    off: int,
    start_idx: np.ndarray,
    start_w: np.ndarray,
    occ0: np.ndarray,
    wc: float,
) -> tuple[int, int, int, int]:
    """Put the start distribution in ``cur`` (at cell index + ``off``) and its weighted mass in
    the forecast's step 0; returns the window [y0, y1] x [x0, x1] that holds it."""
    ny, nx = occ0.shape
    y0, y1, x0, x1 = ny, -1, nx, -1
    for n in range(start_w.shape[0]):
        iy, ix = start_idx[n, 0], start_idx[n, 1]
        cur[iy + off, ix + off] += start_w[n]
        y0, y1 = min(y0, iy), max(y1, iy)
        x0, x1 = min(x0, ix), max(x1, ix)
    for iy in range(y0, y1 + 1):
        for ix in range(x0, x1 + 1):
            occ0[iy, ix] += wc * cur[iy + off, ix + off]
    return y0, y1, x0, x1


@numba.njit(cache=True, inline="always")
def _clear_window(buf: np.ndarray, off: int, y0: int, y1: int, x0: int, x1: int) -> None:
    """Zero a window, so the buffer is all zero outside the next one."""
    for iy in range(y0, y1 + 1):
        for ix in range(x0, x1 + 1):
            buf[iy + off, ix + off] = 0.0


@numba.njit(cache=True, inline="always")
def _trim_window(
    buf: np.ndarray, off: int, ny0: int, ny1: int, nx0: int, nx1: int, trim: float
) -> tuple[int, int, int, int, float]:
    """Prune the edge rows and columns of the window [ny0, ny1] x [nx0, nx1] (at buffer index
    + ``off``) whose mass is below ``trim``, zeroing them; returns the shrunk window and the mass
    removed, which callers carry as slack.  The window never shrinks below one cell."""
    lost = 0.0
    changed = True
    while changed:
        changed = False
        s = 0.0
        for ix in range(nx0, nx1 + 1):
            s += buf[ny0 + off, ix + off]
        if s < trim and ny0 < ny1:
            for ix in range(nx0, nx1 + 1):
                buf[ny0 + off, ix + off] = 0.0
            lost += s
            ny0 += 1
            changed = True
        s = 0.0
        for ix in range(nx0, nx1 + 1):
            s += buf[ny1 + off, ix + off]
        if s < trim and ny1 > ny0:
            for ix in range(nx0, nx1 + 1):
                buf[ny1 + off, ix + off] = 0.0
            lost += s
            ny1 -= 1
            changed = True
        s = 0.0
        for iy in range(ny0, ny1 + 1):
            s += buf[iy + off, nx0 + off]
        if s < trim and nx0 < nx1:
            for iy in range(ny0, ny1 + 1):
                buf[iy + off, nx0 + off] = 0.0
            lost += s
            nx0 += 1
            changed = True
        s = 0.0
        for iy in range(ny0, ny1 + 1):
            s += buf[iy + off, nx1 + off]
        if s < trim and nx1 > nx0:
            for iy in range(ny0, ny1 + 1):
                buf[iy + off, nx1 + off] = 0.0
            lost += s
            nx1 -= 1
            changed = True
    return ny0, ny1, nx0, nx1, lost


@numba.njit(cache=True, fastmath=True)
def _propagate_kernel(
    gather: np.ndarray,  # (C, S, ny, nx) float32: incoming weights, see gather_weights()
    dy: np.ndarray,
    dx: np.ndarray,
    radius: int,
    comp_idx: np.ndarray,  # (M,) hypotheses to run
    comp_w: np.ndarray,  # (M,) their belief weights
    start_idx: np.ndarray,  # (n, 2) [iy, ix] of the start distribution's cells
    start_w: np.ndarray,  # (n,) their masses (summing to one)
    n_steps: int,
    trim_line_mass: float,
    occ: np.ndarray,  # (n_steps+1, ny, nx) float64, zero on entry
    pruned: np.ndarray,  # (n_steps+1,) float64, zero on entry: weighted mass pruned AT step k
) -> None:
    # trim_line_mass is in forecast (belief-weighted) mass: a hypothesis of weight wc may prune
    # edge lines up to trim_line_mass / wc of its own mass, so light hypotheses run in small
    # windows while every hypothesis adds the same bounded amount to the slack.
    _, n_slots, ny, nx = gather.shape
    cur = np.zeros((ny, nx), dtype=np.float32)
    nxt = np.zeros((ny, nx), dtype=np.float32)
    for m in range(comp_idx.shape[0]):
        c = comp_idx[m]
        wc = comp_w[m]
        trim = trim_line_mass / wc if wc > 0.0 else 1.0
        y0, y1, x0, x1 = ny, -1, nx, -1
        for n in range(start_w.shape[0]):
            iy, ix = start_idx[n, 0], start_idx[n, 1]
            cur[iy, ix] += start_w[n]
            y0, y1 = min(y0, iy), max(y1, iy)
            x0, x1 = min(x0, ix), max(x1, ix)
        for iy in range(y0, y1 + 1):
            for ix in range(x0, x1 + 1):
                occ[0, iy, ix] += wc * cur[iy, ix]
        for k in range(1, n_steps + 1):
            ny0, ny1 = max(0, y0 - radius), min(ny - 1, y1 + radius)
            nx0, nx1 = max(0, x0 - radius), min(nx - 1, x1 + radius)
            for iy in range(ny0, ny1 + 1):
                for ix in range(nx0, nx1 + 1):
                    nxt[iy, ix] = 0.0
            # gather: nxt[t] = sum_o cur[t - d_o] * gather[c, o, t]  (contiguous inner loop)
            for o in range(n_slots):
                dyo, dxo = dy[o], dx[o]
                ya, yb = max(ny0, y0 + dyo), min(ny1, y1 + dyo)
                xa, xb = max(nx0, x0 + dxo), min(nx1, x1 + dxo)
                for iy in range(ya, yb + 1):
                    sy = iy - dyo
                    for ix in range(xa, xb + 1):
                        nxt[iy, ix] += cur[sy, ix - dxo] * gather[c, o, iy, ix]
            # clear the old window so the buffer is all zero outside the next one
            for iy in range(y0, y1 + 1):
                for ix in range(x0, x1 + 1):
                    cur[iy, ix] = 0.0
            # prune edge lines of negligible mass (carried as slack)
            ny0, ny1, nx0, nx1, lost = _trim_window(nxt, 0, ny0, ny1, nx0, nx1, trim)
            pruned[k] += wc * lost
            for iy in range(ny0, ny1 + 1):
                for ix in range(nx0, nx1 + 1):
                    occ[k, iy, ix] += wc * nxt[iy, ix]
            cur, nxt = nxt, cur
            y0, y1, x0, x1 = ny0, ny1, nx0, nx1
        for iy in range(y0, y1 + 1):
            for ix in range(x0, x1 + 1):
                cur[iy, ix] = 0.0


@numba.njit(cache=True, fastmath=True)
def _propagate_kernel_r1(
    gather: np.ndarray,  # (C, 9, ny, nx) float32, slots ordered (dy, dx) row-major in -1..1
    comp_idx: np.ndarray,
    comp_w: np.ndarray,
    start_idx: np.ndarray,
    start_w: np.ndarray,
    n_steps: int,
    trim_line_mass: float,
    occ: np.ndarray,  # (n_steps+1, ny, nx) float64, zero on entry
    pruned: np.ndarray,  # (n_steps+1,) float64: weighted mass missing from step k on
) -> None:
    """The radius-1 case of _propagate_kernel (a step of at most one cell), written as a pure
    gather: every target cell is one fused sum of nine products, stored once, and added to the
    forecast in the same pass.  Buffers carry a one-cell zero border so no bounds are tested.

    Mass pruned after step k is shown at step k and missing from k + 1 on, so it is added to
    ``pruned[k + 1]``; after the last step nothing is pruned (nothing follows)."""
    _, _, ny, nx = gather.shape
    cur = np.zeros((ny + 2, nx + 2), dtype=np.float32)
    nxt = np.zeros((ny + 2, nx + 2), dtype=np.float32)
    for m in range(comp_idx.shape[0]):
        c = comp_idx[m]
        wc = comp_w[m]
        trim = trim_line_mass / wc if wc > 0.0 else 1.0
        y0, y1, x0, x1 = _place_start(cur, 1, start_idx, start_w, occ[0], wc)
        g = gather[c]
        for k in range(1, n_steps + 1):
            ny0, ny1 = max(0, y0 - 1), min(ny - 1, y1 + 1)
            nx0, nx1 = max(0, x0 - 1), min(nx - 1, x1 + 1)
            occ_k = occ[k]
            for iy in range(ny0, ny1 + 1):
                # padded rows of the sources at dy = +1, 0, -1 (source row = iy - dy)
                rm = cur[iy]  # iy - 1 + 1
                r0 = cur[iy + 1]
                rp = cur[iy + 2]
                out = nxt[iy + 1]
                for ix in range(nx0, nx1 + 1):
                    j = ix + 1
                    acc = (
                        rp[j + 1] * g[0, iy, ix]
                        + rp[j] * g[1, iy, ix]
                        + rp[j - 1] * g[2, iy, ix]
                        + r0[j + 1] * g[3, iy, ix]
                        + r0[j] * g[4, iy, ix]
                        + r0[j - 1] * g[5, iy, ix]
                        + rm[j + 1] * g[6, iy, ix]
                        + rm[j] * g[7, iy, ix]
                        + rm[j - 1] * g[8, iy, ix]
                    )
                    out[j] = acc
                    occ_k[iy, ix] += wc * acc
            _clear_window(cur, 1, y0, y1, x0, x1)
            cur, nxt = nxt, cur
            y0, y1, x0, x1 = ny0, ny1, nx0, nx1
            if k == n_steps:
                break
            # prune edge lines of negligible mass: counted in this step's forecast, missing
            # from the later ones (carried as slack from step k + 1 on)
            ny0, ny1, nx0, nx1, lost = _trim_window(cur, 1, ny0, ny1, nx0, nx1, trim)
            pruned[k + 1] += wc * lost
            y0, y1, x0, x1 = ny0, ny1, nx0, nx1
        _clear_window(cur, 1, y0, y1, x0, x1)


@numba.njit(cache=True, fastmath=True, inline="always")
def _axpy_row(
    out: np.ndarray, src: np.ndarray, w: np.ndarray, x0: int, x1: int, dx: int, first: bool
) -> None:
    """out[x + 1] (+)= src[x + 1 + dx] * w[x] for x in [x0, x1] (padded rows, 0-based loop)."""
    n = x1 - x0 + 1
    o = out[x0 + 1 : x1 + 2]
    sr = src[x0 + 1 + dx : x1 + 2 + dx]
    ww = w[x0 : x1 + 1]
    if first:
        for i in range(n):
            o[i] = sr[i] * ww[i]
    else:
        for i in range(n):
            o[i] += sr[i] * ww[i]


@numba.njit(cache=True, fastmath=True)
def _propagate_kernel_r1_wide(
    gather: np.ndarray,  # (C, 9, ny, nx) float32, slots ordered (dy, dx) row-major in -1..1
    comp_idx: np.ndarray,
    comp_w: np.ndarray,
    start_idx: np.ndarray,
    start_w: np.ndarray,
    n_steps: int,
    trim_line_mass: float,
    occ: np.ndarray,  # (n_steps+1, ny, nx) float64, zero on entry
    pruned: np.ndarray,  # (n_steps+1,) float64: weighted mass missing from step k on
) -> None:
    """``_propagate_kernel_r1`` for wide grids: the same arithmetic, in nine passes per row of
    three arrays each (``_axpy_row``), which the compiler vectorises; the fused nine-term loop of
    ``_propagate_kernel_r1`` is not (too many arrays for its run-time alias checks).  On the
    fine problem (5 cm, 74 x 74) it is about 15 % faster; on short rows the extra passes cost
    more than they save, so ``forecast_occupancy`` uses it from ``WIDE_GRID_CELLS`` columns on.
    Results are identical to ``_propagate_kernel_r1`` (tested)."""
    _, _, ny, nx = gather.shape
    cur = np.zeros((ny + 2, nx + 2), dtype=np.float32)
    nxt = np.zeros((ny + 2, nx + 2), dtype=np.float32)
    for m in range(comp_idx.shape[0]):
        c = comp_idx[m]
        wc = comp_w[m]
        trim = trim_line_mass / wc if wc > 0.0 else 1.0
        y0, y1, x0, x1 = _place_start(cur, 1, start_idx, start_w, occ[0], wc)
        g = gather[c]
        for k in range(1, n_steps + 1):
            ny0, ny1 = max(0, y0 - 1), min(ny - 1, y1 + 1)
            nx0, nx1 = max(0, x0 - 1), min(nx - 1, x1 + 1)
            occ_k = occ[k]
            for iy in range(ny0, ny1 + 1):
                # padded rows of the sources at dy = +1, 0, -1 (source row = iy - dy)
                rm = cur[iy]  # iy - 1 + 1
                r0 = cur[iy + 1]
                rp = cur[iy + 2]
                out = nxt[iy + 1]
                # nine passes of three pointers each: few enough that the compiler vectorises
                # (one fused loop over all nine planes exceeds its runtime alias-check budget)
                _axpy_row(out, rp, g[0, iy], nx0, nx1, 1, True)
                _axpy_row(out, rp, g[1, iy], nx0, nx1, 0, False)
                _axpy_row(out, rp, g[2, iy], nx0, nx1, -1, False)
                _axpy_row(out, r0, g[3, iy], nx0, nx1, 1, False)
                _axpy_row(out, r0, g[4, iy], nx0, nx1, 0, False)
                _axpy_row(out, r0, g[5, iy], nx0, nx1, -1, False)
                _axpy_row(out, rm, g[6, iy], nx0, nx1, 1, False)
                _axpy_row(out, rm, g[7, iy], nx0, nx1, 0, False)
                _axpy_row(out, rm, g[8, iy], nx0, nx1, -1, False)
                ok = occ_k[iy]
                for ix in range(nx0, nx1 + 1):
                    ok[ix] += wc * out[ix + 1]
            _clear_window(cur, 1, y0, y1, x0, x1)
            cur, nxt = nxt, cur
            y0, y1, x0, x1 = ny0, ny1, nx0, nx1
            if k == n_steps:
                break
            # prune edge lines of negligible mass: counted in this step's forecast, missing
            # from the later ones (carried as slack from step k + 1 on)
            ny0, ny1, nx0, nx1, lost = _trim_window(cur, 1, ny0, ny1, nx0, nx1, trim)
            pruned[k + 1] += wc * lost
            y0, y1, x0, x1 = ny0, ny1, nx0, nx1
        _clear_window(cur, 1, y0, y1, x0, x1)


@numba.njit(cache=True)
def _summed_area_kernel(
    occ: np.ndarray,  # (n, ny, nx)
    sat: np.ndarray,  # (n, ny + 1, nx + 1), zero on entry
    pruned: np.ndarray,  # (n,) mass missing from step k on, per step
    dropped: float,  # mass missing at every step
    slack: np.ndarray,  # (n,) out: dropped + cumulative pruned mass
) -> None:
    n, ny, nx = occ.shape
    lost = dropped
    for k in range(n):
        lost += pruned[k]
        slack[k] = lost
        for iy in range(ny):
            row = 0.0
            for ix in range(nx):
                row += occ[k, iy, ix]
                sat[k, iy + 1, ix + 1] = sat[k, iy, ix + 1] + row


def propagate_reference(
    st: Stencils,
    comp_idx: NDArray[np.int64],
    comp_w: NDArray[np.float64],
    start_idx: NDArray[np.int64],
    start_w: NDArray[np.float64],
    n_steps: int,
) -> NDArray[np.float64]:
    """Dense pure-numpy propagation (no windows, no pruning): occ of shape (n_steps+1, ny, nx)."""
    _, _, ny, nx = st.gather.shape
    occ = np.zeros((n_steps + 1, ny, nx))
    for c, wc in zip(comp_idx, comp_w, strict=True):
        cur = np.zeros((ny, nx))
        for (iy, ix), w in zip(start_idx, start_w, strict=True):
            cur[iy, ix] += w
        occ[0] += wc * cur
        wts = st.gather[c].astype(np.float64)
        for k in range(1, n_steps + 1):
            nxt = np.zeros((ny, nx))
            for o in range(st.dy.size):
                dyo, dxo = int(st.dy[o]), int(st.dx[o])
                ty = slice(max(0, dyo), min(ny, ny + dyo))  # targets whose source is on the grid
                tx = slice(max(0, dxo), min(nx, nx + dxo))
                sy = slice(ty.start - dyo, ty.stop - dyo)
                sx = slice(tx.start - dxo, tx.stop - dxo)
                nxt[ty, tx] += cur[sy, sx] * wts[o, ty, tx]
            cur = nxt
            occ[k] = occ[k] + wc * cur
    return occ


def choose_components(
    probs: NDArray[np.float64], drop_weight: float
) -> tuple[NDArray[np.int64], NDArray[np.float64], float]:
    """Hypotheses to propagate: all but the lightest whose total weight stays <= drop_weight.

    Returns (indices, weights, dropped weight).  The dropped weight is an upper bound on the
    forecast mass they would have added anywhere at any step.
    """
    flat = probs.ravel()
    if flat.min() > drop_weight:  # nothing light enough to drop (the usual case): all of them
        return np.arange(flat.size, dtype=np.int64), flat.astype(np.float64), 0.0
    order = np.argsort(flat, kind="stable")
    cum = np.cumsum(flat[order])
    n_drop = int(np.searchsorted(cum, drop_weight, side="right"))
    keep = np.sort(order[n_drop:])
    dropped = float(cum[n_drop - 1]) if n_drop > 0 else 0.0
    return keep.astype(np.int64), flat[keep].astype(np.float64), dropped


def forecast_occupancy(
    grid: Grid,
    st: Stencils | Sequence[Stencils],
    probs: NDArray[np.float64],
    xy_now_m: NDArray[np.float64],
    t0_s: float,
    dt_s: float,
    n_steps: int,
    drop_weight: float,
    trim_line_mass: float,
    use_kernel: bool = True,
    cov_now_m2: NDArray[np.float64] | None = None,
) -> Occupancy:
    """Forecast from the person at ``xy_now_m`` (t0_s) under belief ``probs`` (goal-major).

    ``st`` may be several stencil groups (e.g. the known goals' and the heading goal's): their
    hypotheses follow each other in ``probs.ravel()`` in the order given.  With ``cov_now_m2``
    the start is that Gaussian round xy_now_m (a filter's uncertainty, which grows during a
    tracking dropout), otherwise a point.
    """
    x_m, y_m = float(xy_now_m[0]), float(xy_now_m[1])
    if not (math.isfinite(x_m) and math.isfinite(y_m)):
        raise ValueError("forecast start must be finite")
    groups = [st] if isinstance(st, Stencils) else list(st)
    sizes = [g.gather.shape[0] for g in groups]
    if sum(sizes) != probs.size:
        raise ValueError(f"belief has {probs.size} hypotheses, stencils {sum(sizes)}")
    comp_idx, comp_w, dropped = choose_components(probs, drop_weight)
    if cov_now_m2 is None:
        start_idx, start_w = start_splat(grid, xy_now_m)
    else:
        start_idx, start_w, tail = start_gaussian(grid, xy_now_m, cov_now_m2)
        dropped += tail
    occ = np.zeros((n_steps + 1, grid.ny, grid.nx))
    pruned = np.zeros(n_steps + 1)  # mass missing from step k on, per step
    offset = 0
    for g, size in zip(groups, sizes, strict=True):
        if len(groups) == 1:
            idx, w = comp_idx, comp_w
        else:
            sel = (comp_idx >= offset) & (comp_idx < offset + size)
            idx, w = comp_idx[sel] - offset, comp_w[sel]
        offset += size
        if idx.size == 0:
            continue
        if not use_kernel:
            occ += propagate_reference(g, idx, w, start_idx, start_w, n_steps)
        elif g.radius == 1:
            kernel = (
                _propagate_kernel_r1_wide if grid.nx >= WIDE_GRID_CELLS else _propagate_kernel_r1
            )
            kernel(g.gather, idx, w, start_idx, start_w, n_steps, trim_line_mass, occ, pruned)
        else:
            _propagate_kernel(
                g.gather, g.dy, g.dx, g.radius, idx, w,
                start_idx, start_w, n_steps, trim_line_mass, occ, pruned,
            )  # fmt: skip
    sat = np.zeros((n_steps + 1, grid.ny + 1, grid.nx + 1))
    slack = np.empty(n_steps + 1)
    _summed_area_kernel(occ, sat, pruned, dropped, slack)
    return Occupancy(grid, float(t0_s), float(dt_s), sat, slack)
