"""The companion's MAVLink pieces against a real pymavlink autopilot peer on 127.0.0.1."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from companion.mavlink.action import (
    Action,
    CommandError,
    CommandRejected,
    CommandTimeout,
    FlightMode,
    offboard_flight,
    px4_custom_mode,
    px4_mode_of,
    set_mode_params,
)
from companion.mavlink.heartbeat import AutopilotKind, Heartbeat, HeartbeatWatch, LinkEvent
from companion.mavlink.link import Link, LinkSettings, load_sign_key, mavlink2
from companion.mavlink.offboard import (
    TYPE_MASK_POS_VEL,
    TYPE_MASK_POS_VEL_YAW,
    GapStats,
    SetpointStreamer,
    latest_setpoint_cell,
    setpoint_fields,
)
from companion.mavlink.telemetry import LandedState, Telemetry
from companion.mavlink.vehicle import Vehicle, VehicleSettings
from tests.mavpeer import AutopilotPeer
from tests.netutil import free_port, wait_until

REPO = Path(__file__).resolve().parents[1]

# -- pure pieces -------------------------------------------------------------------------------


def test_px4_custom_modes():
    assert px4_custom_mode(6) == 0x00060000  # offboard
    assert px4_custom_mode(4, 3) == 0x03040000  # hold (AUTO.LOITER)
    assert px4_custom_mode(4, 6) == 0x06040000  # land
    assert px4_custom_mode(4, 2) == 0x02040000  # takeoff
    assert px4_mode_of(0x00060000) is FlightMode.OFFBOARD
    assert px4_mode_of(0x03040000) is FlightMode.HOLD
    assert px4_mode_of(0x06040000) is FlightMode.LAND
    assert px4_mode_of(0x00030000) is None  # POSCTL
    assert set_mode_params(AutopilotKind.PX4, FlightMode.HOLD) == (1.0, 4.0, 3.0)
    assert set_mode_params(AutopilotKind.ARDUPILOT, FlightMode.OFFBOARD) == (1.0, 4.0, 0.0)
    with pytest.raises(ValueError):
        px4_custom_mode(256)


def test_setpoint_fields_convert_enu_to_ned_and_refuse_nan():
    f = setpoint_fields([1.0, 2.0, 3.0], [0.1, 0.2, -0.3])
    assert f.pos_ned_m == (2.0, 1.0, -3.0)
    assert f.vel_ned_mps == pytest.approx((0.2, 0.1, 0.3))
    assert f.type_mask == TYPE_MASK_POS_VEL_YAW == 0x9C0
    assert setpoint_fields([0, 0, 1], [0, 0, 0], None).type_mask == TYPE_MASK_POS_VEL == 0xDC0
    with pytest.raises(ValueError, match="finite"):
        setpoint_fields([np.nan, 0.0, 1.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="3-vector"):
        setpoint_fields([0.0, 1.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="yaw"):
        setpoint_fields([0.0, 0.0, 1.0], [0.0, 0.0, 0.0], float("inf"))


def test_heartbeat_watch_lost_and_regained():
    w = HeartbeatWatch(timeout_s=1.5)
    assert w.check(0.0) is None and not w.alive
    assert w.beat(10.0) is LinkEvent.FIRST
    assert w.check(11.4) is None
    assert w.check(11.6) is LinkEvent.LOST and not w.alive
    assert w.check(12.0) is None  # reported once
    assert w.beat(13.0) is LinkEvent.REGAINED and w.losses == 1
    assert w.beat(13.5) is None


def test_gap_stats_percentiles():
    g = GapStats(keep=1000)
    for gap in [0.02] * 98 + [0.05, 0.1]:
        g.add(gap)
    s = g.summary()
    assert s["count"] == 100 and s["max_ms"] == pytest.approx(100.0)
    assert s["p50_ms"] == pytest.approx(20.0)
    assert 20.0 < s["p99_ms"] <= 100.0


@pytest.mark.parametrize(
    "url", ["serial:/dev/ttyS0", "udpin:127.0.0.1", "udpin:127.0.0.1:99999", "udpout::14540", ""]
)
def test_bad_urls_are_input_errors(url):
    with pytest.raises(ValueError, match="MAVLink URL"):
        LinkSettings(url=url)


# -- against the peer --------------------------------------------------------------------------


class Rig:
    """Companion pieces listening on a free UDP port; the peer sends to it."""

    def __init__(self, autopilot: int = mavlink2.MAV_AUTOPILOT_PX4, offboard_after_s=0.5):
        port = free_port(socket.SOCK_DGRAM)
        self.link = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}"))
        self.events: list[LinkEvent] = []
        self.hb = Heartbeat(self.link, timeout_s=0.6, rate_hz=5.0, on_event=self._event)
        self.peer = AutopilotPeer(
            f"udpout:127.0.0.1:{port}", autopilot=autopilot, offboard_after_s=offboard_after_s
        )
        self.port = port
        self.extra: list = []

    def _event(self, event, info):
        self.events.append(event)

    def close(self):
        for x in self.extra:
            x.close()
        self.peer.close()
        self.hb.close()
        self.link.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


@pytest.mark.network
def test_waits_for_px4_heartbeat_and_sends_onboard_heartbeat(rig):
    info = rig.hb.wait_autopilot(5.0)
    assert info.kind is AutopilotKind.PX4 and info.system_id == 1 and info.component_id == 1
    assert rig.link.target_system == 1 and rig.link.target_component == 1
    assert wait_until(lambda: len(rig.peer.heartbeats_in) >= 2, 5.0)
    hb = rig.peer.heartbeats_in[-1].msg
    assert hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
    assert hb.get_srcComponent() == mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
    assert rig.events[0] is LinkEvent.FIRST


@pytest.mark.network
def test_detects_ardupilot_and_uses_guided():
    r = Rig(autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    try:
        info = r.hb.wait_autopilot(5.0)
        assert info.kind is AutopilotKind.ARDUPILOT
        tel = Telemetry(r.link)
        r.extra.append(tel)
        Action(r.link, info.kind).start_offboard()
        assert tel.wait_mode(FlightMode.OFFBOARD, 3.0)  # GUIDED, mode number 4
        assert r.peer.custom_mode == 4
    finally:
        r.close()


@pytest.mark.network
def test_no_autopilot_is_a_clear_timeout():
    link = Link(LinkSettings(url=f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"))
    hb = Heartbeat(link)
    try:
        with pytest.raises(TimeoutError, match="no autopilot heartbeat"):
            hb.wait_autopilot(0.3)
    finally:
        hb.close()
        link.close()


@pytest.mark.network
def test_streamer_sends_ned_position_velocity_at_rate(rig):
    rig.hb.wait_autopilot(5.0)
    put, get = latest_setpoint_cell()
    put(([1.0, 2.0, 1.5], [0.25, -0.1, 0.0]))
    st = SetpointStreamer(rig.link, get, rate_hz=50.0)
    rig.extra.append(st)
    assert wait_until(lambda: len(rig.peer.setpoints) >= 40, 5.0)
    put(([-0.27, -0.8, 1.5], [0.0, 0.0, 0.0]))
    n0 = len(rig.peer.setpoints)
    assert wait_until(lambda: len(rig.peer.setpoints) >= n0 + 10, 5.0)
    first, last = rig.peer.setpoints[0].msg, rig.peer.setpoints[-1].msg
    assert first.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED
    assert first.type_mask == 0x9C0
    assert (first.x, first.y, first.z) == pytest.approx((2.0, 1.0, -1.5))
    assert (first.vx, first.vy, first.vz) == pytest.approx((-0.1, 0.25, 0.0))
    assert (last.x, last.y, last.z) == pytest.approx((-0.8, -0.27, -1.5))
    assert first.target_system == 1 and first.target_component == 1
    st.close()
    s = st.gaps.summary()
    assert s["count"] == st.sent - 1 >= 49  # one gap between each pair of sends
    assert 0.0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"]


@pytest.mark.network
def test_streamer_repeats_last_setpoint_when_source_fails(rig):
    rig.hb.wait_autopilot(5.0)
    calls = {"n": 0}

    def flaky():
        calls["n"] += 1
        if calls["n"] == 1:
            return ([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
        if calls["n"] % 2:
            raise RuntimeError("planner fell over")
        return None

    st = SetpointStreamer(rig.link, flaky, rate_hz=50.0)
    rig.extra.append(st)
    assert wait_until(lambda: len(rig.peer.setpoints) >= 20, 5.0)
    assert st.source_errors >= 5
    zs = {round(r.msg.z, 6) for r in rig.peer.setpoints}
    assert zs == {-1.0}


@pytest.mark.network
def test_streamer_never_sends_before_first_setpoint(rig):
    rig.hb.wait_autopilot(5.0)
    st = SetpointStreamer(rig.link, lambda: None, rate_hz=50.0)
    rig.extra.append(st)
    assert not wait_until(lambda: len(rig.peer.setpoints) > 0, 0.3)
    assert st.sent == 0


@pytest.mark.network
def test_offboard_flight_context_arms_flies_and_lands(rig):
    info = rig.hb.wait_autopilot(5.0)
    tel = Telemetry(rig.link)
    put, get = latest_setpoint_cell()
    put(([0.5, 1.0, 1.5], [0.0, 0.0, 0.0]))
    st = SetpointStreamer(rig.link, get)
    rig.extra += [st, tel]
    action = Action(rig.link, info.kind)
    # offboard before setpoints have streamed: the autopilot refuses (as PX4 does)
    with pytest.raises(CommandRejected, match="TEMPORARILY_REJECTED"):
        action.start_offboard()
    with offboard_flight(action, st.streaming_for_s, lambda: tel.wait_landed(5.0), 0.6):
        assert tel.wait(lambda s: s.armed and s.mode is FlightMode.OFFBOARD, 3.0)
        assert tel.wait(
            lambda s: s.pos_enu_m is not None and np.allclose(s.pos_enu_m, [0.5, 1.0, 1.5]), 3.0
        )
        assert tel.wait(lambda s: s.landed is LandedState.IN_AIR, 3.0)
    s = tel.state()
    assert s.landed is LandedState.ON_GROUND and not s.armed and s.mode is FlightMode.LAND
    cmds = [r.msg.command for r in rig.peer.commands]
    assert cmds.count(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM) == 2
    assert rig.peer.commands[-1].msg.param1 == 0.0  # the last command disarmed


@pytest.mark.network
def test_offboard_flight_lands_on_exception(rig):
    info = rig.hb.wait_autopilot(5.0)
    tel = Telemetry(rig.link)
    put, get = latest_setpoint_cell()
    put(([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]))
    st = SetpointStreamer(rig.link, get)
    rig.extra += [st, tel]
    with pytest.raises(KeyboardInterrupt):
        with offboard_flight(Action(rig.link, info.kind), st.streaming_for_s, None, 0.6):
            raise KeyboardInterrupt
    assert tel.wait_landed(3.0)


@pytest.mark.network
def test_command_rejected_and_timeout(rig):
    info = rig.hb.wait_autopilot(5.0)
    action = Action(rig.link, info.kind, ack_timeout_s=0.2, retries=2)
    with pytest.raises(CommandRejected, match="UNSUPPORTED"):
        action.command_long(mavlink2.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 0, 0, 0)
    rig.peer.silent_commands.add(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM)
    with pytest.raises(CommandTimeout, match="after 2 tries"):
        action.arm()
    confirmations = [
        r.msg.confirmation
        for r in rig.peer.commands
        if r.msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
    ]
    assert confirmations == [0, 1]


@pytest.mark.network
def test_heartbeat_loss_pauses_streaming_and_regain_resumes(rig):
    rig.hb.wait_autopilot(5.0)
    put, get = latest_setpoint_cell()
    put(([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]))
    st = SetpointStreamer(rig.link, get)
    rig.extra.append(st)
    lost, regained = threading.Event(), threading.Event()

    def on_event(event, info):
        if event is LinkEvent.LOST:
            st.pause()
            lost.set()
        elif event is LinkEvent.REGAINED:
            st.resume()
            regained.set()

    rig.hb._on_event = on_event
    assert wait_until(lambda: len(rig.peer.setpoints) > 10, 5.0)
    rig.peer.beating = False
    assert lost.wait(5.0) and not rig.hb.alive
    n_paused = st.sent
    assert not wait_until(lambda: st.sent > n_paused, 0.3)  # nothing while lost
    rig.peer.beating = True
    assert regained.wait(5.0) and rig.hb.alive
    assert wait_until(lambda: st.sent > n_paused + 10, 5.0)
    assert rig.hb.watch.losses == 1


@pytest.mark.network
def test_autopilot_restart_on_same_port_is_regained(rig):
    rig.hb.wait_autopilot(5.0)
    rig.peer.close()
    assert wait_until(lambda: not rig.hb.alive, 5.0)
    rig.peer = AutopilotPeer(f"udpout:127.0.0.1:{rig.port}")
    assert wait_until(lambda: rig.hb.alive, 5.0)
    assert rig.events == [LinkEvent.FIRST, LinkEvent.LOST, LinkEvent.REGAINED]
    # and our heartbeats reach the new peer (the link replies to the new address)
    assert wait_until(lambda: len(rig.peer.heartbeats_in) >= 1, 5.0)


@pytest.mark.network
def test_garbage_bytes_on_the_link_do_not_stop_it(rig):
    rig.hb.wait_autopilot(5.0)
    rng = random.Random(1)
    for _ in range(200):
        rig.peer.send_raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280))))
    before = rig.link.received
    assert wait_until(lambda: rig.link.received > before + 5, 5.0)
    assert rig.hb.alive and rig.link.callback_errors == 0


@pytest.mark.network
def test_companion_udpout_to_listening_autopilot():
    port = free_port(socket.SOCK_DGRAM)
    peer = AutopilotPeer(f"udpin:127.0.0.1:{port}")
    link = Link(LinkSettings(url=f"udpout:127.0.0.1:{port}"))
    hb = Heartbeat(link, rate_hz=5.0)
    try:
        # the listening peer learns our address from our heartbeat, then beats back
        assert hb.wait_autopilot(5.0).kind is AutopilotKind.PX4
        tel = Telemetry(link)
        assert tel.wait(lambda s: s.landed is LandedState.ON_GROUND, 3.0)
        tel.close()
    finally:
        hb.close()
        link.close()
        peer.close()


# -- against the real `wary sitl` ----------------------------------------------------------------


class SitlProcess:
    """`wary sitl` as a separate process sending to our listening link."""

    def __init__(self, port: int, *extra: str) -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        cmd = [sys.executable, "-m", "tools.cli", "sitl", "--mavlink", f"udpout:127.0.0.1:{port}"]
        self.proc = subprocess.Popen(
            [*cmd, "--quiet", *extra], env=env, stdout=subprocess.PIPE, text=True
        )

    def stop(self) -> str:
        """SIGINT (a clean stop); returns what it printed (its counters line)."""
        self.proc.send_signal(signal.SIGINT)
        try:
            out, _ = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


@pytest.mark.network
@pytest.mark.slow
def test_offboard_flight_against_wary_sitl():
    port = free_port(socket.SOCK_DGRAM)
    link = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}"))
    hb = Heartbeat(link)
    tel = Telemetry(link)
    sitl = SitlProcess(port)
    st = None
    try:
        info = hb.wait_autopilot(20.0)
        assert info.kind is AutopilotKind.PX4
        assert tel.wait(lambda s: s.pos_enu_m is not None, 5.0)
        start = tel.state().pos_enu_m
        assert tel.state().landed is LandedState.ON_GROUND
        put, get = latest_setpoint_cell()
        target = start + np.array([0.0, 0.0, 0.3])
        put((target, np.zeros(3)))
        st = SetpointStreamer(link, get)
        with offboard_flight(Action(link, info.kind), st.streaming_for_s, tel.wait_landed):
            assert tel.wait(lambda s: s.mode is FlightMode.OFFBOARD and s.armed, 3.0)
            assert tel.wait(lambda s: np.allclose(s.pos_enu_m, target, atol=0.05), 20.0)
            assert tel.wait(lambda s: s.landed is LandedState.IN_AIR, 3.0)
        assert tel.state().landed is LandedState.ON_GROUND
        assert tel.wait_armed(False, 5.0)
        assert st.gaps.summary()["count"] > 50
    finally:
        if st is not None:
            st.close()
        out = sitl.stop()
        hb.close()
        link.close()
    counters = json.loads(out.split("counters", 1)[1].strip().splitlines()[0])
    assert counters["setpoints_accepted"] > 50 and counters["bound_violations"] == 0


@pytest.mark.network
@pytest.mark.slow
def test_sitl_killed_and_restarted_is_lost_then_regained():
    """The Vehicle's failsafe against the real SITL: kill it, restart it on the same port."""
    port = free_port(socket.SOCK_DGRAM)
    put, get = latest_setpoint_cell()
    put(([-0.27, 2.24, 0.0], [0.0, 0.0, 0.0]))
    vehicle = Vehicle(VehicleSettings(link=LinkSettings(url=f"udpin:127.0.0.1:{port}")), get)
    sitl = SitlProcess(port)

    def happened(name: str) -> bool:
        return any(e.event == name for e in vehicle.events)

    try:
        vehicle.wait_autopilot()
        assert wait_until(lambda: vehicle.streamer.sent > 10, 5.0)
        sitl.kill()
        assert wait_until(lambda: happened("heartbeat_lost"), 10.0)
        sent_while_lost = vehicle.streamer.sent
        assert not wait_until(lambda: vehicle.streamer.sent > sent_while_lost, 0.3)
        sitl = SitlProcess(port)
        assert wait_until(lambda: happened("heartbeat_regained"), 20.0)
        # resumed in hold (no hold_failed event: the new autopilot ACKed it); setpoints flow again
        assert vehicle.telemetry.wait(lambda s: s.mode is FlightMode.HOLD, 5.0)
        assert wait_until(lambda: vehicle.streamer.sent > sent_while_lost + 10, 5.0)
        names = [e.event for e in vehicle.events]
        assert names == ["autopilot", "heartbeat_lost", "heartbeat_regained"], names
    finally:
        sitl.stop()
        vehicle.close()


