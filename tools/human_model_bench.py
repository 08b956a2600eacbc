"""``wary bench --only human_model``: what learning places does to the belief (issue 19).

``triangle``: the paper's unmodelled-goal environment (``paper-triangle``: two known goals, and
back to her start, which the robot does not know), walked twice by a ``tools.walkgen`` walker who
first stands 2 s at her start.  Replayed through the predictor (``dt_s`` updates, as
``wary predict``) with the defaults and with ``places = 0``:

- ``discovered_after_s``: when her start became a place (from the walk's start; she leaves it,
  so it is made as she walks off, during her first visit), None if never;
- ``mean_log_beta_lap2_with`` / ``_without``: E[log beta] over the updates of her second walk
  back to the start (the leg no known goal explains), with places and without;
- ``mean_log_beta_lap1_return`` / ``_without``: the same over the first lap's walk back (the
  place is known by then too: she stood there before her first lap).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.predictor import Predictor
from companion.scenario import load_scenario
from companion.settings import PredictorSettings
from tools.walkio import Walk

STAND_S = 2.0  # she stands at her start before her first lap
PAUSE_S = 1.5  # and at each corner


def two_laps(seed: int = 3) -> tuple[Walk, list[tuple[float, float]]]:
    """Her two laps of the paper-triangle walk, and the time spans of her two walks back to the
    start (from leaving the second known goal to arriving at the start)."""
    from tools import walkgen

    sc = load_scenario("paper-triangle")
    start, a, b = sc.human_start_m, sc.goals_m[0], sc.goals_m[1]
    laps, spans, t0 = [], [], 0.0
    for lap in range(2):
        w = walkgen.triangle(start, a, b, seed=seed + lap, room=sc.room, pause_s=PAUSE_S)
        xy = np.asarray(w.xy_m)
        d_b = np.hypot(*(xy - np.asarray(b)).T)
        d_s = np.hypot(*(xy - np.asarray(start)).T)
        i_leave = int(np.nonzero(d_b < 0.05)[0][-1])  # last sample at the second goal
        i_home = i_leave + int(np.nonzero(d_s[i_leave:] < 0.2)[0][0])
        spans.append((t0 + float(w.t_s[i_leave]), t0 + float(w.t_s[i_home])))
        laps.append((t0, w))
        t0 += float(w.t_s[-1]) + float(np.median(np.diff(w.t_s)))
    dt = float(np.median(np.diff(laps[0][1].t_s)))
    stand_t = np.arange(0.0, STAND_S, dt)
    jitter = np.random.default_rng(seed).normal(0.0, 2e-4, (len(stand_t), 2))
    ts = [stand_t] + [STAND_S + t0_lap + w.t_s for t0_lap, w in laps]
    xys = [np.asarray(start)[None, :] + jitter] + [np.asarray(w.xy_m) for _, w in laps]
    spans = [(s + STAND_S, e + STAND_S) for s, e in spans]
    walk = Walk("h0", np.concatenate(ts), np.vstack(xys), None, "walkgen:triangle x2")
    return walk, spans


def _replay(
    walk: Walk, settings: PredictorSettings
) -> tuple[Predictor, list[tuple[float, float]], list[float]]:
    """The predictor over the walk at ``dt_s``: its state at the end, (t, E[log beta]) per
    update, and when each place was made (s from the walk's start)."""
    from tools.replay import resample

    sc = load_scenario("paper-triangle")
    p = Predictor(settings, sc.room, sc.goals_m)
    t_s, xy_m = resample(walk, settings.dt_s)
    trace, made = [], []
    for t, xy in zip(t_s, xy_m, strict=True):
        n = len(p.places_m)
        p.observe(float(t), xy)
        if len(p.places_m) > n:
            made.append(float(t - t_s[0]))
        trace.append((float(t - t_s[0]), p.belief.mean_log_beta()))
    return p, trace, made


def _mean_over(trace: list[tuple[float, float]], span: tuple[float, float]) -> float:
    vals = [lb for t, lb in trace if span[0] <= t <= span[1]]
    return float(np.mean(vals))


def bench_triangle() -> dict[str, Any]:
    walk, spans = two_laps()
    with_p, tr_with, made = _replay(walk, PredictorSettings())
    _, tr_without, _ = _replay(walk, PredictorSettings(places=0))
    start = np.asarray(load_scenario("paper-triangle").human_start_m)
    first = next(
        (t for t, p in zip(made, with_p.places_m, strict=False) if np.hypot(*(p - start)) < 0.3),
        None,
    )
    return {
        "discovered_after_s": first,
        "places": [p.tolist() for p in with_p.places_m],
        "mean_log_beta_lap1_return": _mean_over(tr_with, spans[0]),
        "mean_log_beta_lap1_return_without": _mean_over(tr_without, spans[0]),
        "mean_log_beta_lap2_with": _mean_over(tr_with, spans[1]),
        "mean_log_beta_lap2_without": _mean_over(tr_without, spans[1]),
    }


def bench_human_model() -> dict[str, Any]:
    """The ``human_model`` section (the geodesic Q of issue 19 is not built: no THÖR rows)."""
    return {"triangle": bench_triangle()}
