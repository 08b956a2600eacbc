"""Telemetry: which messages stream at what rate, and how each is built from the autopilot state.

Rates are in *simulated* time (so lockstep runs send the same stream per simulated second).
Defaults follow what PX4 streams on an onboard link closely enough for clients: HEARTBEAT 1 Hz,
SYS_STATUS 2 Hz, EXTENDED_SYS_STATE 2 Hz, LOCAL_POSITION_NED 20 Hz, ATTITUDE 20 Hz,
GLOBAL_POSITION_INT 10 Hz.  SET_MESSAGE_INTERVAL changes them (capped at the control rate).

Frames: the autopilot is ENU; every message here is built in NED through ``frames.enu_to_ned``.
Attitude: the paper's angles are FLU-body with the nose along +x (east), so in MAVLink's FRD/NED
terms roll = phi, pitch = -theta, yaw = +90 deg (heading east).  Yaw is not modelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from frames import enu_to_ned
from sitl.autopilot import Autopilot
from sitl.errors import SitlError

# MAVLink message ids we stream or send on request.
HEARTBEAT = 0
SYS_STATUS = 1
ATTITUDE = 30
LOCAL_POSITION_NED = 32
GLOBAL_POSITION_INT = 33
AUTOPILOT_VERSION = 148
HOME_POSITION = 242
EXTENDED_SYS_STATE = 245

DEFAULT_RATES_HZ: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 2.0,
    EXTENDED_SYS_STATE: 2.0,
    LOCAL_POSITION_NED: 20.0,
    ATTITUDE: 20.0,
    GLOBAL_POSITION_INT: 10.0,
}
#: Messages a client may ask for once with REQUEST_MESSAGE (besides the streamed ones).
ON_REQUEST = (AUTOPILOT_VERSION, HOME_POSITION)

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

# MAV_SYS_STATUS_SENSOR bits we claim (present, enabled and healthy).
SENSOR_BITS = (
    0x1  # 3D gyro
    | 0x2  # 3D accel
    | 0x4  # 3D mag
    | 0x8  # absolute pressure
    | 0x20  # GPS
    | 0x400  # angular rate control
    | 0x800  # attitude stabilisation
    | 0x1000  # yaw position
    | 0x2000  # z/altitude control
    | 0x4000  # x/y position control
    | 0x8000  # motor outputs
    | 0x200000  # AHRS
)
PREARM_CHECK = 0x10000000

# MAV_PROTOCOL_CAPABILITY bits for AUTOPILOT_VERSION.
CAPABILITIES = (
    0x2  # PARAM_FLOAT
    | 0x8  # COMMAND_INT
    | 0x80  # SET_POSITION_TARGET_LOCAL_NED
    | 0x2000  # MAVLINK2
)

EARTH_RADIUS_M = 6378137.0


@dataclass(frozen=True)
class Home:
    """The fixed home: geodetic position of the room frame's origin."""

    lat_deg: float = 37.8752
    lon_deg: float = -122.2577
    alt_amsl_m: float = 100.0

    def to_global(self, p_enu_m: tuple[float, float, float]) -> tuple[int, int, int, int]:
        """(lat 1e-7 deg, lon 1e-7 deg, alt AMSL mm, relative alt mm), flat-earth near home."""
        east, north, up = p_enu_m
        lat = self.lat_deg + math.degrees(north / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(
            east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)))
        )
        return (
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round((self.alt_amsl_m + up) * 1000.0)),
            int(round(up * 1000.0)),
        )


