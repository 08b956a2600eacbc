"""Live motion capture for the bridge: frame transforms (pure) and the optional mocap clients.

Frames.  A mocap system reports rigid bodies in its own frame.  OptiTrack Motive streams Y-up
(x, y up, z), right-handed; Vicon, Qualisys and VRPN usually Z-up.  Into the room frame (ENU):

1. up axis: Y-up -> Z-up by (x, y, z) -> (x, -z, y), a proper rotation (det +1) of +90 deg about
   x; a body's orientation becomes R R_body U^T (its own axes move to z-up too);
2. yaw: a rotation by ``yaw_deg`` about the room's z (counter-clockwise seen from above);
3. offset: ``offset_m`` added last.

So p_room = Rz(yaw) * U * p_mocap + offset.  All three come from flags or a TOML file::

    [mocap]
    up_axis = "y"          # "y" (Motive default) or "z"
    yaw_deg = 90.0
    offset_m = [0.0, 0.0, 0.0]
    [mocap.bodies]         # rigid-body name (or NatNet streaming id) -> person id
    hat = "h0"

Clients (optional extras, imported only when used):

- ``natnet`` (pip install natnet): OptiTrack NatNet;
- ``motioncapture`` (pip install motioncapture): libmotioncapture's VRPN, Vicon, Qualisys,
  OptiTrack, ... backends.
"""

from __future__ import annotations

import importlib
import math
import re
import time
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import InputError

MOCAP_TYPES = ("vicon", "qualisys", "vrpn", "optitrack", "optitrack_closed_source", "nokov",
               "motionanalysis", "mock")  # fmt: skip
NATNET_NAMES_WAIT_S = 1.0  # frames before the model descriptions arrive are skipped this long
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

