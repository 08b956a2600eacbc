"""ROS 2 interop over Zenoh (issue 17, item 2): CDR poses in, the plan and pose out.

The CDR bytes are made here with rosbags' own serializer (as a ROS 2 node's would be: the same
CDR a DDS or rmw_zenoh publisher puts on the wire), published through real Zenoh on 127.0.0.1
on the keys zenoh-bridge-ros2dds and rmw_zenoh use, and read by a real ``PoseIntake``.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from companion.config import parse_config
from companion.errors import InputError
from companion.grid import Room
from companion.intake import PoseIntake
from companion.messages import (
    DropReason,
    PoseMessage,
    PoseValidator,
    ValidatorSettings,
    encode_pose,
    pose_key,
)
from companion.ros2_cdr import (
    POSE_STAMPED,
    TRANSFORM_STAMPED,
    Ros2Outlet,
    Ros2Settings,
    decode_path,
    parse_rmw_zenoh_key,
    payload_kind,
    pose_key_exprs,
    rmw_zenoh_key,
)
from companion.zenoh_io import CDR_ENCODING, Publisher, ReceiveQueue, Subscriber, open_session
from companion.zenoh_io import ZenohSettings as ZS
from tests.netutil import free_port, wait_until

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
# as rmw_zenoh on Jazzy names the topic /wary/humans/h2/pose of PoseStamped in domain 0
RMW_KEY_H2 = (
    "0/wary/humans/h2/pose/geometry_msgs::msg::dds_::PoseStamped_/"
    "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
)
RATE_HZ = 50.0
N_POSES = 30


def _header(t_s: float, frame: str):
    sec = math.floor(t_s)
    stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t_s - sec) * 1e9))
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def pose_stamped(t_s: float, xyz, frame: str = "room", q_xyzw=(0.0, 0.0, 0.0, 1.0)) -> bytes:
    """A geometry_msgs/msg/PoseStamped, CDR, by rosbags' serializer."""
    pos = T["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2])
    q = T["geometry_msgs/msg/Quaternion"](x=q_xyzw[0], y=q_xyzw[1], z=q_xyzw[2], w=q_xyzw[3])
    msg = T[POSE_STAMPED](
        header=_header(t_s, frame), pose=T["geometry_msgs/msg/Pose"](position=pos, orientation=q)
    )
    return bytes(TS.serialize_cdr(msg, POSE_STAMPED))


def transform_stamped(t_s: float, xyz, frame: str = "room", child: str = "h3") -> bytes:
    """A geometry_msgs/msg/TransformStamped (vrpn_client_ros / mocap4r2 style), CDR."""
    tr = T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2])
    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    transform = T["geometry_msgs/msg/Transform"](translation=tr, rotation=q)
    msg = T[TRANSFORM_STAMPED](
        header=_header(t_s, frame), child_frame_id=child, transform=transform
    )
    return bytes(TS.serialize_cdr(msg, TRANSFORM_STAMPED))


def walk_xyz(i: int) -> tuple[float, float, float]:
    """Her walk: 0.8 m/s along x, sampled at RATE_HZ (room frame ENU, m)."""
    return (-1.5 + 0.8 * i / RATE_HZ, 0.5, 1.7)


@pytest.fixture
def sessions():
    ep = f"tcp/127.0.0.1:{free_port()}"
    daemon = open_session(ZS.listening(ep))
    sender = open_session(ZS.connecting(ep))
    assert wait_until(lambda: len(list(sender.info.peers_zid())) == 1, 10.0)
    yield daemon, sender
    sender.close()
    daemon.close()


def _route(pub: Publisher, intake: PoseIntake, keys: list[str]) -> None:
    """Wait till every key's subscription has reached the sender (garbage payloads: counted as
    drops, never accepted), then forget what arrived."""
    for key in keys:

        def pump(key: str = key) -> bool:
            pub.put(key, b"\x00\x01\x00\x00warm-up")
            return any(item[0] == key for item in intake.queue.drain())

        assert wait_until(pump, 10.0, 0.05), key
    time.sleep(0.2)
    intake.queue.drain()


