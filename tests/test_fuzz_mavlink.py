"""Fuzzing the SITL's MAVLink input (sitl/mavlink_endpoint.py) over real UDP on 127.0.0.1.

Property (docs/fuzzing.md): whatever datagrams arrive - random bytes, valid MAVLink 2 frames
mutated byte-wise (bit flips, overwrites, cuts, insertions, duplicated spans), frames with valid
CRCs but hostile field values - the endpoint keeps running (``step_to`` never raises), still
answers afterwards (a HEARTBEAT to a client that sends one, a COMMAND_ACK and the requested
AUTOPILOT_VERSION), and garbage never arms it, changes its mode or moves it.  "Garbage" is judged
by an independent pymavlink parser: datagrams in which it finds a valid state-changing message
(what a mutation can leave intact, e.g. a duplicated whole frame) are not garbage and are skipped.
Valid frames with hostile values may legitimately arm or fly the vehicle; for them the property
is that it stays inside the geofence grown by its certified tracking box and the box holds.

Each example starts a fresh real endpoint (lockstep, simulated time), except the in-flight test,
which streams good setpoints to one hovering vehicle while it is fed garbage.
"""

from __future__ import annotations

import math
import socket
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, reject, settings
from hypothesis import strategies as st

from frames import enu_to_ned
from sitl import factory
from sitl.autopilot import AutopilotSettings
from sitl.mavlink_endpoint import mavutil_v2
from sitl.px4_modes import FlightMode
from sitl.signing import GUARDED_MESSAGE_IDS
from sitl.testing import LockstepLink
from tests.fuzzutil import edits, fuzz_examples, fuzz_settings, mutate

pytestmark = pytest.mark.network

START_ENU = (-0.27, 2.24, 0.0)
HOVER_ENU = (-0.27, 2.24, 1.0)
POS_MASK = 0x9F8
KEY = bytes(range(7, 39))
MAV_CMD_REQUEST_MESSAGE = 512
AUTOPILOT_VERSION_ID = 148

mavutil = mavutil_v2()
mavlink = mavutil.mavlink


@pytest.fixture(scope="module")
def vc():
    return factory.load_vehicle_and_certificate()


def _autopilot(vc):
    return factory.make_autopilot(vc[0], vc[1], start_enu_m=START_ENU, settings=AutopilotSettings())


def _ned(p_enu):
    return tuple(float(x) for x in enu_to_ned(p_enu))


# ----------------------------------------------------------------------------- seeds


def _seed_frames() -> list[bytes]:
    """Valid MAVLink 2 frames of every kind the endpoint handles, from a GCS (255, 190)."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    nan = math.nan
    msgs = [
        mav.heartbeat_encode(6, 8, 0, 0, 4),
        mav.command_long_encode(1, 1, 400, 0, 1.0, 0, nan, nan, nan, nan, nan),  # arm
        mav.command_long_encode(1, 1, 176, 0, 1.0, 6.0, 0.0, nan, nan, nan, nan),  # offboard
        mav.command_long_encode(1, 1, 22, 0, nan, nan, nan, nan, nan, nan, 490.0),  # takeoff
        mav.command_long_encode(1, 1, 511, 0, 32.0, 1000.0, nan, nan, nan, nan, nan),
        mav.command_int_encode(1, 1, 0, 21, 0, 0, 0, 0, 0, 0, 0, 0, 0.0),  # land
        mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, POS_MASK, 0.5, 0.5, -1.0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
        mav.set_mode_encode(1, 1, FlightMode.OFFBOARD.custom_mode),
        mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 5.0, 9),
        mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1),
        mav.param_request_list_encode(1, 1),
        mav.ping_encode(123, 4, 0, 0),
        mav.timesync_encode(0, 99),
    ]
    return [bytes(m.pack(mav)) for m in msgs]


SEEDS = _seed_frames()
GUARDED = set(GUARDED_MESSAGE_IDS.values())


def _oracle_guarded(datagrams: list[bytes]) -> bool:
    """Does an independent pymavlink parser find a valid state-changing message in them?"""
    for d in datagrams:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        try:
            msgs = parser.parse_buffer(bytearray(d)) or []
        except Exception:  # noqa: BLE001 - the oracle only needs what it can decode
            continue
        if any(m.get_type() in GUARDED for m in msgs):
            return True
    return False


_datagram = st.one_of(
    st.binary(min_size=1, max_size=300),
    st.tuples(st.sampled_from(range(len(SEEDS))), edits).map(lambda a: mutate(SEEDS[a[0]], a[1])),
    st.lists(st.sampled_from(range(len(SEEDS))), min_size=2, max_size=4).flatmap(
        lambda ix: edits.map(lambda es: mutate(b"".join(SEEDS[i] for i in ix), es))
    ),
    st.binary(max_size=20).map(lambda b: b"\xfd" + b),  # a MAVLink 2 start byte, then bytes
)


def _send_raw(port: int, datagrams: list[bytes]) -> int:
    """Send the datagrams from a fresh socket; returns its port (see :func:`_foreign`)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.bind(("127.0.0.1", 0))
        for d in datagrams:
            if d:
                raw.sendto(d, ("127.0.0.1", port))
        return int(raw.getsockname()[1])


