"""A small pymavlink ground-station client for driving the SITL by hand, in lockstep or real time.

Used by the tests and usable by the evaluation harness: ``LockstepLink`` owns a SITL endpoint
listening on a free loopback port and a pymavlink client sending to it, and advances simulated time
explicitly, so a flight is deterministic and runs as fast as the computation allows.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Callable
from typing import Any

from sitl.autopilot import Autopilot
from sitl.mavlink_endpoint import MavlinkEndpoint, mavutil_v2

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190
NAN = float("nan")


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (bind to port 0, read it, release)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class GcsClient:
    """pymavlink client connection with helpers for commands and setpoints (NED, as on the wire)."""

    def __init__(self, url: str, sign_key: bytes | None = None) -> None:
        mavutil = mavutil_v2()
        self.conn = mavutil.mavlink_connection(
            url, source_system=GCS_SYSTEM_ID, source_component=GCS_COMPONENT_ID
        )
        self.mav = self.conn.mav
        if sign_key is not None:
            self.conn.setup_signing(sign_key, sign_outgoing=True)
        self.received: list[Any] = []

    def close(self) -> None:
        self.conn.close()

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS, autopilot invalid, active

    def command_long(self, command: int, *params: float, target_component: int = 1) -> None:
        p = list(params) + [NAN] * (7 - len(params))
        self.mav.command_long_send(1, target_component, command, 0, *p[:7])

    def setpoint_ned(
        self,
        type_mask: int,
        pos_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        acc_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        frame: int = 1,
        time_boot_ms: int = 0,
    ) -> None:
        self.mav.set_position_target_local_ned_send(
            time_boot_ms, 1, 1, frame, type_mask, *pos_ned, *vel_ned, *acc_ned, 0.0, 0.0
        )

    def drain(self) -> list[Any]:
        """Every message waiting on the socket (also kept in ``received``)."""
        out = []
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                break
            out.append(m)
        self.received.extend(out)
        return out


class LockstepLink:
    """SITL endpoint on ``udpin:127.0.0.1:<free port>`` + a GcsClient, stepped explicitly."""

    def __init__(
        self,
        autopilot: Autopilot,
        *,
        sitl_key: bytes | None = None,
        client_key: bytes | None = None,
    ) -> None:
        self.port = free_udp_port()
        self.endpoint = MavlinkEndpoint(
            autopilot, f"udpin:127.0.0.1:{self.port}", sign_key=sitl_key
        )
        self.client = GcsClient(f"udpout:127.0.0.1:{self.port}", sign_key=client_key)
        self.ap = autopilot
        self.client.heartbeat()
        self.step(0.0)

    def close(self) -> None:
        self.client.close()
        self.endpoint.close()

    def __enter__(self) -> LockstepLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def step(self, dt_s: float) -> list[Any]:
        """Advance simulated time by ``dt_s``; return what the client received meanwhile."""
        self.endpoint.step_to(self.ap.t_s + dt_s)
        return self.client.drain()

    def run(
        self,
        duration_s: float,
        dt_s: float = 0.05,
        each: Callable[[float], None] | None = None,
    ) -> list[Any]:
        """Step for ``duration_s`` in ``dt_s`` steps, calling ``each(t)`` before every step (e.g.
        to stream setpoints at 1/dt_s Hz)."""
        got: list[Any] = []
        n = int(math.ceil(duration_s / dt_s - 1e-9))
        for _ in range(n):
            if each is not None:
                each(self.ap.t_s)
            got.extend(self.step(dt_s))
        return got

    def command(self, command: int, *params: float) -> Any:
        """Send a COMMAND_LONG, step once, and return its COMMAND_ACK (or None if none came)."""
        self.client.command_long(command, *params)
        for m in self.step(0.01):
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                return m
        return None
