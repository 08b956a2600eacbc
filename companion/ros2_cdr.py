"""ROS 2 messages on Zenoh: CDR poses in, the plan and the drone's pose out.  Pure: no sockets.

A ROS 2 node reaches the companion through one of two Zenoh mappings (docs/ecosystem.md):

* **zenoh-bridge-ros2dds** puts a DDS topic ``/wary/humans/h0/pose`` on the key
  ``wary/humans/h0/pose`` (the topic without its leading slash), behind the bridge's optional
  namespace (``prefix`` here, e.g. ``lab/wary/humans/h0/pose``).
* **rmw_zenoh** puts it on ``<domain_id>/<topic>/<dds type name>/<type hash>``, e.g.
  ``0/wary/humans/h0/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_10f3...``; the type hash
  is ``RIHS01_<sha256>`` (Jazzy on) or ``TypeHashNotSupported`` (Humble).  Only these data keys
  are read; the ``@ros2_lv/...`` liveliness tokens are not needed to take a sample.

Either way the payload is a CDR-serialised ``geometry_msgs/msg/PoseStamped`` or
``geometry_msgs/msg/TransformStamped`` (as vrpn_client_ros and mocap4r2 publish them), read here
with ``rosbags``' maintained (de)serializer.  The person id is taken from the topic with a
pattern (``{id}`` one key chunk, default ``wary/humans/{id}/pose``), the time from the header
stamp, and ``frame_id`` must name the room frame (``frame_id``, default ``room``).  This module
raises :class:`CdrError` with a reason name; :mod:`companion.messages` turns it into a counted
drop and applies every other check exactly as to a JSON pose.
"""

from __future__ import annotations

import functools
import math
import re
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from companion.errors import InputError

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
PATH = "nav_msgs/msg/Path"
POSE_TYPES = (POSE_STAMPED, TRANSFORM_STAMPED)
DEFAULT_ID_PATTERN = "wary/humans/{id}/pose"
DEFAULT_FRAME_ID = "room"
# CDR encapsulation headers (representation id, options): CDR_BE, CDR_LE
CDR_HEADERS = (b"\x00\x00\x00\x00", b"\x00\x01\x00\x00")
JSON_ENCODINGS = ("application/json", "text/json")
CDR_ENCODINGS = ("application/cdr",)
NO_TYPE_HASH = "TypeHashNotSupported"  # rmw_zenoh on Humble
_ID_CHUNK = r"(?P<id>[A-Za-z0-9_.-]{1,64})"
_RMW_KEY_RE = re.compile(
    r"^(?P<domain>\d{1,3})/(?P<topic>.+)/(?P<type>[A-Za-z0-9_]+::[a-z]+::dds_::[A-Za-z0-9_]+_)"
    r"/(?P<hash>RIHS01_[0-9a-f]{64}|" + NO_TYPE_HASH + r")$"
)
_KEY_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.:%-]+$")


