"""Vehicle limits for FaSTrack calibration, and the per-axis 2D relative systems they define.

A vehicle is a TOML file with exactly these keys (all SI units, see ``docs/calibration.md``)::

    name = "paper-crazyflie"
    gravity_mps2 = 9.81        # g
    tilt_max_rad = 0.1         # |roll|, |pitch| limit
    thrust_min_mps2 = 7.81     # collective thrust per unit mass, tau in [min, max]
    thrust_max_mps2 = 11.81
    planner_speed_mps = 0.25   # the planner's speed limit, per axis
    dv_max_mps = 0.1           # velocity disturbance bound |d_v|
    da_max_mps2 = 0.1          # acceleration disturbance bound |d_a|

Built-in vehicles live in ``vehicles/NAME.toml`` beside this module and are loaded by name.

The near-hover model (the paper's eq. for the 6D quadrotor) is decoupled per axis; for one axis with
tracking error r = p - p_plan and vehicle velocity v (FaSTrack, Herbert et al. CDC 2017)::

    r' = v - u_plan + d_v,     |u_plan| <= planner_speed,  |d_v| <= dv_max
    v' = a + d_a,              a in [-accel_neg_max, accel_pos_max],  |d_a| <= da_max

x and y share one system (a = g tan(tilt), symmetric); z is another (a = tau - g).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from calibration.errors import CalibrationError

BUILTIN_DIR = Path(__file__).with_name("vehicles")

#: Tilt limit above which the near-hover model (small-angle tan) is not credible, radians.
TILT_LIMIT_RAD = 1.2


@dataclass(frozen=True)
class VehicleParams:
    """The limits one calibration is made for (all SI units).  Immutable; compare with ``==``."""

    name: str
    gravity_mps2: float
    tilt_max_rad: float
    thrust_min_mps2: float
    thrust_max_mps2: float
    planner_speed_mps: float
    dv_max_mps: float
    da_max_mps2: float

    def __post_init__(self) -> None:
        validate(self)

    @property
    def accel_xy_max_mps2(self) -> float:
        """Largest horizontal acceleration tilt gives: g tan(tilt_max), m/s^2."""
        return self.gravity_mps2 * math.tan(self.tilt_max_rad)

    @property
    def accel_z_up_max_mps2(self) -> float:
        """Largest upward acceleration: thrust_max - g, m/s^2."""
        return self.thrust_max_mps2 - self.gravity_mps2

    @property
    def accel_z_down_max_mps2(self) -> float:
        """Largest downward acceleration: g - thrust_min, m/s^2."""
        return self.gravity_mps2 - self.thrust_min_mps2

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def axis_systems(self) -> tuple[AxisSystem, AxisSystem, AxisSystem]:
        """The relative systems of axes x, y, z (x and y are the same system)."""
        w = self.planner_speed_mps + self.dv_max_mps
        xy = AxisSystem("xy", w, self.accel_xy_max_mps2, self.accel_xy_max_mps2, self.da_max_mps2)
        z = AxisSystem(
            "z", w, self.accel_z_up_max_mps2, self.accel_z_down_max_mps2, self.da_max_mps2
        )
        return xy, xy, z


@dataclass(frozen=True)
class AxisSystem:
    """One axis' 2D relative system  r' = v + w,  v' = a + d  (see the module docstring).

    ``w_max_mps`` = planner_speed + dv_max is the combined velocity-level input of planner and
    disturbance (both enter r' additively, so only their sum's bound matters).
    """

    name: str
    w_max_mps: float
    accel_pos_max_mps2: float
    accel_neg_max_mps2: float
    da_max_mps2: float

    @property
    def alpha_pos_mps2(self) -> float:
        """Net positive acceleration the tracker can guarantee against d_a."""
        return self.accel_pos_max_mps2 - self.da_max_mps2

    @property
    def alpha_neg_mps2(self) -> float:
        """Net negative acceleration (magnitude) the tracker can guarantee against d_a."""
        return self.accel_neg_max_mps2 - self.da_max_mps2

    def closed_form_bound_m(self) -> float:
        """Exact half-width (p + d_v)^2 / (a_min - d_a); derivation in docs/calibration.md."""
        return self.w_max_mps**2 / min(self.alpha_pos_mps2, self.alpha_neg_mps2)


_FIELD_NAMES = tuple(f.name for f in fields(VehicleParams))


def _num(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CalibrationError(f"{key}: expected a number, got {value!r}")
    try:
        out = float(value)
    except OverflowError:  # a TOML integer beyond the float range
        raise CalibrationError(
            f"{key}: expected a finite number, got an integer beyond float range"
        ) from None
    if not math.isfinite(out):
        raise CalibrationError(f"{key}: expected a finite number, got {value!r}")
    return out


def validate(v: VehicleParams) -> None:
    """Raise CalibrationError for limits that define no (or no credible) tracking problem."""
    if not isinstance(v.name, str) or not v.name.strip():
        raise CalibrationError(f"name: expected a non-empty string, got {v.name!r}")
    for key in _FIELD_NAMES[1:]:
        _num(getattr(v, key), key)
    if v.gravity_mps2 <= 0.0:
        raise CalibrationError(f"gravity_mps2 = {v.gravity_mps2}: must be positive")
    if not 0.0 < v.tilt_max_rad < TILT_LIMIT_RAD:
        raise CalibrationError(
            f"tilt_max_rad = {v.tilt_max_rad}: must be in (0, {TILT_LIMIT_RAD}) rad "
            "(the near-hover model does not hold for larger tilts)"
        )
    if v.thrust_min_mps2 < 0.0:
        raise CalibrationError(f"thrust_min_mps2 = {v.thrust_min_mps2}: must be >= 0")
    if v.thrust_max_mps2 <= v.gravity_mps2:
        raise CalibrationError(
            f"thrust_max_mps2 = {v.thrust_max_mps2} <= gravity_mps2 = {v.gravity_mps2}: "
            "this vehicle cannot hover"
        )
    if v.thrust_min_mps2 >= v.gravity_mps2:
        raise CalibrationError(
            f"thrust_min_mps2 = {v.thrust_min_mps2} >= gravity_mps2 = {v.gravity_mps2}: "
            "this vehicle cannot descend"
        )
    for key in ("planner_speed_mps", "dv_max_mps", "da_max_mps2"):
        if getattr(v, key) < 0.0:
            raise CalibrationError(f"{key} = {getattr(v, key)}: must be >= 0")
    a_min = min(v.accel_xy_max_mps2, v.accel_z_up_max_mps2, v.accel_z_down_max_mps2)
    if v.da_max_mps2 >= a_min:
        raise CalibrationError(
            f"da_max_mps2 = {v.da_max_mps2} >= the weakest control acceleration {a_min:.4g} m/s^2: "
            "the disturbance can overpower the vehicle, so no tracking-error bound exists"
        )
    if v.planner_speed_mps + v.dv_max_mps <= 0.0:
        raise CalibrationError("planner_speed_mps + dv_max_mps must be positive")


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def parse_vehicle(data: dict[str, Any], source: str = "<vehicle>") -> VehicleParams:
    """Build VehicleParams from a parsed TOML table; one clear error for the first thing wrong."""
    if not isinstance(data, dict):
        raise CalibrationError(f"{source}: expected a table of vehicle limits")
    unknown = sorted(set(data) - set(_FIELD_NAMES))
    if unknown:
        raise CalibrationError(
            f"{source}: unknown key(s) {unknown}; expected exactly {list(_FIELD_NAMES)}"
        )
    missing = [k for k in _FIELD_NAMES if k not in data]
    if missing:
        raise CalibrationError(f"{source}: missing key(s) {missing}")
    try:
        name = data["name"]
        if not isinstance(name, str):
            raise CalibrationError(f"name: expected a string, got {name!r}")
        nums = [_num(data[k], k) for k in _FIELD_NAMES[1:]]
        return VehicleParams(name, *nums)
    except CalibrationError as exc:
        raise CalibrationError(f"{source}: {exc}") from None


def load_vehicle(name_or_path: str | Path) -> VehicleParams:
    """A built-in vehicle by name (e.g. ``"paper-crazyflie"``) or a vehicle TOML file by path."""
    text = str(name_or_path)
    if isinstance(name_or_path, str) and text in builtin_names():
        path = BUILTIN_DIR / f"{text}.toml"
    else:
        path = Path(name_or_path)
        try:
            found = path.is_file()
        except OSError:  # e.g. a name longer than the file system allows
            found = False
        if not found:
            raise CalibrationError(
                f"vehicle {text!r}: not a built-in ({', '.join(builtin_names())}) and no such file"
            )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: not a UTF-8 text file") from None
    except ValueError as exc:  # TOMLDecodeError, or an integer of more than 4300 digits
        raise CalibrationError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read ({exc.strerror})") from None
    return parse_vehicle(data, str(path))
