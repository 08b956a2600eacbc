"""Compute a vehicle's tracking certificate: exact bound, sampled-control bound, grid cross-check.

Pure computation (no I/O); time is measured by the caller.  Per distinct axis system (x and y
share one):

1. the exact continuous-time bound by the barrier construction with bisection (``barrier.py``),
   checked against the closed form;
2. the sampled-data bound for the controller held for ``control_period_s`` (``controller.py``,
   ``sampled_bound``), which is what ``bound_m`` reports;
3. optionally the grid HJI solver (``hji.py``) on an N x N grid: value and gradient tables for the
   artifact, the grid's bound and its residual (the general path and the cross-check).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from calibration.artifact import SYSTEM_OF_AXIS, TrackingCertificate
from calibration.barrier import exact_bound
from calibration.controller import AxisController, sampled_bound
from calibration.errors import CalibrationError
from calibration.vehicle import AxisSystem, VehicleParams

#: Relative margin added to the bisected sampled-data bound (the feasibility check is on samples).
SAMPLED_MARGIN = 1e-4
DEFAULT_CONTROL_PERIOD_S = 0.01
DEFAULT_RESOLUTION = 101

Progress = Callable[[str, float], None]  # (stage description, overall fraction done)


def compute_certificate(
    vehicle: VehicleParams,
    *,
    resolution: int = DEFAULT_RESOLUTION,
    control_period_s: float = DEFAULT_CONTROL_PERIOD_S,
    progress: Progress | None = None,
) -> TrackingCertificate:
    """The certificate for ``vehicle``; ``resolution`` 0 skips the grid solver."""
    if not 0.0 < control_period_s <= 0.1:
        raise CalibrationError(f"control period {control_period_s} s: must be in (0, 0.1] s")
    if resolution != 0 and not 41 <= resolution <= 1601:
        raise CalibrationError(f"resolution {resolution}: must be 0 (no grid) or in [41, 1601]")
    systems = vehicle.axis_systems()
    distinct: dict[str, AxisSystem] = {}
    for name, sys in zip(SYSTEM_OF_AXIS, systems, strict=True):
        distinct.setdefault(name, sys)
    exact: dict[str, float] = {}
    sampled: dict[str, float] = {}
    grid: dict[str, float] = {}
    residual = 0.0
    tables: dict[str, np.ndarray] = {}
    info: dict[str, object] = {"barrier_iterations": {}, "grid": {}}
    for index, (name, sys) in enumerate(distinct.items()):
        res = exact_bound(sys)
        exact[name] = res.bound_m
        info["barrier_iterations"][name] = res.iterations  # type: ignore[index]
        l_s = sampled_bound(
            sys.w_max_mps,
            sys.da_max_mps2,
            sys.accel_pos_max_mps2,
            sys.accel_neg_max_mps2,
            control_period_s,
            lower_m=res.bound_m,
        )
        sampled[name] = l_s * (1.0 + SAMPLED_MARGIN)
        grid[name] = float("nan")
        if resolution:
            from calibration.hji import solve_axis

            def stage(frac: float, _n: str = name, _i: int = index) -> None:
                if progress is not None:
                    progress(f"grid HJI {_n}", (_i + frac) / len(distinct))

            sol = solve_axis(sys, resolution, progress=stage)
            grid[name] = sol.bound_m
            residual = max(residual, sol.residual)
            tables.update(sol.tables(name))
            info["grid"][name] = sol.summary()  # type: ignore[index]
    ctrls = tuple(
        AxisController(
            s.w_max_mps,
            s.da_max_mps2,
            s.accel_pos_max_mps2,
            s.accel_neg_max_mps2,
            sampled[name],
            control_period_s,
        )
        for name, s in zip(SYSTEM_OF_AXIS, systems, strict=True)
    )
    return TrackingCertificate(
        vehicle=vehicle,
        bound_m=np.array([sampled[n] for n in SYSTEM_OF_AXIS]),
        closed_form_m=np.array([s.closed_form_bound_m() for s in systems]),
        continuous_bound_m=np.array([exact[n] for n in SYSTEM_OF_AXIS]),
        grid_bound_m=np.array([grid[n] for n in SYSTEM_OF_AXIS]),
        residual=residual if resolution else float("nan"),
        control_period_s=control_period_s,
        controllers=(ctrls[0], ctrls[1], ctrls[2]),
        tables=tables,
        info=info,
    )
