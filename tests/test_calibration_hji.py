"""The grid HJI solver: its numerical parts, a coarse solve, and (slow) the shipped tables."""

import numpy as np
import pytest

from calibration.artifact import load_certificate
from calibration.barrier import exact_bound
from calibration.hji import GridSettings, _godunov_pl, _one_sided, solve_axis
from calibration.vehicle import load_vehicle

XY, _, Z = load_vehicle("paper-crazyflie").axis_systems()


def test_weno5_derivatives_are_high_order_and_one_sided_at_kinks():
    x = np.linspace(-1, 1, 81)
    h = x[1] - x[0]
    phi = np.sin(3 * x)[:, None] * np.ones((1, 5))
    left, right = _one_sided(phi, h, 0)
    exact = 3 * np.cos(3 * x)
    assert np.abs(left[:, 0] - exact)[4:-4].max() < 1e-5
    assert np.abs(right[:, 0] - exact)[4:-4].max() < 1e-5
    kink = np.abs(x)[:, None] * np.ones((1, 3))
    left, right = _one_sided(kink, h, 0)
    mid = 40
    assert left[mid, 0] == pytest.approx(-1.0) and right[mid, 0] == pytest.approx(1.0)


def test_godunov_flux_piecewise_linear():
    a = np.array([1.0, -1.0, -1.0, 2.0])
    b = np.array([2.0, -0.5, 1.0, -1.0])
    # H(p) = 2p (p >= 0), -3p (p < 0): convex with minimum 0 at 0
    got = _godunov_pl(a, b, 2.0, -3.0)
    # a<=b: min over [a,b]; a>b: max over [b,a]
    np.testing.assert_allclose(got, [2.0, 1.5, 0.0, 4.0])


@pytest.fixture(scope="module")
def coarse():
    return solve_axis(XY, 61, GridSettings(resolution=61))


def test_coarse_solve_bounds_and_residual(coarse):
    exact = exact_bound(XY).bound_m
    assert coarse.converged and coarse.residual < 0.02 * exact / (2 * 0.35 / XY.alpha_neg_mps2)
    # dissipation errs high: the coarse grid's bound is above the exact one, by a few percent
    assert exact <= coarse.bound_m <= 1.10 * exact
    rr, _ = np.meshgrid(coarse.r_m, coarse.v_mps, indexing="ij")
    assert np.all(coarse.value_m >= np.abs(rr) - 1e-12)  # V >= l
    mins = [h[1] for h in coarse.history]
    assert all(b >= a - 1e-12 for a, b in zip(mins, mins[1:], strict=False))  # V_T grows with T


def test_value_gradient_gives_the_bang_bang_sign(coarse):
    """Where the value rises with v (dV/dv > 0), the optimal control is full negative thrust."""
    _, g_v = coarse.gradients()
    i = np.argmin(np.abs(coarse.r_m - 0.0))
    j_hi = np.argmin(np.abs(coarse.v_mps - 0.45))  # above the lens: moving right too fast
    j_lo = np.argmin(np.abs(coarse.v_mps + 0.45))
    assert g_v[i, j_hi] > 0 and g_v[i, j_lo] < 0


def test_shipped_tables_consistent():
    cert = load_certificate()
    for sys in ("xy", "z"):
        v = cert.tables[f"{sys}_value_m"]
        r = cert.tables[f"{sys}_r_m"]
        vel = cert.tables[f"{sys}_v_mps"]
        assert v.shape == (r.size, vel.size) == cert.tables[f"{sys}_dvdr"].shape
        assert np.isfinite(v).all()
    assert cert.grid_bound_m[0] == pytest.approx(float(cert.tables["xy_value_m"].min()), rel=1e-6)
    ratio = cert.grid_bound_m / cert.closed_form_m
    assert np.all(ratio >= 1.0) and np.all(ratio <= 1.02)


@pytest.mark.slow
def test_regenerating_the_shipped_artifact_gives_the_same_bounds():
    from calibration.calibrate import compute_certificate

    shipped = load_certificate()
    res = shipped.info["grid"]["xy"]["resolution"]
    again = compute_certificate(shipped.vehicle, resolution=res, workers=2)
    np.testing.assert_allclose(again.bound_m, shipped.bound_m, rtol=1e-9)
    np.testing.assert_allclose(again.grid_bound_m, shipped.grid_bound_m, rtol=1e-6)
    np.testing.assert_allclose(
        again.tables["z_value_m"], shipped.tables["z_value_m"], rtol=1e-5, atol=1e-7
    )
