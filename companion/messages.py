"""Wire messages on Zenoh: people's poses in, goals in.  Pure: no clocks, no sockets.

Pose (key ``wary/humans/<id>/pose``, encoding ``application/json``), design brief::

    {"v": 1, "id": "h0", "t": <s>, "seq": <int>, "frame": "room",
     "p": [x, y, z], "q": [w, x, y, z] | null}

Goal (key ``wary/drones/<id>/goal``)::

    {"v": 1, "p": [x, y, z], "frame": "room"}

``t`` is seconds on the receiver's wall clock (the bridge shifts the source time to "now", see
docs/bridge.md); ``p`` is metres in the room frame (ENU); ``q`` an optional unit quaternion.

A ROS 2 node may send the same pose as a CDR ``geometry_msgs/msg/PoseStamped`` or
``TransformStamped`` instead (:mod:`companion.ros2_cdr`, docs/ecosystem.md): the id is then taken
from the key, ``t`` from the header stamp, and ``frame_id`` must name the room.
:func:`decode_pose_payload` tells the two apart (encoding, else content) and every later check
is the same for both.

Decoding is split in two so that every rule is testable without a clock:

* :func:`decode_pose` checks what the bytes alone decide (JSON, schema, version, frame, finite
  numbers) and raises :class:`MessageError` carrying a :class:`DropReason`.
* :func:`check_pose` checks what depends on the receiver (room bounds, time against ``now_s``,
  time order, speed against the person's last accepted pose) given that state as arguments;
  :func:`check_stream` adds the stream's clock (a pose stamped ahead of it is ``time_ahead``).
* :class:`PoseValidator` keeps the per-person state and the per-reason counters, and is what a
  daemon calls with each payload, the time it arrived and the source it came from.  Each
  person's accepted poses form a *stream* (:class:`Stream`: later, within reach, on the stream's
  clock); a pose that does not continue it (a future stamp, an old one, a far place) cannot evict
  it, and rate tokens are taken only by valid poses, per source (:class:`ValidatorSettings`).
"""

from __future__ import annotations

import enum
import json
import math
import re
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from companion import ros2_cdr
from companion.errors import InputError
from companion.grid import Room
from companion.ros2_cdr import CdrError, Ros2Settings

SCHEMA_VERSION = 1
FRAME = "room"
ENCODING = "application/json"
POSE_KEY_EXPR = "wary/humans/*/pose"
GOAL_KEY_EXPR = "wary/drones/*/goal"
MAX_PAYLOAD_BYTES = 4096
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def pose_key(person_id: str) -> str:
    """The Zenoh key a person's poses are published on."""
    check_id(person_id, "person id")
    return f"wary/humans/{person_id}/pose"


def goal_key(drone_id: str) -> str:
    """The Zenoh key a drone's goal is published on."""
    check_id(drone_id, "drone id")
    return f"wary/drones/{drone_id}/goal"


def id_from_key(key: str) -> str | None:
    """``wary/humans/<id>/pose`` or ``wary/drones/<id>/goal`` -> ``<id>``; None if neither."""
    parts = key.split("/")
    if (
        len(parts) == 4
        and parts[0] == "wary"
        and ((parts[1], parts[3]) in (("humans", "pose"), ("drones", "goal")))
    ):
        return parts[2] if _ID_RE.match(parts[2]) else None
    return None


def check_id(value: str, what: str) -> None:
    """Refuse an id that is not 1-64 characters of [A-Za-z0-9_.-] (ids go into Zenoh keys)."""
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise InputError(f"{what} must be 1-64 characters of [A-Za-z0-9_.-], got {value!r}")


class DropReason(enum.Enum):
    """Why a received message was dropped.  ``value`` is the name logged and counted."""

    NOT_JSON = "not_json"
    BAD_SCHEMA = "bad_schema"
    WRONG_VERSION = "wrong_version"
    WRONG_FRAME = "wrong_frame"
    NON_FINITE = "non_finite"
    OUTSIDE_ROOM = "outside_room"
    TIME_FAR_FROM_NOW = "time_far_from_now"
    TIME_BACKWARDS = "time_backwards"
    TIME_AHEAD = "time_ahead"
    DUPLICATE = "duplicate"
    TELEPORT = "teleport"
    RATE_LIMIT = "rate_limit"
    TOO_MANY_PEOPLE = "too_many_people"
    NOT_CDR = "not_cdr"  # a ROS 2 payload that is not a CDR PoseStamped / TransformStamped
    WRONG_TYPE = "wrong_type"  # a ROS 2 key naming another message type (or its hash)


