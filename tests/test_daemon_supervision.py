"""Supervision of the daemon's own parts, over the real daemon flying our SITL on 127.0.0.1
(issue 14, findings 1 and 2; docs/daemon.md "Supervision").

The daemon runs in this process (so that a test can kill one of its threads, or break its pipe);
its core is the real child process, the vehicle the real ``wary sitl``, the Zenoh session real
on loopback.  Each fault is real: SIGKILL / SIGSTOP of the core process, its pipe shut down, a
thread ended by an exception raised in it, the streamer's tick lock held (a stall), the Zenoh
session closed, the log's file descriptor closed.  A recorder reads every setpoint the streamer
sends (its ``last_setpoint``, with the count of sends); the hold is the first moment after the
fault from which the streamed position stays put while setpoints keep flowing.

The Zenoh and log-writer faults end their flight in a landing: each has a flight of its own,
flown first (so that no other flight of this file is in the air meanwhile).  The restartable
faults share one flight (module fixture; the tests run in file order): after each, the core (or
the streamer) is restarted and the mission goes on from the hold, towards a new goal sent on
Zenoh.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import os
import signal
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion import cli
from companion.daemon import Daemon
from companion.daemon_core import TickResult
from companion.flightlog import read_log
from companion.messages import GoalMessage, encode_goal
from companion.planner import Plan
from companion.scenario import load_scenario
from companion.supervision import DEADLINES_S
from companion.zenoh_io import ZenohSettings, open_session
from tools.demo import Rig

pytestmark = [pytest.mark.network, pytest.mark.slow]

HOLD_WITHIN_S = 1.0  # issue 14: a death, or a stall past its deadline, is a hold within 1 s
GOALS_ENU_M = ([1.2, 0.8, 1.5], [-1.2, 0.8, 1.5])
SPEED_MPS = 0.25  # demo-crossing's robot speed: the reference's per-axis limit


class Lines:
    """The daemon's stdout, kept."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def write(self, s: str) -> int:
        self.lines.extend(x for x in s.splitlines() if x)
        return len(s)

    def flush(self) -> None:
        pass


