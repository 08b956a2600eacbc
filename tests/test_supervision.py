"""The pure pieces of the daemon's supervision (companion/supervision.py) and the core's
carrying on from the flown plan (``Pipeline.adopt_flown``); the daemon over the SITL is in
tests/test_daemon_supervision.py."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from companion.pipeline import Pipeline, PipelineSettings, hold_plan
from companion.planner import PAPER_ROBOT_GOAL_ENU_M, PAPER_ROBOT_START_ENU_M, PAPER_ROOM
from companion.supervision import (
    DEADLINES_S,
    PAUSE_S,
    Beat,
    Fault,
    ReferenceGate,
    Supervisor,
    stall_fault,
    woke_late,
)

SPEED_MPS = 0.25


def test_gate_admits_what_the_reference_can_reach_and_no_more() -> None:
    gate = ReferenceGate(SPEED_MPS)
    p0 = np.array([0.0, 0.0, 1.5])
    assert gate.admit(0.0, p0 + 5.0)  # nothing sent yet: the first setpoint is free
    gate.sent(10.0, p0)
    # 20 ms at 0.25 m/s per axis: 5 mm on each axis at once is reachable, 5.1 mm is not
    assert gate.admit(10.02, p0 + np.array([0.005, -0.005, 0.005]))
    assert not gate.admit(10.02, p0 + np.array([0.0051, 0.0, 0.0]))
    assert gate.step_excess_m(10.02, p0 + np.array([0.0, 0.0, 0.96])) == pytest.approx(
        0.96 - 0.005 - 1e-6
    )
    gate.forget()  # a hold where the vehicle is: taken as it is
    assert gate.admit(10.04, p0 + 1.0)
    with pytest.raises(ValueError, match="reference speed"):
        ReferenceGate(0.0)


def test_stall_fault_only_past_the_deadline() -> None:
    beat = Beat()
    now = beat.last_mono_s
    deadline_s = DEADLINES_S["streamer"]
    assert stall_fault("streamer", beat, now + deadline_s - 0.01, "the streamer") is None
    f = stall_fault("streamer", beat, now + deadline_s + 0.05, "the streamer")
    assert f is not None and f.part == "streamer" and "no progress for" in f.cause


def test_supervisor_reports_a_dead_or_raising_part_once_per_episode() -> None:
    seen: list[Fault] = []
    state = {"dead": False}

    def check_core(now_s: float) -> Fault | None:
        return Fault("core_process", "killed by SIGKILL", now_s) if state["dead"] else None

    def check_log(now_s: float) -> Fault | None:
        raise OSError("No space left on device")

    sup = Supervisor([("core_process", check_core)], seen.append, period_s=0.005)
    sup.start()
    try:
        time.sleep(0.05)
        assert seen == []
        state["dead"] = True
        t0 = time.monotonic()
        while not seen and time.monotonic() - t0 < 1.0:
            time.sleep(0.002)
        found_s = time.monotonic() - t0
        time.sleep(0.05)  # still dead: the same episode, not reported again
        assert len(seen) == 1 and seen[0].cause == "killed by SIGKILL"
        assert found_s < 0.1, found_s
        sup.clear()  # restarted
        state["dead"] = False
        time.sleep(0.03)
        assert len(seen) == 1 and sup.active is None
    finally:
        sup.close()
    raising = Supervisor([("log_writer", check_log)], seen.append)
    f = raising.check_once(0.0)
    assert f is not None and f.part == "log_writer" and "No space left" in f.cause
    with pytest.raises(ValueError, match="supervisor period"):
        Supervisor([], seen.append, period_s=0.0)


def test_core_carries_on_from_the_flown_plan_and_its_next_plan_continues_it() -> None:
    """The daemon discarded a late plan and flies its current one: the core adopts it, replans
    at its next step, and that plan takes over where the flown reference is (the gate admits
    it) - a core left on its own late plan would make every later plan jump too."""
    start = np.array(PAPER_ROBOT_START_ENU_M)
    st = PipelineSettings(plan_ahead_s=0.15)
    core = Pipeline(st, PAPER_ROOM, [(-0.17, 2.60)], np.array([0.1, 0.1, 0.05]), start,
                    np.array(PAPER_ROBOT_GOAL_ENU_M))  # fmt: skip
    for n in range(20):
        core.step(n * 0.02)
    flown = hold_plan(start + np.array([0.03, 0.0, 0.0]), 0.3)  # not where the core's plan is
    core.adopt_flown(flown)
    assert core.plan is flown
    assert core.step(0.4)  # a replan at once
    gate = ReferenceGate(SPEED_MPS)
    gate.sent(0.4, flown.sample(0.4)[0])
    for t in (0.42, 0.5, 0.6):
        assert gate.admit(t, core.plan.sample(t)[0]), t
        gate.sent(t, core.plan.sample(t)[0])
    with pytest.raises(ValueError, match="finite"):
        core.adopt_flown(hold_plan(np.array([np.nan, 0.0, 1.5]), 0.5))


def test_a_pause_of_the_whole_process_is_not_a_stalled_part() -> None:
    """SIGSTOP of the daemon stops the supervisor and every part together; after SIGCONT the
    parts beat again within a tick, but the supervisor, waking first, saw each silent for the
    whole pause and restarted the core (4.8 s before the autopilot's failsafe was reported,
    tests/test_daemon_hostile.py).  Here the supervisor's own check blocks 0.6 s while the
    part does not beat, and the part beats again 50 ms after: no fault.  A part that stays
    silent after the pause is still a fault."""
    assert woke_late(0.0, 0.02 + PAUSE_S + 0.01, 0.02) and not woke_late(0.0, 0.2, 0.02)
    beat = Beat()
    beating = threading.Event()
    beating.set()
    stop = threading.Event()

    def part() -> None:
        while not stop.wait(0.005):
            if beating.is_set():
                beat.beat()

    calls = []

    def check(now_s: float) -> Fault | None:
        calls.append(now_s)
        if len(calls) == 3:  # the pause: the part and the supervisor stop together
            beating.clear()
            time.sleep(0.6)
            threading.Timer(0.05, beating.set).start()  # the part resumes a little later
            return None  # (the supervisor was paused between two checks)
        return stall_fault("streamer", beat, time.monotonic(), "the streamer")

    found: list[Fault] = []
    sup = Supervisor([("streamer", check)], found.append)
    worker = threading.Thread(target=part, daemon=True)
    worker.start()
    sup.start()
    try:
        time.sleep(1.2)
        assert found == [] and len(calls) > 10
        beating.clear()  # now it really stalls: found within its deadline
        time.sleep(DEADLINES_S["streamer"] + 0.2)
        assert len(found) == 1 and found[0].part == "streamer"
    finally:
        stop.set()
        sup.close()
