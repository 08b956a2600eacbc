"""The pipeline core process (companion/daemon_core.py): what it keeps over a long flight.

docs/bench.md ("Soak") has the measurement these pin: the core's memory levels off after the
warm-up; what grows during it is one set of heading stencils per quantised heading.
"""

from __future__ import annotations

import gc
import math
import multiprocessing as mp
import threading

import numpy as np
import pytest

import companion.predictor as predictor_mod
from calibration.artifact import load_certificate
from companion.daemon_core import ERRORS_KEPT, CoreProcess, _worker
from companion.pipeline import Pipeline, PipelineSettings
from companion.scenario import load_scenario


def _demo():  # type: ignore[no-untyped-def]
    sc = load_scenario("demo-crossing")
    return sc, np.asarray(load_certificate().bound_m, dtype=np.float64)


def _init(sc, bound_m):  # type: ignore[no-untyped-def]
    return {
        "settings": PipelineSettings(),
        "room": sc.room,
        "goals_m": np.asarray(sc.goals_m, dtype=np.float64),
        "bound_m": bound_m,
        "start_enu_m": np.asarray(sc.robot_start_m, dtype=np.float64),
        "warm_goal_enu_m": np.asarray(sc.robot_goal_m, dtype=np.float64),
    }


def _pipelines() -> int:
    gc.collect()
    return sum(isinstance(o, Pipeline) for o in gc.get_objects())


def test_worker_does_not_keep_its_warm_up_pipeline():
    """The warm-up pipeline (numba kernels loaded on a throw-away problem) is dropped once ready:
    it held a planner's search buffers (16 MB) and a predictor for the worker's whole life."""
    sc, bound_m = _demo()
    before = _pipelines()
    conn, child = mp.Pipe()  # the worker's real pipe, the worker in a thread of this process
    th = threading.Thread(target=_worker, args=(child, _init(sc, bound_m)), daemon=True)
    th.start()
    try:
        assert conn.poll(180.0), "core not ready"
        assert conn.recv() == ("ready", None)
        assert _pipelines() - before == 0
        conn.send(("reset", np.asarray(sc.robot_start_m, dtype=np.float64), 0.0))
        conn.send(("summary",))  # answered after the reset: the flight's pipeline exists
        assert conn.poll(30.0)
        assert conn.recv()[0] == "summary"
        assert _pipelines() - before == 1
    finally:
        conn.send(("exit",))
        th.join(10.0)
    assert not th.is_alive()


def test_a_person_stamped_ahead_does_not_hold_back_the_others():
    """Two people, h1's clock 1 s ahead (the validator allows 2 s): her poses wait until core time
    reaches their stamps, but h0's, which arrived after them, are fed when they are due."""
    sc, bound_m = _demo()
    conn, child = mp.Pipe()
    th = threading.Thread(target=_worker, args=(child, _init(sc, bound_m)), daemon=True)
    th.start()
    try:
        assert conn.poll(180.0) and conn.recv() == ("ready", None)
        conn.send(("reset", np.asarray(sc.robot_start_m, dtype=np.float64), 0.0))
        fed = []
        for k in range(0, 50, 5):  # 0.1 s ticks over the first second
            t_s = k * 0.02
            poses = [  # arrival order: h1's pose (stamped t + 1 s), then h0's (stamped t)
                ("h1", round(t_s + 1.0, 6), 0.5, 1.5 + 0.1 * t_s, 0.0, 0.0),
                ("h0", round(t_s, 6), -0.5, 0.0 + 0.1 * t_s, 0.0, 0.0),
            ]
            conn.send(("tick", k, poses, None, math.inf, []))
            kind, res = conn.recv()
            assert kind == "tick", res
            fed.append(sum(res.verdicts.values()))
        # each tick feeds h0's pose of that tick (at tau = t); none of h1's is due within 1 s
        assert fed == [1] * 10
    finally:
        conn.send(("exit",))
        th.join(10.0)


