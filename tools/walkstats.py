"""Per-walk statistics for comparing generated walkers with recorded people (issue 13, item 6).

Pure functions over arrays: ``t_s`` (N,) seconds and ``xy_m`` (N, 2) metres in any ground-plane
frame.  :func:`walk_statistics` runs the whole pipeline and returns a :class:`WalkStatistics`;
the steps are public so that each can be tested alone:

1. :func:`clean_samples`: refuse garbage (NaN, fewer than 3 samples, time going backwards, one
   time with two positions), then drop the logger's repeats (a sample whose position equals the
   previous one exactly: the mocap repeat trap; never read as the person stopping).
2. :func:`resample`: linear interpolation onto a uniform grid at :data:`RATE_HZ` = 10 Hz from the
   first sample (every data set is then compared at one rate; the 2.5 Hz ones, ETH/UCY and THÖR,
   are interpolated up, so they carry no detail faster than 0.4 s).
3. :func:`smooth`: a centred moving average over :data:`SMOOTH_S` = 1.0 s (11 samples at 10 Hz),
   ``valid`` part only (0.5 s is trimmed at each end).  One second is about a gait's lateral
   sway cycle (0.45-1 Hz): it removes a 1 Hz sway and halves a 0.55 Hz one, so the velocity is
   mostly the walker's progress, not her head's sway (the rest of the sway stays in the heading
   rate, for recorded and generated walks alike).
4. :func:`velocity`: central differences of the smoothed track (``numpy.gradient``), m/s.

What each statistic is (names carry the unit):

- ``speed_median_mps``, ``speed_p90_mps``: median and 90th percentile of the smoothed speed over
  the *moving* samples (speed >= :data:`STOP_MPS` = 0.15 m/s).
- ``speed_cv``: coefficient of variation (standard deviation / mean) of the same moving speeds:
  how much she speeds up and slows down while walking.
- ``stopped_frac``: fraction of the *walking span* (first to last moving sample) with speed below
  0.15 m/s: stops in the middle of a walk.  Standing before setting off and after arriving is not
  counted (how long a logger ran before and after is not the person's behaviour).
- ``heading_rate_median_dps``, ``heading_rate_p90_dps``: |d heading / dt| in deg/s between
  consecutive moving samples (heading = direction of the smoothed velocity), median and p90.
- ``max_lateral_m``: the largest distance of the (resampled, unsmoothed) walk from the straight
  line through its first and last samples; ``max_lateral_frac`` is that over the line's length.
  Both are nan when the start and end are less than :data:`MIN_CHORD_M` = 1.0 m apart (a walk
  that comes back has no line to leave).
- ``max_lateral_speed_mps``: the sharpest departure: the largest |smoothed velocity component
  perpendicular to that line|, m/s (nan like ``max_lateral_m``).  ``departure_ratio`` is that
  over ``speed_median_mps``: about the sine of the steepest angle at which she leaves the line,
  comparable between slow indoor and fast outdoor walkers.
- ``turn_backs``: heading reversals: the number of times the moving heading differs by more than
  :data:`TURN_BACK_DEG` = 135 deg from a moving heading at most :data:`TURN_BACK_WINDOW_S` = 5 s of
  moving time earlier (stops are skipped, so turning on the spot counts); after one is counted
  the next must be a reversal from the new heading.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

RATE_HZ = 10.0
SMOOTH_S = 1.0
STOP_MPS = 0.15
MIN_CHORD_M = 1.0
TURN_BACK_DEG = 135.0
TURN_BACK_WINDOW_S = 5.0
MIN_DURATION_S = 2.0  # shorter (after dropping repeats) is refused: nothing left after smoothing


class WalkStatsError(ValueError):
    """Input that has no statistics: the message says what is wrong with it."""


@dataclass(frozen=True)
class WalkStatistics:
    """One walk's statistics (see the module docstring for each definition)."""

    duration_s: float
    path_m: float
    chord_m: float
    speed_median_mps: float
    speed_p90_mps: float
    speed_cv: float
    stopped_frac: float
    heading_rate_median_dps: float
    heading_rate_p90_dps: float
    max_lateral_m: float
    max_lateral_frac: float
    max_lateral_speed_mps: float
    departure_ratio: float
    turn_backs: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


STAT_NAMES: tuple[str, ...] = tuple(f.name for f in fields(WalkStatistics))


# ------------------------------------------------------------------------------------ the steps


