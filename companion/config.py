"""The companion daemon's configuration: one TOML file (see docs/daemon.md).

::

    drone_id = "d0"
    scenario = "demo-crossing"      # a built-in name or a path; OR inline [room] [human] [robot]
                                    # [safety] tables exactly as in a scenario file

    [zenoh]                         # companion.zenoh_io.ZenohSettings.from_mapping, passed through
    listen = ["tcp/127.0.0.1:7447"]
    # mode, connect, multicast_scouting, config_file, tls = {...}, access_control = {...}, json5

    [zenoh.ros2]                    # ROS 2 over Zenoh (docs/ecosystem.md); all optional
    id_pattern = "wary/humans/{id}/pose"   # the topic a person's CDR poses come on
    prefix = ""                     # zenoh-bridge-ros2dds namespace ("" none)
    # domain_id = 0                 # rmw_zenoh domain read (absent: any)
    frame_id = "room"               # the room frame's name in ROS headers
    # plan_key = "wary/drones/d0/plan_path"   # nav_msgs/msg/Path out, CDR (absent: off)
    # pose_key = "wary/drones/d0/pose"        # geometry_msgs/msg/PoseStamped out (absent: off)

    [mavlink]
    url = "udpin:127.0.0.1:14540"   # pymavlink URL
    setpoint_rate_hz = 50.0
    heartbeat_timeout_s = 3.0       # no autopilot heartbeat this long = link lost (3 missed at
                                    # 1 Hz; MAVSDK 3 s, QGroundControl 3.5 s)
    autopilot_timeout_s = 60.0      # wait this long for the first autopilot heartbeat, and
                                    # again for its first LOCAL_POSITION_NED
    telemetry_rate_hz = 50.0        # LOCAL_POSITION_NED rate asked of the autopilot
    signing_key_file = "wary.key"   # MAVLink 2 signing (docs/signing.md); relative to this file
    signing = "required"            # no key (file or --sign-key): refuse to start, unless
                                    # --allow-unsigned; "off": unsigned on purpose (warned);
                                    # absent: unsigned if no key, warned

    [flight]
    arm = true                      # arm (after >= 1 s of setpoints and offboard/GUIDED)
    takeoff = true                  # climb to takeoff_alt_m in offboard before the mission
    takeoff_alt_m = 1.5             # default: the robot start's z
    land = true                     # land when the goal is reached (and on Ctrl-C/SIGTERM)
    goal = [x, y, z]                # default: the scenario's robot goal; a Zenoh goal replaces it
    start_on = "first_pose"         # or "ready": when to start flying to the goal
    wait_for_person_s = 30.0        # start_on = first_pose: nobody seen this long -> land,
                                    # exit 1 (0: start at once); people seen before: start
    hold_at_goal_s = 1.0            # hover at the goal this long before landing
    exit_after_land = true

    [failsafe]                      # these and the rates above: within FAILSAFE_RANGES
    person_lost_after_s = 1.0       # no accepted pose this long -> the person may be anywhere
    lost_speed_mps = 1.5            # ... within this speed times the time unseen
    resume_offboard_after_regain = true  # heartbeat regained, still in the air: carry on with
                                         # the mission from where it is (false: hold there);
                                         # on the ground it never takes off by itself

    [pipeline]
    method = "infer"                # or fixed:BETA
    replan_period_s = 0.2
    preset = "paper"                # or "cautious": the Monte-Carlo claim holds for it at
                                    # N = 1000 held out, it reaches fewer goals (docs/montecarlo.md)

    [log]
    path = "wary-flight.mcap"       # "" for no flight log

    [foxglove]
    port = 8765                     # --foxglove overrides; absent = no live view
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from companion.errors import InputError
from companion.grid import Room
from companion.mavlink.heartbeat import HEARTBEAT_TIMEOUT_S
from companion.mavlink.link import LinkSettings
from companion.messages import check_id
from companion.ros2_cdr import Ros2Settings
from companion.scenario import Scenario, is_finite_number, load_scenario, parse_scenario
from companion.zenoh_io import DEFAULT_ENDPOINT, ZenohSettings

CONFIG_DIR = Path(__file__).with_name("configs")
START_ON = ("first_pose", "ready")
_SCENARIO_TABLES = ("room", "human", "robot", "safety", "obstacles", "name")
_TOP = {"drone_id", "scenario", "zenoh", "mavlink", "flight", "failsafe", "pipeline", "log",
        "foxglove", "places", *_SCENARIO_TABLES}  # fmt: skip


SIGNING_MODES = ("required", "off")


#: Closed ranges of the values a failsafe depends on; outside them the failsafe is defeated (or
#: the value is a typo), so :func:`parse_config` refuses it with its range.  Why each range:
#:
#: - ``lost_speed_mps`` [1, 20] m/s: a person unseen for t may be anywhere within this speed
#:   times t.  Below 1 m/s a person walking at an ordinary pace (adults' comfortable walking
#:   speed is 1.2-1.5 m/s) walks out of the disc the drone avoids; 1e-9 made a lost person a
#:   statue.  Above 20 m/s nobody runs (sprinters peak near 12 m/s): a typo.
#: - ``person_lost_after_s`` [0.1, 2] s: how long a person is still forecast from her last track
#:   before she counts as possibly anywhere.  0.1 s is the predictor's belief step (``dt_s``),
#:   below which a lost frame or two of mocap jitter would read as a loss.  In 2 s unseen a
#:   person at 1.5 m/s may be 3 m from where her track coasts, more than the planner's margins
#:   round her forecast; at 60 s she was "tracked" a minute after she was last seen.
#: - ``setpoint_rate_hz`` [10, 1000] Hz: PX4 leaves offboard after ``COM_OF_LOSS_T`` (1 s
#:   default) without a setpoint and needs a stream above 2 Hz; at 10 Hz a second is ten
#:   setpoints, so a burst of lost datagrams is not a failsafe, and a setpoint moves the
#:   reference by at most speed / 10 Hz (2.5 cm at 0.25 m/s: a sixth of the box E).  At 1 Hz
#:   one lost datagram ended offboard.
#: - ``heartbeat_timeout_s`` [1.5, 5] s: autopilots beat at 1 Hz, so less than 1.5 s is one late
#:   heartbeat (the soak showed that at 1.5 s under load, docs/bench.md); the MAVLink heartbeat
#:   protocol counts a system lost after 4-5 missed heartbeats, so longer than 5 s streams on to
#:   an autopilot that is gone.
#: - ``telemetry_rate_hz`` [10, 1000] Hz: the tracking check (docs/daemon.md) sees the vehicle's
#:   error once per sample; at 10 Hz an error leaving the box E is seen within 0.1 s, in which
#:   the error grows by at most (planner speed + d_v) x 0.1 s = 3.5 cm for the paper's vehicle.
FAILSAFE_RANGES: dict[str, tuple[float, float]] = {
    "lost_speed_mps": (1.0, 20.0),
    "person_lost_after_s": (0.1, 2.0),
    "setpoint_rate_hz": (10.0, 1000.0),
    "heartbeat_timeout_s": (1.5, 5.0),
    "telemetry_rate_hz": (10.0, 1000.0),
}
_FAILSAFE_WHAT = {
    "lost_speed_mps": "m/s, the speed a lost person may walk at",
    "person_lost_after_s": "s, how long an unseen person is still forecast from her track",
    "setpoint_rate_hz": "Hz; PX4 leaves offboard after 1 s without a setpoint",
    "heartbeat_timeout_s": "s; autopilots beat at 1 Hz",
    "telemetry_rate_hz": "Hz, how often the tracking check sees the vehicle",
}


def _toml_keys(cls: type) -> set[str]:
    """The TOML keys a config table takes: its dataclass's fields, by their ``toml`` name where
    the metadata gives one (None: not a key, e.g. a secret read at load time)."""
    keys = {f.metadata.get("toml", f.name) for f in fields(cls)}
    return {k for k in keys if k is not None}


def _table(data: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    t = data.get(key, {})
    if not isinstance(t, Mapping):
        raise InputError(f"{where}: [{key}] must be a table")
    return dict(t)


def _only(table: Mapping[str, Any], known: set[str], where: str) -> None:
    unknown = set(table) - known
    if unknown:
        raise InputError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(known)})")


def _pos(table: Mapping[str, Any], key: str, default: float, where: str, lo: float = 0.0,
         hi: float = math.inf) -> float:  # fmt: skip
    v = table.get(key, default)
    if not is_finite_number(v):
        raise InputError(f"{where} {key}: expected a finite number, got {v!r}")
    if not lo < float(v) <= hi:
        raise InputError(f"{where} {key}: {v} is outside ({lo}, {hi}]")
    return float(v)


def _failsafe_value(table: Mapping[str, Any], key: str, default: float, where: str) -> float:
    """A value in its closed ``FAILSAFE_RANGES`` range, else one InputError naming the range."""
    v = table.get(key, default)
    if not is_finite_number(v):
        raise InputError(f"{where} {key}: expected a finite number, got {v!r}")
    lo, hi = FAILSAFE_RANGES[key]
    if not lo <= float(v) <= hi:
        raise InputError(f"{where} {key}: {float(v):g} is outside the safe range [{lo:g}, {hi:g}] "
                         f"({_FAILSAFE_WHAT[key]}; docs/daemon.md)")  # fmt: skip
    return float(v)


def _bool(table: Mapping[str, Any], key: str, default: bool, where: str) -> bool:
    v = table.get(key, default)
    if not isinstance(v, bool):
        raise InputError(f"{where} {key}: expected true or false, got {v!r}")
    return v


def _relative_to(source: str, path: Path) -> Path:
    """A relative path in a config file is relative to that file's folder."""
    if not path.is_absolute() and source not in ("<config>", ""):
        return Path(source).parent / path
    return path


