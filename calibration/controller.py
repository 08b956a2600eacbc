"""The FaSTrack tracking controller of one axis, sampled at a fixed control period (pure floats).

Safe set.  For the axis system r' = v + w, v' = a + d (``vehicle.AxisSystem``: |w| <= W,
a in [-A_neg, A_pos], |d| <= D, alpha_pos/neg = A_pos/neg - D) and a half-width L, the
discriminating kernel of the slab |r| <= L (built by the barrier construction, ``barrier.py``) is

    S_L = { (r, v) :  phi_u(r, v) <= 0  and  phi_l(r, v) <= 0 }
    phi_u = r + max(v + W, 0)^2 / (2 alpha_neg) - L      (upper barrier: a = -A_neg, w = +W, d = +D)
    phi_l = -r + max(W - v, 0)^2 / (2 alpha_pos) - L     (lower barrier: a = +A_pos, w = -W, d = -D)

It is the sub-level set {V <= L} of the game's value V(r, v) = the least worst-case sup_t |r(t)|;
for L = E = W^2 / min(alpha) it is the minimal lens, for L > E a larger nested set.  phi_u grows
with r and with v, so its worst adversary is w = +W, d = +D whatever the state; phi_l likewise with
w = -W, d = -D.  On {phi_u = 0} the optimal control (argmin_a grad V . f) is a = -A_neg; on
{phi_l = 0} it is a = +A_pos: FaSTrack's bang-bang safety control.

Sampled control.  The vehicle applies each command for one control period dt (zero-order hold).
The controller is a least-restrictive safety filter made exact for the hold: it takes the smooth
performance command

    a_perf = -k_p r - k_d (v - u_ref)            (PD on the error, tracking the planner velocity)

and clips it to the accelerations [a_lo, a_hi] for which the state stays in S_L for the whole
next hold against the worst adversary.  Because phi_u is monotone in (r, v), the worst adversary
over a hold is the constant extremal one, and phi_u along the held trajectory is piecewise
quadratic in t with its maximum at an end (or where v + W changes sign), so a_hi and a_lo have
closed forms
(``_upper_threshold``).  Deep inside S_L the interval contains a_perf (pure performance control); at
the boundary it shrinks to the bang-bang control.  When L is at least the sampled-data bound
(``sampled_bound``: the smallest L for which [a_lo, a_hi] is non-empty all over S_L), S_L is
invariant under this controller with the hold: |r| <= L for ever, for any planner and disturbance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

_NEG_INF = -math.inf


def _upper_threshold(
    r0: float, v0: float, w: float, d: float, alpha: float, box: float, dt: float
) -> float:
    """Largest a keeping phi_u <= 0 on [0, dt] under w = +W, d = +D held (-inf if none).

    With q = v0 + W and net acceleration b = a + D:  r(t) = r0 + q t + b t^2/2,
    v(t) + W = q + b t, and d(phi_u)/dt = (q + b t)(a + A_neg)/alpha_neg: phi_u rises while
    v + W > 0 and falls after.  So max_t phi_u = max(phi_u(0), phi_u(t*)), t* = dt unless
    v + W turns negative inside the hold, and the threshold solves phi_u(t*) = 0.
    """
    if r0 > box:
        return _NEG_INF
    q = v0 + w
    k = box - r0 - 0.5 * q * dt
    if k >= 0.0:
        # end state with y = q + b dt >= 0:  y^2/(2 alpha) + y dt/2 = k
        y = alpha * (-0.5 * dt + math.sqrt(0.25 * dt * dt + 2.0 * k / alpha))
        return (y - q) / dt - d
    # only possible with q > 0: v + W must cross 0 inside the hold and the peak r0 + q^2/(2|b|)
    # must stay at or below L
    if r0 >= box:
        return _NEG_INF
    return -(q * q) / (2.0 * (box - r0)) - d


@dataclass(frozen=True)
class AxisController:
    """Sampled FaSTrack controller for one axis (see the module docstring for the law)."""

    w_max_mps: float  # W = planner speed + d_v
    da_max_mps2: float  # D
    accel_pos_max_mps2: float  # A_pos
    accel_neg_max_mps2: float  # A_neg
    box_m: float  # L: the half-width this controller keeps |r| within
    dt_s: float  # control period (zero-order hold) the filter is exact for
    kp_per_s2: float = 4.0
    kd_per_s: float = 4.0
    # derived constants (cached: accel() runs at the control rate)
    alpha_pos_mps2: float = field(init=False, repr=False, compare=False)
    alpha_neg_mps2: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("w_max_mps", "da_max_mps2", "box_m", "dt_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                raise ValueError(f"AxisController {name} = {getattr(self, name)}: must be >= 0")
        if not (self.box_m > 0.0 and self.dt_s > 0.0):
            raise ValueError("AxisController box_m and dt_s must be positive")
        if not min(self.accel_pos_max_mps2, self.accel_neg_max_mps2) > self.da_max_mps2:
            raise ValueError("AxisController: control authority must exceed the disturbance")
        object.__setattr__(self, "alpha_pos_mps2", self.accel_pos_max_mps2 - self.da_max_mps2)
        object.__setattr__(self, "alpha_neg_mps2", self.accel_neg_max_mps2 - self.da_max_mps2)

    def bounds(self, r_m: float, v_mps: float) -> tuple[float, float]:
        """[a_lo, a_hi]: the accelerations that keep the state in S_L over the next hold."""
        w, d, dt, box = self.w_max_mps, self.da_max_mps2, self.dt_s, self.box_m
        a_hi = _upper_threshold(r_m, v_mps, w, d, self.alpha_neg_mps2, box, dt)
        a_lo = -_upper_threshold(-r_m, -v_mps, w, d, self.alpha_pos_mps2, box, dt)
        return a_lo, a_hi

    def accel(self, r_m: float, v_mps: float, u_ref_mps: float) -> float:
        """Commanded acceleration (m/s^2) for error r, vehicle velocity v, planner velocity u_ref"""
        a_max, a_min = self.accel_pos_max_mps2, -self.accel_neg_max_mps2
        a_lo, a_hi = self.bounds(r_m, v_mps)
        a_lo = max(a_lo, a_min)
        a_hi = min(a_hi, a_max)
        if a_lo <= a_hi:
            a = -self.kp_per_s2 * r_m - self.kd_per_s * (v_mps - u_ref_mps)
            return min(max(a, a_lo), a_hi)
        # Outside the sampled-safe set (e.g. a start far from the plan): serve the barrier that
        # is violated more; this brings the state back into S_L (tested).
        a = a_hi if self.phi_u(r_m, v_mps) >= self.phi_l(r_m, v_mps) else a_lo
        return min(max(a, a_min), a_max)

    def phi_u(self, r_m: float, v_mps: float) -> float:
        q = max(v_mps + self.w_max_mps, 0.0)
        return r_m + q * q / (2.0 * self.alpha_neg_mps2) - self.box_m

    def phi_l(self, r_m: float, v_mps: float) -> float:
        q = max(self.w_max_mps - v_mps, 0.0)
        return -r_m + q * q / (2.0 * self.alpha_pos_mps2) - self.box_m

    # ---- vectorised forms (Monte-Carlo, bisection, tables); same law element-wise ----

    def bounds_batch(
        self, r_m: NDArray[np.float64], v_mps: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        w, d, dt, box = self.w_max_mps, self.da_max_mps2, self.dt_s, self.box_m
        a_hi = _upper_threshold_batch(r_m, v_mps, w, d, self.alpha_neg_mps2, box, dt)
        a_lo = -_upper_threshold_batch(-r_m, -v_mps, w, d, self.alpha_pos_mps2, box, dt)
        return a_lo, a_hi

    def accel_batch(
        self, r_m: NDArray[np.float64], v_mps: NDArray[np.float64], u_ref_mps: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        r = np.asarray(r_m, dtype=float)
        v = np.asarray(v_mps, dtype=float)
        a_lo, a_hi = self.bounds_batch(r, v)
        a_lo = np.maximum(a_lo, -self.accel_neg_max_mps2)
        a_hi = np.minimum(a_hi, self.accel_pos_max_mps2)
        perf = -self.kp_per_s2 * r - self.kd_per_s * (v - u_ref_mps)
        inside = np.clip(perf, a_lo, np.maximum(a_hi, a_lo))
        qu = np.maximum(v + self.w_max_mps, 0.0)
        ql = np.maximum(self.w_max_mps - v, 0.0)
        phi_u = r + qu * qu / (2.0 * self.alpha_neg_mps2)
        phi_l = -r + ql * ql / (2.0 * self.alpha_pos_mps2)
        outside = np.clip(
            np.where(phi_u >= phi_l, a_hi, a_lo),
            -self.accel_neg_max_mps2,
            self.accel_pos_max_mps2,
        )
        return np.where(a_lo <= a_hi, inside, outside)


def _upper_threshold_batch(
    r0: NDArray[np.float64],
    v0: NDArray[np.float64],
    w: float,
    d: float,
    alpha: float,
    box: float,
    dt: float,
) -> NDArray[np.float64]:
    q = v0 + w
    k = box - r0 - 0.5 * q * dt
    y = alpha * (-0.5 * dt + np.sqrt(0.25 * dt * dt + 2.0 * np.maximum(k, 0.0) / alpha))
    regular = (y - q) / dt - d
    gap = box - r0
    with np.errstate(divide="ignore", invalid="ignore"):
        crossing = np.where(gap > 0.0, -(q * q) / (2.0 * gap) - d, -np.inf)
    out = np.where(k >= 0.0, regular, crossing)
    return np.where(r0 > box, -np.inf, out)


def kernel_samples(
    w: float, alpha_pos: float, alpha_neg: float, box: float, n: int = 400
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Dense points of S_L: boundary curves and interior, clustered geometrically at both tips."""
    tip = box * np.geomspace(1e-10, 1.0, n)
    r = np.unique(np.concatenate([np.linspace(-box, box, n), box - tip, -box + tip]))
    v_hi = -w + np.sqrt(2.0 * alpha_neg * np.maximum(box - r, 0.0))  # phi_u = 0 (v >= -W)
    v_lo = w - np.sqrt(2.0 * alpha_pos * np.maximum(box + r, 0.0))  # phi_l = 0 (v <= W)
    ok = v_lo <= v_hi
    r, v_hi, v_lo = r[ok], v_hi[ok], v_lo[ok]
    frac = np.linspace(0.0, 1.0, n)
    rr = np.repeat(r, n)
    vv = (v_lo[:, None] + (v_hi - v_lo)[:, None] * frac[None, :]).ravel()
    return rr, vv


