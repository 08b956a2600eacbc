"""Telemetry: the vehicle's position and velocity (room frame), mode, armed, landed state.

LOCAL_POSITION_NED is converted to the room frame with :func:`frames.ned_to_enu` only.
Each value is kept with the receiver's monotonic time it arrived, so staleness is visible.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.mavlink.action import FlightMode, mode_of
from companion.mavlink.heartbeat import parse_heartbeat
from companion.mavlink.link import Link, Message, mavlink2
from companion.mavlink.peer import is_autopilot_heartbeat
from frames import ned_to_enu


class LandedState(enum.Enum):
    UNDEFINED = mavlink2.MAV_LANDED_STATE_UNDEFINED
    ON_GROUND = mavlink2.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink2.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink2.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink2.MAV_LANDED_STATE_LANDING


@dataclass(frozen=True)
class VehicleState:
    """A snapshot; ``*_rx_s`` are receiver monotonic times (None: never received)."""

    pos_enu_m: NDArray[np.float64] | None
    vel_enu_mps: NDArray[np.float64] | None
    position_time_boot_ms: int | None
    position_rx_s: float | None
    armed: bool
    mode: FlightMode | None
    custom_mode: int | None
    heartbeat_rx_s: float | None
    landed: LandedState
    landed_rx_s: float | None


def local_position_enu(msg: Message) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """LOCAL_POSITION_NED -> (pos_enu_m, vel_enu_mps)."""
    pos = ned_to_enu([msg.x, msg.y, msg.z])
    vel = ned_to_enu([msg.vx, msg.vy, msg.vz])
    return pos, vel


class Telemetry:
    """Subscribes to LOCAL_POSITION_NED, HEARTBEAT and EXTENDED_SYS_STATE on a link."""

    def __init__(self, link: Link) -> None:
        self._link = link
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._pos: NDArray[np.float64] | None = None
        self._vel: NDArray[np.float64] | None = None
        self._pos_boot_ms: int | None = None
        self._pos_rx: float | None = None
        self._armed = False
        self._mode: FlightMode | None = None
        self._custom: int | None = None
        self._hb_rx: float | None = None
        self._landed = LandedState.UNDEFINED
        self._landed_rx: float | None = None
        self.rejected = 0
        link.subscribe("LOCAL_POSITION_NED", self._on_position)
        link.subscribe("HEARTBEAT", self._on_heartbeat)
        link.subscribe("EXTENDED_SYS_STATE", self._on_ext)

    def _on_position(self, msg: Message) -> None:
        pos, vel = local_position_enu(msg)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            self.rejected += 1
            return
        with self._changed:
            self._pos, self._vel = pos, vel
            self._pos_boot_ms = int(msg.time_boot_ms)
            self._pos_rx = time.monotonic()
            self._changed.notify_all()

    def _on_heartbeat(self, msg: Message) -> None:
        if not is_autopilot_heartbeat(msg):
            return
        info = parse_heartbeat(msg)
        with self._changed:
            self._armed = info.armed
            self._custom = info.custom_mode
            self._mode = mode_of(info.kind, info.custom_mode)
            self._hb_rx = time.monotonic()
            self._changed.notify_all()

    def _on_ext(self, msg: Message) -> None:
        try:
            landed = LandedState(int(msg.landed_state))
        except ValueError:
            self.rejected += 1
            return
        with self._changed:
            self._landed = landed
            self._landed_rx = time.monotonic()
            self._changed.notify_all()

    def state(self) -> VehicleState:
        with self._lock:
            return self._state_locked()

    def _state_locked(self) -> VehicleState:
        return VehicleState(
            None if self._pos is None else self._pos.copy(),
            None if self._vel is None else self._vel.copy(),
            self._pos_boot_ms,
            self._pos_rx,
            self._armed,
            self._mode,
            self._custom,
            self._hb_rx,
            self._landed,
            self._landed_rx,
        )

    def wait(self, predicate: Callable[[VehicleState], bool], timeout_s: float) -> bool:
        """Wait until ``predicate(state)`` holds; False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not predicate(self._state_locked()):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.1))
            return True

    def wait_landed(self, timeout_s: float = 30.0) -> bool:
        return self.wait(lambda s: s.landed is LandedState.ON_GROUND, timeout_s)

    def wait_mode(self, mode: FlightMode, timeout_s: float = 3.0) -> bool:
        return self.wait(lambda s: s.mode is mode, timeout_s)

    def wait_armed(self, armed: bool = True, timeout_s: float = 3.0) -> bool:
        return self.wait(lambda s: s.armed is armed, timeout_s)

    def close(self) -> None:
        self._link.unsubscribe("LOCAL_POSITION_NED", self._on_position)
        self._link.unsubscribe("HEARTBEAT", self._on_heartbeat)
        self._link.unsubscribe("EXTENDED_SYS_STATE", self._on_ext)
