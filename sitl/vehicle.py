"""The simulated vehicle in-process: dynamics + FaSTrack tracking controller, no sockets, no clock.

``SimVehicle`` is what the evaluation harness drives in lockstep: it sets the planner's reference
point (``set_reference``) and advances simulated time (``advance_to``); the vehicle integrates the
paper's 6D near-hover model (``sitl.dynamics``, eq. (Quad6D)) with RK4 at ``physics_hz`` and runs
the tracking controller of the calibration artifact at ``control_hz`` (the paper ran it at 100 Hz,
Sec. VI).  Between ``set_reference`` calls the reference moves on at its own velocity, as the
planner's kinematic model ``p_ref' = v_ref`` says.

The certificate says ``|p_i - p_ref,i| <= bound_m[i]`` for every axis, at all times, as long as the
reference respects the planner's speed limit and the disturbance stays within the calibrated
``(dv_max, da_max)``.  The vehicle checks that claim at every control step: ``bound_violations``
counts the control steps at which the error was outside the box, ``max_tracking_error_m`` records
the largest error per axis since ``reset`` (sampled at every physics step).

The ground (``ground_z_m``, default z = 0) is a contact constraint: the vehicle cannot sink into it,
and while it rests on it (net vertical acceleration pushing down) it does not slide and the
disturbance does not move it.  Tracking error
is neither checked nor recorded while resting on the ground, where the reference may be below it.

Everything is in the room frame ENU.  NED exists only at the MAVLink boundary.
"""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl.disturbance import Disturbance, NoDisturbance
from sitl.dynamics import ActuatorLimits, Attitude, Vec3, accel_from_attitude, attitude_from_accel
from sitl.errors import SitlError

MIN_PHYSICS_HZ = 200.0
_ZERO3: Vec3 = (0.0, 0.0, 0.0)


