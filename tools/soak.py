"""``wary bench --soak SECONDS``: the whole loop for a long time, to see what creeps.

Three processes on 127.0.0.1, as ``wary demo`` starts them (``tools.demo.Rig``): ``wary sitl``,
``wary companion`` (the demo config with ``land = false``, so it stays up) and ``wary
mocap-bridge`` replaying one long generated walk: triangle walks (start -> goal a -> goal b ->
back to the start, :func:`tools.walkgen.triangle`, a new seed each lap) joined end to start, so
the person walks without a jump for the whole soak.  Every ``goal_period_s`` the soak sends the
drone a new goal on Zenoh (``wary/drones/<id>/goal``), alternately the scenario's robot goal and
its start, so it keeps flying round her and the planner keeps working.

Measured over the soak (the ``SECONDS`` after the drone is hovering and the bridge has started):

- memory: resident set size (``VmRSS`` in ``/proc``) of the companion, its pipeline core process,
  the SITL and the bridge, sampled every ``sample_period_s``: first and last sample, growth, and
  the least-squares slope in MB per hour;
- drops: poses dropped by the companion per reason, poses lost in transit (gaps in the
  bridge's sequence numbers among the poses the companion logged or dropped), goals dropped, the
  SITL's refused inputs and offboard-loss failsafes, heartbeat losses;
- setpoints: sent by the companion vs accepted by the SITL; the largest gap and its p99 (50 Hz:
  20 ms);
- latency: pose published -> first setpoint sent from a plan that used it, p50 / p99 / max
  (``companion.daemon.LatencyStats``, as ``tools.demo.bench_latency`` reports it).

Nothing is asserted here: speed and growth are reported (docs/bench.md has the measured run).
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from companion.config import CONFIG_DIR, load_config
from companion.errors import InputError
from companion.scenario import Scenario, load_scenario

SOAK_SCENARIO = "demo-crossing"
DEFAULT_SOAK_S = 600.0
WARMUP_S = 60.0  # memory growth is also reported from this far into the soak on


@dataclass(frozen=True)
class SoakSettings:
    """The soak's knobs (seconds, wall clock)."""

    duration_s: float = DEFAULT_SOAK_S
    sample_period_s: float = 2.0
    goal_period_s: float = 20.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("duration_s", "sample_period_s", "goal_period_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InputError(f"soak {name} must be a positive number of seconds, got {v!r}")
        if self.duration_s < 5.0:
            raise InputError(f"--soak: at least 5 s, got {self.duration_s:g}")


# -- the long walk -------------------------------------------------------------------------------


def long_walk(scenario: Scenario, min_duration_s: float, seed: int = 0) -> Any:
    """Triangle laps (a fresh seed each) from the scenario's human start via two points on the
    far side, joined end to start, until ``min_duration_s``: one continuous walk, no jump."""
    from tools import walkgen
    from tools.walkio import Walk

    start = tuple(scenario.human_start_m[:2]) if scenario.human_start_m else (-0.3, -0.95)
    goal_a = tuple(scenario.goals_m[0][:2])
    r = scenario.room
    goal_b = (r.x_max_m - 0.4, 0.5 * (r.y_min_m + r.y_max_m) + 0.6)  # east of the drone's line
    ts: list[np.ndarray] = []
    xys: list[np.ndarray] = []
    t_end, lap = 0.0, 0
    while t_end < min_duration_s:
        w = walkgen.triangle(start, goal_a, goal_b, seed=seed + lap, room=r, pause_s=2.0)
        dt = float(w.t_s[1] - w.t_s[0])
        t, xy = w.t_s, w.xy_m
        if ts:  # its first sample is where the previous lap ended
            t, xy = t[1:], xy[1:]
            t = t + t_end + dt - float(w.t_s[1])
        ts.append(t)
        xys.append(xy)
        t_end = float(ts[-1][-1])
        lap += 1
    return Walk("h0", np.concatenate(ts), np.vstack(xys), None, f"walkgen:triangle x{lap}")


# -- memory --------------------------------------------------------------------------------------


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process in MB (``/proc/PID/status`` VmRSS); None if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def child_pids(pid: int) -> list[int]:
    """Direct children of ``pid`` (from ``/proc/*/stat``)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[-1].split()
        if len(fields) > 1 and int(fields[1]) == pid:
            out.append(int(d))
    return out


def memory_summary(t_s: list[float], mb: list[float]) -> dict[str, float | None]:
    """First and last sample, growth from t = 0 and from the first sample at or after
    ``WARMUP_S`` (None in a soak shorter than that), and the least-squares slope (MB per hour)."""
    if not mb:
        return {"start_mb": None, "end_mb": None, "growth_mb": None, "slope_mb_per_h": None,
                "growth_after_first_min_mb": None}  # fmt: skip
    t, m = np.asarray(t_s), np.asarray(mb)
    late = np.flatnonzero(t >= WARMUP_S)

    def slope(sel: NDArray[np.bool_]) -> float:
        return float(np.polyfit(t[sel], m[sel], 1)[0]) * 3600 if np.sum(sel) > 2 else 0.0

    return {
        "start_mb": round(mb[0], 2),
        "end_mb": round(mb[-1], 2),
        "growth_mb": round(mb[-1] - mb[0], 2),
        # past the warm-up (caches, compiled kernels, the first plans): what a long flight adds
        "growth_after_first_min_mb": round(mb[-1] - float(m[late[0]]), 2) if late.size else None,
        "slope_mb_per_h": round(slope(np.ones(t.size, dtype=bool)), 2),
        # the second half alone: past the warm-up (caches, compiled kernels, first plans)
        "slope_second_half_mb_per_h": round(slope(t >= 0.5 * t[-1]), 2),
        "max_mb": round(max(mb), 2),
    }


def companion_growth_after_first_min_mb(memory: dict[str, dict[str, Any]]) -> float | None:
    """The companion's growth past the first minute: its main process plus its core process
    (None when either has no sample that late)."""
    total_mb = 0.0
    for name in ("companion", "companion_core"):
        v = memory[name].get("growth_after_first_min_mb")
        if v is None:
            return None
        total_mb += float(v)
    return round(total_mb, 2)


# -- the soak ------------------------------------------------------------------------------------


def _config(work: Path) -> Path:
    text = (CONFIG_DIR / "demo.toml").read_text()
    if "land = true" not in text:  # (the shipped config changed: say so rather than guess)
        raise RuntimeError("companion/configs/demo.toml has no 'land = true' to turn off")
    cfg = work / "soak.toml"
    cfg.write_text(text.replace("land = true", "land = false").replace(
        'path = "wary-flight.mcap"', 'path = "soak-flight.mcap"'))  # fmt: skip
    return cfg


def _transit_losses(log_path: Path) -> tuple[int, int]:
    """(poses the companion saw, sequence numbers missing among them) per the flight log."""
    from companion.flightlog import read_log

    seqs: dict[str, set[int]] = {}
    for r in read_log(log_path):
        if r.topic == "/poses":
            seqs.setdefault(str(r.data.get("id")), set()).add(int(r.data["seq"]))
    seen = sum(len(s) for s in seqs.values())
    missing = sum(max(s) - min(s) + 1 - len(s) for s in seqs.values() if s)
    return seen, missing


def soak(
    settings: SoakSettings, work_dir: Path, progress: IO[str] | None = sys.stderr
) -> dict[str, Any]:
    """Run the soak; returns the report (module docstring)."""
    from companion.messages import GoalMessage, encode_goal
    from companion.zenoh_io import ZenohSettings, open_session
    from tools.demo import Rig
    from tools.walkio import save_walk_csv

    sc = load_scenario(SOAK_SCENARIO)
    work_dir.mkdir(parents=True, exist_ok=True)
    walk = long_walk(sc, settings.duration_s + 60.0, settings.seed)
    walk_csv = work_dir / "soak-walk.csv"
    save_walk_csv(walk_csv, walk)
    cfg_path = _config(work_dir)
    drone_id = load_config(cfg_path).drone_id
    rig = Rig(sc, work_dir, config=str(cfg_path))
    rig.log_path = work_dir / "soak-flight.mcap"
    goals = [tuple(sc.robot_start_m), tuple(sc.robot_goal_m)]
    mem: dict[str, tuple[list[float], list[float]]] = {
        k: ([], []) for k in ("companion", "companion_core", "sitl", "bridge")
    }
    t_wall0 = time.monotonic()
    session = None
    try:
        rig.start_sitl()
        rig.start_companion()
        assert rig.companion is not None
        if not rig.wait_phase("waiting_person", 240.0):
            raise RuntimeError("the companion did not get ready: " + " | ".join(
                rig.companion.lines[-5:]))  # fmt: skip
        rig.start_bridge(walk_csv)
        session = open_session(ZenohSettings(connect=(rig.zenoh_endpoint,)))
        if not rig.wait_phase("mission", 30.0):
            raise RuntimeError("the mission did not start: " + " | ".join(rig.companion.lines[-5:]))
        start = time.monotonic()
        end = start + settings.duration_s
        goal_period_s = min(settings.goal_period_s, settings.duration_s / 3.0)
        next_sample, next_goal, k_goal = start, start + goal_period_s, 0
        bar = None
        if progress is not None:
            from tqdm import tqdm

            bar = tqdm(total=int(settings.duration_s), unit="s", desc="soak", file=progress,
                       leave=True, mininterval=1.0)  # fmt: skip
        done_s = 0
        while (now := time.monotonic()) < end:
            for p in (rig.sitl, rig.companion, rig.bridge):
                if p is None or not p.alive():
                    name = "?" if p is None else p.name
                    raise RuntimeError(f"the {name} process ended during the soak")
            if now >= next_sample:
                next_sample += settings.sample_period_s
                core = child_pids(rig.companion.proc.pid)
                pids = {
                    "companion": [rig.companion.proc.pid],
                    "companion_core": core,
                    "sitl": [rig.sitl.proc.pid] if rig.sitl else [],
                    "bridge": [rig.bridge.proc.pid] if rig.bridge else [],
                }
                for name, ps in pids.items():
                    vals = [v for v in (rss_mb(p) for p in ps) if v is not None]
                    if vals:
                        mem[name][0].append(now - start)
                        mem[name][1].append(sum(vals))
            if now >= next_goal:
                next_goal += goal_period_s
                k_goal += 1
                payload = encode_goal(GoalMessage(goals[k_goal % 2]))  # type: ignore[arg-type]
                for _ in range(3):
                    session.put(f"wary/drones/{drone_id}/goal", payload)
            if bar is not None and int(now - start) > done_s:
                bar.update(int(now - start) - done_s)
                done_s = int(now - start)
            time.sleep(0.1)
        if bar is not None:
            bar.update(int(settings.duration_s) - done_s)
            bar.close()
    finally:
        if session is not None:
            session.close()
        rig.close()  # the companion lands on SIGINT and prints its summary
    comp = rig.companion_summary()
    counters = rig.sitl_counters()
    memory = {k: memory_summary(*v) for k, v in mem.items()}
    poses = comp.get("poses", {})
    drops = {k: v for k, v in poses.items() if k not in ("accepted", "received") and v}
    seen, missing = _transit_losses(rig.log_path) if rig.log_path.exists() else (0, 0)
    gaps = comp.get("setpoint_gaps", {})
    lat = comp.get("latency", {})
    refused_keys = ("setpoints_refused", "bad_frames", "parser_errors", "signing_refused",
                    "unknown_command", "command_denied", "bad_command_params")  # fmt: skip
    return {
        "seconds": settings.duration_s,
        "wall_s": round(time.monotonic() - t_wall0, 1),
        "walk": walk.source,
        "goals_sent": k_goal,
        "memory": memory,
        # the companion (its main and its core process) past the first minute: issue 15's figure
        "rss_growth_after_first_min_mb": companion_growth_after_first_min_mb(memory),
        # every sample: [seconds into the soak, MB], to see where a growth happens
        "memory_samples": {
            k: [[round(t, 1), round(m, 2)] for t, m in zip(*v, strict=True)] for k, v in mem.items()
        },
        "poses_received": poses.get("received"),
        "poses_accepted": poses.get("accepted"),
        "poses_dropped": drops,
        "poses_lost_in_transit": missing,
        "poses_logged": seen,
        "goals_dropped": comp.get("goals_dropped", {}),
        "heartbeat_losses": comp.get("heartbeat_losses"),
        "core_errors": comp.get("core_errors"),
        "setpoints_sent": comp.get("setpoints_sent"),
        "setpoints_accepted_by_sitl": counters.get("setpoints_accepted"),
        "sitl_refused": {k: counters[k] for k in refused_keys if counters.get(k)},
        "sitl_offboard_losses": counters.get("offboard_loss", 0),
        "sitl_bound_violations": counters.get("bound_violations"),
        "max_setpoint_gap_ms": gaps.get("max_ms"),
        "setpoint_gap_p99_ms": gaps.get("p99_ms"),
        "latency_p50_ms": lat.get("e2e_p50_ms"),
        "latency_p99_ms": lat.get("e2e_p99_ms"),
        "latency_max_ms": lat.get("e2e_max_ms"),
        "latency_count": lat.get("count"),
        "transit_p50_ms": lat.get("transit_p50_ms"),
        "plans": comp.get("plans"),
        "fallbacks": comp.get("fallbacks"),
        "companion_exit": None if rig.companion is None else rig.companion.proc.returncode,
        # the daemon's phases in order (link_lost / resuming would show a heartbeat blip)
        "phases": []
        if rig.companion is None
        else [
            line.split("phase ", 1)[1]
            for line in rig.companion.lines
            if line.startswith("wary companion: phase ")
        ],  # fmt: skip
        "flight_log_mb": round(rig.log_path.stat().st_size / 2**20, 2)
        if rig.log_path.exists()
        else None,
    }


def print_report(r: dict[str, Any], out: IO[str]) -> None:
    def f(v: Any, d: int = 1) -> str:
        return "n/a" if v is None else f"{v:.{d}f}"

    lines = [f"[soak] {r['seconds']:g} s (wall {r['wall_s']:g} s), walk {r['walk']}, "
             f"{r['goals_sent']} goals sent"]  # fmt: skip
    for name, m in r["memory"].items():
        lines.append(f"  rss {name:15s} {f(m['start_mb'])} -> {f(m['end_mb'])} MB "
                     f"(growth {f(m['growth_mb'], 2)} MB; slope {f(m['slope_mb_per_h'], 1)} "
                     f"MB/h, second half {f(m.get('slope_second_half_mb_per_h'), 1)} "
                     f"MB/h; after the first minute {f(m.get('growth_after_first_min_mb'), 2)} "
                     "MB)")  # fmt: skip
    lines += [
        f"  poses              {r['poses_received']} received, {r['poses_accepted']} accepted, "
        f"dropped {r['poses_dropped'] or 0}, lost in transit {r['poses_lost_in_transit']}",
        f"  setpoints          {r['setpoints_sent']} sent, {r['setpoints_accepted_by_sitl']} "
        f"accepted by the SITL; largest gap {f(r['max_setpoint_gap_ms'])} ms, p99 "
        f"{f(r['setpoint_gap_p99_ms'])} ms",
        f"  pose -> setpoint   p50 {f(r['latency_p50_ms'])} ms, p99 {f(r['latency_p99_ms'])} ms, "
        f"max {f(r['latency_max_ms'])} ms over {f(r['latency_count'], 0)} plans",
        f"  faults             heartbeat losses {r['heartbeat_losses']}, core errors "
        f"{r['core_errors']}, SITL offboard losses {r['sitl_offboard_losses']}, refused "
        f"{r['sitl_refused'] or 0}, bound violations {r['sitl_bound_violations']}",
        f"  phases             {' '.join(r['phases'])}",
        f"  companion growth   {f(r.get('rss_growth_after_first_min_mb'), 2)} MB after the first "
        "minute (main + core process)",
    ]
    print("\n".join(lines), file=out, flush=True)


def run_soak(seconds: float, json_path: Path | None, work_dir: str | None = None) -> int:
    """``wary bench --soak SECONDS [--json OUT]``."""
    settings = SoakSettings(duration_s=float(seconds))
    if json_path is not None and not Path(json_path).resolve().parent.is_dir():
        raise InputError(f"--json {json_path}: directory does not exist")
    if work_dir:
        report = soak(settings, Path(work_dir))
    else:
        with tempfile.TemporaryDirectory(prefix="wary-soak-") as tmp:
            report = soak(settings, Path(tmp))
    print_report(report, sys.stdout)
    if json_path is not None:
        Path(json_path).write_text(json.dumps({"soak": report}, indent=2) + "\n")
        logging.getLogger(__name__).info("wrote %s", json_path)
    return 0 if report["companion_exit"] == 0 else 1
