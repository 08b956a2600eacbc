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
