"""Readers and a writer for recorded human walks (see ``docs/walks.md``).

One entry point, :func:`load_walks`, reads every format in ``../shared/data`` and the design brief's
walk CSV into :class:`Walk` objects (room frame, ENU, metres, seconds):

========  =========================================================================================
``csv``   the design brief's CSV: a header with at least ``t,x,y`` (optional ``id``, ``z``)
``bag``   ROS 1 ``.bag`` files, ROS 2 bag directories (or a ``.db3``/``.mcap`` file inside one),
          read with ``rosbags``; geometry_msgs TransformStamped, PoseStamped,
          PoseWithCovarianceStamped, PointStamped, Pose, Pose2D and nav_msgs/Odometry
``eth``   ETH/EWAP ``obsmat.txt``: frame, id, pos_x, pos_z, pos_y, v_x, v_z, v_y (uses 0, 1, 2, 4)
``ucy``   tab/space separated ``frame id x y`` (UCY and the 2.5 Hz ETH-hotel copy)
``thor``  THÖR CSV without header: time_s, person_id, x, y, speed, heading
``study`` the paper's user-study logs, ``pN_<cond>_<model>_positions.pkl`` (a Python 2 pickle
          read by an unpickler that allows numpy's array classes only; ``tools/paper_study.py``)
``flightlog``
          wary's own MCAP flight log (``companion/flightlog.py``): every person on its ``/poses``
          channel (room frame, source time ``t``); a log cut short by a killed writer is read to
          its last complete chunk, with a warning
========  =========================================================================================

An ``.mcap`` file is a ROS 2 bag when its MCAP header's profile is ``ros2`` or a ``metadata.yaml``
lies beside it, and a flight log otherwise.

Time.  ``Walk.t_s`` is seconds since the earliest sample in the *file* (one origin shared by every
person in it, so people stay in step); the absolute time of that origin is ``Walk.t_origin_s``
(Unix time for bags, the file's own clock otherwise).  ETH and UCY annotate every k-th video frame
(k = 6 in ``seq_eth``, 10 in ``seq_hotel`` and UCY); an annotated step is 0.4 s (the EWAP
``info.txt``: "annotated at 2.5 fps"), so t = frame * 0.4 / k where k is the greatest common divisor
of the per-person frame differences in the file.

Repeats.  Mocap loggers re-send the last pose when no new one arrived (5 to 26 % of the pilot
walks' samples are exact repeats).  Readers keep them as recorded; :func:`drop_repeats` removes
them.
A consumer that differentiates positions must not read a repeat as the person standing still.

Every refusal is a :class:`WalkFormatError` (a ``ValueError``) whose one-line message names the
file and what is wrong.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import InputError
from companion.flightlog import MCAP_MAGIC
from tools.paper_study import StudyFormatError, looks_like_pickle, read_study_run, robot_start_s

FORMATS = ("csv", "bag", "eth", "ucy", "thor", "study", "flightlog")

log = logging.getLogger(__name__)

#: The flight log's channel of accepted poses (companion/flightlog.py).
FLIGHTLOG_POSE_TOPIC = "/poses"

#: Seconds per annotated ETH/UCY frame (EWAP info.txt: annotation at 2.5 fps).
ETH_UCY_STEP_S = 0.4
#: Video frames per annotated frame assumed when a file cannot tell (every person seen once).
ETH_UCY_DEFAULT_FRAME_STEP = 10

#: A bag with several pose-like topics and no topic asked for: the first of these present is used.
PREFERRED_PERSON_TOPICS = ("/vicon/hat/hat",)

_POSE_TYPES = {
    "geometry_msgs/msg/TransformStamped",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/PointStamped",
    "geometry_msgs/msg/Pose",
    "geometry_msgs/msg/Pose2D",
    "nav_msgs/msg/Odometry",
}

_CSV_ALIASES = {
    "t": ("t", "t_s", "time", "time_s"),
    "x": ("x", "x_m"),
    "y": ("y", "y_m"),
    "z": ("z", "z_m"),
    "id": ("id", "person_id", "person"),
}


class WalkFormatError(InputError):
    """A walk file wary refuses; the message names the file and what is wrong."""


@dataclass(frozen=True)
class Walk:
    """One person's recorded or generated walk, in the room frame (ENU, metres, seconds).

    ``t_s`` is (N,) float64, non-decreasing; ``xy_m`` is (N, 2); ``z_m`` is (N,) or None.
    """

    person_id: str
    t_s: np.ndarray
    xy_m: np.ndarray
    z_m: np.ndarray | None
    source: str
    t_origin_s: float = field(default=0.0)
    #: when another robot set off in the recording, s after the first sample (the paper's study
    #: logs; None elsewhere): the evaluation starts its robot then, to meet her as that one did
    robot_start_s: float | None = field(default=None)

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=np.float64)
        xy = np.asarray(self.xy_m, dtype=np.float64)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "xy_m", xy)
        if t.ndim != 1 or t.size == 0:
            raise ValueError(f"walk {self.person_id!r}: t_s must be a non-empty 1-D array")
        if xy.shape != (t.size, 2):
            raise ValueError(f"walk {self.person_id!r}: xy_m shape {xy.shape} != ({t.size}, 2)")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(xy))):
            raise ValueError(f"walk {self.person_id!r}: non-finite time or position")
        if np.any(np.diff(t) < 0):
            raise ValueError(f"walk {self.person_id!r}: time goes backwards")
        if self.z_m is not None:
            z = np.asarray(self.z_m, dtype=np.float64)
            object.__setattr__(self, "z_m", z)
            if z.shape != (t.size,) or not np.all(np.isfinite(z)):
                raise ValueError(f"walk {self.person_id!r}: z_m must be finite with shape (N,)")
        if self.robot_start_s is not None and not (
            math.isfinite(self.robot_start_s) and self.robot_start_s >= 0
        ):
            raise ValueError(f"walk {self.person_id!r}: robot_start_s must be finite and >= 0")
        for a in (self.t_s, self.xy_m, self.z_m):
            if a is not None:
                a.setflags(write=False)

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def speeds_mps(self) -> np.ndarray:
        """Ground-plane speed over each sample interval, (N-1,): |Δxy| / Δt (nan where Δt = 0).

        A repeated mocap sample gives a 0 followed by a doubled speed; use :func:`drop_repeats`
        first when the speed of the person, not of the logger, is wanted.
        """
        dt = np.diff(self.t_s)
        dist = np.linalg.norm(np.diff(self.xy_m, axis=0), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(dt > 0, dist / np.where(dt > 0, dt, 1.0), np.nan)


def drop_repeats(walk: Walk) -> Walk:
    """The walk without samples whose position equals the previous sample's exactly.

    Motion-capture loggers re-send the last pose when no new frame arrived (the mocap repeat
    trap).  The repeat carries a new time stamp but no new information: read as data it says the
    person stood still for one interval and then jumped, which a filter or a belief update would
    mistake for a stop.  The first of each run of identical samples is kept (it has the true time).
    """
    pos = walk.xy_m if walk.z_m is None else np.column_stack([walk.xy_m, walk.z_m])
    keep = np.ones(len(walk), dtype=bool)
    keep[1:] = np.any(np.diff(pos, axis=0) != 0.0, axis=1)
    return Walk(
        person_id=walk.person_id,
        t_s=walk.t_s[keep],
        xy_m=walk.xy_m[keep],
        z_m=None if walk.z_m is None else walk.z_m[keep],
        source=walk.source,
        t_origin_s=walk.t_origin_s,
        robot_start_s=walk.robot_start_s,
    )


# --------------------------------------------------------------------------------------- detection


def _fail(path: Path, what: str) -> WalkFormatError:
    return WalkFormatError(f"{path}: {what}")


def _one_line(exc: BaseException) -> str:
    """A library's exception text on one line (rosbags' YAML errors span several)."""
    return " ".join(str(exc).split())


def detect_format(path: str | Path) -> str:
    """The format name (one of :data:`FORMATS`) of a walk file, judged from its name and content."""
    p = Path(path)
    if not p.exists():
        raise _fail(p, "no such file or directory")
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            return "bag"
        raise _fail(p, "a directory but not a ROS 2 bag (no metadata.yaml)")
    with p.open("rb") as fh:
        head = fh.read(4096)
    if p.suffix.lower() == ".mcap" or head.startswith(MCAP_MAGIC):
        return _mcap_kind(p, head)
    if p.suffix.lower() in (".bag", ".db3"):
        return "bag"
    if head.startswith(b"#ROSBAG"):
        return "bag"
    if p.suffix.lower() == ".pkl" or looks_like_pickle(head):
        return "study"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _fail(p, "not a text file and not a ROS bag (unknown format)") from exc
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise _fail(p, "empty file")
    first = lines[0]
    cells = [c for c in re.split(r"[,\s]+", first) if c]

    def _is_number(c: str) -> bool:
        try:
            float(c)
        except ValueError:
            return False
        return True

    if not all(_is_number(c) for c in cells):
        if "," in first or len(cells) == 1:
            return "csv"
        raise _fail(p, f"unknown format (first line {first[:60]!r})")
    if "," in first:
        if len(first.split(",")) == 6:
            return "thor"
        raise _fail(
            p,
            f"unknown format: a CSV without header must have 6 columns (THÖR), "
            f"this one has {len(first.split(','))}",
        )
    ncol = len(first.split())
    if ncol == 8:
        return "eth"
    if ncol == 4:
        return "ucy"
    raise _fail(p, f"unknown format: {ncol} whitespace-separated columns (ETH has 8, UCY 4)")


def _mcap_kind(p: Path, head: bytes) -> str:
    """``bag`` for a ROS 2 bag's MCAP (profile ``ros2``, or a metadata.yaml beside it), else
    ``flightlog`` (whose reader names what is missing in any other MCAP)."""
    if (p.parent / "metadata.yaml").exists() or mcap_profile(head) == "ros2":
        return "bag"
    return "flightlog"


# ------------------------------------------------------------------------------------ text readers


def _parse_float(p: Path, line_no: int, cell: str) -> float:
    try:
        v = float(cell)
    except ValueError:
        raise _fail(p, f"line {line_no}: not a number: {cell.strip()[:40]!r}") from None
    if not math.isfinite(v):
        raise _fail(p, f"line {line_no}: non-finite value {cell.strip()!r}")
    return v


def _fmt_id(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(float(v))


def _read_text(p: Path) -> str:
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise _fail(p, "not UTF-8 text") from exc


def _rows(p: Path, text: str, ncol_min: int, sep: str | None) -> list[tuple[int, list[str]]]:
    out = []
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = line.split(sep) if sep else line.split()
        cells = [c.strip() for c in cells]
        if len(cells) < ncol_min:
            raise _fail(p, f"line {i}: {len(cells)} columns, expected at least {ncol_min}")
        out.append((i, cells))
    if not out:
        raise _fail(p, "empty file (no data rows)")
    return out


def _group(
    p: Path,
    fmt: str,
    ids: list[str],
    t: np.ndarray,
    xy: np.ndarray,
    z: np.ndarray | None,
    lines: np.ndarray,
    offset: np.ndarray,
    what: str = "line",
) -> list[Walk]:
    """Split rows by person (first-appearance order), check time order, rebase the clock.

    ``lines`` locates each row in the file for an error: a line number, or a ``what`` index."""
    t0 = float(t.min())
    order: dict[str, list[int]] = {}
    for k, pid in enumerate(ids):
        order.setdefault(pid, []).append(k)
    walks = []
    for pid, idx_list in order.items():
        idx = np.asarray(idx_list)
        tt = t[idx]
        bad = np.flatnonzero(np.diff(tt) < 0)
        if bad.size:
            k = idx[bad[0] + 1]
            raise _fail(
                p,
                f"{what} {int(lines[k])}: time goes backwards for person {pid!r} "
                f"({t[idx[bad[0]]]:.6g} s then {t[k]:.6g} s); the file must be sorted by time",
            )
        walks.append(
            _walk(
                p, pid, tt - t0, xy[idx] + offset, None if z is None else z[idx], f"{fmt}:{p}", t0
            )
        )
    return walks


def _walk(
    p: Path,
    pid: str,
    t: np.ndarray,
    xy: np.ndarray,
    z: np.ndarray | None,
    source: str,
    t_origin_s: float,
) -> Walk:
    """A Walk, or the file's error: finite cells can still overflow once rebased or offset."""
    try:
        return Walk(pid, t, xy, z, source, t_origin_s)
    except ValueError as exc:
        raise _fail(
            p, f"{exc} (beyond float range after rebasing time or adding the offset)"
        ) from None


