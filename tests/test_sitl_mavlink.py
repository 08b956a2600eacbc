"""The SITL's MAVLink side, flown by hand with pymavlink on 127.0.0.1, in lockstep.

Every test starts the real endpoint on a free loopback port and a real pymavlink client, and
advances simulated time explicitly, so a 20 s flight takes well under a second and runs the same
way on a busy machine.
"""

from __future__ import annotations

import math
import os
import socket

import numpy as np
import pytest

from frames import enu_to_ned
from sitl import factory
from sitl.autopilot import AutopilotSettings
from sitl.errors import SitlError
from sitl.mavlink_endpoint import parse_url
from sitl.px4_modes import FlightMode
from sitl.signing import load_key
from sitl.testing import NAN, LockstepLink

pytestmark = pytest.mark.network

START_ENU = (-0.27, 2.24, 0.0)
HOVER_ENU = (-0.27, 2.24, 1.0)
TARGET_ENU = (0.2, 1.6, 1.2)
POS_MASK = 0x9F8
HOLD = FlightMode.HOLD.custom_mode
OFFBOARD = FlightMode.OFFBOARD.custom_mode
LAND = FlightMode.LAND.custom_mode
ACCEPTED, DENIED, UNSUPPORTED = 0, 2, 3


@pytest.fixture(scope="module")
def vc():
    return factory.load_vehicle_and_certificate()


def _ap(vc, **settings):
    return factory.make_autopilot(
        vc[0], vc[1], start_enu_m=START_ENU, settings=AutopilotSettings(**settings)
    )


def _ned(p_enu):
    return tuple(float(x) for x in enu_to_ned(p_enu))


def _last(msgs, kind):
    found = [m for m in msgs if m.get_type() == kind]
    return found[-1] if found else None


def _stream(link, p_enu, mask=POS_MASK):
    return lambda t: link.client.setpoint_ned(mask, _ned(p_enu))


def _takeoff_offboard(link, p_enu=HOVER_ENU, settle_s=8.0):
    assert link.command(400, 1.0).result == ACCEPTED
    link.run(0.3, each=_stream(link, p_enu))
    assert link.command(176, 1.0, 6.0, 0.0).result == ACCEPTED
    link.run(settle_s, each=_stream(link, p_enu))