def clean_samples(t_s: np.ndarray, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Checked (t, xy) with the logger's repeats dropped.

    Refuses (:class:`WalkStatsError`): shapes other than (N,) and (N, 2); NaN or infinite values;
    fewer than 3 samples; time going backwards; two samples at one time with different positions.
    A repeat (position equal to the previous sample's, exactly) is dropped, keeping the first of
    each run (it carries the true time).  Fewer than 3 samples or under :data:`MIN_DURATION_S`
    left after that is refused too.
    """
    t = np.asarray(t_s, dtype=np.float64)
    xy = np.asarray(xy_m, dtype=np.float64)
    if t.ndim != 1 or xy.shape != (t.size, 2):
        raise WalkStatsError(f"need t_s (N,) and xy_m (N, 2), got {t.shape} and {xy.shape}")
    if t.size < 3:
        raise WalkStatsError(f"a walk needs at least 3 samples, got {t.size}")
    bad = ~(np.isfinite(t) & np.all(np.isfinite(xy), axis=1))
    if np.any(bad):
        raise WalkStatsError(f"non-finite time or position at sample {int(np.flatnonzero(bad)[0])}")
    dt = np.diff(t)
    if np.any(dt < 0):
        k = int(np.flatnonzero(dt < 0)[0])
        raise WalkStatsError(f"time goes backwards at sample {k + 1}: {t[k]} s then {t[k + 1]} s")
    keep = np.ones(t.size, dtype=bool)
    keep[1:] = np.any(np.diff(xy, axis=0) != 0.0, axis=1)
    t, xy = t[keep], xy[keep]
    same_t = np.diff(t) == 0
    if np.any(same_t):
        k = int(np.flatnonzero(same_t)[0])
        raise WalkStatsError(f"two different positions at one time, t = {t[k]} s")
    if t.size < 3 or t[-1] - t[0] < MIN_DURATION_S:
        raise WalkStatsError(
            f"too short: {t.size} distinct samples over {t[-1] - t[0]:.2f} s "
            f"(need 3 over at least {MIN_DURATION_S} s)"
        )
    return t, xy


def resample(
    t_s: np.ndarray, xy_m: np.ndarray, rate_hz: float = RATE_HZ
) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation onto t_s[0] + k / rate_hz, k = 0 .. floor(duration * rate_hz)."""
    n = int(math.floor((t_s[-1] - t_s[0]) * rate_hz + 1e-9)) + 1
    t = t_s[0] + np.arange(n) / rate_hz
    xy = np.column_stack([np.interp(t, t_s, xy_m[:, 0]), np.interp(t, t_s, xy_m[:, 1])])
    return t, xy


def smooth(
    t_s: np.ndarray, xy_m: np.ndarray, window_s: float = SMOOTH_S, rate_hz: float = RATE_HZ
) -> tuple[np.ndarray, np.ndarray]:
    """Centred moving average over ``window_s`` (an odd number of samples), valid part only."""
    k = max(1, int(round(window_s * rate_hz))) | 1
    if len(t_s) <= k:
        raise WalkStatsError(f"too short to smooth over {window_s} s: {len(t_s)} samples")
    ker = np.ones(k) / k
    sm = np.column_stack([np.convolve(xy_m[:, i], ker, mode="valid") for i in range(2)])
    return t_s[k // 2 : len(t_s) - k // 2], sm


def velocity(t_s: np.ndarray, xy_m: np.ndarray) -> np.ndarray:
    """(N, 2) velocity in m/s by central differences (one-sided at the ends)."""
    return np.gradient(xy_m, t_s, axis=0)


def heading_rates_dps(
    t_s: np.ndarray, vel_mps: np.ndarray, stop_mps: float = STOP_MPS
) -> np.ndarray:
    """|wrapped heading change| / dt in deg/s between consecutive samples that are both moving."""
    speed = np.linalg.norm(vel_mps, axis=1)
    heading = np.arctan2(vel_mps[:, 1], vel_mps[:, 0])
    both = (speed[1:] >= stop_mps) & (speed[:-1] >= stop_mps)
    dh = np.angle(np.exp(1j * np.diff(heading)))
    return np.degrees(np.abs(dh[both]) / np.diff(t_s)[both])


def stopped_fraction(speed_mps: np.ndarray, stop_mps: float = STOP_MPS) -> float:
    """Fraction of the samples between the first and last moving one that are below stop_mps."""
    moving = np.flatnonzero(speed_mps >= stop_mps)
    if moving.size == 0:
        return 1.0
    span = speed_mps[moving[0] : moving[-1] + 1]
    return float(np.mean(span < stop_mps))


def lateral_offsets_m(xy_m: np.ndarray) -> tuple[np.ndarray, float]:
    """Signed distance of each point from the line first -> last point (left +), and its length."""
    chord = xy_m[-1] - xy_m[0]
    length = float(np.linalg.norm(chord))
    if length == 0.0:
        return np.full(len(xy_m), np.nan), 0.0
    n = np.array([-chord[1], chord[0]]) / length
    return (xy_m - xy_m[0]) @ n, length


def count_turn_backs(
    t_s: np.ndarray,
    vel_mps: np.ndarray,
    threshold_deg: float = TURN_BACK_DEG,
    window_s: float = TURN_BACK_WINDOW_S,
    stop_mps: float = STOP_MPS,
) -> int:
    """Heading reversals > threshold_deg within window_s of moving time (see the module doc)."""
    speed = np.linalg.norm(vel_mps, axis=1)
    moving = speed >= stop_mps
    if moving.sum() < 2:
        return 0
    dt = np.diff(t_s, prepend=t_s[0])
    tau = np.cumsum(np.where(moving, dt, 0.0))[moving]  # moving time
    heading = np.arctan2(vel_mps[moving, 1], vel_mps[moving, 0])
    thr = math.radians(threshold_deg)
    count, start = 0, 0
    for k in range(1, heading.size):
        j0 = max(start, int(np.searchsorted(tau, tau[k] - window_s)))
        if j0 >= k:
            continue
        diff = np.abs(np.angle(np.exp(1j * (heading[k] - heading[j0:k]))))
        if np.any(diff > thr):
            count += 1
            start = k
    return count


# --------------------------------------------------------------------------------------- a walk


def walk_statistics(t_s: np.ndarray, xy_m: np.ndarray) -> WalkStatistics:
    """All the statistics of one walk (definitions in the module docstring)."""
    t, xy = clean_samples(t_s, xy_m)
    tr, xr = resample(t, xy)
    ts, xs = smooth(tr, xr)
    vel = velocity(ts, xs)
    speed = np.linalg.norm(vel, axis=1)
    moving = speed >= STOP_MPS
    nan = float("nan")
    if moving.sum() >= 2:
        sm = speed[moving]
        med, p90 = (float(q) for q in np.percentile(sm, [50, 90]))
        cv = float(np.std(sm) / np.mean(sm))
    else:
        med = p90 = cv = nan
    rates = heading_rates_dps(ts, vel)
    if rates.size:
        hr_med, hr_p90 = (float(q) for q in np.percentile(rates, [50, 90]))
    else:
        hr_med = hr_p90 = nan
    lat, chord = lateral_offsets_m(xr)
    if chord >= MIN_CHORD_M:
        max_lat = float(np.max(np.abs(lat)))
        frac = max_lat / chord
        n = np.array([-(xr[-1] - xr[0])[1], (xr[-1] - xr[0])[0]]) / chord
        lat_speed = float(np.max(np.abs(vel @ n)))
    else:
        max_lat = frac = lat_speed = nan
    return WalkStatistics(
        duration_s=float(t[-1] - t[0]),
        path_m=float(np.linalg.norm(np.diff(xr, axis=0), axis=1).sum()),
        chord_m=chord,
        speed_median_mps=med,
        speed_p90_mps=p90,
        speed_cv=cv,
        stopped_frac=stopped_fraction(speed),
        heading_rate_median_dps=hr_med,
        heading_rate_p90_dps=hr_p90,
        max_lateral_m=max_lat,
        max_lateral_frac=frac,
        max_lateral_speed_mps=lat_speed,
        departure_ratio=lat_speed / med if med > 0 else nan,
        turn_backs=count_turn_backs(ts, vel),
    )


def summarise(
    rows: list[WalkStatistics], quantiles: tuple[float, ...] = (50.0, 90.0)
) -> dict[str, tuple[float, ...]]:
    """Per statistic, the given percentiles across walks (nan-skipping; nan where none has it)."""
    out: dict[str, tuple[float, ...]] = {}
    for name in STAT_NAMES:
        vals = np.array([float(getattr(r, name)) for r in rows], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        if vals.size:
            out[name] = tuple(float(q) for q in np.percentile(vals, quantiles))
        else:
            out[name] = tuple(float("nan") for _ in quantiles)
    return out


__all__ = [
    "MIN_CHORD_M",
    "RATE_HZ",
    "SMOOTH_S",
    "STAT_NAMES",
    "STOP_MPS",
    "TURN_BACK_DEG",
    "TURN_BACK_WINDOW_S",
    "WalkStatistics",
    "WalkStatsError",
    "clean_samples",
    "count_turn_backs",
    "heading_rates_dps",
    "lateral_offsets_m",
    "resample",
    "smooth",
    "stopped_fraction",
    "summarise",
    "velocity",
    "walk_statistics",
]