class CdrError(InputError):
    """A ROS 2 payload or key refused: ``reason`` is a :class:`~companion.messages.DropReason`
    value (``not_cdr``, ``wrong_type``, ``wrong_frame``, ``non_finite``, ``bad_schema``)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@functools.cache
def typestore() -> Typestore:
    """The ROS 2 message definitions (Humble's; the geometry and nav types are unchanged since)."""
    return get_typestore(Stores.ROS2_HUMBLE)


def _check_key_part(value: str, what: str, may_be_empty: bool = False) -> None:
    if may_be_empty and value == "":
        return
    chunks = value.split("/")
    if not all(_KEY_CHUNK_RE.match(c) for c in chunks):
        raise InputError(f"{what} must be '/'-separated Zenoh key chunks, got {value!r}")


@dataclass(frozen=True)
class Ros2Settings:
    """The ROS 2 side of the ``[zenoh.ros2]`` config table (docs/ecosystem.md).

    ``id_pattern``: the topic (no leading slash) a person's poses come on, ``{id}`` once, one
    chunk.  ``prefix``: zenoh-bridge-ros2dds' namespace ("" for none).  ``domain_id``: the
    rmw_zenoh domain read (None: any).  ``frame_id``: the room frame's name in ROS headers.
    ``plan_key`` / ``pose_key``: where the plan (nav_msgs/msg/Path) and the drone's pose
    (geometry_msgs/msg/PoseStamped) are published in CDR; None (the default) publishes neither.
    """

    id_pattern: str = DEFAULT_ID_PATTERN
    prefix: str = ""
    domain_id: int | None = None
    frame_id: str = DEFAULT_FRAME_ID
    plan_key: str | None = None
    pose_key: str | None = None

    def __post_init__(self) -> None:
        if self.id_pattern.count("{id}") != 1 or "{id}" not in self.id_pattern.split("/"):
            raise InputError(f"ros2 id_pattern needs '{{id}}' once, as a whole key chunk, got "
                             f"{self.id_pattern!r}")  # fmt: skip
        _check_key_part(self.id_pattern.replace("{id}", "id"), "ros2 id_pattern")
        _check_key_part(self.prefix, "ros2 prefix", may_be_empty=True)
        if self.domain_id is not None and not 0 <= self.domain_id <= 232:
            raise InputError(f"ros2 domain_id must be 0-232, got {self.domain_id}")
        if not self.frame_id or not self.frame_id.isprintable():
            raise InputError(f"ros2 frame_id must be a non-empty name, got {self.frame_id!r}")
        for name in ("plan_key", "pose_key"):
            key = getattr(self, name)
            if key is not None:
                _check_key_part(key, f"ros2 {name}")

    @staticmethod
    def from_mapping(table: Mapping[str, Any], where: str = "[zenoh.ros2]") -> Ros2Settings:
        """From the config table; an unknown key or a wrong type is one InputError."""
        known = {"id_pattern", "prefix", "domain_id", "frame_id", "plan_key", "pose_key"}
        unknown = set(table) - known
        if unknown:
            raise InputError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        for name, value in table.items():
            wanted, what = (int, "an integer") if name == "domain_id" else (str, "a string")
            if isinstance(value, bool) or not isinstance(value, wanted):
                raise InputError(f"{where} {name}: expected {what}, got {value!r}")
        try:
            return Ros2Settings(**dict(table))
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None


@functools.cache
def type_hash(msgtype: str) -> str:
    """The type's ``RIHS01_<sha256>`` hash (rosbags computes it from the definition)."""
    return typestore().hash_rihs01(msgtype)


def dds_type_name(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs::msg::dds_::PoseStamped_``."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def _msgtype(dds_name: str) -> str:
    pkg, kind, _dds, name = dds_name.split("::")
    return f"{pkg}/{kind}/{name[:-1]}"


def rmw_zenoh_key(domain_id: int, topic: str, msgtype: str) -> str:
    """The data key rmw_zenoh (Jazzy on) uses for ``topic`` of ``msgtype`` in a domain."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash(msgtype)}"


def parse_rmw_zenoh_key(key: str) -> tuple[int, str, str, str] | None:
    """``<domain>/<topic>/<dds type>/<hash>`` -> (domain, topic, msgtype, hash); None if the key
    is not an rmw_zenoh data key."""
    m = _RMW_KEY_RE.match(key)
    if m is None:
        return None
    return int(m["domain"]), m["topic"], _msgtype(m["type"]), m["hash"]


@functools.cache
def _id_regex(id_pattern: str) -> re.Pattern[str]:
    return re.compile("^" + re.escape(id_pattern).replace(r"\{id\}", _ID_CHUNK) + "$")


def person_and_type(key: str, settings: Ros2Settings) -> tuple[str, str | None]:
    """The person id a ROS 2 pose key names, and the message type when the key names one
    (rmw_zenoh); :class:`CdrError` (``bad_schema`` / ``wrong_type``) when it names none."""
    parsed = parse_rmw_zenoh_key(key)
    msgtype = None
    if parsed is not None:
        domain, topic, msgtype, hash_ = parsed
        if settings.domain_id is not None and domain != settings.domain_id:
            raise CdrError("bad_schema", f"key {key!r} is in ROS domain {domain}, not "
                                         f"{settings.domain_id}")  # fmt: skip
        if msgtype not in POSE_TYPES:
            raise CdrError("wrong_type", f"key {key!r} carries {msgtype}, not {POSE_TYPES}")
        if hash_ not in (NO_TYPE_HASH, type_hash(msgtype)):
            raise CdrError("wrong_type", f"key {key!r}: type hash {hash_} is not {msgtype}'s")
    else:
        prefix = settings.prefix.strip("/")
        topic = key[len(prefix) + 1 :] if prefix and key.startswith(prefix + "/") else key
    m = _id_regex(settings.id_pattern).match(topic)
    if m is None:
        raise CdrError("bad_schema", f"key {key!r} names no person ({settings.id_pattern!r})")
    return m["id"], msgtype


def pose_key_exprs(settings: Ros2Settings) -> tuple[str, ...]:
    """The Zenoh key expressions a pose intake subscribes to: the topic as the bridge names it
    (with its prefix, if any) and as rmw_zenoh names it."""
    topic = settings.id_pattern.replace("{id}", "*")
    prefix = settings.prefix.strip("/")
    domain = "*" if settings.domain_id is None else str(settings.domain_id)
    return (f"{prefix}/{topic}" if prefix else topic, f"{domain}/{topic}/*/*")


def payload_kind(data: bytes, encoding: str | None) -> str:
    """``"cdr"`` or ``"json"``: by the sample's encoding when it says (``application/cdr``,
    ``application/json``), else by content (a CDR encapsulation header, else JSON)."""
    name = (encoding or "").split(";", 1)[0]
    if name in CDR_ENCODINGS:
        return "cdr"
    if name in JSON_ENCODINGS:
        return "json"
    return "cdr" if bytes(data[:4]) in CDR_HEADERS else "json"


@dataclass(frozen=True)
class RosPose:
    """A ROS 2 pose as read: header frame and stamp (s), position (m) and orientation (w, x, y,
    z) in that frame."""

    frame_id: str
    t_s: float
    p_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]


def _deserialize(data: bytes, msgtype: str) -> Any:
    try:
        return typestore().deserialize_cdr(bytes(data), msgtype)
    except (SerdeError, struct.error, ValueError, TypeError, IndexError, KeyError) as exc:
        raise CdrError("not_cdr", f"not a CDR {msgtype}: {exc}") from None


def _decode_any(data: bytes, msgtype: str | None) -> tuple[Any, str]:
    """Deserialize as ``msgtype``, or (None) as the first of :data:`POSE_TYPES` whose layout the
    bytes fit exactly (rosbags refuses a size mismatch, so one never reads as the other)."""
    if msgtype is not None:
        return _deserialize(data, msgtype), msgtype
    errors = []
    for candidate in POSE_TYPES:
        try:
            return _deserialize(data, candidate), candidate
        except CdrError as exc:
            errors.append(exc.detail)
    raise CdrError("not_cdr", "; ".join(errors))


def decode_pose_cdr(data: bytes, msgtype: str | None, frame_id: str) -> RosPose:
    """CDR bytes of a PoseStamped or TransformStamped (``msgtype``, or None: either) ->
    :class:`RosPose`; :class:`CdrError` for bytes that are not one, a wrong frame, a stamp
    out of range or a non-finite number."""
    msg, msgtype = _decode_any(data, msgtype)
    header = msg.header
    if header.frame_id != frame_id:
        raise CdrError("wrong_frame", f"frame_id = {header.frame_id!r}, expected {frame_id!r}")
    if not 0 <= header.stamp.nanosec < 1_000_000_000:
        raise CdrError("bad_schema", f"stamp nanosec = {header.stamp.nanosec} (0-999999999)")
    if msgtype == TRANSFORM_STAMPED:
        p, q = msg.transform.translation, msg.transform.rotation
    else:
        p, q = msg.pose.position, msg.pose.orientation
    values = (p.x, p.y, p.z, q.w, q.x, q.y, q.z)
    if not all(math.isfinite(v) for v in values):
        raise CdrError("non_finite", f"{msgtype} holds {values}")
    t_s = header.stamp.sec + header.stamp.nanosec * 1e-9
    return RosPose(header.frame_id, t_s, values[:3], values[3:])


def _header(t_s: float, frame_id: str) -> Any:
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"a ROS stamp must be finite and >= 0, got {t_s}")
    ts = typestore()
    sec = math.floor(t_s)
    nanosec = min(999_999_999, round((t_s - sec) * 1e9))
    time_t = ts.types["builtin_interfaces/msg/Time"]
    stamp = time_t(sec=sec, nanosec=nanosec)
    return ts.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def _pose_stamped(t_s: float, p_enu_m: Sequence[float], frame_id: str) -> Any:
    ts = typestore()
    if len(p_enu_m) != 3 or not all(math.isfinite(v) for v in p_enu_m):
        raise ValueError(f"a position needs 3 finite numbers, got {list(p_enu_m)}")
    point = ts.types["geometry_msgs/msg/Point"](x=float(p_enu_m[0]), y=float(p_enu_m[1]),
                                                z=float(p_enu_m[2]))  # fmt: skip
    q = ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    pose = ts.types["geometry_msgs/msg/Pose"](position=point, orientation=q)
    return ts.types[POSE_STAMPED](header=_header(t_s, frame_id), pose=pose)


def encode_pose_stamped(t_s: float, p_enu_m: Sequence[float], frame_id: str) -> bytes:
    """A geometry_msgs/msg/PoseStamped in CDR (little-endian), identity orientation."""
    return bytes(typestore().serialize_cdr(_pose_stamped(t_s, p_enu_m, frame_id), POSE_STAMPED))


def encode_path(
    t0_s: float, times_s: Sequence[float], positions_enu_m: Sequence[Sequence[float]], frame_id: str
) -> bytes:
    """A nav_msgs/msg/Path in CDR: header stamped ``t0_s``, one pose per plan point, each
    stamped with its own time (wall clock, s)."""
    if len(times_s) != len(positions_enu_m):
        raise ValueError(f"{len(times_s)} times for {len(positions_enu_m)} positions")
    poses = [_pose_stamped(t, p, frame_id) for t, p in zip(times_s, positions_enu_m, strict=True)]
    path = typestore().types[PATH](header=_header(t0_s, frame_id), poses=poses)
    return bytes(typestore().serialize_cdr(path, PATH))


def decode_path(data: bytes) -> list[tuple[float, tuple[float, float, float]]]:
    """A CDR nav_msgs/msg/Path -> [(stamp s, (x, y, z) m)], for readers and tests."""
    path = _deserialize(data, PATH)
    out = []
    for ps in path.poses:
        st, p = ps.header.stamp, ps.pose.position
        out.append((st.sec + st.nanosec * 1e-9, (p.x, p.y, p.z)))
    return out


class Ros2Outlet:
    """Publishes the plan and the drone's pose in CDR on the configured keys (none by default).

    ``put(key, payload)`` sends (a :class:`~companion.zenoh_io.Publisher` declared with the
    ``application/cdr`` encoding); this class only encodes, so it needs no session."""

    def __init__(self, settings: Ros2Settings, put: Callable[[str, bytes], None]) -> None:
        self.settings = settings
        self._put = put

    @property
    def enabled(self) -> bool:
        return self.settings.plan_key is not None or self.settings.pose_key is not None

    def plan(
        self, t0_s: float, times_s: Sequence[float], positions_enu_m: Sequence[Sequence[float]]
    ) -> None:
        if self.settings.plan_key is not None:
            payload = encode_path(t0_s, times_s, positions_enu_m, self.settings.frame_id)
            self._put(self.settings.plan_key, payload)

    def pose(self, t_s: float, p_enu_m: Sequence[float]) -> None:
        if self.settings.pose_key is not None:
            payload = encode_pose_stamped(t_s, p_enu_m, self.settings.frame_id)
            self._put(self.settings.pose_key, payload)