def test_heartbeat_and_telemetry_as_px4(vc):
    with LockstepLink(_ap(vc)) as link:
        got = link.run(3.0, dt_s=0.1)
    hb = [m for m in got if m.get_type() == "HEARTBEAT"]
    assert 3 <= len(hb) <= 4  # 1 Hz in simulated time
    h = hb[-1]
    assert (h.get_srcSystem(), h.get_srcComponent()) == (1, 1)
    assert h.autopilot == 12 and h.type == 2  # MAV_AUTOPILOT_PX4, MAV_TYPE_QUADROTOR
    assert h.base_mode & 1 and not h.base_mode & 128  # custom mode on, disarmed
    assert h.custom_mode == HOLD == 0x03040000
    st = _last(got, "SYS_STATUS")
    for bit in (0x1, 0x2, 0x4, 0x20, 0x10000000):  # gyro, accel, mag, GPS, pre-arm check
        assert st.onboard_control_sensors_present & bit
        assert st.onboard_control_sensors_health & bit
    lp = _last(got, "LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == pytest.approx(_ned(START_ENU), abs=1e-5)
    gp = _last(got, "GLOBAL_POSITION_INT")
    assert gp.relative_alt == 0 and gp.lat != 0 and gp.lon != 0
    assert _last(got, "EXTENDED_SYS_STATE").landed_state == 1  # on ground
    assert _last(got, "ATTITUDE") is not None
    n_local = sum(m.get_type() == "LOCAL_POSITION_NED" for m in got)
    assert 55 <= n_local <= 62  # 20 Hz for 3 s


def test_home_and_version_on_request(vc):
    with LockstepLink(_ap(vc)) as link:
        link.client.command_long(512, 242.0)  # REQUEST_MESSAGE HOME_POSITION
        got = link.step(0.01)
        assert _last(got, "COMMAND_ACK").result == ACCEPTED
        home = _last(got, "HOME_POSITION")
        assert home is not None and home.latitude != 0 and (home.x, home.y, home.z) == (0, 0, 0)
        link.client.command_long(410)  # GET_HOME_POSITION (deprecated, still used)
        got = link.step(0.01)
        assert _last(got, "COMMAND_ACK").result == ACCEPTED and _last(got, "HOME_POSITION")
        link.client.command_long(520, 1.0)  # REQUEST_AUTOPILOT_CAPABILITIES
        got = link.step(0.01)
        ver = _last(got, "AUTOPILOT_VERSION")
        assert ver is not None and ver.capabilities & 0x2000  # MAVLINK2
        assert link.command(512, 9999.0).result == DENIED
        assert link.command(512, NAN).result == DENIED


def test_pymavlink_flight_by_hand(vc):
    """Arm, offboard position setpoints, fly to a point, read it back within E, hold, land."""
    ap = _ap(vc)
    bound = ap.sim.bound_m
    with LockstepLink(ap) as link:
        ack = link.command(400, 1.0)  # arm; params 2..7 NaN as MAVSDK sends them
        assert ack.result == ACCEPTED
        assert (ack.target_system, ack.target_component) == (255, 190)
        got = link.run(1.1)
        assert _last(got, "HEARTBEAT").base_mode & 128  # armed bit
        link.run(0.3, each=_stream(link, HOVER_ENU))
        assert link.command(176, 1.0, 6.0, 0.0).result == ACCEPTED
        link.run(8.0, each=_stream(link, HOVER_ENU))
        link.run(12.0, each=_stream(link, TARGET_ENU))
        got = link.run(1.0, each=_stream(link, TARGET_ENU))
        assert _last(got, "HEARTBEAT").custom_mode == OFFBOARD
        assert _last(got, "EXTENDED_SYS_STATE").landed_state == 2  # in air
        lp = _last(got, "LOCAL_POSITION_NED")
        err = np.abs(np.array([lp.x, lp.y, lp.z]) - np.array(_ned(TARGET_ENU)))
        assert np.all(err <= np.array(enu_to_ned(bound)) * np.array([1, 1, -1]))
        assert ap.sim.bound_violations == 0
        assert np.all(ap.sim.max_tracking_error_m <= bound)
        # hold (AUTO / LOITER) where it is
        assert link.command(176, 1.0, 4.0, 3.0).result == ACCEPTED
        got = link.run(3.0)
        assert _last(got, "HEARTBEAT").custom_mode == HOLD
        assert ap.position_enu_m == pytest.approx(TARGET_ENU, abs=float(np.max(bound)))
        # land: descends, touches down, disarms itself (COM_DISARM_LAND)
        assert link.command(21).result == ACCEPTED
        got = link.run(3.0)
        assert _last(got, "HEARTBEAT").custom_mode == LAND
        assert _last(got, "EXTENDED_SYS_STATE").landed_state == 4  # landing
        got = link.run(10.0)
        assert _last(got, "EXTENDED_SYS_STATE").landed_state == 1
        assert not _last(got, "HEARTBEAT").base_mode & 128
        assert ap.position_enu_m[2] == 0.0
        assert any(m.get_type() == "STATUSTEXT" and "Disarmed" in m.text for m in got)


def test_offboard_denied_before_streaming(vc):
    ap = _ap(vc)
    with LockstepLink(ap) as link:
        assert link.command(400, 1.0).result == ACCEPTED
        assert link.command(176, 1.0, 6.0, 0.0).result == DENIED
        assert ap.mode is FlightMode.HOLD and ap.counters["offboard_denied"] == 1
        # a single stale setpoint (older than COM_OF_LOSS_T) is not streaming either
        link.client.setpoint_ned(POS_MASK, _ned(HOVER_ENU))
        link.step(1.5)
        assert link.command(176, 1.0, 6.0, 0.0).result == DENIED
        assert ap.counters["offboard_denied"] == 2


def test_offboard_loss_holds_then_lands(vc):
    ap = _ap(vc, failsafe_land_after_s=3.0)
    with LockstepLink(ap) as link:
        _takeoff_offboard(link)
        t_stop = ap.t_s
        mode_t = {}
        statustexts = []
        for _ in range(int(8.0 / 0.02)):
            for m in link.step(0.02):
                if m.get_type() == "HEARTBEAT":
                    mode_t.setdefault(m.custom_mode, ap.t_s)
                elif m.get_type() == "STATUSTEXT":
                    statustexts.append(m.text)
            if ap.mode is FlightMode.HOLD:
                mode_t.setdefault("hold", ap.t_s)
            if ap.mode is FlightMode.LAND:
                mode_t.setdefault("land", ap.t_s)
        assert 0.95 <= mode_t["hold"] - t_stop <= 1.1  # COM_OF_LOSS_T = 1 s
        assert 2.9 <= mode_t["land"] - mode_t["hold"] <= 3.1
        assert HOLD in mode_t and LAND in mode_t
        assert any("offboard setpoints lost" in t for t in statustexts)
        assert ap.failsafe == "offboard_loss" and ap.counters["offboard_loss"] == 1
        link.run(10.0)
        assert not ap.armed and ap.position_enu_m[2] == 0.0


def test_takeoff_param_and_param_protocol(vc):
    ap = _ap(vc)
    with LockstepLink(ap) as link:
        mav = link.client.mav
        mav.param_request_list_send(1, 1)
        got = link.step(0.01)
        values = [m for m in got if m.get_type() == "PARAM_VALUE"]
        assert len(values) == values[0].param_count >= 5
        names = {m.param_id for m in values}
        assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T"} <= names
        mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 0.8, 9)
        pv = _last(link.step(0.01), "PARAM_VALUE")
        assert pv.param_id == "MIS_TAKEOFF_ALT" and pv.param_value == pytest.approx(0.8)
        for bad_value, bad_type in ((NAN, 9), (1e6, 9), (0.5, 6)):
            mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", bad_value, bad_type)
            pv = _last(link.step(0.01), "PARAM_VALUE")
            assert pv.param_value == pytest.approx(0.8)  # refused: answered with current value
        mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
        assert _last(link.step(0.01), "PARAM_VALUE") is None
        assert ap.counters["unknown_param"] == 1
        assert ap.counters["param_out_of_range"] == 2
        assert ap.counters["param_type_mismatch"] == 1
        # integer parameters are bytewise-encoded (PX4)
        mav.param_request_read_send(1, 1, b"MAV_SYS_ID", -1)
        pv = _last(link.step(0.01), "PARAM_VALUE")
        import struct

        assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 1
        # takeoff with NaN altitude climbs to MIS_TAKEOFF_ALT and then holds
        assert link.command(22).result == DENIED  # disarmed
        assert link.command(400, 1.0).result == ACCEPTED
        assert link.command(22).result == ACCEPTED
        got = link.run(8.0)
        assert ap.mode is FlightMode.HOLD
        assert ap.position_enu_m[2] == pytest.approx(0.8, abs=ap.sim.bound_m[2])
        assert any(m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 3 for m in got)