@dataclass(frozen=True)
class MavlinkConfig:
    url: str = "udpin:127.0.0.1:14540"
    setpoint_rate_hz: float = 50.0
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S  # companion.mavlink.heartbeat
    autopilot_timeout_s: float = 60.0
    telemetry_rate_hz: float = 50.0
    system_id: int = 1
    signing_key_file: str | None = None  # MAVLink 2 signing key (64 hex characters), or none
    # its secret, read at load time (not a TOML key)
    sign_key: bytes | None = field(default=None, repr=False, metadata={"toml": None})
    signing: str | None = None  # "required" | "off" | None (not said): see unsigned_problem

    @classmethod
    def from_table(cls, mt: Mapping[str, Any], source: str) -> MavlinkConfig:
        """The ``[mavlink]`` table of the config file ``source``, checked."""
        w = f"{source} [mavlink]"
        _only(mt, _toml_keys(cls), w)
        url = mt.get("url", cls.url)
        if not isinstance(url, str):
            raise InputError(f"{w} url: expected a string like udpin:127.0.0.1:14540, got {url!r}")
        try:
            LinkSettings(url=url)  # validates the URL
        except InputError as exc:
            raise InputError(f"{w} url: {exc}") from None
        sysid = mt.get("system_id", 1)
        if isinstance(sysid, bool) or not isinstance(sysid, int) or not 0 < sysid < 256:
            raise InputError(f"{w} system_id: expected 1-255, got {sysid!r}")
        signing_mode = mt.get("signing")
        if signing_mode is not None and signing_mode not in SIGNING_MODES:
            raise InputError(f"{w} signing: expected one of {list(SIGNING_MODES)}, "
                             f"got {signing_mode!r}")  # fmt: skip
        mav = cls(
            url=url,
            signing=signing_mode,
            setpoint_rate_hz=_failsafe_value(mt, "setpoint_rate_hz", 50.0, w),
            heartbeat_timeout_s=_failsafe_value(mt, "heartbeat_timeout_s", HEARTBEAT_TIMEOUT_S, w),
            autopilot_timeout_s=_pos(mt, "autopilot_timeout_s", 60.0, w, 0.0, 3600.0),
            telemetry_rate_hz=_failsafe_value(mt, "telemetry_rate_hz", 50.0, w),
            system_id=sysid,
        )
        if "signing_key_file" not in mt:
            return mav
        kf = mt["signing_key_file"]
        if not isinstance(kf, str) or not kf.strip():
            raise InputError(f"{w} signing_key_file: expected a path string, got {kf!r}")
        try:
            kp = Path(kf).expanduser()
        except RuntimeError:  # ~user of no such user
            raise InputError(f"{w} signing_key_file {kf!r}: cannot expand '~'") from None
        return with_signing_key(mav, str(_relative_to(source, kp)))


