"""Fuzzing calibration's readers: vehicle TOML, the calibration artifact (npz + JSON manifest),
and the flight-log CSV of ``wary calibrate --from-log``.

Property (docs/fuzzing.md): any input either loads into a valid object (``VehicleParams`` passing
``validate``; a ``TrackingCertificate`` whose box is finite, positive, no smaller than the exact
continuous bound and whose controllers are the vehicle's; a ``LogEstimate`` with finite, ordered
statistics), or raises ``CalibrationError`` whose one-line message names the source.

Seeds: the shipped vehicle file and the shipped artifact (its manifest fields and its arrays
mutated, its bytes mutated), and a CSV log written from a real flight of the SITL's controller
model (sampled reference and position).
"""

from __future__ import annotations

import io
import json
import math
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from calibration.artifact import (
    SHIPPED_PATH,
    TrackingCertificate,
    certificate_from_manifest,
    load_certificate,
    read_manifest,
)
from calibration.errors import CalibrationError
from calibration.logfit import CSV_COLUMNS, LogEstimate, read_log
from calibration.vehicle import (
    BUILTIN_DIR,
    TILT_LIMIT_RAD,
    VehicleParams,
    builtin_names,
    load_vehicle,
    parse_vehicle,
)
from tests.fuzzutil import (
    assert_clean_rejection,
    check_reader,
    edits,
    fuzz_settings,
    json_values,
    mutate,
    tree_mutations,
)

SOURCE = "fuzz-vehicle.toml"
VEHICLE_BYTES = (BUILTIN_DIR / "paper-crazyflie.toml").read_bytes()
VEHICLE = tomllib.loads(VEHICLE_BYTES.decode())
ARTIFACT_BYTES = SHIPPED_PATH.read_bytes()
MANIFEST, TABLES = read_manifest(SHIPPED_PATH)
toml_values = st.one_of(json_values, st.datetimes(), st.dates())

# the readers refuse overflowing values; numpy's warning on the way is expected
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_calibration")


# ----------------------------------------------------------------------------- vehicle


def vehicle_invariants(v: VehicleParams) -> None:
    nums = [getattr(v, k) for k in VEHICLE if k != "name"]
    assert all(isinstance(x, float) and math.isfinite(x) for x in nums)
    assert isinstance(v.name, str) and v.name.strip()
    assert v.gravity_mps2 > 0 and 0 < v.tilt_max_rad < TILT_LIMIT_RAD
    assert 0 <= v.thrust_min_mps2 < v.gravity_mps2 < v.thrust_max_mps2
    assert min(v.accel_xy_max_mps2, v.accel_z_up_max_mps2, v.accel_z_down_max_mps2) > v.da_max_mps2
    assert v.planner_speed_mps >= 0 and v.dv_max_mps >= 0 and v.da_max_mps2 >= 0
    assert v.planner_speed_mps + v.dv_max_mps > 0


def _parse_vehicle_property(data: object) -> None:
    parse = lambda: parse_vehicle(data, SOURCE)  # type: ignore[arg-type]  # noqa: E731
    check_reader(parse, CalibrationError, vehicle_invariants, SOURCE)


@fuzz_settings(150)
@given(tree_mutations(VEHICLE, toml_values))
@example({**VEHICLE, "gravity_mps2": 10**400})  # an int beyond float range
@example({**VEHICLE, "tilt_max_rad": -(10**309)})
@example({**VEHICLE, "thrust_max_mps2": 1.7e308, "gravity_mps2": 1e308})
def test_vehicle_tables_mutated(data):
    _parse_vehicle_property(data)


@fuzz_settings(150)
@given(edits)
def test_vehicle_files_mutated(work, es):
    path = work / "fuzz-vehicle.toml"
    path.write_bytes(mutate(VEHICLE_BYTES, es))
    check_reader(lambda: load_vehicle(path), CalibrationError, vehicle_invariants, str(path))


@fuzz_settings(40)
@given(st.text(max_size=40))
@example("x" * 300)  # a name longer than the file system allows
@example("/")
def test_vehicle_names(name):
    check_reader(lambda: load_vehicle(name), CalibrationError, vehicle_invariants)


