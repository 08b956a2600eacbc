"""Numba kernels of the safe planner (see ``companion/planner.py`` for the contract and the maths).

Everything here works on plain arrays prepared by ``planner._Problem``: the planning lattice is
anchored at the start (lattice node (ix, iy, iz) sits at (x_of[ix], y_of[iy], z_of[iz]) metres) and
planner step k maps to the two bracketing forecast steps ka[k], kb[k].  For lattice column ix the
keep-out rectangle's cells are [xc0[ix], xc1[ix]) of the forecast grid (rounded outwards exactly as
``Occupancy.cell_range`` does) and ``xout[ix]`` says whether it reaches past the grid's edge.

The marginal of a state (eq. prob_approx's term, via Proposition 1 and eq. H_E) is

    m(ix, iy, k) = max over f in {ka[k], kb[k]} of  SAT-sum(f, rect) + slack[f] (+ off_grid[f])

and a state is rejected when m > p_th or its tracking-error box leaves the room.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Search outcome codes (kernel -> Python).
FOUND_GOAL = 0
FOUND_LEAF = 1
EXHAUSTED = 2  # the open list ran dry: no safe path within the horizon
BUDGET = 3  # max expansions reached
CAPACITY = 4  # node store full (treated like BUDGET)

_G_MAX = (1 << 21) - 1  # g quantum count in a heap key (0.1 mm units: 209 m)
_SQRT2 = math.sqrt(2.0)
_SQRT3 = math.sqrt(3.0)


@njit(cache=True)
def rect_mass_idx(sat, slack, off, k_f, c0, c1, r0, r1, outside):  # type: ignore[no-untyped-def]
    """Upper-bound mass of forecast step k_f over cells [c0, c1) x [r0, r1) (+ slack, off-grid)."""
    inside = 0.0
    if c1 > c0 and r1 > r0:
        s = sat[k_f]
        inside = s[r1, c1] - s[r0, c1] - s[r1, c0] + s[r0, c0]
    m = inside + slack[k_f]
    if outside:
        m += off[k_f]
    return m


@njit(cache=True)
def marginal_idx(sat, slack, off, ka, kb, k, c0, c1, r0, r1, outside):  # type: ignore[no-untyped-def]
    """Marginal at planner step k: the larger of the two bracketing forecast steps."""
    a = rect_mass_idx(sat, slack, off, ka[k], c0, c1, r0, r1, outside)
    if kb[k] != ka[k]:
        b = rect_mass_idx(sat, slack, off, kb[k], c0, c1, r0, r1, outside)
        if b > a:
            a = b
    return a


@njit(cache=True)
def held_through_window(sat, slack, xc0, xc1, yc0, yc1, f0, f1, p_th):  # type: ignore[no-untyped-def]
    """(ny, nx) lattice mask: her forecast holds more than p_th of the state's rectangle at every
    forecast step f0..f1 (she stays there through the window: a stand, not a walk past).

    In one pass: each forecast cell's smallest mass over those steps summed over the rectangle,
    plus the window's smallest slack, which is at most the smallest of the steps' rectangle
    masses (the mask may miss a held cell, never marks a cell she leaves)."""
    gy = sat.shape[1] - 1
    gx = sat.shape[2] - 1
    low = np.zeros((gy + 1, gx + 1))  # summed-area table of the per-cell window minimum
    for r in range(gy):
        for c in range(gx):
            least = np.inf
            for f in range(f0, f1 + 1):
                s = sat[f]
                d = s[r + 1, c + 1] - s[r, c + 1] - s[r + 1, c] + s[r, c]
                if d < least:
                    least = d
            low[r + 1, c + 1] = least + low[r, c + 1] + low[r + 1, c] - low[r, c]
    slack_min = np.inf
    for f in range(f0, f1 + 1):
        if slack[f] < slack_min:
            slack_min = slack[f]
    nx = xc0.shape[0]
    ny = yc0.shape[0]
    out = np.zeros((ny, nx), dtype=np.bool_)
    for iy in range(ny):
        r0 = yc0[iy]
        r1 = yc1[iy]
        for ix in range(nx):
            c0 = xc0[ix]
            c1 = xc1[ix]
            m = low[r1, c1] - low[r0, c1] - low[r1, c0] + low[r0, c0] + slack_min
            out[iy, ix] = m > p_th
    return out


@njit(cache=True)
def marginals_at_points(  # type: ignore[no-untyped-def]
    sat, slack, off, ka, kb, ks, xs_m, ys_m, half_x_m, half_y_m, gx0_m, gy0_m, gcell_m, gnx, gny
):
    """Marginals of arbitrary points (xs_m[i], ys_m[i]) at planner steps ks[i]."""
    n = ks.shape[0]
    out = np.empty(n)
    for i in range(n):
        xa = xs_m[i] - half_x_m
        xb = xs_m[i] + half_x_m
        ya = ys_m[i] - half_y_m
        yb = ys_m[i] + half_y_m
        c0 = math.floor((xa - gx0_m) / gcell_m)
        c1 = math.ceil((xb - gx0_m) / gcell_m)
        r0 = math.floor((ya - gy0_m) / gcell_m)
        r1 = math.ceil((yb - gy0_m) / gcell_m)
        outside = c0 < 0 or r0 < 0 or c1 > gnx or r1 > gny
        c0 = max(0, c0)
        r0 = max(0, r0)
        c1 = min(gnx, c1)
        r1 = min(gny, r1)
        out[i] = marginal_idx(sat, slack, off, ka, kb, ks[i], c0, c1, r0, r1, outside)
    return out


@njit(cache=True)
def _octile(ax, ay, az):  # type: ignore[no-untyped-def]
    """Shortest length with 26-neighbourhood unit moves covering |d| = (ax, ay, az) (a norm)."""
    # sort descending
    if ax < ay:
        ax, ay = ay, ax
    if ay < az:
        ay, az = az, ay
    if ax < ay:
        ax, ay = ay, ax
    return az * _SQRT3 + (ay - az) * _SQRT2 + (ax - ay)


@njit(cache=True)
def _heuristic(x, y, z, gx, gy, gz, cell, c0dt, delta_oct, k, k_goal, round_cost):  # type: ignore[no-untyped-def]
    """Admissible, consistent cost-to-go: length lower bound + c0*dt * steps lower bound.

    length >= max(|d|_2, octile(d) - delta_oct) (the last move to the off-lattice goal is
    free-form);
    steps >= max(ceil(|d|_inf / cell), k_goal - k) (per-axis speed; the goal is not safe to hold
    before planner step k_goal).
    ``round_cost`` > 0 (leaf-only searches, ``companion.roundabout``): the cost-to-go is at
    least the way round where she will be (not a lower bound any more: it orders the progress
    leaves).
    """
    ax = abs(gx - x)
    ay = abs(gy - y)
    az = abs(gz - z)
    eu = math.sqrt(ax * ax + ay * ay + az * az)
    oc = _octile(ax, ay, az) - delta_oct
    length = eu if eu > oc else oc
    m = ax
    if ay > m:
        m = ay
    if az > m:
        m = az
    steps = math.ceil(m / cell - 1e-9)
    if k_goal - k > steps:
        steps = k_goal - k
    h = length + c0dt * steps
    return round_cost if round_cost > h else h


@njit(cache=True, inline="always")
def _key(f, g):  # type: ignore[no-untyped-def]
    """Heap key: f in micrometres (so float noise does not break ties), then larger g first
    (0.1 mm units, deeper nodes first among equal f)."""
    gq = math.floor(g * 1e4 + 0.5)
    if gq > _G_MAX:
        gq = _G_MAX
    return np.int64(math.floor(f * 1e6 + 0.5)) * (_G_MAX + 1) + (_G_MAX - gq)


@njit(cache=True, inline="always")
def _heap_put(hkey, hg, hnode, i, key, g, node):  # type: ignore[no-untyped-def]
    hkey[i] = key
    hg[i] = g
    hnode[i] = node


@njit(cache=True)
def _heap_push(hkey, hg, hnode, size, key, g, node):  # type: ignore[no-untyped-def]
    """Binary-heap insert (sift the hole up, then drop the entry in); returns the new size."""
    i = size
    while i > 0:
        p = (i - 1) >> 1
        if hkey[p] <= key:
            break
        _heap_put(hkey, hg, hnode, i, hkey[p], hg[p], hnode[p])
        i = p
    _heap_put(hkey, hg, hnode, i, key, g, node)
    return size + 1


@njit(cache=True)
def _heap_pop(hkey, hg, hnode, size):  # type: ignore[no-untyped-def]
    """Remove the top; returns (node, g, new_size)."""
    node = hnode[0]
    g0 = hg[0]
    size -= 1
    if size > 0:
        key = hkey[size]
        g = hg[size]
        moved = hnode[size]
        i = 0
        while True:
            c = 2 * i + 1
            if c >= size:
                break
            if c + 1 < size and hkey[c + 1] < hkey[c]:
                c += 1
            if hkey[c] >= key:
                break
            _heap_put(hkey, hg, hnode, i, hkey[c], hg[c], hnode[c])
            i = c
        _heap_put(hkey, hg, hnode, i, key, g, moved)
    return node, g0, size


@njit(cache=True, inline="always")
def _hash_find(tkeys, tstamp, stamp, mask, key, cellkey, k):  # type: ignore[no-untyped-def]
    """Slot of ``key`` (found: tkeys[slot] == key with this stamp) or of the empty slot for it.

    Open addressing with linear probing.  The home slot keeps a time step's cells in lattice order
    (neighbours share cache lines) and scatters the steps: (cellkey + k * odd constant) & mask.
    """
    slot = (cellkey + k * 0x9E3779B1) & mask
    while tstamp[slot] == stamp and tkeys[slot] != key:
        slot = (slot + 1) & mask
    return slot


@njit(cache=True, inline="always")
def _node_init(n_ix, n_iy, n_iz, n_k, n_closed, n_isgoal, i, ix, iy, iz, k, isgoal):  # type: ignore[no-untyped-def]
    n_ix[i] = ix
    n_iy[i] = iy
    n_iz[i] = iz
    n_k[i] = k
    n_closed[i] = False
    n_isgoal[i] = isgoal


@njit(cache=True)
def astar(  # type: ignore[no-untyped-def]
    sat,
    slack,
    off,
    ka,
    kb,
    xc0,
    xc1,
    xout,
    yc0,
    yc1,
    yout,
    xvalid,
    yvalid,
    zvalid,
    x_of,
    y_of,
    z_of,
    sx,
    sy,
    sz,
    goal_x,
    goal_y,
    goal_z,
    n_steps,
    k_goal,
    allow_leaf,
    free_z,
    p_th,
    cell,
    c0dt,
    delta_oct,
    max_expansions,
    round_cost,
    use_round,
    # work buffers
    n_ix,
    n_iy,
    n_iz,
    n_k,
    n_parent,
    n_g,
    n_closed,
    n_isgoal,
    hkey,
    hg,
    hnode,
    tkeys,
    tvals,
    tstamp,
    stamp,
):
    """Time-indexed A* over (ix, iy, iz, k), k = 0..n_steps, from lattice node (sx, sy, sz).

    Moves: each axis -1/0/+1 lattice cell per step (26-neighbourhood + wait); with ``free_z``
    False the z move is restricted to "stay" or "one cell towards the goal's altitude" (safety
    does not depend on z inside the room, so a monotone altitude profile loses nothing).
    Step cost: move length (m) + c0dt.  A successor is rejected when its tracking-error box
    leaves the room (not generated) or its marginal exceeds p_th (checked lazily when the state
    is first popped: it is then closed, never expanded, never a terminal).  Terminals: the
    exact goal reached from a lattice node within one cell per axis at a step >= k_goal (holding
    there is safe to the horizon, checked by the caller), or - if ``allow_leaf`` - any node at
    step n_steps, at cost g + h.  Returns (status, terminal_node, expansions, nodes).
    """
    nx = xvalid.shape[0]
    ny = yvalid.shape[0]
    nz = zvalid.shape[0]
    cap = n_ix.shape[0]
    hcap = hkey.shape[0]
    mask = tkeys.shape[0] - 1

    # the heuristic's wait term only when the goal can be held within the window (else progress
    # leaves are scored by distance alone)
    k_goal_h = k_goal if k_goal <= n_steps else 0
    n_nodes = 0
    size = 0
    # start node
    _node_init(n_ix, n_iy, n_iz, n_k, n_closed, n_isgoal, 0, sx, sy, sz, 0, False)
    n_parent[0] = -1
    n_g[0] = 0.0
    n_nodes = 1
    cells = nx * ny * nz
    key0 = (sz * ny + sy) * nx + sx
    slot = _hash_find(tkeys, tstamp, stamp, mask, key0, key0, 0)
    tkeys[slot] = key0
    tvals[slot] = 0
    tstamp[slot] = stamp
    h0 = _heuristic(
        x_of[sx], y_of[sy], z_of[sz], goal_x, goal_y, goal_z, cell, c0dt, delta_oct, 0, k_goal_h,
        round_cost[sy, sx] if use_round else 0.0,
    )  # fmt: skip
    size = _heap_push(hkey, hg, hnode, size, _key(h0, 0.0), 0.0, 0)

    expansions = 0
    while size > 0:
        node, g, size = _heap_pop(hkey, hg, hnode, size)
        if n_closed[node] or g > n_g[node] + 1e-12:
            continue  # stale heap entry
        n_closed[node] = True
        if n_isgoal[node]:
            return FOUND_GOAL, node, expansions, n_nodes
        k = n_k[node]
        ix = n_ix[node]
        iy = n_iy[node]
        iz = n_iz[node]
        # lazy collision check: a state's marginal is computed when it is first popped (most
        # generated states are never popped); a rejected state stays closed, never expanded
        if node != 0:
            m = marginal_idx(
                sat, slack, off, ka, kb, k, xc0[ix], xc1[ix], yc0[iy], yc1[iy], xout[ix] or yout[iy]
            )
            if m > p_th:
                continue
        px = x_of[ix]
        py = y_of[iy]
        pz = z_of[iz]
        dxg = goal_x - px
        dyg = goal_y - py
        dzg = goal_z - pz
        at_goal = abs(dxg) < 1e-9 and abs(dyg) < 1e-9 and abs(dzg) < 1e-9
        if at_goal and k >= k_goal:
            return FOUND_GOAL, node, expansions, n_nodes
        if k >= n_steps:
            if allow_leaf:
                return FOUND_LEAF, node, expansions, n_nodes
            continue
        if expansions >= max_expansions:
            return BUDGET, -1, expansions, n_nodes
        expansions += 1
        k1 = k + 1
        # the off-lattice goal, one free-form step away
        if (
            not at_goal
            and k1 >= k_goal
            and abs(dxg) <= cell + 1e-9
            and abs(dyg) <= cell + 1e-9
            and abs(dzg) <= cell + 1e-9
        ):
            if n_nodes >= cap or size >= hcap:
                return CAPACITY, -1, expansions, n_nodes
            gg = g + math.sqrt(dxg * dxg + dyg * dyg + dzg * dzg) + c0dt
            _node_init(n_ix, n_iy, n_iz, n_k, n_closed, n_isgoal, n_nodes, ix, iy, iz, k1, True)
            n_parent[n_nodes] = node
            n_g[n_nodes] = gg
            size = _heap_push(hkey, hg, hnode, size, _key(gg, gg), gg, n_nodes)
            n_nodes += 1
        # z options
        if free_z:
            zlo = -1
            zhi = 1
        else:
            if dzg > 1e-9:
                zlo = 0
                zhi = 1
            elif dzg < -1e-9:
                zlo = -1
                zhi = 0
            else:
                zlo = 0
                zhi = 0
        for ddz in range(zlo, zhi + 1):
            jz = iz + ddz
            if jz < 0 or jz >= nz or not zvalid[jz]:
                continue
            for ddy in range(-1, 2):
                jy = iy + ddy
                if jy < 0 or jy >= ny or not yvalid[jy]:
                    continue
                for ddx in range(-1, 2):
                    jx = ix + ddx
                    if jx < 0 or jx >= nx or not xvalid[jx]:
                        continue
                    nmov = abs(ddx) + abs(ddy) + abs(ddz)
                    if nmov == 0:
                        step_len = 0.0
                    elif nmov == 1:
                        step_len = cell
                    elif nmov == 2:
                        step_len = cell * _SQRT2
                    else:
                        step_len = cell * _SQRT3
                    g1 = g + step_len + c0dt
                    ckey = (jz * ny + jy) * nx + jx
                    skey = k1 * cells + ckey
                    slot = _hash_find(tkeys, tstamp, stamp, mask, skey, ckey, k1)
                    existing = -1
                    if tstamp[slot] == stamp:
                        existing = tvals[slot]
                        if n_closed[existing] or g1 >= n_g[existing] - 1e-12:
                            continue
                    else:
                        tkeys[slot] = skey
                        tstamp[slot] = stamp
                    if size >= hcap:
                        return CAPACITY, -1, expansions, n_nodes
                    if existing < 0:
                        if n_nodes >= cap:
                            return CAPACITY, -1, expansions, n_nodes
                        existing = n_nodes
                        n_nodes += 1
                        _node_init(
                            n_ix,
                            n_iy,
                            n_iz,
                            n_k,
                            n_closed,
                            n_isgoal,
                            existing,
                            jx,
                            jy,
                            jz,
                            k1,
                            False,
                        )
                        tvals[slot] = existing
                    n_parent[existing] = node
                    n_g[existing] = g1
                    h1 = _heuristic(
                        x_of[jx],
                        y_of[jy],
                        z_of[jz],
                        goal_x,
                        goal_y,
                        goal_z,
                        cell,
                        c0dt,
                        delta_oct,
                        k1,
                        k_goal_h,
                        round_cost[jy, jx] if use_round else 0.0,
                    )
                    size = _heap_push(
                        hkey,
                        hg,
                        hnode,
                        size,
                        _key(g1 + h1, g1),
                        g1,
                        existing,
                    )
    return EXHAUSTED, -1, expansions, n_nodes


@njit(cache=True)
def _backtrack(par, ea, eb, sx, sy, n_steps):  # type: ignore[no-untyped-def]
    """The lattice path (xs, ys) ending at offset (ea, eb) of the square, from the parent moves."""
    r = n_steps
    xs = np.empty(n_steps + 1, dtype=np.int64)
    ys = np.empty(n_steps + 1, dtype=np.int64)
    a = ea
    b = eb
    for k in range(n_steps, -1, -1):
        xs[k] = sx + b - r
        ys[k] = sy + a - r
        if k > 0:
            d = par[k, a, b]
            a -= d // 3 - 1
            b -= d % 3 - 1
    return xs, ys


@njit(cache=True)
def minimax_xy(  # type: ignore[no-untyped-def]
    sat, slack, off, ka, kb, xc0, xc1, xout, yc0, yc1, yout, xvalid, yvalid, sx, sy, n_steps
):
    """The motion over steps 1..n_steps (in the plane, at the start's altitude) that minimises the
    largest marginal, ties broken by the smaller sum of marginals, then by holding still.

    Forward dynamic programme on the reachable square around (sx, sy):
    B_k(c) = max(m_k(c), min_{c' in N(c)} B_{k-1}(c')), with S the matching sum.  Returns the
    lattice path (xs, ys) of n_steps + 1 nodes (start first), its largest and summed marginal.
    """
    out = escape_xy(
        sat, slack, off, ka, kb, xc0, xc1, xout, yc0, yc1, yout, xvalid, yvalid, sx, sy, n_steps,
        np.inf,
    )  # fmt: skip
    # with p_th = inf no path ever violates: every T is K + 1 and the order is (max, sum)
    return out[0], out[1], out[3], out[4]


@njit(cache=True)
def escape_xy(  # type: ignore[no-untyped-def]
    sat, slack, off, ka, kb, xc0, xc1, xout, yc0, yc1, yout, xvalid, yvalid, sx, sy, n_steps, p_th
):
    """The escape motion over steps 1..n_steps (in the plane, at the start's altitude): the path
    that keeps every marginal <= p_th for as long as possible, ties broken by the smaller largest
    marginal, then by the smaller sum, then by holding still.

    For a path c_0..c_K with marginals m_k(c_k) its time to violation is
    T = min{k >= 1 : m_k(c_k) > p_th} (K + 1 if none); the path minimises, lexicographically,
    (-T, max_k m_k, sum_k m_k).  The order is monotone under extension (two prefixes ending in the
    same cell get the same continuation), so the forward programme over the reachable square is
    exact: V_k(c) = min_{c' in N(c)} V_{k-1}(c') (+) m_k(c), where (+) sets T = k if the prefix
    has not yet violated and m_k(c) > p_th, takes the max and adds to the sum.  Returns the lattice
    path (xs, ys) of n_steps + 1 nodes (start first), T, its largest and its summed marginal.
    """
    nx = xvalid.shape[0]
    ny = yvalid.shape[0]
    r = n_steps
    w = 2 * r + 1
    big = 1e300
    tmat = np.full((n_steps + 1, w, w), -1, dtype=np.int64)  # -1: unreachable
    bmat = np.full((n_steps + 1, w, w), big)
    smat = np.full((n_steps + 1, w, w), big)
    par = np.zeros((n_steps + 1, w, w), dtype=np.int8)
    tmat[0, r, r] = n_steps + 1
    bmat[0, r, r] = 0.0
    smat[0, r, r] = 0.0
    for k in range(1, n_steps + 1):
        for a in range(r - k, r + k + 1):  # y offset index
            jy = sy + a - r
            if jy < 0 or jy >= ny or not yvalid[jy]:
                continue
            for b in range(r - k, r + k + 1):
                jx = sx + b - r
                if jx < 0 or jx >= nx or not xvalid[jx]:
                    continue
                bestt = -1
                bestb = big
                bests = big
                bestp = -1
                for d in (4, 0, 1, 2, 3, 5, 6, 7, 8):  # "stay" (4) first: ties keep still
                    pa = a - (d // 3 - 1)
                    pb = b - (d % 3 - 1)
                    if pa < 0 or pa >= w or pb < 0 or pb >= w:
                        continue
                    ptv = tmat[k - 1, pa, pb]
                    if ptv < 0 or ptv < bestt:
                        continue
                    pbv = bmat[k - 1, pa, pb]
                    psv = smat[k - 1, pa, pb]
                    if ptv > bestt or pbv < bestb or (pbv == bestb and psv < bests):
                        bestt = ptv
                        bestb = pbv
                        bests = psv
                        bestp = d
                if bestp < 0:
                    continue
                m = marginal_idx(
                    sat, slack, off, ka, kb, k,
                    xc0[jx], xc1[jx], yc0[jy], yc1[jy], xout[jx] or yout[jy],
                )  # fmt: skip
                tmat[k, a, b] = k if (bestt > n_steps and m > p_th) else bestt
                bmat[k, a, b] = bestb if bestb > m else m
                smat[k, a, b] = bests + m
                par[k, a, b] = bestp
    # best end cell; ties prefer the start cell, then the first in scan order
    ea = r
    eb = r
    bt = tmat[n_steps, r, r]
    bb = bmat[n_steps, r, r]
    bs = smat[n_steps, r, r]
    for a in range(w):
        for b in range(w):
            t = tmat[n_steps, a, b]
            if t < 0:
                continue
            v = bmat[n_steps, a, b]
            s = smat[n_steps, a, b]
            if t > bt or (t == bt and (v < bb or (v == bb and s < bs))):
                bt = t
                bb = v
                bs = s
                ea = a
                eb = b
    xs, ys = _backtrack(par, ea, eb, sx, sy, n_steps)
    return xs, ys, bt, bb, bs