@dataclass(frozen=True)
class FlightConfig:
    arm: bool = True
    takeoff: bool = True
    takeoff_alt_m: float | None = None
    land: bool = True
    goal_enu_m: tuple[float, float, float] | None = field(default=None, metadata={"toml": "goal"})
    start_on: str = "first_pose"
    wait_for_person_s: float = 30.0
    hold_at_goal_s: float = 1.0
    exit_after_land: bool = True

    @classmethod
    def from_table(cls, ft: Mapping[str, Any], source: str, room: Room) -> FlightConfig:
        """The ``[flight]`` table, checked against the scenario's room."""
        w = f"{source} [flight]"
        _only(ft, _toml_keys(cls), w)
        goal = None
        if "goal" in ft:
            g = ft["goal"]
            if not (isinstance(g, list) and len(g) == 3 and all(is_finite_number(v) for v in g)):
                raise InputError(f"{w} goal: expected [x, y, z] finite metres, got {g!r}")
            goal = (float(g[0]), float(g[1]), float(g[2]))
            if not (room.contains_xy(goal[0], goal[1]) and room.z_min_m <= goal[2] <= room.z_max_m):
                raise InputError(f"{w} goal {list(goal)} is outside the room")
        alt = None
        if "takeoff_alt_m" in ft:
            alt = _pos(ft, "takeoff_alt_m", 1.0, w, room.z_min_m, room.z_max_m)
        start_on = ft.get("start_on", "first_pose")
        if start_on not in START_ON:
            raise InputError(f"{w} start_on: one of {START_ON}, got {start_on!r}")
        arm = _bool(ft, "arm", True, w)
        takeoff = _bool(ft, "takeoff", True, w)
        if takeoff and not arm:
            raise InputError(f"{w}: takeoff = true needs arm = true")
        return cls(
            arm=arm,
            takeoff=takeoff,
            takeoff_alt_m=alt,
            land=_bool(ft, "land", True, w),
            goal_enu_m=goal,
            start_on=start_on,
            wait_for_person_s=_pos(ft, "wait_for_person_s", 30.0, w, -1e-9, 3600.0),
            hold_at_goal_s=_pos(ft, "hold_at_goal_s", 1.0, w, -1e-9, 3600.0),
            exit_after_land=_bool(ft, "exit_after_land", True, w),
        )