def _foreign(link: LockstepLink, ours: set[int]) -> bool:
    """Did anyone but this test send to the endpoint?  The machine is shared: a peer of another
    test may still be streaming to a port that was free when this one was picked.  Such traffic
    is real MAVLink, not our garbage, so an example that received it proves nothing."""
    ours = ours | {int(link.client.conn.port.getsockname()[1])}
    return any(addr[1] not in ours for addr in link.endpoint.conn.clients)


def _still_answers(link: LockstepLink) -> None:
    """After the garbage: a heartbeat is answered, and a command is ACKed with its reply."""
    link.client.drain()
    link.client.heartbeat()
    link.client.command_long(MAV_CMD_REQUEST_MESSAGE, float(AUTOPILOT_VERSION_ID))
    got = link.step(1.05)  # telemetry is due at least once a second
    kinds = {m.get_type() for m in got if m.get_srcSystem() == 1}
    assert "HEARTBEAT" in kinds, kinds
    acks = [m for m in got if m.get_type() == "COMMAND_ACK"]
    assert any(a.command == MAV_CMD_REQUEST_MESSAGE and a.result == 0 for a in acks), acks
    assert "AUTOPILOT_VERSION" in kinds


# ----------------------------------------------------------------------------- on the ground


@fuzz_settings(80)
@given(st.lists(_datagram, min_size=1, max_size=12), st.booleans())
def test_garbage_on_the_ground_never_arms_and_is_answered_after(vc, datagrams, signed):
    assume(signed or not _oracle_guarded(datagrams))
    ap = _autopilot(vc)
    key = KEY if signed else None
    with LockstepLink(ap, sitl_key=key, client_key=key) as link:
        mode0 = ap.mode
        ours = {_send_raw(link.port, datagrams)}
        link.step(0.2)
        if _foreign(link, ours):
            reject()
        assert not ap.armed and ap.mode is mode0 and ap.failsafe is None
        assert ap.position_enu_m == pytest.approx(START_ENU, abs=1e-9)
        assert ap.settings == AutopilotSettings()  # no parameter written
        _still_answers(link)
        assert not ap.armed and ap.mode is mode0


# ----------------------------------------------------------------------------- in flight


class Flight:
    """One vehicle hovering in offboard, shared by the examples (a take-off per example would
    cost ~0.5 s); :meth:`restart` flies a fresh one."""

    def __init__(self, vc) -> None:
        self.vc = vc
        self.link: LockstepLink | None = None
        self.restart()

    def good(self, t: float) -> None:
        assert self.link is not None
        self.link.client.setpoint_ned(POS_MASK, _ned(HOVER_ENU))

    def restart(self) -> None:
        if self.link is not None:
            self.link.close()
        ap = _autopilot(self.vc)
        link = self.link = LockstepLink(ap)
        self.ours: set[int] = set()
        assert link.command(400, 1.0).result == 0
        link.run(0.3, each=self.good)
        assert link.command(176, 1.0, 6.0, 0.0).result == 0
        link.run(8.0, each=self.good)
        assert ap.mode is FlightMode.OFFBOARD and ap.armed


@pytest.fixture(scope="module")
def flying(vc):
    flight = Flight(vc)
    yield flight
    assert flight.link is not None
    flight.link.close()


