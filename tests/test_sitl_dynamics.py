"""The SITL's physics: eq. (Quad6D), RK4, actuator saturation, disturbances, SimVehicle basics."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from sitl import factory
from sitl.disturbance import (
    Gusts,
    NoDisturbance,
    Overload,
    WorstCase,
    make_disturbance,
)
from sitl.dynamics import (
    ActuatorLimits,
    accel_from_attitude,
    attitude_from_accel,
    rk4_step,
)
from sitl.errors import SitlError
from sitl.vehicle import SimVehicle


@pytest.fixture(scope="module")
def vc():
    return factory.load_vehicle_and_certificate()


@pytest.fixture()
def limits(vc):
    return ActuatorLimits.from_vehicle(vc[0])


def test_rk4_matches_closed_form_for_held_inputs():
    # p' = v + dv, v' = a + da with constant inputs: p(h) = p + h(v+dv) + h^2/2 (a+da) exactly.
    p, v = (0.1, -0.2, 1.0), (0.3, 0.0, -0.1)
    a, dv, da = (0.5, -0.7, 0.2), (0.05, -0.1, 0.0), (0.1, 0.1, -0.1)
    h = 0.0025
    p1, v1 = rk4_step(p, v, a, dv, da, h)
    for i in range(3):
        acc = a[i] + da[i]
        assert p1[i] == pytest.approx(p[i] + h * (v[i] + dv[i]) + 0.5 * h * h * acc, abs=1e-15)
        assert v1[i] == pytest.approx(v[i] + h * acc, abs=1e-15)


def test_attitude_roundtrip_inside_limits(limits):
    # eq. (Quad6D): a = [g tan(theta), -g tan(phi), tau - g]; inverse inside the limits is exact.
    a = (0.5, -0.4, 1.2)
    att = attitude_from_accel(a, limits)
    assert not att.saturated
    assert att.pitch_rad == pytest.approx(math.atan(0.5 / limits.gravity_mps2))
    assert att.roll_rad == pytest.approx(math.atan(0.4 / limits.gravity_mps2))
    back = accel_from_attitude(att, limits.gravity_mps2)
    assert back == pytest.approx(a, abs=1e-12)


def test_saturation_is_physical_and_reported(limits):
    att = attitude_from_accel((50.0, -50.0, 100.0), limits)
    assert att.saturated
    assert att.pitch_rad == pytest.approx(limits.tilt_max_rad)
    assert att.roll_rad == pytest.approx(limits.tilt_max_rad)  # -a_y > 0 -> +roll
    assert att.thrust_mps2 == pytest.approx(limits.thrust_max_mps2)
    a = accel_from_attitude(att, limits.gravity_mps2)
    assert a[0] == pytest.approx(limits.accel_xy_max_mps2)
    assert a[2] == pytest.approx(limits.thrust_max_mps2 - limits.gravity_mps2)
    low = attitude_from_accel((0.0, 0.0, -100.0), limits)
    assert low.saturated and low.thrust_mps2 == pytest.approx(limits.thrust_min_mps2)


@pytest.mark.parametrize(
    "bad",
    [
        dict(gravity_mps2=0.0, tilt_max_rad=0.1, thrust_min_mps2=0.0, thrust_max_mps2=12.0),
        dict(gravity_mps2=9.81, tilt_max_rad=2.0, thrust_min_mps2=0.0, thrust_max_mps2=12.0),
        dict(gravity_mps2=9.81, tilt_max_rad=0.1, thrust_min_mps2=0.0, thrust_max_mps2=9.0),
        dict(gravity_mps2=9.81, tilt_max_rad=math.nan, thrust_min_mps2=0.0, thrust_max_mps2=12.0),
    ],
)
def test_actuator_limits_refuse_garbage(bad):
    with pytest.raises(SitlError):
        ActuatorLimits(**bad)


def test_nan_command_is_refused(limits):
    with pytest.raises(SitlError, match="finite"):
        attitude_from_accel((math.nan, 0.0, 0.0), limits)


def test_disturbances_respect_their_bounds(vc):
    vehicle = vc[0]
    rng = random.Random(3)
    gusts = Gusts(vehicle.dv_max_mps, vehicle.da_max_mps2, period_s=0.1)
    gusts.reset(rng)
    worst = WorstCase.for_vehicle(vehicle)
    over = Overload.for_vehicle(vehicle, 3.0)
    seen_gust_dv = 0.0
    for k in range(2000):
        t = k * 0.0025
        e = tuple(rng.uniform(-0.3, 0.3) for _ in range(3))
        v = tuple(rng.uniform(-0.5, 0.5) for _ in range(3))
        dv, da = gusts.sample(t, e, v, (0.0, 0.0, 0.0))
        assert max(map(abs, dv)) <= vehicle.dv_max_mps + 1e-12
        assert max(map(abs, da)) <= vehicle.da_max_mps2 + 1e-12
        seen_gust_dv = max(seen_gust_dv, max(map(abs, dv)))
        dv, da = worst.sample(t, e, v, (0.0, 0.0, 0.0))
        assert all(abs(abs(x) - vehicle.dv_max_mps) < 1e-12 for x in dv)  # always at the bound
        assert all(abs(abs(x) - vehicle.da_max_mps2) < 1e-12 for x in da)
        dv, da = over.sample(t, e, v, (0.0, 0.0, 0.0))
        assert all(abs(abs(x) - 3.0 * vehicle.dv_max_mps) < 1e-12 for x in dv)
    assert seen_gust_dv > 0.5 * vehicle.dv_max_mps  # gusts do use their range
    assert NoDisturbance().sample(0.0, (1.0,) * 3, (1.0,) * 3, (0.0,) * 3) == ((0.0,) * 3,) * 2


def test_worst_case_pushes_outward(vc):
    worst = WorstCase.for_vehicle(vc[0])
    # Error positive and moving outward: push further out on that axis.
    assert worst.push_sign(0, 0.05, 0.2) == 1.0
    assert worst.push_sign(0, -0.05, -0.2) == -1.0
    # Beyond the slab: push the error further out.
    assert worst.push_sign(2, 5.0, -3.0) == 1.0


@pytest.mark.parametrize(
    "spec,match",
    [
        ("hurricane", "unknown disturbance"),
        ("overload", "give the factor"),
        ("overload:abc", "not a number"),
        ("overload:0.5", "> 1"),
        ("overload:nan", "> 1"),
    ],
)
def test_make_disturbance_garbage(vc, spec, match):
    with pytest.raises(SitlError, match=match):
        make_disturbance(spec, vc[0])


def test_make_disturbance_specs(vc):
    v = vc[0]
    assert isinstance(make_disturbance("none", v), NoDisturbance)
    assert isinstance(make_disturbance("gusts", v), Gusts)
    assert type(make_disturbance("worst", v)) is WorstCase
    o = make_disturbance("overload:2.5", v)
    assert isinstance(o, Overload) and o.dv_max_mps == pytest.approx(2.5 * v.dv_max_mps)


def test_simvehicle_refuses_bad_settings(vc):
    v, c = vc
    with pytest.raises(SitlError, match="physics_hz"):
        SimVehicle(v, c, physics_hz=100.0)
    with pytest.raises(SitlError, match="whole multiple"):
        SimVehicle(v, c, physics_hz=400.0, control_hz=150.0)
    sim = SimVehicle(v, c)
    with pytest.raises(SitlError, match="finite"):
        sim.set_reference((0.0, math.nan, 1.0), (0.0, 0.0, 0.0))
    with pytest.raises(SitlError, match="3-vector"):
        sim.set_reference((0.0, 1.0), (0.0, 0.0, 0.0))
    with pytest.raises(SitlError, match="below the ground"):
        sim.reset((0.0, 0.0, -1.0))
    sim.advance_to(1.0)
    with pytest.raises(SitlError, match="past"):
        sim.advance_to(0.5)


def test_simvehicle_refuses_certificate_for_other_limits(vc):
    import dataclasses

    v, c = vc
    other = dataclasses.replace(v, tilt_max_rad=v.tilt_max_rad * 2)
    with pytest.raises(SitlError, match="other limits"):
        SimVehicle(other, c)


def test_inline_rk4_equals_reference_integrator(vc):
    """SimVehicle's inlined hot loop does exactly ``rk4_step`` (motors off: a = (0, 0, -g))."""
    v, c = vc
    sim = SimVehicle(v, c, ground_z_m=None)
    sim.reset((0.0, 0.0, 1.0), vel_enu_mps=(0.2, -0.1, 0.5))
    sim.motors_on = False
    sim.advance_to(0.5)
    p, vel = (0.0, 0.0, 1.0), (0.2, -0.1, 0.5)
    for _ in range(int(round(0.5 * sim.physics_hz))):
        p, vel = rk4_step(p, vel, (0.0, 0.0, -v.gravity_mps2), (0.0,) * 3, (0.0,) * 3, 1 / 400)
    assert sim.position_enu_m == pytest.approx(p, abs=1e-12)
    assert sim.velocity_enu_mps == pytest.approx(vel, abs=1e-12)
    # and that is free fall: z = 1 + 0.5 t - g t^2 / 2
    assert p[2] == pytest.approx(1.0 + 0.25 - 0.5 * v.gravity_mps2 * 0.25, abs=1e-9)