def _collect(intake: PoseIntake, want: int, got: list) -> list:
    assert wait_until(lambda: got.extend(intake.poll()) or len(got) >= want, 10.0)
    return got


@pytest.mark.network
def test_cdr_pose_stamped_stream_is_tracked_exactly_as_the_json_one(sessions):
    daemon, sender = sessions
    intake = PoseIntake(daemon, ROOM)
    json_pub, bridge_pub = Publisher(sender), Publisher(sender, zenoh.Encoding.ZENOH_BYTES)
    rmw_pub = Publisher(sender, CDR_ENCODING)
    _route(bridge_pub, intake, [pose_key("h1"), RMW_KEY_H2])
    t0_s = time.time()
    for i in range(N_POSES):
        t_s = t0_s + i / RATE_HZ
        json_pub.put(pose_key("h0"), encode_pose(PoseMessage("h0", t_s, i, walk_xyz(i))))
        bridge_pub.put(pose_key("h1"), pose_stamped(t_s, walk_xyz(i)))  # content-detected
        rmw_pub.put(RMW_KEY_H2, pose_stamped(t_s, walk_xyz(i)))  # encoding application/cdr
        time.sleep(1.0 / RATE_HZ)
    got = _collect(intake, 3 * N_POSES, [])
    ids = ("h0", "h1", "h2")
    by_id = {pid: [(p.t_s, *p.xy_m) for p in got if p.person_id == pid] for pid in ids}
    assert {k: len(v) for k, v in by_id.items()} == {"h0": N_POSES, "h1": N_POSES, "h2": N_POSES}
    for pid in ("h1", "h2"):  # the same times (to the nanosecond stamp) and places
        assert np.allclose(np.array(by_id[pid]), np.array(by_id["h0"]), rtol=0, atol=1e-6)
    counters = intake.counters()
    assert counters["accepted"] == 3 * N_POSES
    assert all(counters[r.value] == 0 for r in DropReason), counters
    assert intake.validator.is_person("h1") and intake.validator.is_person("h2")
    intake.close()


@pytest.mark.network
def test_transform_stamped_on_a_prefixed_bridge_key_is_tracked(sessions):
    daemon, sender = sessions
    ros2 = Ros2Settings(prefix="lab", frame_id="mocap_room")
    intake = PoseIntake(daemon, ROOM, ros2=ros2)
    pub = Publisher(sender, zenoh.Encoding.ZENOH_BYTES)
    key = "lab/wary/humans/h3/pose"
    _route(pub, intake, [key])
    t0_s = time.time()
    for i in range(10):
        pub.put(key, transform_stamped(t0_s + i / RATE_HZ, walk_xyz(i), frame="mocap_room"))
        time.sleep(1.0 / RATE_HZ)
    got = _collect(intake, 10, [])
    assert [p.person_id for p in got] == ["h3"] * 10
    assert got[-1].t_s == pytest.approx(t0_s + 9 / RATE_HZ, abs=1e-6)
    assert tuple(got[-1].xy_m) == pytest.approx(walk_xyz(9)[:2], abs=1e-12)
    assert intake.last_accepted["h3"].q_wxyz == (1.0, 0.0, 0.0, 0.0)
    intake.close()


