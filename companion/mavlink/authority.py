"""Who commands the vehicle: a disarm, a mode change or a failsafe the companion did not command.

Any process that can command the autopilot (a ground station with the key, a pilot's switch, the
autopilot's own failsafe, or, on an unsigned link, anyone) can disarm it or change its mode.  The
daemon used to notice none of it and stayed in its mission phase (issue 14).  This piece watches
the autopilot's HEARTBEAT (armed flag, custom mode, system status) against what the companion
itself commanded:

- :class:`Commanded` is the pure part (time passed in).  The companion says what it commands
  (:meth:`Commanded.begin`, then :meth:`Commanded.end` with the command's outcome); during a
  command and ``grace_s`` after it either the old or the new value may show (the heartbeat is
  1 Hz and may be in flight).  Outside that, a heartbeat showing another arming state or another
  mode than the one commanded is an :class:`Override`, reported once; then nothing more is watched
  until the companion commands again.
- Taking control (offboard/GUIDED commanded while armed) also watches the arming state: the
  companion expects an armed vehicle in its hands to stay armed.  A commanded LAND stops
  watching it (autopilots disarm by themselves after landing).  A lost link forgets everything
  (:meth:`Commanded.forget`): the autopilot's failsafe for a lost companion is the daemon's own
  business (docs/daemon.md, Failsafes), not an override.
- :class:`Authority` is the shell: it subscribes to the link's heartbeats, feeds the pure part, and
  calls ``on_override`` (on the receive thread: flags only) when one is found.  The
  :class:`companion.mavlink.action.Action` that sends commands tells it what it commands.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from companion.mavlink.action import FlightMode, mode_of
from companion.mavlink.heartbeat import parse_heartbeat
from companion.mavlink.link import Link, Message, mavlink2
from companion.mavlink.peer import is_autopilot_heartbeat

GRACE_S = 2.5  # a 1 Hz heartbeat in flight, one lost, and transit: the old state may still show
FAILSAFE_STATES = (mavlink2.MAV_STATE_CRITICAL, mavlink2.MAV_STATE_EMERGENCY)
WATCHED = ("armed", "mode")


@dataclass(frozen=True)
class Override:
    """What changed without the companion's command, and when (monotonic s)."""

    t_s: float
    what: str  # "disarm", "arm", "mode", or "failsafe" (a mode change in a critical state)
    expected: str
    observed: str

    def describe(self) -> str:
        if self.what in ("disarm", "arm"):
            return f"the vehicle was {self.what}ed without a command from the companion"
        if self.what == "failsafe":
            return (f"the autopilot's failsafe changed the mode to {self.observed} "
                    f"(commanded: {self.expected})")  # fmt: skip
        return (
            f"the vehicle's mode changed to {self.observed} (commanded: {self.expected}) "
            "without a command from the companion"
        )


@dataclass
class _Pending:
    old: object
    new: object
    deadline_s: float  # math.inf while the command is in flight


@dataclass
class Commanded:
    """What the companion commanded, against what the heartbeat shows (module docstring)."""

    grace_s: float = GRACE_S
    expected: dict[str, object] = field(default_factory=dict)  # "armed": bool, "mode": FlightMode
    pending: dict[str, _Pending] = field(default_factory=dict)
    observed: dict[str, object] = field(default_factory=dict)
    overrides: int = 0

    def __post_init__(self) -> None:
        if not self.grace_s > 0:
            raise ValueError(f"grace_s must be > 0 s, got {self.grace_s}")

    def begin(self, what: str, value: object) -> None:
        """The companion is sending a command that sets ``what`` ("armed" or "mode") to value."""
        if what not in WATCHED:
            raise ValueError(f"unknown watched state {what!r}; expected one of {WATCHED}")
        self.pending[what] = _Pending(self.expected.get(what), value, float("inf"))

    def end(self, what: str, accepted: bool | None, now_s: float) -> None:
        """The command's outcome: accepted, the new value is expected (after ``grace_s``);
        refused, the old one still is; unknown (no answer), ``what`` is no longer watched."""
        p = self.pending.pop(what, None)
        if p is None or accepted is False:
            return
        if accepted is None:
            self.expected.pop(what, None)
            return
        self.pending[what] = p
        p.deadline_s = now_s + self.grace_s
        self.expected[what] = p.new
        if what == "mode" and p.new is FlightMode.LAND:
            self.expected.pop("armed", None)  # it disarms by itself once landed
        elif what == "mode" and p.new is FlightMode.OFFBOARD and self.observed.get("armed"):
            self.expected.setdefault("armed", True)  # control taken of an armed vehicle

    def forget(self) -> None:
        """Watch nothing until the next command (link lost, or the mission handed back)."""
        self.expected.clear()
        self.pending.clear()

    def observe(
        self, armed: bool, mode: FlightMode | None, system_status: int, now_s: float
    ) -> Override | None:
        """One autopilot heartbeat; an :class:`Override` (once) if it shows what was not
        commanded."""
        self.observed.update(armed=armed, mode=mode)
        for what, value in (("armed", armed), ("mode", mode)):
            if what not in self.expected or self._allowed(what, value, now_s):
                continue
            want = self.expected[what]
            self.forget()
            self.overrides += 1
            if what == "armed":
                kind = "disarm" if want else "arm"
            else:
                kind = "failsafe" if system_status in FAILSAFE_STATES else "mode"
            return Override(now_s, kind, _name(want), _name(value))
        return None

    def _allowed(self, what: str, value: object, now_s: float) -> bool:
        if value == self.expected[what]:
            return True
        p = self.pending.get(what)
        if p is None:
            return False
        if now_s > p.deadline_s:
            del self.pending[what]
            return False
        return value in (p.old, p.new)


def _name(value: object) -> str:
    if isinstance(value, bool):
        return "armed" if value else "disarmed"
    if isinstance(value, FlightMode):
        return value.value
    return "another mode" if value is None else str(value)


class Authority:
    """The shell round :class:`Commanded`: the link's autopilot heartbeats in, overrides out."""

    def __init__(
        self,
        link: Link,
        on_override: Callable[[Override], None] | None = None,
        grace_s: float = GRACE_S,
    ) -> None:
        self._link = link
        self._on_override = on_override
        self._lock = threading.Lock()
        self.commanded = Commanded(grace_s)
        self.last: Override | None = None
        link.subscribe("HEARTBEAT", self._on_heartbeat)

    def begin(self, what: str, value: object) -> None:
        with self._lock:
            self.commanded.begin(what, value)

    def end(self, what: str, accepted: bool | None) -> None:
        with self._lock:
            self.commanded.end(what, accepted, time.monotonic())

    def forget(self) -> None:
        with self._lock:
            self.commanded.forget()

    def _on_heartbeat(self, msg: Message) -> None:
        if not is_autopilot_heartbeat(msg):
            return
        info = parse_heartbeat(msg)
        mode = mode_of(info.kind, info.custom_mode)
        with self._lock:
            found = self.commanded.observe(info.armed, mode, info.system_status, time.monotonic())
            if found is not None:
                self.last = found
        if found is not None and self._on_override is not None:
            self._on_override(found)

    def close(self) -> None:
        self._link.unsubscribe("HEARTBEAT", self._on_heartbeat)
