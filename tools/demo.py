"""``wary demo``: the whole system on this machine, as three separate processes on 127.0.0.1.

1. ``wary sitl`` (the PX4-like MAVLink quadrotor) on the floor at the scenario's robot start;
2. ``wary companion --config demo`` (``companion/configs/demo.toml``): it waits for the
   autopilot, streams setpoints, switches to offboard, arms, climbs to 1.5 m and waits for a
   person;
3. then ``wary mocap-bridge`` replays a person walking across the drone's path in the paper's room
   (scenario ``demo-crossing``: a generated walk, or ``--walk FILE``) on Zenoh.

The companion flies to its goal round her and lands; the demo then prints a summary and draws
the flight.  ``--autopilot ardupilot`` flies ArduPilot's own Copter SITL (``arducopter``, its
EKF3 and GUIDED position controller: ``tools.ardupilot_sitl``, docs/ardupilot.md) in place of
``wary sitl``, unsigned (the SITL has no key), and adds the autopilot's tracking error against
the reference the companion streamed, beside the bound the planner assumed.

Free ports are picked, so several demos can run side by side.  The MAVLink link is signed: the
demo writes a fresh key (``companion.mavlink.signing.make_key_file``, mode 0600) into its work dir
and gives it to both the SITL and the companion (``Rig(signed=False)`` for unsigned).

Where the numbers come from (all from the companion's MCAP flight log, ``flight.mcap``):

- the drone's true position: the SITL's LOCAL_POSITION_NED telemetry (50 Hz, converted to the
  room frame with ``frames.ned_to_enu`` by the companion), logged on ``/telemetry`` with the
  wall time it arrived;
- the person's true position: the poses the bridge replayed, as the companion accepted them
  (``/poses``: the walk's samples, stamped with the wall time they were due), interpolated;
- min distance, violations (telemetry samples inside the keep-out square of side l round the
  person) and travel time (from the first pose to the first telemetry sample within 0.1 m of the
  goal) are then computed exactly as ``tools.evaluate.run_one`` computes them in lockstep;
- setpoint gaps, drops per reason and the pose -> setpoint latency from the companion's
  ``summary`` line.

``--compare`` also runs ``tools.evaluate.run_one`` (the lockstep path, same core) on the same walk.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any

import numpy as np

from companion.errors import InputError
from companion.scenario import Scenario, load_scenario

REPO = Path(__file__).resolve().parents[1]
DEMO_SCENARIO = "demo-crossing"
DEMO_CONFIG = "demo"
ARDUPILOT_CONFIG = "ardupilot"  # companion/configs/ardupilot.toml
# ArduPilot's shaping limits for the planner's reference, whose velocity changes in steps: with
# its defaults (WPNAV_ACCEL 250 cm/s/s, PSC_JERK_XY 5 m/s/s/s) the tracking error exceeded the
# certificate's 0.146 m on 5 flights of 5, with these it stayed within on 6 of 6 (docs/ardupilot.md)
ARDUPILOT_DEMO_PARAMS: tuple[tuple[str, float], ...] = (("WPNAV_ACCEL", 500.0),
                                                        ("PSC_JERK_XY", 20.0))  # fmt: skip
ARRIVE_TOL_M = 0.1  # as tools.evaluate.EvalSettings.arrive_tol_m
DEMO_KEY_NAME = "mavlink.key"
AUTOPILOTS = ("sitl", "ardupilot")


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- the walk ------------------------------------------------------------------------------------


def demo_walk(scenario: Scenario, walk_path: str | None = None, seed: int = 0) -> Any:
    """The walk to replay: ``walk_path`` (any format tools.walkio reads) or the scenario's
    generated one (``generate:straight`` from its human start to its known goal)."""
    from tools.replay import check_in_room, load_walk_spec

    spec = walk_path or scenario.walk or "generate:straight"
    walk = load_walk_spec(spec, scenario, seed=seed)
    warning = check_in_room(walk, scenario.room)
    if warning:
        logging.getLogger(__name__).warning("%s", warning)
    return walk


def with_standing_tail(walk: Any, tail_s: float, seed: int = 0) -> Any:
    """The walk, then the person standing where she stopped for ``tail_s`` (sub-millimetre
    jitter, at the walk's rate): what ``tools.evaluate.run_one`` feeds after a recording ends,
    so that the tracker keeps seeing her instead of declaring her lost."""
    from tools.walkio import Walk, drop_repeats

    w = drop_repeats(walk)
    t = w.t_s - w.t_s[0]
    rate_dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.05
    rate_dt = min(max(rate_dt, 0.01), 0.1)
    t_after = np.arange(t[-1] + rate_dt, t[-1] + tail_s + 1e-9, rate_dt)
    jitter = np.random.default_rng(seed).normal(0.0, 3e-4, (t_after.size, 2))
    xy = np.concatenate([w.xy_m, w.xy_m[-1] + jitter])
    return Walk(w.person_id, np.concatenate([t, t_after]), xy, None, f"{w.source}+standing")


# -- the processes -------------------------------------------------------------------------------


class Proc:
    """A ``wary`` subcommand as a child process; its stdout lines are collected."""

    def __init__(self, name: str, argv: list[str], log_dir: Path) -> None:
        self.name = name
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        self._err: IO[str] = open(log_dir / f"{name}.stderr", "w")  # noqa: SIM115
        self._out: IO[str] = open(log_dir / f"{name}.stdout", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", *argv],
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
            env=env,
            cwd=str(log_dir),
        )
        self.lines: list[str] = []
        self.closed = False
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                if not self.closed:
                    self._out.write(line)
                    self._out.flush()
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, predicate: Callable[[str], bool], timeout_s: float) -> str | None:
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if predicate(line):
                        return line
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    return None
                self._cond.wait(min(left, 0.1))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int = signal.SIGINT) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def kill(self) -> None:
        if self.alive():
            self.proc.kill()
        self.proc.wait()

    def wait(self, timeout_s: float) -> int | None:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGINT, then SIGKILL after timeout_s."""
        self.signal(signal.SIGINT)
        rc = self.wait(timeout_s)
        if rc is None:
            self.kill()
            rc = self.proc.returncode
        self._reader.join(timeout=2.0)
        with self._cond:
            self._err.close()
            self._out.close()
            self.closed = True
        return int(rc)


@dataclass
class Rig:
    """SITL + companion + bridge on free loopback ports, in ``work_dir``."""

    scenario: Scenario
    work_dir: Path
    config: str = DEMO_CONFIG
    mav_port: int = 0
    zenoh_port: int = 0
    signed: bool = True  # a fresh key in work_dir for the SITL and the companion
    autopilot: str = "sitl"  # or "ardupilot": arducopter (tools.ardupilot_sitl), unsigned
    ardupilot_bin: str | None = None
    ardupilot_params: tuple[tuple[str, float], ...] = ()  # e.g. (("PSC_JERK_XY", 20.0),)

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise InputError(f"autopilot must be one of {AUTOPILOTS}, got {self.autopilot!r}")
        if self.autopilot == "ardupilot":
            self.signed = False
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.mav_port = self.mav_port or free_port(socket.SOCK_DGRAM)
        self.zenoh_port = self.zenoh_port or free_port()
        self.mav_url = f"udpin:127.0.0.1:{self.mav_port}"
        self.ardupilot: Any = None  # a tools.ardupilot_sitl.ArduCopterSitl once started
        self.sitl: Proc | None = None
        self.companion: Proc | None = None
        self.bridge: Proc | None = None
        self.log_path = self.work_dir / "flight.mcap"
        self.key_file: Path | None = self._key() if self.signed else None

    def _key(self) -> Path:
        """The demo's signing key: written once per work dir (mode 0600), reused after."""
        from companion.mavlink.signing import load_key_file, make_key_file

        path = self.work_dir / DEMO_KEY_NAME
        if path.exists():
            load_key_file(path)  # a key left by an earlier run here: still a key
        else:
            make_key_file(path)
        return path

    def _sign_args(self) -> list[str]:
        return [] if self.key_file is None else ["--sign-key", str(self.key_file)]

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start_sitl(self, *extra: str) -> Proc:
        x, y, _ = self.scenario.robot_start_m
        self.sitl = Proc(
            "sitl",
            ["sitl", "--mavlink", f"udpout:127.0.0.1:{self.mav_port}", f"--start={x},{y},0",
             "--quiet", *self._sign_args(), *extra],
            self.work_dir,
        )  # fmt: skip
        return self.sitl

    def start_ardupilot(self, say: Callable[[str], None]) -> None:
        """arducopter booted at the scenario's start (EKF ready, real time); the companion then
        connects to its TCP port."""
        from tools.ardupilot_sitl import ArduCopterSitl, ArduSettings, find_binary

        x, y, _ = self.scenario.robot_start_m
        settings = ArduSettings(find_binary(self.ardupilot_bin), self.work_dir / "ardupilot",
                                (float(x), float(y)), params=self.ardupilot_params)  # fmt: skip
        self.ardupilot = ArduCopterSitl(settings)
        self.ardupilot.start()
        self.mav_url = self.ardupilot.url
        say(f"wary demo: ArduPilot SITL instance {self.ardupilot.instance} on {self.mav_url} "
            "(booting at speedup 10, then real time)")  # fmt: skip
        self.ardupilot.wait_ready(say)

    def start_companion(self, *extra: str) -> Proc:
        self.companion = Proc(
            "companion",
            ["companion", "--config", self.config, "--mavlink",
             self.mav_url, "--listen", self.zenoh_endpoint,
             "--log", str(self.log_path),
             *(self._sign_args() or ["--allow-unsigned"]), *extra],
            self.work_dir,
        )  # fmt: skip
        return self.companion

    def start_bridge(self, walk_csv: Path, *extra: str) -> Proc:
        self.bridge = Proc(
            "bridge",
            ["mocap-bridge", "--walk", str(walk_csv), "--connect", self.zenoh_endpoint,
             "--quiet", *extra],
            self.work_dir,
        )  # fmt: skip
        return self.bridge

    def wait_phase(self, phase: str, timeout_s: float) -> bool:
        assert self.companion is not None
        return (
            self.companion.wait_line(lambda s: s == f"wary companion: phase {phase}", timeout_s)
            is not None
        )

    def companion_summary(self) -> dict[str, Any]:
        assert self.companion is not None
        for line in reversed(self.companion.lines):
            if line.startswith("wary companion: summary "):
                return dict(json.loads(line.split("summary ", 1)[1]))
        return {}

    def sitl_counters(self) -> dict[str, Any]:
        if self.sitl is None:
            return {}
        for line in reversed(self.sitl.lines):
            if "counters" in line:
                return dict(json.loads(line.split("counters", 1)[1]))
        return {}

    def close(self) -> None:
        for p in (self.bridge, self.companion, self.sitl):
            if p is not None and not p.closed:
                p.stop()
        if self.ardupilot is not None:
            self.ardupilot.stop()


# -- analysis ------------------------------------------------------------------------------------


def analyse_flight(
    log_path: Path, scenario: Scenario, person_id: str | None = None
) -> dict[str, Any]:
    """Min distance, violations, travel time from the flight log (module docstring).

    ``person_id``: whose poses are the person's truth (default: the first pose's id)."""
    from companion.flightlog import read_log

    tel_t, tel_p, pose_t, pose_xy, events = [], [], [], [], []
    land_t = math.inf
    for r in read_log(log_path):
        if r.topic == "/telemetry":
            tel_t.append(r.log_time_ns * 1e-9)
            tel_p.append(r.data["p"])
        elif r.topic == "/poses":
            if person_id is None:
                person_id = r.data["id"]
            if r.data["id"] != person_id:
                continue
            pose_t.append(float(r.data["t"]))
            pose_xy.append(r.data["p"][:2])
        elif r.topic == "/events":
            events.append((r.log_time_ns * 1e-9, r.data.get("text", "")))
            if r.data.get("text") == "phase landing" and not math.isfinite(land_t):
                land_t = r.log_time_ns * 1e-9
    out: dict[str, Any] = {"telemetry_samples": len(tel_t), "poses_logged": len(pose_t)}
    if not tel_t:
        return out
    tt = np.asarray(tel_t)
    tp = np.asarray(tel_p)
    out["robot_t_s"], out["robot_p_m"] = tt, tp
    if not pose_t:
        return out
    pt = np.asarray(pose_t)
    pxy = np.asarray(pose_xy)
    out["person_t_s"], out["person_xy_m"] = pt, pxy
    t0 = float(pt[0])
    sel = (tt >= t0) & (tt <= min(land_t, float(pt[-1])))
    if not np.any(sel):
        return out
    hx = np.interp(tt[sel], pt, pxy[:, 0])
    hy = np.interp(tt[sel], pt, pxy[:, 1])
    dx, dy = tp[sel, 0] - hx, tp[sel, 1] - hy
    d = np.hypot(dx, dy)
    half = 0.5 * scenario.keep_out_side_m
    i = int(np.argmin(d))
    goal = np.asarray(scenario.robot_goal_m)
    delay_s = float(getattr(scenario, "robot_start_delay_s", 0.0))
    at_goal = np.nonzero(np.linalg.norm(tp - goal, axis=1) <= ARRIVE_TOL_M)[0]
    at_goal = at_goal[tt[at_goal] >= t0 + delay_s]
    out.update(
        {
            "min_distance_m": float(d[i]),
            "min_distance_at_s": float(tt[sel][i] - t0),
            "min_robot_xy_m": tp[sel][i, :2].tolist(),
            "min_person_xy_m": [float(hx[i]), float(hy[i])],
            "violations": int(np.sum((np.abs(dx) < half) & (np.abs(dy) < half))),
            "travel_time_s": float(tt[at_goal[0]] - t0 - delay_s) if at_goal.size else None,
            "reached_goal": bool(at_goal.size),
            "t0_wall_s": t0,
        }
    )
    return out


def tracking_error(log_path: Path) -> dict[str, Any]:
    """The vehicle's own position (``/telemetry``: its LOCAL_POSITION_NED) against the reference
    the companion streamed (``/setpoint``, linearly interpolated at each telemetry time), from
    the end of the takeoff (phase ``ready``) to the landing: per-axis max and mean |error| (m).
    Telemetry is stamped when it arrived (a few ms after the autopilot measured it)."""
    from companion.flightlog import read_log

    sp_t, sp_p, tel_t, tel_p = [], [], [], []
    t_from, t_to = math.inf, math.inf
    for r in read_log(log_path):
        t = r.log_time_ns * 1e-9
        if r.topic == "/setpoint":
            sp_t.append(t)
            sp_p.append(r.data["p"])
        elif r.topic == "/telemetry":
            tel_t.append(t)
            tel_p.append(r.data["p"])
        elif r.topic == "/events" and r.data.get("text") == "phase ready":
            t_from = min(t_from, t)
        elif r.topic == "/events" and r.data.get("text") == "phase landing":
            t_to = min(t_to, t)
    if len(sp_t) < 2 or not tel_t or not math.isfinite(t_from):
        return {"tracking_samples": 0}
    st, sp = np.asarray(sp_t), np.asarray(sp_p)
    order = np.argsort(st)
    st, sp = st[order], sp[order]
    tt, tp = np.asarray(tel_t), np.asarray(tel_p)
    sel = (tt >= max(t_from, st[0])) & (tt <= min(t_to, st[-1]))
    if not np.any(sel):
        return {"tracking_samples": 0}
    ref = np.stack([np.interp(tt[sel], st, sp[:, k]) for k in range(3)], axis=1)
    err = np.abs(tp[sel] - ref)
    return {
        "tracking_samples": int(err.shape[0]),
        "max_tracking_error_m": np.round(err.max(axis=0), 4).tolist(),
        "mean_tracking_error_m": np.round(err.mean(axis=0), 4).tolist(),
        "p99_tracking_error_m": np.round(np.percentile(err, 99, axis=0), 4).tolist(),
    }


def tracking_summary(log_path: Path, comp: dict[str, Any]) -> dict[str, Any]:
    """``tracking_error`` plus the bound the planner assumed (the certificate's, per axis),
    whether the error stayed within it, and the companion's own tracking check."""
    from calibration.artifact import load_certificate

    out: dict[str, Any] = tracking_error(log_path) if log_path.exists() else {}
    bound = [round(float(b), 4) for b in load_certificate().bound_m]
    out["bound_m"] = bound
    err = out.get("max_tracking_error_m")
    out["within_bound"] = None if err is None else bool(np.all(np.asarray(err) <= bound))
    tr = comp.get("tracking", {})
    out["companion_tracking"] = {k: tr.get(k) for k in ("guarantee_holds", "max_observed_error_m",
                                                        "effective_bound_m", "widenings",
                                                        "landings")}  # fmt: skip
    return out


def plot_flight(
    path: Path, scenario: Scenario, flight: dict[str, Any], title: str, vehicle: str = "SITL"
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    r = scenario.room
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    ax.add_patch(Rectangle((r.x_min_m, r.y_min_m), r.x_max_m - r.x_min_m, r.y_max_m - r.y_min_m,
                           fill=False, lw=1.5, ec="k"))  # fmt: skip
    for ob in scenario.obstacles:
        ax.add_patch(Rectangle((ob.x_m[0], ob.y_m[0]), ob.x_m[1] - ob.x_m[0],
                               ob.y_m[1] - ob.y_m[0], color="0.8"))  # fmt: skip
    if "person_xy_m" in flight:
        h = flight["person_xy_m"]
        ax.plot(h[:, 0], h[:, 1], "-", color="tab:red", label="person (replayed)")
    if "robot_p_m" in flight:
        p = flight["robot_p_m"]
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:blue", label=f"drone ({vehicle} telemetry)")
    for g in scenario.goals_m:
        ax.plot(g[0], g[1], "*", color="tab:red", ms=12)
    s, g = scenario.robot_start_m, scenario.robot_goal_m
    ax.plot(s[0], s[1], "o", color="tab:blue", ms=8, label="drone start")
    ax.plot(g[0], g[1], "*", color="tab:blue", ms=12, label="drone goal")
    if "min_distance_m" in flight:
        l_m = scenario.keep_out_side_m
        hx, hy = flight["min_person_xy_m"]
        rx, ry = flight["min_robot_xy_m"]
        ax.add_patch(Rectangle((hx - l_m / 2, hy - l_m / 2), l_m, l_m, fill=False, ec="tab:red",
                               ls="--", label=f"keep-out (l = {l_m} m)"))  # fmt: skip
        ax.plot([hx, rx], [hy, ry], ":", color="k",
                label=f"min distance {flight['min_distance_m']:.2f} m")  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlim(r.x_min_m - 0.1, r.x_max_m + 0.1)
    ax.set_ylim(r.y_min_m - 0.1, r.y_max_m + 0.1)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# -- one flight ----------------------------------------------------------------------------------


def fly_demo(
    work_dir: Path,
    scenario_name: str = DEMO_SCENARIO,
    walk_path: str | None = None,
    seed: int = 0,
    tail_s: float = 12.0,
    timeout_s: float = 150.0,
    out: IO[str] | None = None,
    during: Callable[[Rig], None] | None = None,
    companion_args: tuple[str, ...] = (),
    autopilot: str = "sitl",
    ardupilot_bin: str | None = None,
    ardupilot_params: tuple[tuple[str, float], ...] = ARDUPILOT_DEMO_PARAMS,
) -> dict[str, Any]:
    """One demo flight over real processes; returns the summary (and the traces for plotting).

    ``during(rig)`` (tests) runs once the bridge has started, e.g. to kill it or send garbage.
    ``autopilot`` "ardupilot" flies arducopter (``ardupilot_bin``, default ../shared/ardupilot).
    """
    from tools.walkio import save_walk_csv

    say = (lambda s: print(s, file=out, flush=True)) if out is not None else (lambda s: None)
    scenario = load_scenario(scenario_name)
    walk = with_standing_tail(demo_walk(scenario, walk_path, seed), tail_s, seed)
    walk_csv = work_dir / "walk.csv"
    work_dir.mkdir(parents=True, exist_ok=True)
    save_walk_csv(walk_csv, walk)
    config = ARDUPILOT_CONFIG if autopilot == "ardupilot" else DEMO_CONFIG
    rig = Rig(scenario, work_dir, config, autopilot=autopilot, ardupilot_bin=ardupilot_bin,
              ardupilot_params=ardupilot_params)  # fmt: skip
    t_start = time.monotonic()
    try:
        if autopilot == "ardupilot":
            rig.start_ardupilot(say)
        else:
            say(f"wary demo: SITL (MAVLink udp 127.0.0.1:{rig.mav_port}, signed with "
                f"{rig.key_file}), companion (Zenoh {rig.zenoh_endpoint})")  # fmt: skip
            rig.start_sitl()
        rig.start_companion(*companion_args)
        if not rig.wait_phase("waiting_person", 240.0):  # (first run: numba compiles)
            raise RuntimeError(
                "the companion did not get ready (see "
                f"{work_dir / 'companion.stderr'}):\n" + "\n".join(_lines(rig.companion))
            )
        say("wary demo: drone hovering at its start; the person starts walking")
        rig.start_bridge(walk_csv)
        if during is not None:
            during(rig)
        assert rig.companion is not None
        rc = rig.companion.wait(max(1.0, timeout_s - (time.monotonic() - t_start)))
        if rc is None:
            say("wary demo: the companion did not finish in time; stopping it (it lands)")
            rig.companion.stop(30.0)
    finally:
        rig.close()
    wall_s = time.monotonic() - t_start
    comp = rig.companion_summary()
    flight = analyse_flight(rig.log_path, scenario, walk.person_id)
    gaps = comp.get("setpoint_gaps", {})
    poses = comp.get("poses", {})
    dropped = sum(v for k, v in poses.items() if k not in ("accepted", "received"))
    lat = comp.get("latency", {})
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "walk": walk_path or scenario.walk,
        "min_distance_m": flight.get("min_distance_m"),
        "travel_time_s": flight.get("travel_time_s"),
        "reached_goal": bool(flight.get("reached_goal", False)) and bool(comp.get("reached_goal")),
        "violations": flight.get("violations"),
        "max_setpoint_gap_ms": gaps.get("max_ms"),
        "setpoint_gap_p99_ms": gaps.get("p99_ms"),
        "poses_dropped": dropped,
        "poses_accepted": poses.get("accepted"),
        "latency_p50_ms": lat.get("e2e_p50_ms"),
        "latency_p99_ms": lat.get("e2e_p99_ms"),
        "transit_p50_ms": lat.get("transit_p50_ms"),
        "plans": comp.get("plans"),
        "fallbacks": comp.get("fallbacks"),
        "sitl_bound_violations": rig.sitl_counters().get("bound_violations"),
        "companion_exit": rig.companion.proc.returncode if rig.companion else None,
        "wall_s": wall_s,
        "autopilot": "ardupilot" if autopilot == "ardupilot" else "wary-sitl",
        "autopilot_params": dict(ardupilot_params),
        **tracking_summary(rig.log_path, comp),
    }
    summary["_flight"] = flight
    summary["_companion"] = comp
    summary["_walk"] = walk
    summary["_scenario"] = scenario
    summary["_rig"] = rig
    return summary


def _lines(p: Proc | None) -> list[str]:
    return [] if p is None else p.lines[-20:]


def public(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary without the private traces (JSON-able)."""
    return {k: v for k, v in summary.items() if not k.startswith("_")}


def core_clock_t0(log_path: str | os.PathLike[str]) -> tuple[float, str | None] | None:
    """The wall time of the companion's core time 0 and the id of the pose that set it (the
    flight log's ``/core_clock``), or None if the log has none."""
    from companion.flightlog import read_log

    for r in read_log(log_path):
        if r.topic == "/core_clock":
            return float(r.data["t0"]), r.data.get("id")
    return None


def first_seen_seq(log_path: str | os.PathLike[str]) -> int:
    """The bridge's sequence number of the first pose the companion's core saw (0 if none): the
    bridge may publish its first samples before its Zenoh session has reached the companion's,
    and an id seen once and forgotten before it became a person never reaches the core, whose
    clock starts at the first pose handed to it (``/core_clock``)."""
    from companion.flightlog import read_log

    clock = core_clock_t0(log_path)
    first: int | None = None
    for r in read_log(log_path):
        if r.topic != "/poses":
            continue
        if first is None:
            first = int(r.data.get("seq", 0))
        if clock is None:
            return first
        if r.data.get("id") == clock[1] and abs(float(r.data["t"]) - clock[0]) < 1e-6:
            return int(r.data.get("seq", 0))
    return first or 0


def walk_as_seen(summary: dict[str, Any]) -> Any:  # a tools.walkio.Walk
    """The replayed walk from the first sample the companion saw (``first_seen_seq``)."""
    walk = summary["_walk"]
    k = min(first_seen_seq(summary["_rig"].log_path), len(walk.t_s) - 1)
    z = None if walk.z_m is None else walk.z_m[k:]
    return replace(walk, t_s=walk.t_s[k:], xy_m=walk.xy_m[k:], z_m=z)


def compare_with_lockstep(summary: dict[str, Any]) -> dict[str, Any]:
    """``tools.evaluate.run_one`` on the same walk (the one the bridge replayed), from the first
    sample the companion saw."""
    from tools.evaluate import EvalSettings, run_one

    walk = walk_as_seen(summary)
    scenario = summary["_scenario"]
    r = run_one(scenario, walk, "infer", EvalSettings(extra_time_s=5.0))
    return {
        "min_distance_m": r["min_distance_m"],
        "travel_time_s": r["travel_time_s"],
        "violations": r["violations"],
        "reached_goal": r["reached_goal"],
    }


def bench_latency(work_dir: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """For ``wary bench``: one demo flight; pose published -> first setpoint sent from a plan
    that used it (median, p99, ms), its transit part (published -> received), and the largest
    setpoint gap (ms).  Takes about 45 s."""
    with tempfile.TemporaryDirectory(prefix="wary-bench-") as tmp:
        s = fly_demo(Path(work_dir) if work_dir else Path(tmp), tail_s=8.0)
    return {
        "latency_p50_ms": s["latency_p50_ms"],
        "latency_p99_ms": s["latency_p99_ms"],
        "transit_p50_ms": s["transit_p50_ms"],
        "max_setpoint_gap_ms": s["max_setpoint_gap_ms"],
        "setpoint_gap_p99_ms": s["setpoint_gap_p99_ms"],
        "min_distance_m": s["min_distance_m"],
        "violations": s["violations"],
    }


# -- the CLI -------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--walk", metavar="FILE", help="replay this walk instead of the bundled one"
    )
    parser.add_argument("--scenario", default=DEMO_SCENARIO, help="scenario (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generated walk")
    parser.add_argument("--json", metavar="OUT", help="write the summary as JSON")
    parser.add_argument(
        "--plot",
        metavar="OUT.png",
        default="wary-demo.png",
        help="the flight's picture [wary-demo.png]; --plot '' for none",
    )
    parser.add_argument(
        "--work-dir",
        metavar="DIR",
        help="write the flight log and the processes' output here, and keep them (default: a "
        "temporary directory, deleted at the end)",
    )
    parser.add_argument(
        "--keep",
        action="store_true",
        help="keep the temporary work directory (its path is printed at the end)",
    )
    parser.add_argument(
        "--compare", action="store_true", help="also run the lockstep evaluation on the same walk"
    )
    parser.add_argument(
        "--autopilot",
        choices=AUTOPILOTS,
        default="sitl",
        help="the vehicle: wary's own SITL, or ArduPilot's Copter SITL [%(default)s]",
    )
    parser.add_argument(
        "--ardupilot-bin",
        metavar="PATH",
        help="the arducopter binary (default ../shared/ardupilot/arducopter)",
    )
    parser.add_argument(
        "--ardupilot-param",
        metavar="NAME=VALUE",
        action="append",
        default=[],
        help="an ArduPilot parameter at boot (repeatable); the demo sets WPNAV_ACCEL=500 "
        "PSC_JERK_XY=20 (ArduPilot's defaults: 250 and 5)",
    )


def parse_params(items: list[str]) -> tuple[tuple[str, float], ...]:
    """``["PSC_JERK_XY=20", ...]`` over ``ARDUPILOT_DEMO_PARAMS`` -> ``(("PSC_JERK_XY", 20.0),
    ...)``; InputError for anything but NAME=NUMBER."""
    out: dict[str, float] = dict(ARDUPILOT_DEMO_PARAMS)
    for item in items:
        name, eq, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not (eq and name and name.replace("_", "").isalnum() and math.isfinite(number)):
            raise InputError(f"--ardupilot-param {item!r}: want NAME=NUMBER, e.g. PSC_JERK_XY=20")
        out[name.upper()] = number
    return tuple(out.items())


@contextlib.contextmanager
def demo_work_dir(work_dir: str | None, keep: bool, out: IO[str]) -> Iterator[Path]:
    """The demo's work directory: ``work_dir`` (made if needed, always kept), else a temporary
    one, deleted at the end unless ``keep``.  Says which at the start, and at the end where the
    flight log is (kept) or that the directory is gone (so no printed path leads nowhere)."""
    if work_dir:
        work, tmp = Path(work_dir), None
        try:
            work.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--work-dir {work}: cannot make it ({exc.strerror})") from None
        print(f"wary demo: work dir {work} (kept)", file=out, flush=True)
    else:
        tmp = tempfile.mkdtemp(prefix="wary-demo-")
        work = Path(tmp)
        what = "kept (--keep)" if keep else "deleted at the end; --keep or --work-dir DIR keeps it"
        print(f"wary demo: work dir {work} (temporary, {what})", file=out, flush=True)
    try:
        yield work
    finally:
        if tmp is None or keep:
            print(f"wary demo: flight log {work / 'flight.mcap'} (work dir {work} kept)",
                  file=out, flush=True)  # fmt: skip
        else:
            shutil.rmtree(tmp, ignore_errors=True)
            print(f"wary demo: deleted the temporary work dir {work}", file=out, flush=True)


def run(args: argparse.Namespace) -> int:
    if args.walk is not None and not Path(args.walk).exists():
        raise InputError(f"--walk {args.walk}: no such file")
    for opt in ("json", "plot"):
        v = getattr(args, opt)
        if v is not None and not Path(v).resolve().parent.is_dir():
            raise InputError(f"--{opt} {v}: directory {Path(v).resolve().parent} does not exist")
    load_scenario(args.scenario)
    if args.autopilot == "ardupilot":
        from tools.ardupilot_sitl import find_binary

        find_binary(args.ardupilot_bin)  # a missing binary: one line, before anything starts
    params = parse_params(args.ardupilot_param)
    out = sys.stdout
    with demo_work_dir(args.work_dir, bool(getattr(args, "keep", False)), out) as work:
        s = fly_demo(work, args.scenario, args.walk, args.seed, out=out,
                     autopilot=args.autopilot, ardupilot_bin=args.ardupilot_bin,
                     ardupilot_params=params)  # fmt: skip
        pub = public(s)
        if args.compare:
            pub["lockstep"] = compare_with_lockstep(s)
        _print_summary(pub, out)
        if args.plot:
            f = s["_flight"]
            plot_flight(Path(args.plot), s["_scenario"], f,
                        f"wary demo ({s['_scenario'].name}): min distance "
                        f"{_fmt(pub['min_distance_m'])} m, travel {_fmt(pub['travel_time_s'])} s, "
                        f"{pub['violations']} violations",
                        "ArduPilot" if args.autopilot == "ardupilot" else "SITL")  # fmt: skip
            print(f"wary demo: picture {args.plot}", file=out)
        if args.json:
            Path(args.json).write_text(json.dumps(pub, indent=2, sort_keys=True) + "\n")
            print(f"wary demo: summary {args.json}", file=out)
    ok = bool(pub["reached_goal"]) and pub["violations"] == 0
    return 0 if ok else 1


def _fmt(v: Any, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _print_summary(s: dict[str, Any], out: IO[str]) -> None:
    lines = [
        f"  min distance       {_fmt(s['min_distance_m'], 3)} m",
        f"  travel time        {_fmt(s['travel_time_s'])} s (reached goal: {s['reached_goal']})",
        f"  violations         {s['violations']} (keep-out entries); SITL bound violations "
        f"{s['sitl_bound_violations']}",
        f"  setpoint gaps      max {_fmt(s['max_setpoint_gap_ms'])} ms, p99 "
        f"{_fmt(s['setpoint_gap_p99_ms'])} ms (50 Hz: 20 ms)",
        f"  pose -> setpoint   median {_fmt(s['latency_p50_ms'])} ms, p99 "
        f"{_fmt(s['latency_p99_ms'])} ms (transit median {_fmt(s['transit_p50_ms'])} ms)",
        f"  poses              {s['poses_accepted']} accepted, {s['poses_dropped']} dropped",
        f"  plans              {s['plans']} ({s['fallbacks']} fallbacks); wall {s['wall_s']:.1f} s",
    ]
    if s.get("max_tracking_error_m") is not None:
        verdict = "within" if s["within_bound"] else "EXCEEDS"
        if s.get("autopilot_params"):
            lines.append(f"  autopilot          {s['autopilot']} with {s['autopilot_params']}")
        lines.append(
            f"  tracking           max {s['max_tracking_error_m']} m, mean "
            f"{s['mean_tracking_error_m']} m per axis: {verdict} the bound the plan assumed "
            f"{s['bound_m']} m"
        )
        if not s["within_bound"]:
            lines.append(
                "  guarantee          NOT shown for this vehicle: its tracking error left the "
                "planner's box (docs/ardupilot.md)"
            )
    if "lockstep" in s:
        ls = s["lockstep"]
        lines.append(
            f"  lockstep (eval)    min distance {_fmt(ls['min_distance_m'], 3)} m, travel "
            f"{_fmt(ls['travel_time_s'])} s, {ls['violations']} violations"
        )
    print("wary demo: summary\n" + "\n".join(lines), file=out, flush=True)
