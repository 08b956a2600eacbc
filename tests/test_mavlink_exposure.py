"""Secure by default on the MAVLink side (issue 14, finding 3), with real sockets on this machine.

- The SITL's socket binds 127.0.0.1 unless told otherwise (``wary sitl --bind``): checked with
  ``getsockname`` and by sending to its port over this machine's other address, which a socket
  bound to 0.0.0.0 (pymavlink's ``udpout`` after its first send) hears.
- The companion's link takes frames only from the autopilot it locked on (address and system id
  of its first heartbeat) and sends only to it: a spoofer on another port, or another system id
  on the same address, is refused and counted and hears nothing from us.
"""

from __future__ import annotations

import socket
import time

import pytest

from companion.mavlink.heartbeat import Heartbeat
from companion.mavlink.link import Link, LinkSettings
from companion.mavlink.telemetry import Telemetry
from sitl import factory
from sitl.errors import SitlError
from sitl.mavlink_endpoint import MavlinkEndpoint, mavutil_v2
from sitl.testing import free_udp_port
from tests.netutil import wait_until
from tools.cli import main

pytestmark = pytest.mark.network


def _other_address() -> str | None:
    """An IPv4 address of this machine that is not loopback (None if it has none)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # TEST-NET-1: no packet is sent, a route is chosen
            addr = str(s.getsockname()[0])
        except OSError:
            return None
    return None if addr.startswith("127.") or addr == "0.0.0.0" else addr


def _sitl(url: str, **kw) -> MavlinkEndpoint:
    vehicle, cert = factory.load_vehicle_and_certificate()
    return MavlinkEndpoint(factory.make_autopilot(vehicle, cert), url, **kw)


def test_sitl_udpout_socket_binds_loopback_and_is_deaf_to_other_addresses():
    port = free_udp_port()
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", port))
    listener.settimeout(2.0)
    ep = _sitl(f"udpout:127.0.0.1:{port}")
    try:
        ep.step_to(1.0)  # a heartbeat and telemetry go out: pymavlink's socket is bound by now
        _, src = listener.recvfrom(4096)
        host, sitl_port = ep.conn.port.getsockname()[:2]
        print(f"\nSITL udpout socket bound to {host}:{sitl_port} (datagram from {src})")
        assert host == "127.0.0.1"
        other = _other_address()
        if other is None:  # pragma: no cover - a machine with loopback only
            return
        before = ep.counters["commands"]
        gcs = mavutil_v2().mavlink_connection(f"udpout:{other}:{sitl_port}", source_system=255)
        try:  # an arm command over the LAN address: a socket on 0.0.0.0 would take it
            for _ in range(5):
                gcs.mav.command_long_send(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0)
                ep.step_to(ep.ap.t_s + 0.05)
        finally:
            gcs.close()
        assert ep.counters["commands"] == before and not ep.ap.armed
    finally:
        ep.close()
        listener.close()


def test_sitl_refuses_to_listen_beyond_loopback_unless_told():
    port = free_udp_port()
    with pytest.raises(SitlError, match="--bind 0.0.0.0"):
        _sitl(f"udpin:0.0.0.0:{port}")
    with pytest.raises(SitlError, match="--bind ADDRESS"):
        _sitl("udpout:192.0.2.77:14540")
    ep = _sitl(f"udpin:0.0.0.0:{port}", bind_host="0.0.0.0")  # told otherwise: it does
    try:
        assert ep.conn.port.getsockname()[0] == "0.0.0.0"
    finally:
        ep.close()


def test_sitl_cli_bind_errors_are_one_line(capsys):
    rc = main(["sitl", "--mavlink", f"udpin:0.0.0.0:{free_udp_port()}", "--duration", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--bind 0.0.0.0" in err[0], err


# -- the companion's link: the autopilot it locked on, nobody else -------------------------------

SPOOF_NED_M = (9.0, -7.0, -3.0)  # where the spoofer says the vehicle is


def _spoof_positions(conn, n: int, src_system: int = 1) -> None:
    mav = mavutil_v2().mavlink.MAVLink(conn, srcSystem=src_system, srcComponent=1)
    for k in range(n):
        mav.heartbeat_send(2, 12, 0x81, 6 << 16, 4)  # a PX4 quadrotor, armed, offboard
        mav.local_position_ned_send(10_000 + k, *SPOOF_NED_M, 0.0, 0.0, 0.0)
        time.sleep(0.01)


def _heard_anything(conn, wait_s: float) -> int:
    conn.port.settimeout(wait_s)
    n = 0
    try:
        while True:
            conn.port.recvfrom(65535)
            n += 1
            conn.port.settimeout(0.05)
    except OSError:
        return n


def test_link_refuses_a_spoofer_on_another_port_and_another_system_and_sends_it_nothing():
    from tests.mavpeer import AutopilotPeer

    port = free_udp_port()
    link = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}"))
    telemetry = Telemetry(link)
    positions: list[tuple[float, float, float]] = []
    link.subscribe("LOCAL_POSITION_NED", lambda m: positions.append((m.x, m.y, m.z)))
    beat = Heartbeat(link, rate_hz=20.0)  # ours, 20 Hz: a spoofer that hears us hears it soon
    autopilot = AutopilotPeer(f"udpout:127.0.0.1:{port}", heartbeat_hz=20.0)
    spoofer = mavutil_v2().mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1)
    try:
        beat.wait_autopilot(5.0)
        assert wait_until(lambda: len(positions) > 5, 5.0)
        own = autopilot.conn.port.getsockname()[1]
        _spoof_positions(spoofer, 50)  # the autopilot's ids, another port
        _spoof_positions(autopilot.conn, 50, src_system=2)  # the autopilot's port, system 2
        time.sleep(0.3)
        heard_by_spoofer = _heard_anything(spoofer, 1.0)  # our heartbeat beats at 20 Hz
        got = list(positions)
        print(
            f"\n{len(got)} positions heard; the spoofer heard {heard_by_spoofer} datagrams; "
            f"the autopilot {len(autopilot.heartbeats_in)}"
        )
        assert SPOOF_NED_M not in got and got[-1] == tuple(autopilot.pos_ned)
        st = telemetry.state()
        assert st.pos_enu_m is not None and abs(st.pos_enu_m[0] - SPOOF_NED_M[1]) > 1.0
        assert heard_by_spoofer == 0 and len(autopilot.heartbeats_in) >= 10
        refused = dict(link.peer.refused)
        print("refused", refused)
        assert link.peer.address == ("127.0.0.1", own) and link.peer.system_id == 1
        assert refused["foreign_address"] == 100  # 50 heartbeats + 50 positions, per datagram
        assert refused["foreign_system"] == 100
        assert link.peer.locks == 1
    finally:
        spoofer.close()
        autopilot.close()
        beat.close()
        telemetry.close()
        link.close()


def test_lock_moves_only_after_the_autopilot_fell_silent_and_only_for_its_system():
    from tests.mavpeer import AutopilotPeer

    port = free_udp_port()
    link = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}", relock_after_s=0.5))
    beat = Heartbeat(link, timeout_s=0.5, rate_hz=5.0)
    first = AutopilotPeer(f"udpout:127.0.0.1:{port}", heartbeat_hz=10.0)
    other = None
    try:
        beat.wait_autopilot(5.0)
        other = AutopilotPeer(f"udpout:127.0.0.1:{port}", heartbeat_hz=10.0, system_id=2)
        time.sleep(0.3)
        first.close()  # the autopilot restarts: silent, then beats from a new port
        time.sleep(1.0)  # past relock_after_s: system 2 beats all along, and is refused
        assert link.peer.system_id == 1 and link.peer.refused.get("foreign_system", 0) > 5
        first = AutopilotPeer(f"udpout:127.0.0.1:{port}", heartbeat_hz=10.0)
        new_port = first.conn.port.getsockname()[1]
        assert wait_until(lambda: link.peer.address == ("127.0.0.1", new_port), 3.0)
        assert link.peer.locks == 2
        # the lock moves on the new port's first frame; the beat turns alive when its heartbeat
        # has been handled, a moment later on the reader's thread
        assert wait_until(lambda: beat.alive, 2.0)
        assert wait_until(lambda: len(first.heartbeats_in) >= 2, 3.0)  # we answer the new port
    finally:
        if other is not None:
            other.close()
        first.close()
        beat.close()
        link.close()


# -- signed by default: the shipped configs need a key, unsigned is said out loud ------------------


def test_shipped_config_without_a_key_is_refused_with_one_line(capsys):
    from companion.config import CONFIG_DIR

    for name in ("demo", "secure-companion"):
        assert 'signing = "required"' in (CONFIG_DIR / f"{name}.toml").read_text()
    rc = main(["companion", "--config", "demo", "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert 'signing = "required" but no key' in err[0] and "--allow-unsigned" in err[0]


def test_allow_unsigned_flies_unsigned_with_a_warning(tmp_path, capsys, caplog):
    from companion.config import CONFIG_DIR
    from tests.netutil import free_port

    cfg = tmp_path / "c.toml"
    cfg.write_text((CONFIG_DIR / "demo.toml").read_text().replace(
        "autopilot_timeout_s = 60.0", "autopilot_timeout_s = 0.5"))  # fmt: skip
    rc = main(["companion", "--config", str(cfg), "--allow-unsigned", "--log", "",
               "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
               "--listen", f"tcp/127.0.0.1:{free_port()}"])  # fmt: skip
    out, _ = capsys.readouterr()
    assert rc == 1 and "no autopilot heartbeat" in out  # it started, unsigned, and found nobody
    assert "warning: MAVLink is unsigned (--allow-unsigned)" in caplog.text  # stderr in a process
    assert "warning: MAVLink unsigned" in out