# -- the assembled vehicle and its link failsafe ------------------------------------------------


@pytest.mark.network
def test_vehicle_failsafe_stops_streaming_on_loss_and_resumes_in_hold():
    port = free_port(socket.SOCK_DGRAM)
    put, get = latest_setpoint_cell()
    put(([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]))
    settings = VehicleSettings(
        link=LinkSettings(url=f"udpin:127.0.0.1:{port}"),
        heartbeat_timeout_s=0.6,
        heartbeat_rate_hz=5.0,
    )
    vehicle = Vehicle(settings, get)
    peer = AutopilotPeer(f"udpout:127.0.0.1:{port}")
    try:
        assert vehicle.wait_autopilot().kind is AutopilotKind.PX4
        with vehicle.flight():
            assert vehicle.telemetry.wait(lambda s: s.mode is FlightMode.OFFBOARD, 3.0)
            peer.beating = False
            assert wait_until(lambda: any(e.event == "heartbeat_lost" for e in vehicle.events))
            n = len(peer.setpoints)
            assert not wait_until(lambda: len(peer.setpoints) > n + 1, 0.3)  # stopped
            peer.beating = True
            assert wait_until(lambda: any(e.event == "heartbeat_regained" for e in vehicle.events))
            assert vehicle.telemetry.wait(lambda s: s.mode is FlightMode.HOLD, 3.0)
            assert peer.custom_mode == 0x03040000
            assert wait_until(lambda: len(peer.setpoints) > n + 10, 5.0)  # streaming again
        assert vehicle.telemetry.wait_landed(3.0)
        names = [e.event for e in vehicle.events]
        assert names[:3] == ["autopilot", "heartbeat_lost", "heartbeat_regained"]
        assert "error" not in names and "hold_failed" not in names
    finally:
        peer.close()
        vehicle.close()