def test_type_masks_velocity_and_acceleration(vc):
    ap = _ap(vc)
    with LockstepLink(ap) as link:
        _takeoff_offboard(link)
        # position + velocity (what the companion streams): a reference moving east at 0.1 m/s
        t0 = ap.t_s
        start = np.array(HOVER_ENU)

        def posvel(t):
            p = start + np.array([0.1, 0.0, 0.0]) * (t - t0)
            link.client.setpoint_ned(0x9C0, _ned(p), _ned((0.1, 0.0, 0.0)))

        link.run(4.0, each=posvel)
        assert ap.position_enu_m[0] == pytest.approx(start[0] + 0.4, abs=ap.sim.bound_m[0])
        assert ap.sim.bound_violations == 0
        # velocity only: south at 0.2 m/s for 3 s
        y0 = ap.position_enu_m[1]
        link.run(3.0, each=lambda t: link.client.setpoint_ned(0x9C7, vel_ned=(-0.2, 0.0, 0.0)))
        assert ap.position_enu_m[1] - y0 == pytest.approx(-0.6, abs=ap.sim.bound_m[1])
        # acceleration only: downward
        z0 = ap.position_enu_m[2]
        link.run(2.0, each=lambda t: link.client.setpoint_ned(0x83F, acc_ned=(0.0, 0.0, 0.05)))
        assert ap.position_enu_m[2] < z0 - 0.02
        assert ap.mode is FlightMode.OFFBOARD and ap.sim.bound_violations == 0
        # velocity north for ever: the target reaches the geofence (y <= 2.62) -> failsafe hold
        link.run(10.0, each=lambda t: link.client.setpoint_ned(0x9C7, vel_ned=(0.25, 0.0, 0.0)))
        assert ap.mode is FlightMode.HOLD and ap.failsafe == "geofence"
        assert ap.counters["geofence_breach"] == 1
        assert ap.position_enu_m[1] <= 2.62 + ap.sim.bound_m[1]
        assert ap.counters["setpoints_accepted"] > 150


def test_set_message_interval(vc):
    with LockstepLink(_ap(vc)) as link:
        assert link.command(511, 32.0, 200_000.0).result == ACCEPTED  # LOCAL_POSITION_NED 5 Hz
        got = link.run(2.0)
        assert 9 <= sum(m.get_type() == "LOCAL_POSITION_NED" for m in got) <= 11
        assert link.command(511, 32.0, -1.0).result == ACCEPTED  # off
        got = link.run(1.0)
        assert sum(m.get_type() == "LOCAL_POSITION_NED" for m in got) == 0
        assert link.command(511, 32.0, 0.0).result == ACCEPTED  # default again
        assert link.command(511, 9999.0, 1000.0).result == DENIED
        assert link.command(511, NAN, 1000.0).result == DENIED
        link.client.command_long(510, 32.0)
        mi = _last(link.step(0.01), "MESSAGE_INTERVAL")
        assert mi.message_id == 32 and mi.interval_us == 50_000