def _garbage(t_s: float) -> list[tuple[str, bytes, str]]:
    """(key, payload, expected drop reason) for each kind of bad ROS 2 pose."""
    good = pose_stamped(t_s, walk_xyz(0))
    point = bytes(TS.serialize_cdr(T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
                                   "geometry_msgs/msg/Point"))  # fmt: skip
    point_key = RMW_KEY_H2.replace("PoseStamped_", "Point_")
    stale_hash = RMW_KEY_H2[: -len("10f3")] + "dead"
    bridge = pose_key("h1")
    return [
        (bridge, good[:-9], "not_cdr"),  # truncated
        (bridge, good + bytes(16), "not_cdr"),  # trailing bytes: not this layout
        (bridge, point, "not_cdr"),  # another type on a bridge key: no layout fits
        (point_key, point, "wrong_type"),  # rmw_zenoh names another type
        (stale_hash, good, "wrong_type"),  # rmw_zenoh: another PoseStamped definition
        (bridge, pose_stamped(t_s, (math.nan, 0.5, 1.7)), "non_finite"),
        (bridge, pose_stamped(t_s, (0.0, 0.5, 1.7), q_xyzw=(0, 0, 0, math.inf)), "non_finite"),
        (bridge, pose_stamped(t_s, walk_xyz(0), frame="map"), "wrong_frame"),
        (bridge, pose_stamped(t_s, walk_xyz(0), q_xyzw=(0, 0, 0, 0)), "bad_schema"),
        ("wary/humans/h1/twist", good, "bad_schema"),  # a key that names no person
        (bridge, pose_stamped(t_s + 60.0, walk_xyz(0)), "time_far_from_now"),
        (bridge, pose_stamped(t_s, (9.0, 0.5, 1.7)), "outside_room"),
    ]


def test_garbage_cdr_is_refused_with_its_reason_pure():
    v = PoseValidator(ROOM)
    now_s = time.time()
    for key, payload, reason in _garbage(now_s):
        out = v.validate(payload, now_s, key)
        assert getattr(out, "reason", None) == DropReason(reason), (key, reason, out)
        assert out.detail and "\n" not in out.detail


def test_mutated_cdr_is_a_pose_or_a_counted_drop_never_an_exception():
    import random

    rng = random.Random(17)
    now_s = time.time()
    good = pose_stamped(now_s, walk_xyz(0)), transform_stamped(now_s, walk_xyz(0))
    v = PoseValidator(ROOM, ValidatorSettings(max_rate_hz=1e6, burst=1e6))
    for i in range(3000):
        data = bytearray(rng.choice(good))
        for _ in range(rng.randint(1, 4)):  # flip, cut or grow, past the 4-byte CDR header
            if len(data) <= 5:
                break
            op, at = rng.randrange(3), rng.randrange(4, len(data))
            if op == 0:
                data[at] = rng.randrange(256)
            elif op == 1:
                del data[at:]
            else:
                data[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 12)))
        key = rng.choice([pose_key("h0"), RMW_KEY_H2])
        out = v.validate(bytes(data), now_s + i * 1e-3, key)
        assert isinstance(out, PoseMessage) or isinstance(out.reason, DropReason)
    counters = v.counters()
    assert counters["accepted"] + sum(counters[r.value] for r in DropReason) == 3000
    assert counters["not_cdr"] > 1000  # most mutations break the layout


def test_every_check_after_decoding_is_the_same_for_cdr_and_json():
    """A hostile mix (teleports, repeats, old and future stamps, floods, fresh ids) as JSON into
    one validator and as CDR into another, same arrival times: the same verdict for each."""
    import random

    rng = random.Random(5)
    settings = ValidatorSettings(max_rate_hz=20.0, burst=2.0, max_people=3)
    as_json, as_cdr = PoseValidator(ROOM, settings), PoseValidator(ROOM, settings)
    t0_s, t_s, rx_s = time.time(), time.time(), time.time()
    for i in range(1500):
        pid = rng.choice(["h0", "h0", "h0", "h1", f"x{rng.randrange(6)}"])
        rx_s += rng.choice([0.0, 0.001, 0.01, 0.02])
        t_s = rng.choice([rx_s, rx_s, t_s, t_s - 0.5, rx_s + 1.0, rx_s + 3.0])
        x = -1.5 + 0.8 * (t_s - t0_s) % 3.0 + rng.choice([0.0, 0.0, 0.0, 2.5])
        xyz = (x, rng.choice([0.5, 0.5, 9.0]), 1.7)
        verdicts = []
        for v, data in ((as_json, encode_pose(PoseMessage(pid, t_s, 0, xyz))),
                        (as_cdr, pose_stamped(t_s, xyz))):  # fmt: skip
            out = v.validate(data, rx_s, pose_key(pid))
            verdicts.append(getattr(out, "reason", "accepted"))
        assert verdicts[0] == verdicts[1], (i, verdicts)
    counters = as_cdr.counters()
    assert counters == as_json.counters(), counters
    assert counters["accepted"] > 100 and counters["rate_limit"] > 0 and counters["teleport"] > 0
    assert counters["time_ahead"] + counters["time_far_from_now"] > 0
    assert counters["too_many_people"] > 0 and counters["time_backwards"] > 0
    assert counters["duplicate"] > 0 and counters["outside_room"] > 0


