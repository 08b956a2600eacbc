"""Commands: arm/disarm, flight modes, takeoff, land; each waits for its COMMAND_ACK.

PX4 custom modes (``custom_mode`` of the heartbeat, and DO_SET_MODE's param2/param3):
``custom_mode = (sub_mode << 24) | (main_mode << 16)``; main modes MANUAL 1, ALTCTL 2, POSCTL 3,
AUTO 4, ACRO 5, OFFBOARD 6; AUTO sub modes TAKEOFF 2, LOITER (hold) 3, MISSION 4, RTL 5, LAND 6.
So offboard = 0x00060000, hold = 0x03040000, land = 0x06040000, takeoff = 0x02040000.
ArduPilot Copter uses plain mode numbers: GUIDED 4, LOITER 5, LAND 9, BRAKE 17.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Protocol

from companion.mavlink.heartbeat import AutopilotKind
from companion.mavlink.link import Link, Message, mavlink2


class FlightMode(enum.Enum):
    OFFBOARD = "offboard"
    HOLD = "hold"
    LAND = "land"
    TAKEOFF = "takeoff"


PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_TAKEOFF = 2
PX4_SUB_LOITER = 3
PX4_SUB_LAND = 6

# mode -> (main, sub)
PX4_MODES: dict[FlightMode, tuple[int, int]] = {
    FlightMode.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
    FlightMode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_LOITER),
    FlightMode.LAND: (PX4_MAIN_AUTO, PX4_SUB_LAND),
    FlightMode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
}
ARDUPILOT_COPTER_MODES: dict[FlightMode, int] = {
    FlightMode.OFFBOARD: 4,  # GUIDED takes position/velocity targets like PX4's offboard
    FlightMode.HOLD: 17,  # BRAKE: stop and hold position
    FlightMode.LAND: 9,
    FlightMode.TAKEOFF: 4,  # takeoff is a command in GUIDED
}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's heartbeat ``custom_mode`` for a main/sub mode pair."""
    if not (0 <= main_mode < 256 and 0 <= sub_mode < 256):
        raise ValueError(f"PX4 main/sub modes are bytes, got {main_mode}/{sub_mode}")
    return (sub_mode << 24) | (main_mode << 16)


def px4_mode_of(custom_mode: int) -> FlightMode | None:
    """The :class:`FlightMode` a PX4 heartbeat's ``custom_mode`` is in, None for other modes."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for mode, (m, s) in PX4_MODES.items():
        if m == main and (m == PX4_MAIN_OFFBOARD or s == sub):
            return mode
    return None


def ardupilot_mode_of(custom_mode: int) -> FlightMode | None:
    for mode, number in ARDUPILOT_COPTER_MODES.items():
        if number == custom_mode and mode is not FlightMode.TAKEOFF:
            return mode
    return None


def mode_of(kind: AutopilotKind, custom_mode: int) -> FlightMode | None:
    if kind is AutopilotKind.ARDUPILOT:
        return ardupilot_mode_of(custom_mode)
    return px4_mode_of(custom_mode)


def set_mode_params(kind: AutopilotKind, mode: FlightMode) -> tuple[float, float, float]:
    """DO_SET_MODE param1..3 for this autopilot: (base mode flags, custom main/mode, sub)."""
    flag = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if kind is AutopilotKind.ARDUPILOT:
        return flag, float(ARDUPILOT_COPTER_MODES[mode]), 0.0
    main, sub = PX4_MODES[mode]
    return flag, float(main), float(sub)


class CommandError(RuntimeError):
    """A command the autopilot refused or did not answer."""


class CommandRejected(CommandError):
    def __init__(self, command: int, result: int) -> None:
        name = mavlink2.enums["MAV_CMD"].get(command)
        rname = mavlink2.enums["MAV_RESULT"].get(result)
        super().__init__(
            f"{name.name if name else command} rejected: {rname.name if rname else result}"
        )
        self.command = command
        self.result = result


class CommandTimeout(CommandError):
    pass


ACCEPTED = (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_IN_PROGRESS)


class CommandWatch(Protocol):
    """Told what is being commanded (``companion.mavlink.authority.Authority``), so that a change
    nobody here commanded can be told from ours."""

    def begin(self, what: str, value: object) -> None: ...

    def end(self, what: str, accepted: bool | None) -> None: ...


@dataclass
class Action:
    """Vehicle commands over a link to an autopilot of a known kind (from its heartbeat)."""

    link: Link
    kind: AutopilotKind = AutopilotKind.PX4
    ack_timeout_s: float = 1.0
    retries: int = 3
    watch: CommandWatch | None = None  # told of every arm, disarm and mode command

    def __post_init__(self) -> None:
        self._lock = threading.Lock()  # one command in flight at a time

    def _watched(self, what: str, value: object, command: int, *params: float) -> None:
        """``command_long``, with the watch told before it is sent and of its outcome."""
        if self.watch is None:
            self.command_long(command, *params)
            return
        self.watch.begin(what, value)
        accepted: bool | None = None  # no answer (or an error here): it may or may not have acted
        try:
            self.command_long(command, *params)
            accepted = True
        except CommandRejected:
            accepted = False
            raise
        finally:
            self.watch.end(what, accepted)

    def command_long(self, command: int, *params: float) -> int:
        """Send COMMAND_LONG (up to 7 params) and wait for its ACK; retry on silence.

        Returns the MAV_RESULT (ACCEPTED or IN_PROGRESS); raises CommandRejected / CommandTimeout.
        """
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        with self._lock:
            for confirmation in range(self.retries):
                acks: list[Message] = []
                got = threading.Event()

                def on_ack(msg: Message, acks: list[Message] = acks, got: threading.Event = got):
                    if msg.command == command and not got.is_set():
                        acks.append(msg)
                        got.set()

                self.link.subscribe("COMMAND_ACK", on_ack)
                try:
                    self.link.send(
                        "command_long",
                        self.link.target_system,
                        self.link.target_component,
                        command,
                        confirmation,
                        *p,
                    )
                    got.wait(self.ack_timeout_s)
                finally:
                    self.link.unsubscribe("COMMAND_ACK", on_ack)
                if acks:
                    result = int(acks[0].result)
                    if result not in ACCEPTED:
                        raise CommandRejected(command, result)
                    return result
        raise CommandTimeout(
            f"no COMMAND_ACK for command {command} after {self.retries} tries "
            f"of {self.ack_timeout_s:g} s on {self.link.settings.url}"
        )

    def arm(self) -> None:
        self._watched("armed", True, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def disarm(self, force: bool = False) -> None:
        self._watched("armed", False, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0,
                      21196.0 if force else 0.0)  # fmt: skip

    def set_mode(self, mode: FlightMode) -> None:
        self._watched("mode", mode, mavlink2.MAV_CMD_DO_SET_MODE, *set_mode_params(self.kind, mode))

    def hold(self) -> None:
        self.set_mode(FlightMode.HOLD)

    def start_offboard(self) -> None:
        """PX4 OFFBOARD or ArduPilot GUIDED.  PX4 needs setpoints flowing for >= 1 s first."""
        self.set_mode(FlightMode.OFFBOARD)

    def takeoff(self, altitude_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF.  param7 is the altitude: relative for ArduPilot; PX4 reads it
        as AMSL and climbs to its takeoff altitude when it is NaN, so NaN is sent to PX4."""
        alt = altitude_m if self.kind is AutopilotKind.ARDUPILOT else float("nan")
        self.command_long(
            mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), alt
        )

    def land(self) -> None:
        """Land where the vehicle is (PX4 AUTO.LAND / ArduPilot LAND)."""
        self.set_mode(FlightMode.LAND)


@contextmanager
def offboard_flight(
    action: Action,
    streaming_for_s: Callable[[], float],
    wait_landed: Callable[[], object] | None = None,
    min_stream_s: float = 1.0,
    stream_timeout_s: float = 5.0,
) -> Iterator[Action]:
    """cflib-style: ``with offboard_flight(action, streamer.streaming_for_s): ...`` flies.

    On entry: waits until setpoints have streamed for ``min_stream_s`` (PX4 rejects offboard
    otherwise), switches to offboard (GUIDED), arms.  On exit, normal or by exception (Ctrl-C
    included): lands, then, only once ``wait_landed()`` has returned true, disarms (a refused
    disarm is ignored: PX4 disarms by itself after landing).  It never disarms a vehicle that has
    not reported landing: without ``wait_landed``, or when it times out, disarming is left to the
    autopilot, and a timeout is raised as CommandError (unless another exception is already on its
    way out).  If the land command itself fails, that error propagates and nothing is disarmed.
    """
    deadline = time.monotonic() + stream_timeout_s
    while streaming_for_s() < min_stream_s:
        if time.monotonic() > deadline:
            raise CommandError(f"setpoints did not stream for {min_stream_s:g} s before offboard")
        time.sleep(0.02)
    action.start_offboard()
    action.arm()
    leaving_normally = False
    try:
        yield action
        leaving_normally = True
    finally:
        action.land()
        if wait_landed is not None:
            if wait_landed():
                try:
                    action.disarm()
                except CommandError:
                    pass
            elif leaving_normally:
                raise CommandError(
                    "the vehicle did not report landing; left armed to the autopilot"
                )
