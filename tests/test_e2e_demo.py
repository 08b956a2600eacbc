"""End to end over real processes and sockets on 127.0.0.1: bridge -> Zenoh -> companion ->
MAVLink -> SITL (``tools.demo.fly_demo``), and the same flight against the lockstep evaluation."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
import zenoh

from companion.zenoh_io import ZenohSettings, open_session
from tools.demo import Rig, compare_with_lockstep, fly_demo, public, walk_as_seen

pytestmark = [pytest.mark.network, pytest.mark.slow]


SENT: dict[str, int] = {}
SEEN: dict[str, bytes] = {}  # what the companion published on wary/drones/d0/* (last of each)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    # while she walks, garbage and a 2 kHz flood arrive on the pose keys: none of it may reach
    # the filter, so the flight must still match the lockstep run (which sees no garbage)
    def during(rig: Rig) -> None:
        _garbage_sender(rig.zenoh_endpoint, SENT)

    s = fly_demo(tmp_path_factory.mktemp("e2e"), tail_s=8.0, during=during)
    print("\ne2e flight:", public(s))
    return s


def test_drone_reaches_goal_round_the_crossing_person(flight):
    sc = flight["_scenario"]
    f = flight["_flight"]
    assert flight["companion_exit"] == 0
    assert flight["reached_goal"]
    assert flight["violations"] == 0
    assert flight["sitl_bound_violations"] == 0
    assert flight["poses_accepted"] > 150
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


def test_companion_publishes_state_plan_belief_forecast_and_logs_every_channel(flight):
    from companion.flightlog import read_log

    keys = {k.rsplit("/", 1)[1] for k in SEEN}
    assert {"state", "plan", "belief", "forecast"} <= keys
    fc = json.loads(SEEN["wary/drones/d0/forecast"])
    # the forecast's mass, past the near-field's first second (its mass-1 disc adds before)
    assert fc["total_mass"][-1] == pytest.approx(1.0, abs=0.01) and fc["peak"]
    assert fc["total_mass"][0] >= 1.0 - 0.01
    plan = json.loads(SEEN["wary/drones/d0/plan"])
    assert len(plan["t"]) == len(plan["p"]) >= 1 and plan["kind"]
    belief = json.loads(SEEN["wary/drones/d0/belief"])
    post = belief["people"]["h0"]["beta_posterior"]
    assert sum(post) == pytest.approx(1.0, abs=1e-6)
    topics: dict[str, int] = {}
    for r in read_log(flight["_rig"].log_path):
        topics[r.topic] = topics.get(r.topic, 0) + 1
    for t in ("/poses", "/poses_dropped", "/belief", "/plan", "/forecast", "/setpoint",
              "/telemetry", "/events", "/summary"):  # fmt: skip
        assert topics.get(t, 0) > 0, t
    assert topics["/poses_dropped"] >= 1000 and topics["/setpoint"] > 1000


def test_real_time_core_makes_the_lockstep_plans(flight):
    """The daemon runs the core on the lockstep grid (docs/daemon.md): replaying the pipeline on
    the same walk, as tools.evaluate.run_one does, gives the plans the daemon logged."""
    from calibration.artifact import load_certificate
    from companion.config import load_config
    from companion.daemon import _pipeline_settings
    from companion.flightlog import read_log
    from companion.pipeline import Pipeline

    recs = list(read_log(flight["_rig"].log_path))
    t0 = next(r.data["t0"] for r in recs if r.topic == "/core_clock")  # core time 0
    real = [(round(r.data["t"][0] - t0, 2), np.asarray(r.data["p"])) for r in recs
            if r.topic == "/plan"]  # fmt: skip
    cfg = load_config("demo")
    sc, w = cfg.scenario, walk_as_seen(flight)  # from the first pose the companion saw
    core = Pipeline(_pipeline_settings(cfg), sc.room, sc.goals_m, load_certificate().bound_m,
                    sc.robot_start_m, sc.robot_goal_m, t0_s=0.0)  # fmt: skip
    ts = w.t_s - w.t_s[0]
    lock, i = {}, 0
    for n in range(int(round(real[-1][0] / 0.02)) + 1):
        t = n * 0.02
        while i < len(ts) and ts[i] <= t + 1e-9:
            core.on_pose(w.person_id, float(ts[i]), w.xy_m[i])
            i += 1
        if core.step(t):
            step = max(1, len(core.plan.times_s) // 40)
            lock[round(t, 2)] = core.plan.positions_enu_m[::step]
    same = 0
    for t, p in real:
        q = lock.get(t)
        if q is not None and q.shape == p.shape and np.abs(q - p).max() < 0.01:
            same += 1
    seen = len(flight["_walk"].t_s) - len(w.t_s)
    print(f"plans identical to lockstep: {same} of {len(real)} (first {seen} samples unseen)")
    assert same >= 0.9 * len(real)


def test_real_time_flight_agrees_with_lockstep_eval(flight):
    ls = compare_with_lockstep(flight)
    print("lockstep:", ls, "real time:", flight["min_distance_m"], flight["travel_time_s"])
    assert ls["reached_goal"] and ls["violations"] == 0
    # the same core on the same walk: minimum distance within a few centimetres
    assert abs(ls["min_distance_m"] - flight["min_distance_m"]) < 0.05
    assert abs(ls["travel_time_s"] - flight["travel_time_s"]) < 1.0


def test_garbage_and_flood_on_the_pose_keys_are_dropped_and_counted(flight):
    s, sent = flight, SENT
    c = s["_companion"]["poses"]
    print("\ngarbage:", public(s), "\nsent:", sent, "\ncounted:", c)
    assert s["companion_exit"] == 0
    assert s["reached_goal"] and s["violations"] == 0
    assert c["not_json"] >= sent["random_bytes"]  # (some flood bytes may overflow the queue)
    assert c["non_finite"] >= sent["nan"]
    assert c["wrong_version"] >= sent["version"]
    assert c["outside_room"] >= sent["teleport_10m"]
    # a 2 m jump stamped with this process's clock is a teleport, unless a real pose stamped later
    # was accepted before it arrived: then it is older than that one and dropped as time_backwards
    # (checked first; seen once in CI: 2 teleports and one extra time_backwards of 3 sent)
    assert c["teleport"] >= 1
    # a re-sent latest pose is a duplicate, or older than one accepted since
    assert c["time_backwards"] + c["duplicate"] + c["teleport"] >= (
        sent["backwards"] + sent["duplicate"] + sent["teleport_2m"]
    )
    flood = sent["flood_bytes"] + sent["flood_schema"]
    assert flood > 1500
    dropped = sum(v for k, v in c.items() if k not in ("accepted", "received"))
    assert dropped >= sum(sent.values()) - c["queue_overflow"]
    # the real person was tracked throughout: every pose she sent that was not rate limited
    assert c["accepted"] > 150
    assert math.isfinite(s["min_distance_m"]) and s["min_distance_m"] > 0.15


def _garbage_sender(endpoint: str, sent: dict[str, int]) -> None:
    """Random bytes, NaN, wrong version, a 10 m and a 2 m teleport, time going backwards, a
    duplicate, and a 2 kHz flood, on the pose keys (while the real person walks).  Her latest
    accepted pose is read from the companion's state (wary/drones/d0/state)."""
    session = open_session(ZenohSettings(connect=(endpoint,)))
    latest: dict[str, dict] = {}

    def on_state(smp: zenoh.Sample) -> None:
        people = json.loads(smp.payload.to_bytes()).get("people", {})
        if "h0" in people:
            latest["h0"] = people["h0"]

    sub = session.declare_subscriber("wary/drones/d0/state", on_state)
    sub_all = session.declare_subscriber(
        "wary/drones/d0/*",
        lambda smp: SEEN.__setitem__(str(smp.key_expr), smp.payload.to_bytes()),
    )
    rng = np.random.default_rng(7)
    try:
        deadline = time.monotonic() + 10.0
        while "h0" not in latest and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "h0" in latest, "the companion's state never showed h0"

        def put(key: str, payload: bytes, what: str) -> None:
            session.put(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
            sent[what] = sent.get(what, 0) + 1

        k0 = "wary/humans/h0/pose"
        for _ in range(3):
            put(k0, rng.bytes(int(rng.integers(1, 300))), "random_bytes")
            h = latest["h0"]
            last = {"v": 1, "id": "h0", "t": h["t"], "seq": h["seq"], "frame": "room",
                    "p": h["p"], "q": None}  # fmt: skip
            put(k0, json.dumps(last).encode(), "duplicate")
            nan = b'{"v":1,"id":"h0","t":%.6f,"seq":1,"frame":"room","p":[NaN,0.5,1.7]}' % (
                time.time()
            )
            put(k0, nan, "nan")
            put("wary/humans/g1/pose", json.dumps(dict(last, id="g1", v=2)).encode(), "version")
            far = dict(last, t=time.time(), p=[last["p"][0] + 10.0, last["p"][1], last["p"][2]])
            put(k0, json.dumps(far).encode(), "teleport_10m")
            y2 = last["p"][1] + 2.0 if last["p"][1] < 0.5 else last["p"][1] - 2.0
            jump = dict(last, t=time.time(), p=[last["p"][0], y2, last["p"][2]])
            put(k0, json.dumps(jump).encode(), "teleport_2m")
            back = dict(last, t=last["t"] - 0.5)
            put(k0, json.dumps(back).encode(), "backwards")
            time.sleep(0.3)
        # 2 kHz flood for 1.5 s: junk, and valid-looking poses of a person with a fresh id each
        t_end = time.monotonic() + 1.5
        next_s = time.monotonic()
        i = 0
        while time.monotonic() < t_end:
            i += 1
            if i % 2:
                put(f"wary/humans/f{i % 5}/pose", rng.bytes(64), "flood_bytes")
            else:
                put(k0, b'{"v":1,"id":"h0","t":"soon","seq":0,"frame":"room","p":[0,0,1]}',
                    "flood_schema")  # fmt: skip
            next_s += 0.0005
            delay = next_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        time.sleep(1.0)  # a few more replans published
    finally:
        sub.undeclare()
        sub_all.undeclare()
        session.close()