def test_ground_contact_stops_a_fall(vc):
    v, c = vc
    sim = SimVehicle(v, c)
    sim.reset((0.5, 0.5, 0.3))
    sim.motors_on = False
    sim.advance_to(2.0)
    assert sim.on_ground
    assert sim.position_enu_m == pytest.approx((0.5, 0.5, 0.0), abs=1e-12)
    assert np.all(sim.velocity_enu_mps == 0.0)


def test_hover_holds_still_without_disturbance(vc):
    v, c = vc
    sim = SimVehicle(v, c)
    sim.reset((0.0, 1.0, 1.0))
    sim.set_reference((0.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    sim.advance_to(5.0)
    assert np.max(sim.max_tracking_error_m) < 1e-6
    assert sim.bound_violations == 0
    assert sim.attitude.thrust_mps2 == pytest.approx(v.gravity_mps2, abs=1e-6)
    assert sim.control_steps == 500  # 100 Hz for 5 s


def test_bench_lockstep_speed_reports_numbers():
    from sitl.bench import lockstep_speed

    d = lockstep_speed(sim_s=2.0, disturbance="worst", repeats=1)
    assert d["sim_s"] == pytest.approx(2.0)
    assert d["sim_s_per_wall_s"] > 0 and d["sim_s_per_cpu_s"] > 0  # reported, not asserted on
    assert d["bound_violations"] == 0 and len(d["max_tracking_error_m"]) == 3


def test_resting_on_the_floor_the_disturbance_does_not_move_it(vc):
    v, c = vc
    sim = SimVehicle(v, c, make_disturbance("worst", v))
    sim.reset((0.3, 0.4, 0.0))
    sim.set_reference((0.3, 0.4, 0.0), (0.0, 0.0, 0.0))
    sim.advance_to(3.0)
    assert sim.on_ground
    assert sim.position_enu_m == pytest.approx((0.3, 0.4, 0.0), abs=1e-12)
    # the reference rises: thrust lifts the vehicle off and the disturbance acts again
    sim.set_reference((0.3, 0.4, 0.0), (0.0, 0.0, 0.25))
    sim.advance_to(6.0)
    assert not sim.on_ground and sim.position_enu_m[2] > 0.5
    assert sim.bound_violations == 0