def test_the_core_tells_the_daemon_when_a_person_walks_out_of_the_room():
    """The pipeline's notes reach the daemon with the tick that made them, once each, on the
    daemon's clock: she walks east at 0.5 m/s from 10 cm inside the wall to 30 cm past it (the
    validator lets poses up to 1 m outside through); the core runs on, no error."""
    sc, bound_m = _demo()
    r = sc.room
    conn, child = mp.Pipe()
    th = threading.Thread(target=_worker, args=(child, _init(sc, bound_m)), daemon=True)
    th.start()
    notes: list[tuple[float, str]] = []
    try:
        assert conn.poll(180.0) and conn.recv() == ("ready", None)
        conn.send(("reset", np.asarray(sc.robot_start_m, dtype=np.float64), 100.0))
        y_m = 0.5 * (r.y_min_m + r.y_max_m)
        for k in range(0, 60, 5):  # 0.1 s ticks
            t_s = k * 0.02
            x_m = r.x_max_m - 0.1 + 0.5 * t_s
            goal = np.asarray(sc.robot_goal_m, dtype=np.float64) if k == 0 else None
            conn.send(("tick", k, [("h0", t_s, x_m, y_m, 0.0, 0.0)], goal, 0.0, []))
            kind, res = conn.recv()
            assert kind == "tick", res
            notes += res.notes
        assert len(notes) == 1, notes
        t_note, text = notes[0]
        assert text.startswith("h0 is") and "outside the room" in text
        assert 100.2 <= t_note <= 101.2  # core time + the anchor: the daemon's clock
    finally:
        conn.send(("exit",))
        th.join(10.0)


@pytest.mark.slow
def test_core_process_keeps_only_the_latest_errors():
    """A core that fails every tick (here: ticks before the reset) sends a traceback every tick;
    the daemon keeps the latest ERRORS_KEPT of them and counts all."""
    sc, bound_m = _demo()
    core = CoreProcess(
        PipelineSettings(),
        sc.room,
        sc.goals_m,
        bound_m,
        np.asarray(sc.robot_start_m, dtype=np.float64),
        np.asarray(sc.robot_goal_m, dtype=np.float64),
    )
    try:
        n = 5 * ERRORS_KEPT
        for k in range(n):
            core.tick(k, [], None, math.inf)
            while core.in_flight:
                assert core.poll(10.0) is None  # an error is no result
        assert len(core.errors) == ERRORS_KEPT
        assert core.error_count == n
        assert all("tick before reset" in e for e in core.errors)
        assert core.alive
    finally:
        core.close()


def test_heading_stencils_level_off_once_every_heading_is_seen():
    """A person walking circles turns through every quantised heading each lap: the forecast
    builds one heading stencil set per quantum (plus the known goals' set), then reuses them.
    What the predictor keeps stays at most heading_quanta + 1 sets, however many laps."""
    sc, bound_m = _demo()
    st = PipelineSettings()
    r = sc.room
    centre = np.array([0.5 * (r.x_min_m + r.x_max_m), 0.5 * (r.y_min_m + r.y_max_m)])
    radius_m, speed_mps, rate_hz = 1.0, 1.0, 20.0
    lap_s = 2 * math.pi * radius_m / speed_mps
    p = Pipeline(st, r, sc.goals_m, bound_m, np.asarray(sc.robot_start_m), sc.robot_goal_m)
    dt_s = 0.02
    k_pose = 0

    def walk_to(t_end_s: float, k0: int) -> int:
        nonlocal k_pose
        k = k0
        while k * dt_s <= t_end_s + 1e-9:
            t = k * dt_s
            while k_pose / rate_hz <= t + 1e-9:
                a_rad = speed_mps * (k_pose / rate_hz) / radius_m
                xy_m = centre + radius_m * np.array([np.cos(a_rad), np.sin(a_rad)])
                p.on_pose("h0", k_pose / rate_hz, xy_m)
                k_pose += 1
            p.step(t)
            k += 1
        return k

    def kept() -> tuple[int, float]:
        """(sets this person uses, their MB); each one is the shared cache's own copy."""
        gc.collect()
        shared = {id(s) for s in predictor_mod._SHARED_STENCILS.values()}
        sets = {id(s): s for s in p.persons["h0"].predictor._memo.values()}
        assert set(sets) <= shared  # the memo never keeps alive what the cache let go
        return len(sets), sum(s.gather.nbytes for s in sets.values()) / 2**20

    k = walk_to(2 * lap_s, 0)
    n2, mb2 = kept()
    k = walk_to(6 * lap_s, k)
    n6, mb6 = kept()
    quanta = st.predictor.heading_quanta
    one_mb = mb6 / n6
    # every heading seen in two laps: 32 heading sets + the goals' (~2 MB each, demo room); the
    # shared cache holds them all (at least heading_quanta + 2 sets; beyond that, other sets of
    # this process within _SHARED_MAX_BYTES), so nothing is rebuilt or copied
    assert n2 >= quanta - 2
    assert n6 <= quanta + 1
    held = sum(s.gather.nbytes for s in predictor_mod._SHARED_STENCILS.values())
    assert (
        len(predictor_mod._SHARED_STENCILS) <= quanta + 2 or held <= predictor_mod._SHARED_MAX_BYTES
    )
    assert n6 - n2 <= 2 and mb6 - mb2 <= 2 * one_mb + 1e-9
    assert p.plans > 0
