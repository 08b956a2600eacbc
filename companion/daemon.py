"""The companion daemon: Zenoh poses in, the pipeline core, MAVLink setpoints out.

A thin imperative shell round :class:`companion.pipeline.Pipeline` (which never reads a clock).
Threads, and what each may touch:

- zenoh's callback threads: only push ``(key, payload, rx_wall_s)`` onto bounded queues
  (:class:`companion.intake.PoseIntake`, :class:`~companion.intake.GoalIntake`);
- **core loop** (``_core_loop``, ~100 Hz): drains the queues (validate, log, ``on_pose``), calls
  ``pipeline.step(now)``, and after each replan puts the new plan in :class:`PlanCell` under a
  lock, publishes plan / belief / forecast / state on Zenoh and logs them.  It is the only thread
  that calls the pipeline;
- **setpoint streamer** (:class:`companion.mavlink.offboard.SetpointStreamer`, 50 Hz): reads the
  latest plan from the cell and samples it at its own time; it never waits for the core loop, so
  a slow forecast or plan cannot stall it (its send gaps are measured);
- MAVLink receive and heartbeat threads (:mod:`companion.mavlink`): flags only;
- **supervisor** (:class:`companion.supervision.Supervisor`, 50 Hz): checks that the core
  process, its pipe, the core loop, the streamer, the Zenoh session and the log writer are alive
  and making progress; on a fault it puts a hold at the streamed reference in the cell at once
  (a fresh streamer if the streamer failed) and flags the main thread, which restarts the core
  or lands (docs/daemon.md "Supervision").  The streamer admits a new core plan only where the
  reference could be by now (:class:`companion.supervision.ReferenceGate`): a late plan is
  discarded and the core carries on from the flown one;
- **main thread** (:meth:`Daemon.run`): the mission as a sequence of waits: autopilot heartbeat,
  setpoints for >= 1 s, offboard (PX4) / GUIDED (ArduPilot), arm, take off, fly to the goal,
  land.  Every wait returns early on a stop request (Ctrl-C / SIGTERM: land, then exit) or a lost
  heartbeat (stop streaming, keep reconnecting, resume in hold).

Time base.  The pipeline runs on the receiver's monotonic clock.  Pose stamps are wall-clock
seconds (the bridge stamps the time a sample is due, docs/bridge.md); each is shifted by the
wall-minus-monotonic offset measured when the daemon starts (``t_mono = t_wall - offset``).  The
validator compares stamps with the wall clock at arrival, so a stamp cannot be far off "now".
"""

from __future__ import annotations

import itertools
import json
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from companion.certificate import check_vehicle_certificate
from companion.config import DaemonConfig
from companion.daemon_core import (
    GRID_DT_S,
    CoreLost,
    CoreProcess,
    PoseItem,
    TickResult,
    TrackItem,
)
from companion.errors import InputError
from companion.flightlog import FlightLog
from companion.intake import GoalIntake, PoseIntake
from companion.mavlink.action import Action, CommandError, FlightMode
from companion.mavlink.authority import Authority, Override
from companion.mavlink.heartbeat import AutopilotInfo, AutopilotKind, Heartbeat, LinkEvent
from companion.mavlink.link import Link, LinkSettings, Message
from companion.mavlink.offboard import SetpointStreamer
from companion.mavlink.params import Params
from companion.mavlink.streams import StreamRequester, companion_streams, wait_streams
from companion.mavlink.telemetry import LandedState, Telemetry, local_position_enu
from companion.pipeline import PipelineSettings, hold_plan
from companion.places import merge_places
from companion.places_file import save_places
from companion.planner import Plan
from companion.ros2_cdr import Ros2Outlet
from companion.supervision import (
    DEADLINES_S,
    Beat,
    Fault,
    ReferenceGate,
    Supervisor,
    stall_fault,
)
from companion.tracker import TrackerSettings
from companion.tracking import TRACKING_TOL_M, TrackingMatcher
from companion.zenoh_io import CDR_ENCODING, Publisher, open_session

ARRIVE_TOL_M = 0.1  # the vehicle within this of the goal (and the reference on it): arrived
TAKEOFF_TOL_M = 0.05
TAKEOFF_SETTLE_S = 2.0  # after the climb's reference ends, before an offset in wind is accepted
GUIDED_TAKEOFF_TOL_M = 0.15  # ArduPilot: streaming resumes this close below the takeoff altitude
GUIDED_TAKEOFF_TIMEOUT_S = 30.0
CORE_PERIOD_S = 0.01
SETTLE_S = 0.05  # the core runs this far behind now, so that late poses are not reordered
STATE_PERIOD_S = 0.2
TRACKING_COUNTS = ("tracking_escapes", "widenings", "landings")
LOG_FLUSH_S = 0.5
PLAN_AHEAD_S = 0.15  # plans reach the streamer 56-91 ms after their grid time (measured)
CORE_PARTS = ("core_process", "core_pipe", "core_loop")  # restarted: a fresh core process
RESTARTABLE = (*CORE_PARTS, "streamer")  # the others (zenoh, log_writer): hold, then land


class Stop(Exception):
    """A stop was requested (signal): land, then exit."""


class LinkLost(Exception):
    """The autopilot's heartbeat was lost during a wait."""


class Overridden(Exception):
    """A disarm, mode change or failsafe the daemon did not command (companion.mavlink.authority):
    the mission stops, and the vehicle is left to whoever took it."""


class PartFailed(Exception):
    """A part of the daemon died or stalled (the supervisor holds; the main thread recovers)."""

    def __init__(self, fault: Fault) -> None:
        super().__init__(f"{fault.part}: {fault.cause}")
        self.fault = fault


def state_key(drone_id: str, what: str) -> str:
    """``wary/drones/<id>/<what>``: state, plan, belief, forecast (published by the daemon)."""
    return f"wary/drones/{drone_id}/{what}"


def static_plan(pos_enu_m: NDArray[np.float64], t_s: float, kind: str = "hold") -> Plan:
    """A plan that stays at one point from t_s on (the pipeline's own hold plan, renamed)."""
    plan = hold_plan(np.asarray(pos_enu_m, dtype=np.float64).reshape(3), t_s)
    return plan if kind == "hold" else replace(plan, kind=kind)


def ramp_plan(
    from_enu_m: NDArray[np.float64], to_enu_m: NDArray[np.float64], speed_mps: float, t_s: float
) -> Plan:
    """A straight line at ``speed_mps`` (the planner's per-axis limit) from one point to another,
    then hold: the takeoff climb.  Velocity is the segment's (position = integral of velocity)."""
    a = np.asarray(from_enu_m, dtype=np.float64).reshape(3)
    b = np.asarray(to_enu_m, dtype=np.float64).reshape(3)
    if not speed_mps > 0:
        raise ValueError(f"ramp speed must be > 0, got {speed_mps}")
    dist_m = float(np.max(np.abs(b - a)))  # per-axis limit: the slowest axis sets the time
    if dist_m < 1e-6:
        return static_plan(b, t_s, "takeoff")
    dur_s = dist_m / speed_mps
    return Plan(
        times_s=np.array([t_s, t_s + dur_s]),
        positions_enu_m=np.stack([a, b]),
        velocities_enu_mps=np.stack([(b - a) / dur_s, np.zeros(3)]),
        max_marginal=0.0,
        sum_marginal=0.0,
        fallback=None,
        expansions=0,
        reached_goal=False,
        kind="takeoff",
    )


@dataclass
class _PlanMeta:
    plan_id: int
    pose_t_wall_s: float | None  # stamp of the newest pose the plan was made with
    pose_rx_wall_s: float | None
    made_wall_s: float
    from_core: bool = False  # a core plan (checked by the gate); else a hold, ramp or landing


class PlanCell:
    """The latest plan and its metadata, shared by the core loop (writes) and the streamer (reads).

    The lock is held only to swap or read two references, so neither side waits on the other's
    computation.
    """

    def __init__(self, plan: Plan) -> None:
        self._lock = threading.Lock()
        self._plan = plan
        self._meta = _PlanMeta(0, None, None, time.time())

    def put(self, plan: Plan, meta: _PlanMeta) -> None:
        with self._lock:
            self._plan, self._meta = plan, meta

    def get(self) -> tuple[Plan, _PlanMeta]:
        with self._lock:
            return self._plan, self._meta


