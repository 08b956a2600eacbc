"""Pose and goal messages: round trips, and a garbage test for every drop reason."""

from __future__ import annotations

import json
import math
import random

import pytest

from companion.errors import InputError
from companion.grid import Room
from companion.messages import (
    Drop,
    DropReason,
    GoalMessage,
    MessageError,
    PoseMessage,
    PoseValidator,
    ValidatorSettings,
    check_pose,
    decode_goal,
    decode_pose,
    encode_goal,
    encode_pose,
    goal_key,
    id_from_key,
    pose_key,
)

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
NOW_S = 1_700_000_000.0


def raw(**over):
    obj = {
        "v": 1,
        "id": "h0",
        "t": NOW_S,
        "seq": 0,
        "frame": "room",
        "p": [0.1, 0.2, 1.7],
        "q": None,
    }
    obj.update(over)
    return json.dumps(obj).encode()


def reason_of(data: bytes) -> DropReason:
    with pytest.raises(MessageError) as info:
        decode_pose(data)
    return info.value.reason


def test_round_trip_pose_and_goal():
    msg = PoseMessage("h0", NOW_S + 0.25, 7, (1.0, -0.5, 1.67), (1.0, 0.0, 0.0, 0.0))
    assert decode_pose(encode_pose(msg)) == msg
    no_q = PoseMessage("alice_2", 3.5, 0, (0.0, 0.0, 0.0))
    assert decode_pose(encode_pose(no_q)) == no_q
    assert json.loads(encode_pose(no_q))["q"] is None
    g = GoalMessage((-0.27, -0.8, 1.5))
    assert decode_goal(encode_goal(g), ROOM) == g


def test_keys():
    assert pose_key("h0") == "wary/humans/h0/pose"
    assert goal_key("d1") == "wary/drones/d1/goal"
    assert id_from_key("wary/humans/h0/pose") == "h0"
    assert id_from_key("wary/drones/d1/goal") == "d1"
    assert id_from_key("wary/humans/h0/state") is None
    with pytest.raises(ValueError, match="person id"):
        pose_key("a/b")


def test_random_bytes_are_not_json_or_bad_schema_never_crash():
    rng = random.Random(0)
    seen = set()
    for _ in range(2000):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64)))
        seen.add(reason_of(data))
    assert seen <= {DropReason.NOT_JSON, DropReason.BAD_SCHEMA}
    assert DropReason.NOT_JSON in seen


@pytest.mark.parametrize(
    "data, reason",
    [
        (b"\xff\xfe{", DropReason.NOT_JSON),
        (b'{"v": 1, ', DropReason.NOT_JSON),
        (b"[1, 2, 3]", DropReason.BAD_SCHEMA),
        (b'"h0"', DropReason.BAD_SCHEMA),
        (b"{}", DropReason.BAD_SCHEMA),
        (b"[" * 100_000, DropReason.BAD_SCHEMA),  # over the size limit
        (raw(v=2), DropReason.WRONG_VERSION),
        (raw(v=0), DropReason.WRONG_VERSION),
        (raw(v="1"), DropReason.BAD_SCHEMA),
        (raw(v=True), DropReason.BAD_SCHEMA),
        (raw(frame="world"), DropReason.WRONG_FRAME),
        (raw(frame=None), DropReason.BAD_SCHEMA),
        (raw(id=""), DropReason.BAD_SCHEMA),
        (raw(id="x/y"), DropReason.BAD_SCHEMA),
        (raw(id=3), DropReason.BAD_SCHEMA),
        (raw(seq=-1), DropReason.BAD_SCHEMA),
        (raw(seq=1.5), DropReason.BAD_SCHEMA),
        (raw(p=[0.0, 0.0]), DropReason.BAD_SCHEMA),
        (raw(p=[0.0, "1", 0.0]), DropReason.BAD_SCHEMA),
        (raw(p=[0.0, True, 0.0]), DropReason.BAD_SCHEMA),
        (raw(t="now"), DropReason.BAD_SCHEMA),
        (raw(q=[1.0, 0.0, 0.0]), DropReason.BAD_SCHEMA),
        (raw(q=[2.0, 0.0, 0.0, 0.0]), DropReason.BAD_SCHEMA),
        (raw(p=[float("nan"), 0.0, 1.0]), DropReason.NON_FINITE),
        (raw(t=float("inf")), DropReason.NON_FINITE),
        (raw(q=[float("nan"), 0.0, 0.0, 0.0]), DropReason.NON_FINITE),
        (b'{"v":1,"id":"h0","t":1e999,"seq":0,"frame":"room","p":[0,0,0]}', DropReason.NON_FINITE),
    ],
)
def test_decode_garbage(data, reason):
    assert reason_of(data) is reason