@dataclass
class Recorder:
    """Every setpoint sent: (monotonic time seen, NED position, the streamer's send count)."""

    daemon: Daemon
    t_s: list[float] = field(default_factory=list)
    pos_ned_m: list[tuple[float, float, float]] = field(default_factory=list)
    sent: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._lock = threading.Lock()  # the three lists grow together
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last: Any = None
        while not self._stop.wait(0.002):
            sp = self.daemon.streamer
            f = sp.last_setpoint
            if f is not None and f is not last:
                last = f
                with self._lock:
                    self.t_s.append(time.monotonic())
                    self.pos_ned_m.append(f.pos_ned_m)
                    self.sent.append(sp.sent)

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(times, NED positions) of the sends so far, of the same length."""
        with self._lock:
            return np.asarray(self.t_s), np.asarray(self.pos_ned_m)

    def hold_after(self, t_fault_s: float, still_s: float = 0.5) -> float | None:
        """Seconds from the fault to the first send after it from which the position stays
        within 1 mm for ``still_s`` while sends go on (>= 40 per second)."""
        t, p = self._arrays()
        for i in np.nonzero(t >= t_fault_s)[0]:
            window = (t >= t[i]) & (t <= t[i] + still_s)
            if t[-1] < t[i] + still_s or window.sum() < 40 * still_s * 0.8:
                continue
            if np.max(np.abs(p[window] - p[i])) <= 1e-3:
                return float(t[i] - t_fault_s)
        return None

    def last_enu_m(self) -> np.ndarray:
        """The latest streamed position, room frame (ENU)."""
        with self._lock:
            n, e, d = self.pos_ned_m[-1]
        return np.array([e, n, -d])

    def moving_at(self, t_s: float) -> bool:
        """The streamed reference moved over the 0.2 s before ``t_s``."""
        t, p = self._arrays()
        w = (t >= t_s - 0.2) & (t <= t_s)
        return bool(w.sum() >= 2 and np.max(np.ptp(p[w], axis=0)) > 0.01)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


@dataclass
class Flight:
    rig: Rig
    daemon: Daemon
    out: Lines
    rec: Recorder
    thread: threading.Thread
    result: dict[str, int] = field(default_factory=dict)
    legs: int = 0
    mark: int = 0  # out.lines before the current leg's fault

    def wait(self, cond: Any, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"{what} within {timeout_s:g} s:\n" +
                                     "\n".join(self.out.lines[-30:]))  # fmt: skip
            time.sleep(0.02)

    def new_leg(self) -> None:
        """A goal on Zenoh (the other end of the room), then moving for 1.5 s: the mission."""
        here = self.rec.last_enu_m()
        goal = max(GOALS_ENU_M, key=lambda g: float(np.linalg.norm(np.asarray(g) - here)))
        self.legs += 1
        session = open_session(ZenohSettings(connect=(self.rig.zenoh_endpoint,)))
        try:
            payload = encode_goal(GoalMessage((goal[0], goal[1], goal[2])))
            deadline = time.monotonic() + 10.0
            while not np.allclose(self.daemon.goal_enu_m, goal) and time.monotonic() < deadline:
                session.put("wary/drones/d0/goal", payload)
                time.sleep(0.1)
        finally:
            session.close()
        self.wait(lambda: self.daemon.phase in ("mission", "at_goal"), 90.0, "the mission")
        time.sleep(1.5)
        assert self.rec.moving_at(time.monotonic()), "the reference does not move"
        self.mark = len(self.out.lines)

    def _since_leg(self) -> list[str]:
        return self.out.lines[self.mark :]

    def fault_line(self, part: str) -> str:
        """The fault said since the leg began (the first of the episode)."""
        self.wait(lambda: any(f"fault: {part}" in s for s in self._since_leg()), 5.0,
                  f"the {part} fault said")  # fmt: skip
        return next(s for s in self._since_leg() if f"fault: {part}" in s)

    def restarted(self, part: str) -> None:
        self.wait(lambda: any(s.startswith(f"wary companion: {part}") and " restarted;" in s
                              for s in self._since_leg()), 90.0, f"{part} restarted")  # fmt: skip

    def events(self) -> list[tuple[float, str]]:
        return [(r.log_time_ns * 1e-9, r.data.get("text", ""))
                for r in read_log(self.rig.log_path) if r.topic == "/events"]  # fmt: skip


def _config(rig: Rig) -> Any:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    # (the rig's SITL is signed: the daemon gets the rig's key)
    args = parser.parse_args(["--config", rig.config, "--mavlink",
                              f"udpin:127.0.0.1:{rig.mav_port}", "--listen", rig.zenoh_endpoint,
                              "--log", str(rig.log_path), "--wait-for-person", "0",
                              *rig._sign_args()])  # fmt: skip
    cfg = cli.build_config(args)
    # no landing at the goal: each test sends the next goal (a fault's landing is its own)
    return dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, land=False))


def _start(tmp_path: Path) -> Flight:
    rig = Rig(load_scenario("demo-crossing"), tmp_path)
    rig.start_sitl("--failsafe-land-after", "30")
    out = Lines()
    daemon = Daemon(_config(rig), out=out)  # type: ignore[arg-type]
    result: dict[str, int] = {}
    thread = threading.Thread(target=lambda: result.update(code=daemon.run()), daemon=True)
    thread.start()
    flight = Flight(rig, daemon, out, Recorder(daemon), thread, result)
    try:
        flight.wait(lambda: daemon.phase == "mission", 180.0, "the mission")
    except BaseException:
        _stop(flight)
        raise
    return flight


def _stop(flight: Flight) -> None:
    flight.daemon.stop_event.set()
    flight.thread.join(60.0)
    flight.rec.close()
    flight.rig.close()


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Flight]:
    f = _start(tmp_path_factory.mktemp("supervised"))
    try:
        yield f
    finally:
        _stop(f)


def _raise_in_thread(thread: threading.Thread) -> None:
    """End ``thread`` with a SystemExit raised in it (not caught by ``except Exception``)."""
    assert thread.ident is not None
    n = ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident),
                                                   ctypes.py_object(SystemExit))  # fmt: skip
    assert n == 1


def _assert_hold(flight: Flight, t_fault_s: float, within_s: float, what: str) -> float:
    time.sleep(within_s + 1.0)
    hold_s = flight.rec.hold_after(t_fault_s)
    print(f"\n{what}: hold {hold_s} s after the fault")
    assert hold_s is not None and hold_s <= within_s, (hold_s, flight.out.lines[-20:])
    return hold_s


def _restartable(flight: Flight, inject: Any, part: str, said: str, within_s: float) -> None:
    """On the shared flight: moving on a new leg, ``inject()`` (the fault); the hold within
    ``within_s``, ``said`` in the fault's line, the part restarted, and the next leg flown."""
    flight.new_leg()
    t_f = time.monotonic()
    inject()
    _assert_hold(flight, t_f, within_s, part)
    line = flight.fault_line(part)
    assert said in line, line
    flight.restarted(part)
    flight.new_leg()  # the mission goes on from the hold


