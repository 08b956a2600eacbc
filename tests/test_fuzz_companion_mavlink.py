"""Fuzzing the companion's MAVLink input: what an autopilot (or anything on its port) sends to the
companion's ``Link`` and ``Telemetry`` (companion/mavlink/), over real UDP on 127.0.0.1.

Property (docs/fuzzing.md): random datagrams, byte-mutated autopilot frames and valid-CRC frames
with hostile field values never raise inside a receive callback (``callback_errors`` stays 0),
never make the link reopen its socket (``reopened`` stays 0: a reopen deafens the link for
``reopen_delay_s``), and never become vehicle state that is not finite or not a known landed
state.  Afterwards the link still hears: a genuine LOCAL_POSITION_NED sent next is the state.
The fuzzer sends from the autopilot's address, after an autopilot heartbeat (the link takes frames
only from the peer it locked on, ``companion.mavlink.peer``).
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from companion.mavlink.action import FlightMode
from companion.mavlink.link import Link, LinkSettings
from companion.mavlink.telemetry import LandedState, Telemetry
from sitl.testing import free_udp_port
from tests.fuzzutil import edits, fuzz_settings, mutate
from tests.test_fuzz_mavlink import mavlink, random_message

pytestmark = pytest.mark.network

AUTOPILOT = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
_TYPES = ["HEARTBEAT", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "COMMAND_ACK", "STATUSTEXT",
          "SYS_STATUS", "ATTITUDE", "PARAM_VALUE", "TIMESYNC"]  # fmt: skip


def _seed_frames() -> list[bytes]:
    msgs = [
        AUTOPILOT.heartbeat_encode(2, 12, 0x81, 6 << 16, 4),  # PX4 quadrotor, armed, offboard
        AUTOPILOT.local_position_ned_encode(1000, 0.5, -0.3, -1.0, 0.1, 0.0, 0.0),
        AUTOPILOT.extended_sys_state_encode(0, 2),
        AUTOPILOT.command_ack_encode(400, 0, 0, 0, 1, 191),
        AUTOPILOT.statustext_encode(6, b"Takeoff complete"),
    ]
    return [bytes(m.pack(AUTOPILOT)) for m in msgs]


SEEDS = _seed_frames()


@st.composite
def hostile_frames(draw: st.DrawFn) -> bytes:
    return bytes(random_message(draw, draw(st.sampled_from(_TYPES))).pack(AUTOPILOT))


_datagram = st.one_of(
    st.binary(min_size=1, max_size=300),
    st.tuples(st.sampled_from(range(len(SEEDS))), edits).map(lambda a: mutate(SEEDS[a[0]], a[1])),
    hostile_frames(),
)


@pytest.fixture(scope="module")
def companion_link():
    port = free_udp_port()
    link = Link(LinkSettings(url=f"udpin:127.0.0.1:{port}"))
    telemetry = Telemetry(link)
    heard: set[int] = set()  # time_boot_ms of every LOCAL_POSITION_NED the link delivered
    link.subscribe("LOCAL_POSITION_NED", lambda m: heard.add(int(m.time_boot_ms)))
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.sendto(SEEDS[0], ("127.0.0.1", port))  # the autopilot's heartbeat locks the link on it
    deadline = time.monotonic() + 5.0
    while not link.peer.locked and time.monotonic() < deadline:
        time.sleep(0.01)
    assert link.peer.locked, link.peer.refused
    yield link, telemetry, sender, port, heard
    sender.close()
    telemetry.close()
    link.close()


def _sentinel(k: int) -> tuple[bytes, tuple[float, float, float]]:
    """A genuine position (NED x, y, z) unique to example ``k``; its ENU is (y, x, -z)."""
    ned = (0.001 * (k % 1000), -0.5, -1.25)
    msg = AUTOPILOT.local_position_ned_encode(k, *ned, 0.0, 0.0, 0.0)
    return bytes(msg.pack(AUTOPILOT)), (ned[1], ned[0], -ned[2])


_counter = iter(range(10**9))


@fuzz_settings(60)
@given(st.lists(_datagram, min_size=1, max_size=8))
@example([b"\xfd\x40\x00\x00"])  # a truncated frame: it swallowed the next genuine one
@example([SEEDS[0][:-3]])
def test_autopilot_side_garbage_never_becomes_state(companion_link, datagrams):
    link, telemetry, sender, port, heard = companion_link
    for d in datagrams:
        sender.sendto(d, ("127.0.0.1", port))
    k = 10**9 + next(_counter)  # beyond any time_boot_ms the seeds or a sane autopilot send
    frame, _ = _sentinel(k)
    sender.sendto(frame, ("127.0.0.1", port))
    deadline = time.monotonic() + 5.0
    while k not in heard and time.monotonic() < deadline:
        time.sleep(0.002)
    assert k in heard, (
        f"the link stopped hearing: received {link.received}, bad {link.bad_data}, "
        f"parse errors {link.parse_errors}, reopened {link.reopened}, last {link.last_error!r}"
    )
    s = telemetry.state()  # the sentinel, or a later genuine position: finite either way
    assert s.pos_enu_m is not None and np.all(np.isfinite(s.pos_enu_m))
    assert s.vel_enu_mps is not None and np.all(np.isfinite(s.vel_enu_mps))
    assert isinstance(s.armed, bool) and isinstance(s.landed, LandedState)
    assert s.mode is None or isinstance(s.mode, FlightMode)
    assert link.callback_errors == 0, repr(link.last_error)
    assert link.reopened == 0, repr(link.last_error)


def test_link_is_quiet_after_the_fuzzing(companion_link):
    """The counters the fuzzing relies on are live: garbage is counted as bad data."""
    link, _, sender, port, _ = companion_link
    before = link.bad_data
    bad = bytearray(SEEDS[1])
    bad[-1] ^= 0xFF  # CRC broken
    sender.sendto(bytes(bad), ("127.0.0.1", port))
    deadline = time.monotonic() + 5.0
    while link.bad_data == before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert link.bad_data > before and math.isfinite(link.received)
