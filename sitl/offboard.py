"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED decoded, validated and turned into ENU.

``type_mask`` bits say which fields to *ignore* (MAVLink POSITION_TARGET_TYPEMASK): 1, 2, 4 = x, y,
z; 8, 16, 32 = vx, vy, vz; 64, 128, 256 = ax, ay, az; 512 = force; 1024 = yaw; 2048 = yaw rate.
Each of the three groups must be wholly used or wholly ignored.  Supported, as PX4 flies them:

- position            (e.g. 0x9F8 / 0xDF8, what MAVSDK's ``set_position_ned`` sends)
- position + velocity (e.g. 0x9C0 / 0xDC0, what the companion streams)
- velocity            (e.g. 0x9C7 / 0xDC7)
- acceleration        (e.g. 0x83F / 0xC3F)

An acceleration given together with a position or velocity is a feed-forward that our tracking
controller has no input for; it is accepted and counted as ``accel_feedforward_ignored``.  Yaw is
not modelled (the 6D near-hover model has no heading), so yaw fields are accepted and unused.

Anything else is refused with a reason, and the caller counts it: another frame than
MAV_FRAME_LOCAL_NED, force setpoints, split groups, all groups ignored, NaN or infinite values in a
used field, a position outside the geofence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from frames import ned_to_enu
from sitl.dynamics import Vec3
from sitl.reference import Geofence

MAV_FRAME_LOCAL_NED = 1

IGNORE_POS = 0x007
IGNORE_VEL = 0x038
IGNORE_ACC = 0x1C0
FORCE_SET = 0x200
YAW_BITS = 0xC00
KNOWN_BITS = IGNORE_POS | IGNORE_VEL | IGNORE_ACC | FORCE_SET | YAW_BITS

MASK_POSITION = 0x9F8
MASK_POSITION_VELOCITY = 0x9C0
MASK_VELOCITY = 0x9C7
MASK_ACCELERATION = 0x83F


class SetpointRejected(Exception):
    """A setpoint the vehicle refuses; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Setpoint:
    """An accepted offboard setpoint in the room frame (ENU).  Unused parts are None."""

    kind: str  # "position" | "position_velocity" | "velocity" | "acceleration"
    pos_enu_m: Vec3 | None
    vel_enu_mps: Vec3 | None
    acc_enu_mps2: Vec3 | None
    accel_feedforward_ignored: bool = False


def _enu(x: float, y: float, z: float) -> Vec3:
    a = ned_to_enu((x, y, z))
    return (float(a[0]), float(a[1]), float(a[2]))


def _group(mask: int, bits: int, name: str) -> bool:
    """True if the group is used; refuses a group that is only partly ignored."""
    g = mask & bits
    if g == bits:
        return False
    if g == 0:
        return True
    raise SetpointRejected(
        "unsupported_type_mask", f"type_mask 0x{mask:03X} splits the {name} group"
    )


def _finite(values: tuple[float, float, float], name: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise SetpointRejected("nan_setpoint", f"{name} has non-finite values {values}")


def decode_local_ned(
    coordinate_frame: int,
    type_mask: int,
    pos_ned: tuple[float, float, float],
    vel_ned: tuple[float, float, float],
    acc_ned: tuple[float, float, float],
    geofence: Geofence,
) -> Setpoint:
    """Validate one SET_POSITION_TARGET_LOCAL_NED and convert it to ENU (see module docstring)."""
    if coordinate_frame != MAV_FRAME_LOCAL_NED:
        raise SetpointRejected(
            "unsupported_frame", f"coordinate_frame {coordinate_frame} (only MAV_FRAME_LOCAL_NED=1)"
        )
    mask = int(type_mask)
    if mask & ~KNOWN_BITS:
        raise SetpointRejected("unsupported_type_mask", f"type_mask 0x{mask:04X} has unknown bits")
    if mask & FORCE_SET:
        raise SetpointRejected("unsupported_type_mask", "force setpoints are not supported")
    use_p = _group(mask, IGNORE_POS, "position")
    use_v = _group(mask, IGNORE_VEL, "velocity")
    use_a = _group(mask, IGNORE_ACC, "acceleration")
    if use_p:
        _finite(pos_ned, "position")
    if use_v:
        _finite(vel_ned, "velocity")
    if use_a:
        _finite(acc_ned, "acceleration")
    p = _enu(*pos_ned) if use_p else None
    v = _enu(*vel_ned) if use_v else None
    a = _enu(*acc_ned) if use_a else None
    if p is not None and not geofence.contains(p):
        raise SetpointRejected(
            "out_of_room_setpoint",
            f"position {p} (ENU) is outside the geofence {geofence.describe()}",
        )
    if use_p:
        kind = "position_velocity" if use_v else "position"
        return Setpoint(kind, p, v, None, accel_feedforward_ignored=use_a)
    if use_v:
        return Setpoint("velocity", None, v, None, accel_feedforward_ignored=use_a)
    if use_a:
        return Setpoint("acceleration", None, None, a)
    raise SetpointRejected("unsupported_type_mask", f"type_mask 0x{mask:03X} ignores everything")
