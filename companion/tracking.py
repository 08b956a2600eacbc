"""Matching the vehicle's measured position (telemetry) to the reference it was tracking then.

FaSTrack's certificate (docs/calibration.md) bounds the tracking error |p(t) - p_ref(t)| per axis
by E = ``bound_m`` while the disturbance stays within its calibrated bound.  On a real flight the
daemon learns p(t) from LOCAL_POSITION_NED and p_ref from what its own streamer sent; this module
pairs the two (pure: times are passed in, nothing reads a clock):

- :class:`BootClock` maps the autopilot's ``time_boot_ms`` to the receiver's monotonic clock.
  A sample stamped ``b`` (s) that arrives at ``rx`` has ``rx - b = offset + transit`` with
  transit >= 0, so ``offset ~= min(rx - b)`` over a recent window (the least delayed sample; the
  window follows clock drift), and the sample's time on our clock is ``b + offset``: the
  telemetry lag (transit, queueing, the 50 Hz receive thread) is taken out.  A stamp that goes
  back by more than ``reboot_back_s`` is an autopilot reboot: the window restarts.
- :class:`ReferenceHistory` keeps what the streamer sent, ``(t_s, ref_enu_m, tracked)``; the
  reference at a time is interpolated linearly between the two setpoints round it (the vehicle's
  reference moves on at the setpoint's velocity between setpoints, so the straight line between
  them is its path to first order), or the last one held for up to ``max_gap_s`` after it.
  Only ``tracked`` setpoints count (the core's mission plans, not the takeoff climb or the
  autopilot's own landing).
- :class:`TrackingMatcher` does both and counts every refused sample by its reason
  (:data:`REFUSE_REASONS`): a NaN position, a stamp that makes no sense, no reference then.

The daemon calls ``Pipeline.observe_tracking`` with the matched samples; an error beyond
``bound_m + TRACKING_TOL_M`` is an escape.  The tolerance covers what the measurement adds to the
true error (the sample-time estimate, the setpoints' zero-order hold, float32 positions): see
docs/daemon.md for the calm-flight measurement it was set from.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

# the measured error beyond bound_m + this is an escape (daemon); set from a calm SITL flight
# (docs/daemon.md, "Tracking"): the measurement's own error there, with margin
TRACKING_TOL_M = 0.04
REFUSE_REASONS = ("nonfinite", "bad_stamp", "no_reference", "gap", "untracked")


@dataclass(frozen=True)
class TrackingSample:
    """One matched sample: the time on the receiver's clock, the measured and reference positions
    (room frame ENU, m) and the per-axis error |pos - ref| (m)."""

    t_s: float
    pos_enu_m: NDArray[np.float64]
    ref_enu_m: NDArray[np.float64]

    @property
    def error_m(self) -> NDArray[np.float64]:
        return np.abs(self.pos_enu_m - self.ref_enu_m)


class BootClock:
    """``time_boot_ms`` -> receiver monotonic seconds: ``t = boot_s + min(rx_s - boot_s)`` over
    the last ``window`` samples (see the module docstring)."""

    def __init__(
        self,
        window: int = 250,
        reboot_back_s: float = 1.0,
        max_lag_s: float = 0.5,
        step_after: int = 10,
    ) -> None:
        if window < 1 or step_after < 1:
            raise ValueError(f"window and step_after must be >= 1, got {window}, {step_after}")
        if not (math.isfinite(max_lag_s) and max_lag_s > 0):
            raise ValueError(f"max_lag_s must be positive, got {max_lag_s}")
        self._diffs: deque[float] = deque(maxlen=window)
        self._last_boot_s: float | None = None
        self.reboot_back_s = reboot_back_s
        self.max_lag_s = max_lag_s
        self.step_after = step_after
        self._late = 0
        self.reboots = 0
        self.steps = 0

    def sample_time(self, time_boot_ms: int, rx_s: float) -> float | None:
        """The sample's time on the receiver's clock; None for a stamp that makes no sense
        (negative, not finite) or one that arrives more than ``max_lag_s`` after its mapped time.

        Such a sample is either very late or the autopilot's boot clock stood still while ours
        ran (a frozen autopilot, a paused simulator): the offset then grew, and the window's
        minimum would map every new sample into the past, to references it never flew.  After
        ``step_after`` such samples in a row the clock is taken to have stepped: the window
        restarts from them (``steps`` counts it), as after a reboot."""
        if not (math.isfinite(rx_s) and isinstance(time_boot_ms, int) and time_boot_ms >= 0):
            return None
        boot_s = time_boot_ms * 1e-3
        if self._last_boot_s is not None and boot_s < self._last_boot_s - self.reboot_back_s:
            self._diffs.clear()  # the autopilot restarted: a new boot clock
            self.reboots += 1
        self._last_boot_s = boot_s
        diff_s = rx_s - boot_s
        offset_s = min(self._diffs) if self._diffs else diff_s
        if diff_s - offset_s > self.max_lag_s:
            self._late += 1
            if self._late < self.step_after:
                return None
            self._diffs.clear()  # the boot clock stepped back against ours: a new offset
            self.steps += 1
            offset_s = diff_s
        self._late = 0
        self._diffs.append(diff_s)
        t_s = boot_s + min(offset_s, diff_s)
        assert t_s <= rx_s + 1e-9  # never after its arrival
        return t_s


class ReferenceHistory:
    """The setpoints the streamer sent, oldest first: ``(t_s, ref_enu_m, tracked)``."""

    def __init__(self, keep: int = 500, max_gap_s: float = 0.1) -> None:
        self._t: deque[float] = deque(maxlen=keep)
        self._p: deque[NDArray[np.float64]] = deque(maxlen=keep)
        self._tracked: deque[bool] = deque(maxlen=keep)
        self.max_gap_s = max_gap_s

    def append(self, t_s: float, ref_enu_m: ArrayLike, tracked: bool) -> None:
        p = np.asarray(ref_enu_m, dtype=np.float64).reshape(3)
        if not (math.isfinite(t_s) and np.all(np.isfinite(p))):
            raise ValueError(f"reference history: non-finite setpoint at {t_s}: {p.tolist()}")
        if self._t and t_s < self._t[-1]:
            raise ValueError(f"reference history: time went back ({t_s} < {self._t[-1]})")
        self._t.append(float(t_s))
        self._p.append(p)
        self._tracked.append(bool(tracked))

    def __len__(self) -> int:
        return len(self._t)

    def at(self, t_s: float) -> tuple[NDArray[np.float64] | None, str | None]:
        """(reference at t_s, None) or (None, reason): ``no_reference`` (before the history or
        more than max_gap_s after its end), ``gap`` (no setpoint sent for more than max_gap_s
        round t_s: streaming paused), ``untracked`` (not a mission setpoint)."""
        ts = self._t
        if not ts or t_s < ts[0] or t_s > ts[-1] + self.max_gap_s:
            return None, "no_reference"
        i = int(np.searchsorted(np.fromiter(ts, float, len(ts)), t_s, side="right")) - 1
        if i == len(ts) - 1:  # after the last setpoint: the vehicle holds on to it
            return (self._p[i].copy(), None) if self._tracked[i] else (None, "untracked")
        t0, t1 = ts[i], ts[i + 1]
        if t1 - t0 > self.max_gap_s:
            return None, "gap"
        if not (self._tracked[i] and self._tracked[i + 1]):
            return None, "untracked"
        w = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
        return (1.0 - w) * self._p[i] + w * self._p[i + 1], None


class TrackingMatcher:
    """Telemetry samples -> :class:`TrackingSample` (or a counted refusal)."""

    def __init__(self, history: ReferenceHistory | None = None, clock: BootClock | None = None):
        self.history = history if history is not None else ReferenceHistory()
        self.clock = clock if clock is not None else BootClock()
        self.refused: dict[str, int] = dict.fromkeys(REFUSE_REASONS, 0)
        self.matched = 0

    def match(self, time_boot_ms: int, rx_s: float, pos_enu_m: ArrayLike) -> TrackingSample | None:
        """The sample paired with the reference streamed at its time, or None (counted)."""
        pos = np.asarray(pos_enu_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(pos)):
            self.refused["nonfinite"] += 1
            return None
        t_s = self.clock.sample_time(time_boot_ms, rx_s)
        if t_s is None:
            self.refused["bad_stamp"] += 1
            return None
        ref, why = self.history.at(t_s)
        if ref is None:
            assert why is not None
            self.refused[why] += 1
            return None
        self.matched += 1
        return TrackingSample(t_s, pos, ref)


__all__ = [
    "REFUSE_REASONS",
    "TRACKING_TOL_M",
    "BootClock",
    "ReferenceHistory",
    "TrackingMatcher",
    "TrackingSample",
]