@pytest.mark.network
def test_garbage_cdr_over_zenoh_is_counted_and_her_track_goes_on(sessions):
    daemon, sender = sessions
    intake = PoseIntake(daemon, ROOM, settings=ValidatorSettings(max_time_offset_s=5.0))
    pub = Publisher(sender, zenoh.Encoding.ZENOH_BYTES)
    # "wary/humans/h1/twist" is not subscribed to: never received, so not counted
    cases = [c for c in _garbage(time.time()) if c[0] != "wary/humans/h1/twist"]
    _route(pub, intake, sorted({k for k, _, _ in cases}))
    t0_s = time.time()
    for i, (key, payload, _reason) in enumerate(cases):
        pub.put(pose_key("h1"), pose_stamped(t0_s + i / RATE_HZ, walk_xyz(i)))
        pub.put(key, payload)
    got = _collect(intake, len(cases), [])
    assert [p.person_id for p in got] == ["h1"] * len(cases)
    want: dict[str, int] = {}
    for _, _, reason in cases:
        want[reason] = want.get(reason, 0) + 1
    counters = intake.counters()
    assert {r: counters[r] for r in want} == want
    assert counters["accepted"] == len(cases)
    assert intake._subs[0].handler_errors == 0
    intake.close()


@pytest.mark.network
def test_plan_published_as_nav_msgs_path_and_decoded_back(sessions):
    daemon, sender = sessions
    settings = Ros2Settings(plan_key="wary/drones/d0/plan_path", pose_key="wary/drones/d0/pose")
    queue = ReceiveQueue()
    sub = Subscriber(sender, "wary/drones/d0/*", queue)
    publisher = Publisher(daemon, CDR_ENCODING)
    outlet = Ros2Outlet(settings, publisher.put)
    t0_s = time.time()
    times_s = [t0_s + 0.25 * k for k in range(5)]
    positions_enu_m = [[0.1 * k, -0.2 * k, 1.5] for k in range(5)]

    def pump() -> bool:
        outlet.plan(t0_s, times_s, positions_enu_m)
        outlet.pose(t0_s, [0.3, 0.4, 1.5])
        return len({item[0] for item in queue.drain()}) == 2

    assert wait_until(pump, 10.0, 0.05)
    outlet.plan(t0_s, times_s, positions_enu_m)
    outlet.pose(t0_s, [0.3, 0.4, 1.5])
    assert wait_until(lambda: len(queue) >= 2, 5.0)
    items = {item[0]: item for item in queue.drain()}
    path_item, pose_item = items["wary/drones/d0/plan_path"], items["wary/drones/d0/pose"]
    assert path_item.encoding == "application/cdr" == pose_item.encoding
    path = TS.deserialize_cdr(path_item[1], "nav_msgs/msg/Path")  # as a ROS 2 reader would
    assert path.header.frame_id == "room" and len(path.poses) == 5
    assert path.header.stamp.sec == math.floor(t0_s)
    decoded = decode_path(path_item[1])
    assert [t for t, _ in decoded] == pytest.approx(times_s, abs=1e-6)
    assert [list(p) for _, p in decoded] == positions_enu_m
    pose = TS.deserialize_cdr(pose_item[1], POSE_STAMPED)
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == (0.3, 0.4, 1.5)
    sub.close()
    publisher.close()


