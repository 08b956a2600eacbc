"""``wary bench --soak``: a short soak over the real processes checks that the report's fields are
meaningful numbers (the 600 s run is a benchmark, docs/bench.md); the long walk is continuous;
bad arguments are one-line errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import InputError
from companion.scenario import load_scenario
from tools.soak import (
    SoakSettings,
    companion_growth_after_first_min_mb,
    long_walk,
    memory_summary,
    rss_mb,
    soak,
)


def test_long_walk_is_continuous_inside_the_room_and_long_enough():
    sc = load_scenario("demo-crossing")
    w = long_walk(sc, 100.0, seed=3)
    dt = np.diff(w.t_s)
    assert w.t_s[-1] >= 100.0 and np.allclose(dt, dt[0])  # one rate, no pause in the stamps
    step_m = np.linalg.norm(np.diff(w.xy_m, axis=0), axis=1)
    assert step_m.max() < 2.0 * dt[0]  # no jump where laps join (walking < 2 m/s)
    assert all(sc.room.contains_xy(float(x), float(y)) for x, y in w.xy_m)
    # it crosses the drone's line (y = 0.8) on every lap
    crossings = np.sum(np.diff(np.sign(w.xy_m[:, 1] - sc.robot_start_m[1])) != 0)
    assert crossings >= 2 * int(w.source.rsplit("x", 1)[1])


def test_memory_summary_and_rss():
    t = [0.0, 10.0, 20.0, 30.0]
    m = [100.0, 101.0, 102.0, 103.0]  # 0.1 MB/s = 360 MB/h
    s = memory_summary(t, m)
    assert s["growth_mb"] == 3.0 and math.isclose(s["slope_mb_per_h"], 360.0, rel_tol=1e-6)
    assert memory_summary([], [])["start_mb"] is None
    import os

    assert rss_mb(os.getpid()) > 10.0  # this Python process
    assert rss_mb(2**22 + 7) is None  # no such process


def test_memory_growth_is_also_reported_past_the_first_minute():
    """A warm-up step of 30 MB in the first minute, then 0.5 MB over the next two: the figure
    issue 15 asks for is the 0.5, not the 30.5 that growth from t = 0 reports."""
    t = [0.0, 30.0, 60.0, 90.0, 120.0, 150.0, 180.0]
    m = [200.0, 230.0, 230.0, 230.2, 230.3, 230.4, 230.5]
    s = memory_summary(t, m)
    assert s["growth_mb"] == 30.5 and s["growth_after_first_min_mb"] == 0.5
    assert memory_summary(t[:2], m[:2])["growth_after_first_min_mb"] is None  # too short
    two = {"companion": s, "companion_core": memory_summary(t, [x + 100 for x in m])}
    assert companion_growth_after_first_min_mb(two) == 1.0
    two["companion_core"] = memory_summary(t[:2], m[:2])
    assert companion_growth_after_first_min_mb(two) is None


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"duration_s": -1.0}, "positive number"),
        ({"duration_s": float("nan")}, "positive number"),
        ({"duration_s": 2.0}, "at least 5 s"),
        ({"sample_period_s": 0.0}, "positive number"),
    ],
)
def test_bad_settings_are_clear_errors(kw, message):
    with pytest.raises(InputError, match=message):
        SoakSettings(**kw)


def test_cli_bad_soak_is_one_line_and_exit_2(capsys):
    from tools.cli import main

    assert main(["bench", "--soak", "1"]) == 2
    err = capsys.readouterr().err
    assert "at least 5 s" in err and len(err.strip().splitlines()) == 1


@pytest.mark.network
@pytest.mark.slow
def test_short_soak_reports_meaningful_numbers(tmp_path):
    r = soak(SoakSettings(duration_s=12.0, sample_period_s=1.0, goal_period_s=4.0), tmp_path,
             progress=None)  # fmt: skip
    print("\nsoak:", {k: v for k, v in r.items() if k != "memory"}, r["memory"])
    assert r["companion_exit"] == 0
    for name in ("companion", "companion_core", "sitl", "bridge"):
        m = r["memory"][name]
        assert 10.0 < m["start_mb"] < 2000.0 and 10.0 < m["end_mb"] < 2000.0, (name, m)
        assert math.isfinite(m["slope_mb_per_h"]) and m["max_mb"] >= m["end_mb"]
        assert m["growth_after_first_min_mb"] is None  # a 12 s soak has no minute past warm-up
    assert r["rss_growth_after_first_min_mb"] is None
    # the person at 20 Hz for (at least) the soak; nothing lost on loopback
    assert r["poses_received"] >= 0.8 * 20 * 12
    assert r["poses_accepted"] == r["poses_received"] - sum(r["poses_dropped"].values())
    assert r["poses_lost_in_transit"] == 0 and r["poses_logged"] == r["poses_accepted"]
    assert r["goals_sent"] >= 2 and not r["goals_dropped"]
    # setpoints at 50 Hz from takeoff to landing, all accepted
    assert r["setpoints_sent"] > 50 * 12
    assert r["setpoints_accepted_by_sitl"] == r["setpoints_sent"]
    assert 20.0 * 0.5 <= r["setpoint_gap_p99_ms"] <= r["max_setpoint_gap_ms"] < 5000.0
    # pose -> setpoint latency: positive, ordered, over the plans of the soak
    assert r["latency_count"] > 12 / 0.2 * 0.5
    assert 0.0 < r["latency_p50_ms"] <= r["latency_p99_ms"] <= r["latency_max_ms"] < 5000.0
    assert r["heartbeat_losses"] == 0 and r["core_errors"] == 0
    assert r["sitl_bound_violations"] == 0 and r["sitl_offboard_losses"] == 0
    assert r["plans"] > 12 / 0.2 * 0.5 and r["flight_log_mb"] > 0.0
