"""``wary bench``: medians on fixed problems, so that speed is measured, not asserted.

Sections:
- reference: the authors' problem size: 26 x 26 grid over the paper's room (0.146 m cells),
  10 steps of 0.21 s, 1 goal x 5 betas, uniform belief (nothing can be dropped).
- fine: 5 cm cells over the paper's room, 4 s horizon, 3 goals x 10 betas, uniform belief.
  (The problems are fixed: the heading hypothesis, which adds a goal, is off here.)
- fine_replayed: the fine problem over the updates of a replayed recorded walk.
- planner: a full replan at 5 cm (added by the planner when present).
- sitl: lockstep simulation speed of dynamics + controller (when present).
- human_model: what the places she stood at do to her belief on the paper's triangle walk
  (``tools/human_model_bench.py``).
- latency (only with --only latency): a real demo flight over loopback; pose published ->
  setpoint that used it (median, p99) and the largest setpoint gap.

``--soak SECONDS`` runs the soak instead (``tools/soak.py``: the whole loop for SECONDS).
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from companion.grid import Grid
from companion.predictor import Predictor
from companion.scenario import load_scenario
from companion.settings import PredictorSettings

log = logging.getLogger(__name__)

FINE_GOALS = ((-0.17, 2.60), (0.78, 1.71), (0.83, -0.70))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = "Median timings of the predictor (and planner, SITL) on fixed problems."
    p.add_argument("--json", type=Path, help="also write the figures as JSON")
    p.add_argument("--repeat", type=int, default=50, help="timed repetitions per figure [50]")
    p.add_argument(
        "--only",
        default="",
        help="comma-separated sections (reference,fine,fine_replayed,planner,sitl; and latency, "
        "a real demo flight, only when named)",
    )
    p.add_argument(
        "--soak",
        type=float,
        nargs="?",
        const=600.0,
        metavar="SECONDS",
        help="instead: the whole loop (SITL, companion, bridge) for SECONDS [600]: memory growth, "
        "drops, largest setpoint gap, p99 latency (tools/soak.py; --json writes its report)",
    )


def _median_ms(fn: Callable[[], object], repeat: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def _problem(p: Predictor) -> dict[str, Any]:
    dt_s, steps, _, _ = p.forecast_clock()
    return {
        "cells": p.grid.cells,
        "grid": [p.grid.nx, p.grid.ny],
        "cell_m": p.grid.cell_m,
        "steps": steps,
        "dt_s": dt_s,
        "components": int(p.belief.probs.size),
        "goals": int(p.goals_m.shape[0]),
        "betas": len(p.settings.beta_values),
    }


def _uniform_case(p: Predictor, repeat: int) -> dict[str, Any]:
    """Belief update and forecast medians.  The forecast is timed on a fresh predictor (uniform
    belief, the prior walking speed), so the problem is the same in every run."""
    fresh = Predictor(p.settings, p.room, p.goals_m, grid=p.grid)
    p.observe(0.0, (0.5, 0.3))
    state = {"t": 0.0, "x": 0.5, "dx": -0.045}

    def belief_update() -> None:  # she walks to and fro at 0.45 m/s
        state["t"] += p.settings.dt_s
        if not -1.5 < state["x"] + state["dx"] < 1.5:
            state["dx"] = -state["dx"]
        state["x"] += state["dx"]
        p.observe(state["t"], (state["x"], 0.3))

    bu = _median_ms(belief_update, repeat)
    fresh.stencils()
    fc = _median_ms(lambda: fresh.forecast(0.0, (0.5, 0.3)), repeat)
    occ = fresh.forecast(0.0, (0.5, 0.3))
    out = _problem(fresh)
    out.update(
        belief_update_ms=bu,
        forecast_ms=fc,
        total_ms=bu + fc,
        slack_at_horizon=float(occ.slack[-1]),
    )
    return out


def bench_reference(repeat: int) -> dict[str, Any]:
    sc = load_scenario("paper-room")
    s = PredictorSettings.reference().with_(drop_weight=0.0, heading_goal=False)
    grid = Grid(sc.room.x_min_m, sc.room.y_min_m, 0.146, 26, 26)
    return _uniform_case(Predictor(s, sc.room, sc.goals_m[:1], grid=grid), repeat)


def bench_fine(repeat: int) -> dict[str, Any]:
    sc = load_scenario("paper-room")
    s = PredictorSettings.fine().with_(drop_weight=0.0, heading_goal=False)
    return _uniform_case(Predictor(s, sc.room, FINE_GOALS), max(5, repeat // 3))


def bench_fine_replayed() -> dict[str, Any]:
    """Belief update + forecast at every update of a replayed recorded walk (or generated)."""
    from tools.replay import resample

    sc = load_scenario("pilot-room")
    s = PredictorSettings.fine().with_(heading_goal=False)  # the fixed 3 goals x 10 betas
    shared = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    bag = shared / "pilot_walks_same_room" / "sylvia_on_phone.bag"
    if bag.exists():
        from tools.walkio import load_walk

        walk, source = load_walk(bag), str(bag.name)
    else:  # a fresh machine without the shared data: the project's own generated walk
        from tools import walkgen

        walk, source = walkgen.generate("turn-away", sc, seed=0), "generate:turn-away"
    t_s, xy_m = resample(walk, s.dt_s)
    p = Predictor(s, sc.room, FINE_GOALS)
    p.forecast(0.0, xy_m[0])  # compile and build once
    ts = []
    for t, xy in zip(t_s, xy_m, strict=True):
        t0 = time.perf_counter()
        p.observe(float(t), xy)
        p.forecast(float(t), xy)
        ts.append(time.perf_counter() - t0)
    out = _problem(p)
    ms = np.asarray(ts) * 1e3
    out.update(
        walk=source,
        updates=len(ts),
        belief_update_ms=None,
        forecast_ms=float(np.median(ms)),
        total_ms=float(np.median(ms)),
        p90_ms=float(np.percentile(ms, 90)),
        max_ms=float(ms.max()),
    )
    # belief update alone, median over the same walk
    p2 = Predictor(s, sc.room, FINE_GOALS)
    bt = []
    for t, xy in zip(t_s, xy_m, strict=True):
        t0 = time.perf_counter()
        p2.observe(float(t), xy)
        bt.append(time.perf_counter() - t0)
    out["belief_update_ms"] = float(np.median(bt) * 1e3)
    return out


def _optional(module: str, fn: str) -> Callable[[], dict[str, Any]] | None:
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return None
    f = getattr(mod, fn, None)
    return f if callable(f) else None


def run(args: argparse.Namespace) -> int:
    if getattr(args, "soak", None) is not None:
        from tools.soak import run_soak

        return run_soak(args.soak, args.json)
    if args.repeat < 1:
        raise ValueError(f"--repeat must be at least 1, got {args.repeat}")
    wanted = {w for w in args.only.split(",") if w}
    known = {"reference", "fine", "fine_replayed", "planner", "sitl", "latency", "human_model"}
    if wanted - known:
        raise ValueError(f"unknown section(s) {sorted(wanted - known)}; known: {sorted(known)}")
    sections: dict[str, Callable[[], dict[str, Any] | None]] = {
        "reference": lambda: bench_reference(args.repeat),
        "fine": lambda: bench_fine(args.repeat),
        "fine_replayed": bench_fine_replayed,
    }
    human = _optional("tools.human_model_bench", "bench_human_model")
    if human is not None:
        sections["human_model"] = human
    planner = _optional("tools.planner_bench", "bench_planner")
    if planner is not None:
        sections["planner"] = planner
    sitl = _optional("sitl.bench", "lockstep_speed")
    if sitl is not None:
        sections["sitl"] = sitl
    if "latency" in wanted:  # a real demo flight (a minute, three processes): only on request
        latency = _optional("tools.demo", "bench_latency")
        if latency is not None:
            sections["latency"] = latency
    results: dict[str, Any] = {}
    for name, fn in sections.items():
        if wanted and name not in wanted:
            continue
        log.info("bench %s ...", name)
        res = fn()
        if res is None:
            continue
        results[name] = res
        print(f"[{name}]")
        for k, v in res.items():
            print(f"  {k:22s} {v:.4g}" if isinstance(v, float) else f"  {k:22s} {v}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
        log.info("wrote %s", args.json)
    return 0