def _read_csv(p: Path, offset: np.ndarray) -> list[Walk]:
    text = _read_text(p)
    reader = csv.reader(io.StringIO(text))
    try:
        rows = [(i, r) for i, r in enumerate(reader, start=1) if any(c.strip() for c in r)]
    except csv.Error as exc:  # e.g. a field beyond csv's field size limit
        raise _fail(p, f"line {reader.line_num}: not readable as CSV ({exc})") from None
    if not rows:
        raise _fail(p, "empty file")
    header = [c.strip().lower() for c in rows[0][1]]
    col: dict[str, int] = {}
    for key, names in _CSV_ALIASES.items():
        for alias in names:
            if alias in header:
                col[key] = header.index(alias)
                break
    missing = [k for k in ("t", "x", "y") if k not in col]
    if missing:
        raise _fail(
            p,
            f"header {','.join(header)!r} lacks column(s) {', '.join(missing)} "
            "(a walk CSV needs at least t,x,y)",
        )
    data = rows[1:]
    if not data:
        raise _fail(p, "empty file (a header but no data rows)")
    n = len(data)
    t = np.empty(n)
    xy = np.empty((n, 2))
    z = np.empty(n) if "z" in col else None
    ids: list[str] = []
    lines = np.empty(n, dtype=np.int64)
    width = max(col.values()) + 1
    for k, (i, r) in enumerate(data):
        if len(r) < width:
            raise _fail(p, f"line {i}: {len(r)} columns, the header has {len(header)}")
        t[k] = _parse_float(p, i, r[col["t"]])
        xy[k, 0] = _parse_float(p, i, r[col["x"]])
        xy[k, 1] = _parse_float(p, i, r[col["y"]])
        if z is not None:
            z[k] = _parse_float(p, i, r[col["z"]])
        ids.append(r[col["id"]].strip() if "id" in col else "0")
        lines[k] = i
    return _group(p, "csv", ids, t, xy, z, lines, offset)