class MessageError(InputError):
    """A message refused, with the reason it is counted under."""

    def __init__(self, reason: DropReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Drop:
    """A dropped message: the reason and a one-line human detail."""

    reason: DropReason
    detail: str
    person_id: str | None = None


@dataclass(frozen=True)
class PoseMessage:
    """One decoded pose.  Position in the room frame (ENU), metres; time in seconds."""

    person_id: str
    t_s: float
    seq: int
    p_room_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        check_id(self.person_id, "person id")
        if not math.isfinite(self.t_s):
            raise MessageError(DropReason.NON_FINITE, f"t = {self.t_s}")
        if len(self.p_room_m) != 3 or not all(math.isfinite(v) for v in self.p_room_m):
            raise MessageError(DropReason.NON_FINITE, f"p = {self.p_room_m}")
        if self.q_wxyz is not None and (
            len(self.q_wxyz) != 4 or not all(math.isfinite(v) for v in self.q_wxyz)
        ):
            raise MessageError(DropReason.NON_FINITE, f"q = {self.q_wxyz}")
        if self.seq < 0:
            raise MessageError(DropReason.BAD_SCHEMA, f"seq must be >= 0, got {self.seq}")


@dataclass(frozen=True)
class GoalMessage:
    """A goal for a drone, room frame (ENU), metres."""

    p_room_m: tuple[float, float, float]


def encode_pose(msg: PoseMessage) -> bytes:
    """The pose as compact JSON bytes (the schema above)."""
    obj = {
        "v": SCHEMA_VERSION,
        "id": msg.person_id,
        "t": msg.t_s,
        "seq": msg.seq,
        "frame": FRAME,
        "p": list(msg.p_room_m),
        "q": None if msg.q_wxyz is None else list(msg.q_wxyz),
    }
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_goal(msg: GoalMessage) -> bytes:
    obj = {"v": SCHEMA_VERSION, "p": list(msg.p_room_m), "frame": FRAME}
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _parse_object(data: bytes) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError(DropReason.NOT_JSON, f"payload is {type(data).__name__}, not bytes")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(
            DropReason.BAD_SCHEMA, f"payload is {len(data)} bytes (limit {MAX_PAYLOAD_BYTES})"
        )
    try:
        obj = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise MessageError(DropReason.NOT_JSON, f"{type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise MessageError(
            DropReason.BAD_SCHEMA, f"expected a JSON object, got {type(obj).__name__}"
        )
    if "v" not in obj:
        raise MessageError(DropReason.BAD_SCHEMA, "missing key 'v'")
    v = obj["v"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError(DropReason.BAD_SCHEMA, f"'v' must be an integer, got {v!r}")
    if v != SCHEMA_VERSION:
        raise MessageError(DropReason.WRONG_VERSION, f"v = {v}, this receiver reads v = 1")
    return obj


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MessageError(DropReason.BAD_SCHEMA, f"{what} must be a number, got {value!r}")
    try:
        f = float(value)
    except OverflowError:  # a JSON integer beyond the float range
        raise MessageError(
            DropReason.NON_FINITE, f"{what} is an integer beyond float range"
        ) from None
    if not math.isfinite(f):
        raise MessageError(DropReason.NON_FINITE, f"{what} = {value!r}")
    return f


def _vector(value: Any, n: int, what: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise MessageError(DropReason.BAD_SCHEMA, f"{what} must be a list of {n} numbers")
    return tuple(_number(v, f"{what}[{i}]") for i, v in enumerate(value))


def _frame(obj: dict[str, Any]) -> None:
    frame = obj.get("frame")
    if not isinstance(frame, str):
        raise MessageError(DropReason.BAD_SCHEMA, f"'frame' must be a string, got {frame!r}")
    if frame != FRAME:
        raise MessageError(DropReason.WRONG_FRAME, f"frame = {frame!r}, expected 'room'")


def decode_pose(data: bytes) -> PoseMessage:
    """Bytes -> :class:`PoseMessage`, or :class:`MessageError` with the reason.

    Checks only what the bytes decide: JSON object, ``v == 1``, keys and types, ``frame == "room"``,
    finite numbers.  The receiver-dependent checks are :func:`check_pose`.
    """
    obj = _parse_object(data)
    for key in ("id", "t", "seq", "frame", "p"):
        if key not in obj:
            raise MessageError(DropReason.BAD_SCHEMA, f"missing key {key!r}")
    pid = obj["id"]
    if not isinstance(pid, str) or not _ID_RE.match(pid):
        raise MessageError(
            DropReason.BAD_SCHEMA, f"'id' must match [A-Za-z0-9_.-]{{1,64}}: {pid!r}"
        )
    seq = obj["seq"]
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise MessageError(DropReason.BAD_SCHEMA, f"'seq' must be an integer >= 0, got {seq!r}")
    _frame(obj)
    t_s = _number(obj["t"], "t")
    p = _vector(obj["p"], 3, "p")
    q_raw = obj.get("q")
    q = None if q_raw is None else _vector(q_raw, 4, "q")
    if q is not None:
        norm = math.sqrt(sum(c * c for c in q))
        if not 0.9 < norm < 1.1:
            raise MessageError(
                DropReason.BAD_SCHEMA, f"'q' must be a unit quaternion, |q| = {norm}"
            )
    return PoseMessage(
        pid, t_s, seq, (p[0], p[1], p[2]), None if q is None else (q[0], q[1], q[2], q[3])
    )


def decode_pose_ros2(data: bytes, key: str | None, settings: Ros2Settings) -> PoseMessage:
    """A CDR geometry_msgs PoseStamped / TransformStamped on a ROS 2 key -> :class:`PoseMessage`
    (id from the key, time from the header stamp, ``seq`` 0: ROS 2 headers carry none), or
    :class:`MessageError` with the reason.  The same checks as :func:`decode_pose` apply: size,
    frame, finite numbers, a unit quaternion."""
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(
            DropReason.BAD_SCHEMA, f"payload is {len(data)} bytes (limit {MAX_PAYLOAD_BYTES})"
        )
    if key is None:
        raise MessageError(DropReason.BAD_SCHEMA, "a ROS 2 pose names its person by its key")
    try:
        pid, msgtype = ros2_cdr.person_and_type(key, settings)
        pose = ros2_cdr.decode_pose_cdr(data, msgtype, settings.frame_id)
    except CdrError as exc:
        raise MessageError(DropReason(exc.reason), exc.detail) from None
    norm = math.sqrt(sum(c * c for c in pose.q_wxyz))
    if not 0.9 < norm < 1.1:
        raise MessageError(DropReason.BAD_SCHEMA, f"orientation must be a unit quaternion, |q| = "
                                                  f"{norm}")  # fmt: skip
    return PoseMessage(pid, pose.t_s, 0, pose.p_m, pose.q_wxyz)


def decode_pose_payload(
    data: bytes, key: str | None, encoding: str | None = None, ros2: Ros2Settings | None = None
) -> PoseMessage:
    """A pose as JSON (:func:`decode_pose`, its id matching the key's) or as ROS 2 CDR
    (:func:`decode_pose_ros2`), told apart by the encoding when set, else by content
    (:func:`companion.ros2_cdr.payload_kind`)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError(DropReason.NOT_JSON, f"payload is {type(data).__name__}, not bytes")
    if ros2_cdr.payload_kind(data, encoding) == "cdr":
        return decode_pose_ros2(data, key, ros2 or Ros2Settings())
    msg = decode_pose(data)
    if key is not None and id_from_key(key) != msg.person_id:
        raise MessageError(DropReason.BAD_SCHEMA, f"id {msg.person_id!r} does not match key "
                                                  f"{key!r}")  # fmt: skip
    return msg


def decode_goal(data: bytes, room: Room | None = None) -> GoalMessage:
    """Bytes -> :class:`GoalMessage`; with a room, a goal outside it is ``outside_room``."""
    obj = _parse_object(data)
    if "p" not in obj or "frame" not in obj:
        raise MessageError(DropReason.BAD_SCHEMA, "a goal needs keys 'p' and 'frame'")
    _frame(obj)
    p = _vector(obj["p"], 3, "p")
    if room is not None and not (
        room.contains_xy(p[0], p[1]) and room.z_min_m <= p[2] <= room.z_max_m
    ):
        raise MessageError(DropReason.OUTSIDE_ROOM, f"goal {p} is outside the room")
    return GoalMessage((p[0], p[1], p[2]))


@dataclass(frozen=True)
class ValidatorSettings:
    """Thresholds of :func:`check_pose` and of :class:`PoseValidator`'s per-person state.

    ``room_margin_m``: how far outside the room's floor (or its z range) a pose may be (mocap
    volumes overhang walls).  ``max_time_offset_s``: |t - now| allowed (clock skew between the
    bridge's and the receiver's machines plus transport delay).  ``max_speed_mps`` and
    ``jump_allowance_m``: a pose is a teleport when it is further than
    ``max_speed_mps * dt + jump_allowance_m`` from the person's last accepted pose (the allowance
    absorbs mocap noise on tiny dt).  ``max_rate_hz``/``burst``: token bucket per person and per
    source (receiver clock), taken only by poses that passed every check, so a flood of invalid
    poses spends nobody's tokens; ``max_sources`` buckets per person (more sources share one).

    A person's accepted poses form a *stream*: each one later than the last, within reach of it
    and no more than ``ahead_tol_s`` ahead of the stream's clock (the largest ``t - arrival``
    over its latest poses).  A pose that does not continue her stream (stamped in the future,
    out of order, elsewhere) is dropped and starts or continues a *rival* stream, which replaces
    hers only once it has ``confirm_poses`` poses since her last one and hers has had none for
    ``takeover_after_s`` (a restarted bridge, a re-acquired marker): a peer cannot take over a
    track that is being confirmed by consistent poses.

    ``max_people``: distinct ids kept (a flood of fresh ids cannot grow memory).  An id becomes a
    *person* after ``confirm_poses`` accepted poses; to make room for a new id, ids that never
    became a person are forgotten after ``unconfirmed_forget_after_s`` of silence, people after
    ``forget_after_s`` (receiver clock).  A new id refused for want of room is counted
    (``PoseValidator.refused_people``): an unknown person, which the intake turns into a hold.
    """

    room_margin_m: float = 1.0
    max_time_offset_s: float = 2.0
    max_speed_mps: float = 6.0
    jump_allowance_m: float = 0.3
    max_rate_hz: float = 400.0
    burst: float = 40.0
    max_people: int = 32
    forget_after_s: float = 30.0
    ahead_tol_s: float = 0.1
    takeover_after_s: float = 0.25
    confirm_poses: int = 3
    unconfirmed_forget_after_s: float = 0.5
    max_sources: int = 4

    def __post_init__(self) -> None:
        for name in ("room_margin_m", "max_time_offset_s", "max_speed_mps", "jump_allowance_m",
                     "forget_after_s", "ahead_tol_s", "takeover_after_s",
                     "unconfirmed_forget_after_s"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"validator {name} must be finite and >= 0, got {v}")
        if not (self.max_rate_hz > 0 and self.burst >= 1 and self.max_people >= 1):
            raise InputError("validator max_rate_hz > 0, burst >= 1, max_people >= 1 required")
        if not (self.confirm_poses >= 1 and self.max_sources >= 1):
            raise InputError(
                f"validator confirm_poses and max_sources must be >= 1, got "
                f"{self.confirm_poses}, {self.max_sources}"
            )


OFFSET_WINDOW = 32  # poses of a stream whose median t - arrival is its clock


@dataclass
class Stream:
    """A self-consistent run of one id's poses: the last one, when it arrived, and the stream's
    clock offsets ``t - arrival`` (s) over its latest poses."""

    last_t_s: float | None = None
    last_p_room_m: tuple[float, float, float] | None = None
    last_rx_s: float | None = None
    poses: int = 0
    offsets_s: deque[float] = field(default_factory=lambda: deque(maxlen=OFFSET_WINDOW))
    arrivals_s: deque[float] = field(default_factory=lambda: deque(maxlen=OFFSET_WINDOW))

    def arrived_after(self, rx_s: float | None) -> int:
        """How many of its latest poses arrived after ``rx_s`` (all of them for None)."""
        return len(self.arrivals_s) if rx_s is None else sum(1 for r in self.arrivals_s if r > rx_s)

    def clock_offset_s(self) -> float:
        """The stream's ``t - arrival``: the largest over its latest poses, the one that was
        least delayed in transit (delays only ever make ``t - arrival`` smaller).  The median
        was biased by a burst of late deliveries: after her poses queued 0.3 s in a loaded
        Zenoh callback, the median moved 0.15 s back and her next 30 on-time poses read
        "ahead" (``tests/test_intake_hostile.py``)."""
        if not self.offsets_s:
            raise ValueError("an empty stream has no clock")
        return float(max(self.offsets_s))

    def extend(self, msg: PoseMessage, rx_s: float) -> None:
        self.last_t_s, self.last_p_room_m, self.last_rx_s = msg.t_s, msg.p_room_m, rx_s
        self.offsets_s.append(msg.t_s - rx_s)
        self.arrivals_s.append(rx_s)
        self.poses += 1


@dataclass
class Bucket:
    """A token bucket on the receiver's clock."""

    tokens: float = 0.0
    now_s: float | None = None


