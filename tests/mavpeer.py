"""A small real MAVLink autopilot peer for tests (pymavlink on 127.0.0.1, its own thread).

Not a mock of our code: it is an independent pymavlink endpoint that behaves as PX4 (or
ArduPilot) does where the companion depends on it: heartbeats with the autopilot field and
custom mode, COMMAND_LONG answered with COMMAND_ACK (arm, DO_SET_MODE, takeoff), offboard refused
until setpoints have streamed for a while, LOCAL_POSITION_NED and EXTENDED_SYS_STATE.  It
records every SET_POSITION_TARGET_LOCAL_NED it receives.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as m  # noqa: E402


@dataclass
class Received:
    rx_s: float
    msg: object


class AutopilotPeer:
    def __init__(
        self,
        url: str,
        autopilot: int = m.MAV_AUTOPILOT_PX4,
        heartbeat_hz: float = 5.0,
        offboard_after_s: float = 0.5,
        system_id: int = 1,
    ) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=1)
        self.autopilot = autopilot
        self.period_s = 1.0 / heartbeat_hz
        self.offboard_after_s = offboard_after_s
        self.lock = threading.Lock()
        self.armed = False
        self.custom_mode = 0
        self.landed = m.MAV_LANDED_STATE_ON_GROUND
        self.pos_ned = [0.0, 0.0, 0.0]
        self.vel_ned = [0.0, 0.0, 0.0]
        self.setpoints: list[Received] = []
        self.heartbeats_in: list[Received] = []
        self.commands: list[Received] = []
        self.silent_commands: set[int] = set()
        self.beating = True
        self.lands = True  # False: LAND is accepted but the vehicle never reports landing
        self._stream_start_s: float | None = None
        self._land_at_s: float | None = None
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._rx, daemon=True),
            threading.Thread(target=self._tx, daemon=True),
        ]
        for t in self._threads:
            t.start()

    # -- behaviour -------------------------------------------------------------------------
    def _ack(self, msg, result: int) -> None:
        self.conn.mav.command_ack_send(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _on_command(self, msg) -> None:
        if msg.command in self.silent_commands:
            return
        now = time.monotonic()
        if msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1.0
            if self.armed and self.landed == m.MAV_LANDED_STATE_ON_GROUND:
                self.landed = m.MAV_LANDED_STATE_IN_AIR
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
        elif msg.command == m.MAV_CMD_DO_SET_MODE:
            if self.autopilot == m.MAV_AUTOPILOT_PX4:
                mode = (int(msg.param3) << 24) | (int(msg.param2) << 16)
                if int(msg.param2) == 6:  # offboard: needs setpoints streaming
                    streaming = (
                        self._stream_start_s is not None
                        and self.setpoints
                        and now - self.setpoints[-1].rx_s < 0.5
                        and now - self._stream_start_s >= self.offboard_after_s
                    )
                    if not streaming:
                        self._ack(msg, m.MAV_RESULT_TEMPORARILY_REJECTED)
                        return
                land = mode == 0x06040000
            else:
                mode = int(msg.param2)
                land = mode == 9
            self.custom_mode = mode
            if land:
                self.landed = m.MAV_LANDED_STATE_LANDING
                self._land_at_s = now + 0.3 if self.lands else None
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
        elif msg.command == m.MAV_CMD_NAV_TAKEOFF:
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
        else:
            self._ack(msg, m.MAV_RESULT_UNSUPPORTED)

    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except OSError:
                return
            if msg is None:
                continue
            now = time.monotonic()
            t = msg.get_type()
            with self.lock:
                if t == "SET_POSITION_TARGET_LOCAL_NED":
                    if not self.setpoints or now - self.setpoints[-1].rx_s > 0.5:
                        self._stream_start_s = now
                    self.setpoints.append(Received(now, msg))
                    if self.armed and (self.custom_mode >> 16) & 0xFF == 6:
                        self.pos_ned = [msg.x, msg.y, msg.z]
                        self.vel_ned = [msg.vx, msg.vy, msg.vz]
                elif t == "HEARTBEAT":
                    self.heartbeats_in.append(Received(now, msg))
                elif t == "COMMAND_LONG":
                    self.commands.append(Received(now, msg))
                    self._on_command(msg)

    def _tx(self) -> None:
        next_s = time.monotonic()
        boot = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self.lock:
                if self._land_at_s is not None and now >= self._land_at_s:
                    self.landed = m.MAV_LANDED_STATE_ON_GROUND
                    self.armed = False
                    self._land_at_s = None
                base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                    m.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
                )
                try:
                    if self.beating:
                        self.conn.mav.heartbeat_send(
                            m.MAV_TYPE_QUADROTOR,
                            self.autopilot,
                            base,
                            self.custom_mode,
                            m.MAV_STATE_ACTIVE,
                        )
                    ms = int((now - boot) * 1000)
                    self.conn.mav.local_position_ned_send(ms, *self.pos_ned, *self.vel_ned)
                    self.conn.mav.extended_sys_state_send(m.MAV_VTOL_STATE_UNDEFINED, self.landed)
                except OSError:
                    return
            next_s += self.period_s
            self._stop.wait(max(0.0, next_s - time.monotonic()))

    def send_raw(self, data: bytes) -> None:
        self.conn.write(data)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.conn.close()
