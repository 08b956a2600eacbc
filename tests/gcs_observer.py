"""A ground-station-like observer of ``wary sitl`` for tests (pymavlink on 127.0.0.1, its own
thread): it watches the vehicle, it never commands it (``sitl.testing.GcsClient`` commands).

It beats as a GCS every 0.5 s (``udpout``: the SITL answers every client that has sent it
something) and records what the autopilot (system 1, component 1) sends: each HEARTBEAT (mode,
armed, custom mode), each LOCAL_POSITION_NED (in the room frame, ENU), PARAM_VALUE answers and
the COMMAND_ACKs addressed to it.  Unsigned: on a signing vehicle it may still watch (heartbeats,
positions and parameter reads are readable without the key, docs/signing.md).
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

import numpy as np

from sitl.mavlink_endpoint import mavutil_v2
from sitl.testing import GCS_COMPONENT_ID, GCS_SYSTEM_ID

mavutil = mavutil_v2()
AUTOPILOT_IDS = (1, 1)  # the SITL's system / component


@dataclass(frozen=True)
class Sample:
    """One HEARTBEAT (``pos_enu_m`` None) or LOCAL_POSITION_NED (with the latest heartbeat's
    mode and arming), stamped with the wall time it arrived."""

    t_wall_s: float
    mode: str
    armed: bool
    custom_mode: int
    pos_enu_m: tuple[float, float, float] | None


class GcsObserver:
    """Watches the autopilot on ``udpout:127.0.0.1:PORT`` as ``(system_id, component_id)``."""

    def __init__(
        self, port: int, system_id: int = GCS_SYSTEM_ID, component_id: int = GCS_COMPONENT_ID
    ) -> None:
        self.system_id = system_id
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=system_id, source_component=component_id
        )
        self.samples: list[Sample] = []
        self.params: dict[str, list[float]] = collections.defaultdict(list)
        self.acks: list[int] = []  # COMMAND_ACK.command of the ACKs addressed to us
        self._mode, self._armed, self._custom_mode = "?", False, 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-observer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:  # so that the SITL adds us as a client
                next_hb = time.monotonic() + 0.5
                self.conn.mav.heartbeat_send(
                    mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavutil.mavlink.MAV_STATE_ACTIVE,
                )  # fmt: skip
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None or (msg.get_srcSystem(), msg.get_srcComponent()) != AUTOPILOT_IDS:
                continue
            t = msg.get_type()
            with self._lock:
                if t == "HEARTBEAT" and msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
                    self._mode = mavutil.mode_string_v10(msg)
                    self._armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                    self._custom_mode = int(msg.custom_mode)
                    self._add(None)
                elif t == "LOCAL_POSITION_NED":  # NED -> ENU: (east, north, up)
                    self._add((float(msg.y), float(msg.x), -float(msg.z)))
                elif t == "PARAM_VALUE":
                    self.params[msg.param_id].append(float(msg.param_value))
                elif t == "COMMAND_ACK" and msg.target_system == self.system_id:
                    self.acks.append(int(msg.command))

    def _add(self, pos_enu_m: tuple[float, float, float] | None) -> None:
        s = Sample(time.time(), self._mode, self._armed, self._custom_mode, pos_enu_m)
        self.samples.append(s)

    def between(self, t0_s: float, t1_s: float = float("inf")) -> list[Sample]:
        """Every sample that arrived in [t0_s, t1_s] (wall time)."""
        with self._lock:
            return [s for s in self.samples if t0_s <= s.t_wall_s <= t1_s]

    def heartbeats(self, t0_s: float = 0.0, t1_s: float = float("inf")) -> list[Sample]:
        return [s for s in self.between(t0_s, t1_s) if s.pos_enu_m is None]

    def positions(self, t0_s: float, t1_s: float = float("inf")) -> np.ndarray:
        """The positions (ENU, m) that arrived in [t0_s, t1_s], one row each."""
        return np.asarray([s.pos_enu_m for s in self.between(t0_s, t1_s) if s.pos_enu_m])

    def last(self) -> Sample:
        with self._lock:
            return self.samples[-1]

    def last_position(self) -> Sample:
        """The latest LOCAL_POSITION_NED sample (the latest sample may be a heartbeat)."""
        with self._lock:
            return next(s for s in reversed(self.samples) if s.pos_enu_m is not None)

    def read_param(self, name: str, timeout_s: float = 3.0) -> float | None:
        """PARAM_REQUEST_READ ``name``; its value, or None if no answer within ``timeout_s``."""
        with self._lock:
            n = len(self.params[name])
        self.conn.mav.param_request_read_send(*AUTOPILOT_IDS, name.encode(), -1)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and len(self.params[name]) == n:
            time.sleep(0.02)
        with self._lock:
            return self.params[name][-1] if len(self.params[name]) > n else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()