def _numeric(p: Path, rows: list[tuple[int, list[str]]], cols: Sequence[int]) -> np.ndarray:
    a = np.empty((len(rows), len(cols)))
    for k, (i, cells) in enumerate(rows):
        for j, c in enumerate(cols):
            a[k, j] = _parse_float(p, i, cells[c])
    return a


def _frame_step(frames: np.ndarray, ids: np.ndarray) -> int:
    """Video frames per annotated frame: gcd of all per-person frame differences."""
    g = 0
    for pid in np.unique(ids):
        d = np.diff(frames[ids == pid])
        for v in np.unique(d[(d > 0) & np.isfinite(d)]):  # inf: frames overflow, refused later
            g = math.gcd(g, int(round(v)))
    return g if g > 0 else ETH_UCY_DEFAULT_FRAME_STEP


def _read_eth_ucy(p: Path, fmt: str, offset: np.ndarray) -> list[Walk]:
    rows = _rows(p, _read_text(p), 8 if fmt == "eth" else 4, None)
    cols = (0, 1, 2, 4) if fmt == "eth" else (0, 1, 2, 3)
    a = _numeric(p, rows, cols)
    lines = np.array([i for i, _ in rows])
    frames, idv = a[:, 0], a[:, 1]
    if np.any(frames != np.round(frames)):
        k = int(np.flatnonzero(frames != np.round(frames))[0])
        raise _fail(p, f"line {lines[k]}: frame number {float(frames[k])!r} is not an integer")
    step = _frame_step(frames, idv)
    t = frames / step * ETH_UCY_STEP_S
    ids = [_fmt_id(v) for v in idv]
    return _group(p, fmt, ids, t, a[:, 2:4], None, lines, offset)