def test_vehicle_file_with_a_5000_digit_integer(work):
    path = work / "big.toml"
    path.write_bytes(
        VEHICLE_BYTES.replace(b"gravity_mps2 = 9.81", b"gravity_mps2 = " + b"9" * 5000)
    )
    with pytest.raises(CalibrationError) as info:
        load_vehicle(path)
    assert_clean_rejection(info.value, CalibrationError, str(path), "not valid TOML")
    assert builtin_names() == ["paper-crazyflie"]


# ----------------------------------------------------------------------------- artifact


def certificate_invariants(c: TrackingCertificate) -> None:
    vehicle_invariants(c.vehicle)
    assert c.bound_m.shape == (3,) and np.all(np.isfinite(c.bound_m)) and np.all(c.bound_m > 0)
    assert np.all(c.bound_m >= c.continuous_bound_m * (1 - 1e-9))
    assert 0 < c.control_period_s <= 1.0
    for axis, (ctrl, sys) in enumerate(zip(c.controllers, c.vehicle.axis_systems(), strict=True)):
        assert ctrl.w_max_mps == pytest.approx(sys.w_max_mps, rel=1e-12)
        assert ctrl.da_max_mps2 == pytest.approx(sys.da_max_mps2, rel=1e-12)
        assert abs(ctrl.box_m - c.bound_m[axis]) <= 1e-12
        assert abs(ctrl.dt_s - c.control_period_s) <= 1e-12
    a = c.control_accel_mps2(np.zeros(3), np.zeros(3), np.zeros(3))  # the controller runs
    assert a.shape == (3,) and np.all(np.isfinite(a))


def _certificate_property(load, path: Path) -> None:
    check_reader(load, CalibrationError, certificate_invariants, str(path))


@fuzz_settings(150)
@given(tree_mutations(MANIFEST))
@example({**MANIFEST, "residual": "x"})
@example({**MANIFEST, "residual": [1]})
@example({**MANIFEST, "residual": 10**400})
@example({**MANIFEST, "bound_m": [-1.0, 0.1, 0.1]})
@example({**MANIFEST, "controllers": [{**MANIFEST["controllers"][0], "kp_per_s2": -1.0}] * 3})
@example({**MANIFEST, "controllers": [{**MANIFEST["controllers"][0], "kd_per_s": 10**400}] * 3})
@example({**MANIFEST, "control_period_s": 10**400})
def test_artifact_manifest_fields_mutated(manifest):
    path = Path("fuzz-artifact.npz")
    _certificate_property(lambda: certificate_from_manifest(manifest, TABLES, path), path)


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    with path.open("wb") as fh:
        np.savez(fh, **arrays)
    return path


_dtypes = st.sampled_from(["uint8", "int8", "float32", "float64", "U3", "bool", "complex64"])


