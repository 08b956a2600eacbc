"""Grid HJI solver for one axis' 2D relative system (vectorised numpy): the general path.

The game (FaSTrack, Herbert et al. CDC 2017): the tracker minimises, planner and disturbance
maximise, the running maximum of the cost l(r, v) = |r|.  Its value over horizon T,

    V(x, T) = min_a max_{w,d} max_{s in [0, T]} l(x(s)),

solves the variational inequality  max( l - V,  V_T - H(x, grad V) ) = 0  (V(x, 0) = l), with

    H(x, p) = min_a max_{w,d} p . f
            = p_r v + W |p_r| + D |p_v| - A_neg max(p_v, 0) + A_pos min(p_v, 0).

Discretisation: fifth-order WENO derivatives (Jiang & Peng 2000) for the left and right one-sided
gradients, the exact Godunov numerical Hamiltonian (H is separable and piecewise linear in each
p component, so the Godunov flux is exact per dimension and has the least dissipation of the
monotone fluxes), third-order TVD Runge-Kutta (Shu & Osher) in pseudo-time with the obstacle
``V = max(V, l)`` after each stage, CFL 0.8.

Stopping rule: every ``check_tau`` half-periods (tau = 2 W / alpha_min) of pseudo-time the solver
measures the residual max |V(T + dT) - V(T)| / dT over the cells with V <= ``roi`` * min V (the
set whose level defines the bound and its neighbourhood; far cells whose trajectories leave the
domain keep creeping upward through the boundary and do not bear on the bound), and stops when it
is below ``tol_rel`` * E / tau after at least ``min_time_tau`` half-periods, or at
``max_time_tau``.  The bound is min V over the grid.  V(x, T) is non-decreasing
in T, so stopping early errs *low* (unsafe) and numerical dissipation errs high: the report gives
both the residual and the history of min V so the reader can judge; the certified bound comes from
the exact construction (``barrier.py``) and this is its cross-check.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from calibration.barrier import exact_bound
from calibration.vehicle import AxisSystem

Array = NDArray[np.float64]


@dataclass(frozen=True)
class GridSettings:
    """Domain and stopping settings (domain in units of the system's own scales)."""

    resolution: int = 201
    r_extent: float = 1.6  # domain r in +-r_extent * E
    v_extent: float = 1.5  # domain v in +-v_extent * W
    cfl: float = 0.8
    check_tau: float = 0.05  # residual check interval, in half-periods tau = 2 W / alpha_min
    tol_rel: float = 0.02  # stop when the residual < tol_rel * E / tau  (E: domain scale)
    roi: float = 1.5
    min_time_tau: float = 4.0  # never stop before this (V_T rises towards V with T: early errs low)
    max_time_tau: float = 12.0


@dataclass
class GridSolution:
    system: AxisSystem
    r_m: Array
    v_mps: Array
    value_m: Array
    bound_m: float
    residual: float
    time_s: float
    steps: int
    converged: bool
    history: list[tuple[float, float, float]] = field(default_factory=list)  # (T, min V, residual)
    cpu_s: float = 0.0  # process CPU time the solve took (less load-sensitive than wall time)

    def gradients(self) -> tuple[Array, Array]:
        g_r, g_v = np.gradient(self.value_m, self.r_m, self.v_mps, edge_order=2)
        return np.asarray(g_r, dtype=float), np.asarray(g_v, dtype=float)

    def tables(self, prefix: str) -> dict[str, NDArray[np.float32]]:
        g_r, g_v = self.gradients()
        return {
            f"{prefix}_r_m": self.r_m.astype(np.float32),
            f"{prefix}_v_mps": self.v_mps.astype(np.float32),
            f"{prefix}_value_m": self.value_m.astype(np.float32),
            f"{prefix}_dvdr": g_r.astype(np.float32),
            f"{prefix}_dvdv": g_v.astype(np.float32),
        }

    def summary(self) -> dict[str, object]:
        return {
            "resolution": int(self.r_m.size),
            "r_range_m": [float(self.r_m[0]), float(self.r_m[-1])],
            "v_range_mps": [float(self.v_mps[0]), float(self.v_mps[-1])],
            "pseudo_time_s": self.time_s,
            "steps": self.steps,
            "converged": self.converged,
            "bound_m": self.bound_m,
            "residual_mps": self.residual,
            "cpu_s": self.cpu_s,
        }


def _weno_pair(d: Array, n: int) -> tuple[Array, Array]:
    """WENO5 left/right derivatives from the n + 5 one-sided differences d (axis 0).

    Left-biased at i uses d[i..i+4] (v1..v5), right-biased uses d[i+5..i+1] reversed; the
    smoothness indicators of both are built from shared per-triple terms (Jiang & Peng 2000).
    """
    d0, d1, d2 = d[:-2], d[1:-1], d[2:]
    a13 = 13.0 / 12.0 * (d0 - 2.0 * d1 + d2) ** 2
    sb = a13 + 0.25 * (d0 - 4.0 * d1 + 3.0 * d2) ** 2  # s1 of a left stencil / s3 of a right one
    sc = a13 + 0.25 * (d0 - d2) ** 2  # s2 (central)
    sf = a13 + 0.25 * (3.0 * d0 - 4.0 * d1 + d2) ** 2  # s3 of a left stencil / s1 of a right one
    scale = 1e-6 * (1.0 + d[2 : 2 + n + 1] ** 2)

    def combine(s1: Array, s2: Array, s3: Array, p1: Array, p2: Array, p3: Array, eps: Array):
        a1 = 0.1 / (eps + s1) ** 2
        a2 = 0.6 / (eps + s2) ** 2
        a3 = 0.3 / (eps + s3) ** 2
        return (a1 * p1 + a2 * p2 + a3 * p3) / (a1 + a2 + a3)

    v = [d[k : k + n] for k in range(6)]  # v[k][i] = d[i + k]
    # left: v1..v5 = d[i..i+4]
    left = combine(
        sb[0:n],
        sc[1 : 1 + n],
        sf[2 : 2 + n],
        v[0] / 3 - 7 * v[1] / 6 + 11 * v[2] / 6,
        -v[1] / 6 + 5 * v[2] / 6 + v[3] / 3,
        v[2] / 3 + 5 * v[3] / 6 - v[4] / 6,
        scale[:n],
    )
    # right: v1..v5 = d[i+5], d[i+4], d[i+3], d[i+2], d[i+1]
    right = combine(
        sf[3 : 3 + n],
        sc[2 : 2 + n],
        sb[1 : 1 + n],
        v[5] / 3 - 7 * v[4] / 6 + 11 * v[3] / 6,
        -v[4] / 6 + 5 * v[3] / 6 + v[2] / 3,
        v[3] / 3 + 5 * v[2] / 6 - v[1] / 6,
        scale[1 : 1 + n],
    )
    return left, right


def _one_sided(phi: Array, h: float, axis: int) -> tuple[Array, Array]:
    """WENO5 left (p-) and right (p+) derivatives along ``axis``, linear extrapolation at edges."""
    phi = np.moveaxis(phi, axis, 0)
    n = phi.shape[0]
    lo = phi[0] - (phi[1] - phi[0]) * np.arange(3, 0, -1)[:, None]
    hi = phi[-1] + (phi[-1] - phi[-2]) * np.arange(1, 4)[:, None]
    ext = np.concatenate([lo, phi, hi], axis=0)  # ext[j] = phi[j - 3]
    d = np.diff(ext, axis=0) / h  # d[k] = D- phi at original k - 2  (= D+ phi at k - 3)
    p_minus, p_plus = _weno_pair(d, n)
    return np.moveaxis(p_minus, 0, axis), np.moveaxis(p_plus, 0, axis)


def _godunov_pl(a: Array, b: Array, slope_pos: Array | float, slope_neg: Array | float) -> Array:
    """Godunov flux of H(p) = slope_pos * p (p >= 0), slope_neg * p (p < 0) on [a, b] / [b, a]."""

    def h(p: Array) -> Array:
        return np.where(p >= 0.0, slope_pos * p, slope_neg * p)

    ha, hb = h(a), h(b)
    zero_inside = (np.minimum(a, b) < 0.0) & (np.maximum(a, b) > 0.0)
    lo = np.minimum(ha, hb)
    hi = np.maximum(ha, hb)
    mn = np.where(zero_inside, np.minimum(lo, 0.0), lo)
    mx = np.where(zero_inside, np.maximum(hi, 0.0), hi)
    return np.where(a <= b, mn, mx)


def solve_axis(
    sys: AxisSystem,
    resolution: int = 201,
    settings: GridSettings | None = None,
    progress: Callable[[float], None] | None = None,
) -> GridSolution:
    """Solve the HJI variational inequality on an N x N grid until the residual settles."""
    s = settings or GridSettings(resolution=resolution)
    if settings is not None and resolution != s.resolution:
        s = GridSettings(**{**s.__dict__, "resolution": resolution})
    n = s.resolution
    cpu0 = time.process_time()
    scale_r = exact_bound(sys).bound_m  # domain scale only; the grid's answer is its own
    w = sys.w_max_mps
    r = np.linspace(-s.r_extent * scale_r, s.r_extent * scale_r, n)
    v = np.linspace(-s.v_extent * w, s.v_extent * w, n)
    dr, dv = r[1] - r[0], v[1] - v[0]
    rr, vv = np.meshgrid(r, v, indexing="ij")
    cost = np.abs(rr)
    # H~ = -H: r part slopes -(v + W) (p>0), (W - v) (p<0); v part alpha_neg (p>0), -alpha_pos (p<0)
    sr_pos, sr_neg = -(vv + w), (w - vv)
    sv_pos, sv_neg = sys.alpha_neg_mps2, -sys.alpha_pos_mps2
    speed = (np.abs(v).max() + w) / dr + max(sys.accel_pos_max_mps2, sys.accel_neg_max_mps2) / dv
    speed += sys.da_max_mps2 / dv
    tau = 2.0 * w / min(sys.alpha_pos_mps2, sys.alpha_neg_mps2)
    check_s = s.check_tau * tau
    tol_mps = s.tol_rel * scale_r / tau
    dt = s.cfl / speed
    steps_per_check = max(1, int(np.ceil(check_s / dt)))
    dt = check_s / steps_per_check

    def rhs(phi: Array) -> Array:
        pr_m, pr_p = _one_sided(phi, dr, 0)
        pv_m, pv_p = _one_sided(phi, dv, 1)
        return -(_godunov_pl(pr_m, pr_p, sr_pos, sr_neg) + _godunov_pl(pv_m, pv_p, sv_pos, sv_neg))

    phi = cost.copy()
    t = 0.0
    steps = 0
    history: list[tuple[float, float, float]] = []
    residual = np.inf
    converged = False
    max_checks = int(np.ceil(s.max_time_tau / s.check_tau))
    first_residual = None
    for check in range(max_checks):
        before = phi.copy()
        for _ in range(steps_per_check):
            k1 = np.maximum(phi + dt * rhs(phi), cost)
            k2 = np.maximum(0.75 * phi + 0.25 * (k1 + dt * rhs(k1)), cost)
            phi = np.maximum(phi / 3.0 + 2.0 / 3.0 * (k2 + dt * rhs(k2)), cost)
            steps += 1
        t += check_s
        vmin = float(phi.min())
        roi = before <= s.roi * vmin
        residual = float(np.abs(phi - before)[roi].max()) / check_s
        history.append((t, vmin, residual))
        if first_residual is None:
            first_residual = max(residual, 2.0 * tol_mps)
        if progress is not None:
            by_res = np.log(first_residual / max(residual, tol_mps)) / np.log(
                first_residual / tol_mps
            )
            progress(float(min(1.0, max(by_res, (check + 1) / max_checks))))
        if residual < tol_mps and t >= s.min_time_tau * tau * (1.0 - 1e-9):
            converged = True
            break
    if progress is not None:
        progress(1.0)
    return GridSolution(
        system=sys,
        r_m=r,
        v_mps=v,
        value_m=phi,
        bound_m=float(phi.min()),
        residual=residual,
        time_s=t,
        steps=steps,
        converged=converged,
        history=history,
        cpu_s=time.process_time() - cpu0,
    )