@dataclass
class PersonState:
    """What the receiver remembers of one id: her stream, a rival one, the rate buckets (one per
    source) and when a pose for her last arrived."""

    stream: Stream = field(default_factory=Stream)
    rival: Stream | None = None
    buckets: dict[str, Bucket] = field(default_factory=dict)
    heard_rx_s: float | None = None
    person: bool = False  # confirm_poses accepted: a person, no longer a throwaway id

    @property
    def last_t_s(self) -> float | None:
        return self.stream.last_t_s

    @property
    def last_p_room_m(self) -> tuple[float, float, float] | None:
        return self.stream.last_p_room_m

    def bucket(self, source: str | None, max_sources: int) -> Bucket:
        """The bucket of this source (``""`` when the sample names none; beyond ``max_sources``
        sources the rest share ``"*"``)."""
        name = source or ""
        if name not in self.buckets and len(self.buckets) >= max_sources:
            name = "*"
        return self.buckets.setdefault(name, Bucket())


def take_token(bucket: Bucket, now_s: float, settings: ValidatorSettings) -> bool:
    """Token bucket: refill ``max_rate_hz`` per receiver second, up to ``burst``; take one."""
    if bucket.now_s is None:
        bucket.tokens = settings.burst
    else:
        dt_s = max(0.0, now_s - bucket.now_s)
        bucket.tokens = min(settings.burst, bucket.tokens + dt_s * settings.max_rate_hz)
    bucket.now_s = now_s
    if bucket.tokens >= 1.0:
        bucket.tokens -= 1.0
        return True
    return False


