"""The companion's failsafes over real processes on 127.0.0.1: the bridge killed mid-flight, the
SITL killed and restarted, garbage and a 2 kHz flood on the pose keys."""

from __future__ import annotations

import asyncio
import json
import signal
import time

import numpy as np
import pytest

from companion.config import load_config
from companion.flightlog import read_log
from companion.messages import GoalMessage, encode_goal
from companion.scenario import load_scenario
from companion.zenoh_io import ZenohSettings, open_session
from tools.demo import Rig, fly_demo, public

pytestmark = [pytest.mark.network, pytest.mark.slow]


def _events(log_path):
    return [(r.log_time_ns * 1e-9, r.data.get("text", "")) for r in read_log(log_path)
            if r.topic == "/events"]  # fmt: skip


SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # as tests/test_foxglove_view.py


async def _first_message(port: int, topic: str) -> tuple[dict, bytes]:
    """Subscribe to ``topic`` of the daemon's Foxglove server; the channel and one message."""
    import websockets

    url = f"ws://127.0.0.1:{port}"
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS) as ws:  # type: ignore[arg-type]
        channels: dict[str, dict] = {}
        while topic not in channels:
            msg = await asyncio.wait_for(ws.recv(), 5.0)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})
        ch = channels[topic]
        sub = {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}
        await ws.send(json.dumps(sub))
        while True:
            msg = await asyncio.wait_for(ws.recv(), 5.0)
            if isinstance(msg, bytes) and msg[0] == 0x01:  # MessageData
                return ch, msg[13:]


def test_bridge_killed_mid_flight_drone_holds_then_lands_on_sigterm(tmp_path):
    seen: dict[str, float] = {}
    live: dict[str, object] = {}

    def during(rig: Rig) -> None:
        # the live view: a WebSocket client subscribes and receives a forecast grid
        line = rig.companion.wait_line(lambda s: "foxglove live view" in s, 1.0)
        assert line is not None, rig.companion.lines
        port = int(line.rsplit(":", 1)[1])
        live["channel"], live["data"] = asyncio.run(_first_message(port, "/forecast"))
        time.sleep(1.0)  # she is walking towards the drone's line
        rig.bridge.kill()
        seen["kill_wall_s"] = time.time()
        time.sleep(5.0)  # the person is lost: she may be anywhere she could have walked
        seen["companion_alive"] = float(rig.companion.alive())
        seen["stop_wall_s"] = time.time()
        rig.companion.signal(signal.SIGTERM)

    s = fly_demo(tmp_path, tail_s=8.0, during=during, companion_args=("--foxglove", "0"))
    print("\nbridge killed:", public(s))
    assert live["channel"]["schemaName"] == "foxglove.Grid" and len(live["data"]) > 100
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


def test_zenoh_goal_then_sitl_killed_and_restarted_companion_resumes_in_hold(tmp_path):
    sc = load_scenario("demo-crossing")
    rig = Rig(sc, tmp_path)
    timeout_s = load_config(rig.config).mavlink.heartbeat_timeout_s  # 3 s, the shipped default
    new_goal = [sc.robot_start_m[0], sc.robot_start_m[1] + 0.8, sc.robot_start_m[2]]
    try:
        rig.start_sitl()
        rig.start_companion("--wait-for-person", "0")  # nobody comes: fly at once
        assert rig.wait_phase("ready", 90.0), rig.companion.lines
        session = open_session(ZenohSettings(connect=(rig.zenoh_endpoint,)))
        try:  # a goal on wary/drones/d0/goal replaces the config's
            payload = encode_goal(GoalMessage((new_goal[0], new_goal[1], new_goal[2])))
            for _ in range(8):
                session.put("wary/drones/d0/goal", payload)
                time.sleep(0.2)
        finally:
            session.close()
        time.sleep(1.0)  # on its way to the new goal
        rig.sitl.kill()
        kill_s = time.time()
        assert rig.wait_phase("link_lost", timeout_s + 7.0), rig.companion.lines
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
    # the loss was declared heartbeat_timeout_s after the SITL's last heartbeat (1 Hz: 0-1 s
    # before the kill; the watch checks every 0.1 s), and nothing was streamed while it was lost
    ev = _events(rig.log_path)
    lost_s = next(t for t, e in ev if e == "autopilot heartbeat lost")
    back_s = next(t for t, e in ev if e == "autopilot heartbeat regained")
    print(f"kill -> heartbeat lost {lost_s - kill_s:.2f} s (timeout {timeout_s:g} s)")
    assert timeout_s - 1.1 <= lost_s - kill_s <= timeout_s + 1.0, lost_s - kill_s
    sp_t = np.asarray([r.log_time_ns * 1e-9 for r in read_log(rig.log_path)
                       if r.topic == "/setpoint"])  # fmt: skip
    assert not np.any((sp_t > lost_s + 0.1) & (sp_t < back_s))
    assert counters["setpoints_accepted"] > 20  # the restarted SITL got our setpoints
    assert counters.get("bound_violations", 0) == 0
    tel = np.asarray([r.data["p"] for r in read_log(rig.log_path) if r.topic == "/telemetry"])
    # it turned to the Zenoh goal (north) instead of the config's (east) before the SITL died.
    # It flies east at once from `ready` until the first put arrives (0.25 m/s: 0.1 m was seen on
    # a loaded machine); had it kept the config's goal it would be ~0.65 m east after the 2.6 s.
    assert any("goal from zenoh" in line for line in rig.companion.lines)
    assert tel[:, 1].max() > sc.robot_start_m[1] + 0.2
    assert np.abs(tel[:, 0] - sc.robot_start_m[0]).max() < 0.3
