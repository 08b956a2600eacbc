"""Zenoh transport on 127.0.0.1: config building, pass-through sections, real pub/sub, ACL."""

from __future__ import annotations

import json

import pytest

from companion.messages import PoseMessage, decode_pose, encode_pose, pose_key
from companion.zenoh_io import (
    Publisher,
    ReceiveQueue,
    Subscriber,
    ZenohSettings,
    build_config,
    open_session,
)
from tests.netutil import free_port, wait_until


@pytest.fixture
def pair():
    """A listening and a connecting session on a free loopback port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    listener = open_session(ZenohSettings.listening(ep))
    talker = open_session(ZenohSettings.connecting(ep))
    yield listener, talker
    talker.close()
    listener.close()


TLS = {"root_ca_certificate": "/etc/wary/ca.pem", "enable_mtls": True}


def test_build_config_sets_mode_endpoints_scouting_and_passthrough():
    s = ZenohSettings.from_mapping(
        {
            "mode": "client",
            "connect": ["tcp/10.0.0.2:7447"],
            "tls": TLS,
            "access_control": {"enabled": False, "default_permission": "allow"},
            "json5": {"transport/shared_memory/enabled": False},
        }
    )
    c = build_config(s)
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/10.0.0.2:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    tls = json.loads(c.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == "/etc/wary/ca.pem" and tls["enable_mtls"] is True
    assert json.loads(c.get_json("access_control"))["default_permission"] == "allow"
    assert json.loads(c.get_json("transport/shared_memory/enabled")) is False


@pytest.mark.parametrize(
    "table, match",
    [
        ({"mode": "satellite"}, "mode"),
        ({"listen": "nonsense"}, "endpoint"),
        ({"connect": [7447]}, "list of endpoint"),
        ({"colour": "blue"}, "unknown keys"),
        ({"tls": "yes"}, "must be a table"),
        ({"multicast_scouting": "on"}, "true or false"),
        ({"json5": {"no/such/key": 1}}, "no/such/key"),
    ],
)
def test_bad_settings_are_input_errors(table, match):
    with pytest.raises(ValueError, match=match):
        build_config(ZenohSettings.from_mapping(table))


def test_unbindable_endpoint_is_input_error():
    with pytest.raises(ValueError, match="cannot open zenoh session"):
        open_session(ZenohSettings(listen=("tcp/203.0.113.7:1",)))


@pytest.mark.network
def test_poses_flow_in_order_over_loopback(pair):
    listener, talker = pair
    q = ReceiveQueue()
    sub = Subscriber(listener, "wary/humans/*/pose", q)
    assert wait_until(lambda: len(list(talker.info.peers_zid())) == 1, 10.0)
    pub = Publisher(talker)
    warmup = encode_pose(PoseMessage("h0", 0.0, 0, (0.0, 0.0, 1.7)))

    def pump() -> bool:  # a put before the subscription has propagated is lost: retry
        pub.put(pose_key("h0"), warmup)
        return len(q) > 0

    assert wait_until(pump, 10.0, 0.05)
    q.drain()
    sent = [PoseMessage("h0", 1.0 + 0.01 * i, i + 1, (0.01 * i, 0.0, 1.7)) for i in range(50)]
    for m in sent:
        pub.put(pose_key("h0"), encode_pose(m))
    got: list = []

    def collect() -> bool:  # late warm-up puts (seq 0) may still arrive first: skip them
        got.extend(e for e in q.drain() if decode_pose(e[1]).seq > 0)
        return len(got) >= 50

    assert wait_until(collect, 10.0)
    assert [k for k, _, _ in got] == ["wary/humans/h0/pose"] * 50
    assert [decode_pose(p) for _, p, _ in got] == sent
    stamps = [t for _, _, t in got]
    assert stamps == sorted(stamps)
    assert sub.handler_errors == 0
    sub.close()
    pub.close()


@pytest.mark.network
def test_handler_exception_is_counted_not_raised():
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = open_session(ZenohSettings.listening(ep))
    try:

        def bad(key, payload, t):
            raise RuntimeError("boom")

        sub = Subscriber(s, "x/**", bad)
        s.put("x/y", b"1")  # local delivery within one session
        s.put("x/y", b"2")
        assert wait_until(lambda: sub.handler_errors == 2, 5.0)
        assert isinstance(sub.last_error, RuntimeError)
        sub.close()
    finally:
        s.close()


@pytest.mark.network
def test_access_control_passthrough_denies_goal_key():
    """An ACL section passed through the config really filters: poses pass, goals do not."""
    acl = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "poses",
                "messages": ["put", "declare_subscriber"],
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": ["wary/humans/*/pose"],
            }
        ],
        "subjects": [{"id": "tcp", "link_protocols": ["tcp"]}],
        "policies": [{"rules": ["poses"], "subjects": ["tcp"]}],
    }
    ep = f"tcp/127.0.0.1:{free_port()}"
    listener = open_session(ZenohSettings.from_mapping({"listen": [ep], "access_control": acl}))
    talker = open_session(ZenohSettings.connecting(ep))
    try:
        q = ReceiveQueue()
        subs = [Subscriber(listener, k, q) for k in ("wary/humans/*/pose", "wary/drones/*/goal")]
        pub = Publisher(talker)

        def pump() -> bool:
            pub.put("wary/humans/h0/pose", b"pose")
            pub.put("wary/drones/d0/goal", b"goal")
            return len(q) >= 5

        assert wait_until(pump, 10.0, 0.05)
        got = q.drain()
        assert {k for k, _, _ in got} == {"wary/humans/h0/pose"}
        for sub in subs:
            sub.close()
    finally:
        talker.close()
        listener.close()


def test_receive_queue_bounded_drops_oldest():
    q = ReceiveQueue(maxlen=3)
    for i in range(5):
        q("k", bytes([i]), float(i))
    assert q.overflowed == 2
    assert [p for _, p, _ in q.drain()] == [b"\x02", b"\x03", b"\x04"]
    assert q.get(timeout_s=0.01) is None
    with pytest.raises(ValueError):
        ReceiveQueue(0)


def test_zenoh_error_type_is_wrapped():
    with pytest.raises(ValueError, match="config file"):
        build_config(ZenohSettings(config_file="/nonexistent/zenoh.json5"))


def test_config_file_keeps_its_own_mode_and_endpoints_unless_given(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text(
        '{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7999"]}, '
        "scouting: {multicast: {enabled: false}}}"
    )

    def get(settings: ZenohSettings, path: str):
        return json.loads(build_config(settings).get_json(path))

    from_file = ZenohSettings(config_file=str(f))
    assert get(from_file, "mode") == "client"
    assert get(from_file, "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    given = ZenohSettings(mode="peer", connect=("tcp/127.0.0.1:7001",), config_file=str(f))
    assert get(given, "mode") == "peer"
    assert get(given, "connect/endpoints") == ["tcp/127.0.0.1:7001"]
    assert get(ZenohSettings(), "mode") == "peer"  # no file: the defaults
    assert get(ZenohSettings(), "scouting/multicast/enabled") is False


@pytest.mark.network
def test_publisher_sees_a_matching_subscriber(pair):
    listener, talker = pair
    pub = Publisher(talker)
    pub.declare("wary/humans/h0/pose")
    assert not pub.any_subscriber()
    sub = Subscriber(listener, "wary/humans/*/pose", ReceiveQueue())
    assert wait_until(pub.any_subscriber, 10.0)
    sub.close()
    assert wait_until(lambda: not pub.any_subscriber(), 10.0)
    pub.close()