def check_static(
    msg: PoseMessage, room: Room, now_s: float, settings: ValidatorSettings = ValidatorSettings()
) -> Drop | None:
    """What needs no per-person state: outside_room, then time_far_from_now."""
    x, y, z = msg.p_room_m
    m = settings.room_margin_m
    if not (room.contains_xy(x, y, m) and room.z_min_m - m <= z <= room.z_max_m + m):
        return Drop(DropReason.OUTSIDE_ROOM, f"p = {msg.p_room_m} (margin {m} m)", msg.person_id)
    if abs(msg.t_s - now_s) > settings.max_time_offset_s:
        return Drop(
            DropReason.TIME_FAR_FROM_NOW,
            f"t - now = {msg.t_s - now_s:+.3f} s (limit {settings.max_time_offset_s} s)",
            msg.person_id,
        )
    return None


def check_order(
    msg: PoseMessage,
    last_t_s: float | None,
    last_p_room_m: tuple[float, float, float] | None,
    settings: ValidatorSettings = ValidatorSettings(),
) -> Drop | None:
    """Against the last accepted pose: duplicate / time_backwards, then teleport
    (|p - p_last| > v_max * (t - t_last) + allowance)."""
    if last_t_s is None:
        return None
    if msg.t_s == last_t_s:
        return Drop(DropReason.DUPLICATE, f"t = {msg.t_s} repeats", msg.person_id)
    if msg.t_s < last_t_s:
        return Drop(
            DropReason.TIME_BACKWARDS, f"t went back {last_t_s - msg.t_s:.3f} s", msg.person_id
        )
    if last_p_room_m is None:
        return None
    dt_s = msg.t_s - last_t_s
    dist_m = math.dist(msg.p_room_m[:2], last_p_room_m[:2])
    allowed_m = settings.max_speed_mps * dt_s + settings.jump_allowance_m
    if dist_m > allowed_m:
        return Drop(
            DropReason.TELEPORT,
            f"moved {dist_m:.2f} m in {dt_s:.3f} s (allowed {allowed_m:.2f} m)",
            msg.person_id,
        )
    return None