@fuzz_settings(80)
@given(
    edits,
    st.sampled_from(["json", "dtype", "shape", "drop", "nan", "none"]),
    _dtypes,
    st.sampled_from(sorted(TABLES)),
)
def test_artifact_file_manifest_and_arrays_mutated(work, es, how, dtype, table):
    text = json.dumps(MANIFEST, indent=1, sort_keys=True).encode()
    arrays: dict[str, np.ndarray] = {"manifest": np.frombuffer(text, dtype=np.uint8), **TABLES}
    if how == "json":  # the manifest's JSON text, byte-mutated
        arrays["manifest"] = np.frombuffer(mutate(text, es), dtype=np.uint8)
    elif how == "dtype":
        arrays["manifest"] = arrays["manifest"].astype(dtype)
        arrays[table] = arrays[table].astype(dtype)
    elif how == "shape":
        arrays["manifest"] = arrays["manifest"][: len(text) // 2 * 2].reshape(2, -1)
    elif how == "drop":
        del arrays["manifest" if es[0][3] % 2 else table]
    elif how == "nan":
        arrays[table] = np.full_like(arrays[table], np.nan)
    path = _write_npz(work / "mutated.npz", arrays)
    _certificate_property(lambda: load_certificate(path), path)


@fuzz_settings(120)
@given(edits)
@example([("truncate", 0.5, b"\x00", 0)])
@example([("truncate", 0.999, b"\x00", 0)])
def test_artifact_bytes_mutated(work, es):
    path = work / "bytes.npz"
    path.write_bytes(mutate(ARTIFACT_BYTES, es))
    _certificate_property(lambda: load_certificate(path), path)


@fuzz_settings(60)
@given(st.binary(max_size=400), st.booleans())
def test_artifact_garbage_zip(work, payload, stored):
    """A well-formed zip holding garbage members (corrupt deflate streams, not-npy files)."""
    buf = io.BytesIO()
    method = zipfile.ZIP_STORED if stored else zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(buf, "w", method) as z:
        z.writestr("manifest.npy", payload)
        z.writestr("xy_r_m.npy", payload[::-1])
    data = bytearray(buf.getvalue())
    if not stored and len(data) > 60:
        data[40] ^= 0xFF  # inside the first deflate stream
    path = work / "garbage.npz"
    path.write_bytes(bytes(data))
    _certificate_property(lambda: load_certificate(path), path)


def test_shipped_artifact_satisfies_the_invariants():
    certificate_invariants(load_certificate())


# ----------------------------------------------------------------------------- flight-log CSV


def _seed_log() -> bytes:
    """A CSV log: a reference moving at 0.25 m/s and a position tracking it with a small error."""
    t = np.arange(0.0, 4.0, 0.02)
    ref = np.stack([0.25 * t, 0.1 * np.sin(t), 1.0 + 0.0 * t], 1)
    pos = ref + 0.03 * np.stack([np.sin(3 * t), np.cos(2 * t), np.sin(5 * t)], 1)
    rows = [",".join(CSV_COLUMNS)] + [
        ",".join(repr(float(v)) for v in (ti, *r, *p)) for ti, r, p in zip(t, ref, pos, strict=True)
    ]
    return ("\n".join(rows) + "\n").encode()


LOG_BYTES = _seed_log()


def _log_property(path: Path) -> None:
    try:
        est = read_log(path)
    except CalibrationError as exc:
        assert_clean_rejection(exc, CalibrationError, str(path))
    else:
        assert isinstance(est, LogEstimate) and est.samples >= 10
        for arr in (est.max_abs_m, est.p99_abs_m, est.estimate_m):
            assert arr.shape == (3,) and np.all(np.isfinite(arr)) and np.all(arr >= 0)
        assert np.all(est.p99_abs_m <= est.max_abs_m) and np.all(est.estimate_m >= est.max_abs_m)
        assert math.isfinite(est.duration_s) and est.duration_s >= 0
        assert json.dumps(est.to_dict(), allow_nan=False)


@fuzz_settings(150)
@given(edits)
@example([("insert", 0.5, b"1" * 16, 0)] * 1)
def test_log_csv_mutated(work, es):
    path = work / "log.csv"
    path.write_bytes(mutate(LOG_BYTES, es))
    _log_property(path)


_cell = st.one_of(
    st.sampled_from(["0", "1.5", "nan", "inf", "-inf", "1e308", "-1e308", "", "x", '"'])
    | st.floats().map(repr)
    | st.text(max_size=4)
)


@fuzz_settings(100)
@given(
    st.lists(st.sampled_from([*CSV_COLUMNS, "t", "extra"]), max_size=9),
    st.lists(st.lists(_cell, max_size=9), max_size=14),
)
@example(list(CSV_COLUMNS), [["0", "1e308", "0", "0", "-1e308", "0", "0"]] * 12)
def test_log_csv_from_grammar(work, header, rows):
    path = work / "grammar.csv"
    text = "\n".join([",".join(header)] + [",".join(r) for r in rows])
    path.write_bytes(text.encode("utf-8", errors="surrogatepass"))
    _log_property(path)


@fuzz_settings(40)
@given(st.binary(max_size=300))
def test_log_ulog_garbage(work, tail):
    path = work / "garbage.ulg"
    path.write_bytes(b"ULog" + tail)
    _log_property(path)


def test_log_field_beyond_csv_limit(work):
    path = work / "wide.csv"
    path.write_bytes(LOG_BYTES.replace(b"\n0.0,", b"\n" + b"0" * 200_000 + b",", 1))
    with pytest.raises(CalibrationError) as info:
        read_log(path)
    assert_clean_rejection(info.value, CalibrationError, str(path))
    seed = work / "seed.csv"
    seed.write_bytes(LOG_BYTES)
    est = read_log(seed)
    assert est.samples == 200 and np.all(est.max_abs_m <= 0.03 + 1e-12)