def test_validator_accepts_a_walk_and_counts_zero_drops():
    v = PoseValidator(ROOM)
    for i in range(50):
        t_s = NOW_S + i * 0.01
        out = v.validate(raw(t=t_s, seq=i, p=[0.01 * i, 0.0, 1.7]), now_s=t_s, key=pose_key("h0"))
        assert isinstance(out, PoseMessage), out
    c = v.counters()
    assert c["accepted"] == 50
    assert sum(c[r.value] for r in DropReason) == 0


def test_validator_outside_room_and_time_far_from_now():
    v = PoseValidator(ROOM)
    out = v.validate(raw(p=[10.0, 0.0, 1.0]), NOW_S)
    assert isinstance(out, Drop) and out.reason is DropReason.OUTSIDE_ROOM
    out = v.validate(raw(p=[0.0, 0.0, 3.5]), NOW_S)  # z above room + 1 m margin
    assert isinstance(out, Drop) and out.reason is DropReason.OUTSIDE_ROOM
    # within the 1 m margin: accepted (mocap volumes overhang walls)
    assert isinstance(v.validate(raw(p=[2.5, 0.0, 1.0]), NOW_S), PoseMessage)
    out = v.validate(raw(t=NOW_S + 5.0), NOW_S)
    assert isinstance(out, Drop) and out.reason is DropReason.TIME_FAR_FROM_NOW
    out = v.validate(raw(t=0.0), NOW_S)  # a source time never shifted to now
    assert isinstance(out, Drop) and out.reason is DropReason.TIME_FAR_FROM_NOW
    assert v.counters()["outside_room"] == 2 and v.counters()["time_far_from_now"] == 2


def test_validator_backwards_and_duplicate_time():
    v = PoseValidator(ROOM)
    assert isinstance(v.validate(raw(t=NOW_S, seq=0), NOW_S), PoseMessage)
    back = v.validate(raw(t=NOW_S - 0.5, seq=1), NOW_S)
    assert isinstance(back, Drop) and back.reason is DropReason.TIME_BACKWARDS
    dup = v.validate(raw(t=NOW_S, seq=2), NOW_S + 0.01)
    assert isinstance(dup, Drop) and dup.reason is DropReason.DUPLICATE
    assert isinstance(v.validate(raw(t=NOW_S + 0.1, seq=3), NOW_S + 0.1), PoseMessage)


def test_validator_teleport_10m_in_100ms_then_reacquire():
    room = Room(-10.0, 10.0, -10.0, 10.0)
    v = PoseValidator(room)
    assert isinstance(v.validate(raw(t=NOW_S, p=[-5.0, 0.0, 1.7]), NOW_S), PoseMessage)
    jump = v.validate(raw(t=NOW_S + 0.1, p=[5.0, 0.0, 1.7]), NOW_S + 0.1)
    assert isinstance(jump, Drop) and jump.reason is DropReason.TELEPORT
    assert "10.00 m" in jump.detail
    # the person did not move: a pose near the last accepted one is fine
    assert isinstance(v.validate(raw(t=NOW_S + 0.2, p=[-4.9, 0.0, 1.7]), NOW_S + 0.2), PoseMessage)
    # a fast walker (2 m/s) is not a teleport
    assert isinstance(v.validate(raw(t=NOW_S + 0.7, p=[-3.9, 0.0, 1.7]), NOW_S + 0.7), PoseMessage)
    # after long enough, a far pose is physically possible again (6 m/s * 1.5 s > 9 m)
    far = v.validate(raw(t=NOW_S + 2.2, p=[5.0, 0.0, 1.7]), NOW_S + 2.2)
    assert isinstance(far, PoseMessage)


def test_validator_2khz_flood_is_rate_limited_to_about_max_rate():
    s = ValidatorSettings(max_rate_hz=400.0, burst=40.0)
    v = PoseValidator(ROOM, s)
    n = 2000  # one second at 2 kHz, each one a valid, increasing pose
    accepted = 0
    for i in range(n):
        t_s = NOW_S + i / 2000.0
        if isinstance(v.validate(raw(t=t_s, seq=i), t_s), PoseMessage):
            accepted += 1
    # 400 Hz for 1 s plus the 40-message burst, minus rounding at the bucket edge
    assert 430 <= accepted <= 441
    assert v.counters()["rate_limit"] == n - accepted