def check_pose(
    msg: PoseMessage,
    room: Room,
    now_s: float,
    last_t_s: float | None,
    last_p_room_m: tuple[float, float, float] | None,
    settings: ValidatorSettings = ValidatorSettings(),
) -> Drop | None:
    """The receiver-dependent checks against one last pose (:func:`check_static` then
    :func:`check_order`); None when the pose is acceptable."""
    return check_static(msg, room, now_s, settings) or check_order(
        msg, last_t_s, last_p_room_m, settings
    )


def check_stream(
    stream: Stream, msg: PoseMessage, rx_s: float, settings: ValidatorSettings
) -> Drop | None:
    """Whether ``msg``, arrived at ``rx_s``, continues ``stream``: not stamped more than
    ``ahead_tol_s`` ahead of the stream's clock (time_ahead), then :func:`check_order`."""
    if not stream.offsets_s:
        return None
    ahead_s = (msg.t_s - rx_s) - stream.clock_offset_s()
    if ahead_s > settings.ahead_tol_s:
        return Drop(
            DropReason.TIME_AHEAD,
            f"stamped {ahead_s:.3f} s ahead of this person's stream (limit "
            f"{settings.ahead_tol_s} s)",
            msg.person_id,
        )
    return check_order(msg, stream.last_t_s, stream.last_p_room_m, settings)