# Y-up -> Z-up: (x, y, z) -> (x, -z, y).  Rows are the new axes.
_YUP_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def rot_z(yaw_rad: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_to_matrix(q_wxyz: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion (w, x, y, z) -> rotation matrix (Hamilton convention)."""
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    tr = float(np.trace(r))
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    out = np.array(q)
    out /= np.linalg.norm(out)
    return out if out[0] >= 0 else -out


@dataclass(frozen=True)
class RoomTransform:
    """Mocap frame -> room frame: p_room = Rz(yaw) U p + offset (U: up-axis change)."""

    up_axis: str = "z"
    yaw_deg: float = 0.0
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.up_axis not in ("y", "z"):
            raise InputError(f"mocap up axis must be 'y' or 'z', got {self.up_axis!r}")
        if not math.isfinite(self.yaw_deg):
            raise InputError(f"mocap yaw must be finite, got {self.yaw_deg}")
        if len(self.offset_m) != 3 or not all(math.isfinite(v) for v in self.offset_m):
            raise InputError(f"mocap offset must be 3 finite numbers, got {self.offset_m}")

    @property
    def rotation(self) -> NDArray[np.float64]:
        """The 3x3 rotation R = Rz(yaw) U from the mocap frame to the room frame."""
        up = _YUP_TO_ZUP if self.up_axis == "y" else np.eye(3)
        return rot_z(math.radians(self.yaw_deg)) @ up

    def position(self, p_mocap_m: ArrayLike) -> NDArray[np.float64]:
        """A mocap position (3,) or (N, 3) -> room frame, metres."""
        p = np.asarray(p_mocap_m, dtype=np.float64)
        if p.shape[-1] != 3:
            raise ValueError(f"mocap position must be 3-vectors, got shape {p.shape}")
        return p @ self.rotation.T + np.asarray(self.offset_m)

    def orientation(self, q_wxyz: ArrayLike) -> NDArray[np.float64]:
        """A body orientation (w, x, y, z) in the mocap frame -> in the room frame.

        Body -> room is R R_body U^T: R takes mocap vectors into the room, and U^T re-expresses
        the body's own axes from the mocap's up convention to z-up (a level Motive body has its
        y axis up; in the room its z axis is up).  So a level body keeps level, and a body aligned
        with the mocap's axes is turned by ``yaw_deg`` in the room.
        """
        up = _YUP_TO_ZUP if self.up_axis == "y" else np.eye(3)
        return matrix_to_quat(self.rotation @ quat_to_matrix(q_wxyz) @ up.T)


@dataclass(frozen=True)
class MocapConfig:
    transform: RoomTransform = field(default_factory=RoomTransform)
    bodies: Mapping[str, str] = field(default_factory=dict)  # rigid-body name -> person id

    def person_for(self, body: str) -> str | None:
        """The person id of a rigid body: mapped; or, with no map, the body's own name if it is
        a valid id; None (ignored) when a map is given and the body is not in it."""
        if self.bodies:
            return self.bodies.get(body)
        return body if _ID_RE.match(body) else None


def parse_body_map(items: list[str]) -> dict[str, str]:
    """``["hat=h0", "Helmet 2=h1"]`` -> {"hat": "h0", "Helmet 2": "h1"}."""
    out: dict[str, str] = {}
    for item in items:
        name, eq, pid = item.partition("=")
        if not eq or not name or not _ID_RE.match(pid):
            raise InputError(f"--body expects NAME=PERSON_ID (id of [A-Za-z0-9_.-]), got {item!r}")
        out[name] = pid
    return out


def parse_options(items: list[str]) -> dict[str, str]:
    """``["multicast=0", "local=127.0.0.1"]`` -> {"multicast": "0", "local": "127.0.0.1"}."""
    out: dict[str, str] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise InputError(f"--mocap-option expects KEY=VALUE, got {item!r}")
        out[key.strip()] = value
    return out


def load_mocap_config(path: str | Path | None, overrides: Mapping[str, Any]) -> MocapConfig:
    """A TOML ``[mocap]`` table (optional) with flag ``overrides`` (None values ignored)."""
    table: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise InputError(f"mocap config {p}: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise InputError(f"mocap config {p}: not UTF-8 text") from None
        except ValueError as exc:  # TOMLDecodeError, or an integer of more than 4300 digits
            raise InputError(f"mocap config {p}: not TOML: {exc}") from None
        mocap = data.get("mocap", {})
        if not isinstance(mocap, dict):
            raise InputError(f"mocap config {p}: [mocap] must be a table")
        table = dict(mocap)
        unknown = set(table) - {"up_axis", "yaw_deg", "offset_m", "bodies"}
        if unknown:
            raise InputError(f"mocap config {p}: unknown keys {sorted(unknown)} in [mocap]")
    table.update({k: v for k, v in overrides.items() if v is not None})
    bodies = table.get("bodies", {})
    if not isinstance(bodies, Mapping) or not all(
        isinstance(v, str) and _ID_RE.match(v) for v in bodies.values()
    ):
        raise InputError("mocap bodies must map rigid-body names to person ids")
    offset = table.get("offset_m", (0.0, 0.0, 0.0))
    try:
        offset_t = tuple(float(v) for v in offset)
        yaw = float(table.get("yaw_deg", 0.0))
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"mocap offset_m/yaw_deg must be numbers, got {offset!r}") from None
    transform = RoomTransform(
        up_axis=str(table.get("up_axis", "z")),
        yaw_deg=yaw,
        offset_m=offset_t,  # type: ignore[arg-type]
    )
    return MocapConfig(transform, {str(k): v for k, v in bodies.items()})


@dataclass(frozen=True)
class BodySample:
    """One rigid body in one frame, in the mocap's own frame."""

    name: str
    p_mocap_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float] | None


FrameCallback = Callable[[list[BodySample]], None]


def _require(module: str, extra: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError:
        raise InputError(
            f"live mocap needs the optional package '{module}': pip install {module} "
            f"(or: pip install 'wary[{extra}]')"
        ) from None


#: The mock backend's own frame rate (a frame every 10 ms): a faster ``rate`` cannot be paced.
MOCK_MAX_RATE_HZ = 100.0


def _describe(exc: BaseException) -> str:
    """An exception as ``Type: message`` (just ``Type`` when its message is empty)."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _mock_pacer(options: Mapping[str, str] | None) -> Callable[[], None] | None:
    """A callable that sleeps to the next tick of ``rate`` Hz (the mock's ``rate`` option), or
    None when none is given.  Ticks are on a fixed schedule from the first call (no drift); after
    a stall of more than one period the schedule restarts from now rather than bursting."""
    text = (options or {}).get("rate")
    if text is None:
        return None
    try:
        rate_hz = float(text)
    except ValueError:
        rate_hz = math.nan
    if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= MOCK_MAX_RATE_HZ):
        raise InputError(f"mock rate={text!r}: want a number of Hz in (0, {MOCK_MAX_RATE_HZ:g}]")
    period_s = 1.0 / rate_hz
    next_s = [math.nan]

    def pace() -> None:
        now_s = time.monotonic()
        if not now_s - next_s[0] <= period_s:  # first call (nan) or a stall: restart
            next_s[0] = now_s
        elif next_s[0] > now_s:
            time.sleep(next_s[0] - now_s)
        next_s[0] += period_s

    return pace


def run_motioncapture(
    mocap_type: str,
    host: str,
    on_frame: FrameCallback,
    should_stop: Callable[[], bool],
    options: Mapping[str, str] | None = None,
) -> None:
    """Read frames from libmotioncapture (``motioncapture``) until ``should_stop()``.

    ``options`` are added to the backend's configuration (``hostname`` is ``host``); the
    ``mock`` backend, for trying the bridge without a system, takes ``rigid_bodies`` such as
    ``"hat(1.0,2.0,1.7,1,0,0,0)"`` (name(x, y, z, qw, qx, qy, qz)) and ``rate`` (Hz, at most
    :data:`MOCK_MAX_RATE_HZ`).  libmotioncapture's mock ignores ``rate`` and sends a frame every
    10 ms, so its frames are paced here to ``rate`` on a fixed monotonic schedule.
    """
    if mocap_type not in MOCAP_TYPES:
        raise InputError(f"unknown mocap type {mocap_type!r} (known: {', '.join(MOCAP_TYPES)})")
    pace = _mock_pacer(options) if mocap_type == "mock" else None
    mc_mod = _require("motioncapture", "mocap")
    cfg = {"hostname": host, **(options or {})}
    try:
        mc = mc_mod.connect(mocap_type, cfg)
    except Exception as exc:  # noqa: BLE001 - the C++ backend raises plain RuntimeErrors
        raise InputError(f"cannot connect to {mocap_type} at {host}: {_describe(exc)}") from None
    while not should_stop():
        mc.waitForNextFrame()
        if pace is not None:
            pace()
        frame = []
        for name, body in mc.rigidBodies.items():
            p = np.asarray(body.position, dtype=np.float64)
            r = body.rotation
            q = (float(r.w), float(r.x), float(r.y), float(r.z))
            frame.append(BodySample(str(name), (float(p[0]), float(p[1]), float(p[2])), q))
        on_frame(frame)


def run_natnet(
    host: str,
    on_frame: FrameCallback,
    should_stop: Callable[[], bool],
    options: Mapping[str, str] | None = None,
) -> None:
    """Read frames from an OptiTrack NatNet server (the ``natnet`` package) until ``should_stop()``.

    ``options``: ``multicast`` (1 = Motive's default multicast stream, 0 = unicast), ``local``
    (this machine's address on the mocap network; default 0.0.0.0 for multicast, 127.0.0.1 for
    unicast), ``command_port`` (1510), ``data_port`` (1511), ``multicast_address``
    (239.255.42.99), ``timeout_s`` (5).  Bodies are named from the server's model descriptions,
    else by streaming id (frames are held back up to 1 s for the names to arrive); a body whose
    tracking is not valid is skipped.
    """
    natnet = _require("natnet", "mocap")
    opts = dict(options or {})
    known = {"multicast", "local", "command_port", "data_port", "multicast_address", "timeout_s"}
    unknown = set(opts) - known
    if unknown:
        raise InputError(f"unknown NatNet options {sorted(unknown)} (known: {sorted(known)})")
    try:
        multicast = opts.get("multicast", "1") not in ("0", "false", "no")
        client = natnet.NatNetClient(
            server_ip_address=host,
            local_ip_address=opts.get("local", "0.0.0.0" if multicast else "127.0.0.1"),
            multicast_address=opts.get("multicast_address", "239.255.42.99"),
            command_port=int(opts.get("command_port", "1510")),
            data_port=int(opts.get("data_port", "1511")),
            use_multicast=multicast,
        )
        timeout_s = float(opts.get("timeout_s", "5"))
    except ValueError as exc:
        raise InputError(f"bad NatNet option: {exc}") from None
    names: dict[int, str] = {}
    connected_s = [math.inf]

    def on_descriptions(desc: Any) -> None:
        names.update({rb.id_num: rb.name for rb in desc.rigid_bodies if rb.name})

    def on_data(data_frame: Any) -> None:
        if not names and time.monotonic() - connected_s[0] < NATNET_NAMES_WAIT_S:
            return  # wait briefly for model names rather than publish bodies under their ids
        frame = []
        for rb in data_frame.rigid_bodies or ():
            if rb.tracking_valid is False:
                continue
            x, y, z = (float(v) for v in rb.pos)
            qx, qy, qz, qw = (float(v) for v in rb.rot)  # NatNet order: x, y, z, w
            name = names.get(rb.id_num, str(rb.id_num))
            frame.append(BodySample(name, (x, y, z), (qw, qx, qy, qz)))
        on_frame(frame)

    client.on_data_description_received_event.handlers.append(on_descriptions)
    client.on_data_frame_received_event.handlers.append(on_data)
    try:
        client.connect(timeout=timeout_s)
    except (TimeoutError, OSError, natnet.NatNetError) as exc:
        raise InputError(
            f"no NatNet server answered at {host} within {timeout_s:g} s ({_describe(exc)})"
        ) from None
    connected_s[0] = time.monotonic()
    try:
        client.request_modeldef()
        client.run_async()
        last_request_s = time.monotonic()
        while not should_stop():
            time.sleep(0.05)
            if not names and time.monotonic() - last_request_s > 1.0:
                client.request_modeldef()  # UDP: ask again until names arrive
                last_request_s = time.monotonic()
    finally:
        client.shutdown()
