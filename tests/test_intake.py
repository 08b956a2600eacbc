"""Zenoh intake: a garbage flood on the pose key over loopback is dropped, counted and logged."""

from __future__ import annotations

import json
import math
import random
import time

import pytest

from companion.flightlog import FlightLog, read_log
from companion.grid import Room
from companion.intake import GoalIntake, PoseIntake
from companion.messages import (
    GoalMessage,
    PoseMessage,
    ValidatorSettings,
    encode_goal,
    encode_pose,
    goal_key,
    pose_key,
)
from companion.zenoh_io import Publisher, ZenohSettings, open_session
from tests.netutil import free_port, wait_until

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)


@pytest.fixture
def sessions():
    ep = f"tcp/127.0.0.1:{free_port()}"
    daemon = open_session(ZenohSettings.listening(ep))
    sender = open_session(ZenohSettings.connecting(ep))
    yield daemon, sender
    sender.close()
    daemon.close()


def _pump_until_seen(pub: Publisher, intake, key: str, payload: bytes) -> None:
    def pump() -> bool:
        pub.put(key, payload)
        return len(intake.queue) > 0

    assert wait_until(pump, 10.0, 0.05)


@pytest.mark.network
def test_garbage_flood_dropped_counted_logged_and_good_poses_pass(sessions, tmp_path):
    daemon, sender = sessions
    got: list[tuple[str, float, tuple[float, float]]] = []
    log = FlightLog(tmp_path / "f.mcap")
    intake = PoseIntake(
        daemon,
        ROOM,
        lambda pid, t, xy: got.append((pid, t, (float(xy[0]), float(xy[1])))),
        log,
        # the poses below are published in a burst, stamped up to 1 s ahead of their arrival
        ValidatorSettings(max_rate_hz=400.0, burst=40.0, max_time_offset_s=30.0, ahead_tol_s=30.0),
    )
    pub = Publisher(sender)
    key = pose_key("h0")
    t0 = time.time()
    # warm-up: one good pose, so the route exists before the flood
    _pump_until_seen(pub, intake, key, encode_pose(PoseMessage("h0", t0, 0, (0.0, 0.0, 1.7))))
    intake.poll()
    rng = random.Random(0)
    good = [PoseMessage("h0", t0 + 0.1 + 0.1 * i, i + 1, (0.05 * i, 0.0, 1.7)) for i in range(10)]
    for i, m in enumerate(good):
        pub.put(key, encode_pose(m))
        pub.put(key, bytes(rng.randrange(256) for _ in range(20)))  # random bytes
        bad = json.loads(encode_pose(m))
        pub.put(key, json.dumps({**bad, "p": [math.nan, 0.0, 1.7]}).encode())  # NaN
        pub.put(key, json.dumps({**bad, "v": 2}).encode())  # wrong version
        pub.put(key, json.dumps({**bad, "t": m.t_s + 0.01, "p": [10.0, 0.0, 1.7]}).encode())
        pub.put(key, json.dumps({**bad, "t": m.t_s - 5.0}).encode())  # backwards
        if i == 0:
            pub.put(key, json.dumps({**bad, "t": m.t_s + 0.02, "p": [-1.5, 2.5, 1.7]}).encode())
    # 2 kHz-like flood for another person: 2000 valid, increasing, in one burst
    for j in range(2000):
        pub.put(pose_key("f1"), encode_pose(PoseMessage("f1", t0 + j / 2000, j, (1.0, 1.0, 1.0))))
    assert wait_until(lambda: intake.counters()["received"] >= 1 + 10 * 6 + 1 + 2000, 20.0)
    intake.poll()
    c = intake.counters()
    assert [g for g in got if g[0] == "h0"][1:] == [("h0", m.t_s, m.p_room_m[:2]) for m in good]
    assert c["not_json"] + c["bad_schema"] == 10
    assert c["non_finite"] == 10 and c["wrong_version"] == 10
    assert c["outside_room"] == 10  # 10 m along x leaves the room
    assert c["time_backwards"] == 10
    assert c["teleport"] == 1  # 3.6 m in 0.02 s
    # the flood arrives faster than 400 Hz: the bucket lets the burst and ~400 Hz through
    assert c["rate_limit"] > 0 and c["accepted"] - 11 + c["rate_limit"] == 2000
    log.close()
    recs = list(read_log(tmp_path / "f.mcap"))
    drops = [r.data["reason"] for r in recs if r.topic == "/poses_dropped"]
    assert drops.count("teleport") == 1 and drops.count("time_backwards") == 10
    assert sum(1 for r in recs if r.topic == "/poses") == c["accepted"]
    intake.close()


@pytest.mark.network
def test_goal_intake_keeps_latest_valid_goal(sessions):
    daemon, sender = sessions
    goals = GoalIntake(daemon, "d0", ROOM)
    pub = Publisher(sender)
    key = goal_key("d0")
    g1 = encode_goal(GoalMessage((0.0, 0.0, 1.5)))
    _pump_until_seen(pub, goals, key, g1)
    pub.put(key, b"{not json")
    pub.put(key, encode_goal(GoalMessage((50.0, 0.0, 1.5))))  # outside the room
    pub.put(key, encode_goal(GoalMessage((-0.27, -0.8, 1.5))))
    assert wait_until(lambda: len(goals.queue) >= 3, 5.0)
    time.sleep(0.1)
    assert goals.poll() == GoalMessage((-0.27, -0.8, 1.5))
    assert goals.goal == GoalMessage((-0.27, -0.8, 1.5))
    assert goals.dropped == {"not_json": 1, "outside_room": 1}
    assert goals.poll() is None and goals.goal is not None
    goals.close()


@pytest.mark.network
def test_poll_returns_the_poses_handed_on_with_their_arrival_times(sessions):
    """The intake returns what it hands to the pipeline, each pose with the wall time it
    arrived (the transit part of the daemon's latency report), in order, the poses held while
    the id was not yet a person included; garbage in between is not among them.  (Before, the
    daemon swapped the intake's queue for a one-item stand-in to learn a pose's arrival time.)"""
    daemon, sender = sessions
    # no callback: the returned list is the hand-on; the poses below are published in a burst,
    # stamped up to 0.8 s ahead of their arrival
    intake = PoseIntake(
        daemon, ROOM, settings=ValidatorSettings(max_time_offset_s=30.0, ahead_tol_s=30.0)
    )
    pub = Publisher(sender)
    key = pose_key("h0")
    t0 = time.time()
    _pump_until_seen(pub, intake, key, encode_pose(PoseMessage("h0", t0, 0, (0.0, 0.0, 1.7))))
    got = intake.poll()
    received = intake.counters()["received"]
    good = [PoseMessage("h0", t0 + 0.1 * (i + 1), i + 1, (0.05 * i, 0.0, 1.7)) for i in range(8)]
    for m in good:
        pub.put(key, encode_pose(m))
        pub.put(key, b"not a pose")
    assert wait_until(lambda: intake.counters()["received"] >= received + 16, 10.0)
    got += intake.poll()
    assert intake.counters()["not_json"] == 8
    last = [(p.t_s, tuple(p.xy_m)) for p in got][-len(good) :]
    assert last == [(m.t_s, m.p_room_m[:2]) for m in good]
    assert all(p.person_id == "h0" for p in got)
    rx = [p.rx_s for p in got]
    assert rx == sorted(rx) and t0 <= rx[0] and rx[-1] <= time.time()
    intake.close()
