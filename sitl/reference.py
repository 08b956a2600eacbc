"""The autopilot's reference: a speed-limited governor toward the target, and the geofence.

A MAVLink client may command any position (a jump of a metre, say).  The FaSTrack certificate only
covers references that move like the planner's kinematic model, ``p_ref' = u`` with
``|u_i| <= planner_speed_mps`` per axis.  So, as PX4's position controller limits setpoint changes
by its velocity limits (MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_*), the SITL moves its internal reference
toward the target with::

    u_i = clamp(target_v_i + gain * (target_p_i - ref_p_i), -speed_max, +speed_max)
    ref_p <- ref_p + u dt

A target that already moves within the speed limit and is consistent with its velocity (what the
companion streams) passes through unchanged; a jump is turned into a ramp at the speed limit.  The
governor reports when it limited the speed, so it is never a silent clip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.dynamics import Vec3
from sitl.errors import SitlError


def govern_step(
    ref_p_enu_m: Vec3,
    target_p_enu_m: Vec3,
    target_v_enu_mps: Vec3,
    speed_max_mps: float,
    gain_per_s: float,
    dt_s: float,
) -> tuple[Vec3, Vec3, bool]:
    """One governor step: (new reference position, reference velocity, whether speed was limited).

    Requires ``gain_per_s * dt_s <= 1`` so the reference never overshoots a still target.
    """
    if dt_s < 0.0 or not math.isfinite(dt_s):
        raise SitlError(f"governor dt_s must be finite and >= 0, got {dt_s}")
    if gain_per_s * dt_s > 1.0 + 1e-12:
        raise SitlError(f"governor gain*dt = {gain_per_s * dt_s:.3g} > 1 would overshoot")
    limited = False
    p_out = [0.0, 0.0, 0.0]
    v_out = [0.0, 0.0, 0.0]
    for i in range(3):
        u = target_v_enu_mps[i] + gain_per_s * (target_p_enu_m[i] - ref_p_enu_m[i])
        if u > speed_max_mps:
            u = speed_max_mps
            limited = True
        elif u < -speed_max_mps:
            u = -speed_max_mps
            limited = True
        v_out[i] = u
        p_out[i] = ref_p_enu_m[i] + u * dt_s
    return (p_out[0], p_out[1], p_out[2]), (v_out[0], v_out[1], v_out[2]), limited


@dataclass(frozen=True)
class Geofence:
    """An axis-aligned box in the room frame (ENU, metres): setpoints outside it are refused."""

    x_m: tuple[float, float]
    y_m: tuple[float, float]
    z_m: tuple[float, float]

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("x", self.x_m), ("y", self.y_m), ("z", self.z_m)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise SitlError(f"geofence {name}: need finite lo < hi, got [{lo}, {hi}]")

    def contains(self, p_enu_m: Vec3) -> bool:
        x, y, z = p_enu_m
        return (
            self.x_m[0] <= x <= self.x_m[1]
            and self.y_m[0] <= y <= self.y_m[1]
            and self.z_m[0] <= z <= self.z_m[1]
        )

    @classmethod
    def parse(cls, text: str) -> Geofence:
        """``"xmin,xmax,ymin,ymax,zmin,zmax"`` (ENU metres)."""
        parts = [p.strip() for p in str(text).split(",")]
        if len(parts) != 6:
            raise SitlError(f"geofence {text!r}: expected xmin,xmax,ymin,ymax,zmin,zmax")
        try:
            v = [float(p) for p in parts]
        except ValueError:
            raise SitlError(f"geofence {text!r}: not six numbers") from None
        return cls((v[0], v[1]), (v[2], v[3]), (v[4], v[5]))

    def describe(self) -> str:
        return (
            f"x[{self.x_m[0]:g},{self.x_m[1]:g}] y[{self.y_m[0]:g},{self.y_m[1]:g}] "
            f"z[{self.z_m[0]:g},{self.z_m[1]:g}]"
        )


#: The paper's room (Fisac, Bajcsy et al. 2018, Sec. VI; DESIGN.md): x, y, z in metres, ENU.
PAPER_ROOM = Geofence((-2.0, 1.66), (-1.04, 2.62), (0.0, 2.0))