def _landed_after_fault(tmp_path: Path, inject: Any, part: str) -> None:
    """A fresh flight; ``inject(daemon)`` breaks a part that is not restarted: the daemon holds
    within 1 s, says why, lands, and exits with status 1."""
    f = _start(tmp_path)
    try:
        f.new_leg()
        t_f = time.monotonic()
        inject(f.daemon)
        _assert_hold(f, t_f, HOLD_WITHIN_S, part)
        f.fault_line(part)
        f.thread.join(60.0)
        assert not f.thread.is_alive(), f.out.lines[-10:]
        st = f.daemon.telemetry.state()
        phases = [s for s in f.out.lines if "phase" in s][-3:]
        print(f"{part}: exit {f.result.get('code')}, {phases}")
        assert f.result.get("code") == 1
        assert "wary companion: phase landed" in f.out.lines
        assert st.pos_enu_m is not None and st.pos_enu_m[2] < 0.1
    finally:
        _stop(f)


def test_zenoh_session_closed_holds_within_1s_then_lands(tmp_path: Path) -> None:
    """No poses can come: the drone cannot see people, so it holds and lands."""
    _landed_after_fault(tmp_path, lambda d: d.session.close(), "zenoh")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_log_file_failing_holds_within_1s_then_lands(tmp_path: Path) -> None:
    """The flight log's file turns into /dev/full (every write: ENOSPC, a full disk)."""

    def disk_full(d: Daemon) -> None:
        assert d.log is not None
        full = os.open("/dev/full", os.O_WRONLY)
        os.dup2(full, d.log._file.fileno())
        os.close(full)

    _landed_after_fault(tmp_path, disk_full, "log_writer")


def test_core_process_sigkilled_holds_within_1s_restarts_and_flies_on(flight: Flight) -> None:
    """Finding 1: SIGKILL of the pipeline's child process.  Before, the core thread died on
    ConnectionResetError and the streamer flew the old plan to its end."""
    pid = flight.daemon.core.proc.pid  # type: ignore[union-attr]
    _restartable(flight, lambda: os.kill(pid, signal.SIGKILL), "core_process",
                 "killed by SIGKILL", HOLD_WITHIN_S)  # fmt: skip
    assert flight.daemon.core is not None and flight.daemon.core.proc.pid != pid


def test_core_pipe_shut_down_holds_within_1s_and_restarts(flight: Flight) -> None:
    """The daemon's end of the pipe shut down (the core then sees EOF and exits)."""

    def shut() -> None:
        core = flight.daemon.core
        assert core is not None
        sock = socket.socket(fileno=os.dup(core._conn.fileno()))
        sock.shutdown(socket.SHUT_RDWR)
        sock.close()

    _restartable(flight, shut, "core_", "pipe", HOLD_WITHIN_S)


def test_core_process_stalled_holds_within_1s_of_its_deadline(flight: Flight) -> None:
    pid = flight.daemon.core.proc.pid  # type: ignore[union-attr]
    # (the restart SIGKILLs it: no SIGCONT needed)
    within_s = DEADLINES_S["core_process"] + HOLD_WITHIN_S
    _restartable(flight, lambda: os.kill(pid, signal.SIGSTOP), "core_process",
                 "has not answered a tick", within_s)  # fmt: skip


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_core_loop_thread_killed_holds_within_1s_and_restarts(flight: Flight) -> None:
    _restartable(flight, lambda: _raise_in_thread(flight.daemon._core_thread), "core_loop",  # type: ignore[arg-type]
                 "core loop thread died", HOLD_WITHIN_S)  # fmt: skip


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_streamer_thread_killed_a_new_one_holds_within_1s(flight: Flight) -> None:
    old = flight.daemon.streamer
    _restartable(flight, lambda: _raise_in_thread(old._thread), "streamer",
                 "setpoint streamer thread died", HOLD_WITHIN_S)  # fmt: skip
    assert flight.daemon.streamer is not old and flight.daemon.streamer.alive


