"""MAVLink commands (COMMAND_LONG / COMMAND_INT): what the SITL does with each, and the ACK result.

As PX4 does where clients depend on it:

===========================  =======================================================================
MAV_CMD                      behaviour
===========================  =======================================================================
400 COMPONENT_ARM_DISARM     p1 = 1 arm, 0 disarm; p2 = 21196 forces.  MAVSDK sends NaN in the
                             unused params, so only p1 (and p2's magic) are read; a non-finite or
                             other p1 is DENIED.
176 DO_SET_MODE              p1 base mode (needs MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), p2 PX4 main
                             mode, p3 sub mode (NaN = 0).  Offboard DENIED unless setpoints stream.
22 NAV_TAKEOFF               p7 = altitude AMSL (NaN: MIS_TAKEOFF_ALT above ground).
21 NAV_LAND                  land where we are.
511 SET_MESSAGE_INTERVAL     p1 message id, p2 interval us (-1 off, 0 default).
510 GET_MESSAGE_INTERVAL     answered with MESSAGE_INTERVAL.
512 REQUEST_MESSAGE          p1 message id: any streamed message, HOME_POSITION, AUTOPILOT_VERSION.
410 GET_HOME_POSITION        HOME_POSITION.
520 REQUEST_AUTOPILOT_CAP.   AUTOPILOT_VERSION.
anything else                UNSUPPORTED (and counted).
===========================  =======================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sitl.autopilot import FORCE_MAGIC, Autopilot, MavResult
from sitl.px4_modes import mode_from_request
from sitl.telemetry import (
    AUTOPILOT_VERSION,
    DEFAULT_RATES_HZ,
    HOME_POSITION,
    ON_REQUEST,
    Home,
    StreamScheduler,
)

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_HOME_POSITION = 410
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

MESSAGE_INTERVAL = 244  # answer to GET_MESSAGE_INTERVAL


@dataclass(frozen=True)
class Command:
    command: int
    params: tuple[float, float, float, float, float, float, float]


@dataclass
class Outcome:
    result: MavResult
    send: list[int] = field(default_factory=list)  # message ids to send after the ACK
    reason: str | None = None  # counter key when refused


def _is(x: float, value: float) -> bool:
    return math.isfinite(x) and x == value


def handle(cmd: Command, ap: Autopilot, streams: StreamScheduler, home: Home) -> Outcome:
    p = cmd.params
    c = cmd.command
    if c == MAV_CMD_COMPONENT_ARM_DISARM:
        force = _is(p[1], FORCE_MAGIC)
        if _is(p[0], 1.0):
            return _outcome(ap.arm(force=force))
        if _is(p[0], 0.0):
            return _outcome(ap.disarm(force=force))
        return Outcome(MavResult.DENIED, reason="bad_command_params")
    if c == MAV_CMD_DO_SET_MODE:
        if not math.isfinite(p[0]) or not (int(p[0]) & 1) or not math.isfinite(p[1]):
            return Outcome(MavResult.DENIED, reason="bad_command_params")
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        mode = mode_from_request(int(p[1]), sub)
        if mode is None:
            return Outcome(MavResult.DENIED, reason="mode_unsupported")
        return _outcome(ap.set_mode(mode))
    if c == MAV_CMD_NAV_TAKEOFF:
        alt = None if not math.isfinite(p[6]) else p[6] - home.alt_amsl_m
        return _outcome(ap.takeoff(alt))
    if c == MAV_CMD_NAV_LAND:
        return Outcome(ap.land())
    if c == MAV_CMD_SET_MESSAGE_INTERVAL:
        if not math.isfinite(p[0]) or not math.isfinite(p[1]):
            return Outcome(MavResult.DENIED, reason="bad_command_params")
        ok = streams.set_interval(int(p[0]), p[1], ap.t_s)
        return Outcome(MavResult.ACCEPTED) if ok else Outcome(MavResult.DENIED, reason="bad_stream")
    if c == MAV_CMD_GET_MESSAGE_INTERVAL:
        if not math.isfinite(p[0]) or int(p[0]) not in DEFAULT_RATES_HZ:
            return Outcome(MavResult.DENIED, reason="bad_stream")
        return Outcome(MavResult.ACCEPTED, send=[MESSAGE_INTERVAL])
    if c == MAV_CMD_REQUEST_MESSAGE:
        if not math.isfinite(p[0]):
            return Outcome(MavResult.DENIED, reason="bad_command_params")
        m = int(p[0])
        if m in DEFAULT_RATES_HZ or m in ON_REQUEST:
            return Outcome(MavResult.ACCEPTED, send=[m])
        return Outcome(MavResult.DENIED, reason="message_not_available")
    if c == MAV_CMD_GET_HOME_POSITION:
        return Outcome(MavResult.ACCEPTED, send=[HOME_POSITION])
    if c == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        return Outcome(MavResult.ACCEPTED, send=[AUTOPILOT_VERSION])
    return Outcome(MavResult.UNSUPPORTED, reason="unknown_command")


def _outcome(result: MavResult, reason: str = "command_denied") -> Outcome:
    return Outcome(result, reason=None if result == MavResult.ACCEPTED else reason)