def rival_takes_over(
    state: PersonState, msg: PoseMessage, rx_s: float, settings: ValidatorSettings
) -> Stream | None:
    """A pose her stream refused: add it to the rival stream (or start one, unless a live rival
    refuses it too).  The rival when it now replaces her stream (``confirm_poses`` poses that
    arrived after her last one, and hers silent for ``takeover_after_s``), else None.  Changes
    only ``state.rival``.

    Counting only the rival's poses since she fell silent is what makes a takeover evidence of a
    restarted source (a bridge at mocap rate sends dozens in ``takeover_after_s``), not of a
    lying peer that drips one pose every half second and waits for a gap in her deliveries: on
    a loaded machine her poses queued for 0.25 s and such a peer's third pose took her track."""
    rival = state.rival
    if rival is not None and check_stream(rival, msg, rx_s, settings) is not None:
        rival_rx_s = rival.last_rx_s if rival.last_rx_s is not None else -math.inf
        if rx_s - rival_rx_s <= settings.takeover_after_s:
            return None
        rival = None
    if rival is None:
        rival = state.rival = Stream()
    rival.extend(msg, rx_s)
    last = state.stream.last_rx_s
    silent = last is None or rx_s - last >= settings.takeover_after_s
    confirmed = rival.arrived_after(last) >= settings.confirm_poses
    return rival if confirmed and silent else None


