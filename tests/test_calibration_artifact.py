"""The calibration artifact: shipped file, round trip, refusal of other schema/params, garbage."""

import io
import json
import zipfile

import numpy as np
import pytest

from calibration.artifact import (
    SCHEMA,
    SHIPPED_PATH,
    load_certificate,
    save_certificate,
)
from calibration.calibrate import compute_certificate
from calibration.errors import CalibrationError
from calibration.vehicle import VehicleParams, load_vehicle

PAPER = load_vehicle("paper-crazyflie")


@pytest.fixture(scope="module")
def cert():
    return compute_certificate(PAPER, resolution=0)


def test_shipped_artifact(cert):
    shipped = load_certificate()
    assert shipped.vehicle == PAPER
    assert SHIPPED_PATH.stat().st_size < 2_000_000
    np.testing.assert_allclose(shipped.closed_form_m, [0.138530, 0.138530, 0.064474], atol=1e-6)
    ratio = shipped.continuous_bound_m / shipped.closed_form_m
    assert np.all(ratio >= 1.0) and np.all(ratio <= 1 + 1e-5)
    assert np.all(shipped.bound_m >= shipped.continuous_bound_m)
    np.testing.assert_allclose(shipped.box_side_m, 2 * shipped.bound_m)
    # regenerating gives the same bound (the grid part is checked in the slow test)
    np.testing.assert_allclose(cert.bound_m, shipped.bound_m, rtol=1e-6)
    np.testing.assert_allclose(cert.continuous_bound_m, shipped.continuous_bound_m, rtol=1e-6)
    # the grid solver's tables are in it, and its bound lies above the exact one
    assert shipped.tables["xy_value_m"].ndim == 2
    assert np.all(shipped.grid_bound_m >= shipped.continuous_bound_m)
    assert np.isfinite(shipped.residual)


def test_control_accel_contract():
    c = load_certificate()
    a = c.control_accel_mps2(np.zeros(3), np.zeros(3), np.zeros(3))
    assert a.shape == (3,) and np.all(a == 0.0)
    a = c.control_accel_mps2(np.array([0.5, -0.5, 0.5]), np.zeros(3), np.zeros(3))
    lim_xy = PAPER.accel_xy_max_mps2
    assert a[0] == pytest.approx(-lim_xy) and a[1] == pytest.approx(lim_xy)
    assert a[2] == pytest.approx(-PAPER.accel_z_down_max_mps2)
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = c.control_accel_mps2(
            rng.normal(0, 0.2, 3), rng.normal(0, 0.5, 3), rng.normal(0, 0.2, 3)
        )
        assert abs(a[0]) <= lim_xy + 1e-12 and abs(a[1]) <= lim_xy + 1e-12
        assert -PAPER.accel_z_down_max_mps2 - 1e-12 <= a[2] <= PAPER.accel_z_up_max_mps2 + 1e-12


def test_round_trip(tmp_path, cert):
    p = save_certificate(tmp_path / "c.npz", cert)
    back = load_certificate(p, vehicle=PAPER)
    np.testing.assert_array_equal(back.bound_m, cert.bound_m)
    assert back.controllers == cert.controllers
    x = np.array([0.05, -0.03, 0.02])
    np.testing.assert_array_equal(
        back.control_accel_mps2(x, x, x), cert.control_accel_mps2(x, x, x)
    )


def test_refuses_other_vehicle(tmp_path, cert):
    p = save_certificate(tmp_path / "c.npz", cert)
    other = VehicleParams("paper-crazyflie", 9.81, 0.2, 7.81, 11.81, 0.25, 0.1, 0.1)
    with pytest.raises(CalibrationError, match=r"other vehicle parameters.*tilt_max_rad"):
        load_certificate(p, vehicle=other)


def _rewrite(src, dst, edit):
    with np.load(src) as npz:
        arrays = {k: npz[k] for k in npz.files}
    manifest = json.loads(arrays["manifest"].tobytes())
    edit(manifest)
    arrays["manifest"] = np.frombuffer(json.dumps(manifest).encode(), dtype=np.uint8)
    np.savez(dst, **arrays)
    return dst


def test_refuses_other_schema_and_tampering(tmp_path, cert):
    p = save_certificate(tmp_path / "c.npz", cert)
    bad = _rewrite(p, tmp_path / "s.npz", lambda m: m.update(schema="wary.calibration/0"))
    with pytest.raises(CalibrationError, match=f"schema 'wary.calibration/0' is not '{SCHEMA}'"):
        load_certificate(bad)

    def shrink(m):
        m["bound_m"][0] = 0.1
        m["controllers"][0]["box_m"] = 0.1

    bad = _rewrite(p, tmp_path / "b.npz", shrink)
    with pytest.raises(CalibrationError, match=r"axis x bound 0\.1 m is below 0\.13853 m"):
        load_certificate(bad)
    bad = _rewrite(p, tmp_path / "c2.npz", lambda m: m["controllers"][2].update(w_max_mps=0.3))
    with pytest.raises(CalibrationError, match="axis z controller does not match"):
        load_certificate(bad)
    bad = _rewrite(p, tmp_path / "v.npz", lambda m: m["vehicle"].update(tilt_max_rad=2.0))
    with pytest.raises(CalibrationError, match="tilt_max_rad"):
        load_certificate(bad)


def test_truncated_and_garbage_files(tmp_path, cert):
    p = save_certificate(tmp_path / "c.npz", cert)
    data = p.read_bytes()
    t = tmp_path / "t.npz"
    t.write_bytes(data[: len(data) // 2])
    with pytest.raises(CalibrationError, match="truncated or corrupt"):
        load_certificate(t)
    g = tmp_path / "g.npz"
    g.write_text("hello, not an artifact")
    with pytest.raises(CalibrationError, match="truncated or corrupt"):
        load_certificate(g)
    with pytest.raises(CalibrationError, match="no such artifact"):
        load_certificate(tmp_path / "missing.npz")
    # a zip without a manifest, and one whose manifest is not JSON
    z = tmp_path / "z.npz"
    np.savez(z, other=np.zeros(3))
    with pytest.raises(CalibrationError, match="no manifest"):
        load_certificate(z)
    j = tmp_path / "j.npz"
    np.savez(j, manifest=np.frombuffer(b"{not json", dtype=np.uint8))
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_certificate(j)
    # a pickled object array is refused, not executed
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        with zf.open("manifest.npy", "w") as fh:
            np.save(fh, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    pk = tmp_path / "pk.npz"
    pk.write_bytes(buf.getvalue())
    with pytest.raises(CalibrationError):
        load_certificate(pk)
