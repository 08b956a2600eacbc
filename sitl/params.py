"""The minimal PX4 parameter set a client asks for, and the MAVLink parameter protocol over it.

Parameters map onto ``AutopilotSettings`` (so setting MIS_TAKEOFF_ALT changes the takeoff height).
Values travel as PARAM_VALUE floats; integer parameters use PX4's *bytewise* encoding (the int32's
four bytes reinterpreted as a float), which MAVSDK expects from a PX4 autopilot.

- PARAM_REQUEST_LIST -> every parameter as PARAM_VALUE.
- PARAM_REQUEST_READ (by name, or by index when ``param_index >= 0``) -> that PARAM_VALUE; an
  unknown name gets no answer (as PX4), and is counted.
- PARAM_SET -> validated (type, finite, range), applied and echoed as PARAM_VALUE; a refused value
  is answered with the current value (the MAVLink parameter protocol's way of saying no) and
  counted.
- ``WARY_CERT_H0..H2`` (read only, REAL32): the digest of the tracking certificate the vehicle
  flies, 24 bits each, so that a client can check it plans with the same one
  (``calibration.artifact.digest_param_values``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

from sitl.autopilot import AutopilotSettings

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class ParamSpec:
    name: str
    param_type: int
    lo: float
    hi: float
    get: Callable[[AutopilotSettings], float]
    set: Callable[[AutopilotSettings, float], None] | None  # None = read-only
    doc: str


def _setter(attr: str) -> Callable[[AutopilotSettings, float], None]:
    def f(s: AutopilotSettings, v: float) -> None:
        setattr(s, attr, float(v))

    return f


def _getter(attr: str) -> Callable[[AutopilotSettings], float]:
    return lambda s: float(getattr(s, attr))


SPECS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "MIS_TAKEOFF_ALT",
        MAV_PARAM_TYPE_REAL32,
        0.1,
        100.0,
        _getter("takeoff_alt_m"),
        _setter("takeoff_alt_m"),
        "takeoff altitude above ground, m",
    ),
    ParamSpec(
        "COM_OF_LOSS_T",
        MAV_PARAM_TYPE_REAL32,
        0.1,
        60.0,
        _getter("offboard_loss_s"),
        _setter("offboard_loss_s"),
        "offboard setpoint loss timeout, s",
    ),
    ParamSpec(
        "COM_DISARM_LAND",
        MAV_PARAM_TYPE_REAL32,
        0.1,
        20.0,
        _getter("disarm_after_land_s"),
        _setter("disarm_after_land_s"),
        "disarm this long after landing, s",
    ),
    ParamSpec(
        "MPC_LAND_SPEED",
        MAV_PARAM_TYPE_REAL32,
        0.05,
        5.0,
        _getter("land_speed_mps"),
        _setter("land_speed_mps"),
        "landing descent speed, m/s (capped by the planner speed)",
    ),
    ParamSpec(
        "WARY_FS_LAND_T",
        MAV_PARAM_TYPE_REAL32,
        0.1,
        600.0,
        _getter("failsafe_land_after_s"),
        _setter("failsafe_land_after_s"),
        "hold this long after offboard loss before landing, s",
    ),
    ParamSpec("MAV_SYS_ID", MAV_PARAM_TYPE_INT32, 1, 255, lambda s: 1.0, None, "MAVLink system id"),
    ParamSpec(
        "MAV_TYPE", MAV_PARAM_TYPE_INT32, 0, 255, lambda s: 2.0, None, "MAV_TYPE (2 = quadrotor)"
    ),
    ParamSpec(
        "SYS_AUTOSTART", MAV_PARAM_TYPE_INT32, 0, 1e7, lambda s: 0.0, None, "airframe (0: SITL)"
    ),
)

_BY_NAME = {p.name: i for i, p in enumerate(SPECS)}


def encode_value(spec: ParamSpec, value: float) -> float:
    """The float that carries ``value`` in PARAM_VALUE (bytewise for int32)."""
    if spec.param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<f", struct.pack("<i", int(round(value))))[0])
    return float(value)


def decode_value(spec: ParamSpec, wire: float, wire_type: int) -> float | None:
    """The value a PARAM_SET carries, or None if its type does not match the parameter."""
    if wire_type != spec.param_type:
        return None
    if spec.param_type == MAV_PARAM_TYPE_INT32:
        try:
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        except (struct.error, OverflowError):
            return None
    return float(wire)


def clean_id(raw: object) -> str:
    """PARAM id as a str (pymavlink gives str or bytes, NUL-padded to 16)."""
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).split(b"\0", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\0", 1)[0].strip()


def read_only_specs(values: dict[str, float]) -> tuple[ParamSpec, ...]:
    """Read-only REAL32 parameters of fixed values (e.g. the certificate's digest,
    ``certificate_params``)."""
    return tuple(
        ParamSpec(name, MAV_PARAM_TYPE_REAL32, v, v, lambda s, v=v: v, None, "read only")
        for name, v in values.items()
    )


def certificate_params(certificate: object) -> dict[str, float]:
    """``WARY_CERT_H0..H2``: the digest of the certificate this vehicle flies, so that a client
    can check it plans with the same one (``calibration.artifact.digest_param_values``); none
    for an object that is not a ``TrackingCertificate`` (a test's stand-in)."""
    from calibration.artifact import TrackingCertificate, digest_param_values

    if not isinstance(certificate, TrackingCertificate):
        return {}
    return digest_param_values(certificate)


class ParamTable:
    """The parameters, bound to one ``AutopilotSettings``, with ``extra`` read-only ones."""

    def __init__(self, settings: AutopilotSettings, extra: tuple[ParamSpec, ...] = ()) -> None:
        self.settings = settings
        self.specs = SPECS + extra
        self._by_name = {**_BY_NAME, **{p.name: len(SPECS) + i for i, p in enumerate(extra)}}

    def __len__(self) -> int:
        return len(self.specs)

    def index_of(self, name: str) -> int | None:
        return self._by_name.get(name)

    def value(self, index: int) -> tuple[ParamSpec, float]:
        spec = self.specs[index]
        return spec, spec.get(self.settings)

    def try_set(self, name: str, wire: float, wire_type: int) -> tuple[int | None, str | None]:
        """Apply a PARAM_SET.  Returns (index or None if unknown, refusal reason or None)."""
        idx = self._by_name.get(name)
        if idx is None:
            return None, "unknown_param"
        spec = self.specs[idx]
        if spec.set is None:
            return idx, "read_only_param"
        value = decode_value(spec, wire, wire_type)
        if value is None:
            return idx, "param_type_mismatch"
        if not math.isfinite(value) or not (spec.lo <= value <= spec.hi):
            return idx, "param_out_of_range"
        old = spec.get(self.settings)
        spec.set(self.settings, value)
        try:
            self.settings.validate()
        except ValueError:
            spec.set(self.settings, old)
            return idx, "param_out_of_range"
        return idx, None
