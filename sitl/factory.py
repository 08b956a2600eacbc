"""Assemble a SITL from the vehicle TOML, the calibration artifact and a few settings."""

from __future__ import annotations

from typing import Any

from sitl.autopilot import Autopilot, AutopilotSettings
from sitl.disturbance import make_disturbance
from sitl.dynamics import Vec3
from sitl.errors import SitlError
from sitl.vehicle import SimVehicle

DEFAULT_VEHICLE = "paper-crazyflie"
#: The paper's robot start (DESIGN.md), on the floor.
DEFAULT_START_ENU_M: Vec3 = (-0.27, 2.24, 0.0)


def load_vehicle_and_certificate(
    vehicle: str | None = None, calibration: str | None = None
) -> tuple[Any, Any]:
    """``VehicleParams`` and the ``TrackingCertificate`` for it (None = the shipped ones).

    A certificate made for other limits than the vehicle's is refused by the calibration loader.
    """
    from calibration.artifact import load_certificate
    from calibration.vehicle import load_vehicle

    params = load_vehicle(vehicle or DEFAULT_VEHICLE)
    cert = load_certificate(calibration, vehicle=params)
    return params, cert


def parse_vec3(text: str, what: str) -> Vec3:
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise SitlError(f"{what} {text!r}: expected three numbers x,y,z") from None
    if len(vals) != 3 or not all(v == v and abs(v) != float("inf") for v in vals):
        raise SitlError(f"{what} {text!r}: expected three finite numbers x,y,z")
    return (vals[0], vals[1], vals[2])


def make_autopilot(
    vehicle: Any,
    certificate: Any,
    *,
    disturbance: str = "none",
    seed: int = 0,
    start_enu_m: Vec3 = DEFAULT_START_ENU_M,
    settings: AutopilotSettings | None = None,
    physics_hz: float = 400.0,
    control_hz: float = 100.0,
) -> Autopilot:
    settings = settings if settings is not None else AutopilotSettings()
    if not settings.geofence.contains(start_enu_m):
        raise SitlError(
            f"start position {start_enu_m} is outside the geofence {settings.geofence.describe()}"
        )
    sim = SimVehicle(
        vehicle,
        certificate,
        make_disturbance(disturbance, vehicle),
        seed=seed,
        physics_hz=physics_hz,
        control_hz=control_hz,
        ground_z_m=settings.geofence.z_m[0],
    )
    sim.reset(start_enu_m)
    return Autopilot(sim, settings)
