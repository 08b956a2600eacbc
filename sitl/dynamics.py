"""The paper's 6D near-hover quadrotor model, its actuator limits, and a fixed-step RK4 integrator.

Fisac, Bajcsy et al. (RSS 2018), eq. (Quad6D), in the room frame (ENU, metres, seconds)::

    [p_x', p_y', p_z'] = [v_x, v_y, v_z]
    [v_x', v_y', v_z'] = [g tan(theta), -g tan(phi), tau - g]

with pitch ``theta``, roll ``phi`` (body frame FLU, nose along +x) and collective specific thrust
``tau`` (m/s^2) as the controls.  We add the disturbances the calibration assumed: ``d_v`` enters
as a velocity disturbance on ``p'`` and ``d_a`` as an acceleration disturbance on ``v'``::

    p' = v + d_v,    v' = a(theta, phi, tau) + d_a.

Saturation here is *physical*, not a software clip: a real quadrotor cannot tilt past
``tilt_max_rad`` or push outside ``[thrust_min, thrust_max]``, so a commanded acceleration outside
what the airframe can do is delivered only up to its limit, and the step is reported as saturated.

All functions are pure: no clock, no I/O.  Vectors are plain 3-tuples of floats because the
simulator runs the integrator a few hundred times per simulated second and numpy's per-call
overhead would dominate (see ``sitl.bench``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sitl.errors import SitlError

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ActuatorLimits:
    """What the airframe can physically do (from the vehicle TOML, via ``VehicleParams``)."""

    gravity_mps2: float
    tilt_max_rad: float
    thrust_min_mps2: float
    thrust_max_mps2: float

    def __post_init__(self) -> None:
        vals = (self.gravity_mps2, self.tilt_max_rad, self.thrust_min_mps2, self.thrust_max_mps2)
        if not all(math.isfinite(x) for x in vals):
            raise SitlError(f"actuator limits must be finite numbers, got {vals}")
        if self.gravity_mps2 <= 0.0:
            raise SitlError(f"gravity_mps2 must be > 0, got {self.gravity_mps2}")
        if not 0.0 < self.tilt_max_rad < math.pi / 2:
            raise SitlError(f"tilt_max_rad must be in (0, pi/2), got {self.tilt_max_rad}")
        if not 0.0 <= self.thrust_min_mps2 < self.gravity_mps2 < self.thrust_max_mps2:
            raise SitlError(
                "need 0 <= thrust_min_mps2 < gravity_mps2 < thrust_max_mps2 to hover, got "
                f"{self.thrust_min_mps2}, {self.gravity_mps2}, {self.thrust_max_mps2}"
            )

    @classmethod
    def from_vehicle(cls, vehicle: Any) -> ActuatorLimits:
        """Limits of a ``calibration.vehicle.VehicleParams``."""
        return cls(
            gravity_mps2=float(vehicle.gravity_mps2),
            tilt_max_rad=float(vehicle.tilt_max_rad),
            thrust_min_mps2=float(vehicle.thrust_min_mps2),
            thrust_max_mps2=float(vehicle.thrust_max_mps2),
        )

    @property
    def accel_xy_max_mps2(self) -> float:
        """Largest horizontal acceleration per axis: g tan(tilt_max)."""
        return self.gravity_mps2 * math.tan(self.tilt_max_rad)


@dataclass(frozen=True)
class Attitude:
    """The controls of eq. (Quad6D): pitch theta, roll phi (rad, FLU body), specific thrust tau."""

    pitch_rad: float
    roll_rad: float
    thrust_mps2: float
    saturated: bool = False


def attitude_from_accel(accel_enu_mps2: Vec3, limits: ActuatorLimits) -> Attitude:
    """Invert eq. (Quad6D): the attitude and thrust that produce ``accel_enu_mps2``.

    theta = atan(a_x / g), phi = atan(-a_y / g), tau = a_z + g, each saturated at the airframe's
    limits (``|theta|, |phi| <= tilt_max``, ``thrust_min <= tau <= thrust_max``).
    """
    ax, ay, az = accel_enu_mps2
    if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
        raise SitlError(f"commanded acceleration must be finite, got {accel_enu_mps2}")
    g = limits.gravity_mps2
    tilt = limits.tilt_max_rad
    pitch = math.atan(ax / g)
    roll = math.atan(-ay / g)
    thrust = az + g
    saturated = False
    if pitch > tilt or pitch < -tilt:
        pitch = math.copysign(tilt, pitch)
        saturated = True
    if roll > tilt or roll < -tilt:
        roll = math.copysign(tilt, roll)
        saturated = True
    if thrust > limits.thrust_max_mps2:
        thrust = limits.thrust_max_mps2
        saturated = True
    elif thrust < limits.thrust_min_mps2:
        thrust = limits.thrust_min_mps2
        saturated = True
    return Attitude(pitch, roll, thrust, saturated)


def accel_from_attitude(att: Attitude, gravity_mps2: float) -> Vec3:
    """Eq. (Quad6D): a = [g tan(theta), -g tan(phi), tau - g] in ENU."""
    return (
        gravity_mps2 * math.tan(att.pitch_rad),
        -gravity_mps2 * math.tan(att.roll_rad),
        att.thrust_mps2 - gravity_mps2,
    )


def rk4_step(
    p_enu_m: Vec3,
    v_enu_mps: Vec3,
    accel_enu_mps2: Vec3,
    d_v_enu_mps: Vec3,
    d_a_enu_mps2: Vec3,
    dt_s: float,
) -> tuple[Vec3, Vec3]:
    """One classical RK4 step of p' = v + d_v, v' = a + d_a, inputs held over the step (ZOH).

    The controls and disturbances are sampled at the start of the step and held (zero-order hold),
    as a digital controller and a sampled disturbance are.  For this model the stages are written
    out per axis (the axes are decoupled, paper Sec. IV-A); with constant inputs RK4 is exact, which
    ``tests/test_sitl_dynamics.py`` checks against the closed form.
    """
    h = dt_s
    p_out = [0.0, 0.0, 0.0]
    v_out = [0.0, 0.0, 0.0]
    for i in range(3):
        v = v_enu_mps[i]
        dv = d_v_enu_mps[i]
        acc = accel_enu_mps2[i] + d_a_enu_mps2[i]
        # f(p, v) = (v + dv, acc); acc is independent of the state.
        k1p = v + dv
        k1v = acc
        k2p = (v + 0.5 * h * k1v) + dv
        k2v = acc
        k3p = (v + 0.5 * h * k2v) + dv
        k3v = acc
        k4p = (v + h * k3v) + dv
        k4v = acc
        p_out[i] = p_enu_m[i] + h / 6.0 * (k1p + 2.0 * k2p + 2.0 * k3p + k4p)
        v_out[i] = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return (p_out[0], p_out[1], p_out[2]), (v_out[0], v_out[1], v_out[2])
