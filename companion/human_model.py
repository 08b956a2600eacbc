"""The noisily rational human of Fisac, Bajcsy et al. (RSS 2018), eq. (observation_model).

State: the person's position x on the ground plane (room frame, ENU, metres).
Actions: a step u of length L (the person's current walking speed times the step time dt) in one
of K equally spaced headings, plus standing still (u = 0).  Action 0 is "stay"; action j >= 1 has
heading 2*pi*(j-1)/K.

Utility: Q(x, u; g) = -(|u| + |x + u - g|) / L, the paper's example (eq. value) measured in step
lengths.  In these units the best and worst headings differ by 2 and neighbouring headings by
about 1 - cos(2*pi/K), so beta keeps the paper's meaning: at beta = 10 the policy is a sharp
von-Mises-like lobe round the goal's heading (P(u) ~ exp(10 cos(angle))), at beta = 0.05 it is
within 10 % of uniform over the K + 1 actions.  Note the paper's Q ties "stay" with the best
heading (-|0| - |x - g| = -L - (|x - g| - L) when walking straight at g).

Policy: P(u | x; beta, g) = exp(beta Q(x, u; g)) / sum_u' exp(beta Q(x, u'; g))   (eq. 2).

Everything here is a pure function over arrays.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def action_directions(n_headings: int) -> NDArray[np.float64]:
    """Unit step directions (K + 1, 2): row 0 is stay (0, 0), row j the heading 2pi(j-1)/K."""
    if n_headings < 4:
        raise ValueError(f"need at least 4 headings, got {n_headings}")
    ang = 2.0 * np.pi * np.arange(n_headings) / n_headings
    dirs = np.zeros((n_headings + 1, 2))
    dirs[1:, 0] = np.cos(ang)
    dirs[1:, 1] = np.sin(ang)
    return dirs


def q_values(
    pos_m: ArrayLike, goal_m: ArrayLike, step_m: float, dirs: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Q(x, u; g) in step lengths for every action: shape pos.shape[:-1] + (K + 1,).

    Q = -(|u| + |x + u - g|) / L with u = L * dirs[a].
    """
    if not step_m > 0:
        raise ValueError(f"step length must be positive, got {step_m}")
    x = np.asarray(pos_m, dtype=np.float64)[..., None, :]
    u = step_m * dirs
    to_goal = x + u - np.asarray(goal_m, dtype=np.float64)
    return -(np.linalg.norm(u, axis=-1) + np.linalg.norm(to_goal, axis=-1)) / step_m


def q_of_step(pos_m: ArrayLike, step_vec_m: ArrayLike, goal_m: ArrayLike, step_m: float) -> float:
    """Q of an arbitrary (observed) step u, in units of the model's step length L."""
    x = np.asarray(pos_m, dtype=np.float64)
    u = np.asarray(step_vec_m, dtype=np.float64)
    g = np.asarray(goal_m, dtype=np.float64)
    return float(-(np.linalg.norm(u) + np.linalg.norm(x + u - g)) / step_m)


HEADING_GOAL_DISTANCE_M = 1.0e4


def heading_goal(pos_m: ArrayLike, heading_unit: ArrayLike) -> NDArray[np.float64]:
    """A goal far along a heading: Q(x, u; x + D h) = -|u| + u . h - D + O(L^2 / D), so the policy
    it induces is "keep walking along h", the same everywhere (D = 10 km)."""
    h = np.asarray(heading_unit, dtype=np.float64)
    return np.asarray(pos_m, dtype=np.float64) + HEADING_GOAL_DISTANCE_M * h


def log_policy(q: NDArray[np.float64], beta: float | NDArray[np.float64]) -> NDArray[np.float64]:
    """log P(u | x; beta, g) from Q over the last axis (eq. 2), numerically stable."""
    z = np.asarray(beta, dtype=np.float64)[..., None] * q
    zmax = z.max(axis=-1, keepdims=True)
    return z - zmax - np.log(np.exp(z - zmax).sum(axis=-1, keepdims=True))


def observed_step_loglik(
    pos_m: ArrayLike,
    step_vec_m: ArrayLike,
    goals_m: ArrayLike,
    betas: ArrayLike,
    step_m: float,
    dirs: NDArray[np.float64],
) -> NDArray[np.float64]:
    """log P(u_obs | x; beta, g) for every (goal, beta): shape (G, B).

    The observed step is scored with its own Q (no snapping to the nearest heading) against the
    normaliser over the model's K + 1 actions:
        log P = beta Q(x, u_obs; g) - log sum_u exp(beta Q(x, u; g)).
    """
    goals = np.atleast_2d(np.asarray(goals_m, dtype=np.float64))
    b = np.asarray(betas, dtype=np.float64)
    x = np.asarray(pos_m, dtype=np.float64)
    u = np.asarray(step_vec_m, dtype=np.float64)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        raise ValueError("observed position and step must be finite")
    out = np.empty((goals.shape[0], b.shape[0]))
    for gi, g in enumerate(goals):
        q_all = q_values(x, g, step_m, dirs)  # (K+1,)
        q_obs = q_of_step(x, u, g, step_m)
        z = b[:, None] * q_all[None, :]
        zmax = z.max(axis=1)
        lse = zmax + np.log(np.exp(z - zmax[:, None]).sum(axis=1))
        out[gi] = b * q_obs - lse
    return out