@dataclass(frozen=True)
class FailsafeConfig:
    person_lost_after_s: float = 1.0
    lost_speed_mps: float = 1.5
    resume_offboard_after_regain: bool = True  # docs/crash-restart.md

    @classmethod
    def from_table(cls, st: Mapping[str, Any], source: str) -> FailsafeConfig:
        """The ``[failsafe]`` table: each value inside its safe range (``FAILSAFE_RANGES``)."""
        w = f"{source} [failsafe]"
        _only(st, _toml_keys(cls), w)
        return cls(
            person_lost_after_s=_failsafe_value(st, "person_lost_after_s", 1.0, w),
            lost_speed_mps=_failsafe_value(st, "lost_speed_mps", 1.5, w),
            resume_offboard_after_regain=_bool(st, "resume_offboard_after_regain", True, w),
        )


@dataclass(frozen=True)
class PipelineConfig:
    """The ``[pipeline]`` table: the companion's preset, method and replan period."""

    method: str = "infer"
    replan_period_s: float = 0.2
    preset: str = "paper"  # companion.pipeline.PipelineSettings.preset

    @classmethod
    def from_table(cls, pt: Mapping[str, Any], source: str) -> PipelineConfig:
        from companion.pipeline import PRESETS, parse_method

        w = f"{source} [pipeline]"
        _only(pt, _toml_keys(cls), w)
        preset = pt.get("preset", "paper")
        if preset not in PRESETS:
            raise InputError(f"{w} preset: expected one of {', '.join(PRESETS)}, got {preset!r}")
        method = pt.get("method", "infer")
        if not isinstance(method, str):
            raise InputError(f"{w} method: expected infer or fixed:BETA, got {method!r}")
        try:
            parse_method(method)
        except ValueError as exc:
            raise InputError(f"{w} {exc}") from None
        return cls(method, _pos(pt, "replan_period_s", 0.2, w, 0.0, 10.0), preset)


