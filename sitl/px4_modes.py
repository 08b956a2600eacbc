"""PX4's flight modes as MAVLink sees them: the ``custom_mode`` encoding in HEARTBEAT / DO_SET_MODE.

PX4 packs its mode into the 32-bit ``custom_mode`` as ``main_mode << 16 | sub_mode << 24`` (the low
16 bits are reserved), e.g. offboard = 0x00060000, hold (auto loiter) = 0x03040000, land (auto land)
= 0x06040000, takeoff (auto takeoff) = 0x02040000.  MAVSDK decodes exactly this to report the
flight mode and to decide that offboard is active.
"""

from __future__ import annotations

import enum

# PX4_CUSTOM_MAIN_MODE_*
MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
MAIN_RATTITUDE = 8

# PX4_CUSTOM_SUB_MODE_AUTO_*
SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6
SUB_AUTO_FOLLOW_TARGET = 8
SUB_AUTO_PRECLAND = 9


def encode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4 ``custom_mode`` for a main/sub mode pair."""
    if not (0 <= main_mode <= 255 and 0 <= sub_mode <= 255):
        raise ValueError(f"PX4 main/sub mode must be bytes, got {main_mode}, {sub_mode}")
    return (main_mode << 16) | (sub_mode << 24)


def decode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 ``custom_mode``."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


class FlightMode(enum.Enum):
    """The modes this SITL flies.  Value = PX4 custom_mode."""

    HOLD = encode(MAIN_AUTO, SUB_AUTO_LOITER)
    TAKEOFF = encode(MAIN_AUTO, SUB_AUTO_TAKEOFF)
    LAND = encode(MAIN_AUTO, SUB_AUTO_LAND)
    OFFBOARD = encode(MAIN_OFFBOARD)

    @property
    def custom_mode(self) -> int:
        return int(self.value)


assert FlightMode.OFFBOARD.custom_mode == 0x00060000
assert FlightMode.HOLD.custom_mode == 0x03040000
assert FlightMode.LAND.custom_mode == 0x06040000
assert FlightMode.TAKEOFF.custom_mode == 0x02040000


def mode_from_request(main_mode: int, sub_mode: int) -> FlightMode | None:
    """The mode a DO_SET_MODE (main, sub) asks for, or None if this SITL does not fly it.

    PX4 treats AUTO with no sub mode as AUTO_LOITER-like "ready"; we map it to hold.
    """
    if main_mode == MAIN_OFFBOARD:
        return FlightMode.OFFBOARD
    if main_mode == MAIN_AUTO:
        if sub_mode in (SUB_AUTO_LOITER, 0, SUB_AUTO_READY):
            return FlightMode.HOLD
        if sub_mode == SUB_AUTO_TAKEOFF:
            return FlightMode.TAKEOFF
        if sub_mode == SUB_AUTO_LAND:
            return FlightMode.LAND
    return None


def describe(custom_mode: int) -> str:
    for m in FlightMode:
        if m.custom_mode == custom_mode:
            return m.name
    main, sub = decode(custom_mode)
    return f"main={main},sub={sub}"
