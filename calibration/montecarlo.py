"""Monte-Carlo check of a tracking controller on one axis' 2D relative system.

Integrates  r' = v - u_plan + d_v,  v' = a + d_a  exactly for piecewise-constant inputs on a fine
fixed step (the inputs change only at fine steps), with the controller sampled and held (zero-order
hold) at its control period, against several adversaries for (u_plan, d_v, d_a):

* ``random``: independent bang-bang inputs that switch at exponential random times (mean 0.02-1 s),
* ``uniform``: inputs drawn uniformly in their ranges, re-drawn every fine step or every few,
* ``square``: a square wave of the planner and disturbances at a random period (resonance search),
* ``greedy``: push on the barrier nearer to violation (w = +W, d = +D if phi_u >= phi_l, else
  w = -W, d = -D), re-decided every fine step,
* ``tip-flip``: push one way until |r| passes a random fraction (80-100 %) of the bound, then flip
  just after a control sample: the move that exploits the hold (the controller reacts one
  period late),
* ``lookahead``: at each control sample, knowing the command about to be held, push the way (held
  for the period) that ends the hold nearer to violating a barrier: a one-step worst case.

It records the largest |r| reached, including the peak inside each fine step (r is quadratic there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calibration.controller import AxisController, kernel_samples

ADVERSARIES = ("random", "uniform", "square", "greedy", "tip-flip", "lookahead")


@dataclass(frozen=True)
class MonteCarloResult:
    max_abs_r_m: float
    per_adversary_m: dict[str, float]
    runs: int
    duration_s: float


def simulate(
    ctrl: AxisController,
    planner_speed_mps: float,
    dv_max_mps: float,
    da_max_mps2: float,
    *,
    runs: int = 64,
    duration_s: float = 20.0,
    fine_dt_s: float = 1e-3,
    seed: int = 0,
    adversaries: tuple[str, ...] = ADVERSARIES,
    start: str = "kernel",
) -> MonteCarloResult:
    """Largest |r| over ``runs`` trajectories per adversary.

    ``start`` = "kernel": random states of the safe set S_L, its boundary included;
    "origin": r = 0, v = 0 (to see how close the adversaries can push the error to the bound).
    """
    if start not in ("kernel", "origin"):
        raise ValueError(f"start {start!r}: expected 'kernel' or 'origin'")
    hold = max(1, round(ctrl.dt_s / fine_dt_s))
    if abs(hold * fine_dt_s - ctrl.dt_s) > 1e-9:
        raise ValueError("fine_dt_s must divide the control period")
    rng = np.random.default_rng(seed)
    steps = round(duration_s / fine_dt_s)
    per: dict[str, float] = {}
    for adv in adversaries:
        r, v = _starts(ctrl, runs, rng)
        if start == "origin":
            r, v = np.zeros(runs), np.zeros(runs)
        n = r.size
        # planner/disturbance state for the stochastic adversaries
        up = rng.choice([-1.0, 1.0], n) * planner_speed_mps
        dvv = rng.choice([-1.0, 1.0], n) * dv_max_mps
        dav = rng.choice([-1.0, 1.0], n) * da_max_mps2
        mean_sw = rng.uniform(0.02, 1.0, n)
        period = rng.uniform(0.05, 4.0, n)
        phase = rng.uniform(0.0, 1.0, n)
        sign = rng.choice([-1.0, 1.0], n)
        frac = rng.uniform(0.8, 1.0, n)
        a = np.zeros(n)
        peak = np.abs(r).max()
        for k in range(steps):
            t = k * fine_dt_s
            if adv == "random":
                flip = rng.random((3, n)) < fine_dt_s / mean_sw
                up = np.where(flip[0], -up, up)
                dvv = np.where(flip[1], -dvv, dvv)
                dav = np.where(flip[2], -dav, dav)
            elif adv == "uniform":
                if k % 5 == 0:
                    up = rng.uniform(-1, 1, n) * planner_speed_mps
                    dvv = rng.uniform(-1, 1, n) * dv_max_mps
                    dav = rng.uniform(-1, 1, n) * da_max_mps2
            elif adv == "square":
                s = np.where(((t / period + phase) % 1.0) < 0.5, 1.0, -1.0)
                up, dvv, dav = -s * planner_speed_mps, s * dv_max_mps, s * da_max_mps2
            elif adv == "greedy":
                sign = _side(ctrl, r, v)
                up, dvv, dav = -sign * planner_speed_mps, sign * dv_max_mps, sign * da_max_mps2
            elif adv == "tip-flip":
                if k % hold == 0:
                    sign = np.where(sign * r >= frac * ctrl.box_m, -sign, sign)
                up, dvv, dav = -sign * planner_speed_mps, sign * dv_max_mps, sign * da_max_mps2
            if k % hold == 0:
                a = ctrl.accel_batch(r, v, up)
                if adv == "lookahead":
                    sign = _lookahead(ctrl, r, v, a, planner_speed_mps, dv_max_mps, da_max_mps2)
                    up, dvv, dav = -sign * planner_speed_mps, sign * dv_max_mps, sign * da_max_mps2
                    a = ctrl.accel_batch(r, v, up)
            acc = a + dav
            b = v - up + dvv
            r_new = r + b * fine_dt_s + 0.5 * acc * fine_dt_s**2
            # interior extremum of the quadratic r(t) within the step
            with np.errstate(divide="ignore", invalid="ignore"):
                ts = np.where(acc != 0.0, -b / acc, -1.0)
            inside = (ts > 0.0) & (ts < fine_dt_s)
            r_ext = np.where(inside, r + b * ts + 0.5 * acc * ts**2, r_new)
            peak = max(peak, float(np.abs(r_new).max()), float(np.abs(r_ext).max()))
            r, v = r_new, v + acc * fine_dt_s
        per[adv] = peak
    return MonteCarloResult(max(per.values()), per, runs, duration_s)


def _side(
    ctrl: AxisController, r: NDArray[np.float64], v: NDArray[np.float64]
) -> NDArray[np.float64]:
    """+1 where the upper barrier is the nearer to violation (push right), else -1."""
    w = ctrl.w_max_mps
    phi_u = r + np.maximum(v + w, 0.0) ** 2 / (2 * ctrl.alpha_neg_mps2)
    phi_l = -r + np.maximum(w - v, 0.0) ** 2 / (2 * ctrl.alpha_pos_mps2)
    return np.where(phi_u >= phi_l, 1.0, -1.0)


def _lookahead(
    ctrl: AxisController,
    r: NDArray[np.float64],
    v: NDArray[np.float64],
    a: NDArray[np.float64],
    p: float,
    dv: float,
    da: float,
) -> NDArray[np.float64]:
    """The constant push over the next hold that ends it nearest to violating a barrier."""
    dt, w = ctrl.dt_s, p + dv
    best = np.full(r.shape, -np.inf)
    out = np.ones_like(r)
    for s in (1.0, -1.0):
        r1 = r + (v + s * w) * dt + 0.5 * (a + s * da) * dt * dt
        v1 = v + (a + s * da) * dt
        phi_u = r1 + np.maximum(v1 + w, 0.0) ** 2 / (2 * ctrl.alpha_neg_mps2) - ctrl.box_m
        phi_l = -r1 + np.maximum(w - v1, 0.0) ** 2 / (2 * ctrl.alpha_pos_mps2) - ctrl.box_m
        score = np.maximum(phi_u, phi_l)
        out = np.where(score > best, s, out)
        best = np.maximum(best, score)
    return out


def _starts(
    ctrl: AxisController, runs: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Random starts in the safe set S_L (its boundary included)."""
    r, v = kernel_samples(ctrl.w_max_mps, ctrl.alpha_pos_mps2, ctrl.alpha_neg_mps2, ctrl.box_m, 60)
    pick = rng.integers(0, r.size, runs)
    return r[pick].copy(), v[pick].copy()