@pytest.mark.network
def test_a_failing_event_handler_does_not_stop_our_heartbeat(rig):
    def boom(event, info):
        raise RuntimeError("handler bug")

    rig.hb._on_event = boom
    rig.hb.wait_autopilot(5.0)
    rig.peer.beating = False  # LOST: the handler raises on the heartbeat thread
    assert wait_until(lambda: rig.hb.handler_errors >= 1 and not rig.hb.alive, 5.0)
    n = len(rig.peer.heartbeats_in)
    assert wait_until(lambda: len(rig.peer.heartbeats_in) >= n + 3, 5.0)  # still beating
    assert isinstance(rig.hb.last_error, RuntimeError)


@pytest.mark.network
def test_offboard_flight_never_disarms_a_vehicle_that_has_not_landed(rig):
    info = rig.hb.wait_autopilot(5.0)
    tel = Telemetry(rig.link)
    put, get = latest_setpoint_cell()
    put(([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]))
    st = SetpointStreamer(rig.link, get)
    rig.extra += [st, tel]
    rig.peer.lands = False
    with pytest.raises(CommandError, match="did not report landing"):
        with offboard_flight(Action(rig.link, info.kind), st.streaming_for_s,
                             lambda: tel.wait_landed(0.5), 0.6):  # fmt: skip
            assert tel.wait_armed(True, 3.0)
    disarms = [
        r.msg
        for r in rig.peer.commands
        if r.msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and r.msg.param1 == 0.0
    ]
    assert disarms == [] and rig.peer.armed
    assert tel.state().mode is FlightMode.LAND


