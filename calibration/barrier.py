"""The exact bound by Isaacs' semipermeable barriers, with bisection on the box half-width.

For one axis system (``vehicle.AxisSystem``)  r' = v + w,  v' = a + d,  |w| <= W,
a in [-A_neg, A_pos],  |d| <= D,  we look for the smallest E such that the tracker can keep
|r| <= E for ever against every w, d (the minimal robust control-invariant set inside the slab).

On the slab's right face r = E the usable part (where the tracker can stop r from growing whatever
the adversary does) is v <= -W; on the left face r = -E it is v >= W.  The boundary of the
discriminating kernel leaves the right face at its usable-part boundary (E, -W) along the barrier
on which both sides play their extremal controls (a = -A_neg, w = +W, d = +D: the Hamiltonian
min_a max_{w,d} n.f is zero along it, so it is semipermeable).  Integrating that barrier backward
in time, it must reach the left face inside the left usable part (v >= W), and symmetrically for
the barrier from (-E, W).  Both conditions are monotone in E, so bisection finds the smallest E.

For these dynamics the barriers are parabolas and E = W^2 / min(A_pos - D, A_neg - D) exactly
(the closed form, ``AxisSystem.closed_form_bound_m``); the integration below does not use that,
which is what makes it a cross-check.  RK4 integrates the quadratic arcs exactly up to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from calibration.errors import CalibrationError
from calibration.vehicle import AxisSystem


@dataclass(frozen=True)
class BarrierResult:
    bound_m: float
    iterations: int
    bracket_m: tuple[float, float]


def _rk4_until_face(
    r0: float, v0: float, dr: float, dv_dt: float, face_r: float, toward_neg: bool, step_s: float
) -> float | None:
    """Integrate r' = v + dr, v' = dv_dt from (r0, v0) until r crosses face_r; return v there.

    (Backward-time barrier integration: the caller passes the time-reversed field.)  Returns None
    if the curve turns back before reaching the face (r' changes sign away from it).
    """

    def f(r: float, v: float) -> tuple[float, float]:
        return v + dr, dv_dt

    r, v = r0, v0
    for _ in range(200_000):
        k1 = f(r, v)
        k2 = f(r + 0.5 * step_s * k1[0], v + 0.5 * step_s * k1[1])
        k3 = f(r + 0.5 * step_s * k2[0], v + 0.5 * step_s * k2[1])
        k4 = f(r + step_s * k3[0], v + step_s * k3[1])
        r1 = r + step_s / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v1 = v + step_s / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        crossed = r1 <= face_r if toward_neg else r1 >= face_r
        if crossed:
            # r is quadratic in t over one step (v linear): solve for the crossing exactly.
            a2 = 0.5 * dv_dt
            b1 = v + dr
            c0 = r - face_r
            if abs(a2) < 1e-15:
                t = -c0 / b1
            else:
                disc = max(b1 * b1 - 4 * a2 * c0, 0.0)
                roots = [(-b1 - math.sqrt(disc)) / (2 * a2), (-b1 + math.sqrt(disc)) / (2 * a2)]
                inside = [x for x in roots if -1e-12 <= x <= step_s * (1 + 1e-9)]
                t = min(inside) if inside else step_s
            return v + dv_dt * t
        r, v = r1, v1
    return None


def closes(sys: AxisSystem, box_m: float, step_s: float = 1e-3) -> bool:
    """True if the kernel of |r| <= box_m is non-empty (both barriers close), see module doc."""
    w = sys.w_max_mps
    # Right barrier, backward in time: r' = -(v + W), v' = +(A_neg - D).  Write as r' = v' + dr with
    # the velocity sign flipped: integrate in (r, -v) so the helper's r' = v + dr form applies.
    # Simpler: integrate u = -v: r' = u - W, u' = -(A_neg - D), from (E, u = W).
    v_left = _rk4_until_face(box_m, w, -w, -sys.alpha_neg_mps2, -box_m, True, step_s)
    ok_right = v_left is not None and -v_left >= w  # back in v: v = -u >= W on the left face
    # Left barrier, backward in time from (-E, W): r' = -(v - W), v' = -(A_pos - D); with u = -v:
    # r' = u + W, u' = +(A_pos - D), from (-E, u = -W), until r >= E; need v = -u <= -W there.
    u_right = _rk4_until_face(-box_m, -w, w, sys.alpha_pos_mps2, box_m, False, step_s)
    ok_left = u_right is not None and -u_right <= -w
    return ok_right and ok_left


def exact_bound(sys: AxisSystem, rel_tol: float = 1e-7) -> BarrierResult:
    """Smallest half-width E whose slab |r| <= E holds an invariant set, by bisection."""
    if sys.alpha_pos_mps2 <= 0.0 or sys.alpha_neg_mps2 <= 0.0:
        raise CalibrationError(f"axis {sys.name}: the disturbance overpowers the control")
    w = sys.w_max_mps
    a_max = max(sys.alpha_pos_mps2, sys.alpha_neg_mps2)
    lo, hi = 0.0, 1e-3
    while not closes(sys, hi, _step(w, a_max)):
        lo, hi = hi, 2.0 * hi
        if hi > 1e6:
            raise CalibrationError(f"axis {sys.name}: no bounded invariant set found")
    it = 0
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        if closes(sys, mid, _step(w, a_max)):
            hi = mid
        else:
            lo = mid
        it += 1
    return BarrierResult(hi, it, (lo, hi))


def _step(w: float, alpha: float) -> float:
    """An integration step: ~200 steps across one arc (its duration is about 2W / alpha)."""
    return max(2.0 * w / alpha / 200.0, 1e-6)