class StreamScheduler:
    """Per-message periods in simulated time; ``due(t)`` lists what to send now."""

    def __init__(self, max_rate_hz: float) -> None:
        self.max_rate_hz = float(max_rate_hz)
        self.rates_hz: dict[int, float] = dict(DEFAULT_RATES_HZ)
        self._next_t: dict[int, float] = {m: 0.0 for m in self.rates_hz}

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 period in microseconds.

        Returns False for messages we cannot stream or non-finite intervals.
        """
        if msg_id not in DEFAULT_RATES_HZ or not math.isfinite(interval_us):
            return False
        if interval_us == -1:
            self.rates_hz[msg_id] = 0.0
        elif interval_us == 0:
            self.rates_hz[msg_id] = DEFAULT_RATES_HZ[msg_id]
        elif interval_us > 0:
            self.rates_hz[msg_id] = min(1e6 / interval_us, self.max_rate_hz)
        else:
            return False
        self._next_t[msg_id] = now_s
        return True

    def interval_us(self, msg_id: int) -> int:
        r = self.rates_hz.get(msg_id, 0.0)
        return -1 if r <= 0 else int(round(1e6 / r))

    def due(self, now_s: float) -> list[int]:
        out = []
        for m, rate in self.rates_hz.items():
            if rate <= 0.0:
                continue
            nt = self._next_t.get(m, now_s)
            if now_s + 1e-9 >= nt:
                out.append(m)
                period = 1.0 / rate
                nt += period
                if nt < now_s:  # fell behind (e.g. a big lockstep step): don't burst
                    nt = now_s + period
                self._next_t[m] = nt
        return out

    def next_due_s(self) -> float:
        times = [self._next_t[m] for m, r in self.rates_hz.items() if r > 0.0]
        return min(times) if times else math.inf


def base_mode(ap: Autopilot) -> int:
    flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
    flags |= MAV_MODE_FLAG_GUIDED_ENABLED | MAV_MODE_FLAG_AUTO_ENABLED
    if ap.armed:
        flags |= MAV_MODE_FLAG_SAFETY_ARMED
    return flags


def system_state(ap: Autopilot) -> int:
    if ap.failsafe is not None:
        return MAV_STATE_CRITICAL
    return MAV_STATE_ACTIVE if ap.armed else MAV_STATE_STANDBY


def time_boot_ms(ap: Autopilot) -> int:
    return int(max(ap.t_s, 0.0) * 1000.0) & 0xFFFFFFFF


def build(mav: Any, msg_id: int, ap: Autopilot, home: Home) -> Any:
    """The pymavlink message ``msg_id`` for the autopilot's current state."""
    sim = ap.sim
    if msg_id == HEARTBEAT:
        return mav.heartbeat_encode(
            MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode(ap), ap.mode.custom_mode,
            system_state(ap),
        )  # fmt: skip
    if msg_id == SYS_STATUS:
        health = SENSOR_BITS | (PREARM_CHECK if ap.armable else 0)
        present = SENSOR_BITS | PREARM_CHECK
        return mav.sys_status_encode(present, present, health, 50, 12150, -1, 100, 0, 0, 0, 0, 0, 0)
    if msg_id == LOCAL_POSITION_NED:
        p = enu_to_ned(sim.position_enu_m)
        v = enu_to_ned(sim.velocity_enu_mps)
        return mav.local_position_ned_encode(
            time_boot_ms(ap), float(p[0]), float(p[1]), float(p[2]),
            float(v[0]), float(v[1]), float(v[2]),
        )  # fmt: skip
    if msg_id == ATTITUDE:
        att = sim.attitude
        return mav.attitude_encode(
            time_boot_ms(ap), float(att.roll_rad), float(-att.pitch_rad), math.pi / 2, 0.0, 0.0, 0.0
        )
    if msg_id == GLOBAL_POSITION_INT:
        pe = sim.position_enu_m
        lat, lon, alt, rel = home.to_global((float(pe[0]), float(pe[1]), float(pe[2])))
        v = enu_to_ned(sim.velocity_enu_mps)
        cm = [int(max(-32768, min(32767, round(float(x) * 100.0)))) for x in v]
        return mav.global_position_int_encode(
            time_boot_ms(ap), lat, lon, alt, rel, cm[0], cm[1], cm[2], 9000
        )
    if msg_id == EXTENDED_SYS_STATE:
        return mav.extended_sys_state_encode(0, int(ap.landed_state))
    if msg_id == HOME_POSITION:
        lat, lon, alt, _ = home.to_global((0.0, 0.0, 0.0))
        return mav.home_position_encode(
            lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(max(ap.t_s, 0.0) * 1e6),
        )  # fmt: skip
    if msg_id == AUTOPILOT_VERSION:
        version = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF  # 1.15.0 release, like PX4 reports
        return mav.autopilot_version_encode(
            CAPABILITIES, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x57415259
        )
    raise SitlError(f"no builder for message id {msg_id}")
