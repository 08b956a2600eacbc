"""The paper's study: many walks x methods, run on all cores; metrics.json, report.md, box plots."""

from __future__ import annotations

import json
import logging
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import InputError
from companion.scenario import Scenario, load_scenario
from tools.backend import Backend
from tools.backend import run as run_backend
from tools.checkpoint import Checkpoint, job_key
from tools.evaluate import EvalSettings, run_one
from tools.walkio import Walk

log = logging.getLogger(__name__)

# The three environments of the paper (Sec. VII): scenario, walk generator
ENVIRONMENTS: dict[str, tuple[str, str]] = {
    "complete": ("paper-room", "straight"),
    "obstacle": ("paper-obstacle", "detour"),
    "goal": ("paper-triangle", "triangle"),
}
METHODS = ("infer", "fixed:0.05", "fixed:10")


@dataclass(frozen=True)
class Job:
    env: str
    scenario: str
    walk_name: str
    walk_spec: str  # a path, or generate:KIND with seed
    seed: int
    method: str
    settings: EvalSettings


def _load_walk(job: Job, scenario: Scenario) -> Walk:
    from tools.replay import load_walk_spec

    return load_walk_spec(job.walk_spec, scenario, seed=job.seed)


def _run_job(job: Job) -> dict[str, Any]:
    scenario = load_scenario(job.scenario)
    walk = _load_walk(job, scenario)
    res = run_one(scenario, walk, job.method, job.settings)
    return {"env": job.env, "walk": job.walk_name, **res, **paper_drone(job.walk_spec)}


def paper_drone(walk_spec: str) -> dict[str, float]:
    """What the paper's own drone did on this run (a study log's metrics.txt, first leg), or {}:
    ``paper_min_distance_m``, ``paper_travel_time_s`` (as its logger wrote it: from the leg's
    start), ``paper_flight_s`` (from when it set off to the leg's last sample)."""
    from tools.paper_study import metrics_path, read_leg_metrics, read_study_run, robot_start_s

    if not walk_spec.endswith("_positions.pkl") or not metrics_path(walk_spec).exists():
        return {}
    leg = read_leg_metrics(metrics_path(walk_spec))[0]
    run = read_study_run(walk_spec)
    end_s = float(run.t_s[run.leg_starts[1] - 1] if len(run.leg_starts) > 1 else run.t_s[-1])
    return {
        "paper_min_distance_m": leg.min_distance_m,
        "paper_travel_time_s": leg.travel_time_s,
        "paper_flight_s": end_s - float(run.t_s[0]) - robot_start_s(run),
    }


def run_jobs(
    jobs: Sequence[Any],
    workers: int | None = None,
    progress: bool = True,
    fn: Callable[[Any], dict[str, Any]] | None = None,
    checkpoint: Path | None = None,
    resume: bool = False,
    backend: Backend | None = None,
) -> list[dict]:
    """Run every job with a progress bar (done / total and an ETA) and return the results in job
    order; ``fn`` (a module-level function, default: one study flight) runs one job.

    ``backend`` (default: the local pool of ``workers`` processes, all cores by default) runs
    them (``tools.backend``).  With ``checkpoint`` every finished flight is appended to that
    file as it finishes (``tools.checkpoint``); with ``resume`` the flights it already holds
    are not flown again, and the results are the same values as an uninterrupted run's."""
    from tqdm import tqdm

    fn = fn or _run_job
    backend = backend or Backend(workers=workers)
    ck = None
    if checkpoint is not None:
        ck = Checkpoint(checkpoint, [job_key(j) for j in jobs], _qualname(fn), resume)
    elif resume:
        raise InputError("resume needs a checkpoint file")
    done: dict[int, Any] = dict(ck.done) if ck else {}
    results: list[Any] = [done.get(i) for i in range(len(jobs))]
    if done:
        log.info("resuming: %d of %d flights already done", len(done), len(jobs))
    bar = tqdm(total=len(jobs), initial=len(done), unit="flight", file=sys.stderr,
               disable=not progress)  # fmt: skip

    def on_done(i: int, res: Any) -> None:
        results[i] = ck.record(i, res) if ck else res
        bar.update(1)

    try:
        todo = [(i, j) for i, j in enumerate(jobs) if i not in done]
        run_backend(backend, fn, todo, on_done)
    finally:
        bar.close()
        if ck:
            ck.close()
    return results


