"""The calibration artifact: the certificate the planner (bound) and the SITL (controller) read.

One ``.npz`` file (numpy's zip of arrays, no pickles) holding

* ``manifest``: UTF-8 JSON (as a uint8 array) with ``schema`` (``SCHEMA``), the vehicle
  parameters it was made for, the per-axis bounds, the controller parameters, the grid solver's
  settings, its residual and the wall time;
* per distinct axis system (``xy`` for x and y, ``z``): the grid solver's axes ``{sys}_r_m``,
  ``{sys}_v_mps``, value ``{sys}_value_m`` and gradients ``{sys}_dvdr``, ``{sys}_dvdv``
  (float32; the general path and cross-check, see ``hji.py``).

Bound convention.  ``bound_m[axis]`` is the HALF-width of the tracking-error box:
|p_axis - p_ref_axis| <= bound_m[axis] at all times.  ``box_side_m = 2 * bound_m`` is the full side.
A planner that must keep a square of side l around the *vehicle* clear keeps a square of side
``l + box_side_m`` clear around its reference point (l/2 + bound_m each way).
The paper writes the grown set as the Minkowski sum {x_R + E}; E is the box of full side box_side_m.

``bound_m`` holds for the controller sampled at ``control_period_s`` (zero-order hold), not only for
continuous control: see docs/calibration.md.  ``continuous_bound_m`` is the continuous-time game's
exact bound (barrier construction), ``closed_form_m`` its closed form, ``grid_bound_m`` the grid
solver's answer.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration.controller import AxisController, sampled_feasible
from calibration.errors import CalibrationError
from calibration.vehicle import VehicleParams, parse_vehicle

SCHEMA = "wary.calibration/1"
SHIPPED_PATH = Path(__file__).with_name("artifacts") / "paper-crazyflie.npz"
AXES = ("x", "y", "z")
SYSTEM_OF_AXIS = ("xy", "xy", "z")


@dataclass(frozen=True)
class TrackingCertificate:
    """FaSTrack's certificate for one vehicle: the error box and the controller that keeps it."""

    vehicle: VehicleParams
    bound_m: NDArray[np.float64]  # (3,) half-widths x, y, z for the sampled controller
    closed_form_m: NDArray[np.float64]  # (3,) (p + d_v)^2 / (a_min - d_a)
    continuous_bound_m: NDArray[np.float64]  # (3,) barrier construction, continuous control
    grid_bound_m: NDArray[np.float64]  # (3,) grid HJI solver (nan if not computed)
    residual: float  # grid solver's final residual max|dV/dt|, m/s (nan if not computed)
    control_period_s: float
    controllers: tuple[AxisController, AxisController, AxisController]
    tables: dict[str, NDArray[np.float32]] = field(default_factory=dict, compare=False)
    info: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for name in ("bound_m", "closed_form_m", "continuous_bound_m", "grid_bound_m"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != (3,):
                raise CalibrationError(f"certificate {name}: expected 3 values, got {arr.shape}")
            object.__setattr__(self, name, arr)
        if not np.all(np.isfinite(self.bound_m)) or np.any(self.bound_m <= 0.0):
            raise CalibrationError(f"certificate bound_m must be positive, got {self.bound_m}")
        # never report less than the exact continuous-time bound: that would be unsafe
        if np.any(self.bound_m < self.continuous_bound_m * (1.0 - 1e-9)):
            raise CalibrationError("certificate bound_m is below the exact continuous bound")

    @property
    def box_side_m(self) -> NDArray[np.float64]:
        """Full side of the tracking-error box per axis: 2 * bound_m."""
        return 2.0 * self.bound_m

    def control_accel_mps2(
        self,
        rel_pos_m: NDArray[np.float64],
        vel_mps: NDArray[np.float64],
        ref_vel_mps: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """FaSTrack tracking control: commanded acceleration per axis (x, y, z), m/s^2.

        rel_pos_m = p - p_ref, vel_mps = the vehicle's velocity, ref_vel_mps = the planner's
        velocity, all in one frame (axis-aligned with the room).  x, y: the horizontal
        acceleration the tilt produces, within +-g tan(tilt_max); z: thrust - g, within
        [thrust_min - g, thrust_max - g].  Call it once per control period and hold the result.
        """
        cx, cy, cz = self.controllers
        r = np.asarray(rel_pos_m, dtype=float).tolist()
        v = np.asarray(vel_mps, dtype=float).tolist()
        u = np.asarray(ref_vel_mps, dtype=float).tolist()
        return np.array(
            (cx.accel(r[0], v[0], u[0]), cy.accel(r[1], v[1], u[1]), cz.accel(r[2], v[2], u[2]))
        )

    def manifest(self) -> dict[str, Any]:
        ctrl = []
        for axis, c in zip(AXES, self.controllers, strict=True):
            ctrl.append(
                {
                    "axis": axis,
                    "w_max_mps": c.w_max_mps,
                    "da_max_mps2": c.da_max_mps2,
                    "accel_pos_max_mps2": c.accel_pos_max_mps2,
                    "accel_neg_max_mps2": c.accel_neg_max_mps2,
                    "box_m": c.box_m,
                    "dt_s": c.dt_s,
                    "kp_per_s2": c.kp_per_s2,
                    "kd_per_s": c.kd_per_s,
                }
            )
        return {
            "schema": SCHEMA,
            "vehicle": self.vehicle.to_dict(),
            "bound_m": [float(x) for x in self.bound_m],
            "box_side_m": [float(x) for x in self.box_side_m],
            "closed_form_m": [float(x) for x in self.closed_form_m],
            "continuous_bound_m": [float(x) for x in self.continuous_bound_m],
            "grid_bound_m": [_json_float(x) for x in self.grid_bound_m],
            "residual": _json_float(self.residual),
            "control_period_s": self.control_period_s,
            "controllers": ctrl,
            "info": self.info,
        }


def _json_float(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


def save_certificate(path: str | Path, cert: TrackingCertificate) -> Path:
    """Write the artifact (compressed npz with the JSON manifest inside)."""
    path = Path(path)
    manifest = json.dumps(cert.manifest(), indent=1, sort_keys=True).encode("utf-8")
    arrays: dict[str, Any] = {"manifest": np.frombuffer(manifest, dtype=np.uint8)}
    for key, arr in cert.tables.items():
        arrays[key] = np.asarray(arr, dtype=np.float32)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as fh:
            np.savez_compressed(fh, **arrays)
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot write the artifact ({exc.strerror})") from None
    return path


def read_manifest(path: str | Path) -> tuple[dict[str, Any], dict[str, NDArray[np.float32]]]:
    """The manifest and tables of an artifact file, with a clear error for anything unreadable."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such artifact file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            if "manifest" not in npz.files:
                raise CalibrationError(f"{path}: not a wary calibration artifact (no manifest)")
            raw = npz["manifest"]
            tables = {k: npz[k] for k in npz.files if k != "manifest"}
            # np.load hands back raw bytes for a member that is not a .npy array
            odd = [
                k for k, v in (("manifest", raw), *tables.items()) if not isinstance(v, np.ndarray)
            ]
            if odd:
                raise CalibrationError(f"{path}: artifact member(s) {odd} are not numpy arrays")
    except CalibrationError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError, KeyError) as exc:
        raise CalibrationError(
            f"{path}: not a readable calibration artifact (truncated or corrupt: {exc})"
        ) from None
    try:
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise ValueError("manifest is not a byte array")
        manifest = json.loads(raw.tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise CalibrationError(
            f"{path}: the artifact's manifest is not valid JSON ({exc})"
        ) from None
    if not isinstance(manifest, dict):
        raise CalibrationError(f"{path}: the artifact's manifest is not a JSON object")
    return manifest, tables


def _is_finite_number(x: Any) -> bool:
    """A JSON number (not a bool) that is finite as a float (JSON ints can exceed the range)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _vec3(manifest: dict[str, Any], key: str, path: Path, allow_null: bool = False) -> list[float]:
    val = manifest.get(key)
    if not isinstance(val, list) or len(val) != 3:
        raise CalibrationError(f"{path}: manifest '{key}' must be a list of 3 numbers")
    out = []
    for x in val:
        if x is None and allow_null:
            out.append(math.nan)
        elif not _is_finite_number(x):
            raise CalibrationError(f"{path}: manifest '{key}' must hold finite numbers, got {val}")
        else:
            out.append(float(x))
    return out


def certificate_from_manifest(
    manifest: dict[str, Any],
    tables: dict[str, NDArray[np.float32]],
    path: Path,
    vehicle: VehicleParams | None = None,
) -> TrackingCertificate:
    schema = manifest.get("schema")
    if schema != SCHEMA:
        raise CalibrationError(
            f"{path}: artifact schema {schema!r} is not {SCHEMA!r}; regenerate it with "
            "'wary calibrate --vehicle ... --out ...'"
        )
    raw_vehicle = manifest.get("vehicle")
    if not isinstance(raw_vehicle, dict):
        raise CalibrationError(f"{path}: manifest has no vehicle table")
    made_for = parse_vehicle(raw_vehicle, f"{path} (manifest vehicle)")
    if vehicle is not None and made_for != vehicle:
        diff = [
            f"{k}: artifact {a} vs requested {b}"
            for k, a, b in (
                (k, made_for.to_dict()[k], vehicle.to_dict()[k]) for k in vehicle.to_dict()
            )
            if a != b
        ]
        raise CalibrationError(
            f"{path}: artifact was made for other vehicle parameters ({'; '.join(diff)}); "
            f"run 'wary calibrate --vehicle ... --out ...' for this vehicle"
        )
    bound = _vec3(manifest, "bound_m", path)
    closed = _vec3(manifest, "closed_form_m", path)
    cont = _vec3(manifest, "continuous_bound_m", path)
    grid = _vec3(manifest, "grid_bound_m", path, allow_null=True)
    residual = manifest.get("residual")
    if residual is not None and not _is_finite_number(residual):
        raise CalibrationError(f"{path}: manifest residual must be a finite number or null")
    residual_f = math.nan if residual is None else float(residual)
    period = manifest.get("control_period_s")
    if isinstance(period, bool) or not isinstance(period, int | float) or not 0 < period <= 1.0:
        raise CalibrationError(f"{path}: manifest control_period_s must be in (0, 1] s")
    raw_ctrl = manifest.get("controllers")
    if not isinstance(raw_ctrl, list) or len(raw_ctrl) != 3:
        raise CalibrationError(f"{path}: manifest 'controllers' must list 3 axes")
    ctrls = []
    keys = (
        "w_max_mps",
        "da_max_mps2",
        "accel_pos_max_mps2",
        "accel_neg_max_mps2",
        "box_m",
        "dt_s",
        "kp_per_s2",
        "kd_per_s",
    )
    for i, entry in enumerate(raw_ctrl):
        if not isinstance(entry, dict) or not all(_is_finite_number(entry.get(k)) for k in keys):
            raise CalibrationError(
                f"{path}: manifest controllers[{i}] needs finite numbers {list(keys)}"
            )
        try:
            ctrls.append(AxisController(**{k: float(entry[k]) for k in keys}))
        except ValueError as exc:
            raise CalibrationError(f"{path}: manifest controllers[{i}]: {exc}") from None
    # the controllers must be the ones this vehicle defines (refuse hand-edited artifacts)
    for axis, c, sys in zip(AXES, ctrls, made_for.axis_systems(), strict=True):
        expect = (sys.w_max_mps, sys.da_max_mps2, sys.accel_pos_max_mps2, sys.accel_neg_max_mps2)
        got = (c.w_max_mps, c.da_max_mps2, c.accel_pos_max_mps2, c.accel_neg_max_mps2)
        if not np.allclose(expect, got, rtol=1e-12, atol=0.0):
            raise CalibrationError(f"{path}: axis {axis} controller does not match the vehicle")
        if abs(c.box_m - bound[AXES.index(axis)]) > 1e-12 or abs(c.dt_s - period) > 1e-12:
            raise CalibrationError(f"{path}: axis {axis} controller box/period != manifest bound")
    check_against_physics(made_for, bound, ctrls, path)
    info = manifest.get("info") if isinstance(manifest.get("info"), dict) else {}
    try:
        return TrackingCertificate(
            vehicle=made_for,
            bound_m=np.array(bound),
            closed_form_m=np.array(closed),
            continuous_bound_m=np.array(cont),
            grid_bound_m=np.array(grid),
            residual=residual_f,
            control_period_s=float(period),
            controllers=(ctrls[0], ctrls[1], ctrls[2]),
            tables=tables,
            info=info or {},
        )
    except CalibrationError as exc:  # the certificate's own checks do not know the file
        raise CalibrationError(f"{path}: {exc}") from None


#: Relative slack for rounding when a bound is compared with the vehicle's closed form.
PHYSICS_RTOL = 1e-9
#: Samples of the safe set checked per axis (``calibrate`` bisects with 200).
FEASIBILITY_SAMPLES = 200


def check_against_physics(
    vehicle: VehicleParams, bound_m: list[float], ctrls: list[AxisController], path: Path
) -> None:
    """Refuse bounds the named vehicle's limits cannot deliver (a forged or mis-made artifact).

    The artifact's own ``closed_form_m`` and ``continuous_bound_m`` are not trusted: the closed
    form E = (p + d_v)^2 / (a_min - d_a) is recomputed from the vehicle's limits, no bound may be
    below it (no controller keeps the error in a smaller box against the worst case), and each
    axis' controller must be feasible with its box at its period (``sampled_feasible``: the
    sampled filter has a control everywhere in its safe set), or the SITL would fly a box it
    cannot keep.  The error names both numbers.
    """
    for i, (axis, sys) in enumerate(zip(AXES, vehicle.axis_systems(), strict=True)):
        closed_m = sys.closed_form_bound_m()
        if bound_m[i] < closed_m * (1.0 - PHYSICS_RTOL):
            raise CalibrationError(
                f"{path}: axis {axis} bound {bound_m[i]:.6g} m is below {closed_m:.6g} m, the "
                "closed form (p + d_v)^2 / (a_min - d_a) of the limits of vehicle "
                f"{vehicle.name!r}: no controller keeps that box; the artifact is forged or was "
                "made for another vehicle"
            )
        if ctrls[i] not in ctrls[:i] and not _feasible(ctrls[i]):
            raise CalibrationError(
                f"{path}: axis {axis} box {ctrls[i].box_m:.6g} m is not invariant for vehicle "
                f"{vehicle.name!r} at the control period {ctrls[i].dt_s:g} s (the sampled-data "
                f"bound is larger; the closed form is {closed_m:.6g} m)"
            )


@functools.lru_cache(maxsize=64)
def _feasible(ctrl: AxisController) -> bool:
    """``sampled_feasible`` of an (immutable, hashable) controller, remembered: the Monte-Carlo
    runs load the same artifact for every trial."""
    return sampled_feasible(ctrl, FEASIBILITY_SAMPLES)


def certificate_digest(cert: TrackingCertificate) -> str:
    """SHA-256 (hex) of what a flight depends on: schema, vehicle limits, bounds, control period
    and controllers (not the grid tables, timings or solver notes, which vary between runs that
    give the same certificate).  Companion and SITL compare it when they connect."""
    m = cert.manifest()
    keep = {k: m[k] for k in ("schema", "vehicle", "bound_m", "control_period_s", "controllers")}
    text = json.dumps(keep, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


#: Read-only autopilot parameters through which a vehicle that flies a certificate (``wary sitl``)
#: tells its digest: 72 bits, 24 per REAL32 (a float holds every integer below 2^24 exactly).
DIGEST_PARAMS = ("WARY_CERT_H0", "WARY_CERT_H1", "WARY_CERT_H2")
_BITS_PER_PARAM = 24


def digest_param_values(cert: TrackingCertificate) -> dict[str, float]:
    """The values of ``DIGEST_PARAMS`` for ``cert``: integers in [0, 2^24) from its digest."""
    raw = bytes.fromhex(certificate_digest(cert))
    step = _BITS_PER_PARAM // 8
    return {
        name: float(int.from_bytes(raw[i * step : (i + 1) * step], "big"))
        for i, name in enumerate(DIGEST_PARAMS)
    }


def load_certificate(
    path: str | Path | None = None, vehicle: VehicleParams | None = None
) -> TrackingCertificate:
    """Load an artifact (None: the shipped paper-crazyflie one).  With ``vehicle`` given, refuse an
    artifact made for other parameters; always refuse another schema or a corrupt file."""
    p = SHIPPED_PATH if path is None else Path(path)
    manifest, tables = read_manifest(p)
    return certificate_from_manifest(manifest, tables, p, vehicle)