def test_sign_key_files(tmp_path):
    good = tmp_path / "k"
    good.write_text("  " + "ab" * 32 + "\n")
    assert load_sign_key(good) == bytes([0xAB]) * 32
    for text, what in (("ab" * 31, "64 hex"), ("zz" * 32, "64 hex")):
        (tmp_path / "bad").write_text(text)
        with pytest.raises(ValueError, match=what):
            load_sign_key(tmp_path / "bad")
    with pytest.raises(ValueError, match="cannot read"):
        load_sign_key(tmp_path / "missing")
    with pytest.raises(ValueError, match="32 bytes"):
        LinkSettings(sign_key=b"short")


@pytest.mark.network
@pytest.mark.slow
def test_signed_link_commands_a_signing_sitl_and_unsigned_or_wrong_keys_cannot(tmp_path):
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(os.urandom(32).hex())
    key = load_sign_key(key_file)
    port = free_port(socket.SOCK_DGRAM)
    sitl = SitlProcess(port, "--sign-key", str(key_file))
    links = []
    try:
        # unsigned: hears the autopilot, but its commands are dropped without an answer
        plain = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}"))
        links.append(plain)
        hb = Heartbeat(plain)
        links.append(hb)
        info = hb.wait_autopilot(20.0)
        with pytest.raises(CommandTimeout):
            Action(plain, info.kind, ack_timeout_s=0.3, retries=2).hold()
        hb.close()
        plain.close()
        links.clear()
        # signed with the right key: commands are acknowledged
        signed = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}", sign_key=key))
        hb = Heartbeat(signed)
        links += [hb, signed]
        info = hb.wait_autopilot(10.0)
        Action(signed, info.kind).hold()
        assert signed.bad_data == 0
        hb.close()
        signed.close()
        links.clear()
        # a wrong key: the autopilot's signed messages are refused, so no autopilot is seen
        wrong = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}", sign_key=os.urandom(32)))
        hb = Heartbeat(wrong)
        links += [hb, wrong]
        with pytest.raises(TimeoutError):
            hb.wait_autopilot(1.5)
        assert wrong.bad_data > 0
    finally:
        for x in links:
            x.close()
        out = sitl.stop()
    counters = json.loads(out.split("counters", 1)[1].strip().splitlines()[0])
    # the SITL refused exactly the unsigned link's two COMMAND_LONG tries
    assert counters["signing_refused_by_type"] == {"COMMAND_LONG": 2}, counters
