"""The exact bound (barrier construction) and the sampled FaSTrack controller, by Monte-Carlo."""

import numpy as np
import pytest

from calibration.barrier import closes, exact_bound
from calibration.controller import AxisController, sampled_bound, sampled_feasible
from calibration.montecarlo import ADVERSARIES, simulate
from calibration.vehicle import load_vehicle

VEH = load_vehicle("paper-crazyflie")
XY, _, Z = VEH.axis_systems()
DT = 0.01


def _ctrl(sys, box):
    return AxisController(
        sys.w_max_mps, sys.da_max_mps2, sys.accel_pos_max_mps2, sys.accel_neg_max_mps2, box, DT
    )


@pytest.mark.parametrize("sys", [XY, Z], ids=["xy", "z"])
def test_barrier_bisection_matches_closed_form(sys):
    res = exact_bound(sys)
    e = sys.closed_form_bound_m()
    assert e <= res.bound_m <= e * (1 + 1e-5)  # from above, within 1e-5
    assert closes(sys, e * 1.001) and not closes(sys, e * 0.999)


def test_barrier_asymmetric_z(tmp_path):
    p = tmp_path / "v.toml"
    p.write_text(
        'name = "a"\ngravity_mps2 = 9.81\ntilt_max_rad = 0.2\nthrust_min_mps2 = 6.0\n'
        "thrust_max_mps2 = 10.81\nplanner_speed_mps = 0.5\ndv_max_mps = 0.0\n"
        "da_max_mps2 = 0.2\n"
    )
    z = load_vehicle(p).axis_systems()[2]  # up 1.0, down 3.81: the weaker (up) decides
    assert z.closed_form_bound_m() == pytest.approx(0.25 / 0.8)
    assert exact_bound(z).bound_m == pytest.approx(0.25 / 0.8, rel=1e-5)


@pytest.mark.parametrize("sys", [XY, Z], ids=["xy", "z"])
def test_sampled_bound_matches_hold_analysis(sys):
    """For 100 Hz hold the one-period filter needs L = W dt + (W + (A + D) dt / 2)^2 / alpha."""
    e = exact_bound(sys).bound_m
    got = sampled_bound(
        sys.w_max_mps, sys.da_max_mps2, sys.accel_pos_max_mps2, sys.accel_neg_max_mps2, DT, e
    )
    w, d = sys.w_max_mps, sys.da_max_mps2
    a = min(sys.accel_pos_max_mps2, sys.accel_neg_max_mps2)
    alpha = a - d
    analytic = w * DT + (w + (a + d) * DT / 2) ** 2 / alpha
    assert got == pytest.approx(analytic, rel=2e-3)
    assert got > e
    assert sampled_feasible(_ctrl(sys, got * 1.0001))
    assert not sampled_feasible(_ctrl(sys, got * 0.99))


def test_controller_scalar_matches_batch_and_limits():
    c = _ctrl(
        XY, sampled_bound(0.35, 0.1, XY.accel_pos_max_mps2, XY.accel_neg_max_mps2, DT, 0.1385)
    )
    rng = np.random.default_rng(3)
    r = rng.uniform(-0.3, 0.3, 500)
    v = rng.uniform(-0.8, 0.8, 500)
    u = rng.uniform(-0.25, 0.25, 500)
    batch = c.accel_batch(r, v, u)
    scalar = np.array([c.accel(*x) for x in zip(r, v, u, strict=True)])
    np.testing.assert_allclose(batch, scalar, rtol=1e-12, atol=1e-12)
    assert np.all(np.abs(scalar) <= XY.accel_pos_max_mps2 + 1e-12)
    # deep inside: the performance PD law, untouched by the filter
    assert c.accel(0.0, 0.0, 0.0) == 0.0
    assert c.accel(0.01, 0.0, 0.0) == pytest.approx(-4.0 * 0.01)
    # on the upper barrier: full braking (bang-bang); on the lower: full push
    box = c.box_m
    r0 = 0.0
    v_hi = -0.35 + np.sqrt(2 * c.alpha_neg_mps2 * (box - r0))
    assert c.accel(r0, v_hi, 0.25) == pytest.approx(-XY.accel_neg_max_mps2)
    assert c.accel(r0, -v_hi, -0.25) == pytest.approx(XY.accel_pos_max_mps2)


@pytest.mark.parametrize("sys", [XY, Z], ids=["xy", "z"])
def test_monte_carlo_never_leaves_the_bound(sys):
    cert_box = sampled_bound(
        sys.w_max_mps,
        sys.da_max_mps2,
        sys.accel_pos_max_mps2,
        sys.accel_neg_max_mps2,
        DT,
        exact_bound(sys).bound_m,
    ) * (1 + 1e-4)
    c = _ctrl(sys, cert_box)
    res = simulate(c, 0.25, 0.1, 0.1, runs=16, duration_s=3.0, fine_dt_s=2e-3, seed=11)
    assert set(res.per_adversary_m) == set(ADVERSARIES)
    assert res.max_abs_r_m <= cert_box * (1 + 1e-9), res.per_adversary_m
    # from the origin, the adversaries push the error onto the bound itself: it is tight
    tight = simulate(
        c,
        0.25,
        0.1,
        0.1,
        runs=8,
        duration_s=3.0,
        fine_dt_s=2e-3,
        seed=5,
        adversaries=("square", "greedy"),
        start="origin",
    )
    assert cert_box * (1 - 1e-3) <= tight.max_abs_r_m <= cert_box * (1 + 1e-9)


def test_sampling_matters_continuous_bound_is_beaten_at_100hz():
    """A controller built for the continuous-time bound E is pushed out of E by the hold."""
    e = exact_bound(XY).bound_m
    res = simulate(
        _ctrl(XY, e * 1.001),
        0.25,
        0.1,
        0.1,
        runs=16,
        duration_s=4.0,
        seed=2,
        adversaries=("lookahead",),
    )
    assert res.max_abs_r_m > 1.01 * e


def test_recovers_from_outside_the_set():
    box = sampled_bound(0.35, 0.1, XY.accel_pos_max_mps2, XY.accel_neg_max_mps2, DT, 0.1385)
    c = _ctrl(XY, box * 1.0001)
    r, v = 0.5, 0.4  # far outside, moving away
    h = 1e-3
    worst_late = 0.0
    for k in range(20000):
        if k % 10 == 0:
            a = c.accel(r, v, 0.25)
        w, d = 0.35 * np.sign(r or 1.0), 0.1 * np.sign(r or 1.0)
        r, v = r + (v + w) * h + 0.5 * (a + d) * h * h, v + (a + d) * h
        if k > 10000:
            worst_late = max(worst_late, abs(r))
    assert worst_late <= c.box_m * (1 + 1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("sys", [XY, Z], ids=["xy", "z"])
def test_monte_carlo_many_seeds(sys):
    box = sampled_bound(
        sys.w_max_mps,
        sys.da_max_mps2,
        sys.accel_pos_max_mps2,
        sys.accel_neg_max_mps2,
        DT,
        exact_bound(sys).bound_m,
    ) * (1 + 1e-4)
    c = _ctrl(sys, box)
    for seed in range(2):
        res = simulate(c, 0.25, 0.1, 0.1, runs=40, duration_s=8.0, seed=100 + seed)
        assert res.max_abs_r_m <= box * (1 + 1e-9), (seed, res.per_adversary_m)
