"""Heartbeats: ours out at 1 Hz as an onboard computer, the autopilot's in, and loss detection.

:class:`HeartbeatWatch` is the pure part (time passed in): it says whether the autopilot is
alive, and reports the moments it was lost and regained.  :class:`Heartbeat` is the shell: it
sends our heartbeat on its own thread and feeds the watch from the link.

The loss timeout, :data:`HEARTBEAT_TIMEOUT_S` = 3.0 s: autopilots (PX4, ArduPilot, ``wary sitl``)
send HEARTBEAT at 1 Hz, so 3 s is three missed heartbeats, where 1.5 s (the default before) was a
single one more than 0.5 s late, which a loaded companion computer produced in the soak
(docs/bench.md) at the price of a stopped setpoint stream and a resume.  The common clients
agree: MAVSDK's ``SystemImpl::HEARTBEAT_TIMEOUT_S = 3.0`` (src/mavsdk/core/system_impl.h, the
connection's timeout), QGroundControl's ``_heartbeatMaxElpasedMSecs = 3500`` checked once a
second (src/Vehicle/VehicleLinkManager.h), and the MAVLink heartbeat protocol says links at 1 Hz
typically count a system lost after four or five missed heartbeats
(https://mavlink.io/en/services/heartbeat.html).  The outage the daemon notices later is covered
by the autopilot's own offboard-loss failsafe (PX4 ``COM_OF_LOSS_T``, 1 s): it holds without us.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from companion.mavlink.link import Link, Message, mavlink2
from companion.mavlink.peer import is_autopilot_heartbeat

HEARTBEAT_TIMEOUT_S = 3.0  # no autopilot heartbeat this long = link lost (module docstring)


class AutopilotKind(enum.Enum):
    """Which flight stack sent a heartbeat (its ``autopilot`` field)."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    OTHER = "other"


def autopilot_kind(autopilot_field: int) -> AutopilotKind:
    if autopilot_field == mavlink2.MAV_AUTOPILOT_PX4:
        return AutopilotKind.PX4
    if autopilot_field == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return AutopilotKind.ARDUPILOT
    return AutopilotKind.OTHER


@dataclass(frozen=True)
class AutopilotInfo:
    """What one autopilot heartbeat says."""

    system_id: int
    component_id: int
    kind: AutopilotKind
    vehicle_type: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)


def parse_heartbeat(msg: Message) -> AutopilotInfo:
    return AutopilotInfo(
        system_id=msg.get_srcSystem(),
        component_id=msg.get_srcComponent(),
        kind=autopilot_kind(msg.autopilot),
        vehicle_type=msg.type,
        base_mode=msg.base_mode,
        custom_mode=msg.custom_mode,
        system_status=msg.system_status,
    )


class LinkEvent(enum.Enum):
    LOST = "lost"
    REGAINED = "regained"
    FIRST = "first"


@dataclass
class HeartbeatWatch:
    """Alive = an autopilot heartbeat within ``timeout_s`` of now.  Pure: time passed in.

    :meth:`beat` records a heartbeat; :meth:`check` returns LOST once when the timeout passes, and
    :meth:`beat` returns FIRST/REGAINED on the first heartbeat / the first after a loss.
    """

    timeout_s: float = HEARTBEAT_TIMEOUT_S
    last_beat_s: float | None = None
    alive: bool = False
    losses: int = 0

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise ValueError(f"heartbeat timeout must be > 0 s, got {self.timeout_s}")

    def beat(self, now_s: float) -> LinkEvent | None:
        first = self.last_beat_s is None
        was_alive = self.alive
        self.last_beat_s = now_s
        self.alive = True
        if first:
            return LinkEvent.FIRST
        return None if was_alive else LinkEvent.REGAINED

    def check(self, now_s: float) -> LinkEvent | None:
        if (
            self.alive
            and self.last_beat_s is not None
            and now_s - self.last_beat_s > self.timeout_s
        ):
            self.alive = False
            self.losses += 1
            return LinkEvent.LOST
        return None


class Heartbeat:
    """Sends our heartbeat at ``rate_hz`` and watches the autopilot's.

    ``on_event(event, info)`` is called (on the heartbeat thread for LOST, on the receive thread
    for FIRST/REGAINED) when the autopilot appears, is lost, or comes back.  ``info`` is the
    latest :class:`AutopilotInfo` (None before the first).  The link's target ids follow the
    autopilot that beats.
    """

    def __init__(
        self,
        link: Link,
        timeout_s: float = HEARTBEAT_TIMEOUT_S,
        rate_hz: float = 1.0,
        on_event: Callable[[LinkEvent, AutopilotInfo | None], None] | None = None,
        system_status: int = mavlink2.MAV_STATE_ACTIVE,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"heartbeat rate must be > 0 Hz, got {rate_hz}")
        self._link = link
        self._period_s = 1.0 / rate_hz
        self._on_event = on_event
        self._lock = threading.Lock()
        self.watch = HeartbeatWatch(timeout_s)
        self.info: AutopilotInfo | None = None
        self.system_status = system_status
        self.sent = 0
        self.handler_errors = 0
        self.last_error: BaseException | None = None
        self._first = threading.Event()
        self._stop = threading.Event()
        link.subscribe("HEARTBEAT", self._on_heartbeat)
        self._thread = threading.Thread(target=self._loop, name="mavlink-heartbeat", daemon=True)
        self._thread.start()

    @property
    def alive(self) -> bool:
        with self._lock:
            return self.watch.alive

    def wait_autopilot(self, timeout_s: float) -> AutopilotInfo:
        """Block until the autopilot's first heartbeat; TimeoutError naming the link otherwise."""
        if not self._first.wait(timeout_s) or self.info is None:
            raise TimeoutError(
                f"no autopilot heartbeat on {self._link.settings.url} within {timeout_s:g} s"
            )
        return self.info

    def _on_heartbeat(self, msg: Message) -> None:
        if not is_autopilot_heartbeat(msg):
            return
        info = parse_heartbeat(msg)
        with self._lock:
            self.info = info
            event = self.watch.beat(time.monotonic())
        self._link.target_system = info.system_id
        self._link.target_component = info.component_id
        self._first.set()
        if event is not None:
            self._notify(event, info)

    def _notify(self, event: LinkEvent, info: AutopilotInfo | None) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(event, info)
        except Exception as exc:  # noqa: BLE001 - a bad handler must not stop our heartbeat
            self.handler_errors += 1
            self.last_error = exc

    def _send(self) -> None:
        self._link.send(
            "heartbeat",
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink2.MAV_AUTOPILOT_INVALID,
            0,
            0,
            self.system_status,
        )
        self.sent += 1

    def _loop(self) -> None:
        # beat every period; check for loss every 0.1 s so LOST is reported promptly
        next_s = time.monotonic()
        while not self._stop.is_set():
            now_s = time.monotonic()
            if now_s >= next_s:
                self._send()
                # after a stall, beat again one period from now rather than in a burst
                next_s = max(next_s + self._period_s, now_s)
            with self._lock:
                event = self.watch.check(now_s)
                info = self.info
            if event is not None:
                self._notify(event, info)
            self._stop.wait(min(0.1, max(0.0, next_s - time.monotonic())))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._link.unsubscribe("HEARTBEAT", self._on_heartbeat)