@settings(
    max_examples=fuzz_examples(40),
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(st.lists(_datagram, min_size=1, max_size=6))
def test_garbage_in_flight_never_moves_the_vehicle(flying, datagrams):
    assume(not _oracle_guarded(datagrams))
    link = flying.link
    ap = link.ap

    def each(t: float) -> None:
        flying.good(t)
        flying.ours.add(_send_raw(link.port, datagrams))

    link.run(0.3, each=each)
    if _foreign(link, flying.ours):
        flying.restart()
        reject()
    assert ap.mode is FlightMode.OFFBOARD and ap.armed and ap.failsafe is None
    bound = float(np.max(ap.sim.bound_m))
    assert ap.position_enu_m == pytest.approx(HOVER_ENU, abs=bound)
    assert ap.sim.bound_violations == 0


# ----------------------------------------------------------------------------- hostile values

_HANDLED = [
    "HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "SET_MODE",
    "PARAM_SET", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PING", "TIMESYNC",
    "MANUAL_CONTROL", "REQUEST_DATA_STREAM",
]  # fmt: skip
_INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1),
}  # fmt: skip
_COMMANDS = [400, 176, 22, 21, 511, 510, 512, 410, 520, 0, 31337, 65535]


def _value(draw: st.DrawFn, name: str, ftype: str, length: int) -> Any:
    if ftype == "char":
        return draw(st.binary(max_size=length))
    if ftype in ("float", "double"):
        one = st.floats(width=32) if ftype == "float" else st.floats()
        one = one | st.sampled_from([0.0, 1.0, 6.0, 21196.0, -1.0, 1e30, math.nan, math.inf])
        return [draw(one) for _ in range(length)] if length else draw(one)
    lo, hi = _INT_RANGES[ftype]
    one = st.integers(lo, hi)
    if name == "command":
        one = st.sampled_from(_COMMANDS) | one
    if name in ("target_system", "target_component"):
        one = st.sampled_from([0, 1, 1, 2]) | one
    return [draw(one) for _ in range(length)] if length else draw(one)


def _decoded_seeds() -> list[Any]:
    parser = mavlink.MAVLink(None)
    return [parser.decode(bytearray(f)) for f in SEEDS]


SEED_MESSAGES = _decoded_seeds()


@st.composite
def hostile_messages(draw: st.DrawFn) -> Any:
    """A valid-CRC message of a handled type: a seed with 1-3 fields replaced by values from
    their whole range (often still a meaningful command), or every field drawn so."""
    if draw(st.booleans()):
        seed = draw(st.sampled_from(SEED_MESSAGES))
        cls = type(seed)
        args = [getattr(seed, f"_{f}_raw", getattr(seed, f)) for f in cls.fieldnames]
        for i in draw(st.lists(st.integers(0, len(args) - 1), min_size=1, max_size=3)):
            field = cls.fieldnames[i]
            length = cls.array_lengths[cls.ordered_fieldnames.index(field)]
            args[i] = _value(draw, field, cls.fieldtypes[i], length)
        return cls(*args)
    return random_message(draw, draw(st.sampled_from(_HANDLED)))


def random_message(draw: st.DrawFn, name: str) -> Any:
    """A message of type ``name`` with every field drawn from its whole range."""
    cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]
    args = []
    for field, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        length = cls.array_lengths[cls.ordered_fieldnames.index(field)]
        args.append(_value(draw, field, ftype, length))
    return cls(*args)


@fuzz_settings(40)
@given(st.lists(hostile_messages(), min_size=1, max_size=10))
def test_hostile_field_values_keep_the_vehicle_in_its_box(vc, msgs):
    ap = _autopilot(vc)
    fence = ap.settings.geofence
    with LockstepLink(ap) as link:
        mav = link.client.mav
        sent_commands = []
        for m in msgs:
            link.client.conn.write(m.pack(mav))
            if m.get_type() in ("COMMAND_LONG", "COMMAND_INT") and m.target_system in (0, 1):
                if m.target_component in (0, 1):
                    sent_commands.append(m.command)
        got = link.step(0.5)
        if _foreign(link, set()):
            reject()
        acked = [a.command for a in got if a.get_type() == "COMMAND_ACK"]
        assert sorted(acked) == sorted(sent_commands)  # every command for us is answered once
        link.run(1.0)
        event(f"mode {ap.mode.name}, armed {ap.armed}")
        p = ap.position_enu_m
        bound = float(np.max(ap.sim.bound_m))
        assert all(math.isfinite(v) for v in p)
        lo = np.array([fence.x_m[0], fence.y_m[0], min(fence.z_m[0], START_ENU[2])]) - bound
        hi = np.array([fence.x_m[1], fence.y_m[1], fence.z_m[1]]) + bound
        assert np.all(lo <= p) and np.all(p <= hi), (p, fence)
        assert ap.sim.bound_violations == 0
        _still_answers(link)