@dataclass
class PoseValidator:
    """Decode + check payloads for a daemon; keeps per-person state and per-reason counters.

    Call :meth:`validate` with each payload, the receiver's time when it arrived and the key and
    source it came on.  A dropped message never changes a person's stream (it may feed her rival
    stream, see :class:`ValidatorSettings`), so garbage cannot move a person, and it takes no
    rate tokens, so garbage cannot crowd her out.
    """

    room: Room
    settings: ValidatorSettings = field(default_factory=ValidatorSettings)
    ros2: Ros2Settings = field(default_factory=Ros2Settings)
    people: dict[str, PersonState] = field(default_factory=dict)
    dropped: Counter[str] = field(default_factory=Counter)
    accepted: int = 0
    forgotten: int = 0  # ids forgotten after their silence (to admit new ones)
    takeovers: int = 0  # rival streams that replaced a silent one
    refused_people: int = 0  # new ids refused for want of room: unknown people
    first_refused: tuple[str, float] | None = None  # (id, arrival) of the first one refused

    def validate(
        self,
        data: bytes,
        now_s: float,
        key: str | None = None,
        source: str | None = None,
        encoding: str | None = None,
    ) -> PoseMessage | Drop:
        """One payload (JSON or ROS 2 CDR, :func:`decode_pose_payload`) -> the accepted pose, or
        a :class:`Drop` (also counted in ``dropped``)."""
        if not math.isfinite(now_s):
            raise ValueError(f"receiver time must be finite, got {now_s}")
        try:
            msg = decode_pose_payload(data, key, encoding, self.ros2)
        except MessageError as exc:
            return self._drop(Drop(exc.reason, exc.detail))
        drop = check_static(msg, self.room, now_s, self.settings)
        if drop is not None:
            return self._drop(drop)
        state = self._admit(msg.person_id, now_s)
        if state is None:
            return self._drop(
                Drop(
                    DropReason.TOO_MANY_PEOPLE,
                    f"already tracking {len(self.people)} ids: an unknown person",
                    msg.person_id,
                )
            )
        state.heard_rx_s = now_s
        return self._against_streams(state, msg, now_s, source)

    def _against_streams(
        self, state: PersonState, msg: PoseMessage, now_s: float, source: str | None
    ) -> PoseMessage | Drop:
        drop = check_stream(state.stream, msg, now_s, self.settings)
        rival = None if drop is None else rival_takes_over(state, msg, now_s, self.settings)
        if drop is not None and rival is None:
            return self._drop(drop)
        if not take_token(state.bucket(source, self.settings.max_sources), now_s, self.settings):
            return self._drop(
                Drop(
                    DropReason.RATE_LIMIT,
                    f"over {self.settings.max_rate_hz:g} Hz for {msg.person_id} from "
                    f"{source or 'its key'}",
                    msg.person_id,
                )
            )
        if rival is not None:  # her stream fell silent: the rival, confirmed, is hers now
            state.stream, state.rival = rival, None
            self.takeovers += 1
        else:
            state.stream.extend(msg, now_s)
        state.person = state.person or state.stream.poses >= self.settings.confirm_poses
        self.accepted += 1
        return msg

    def hold_cause(self) -> str | None:
        """Why the drone must hold, from the first new id refused for want of room on (an
        unknown person is a dangerous person); None while every id has been admitted."""
        if self.first_refused is None:
            return None
        pid, rx_s = self.first_refused
        return (
            f"an unknown person: id {pid!r} refused at {rx_s:.3f} s, the table of "
            f"{self.settings.max_people} ids is full ({self.refused_people} refused)"
        )

    def is_person(self, person_id: str) -> bool:
        """Whether the id has become a person (``confirm_poses`` accepted poses)."""
        state = self.people.get(person_id)
        return state is not None and state.person

    def _admit(self, person_id: str, now_s: float) -> PersonState | None:
        """The id's state, made now if new; None when the table is full (counted)."""
        state = self.people.get(person_id)
        if state is not None:
            return state
        if len(self.people) >= self.settings.max_people:
            self._forget_silent(now_s)
        if len(self.people) >= self.settings.max_people:
            self.refused_people += 1
            if self.first_refused is None:
                self.first_refused = (person_id, now_s)
            return None
        state = self.people[person_id] = PersonState()
        return state

    def _drop(self, drop: Drop) -> Drop:
        self.dropped[drop.reason.value] += 1
        return drop

    def _forget_silent(self, now_s: float) -> None:
        """Forget the ids silent for ``forget_after_s`` (people) or ``unconfirmed_forget_after_s``
        (ids that never became a person)."""
        s = self.settings
        silent = [
            pid
            for pid, st in self.people.items()
            if st.heard_rx_s is None
            or now_s - st.heard_rx_s
            >= (s.forget_after_s if st.person else s.unconfirmed_forget_after_s)
        ]
        for pid in silent:
            del self.people[pid]
        self.forgotten += len(silent)

    def counters(self) -> dict[str, int]:
        """Accepted count and every reason's count (zeros included), for logs and summaries."""
        out = {"accepted": self.accepted}
        out.update({r.value: self.dropped.get(r.value, 0) for r in DropReason})
        return out
