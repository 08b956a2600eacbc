"""How far the forecast's heading and speed are from where people then walk (``wary walkstats
--forecast``; docs/predict.md, "Heading and speed").

On a walk resampled to 10 Hz, with the predictor's own estimators run over it
(``companion.predictor``: the heading is an exponential average of her unit steps with time
constant ``heading_tau_s`` over steps of at least ``speed_walking_min_mps``; the speed is
``SpeedEstimator.forecast_mps``), at every sample where she walks at least ``WALKING_MPS``:

- heading error at H: the angle between the heading estimate and her displacement over the next
  H s (when she moved at least 0.3 H m), and her lateral offset from the heading's ray then;
- speed ratio at H: her mean speed of displacement over the next H s divided by the forecast's
  speed (the estimate times ``forecast_speed_margin``), at every sample after the first 2 s
  (standing ones too: a ratio above 1 is a forecast short of her).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from companion.predictor import SpeedEstimator
from companion.settings import PredictorSettings

DT_S = 0.1
WALKING_MPS = 0.3
HORIZONS_S = (1.0, 2.0, 3.0)
Track = tuple[np.ndarray, np.ndarray]


def resample(t_s: np.ndarray, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear resampling to ``DT_S`` (repeated samples dropped first)."""
    t = np.asarray(t_s, dtype=np.float64)
    xy = np.asarray(xy_m, dtype=np.float64)
    if t.ndim != 1 or xy.shape != (t.size, 2) or t.size < 2:
        raise ValueError("a track needs at least 2 samples of (t, x, y)")
    keep = np.concatenate([[True], np.any(np.diff(xy, axis=0) != 0, axis=1)])
    t, xy = t[keep], xy[keep]
    if np.any(np.diff(t) <= 0):
        raise ValueError("track times must increase")
    tt = np.arange(t[0], t[-1], DT_S)
    return tt, np.column_stack([np.interp(tt, t, xy[:, 0]), np.interp(tt, t, xy[:, 1])])


def _headings(xy: np.ndarray, s: PredictorSettings) -> list[np.ndarray | None]:
    alpha = 1.0 - math.exp(-DT_S / s.heading_tau_s)
    h: np.ndarray | None = None
    out: list[np.ndarray | None] = [None]
    for i in range(1, len(xy)):
        step = xy[i] - xy[i - 1]
        n = float(np.hypot(*step))
        if n / DT_S >= s.speed_walking_min_mps:
            u = step / n
            h = u.copy() if h is None else h + alpha * (u - h)
        out.append(None if h is None else h / float(np.hypot(*h)))
    return out


def heading_errors(
    t_s: np.ndarray, xy_m: np.ndarray, s: PredictorSettings
) -> dict[float, tuple[list[float], list[float]]]:
    """{H: (|angle| degrees, |lateral offset| m)} over the walk (module docstring)."""
    _, xy = resample(t_s, xy_m)
    hs = _headings(xy, s)
    out: dict[float, tuple[list[float], list[float]]] = {h: ([], []) for h in HORIZONS_S}
    for i in range(1, len(xy)):
        h = hs[i]
        if h is None or float(np.hypot(*(xy[i] - xy[i - 1]))) / DT_S < WALKING_MPS:
            continue
        for horizon in HORIZONS_S:
            j = i + round(horizon / DT_S)
            if j >= len(xy):
                continue
            d = xy[j] - xy[i]
            if float(np.hypot(*d)) < 0.3 * horizon:
                continue
            cross = float(h[0] * d[1] - h[1] * d[0])
            out[horizon][0].append(abs(math.degrees(math.atan2(cross, float(h @ d)))))
            out[horizon][1].append(abs(cross))
    return out


def speed_ratios(
    t_s: np.ndarray, xy_m: np.ndarray, s: PredictorSettings
) -> dict[float, list[float]]:
    """{H: her speed over the next H s / the forecast's speed} (module docstring)."""
    _, xy = resample(t_s, xy_m)
    sp = SpeedEstimator(s)
    fc = []
    for i in range(len(xy)):
        if i:
            step = float(np.hypot(*(xy[i] - xy[i - 1])))
            if step / DT_S <= s.speed_max_mps:  # as the pipeline: a sprint is not her speed
                sp.update(step, DT_S)
        fc.append(sp.forecast_mps * s.forecast_speed_margin)
    out: dict[float, list[float]] = {h: [] for h in HORIZONS_S}
    skip = round(2.0 / DT_S)
    for horizon in HORIZONS_S:
        n = round(horizon / DT_S)
        for i in range(skip, len(xy) - n):
            out[horizon].append(float(np.hypot(*(xy[i + n] - xy[i]))) / horizon / fc[i])
    return out


def _q(vals: list[float], qs: Sequence[float]) -> str:
    if not vals:
        return "-"
    return " / ".join(f"{v:.2f}" if v < 10 else f"{v:.0f}" for v in np.percentile(vals, qs))


def forecast_table(groups: Sequence[tuple[str, Sequence[Track]]], s: PredictorSettings) -> str:
    """A markdown table: per data set, heading angle and lateral offset at 2 s (p50 / p90) and
    the speed ratio at 1 and 2 s (p50 / p95 / p99), with and without her cruise speed."""
    paper = PredictorSettings(speed_cruise_tau_s=0.0, heading_tau_s=s.heading_tau_s)
    head = (
        "| walks | heading error 2 s (deg, p50 / p90) | lateral 2 s (m, p50 / p90) "
        "| speed ratio 1 s (p50 / p95 / p99) | 2 s | without the cruise speed, 1 s | 2 s |"
    )
    lines = [head, "|---|---|---|---|---|---|---|"]
    for label, tracks in groups:
        ang: list[float] = []
        lat: list[float] = []
        r = {1.0: [], 2.0: []}  # type: dict[float, list[float]]
        r0 = {1.0: [], 2.0: []}  # type: dict[float, list[float]]
        for t, xy in tracks:
            try:
                he = heading_errors(t, xy, s)
                sr, sr0 = speed_ratios(t, xy, s), speed_ratios(t, xy, paper)
            except ValueError:
                continue
            ang += he[2.0][0]
            lat += he[2.0][1]
            for h in (1.0, 2.0):
                r[h] += sr[h]
                r0[h] += sr0[h]
        cells = [
            _q(ang, (50, 90)),
            _q(lat, (50, 90)),
            *(_q(r[h], (50, 95, 99)) for h in (1.0, 2.0)),
            *(_q(r0[h], (50, 95, 99)) for h in (1.0, 2.0)),
        ]
        lines.append(f"| {label} ({len(tracks)}) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


__all__ = ["forecast_table", "heading_errors", "resample", "speed_ratios"]
