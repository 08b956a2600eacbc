"""How fast the SITL simulates: simulated seconds per wall second, lockstep (dynamics + control).

``lockstep_speed()`` flies the in-process ``SimVehicle`` (no sockets) along a random, speed-limited
reference for ``sim_s`` simulated seconds and times it; ``wary bench`` calls it.  Reported: wall
time and process CPU time (the machine may be shared, so CPU time is the steadier number), the
ratios, and the tracking numbers of the run so a fast-but-wrong run shows.

    .venv/bin/python -m sitl.bench
"""

from __future__ import annotations

import json
import os
import random
import statistics
import time
from typing import Any

from sitl.disturbance import make_disturbance
from sitl.factory import load_vehicle_and_certificate
from sitl.vehicle import SimVehicle


def random_reference_run(
    sim: SimVehicle, duration_s: float, speed_mps: float, seed: int, hold_s: tuple[float, float]
) -> None:
    """Drive ``sim`` with a reference that changes velocity (each axis +-speed or 0) at random
    times ``hold_s`` apart: speed-limited, as the planner's references are."""
    rng = random.Random(seed)
    t = sim.t_s
    end = t + duration_s
    while t < end:
        vel = [rng.choice((-speed_mps, 0.0, speed_mps)) for _ in range(3)]
        sim.set_reference(sim.reference_enu_m, vel)
        t = min(end, t + rng.uniform(*hold_s))
        sim.advance_to(t)


def lockstep_speed(
    sim_s: float = 20.0,
    disturbance: str = "worst",
    physics_hz: float = 400.0,
    control_hz: float = 100.0,
    seed: int = 0,
    vehicle: str | None = None,
    calibration: str | None = None,
    repeats: int = 3,
) -> dict[str, Any]:
    """Simulated seconds per wall (and CPU) second of ``SimVehicle`` in lockstep.

    The same ``sim_s`` flight is timed ``repeats`` times; the median wall and CPU times are
    reported (the machine may be shared).
    """
    params, cert = load_vehicle_and_certificate(vehicle, calibration)
    walls, cpus = [], []
    for _ in range(max(1, int(repeats))):
        sim = SimVehicle(
            params,
            cert,
            make_disturbance(disturbance, params),
            seed=seed,
            physics_hz=physics_hz,
            control_hz=control_hz,
            ground_z_m=None,
        )
        sim.reset((0.0, 0.0, 1.0))
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        random_reference_run(sim, sim_s, params.planner_speed_mps, seed, (0.2, 2.0))
        cpus.append(time.process_time() - cpu0)
        walls.append(time.perf_counter() - wall0)
    wall = statistics.median(walls)
    cpu = statistics.median(cpus)
    simulated = sim.t_s
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {
        "what": "sitl.SimVehicle lockstep: dynamics (RK4) + FaSTrack controller + disturbance",
        "disturbance": disturbance,
        "physics_hz": physics_hz,
        "control_hz": control_hz,
        "sim_s": simulated,
        "wall_s": wall,
        "cpu_s": cpu,
        "sim_s_per_wall_s": simulated / wall if wall > 0 else float("inf"),
        "sim_s_per_cpu_s": simulated / cpu if cpu > 0 else float("inf"),
        "max_tracking_error_m": [float(x) for x in sim.max_tracking_error_m],
        "bound_m": [float(x) for x in sim.bound_m],
        "bound_violations": sim.bound_violations,
        "repeats": len(walls),
        "load_average_1min": load,
    }


def main() -> int:
    for dist in ("none", "worst"):
        print(json.dumps(lockstep_speed(disturbance=dist)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
