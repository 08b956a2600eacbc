"""ArduPilot under wary (issue 16): telemetry asked for until it comes; a real arducopter flown.

- A MAVLink peer that says it is ArduPilot and never answers SET_MESSAGE_INTERVAL (nor sends a
  position): the companion keeps asking, then stops with one line naming LOCAL_POSITION_NED, how
  often it asked and that nothing answered, within its timeout (no hang).
- ArduPilot's own Copter SITL (``../shared/ardupilot/arducopter``, docs/ardupilot.md) flown by
  ``wary demo --autopilot ardupilot``: takeoff in GUIDED, the demo crossing, land; the arrival
  and the autopilot's tracking error against the streamed reference are checked.  Skipped, with
  the reason, when the binary is absent.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as m  # noqa: E402

from tools import ardupilot_sitl  # noqa: E402
from tools.demo import Proc, fly_demo, free_port, parse_params, public  # noqa: E402

TIMEOUT_S = 5.0  # the config's autopilot_timeout_s: heartbeat, then positions


class SilentArduPilot:
    """Heartbeats as ArduPilot Copter (GUIDED capable, disarmed) at 2 Hz; records every
    COMMAND_LONG; answers none and streams nothing else."""

    def __init__(self, url: str) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=1, source_component=1)
        self.interval_requests: list[tuple[float, int]] = []  # (rx monotonic s, message id)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._rx, self._tx)]
        for t in self._threads:
            t.start()

    def _tx(self) -> None:
        while not self._stop.wait(0.5):
            self.conn.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                         m.MAV_STATE_STANDBY)  # fmt: skip

    def _rx(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.05)
            if msg is not None and msg.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.interval_requests.append((time.monotonic(), int(msg.param1)))

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.conn.close()


def _config(tmp_path: Path) -> Path:
    cfg = tmp_path / "silent.toml"
    cfg.write_text(
        'drone_id = "d0"\nscenario = "demo-crossing"\n[mavlink]\nsigning = "off"\n'
        f"autopilot_timeout_s = {TIMEOUT_S}\n"
    )
    return cfg


@pytest.mark.network
@pytest.mark.slow
def test_silent_autopilot_gives_a_named_error_after_asking_for_positions(tmp_path: Path):
    port = free_port(socket.SOCK_DGRAM)
    comp = Proc("companion", ["companion", "--config", str(_config(tmp_path)), "--mavlink",
                              f"udpin:127.0.0.1:{port}", "--listen",
                              f"tcp/127.0.0.1:{free_port()}", "--log",
                              str(tmp_path / "f.mcap")], tmp_path)  # fmt: skip
    peer = SilentArduPilot(f"udpout:127.0.0.1:{port}")
    try:
        heard = comp.wait_line(lambda s: "autopilot ardupilot system 1" in s, 30.0)
        assert heard is not None, comp.lines
        t_heard = time.monotonic()
        rc = comp.wait(TIMEOUT_S + 8.0)
        t_end = time.monotonic()
    finally:
        comp.stop(5.0)
        peer.close()
    assert rc == 1, comp.lines
    errors = [s for s in comp.lines if s.startswith("wary companion: error:")]
    assert len(errors) == 1, comp.lines
    err = errors[0]
    assert "no LOCAL_POSITION_NED from the autopilot within 5 s" in err, err
    assert "SET_MESSAGE_INTERVAL" in err and "answers: none" in err, err
    # asked again every second until the timeout (not once, nor three times and then waited)
    pos_asks = [t for t, msg_id in peer.interval_requests if msg_id == 32]
    assert len(pos_asks) >= 5, peer.interval_requests
    assert max(b - a for a, b in zip(pos_asks, pos_asks[1:], strict=False)) < 1.6
    # the landed state (optional) asked for too, from a retry period on, as it never came
    ext_asks = [t for t, msg_id in peer.interval_requests if msg_id == 245]
    assert len(ext_asks) >= 3 and ext_asks[0] - pos_asks[0] > 0.8, peer.interval_requests
    # and gave up in time: the timeout plus the certificate query and start-up slack, no hang
    assert t_end - t_heard < TIMEOUT_S + 4.0, t_end - t_heard


def test_room_start_maps_onto_the_ekf_origin_offset():
    lat, lon = ardupilot_sitl.origin_offset_deg((-1.5, 0.8))
    # 0.8 m north -> the origin 0.8 m south of home; 1.5 m west -> the origin 1.5 m east
    north_m = -lat * ardupilot_sitl.EARTH_RADIUS_M * 3.141592653589793 / 180.0
    assert north_m == pytest.approx(0.8, abs=1e-9)
    assert lon > 0.0
    with pytest.raises(ardupilot_sitl.InputError, match="finite"):
        ardupilot_sitl.origin_offset_deg((float("nan"), 0.0))
    with pytest.raises(ardupilot_sitl.InputError, match="--ardupilot-bin"):
        ardupilot_sitl.find_binary("/nonexistent/arducopter")


@pytest.mark.parametrize("bad", ["PSC_JERK_XY", "=3", "PSC JERK=3", "A=nan", "A=1e999", "A=x"])
def test_bad_ardupilot_params_are_one_clear_error(bad: str):
    with pytest.raises(ardupilot_sitl.InputError, match="want NAME=NUMBER"):
        parse_params([bad])


def test_ardupilot_params_override_the_demo_limits():
    got = dict(parse_params(["psc_jerk_xy=5", "WPNAV_ACCEL=250", "ATC_RAT_RLL_P=0.2"]))
    assert got == {"WPNAV_ACCEL": 250.0, "PSC_JERK_XY": 5.0, "ATC_RAT_RLL_P": 0.2}


# Measured on six demo flights here with the demo's shaping limits (docs/ardupilot.md): max
# |error| 0.104-0.145 m (x), 0.057-0.127 m (y), 0.059-0.063 m (z), within the certificate's
# 0.146 / 0.072 m, but by 1.6 mm at worst; with ArduPilot's defaults 0.150-0.210 m (x).  The test
# asks for the measured range plus a margin for a loaded CI machine, not for the bound itself.
MAX_ERROR_XY_M = 0.20
MAX_ERROR_Z_M = 0.10


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.skipif(ardupilot_sitl.available() is not None,
                    reason=f"ArduPilot SITL absent: {ardupilot_sitl.available()}")  # fmt: skip
def test_wary_flies_arducopter_round_the_person_and_lands(tmp_path: Path):
    s = fly_demo(tmp_path, tail_s=6.0, timeout_s=120.0, autopilot="ardupilot")
    pub = public(s)
    assert pub["autopilot"] == "ardupilot"
    assert pub["autopilot_params"] == {"WPNAV_ACCEL": 500.0, "PSC_JERK_XY": 20.0}
    assert pub["companion_exit"] == 0, s["_companion"]
    assert pub["reached_goal"] is True and pub["violations"] == 0, pub
    assert pub["tracking_samples"] > 300, pub  # 50 Hz over the hover, the crossing, the hold
    err = pub["max_tracking_error_m"]
    assert err[0] <= MAX_ERROR_XY_M and err[1] <= MAX_ERROR_XY_M, err
    assert err[2] <= MAX_ERROR_Z_M, err
    assert pub["bound_m"] == pytest.approx([0.1464, 0.1464, 0.072], abs=1e-4)
    # the vehicle landed and disarmed: its last position is on the floor
    assert s["_flight"]["robot_p_m"][-1][2] < 0.1


def _ask_peer(wanted, linger_s: float = 0.2) -> tuple[float, list[tuple[int, float]]]:
    """``wait_streams`` for ``wanted`` against a real pymavlink peer (tests/mavpeer.py: it streams
    LOCAL_POSITION_NED and EXTENDED_SYS_STATE, nothing else); then ``linger_s`` more of polling.
    Returns the wait's seconds and the peer's SET_MESSAGE_INTERVAL requests (id, interval us)."""
    from companion.mavlink.link import Link, LinkSettings
    from companion.mavlink.streams import StreamRequester, wait_streams
    from tests.mavpeer import AutopilotPeer

    port = free_port(socket.SOCK_DGRAM)
    link = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}"))
    peer = AutopilotPeer(f"udpout:127.0.0.1:{port}", m.MAV_AUTOPILOT_ARDUPILOTMEGA, 20.0)
    try:
        assert link.wait_for("HEARTBEAT", timeout_s=5.0) is not None
        req = StreamRequester(link, wanted)
        took_s = wait_streams(req, 5.0)
        time.sleep(linger_s)
        req.poll()
        req.close()
    finally:
        link.close()
        peer.close()
    asks = [(int(r.msg.param1), r.msg.param2) for r in peer.commands if r.msg.command == 511]
    return took_s, asks


@pytest.mark.network
def test_streams_asked_once_when_they_come_and_an_optional_one_left_at_its_own_rate():
    from companion.mavlink.streams import companion_streams

    took_s, asks = _ask_peer(companion_streams(50.0), linger_s=1.5)  # past the retry period
    assert took_s < 0.5
    # the position's rate set once (50 Hz = 20000 us); the landed state, streamed by the peer
    # already, never asked for (PX4 and wary sitl keep their own rate)
    assert asks == [(32, 20000.0)], asks


@pytest.mark.network
def test_an_optional_stream_that_does_not_come_is_asked_for_before_the_wait_ends():
    from companion.mavlink.streams import StreamRequest

    wanted = (StreamRequest("LOCAL_POSITION_NED", 50.0),
              StreamRequest("ATTITUDE", 10.0, required=False))  # fmt: skip
    took_s, asks = _ask_peer(wanted)
    assert asks == [(32, 20000.0), (30, 100000.0)], asks  # the peer sends no ATTITUDE
    assert 0.9 < took_s < 1.5, took_s  # one retry period for the optional one, then done
