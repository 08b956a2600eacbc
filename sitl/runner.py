"""Clocks and the loops that drive the SITL: real time (optionally sped up) or external lockstep.

The math never reads a clock; this imperative shell does.  ``RealTimeClock`` maps the wall clock to
simulated time (``speedup`` simulated seconds per wall second); ``LockstepClock`` is advanced only
by its owner, so a test or the evaluation harness decides when time moves and a 20 s flight takes
as long as the computation does.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from sitl.errors import SitlError
from sitl.mavlink_endpoint import MavlinkEndpoint


class RealTimeClock:
    """Simulated time = start + speedup * (wall time since start)."""

    def __init__(self, speedup: float = 1.0, start_s: float = 0.0) -> None:
        if not (math.isfinite(speedup) and speedup > 0.0):
            raise SitlError(f"speedup must be a positive number, got {speedup}")
        self.speedup = float(speedup)
        self.start_s = float(start_s)
        self._wall0 = time.monotonic()

    def now_s(self) -> float:
        return self.start_s + (time.monotonic() - self._wall0) * self.speedup


class LockstepClock:
    """Simulated time that moves only when ``advance`` is called."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)

    def now_s(self) -> float:
        return self._t

    def advance(self, dt_s: float) -> float:
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise SitlError(f"lockstep dt_s must be finite and >= 0, got {dt_s}")
        self._t += dt_s
        return self._t


def run_realtime(
    endpoint: MavlinkEndpoint,
    clock: RealTimeClock,
    stop: threading.Event,
    *,
    status: Callable[[str], None] | None = None,
    status_period_wall_s: float = 1.0,
    duration_s: float | None = None,
    tick_wall_s: float = 0.002,
) -> None:
    """Step ``endpoint`` with ``clock`` until ``stop`` is set (or ``duration_s`` simulated seconds).

    Sleeps ``tick_wall_s`` between steps (the socket is polled each step), and calls ``status``
    with a one-line summary every ``status_period_wall_s`` of wall time.
    """
    next_status = time.monotonic()
    t_end = None if duration_s is None else clock.now_s() + duration_s
    while not stop.is_set():
        t = clock.now_s()
        if t_end is not None and t >= t_end:
            t = t_end
        endpoint.step_to(t)
        if status is not None and time.monotonic() >= next_status:
            status(endpoint.status_line())
            next_status += status_period_wall_s
        if t_end is not None and t >= t_end:
            break
        stop.wait(tick_wall_s)


class SitlThread:
    """A real-time SITL on a background thread (tests, demo): ``with SitlThread(ep) as s: ...``."""

    def __init__(self, endpoint: MavlinkEndpoint, speedup: float = 1.0) -> None:
        self.endpoint = endpoint
        self.clock = RealTimeClock(speedup, start_s=endpoint.ap.t_s)
        self.stop_event = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="wary-sitl", daemon=True)

    def _run(self) -> None:
        try:
            run_realtime(self.endpoint, self.clock, self.stop_event)
        except BaseException as exc:  # noqa: BLE001 - reported to the owner
            self.error = exc

    def start(self) -> SitlThread:
        self._thread.start()
        return self

    def stop(self) -> None:
        self.stop_event.set()
        self._thread.join(timeout=5.0)
        self.endpoint.close()

    def __enter__(self) -> SitlThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
