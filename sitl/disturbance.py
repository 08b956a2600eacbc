"""Disturbance models: none, bounded random gusts, worst case within the calibrated bound, overload.

Each returns ``(d_v, d_a)`` in ENU: ``d_v`` (m/s) enters as a velocity disturbance on ``p'`` and
``d_a`` (m/s^2) as an acceleration disturbance on ``v'`` (see ``sitl.dynamics``).  The calibration
assumed ``|d_v,i| <= dv_max_mps`` and ``|d_a,i| <= da_max_mps2`` per axis; the first three models
respect that bound, ``overload`` exceeds it by a configurable factor on purpose.

The worst case is the Hamilton-Jacobi optimal disturbance of the continuous tracking game
(FaSTrack, Herbert et al. 2017) for the per-axis relative system the calibration solves::

    r' = v - u_plan + d_v,   v' = a + d_a,   a in [-A_neg, A_pos],  |u_plan| + |d_v| <= W.

Its discriminating kernel is bounded by two semipermeable barriers (parabolas), with
alpha = A - D and E = W^2 / min(alpha_pos, alpha_neg)::

    v_hi(r) = -W + sqrt(2 alpha_neg (E - r)),    v_lo(r) = W - sqrt(2 alpha_pos (E + r)).

On the kernel's boundary the value's gradient points outward, so the optimal adversary plays
``d = +D_max`` (both ``d_v`` and ``d_a``) on the upper barrier and ``-D_max`` on the lower one.
Inside, it must first drive the state to the boundary at the worst place: for ``r >= 0`` it pushes
outward (``+D``) until the vehicle is committed to coming back (``v`` below the switching line
``v_lo(r) + kappa (v_hi(r) - v_lo(r))``), then pushes the other way to turn that momentum into an
overshoot (mirrored for ``r < 0``; beyond the slab it pushes ``r`` further out).  ``kappa = 0.5``
is the kernel's mid-line; the default ``kappa = 0.2`` drives the paper vehicle's error to within
1e-7 m of the certified bound on x and y (measured; see ``tests/test_sitl_certificate.py``), the
strongest of the switching lines we tried.  It needs only the vehicle limits, not the calibration's
tables, so it is an independent adversary for the certificate.  The planner's share of W
(``u_plan``) is the reference's velocity, which the caller drives (the tests run it away from the
vehicle on the same side, ``u = -planner_speed * push_sign``).

Models are small stateful objects: ``reset(rng)`` at the start of a run, ``sample(...)`` once per
physics step (held over the step).  Randomness comes only from the ``random.Random`` handed in, so a
seed reproduces a run.
"""

from __future__ import annotations

import math
import random
from abc import ABC, abstractmethod
from math import sqrt
from typing import Any

from sitl.dynamics import Vec3
from sitl.errors import SitlError

ZERO3: Vec3 = (0.0, 0.0, 0.0)


def _sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


class Disturbance(ABC):
    """A disturbance with per-axis bounds ``dv_max_mps`` (on p') and ``da_max_mps2`` (on v')."""

    name: str = "disturbance"

    def __init__(self, dv_max_mps: float, da_max_mps2: float) -> None:
        if not (math.isfinite(dv_max_mps) and math.isfinite(da_max_mps2)):
            raise SitlError(f"disturbance bounds must be finite, got {dv_max_mps}, {da_max_mps2}")
        if dv_max_mps < 0.0 or da_max_mps2 < 0.0:
            raise SitlError(f"disturbance bounds must be >= 0, got {dv_max_mps}, {da_max_mps2}")
        self.dv_max_mps = float(dv_max_mps)
        self.da_max_mps2 = float(da_max_mps2)

    def reset(self, rng: random.Random) -> None:  # noqa: B027 - optional hook
        """Start a new run (drawing any random state from ``rng``)."""

    @abstractmethod
    def sample(
        self, t_s: float, error_enu_m: Vec3, vel_enu_mps: Vec3, accel_cmd_enu_mps2: Vec3
    ) -> tuple[Vec3, Vec3]:
        """``(d_v, d_a)`` for the physics step starting at ``t_s``.

        ``error_enu_m`` = p - p_ref, ``vel_enu_mps`` = the vehicle's velocity v,
        ``accel_cmd_enu_mps2`` = what the tracking controller commanded for this control period.
        """

    def describe(self) -> str:
        return (
            f"{self.name} (|d_v| <= {self.dv_max_mps:g} m/s, |d_a| <= {self.da_max_mps2:g} m/s^2)"
        )


