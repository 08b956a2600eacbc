"""Closed-loop lockstep evaluation: a replayed person, the pipeline core, the SITL's dynamics.

One run, as in the paper's study (Sec. VII): the recorded or generated walk is replayed (the
person does not react to the robot), the companion is ``companion.pipeline.Pipeline`` fed the
person's samples as they were recorded, and the robot is ``sitl.vehicle.SimVehicle`` (the paper's
6D near-hover dynamics with the FaSTrack controller at 100 Hz) in-process, no sockets.  Time is
simulated: the loop advances it by ``control_dt_s`` per iteration, so a 15 s flight takes a
fraction of that in wall time.  Computation time is measured (wall clock) but does not advance
simulated time.

Metrics (ground-plane distance between the person's true position and the robot's true one):
min_distance_m, travel_time_s (from the robot setting off, after the scenario's start delay, to
the first time it is within ``arrive_tol_m`` of its goal; with a disturbance, which may keep it
from ever settling that close, also when the reference is at the goal and the robot inside its
tracking-error box round it),
reached_goal, violations (control steps with the robot inside the keep-out square of side l round
the person), max_tracking_error_m (per axis), plans, fallbacks, timing percentiles.  Before the
loop ``companion.warmup.warm_up`` readies every kernel and stencil set, as the daemon does before
take-off, so the timing percentiles are in-flight ones.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from companion.errors import InputError
from companion.pipeline import Pipeline, PipelineSettings, parse_method
from companion.scenario import Scenario
from companion.warmup import warm_up
from tools.faults import FaultSettings, deliver_poses, plan_latency_s
from tools.walkio import Walk, drop_repeats


@dataclass(frozen=True)
class EvalSettings:
    control_dt_s: float = 0.02  # setpoint period (50 Hz, as the daemon streams)
    arrive_tol_m: float = 0.1
    extra_time_s: float = 25.0  # run at most this long after the walk ends
    max_time_s: float = 90.0
    disturbance: str = "none"
    seed: int = 0
    pipeline: PipelineSettings = field(default_factory=PipelineSettings)
    faults: FaultSettings = field(default_factory=FaultSettings)  # docs/faults.md
    # "model": the companion's own forecast; "oracle": her true future instead; "oracle:H": the
    # model plus her truth over the first H s (tools/oracle.py: evaluation floors, never flown)
    forecast: str = "model"

    def __post_init__(self) -> None:
        from tools.oracle import parse_forecast

        try:
            parse_forecast(self.forecast)
        except ValueError as exc:
            raise InputError(str(exc)) from None


def _truth(walk: Walk):  # type: ignore[no-untyped-def]
    w = drop_repeats(walk)
    t, xy = w.t_s - w.t_s[0], w.xy_m

    def at(ts: float) -> np.ndarray:
        return np.array([np.interp(ts, t, xy[:, 0]), np.interp(ts, t, xy[:, 1])])

    return at, float(t[-1])


def run_one(
    scenario: Scenario,
    walk: Walk,
    method: str,
    settings: EvalSettings | None = None,
    record: bool = False,
) -> dict[str, Any]:
    """One closed-loop flight; returns the metrics of ``wary eval`` (and the traces if record)."""
    from sitl.disturbance import make_disturbance
    from sitl.factory import load_vehicle_and_certificate
    from sitl.vehicle import SimVehicle

    es = settings or EvalSettings()
    parse_method(method)
    ps = replace(
        es.pipeline,
        method=method,
        planner=es.pipeline.planner.for_scenario(scenario),
    )
    params, cert = load_vehicle_and_certificate()
    sim = SimVehicle(params, cert, make_disturbance(es.disturbance, params), seed=es.seed)
    start = np.asarray(scenario.robot_start_m, dtype=np.float64)
    goal = np.asarray(scenario.robot_goal_m, dtype=np.float64)
    sim.reset(start)
    # a recorded walk that says when its own robot set off (the paper's study) is met as then
    delay_s = scenario.robot_start_delay_s + (walk.robot_start_s or 0.0)
    # before take-off, as the daemon's core: every kernel and stencil set this flight may need,
    # so that the timings below are in-flight ones (no compile or stencil build in them)
    warm = warm_up(ps, scenario.room, scenario.goals_m, cert.bound_m, start, goal)
    truth, walk_end_s = _truth(walk)
    from tools.oracle import OraclePipeline, parse_forecast

    oracle_s = parse_forecast(es.forecast)
    if oracle_s is not None:
        core: Pipeline = OraclePipeline(
            ps, scenario.room, scenario.goals_m, cert.bound_m, start, None, t0_s=0.0,
            truth=truth, horizon_s=None if math.isinf(oracle_s) else oracle_s,
        )  # fmt: skip
    else:
        core = Pipeline(ps, scenario.room, scenario.goals_m, cert.bound_m, start, None, t0_s=0.0)
    t_samples = walk.t_s - walk.t_s[0]
    xy_samples = walk.xy_m
    # after the recording ends the person stays where she stopped, and the tracker keeps seeing
    # her: continue the samples at the recording's rate with sub-millimetre sensor jitter
    rate_dt = float(np.median(np.diff(t_samples))) if len(t_samples) > 1 else 0.05
    rate_dt = min(max(rate_dt, 0.01), 0.1)
    t_after = np.arange(t_samples[-1] + rate_dt, es.max_time_s + rate_dt, rate_dt)
    jitter = np.random.default_rng(es.seed).normal(0.0, 3e-4, (t_after.size, 2))
    t_samples = np.concatenate([t_samples, t_after])
    xy_samples = np.concatenate([xy_samples, xy_samples[-1] + jitter])
    # faults in the loop (tools/faults.py): the stream as delivered, in arrival order
    fs = es.faults
    fault_rng = np.random.default_rng([es.seed, 7])
    delivered = deliver_poses(fs, t_samples, xy_samples, fault_rng)
    arrival_s, stamp_s, xy_samples = delivered.arrival_s, delivered.stamp_s, delivered.xy_m
    touchdown: float | None = None
    i_sample = 0
    t_end = min(es.max_time_s, max(walk_end_s, delay_s) + es.extra_time_s)
    half_l = 0.5 * scenario.keep_out_side_m
    bound_box_m = np.asarray(cert.bound_m, dtype=np.float64) + 1e-3
    disturbed = es.disturbance.strip().lower() != "none"
    n_steps = int(math.ceil(t_end / es.control_dt_s))
    min_d = math.inf
    violations = 0
    travel: float | None = None
    trace: dict[str, list[Any]] = {"t": [], "robot": [], "ref": [], "human": []}
    wall0 = time.perf_counter()
    for n in range(n_steps + 1):
        t = n * es.control_dt_s
        while i_sample < len(arrival_s) and arrival_s[i_sample] <= t + 1e-9:
            core.on_pose(walk.person_id, float(stamp_s[i_sample]), xy_samples[i_sample])
            i_sample += 1
        if core.goal_enu_m is None and t >= delay_s - 1e-9:
            core.set_goal(goal)  # the robot sets off (after the scenario's start delay)
        core.step(t, plan_latency_s(fs, fault_rng))
        ref_pos, ref_vel = core.setpoint(t, es.control_dt_s)
        sim.set_reference(ref_pos, ref_vel)
        if n > 0:
            sim.advance_to(t)
        robot = np.asarray(sim.position_enu_m)
        # telemetry: the measured position against the reference the vehicle was tracking
        core.observe_tracking(t, robot, sim.reference_enu_m)
        human = truth(t)
        d = robot[:2] - human
        min_d = min(min_d, float(np.hypot(d[0], d[1])))
        if abs(d[0]) < half_l and abs(d[1]) < half_l:
            violations += 1
        if record:
            trace["t"].append(t)
            trace["robot"].append(robot.tolist())
            trace["ref"].append(np.asarray(ref_pos).tolist())
            trace["human"].append(human.tolist())
        arrived = np.linalg.norm(robot - goal) <= es.arrive_tol_m or (
            # pushed by a disturbance the robot may never come within arrive_tol_m: then it has
            # arrived when the reference is at the goal and the robot inside its tracking box
            disturbed and core.reached_goal(t) and np.all(np.abs(robot - goal) <= bound_box_m)
        )
        if travel is None and arrived:
            travel = t - delay_s
            if t >= walk_end_s:
                break
        if travel is not None and t >= walk_end_s:
            break
        if core.landing_since_s is not None and sim.on_ground:
            touchdown = t  # landed: the flight is over (the autopilot disarms)
            break
    wall = time.perf_counter() - wall0
    out: dict[str, Any] = {
        "method": method,
        "min_distance_m": min_d,
        "travel_time_s": travel,
        "reached_goal": travel is not None,
        "violations": violations,
        "max_tracking_error_m": np.asarray(sim.max_tracking_error_m).tolist(),
        "bound_m": np.asarray(cert.bound_m).tolist(),
        "plans": core.plans,
        "fallbacks": core.fallbacks,
        "sim_s": t,
        "wall_s": wall,
        "realtime_factor": t / wall if wall > 0 else math.inf,
        "poses": dict(core.pose_results),
        # faults in the loop and the companion's reactions (docs/faults.md)
        "faults": fs.describe(),
        "poses_delivered": int(delivered.arrival_s.size),
        "poses_dropped": delivered.dropped,
        "poses_swapped": delivered.swapped,
        "reactions": dict(core.reactions),
        "guarantee_holds": core.guarantee_holds,
        "max_observed_error_m": core.max_observed_error_m.tolist(),
        "effective_bound_m": core.effective_bound_m.tolist(),
        "true_bound_violation_steps": int(sim.bound_violations),
        "landing_at_s": core.landing_since_s,
        "touchdown_s": touchdown,
        "warmup_s": warm.seconds,
        # what the core said at the edges of its model (a person lost, outside the room, faster
        # than the model, and back), the latest NOTES_KEPT
        "notes": [f"t = {t_s:.2f} s: {text}" for t_s, text in core.notes],
        "notes_total": core.notes_total,
    }
    out.update(core.timings.summary())
    if record:
        out["trace"] = trace
    return out
