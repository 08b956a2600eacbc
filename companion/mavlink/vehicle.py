"""The pieces assembled for the daemon, with the link failsafe of issue 6.

:class:`Vehicle` owns a link, the heartbeat, telemetry, actions and the setpoint streamer, and
applies one policy to the autopilot's heartbeat:

- lost (no heartbeat for ``heartbeat_timeout_s``: 3 s by default, MAVSDK's connection timeout;
  QGroundControl's is 3.5 s; see :mod:`companion.mavlink.heartbeat`): stop streaming, record the
  event, keep listening (a UDP link needs no reconnect: a restarted autopilot is heard again);
- regained: ask the autopilot to hold (the vehicle resumes *in hold*, not in offboard), then resume
  streaming, so the daemon may re-enter offboard once setpoints have flowed for a second.

Heartbeat callbacks run on the link's threads, which must never wait for a COMMAND_ACK (the ACK
arrives on the receive thread); commands triggered by events run on the vehicle's own worker.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

from companion.mavlink.action import Action, CommandError, offboard_flight
from companion.mavlink.heartbeat import HEARTBEAT_TIMEOUT_S, AutopilotInfo, Heartbeat, LinkEvent
from companion.mavlink.link import Link, LinkSettings
from companion.mavlink.offboard import SetpointSource, SetpointStreamer
from companion.mavlink.telemetry import Telemetry


@dataclass(frozen=True)
class VehicleSettings:
    link: LinkSettings = field(default_factory=LinkSettings)
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S  # 3 s: three missed 1 Hz heartbeats
    heartbeat_rate_hz: float = 1.0
    setpoint_rate_hz: float = 50.0
    yaw_ned_rad: float | None = 0.0
    ack_timeout_s: float = 1.0
    connect_timeout_s: float = 30.0
    landed_timeout_s: float = 30.0


@dataclass(frozen=True)
class VehicleEvent:
    """What happened to the link, when (monotonic s), and what the vehicle did about it."""

    t_s: float
    event: str
    detail: str = ""


class Vehicle:
    """Connect, wait for the autopilot, stream setpoints from ``source``; failsafe on link loss.

    ``on_event(VehicleEvent)`` (optional) sees every event, e.g. to log it; it runs on the
    vehicle's worker thread.
    """

    def __init__(
        self,
        settings: VehicleSettings,
        source: SetpointSource,
        on_event: Callable[[VehicleEvent], None] | None = None,
    ) -> None:
        self.settings = settings
        self.events: list[VehicleEvent] = []
        self._on_event = on_event
        self._work: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._worker = threading.Thread(target=self._work_loop, name="vehicle", daemon=True)
        self._worker.start()
        self.link = Link(replace(settings.link, relock_after_s=settings.heartbeat_timeout_s))
        self.telemetry = Telemetry(self.link)
        self.streamer = SetpointStreamer(
            self.link, source, settings.setpoint_rate_hz, settings.yaw_ned_rad
        )
        self.streamer.pause()  # nothing is streamed before there is an autopilot
        self.heartbeat = Heartbeat(
            self.link,
            timeout_s=settings.heartbeat_timeout_s,
            rate_hz=settings.heartbeat_rate_hz,
            on_event=self._on_link_event,
        )
        self.action: Action | None = None

    def _emit(self, event: str, detail: str = "") -> None:
        ev = VehicleEvent(time.monotonic(), event, detail)
        self.events.append(ev)
        if self._on_event is not None:
            self._on_event(ev)

    def _work_loop(self) -> None:
        while True:
            job = self._work.get()
            if job is None:
                return
            try:
                job()
            except Exception as exc:  # noqa: BLE001 - a failed failsafe step is reported, not fatal
                self._emit("error", f"{type(exc).__name__}: {exc}")

    def _on_link_event(self, event: LinkEvent, info: AutopilotInfo | None) -> None:
        # called on link threads: only flip the streamer and queue the rest
        if event is LinkEvent.LOST:
            self.streamer.pause()
            self._work.put(lambda: self._emit("heartbeat_lost", "streaming stopped"))
        elif event is LinkEvent.FIRST:
            self.streamer.resume()
            kind = info.kind.value if info else "?"
            self._work.put(lambda: self._emit("autopilot", f"{kind} heartbeat"))
        elif event is LinkEvent.REGAINED:
            self._work.put(self._regained)

    def _regained(self) -> None:
        self._emit("heartbeat_regained", "holding")
        try:
            self._action().hold()
        except CommandError as exc:
            self._emit("hold_failed", str(exc))
        self.streamer.resume()

    def _action(self) -> Action:
        if self.action is None:
            info = self.heartbeat.info
            if info is None:
                raise CommandError("no autopilot heartbeat yet")
            self.action = Action(self.link, info.kind, self.settings.ack_timeout_s)
        return self.action

    def wait_autopilot(self) -> AutopilotInfo:
        """Block for the autopilot's first heartbeat (``connect_timeout_s``), TimeoutError else."""
        info = self.heartbeat.wait_autopilot(self.settings.connect_timeout_s)
        self._action()
        return info

    @contextmanager
    def flight(self) -> Iterator[Action]:
        """Offboard (or GUIDED) and armed inside; landed and disarmed after (Ctrl-C included)."""
        action = self._action()
        with offboard_flight(
            action,
            self.streamer.streaming_for_s,
            lambda: self.telemetry.wait_landed(self.settings.landed_timeout_s),
        ):
            yield action

    def close(self) -> None:
        self.streamer.close()
        self.heartbeat.close()
        self.telemetry.close()
        self.link.close()
        self._work.put(None)
        self._worker.join(timeout=2.0)