def test_streamer_stalled_a_new_one_holds_within_1s_of_its_deadline(flight: Flight) -> None:
    """Its tick lock held for 3 s: the thread waits, alive and silent."""
    old = flight.daemon.streamer

    def stall() -> None:
        threading.Thread(target=_hold_lock, args=(old._tick_lock, 3.0), daemon=True).start()

    _restartable(flight, stall, "streamer", "setpoint streamer stalled",
                 DEADLINES_S["streamer"] + HOLD_WITHIN_S)  # fmt: skip


def _hold_lock(lock: Any, seconds: float) -> None:
    with lock:
        time.sleep(seconds)


def _late_plan(flight: Flight, late_s: float) -> Plan:
    """A plan that started ``late_s`` ago where the reference was then, going the other way
    at the speed limit (as a min-risk fallback away from a person would)."""
    d = flight.daemon
    now = d.mono()
    t0 = now - late_s
    flown = d.cell.get()[0]  # (the plan being flown)
    start = flown.sample(max(t0, float(flown.times_s[0])))[0]
    heading = -np.sign(np.asarray(d.goal_enu_m) - start) * np.array([1.0, 0.0, 0.0])
    times = np.array([t0, t0 + 8.0])
    pos = np.stack([start, start + heading * SPEED_MPS * 8.0])
    return Plan(times_s=times, positions_enu_m=pos,
                velocities_enu_mps=np.stack([heading * SPEED_MPS, np.zeros(3)]),
                max_marginal=0.0, sum_marginal=0.0, fallback="min-risk", expansions=0,
                reached_goal=False, kind="fallback")  # fmt: skip


def test_late_plan_is_discarded_and_the_setpoint_never_jumps(flight: Flight) -> None:
    """Finding 2: a plan 3 s late (as the first fallback plan on an empty numba cache) comes in
    through the daemon's own result path.  Before, it was sampled at now: the reference jumped
    (0.96 m measured in the issue; 2 x 0.25 m/s x 3 s = 1.5 m at most here).  Now the gate at
    the setpoint boundary discards it and the core replans from the flown reference: the
    streamed setpoint never steps more than 0.25 m/s per axis times the time between sends."""
    flight.new_leg()
    d = flight.daemon
    t_feed = time.time()
    res = TickResult(d.mono(), True, False, {}, plan=_late_plan(flight, 3.0))
    d._on_result(res)  # (the core loop's own call, from this thread: one plan)
    time.sleep(2.0)
    d.log.flush()  # type: ignore[union-attr]
    sp = [
        (r.log_time_ns * 1e-9, r.data["p"])
        for r in read_log(flight.rig.log_path)
        if r.topic == "/setpoint" and t_feed - 1.0 <= r.log_time_ns * 1e-9 <= t_feed + 2.0
    ]
    t = np.array([a for a, _ in sp])
    p = np.array([b for _, b in sp])
    step_m = np.max(np.abs(np.diff(p, axis=0)), axis=1)
    excess_m = step_m - SPEED_MPS * np.diff(t)
    print(
        f"\nlate plan: largest setpoint step {step_m.max():.4f} m, largest excess over "
        f"{SPEED_MPS} m/s x dt {excess_m.max() * 1e3:.3f} mm ({len(t)} setpoints)"
    )
    assert len(t) > 100
    # (each setpoint is logged at the time it was sampled for: 10 um of rounding allowed)
    assert excess_m.max() <= 1e-5, excess_m.max()
    assert any("discarded late plan" in s for s in flight.out.lines)
    assert d.late_plans_discarded >= 1
    flight.new_leg()  # and the core flies on from the flown reference