def sampled_feasible(ctrl: AxisController, n: int = 400) -> bool:
    """True if the filter's interval [a_lo, a_hi] is non-empty at every sample of S_L."""
    r, v = kernel_samples(ctrl.w_max_mps, ctrl.alpha_pos_mps2, ctrl.alpha_neg_mps2, ctrl.box_m, n)
    a_lo, a_hi = ctrl.bounds_batch(r, v)
    a_lo = np.maximum(a_lo, -ctrl.accel_neg_max_mps2)
    a_hi = np.minimum(a_hi, ctrl.accel_pos_max_mps2)
    return bool(np.all(a_lo <= a_hi + 1e-9))


def sampled_bound(
    w: float,
    da: float,
    accel_pos: float,
    accel_neg: float,
    dt_s: float,
    lower_m: float,
    rel_tol: float = 1e-6,
    samples: int = 200,
) -> float:
    """Smallest L (by bisection, from the continuous bound ``lower_m`` up) for which the sampled
    filter's interval is non-empty on all of S_L, i.e. S_L is invariant under control held dt_s."""

    def ok(box: float) -> bool:
        return sampled_feasible(AxisController(w, da, accel_pos, accel_neg, box, dt_s), samples)

    lo, hi = lower_m, lower_m * 1.05
    while not ok(hi):
        lo, hi = hi, hi * 1.5
        if hi > 1e3 * lower_m:
            raise ValueError("no sampled-data bound found: control period too long")
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi
