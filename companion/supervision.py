"""Supervision of the daemon's own parts, and the reference's continuity at the setpoint boundary.

Issue 14: a SIGKILL of the pipeline's child process killed the daemon's core thread (a
``ConnectionResetError`` from the pipe), and the streamer flew the last plan to its end blind;
a plan that came in seconds after its start time was sampled at "now" and the reference jumped
0.96 m in one step.  Two pieces answer that:

- :class:`Supervisor`, a thread that runs a list of checks every ``period_s`` (20 ms).  A check
  looks at one part (the core process and its pipe, the daemon's core loop thread, the setpoint
  streamer, the Zenoh session, the flight-log writer) and returns a :class:`Fault` when the part
  is dead or has not shown progress within its deadline (:data:`DEADLINES_S`); a check that
  raises is a fault of its part too.  The first fault of an episode goes to ``on_fault`` (the
  daemon holds at once, then lands or restarts the part, ``docs/daemon.md``), later ones are only
  counted until :meth:`Supervisor.clear`.
- :class:`ReferenceGate`, pure: a new plan may take over the streamed reference only if its
  setpoint at now is within what the reference's kinematic model allows since the last setpoint
  (``speed_mps`` per axis times the time between them): ``p_ref' = v_ref, |v_ref| <= speed``,
  the model the tracking certificate was computed for.  A plan that fails it is late (the
  vehicle has passed its start) and is discarded, never sampled.

Progress is counted, not timed, by the watched parts (:class:`Beat`), so a check is two reads.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

# how long each part may show no progress before it is a stall (seconds).  The core answers a
# tick in < 0.1 s with warm kernels (a replan's forecast + plan: p99 tens of ms); the loop runs
# at 100 Hz, the streamer at 50 Hz; the daemon's log writer flushes every 0.5 s
DEADLINES_S: dict[str, float] = {
    "core_process": 1.0,  # a tick in flight, unanswered
    "core_loop": 1.0,  # (0.5 s was seen once on this loaded machine, on the ground: too tight)
    "streamer": 0.3,  # fifteen setpoint periods at 50 Hz (the largest gap measured: 121 ms)
    "log_writer": 3.0,
}
SUPERVISOR_PERIOD_S = 0.02
# The supervisor itself woke this much later than its period: the whole daemon process was
# stopped (SIGSTOP, a VM or laptop pause), not one of its parts, so every part's silence is that
# pause.  The parts are given PAUSE_GRACE_S to beat again before the stall checks resume (a dead
# part is still found then).  Before, a 1.8 s SIGSTOP of the daemon read as a stalled core loop
# and streamer, and the core restart that followed delayed its report of the autopilot's own
# failsafe by 4.8 s (tests/test_daemon_hostile.py).
PAUSE_S = 0.25
PAUSE_GRACE_S = 0.1
GATE_TOL_M = 1e-6  # rounding of Plan.sample over one step


@dataclass(frozen=True)
class Fault:
    """A part dead or stalled: which (``part``), why (one line), when it was seen (monotonic)."""

    part: str
    cause: str
    seen_mono_s: float


class Beat:
    """A progress counter a watched thread bumps; the supervisor sees whether it moved."""

    def __init__(self) -> None:
        self.count = 0
        self.last_mono_s = time.monotonic()

    def beat(self) -> None:
        self.count += 1
        self.last_mono_s = time.monotonic()

    def silent_for_s(self, now_s: float) -> float:
        return now_s - self.last_mono_s


def woke_late(prev_s: float, now_s: float, period_s: float) -> bool:
    """The supervisor's own wake-up came more than ``PAUSE_S`` after its period: the process
    was paused (see ``PAUSE_S``)."""
    return now_s - prev_s > period_s + PAUSE_S


def stall_fault(part: str, beat: Beat, now_s: float, what: str) -> Fault | None:
    """A Fault when ``beat`` has been silent past ``DEADLINES_S[part]``."""
    silent_s = beat.silent_for_s(now_s)
    deadline_s = DEADLINES_S[part]
    if silent_s <= deadline_s:
        return None
    return Fault(part, f"{what} stalled: no progress for {silent_s:.2f} s (deadline "
                 f"{deadline_s:g} s)", now_s)  # fmt: skip


Check = Callable[[float], "Fault | None"]


@dataclass
class Supervisor:
    """Runs ``checks`` (each ``(part, check(now_mono_s) -> Fault | None)``) on its own thread."""

    checks: Sequence[tuple[str, Check]]
    on_fault: Callable[[Fault], None]
    period_s: float = SUPERVISOR_PERIOD_S
    faults: list[Fault] = field(default_factory=list)
    _active: Fault | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and 0.001 <= self.period_s <= 0.5):
            raise ValueError(f"supervisor period must be in [0.001, 0.5] s, got {self.period_s}")
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="supervisor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    @property
    def active(self) -> Fault | None:
        """The fault being handled (None once the daemon called :meth:`clear`)."""
        return self._active

    def clear(self) -> None:
        """The daemon restarted the part: the next fault is a new episode."""
        with self._lock:
            self._active = None

    def check_once(self, now_s: float) -> Fault | None:
        """Run every check once; the first fault found (raising checks are faults)."""
        for part, check in self.checks:
            try:
                fault = check(now_s)
            except Exception as exc:  # noqa: BLE001 - a check that fails is its part's fault
                fault = Fault(part, f"{part} check failed: {type(exc).__name__}: {exc}", now_s)
            if fault is not None:
                return fault
        return None

    def report(self, fault: Fault) -> None:
        """A fault found by a check or reported by the part itself (the core loop's pipe)."""
        with self._lock:
            self.faults.append(fault)
            del self.faults[:-100]
            if self._active is not None:
                return
            self._active = fault
        log.error("supervisor: %s: %s", fault.part, fault.cause)
        self.on_fault(fault)

    def _loop(self) -> None:
        prev_s = time.monotonic()
        grace_until_s = -math.inf
        while not self._stop.wait(self.period_s):
            now_s = time.monotonic()
            if woke_late(prev_s, now_s, self.period_s):
                grace_until_s = now_s + PAUSE_GRACE_S
                log.warning("supervisor: the daemon was paused %.2f s; the parts get %.1f s to "
                            "show progress again", now_s - prev_s, PAUSE_GRACE_S)  # fmt: skip
            prev_s = now_s
            if self._active is not None or now_s < grace_until_s:
                continue
            fault = self.check_once(now_s)
            if fault is not None:
                try:
                    self.report(fault)
                except Exception:  # the reaction failed: logged, the supervisor goes on
                    log.exception("supervisor: the reaction to %s failed", fault.part)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)


@dataclass
class ReferenceGate:
    """Admits a new plan's setpoint only if the reference could have got there since the last one.

    ``admit(t_s, pos_enu_m)`` for a plan that would take over; ``sent(t_s, pos_enu_m)`` for every
    setpoint produced.  ``speed_mps`` is the reference's per-axis limit (the planner's)."""

    speed_mps: float
    tol_m: float = GATE_TOL_M
    _last: tuple[float, NDArray[np.float64]] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_mps) and self.speed_mps > 0):
            raise ValueError(f"reference speed must be finite and > 0, got {self.speed_mps}")

    def step_excess_m(self, t_s: float, pos_enu_m: NDArray[np.float64]) -> float:
        """How far (per axis, largest) ``pos_enu_m`` at ``t_s`` lies beyond the reachable box
        round the last setpoint; <= 0 is reachable.  0 before the first setpoint."""
        if self._last is None:
            return 0.0
        t0, p0 = self._last
        reach_m = self.speed_mps * max(0.0, t_s - t0) + self.tol_m
        return float(np.max(np.abs(np.asarray(pos_enu_m) - p0))) - reach_m

    def admit(self, t_s: float, pos_enu_m: NDArray[np.float64]) -> bool:
        return self.step_excess_m(t_s, pos_enu_m) <= 0.0

    def sent(self, t_s: float, pos_enu_m: NDArray[np.float64]) -> None:
        self._last = (t_s, np.array(pos_enu_m, dtype=np.float64))

    def forget(self) -> None:
        """Streaming paused or the reference moved to the vehicle (a hold where it is)."""
        self._last = None


__all__ = [
    "DEADLINES_S",
    "PAUSE_S",
    "woke_late",
    "Beat",
    "Fault",
    "ReferenceGate",
    "Supervisor",
    "stall_fault",
]