def _read_thor(p: Path, offset: np.ndarray) -> list[Walk]:
    rows = _rows(p, _read_text(p), 4, ",")
    a = _numeric(p, rows, (0, 1, 2, 3))
    lines = np.array([i for i, _ in rows])
    ids = [_fmt_id(v) for v in a[:, 1]]
    return _group(p, "thor", ids, a[:, 0], a[:, 2:4], None, lines, offset)


def _read_study(p: Path, offset: np.ndarray) -> list[Walk]:
    """The person of one study run (``tools/paper_study.py``), legs joined, id ``human``."""
    try:
        run = read_study_run(p)
    except StudyFormatError as exc:
        raise WalkFormatError(str(exc)) from None
    t = run.t_s
    w = _walk(p, "human", t - t[0], run.human_enu_m[:, :2] + offset, run.human_enu_m[:, 2],
              f"study:{p}", float(t[0]))  # fmt: skip
    return [replace(w, robot_start_s=robot_start_s(run))]


# ------------------------------------------------------------------------------------- bag reader


def _bag_position(msg: Any, msgtype: str) -> tuple[float, float, float | None]:
    if msgtype.endswith("/TransformStamped"):
        v = msg.transform.translation
    elif msgtype.endswith("/PoseWithCovarianceStamped") or msgtype.endswith("/Odometry"):
        v = msg.pose.pose.position
    elif msgtype.endswith("/PoseStamped"):
        v = msg.pose.position
    elif msgtype.endswith("/PointStamped"):
        v = msg.point
    elif msgtype.endswith("/Pose2D"):
        return float(msg.x), float(msg.y), None
    else:  # geometry_msgs/Pose
        v = msg.position
    return float(v.x), float(v.y), float(v.z)


