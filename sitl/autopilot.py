"""The autopilot logic: arming, flight modes, offboard, takeoff, landing, failsafes.  No sockets.

It behaves as PX4 does where MAVLink clients depend on it, and drives a ``SimVehicle``:

- **Arming** only on the ground; disarming in the air only when forced (PX4's magic 21196).  After
  a landing the vehicle disarms itself after ``disarm_after_land_s`` (PX4 COM_DISARM_LAND).
- **Offboard** is granted only while setpoints are streaming (a valid setpoint within the last
  ``offboard_loss_s``).  In offboard, no valid setpoint for ``offboard_loss_s`` (PX4 COM_OF_LOSS_T,
  1 s) fails over to **hold** where the vehicle is; if nobody takes over within
  ``failsafe_land_after_s`` it **lands**.  A velocity/acceleration target leaving the geofence fails
  over the same way.
- **Takeoff** climbs to ``takeoff_alt_m`` (MIS_TAKEOFF_ALT) above the ground and then holds.
- **Land** descends at ``land_speed_mps`` to the ground.

Every mode produces a *target*; the speed-limited governor (``sitl.reference``) turns it into the
reference that the FaSTrack controller tracks.  Time comes in as an argument (``advance_to``), so
the same code runs in real time, in lockstep and in tests.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass, field

from sitl.dynamics import Vec3
from sitl.errors import SitlError
from sitl.offboard import Setpoint
from sitl.px4_modes import FlightMode
from sitl.reference import PAPER_ROOM, Geofence, govern_step
from sitl.vehicle import SimVehicle


class MavResult(enum.IntEnum):
    """MAVLink MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class LandedState(enum.IntEnum):
    """MAVLink MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


FORCE_MAGIC = 21196.0


@dataclass
class AutopilotSettings:
    """Tunables (most are PX4 parameters of the same meaning; see ``sitl.params``)."""

    takeoff_alt_m: float = 1.0  # MIS_TAKEOFF_ALT (PX4 default 2.5 m; the paper's room is 2 m high)
    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    failsafe_land_after_s: float = 5.0  # hold this long after offboard loss, then land
    disarm_after_land_s: float = 2.0  # COM_DISARM_LAND
    land_speed_mps: float = 0.25  # MPC_LAND_SPEED (capped by the planner speed the bound assumes)
    governor_gain_per_s: float = 2.0
    geofence: Geofence = field(default_factory=lambda: PAPER_ROOM)

    def validate(self) -> None:
        for name in (
            "takeoff_alt_m",
            "offboard_loss_s",
            "failsafe_land_after_s",
            "disarm_after_land_s",
            "land_speed_mps",
            "governor_gain_per_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise SitlError(f"autopilot setting {name} must be a positive number, got {v!r}")


@dataclass(frozen=True)
class Event:
    t_s: float
    severity: int  # MAV_SEVERITY: 2 critical, 4 warning, 6 info
    text: str


class Autopilot:
    """PX4-like mode logic around a ``SimVehicle`` (see module docstring)."""

    def __init__(self, sim: SimVehicle, settings: AutopilotSettings | None = None) -> None:
        self.sim = sim
        self.settings = settings if settings is not None else AutopilotSettings()
        self.settings.validate()
        self.counters: collections.Counter[str] = collections.Counter()
        self.events: collections.deque[Event] = collections.deque(maxlen=64)
        self.planner_speed_mps = float(sim.vehicle.planner_speed_mps)
        self.reset(tuple(float(x) for x in sim.position_enu_m), t_s=sim.t_s)  # type: ignore[arg-type]

    def reset(self, pos_enu_m: Vec3, t_s: float = 0.0) -> None:
        self.sim.reset(pos_enu_m, t_s=t_s)
        self.sim.motors_on = False
        self.armed = False
        self.mode = FlightMode.HOLD
        self.failsafe: str | None = None
        self._failsafe_t = -math.inf
        self._landed_since: float | None = None
        self._last_tick_t = t_s
        self._ref_p: Vec3 = tuple(pos_enu_m)  # type: ignore[assignment]
        self._ref_v: Vec3 = (0.0, 0.0, 0.0)
        self._target_p: Vec3 = self._ref_p
        self._target_v: Vec3 = (0.0, 0.0, 0.0)
        self._hold_p: Vec3 = self._ref_p
        self._setpoint: Setpoint | None = None
        self._setpoint_t = -math.inf
        self._offboard_target_init = False
        self.governor_limited_ticks = 0
        self._violations_reported = 0
        self._violation_report_t = -math.inf

    # ------------------------------------------------------------------ read-outs
    @property
    def t_s(self) -> float:
        return self.sim.t_s

    @property
    def position_enu_m(self) -> Vec3:
        p = self.sim.position_enu_m
        return (float(p[0]), float(p[1]), float(p[2]))

    @property
    def landed_state(self) -> LandedState:
        if self.sim.on_ground:
            return LandedState.ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is FlightMode.LAND:
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def armable(self) -> bool:
        """Pre-arm checks pass: on the ground, not in a failsafe."""
        return self.sim.on_ground and self.failsafe is None

    @property
    def setpoint_fresh(self) -> bool:
        return self.t_s - self._setpoint_t <= self.settings.offboard_loss_s

    def _event(self, severity: int, text: str) -> None:
        self.events.append(Event(self.t_s, severity, text))

    # ------------------------------------------------------------------ commands
    def arm(self, force: bool = False) -> MavResult:
        if self.armed:
            return MavResult.ACCEPTED
        if not self.sim.on_ground and not force:
            self.counters["arm_denied"] += 1
            self._event(4, "Arming denied: not landed")
            return MavResult.DENIED
        self.armed = True
        self.sim.motors_on = True
        self.failsafe = None
        here = self.position_enu_m
        self._ref_p = here
        self._ref_v = (0.0, 0.0, 0.0)
        self._hold_p = here
        self._landed_since = None
        self._event(6, "Armed")
        return MavResult.ACCEPTED

    def disarm(self, force: bool = False) -> MavResult:
        if not self.armed:
            return MavResult.ACCEPTED
        if not self.sim.on_ground and not force:
            self.counters["disarm_denied"] += 1
            self._event(4, "Disarming denied: not landed")
            return MavResult.DENIED
        self._disarm("Disarmed")
        return MavResult.ACCEPTED

    def _disarm(self, text: str) -> None:
        self.armed = False
        self.sim.motors_on = False
        self._landed_since = None
        self._event(6, text)

    def set_mode(self, mode: FlightMode) -> MavResult:
        if mode is FlightMode.OFFBOARD:
            if self._setpoint is None or not self.setpoint_fresh:
                self.counters["offboard_denied"] += 1
                self._event(4, "Offboard denied: no setpoints streaming")
                return MavResult.DENIED
            if self.mode is not FlightMode.OFFBOARD:
                self._offboard_target_init = False
            self.mode = FlightMode.OFFBOARD
            self.failsafe = None
            return MavResult.ACCEPTED
        if mode is FlightMode.HOLD:
            self._enter_hold()
            self.failsafe = None
            return MavResult.ACCEPTED
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(None)
        if mode is FlightMode.LAND:
            return self.land()
        self.counters["mode_denied"] += 1
        return MavResult.DENIED

    def takeoff(self, alt_above_ground_m: float | None) -> MavResult:
        """Climb to ``alt_above_ground_m`` (default MIS_TAKEOFF_ALT) and hold."""
        if not self.armed:
            self.counters["takeoff_denied"] += 1
            self._event(4, "Takeoff denied: disarmed")
            return MavResult.DENIED
        alt = self.settings.takeoff_alt_m if alt_above_ground_m is None else alt_above_ground_m
        ground = self.sim.ground_z_m if self.sim.ground_z_m is not None else 0.0
        here = self.position_enu_m
        target = (here[0], here[1], ground + alt)
        if not (math.isfinite(alt) and alt > 0.0 and self.settings.geofence.contains(target)):
            self.counters["takeoff_denied"] += 1
            self._event(4, f"Takeoff denied: altitude {alt} m outside the geofence")
            return MavResult.DENIED
        self._hold_p = target
        self.mode = FlightMode.TAKEOFF
        self.failsafe = None
        return MavResult.ACCEPTED

    def land(self) -> MavResult:
        here = self.position_enu_m
        self._hold_p = here
        self.mode = FlightMode.LAND
        return MavResult.ACCEPTED

    def _enter_hold(self) -> None:
        self._hold_p = self.position_enu_m
        self.mode = FlightMode.HOLD

    def offboard_setpoint(self, sp: Setpoint) -> None:
        """A validated setpoint arrived now (decoding and refusals happen in ``sitl.offboard``)."""
        if self._setpoint is not None and sp.kind != self._setpoint.kind:
            self._offboard_target_init = False
        self._setpoint = sp
        self._setpoint_t = self.t_s
        self.counters["setpoints_accepted"] += 1
        if sp.accel_feedforward_ignored:
            self.counters["accel_feedforward_ignored"] += 1

    # ------------------------------------------------------------------ time
    def advance_to(self, t_s: float) -> None:
        """Run mode logic at the control rate and integrate the vehicle up to ``t_s``."""
        if not math.isfinite(t_s):
            raise SitlError(f"advance_to: t_s must be finite, got {t_s}")
        dt_c = 1.0 / self.sim.control_hz
        while self.sim.t_s < t_s - 1e-9:
            now = self.sim.t_s
            self._tick(now)
            before = self.sim.t_s
            self.sim.advance_to(min(now + dt_c, t_s))
            if self.sim.t_s == before:  # less than one physics step left
                break

    def _tick(self, now: float) -> None:
        dt = max(0.0, now - self._last_tick_t)
        self._last_tick_t = now
        s = self.settings
        viol = self.sim.bound_violations
        if viol > self._violations_reported and now - self._violation_report_t >= 1.0:
            err = self.sim.max_tracking_error_m
            self._event(
                4,
                "Tracking error outside bound E: max " + ",".join(f"{x:.3f}" for x in err) + " m",
            )
            self._violations_reported = viol
            self._violation_report_t = now
        if self.mode is FlightMode.OFFBOARD and not self.setpoint_fresh:
            self.counters["offboard_loss"] += 1
            self._failover("offboard_loss", "Failsafe: offboard setpoints lost, holding")
        if (
            self.failsafe is not None
            and self.mode is FlightMode.HOLD
            and now - self._failsafe_t >= s.failsafe_land_after_s
        ):
            self._event(2, f"Failsafe: {self.failsafe}, landing")
            self.land()
        if self.mode is FlightMode.TAKEOFF and abs(self._ref_p[2] - self._hold_p[2]) < 0.01:
            self.mode = FlightMode.HOLD
            self._event(6, "Takeoff complete, holding")
        if self.armed and self.sim.on_ground and self.mode is FlightMode.LAND:
            if self._landed_since is None:
                self._landed_since = now
                self._event(6, "Landing detected")
            elif now - self._landed_since >= s.disarm_after_land_s:
                self._disarm("Disarmed after landing")
        elif not self.sim.on_ground:
            self._landed_since = None

        speed = self.planner_speed_mps
        if not self.armed:
            here = self.position_enu_m
            self._ref_p, self._ref_v = here, (0.0, 0.0, 0.0)
            self._target_p, self._target_v = here, (0.0, 0.0, 0.0)
            self.sim.set_reference(self._ref_p, self._ref_v)
            return
        if self.mode is FlightMode.OFFBOARD:
            self._offboard_target(now, dt)
        elif self.mode is FlightMode.LAND:
            ground = self.sim.ground_z_m if self.sim.ground_z_m is not None else 0.0
            h = self._hold_p
            self._target_p = (h[0], h[1], ground - 0.1)
            self._target_v = (0.0, 0.0, 0.0)
            speed = min(speed, s.land_speed_mps)
        else:  # HOLD, TAKEOFF
            self._target_p = self._hold_p
            self._target_v = (0.0, 0.0, 0.0)
        self._ref_p, self._ref_v, limited = govern_step(
            self._ref_p, self._target_p, self._target_v, speed, s.governor_gain_per_s, dt
        )
        if limited:
            self.governor_limited_ticks += 1
        self.sim.set_reference(self._ref_p, self._ref_v)

    def _offboard_target(self, now: float, dt: float) -> None:
        sp = self._setpoint
        assert sp is not None  # offboard is only entered with a setpoint
        if sp.kind in ("position", "position_velocity"):
            assert sp.pos_enu_m is not None
            if sp.kind == "position":
                self._target_p, self._target_v = sp.pos_enu_m, (0.0, 0.0, 0.0)
            else:
                assert sp.vel_enu_mps is not None
                age = now - self._setpoint_t
                p, v = sp.pos_enu_m, sp.vel_enu_mps
                self._target_p = (p[0] + v[0] * age, p[1] + v[1] * age, p[2] + v[2] * age)
                self._target_v = v
            self._offboard_target_init = True
            return
        if not self._offboard_target_init:
            self._target_p, self._target_v = self._ref_p, self._ref_v
            self._offboard_target_init = True
        tp, tv = self._target_p, self._target_v
        if sp.kind == "velocity":
            assert sp.vel_enu_mps is not None
            tv = sp.vel_enu_mps
        else:
            assert sp.acc_enu_mps2 is not None
            a = sp.acc_enu_mps2
            tv = (tv[0] + a[0] * dt, tv[1] + a[1] * dt, tv[2] + a[2] * dt)
        tp = (tp[0] + tv[0] * dt, tp[1] + tv[1] * dt, tp[2] + tv[2] * dt)
        if not self.settings.geofence.contains(tp):
            self.counters["geofence_breach"] += 1
            self._failover("geofence", "Failsafe: offboard target left the geofence, holding")
            self._target_p, self._target_v = self._hold_p, (0.0, 0.0, 0.0)
            return
        self._target_p, self._target_v = tp, tv

    def _failover(self, reason: str, text: str) -> None:
        self._enter_hold()
        self.failsafe = reason
        self._failsafe_t = self.t_s
        self._event(2, text)