def test_rmw_zenoh_keys_and_subscriptions():
    assert rmw_zenoh_key(0, "/wary/humans/h2/pose", POSE_STAMPED) == RMW_KEY_H2
    assert parse_rmw_zenoh_key(RMW_KEY_H2) == (
        0, "wary/humans/h2/pose", POSE_STAMPED, RMW_KEY_H2.rsplit("/", 1)[1]
    )  # fmt: skip
    humble = "7/vrpn/h4/pose/geometry_msgs::msg::dds_::PoseStamped_/TypeHashNotSupported"
    assert parse_rmw_zenoh_key(humble) == (7, "vrpn/h4/pose", POSE_STAMPED, "TypeHashNotSupported")
    assert parse_rmw_zenoh_key("wary/humans/h0/pose") is None
    assert pose_key_exprs(Ros2Settings()) == ("wary/humans/*/pose", "*/wary/humans/*/pose/*/*")
    s = Ros2Settings(id_pattern="vrpn/{id}/pose", prefix="lab", domain_id=7)
    assert pose_key_exprs(s) == ("lab/vrpn/*/pose", "7/vrpn/*/pose/*/*")
    v = PoseValidator(ROOM, ros2=s)
    now_s = time.time()
    assert isinstance(v.validate(pose_stamped(now_s, walk_xyz(0)), now_s, humble), PoseMessage)
    wrong_domain = humble.replace("7/", "3/", 1)
    out = v.validate(pose_stamped(now_s + 0.01, walk_xyz(0)), now_s, wrong_domain)
    assert out.reason is DropReason.BAD_SCHEMA and "domain 3" in out.detail


def test_payload_kind_by_encoding_then_content():
    cdr = pose_stamped(1.0, walk_xyz(0))
    assert payload_kind(cdr, None) == "cdr" == payload_kind(cdr, "zenoh/bytes")
    assert payload_kind(b"{}", "application/cdr;geometry_msgs/msg/PoseStamped") == "cdr"
    assert payload_kind(cdr, "application/json") == "json"  # the encoding wins
    assert payload_kind(b'{"v": 1}', None) == "json" == payload_kind(b"garbage", None)
    v = PoseValidator(ROOM)
    out = v.validate(cdr, 1.0, pose_key("h0"), encoding="application/json")
    assert out.reason is DropReason.NOT_JSON  # the JSON path, unchanged


def test_config_zenoh_ros2_table():
    base = {"scenario": "paper-room", "zenoh": {"listen": ["tcp/127.0.0.1:7447"]}}
    assert parse_config(base).ros2 == Ros2Settings()
    table = {"prefix": "lab", "domain_id": 3, "frame_id": "world", "plan_key": "a/plan"}
    cfg = parse_config({**base, "zenoh": {**base["zenoh"], "ros2": table}}, "c.toml")
    assert cfg.ros2 == Ros2Settings(prefix="lab", domain_id=3, frame_id="world", plan_key="a/plan")
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    for bad, match in [
        ({"colour": 1}, "unknown keys"),
        ({"domain_id": "0"}, "domain_id: expected an integer"),
        ({"domain_id": 999}, "0-232"),
        ({"id_pattern": "wary/humans/pose"}, "'{id}' once"),
        ({"plan_key": "a/*/plan"}, "plan_key"),
    ]:
        with pytest.raises(InputError, match=match) as exc:
            parse_config({**base, "zenoh": {"ros2": bad}}, "c.toml")
        assert str(exc.value).startswith("c.toml [zenoh.ros2]") and "\n" not in str(exc.value)


def _daemon(ros2: dict, zenoh_port: int, mav_port: int | None = None):
    import io

    from companion.daemon import Daemon

    table = {"listen": [f"tcp/127.0.0.1:{zenoh_port}"], "ros2": ros2}
    mav_url = f"udpin:127.0.0.1:{mav_port or free_port(2)}"
    cfg = parse_config(
        {
            "scenario": "demo-crossing",
            "zenoh": table,
            "log": {"path": ""},
            "mavlink": {"url": mav_url, "signing": "off"},
        }
    )
    return Daemon(cfg, out=io.StringIO())  # fmt: skip