class NoDisturbance(Disturbance):
    name = "none"

    def __init__(self) -> None:
        super().__init__(0.0, 0.0)

    def sample(
        self, t_s: float, error_enu_m: Vec3, vel_enu_mps: Vec3, accel_cmd_enu_mps2: Vec3
    ) -> tuple[Vec3, Vec3]:
        return ZERO3, ZERO3

    def describe(self) -> str:
        return "none"


class Gusts(Disturbance):
    """Bounded random gusts: per axis, a new uniform draw within the bound every ``period_s``,
    blended linearly from the previous one (continuous, and inside the bound by convexity)."""

    name = "gusts"

    def __init__(self, dv_max_mps: float, da_max_mps2: float, period_s: float = 0.5) -> None:
        super().__init__(dv_max_mps, da_max_mps2)
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise SitlError(f"gust period must be > 0 s, got {period_s}")
        self.period_s = float(period_s)
        self._rng = random.Random(0)
        self._k = -1
        self._prev: tuple[float, ...] = (0.0,) * 6
        self._next: tuple[float, ...] = (0.0,) * 6

    def _draw(self) -> tuple[float, ...]:
        u = self._rng.uniform
        dv, da = self.dv_max_mps, self.da_max_mps2
        return (u(-dv, dv), u(-dv, dv), u(-dv, dv), u(-da, da), u(-da, da), u(-da, da))

    def reset(self, rng: random.Random) -> None:
        self._rng = random.Random(rng.random())
        self._k = -1
        self._prev = self._draw()
        self._next = self._draw()

    def sample(
        self, t_s: float, error_enu_m: Vec3, vel_enu_mps: Vec3, accel_cmd_enu_mps2: Vec3
    ) -> tuple[Vec3, Vec3]:
        k = int(math.floor(t_s / self.period_s))
        if self._k < 0:
            self._k = k
        while self._k < k:
            self._prev, self._next = self._next, self._draw()
            self._k += 1
        w = t_s / self.period_s - k
        a, b = self._prev, self._next
        d = [a[i] + (b[i] - a[i]) * w for i in range(6)]
        return (d[0], d[1], d[2]), (d[3], d[4], d[5])


class WorstCase(Disturbance):
    """The optimal adversary of the tracking game within ``(dv_max, da_max)`` (module docstring)."""

    name = "worst"
    factor: float = 1.0

    def __init__(
        self,
        dv_max_mps: float,
        da_max_mps2: float,
        planner_speed_mps: float,
        accel_pos_max_mps2: Vec3,
        accel_neg_max_mps2: Vec3,
        kappa: float = 0.2,
    ) -> None:
        super().__init__(dv_max_mps, da_max_mps2)
        if not 0.0 <= kappa <= 1.0:
            raise SitlError(f"switching-line kappa must be in [0, 1], got {kappa}")
        self.kappa = float(kappa)
        w = float(planner_speed_mps) + self.dv_max_mps
        self._axes: list[tuple[float, float, float, float]] = []
        for i in range(3):
            a_pos = float(accel_pos_max_mps2[i]) - self.da_max_mps2
            a_neg = float(accel_neg_max_mps2[i]) - self.da_max_mps2
            if a_pos <= 0.0 or a_neg <= 0.0:
                # The adversary overpowers the vehicle on this axis: any push wins, push outward.
                self._axes.append((w, 0.0, 0.0, 0.0))
            else:
                self._axes.append((w, a_pos, a_neg, w * w / min(a_pos, a_neg)))

    @classmethod
    def for_vehicle(cls, vehicle: Any, factor: float = 1.0) -> WorstCase:
        g = float(vehicle.gravity_mps2)
        a_xy = g * math.tan(float(vehicle.tilt_max_rad))
        up = float(vehicle.thrust_max_mps2) - g
        down = g - float(vehicle.thrust_min_mps2)
        return cls(
            float(vehicle.dv_max_mps) * factor,
            float(vehicle.da_max_mps2) * factor,
            float(vehicle.planner_speed_mps),
            (a_xy, a_xy, up),
            (a_xy, a_xy, down),
        )

    def push_sign(self, axis: int, r_m: float, v_mps: float) -> float:
        """+1 / -1: the side the optimal adversary pushes axis ``axis`` towards."""
        w, a_pos, a_neg, e = self._axes[axis]
        if e <= 0.0 or r_m >= e or r_m <= -e:
            s = _sign(r_m)
            return s if s != 0.0 else (_sign(v_mps) or 1.0)
        v_hi = -w + sqrt(2.0 * a_neg * (e - r_m))
        v_lo = w - sqrt(2.0 * a_pos * (e + r_m))
        if r_m >= 0.0:
            return 1.0 if v_mps >= v_lo + self.kappa * (v_hi - v_lo) else -1.0
        return -1.0 if v_mps <= v_hi - self.kappa * (v_hi - v_lo) else 1.0

    def sample(
        self, t_s: float, error_enu_m: Vec3, vel_enu_mps: Vec3, accel_cmd_enu_mps2: Vec3
    ) -> tuple[Vec3, Vec3]:
        push = self.push_sign
        sx = push(0, error_enu_m[0], vel_enu_mps[0])
        sy = push(1, error_enu_m[1], vel_enu_mps[1])
        sz = push(2, error_enu_m[2], vel_enu_mps[2])
        dv, da = self.dv_max_mps, self.da_max_mps2
        return (dv * sx, dv * sy, dv * sz), (da * sx, da * sy, da * sz)