class LatencyStats:
    """Pose published -> first setpoint sent from a plan that used it (seconds, wall clock)."""

    def __init__(self, keep: int = 100_000) -> None:
        self.e2e_s: deque[float] = deque(maxlen=keep)
        self.transit_s: deque[float] = deque(maxlen=keep)

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {"count": float(len(self.e2e_s))}
        for name, values in (("e2e", self.e2e_s), ("transit", self.transit_s)):
            v = np.asarray(list(values))
            if v.size:
                out[f"{name}_p50_ms"] = float(np.percentile(v, 50) * 1e3)
                out[f"{name}_p99_ms"] = float(np.percentile(v, 99) * 1e3)
                out[f"{name}_max_ms"] = float(v.max() * 1e3)
        return out


class Daemon:
    """``wary companion``: build with a config, call :meth:`run` (blocks until the end)."""

    def __init__(self, cfg: DaemonConfig, out: TextIO | None = None) -> None:
        self.cfg = cfg
        self.out = out if out is not None else sys.stdout
        self.stop_event = threading.Event()
        self.abort_event = threading.Event()  # a second signal: do not wait for the landing
        self.wall_minus_mono_s = time.time() - time.monotonic()
        sc = cfg.scenario
        self.pipeline_settings = _pipeline_settings(cfg)
        self.phase = "starting"
        self.events: list[str] = []
        # flushed every 0.5 s: a failing file (disk full) is seen, and the flight held, within it
        self.log: FlightLog | None = (
            FlightLog(cfg.log_path, flush_interval_s=LOG_FLUSH_S) if cfg.log_path else None
        )
        if self.log is not None and self.log.preserved is not None:
            self.say(f"the previous flight log {cfg.log_path} was unfinished (its daemon was "
                     f"killed?): kept as {self.log.preserved}")  # fmt: skip
        self.fox: Any = None
        if cfg.foxglove_port is not None:
            from companion.foxglove_view import FoxgloveView

            self.fox = FoxgloveView(cfg.foxglove_port)
            self.say(f"foxglove live view ws://127.0.0.1:{self.fox.port}")
        self.session = open_session(cfg.zenoh)
        self.publisher = Publisher(self.session)
        # the plan and the drone's pose for ROS 2 (nav_msgs/Path, PoseStamped; off by default)
        self.ros2_publisher = Publisher(self.session, CDR_ENCODING)
        self.ros2_out = Ros2Outlet(cfg.ros2, self.ros2_publisher.put)
        self._pose_lock = threading.Lock()
        self.core: CoreProcess | None = None
        # the places people stood at: the file's at start, the core's latest after (each tick)
        self.places_m: list[list[float]] = [list(p) for p in cfg.places_m]
        self._pending: list[PoseItem] = []
        self._goal_sent = False
        self.last_status: dict[str, Any] = {}
        self.verdicts: dict[str, int] = {}
        self.ready_mono_s: float | None = None
        self.anchor_mono_s: float | None = None  # core time 0: the first pose (or mission start)
        self._first_pose_after_ready_mono_s: float | None = None
        self._start_on_pose = False  # main -> core loop: start the mission at the next pose
        self._start_request = False  # main -> core loop: start the mission now
        self._goal_at_mono_s = 0.0
        self.newest_pose: tuple[float, float] | None = None  # (t_wall, rx_wall)
        self.poses_seen = 0  # accepted poses of anyone, since the start
        self.intake = PoseIntake(self.session, sc.room, log=self.log, ros2=cfg.ros2)
        self.goal_intake = GoalIntake(self.session, cfg.drone_id, sc.room)
        self.goal_enu_m = np.asarray(cfg.goal_enu_m, dtype=np.float64)
        self.goal_changed = False
        self.mission_active = False
        self.reached_goal = False
        self.mission_start_mono_s: float | None = None
        self.travel_time_s: float | None = None
        self.latency = LatencyStats()
        self._last_used_plan = -1
        self._sp_log: deque[tuple[int, list[float], list[float], int]] = deque(maxlen=10_000)
        self._tel_log: deque[tuple[int, Any]] = deque(maxlen=10_000)
        # the tracking check (docs/daemon.md "Tracking"): streamed references and telemetry
        # samples on the monotonic clock, matched in the core loop, observed in the core
        self._ref_q: deque[tuple[float, NDArray[np.float64], bool]] = deque(maxlen=10_000)
        self._track_q: deque[tuple[float, Any]] = deque(maxlen=10_000)
        self.matcher = TrackingMatcher()
        self._track_pending: list[TrackItem] = []  # matched, not yet sent (monotonic time)
        self.tracking: dict[str, Any] = {}  # the core's latest tracking state
        self.guarantee_holds = True  # False once any core reported the error left E
        self.max_observed_error_m = np.zeros(3)
        self.effective_bound_m: NDArray[np.float64] | None = None
        self._tracking_landing = False  # the core lands (wind too strong): main thread lands
        self._ref_at_goal_since_s: float | None = None
        # MAVLink
        self.link = Link(LinkSettings(url=cfg.mavlink.url, source_system=cfg.mavlink.system_id,
                                      sign_key=cfg.mavlink.sign_key,
                                      relock_after_s=cfg.mavlink.heartbeat_timeout_s))  # fmt: skip
        self.link.subscribe("LOCAL_POSITION_NED", self._on_local_position)
        self.link.subscribe("STATUSTEXT", self._on_statustext)
        self.telemetry = Telemetry(self.link)
        self.override: Override | None = None  # the first change the daemon did not command
        self._overridden = threading.Event()
        self.authority = Authority(self.link, on_override=self._on_override)
        self._link_lost = threading.Event()
        self._link_regained = threading.Event()
        self.kind = AutopilotKind.PX4
        self.action: Action | None = None
        self._plan_ids = itertools.count(1)
        self._mission_lock = threading.Lock()  # mission_active + cell writes, core vs main
        self.cell = PlanCell(static_plan(np.zeros(3), time.monotonic()))
        self._streaming_enabled = False  # nothing is sent before the first hold point is known
        self._setpoint_period_s = 1.0 / cfg.mavlink.setpoint_rate_hz
        # the streamer's thread beats it from its first call of _setpoint_source, at once
        self._sp_beat = Beat()
        self.streamer = SetpointStreamer(
            self.link, self._setpoint_source, rate_hz=cfg.mavlink.setpoint_rate_hz
        )
        self.heartbeat = Heartbeat(
            self.link, timeout_s=cfg.mavlink.heartbeat_timeout_s, on_event=self._on_link_event
        )
        self._core_stop = threading.Event()
        self._core_thread: threading.Thread | None = None
        self.core_errors = 0
        self.core_last_error: str | None = None
        self._init_supervision()

    def _init_supervision(self) -> None:
        """The supervisor and its checks, the reference gate (companion/supervision.py)."""
        self.gate = ReferenceGate(self.cfg.scenario.robot_speed_mps)
        self._flown: tuple[Plan, _PlanMeta] = self.cell.get()  # what the streamer samples
        self._rejected_id = -1
        self._late: deque[tuple[float, float, float, int]] = deque(maxlen=100)
        self.late_plans_discarded = 0
        self._loop_beat = Beat()
        self._fault: Fault | None = None
        self.part_restarts: dict[str, int] = {}
        self.supervisor = Supervisor(
            [("core_process", self._check_core), ("core_loop", self._check_core_loop),
             ("streamer", self._check_streamer), ("zenoh", self._check_zenoh),
             ("log_writer", self._check_log)],
            self._on_fault,
        )  # fmt: skip

    # ---------------------------------------------------------------- helpers
    def mono(self) -> float:
        return time.monotonic()

    def say(self, text: str) -> None:
        """One status line on stdout (and in the log's /events)."""
        line = f"wary companion: {text}"
        print(line, file=self.out, flush=True)
        self.events.append(text)
        self._log("/events", {"text": text, "phase": self.phase})

    def _log(self, topic: str, obj: dict[str, Any], t_ns: int | None = None) -> None:
        """One log record; a failing log writer is its fault (reported once), never a crash."""
        log = self.log
        if log is None:
            return
        try:
            log.log(topic, obj, time.time_ns() if t_ns is None else t_ns)
        except (OSError, ValueError) as exc:
            fault = Fault("log_writer", f"the flight log writer failed: {type(exc).__name__}: "
                          f"{exc}", self.mono())  # fmt: skip
            if not hasattr(self, "supervisor"):  # (while starting: the daemon cannot start)
                raise
            self.supervisor.report(fault)

    def _set_phase(self, phase: str) -> None:
        self.phase = phase
        self.say(f"phase {phase}")

    # ---------------------------------------------------------------- callbacks (other threads)
    def _on_pose(
        self, person_id: str, t_wall_s: float, xy_m: NDArray[np.float64], rx_wall_s: float
    ) -> None:
        # called from the core loop (PoseIntake.poll), never from zenoh's thread; the pose goes
        # to the core process with the next tick, on the monotonic time base
        t_s = t_wall_s - self.wall_minus_mono_s
        self._pending.append((person_id, t_s, float(xy_m[0]), float(xy_m[1]), t_wall_s, rx_wall_s))
        if self._start_on_pose and self._first_pose_after_ready_mono_s is None:
            self._first_pose_after_ready_mono_s = t_s
        self.poses_seen += 1

    def _on_local_position(self, msg: Message) -> None:
        self._tel_log.append((time.time_ns(), msg))
        self._track_q.append((time.monotonic(), msg))

    def _on_statustext(self, msg: Message) -> None:
        text = str(getattr(msg, "text", ""))
        self._log("/autopilot_text", {"severity": int(msg.severity), "text": text})

    def _on_link_event(self, event: LinkEvent, info: AutopilotInfo | None) -> None:
        # heartbeat thread (LOST) or receive thread (FIRST/REGAINED): flags only, never commands
        if event is LinkEvent.LOST:
            self.streamer.pause()
            self.authority.forget()  # its failsafe for a lost companion is ours to handle
            self._link_regained.clear()
            self._link_lost.set()
        elif event is LinkEvent.REGAINED:
            self._link_regained.set()
        self._log("/events", {"text": f"autopilot heartbeat {event.value}"})

    def _on_override(self, override: Override) -> None:
        # receive thread: flags only; the main thread stops the mission (_check)
        if self.override is None:
            self.override = override
        self._overridden.set()

    def _setpoint_source(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """Streamer thread: the latest plan's setpoint at now (its position then, its mean
        velocity over the next setpoint period: ``Plan.setpoint``).  Only reads."""
        self._sp_beat.beat()
        if not self._streaming_enabled:
            return None
        now_s = time.monotonic()
        plan, meta = self._take_over(now_s)
        pos, vel = plan.setpoint(max(now_s, float(plan.times_s[0])), self._setpoint_period_s)
        self.gate.sent(now_s, pos)
        self._ref_q.append((now_s, pos, self.mission_active))
        if meta.plan_id != self._last_used_plan:
            self._last_used_plan = meta.plan_id
            if meta.pose_t_wall_s is not None:
                sent_wall_s = time.time()
                self.latency.e2e_s.append(sent_wall_s - meta.pose_t_wall_s)
                if meta.pose_rx_wall_s is not None:
                    self.latency.transit_s.append(meta.pose_rx_wall_s - meta.pose_t_wall_s)
        # logged at the time it was sampled for (the wall clock of now_s), not when appended
        t_ns = int(round((now_s + self.wall_minus_mono_s) * 1e9))
        self._sp_log.append((t_ns, pos.tolist(), vel.tolist(), meta.plan_id))
        return pos, vel

    def _take_over(self, now_s: float) -> tuple[Plan, _PlanMeta]:
        """Streamer thread: the plan to sample now.  A new core plan takes over only where the
        reference could be by now (:class:`ReferenceGate`); a late one (the vehicle has passed
        its start) is discarded, kept for the core loop to report, and the flown plan goes on.
        A hold, ramp or landing from the main thread starts where the vehicle is: taken."""
        plan, meta = self.cell.get()
        flown = self._flown
        if meta.plan_id == flown[1].plan_id or meta.plan_id == self._rejected_id:
            return flown
        if meta.from_core:
            t_s = max(now_s, float(plan.times_s[0]))
            pos, _ = plan.setpoint(t_s, self._setpoint_period_s)
            excess_m = self.gate.step_excess_m(now_s, pos)
            if excess_m > 0.0:
                self._rejected_id = meta.plan_id
                self._late.append((now_s, now_s - float(plan.times_s[0]), excess_m, meta.plan_id))
                return flown
        else:
            self.gate.forget()
        self._flown = (plan, meta)
        return self._flown

    def reference_now(self) -> NDArray[np.float64]:
        """Where the streamed reference is now (the flown plan at now)."""
        plan = self._flown[0]
        return plan.sample(max(self.mono(), float(plan.times_s[0])))[0]

    # ---------------------------------------------------------------- supervision
    def _check_core(self, now_s: float) -> Fault | None:
        core = self.core
        if core is None:
            return None
        if not core.alive:
            return Fault("core_process", core.death_cause(), now_s)
        since = core.in_flight_since_s
        if since is not None and now_s - since > DEADLINES_S["core_process"]:
            return Fault("core_process", f"the core process (pid {core.proc.pid}) has not "
                         f"answered a tick for {now_s - since:.2f} s (deadline "
                         f"{DEADLINES_S['core_process']:g} s)", now_s)  # fmt: skip
        return None

    def _check_core_loop(self, now_s: float) -> Fault | None:
        th = self._core_thread
        if th is None:
            return None
        if not th.is_alive() and not self._core_stop.is_set():
            return Fault("core_loop", f"the core loop thread died (last error: "
                         f"{self.core_last_error})", now_s)  # fmt: skip
        return stall_fault("core_loop", self._loop_beat, now_s, "the core loop thread")

    def _check_streamer(self, now_s: float) -> Fault | None:
        sp = self.streamer
        if not sp.alive and not self._core_stop.is_set():
            return Fault("streamer", f"the setpoint streamer thread died (last error: "
                         f"{sp.last_error!r})", now_s)  # fmt: skip
        if sp.paused:  # (link lost, landed): nothing is due
            self._sp_beat.beat()
        return stall_fault("streamer", self._sp_beat, now_s, "the setpoint streamer")

    def _check_zenoh(self, now_s: float) -> Fault | None:
        if self.session.is_closed() and not self._core_stop.is_set():
            return Fault("zenoh", "the Zenoh session is closed: no poses, no goals", now_s)
        return None

    def _check_log(self, now_s: float) -> Fault | None:
        log = self.log
        flusher = None if log is None else getattr(log, "_flusher", None)
        if flusher is not None and not flusher.is_alive() and not self._core_stop.is_set():
            return Fault("log_writer", "the flight log's writer thread died (the file failed)",
                         now_s)  # fmt: skip
        return None

    def _on_fault(self, fault: Fault) -> None:
        """Supervisor thread, the first fault of an episode: hold at the streamed reference at
        once (a fresh streamer if it was the streamer), then tell the main thread."""
        if fault.part == "log_writer":
            self.log = None  # no more writes to a failed file (the events still go to stdout)
            self.intake._log = None  # (PoseIntake logs every pose it takes)
        held = None
        if self._streaming_enabled and self.phase not in ("landing", "landed", "link_lost"):
            held = self.reference_now()
            with self._mission_lock:
                self._start_on_pose = self._start_request = False
                self.mission_active = False
                self.cell.put(static_plan(held, self.mono()),
                              _PlanMeta(next(self._plan_ids), None, None, time.time()))  # fmt: skip
        if fault.part == "streamer":
            self._replace_streamer()
        self._fault = fault
        where = "" if held is None else f"; holding at {np.round(held, 3).tolist()} m"
        self.say(f"fault: {fault.part}: {fault.cause}{where}")

    def _replace_streamer(self) -> None:
        old = self.streamer
        old.retire()
        self._sp_beat.beat()
        self.streamer = SetpointStreamer(self.link, self._setpoint_source,
                                         rate_hz=self.cfg.mavlink.setpoint_rate_hz)  # fmt: skip
        self.part_restarts["streamer"] = self.part_restarts.get("streamer", 0) + 1

    # ---------------------------------------------------------------- the core loop
    def _start_core(self, start_enu_m: NDArray[np.float64]) -> None:
        sc = self.cfg.scenario
        from calibration.artifact import load_certificate

        cert = load_certificate()
        self.bound_m = np.asarray(cert.bound_m, dtype=np.float64)
        self.core = CoreProcess(
            self.pipeline_settings,
            sc.room,
            sc.goals_m,
            cert.bound_m,
            start_enu_m,
            warm_goal_enu_m=self.goal_enu_m,
            places_m=self.places_m,
        )
        self._start_core_loop()

    def _start_core_loop(self) -> None:
        self._loop_beat.beat()
        th = threading.Thread(target=self._core_loop, args=(self._core_stop,), name="core",
                              daemon=True)  # fmt: skip
        th.start()  # (then published: the supervisor takes a thread not yet started as dead)
        self._core_thread = th

    def _core_loop(self, stop: threading.Event) -> None:
        """The core loop thread (module docstring); ``stop`` is its own (a replaced loop that
        wakes from a stall must not run beside its successor)."""
        next_state_s = 0.0
        while not stop.is_set():
            t_loop = self.mono()
            self._loop_beat.beat()
            try:
                self._core_once()
                if t_loop >= next_state_s:
                    next_state_s = t_loop + STATE_PERIOD_S
                    self._publish_state()
                self._poll_core(t_loop)
            except CoreLost as exc:  # the pipe broke: the core is gone (supervised)
                self.supervisor.report(self._pipe_fault(exc))
            except Exception as exc:  # noqa: BLE001 - the loop must survive; counted and logged
                self.core_errors += 1
                self.core_last_error = f"{type(exc).__name__}: {exc}"
                self._log("/events", {"text": f"core error {self.core_last_error}"})
            left = CORE_PERIOD_S - (self.mono() - t_loop)
            if left > 0:
                stop.wait(left)

    def _pipe_fault(self, exc: CoreLost) -> Fault:
        """The pipe broke: a killed process (its end closed first: reaped within ~0.1 s) is
        a core_process fault with its signal, else the pipe's own."""
        core = self.core
        if core is not None:
            core.proc.join(timeout=0.2)
            if not core.alive:
                return Fault("core_process", f"{core.death_cause()} ({exc})", self.mono())
        return Fault("core_pipe", str(exc), self.mono())

    def _poll_core(self, t_loop: float) -> None:
        core = self.core
        left = CORE_PERIOD_S - (self.mono() - t_loop)
        if core is not None and core.in_flight:
            res = core.poll(max(0.0, left))
            if res is not None:
                self._on_result(res)

    def _core_once(self) -> None:
        core = self.core
        assert core is not None
        self._poll_poses()
        if self.mission_active and self.intake.hold_cause is not None:  # unknown = dangerous
            self.say(f"holding: {self.intake.hold_cause}")
            self._put_plan(static_plan(self.cell.get()[0].sample(self.mono())[0], self.mono()))
        goal = self.goal_intake.poll()
        if goal is not None:
            self.goal_enu_m = np.asarray(goal.p_room_m, dtype=np.float64)
            self.goal_changed = True
            self.reached_goal = False
            self.say(f"goal from zenoh {list(goal.p_room_m)}")
        self._drain_logs()
        self._match_tracking()
        if self._fault is not None and self._fault.part in CORE_PARTS:
            return  # (the main thread replaces the core)
        if core.in_flight:
            return
        self._report_late_plans(core)
        now = self.mono()
        if self.anchor_mono_s is None:
            if self._pending:
                anchor = self._pending[0][1]  # the first pose: core time 0, as in lockstep
            elif self._start_request:
                anchor = now
            else:
                return
            core.reset(self.start_enu_m, anchor)
            self.anchor_mono_s = anchor
            self._log_core_clock(anchor)
        anchor = self.anchor_mono_s
        # grid points SETTLE_S in the past: every pose stamped before them has arrived (transit
        # is a few ms), so the core sees the same sequence as in lockstep
        k_to = math.floor((now - SETTLE_S - anchor) / GRID_DT_S + 1e-9)
        if k_to < 0:  # not yet (or a pose stamped ahead of this clock): wait until it is due
            return
        delay_s = float(getattr(self.cfg.scenario, "robot_start_delay_s", 0.0))
        start_at = None
        if self._start_on_pose and self._first_pose_after_ready_mono_s is not None:
            start_at = self._first_pose_after_ready_mono_s + delay_s
        elif self._start_request:
            start_at = now
        if start_at is not None and not self.mission_active:
            with self._mission_lock:
                self._start_on_pose = self._start_request = False
                self._goal_at_mono_s = start_at
                self.mission_start_mono_s = start_at
                self.mission_active = True
        send_goal, goal_at = None, now
        if self.mission_active and (self.goal_changed or not self._goal_sent):
            send_goal = self.goal_enu_m.copy()
            goal_at = now if self._goal_sent else self._goal_at_mono_s
            self.goal_changed = False
            self._goal_sent = True
        # core time to the microsecond: a wall-clock stamp near 1.8e9 s carries ~0.2 us of
        # rounding, which would otherwise decide whether a belief tick at the same instant runs
        # before or after the sample (the evaluation's walk times are exact)
        poses = [
            (pid, round(t - anchor, 6), x, y, tw, rx) for pid, t, x, y, tw, rx in self._pending
        ]
        self._pending = []
        track: list[TrackItem] = [
            (round(t - anchor, 6), p, r) for t, p, r in self._track_pending if t >= anchor
        ]
        self._track_pending = []
        core.tick(k_to, poses, send_goal, goal_at - anchor, track)

    def _log_core_clock(self, anchor_mono_s: float) -> None:
        """The flight log's ``/core_clock``: the wall time of core time 0 and the pose that set
        it (none: the mission start).  It is the first pose handed to the pipeline, which need
        not be the first pose logged: an id seen once and forgotten before it became a person
        (``ValidatorSettings.unconfirmed_forget_after_s``) never reaches the core."""
        if self.log is None:
            return
        first = self._pending[0] if self._pending else None
        t0_wall_s = anchor_mono_s + self.wall_minus_mono_s if first is None else first[4]
        rec = {"t0": t0_wall_s, "id": None if first is None else first[0]}
        try:
            self.log.log("/core_clock", rec, int(round(t0_wall_s * 1e9)))
        except Exception as exc:  # noqa: BLE001 - the supervisor sees a failing log writer
            self.core_last_error = f"log /core_clock: {exc}"

    def _report_late_plans(self, core: CoreProcess) -> None:
        """Core loop: late plans the streamer discarded are said, and the core carries on from
        the plan actually flown (it replans at its next grid point)."""
        if not self._late or self.anchor_mono_s is None:
            return
        while self._late:
            now_s, late_s, excess_m, plan_id = self._late.popleft()
            self.late_plans_discarded += 1
            self.say(f"discarded late plan {plan_id}: it came in {late_s:.2f} s after its start, "
                     f"{excess_m:.3f} m beyond where the reference could be by now "
                     f"({self.cfg.scenario.robot_speed_mps:g} m/s per axis); flying on the "
                     "current plan, replanning from it")  # fmt: skip
        flown = self._flown[0]
        core.adopt(replace(flown, times_s=flown.times_s - self.anchor_mono_s))

    def _match_tracking(self) -> None:
        """Core loop, every pass: the telemetry samples since the last pass paired with the
        reference streamed at their time (:class:`companion.tracking.TrackingMatcher`), kept
        (monotonic time) for the next tick; none kept while there is no core time yet."""
        for _ in range(len(self._ref_q)):
            t_s, pos, tracked = self._ref_q.popleft()
            try:
                self.matcher.history.append(t_s, pos, tracked)
            except ValueError:  # a non-finite setpoint (never sent: the streamer refuses it)
                self.matcher.refused["nonfinite"] += 1
        out = self._track_pending if self.anchor_mono_s is not None else []
        for _ in range(len(self._track_q)):
            rx_s, msg = self._track_q.popleft()
            try:
                p_enu, _ = local_position_enu(msg)
                boot_ms = int(msg.time_boot_ms)
            except (TypeError, ValueError, OverflowError):
                self.matcher.refused["bad_stamp"] += 1
                continue
            smp = self.matcher.match(boot_ms, rx_s, p_enu)
            if smp is None:
                continue
            p, r = smp.pos_enu_m, smp.ref_enu_m
            out.append((smp.t_s, (float(p[0]), float(p[1]), float(p[2])),
                        (float(r[0]), float(r[1]), float(r[2]))))  # fmt: skip
        self._track_pending = out[-500:]  # (10 s: a core that stopped answering)

    def _on_tracking(self, tr: dict[str, Any]) -> None:
        """Core loop: the core's tracking state; say when the guarantee is lost, the box widens
        or the core lands."""
        if not tr:
            return
        prev = self.tracking
        self.tracking = tr
        np.maximum(self.max_observed_error_m, tr["max_observed_error_m"],
                   out=self.max_observed_error_m)  # fmt: skip
        self.effective_bound_m = np.asarray(tr["effective_bound_m"], dtype=np.float64)
        err = np.round(self.max_observed_error_m, 3).tolist()
        if not tr["guarantee_holds"] and self.guarantee_holds:
            self.guarantee_holds = False
            self.say(f"guarantee lost: tracking error {err} m beyond the calibrated bound "
                     f"{np.round(self.bound_m, 3).tolist()} m (+{TRACKING_TOL_M:g} m): the "
                     "disturbance exceeds the calibration")  # fmt: skip
        if tr["widenings"] > prev.get("widenings", 0):
            self.say(f"widened the planner's box to {np.round(self.effective_bound_m, 3).tolist()}"
                     f" m (largest error {err} m)")  # fmt: skip
        if tr["landing"] and not self._tracking_landing:
            self._tracking_landing = True
            self.say(f"landing: the tracking error {err} m is too large to plan round (or the "
                     "wider box does not fit the room)")  # fmt: skip

    def _on_result(self, res: TickResult) -> None:
        self._on_tracking(res.tracking)
        for _, text in res.notes:  # the core's reasons at the edges of its model
            self.say(text)
        for k, v in res.verdicts.items():
            self.verdicts[k] = self.verdicts.get(k, 0) + v
        if res.replanned and res.plan is not None:
            with self._mission_lock:
                if self.mission_active:
                    meta = _PlanMeta(next(self._plan_ids), res.newest_pose_t_wall_s,
                                     res.newest_pose_rx_wall_s, time.time(),
                                     from_core=True)  # fmt: skip
                    self.cell.put(res.plan, meta)
            self.last_status = res.status
            self.places_m = merge_places(
                [*self.places_m, *res.status.get("places_m", [])],
                self.pipeline_settings.predictor.standing_goal_radius_m,
            ).tolist()
            self._publish_plan(res)
        if not res.reached_goal_ref:
            self._ref_at_goal_since_s = None
        elif self._ref_at_goal_since_s is None:
            self._ref_at_goal_since_s = res.now_s
        if self.mission_active and not self.reached_goal and res.reached_goal_ref:
            st = self.telemetry.state()
            if st.pos_enu_m is not None and (
                np.linalg.norm(st.pos_enu_m - self.goal_enu_m) <= ARRIVE_TOL_M
                or self._arrived_in_wind(st.pos_enu_m, res.now_s)
            ):
                self.reached_goal = True
                if self.mission_start_mono_s is not None:
                    self.travel_time_s = res.now_s - self.mission_start_mono_s

    def _arrived_in_wind(self, pos_enu_m: NDArray[np.float64], now_s: float) -> bool:
        """In wind the vehicle sits off its reference, up to E by the certificate (the worst
        case within the calibration does): the reference on the goal for TAKEOFF_SETTLE_S and the
        vehicle within the planner's box (+ the tracking tolerance) of it is arrived."""
        since = self._ref_at_goal_since_s
        if since is None or now_s - since < TAKEOFF_SETTLE_S:
            return False
        box = self.effective_bound_m if self.effective_bound_m is not None else self.bound_m
        return bool(np.all(np.abs(pos_enu_m - self.goal_enu_m) <= box + TRACKING_TOL_M))

    def _poll_poses(self) -> None:
        """The poses the intake accepted since the last pass, each with its arrival time."""
        for pose in self.intake.poll():
            self._on_pose(pose.person_id, pose.t_s, pose.xy_m, pose.rx_s)

    def _publish(self, what: str, obj: dict[str, Any]) -> None:
        try:
            payload = json.dumps(_plain(obj), separators=(",", ":"), allow_nan=False).encode()
            self.publisher.put(state_key(self.cfg.drone_id, what), payload)
        except Exception as exc:  # noqa: BLE001 - a transport hiccup must not stop the loop
            self.core_last_error = f"publish {what}: {exc}"

    def _publish_ros2(self, what: str, send: Callable[[], None]) -> None:
        """Send a ROS 2 copy (``[zenoh.ros2]`` plan_key / pose_key) if configured."""
        if not self.ros2_out.enabled:
            return
        try:
            send()
        except Exception as exc:  # noqa: BLE001 - a transport hiccup must not stop the loop
            self.core_last_error = f"publish ros2 {what}: {exc}"

    def _publish_plan(self, res: TickResult) -> None:
        plan = res.plan
        assert plan is not None
        off = self.wall_minus_mono_s
        step = max(1, len(plan.times_s) // 40)
        plan_obj = {
            "t0": res.now_s + off,
            "kind": plan.kind,
            "fallback": plan.fallback,
            "max_marginal": plan.max_marginal,
            "reached_goal": plan.reached_goal,
            "t": [round(float(t) + off, 3) for t in plan.times_s[::step]],
            "p": np.round(plan.positions_enu_m[::step], 3).tolist(),
        }
        belief = {"t": res.now_s + off, "people": res.status.get("people", {})}
        forecast = dict(res.forecast)
        if forecast:
            forecast["t0"] = forecast["t0"] + off
        self._publish("plan", plan_obj)
        self._publish_ros2("plan", lambda: self.ros2_out.plan(plan_obj["t0"], plan_obj["t"],
                                                              plan_obj["p"]))  # fmt: skip
        self._publish("belief", belief)
        self._publish("forecast", forecast)
        t_ns = time.time_ns()
        self._log("/plan", plan_obj, t_ns)
        self._log("/belief", belief, t_ns)
        self._log("/forecast", forecast, t_ns)
        if self.fox is not None:
            self._fox_publish(res, plan_obj, belief, t_ns)

    def _fox_publish(
        self, res: TickResult, plan_obj: dict[str, Any], belief: dict[str, Any], t_ns: int
    ) -> None:
        try:
            self.fox.log("/plan", plan_obj, t_ns)
            self.fox.log("/belief", belief, t_ns)
            f = res.forecast
            if res.peak_grid is not None and f:
                self.fox.log_forecast(res.peak_grid, f["x0_m"], f["y0_m"], f["cell_m"], t_ns)
            people = {pid: m.p_room_m for pid, m in self.intake.last_accepted.items()}
            st = self.telemetry.state()
            drone = None if st.pos_enu_m is None else st.pos_enu_m.tolist()
            self.fox.log_scene(people, drone, self.cfg.scenario.keep_out_side_m, t_ns)
        except Exception as exc:  # noqa: BLE001 - the live view is best effort
            self.core_last_error = f"foxglove: {exc}"

    def _state_obj(self) -> dict[str, Any]:
        st = self.telemetry.state()
        return {
            "t": time.time(),
            "phase": self.phase,
            "mode": None if st.mode is None else st.mode.value,
            "armed": st.armed,
            "landed": st.landed.name.lower(),
            "pos": None if st.pos_enu_m is None else np.round(st.pos_enu_m, 4).tolist(),
            "vel": None if st.vel_enu_mps is None else np.round(st.vel_enu_mps, 4).tolist(),
            "goal": self.goal_enu_m.tolist(),
            "reached_goal": self.reached_goal,
            "link_alive": self.heartbeat.alive,
            "poses": self.intake.counters(),
            "setpoints_sent": self.streamer.sent,
            "people": {
                pid: {"t": m.t_s, "seq": m.seq, "p": list(m.p_room_m)}
                for pid, m in list(self.intake.last_accepted.items())
            },
            "override": None if self.override is None else self.override.describe(),
            **self._tracking_obj(),
        }

    def _tracking_obj(self) -> dict[str, Any]:
        """The guarantee as observed from telemetry (state message, log, summary)."""
        eb = self.effective_bound_m
        if eb is None:
            eb = getattr(self, "bound_m", None)
        return {
            "guarantee_holds": self.guarantee_holds,
            "effective_bound_m": None if eb is None else np.round(eb, 4).tolist(),
            "max_observed_error_m": np.round(self.max_observed_error_m, 4).tolist(),
        }

    def _publish_state(self) -> None:
        obj = self._state_obj()
        self._publish("state", obj)
        if obj["pos"] is not None:
            self._publish_ros2("pose", lambda: self.ros2_out.pose(obj["t"], obj["pos"]))
        self._log("/state", _plain(obj))
        if self.fox is not None:
            try:
                self.fox.log("/telemetry", obj, time.time_ns())
            except Exception as exc:  # noqa: BLE001
                self.core_last_error = f"foxglove: {exc}"

    def _drain_logs(self) -> None:
        sps = list(self._sp_log)
        self._sp_log.clear()  # (a setpoint appended between these two lines is lost from the log)
        tels = list(self._tel_log)
        self._tel_log.clear()
        if self.log is None:
            return
        for t_ns, pos, vel, pid in sps:
            self._log("/setpoint", {"p": pos, "v": vel, "plan": pid}, t_ns)
        for t_ns, msg in tels:
            p_enu, v_enu = local_position_enu(msg)
            obj = {"p": p_enu.tolist(), "v": v_enu.tolist(), "time_boot_ms": int(msg.time_boot_ms)}
            self._log("/telemetry", obj, t_ns)

    # ---------------------------------------------------------------- waits (main thread)
    def _check(self) -> None:
        if self.stop_event.is_set():
            raise Stop()
        if self._overridden.is_set():
            raise Overridden()
        if self._link_lost.is_set():
            raise LinkLost()
        if self._fault is not None:
            raise PartFailed(self._fault)

    def _wait(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = self.mono() + timeout_s
        while not cond():
            self._check()
            if self.mono() > deadline:
                raise TimeoutError(f"{what} within {timeout_s:g} s")
            time.sleep(0.02)

    def _put_plan(self, plan: Plan, mission_active: bool = False) -> None:
        """Main thread: stop the mission's plans reaching the cell, then put this one."""
        with self._mission_lock:
            self._start_on_pose = self._start_request = False
            self.mission_active = mission_active
            self.cell.put(plan, _PlanMeta(next(self._plan_ids), None, None, time.time()))

    def _hold_here(self, kind: str = "hold") -> NDArray[np.float64]:
        st = self.telemetry.state()
        assert st.pos_enu_m is not None
        pos = st.pos_enu_m.copy()
        self._put_plan(static_plan(pos, self.mono(), kind))
        return pos

    # ---------------------------------------------------------------- the mission
    def run(self) -> int:
        """The whole flight; returns the exit status (0 clean, 1 on a failure to start)."""
        code = 0
        self.supervisor.start()
        try:
            self._connect()
            self._fly()
        except Stop:
            self.say("stop requested")
        except (TimeoutError, CommandError, RuntimeError) as exc:
            self.say(f"error: {exc}")
            code = 1
        except LinkLost:  # only while starting: _fly recovers from it later
            self.say("error: autopilot heartbeat lost while starting")
            code = 1
        except Overridden:
            code = self._after_override()
        except PartFailed as exc:  # (one the main thread could not recover from)
            self.say(f"error: {exc}")
            code = 1
        finally:
            self._shutdown()
        return code

    def _connect(self) -> None:
        cfg = self.cfg
        self._set_phase("waiting_autopilot")
        if cfg.mavlink.sign_key is not None:
            self.say(f"MAVLink 2 signing on (key {cfg.mavlink.signing_key_file})")
        else:
            self.say("warning: MAVLink unsigned: any process that reaches the link can command "
                     "the vehicle")  # fmt: skip
        deadline = self.mono() + cfg.mavlink.autopilot_timeout_s
        while True:
            try:
                info = self.heartbeat.wait_autopilot(0.1)
                break
            except TimeoutError:
                if self.stop_event.is_set():
                    raise Stop() from None
                if self.mono() > deadline:
                    raise TimeoutError(
                        f"no autopilot heartbeat on {cfg.mavlink.url} within "
                        f"{cfg.mavlink.autopilot_timeout_s:g} s{self._signing_hint()}"
                    ) from None
        self.kind = info.kind if info.kind is not AutopilotKind.OTHER else AutopilotKind.PX4
        self.action = Action(self.link, self.kind, watch=self.authority)
        self.say(f"autopilot {info.kind.value} system {info.system_id}")
        self._check_certificate()
        self._link_lost.clear()
        self._request_streams()
        here = self.telemetry.state().pos_enu_m
        assert here is not None
        start = np.array([here[0], here[1], self.cfg.takeoff_alt_m])
        if not self.cfg.flight.takeoff:
            start = here.copy()
        airborne = self._airborne()
        if airborne:  # a restarted daemon: take over in hold from where it flies
            start = here.copy()
            self.say(f"vehicle already flying at {np.round(here, 2).tolist()} (armed, in the "
                     "air): taking over in hold; no arming, no takeoff")  # fmt: skip
        sc_start = np.asarray(self.cfg.scenario.robot_start_m)
        if np.linalg.norm(start[:2] - sc_start[:2]) > 0.3:
            self.say(f"note: vehicle at {np.round(here, 2).tolist()}, scenario start "
                     f"{sc_start.tolist()}: flying from where the vehicle is")  # fmt: skip
        self.start_enu_m = start
        if airborne:
            self._take_over_in_hold()  # raises if the vehicle is already landing
        self._start_core(start)
        if not airborne:
            self._hold_here()
            self._streaming_enabled = True

    def _request_streams(self) -> None:
        """Ask for the telemetry read here until it comes (ArduPilot streams only what is asked
        for, and positions only once its EKF has one: companion/mavlink/streams.py)."""
        timeout_s = self.cfg.mavlink.autopilot_timeout_s
        req = StreamRequester(self.link, companion_streams(self.cfg.mavlink.telemetry_rate_hz))
        try:
            took_s = wait_streams(req, timeout_s, self._check)
        finally:
            req.close()
        if took_s > 2.0:
            self.say(f"first LOCAL_POSITION_NED after {took_s:.1f} s")
        self._wait(lambda: self.telemetry.state().pos_enu_m is not None, 1.0,
                   "no finite LOCAL_POSITION_NED")  # fmt: skip

    def _check_certificate(self) -> None:
        """Refuse (CertificateMismatch, a RuntimeError: exit 1) a vehicle flying another
        tracking certificate than the one the planner uses (companion/certificate.py)."""
        from calibration.artifact import SHIPPED_PATH, load_certificate

        params = Params(self.link)
        self.say(check_vehicle_certificate(params.read, load_certificate(), SHIPPED_PATH.name))

    def _take_over_in_hold(self) -> None:
        """A restarted daemon and a flying vehicle (its offboard-loss failsafe holding): stream
        a hold at where it is and switch to offboard *before* the core's slow start (seconds),
        because the autopilot's clock towards its failsafe landing is running.  A vehicle already
        landing (the failsafe acted) is left to land: refused with a clear error."""
        st = self.telemetry.state()
        if st.mode is FlightMode.LAND:
            raise RuntimeError("the vehicle is landing (its failsafe acted): not taking over")
        self._hold_here()
        self._streaming_enabled = True
        assert self.action is not None
        self._wait(lambda: self.streamer.streaming_for_s() >= 1.0, 5.0,
                   "setpoints did not stream for 1 s")  # fmt: skip
        self.action.start_offboard()
        self.say("took over in offboard, holding")

    def _airborne(self) -> bool:
        """Armed and in the air (EXTENDED_SYS_STATE, or above 0.2 m when it is not sent)."""
        st = self.telemetry.state()
        return st.armed and (
            st.landed is LandedState.IN_AIR or (st.pos_enu_m is not None and st.pos_enu_m[2] > 0.2)
        )

    def _signing_hint(self) -> str:
        """Why no autopilot was heard, if signing explains it (docs/signing.md)."""
        n = self.link.bad_signature
        if not n:
            return ""
        if self.cfg.mavlink.sign_key is None:  # pragma: no cover - only signed links refuse
            return ""
        return (f": {n} frames were dropped for a missing or wrong signature (signing key "
                f"{self.cfg.mavlink.signing_key_file}: is it the vehicle's key, and does the "
                "vehicle sign?)")  # fmt: skip

    def _fly(self) -> None:
        while True:
            try:
                self._mission()
                return
            except LinkLost:
                pass
            except PartFailed as exc:
                self._recover_part(exc.fault)  # a restart (the mission again), else it lands
                continue
            while True:  # until the mission can go on (or a stop); every loss is recovered
                self._recover()
                if self.cfg.failsafe.resume_offboard_after_regain and self._airborne():
                    # docs/crash-restart.md: the same vehicle, still in the air (its failsafe
                    # holds): a fresh core from where it is, the same goal, the mission again
                    self._set_phase("resuming")
                    self._restart_core_here()
                    break
                self._set_phase("hold")
                self.say("holding after link loss; Ctrl-C/SIGTERM lands and exits")
                try:
                    self._wait_for_stop()
                except LinkLost:
                    continue

    def _wait_for_stop(self) -> None:
        """Main thread, nothing left to do (hold, at the goal, landed): wait for Ctrl-C/SIGTERM
        (raises Stop), but a lost heartbeat raises LinkLost so that it is recovered: a plain
        ``stop_event.wait()`` here left the streamer paused for good after a link blip (found by
        the soak, docs/bench.md)."""
        while not self.stop_event.wait(0.1):
            if self._overridden.is_set():
                raise Overridden()
            if self._link_lost.is_set():
                raise LinkLost()
            if self._fault is not None:
                raise PartFailed(self._fault)
        raise Stop()

    def _recover_part(self, fault: Fault) -> None:
        """Main thread, holding (the supervisor put the hold): restart the failed part where
        that is safe - a fresh core process from the held reference, or the streamer (already
        replaced) - and go on with the mission from there; otherwise land (docs/daemon.md)."""
        self._set_phase("fault_hold")
        if fault.part not in RESTARTABLE or not self.cfg.failsafe.resume_offboard_after_regain:
            self._land()
            raise RuntimeError(f"{fault.part} failed ({fault.cause}): landed") from None
        # from the held reference in the air; on the ground from the takeoff's end, as at start
        here = self.reference_now() if self._airborne() else self.start_enu_m.copy()
        if fault.part in CORE_PARTS:
            self._replace_core(here)
        self.part_restarts[fault.part] = self.part_restarts.get(fault.part, 0) + 1
        self._restart_core_here(here)
        self._fault = None
        self.supervisor.clear()
        self.say(f"{fault.part} restarted; the mission goes on from {np.round(here, 3).tolist()} m")

    def _replace_core(self, start_enu_m: NDArray[np.float64]) -> None:
        """A fresh core process (its warm-up: seconds, the streamer holds meanwhile) and core loop
        thread; the old ones are stopped (killed if they do not answer)."""
        self._core_stop.set()
        if self._core_thread is not None:
            self._core_thread.join(timeout=2.0)
        old = self.core
        self.core = None
        if old is not None:
            old.kill()
        self._core_stop = threading.Event()
        self._start_core(start_enu_m)

    def _restart_core_here(self, here: NDArray[np.float64] | None = None) -> None:
        """Main thread, in hold: the core loop makes a fresh pipeline at the held position when
        the mission starts again (its old one followed its own plans while the vehicle held)."""
        if here is None:
            here = self.telemetry.state().pos_enu_m
        if here is None:
            raise RuntimeError("no vehicle position to restart the core from")
        with self._mission_lock:
            self.start_enu_m = here.copy()
            self._goal_sent = False
            self._first_pose_after_ready_mono_s = None
            self.reached_goal = False
            self.anchor_mono_s = None  # last: the core loop resets at the next pose or start

    def _recover(self) -> None:
        """Heartbeat lost: streaming is paused (by the callback).  Keep reconnecting (the link
        reopens on socket errors; heartbeats are awaited), then resume streaming in hold."""
        self._set_phase("link_lost")
        while not self._link_regained.wait(0.1):
            if self.stop_event.is_set():
                raise Stop()
        self._link_lost.clear()
        self._link_regained.clear()
        info = self.heartbeat.info
        sysid = None if info is None else info.system_id
        self.say(f"autopilot heartbeat regained (system {sysid})")
        # the autopilot may have restarted: hold where it says it is
        t_wait = self.mono() + 3.0
        before = self.telemetry.state().position_rx_s
        while self.mono() < t_wait:
            s = self.telemetry.state()
            if s.position_rx_s is not None and (before is None or s.position_rx_s > before):
                break
            time.sleep(0.02)
        self._hold_here()
        self.streamer.resume()
        assert self.action is not None
        try:
            self.action.hold()
        except CommandError as exc:
            self.say(f"hold after regain refused: {exc}")

    def _mission(self) -> None:
        cfg = self.cfg
        f = cfg.flight
        assert self.action is not None
        action = self.action
        st = self.telemetry.state()
        airborne = st.landed is LandedState.IN_AIR or (
            st.pos_enu_m is not None and st.pos_enu_m[2] > 0.2 and st.armed
        )
        if f.arm and not (st.armed and airborne):
            self._set_phase("arming")
            self._wait(lambda: self.streamer.streaming_for_s() >= 1.0, 5.0,
                       "setpoints did not stream for 1 s")  # fmt: skip
            action.start_offboard()
            action.arm()
            self._wait(lambda: self.telemetry.state().armed, 3.0, "vehicle did not arm")
        else:
            self._wait(lambda: self.streamer.streaming_for_s() >= 1.0, 5.0,
                       "setpoints did not stream for 1 s")  # fmt: skip
            action.start_offboard()
        if f.takeoff and not airborne:
            self._set_phase("takeoff")
            here = self.telemetry.state().pos_enu_m
            assert here is not None
            if self.kind is AutopilotKind.ARDUPILOT:
                here = self._guided_takeoff(cfg.takeoff_alt_m)  # GUIDED takes off on it
            ramp = ramp_plan(here, self.start_enu_m, cfg.scenario.robot_speed_mps, self.mono())
            self._put_plan(ramp)
            climb_s = ramp.duration_s + 10.0

            settled_at = float(ramp.times_s[-1]) + TAKEOFF_SETTLE_S

            def at_start() -> bool:
                p = self.telemetry.state().pos_enu_m
                if p is None:
                    return False
                if np.linalg.norm(p - self.start_enu_m) <= TAKEOFF_TOL_M:
                    return True
                # in wind the vehicle may sit off its reference, up to E by the certificate
                # (the worst case within the calibration does): once settled, within the
                # landing factor times E of the start is good enough; the mission's tracking
                # check (docs/daemon.md "Tracking") then widens or lands
                far = self.pipeline_settings.escape_land_factor * self.bound_m
                near = bool(np.all(np.abs(p - self.start_enu_m) <= far))
                return near and self.mono() >= settled_at

            self._wait(at_start, climb_s, "takeoff did not reach its altitude")
            off = self.telemetry.state().pos_enu_m
            if off is not None and np.linalg.norm(off - self.start_enu_m) > TAKEOFF_TOL_M:
                self.say(f"took off {np.round(off - self.start_enu_m, 3).tolist()} m off the start "
                         "(wind?)")  # fmt: skip
        self.ready_mono_s = self.mono()
        self._set_phase("ready")
        # the core loop starts the mission (so that the goal lands on the right grid point): at
        # the first pose from now on, or when asked to.  A mission taken over in the air (restart,
        # link regained) waits the same way: its fresh core must see the people as they are now
        if f.start_on == "first_pose":
            self._set_phase("waiting_person")
            self._start_on_pose = True
            deadline = self.mono() + f.wait_for_person_s
            while not self.mission_active and self.mono() < deadline:
                self._check()
                time.sleep(0.005)
            self._refuse_an_unseen_room()
        if not self.mission_active:
            self._start_on_pose = False
            self._start_request = True
        self._wait(lambda: self.mission_active, 10.0, "the mission did not start")
        self._set_phase("mission")
        self._wait(lambda: self.reached_goal or self._tracking_landing, 600.0, "goal not reached")
        if self._tracking_landing and not self.reached_goal:
            self._descend_then_land()
            if not f.exit_after_land:
                self._set_phase("landed")
                self._wait_for_stop()
            return
        self.say(f"goal reached after {self.travel_time_s:.2f} s")
        if f.hold_at_goal_s > 0:
            end = self.mono() + f.hold_at_goal_s
            self._wait(lambda: self.mono() >= end, f.hold_at_goal_s + 1.0, "hold at goal")
        if f.land:
            self._land()
            if not f.exit_after_land:
                self._set_phase("landed")
                self._wait_for_stop()
        else:
            self._set_phase("at_goal")
            self._wait_for_stop()  # (goals from Zenoh still fly: the core loop takes them)

    def _guided_takeoff(self, alt_m: float) -> NDArray[np.float64]:
        """ArduPilot: GUIDED climbs on MAV_CMD_NAV_TAKEOFF, but ignores position targets on the
        ground and leaves its climb for the first one it gets in the air (docs/ardupilot.md);
        so nothing is streamed from the command until the vehicle is within 0.15 m of
        ``alt_m``, then a hold where it is (returned), and the ramp to the start follows."""
        if self.action is None:
            raise RuntimeError("GUIDED takeoff before the autopilot was heard")
        self.streamer.pause()
        try:
            self.action.takeoff(alt_m)

            def high_enough() -> bool:
                p = self.telemetry.state().pos_enu_m
                return p is not None and p[2] >= alt_m - GUIDED_TAKEOFF_TOL_M

            self._wait(high_enough, GUIDED_TAKEOFF_TIMEOUT_S, "GUIDED takeoff did not climb")
        finally:
            here = self._hold_here()
            self.streamer.resume()
        return here

    def _refuse_an_unseen_room(self) -> None:
        """``start_on = "first_pose"`` and no pose of anyone accepted in ``wait_for_person_s``
        (> 0): the people tracker or its bridge may be down, and an unseen room is not an empty
        one, so the mission does not start: RuntimeError (exit status 1), and the shutdown lands
        where the vehicle waits.  ``wait_for_person_s = 0`` (or ``start_on = "ready"``) asks to
        fly without waiting for people, and does."""
        wait_s = self.cfg.flight.wait_for_person_s
        if self.mission_active or self.poses_seen > 0 or wait_s <= 0:
            return
        self._start_on_pose = False
        raise RuntimeError(
            f"no person seen in wait_for_person_s = {wait_s:g} s (is the mocap bridge "
            "publishing?): an unseen room is not an empty one; not starting the mission, landing "
            '(start_on = "ready" or wait_for_person_s = 0 flies without waiting for people)'
        )

    def _descend_then_land(self) -> None:
        """The core lands (wind beyond the bound, ``Pipeline.land``): its plans descend round
        people to just above the floor; stream them until the reference is low (or has stopped
        for 1 s), then the autopilot's landing."""
        self._set_phase("wind_descent")
        box = self.effective_bound_m if self.effective_bound_m is not None else self.bound_m
        z_low = self.cfg.scenario.room.z_min_m + float(box[2])
        deadline = self.mono() + 60.0
        still_since, last = self.mono(), None
        while self.mono() < deadline:
            self._check()
            ref = self.cell.get()[0].sample(self.mono())[0]
            if ref[2] <= z_low + 0.05:
                break
            if last is None or np.linalg.norm(ref - last) > 1e-3:
                still_since, last = self.mono(), ref
            elif self.mono() - still_since > 1.0 and ref[2] <= self.start_enu_m[2] - 0.2:
                break
            time.sleep(0.05)
        self._land()

    def _land(self) -> None:
        assert self.action is not None
        self._set_phase("landing")
        self._hold_here("land")
        try:
            self.action.land()
        except CommandError as exc:
            self.say(f"land refused: {exc}")
            if self._link_lost.is_set() and not self.stop_event.is_set():
                raise LinkLost() from None
            return
        deadline = self.mono() + 30.0
        while self.mono() < deadline and not self.abort_event.is_set():
            s = self.telemetry.state()
            if s.landed is LandedState.ON_GROUND and (s.pos_enu_m is None or s.pos_enu_m[2] < 0.1):
                break
            if self._overridden.is_set():
                raise Overridden()
            if self._link_lost.is_set():
                self.say("link lost while landing (the autopilot's own failsafe lands it)")
                if not self.stop_event.is_set():
                    raise LinkLost()
                return
            time.sleep(0.05)
        self._set_phase("landed")
        self.streamer.pause()
        try:
            self.action.disarm()
        except CommandError:
            pass  # PX4 disarms by itself after landing
        self.authority.forget()  # on the ground, done: what others do now is theirs

    def _after_override(self) -> int:
        """Main thread: a change the daemon did not command.  Stop the mission (no more plans,
        no more setpoints), say so, and leave the vehicle to whoever took it: never arm, take off,
        switch to offboard or land on our own again.  Waits for Ctrl-C/SIGTERM; exit status 1."""
        with self._mission_lock:
            self._start_on_pose = self._start_request = False
            self.mission_active = False
        self.streamer.pause()
        self._set_phase("overridden")
        text = self.override.describe() if self.override is not None else "overridden"
        self.say(f"{text}: mission stopped; the companion will not arm, take off or take control "
                 "again by itself (Ctrl-C/SIGTERM exits)")  # fmt: skip
        self.stop_event.wait()
        return 1

    def _save_places(self) -> None:
        """Keep the places people stood at for the next flight (``[places] file``)."""
        f = self.cfg.places_file
        if f is None:
            return
        try:
            save_places(f, self.places_m, self.cfg.scenario.room)
            self.say(f"places: {len(self.places_m)} kept in {f}")
        except (OSError, InputError) as exc:
            self.say(f"places: could not keep them in {f}: {exc}")

    def _shutdown(self) -> None:
        """Land if flying (Ctrl-C / SIGTERM / error), then close everything and print a summary."""
        try:
            st = self.telemetry.state()
            flying = st.armed and st.landed is not LandedState.ON_GROUND
            if (
                flying
                and self.heartbeat.alive
                and self.action is not None
                and self.phase not in ("landed", "overridden")
            ):
                self._land()
        except Exception as exc:  # noqa: BLE001 - shutting down regardless
            self.say(f"landing on shutdown failed: {exc}")
        self._core_stop.set()
        self.supervisor.close()
        if self._core_thread is not None:
            self._core_thread.join(timeout=5.0)
        self.streamer.close()
        core_summary = self.core.summary() if self.core is not None else {}
        if self.core is not None:
            self.core.close()
        self._save_places()
        summary = self.summary()
        summary.update(core_summary)
        self.say("summary " + json.dumps(_plain(summary), sort_keys=True))
        self._log("/summary", summary)
        for close in (self.streamer.close, self.heartbeat.close, self.telemetry.close,
                      self.link.close, self.intake.close, self.goal_intake.close,
                      self.publisher.close, self.ros2_publisher.close,
                      self.session.close):  # fmt: skip
            try:
                close()
            except Exception:  # noqa: BLE001,S110 - best effort on the way out
                pass
        if self.fox is not None:
            try:
                self.fox.close()
            except Exception:  # noqa: BLE001,S110
                pass
        if self.log is not None:
            try:
                self.log.close()
            except OSError as exc:
                self.say(f"the flight log could not be finished: {exc}")

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "phase": self.phase,
            "reached_goal": self.reached_goal,
            "travel_time_s": self.travel_time_s,
            "setpoint_gaps": self.streamer.gaps.summary(),
            "setpoints_sent": self.streamer.sent,
            "poses": self.intake.counters(),
            "goals_dropped": dict(self.goal_intake.dropped),
            "latency": self.latency.summary(),
            "heartbeat_losses": self.heartbeat.watch.losses,
            "core_errors": self.core_errors,
            "faults": [f"{f.part}: {f.cause}" for f in self.supervisor.faults[-10:]],
            "part_restarts": dict(self.part_restarts),
            "late_plans_discarded": self.late_plans_discarded,
            "core_last_error": self.core_last_error,
            "wall_minus_mono_s": self.wall_minus_mono_s,
            "core_process_errors": [] if self.core is None else self.core.errors[-3:],
            "tracking": {
                **self._tracking_obj(),
                "tolerance_m": TRACKING_TOL_M,
                "matched": self.matcher.matched,
                "refused": dict(self.matcher.refused),
                **{k: self.tracking.get(k, 0) for k in TRACKING_COUNTS},
            },
        }
        out["mavlink_refused"] = dict(self.link.peer.refused)  # not the autopilot's (peer.py)
        out["override"] = None if self.override is None else self.override.describe()
        if self.cfg.mavlink.sign_key is not None:
            out["signing"] = {"bad_signature": self.link.bad_signature,
                              **self.link.signing_refused}  # fmt: skip
        return out


def _pipeline_settings(cfg: DaemonConfig) -> PipelineSettings:
    """The same settings ``tools.evaluate.run_one`` derives from a scenario (so both paths agree),
    plus the daemon's failsafe and pipeline tables."""
    sc = cfg.scenario
    base = PipelineSettings.preset(cfg.preset)
    return replace(
        base,
        method=cfg.method,
        replan_period_s=cfg.replan_period_s,
        lost_speed_mps=cfg.failsafe.lost_speed_mps,
        escape_tol_m=TRACKING_TOL_M,  # measured, not simulated: docs/daemon.md "Tracking"
        plan_ahead_s=PLAN_AHEAD_S,  # a plan in by then takes over where the reference is
        tracker=replace(TrackerSettings(), lost_after_s=cfg.failsafe.person_lost_after_s),
        planner=base.planner.for_scenario(sc),
    )


def _plain(obj: Any) -> Any:
    """JSON-able: numpy -> lists/floats, non-finite floats -> None."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return _plain(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


__all__ = ["Daemon", "LatencyStats", "PlanCell", "ramp_plan", "state_key"]