def test_validator_too_many_people_and_key_mismatch():
    v = PoseValidator(ROOM, ValidatorSettings(max_people=3))
    for i in range(5):
        v.validate(raw(id=f"p{i}"), NOW_S)
    assert set(v.people) == {"p0", "p1", "p2"}
    assert v.counters()["too_many_people"] == 2
    out = v.validate(raw(id="p0", t=NOW_S + 0.1), NOW_S + 0.1, key="wary/humans/p1/pose")
    assert isinstance(out, Drop) and out.reason is DropReason.BAD_SCHEMA


def test_ids_silent_for_forget_after_s_make_room_for_new_people():
    """A full table does not lock out new people for good: people who sent nothing for
    forget_after_s are forgotten when a new one arrives; within that time a new id is refused."""
    v = PoseValidator(ROOM, ValidatorSettings(max_people=3, forget_after_s=10.0))
    for i in range(3):
        for k in range(3):  # confirm_poses: a person, not a throwaway id
            t = NOW_S - 0.02 + 0.01 * k
            assert not isinstance(v.validate(raw(id=f"p{i}", t=t), t), Drop)
    # p2 keeps talking; 5 s later the table is still full and nobody has been silent 10 s
    assert not isinstance(v.validate(raw(id="p2", t=NOW_S + 5.0), NOW_S + 5.0), Drop)
    out = v.validate(raw(id="new1", t=NOW_S + 5.0), NOW_S + 5.0)
    assert isinstance(out, Drop) and out.reason is DropReason.TOO_MANY_PEOPLE
    # 10.5 s after their last message p0 and p1 are forgotten; p2 (5.5 s silent) stays
    t = NOW_S + 10.5
    assert not isinstance(v.validate(raw(id="new1", t=t), t), Drop)
    assert set(v.people) == {"p2", "new1"} and v.forgotten == 2
    assert v.counters()["too_many_people"] == 1
    with pytest.raises(InputError, match="forget_after_s must be finite and >= 0"):
        ValidatorSettings(forget_after_s=float("nan"))
    with pytest.raises(InputError, match="forget_after_s must be finite and >= 0"):
        ValidatorSettings(forget_after_s=-1.0)


def test_dropped_message_does_not_move_the_person():
    v = PoseValidator(ROOM)
    v.validate(raw(t=NOW_S, p=[0.0, 0.0, 1.7]), NOW_S)
    v.validate(raw(t=NOW_S + 0.1, p=[float("nan"), 0.0, 1.7]), NOW_S + 0.1)
    v.validate(raw(t=NOW_S + 0.2, p=[1.0, 0.0, 1.7], frame="world"), NOW_S + 0.2)
    state = v.people["h0"]
    assert state.last_t_s == NOW_S and state.last_p_room_m == (0.0, 0.0, 1.7)


def test_check_pose_pure():
    msg = PoseMessage("h0", 10.0, 0, (0.0, 0.0, 1.0))
    assert check_pose(msg, ROOM, 10.5, None, None) is None
    d = check_pose(msg, ROOM, 10.5, 9.99, (1.0, 0.0, 1.0))
    assert d is not None and d.reason is DropReason.TELEPORT


def test_goal_garbage():
    with pytest.raises(MessageError) as info:
        decode_goal(b"garbage")
    assert info.value.reason is DropReason.NOT_JSON
    with pytest.raises(MessageError) as info:
        decode_goal(json.dumps({"v": 1, "p": [50.0, 0.0, 1.0], "frame": "room"}).encode(), ROOM)
    assert info.value.reason is DropReason.OUTSIDE_ROOM
    with pytest.raises(MessageError) as info:
        decode_goal(json.dumps({"v": 1, "p": [0.0, 0.0, math.inf]}).encode())
    assert info.value.reason is DropReason.BAD_SCHEMA
    with pytest.raises(MessageError) as info:
        decode_goal(b'{"v":1,"p":[0,0,NaN],"frame":"room"}')
    assert info.value.reason is DropReason.NON_FINITE
    with pytest.raises(MessageError) as info:
        decode_goal(b'{"v":1,"p":[0,0,1],"frame":"ned"}')
    assert info.value.reason is DropReason.WRONG_FRAME


def test_settings_reject_nonsense():
    with pytest.raises(ValueError):
        ValidatorSettings(max_speed_mps=float("nan"))
    with pytest.raises(ValueError):
        ValidatorSettings(max_rate_hz=0.0)
    with pytest.raises(ValueError):
        PoseValidator(ROOM).validate(raw(), float("nan"))