class Overload(WorstCase):
    """The optimal adversary with its bounds multiplied by ``factor`` (> 1).

    That is beyond what the calibration assumed, so the tracking certificate no longer applies
    and bound violations are expected (and reported).
    """

    name = "overload"

    @classmethod
    def for_vehicle(cls, vehicle: Any, factor: float = 2.0) -> WorstCase:
        if not (math.isfinite(factor) and factor > 1.0):
            raise SitlError(f"overload factor must be a number > 1, got {factor}")
        out = super().for_vehicle(vehicle, factor)
        out.factor = float(factor)
        return out

    def describe(self) -> str:
        return f"overload x{self.factor:g}: {super().describe()}"


DISTURBANCE_HELP = (
    "none | gusts | gusts:SCALE[:PERIOD_S] (0 < SCALE <= 1) | worst | "
    "overload:FACTOR (FACTOR > 1 times the calibrated bound)"
)


def make_disturbance(spec: str, vehicle: Any) -> Disturbance:
    """A disturbance from a CLI spec, bounded by the vehicle's ``dv_max_mps`` / ``da_max_mps2``."""
    text = str(spec).strip().lower()
    dv = float(vehicle.dv_max_mps)
    da = float(vehicle.da_max_mps2)
    if text == "none":
        return NoDisturbance()
    if text == "gusts":
        return Gusts(dv, da)
    if text.startswith("gusts:"):
        # gusts:SCALE[:PERIOD_S]: gusts within SCALE (0 < SCALE <= 1) times the calibrated bound
        parts = text.split(":")[1:]
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            raise SitlError(f"disturbance {spec!r}: expected gusts:SCALE[:PERIOD_S]") from None
        if len(vals) not in (1, 2):
            raise SitlError(f"disturbance {spec!r}: expected gusts:SCALE[:PERIOD_S]")
        scale = vals[0]
        if not (math.isfinite(scale) and 0.0 < scale <= 1.0):
            raise SitlError(
                f"disturbance {spec!r}: gust scale must be in (0, 1] (beyond the calibrated "
                "bound use overload:F)"
            )
        return Gusts(dv * scale, da * scale, *(vals[1:]))
    if text in ("worst", "worst-case", "worstcase"):
        return WorstCase.for_vehicle(vehicle)
    if text.startswith("overload"):
        _, sep, rest = text.partition(":")
        if not sep:
            raise SitlError(f"disturbance {spec!r}: give the factor, e.g. overload:3")
        try:
            factor = float(rest)
        except ValueError:
            raise SitlError(f"disturbance {spec!r}: factor {rest!r} is not a number") from None
        return Overload.for_vehicle(vehicle, factor)
    raise SitlError(f"unknown disturbance {spec!r}; expected {DISTURBANCE_HELP}")