def _read_bag(p: Path, topic: str | None, offset: np.ndarray) -> list[Walk]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag_path = p
    if (
        p.is_file()
        and p.suffix.lower() in (".db3", ".mcap")
        and (p.parent / "metadata.yaml").exists()
    ):
        bag_path = p.parent
    try:
        reader = AnyReader([bag_path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own types for every kind of damage
        raise _fail(p, f"cannot read as a ROS bag: {_one_line(exc)}") from None
    try:
        topics: dict[str, str] = {}
        for c in reader.connections:
            topics.setdefault(c.topic, c.msgtype)
        listing = ", ".join(f"{k} ({v})" for k, v in sorted(topics.items())) or "none"
        if topic is None:
            pose_like = [k for k, v in topics.items() if v in _POSE_TYPES]
            preferred = [k for k in PREFERRED_PERSON_TOPICS if k in topics]
            if len(pose_like) == 1:
                topic = pose_like[0]
            elif preferred:
                topic = preferred[0]
            elif not pose_like:
                raise _fail(p, f"no pose-like topic in the bag; topics: {listing}")
            else:
                raise _fail(
                    p,
                    "several pose-like topics, choose one with topic=: "
                    + ", ".join(sorted(pose_like)),
                )
        if topic not in topics:
            raise _fail(p, f"no topic {topic!r} in the bag; topics: {listing}")
        msgtype = topics[topic]
        if msgtype not in _POSE_TYPES:
            raise _fail(
                p,
                f"topic {topic!r} is {msgtype}, not a pose type "
                f"({', '.join(sorted(t.split('/')[-1] for t in _POSE_TYPES))})",
            )
        conns = [c for c in reader.connections if c.topic == topic]
        t_list: list[float] = []
        pos: list[tuple[float, float, float | None]] = []
        try:
            for conn, log_ns, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                stamp = getattr(getattr(msg, "header", None), "stamp", None)
                ts = stamp.sec + stamp.nanosec * 1e-9 if stamp is not None else 0.0
                t_list.append(ts if ts > 0 else log_ns * 1e-9)
                pos.append(_bag_position(msg, conn.msgtype))
        except WalkFormatError:
            raise
        except Exception as exc:
            raise _fail(p, f"damaged message on {topic!r}: {_one_line(exc)}") from None
    finally:
        reader.close()
    if not t_list:
        raise _fail(p, f"topic {topic!r} has no messages")
    t = np.asarray(t_list)
    xy = np.array([(a, b) for a, b, _ in pos])
    zs = [c for _, _, c in pos]
    z = None if any(c is None for c in zs) else np.asarray(zs, dtype=np.float64)
    finite = np.isfinite(t) & np.all(np.isfinite(xy), axis=1)
    if z is not None:
        finite &= np.isfinite(z)
    if not np.all(finite):
        raise _fail(p, f"message {int(np.flatnonzero(~finite)[0])} on {topic!r}: non-finite pose")
    bad = np.flatnonzero(np.diff(t) < 0)
    if bad.size:
        raise _fail(p, f"message {int(bad[0]) + 1} on {topic!r}: header time goes backwards")
    pid = topic.strip("/").split("/")[-1] or topic
    return [_walk(p, pid, t - t[0], xy + offset, z, f"bag:{p}:{topic}", float(t[0]))]


# ------------------------------------------------------------------------------ flight-log reader


def mcap_profile(head: bytes) -> str | None:
    """The profile of an MCAP file's Header record from its first bytes (``ros2`` for a ROS 2
    bag, empty for wary's flight logs), or None when they hold no complete Header."""
    from mcap.records import Header
    from mcap.stream_reader import StreamReader

    try:
        first = next(StreamReader(io.BytesIO(head)).records)
    except Exception:  # noqa: BLE001 - mcap raises several types for a short or damaged head
        return None
    return first.profile if isinstance(first, Header) else None


@dataclass
class _LogPoses:
    """What a flight log's pose channel held: per message (index, person id, t, p)."""

    topics: list[str] = field(default_factory=list)
    rows: list[tuple[int, str, float, list[float]]] = field(default_factory=list)
    cut_at: str | None = None  # why the stream ended early (a killed writer's tail)


def _scan_mcap(p: Path, topic: str) -> _LogPoses:
    """Every message on ``topic`` of the MCAP at ``p``, to its last complete record."""
    from mcap.records import Channel, Message

    from calibration.logfit import McapRecords

    out = _LogPoses()
    pose_ids: set[int] = set()
    with p.open("rb") as fh:
        if fh.read(8) != MCAP_MAGIC:
            raise _fail(p, "not an MCAP file (no MCAP magic)")
        fh.seek(0)
        records = McapRecords(fh)
        for r in records:
            if isinstance(r, Channel):
                out.topics.append(r.topic)
                if r.topic == topic:
                    pose_ids.add(r.id)
            elif isinstance(r, Message) and r.channel_id in pose_ids:
                out.rows.append(_pose_row(p, len(out.rows), r.data))
    out.cut_at = records.cut or None
    return out


def _pose_row(p: Path, n: int, data: bytes) -> tuple[int, str, float, list[float]]:
    """One /poses message (``{"id", "t", "p": [x, y, z], ...}``, room frame) or the error."""
    try:
        obj = json.loads(data)
        pid, t, pos = obj["id"], float(obj["t"]), [float(v) for v in obj["p"]]
    except (ValueError, TypeError, KeyError) as exc:
        raise _fail(p, f"pose message {n}: not a wary pose ({_one_line(exc)[:60]})") from None
    if not isinstance(pid, str) or len(pos) != 3:
        raise _fail(p, f"pose message {n}: want a string id and p = [x, y, z]")
    if not (math.isfinite(t) and all(math.isfinite(v) for v in pos)):
        raise _fail(p, f"pose message {n}: non-finite time or position")
    return n, pid, t, pos


def _read_flightlog(p: Path, topic: str | None, offset: np.ndarray) -> list[Walk]:
    """Every person of a wary flight log's pose channel, in first-appearance order."""
    topic = topic or FLIGHTLOG_POSE_TOPIC
    scan = _scan_mcap(p, topic)
    if not scan.rows:
        listing = ", ".join(sorted(set(scan.topics))) or "none"
        if scan.cut_at is not None:
            raise _fail(p, f"truncated MCAP ({scan.cut_at}) with no complete {topic} messages "
                        f"before the cut; channels: {listing}")  # fmt: skip
        if topic not in scan.topics:
            raise _fail(p, f"no {topic} channel in this MCAP (not a wary flight log?); "
                        f"channels: {listing}")  # fmt: skip
        raise _fail(p, f"channel {topic} has no messages")
    if scan.cut_at is not None:
        log.warning("%s: cut short (%s); read the %d poses of its complete chunks", p,
                    scan.cut_at, len(scan.rows))  # fmt: skip
    ids = [r[1] for r in scan.rows]
    t = np.array([r[2] for r in scan.rows])
    pos = np.array([r[3] for r in scan.rows])
    index = np.array([r[0] for r in scan.rows])
    return _group(p, "flightlog", ids, t, pos[:, :2], pos[:, 2], index, offset, what="message")


# ------------------------------------------------------------------------------------ public API


def load_walks(
    path: str | Path,
    *,
    fmt: str | None = None,
    topic: str | None = None,
    frame_offset_m: Sequence[float] = (0.0, 0.0),
) -> list[Walk]:
    """Every person's walk in a file, in first-appearance order.

    ``fmt`` is one of :data:`FORMATS` (detected from the file when None).  ``topic`` chooses the
    bag topic; by default the bag's only pose-like topic, else ``/vicon/hat/hat`` when present (the
    pilot recordings' person), else an error listing the candidates.  ``frame_offset_m`` (x, y) is
    added to every position: room = file + offset.
    """
    p = Path(path)
    if not p.exists():
        raise _fail(p, "no such file or directory")
    off = np.asarray(frame_offset_m, dtype=np.float64)
    if off.shape != (2,) or not np.all(np.isfinite(off)):
        raise WalkFormatError(f"frame_offset_m must be two finite numbers, got {frame_offset_m!r}")
    if fmt is None:
        fmt = detect_format(p)
    if fmt not in FORMATS:
        raise _fail(p, f"unknown format {fmt!r} (known: {', '.join(FORMATS)})")
    if fmt != "bag" and p.is_dir():
        raise _fail(p, f"a directory, not a {fmt} file")
    if fmt != "bag" and p.stat().st_size == 0:
        raise _fail(p, "empty file")
    if fmt == "csv":
        return _read_csv(p, off)
    if fmt in ("eth", "ucy"):
        return _read_eth_ucy(p, fmt, off)
    if fmt == "thor":
        return _read_thor(p, off)
    if fmt == "study":
        return _read_study(p, off)
    if fmt == "flightlog":
        return _read_flightlog(p, topic, off)
    return _read_bag(p, topic, off)


def load_walk(path: str | Path, *, person: str | None = None, **kw: Any) -> Walk:
    """One person's walk: the one named ``person``; else the file's only one; else the longest
    (a flight log: the first seen), and a log line saying which and how to choose.

    "Longest" is the largest duration, ties broken by more samples, then by first appearance.
    ``kw`` is passed to :func:`load_walks`.
    """
    walks = load_walks(path, **kw)
    if person is not None:
        for w in walks:
            if w.person_id == person:
                return w
        raise WalkFormatError(f"{path}: no person {person!r}; persons: {_some_ids(walks)}")
    if len(walks) == 1:
        return walks[0]
    if walks[0].source.startswith("flightlog:"):
        chosen, how = walks[0], "the first seen"
    else:  # max keeps the first of equals
        chosen, how = max(walks, key=lambda w: (w.duration_s, len(w))), "the longest"
    log.info("%s holds %d people (%s): using %r, %s; choose one with --person", path,
             len(walks), _some_ids(walks), chosen.person_id, how)  # fmt: skip
    return chosen


def _some_ids(walks: Sequence[Walk], most: int = 20) -> str:
    some = ", ".join(w.person_id for w in walks[:most])
    return some + (f" (and {len(walks) - most} more)" if len(walks) > most else "")


def save_walk_csv(path: str | Path, walks: Walk | Iterable[Walk]) -> None:
    """Write walks as the design brief's CSV: ``t,x,y,id`` (plus ``z`` when every walk has z).

    Times are written as they are in the walks (``t_s``), rows ordered by time then person.
    """
    ws = [walks] if isinstance(walks, Walk) else list(walks)
    if not ws:
        raise ValueError("save_walk_csv: no walks to write")
    with_z = all(w.z_m is not None for w in ws)
    rows = []
    for w in ws:
        if "," in w.person_id or "\n" in w.person_id:
            raise ValueError(f"save_walk_csv: person id {w.person_id!r} contains ',' or a newline")
        for k in range(len(w)):
            rows.append((float(w.t_s[k]), w, k))
    rows.sort(key=lambda r: r[0])  # stable: persons keep their order at equal times
    out = io.StringIO()
    out.write("t,x,y,id,z\n" if with_z else "t,x,y,id\n")
    for t, w, k in rows:
        line = f"{t!r},{float(w.xy_m[k, 0])!r},{float(w.xy_m[k, 1])!r},{w.person_id}"
        if with_z:
            assert w.z_m is not None
            line += f",{float(w.z_m[k])!r}"
        out.write(line + "\n")
    Path(path).write_text(out.getvalue(), encoding="utf-8")
