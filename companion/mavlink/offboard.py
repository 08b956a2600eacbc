"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED position + velocity, streamed at a steady rate.

The room frame is ENU; MAVLink's local frame is NED.  The only conversion is
:func:`frames.enu_to_ned`.  The streamer runs on its own thread, pulls the latest setpoint from a
callable (which must only read: the planner writes it elsewhere) and never waits on anything but
its own clock, so a slow forecast or plan cannot stall it.  It measures the gaps between sends.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from companion.mavlink.link import Link, mavlink2
from frames import enu_to_ned

# POSITION_TARGET_TYPEMASK bits: ignore accelerations (0x040|0x080|0x100) and yaw rate (0x800);
# use position, velocity and yaw.  0x400 additionally ignores yaw.
TYPE_MASK_POS_VEL_YAW = 0x9C0
TYPE_MASK_POS_VEL = 0xDC0

Setpoint = tuple[ArrayLike, ArrayLike]  # (pos_enu_m, vel_enu_mps)
SetpointSource = Callable[[], Setpoint | None]


@dataclass(frozen=True)
class SetpointFields:
    """The fields of one SET_POSITION_TARGET_LOCAL_NED (NED, metres, m/s, rad)."""

    type_mask: int
    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]
    yaw_ned_rad: float


def setpoint_fields(
    pos_enu_m: ArrayLike, vel_enu_mps: ArrayLike, yaw_ned_rad: float | None = 0.0
) -> SetpointFields:
    """Room-frame position/velocity -> the message's NED fields; non-finite input is refused.

    ``yaw_ned_rad`` None ignores yaw (mask 0xDC0), else it is sent (mask 0x9C0; 0 = north).
    """
    p = enu_to_ned(pos_enu_m)
    v = enu_to_ned(vel_enu_mps)
    if p.shape != (3,) or v.shape != (3,):
        raise ValueError(f"setpoint needs 3-vectors, got {p.shape} and {v.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise ValueError(f"setpoint must be finite: pos {p!r}, vel {v!r} (NED)")
    if yaw_ned_rad is not None and not math.isfinite(yaw_ned_rad):
        raise ValueError(f"yaw must be finite, got {yaw_ned_rad}")
    mask = TYPE_MASK_POS_VEL if yaw_ned_rad is None else TYPE_MASK_POS_VEL_YAW
    return SetpointFields(
        mask,
        (float(p[0]), float(p[1]), float(p[2])),
        (float(v[0]), float(v[1]), float(v[2])),
        0.0 if yaw_ned_rad is None else float(yaw_ned_rad),
    )


def send_setpoint(link: Link, f: SetpointFields) -> None:
    link.send(
        "set_position_target_local_ned",
        link.time_boot_ms(),
        link.target_system,
        link.target_component,
        mavlink2.MAV_FRAME_LOCAL_NED,
        f.type_mask,
        *f.pos_ned_m,
        *f.vel_ned_mps,
        0.0,
        0.0,
        0.0,
        f.yaw_ned_rad,
        0.0,
    )


class GapStats:
    """Intervals between consecutive sends (seconds), kept in a ring of the last ``keep``."""

    def __init__(self, keep: int = 200_000) -> None:
        # written now (np.full, not np.zeros): the ring is resident from the start instead of
        # growing the process's memory page by page through its first hour at 50 Hz
        self._gaps = np.full(keep, 0.0)
        self._n = 0
        self._lock = threading.Lock()
        self.max_s = 0.0

    def add(self, gap_s: float) -> None:
        with self._lock:
            self._gaps[self._n % len(self._gaps)] = gap_s
            self._n += 1
            self.max_s = max(self.max_s, gap_s)

    def summary(self) -> dict[str, float]:
        """count, max_ms, p50_ms, p99_ms, p999_ms (of the kept gaps; max over all)."""
        with self._lock:
            g = self._gaps[: min(self._n, len(self._gaps))].copy()
            n, max_s = self._n, self.max_s
        if n == 0:
            return {"count": 0, "max_ms": 0.0, "p50_ms": 0.0, "p99_ms": 0.0, "p999_ms": 0.0}
        p50, p99, p999 = np.percentile(g, [50, 99, 99.9]) * 1000.0
        return {
            "count": float(n),
            "max_ms": max_s * 1000.0,
            "p50_ms": float(p50),
            "p99_ms": float(p99),
            "p999_ms": float(p999),
        }


class SetpointStreamer:
    """Streams the latest setpoint at ``rate_hz`` (50 Hz default) on its own thread.

    Each tick it calls ``source()`` -> ``(pos_enu_m, vel_enu_mps)`` or None (None or an error:
    repeat the last good setpoint; nothing is sent until there is one).  ``pause()`` stops
    sending (heartbeat lost) without ending the thread; ``resume()`` restarts.  ``gaps`` measures
    the intervals between sends while streaming (a pause ends the current run of gaps).
    """

    def __init__(
        self,
        link: Link,
        source: SetpointSource,
        rate_hz: float = 50.0,
        yaw_ned_rad: float | None = 0.0,
    ) -> None:
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 1000.0):
            raise ValueError(f"setpoint rate must be in [1, 1000] Hz, got {rate_hz}")
        self._link = link
        self._source = source
        self._period_s = 1.0 / rate_hz
        self._yaw = yaw_ned_rad
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._tick_lock = threading.Lock()
        self._last: SetpointFields | None = None
        self._last_send_s: float | None = None
        self.gaps = GapStats()
        self.sent = 0
        self.source_errors = 0
        self.send_errors = 0
        self.last_error: BaseException | None = None
        self.first_sent_s: float | None = None
        self._thread = threading.Thread(target=self._loop, name="setpoint-streamer", daemon=True)
        self._thread.start()

    @property
    def last_setpoint(self) -> SetpointFields | None:
        return self._last

    @property
    def alive(self) -> bool:
        """The streaming thread is running (the daemon's supervisor watches it)."""
        return self._thread.is_alive()

    @property
    def paused(self) -> bool:
        return self._paused.is_set()

    def retire(self) -> None:
        """Stop for good without waiting (a stalled thread may never return): a replacement
        streamer takes over; this one sends nothing after the tick it may be stuck in."""
        self._paused.set()
        self._stop.set()

    def streaming_for_s(self) -> float:
        """How long setpoints have been flowing without a pause (0 if not)."""
        if self.first_sent_s is None or self._paused.is_set():
            return 0.0
        return time.monotonic() - self.first_sent_s

    def pause(self) -> None:
        """Stop sending; when this returns no further setpoint goes out until resume()."""
        with self._tick_lock:  # waits for a tick in flight, so none is sent after we return
            self._paused.set()
            self._last_send_s = None
            self.first_sent_s = None

    def resume(self) -> None:
        self._paused.clear()

    def _tick(self) -> None:
        try:
            sp = self._source()
            if sp is not None:
                self._last = setpoint_fields(sp[0], sp[1], self._yaw)
        except Exception as exc:  # noqa: BLE001 - a bad source repeats the last setpoint
            self.source_errors += 1
            self.last_error = exc
        if self._last is None:
            return
        try:
            send_setpoint(self._link, self._last)
        except Exception as exc:  # noqa: BLE001 - e.g. the link reopening: try again next tick
            self.send_errors += 1
            self.last_error = exc
            return
        now_s = time.monotonic()
        if self._last_send_s is not None:
            self.gaps.add(now_s - self._last_send_s)
        else:
            self.first_sent_s = now_s
        self._last_send_s = now_s
        self.sent += 1

    def _loop(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            with self._tick_lock:
                if not self._paused.is_set():
                    self._tick()
            next_s += self._period_s
            delay_s = next_s - time.monotonic()
            if delay_s < -self._period_s:  # starved by the OS: resync, do not burst
                next_s = time.monotonic()
                delay_s = 0.0
            if delay_s > 0:
                self._stop.wait(delay_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def latest_setpoint_cell() -> tuple[Callable[[Setpoint], None], SetpointSource]:
    """A (put, get) pair sharing one slot: the planner puts, the streamer gets the latest.

    Assigning a Python reference is atomic, so neither side ever waits for the other.
    """
    slot: list[Setpoint | None] = [None]

    def put(sp: Setpoint) -> None:
        slot[0] = (np.array(sp[0], dtype=float), np.array(sp[1], dtype=float))

    def get() -> Setpoint | None:
        return slot[0]

    return put, get


__all__ = [
    "GapStats",
    "SetpointFields",
    "SetpointStreamer",
    "TYPE_MASK_POS_VEL",
    "TYPE_MASK_POS_VEL_YAW",
    "latest_setpoint_cell",
    "send_setpoint",
    "setpoint_fields",
]
