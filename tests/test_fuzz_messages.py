"""Fuzzing the Zenoh wire decoders (companion/messages.py): poses, goals, the validator.

Property (docs/fuzzing.md): any payload either decodes into a message satisfying its invariants
(finite numbers, an id that fits a Zenoh key, seq >= 0, a unit quaternion, a goal inside the room
when a room is given), or raises ``MessageError`` (an ``InputError``) carrying a ``DropReason``
whose value starts the one-line message.  ``PoseValidator.validate`` never raises on a payload: it
returns the accepted pose or a counted ``Drop``, and a drop changes no person's position.
"""

from __future__ import annotations

import json
import math

from hypothesis import example, given
from hypothesis import strategies as st

from companion.grid import Room
from companion.messages import (
    MAX_PAYLOAD_BYTES,
    Drop,
    DropReason,
    GoalMessage,
    MessageError,
    PoseMessage,
    PoseValidator,
    decode_goal,
    decode_pose,
    encode_goal,
    encode_pose,
)
from tests.fuzzutil import (
    assert_clean_rejection,
    edits,
    fuzz_settings,
    json_values,
    mutate,
    tree_mutations,
)

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
VALID_POSE = {
    "v": 1,
    "id": "h0",
    "t": 100.0,
    "seq": 7,
    "frame": "room",
    "p": [0.1, 0.2, 1.7],
    "q": [1.0, 0.0, 0.0, 0.0],
}
VALID_GOAL = {"v": 1, "p": [0.5, 1.0, 1.5], "frame": "room"}
_ID_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")


def _pose_invariants(msg: PoseMessage) -> None:
    assert isinstance(msg.person_id, str) and 1 <= len(msg.person_id) <= 64
    assert set(msg.person_id) <= _ID_CHARS
    assert isinstance(msg.t_s, float) and math.isfinite(msg.t_s)
    assert isinstance(msg.seq, int) and not isinstance(msg.seq, bool) and msg.seq >= 0
    assert len(msg.p_room_m) == 3 and all(isinstance(v, float) for v in msg.p_room_m)
    assert all(math.isfinite(v) for v in msg.p_room_m)
    if msg.q_wxyz is not None:
        assert len(msg.q_wxyz) == 4 and all(math.isfinite(v) for v in msg.q_wxyz)
        assert 0.9 < math.sqrt(sum(c * c for c in msg.q_wxyz)) < 1.1
    # what decodes re-encodes to strict JSON and decodes to the same message
    assert decode_pose(encode_pose(msg)) == msg


def _check_rejection(exc: MessageError) -> None:
    msg = assert_clean_rejection(exc, MessageError)
    assert isinstance(exc.reason, DropReason)
    assert msg.startswith(exc.reason.value + ": ") and exc.detail.strip()


def _decode_pose_property(data: bytes) -> None:
    try:
        msg = decode_pose(data)
    except MessageError as exc:
        _check_rejection(exc)
    else:
        _pose_invariants(msg)


def _decode_goal_property(data: bytes, room: Room | None) -> None:
    try:
        goal = decode_goal(data, room)
    except MessageError as exc:
        _check_rejection(exc)
    else:
        assert isinstance(goal, GoalMessage) and len(goal.p_room_m) == 3
        assert all(isinstance(v, float) and math.isfinite(v) for v in goal.p_room_m)
        if room is not None:
            x, y, z = goal.p_room_m
            assert room.contains_xy(x, y) and room.z_min_m <= z <= room.z_max_m
        assert decode_goal(encode_goal(goal), room) == goal


def _json(obj: object) -> bytes:
    # allow_nan: NaN/Infinity literals are what a sloppy sender writes; the decoder must cope
    return json.dumps(obj, allow_nan=True).encode()


# --- found by hypothesis: a JSON integer too large for a float made float() raise OverflowError
HUGE_INT_T = b'{"v":1,"id":"a","t":1' + b"0" * 400 + b',"seq":0,"frame":"room","p":[0,0,0]}'
HUGE_INT_P = b'{"v":1,"id":"a","t":0,"seq":0,"frame":"room","p":[0,0,1' + b"0" * 309 + b"]}"


@fuzz_settings(200)
@given(st.binary(max_size=600))
@example(b"")
@example(b"\xff\xfe")
@example(b"[" * 5000)
@example(b"1" * (MAX_PAYLOAD_BYTES + 1))
@example(HUGE_INT_T)
@example(HUGE_INT_P)
def test_pose_from_random_bytes(data):
    _decode_pose_property(data)


@fuzz_settings(150)
@given(st.one_of(json_values, tree_mutations(VALID_POSE)))
@example({**VALID_POSE, "t": 10**400})
@example({**VALID_POSE, "p": [0, 0, -(10**309)]})
@example({**VALID_POSE, "q": [10**200, 0, 0, 0]})
@example({**VALID_POSE, "q": [1e200, 1e200, 0, 0]})
@example({**VALID_POSE, "seq": True})
@example({**VALID_POSE, "id": "x" * 65})
def test_pose_from_mutated_json(obj):
    _decode_pose_property(_json(obj))


@fuzz_settings(150)
@given(edits)
def test_pose_from_mutated_bytes(es):
    _decode_pose_property(mutate(encode_pose(decode_pose(_json(VALID_POSE))), es))


@fuzz_settings(100)
@given(
    st.one_of(json_values, tree_mutations(VALID_GOAL), st.binary(max_size=200)),
    st.booleans(),
)
@example({**VALID_GOAL, "p": [10**400, 0, 0]}, True)
@example({**VALID_GOAL, "p": [0.0, 0.0, 10**309]}, False)
def test_goal_from_garbage(obj, with_room):
    data = obj if isinstance(obj, bytes) else _json(obj)
    _decode_goal_property(data, ROOM if with_room else None)


@fuzz_settings(50)
@given(
    st.lists(
        st.tuples(
            st.one_of(tree_mutations(VALID_POSE), json_values, st.binary(max_size=100)),
            st.floats(98.0, 103.0, allow_nan=False),  # receiver time near the pose's t
            st.sampled_from([None, "wary/humans/h0/pose", "wary/humans/zz/pose", "x/y"]),
        ),
        max_size=30,
    )
)
def test_validator_never_raises_and_drops_move_nobody(stream):
    v = PoseValidator(ROOM)
    for obj, now_s, key in stream:
        before = {pid: (s.last_t_s, s.last_p_room_m) for pid, s in v.people.items()}
        data = obj if isinstance(obj, bytes) else _json(obj)
        out = v.validate(data, now_s, key)
        after = {pid: (s.last_t_s, s.last_p_room_m) for pid, s in v.people.items()}
        if isinstance(out, Drop):
            assert isinstance(out.reason, DropReason) and out.detail.strip()
            assert {k: after[k] for k in before} == before  # nobody moved
            assert all(after[k] == (None, None) for k in set(after) - set(before))
        else:
            _pose_invariants(out)
            assert after[out.person_id] == (out.t_s, out.p_room_m)
    counts = v.counters()
    assert counts["accepted"] + sum(counts[r.value] for r in DropReason) == len(stream)


def test_regressions_found_by_fuzzing_are_non_finite_drops():
    for data in (HUGE_INT_T, HUGE_INT_P):
        try:
            decode_pose(data)
        except MessageError as exc:
            assert exc.reason is DropReason.NON_FINITE
            assert "beyond float range" in str(exc)
        else:
            raise AssertionError("a 400-digit integer decoded as a pose")
    assert decode_pose(_json(VALID_POSE)).p_room_m == (0.1, 0.2, 1.7)