@dataclass(frozen=True)
class DaemonConfig:
    """Everything ``wary companion`` needs; built by :func:`load_config` / :func:`parse_config`."""

    scenario: Scenario
    drone_id: str = "d0"
    zenoh: ZenohSettings = field(default_factory=lambda: ZenohSettings.listening())
    ros2: Ros2Settings = field(default_factory=Ros2Settings)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    flight: FlightConfig = field(default_factory=FlightConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    method: str = "infer"
    replan_period_s: float = 0.2
    preset: str = "paper"  # companion.pipeline.PipelineSettings.preset
    log_path: str | None = "wary-flight.mcap"
    foxglove_port: int | None = None
    source: str = "<config>"
    # [places] file: the places people stood at, read at start, written at the end
    # (companion.places_file); None: none kept.  places_m: the file's, as read at start
    places_file: str | None = None
    places_m: tuple[tuple[float, float], ...] = ()

    @property
    def goal_enu_m(self) -> tuple[float, float, float]:
        return self.flight.goal_enu_m or self.scenario.robot_goal_m

    @property
    def takeoff_alt_m(self) -> float:
        alt = self.flight.takeoff_alt_m
        return float(self.scenario.robot_start_m[2] if alt is None else alt)

    def with_overrides(self, **kw: Any) -> DaemonConfig:
        return replace(self, **kw)


def _scenario(data: Mapping[str, Any], source: str) -> Scenario:
    """``scenario = NAME|PATH`` or inline [room] [human] [robot] tables, not both."""
    inline = any(k in data for k in ("room", "human", "robot"))
    if "scenario" in data and inline:
        raise InputError(f"{source}: give either scenario = NAME or inline [room] [human] "
                         "[robot] tables, not both")  # fmt: skip
    if inline:
        return parse_scenario({k: data[k] for k in _SCENARIO_TABLES if k in data}, source)
    if "scenario" not in data:
        raise InputError(f"{source}: needs scenario = NAME (e.g. paper-room) or inline [room] "
                         "[human] [robot] tables")  # fmt: skip
    name = data["scenario"]
    if not isinstance(name, str):
        raise InputError(f"{source} scenario: expected a name or path, got {name!r}")
    path = Path(name)
    try:
        return load_scenario(_relative_to(source, path) if path.suffix else name)
    except InputError as exc:
        raise InputError(f"{source} scenario: {exc}") from None


def _ros2(zt: Mapping[str, Any], source: str) -> Ros2Settings:
    """The ``[zenoh.ros2]`` table (ROS 2 keys and frame), defaults when absent."""
    return Ros2Settings.from_mapping(_table(zt, "ros2", f"{source} [zenoh]"),
                                     f"{source} [zenoh.ros2]")  # fmt: skip


def _zenoh(zt: Mapping[str, Any], source: str) -> ZenohSettings:
    zt = {k: v for k, v in zt.items() if k != "ros2"}  # ours, not the zenoh session's
    if not zt:
        return ZenohSettings.listening(DEFAULT_ENDPOINT)
    try:
        return ZenohSettings.from_mapping(zt, f"{source} [zenoh]")
    except InputError as exc:  # ZenohSettings' own checks (mode, ...) do not know the file
        msg = str(exc)
        raise InputError(msg if msg.startswith(source) else f"{source} [zenoh]: {msg}") from None


def _log_path(lt: Mapping[str, Any], source: str) -> str | None:
    _only(lt, {"path"}, f"{source} [log]")
    log_path = lt.get("path", "wary-flight.mcap")
    if not isinstance(log_path, str):
        raise InputError(f"{source} [log] path: expected a path string, got {log_path!r}")
    return log_path or None


def _foxglove_port(fx: Mapping[str, Any], source: str) -> int | None:
    _only(fx, {"port"}, f"{source} [foxglove]")
    if "port" not in fx:
        return None
    p = fx["port"]
    if isinstance(p, bool) or not isinstance(p, int) or not 0 <= p < 65536:
        raise InputError(f"{source} [foxglove] port: expected 0-65535, got {p!r}")
    return p


def _places(pt: Mapping[str, Any], source: str, room: Room) -> tuple[str | None, Any]:
    """The ``[places]`` table: ``file`` (relative to the config file) and the places in it."""
    from companion.places_file import load_places

    _only(pt, {"file"}, f"{source} [places]")
    if "file" not in pt:
        return None, ()
    f = pt["file"]
    if not isinstance(f, str) or not f:
        raise InputError(f"{source} [places] file: expected a path string, got {f!r}")
    path = _relative_to(source, Path(f))
    try:
        places = load_places(path, room)
    except InputError as exc:
        raise InputError(f"{source} [places]: {exc}") from None
    return str(path), tuple((float(x), float(y)) for x, y in places)


def parse_config(data: Mapping[str, Any], source: str = "<config>") -> DaemonConfig:
    """Parsed TOML -> :class:`DaemonConfig`; the first thing wrong is one clear InputError.
    Each table is read by its own config class (``from_table``, known keys from its fields)."""
    _only(data, _TOP, source)
    scenario = _scenario(data, source)
    drone_id = data.get("drone_id", "d0")
    check_id(drone_id, f"{source} drone_id")
    zenoh = _zenoh(_table(data, "zenoh", source), source)
    ros2 = _ros2(_table(data, "zenoh", source), source)
    mav = MavlinkConfig.from_table(_table(data, "mavlink", source), source)
    flight = FlightConfig.from_table(_table(data, "flight", source), source, scenario.room)
    failsafe = FailsafeConfig.from_table(_table(data, "failsafe", source), source)
    pipe = PipelineConfig.from_table(_table(data, "pipeline", source), source)
    log_path = _log_path(_table(data, "log", source), source)
    port = _foxglove_port(_table(data, "foxglove", source), source)
    places_file, places = _places(_table(data, "places", source), source, scenario.room)
    return DaemonConfig(
        scenario=scenario, drone_id=drone_id, zenoh=zenoh, ros2=ros2, mavlink=mav, flight=flight,
        failsafe=failsafe, method=pipe.method, replan_period_s=pipe.replan_period_s,
        preset=pipe.preset, log_path=log_path, foxglove_port=port, source=source,
        places_file=places_file, places_m=places,
    )  # fmt: skip


def unsigned_problem(mav: MavlinkConfig, source: str, allow_unsigned: bool) -> str | None:
    """None if the link is signed; otherwise the warning to give (unsigned allowed), or an
    InputError when the config requires signing and ``--allow-unsigned`` was not given."""
    if mav.sign_key is not None:
        return None
    if mav.signing == "required" and not allow_unsigned:
        raise InputError(
            f'{source} [mavlink] signing = "required" but no key: give --sign-key FILE (wary '
            "companion --make-key FILE writes one; the vehicle needs the same: wary sitl "
            "--sign-key FILE, docs/signing.md), or fly unsigned with --allow-unsigned"
        )
    why = "--allow-unsigned" if allow_unsigned else (
        'signing = "off"' if mav.signing == "off" else "no signing key")  # fmt: skip
    return (f"warning: MAVLink is unsigned ({why}): any process that reaches the link can "
            "command the vehicle (docs/signing.md)")  # fmt: skip


def with_signing_key(mav: MavlinkConfig, key_file: str) -> MavlinkConfig:
    """``mav`` with MAVLink 2 signing by the key in ``key_file`` (read now: a bad file is an
    InputError before anything starts)."""
    from companion.mavlink.signing import load_key_file

    return replace(mav, signing_key_file=key_file, sign_key=load_key_file(key_file))


def load_config(path_or_name: str | Path) -> DaemonConfig:
    """A config file by path, or a shipped one by name (``companion/configs/NAME.toml``)."""
    text = str(path_or_name)
    path = Path(text)
    try:
        if not path.suffix and (CONFIG_DIR / f"{text}.toml").exists():
            path = CONFIG_DIR / f"{text}.toml"
        raw = path.read_text(encoding="utf-8")
    except (OSError, ValueError) as exc:  # ValueError: not UTF-8, or a NUL in the path
        raise InputError(f"cannot read companion config {text!r}: {exc}") from None
    try:
        data = tomllib.loads(raw)
    except ValueError as exc:  # TOMLDecodeError, or an integer of more than 4300 digits
        raise InputError(f"{path}: not valid TOML: {exc}") from None
    return parse_config(data, source=str(path))
