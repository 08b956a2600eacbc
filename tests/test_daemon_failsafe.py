"""The companion's failsafes over real processes on 127.0.0.1: the bridge killed mid-flight, the
SITL killed and restarted, garbage and a 2 kHz flood on the pose keys."""

from __future__ import annotations

import json
import math
import signal
import time

import numpy as np
import pytest
import zenoh

from companion.flightlog import read_log
from companion.scenario import load_scenario
from companion.zenoh_io import ZenohSettings, open_session
from tools.demo import Rig, fly_demo, public

pytestmark = [pytest.mark.network, pytest.mark.slow]


def _events(log_path):
    return [(r.log_time_ns * 1e-9, r.data.get("text", "")) for r in read_log(log_path)
            if r.topic == "/events"]  # fmt: skip


def test_bridge_killed_mid_flight_drone_holds_then_lands_on_sigterm(tmp_path):
    seen: dict[str, float] = {}

    def during(rig: Rig) -> None:
        time.sleep(3.0)  # she is walking towards the drone's line
        rig.bridge.kill()
        seen["kill_wall_s"] = time.time()
        time.sleep(5.0)  # the person is lost: she may be anywhere she could have walked
        seen["companion_alive"] = float(rig.companion.alive())
        seen["stop_wall_s"] = time.time()
        rig.companion.signal(signal.SIGTERM)

    s = fly_demo(tmp_path, tail_s=8.0, during=during)
    print("\nbridge killed:", public(s))
    assert seen["companion_alive"] == 1.0
    assert s["companion_exit"] == 0
    f = s["_flight"]
    t, p = f["robot_t_s"], f["robot_p_m"]
    # still flying (holding) when told to stop, then landed
    at_stop = p[np.searchsorted(t, seen["stop_wall_s"]) - 1]
    assert at_stop[2] > 1.0
    assert p[-1, 2] < 0.1
    # the plans after the person was lost are the planner's fallbacks (hold / min-risk)
    plans = [r.data for r in read_log(s["_rig"].log_path) if r.topic == "/plan"
             and r.log_time_ns * 1e-9 > seen["kill_wall_s"] + 2.0]  # fmt: skip
    assert plans and all(pl["fallback"] is not None or pl["kind"] != "goal" for pl in plans)
    assert not s["reached_goal"]
    # no violation while she was seen
    assert f["violations"] == 0
    texts = [e for _, e in _events(s["_rig"].log_path)]
    assert "stop requested" in texts and "phase landed" in texts


def test_sitl_killed_and_restarted_companion_survives_and_resumes_in_hold(tmp_path):
    sc = load_scenario("demo-crossing")
    rig = Rig(sc, tmp_path)
    try:
        rig.start_sitl()
        rig.start_companion("--wait-for-person", "120")
        assert rig.wait_phase("waiting_person", 90.0), rig.companion.lines
        rig.sitl.kill()
        assert rig.wait_phase("link_lost", 10.0), rig.companion.lines
        time.sleep(1.0)
        assert rig.companion.alive()
        rig.start_sitl()  # a fresh autopilot on the same port (on the ground, disarmed)
        assert rig.companion.wait_line(lambda s: "heartbeat regained" in s, 30.0)
        assert rig.wait_phase("hold", 10.0), rig.companion.lines
        time.sleep(1.5)  # setpoints flow again (in hold)
        assert rig.companion.alive()
        rig.companion.signal(signal.SIGTERM)
        assert rig.companion.wait(30.0) == 0
        rig.sitl.stop()
        counters = rig.sitl_counters()
    finally:
        rig.close()
    summary = rig.companion_summary()
    print("\nsitl restart:", summary["heartbeat_losses"], summary["setpoint_gaps"], counters)
    assert summary["heartbeat_losses"] == 1
    assert counters["setpoints_accepted"] > 20  # the restarted SITL got our setpoints
    assert counters.get("bound_violations", 0) == 0


def _garbage_sender(endpoint: str, stop_after_s: float, sent: dict[str, int]) -> None:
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
        time.sleep(max(0.0, stop_after_s))
    finally:
        sub.undeclare()
        session.close()


def test_garbage_and_flood_on_the_pose_keys_are_dropped_and_counted(tmp_path):
    sent: dict[str, int] = {}

    def during(rig: Rig) -> None:
        _garbage_sender(rig.zenoh_endpoint, 0.0, sent)

    s = fly_demo(tmp_path, tail_s=8.0, during=during)
    c = s["_companion"]["poses"]
    print("\ngarbage:", public(s), "\nsent:", sent, "\ncounted:", c)
    assert s["companion_exit"] == 0
    assert s["reached_goal"] and s["violations"] == 0
    assert c["not_json"] >= sent["random_bytes"]  # (some flood bytes may overflow the queue)
    assert c["non_finite"] >= sent["nan"]
    assert c["wrong_version"] >= sent["version"]
    assert c["outside_room"] >= sent["teleport_10m"]
    assert c["teleport"] >= sent["teleport_2m"]
    # a re-sent latest pose is a duplicate, or older than one accepted since
    assert c["time_backwards"] + c["duplicate"] >= sent["backwards"] + sent["duplicate"]
    flood = sent["flood_bytes"] + sent["flood_schema"]
    assert flood > 1500
    dropped = sum(v for k, v in c.items() if k not in ("accepted", "received"))
    assert dropped >= sum(sent.values()) - c["queue_overflow"]
    # the real person was tracked throughout: every pose she sent that was not rate limited
    assert c["accepted"] > 150
    assert math.isfinite(s["min_distance_m"]) and s["min_distance_m"] > 0.15