def _qualname(fn: Callable[..., Any]) -> str:
    return f"{fn.__module__}.{fn.__qualname__}"


def paper_jobs(n_walkers: int, settings: EvalSettings, seed0: int = 0) -> list[Job]:
    jobs = []
    for env, (scen, kind) in ENVIRONMENTS.items():
        for i in range(n_walkers):
            for m in METHODS:
                jobs.append(
                    Job(env, scen, f"{kind}-{seed0 + i:02d}", f"generate:{kind}", seed0 + i, m,
                        settings)
                )  # fmt: skip
    return jobs


def _fmt(v: float | None, nd: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per environment and method: medians, violations, reached, and paired time differences."""
    rows = []
    envs = sorted({r.get("env", "-") for r in results})
    for env in envs:
        rs = [r for r in results if r.get("env", "-") == env]
        by_method: dict[str, dict[str, dict[str, Any]]] = {}
        for r in rs:
            by_method.setdefault(r["method"], {})[r["walk"]] = r
        for m, per_walk in by_method.items():
            vals = list(per_walk.values())
            times = [v["travel_time_s"] for v in vals if v["travel_time_s"] is not None]
            row: dict[str, Any] = {
                "env": env,
                "method": m,
                "runs": len(vals),
                "min_distance_median_m": float(np.median([v["min_distance_m"] for v in vals])),
                "min_distance_min_m": float(np.min([v["min_distance_m"] for v in vals])),
                "travel_time_median_s": float(np.median(times)) if times else None,
                "reached": sum(1 for v in vals if v["reached_goal"]),
                "violations": int(sum(v["violations"] for v in vals)),
                "fallbacks": int(sum(v["fallbacks"] for v in vals)),
            }
            if m != "infer" and "infer" in by_method:
                diffs = [
                    by_method["infer"][w]["travel_time_s"] - v["travel_time_s"]
                    for w, v in per_walk.items()
                    if w in by_method["infer"]
                    and v["travel_time_s"] is not None
                    and by_method["infer"][w]["travel_time_s"] is not None
                ]
                row["t_infer_minus_t_median_s"] = float(np.median(diffs)) if diffs else None
            rows.append(row)
    return rows


def write_report(results: list[dict[str, Any]], out: Path, command: str) -> list[dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    clean = [{k: v for k, v in r.items() if k != "trace"} for r in results]
    (out / "metrics.json").write_text(json.dumps(clean, indent=1))
    rows = summarise(clean)
    lines = [
        "# wary eval report",
        "",
        f"Command: `{command}`",
        "",
        "| environment | method | runs | median min distance (m) | smallest (m) | "
        "median travel time (s) | reached | violations | fallbacks | median T_infer - T (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['method']} | {r['runs']} | {_fmt(r['min_distance_median_m'])} | "
            f"{_fmt(r['min_distance_min_m'])} | {_fmt(r['travel_time_median_s'])} | "
            f"{r['reached']}/{r['runs']} | {r['violations']} | {r['fallbacks']} | "
            f"{_fmt(r.get('t_infer_minus_t_median_s'))} |"
        )
    walls = [r["wall_s"] for r in clean]
    sims = [r["sim_s"] for r in clean]
    lines += [
        "",
        f"{len(clean)} flights, {sum(sims):.0f} simulated seconds; the flights' own wall times "
        f"add up to {sum(walls):.0f} s (over all workers).",
    ]
    for key in ("forecast_p50_ms", "plan_p50_ms", "plan_max_ms", "forecast_max_ms"):
        v = [r[key] for r in clean if key in r]
        if v:
            lines.append(f"- {key}: median over flights {np.median(v):.2f}")
    for key in ("forecast_max_ms", "forecast_cpu_max_ms"):
        v = [r[key] for r in clean if key in r]
        if v:
            lines.append(f"- {key}: largest over flights {max(v):.2f}")
    lines += flight_table(clean)
    lines += _paper_drone_table(clean)
    (out / "report.md").write_text("\n".join(lines) + "\n")
    _plots(clean, out)
    return rows


def _paper_drone_table(results: list[dict[str, Any]]) -> list[str]:
    """Per run of the paper's study: ours beside what the paper's own drone did on that run."""
    rs = [r for r in results if "paper_min_distance_m" in r]
    if not rs:
        return []
    methods = [m for m in METHODS if any(r["method"] == m for r in rs)]
    methods += sorted({r["method"] for r in rs} - set(methods))
    head = " | ".join(f"{m}: closest (m), time (s), entries" for m in methods)
    lines = [
        "",
        "## Beside the paper's drone, run by run",
        "",
        "The paper's drone's closest approach and travel time as its logger wrote them (time from "
        "the leg's start; in brackets from when it set off); ours from when our drone set off.",
        "",
        f"| run | paper: closest (m), time (s) | {head} |",
        "|---|---|" + "---|" * len(methods),
    ]
    by = {(r["walk"], r["method"]): r for r in rs}
    for w in sorted({r["walk"] for r in rs}):
        p = next(r for r in rs if r["walk"] == w)
        cells = []
        for m in methods:
            r = by.get((w, m))
            cells.append(
                "-"
                if r is None
                else f"{_fmt(r['min_distance_m'])}, "
                f"{_fmt(r['travel_time_s'], 1)}, {r['violations']}"
            )
        lines.append(
            f"| {w.replace('_positions.pkl', '')} | {_fmt(p['paper_min_distance_m'])}, "
            f"{_fmt(p['paper_travel_time_s'], 1)} ({_fmt(p['paper_flight_s'], 1)}) | "
            + " | ".join(cells)
            + " |"
        )
    return lines


def flight_table(results: list[dict[str, Any]]) -> list[str]:
    """The report's per-flight table: the outcome, the forecast's p50 / p99 / max wall time
    (in-flight timings: ``run_one`` warms every kernel and stencil set before its loop), its
    largest CPU time (this thread's: on a shared machine the wall time also holds the other
    jobs' share of the cores) and the plan's max, in milliseconds."""
    lines = [
        "",
        "Per flight (ms of the forecast and the plan, after the warm-up; wall clock but for "
        '"forecast max CPU"):',
        "",
        "| walk | environment | method | min distance (m) | travel time (s) | violations | "
        "fallbacks | forecast p50 | forecast p99 | forecast max | forecast max CPU | plan max |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r.get('walk', '-')} | {r.get('env', '-')} | {r['method']} | "
            f"{_fmt(r['min_distance_m'])} | {_fmt(r['travel_time_s'])} | {r['violations']} | "
            f"{r['fallbacks']} | {_fmt(r.get('forecast_p50_ms'), 1)} | "
            f"{_fmt(r.get('forecast_p99_ms'), 1)} | {_fmt(r.get('forecast_max_ms'), 1)} | "
            f"{_fmt(r.get('forecast_cpu_max_ms'), 1)} | {_fmt(r.get('plan_max_ms'), 1)} |"
        )
    return lines


def _plots(results: list[dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for env in sorted({r.get("env", "-") for r in results}):
        rs = [r for r in results if r.get("env", "-") == env]
        methods = [m for m in METHODS if any(r["method"] == m for r in rs)] or sorted(
            {r["method"] for r in rs}
        )
        fig, ax = plt.subplots(figsize=(5, 4))
        data = [[r["min_distance_m"] for r in rs if r["method"] == m] for m in methods]
        ax.boxplot(data, tick_labels=methods)
        ax.set_ylabel("minimum distance to the person (m)")
        ax.set_title(f"{env}: safety")
        fig.tight_layout()
        fig.savefig(out / f"{env}_min_distance.png", dpi=100)
        plt.close(fig)
        infer = {r["walk"]: r for r in rs if r["method"] == "infer"}
        fixed = [m for m in methods if m != "infer"]
        if infer and fixed:
            fig, ax = plt.subplots(figsize=(5, 4))
            diffs = []
            for m in fixed:
                d = []
                for r in rs:
                    if r["method"] != m or r["walk"] not in infer:
                        continue
                    ti, tf = infer[r["walk"]]["travel_time_s"], r["travel_time_s"]
                    if ti is not None and tf is not None:
                        d.append(ti - tf)
                diffs.append(d)
            ax.boxplot(diffs, tick_labels=[f"T_infer - T({m})" for m in fixed])
            ax.axhline(0.0, color="k", lw=0.8)
            ax.set_ylabel("travel time difference (s); below 0: inference faster")
            ax.set_title(f"{env}: efficiency")
            fig.tight_layout()
            fig.savefig(out / f"{env}_time_difference.png", dpi=100)
            plt.close(fig)