def test_garbage_keeps_the_vehicle_flying(vc):
    ap = _ap(vc)
    rng = np.random.default_rng(5)
    with LockstepLink(ap) as link:
        _takeoff_offboard(link)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.connect(("127.0.0.1", link.port))
        good = _stream(link, HOVER_ENU)
        sent = {"nan": 0, "room": 0}

        def garbage(t):
            good(t)
            raw.send(rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
            # a MAVLink 2 frame with a plausible header and a broken CRC
            frame = bytearray(link.client.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(link.client.mav))
            frame[-1] ^= 0xFF
            raw.send(bytes(frame))
            raw.send(b"\xfd\x09")  # truncated
            link.client.setpoint_ned(POS_MASK, (NAN, 0.0, -1.0))
            link.client.setpoint_ned(POS_MASK, (0.0, 0.0, math.inf))
            sent["nan"] += 2
            link.client.setpoint_ned(POS_MASK, (2.0, 50.0, -1.0))  # 50 m east: outside the room
            link.client.setpoint_ned(POS_MASK, (2.0, 0.0, -3.0))  # above the ceiling
            sent["room"] += 2
            link.client.setpoint_ned(POS_MASK, _ned(HOVER_ENU), frame=8)  # BODY_NED: unsupported
            link.client.setpoint_ned(0x9F9, _ned(HOVER_ENU))  # x ignored but y, z used
            link.client.setpoint_ned(POS_MASK | 0x200, _ned(HOVER_ENU))  # force

        link.run(3.0, each=garbage)
        raw.close()
        assert link.command(31337, 1.0).result == UNSUPPORTED  # unknown command
        assert link.command(400, NAN).result == DENIED  # arm with NaN param1
        assert link.command(176, NAN, 6.0).result == DENIED
        assert link.command(176, 1.0, 2.0, 0.0).result == DENIED  # ALTCTL: not flown here
        link.client.mav.command_long_send(42, 1, 400, 0, 0.0, 0, 0, 0, 0, 0, 0)  # other system
        link.run(1.0, each=good)
        c = ap.counters
        assert ap.mode is FlightMode.OFFBOARD and ap.armed
        assert ap.position_enu_m == pytest.approx(HOVER_ENU, abs=float(np.max(ap.sim.bound_m)))
        assert ap.sim.bound_violations == 0
        assert c["nan_setpoint"] == sent["nan"]
        assert c["out_of_room_setpoint"] == sent["room"]
        assert c["unsupported_frame"] == 60 and c["unsupported_type_mask"] == 120
        assert c["bad_frames"] >= 60 and c["truncated_frames"] >= 60
        assert c["unknown_command"] == 1 and c["bad_command_params"] == 2
        assert c["mode_unsupported"] == 1 and c["not_for_us"] == 1


def test_nan_setpoints_alone_do_not_keep_offboard_alive(vc):
    ap = _ap(vc)
    with LockstepLink(ap) as link:
        _takeoff_offboard(link)
        link.run(2.0, each=lambda t: link.client.setpoint_ned(POS_MASK, (NAN, NAN, NAN)))
        assert ap.mode is FlightMode.HOLD and ap.failsafe == "offboard_loss"
        assert ap.position_enu_m == pytest.approx(HOVER_ENU, abs=0.2)


def test_signing_refuses_unsigned_and_wrong_key(vc, tmp_path):
    key = bytes(range(1, 33))
    ap = _ap(vc)
    with LockstepLink(ap, sitl_key=key) as link:  # client does not sign
        assert link.command(400, 1.0) is None  # no answer at all, as PX4
        link.run(0.2, each=_stream(link, HOVER_ENU))
        assert not ap.armed and ap.counters["setpoints_accepted"] == 0
        refused = link.endpoint.signing_policy.refused
        assert refused["COMMAND_LONG"] == 1 and refused["SET_POSITION_TARGET_LOCAL_NED"] == 4
        assert ap.counters["signing_refused"] == 5
        assert "refused=5" in link.endpoint.status_line()
    ap = _ap(vc)
    with LockstepLink(ap, sitl_key=key, client_key=bytes(32 * [7])) as link:  # wrong key
        link.client.command_long(400, 1.0)
        link.step(0.01)
        assert not ap.armed
        assert link.endpoint.signing_policy.refused["COMMAND_LONG"] == 1
    ap = _ap(vc)
    with LockstepLink(ap, sitl_key=key, client_key=key) as link:  # right key
        ack = link.command(400, 1.0)
        assert ack is not None and ack.result == ACCEPTED and ap.armed
        got = link.run(1.0)
        hb = _last(got, "HEARTBEAT")
        assert hb is not None and hb._signed  # what the SITL sends is signed too
        assert link.endpoint.signing_policy.refused_total == 0


def test_signing_key_file_garbage(tmp_path):
    good = tmp_path / "good.key"
    good.write_text(os.urandom(32).hex() + "\n")
    assert len(load_key(good)) == 32
    cases = {
        "short.key": "abcd",
        "nothex.key": "zz" * 32,
        "zero.key": "00" * 32,
        "long.key": "ab" * 33,
    }
    for name, text in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(SitlError, match="signing key"):
            load_key(p)
    (tmp_path / "bin.key").write_bytes(b"\xff\xfe" * 32)
    with pytest.raises(SitlError, match="signing key"):
        load_key(tmp_path / "bin.key")
    with pytest.raises(SitlError, match="cannot read"):
        load_key(tmp_path / "missing.key")


@pytest.mark.parametrize(
    "url",
    ["tcp:127.0.0.1:5760", "udpin:127.0.0.1", "udpin::14540", "udpout:host:x", "udpin:h:70000"],
)
def test_mavlink_url_garbage(url):
    with pytest.raises(SitlError, match="MAVLink URL"):
        parse_url(url)


def test_command_int_and_legacy_set_mode(vc):
    ap = _ap(vc)
    with LockstepLink(ap) as link:
        mav = link.client.mav
        mav.command_int_send(1, 1, 0, 400, 0, 0, 1.0, NAN, NAN, NAN, 0, 0, NAN)  # arm
        ack = _last(link.step(0.01), "COMMAND_ACK")
        assert ack.command == 400 and ack.result == ACCEPTED and ap.armed
        link.run(0.3, each=_stream(link, HOVER_ENU))
        mav.set_mode_send(1, 1, OFFBOARD)  # SET_MODE (legacy): base_mode custom, PX4 offboard
        link.step(0.01)
        assert ap.mode is FlightMode.OFFBOARD
        mav.set_mode_send(1, 1, 0x01020000)  # main 2 (ALTCTL) not flown: ignored, counted
        link.step(0.01)
        assert ap.mode is FlightMode.OFFBOARD and ap.counters["mode_unsupported"] == 1
        # disarm in the air is refused unless forced (PX4's 21196)
        link.run(3.0, each=_stream(link, HOVER_ENU))
        assert link.command(400, 0.0).result == DENIED and ap.armed
        mav.ping_send(123, 7, 0, 0)
        pong = _last(link.step(0.01), "PING")
        assert pong is not None and pong.seq == 7 and pong.target_system == 255


def test_sitl_thread_real_time(vc):
    """The real-time runner on a thread: a pymavlink client sees it and arms it."""
    import time

    from sitl.mavlink_endpoint import MavlinkEndpoint
    from sitl.runner import SitlThread
    from sitl.testing import GcsClient, free_udp_port

    ap = _ap(vc)
    port = free_udp_port()
    client = GcsClient(f"udpout:127.0.0.1:{port}")
    with SitlThread(MavlinkEndpoint(ap, f"udpin:127.0.0.1:{port}"), speedup=10.0) as st:
        client.heartbeat()
        client.command_long(400, 1.0)
        got = []
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not any(
            m.get_type() == "HEARTBEAT" and m.base_mode & 128 for m in got
        ):
            got.extend(client.drain())
            time.sleep(0.02)
        assert st.error is None
    client.close()
    assert any(m.get_type() == "COMMAND_ACK" and m.result == ACCEPTED for m in got)
    assert any(m.get_type() == "HEARTBEAT" and m.base_mode & 128 for m in got)
    assert ap.t_s > 0.0


def test_overload_is_reported_over_mavlink(vc):
    ap = factory.make_autopilot(vc[0], vc[1], start_enu_m=START_ENU, disturbance="overload:4")
    with LockstepLink(ap) as link:
        _takeoff_offboard(link, settle_s=4.0)
        got = link.run(4.0, each=_stream(link, HOVER_ENU))
    assert ap.sim.bound_violations > 0
    texts = [m.text for m in got if m.get_type() == "STATUSTEXT"]
    assert any("outside bound E" in t for t in texts), texts
    assert f"viol={ap.sim.bound_violations}" in link.endpoint.status_line()
    assert link.endpoint.report()["bound_violations"] == ap.sim.bound_violations