def _close_daemon(d) -> None:
    for close in (d.intake.close, d.publisher.close, d.ros2_publisher.close, d.session.close,
                  d.link.close):  # fmt: skip
        close()


@pytest.mark.network
def test_daemon_takes_ros2_poses_and_publishes_its_plan_and_pose():
    from companion.daemon import static_plan
    from companion.daemon_core import TickResult
    from tests.mavpeer import AutopilotPeer

    port, mav_port = free_port(), free_port(2)
    keys = {"plan_key": "wary/drones/d0/plan_path", "pose_key": "wary/drones/d0/pose_ros"}
    d = _daemon({"prefix": "lab", **keys}, port, mav_port)
    autopilot = AutopilotPeer(f"udpout:127.0.0.1:{mav_port}", heartbeat_hz=20.0)
    autopilot.pos_ned = [0.4, 0.3, -1.5]  # north, east, down: ENU (0.3, 0.4, 1.5)
    peer = open_session(ZS.connecting(f"tcp/127.0.0.1:{port}"))
    try:
        queue, pose_queue = ReceiveQueue(), ReceiveQueue()
        sub = Subscriber(peer, "wary/drones/d0/plan_path", queue)
        pose_sub = Subscriber(peer, "wary/drones/d0/pose_ros", pose_queue)
        pub = Publisher(peer, zenoh.Encoding.ZENOH_BYTES)
        key = "lab/wary/humans/h5/pose"
        assert wait_until(
            lambda: (
                pub.put(key, pose_stamped(time.time(), walk_xyz(0)))
                or any(p.person_id == "h5" for p in d.intake.poll())
            ),
            10.0,
            0.05,
        )
        hold_enu_m = np.array([0.2, -0.1, 1.5])

        def plan_seen() -> bool:
            now_s = time.monotonic()
            d._publish_plan(TickResult(now_s, True, False, {}, plan=static_plan(hold_enu_m, now_s)))
            return len(queue) > 0

        assert wait_until(plan_seen, 10.0, 0.05)
        item = queue.drain()[-1]
        assert item.encoding == "application/cdr"
        points = decode_path(item[1])
        assert len(points) >= 1 and all(np.allclose(p, hold_enu_m) for _, p in points)
        assert abs(points[0][0] - time.time()) < 5.0  # stamped on the wall clock
        assert wait_until(lambda: d._publish_state() or len(pose_queue) > 0, 10.0, 0.05)
        pose = TS.deserialize_cdr(pose_queue.drain()[-1][1], POSE_STAMPED)
        xyz = (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z)
        assert xyz == pytest.approx((0.3, 0.4, 1.5), abs=1e-6) and pose.header.frame_id == "room"
        sub.close()
        pose_sub.close()
    finally:
        peer.close()
        autopilot.close()
        _close_daemon(d)


@pytest.mark.network
def test_daemon_publishes_nothing_for_ros2_by_default():
    from companion.daemon import static_plan
    from companion.daemon_core import TickResult
    from tests.mavpeer import AutopilotPeer

    mav_port = free_port(2)
    d = _daemon({}, free_port(), mav_port)
    autopilot = AutopilotPeer(f"udpout:127.0.0.1:{mav_port}", heartbeat_hz=20.0)
    try:
        assert wait_until(lambda: d.telemetry.state().pos_enu_m is not None, 10.0)
        now_s = time.monotonic()
        d._publish_plan(TickResult(now_s, True, False, {}, plan=static_plan(np.zeros(3), now_s)))
        d._publish_state()
        assert d.publisher.sent == 4  # plan, belief, forecast, state: JSON as before
        assert not d.ros2_out.enabled and d.ros2_publisher.sent == 0
    finally:
        autopilot.close()
        _close_daemon(d)
