"""Ask the autopilot for the messages the companion reads, and keep asking until they come.

PX4 streams LOCAL_POSITION_NED and EXTENDED_SYS_STATE on an onboard link by itself; ArduPilot
streams only what a client asks for (MAV_CMD_SET_MESSAGE_INTERVAL, or its SRx_ stream rates), and
sends LOCAL_POSITION_NED only once its EKF has a position (GPS lock or external navigation: about
42 s after boot in its SITL), whatever was asked.  So one request is not enough: a
:class:`StreamRequester` sends SET_MESSAGE_INTERVAL for each message not seen yet every
``retry_s`` (a required message is asked for at once, seen or not, which sets its rate; an
optional one only if it has not come by itself within ``retry_s``, so an autopilot that streams
it keeps its own rate), and
:func:`wait_streams` waits until each has arrived, or raises :class:`StreamTimeout` naming the
messages that never came and what the autopilot answered to the requests.

Nothing here waits for a COMMAND_ACK (the requests are fire-and-forget; ACKs are only counted),
so a peer that never answers costs no more than the timeout.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from companion.mavlink.link import Link, Message, mavlink2

SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
RETRY_S = 1.0  # between requests for a message not seen yet
EXTENDED_SYS_STATE_RATE_HZ = 2.0  # the landed state (PX4's and our SITL's default rate)


@dataclass(frozen=True)
class StreamRequest:
    """One message the companion needs, at the rate it needs it."""

    name: str  # the MAVLink message name, e.g. "LOCAL_POSITION_NED"
    rate_hz: float
    required: bool = True  # wait_streams waits for it (else it is only asked for)

    def __post_init__(self) -> None:
        if not hasattr(mavlink2, f"MAVLINK_MSG_ID_{self.name}"):
            raise ValueError(f"unknown MAVLink message {self.name!r}")
        if not (math.isfinite(self.rate_hz) and 0.1 <= self.rate_hz <= 1000.0):
            raise ValueError(
                f"{self.name}: stream rate must be in [0.1, 1000] Hz, got {self.rate_hz}"
            )

    @property
    def msg_id(self) -> int:
        return int(getattr(mavlink2, f"MAVLINK_MSG_ID_{self.name}"))

    @property
    def interval_us(self) -> float:
        return 1e6 / self.rate_hz


def companion_streams(telemetry_rate_hz: float) -> tuple[StreamRequest, ...]:
    """What the daemon reads: positions at ``telemetry_rate_hz`` (required: nothing flies
    without them), the landed state at 2 Hz (asked for; without it the daemon takes a vehicle
    below 0.1 m as landed)."""
    return (
        StreamRequest("LOCAL_POSITION_NED", telemetry_rate_hz),
        StreamRequest("EXTENDED_SYS_STATE", EXTENDED_SYS_STATE_RATE_HZ, required=False),
    )


class StreamTimeout(TimeoutError):
    """A requested message never arrived."""


class StreamRequester:
    """Sends SET_MESSAGE_INTERVAL for ``requests`` on ``link``; sees which messages arrive."""

    def __init__(
        self, link: Link, requests: Sequence[StreamRequest], retry_s: float = RETRY_S
    ) -> None:
        if not (math.isfinite(retry_s) and retry_s > 0):
            raise ValueError(f"retry period must be > 0 s, got {retry_s}")
        self._link = link
        self._requests = tuple(requests)
        self._retry_s = retry_s
        self._lock = threading.Lock()
        self._seen: set[str] = set()
        later_s = time.monotonic() + retry_s
        self._next_s = {r.name: 0.0 if r.required else later_s for r in self._requests}
        self.sent: dict[str, int] = {r.name: 0 for r in self._requests}
        self.acks: dict[str, int] = {}  # MAV_RESULT name -> count, for SET_MESSAGE_INTERVAL
        for r in self._requests:
            link.subscribe(r.name, self._on_message)
        link.subscribe("COMMAND_ACK", self._on_ack)

    def _on_message(self, msg: Message) -> None:
        with self._lock:
            self._seen.add(msg.get_type())

    def _on_ack(self, msg: Message) -> None:
        if int(msg.command) != SET_MESSAGE_INTERVAL:
            return
        entry = mavlink2.enums["MAV_RESULT"].get(int(msg.result))
        name = entry.name if entry is not None else str(int(msg.result))
        with self._lock:
            self.acks[name] = self.acks.get(name, 0) + 1

    def missing(self, required_only: bool = False) -> list[str]:
        with self._lock:
            return [
                r.name
                for r in self._requests
                if r.name not in self._seen and (r.required or not required_only)
            ]

    def poll(self, now_s: float | None = None) -> bool:
        """Send the requests that are due; True once every required message has arrived and
        every optional one has arrived or been asked for."""
        now_s = time.monotonic() if now_s is None else now_s
        missing = self.missing()
        for r in self._requests:
            first = r.required and self.sent[r.name] == 0
            if not (first or (r.name in missing and now_s >= self._next_s[r.name])):
                continue
            self._send(r)
            self._next_s[r.name] = now_s + self._retry_s
        unasked = [n for n in self.missing() if self.sent[n] == 0]
        return not self.missing(required_only=True) and not unasked

    def _send(self, r: StreamRequest) -> None:
        self._link.send(
            "command_long",
            self._link.target_system,
            self._link.target_component,
            SET_MESSAGE_INTERVAL,
            0,
            float(r.msg_id),
            r.interval_us,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )
        self.sent[r.name] += 1

    def describe_missing(self, waited_s: float) -> str:
        """One line: which messages never came, how often they were asked for, the answers."""
        missing = self.missing(required_only=True)
        asks = ", ".join(f"{n} {self.sent[n]} times" for n in missing)
        with self._lock:
            answers = ", ".join(f"{k} x{v}" for k, v in sorted(self.acks.items())) or "none"
        return (
            f"no {' or '.join(missing)} from the autopilot within {waited_s:g} s: asked with "
            f"SET_MESSAGE_INTERVAL ({asks}, every {self._retry_s:g} s); answers: {answers} "
            "(ArduPilot sends LOCAL_POSITION_NED only once its EKF has a position: GPS lock or "
            "external navigation)"
        )

    def close(self) -> None:
        for r in self._requests:
            self._link.unsubscribe(r.name, self._on_message)
        self._link.unsubscribe("COMMAND_ACK", self._on_ack)


def wait_streams(
    requester: StreamRequester,
    timeout_s: float,
    check: Callable[[], None] = lambda: None,
    tick_s: float = 0.02,
) -> float:
    """Poll ``requester`` until every required message arrived; returns the seconds it took.

    ``check()`` runs every tick (it may raise, e.g. the daemon's stop request); after
    ``timeout_s`` :class:`StreamTimeout` is raised with :meth:`StreamRequester.describe_missing`.
    """
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"stream timeout must be > 0 s, got {timeout_s}")
    t0 = time.monotonic()
    while not requester.poll():
        check()
        if time.monotonic() - t0 > timeout_s:
            raise StreamTimeout(requester.describe_missing(timeout_s))
        time.sleep(tick_s)
    return time.monotonic() - t0


__all__ = [
    "StreamRequest",
    "StreamRequester",
    "StreamTimeout",
    "companion_streams",
    "wait_streams",
]
