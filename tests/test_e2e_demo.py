"""End to end over real processes and sockets on 127.0.0.1: bridge -> Zenoh -> companion ->
MAVLink -> SITL (``tools.demo.fly_demo``), and the same flight against the lockstep evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tools.demo import compare_with_lockstep, fly_demo, public

pytestmark = [pytest.mark.network, pytest.mark.slow]


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    s = fly_demo(tmp_path_factory.mktemp("e2e"), tail_s=8.0)
    print("\ne2e flight:", public(s))
    return s


def test_drone_reaches_goal_round_the_crossing_person(flight):
    sc = flight["_scenario"]
    f = flight["_flight"]
    assert flight["companion_exit"] == 0
    assert flight["reached_goal"]
    assert flight["violations"] == 0
    assert flight["sitl_bound_violations"] == 0
    assert flight["poses_dropped"] == 0 and flight["poses_accepted"] > 150
    # she really crossed the drone's line (y = 0.8) between its start and goal ...
    h = f["person_xy_m"]
    y_line = sc.robot_start_m[1]
    i = int(np.argmax(h[:, 1] > y_line))
    assert h[0, 1] < y_line < h[-1, 1]
    assert sc.robot_start_m[0] < h[i, 0] < sc.robot_goal_m[0]
    # ... and the drone gave way: slower than the straight line, never inside the keep-out
    straight_s = abs(sc.robot_goal_m[0] - sc.robot_start_m[0]) / sc.robot_speed_mps
    assert flight["travel_time_s"] > straight_s + 0.5
    assert flight["min_distance_m"] > sc.keep_out_side_m / 2
    # the drone flew at the scenario's altitude and landed at the end
    p = f["robot_p_m"]
    assert np.max(p[:, 2]) == pytest.approx(sc.robot_start_m[2], abs=0.1)
    assert p[-1, 2] < 0.1
    # reported: pose -> setpoint latency and the largest setpoint gap (no timing assertion)
    assert flight["latency_p50_ms"] is not None and flight["latency_p99_ms"] is not None
    assert math.isfinite(flight["max_setpoint_gap_ms"])


def test_real_time_flight_agrees_with_lockstep_eval(flight):
    ls = compare_with_lockstep(flight)
    print("lockstep:", ls, "real time:", flight["min_distance_m"], flight["travel_time_s"])
    assert ls["reached_goal"] and ls["violations"] == 0
    # the same core on the same walk: minimum distance within a few centimetres
    assert abs(ls["min_distance_m"] - flight["min_distance_m"]) < 0.05
    assert abs(ls["travel_time_s"] - flight["travel_time_s"]) < 1.0