def _vec3(value: ArrayLike, what: str) -> Vec3:
    if isinstance(value, tuple) and len(value) == 3:  # fast path (the autopilot's own tuples)
        try:
            x, y, z = float(value[0]), float(value[1]), float(value[2])
        except (TypeError, ValueError):
            raise SitlError(f"{what} must be three numbers, got {value!r}") from None
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise SitlError(f"{what} must be finite, got {[x, y, z]}")
        return (x, y, z)
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,):
        raise SitlError(f"{what} must be a 3-vector, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SitlError(f"{what} must be finite, got {a.tolist()}")
    return (float(a[0]), float(a[1]), float(a[2]))


def check_certificate_matches(vehicle: Any, certificate: Any) -> None:
    """Refuse a certificate computed for other vehicle limits than the ones we fly."""
    cert_vehicle = getattr(certificate, "vehicle", None)
    if cert_vehicle is None:
        raise SitlError("the tracking certificate does not say which vehicle it was computed for")
    if cert_vehicle != vehicle:
        cert_name = getattr(cert_vehicle, "name", "?")
        name = getattr(vehicle, "name", "?")
        raise SitlError(
            f"the tracking certificate was computed for vehicle {cert_name!r} with other limits "
            f"than vehicle {name!r}; recalibrate (wary calibrate) or pass the matching "
            "--calibration"
        )


class SimVehicle:
    """Near-hover quadrotor + tracking controller, stepped by simulated time (see module doc)."""

    def __init__(
        self,
        vehicle: Any,
        certificate: Any,
        disturbance: Disturbance | None = None,
        seed: int = 0,
        physics_hz: float = 400.0,
        control_hz: float = 100.0,
        ground_z_m: float | None = 0.0,
    ) -> None:
        check_certificate_matches(vehicle, certificate)
        if not (math.isfinite(physics_hz) and physics_hz >= MIN_PHYSICS_HZ):
            raise SitlError(f"physics_hz must be >= {MIN_PHYSICS_HZ:g}, got {physics_hz}")
        if not (math.isfinite(control_hz) and 0.0 < control_hz <= physics_hz):
            raise SitlError(f"control_hz must be in (0, physics_hz], got {control_hz}")
        ratio = physics_hz / control_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise SitlError(
                f"physics_hz ({physics_hz:g}) must be a whole multiple of "
                f"control_hz ({control_hz:g})"
            )
        if ground_z_m is not None and not math.isfinite(ground_z_m):
            raise SitlError(f"ground_z_m must be finite or None, got {ground_z_m}")
        self.vehicle = vehicle
        self.certificate = certificate
        self.limits = ActuatorLimits.from_vehicle(vehicle)
        self.disturbance: Disturbance = disturbance if disturbance is not None else NoDisturbance()
        self._disturbed = not isinstance(self.disturbance, NoDisturbance)
        self.seed = int(seed)
        self.physics_hz = float(physics_hz)
        self.control_hz = float(control_hz)
        self.physics_dt_s = 1.0 / self.physics_hz
        self.substeps = int(round(ratio))
        self.ground_z_m = ground_z_m
        bound = np.asarray(certificate.bound_m, dtype=np.float64)
        if bound.shape != (3,) or not np.all(np.isfinite(bound)) or np.any(bound <= 0.0):
            raise SitlError(f"certificate bound_m must be 3 positive numbers, got {bound}")
        self.bound_m: NDArray[np.float64] = bound
        self._bound: Vec3 = (float(bound[0]), float(bound[1]), float(bound[2]))
        self._control = certificate.control_accel_mps2
        self.motors_on = True
        self.reset((0.0, 0.0, 1.0))

    # ------------------------------------------------------------------ state
    def reset(
        self, pos_enu_m: ArrayLike, vel_enu_mps: ArrayLike | None = None, t_s: float = 0.0
    ) -> None:
        """Put the vehicle at ``pos_enu_m`` (with ``vel_enu_mps``, default rest) at time ``t_s``.

        The reference is set to the same point at rest; counters and maxima restart.
        """
        if not math.isfinite(t_s):
            raise SitlError(f"t_s must be finite, got {t_s}")
        self._p = _vec3(pos_enu_m, "pos_enu_m")
        self._v = _vec3(vel_enu_mps if vel_enu_mps is not None else (0.0, 0.0, 0.0), "vel_enu_mps")
        if self.ground_z_m is not None and self._p[2] < self.ground_z_m:
            raise SitlError(f"start position z={self._p[2]} is below the ground {self.ground_z_m}")
        self._t0 = float(t_s)
        self._n = 0
        self._ref_p = self._p
        self._ref_v: Vec3 = (0.0, 0.0, 0.0)
        self._ref_t = self._t0
        self._rng = random.Random(self.seed)
        self.disturbance.reset(self._rng)
        self._attitude = Attitude(0.0, 0.0, self.limits.gravity_mps2)
        self._accel_cmd: Vec3 = (0.0, 0.0, 0.0)
        self._accel: Vec3 = (0.0, 0.0, 0.0)
        self._max_err = [0.0, 0.0, 0.0]
        self.bound_violations = 0
        self.control_steps = 0
        self.saturated_steps = 0
        self.on_ground = self.ground_z_m is not None and self._p[2] <= self.ground_z_m + 1e-9
        self.last_disturbance: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    def set_reference(self, pos_enu_m: ArrayLike, vel_enu_mps: ArrayLike) -> None:
        """The planner's reference point now (at ``t_s``) and its velocity; it moves on at that
        velocity until the next call."""
        self._ref_p = _vec3(pos_enu_m, "reference pos_enu_m")
        self._ref_v = _vec3(vel_enu_mps, "reference vel_enu_mps")
        self._ref_t = self.t_s

    # ------------------------------------------------------------------ time
    @property
    def t_s(self) -> float:
        return self._t0 + self._n * self.physics_dt_s

    def advance_to(self, t_s: float) -> None:
        """Integrate up to simulated time ``t_s`` (whole physics steps; never goes backwards)."""
        if not math.isfinite(t_s):
            raise SitlError(f"advance_to: t_s must be finite, got {t_s}")
        n_target = int(math.floor((t_s - self._t0) * self.physics_hz + 1e-6))
        if n_target < self._n:
            if t_s < self.t_s - self.physics_dt_s:
                raise SitlError(f"advance_to({t_s}) is in the past (now {self.t_s})")
            return
        if n_target > self._n:
            self._run(n_target)

    def _reference_at(self, t_s: float) -> Vec3:
        dt = t_s - self._ref_t
        rp, rv = self._ref_p, self._ref_v
        return (rp[0] + rv[0] * dt, rp[1] + rv[1] * dt, rp[2] + rv[2] * dt)

    def _run(self, n_target: int) -> None:
        """Physics steps up to index ``n_target``: control update every ``substeps`` steps, then
        per step the disturbance, one RK4 step, and the ground contact.

        The RK4 stages of ``sitl.dynamics.rk4_step`` are written out inline (same arithmetic,
        checked equal in the tests) with local variables because this is the simulator's hot loop.
        """
        h = self.physics_dt_s
        hh = 0.5 * h
        h6 = h / 6.0
        t0 = self._t0
        substeps = self.substeps
        gz = self.ground_z_m
        disturbed = self._disturbed
        sample = self.disturbance.sample
        m = self._max_err
        n = self._n
        px, py, pz = self._p
        vx, vy, vz = self._v
        d_v = d_a = _ZERO3
        rv = self._ref_v
        rvx, rvy, rvz = rv
        rpx, rpy, rpz = self._ref_p
        ref_t = self._ref_t
        on_ground = self.on_ground
        acc = self._accel
        while n < n_target:
            t = t0 + n * h
            age = t - ref_t
            ex = px - (rpx + rvx * age)
            ey = py - (rpy + rvy * age)
            ez = pz - (rpz + rvz * age)
            if n % substeps == 0:
                self.on_ground = on_ground
                self._control_update((ex, ey, ez), (vx, vy, vz), rv)
                acc = self._accel
            if not on_ground:
                if abs(ex) > m[0]:
                    m[0] = abs(ex)
                if abs(ey) > m[1]:
                    m[1] = abs(ey)
                if abs(ez) > m[2]:
                    m[2] = abs(ez)
            if disturbed and not (on_ground and acc[2] <= 0.0):
                d_v, d_a = sample(t, (ex, ey, ez), (vx, vy, vz), self._accel_cmd)
            else:  # resting on the floor: the contact holds the vehicle against the disturbance
                d_v = d_a = _ZERO3
            ax = acc[0] + d_a[0]
            ay = acc[1] + d_a[1]
            az = acc[2] + d_a[2]
            # RK4 on p' = v + d_v, v' = a + d_a (a, d held over the step), per axis:
            # k1p = v + dv, k2p = k3p = v + h/2 a + dv, k4p = v + h a + dv; k1v = .. = k4v = a.
            k1 = vx + d_v[0]
            nx = px + h6 * (k1 + 4.0 * (k1 + hh * ax) + (k1 + h * ax))
            nvx = vx + h6 * (6.0 * ax)
            k1 = vy + d_v[1]
            ny = py + h6 * (k1 + 4.0 * (k1 + hh * ay) + (k1 + h * ay))
            nvy = vy + h6 * (6.0 * ay)
            k1 = vz + d_v[2]
            nz = pz + h6 * (k1 + 4.0 * (k1 + hh * az) + (k1 + h * az))
            nvz = vz + h6 * (6.0 * az)
            if gz is not None and nz <= gz:
                if az <= 0.0:
                    # Resting on the ground: no sinking, no sliding.
                    nx, ny, nz = px, py, gz
                    nvx = nvy = nvz = 0.0
                    on_ground = True
                else:
                    nz = gz
                    if nvz < 0.0:
                        nvz = 0.0
                    on_ground = False
            else:
                on_ground = False
            px, py, pz = nx, ny, nz
            vx, vy, vz = nvx, nvy, nvz
            n += 1
        self.on_ground = on_ground
        self._n = n
        self._p = (px, py, pz)
        self._v = (vx, vy, vz)
        self.last_disturbance = (d_v, d_a)

    def _control_update(self, e: Vec3, v: Vec3, ref_v: Vec3) -> None:
        self.control_steps += 1
        if not self.on_ground:
            b = self._bound
            if abs(e[0]) > b[0] or abs(e[1]) > b[1] or abs(e[2]) > b[2]:
                self.bound_violations += 1
        g = self.limits.gravity_mps2
        if not self.motors_on:
            self._attitude = Attitude(0.0, 0.0, 0.0)
            self._accel_cmd = (0.0, 0.0, -g)
            self._accel = (0.0, 0.0, -g)
            return
        u = self._control(np.array(e), np.array(v), np.array(ref_v))
        cmd = (float(u[0]), float(u[1]), float(u[2]))
        att = attitude_from_accel(cmd, self.limits)
        if att.saturated:
            self.saturated_steps += 1
        self._attitude = att
        self._accel_cmd = cmd
        self._accel = accel_from_attitude(att, g)

    # ------------------------------------------------------------------ read-outs
    @property
    def position_enu_m(self) -> NDArray[np.float64]:
        return np.array(self._p)

    @property
    def velocity_enu_mps(self) -> NDArray[np.float64]:
        return np.array(self._v)

    @property
    def reference_enu_m(self) -> NDArray[np.float64]:
        return np.array(self._reference_at(self.t_s))

    @property
    def reference_velocity_enu_mps(self) -> NDArray[np.float64]:
        return np.array(self._ref_v)

    @property
    def tracking_error_m(self) -> NDArray[np.float64]:
        """|p - p_ref| per axis, now."""
        ref = self._reference_at(self.t_s)
        return np.abs(np.array(self._p) - np.array(ref))

    @property
    def max_tracking_error_m(self) -> NDArray[np.float64]:
        """Largest |p - p_ref| per axis since ``reset`` (airborne only)."""
        return np.array(self._max_err)

    @property
    def attitude(self) -> Attitude:
        """The attitude and thrust applied in the current control period (paper's angles, FLU)."""
        return self._attitude

    @property
    def acceleration_enu_mps2(self) -> NDArray[np.float64]:
        return np.array(self._accel)

    def within_bound(self) -> bool:
        return bool(np.all(self.tracking_error_m <= self.bound_m))
