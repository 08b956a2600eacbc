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

import multiprocessing
from collections.abc import Callable
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from typing import Any

import numpy as np

from calibration.artifact import SYSTEM_OF_AXIS, TrackingCertificate
from calibration.barrier import exact_bound
from calibration.controller import AxisController, sampled_bound
from calibration.errors import CalibrationError
from calibration.hji import GridSolution, solve_axis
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
    workers: int = 1,
) -> TrackingCertificate:
    """The certificate for ``vehicle``; ``resolution`` 0 skips the grid solver.

    ``workers`` > 1 solves the distinct axis systems' grids in parallel processes (same numbers).
    """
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
    for name, sys in distinct.items():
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
        for name, sol in _solve_grids(distinct, resolution, progress, workers).items():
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


_SHARED_PROGRESS: Any = None


def _init_worker(shared: Any) -> None:
    global _SHARED_PROGRESS
    _SHARED_PROGRESS = shared


def _solve_in_worker(index: int, sys: AxisSystem, resolution: int) -> GridSolution:
    def stage(frac: float) -> None:
        if _SHARED_PROGRESS is not None:
            _SHARED_PROGRESS[index] = frac

    return solve_axis(sys, resolution, progress=stage)


def _solve_grids(
    distinct: dict[str, AxisSystem], resolution: int, progress: Progress | None, workers: int
) -> dict[str, GridSolution]:
    names = list(distinct)
    if workers <= 1 or len(names) == 1:
        out = {}
        for i, name in enumerate(names):

            def stage(frac: float, _n: str = name, _i: int = i) -> None:
                if progress is not None:
                    progress(f"grid HJI {_n}", (_i + frac) / len(names))

            out[name] = solve_axis(distinct[name], resolution, progress=stage)
        return out
    ctx = multiprocessing.get_context("fork")
    shared = ctx.Array("d", len(names), lock=False)
    with ProcessPoolExecutor(
        max_workers=min(workers, len(names)),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(shared,),
    ) as pool:
        futures = {
            name: pool.submit(_solve_in_worker, i, distinct[name], resolution)
            for i, name in enumerate(names)
        }
        while not all(f.done() for f in futures.values()):
            wait(list(futures.values()), timeout=0.25, return_when=FIRST_EXCEPTION)
            if progress is not None:
                progress(f"grid HJI {'+'.join(names)}", sum(shared) / len(names))
        return {name: f.result() for name, f in futures.items()}
